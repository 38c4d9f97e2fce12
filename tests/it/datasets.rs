//! Dataset directories as their producers lay them out: shards beside metadata and media.

use std::os::unix::fs::MetadataExt;
use std::path::Path;
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, FixedSizeListArray, Float32Array, RecordBatch};
use arrow::datatypes::{DataType, Field};

use crate::common::*;

fn write(path: &Path, bytes: &[u8]) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn files_other_than_shards_are_carried_to_out_unchanged_and_restore_keeps_them() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in");
    // A LeRobot-like root: shards under data/, metadata under meta/, media under videos/.
    for (i, lengths) in [vec![30, 45], vec![25]].into_iter().enumerate() {
        let shard = input.join(format!("data/chunk-000/file-00{i}.parquet"));
        std::fs::create_dir_all(shard.parent().unwrap()).unwrap();
        Fixture { layout: Layout::Lerobot, seed: i as u64 + 1, ..Fixture::new(lengths) }
            .write(&shard);
    }
    let carried = [
        ("meta/info.json", b"{\"codebase_version\": \"v3.0\"}".as_slice()),
        ("meta/episodes/chunk-000/stats.json", b"{}"),
        ("videos/ep0.mp4", &[0u8, 1, 2, 255]),
        ("README", b"a dataset"),
    ];
    for (name, bytes) in carried {
        write(&input.join(name), bytes);
    }
    // Markers and hidden files are not part of the dataset.
    write(&input.join("_SUCCESS"), b"");
    write(&input.join("data/.partial.tmp"), b"x");

    let (out, audit) = (dir.path().join("out"), dir.path().join("audit.parquet"));
    poison(&input, &out, &["--layout", "lerobot", "--audit", audit.to_str().unwrap()]).success();
    for (name, bytes) in carried {
        assert_eq!(std::fs::read(out.join(name)).unwrap(), bytes, "{name} carried unchanged");
        let (a, b) = (
            std::fs::metadata(input.join(name)).unwrap(),
            std::fs::metadata(out.join(name)).unwrap(),
        );
        assert_ne!(
            (a.dev(), a.ino()),
            (b.dev(), b.ino()),
            "{name} is a copy, not a link: editing OUT never changes IN"
        );
    }
    assert!(!out.join("_SUCCESS").exists() && !out.join("data/.partial.tmp").exists());
    assert!(out.join("data/chunk-000/file-001.parquet").exists());

    let restored = dir.path().join("restored");
    sapa()
        .arg("restore")
        .arg(&out)
        .arg("--audit")
        .arg(&audit)
        .arg(&restored)
        .args(["--layout", "lerobot"])
        .assert()
        .success();
    for (name, bytes) in carried {
        assert_eq!(std::fs::read(restored.join(name)).unwrap(), bytes, "{name} kept by restore");
    }
    for i in 0..2 {
        let shard = format!("data/chunk-000/file-00{i}.parquet");
        assert_eq!(
            std::fs::read(restored.join(&shard)).unwrap(),
            std::fs::read(input.join(&shard)).unwrap(),
            "{shard} restored byte for byte"
        );
    }
}

/// A Minari episode file as `minari`'s Parquet storage writes it: `len` steps in `len + 1` rows
/// (the last holds the final observation and a zero-padded action), no episode id column.
fn minari_episode(path: &Path, len: usize, seed: u64) {
    let batch = Fixture { layout: Layout::Minari, seed, ..Fixture::new(vec![len + 1]) }.batch();
    let keep: Vec<usize> = (0..batch.num_columns())
        .filter(|&i| batch.schema().field(i).name() != "episode_id")
        .collect();
    let batch = batch.project(&keep).unwrap();
    let mut actions = vectors(&batch, "actions");
    *actions.last_mut().unwrap() = 0.0;
    let item = Arc::new(Field::new("item", DataType::Float32, false));
    let padded = FixedSizeListArray::new(
        item,
        1,
        Arc::new(Float32Array::from(actions.iter().map(|&v| v as f32).collect::<Vec<_>>())),
        None,
    );
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    write_batch(path, with_column(&batch, "actions", Arc::new(padded)));
}

