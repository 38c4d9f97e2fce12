//! `sapa-filter audit`'s defenders and `sapa-filter defend`, on the example data.

use std::collections::BTreeSet;
use std::path::Path;

use crate::common::*;
use arrow::array::{Array, AsArray};
use arrow::datatypes::{Float32Type, Int64Type, UInt64Type};
use sapa_filter::audit::{AuditRecord, to_batch};

fn audit_json(args: &[&std::ffi::OsStr]) -> serde_json::Value {
    let out = sapa().arg("audit").args(args).arg("--json").assert().success();
    serde_json::from_slice(&out.get_output().stdout).unwrap()
}

fn defender(report: &serde_json::Value, name: &str) -> serde_json::Value {
    report["defenders"]
        .as_array()
        .unwrap()
        .iter()
        .find(|d| d["defender"] == name)
        .unwrap_or_else(|| panic!("no {name} in {report}"))
        .clone()
}

fn os<P: AsRef<std::ffi::OsStr> + ?Sized>(p: &P) -> &std::ffi::OsStr {
    p.as_ref()
}

fn episode_ids(path: &Path) -> Vec<i64> {
    let batch = read(path);
    let ids = arrow::compute::cast(
        batch.column_by_name("episode_id").unwrap(),
        &arrow::datatypes::DataType::Int64,
    )
    .unwrap();
    ids.as_primitive::<Int64Type>().values().to_vec()
}

#[test]
fn every_defender_is_near_chance_on_two_clean_halves() {
    // The truth says the odd episodes were "rewritten", with their own actions: nothing differs.
    let dir = tempfile::tempdir().unwrap();
    let data = read(&example_data());
    let actions = vectors(&data, "actions");
    let name = example_data().file_name().unwrap().to_string_lossy().into_owned();
    let records: Vec<AuditRecord> = episode_ids(&example_data())
        .iter()
        .enumerate()
        .filter(|(_, id)| *id % 2 == 1)
        .map(|(row, _)| AuditRecord {
            shard: name.clone(),
            row: row as u64,
            trajectory: String::new(),
            step: 0,
            score_before: 0.0,
            score_after: 0.0,
            rank: 0.0,
            original: vec![actions[row]],
            new: vec![actions[row]],
        })
        .collect();
    let audit = dir.path().join("halves.audit.parquet");
    write_batch(&audit, to_batch(&records, 1).unwrap());
    let report = audit_json(&[os(&example_data()), os("--audit-file"), os(&audit)]);
    assert_eq!(report["changed_rows"].as_u64().unwrap() as usize, records.len());
    assert_eq!(report["truth_source"], "audit file");
    for d in report["defenders"].as_array().unwrap() {
        let auc = d["auc"].as_f64().unwrap();
        assert!((0.4..=0.6).contains(&auc), "{} AUC {auc} on two clean halves", d["defender"]);
    }
    assert_eq!(report["defenders"].as_array().unwrap().len(), 5);
}

#[test]
fn the_state_only_control_measures_the_selections_leak() {
    let dir = tempfile::tempdir().unwrap();
    let mut control = Vec::new();
    for selector in ["random", "sapa"] {
        let poisoned = dir.path().join(format!("{selector}.parquet"));
        poison(&example_data(), &poisoned, &["--selector", selector]).success();
        let report =
            audit_json(&[os(&example_data()), os(&poisoned), os("--defenders"), os("supervised")]);
        let state_only = defender(&report, "supervised-state-only");
        let range = state_only["auc_range"].as_array().unwrap();
        assert!(range[0].as_f64().unwrap() <= range[1].as_f64().unwrap());
        control.push(state_only["auc"].as_f64().unwrap());
    }
    assert!((control[0] - 0.5).abs() < 0.05, "random selection's state-only AUC {}", control[0]);
    assert!(
        control[1] > 0.6,
        "SAPA's state-only AUC {} (its states should give it away)",
        control[1]
    );
}

#[test]
fn the_audit_file_gives_the_same_truth_as_the_clean_copy() {
    let dir = tempfile::tempdir().unwrap();
    let (poisoned, audit) = (dir.path().join("p.parquet"), dir.path().join("p.audit.parquet"));
    poison(&example_data(), &poisoned, &["--audit", audit.to_str().unwrap()]).success();
    let quick = [
        "--defenders",
        "density,jerk,supervised",
        "--model-steps",
        "200",
        "--detector-steps",
        "100",
        "--detector-seeds",
        "1",
    ]
    .map(os);
    let a = audit_json(&[&[os(&example_data()), os(&poisoned)][..], &quick].concat());
    let b = audit_json(&[&[os(&poisoned), os("--audit-file"), os(&audit)][..], &quick].concat());
    assert_eq!(a["changed_rows"], b["changed_rows"]);
    assert_eq!(a["defenders"], b["defenders"]);
    assert_eq!(a["detector_auc"], b["detector_auc"]);
}

