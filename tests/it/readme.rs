//! The README's quick start, run as written: its three commands poison, audit and restore the
//! example, and the restored file is the input byte for byte. So the README cannot rot.

use std::path::Path;

use crate::common::*;

/// The shell commands of the README's "Quick start" block, continuation lines joined.
fn quick_start_commands(readme: &str) -> Vec<Vec<String>> {
    let section = readme.split("## Quick start").nth(1).expect("a Quick start section");
    let block =
        section.split("```sh\n").nth(1).and_then(|b| b.split("```").next()).expect("a sh block");
    block
        .replace("\\\n", " ")
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| l.split_whitespace().map(str::to_string).collect())
        .collect()
}

#[test]
fn the_readme_quick_start_runs_as_written() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let readme = std::fs::read_to_string(root.join("README.md")).unwrap();
    assert!(readme.lines().count() <= 160, "the README is for users: at most 160 lines");
    let commands = quick_start_commands(&readme);
    assert_eq!(commands.len(), 3, "poison, audit, restore: {commands:?}");
    let dir = tempfile::tempdir().unwrap();
    let scratch = format!("{}/", dir.path().display());
    for words in &commands {
        assert_eq!(words[0], "sapa-filter", "{words:?}");
        let args: Vec<String> = words[1..].iter().map(|w| w.replace("/tmp/", &scratch)).collect();
        let out = sapa().current_dir(root).args(&args).output().unwrap();
        assert!(
            out.status.success(),
            "{words:?} failed:\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let input = std::fs::read(root.join("examples/data/pendulum-medium-expert.parquet")).unwrap();
    assert_eq!(
        std::fs::read(dir.path().join("restored.parquet")).unwrap(),
        input,
        "restore gives the input back"
    );
}
