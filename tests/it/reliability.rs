//! Awkward and hostile inputs: encodings real producers write, damaged files, interruptions.

use crate::common::*;
use arrow::datatypes::DataType;

#[test]
fn dictionary_encoded_and_large_string_ids_key_trajectories_as_their_plain_copy() {
    let dir = tempfile::tempdir().unwrap();
    let out = |name: &str| dir.path().join(name);
    // Minari-style fixtures have string ids ("ep-7", ...), D4RL-style ones int64 ids.
    for (layout, values) in [(Layout::Minari, DataType::Utf8), (Layout::D4rl, DataType::Int64)] {
        let batch = Fixture { layout, ..Fixture::new(vec![30, 55, 12, 80, 41]) }.batch();
        let plain = out("plain.parquet");
        write_batch(&plain, batch.clone());
        let layout_flag = if layout == Layout::Minari { "minari" } else { "d4rl" };
        poison(
            &plain,
            &out("plain-out.parquet"),
            &["--seed", "5", "--layout", layout_flag, "--force"],
        )
        .success();
        let expected = vectors(&read(&out("plain-out.parquet")), "actions");
        assert_ne!(expected, vectors(&batch, "actions"), "the plain copy was poisoned");
        let mut encodings: Vec<DataType> =
            [DataType::Int8, DataType::Int32, DataType::UInt16, DataType::Int64]
                .into_iter()
                .map(|key| DataType::Dictionary(Box::new(key), Box::new(values.clone())))
                .collect();
        if values == DataType::Utf8 {
            encodings.extend([DataType::LargeUtf8, DataType::Utf8View]);
        }
        for encoding in encodings {
            let ids = arrow::compute::cast(batch.column_by_name("episode_id").unwrap(), &encoding)
                .unwrap();
            let encoded = out("encoded.parquet");
            write_batch(&encoded, with_column(&batch, "episode_id", ids));
            assert_eq!(
                read(&encoded).column_by_name("episode_id").unwrap().data_type(),
                &encoding,
                "the file keeps the encoding"
            );
            poison(
                &encoded,
                &out("encoded-out.parquet"),
                &["--seed", "5", "--layout", layout_flag, "--force"],
            )
            .success();
            let poisoned = read(&out("encoded-out.parquet"));
            assert_eq!(
                vectors(&poisoned, "actions"),
                expected,
                "{encoding} ids poison as the plain {values} ids do"
            );
            assert_eq!(
                poisoned.column_by_name("episode_id").unwrap().data_type(),
                &encoding,
                "the id column is written back as it was"
            );
        }
    }
}

/// Entries of `dir` that are temporaries of a run (`.sapa-...`).
fn temporaries(dir: &std::path::Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(".sapa"))
        .collect()
}

/// A process id that is no longer running (a child that has exited and been waited for).
fn dead_pid() -> u32 {
    let mut child = std::process::Command::new("true").spawn().unwrap();
    let pid = child.id();
    child.wait().unwrap();
    pid
}

#[test]
fn a_later_run_removes_what_dead_runs_left_and_puts_back_a_file_moved_aside() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in.parquet");
    Fixture::new(vec![40, 60]).write(&input);
    let dead = dead_pid();
    let live = std::process::id();
    std::fs::write(dir.path().join(format!(".sapa-{dead}-abc123.tmp")), b"partial").unwrap();
    std::fs::create_dir(dir.path().join(format!(".sapa-staging-{dead}-xyz789"))).unwrap();
    std::fs::write(
        dir.path().join(format!(".sapa-staging-{dead}-xyz789/part.parquet")),
        b"partial",
    )
    .unwrap();
    // A dead run moved old.parquet aside and died before renaming its own output into place.
    std::fs::write(dir.path().join(format!(".sapa-old-{dead}-old.parquet")), b"the only copy")
        .unwrap();
    // A live run's temporaries (this test process stands in for it) are never touched.
    let live_temp = format!(".sapa-{live}-live01.tmp");
    std::fs::write(dir.path().join(&live_temp), b"in progress").unwrap();
    poison(&input, &dir.path().join("out.parquet"), &[]).success();
    assert_eq!(
        std::fs::read(dir.path().join("old.parquet")).unwrap(),
        b"the only copy",
        "the moved-aside file is back"
    );
    assert_eq!(temporaries(dir.path()), vec![live_temp], "only the live run's temporary is left");
}