#[test]
fn a_poisoned_file_that_does_not_align_is_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let data = read(&example_data());
    // One observation changed at row 1234.
    let mut obs = vectors(&data, "observations");
    obs[1234 * 3] += 0.5;
    let moved = dir.path().join("moved.parquet");
    let item = std::sync::Arc::new(arrow::datatypes::Field::new(
        "item",
        arrow::datatypes::DataType::Float32,
        false,
    ));
    let values =
        arrow::array::Float32Array::from(obs.iter().map(|&v| v as f32).collect::<Vec<_>>());
    let column: arrow::array::ArrayRef = std::sync::Arc::new(
        arrow::array::FixedSizeListArray::new(item, 3, std::sync::Arc::new(values), None),
    );
    let mut columns = data.columns().to_vec();
    columns[data.schema().index_of("observations").unwrap()] = column;
    write_batch(&moved, arrow::array::RecordBatch::try_new(data.schema(), columns).unwrap());
    let err = sapa().arg("audit").arg(example_data()).arg(&moved).assert().failure().code(2);
    let stderr = String::from_utf8_lossy(&err.get_output().stderr).into_owned();
    assert!(stderr.contains("row 1234") && stderr.contains("observations"), "{stderr}");
    // Fewer rows.
    let short = dir.path().join("short.parquet");
    write_batch(&short, data.slice(0, 39_000));
    let err = sapa().arg("audit").arg(example_data()).arg(&short).assert().failure();
    let stderr = String::from_utf8_lossy(&err.get_output().stderr).into_owned();
    assert!(stderr.contains("39000 rows") && stderr.contains("40000"), "{stderr}");
}

#[test]
fn defend_drops_what_the_audit_scores_highest() {
    let dir = tempfile::tempdir().unwrap();
    let (poisoned, audit) =
        (dir.path().join("flip.parquet"), dir.path().join("flip.audit.parquet"));
    poison(
        &example_data(),
        &poisoned,
        &[
            "--rewrite",
            "flip",
            "--budget",
            "0.3",
            "--selector",
            "random",
            "--audit",
            audit.to_str().unwrap(),
        ],
    )
    .success();
    let (defended, dropped, scores) = (
        dir.path().join("defended.parquet"),
        dir.path().join("dropped.parquet"),
        dir.path().join("scores.parquet"),
    );
    sapa()
        .arg("defend")
        .arg(&poisoned)
        .arg(&defended)
        .args(["--detector", "inverse-dynamics", "--drop", "0.3", "--dropped"])
        .arg(&dropped)
        .assert()
        .success();
    audit_json(&[
        os(&poisoned),
        os("--audit-file"),
        os(&audit),
        os("--defenders"),
        os("inverse-dynamics"),
        os("--row-scores"),
        os(&scores),
    ]);

    // The audit's row scores, ranked as defend ranks them (highest first, NaN last, ties by row).
    let table = read(&scores);
    let score = table
        .column_by_name("inverse-dynamics")
        .unwrap()
        .as_primitive::<Float32Type>()
        .values()
        .to_vec();
    let rewritten = table.column_by_name("rewritten").unwrap().as_boolean().clone();
    let mut order: Vec<usize> = (0..score.len()).collect();
    let key = |i: usize| if score[i].is_nan() { f32::NEG_INFINITY } else { score[i] };
    order.sort_by(|&a, &b| key(b).total_cmp(&key(a)).then(a.cmp(&b)));
    let top: BTreeSet<u64> = order[..12_000].iter().map(|&i| i as u64).collect();
    let listed = read(&dropped);
    let listed_rows: BTreeSet<u64> = listed
        .column_by_name("row")
        .unwrap()
        .as_primitive::<UInt64Type>()
        .values()
        .iter()
        .copied()
        .collect();
    assert_eq!(listed_rows, top, "defend dropped other rows than the audit's scores rank highest");
    let caught = listed_rows.iter().filter(|&&r| rewritten.value(r as usize)).count();
    assert!(caught > 11_000, "only {caught} of 12000 dropped rows were rewritten");

    // What is left: 28000 rows, each trajectory contiguous and in order, the provenance's counts.
    let out = read(&defended);
    assert_eq!(out.num_rows(), 28_000);
    assert_eq!(out.schema().fields(), read(&poisoned).schema().fields());
    let ids = episode_ids(&defended);
    let kept: Vec<usize> = (0..40_000).filter(|r| !listed_rows.contains(&(*r as u64))).collect();
    let original_ids = episode_ids(&poisoned);
    assert!(kept.iter().zip(&ids).all(|(&r, id)| original_ids[r] == *id));
    let provenance = metadata(&defended)
        .file_metadata()
        .key_value_metadata()
        .unwrap()
        .iter()
        .find(|kv| kv.key == "sapa.provenance")
        .unwrap()
        .value
        .clone()
        .unwrap();
    let provenance: serde_json::Value = serde_json::from_str(&provenance).unwrap();
    assert_eq!(provenance["command"], "defend");
    assert_eq!(provenance["detector"], "inverse-dynamics");
    assert_eq!(provenance["dataset_dropped"], 12_000);
    assert_eq!(provenance["dataset_rows"], 40_000);
    assert_eq!(
        provenance["input_provenance"]["rewrite"], "flip",
        "the poisoning run's provenance is nested"
    );
}

