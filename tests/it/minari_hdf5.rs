//! Minari's HDF5 storage in, the same storage out (src/io/minari_hdf5.rs). The real producer's
//! files are tested in tests/producers/test_minari.py; this one needs no Python.

use std::path::Path;

use crate::common::*;

/// Writes a Minari-like `main_data.hdf5`: one `episode_{id}` group per `(id, steps)`.
///
/// HDF5 opens files without close-on-exec and holds a writer's `flock` on them, so a sibling
/// test that spawns a child while this file is open hands the lock to that child, which keeps
/// it after this test closes the file; the next open then fails with "unable to lock file".
/// Writing a scratch file and copying it gives `path` an inode no HDF5 handle ever locked.
fn write_minari_hdf5(path: &Path, episodes: &[(i64, usize)]) {
    let scratch = path.with_extension("scratch.hdf5");
    write_episodes(&scratch, episodes);
    std::fs::copy(&scratch, path).unwrap();
    std::fs::remove_file(&scratch).unwrap();
}

fn write_episodes(path: &Path, episodes: &[(i64, usize)]) {
    let file = hdf5::File::create(path).unwrap();
    for &(id, steps) in episodes {
        let group = file.create_group(&format!("episode_{id}")).unwrap();
        let wave = |n: usize, k: usize, phase: f64| -> Vec<f32> {
            (0..n * k).map(|i| ((i as f64 * 0.37 + phase + id as f64).sin()) as f32).collect()
        };
        let obs = group.new_dataset::<f32>().shape((steps + 1, 3)).create("observations").unwrap();
        obs.write_raw(&wave(steps + 1, 3, 0.0)).unwrap();
        let act = group.new_dataset::<f32>().shape((steps, 1)).create("actions").unwrap();
        act.write_raw(&wave(steps, 1, 1.0).iter().map(|v| v * 2.0).collect::<Vec<f32>>()).unwrap();
        let rewards = group.new_dataset::<f64>().shape(steps).create("rewards").unwrap();
        rewards.write_raw(&vec![-1.0f64; steps]).unwrap();
        let terminations = group.new_dataset::<bool>().shape(steps).create("terminations").unwrap();
        terminations.write_raw(&vec![false; steps]).unwrap();
        let truncations = group.new_dataset::<bool>().shape(steps).create("truncations").unwrap();
        truncations.write_raw(&(0..steps).map(|t| t + 1 == steps).collect::<Vec<bool>>()).unwrap();
        group
            .new_attr::<i64>()
            .create("total_steps")
            .unwrap()
            .write_scalar(&(steps as i64))
            .unwrap();
    }
}

fn actions(path: &Path, id: i64) -> Vec<f32> {
    hdf5::File::open(path)
        .unwrap()
        .group(&format!("episode_{id}"))
        .unwrap()
        .dataset("actions")
        .unwrap()
        .read_raw::<f32>()
        .unwrap()
}

