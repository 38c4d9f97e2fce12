//! Dataset directories as their producers lay them out: shards beside metadata and media.

mod common;

use std::os::unix::fs::MetadataExt;
use std::path::Path;

use common::*;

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
        Fixture { layout: Layout::Lerobot, seed: i as u64 + 1, ..Fixture::new(lengths) }.write(&shard);
    }
    let carried = [("meta/info.json", b"{\"codebase_version\": \"v3.0\"}".as_slice()), ("meta/episodes/chunk-000/stats.json", b"{}"), ("videos/ep0.mp4", &[0u8, 1, 2, 255]), ("README", b"a dataset")];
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
        let (a, b) = (std::fs::metadata(input.join(name)).unwrap(), std::fs::metadata(out.join(name)).unwrap());
        assert_ne!((a.dev(), a.ino()), (b.dev(), b.ino()), "{name} is a copy, not a link: editing OUT never changes IN");
    }
    assert!(!out.join("_SUCCESS").exists() && !out.join("data/.partial.tmp").exists());
    assert!(out.join("data/chunk-000/file-001.parquet").exists());

    let restored = dir.path().join("restored");
    sapa().arg("restore").arg(&out).arg("--audit").arg(&audit).arg(&restored).args(["--layout", "lerobot"]).assert().success();
    for (name, bytes) in carried {
        assert_eq!(std::fs::read(restored.join(name)).unwrap(), bytes, "{name} kept by restore");
    }
    for i in 0..2 {
        let shard = format!("data/chunk-000/file-00{i}.parquet");
        assert_eq!(vectors(&read(&restored.join(&shard)), "action"), vectors(&read(&input.join(&shard)), "action"), "{shard} restored");
    }
}