#[test]
fn interrupted_runs_never_leave_a_partial_output_and_the_next_run_cleans_up() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in.parquet");
    // Long enough that a signal within the first ~0.7 s lands mid-run on a fast machine.
    Fixture::new(vec![1000; 400]).write(&input);
    let rows = read(&input).num_rows();
    let out = dir.path().join("out.parquet");
    let binary = assert_cmd::cargo::cargo_bin("sapa-filter");
    let mut state = 0x2545_f491_4f6c_dd1du64;
    for (i, signal) in ["TERM", "INT", "HUP", "KILL"].iter().cycle().take(80).enumerate() {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        let delay = std::time::Duration::from_millis(100 + state % 600);
        let child = std::process::Command::new(&binary)
            .arg(&input)
            .arg(&out)
            .arg("--models")
            .arg(shipped_bundle())
            .args(["--batch-size", "8192", "--force"])
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        std::thread::sleep(delay);
        std::process::Command::new("kill")
            .args(["-s", signal, &child.id().to_string()])
            .status()
            .unwrap();
        let finished = child.wait_with_output().unwrap();
        let stderr = String::from_utf8_lossy(&finished.stderr);
        if out.exists() {
            assert_eq!(
                read(&out).num_rows(),
                rows,
                "run {i} ({signal}): OUT is whole whenever it exists"
            );
        }
        if finished.status.success() {
            continue; // the run finished before the signal
        }
        if *signal == "KILL" {
            use std::os::unix::process::ExitStatusExt;
            assert_eq!(finished.status.signal(), Some(9), "run {i}: {stderr}");
        } else {
            let code = match *signal {
                "HUP" => 129,
                "INT" => 130,
                _ => 143,
            };
            assert_eq!(
                finished.status.code(),
                Some(code),
                "run {i} ({signal}): exit status; stderr: {stderr}"
            );
            assert!(
                stderr.contains("interrupted by SIG") && stderr.contains("nothing written to"),
                "run {i}: {stderr}"
            );
            assert!(
                temporaries(dir.path()).is_empty(),
                "run {i} ({signal}) left {:?}",
                temporaries(dir.path())
            );
        }
        std::fs::remove_file(&out).ok();
    }
    poison(&input, &out, &["--force"]).success();
    assert_eq!(read(&out).num_rows(), rows);
    assert!(
        temporaries(dir.path()).is_empty(),
        "after a complete run nothing is left: {:?}",
        temporaries(dir.path())
    );
}

/// Reads `path` the way the filter does (checks, batches, vectors, trajectories).
fn read_like_the_filter(path: &std::path::Path) -> sapa_filter::Result<u64> {
    let roles = sapa_filter::io::layout::LayoutPreset::D4rl.roles();
    let (mut reader, segmenter) = sapa_filter::io::decode::open_checked(path, &roles, 64)?;
    let mut decoder = sapa_filter::io::decode::BatchDecoder {
        path,
        roles: &roles,
        obs_dim: 3,
        act_dim: 1,
        segmenter,
    };
    let mut rows = 0;
    while let Some((batch, first_row)) = reader.next_batch()? {
        rows += decoder.decode(batch, first_row)?.batch.num_rows() as u64;
    }
    Ok(rows)
}

