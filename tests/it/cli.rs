//! The command line by the ecosystem's conventions: `-h` fits a screen, `--help` teaches and
//! lists the exit codes, `--json` prints a summary that agrees with what the outputs record, and
//! `-q` prints nothing on success.

use crate::common::*;

fn stdout_json(output: &std::process::Output) -> serde_json::Value {
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let text = String::from_utf8(output.stdout.clone()).unwrap();
    assert_eq!(text.lines().count(), 1, "one JSON object on one line: {text}");
    serde_json::from_str(&text).unwrap()
}

#[test]
fn short_help_fits_a_screen_and_long_help_teaches() {
    let short = sapa().arg("-h").output().unwrap();
    let short = String::from_utf8(short.stdout).unwrap();
    assert!(short.lines().count() <= 50, "-h is {} lines:\n{short}", short.lines().count());
    for heading in ["Attack:", "Rewrite:", "Input and columns:", "Output:", "Performance:"] {
        assert!(short.contains(heading), "-h groups the flags under '{heading}':\n{short}");
    }
    let long = String::from_utf8(sapa().arg("--help").output().unwrap().stdout).unwrap();
    assert!(long.lines().count() > 2 * short.lines().count(), "--help says more than -h");
    assert!(
        long.contains("Exit status:") && long.contains("130") && long.contains("143"),
        "--help lists the exit codes"
    );
    assert!(long.contains("--z-max"), "--help lists the flags -h leaves out");
}

#[test]
fn json_summary_agrees_with_the_outputs_provenance() {
    let dir = tempfile::tempdir().unwrap();
    let (out, audit) = (dir.path().join("out.parquet"), dir.path().join("audit.parquet"));
    let output = sapa()
        .arg(example_data())
        .arg(&out)
        .args(["--seed", "5", "--json", "--audit"])
        .arg(&audit)
        .output()
        .unwrap();
    let summary = stdout_json(&output);
    assert!(
        output.stderr.is_empty(),
        "--json prints no progress or summary lines: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    let recorded = provenance_of(&out);
    for (key, value) in recorded.as_object().unwrap() {
        if key != "counts" && key != "shard" {
            assert_eq!(&summary[key], value, "summary's {key} is the provenance's");
        }
    }
    for key in ["rows", "trajectories", "rewritten", "shards"] {
        assert_eq!(summary[key], recorded["counts"][key], "summary's {key} is the counts'");
    }
    assert_eq!(summary["rewritten"], 4000);
    assert_eq!(summary["output"], out.display().to_string());
    assert_eq!(summary["audit"], audit.display().to_string());
    assert!(summary["seconds"].as_f64().unwrap() > 0.0);
    assert!(summary["scorer_after"].as_f64().unwrap() < summary["scorer_before"].as_f64().unwrap());

    // restore and defend say what they did the same way
    let restored = dir.path().join("restored.parquet");
    let r = stdout_json(
        &sapa()
            .arg("restore")
            .arg(&out)
            .arg("--audit")
            .arg(&audit)
            .arg(&restored)
            .arg("--json")
            .output()
            .unwrap(),
    );
    assert_eq!(
        (r["command"].as_str(), r["actions"].as_u64(), r["exact_shards"].as_u64()),
        (Some("restore"), Some(4000), Some(1))
    );
    let defended = dir.path().join("defended.parquet");
    let args = ["--detector", "density", "--drop", "0.05", "--model-steps", "50", "--json"];
    let d =
        stdout_json(&sapa().arg("defend").arg(&out).arg(&defended).args(args).output().unwrap());
    assert_eq!(
        (d["command"].as_str(), d["rows"].as_u64(), d["dropped"].as_u64()),
        (Some("defend"), Some(40000), Some(2000))
    );
    assert_eq!(read(&defended).num_rows(), 38000);
}

#[test]
fn fit_json_names_the_bundle_it_wrote() {
    let dir = tempfile::tempdir().unwrap();
    let bundle = dir.path().join("m");
    let args = ["--scorer-steps", "20", "--cvae-steps", "20", "--critic", "none", "--json"];
    let f =
        stdout_json(&fit(&example_data(), &example_expert(), &bundle).args(args).output().unwrap());
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(bundle.join("bundle.json")).unwrap())
            .unwrap();
    assert_eq!(f["bundle_digest"], manifest["digest"]);
    assert_eq!(f["command"], "fit");
}

#[test]
fn quiet_prints_nothing_on_success_and_still_the_error_on_failure() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.parquet");
    let ok = sapa().arg(example_data()).arg(&out).arg("-q").output().unwrap();
    assert!(
        ok.status.success() && ok.stdout.is_empty() && ok.stderr.is_empty(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    let refused = sapa().arg(example_data()).arg(&out).arg("-q").output().unwrap();
    assert_eq!(refused.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&refused.stderr).contains("already exists"),
        "the error is printed under -q"
    );
}

#[test]
#[cfg(feature = "sql")]
fn sql_output_into_a_closed_pipe_ends_quietly() {
    use std::io::Read;
    // 40,000 rows as a table: far more than a pipe holds, so the reader's close hits a write.
    let query = format!("SELECT * FROM '{}'", example_data().display());
    let mut child = std::process::Command::new(assert_cmd::cargo::cargo_bin("sapa-filter"))
        .args(["sql", &query])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut first = [0u8; 64];
    child.stdout.take().unwrap().read_exact(&mut first).unwrap(); // then dropped: the pipe closes
    let mut stderr = String::new();
    child.stderr.take().unwrap().read_to_string(&mut stderr).unwrap();
    let status = child.wait().unwrap();
    assert!(status.success(), "exit {status}: {stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
}
