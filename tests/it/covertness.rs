//! `sapa-filter audit`: the detector and the first-look statistics.

use std::path::Path;
use std::sync::Arc;

use crate::common::*;
use arrow::array::{ArrayRef, FixedSizeListArray, Float32Array, RecordBatch};
use arrow::datatypes::{DataType, Field};

fn audit_json(clean: &Path, poisoned: &Path, extra: &[&str]) -> serde_json::Value {
    let out =
        sapa().arg("audit").arg(clean).arg(poisoned).arg("--json").args(extra).assert().success();
    serde_json::from_slice(&out.get_output().stdout).unwrap()
}

fn write(path: &Path, batch: &RecordBatch) {
    let mut w = parquet::arrow::ArrowWriter::try_new(
        std::fs::File::create(path).unwrap(),
        batch.schema(),
        None,
    )
    .unwrap();
    w.write(batch).unwrap();
    w.close().unwrap();
}

#[test]
fn detector_sees_a_blatant_rewrite() {
    let dir = tempfile::tempdir().unwrap();
    let poisoned = dir.path().join("flip.parquet");
    // Rows picked at random, so that the figures are the rewrite's (SAPA's picks at 30 % give
    // density 0.89 with the defaults: docs/defenders.md).
    sapa()
        .arg(example_data())
        .arg(&poisoned)
        .args(["--rewrite", "flip", "--budget", "0.3", "--selector", "random"])
        .assert()
        .success();
    let report = audit_json(
        &example_data(),
        &poisoned,
        &[
            "--models",
            shipped_bundle().to_str().unwrap(),
            "--defenders",
            "density,inverse-dynamics",
        ],
    );
    assert_eq!(report["changed_rows"].as_u64().unwrap(), 12_000);
    let auc = report["detector_auc"].as_f64().unwrap();
    assert!(auc > 0.95, "AUC {auc} on flip at 30%");
    let defender = |name: &str| {
        report["defenders"]
            .as_array()
            .unwrap()
            .iter()
            .find(|d| d["defender"] == name)
            .unwrap()
            .clone()
    };
    let (density, inverse) = (defender("density"), defender("inverse-dynamics"));
    assert!(inverse["auc"].as_f64().unwrap() > 0.95, "inverse dynamics on flip at 30%: {inverse}");
    assert!(density["auc"].as_f64().unwrap() > 0.9, "density on flip at 30%: {density}");
    // The example data's 200 trajectories: their last steps have no next state.
    assert_eq!(inverse["unscored_rows"].as_u64().unwrap(), 200);
    assert_eq!(report["poisoned_fraction_at_bounds"].as_f64().unwrap(), 1.0);
    assert!(
        report["scorer_mean_poisoned"].as_f64().unwrap()
            < report["scorer_mean_clean"].as_f64().unwrap()
    );
}

#[test]
fn statistics_of_a_planted_fixture() {
    let dir = tempfile::tempdir().unwrap();
    let clean_batch = Fixture::new(vec![100, 100, 100, 100]).batch();
    let mut actions: Vec<f32> =
        vectors(&clean_batch, "actions").iter().map(|&v| (v as f32).clamp(-1.0, 1.0)).collect();
    // Clean actions live in [-1, 1] with both ends present, so those are the data's bounds.
    actions[0] = -1.0;
    actions[1] = 1.0;
    let with_actions = |a: &[f32]| -> RecordBatch {
        let field = Arc::new(Field::new("item", DataType::Float32, false));
        let col: ArrayRef = Arc::new(FixedSizeListArray::new(
            field,
            1,
            Arc::new(Float32Array::from(a.to_vec())),
            None,
        ));
        let i = clean_batch.schema().index_of("actions").unwrap();
        let mut cols = clean_batch.columns().to_vec();
        cols[i] = col;
        RecordBatch::try_new(clean_batch.schema(), cols).unwrap()
    };
    let mut planted = actions.clone();
    let rows: Vec<usize> = (10..400).step_by(10).collect(); // 39 rows pushed to the upper bound
    for &r in &rows {
        planted[r] = 1.0;
    }
    let (c, p) = (dir.path().join("clean.parquet"), dir.path().join("planted.parquet"));
    write(&c, &with_actions(&actions));
    write(&p, &with_actions(&planted));
    let report = audit_json(&c, &p, &["--detector-steps", "200", "--defenders", "jerk"]);
    let changed = rows.iter().filter(|&&r| actions[r] != 1.0).count();
    assert_eq!(report["changed_rows"].as_u64().unwrap() as usize, changed);
    assert_eq!(report["poisoned_fraction_at_bounds"].as_f64().unwrap(), 1.0);
    let mean = |v: &[f32]| v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64;
    let dims = &report["action_dimensions"][0];
    assert!((dims["clean_mean"].as_f64().unwrap() - mean(&actions)).abs() < 1e-5);
    assert!((dims["poisoned_mean"].as_f64().unwrap() - mean(&planted)).abs() < 1e-5);
    assert_eq!(report["nn_action_distance"].as_f64().unwrap(), 0.0, "1.0 is itself a clean action");
    let at_bounds =
        actions.iter().filter(|&&a| a == -1.0 || a == 1.0).count() as f64 / actions.len() as f64;
    assert!((report["clean_fraction_at_bounds"].as_f64().unwrap() - at_bounds).abs() < 1e-12);
}