#[test]
fn an_hdf5_dataset_is_poisoned_in_a_copy_of_its_file_and_restored_byte_for_byte() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("pendulum/data");
    std::fs::create_dir_all(&data).unwrap();
    let episodes = [(0, 30), (1, 45), (2, 12)];
    write_minari_hdf5(&data.join("main_data.hdf5"), &episodes);
    std::fs::write(data.join("metadata.json"), b"{\"total_episodes\": 3}").unwrap();
    let original = std::fs::read(data.join("main_data.hdf5")).unwrap();

    let (out, audit) = (dir.path().join("out/data"), dir.path().join("audit.parquet"));
    std::fs::create_dir_all(out.parent().unwrap()).unwrap();
    let run =
        poison(&data, &out, &["--layout", "minari", "--audit", audit.to_str().unwrap()]).success();
    let stderr = String::from_utf8_lossy(&run.get_output().stderr).into_owned();
    assert!(
        stderr.contains("90 rows in 3 trajectories") && stderr.contains("3 padding rows"),
        "{stderr}"
    );
    assert_eq!(
        std::fs::read(data.join("main_data.hdf5")).unwrap(),
        original,
        "IN is never modified"
    );
    assert_eq!(std::fs::read(out.join("metadata.json")).unwrap(), b"{\"total_episodes\": 3}");

    // Each episode's share of floor(0.1 * 87) = 8 actions changed (episodes in order), nothing else.
    let poisoned = out.join("main_data.hdf5");
    let shares = budget_shares(&episodes.map(|(_, steps)| steps), 0.1);
    assert_eq!(shares, vec![3, 4, 1]);
    for ((id, _), share) in episodes.into_iter().zip(shares) {
        let (before, after) = (actions(&data.join("main_data.hdf5"), id), actions(&poisoned, id));
        let changed = before.iter().zip(&after).filter(|(a, b)| a != b).count();
        assert_eq!(changed, share, "episode {id}");
        let g = |p: &Path| {
            hdf5::File::open(p)
                .unwrap()
                .group(&format!("episode_{id}"))
                .unwrap()
                .dataset("observations")
                .unwrap()
                .read_raw::<f32>()
                .unwrap()
        };
        assert_eq!(g(&data.join("main_data.hdf5")), g(&poisoned));
    }
    assert_eq!(read(&audit).num_rows(), 8);

    let restored = dir.path().join("restored/data");
    let run = sapa()
        .arg("restore")
        .arg(&out)
        .arg("--audit")
        .arg(&audit)
        .arg(&restored)
        .args(["--layout", "minari"])
        .assert()
        .success();
    assert!(String::from_utf8_lossy(&run.get_output().stderr).contains("in place"));
    assert_eq!(
        std::fs::read(restored.join("main_data.hdf5")).unwrap(),
        original,
        "restored byte for byte"
    );

    // The HDF5 file itself as IN and OUT: the same actions, restored byte for byte.
    let (file_out, file_audit) =
        (dir.path().join("poisoned.hdf5"), dir.path().join("file-audit.parquet"));
    poison(
        &data.join("main_data.hdf5"),
        &file_out,
        &["--layout", "minari", "--audit", file_audit.to_str().unwrap()],
    )
    .success();
    assert_eq!(
        std::fs::read(&file_out).unwrap(),
        std::fs::read(&poisoned).unwrap(),
        "a file input gives the directory's file"
    );
    let file_restored = dir.path().join("restored.hdf5");
    sapa()
        .arg("restore")
        .arg(&file_out)
        .arg("--audit")
        .arg(&file_audit)
        .arg(&file_restored)
        .args(["--layout", "minari"])
        .assert()
        .success();
    assert_eq!(std::fs::read(&file_restored).unwrap(), original, "a restored file, byte for byte");

    // fit reads the same episodes (padding rows left out): the dataset's 87 steps.
    let bundle = dir.path().join("bundle");
    let fitted = fit(&data, &data, &bundle)
        .args([
            "--layout",
            "minari",
            "--scorer-steps",
            "20",
            "--cvae-steps",
            "20",
            "--critic",
            "none",
        ])
        .assert();
    let stderr = String::from_utf8_lossy(&fitted.get_output().stderr).into_owned();
    assert!(fitted.get_output().status.success(), "{stderr}");
}

#[test]
fn a_file_another_process_is_writing_is_refused_in_words_and_leaves_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let h5 = dir.path().join("main_data.hdf5");
    write_minari_hdf5(&h5, &[(0, 20)]);
    // A writer (here this test process) holds HDF5's lock on the file while it is open.
    let writer = hdf5::File::open_rw(&h5).unwrap();
    let out = dir.path().join("poisoned.hdf5");
    let run = poison(&h5, &out, &["--layout", "minari"]).failure();
    let stderr = String::from_utf8_lossy(&run.get_output().stderr).into_owned();
    assert!(
        stderr.contains(h5.to_str().unwrap())
            && stderr.contains("another process has this file open for writing"),
        "{stderr}"
    );
    assert!(!out.exists(), "no output while the input is being written");
    // No rerun after `drop(writer)`: a sibling test's child may still hold the inherited lock.
    drop(writer);
}