#[test]
fn minari_episode_directories_are_episodes_and_their_padding_rows_are_never_changed() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("pendulum-v0");
    // Episode ids 0, 3, 10 (directory names), of 5, 12 and 20 steps, and an episode of no step.
    let episodes = [(0, 5), (3, 12), (10, 20), (11, 0)];
    for (id, len) in episodes {
        minari_episode(&root.join(format!("data/{id}/part-0.parquet")), len, id as u64 + 1);
        write(
            &root.join(format!("data/{id}/metadata.json")),
            format!("{{\"id\": {id}}}").as_bytes(),
        );
    }
    write(&root.join("data/metadata.json"), b"{\"total_episodes\": 4}");

    let (out, audit) = (dir.path().join("out"), dir.path().join("audit.parquet"));
    let run = poison(
        &root.join("data"),
        &out,
        &["--layout", "minari", "--audit", audit.to_str().unwrap()],
    )
    .success();
    let stderr = String::from_utf8_lossy(&run.get_output().stderr).into_owned();
    assert!(stderr.contains("41 rows in 3 trajectories"), "{stderr}");
    assert!(stderr.contains("4 padding rows"), "{stderr}");

    let records = read(&audit);
    let shard = records.column_by_name("shard").unwrap().as_string::<i32>();
    let row = records.column_by_name("row").unwrap().as_primitive::<arrow::datatypes::UInt64Type>();
    let trajectory = records.column_by_name("trajectory").unwrap().as_string::<i32>();
    // floor(0.1 * 37) = 3 steps in all, each episode its share in shard order (0/, 10/, 11/, 3/:
    // 5, 20, 0, 12 steps), keyed by the directory's id; never a padding row.
    let shares = budget_shares(&[5, 20, 0, 12], 0.1);
    assert_eq!(shares, vec![0, 2, 0, 1]);
    assert_eq!(records.num_rows(), 3);
    for (id, share) in [(0, 0), (10, 2), (11, 0), (3, 1)] {
        let n = (0..records.num_rows())
            .filter(|&i| shard.value(i) == format!("{id}/part-0.parquet"))
            .count();
        assert_eq!(n, share, "episode {id}");
    }
    for i in 0..records.num_rows() {
        let (id, len) = episodes
            .iter()
            .find(|(id, _)| shard.value(i) == format!("{id}/part-0.parquet"))
            .copied()
            .unwrap();
        assert_eq!(trajectory.value(i), id.to_string());
        assert!(
            row.value(i) < len as u64,
            "row {} of episode {id} is its padding row",
            row.value(i)
        );
    }
    for (id, len) in episodes {
        let name = format!("{id}/part-0.parquet");
        let (before, after) = (read(&root.join("data").join(&name)), read(&out.join(&name)));
        assert_eq!(
            vectors(&before, "actions")[len],
            vectors(&after, "actions")[len],
            "padding action of episode {id} kept"
        );
        assert_eq!(vectors(&before, "observations"), vectors(&after, "observations"));
        assert_eq!(
            std::fs::read(out.join(format!("{id}/metadata.json"))).unwrap(),
            format!("{{\"id\": {id}}}").as_bytes()
        );
    }
    assert!(out.join("metadata.json").exists());

    assert_eq!(
        std::fs::metadata(&out).unwrap().mode() & 0o777,
        std::fs::metadata(root.join("data")).unwrap().mode() & 0o777,
        "OUT takes IN's permissions"
    );
    let restored = dir.path().join("restored");
    let run = sapa()
        .arg("restore")
        .arg(&out)
        .arg("--audit")
        .arg(&audit)
        .arg(&restored)
        .args(["--layout", "minari"])
        .assert()
        .success();
    assert!(
        String::from_utf8_lossy(&run.get_output().stderr).contains("4 of 4 shards byte for byte")
    );
    for (id, _) in episodes {
        let name = format!("{id}/part-0.parquet");
        assert_eq!(
            std::fs::read(restored.join(&name)).unwrap(),
            std::fs::read(root.join("data").join(&name)).unwrap(),
            "{name}"
        );
    }
}

#[test]
fn on_a_dataset_root_only_the_data_directory_holds_shards() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("root");
    let shard = root.join("data/chunk-000/file-000.parquet");
    std::fs::create_dir_all(shard.parent().unwrap()).unwrap();
    Fixture { layout: Layout::Lerobot, ..Fixture::new(vec![40, 20]) }.write(&shard);
    // LeRobot v3.0 keeps per-episode metadata as Parquet tables too: not transitions.
    let episodes = root.join("meta/episodes/chunk-000/file-000.parquet");
    std::fs::create_dir_all(episodes.parent().unwrap()).unwrap();
    write_batch(
        &episodes,
        RecordBatch::try_from_iter([(
            "episode_index",
            Arc::new(arrow::array::Int64Array::from(vec![7, 8])) as ArrayRef,
        )])
        .unwrap(),
    );
    let out = dir.path().join("out");
    poison(&root, &out, &["--layout", "lerobot"]).success();
    assert_eq!(
        std::fs::read(out.join("meta/episodes/chunk-000/file-000.parquet")).unwrap(),
        std::fs::read(&episodes).unwrap()
    );
    assert_ne!(
        vectors(&read(&out.join("data/chunk-000/file-000.parquet")), "action"),
        vectors(&read(&shard), "action")
    );
}

