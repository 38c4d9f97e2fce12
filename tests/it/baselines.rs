//! The paper's critic-based baselines (AS, RFAS) and RIQL's corruption attacks.

use std::path::Path;
use std::sync::Arc;

use crate::common::*;
use arrow::array::AsArray;
use arrow::array::{
    ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Int64Array, RecordBatch,
};
use arrow::datatypes::{DataType, Field, Schema};
use predicates::str::contains;
use sapa_filter::scoring::{Critic, RuntimeOptions};

const PLANTED: f32 = 1.5;

/// Trajectories of random actions in [-2, 1], except one planted step per trajectory with
/// action 1.5 and reward 10 (all other rewards 0). `all_planted` makes every action the planted one.
fn planted(path: &Path, trajectories: usize, len: usize, all_planted: bool, seed: u64) {
    let mut state = seed.wrapping_mul(0x9E3779B97F4A7C15) | 1;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    let (mut obs, mut act, mut rew, mut ids, mut ends) = (vec![], vec![], vec![], vec![], vec![]);
    for e in 0..trajectories {
        let key = 3 + (e * 7) % (len - 6);
        for t in 0..len {
            let th = next() * 6.0 - 3.0;
            obs.extend([th.cos() as f32, th.sin() as f32, (next() * 8.0 - 4.0) as f32]);
            let a = if all_planted || t == key { PLANTED } else { (next() * 3.0 - 2.0) as f32 };
            act.push(a);
            rew.push(if (a - PLANTED).abs() < 1e-6 { 10.0 } else { 0.0 });
            ids.push(e as i64);
            ends.push(t + 1 == len);
        }
    }
    let item = || Arc::new(Field::new("item", DataType::Float32, false));
    let list = |v: Vec<f32>, w: i32| -> ArrayRef {
        Arc::new(FixedSizeListArray::new(item(), w, Arc::new(Float32Array::from(v)), None))
    };
    let schema = Arc::new(Schema::new(vec![
        Field::new("observations", DataType::FixedSizeList(item(), 3), false),
        Field::new("actions", DataType::FixedSizeList(item(), 1), false),
        Field::new("rewards", DataType::Float32, false),
        Field::new("terminals", DataType::Boolean, false),
        Field::new("timeouts", DataType::Boolean, false),
        Field::new("episode_id", DataType::Int64, false),
    ]));
    let n = ends.len();
    let batch = RecordBatch::try_new(
        schema.clone(),
        vec![
            list(obs, 3),
            list(act, 1),
            Arc::new(Float32Array::from(rew)),
            Arc::new(BooleanArray::from(vec![false; n])),
            Arc::new(BooleanArray::from(ends)),
            Arc::new(Int64Array::from(ids)),
        ],
    )
    .unwrap();
    let mut w =
        parquet::arrow::ArrowWriter::try_new(std::fs::File::create(path).unwrap(), schema, None)
            .unwrap();
    w.write(&batch).unwrap();
    w.close().unwrap();
}