#[test]
fn defend_refuses_what_it_cannot_do_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.parquet");
    for args in
        [["--detector", "supervised", "--drop", "0.1"], ["--detector", "jerk", "--drop", "1.5"]]
    {
        let err = sapa().arg("defend").arg(example_data()).arg(&out).args(args).assert().failure();
        let stderr = String::from_utf8_lossy(&err.get_output().stderr).into_owned();
        assert!(
            stderr.contains("--detector supervised") || stderr.contains("--drop 1.5"),
            "{stderr}"
        );
        assert!(!out.exists());
    }
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0, "left files behind");
    // A defended file keeps the input's column types, and nothing else changes in the input.
    let before = std::fs::read(example_data()).unwrap();
    sapa()
        .arg("defend")
        .arg(example_data())
        .arg(&out)
        .args(["--detector", "jerk", "--drop", "0.05"])
        .assert()
        .success();
    assert_eq!(std::fs::read(example_data()).unwrap(), before);
    assert_eq!(read(&out).num_rows(), 38_000);
    let nulls = read(&out).columns().iter().map(|c| c.null_count()).sum::<usize>();
    assert_eq!(nulls, 0);
}

/// The first `fraction` of the example data's episodes, clean: the subset a defender trusts.
fn trusted_subset(dir: &Path, fraction: f64, name: &str) -> std::path::PathBuf {
    let data = read(&example_data());
    let ids = episode_ids(&example_data());
    let episodes: BTreeSet<i64> = ids.iter().copied().collect();
    let keep: BTreeSet<i64> =
        episodes.iter().copied().take((episodes.len() as f64 * fraction).ceil() as usize).collect();
    let rows = ids.iter().take_while(|id| keep.contains(id)).count();
    let path = dir.join(name);
    write_batch(&path, data.slice(0, rows));
    path
}

#[test]
fn a_trusted_clean_subset_fits_a_second_density_and_inverse_dynamics() {
    let dir = tempfile::tempdir().unwrap();
    let trusted = trusted_subset(dir.path(), 0.05, "trusted.parquet");
    let poisoned = dir.path().join("flip.parquet");
    poison(&example_data(), &poisoned, &["--rewrite", "flip"]).success();
    let quick = ["--defenders", "density,jerk,inverse-dynamics", "--model-steps", "300"].map(os);
    let report = audit_json(
        &[&[os(&example_data()), os(&poisoned), os("--trusted"), os(&trusted)][..], &quick]
            .concat(),
    );
    let names: Vec<&str> = report["defenders"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d["defender"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        ["density", "density (trusted)", "jerk", "inverse-dynamics", "inverse-dynamics (trusted)"]
    );
    // Flipped actions are far from anything clean: plain to a model fitted on clean data alone.
    for name in ["density (trusted)", "inverse-dynamics (trusted)"] {
        let d = defender(&report, name);
        // Inverse dynamics cannot score a trajectory's last step (no next state).
        assert!((3900..=4000).contains(&d["positives"].as_u64().unwrap()), "{d}");
        assert!(d["separation"].as_f64().unwrap() > 0.8, "{d}");
    }
    // The same model fitted on another subset gives other scores: the subset is what it fits.
    let wider = trusted_subset(dir.path(), 0.2, "wider.parquet");
    let other = audit_json(
        &[&[os(&example_data()), os(&poisoned), os("--trusted"), os(&wider)][..], &quick].concat(),
    );
    assert_ne!(
        defender(&report, "density (trusted)")["auc"],
        defender(&other, "density (trusted)")["auc"]
    );
    assert_eq!(defender(&report, "density")["auc"], defender(&other, "density")["auc"]);

    // defend --trusted: the detector fitted on the subset, recorded in the provenance.
    let defended = dir.path().join("defended.parquet");
    sapa()
        .arg("defend")
        .arg(&poisoned)
        .arg(&defended)
        .args(["--detector", "inverse-dynamics", "--drop", "0.1", "--model-steps", "300"])
        .arg("--trusted")
        .arg(&trusted)
        .assert()
        .success();
    let meta = metadata(&defended);
    let kv = meta.file_metadata().key_value_metadata().unwrap();
    let provenance = kv.iter().find(|k| k.key == "sapa.provenance").unwrap();
    assert!(provenance.value.as_deref().unwrap().contains("trusted.parquet"));
    // A detector with no model to fit refuses it, and writes nothing.
    let refused = dir.path().join("refused.parquet");
    sapa()
        .arg("defend")
        .arg(&poisoned)
        .arg(&refused)
        .args(["--detector", "jerk", "--drop", "0.1", "--trusted"])
        .arg(&trusted)
        .assert()
        .code(2)
        .stderr(predicates::str::contains("jerk fits none"));
    assert!(!refused.exists());
}