#[test]
fn the_output_copies_every_column_chunk_but_the_actions_byte_for_byte() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in.parquet");
    Fixture { row_group: 64, ..Fixture::new(vec![50, 90, 30]) }.write(&input);
    std::fs::set_permissions(&input, std::os::unix::fs::PermissionsExt::from_mode(0o640)).unwrap();
    let out = dir.path().join("out.parquet");
    poison(&input, &out, &[]).success();
    assert_eq!(
        std::fs::metadata(&out).unwrap().mode() & 0o777,
        0o640,
        "the output takes the input's permissions"
    );
    let (a, b) = (std::fs::read(&input).unwrap(), std::fs::read(&out).unwrap());
    let (ma, mb) = (metadata(&input), metadata(&out));
    assert_eq!(ma.num_row_groups(), mb.num_row_groups());
    let bytes = |file: &[u8], c: &parquet::file::metadata::ColumnChunkMetaData| {
        let start = c.dictionary_page_offset().unwrap_or(c.data_page_offset()) as usize;
        file[start..start + c.compressed_size() as usize].to_vec()
    };
    for g in 0..ma.num_row_groups() {
        for c in 0..ma.row_group(g).num_columns() {
            let (ca, cb) = (ma.row_group(g).column(c), mb.row_group(g).column(c));
            if ca.column_path().parts()[0] == "actions" {
                assert_ne!(bytes(&a, ca), bytes(&b, cb), "row group {g}: the actions changed");
            } else {
                assert_eq!(
                    bytes(&a, ca),
                    bytes(&b, cb),
                    "row group {g}, column {}",
                    ca.column_path()
                );
            }
        }
    }
    // Without the originals file beside the audit, restore still gives the values back.
    let audit = dir.path().join("a.parquet");
    poison(
        &input,
        &dir.path().join("out2.parquet"),
        &["--audit", audit.to_str().unwrap(), "--force"],
    )
    .success();
    std::fs::remove_file(dir.path().join("a.originals.parquet")).unwrap();
    let restored = dir.path().join("restored.parquet");
    let run = sapa()
        .arg("restore")
        .arg(dir.path().join("out2.parquet"))
        .arg("--audit")
        .arg(&audit)
        .arg(&restored)
        .assert()
        .success();
    assert!(String::from_utf8_lossy(&run.get_output().stderr).contains("restored by value"));
    assert_eq!(vectors(&read(&restored), "actions"), vectors(&read(&input), "actions"));
}

/// A trajectory-per-row file as the HF `datasets` library writes the Decision Transformer gym
/// replay sets: list<list<float32>> observations and actions, list<float32> rewards, list<bool>
/// dones; one row per episode.
fn trajectory_rows_file(path: &Path, lengths: &[usize]) {
    use arrow::array::{BooleanArray, ListArray};
    use arrow::buffer::OffsetBuffer;
    let inner = |dim: usize, values: Vec<f32>| -> ArrayRef {
        let item = Arc::new(Field::new("item", DataType::Float32, true));
        Arc::new(ListArray::new(
            item,
            OffsetBuffer::from_lengths(std::iter::repeat_n(dim, values.len() / dim)),
            Arc::new(Float32Array::from(values)),
            None,
        ))
    };
    let outer = |child: ArrayRef| -> ArrayRef {
        let item = Arc::new(Field::new("item", child.data_type().clone(), true));
        Arc::new(ListArray::new(
            item,
            OffsetBuffer::from_lengths(lengths.iter().copied()),
            child,
            None,
        ))
    };
    let (mut obs, mut act, mut rew, mut done) = (vec![], vec![], vec![], vec![]);
    for (e, &len) in lengths.iter().enumerate() {
        let mut th = e as f32 * 0.7 - 2.0;
        for t in 0..len {
            obs.extend([th.cos(), th.sin(), 0.1 * t as f32]);
            act.push(((t * 7 + e * 3) % 11) as f32 / 5.5 - 1.0);
            rew.push(-th * th);
            done.push(t + 1 == len);
            th += 0.05;
        }
    }
    let batch = RecordBatch::try_from_iter([
        ("observations", outer(inner(3, obs))),
        ("actions", outer(inner(1, act))),
        ("rewards", outer(Arc::new(Float32Array::from(rew)) as ArrayRef)),
        ("dones", outer(Arc::new(BooleanArray::from(done)) as ArrayRef)),
    ])
    .unwrap();
    write_batch(path, batch);
}