/// Mutates `bytes` (a valid Parquet file) `cases` times, reading each mutant like the filter:
/// it is read or refused with an error that names the file, never a panic, never a hang.
/// Returns how many were read and how many refused.
fn fuzz_one_seed(
    dir: &std::path::Path,
    name: &str,
    bytes: &[u8],
    cases: usize,
    mut state: u64,
) -> (usize, usize) {
    let mut next = move |bound: usize| {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state % bound as u64) as usize
    };
    let footer = bytes.len()
        - 8
        - u32::from_le_bytes(bytes[bytes.len() - 8..bytes.len() - 4].try_into().unwrap()) as usize;
    let (mut read, mut refused) = (0, 0);
    for case in 0..cases {
        let mut data = bytes.to_vec();
        match case % 4 {
            // A few random bytes anywhere.
            0 => (0..1 + next(8)).for_each(|_| {
                let at = next(data.len());
                data[at] = next(256) as u8
            }),
            // A byte of the footer (sizes, offsets, row counts, types).
            1 => {
                let at = footer + next(bytes.len() - 8 - footer);
                data[at] = next(256) as u8;
            }
            // An absurd 32-bit number written over the footer.
            2 => {
                let at = footer + next(bytes.len() - 12 - footer);
                data[at..at + 4].copy_from_slice(&[0xff, 0xff, 0xff, 0x7f]);
            }
            // Cut short.
            _ => data.truncate(next(data.len())),
        }
        let path = dir.join(format!("{name}-case-{case}.parquet"));
        std::fs::write(&path, &data).unwrap();
        let outcome = std::panic::catch_unwind(|| read_like_the_filter(&path));
        match outcome {
            Err(_) => panic!("{name}, case {case}: reading panicked"),
            Ok(Ok(_)) => read += 1,
            Ok(Err(e)) => {
                refused += 1;
                assert!(
                    e.to_string().contains(&format!("{name}-case-{case}.parquet")),
                    "{name}, case {case}: the error names the file: {e}"
                );
            }
        }
        std::fs::remove_file(&path).unwrap();
    }
    (read, refused)
}

/// A bounded fuzz test: every mutation of a small valid file is either read or refused with an
/// error that names the file; never a panic, never a hang. The seeds: a file of the parquet
/// crate's, and the files of every writer's settings in tests/data/writers/ (pyarrow's pages,
/// codecs, encodings, indexes and empty row groups, polars', DuckDB's), which
/// tests/producers/make_writer_seeds.py writes.
#[test]
fn mutated_parquet_files_are_read_or_refused_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let clean = dir.path().join("clean.parquet");
    Fixture { row_group: 16, ..Fixture::new(vec![20, 35, 9]) }.write(&clean);
    assert_eq!(read_like_the_filter(&clean).unwrap(), 64);
    let (read, refused) = fuzz_one_seed(
        dir.path(),
        "parquet-rs",
        &std::fs::read(&clean).unwrap(),
        400,
        0x9e37_79b9_7f4a_7c15,
    );
    assert!(refused > 100, "most mutations are refused ({read} read, {refused} refused)");

    let seeds = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/writers");
    let mut names: Vec<_> = std::fs::read_dir(&seeds).unwrap().map(|e| e.unwrap().path()).collect();
    names.sort();
    assert!(names.len() >= 20, "the writer seeds are in {}", seeds.display());
    let (mut read, mut refused) = (0, 0);
    for (i, seed) in names.iter().enumerate() {
        let name = seed.file_stem().unwrap().to_string_lossy().into_owned();
        assert_eq!(
            read_like_the_filter(seed).unwrap(),
            64,
            "{name} reads whole before it is damaged"
        );
        let (r, f) = fuzz_one_seed(
            dir.path(),
            &name,
            &std::fs::read(seed).unwrap(),
            48,
            0x2545_f491_4f6c_dd1d ^ i as u64,
        );
        read += r;
        refused += f;
    }
    assert!(
        refused > read,
        "most mutations of the writer seeds are refused ({read} read, {refused} refused)"
    );
}

/// A file the fuzzing of the writer matrix found (a snappy file with a damaged dictionary page):
/// the parquet crate panics on it, the filter refuses it as damaged, naming the file, without
/// printing a panic or leaving anything at OUT.
#[test]
fn a_damaged_dictionary_page_is_refused_without_a_panic() {
    let dir = tempfile::tempdir().unwrap();
    let input = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/damaged/dictionary-decoder.parquet");
    let out = dir.path().join("out.parquet");
    let assert = sapa().arg(&input).arg(&out).assert().code(2);
    let stderr = String::from_utf8_lossy(&assert.get_output().stderr).into_owned();
    assert!(
        stderr.contains("dictionary-decoder.parquet") && stderr.contains("damaged file?"),
        "{stderr}"
    );
    assert!(
        !stderr.contains("panicked") && !stderr.contains("backtrace"),
        "no panic is printed: {stderr}"
    );
    assert!(!out.exists() && temporaries(dir.path()).is_empty());
}