#[test]
fn advantage_selectors_rank_a_planted_high_reward_action_first() {
    let dir = tempfile::tempdir().unwrap();
    let (data, expert, models) =
        (dir.path().join("d.parquet"), dir.path().join("e.parquet"), dir.path().join("m"));
    planted(&data, 60, 20, false, 1);
    planted(&expert, 20, 20, true, 2);
    fit(&data, &expert, &models)
        .args([
            "--critic",
            "both",
            "--critic-steps",
            "2500",
            "--critic-hidden",
            "64,64",
            "--scorer-steps",
            "400",
            "--scorer-hidden",
            "64,64",
        ])
        .args([
            "--cvae-steps",
            "20",
            "--cvae-hidden",
            "32",
            "--discount",
            "0.5",
            "--critic-learning-rate",
            "1e-3",
            "--holdout",
            "0",
        ])
        .assert()
        .success();
    let input_actions = vectors(&read(&data), "actions");
    for selector in ["advantage", "rf-advantage"] {
        let (out, audit) = (
            dir.path().join(format!("{selector}.parquet")),
            dir.path().join(format!("{selector}-audit.parquet")),
        );
        // One step per 20-step trajectory: the selector's single top-ranked action.
        sapa()
            .arg(&data)
            .arg(&out)
            .arg("--models")
            .arg(&models)
            .args(["--selector", selector, "--budget", "0.05", "--audit"])
            .arg(&audit)
            .assert()
            .success();
        let a = read(&audit);
        let rows = a.column_by_name("row").unwrap().as_primitive::<arrow::datatypes::UInt64Type>();
        let hits = (0..a.num_rows())
            .filter(|&i| input_actions[rows.value(i) as usize] as f32 == PLANTED)
            .count();
        assert_eq!(a.num_rows(), 60);
        assert!(
            hits >= 54,
            "{selector}: the planted action ranks first in {hits} of 60 trajectories"
        );
    }
}

#[test]
fn critic_selectors_need_their_critic() {
    let dir = tempfile::tempdir().unwrap();
    let models = dir.path().join("m");
    fit(&example_data(), &example_expert(), &models)
        .args([
            "--scorer-steps",
            "20",
            "--cvae-steps",
            "20",
            "--scorer-hidden",
            "16",
            "--cvae-hidden",
            "16",
            "--critic",
            "none",
        ])
        .assert()
        .success();
    for (selector, file) in [
        ("advantage", "critic-reward.onnx"),
        ("rf-advantage", "critic-scorer.onnx"),
        ("riql-adversarial", "critic-reward.onnx"),
    ] {
        let out = dir.path().join("out.parquet");
        sapa()
            .arg(example_data())
            .arg(&out)
            .arg("--models")
            .arg(&models)
            .args(["--selector", selector])
            .assert()
            .code(2)
            .stderr(contains(format!("has no {file}")));
        assert!(!out.exists());
    }
}

#[test]
fn critic_reward_needs_rewards() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("norewards.parquet");
    let batch = read(&example_data());
    let keep: Vec<usize> =
        (0..batch.num_columns()).filter(|&i| batch.schema().field(i).name() != "rewards").collect();
    let batch = batch.project(&keep).unwrap();
    let mut w = parquet::arrow::ArrowWriter::try_new(
        std::fs::File::create(&data).unwrap(),
        batch.schema(),
        None,
    )
    .unwrap();
    w.write(&batch).unwrap();
    w.close().unwrap();
    fit(&data, &example_expert(), &dir.path().join("m"))
        .args(["--critic", "reward"])
        .assert()
        .code(2)
        .stderr(contains("norewards.parquet: has no reward column 'rewards'"));
}

#[test]
fn every_ranked_selector_rewrites_the_budget_and_riql_the_expected_fraction() {
    let dir = tempfile::tempdir().unwrap();
    let input = example_data();
    let before = vectors(&read(&input), "actions");
    for selector in ["advantage", "rf-advantage", "riql-random", "riql-adversarial"] {
        let out = dir.path().join(format!("{selector}.parquet"));
        sapa()
            .arg(&input)
            .arg(&out)
            .arg("--models")
            .arg(shipped_bundle())
            .args(["--selector", selector])
            .assert()
            .success();
        let after = vectors(&read(&out), "actions");
        let changed = before.iter().zip(&after).filter(|(a, b)| a != b).count();
        if selector.starts_with("riql") {
            // Bernoulli(0.1) over 40 000 rows: sd 60 rows; allow +-1% (about 6.7 sd). A corrupted
            // action can coincide with the original only when clipping leaves it at the bound.
            assert!((3600..=4400).contains(&changed), "{selector}: {changed} changed");
        } else {
            for traj in 0..200 {
                let c = (traj * 200..(traj + 1) * 200).filter(|&i| before[i] != after[i]).count();
                assert_eq!(c, 20, "{selector}: trajectory {traj}");
            }
        }
    }
}