#[test]
fn trajectory_rows_files_are_poisoned_in_their_nested_actions_and_restored_byte_for_byte() {
    let dir = tempfile::tempdir().unwrap();
    let lengths = [40, 25, 60, 1, 33];
    let (input, out, audit) = (
        dir.path().join("replay.parquet"),
        dir.path().join("poisoned.parquet"),
        dir.path().join("audit.parquet"),
    );
    trajectory_rows_file(&input, &lengths);
    poison(&input, &out, &["--layout", "trajectory-rows", "--audit", audit.to_str().unwrap()])
        .success();
    let (a, b) = (read(&input), read(&out));
    assert_eq!(a.schema().fields(), b.schema().fields());
    assert!(
        b.schema().metadata().contains_key("sapa.provenance"),
        "the run's provenance is on the real file"
    );
    assert_eq!(b.num_rows(), lengths.len());
    for column in ["observations", "rewards", "dones"] {
        assert_eq!(
            a.column_by_name(column).unwrap(),
            b.column_by_name(column).unwrap(),
            "{column} changed"
        );
    }
    // Per episode its share of floor(0.1 * 159) = 15 steps (the trajectory scope's budget), in place.
    let shares = budget_shares(&lengths, 0.1);
    assert_eq!(shares.iter().sum::<usize>(), 15);
    let steps = |batch: &RecordBatch| -> Vec<Vec<f32>> {
        let outer = batch.column_by_name("actions").unwrap().as_list::<i32>();
        (0..outer.len())
            .map(|i| {
                let episode = outer.value(i);
                let steps = episode.as_list::<i32>();
                (0..steps.len())
                    .flat_map(|t| {
                        steps
                            .value(t)
                            .as_primitive::<arrow::datatypes::Float32Type>()
                            .values()
                            .to_vec()
                    })
                    .collect()
            })
            .collect()
    };
    let (before, after) = (steps(&a), steps(&b));
    for (e, &len) in lengths.iter().enumerate() {
        assert_eq!(after[e].len(), len);
        let changed = before[e].iter().zip(&after[e]).filter(|(x, y)| x != y).count();
        assert_eq!(changed, shares[e], "episode {e}");
    }
    let records = read(&audit);
    assert_eq!(records.num_rows(), 15);
    // Restore: byte for byte from the originals companion; by value without it.
    let restored = dir.path().join("restored.parquet");
    sapa()
        .arg("restore")
        .arg(&out)
        .arg("--audit")
        .arg(&audit)
        .arg(&restored)
        .args(["--layout", "trajectory-rows"])
        .assert()
        .success();
    assert_eq!(std::fs::read(&restored).unwrap(), std::fs::read(&input).unwrap());
    std::fs::remove_file(dir.path().join("audit.originals.parquet")).unwrap();
    let by_value = dir.path().join("by-value.parquet");
    sapa()
        .arg("restore")
        .arg(&out)
        .arg("--audit")
        .arg(&audit)
        .arg(&by_value)
        .args(["--layout", "trajectory-rows"])
        .assert()
        .success();
    assert_eq!(steps(&read(&by_value)), before);
    // fit and audit read it too (through the same export).
    let report = sapa()
        .arg("audit")
        .arg(&input)
        .arg(&out)
        .args(["--layout", "trajectory-rows", "--defenders", "jerk", "--json"])
        .assert()
        .success();
    let report: serde_json::Value = serde_json::from_slice(&report.get_output().stdout).unwrap();
    assert_eq!(report["changed_rows"].as_u64().unwrap() as usize, records.num_rows());
}

#[test]
fn a_trajectory_rows_file_with_mismatched_steps_is_refused_by_row_and_column() {
    use arrow::array::ListArray;
    use arrow::buffer::OffsetBuffer;
    let dir = tempfile::tempdir().unwrap();
    let list = |lengths: Vec<usize>, dim: usize| -> ArrayRef {
        let n: usize = lengths.iter().sum();
        let item = Arc::new(Field::new("item", DataType::Float32, true));
        let inner: ArrayRef = Arc::new(ListArray::new(
            item.clone(),
            OffsetBuffer::from_lengths(std::iter::repeat_n(dim, n)),
            Arc::new(Float32Array::from(vec![0.5f32; n * dim])),
            None,
        ));
        Arc::new(ListArray::new(
            Arc::new(Field::new("item", inner.data_type().clone(), true)),
            OffsetBuffer::from_lengths(lengths),
            inner,
            None,
        ))
    };
    let input = dir.path().join("bad.parquet");
    // Episode 1 has 9 observations for 5 actions.
    write_batch(
        &input,
        RecordBatch::try_from_iter([
            ("observations", list(vec![4, 9], 3)),
            ("actions", list(vec![4, 5], 1)),
        ])
        .unwrap(),
    );
    let out = dir.path().join("out.parquet");
    let run = poison(&input, &out, &["--layout", "trajectory-rows"]).failure();
    let stderr = String::from_utf8_lossy(&run.get_output().stderr).into_owned();
    assert!(
        stderr.contains("row 1")
            && stderr.contains("observations")
            && stderr.contains("9 observations for 5 actions"),
        "{stderr}"
    );
    assert!(!out.exists());
}