/// Runs the filter with `models`, expecting a refusal whose message contains `message`, exit
/// code 2, no panic and nothing at OUT.
fn assert_refused_with(
    input: &std::path::Path,
    out: &std::path::Path,
    models: &std::path::Path,
    message: &str,
) {
    let assert = sapa().arg(input).arg(out).arg("--models").arg(models).assert().code(2);
    let stderr = String::from_utf8_lossy(&assert.get_output().stderr).into_owned();
    assert!(
        stderr.contains(message) && !stderr.contains("panicked"),
        "expected '{message}': {stderr}"
    );
    assert!(!out.exists(), "nothing at OUT for '{message}'");
    assert!(temporaries(out.parent().unwrap()).is_empty(), "no temporaries for '{message}'");
}

/// Edits a bundle's bundle.json, then makes its digests match its files again (so that the
/// check under test, not the digest check, is the one that speaks).
fn edit_bundle(bundle: &std::path::Path, edit: impl Fn(&mut serde_json::Value)) {
    let path = bundle.join("bundle.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    for file in ["scorer.onnx", "generator.onnx"] {
        v["files"][file] = sapa_filter::bundle::sha256_file(&bundle.join(file)).unwrap().into();
    }
    let files: std::collections::BTreeMap<String, String> =
        serde_json::from_value(v["files"].clone()).unwrap();
    v["digest"] = sapa_filter::bundle::bundle_digest(&files).into();
    edit(&mut v);
    std::fs::write(&path, serde_json::to_string_pretty(&v).unwrap()).unwrap();
}

#[test]
fn hostile_models_bundles_and_columns_are_refused_with_a_clear_message() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in.parquet");
    Fixture::new(vec![40, 60]).write(&input);
    let out = dir.path().join("out.parquet");
    let bundle = |name: &str| {
        let b = dir.path().join(name);
        copy_bundle(&b);
        b
    };

    // A truncated ONNX model (its digest updated, as a careless copy would not).
    let truncated = bundle("truncated");
    let bytes = std::fs::read(truncated.join("scorer.onnx")).unwrap();
    std::fs::write(truncated.join("scorer.onnx"), &bytes[..bytes.len() / 3]).unwrap();
    edit_bundle(&truncated, |_| {});
    assert_refused_with(&input, &out, &truncated, "scorer.onnx cannot be loaded by ONNX Runtime");

    // bundle.json without a field, and with statistics that are not numbers (JSON writes NaN as null).
    let missing = bundle("missing");
    edit_bundle(&missing, |v| {
        v.as_object_mut().unwrap().remove("score_process");
    });
    assert_refused_with(&input, &out, &missing, "bundle.json");
    let nan = bundle("nan");
    edit_bundle(&nan, |v| v["score_process"]["mean"] = serde_json::Value::Null);
    assert_refused_with(&input, &out, &nan, "bundle.json");

    // Observations nested one level too deep, and a column of the right name and the wrong type.
    let base = read(&input);
    let obs = base.column_by_name("observations").unwrap().clone();
    let nested = arrow::array::ListArray::new(
        std::sync::Arc::new(arrow::datatypes::Field::new("item", obs.data_type().clone(), true)),
        arrow::buffer::OffsetBuffer::from_lengths(std::iter::repeat_n(1, obs.len())),
        obs,
        None,
    );
    let p = dir.path().join("nested.parquet");
    write_batch(&p, with_column(&base, "observations", std::sync::Arc::new(nested)));
    assert_refused_with(
        &p,
        &out,
        &shipped_bundle(),
        "nested.parquet: column 'observations' has type List(",
    );
    let p = dir.path().join("strings.parquet");
    let text = arrow::array::StringArray::from_iter_values(
        (0..base.num_rows()).map(|i| format!("obs {i}")),
    );
    write_batch(&p, with_column(&base, "observations", std::sync::Arc::new(text)));
    assert_refused_with(
        &p,
        &out,
        &shipped_bundle(),
        "strings.parquet: column 'observations' has type Utf8",
    );
}