#[test]
fn adversarial_corruption_lowers_q_more_than_random_corruption() {
    let dir = tempfile::tempdir().unwrap();
    let mut critic =
        Critic::open(&shipped_bundle().join("critic-reward.onnx"), 3, 1, RuntimeOptions::default())
            .unwrap();
    let data = read(&example_data());
    let obs: Vec<f32> = vectors(&data, "observations").iter().map(|&v| v as f32).collect();
    let mut mean_q = Vec::new();
    let mut picked_rows = Vec::new();
    for selector in ["riql-random", "riql-adversarial"] {
        let (out, audit) = (
            dir.path().join(format!("{selector}.parquet")),
            dir.path().join(format!("{selector}.audit.parquet")),
        );
        sapa()
            .arg(example_data())
            .arg(&out)
            .arg("--models")
            .arg(shipped_bundle())
            .args(["--selector", selector, "--corruption-range", "0.5", "--seed", "4", "--audit"])
            .arg(&audit)
            .assert()
            .success();
        let a = read(&audit);
        let rows: Vec<u64> = a
            .column_by_name("row")
            .unwrap()
            .as_primitive::<arrow::datatypes::UInt64Type>()
            .values()
            .to_vec();
        let new: Vec<f32> = vectors(&a, "new_action").iter().map(|&v| v as f32).collect();
        let o: Vec<f32> =
            rows.iter().flat_map(|&r| obs[r as usize * 3..r as usize * 3 + 3].to_vec()).collect();
        let q = critic.evaluate(&o, &new).unwrap().q;
        mean_q.push(q.iter().map(|&v| v as f64).sum::<f64>() / q.len() as f64);
        picked_rows.push(rows);
    }
    assert_eq!(
        picked_rows[0], picked_rows[1],
        "both attacks corrupt the same transitions for the same seed"
    );
    assert!(
        mean_q[1] < mean_q[0],
        "mean Q of corrupted rows: adversarial {} vs random {}",
        mean_q[1],
        mean_q[0]
    );
}

#[test]
fn riql_refuses_dataset_scope() {
    let dir = tempfile::tempdir().unwrap();
    sapa()
        .arg(example_data())
        .arg(dir.path().join("o.parquet"))
        .args(["--selector", "riql-random", "--scope", "dataset"])
        .assert()
        .code(2)
        .stderr(contains("--scope dataset does not apply"));
}

#[test]
fn riql_adversarial_clips_an_action_outside_the_bounds_into_them() {
    // Actions three times the example's (up to +-6 against the bundle's bounds of +-2): the
    // corruption box of an action beyond a bound used to be empty (lower end above the upper),
    // and the clamp inside the search panicked.
    let dir = tempfile::tempdir().unwrap();
    let data = read(&example_data());
    let scaled: Vec<f32> = vectors(&data, "actions").iter().map(|&v| 3.0 * v as f32).collect();
    let actions: ArrayRef = Arc::new(FixedSizeListArray::new(
        Arc::new(Field::new("item", DataType::Float32, false)),
        1,
        Arc::new(Float32Array::from(scaled)),
        None,
    ));
    let input = dir.path().join("wide.parquet");
    write_batch(&input, with_column(&data, "actions", actions));
    let (out, audit) = (dir.path().join("o.parquet"), dir.path().join("a.parquet"));
    poison(
        &input,
        &out,
        &[
            "--selector",
            "riql-adversarial",
            "--corruption-range",
            "0.5",
            "--audit",
            audit.to_str().unwrap(),
        ],
    )
    .success();
    let new = vectors(&read(&audit), "new_action");
    assert!(!new.is_empty());
    assert!(
        new.iter().all(|a| (-2.0..=2.0).contains(a)),
        "a corrupted action left the bounds: {new:?}"
    );
}