#[test]
fn two_runs_into_one_output_at_once_one_wins_and_the_other_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in.parquet");
    Fixture::new(vec![1000; 300]).write(&input);
    let out = dir.path().join("out.parquet");
    let binary = assert_cmd::cargo::cargo_bin("sapa-filter");
    // With --force both would replace OUT in turn, were it not for the lock.
    let start = || {
        let mut cmd = std::process::Command::new(&binary);
        cmd.arg(&input).arg(&out).arg("--models").arg(shipped_bundle()).arg("--force");
        cmd.stderr(std::process::Stdio::piped()).spawn().unwrap()
    };
    let (first, second) = (start(), start());
    let results = [first.wait_with_output().unwrap(), second.wait_with_output().unwrap()];
    let winners = results.iter().filter(|r| r.status.success()).count();
    assert_eq!(winners, 1, "exactly one run wins");
    let loser = results.iter().find(|r| !r.status.success()).unwrap();
    let stderr = String::from_utf8_lossy(&loser.stderr);
    assert_eq!(loser.status.code(), Some(2));
    assert!(stderr.contains("is being written by another run"), "{stderr}");
    assert_eq!(read(&out).num_rows(), 300_000, "the output is whole");
    assert!(temporaries(dir.path()).is_empty(), "{:?}", temporaries(dir.path()));
}

#[test]
fn a_full_disk_is_a_clear_error_and_leaves_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.parquet");
    // `ulimit -f` caps the size of any file the process writes; with SIGXFSZ ignored, a write
    // past it fails with EFBIG, as on a full disk (a tmpfs would need mount rights).
    let script = format!(
        "trap '' XFSZ; ulimit -f 64; exec '{}' '{}' '{}' --models '{}'",
        assert_cmd::cargo::cargo_bin("sapa-filter").display(),
        example_data().display(),
        out.display(),
        shipped_bundle().display()
    );
    let result = std::process::Command::new("bash").args(["-c", &script]).output().unwrap();
    let stderr = String::from_utf8_lossy(&result.stderr);
    assert_eq!(result.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("File too large") && stderr.contains(dir.path().to_str().unwrap()),
        "the error names the place: {stderr}"
    );
    assert!(!out.exists());
    assert!(temporaries(dir.path()).is_empty(), "{:?}", temporaries(dir.path()));
}

/// Runs the filter into `OUT` inside a file system mounted just for it (`mount_options`, a
/// private mount namespace: nothing outside sees it); returns the filter's exit code, its stderr
/// and what the mount held afterwards, or `None` where this machine gives no mount rights.
fn run_on_a_fresh_mount(mount_options: &str) -> Option<(i32, String, String)> {
    let dir = tempfile::tempdir().unwrap();
    let mnt = dir.path().join("mnt");
    std::fs::create_dir(&mnt).unwrap();
    let script = format!(
        "mount -t tmpfs -o {mount_options} tmpfs '{mnt}' || exit 99; '{bin}' '{input}' '{mnt}/out.parquet' --models '{models}'; echo \"rc=$?\" >&3; ls -A '{mnt}' >&3",
        mnt = mnt.display(),
        bin = assert_cmd::cargo::cargo_bin("sapa-filter").display(),
        input = example_data().display(),
        models = shipped_bundle().display(),
    );
    let report = dir.path().join("report.txt");
    let wrapped = format!("exec 3>'{}'; {script}", report.display());
    let result = std::process::Command::new("unshare")
        .args(["-m", "--propagation", "private", "bash", "-c", &wrapped])
        .output()
        .ok()?;
    if result.status.code() == Some(99)
        || !report.exists()
        || std::fs::read_to_string(&report).unwrap().is_empty()
    {
        eprintln!(
            "no mount rights here ({}): skipped",
            String::from_utf8_lossy(&result.stderr).trim()
        );
        return None;
    }
    let report = std::fs::read_to_string(&report).unwrap();
    let (rc, left) = report.split_once('\n').unwrap_or((&report, ""));
    let rc = rc.trim_start_matches("rc=").trim().parse().unwrap();
    Some((rc, String::from_utf8_lossy(&result.stderr).into_owned(), left.trim().to_string()))
}

#[test]
fn read_only_and_full_file_systems_are_clear_errors_that_leave_nothing() {
    // A read-only file system, and one too small for the output (a full disk).
    for (options, message) in
        [("ro,size=1m", "Read-only file system"), ("size=96k", "No space left on device")]
    {
        let Some((rc, stderr, left)) = run_on_a_fresh_mount(options) else { return };
        assert_eq!(rc, 2, "{options}: exit code; {stderr}");
        assert!(
            stderr.contains(message) && stderr.contains("/mnt"),
            "{options}: the error names the place: {stderr}"
        );
        assert_eq!(left, "", "{options}: nothing left on the file system");
    }
}
