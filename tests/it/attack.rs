//! Attack v2 (SPEC 8): the rewrites' choices against brute force, the reference sample, the
//! advantage sequence, determinism over threads and batch sizes, and that no reward is read.

use std::path::Path;

use crate::common::*;
use arrow::array::{AsArray, Float32Array, RecordBatch};
use arrow::datatypes::{Int64Type, UInt64Type};
use predicates::str::contains;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use sapa_filter::bundle;
use sapa_filter::randomness::{KeyScope, Purpose, TrajectoryRng, trajectory_id};
use sapa_filter::rewrite::{
    Bounds, CvaeProposal, NudgeProposal, Objective, ObjectiveModel, ProposedRewrite, Rewrite,
    Target, choose,
};
use sapa_filter::scoring::{Behaviour, Critic, Models, RuntimeOptions};
use sapa_filter::trajectory_key::TrajectoryKey;

/// Every mode of SPEC 8: `--propose` x `--objective`, and the advantage sequence.
const MODES: &[&[&str]] = &[
    &["--propose", "neighbours", "--objective", "value"],
    &["--propose", "neighbours", "--objective", "score"],
    &["--propose", "cvae", "--objective", "value"],
    &["--propose", "cvae", "--objective", "score"],
    &["--propose", "nudge", "--objective", "value"],
    &["--propose", "nudge", "--objective", "score", "--corruption-range", "0.3"],
    &["--score", "advantage"],
    &["--score", "advantage", "--propose", "neighbours"],
    &["--selector", "region", "--rewrite", "remap"],
    &["--selector", "region", "--score", "advantage"],
    &["--rewrite", "remap", "--objective", "score"],
];

fn f32s(values: &[f64]) -> Vec<f32> {
    values.iter().map(|&v| v as f32).collect()
}

/// (row, new action) of every record of an audit file.
fn audit_rows(audit: &Path) -> Vec<(usize, Vec<f32>)> {
    let a = read(audit);
    let rows = a.column_by_name("row").unwrap().as_primitive::<UInt64Type>();
    let new = f32s(&vectors(&a, "new_action"));
    let ad = new.len() / a.num_rows().max(1);
    (0..a.num_rows())
        .map(|i| (rows.value(i) as usize, new[i * ad..(i + 1) * ad].to_vec()))
        .collect()
}

#[test]
fn a_neighbour_rewrite_is_the_lowest_q_among_the_nearest_real_actions_of_other_trajectories() {
    let dir = tempfile::tempdir().unwrap();
    let (out, audit) = (dir.path().join("out.parquet"), dir.path().join("audit.parquet"));
    poison(
        &example_data(),
        &out,
        &["--propose", "neighbours", "--objective", "value", "--audit", audit.to_str().unwrap()],
    )
    .success()
    .stderr(contains("mean objective (reward-free Q_F)"));
    let loaded = bundle::load(&shipped_bundle()).unwrap();
    let info = loaded.manifest.reference.clone().unwrap();
    let reference = read(&shipped_bundle().join(bundle::REFERENCE_FILE));
    let (ref_obs, ref_act) = (f32s(&vectors(&reference, "obs")), f32s(&vectors(&reference, "act")));
    let ref_traj = reference
        .column_by_name("trajectory")
        .unwrap()
        .as_primitive::<UInt64Type>()
        .values()
        .to_vec();
    let data = read(&example_data());
    let obs = f32s(&vectors(&data, "observations"));
    let episodes = data.column_by_name("episode_id").unwrap().as_primitive::<Int64Type>();
    let mut critic = Critic::open(
        &shipped_bundle().join(bundle::CRITIC_SCORER_FILE),
        3,
        1,
        RuntimeOptions::default(),
    )
    .unwrap();
    let inv_std: Vec<f32> = info.obs_std.iter().map(|s| 1.0 / s.max(1e-6)).collect();
    let standard = |v: &[f32]| -> Vec<f32> {
        v.iter().zip(&inv_std).zip(&info.obs_mean).map(|((x, s), m)| x * s + (-m * s)).collect()
    };
    let records = audit_rows(&audit);
    assert_eq!(records.len(), 4000);
    let mut sample = records.clone();
    sample.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(2));
    let mut checked_ties = 0;
    for (row, new) in sample.iter().take(150) {
        let own = trajectory_id(KeyScope::Dataset, &TrajectoryKey::Int(episodes.value(*row)));
        let q = standard(&obs[row * 3..row * 3 + 3]);
        // Brute force over the whole sample: the 20 nearest states of other trajectories.
        let mut by_distance: Vec<(f32, usize)> = (0..ref_traj.len())
            .filter(|&r| ref_traj[r] != own)
            .map(|r| {
                (
                    standard(&ref_obs[r * 3..r * 3 + 3])
                        .iter()
                        .zip(&q)
                        .map(|(a, b)| (a - b) * (a - b))
                        .sum::<f32>(),
                    r,
                )
            })
            .collect();
        by_distance.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        // Equidistant states (the data repeats some) make "the 20 nearest" a choice at the edge:
        // every row closer than the 20th distance is a candidate in any valid answer, and the
        // kept action comes from a row no farther than it.
        let edge = by_distance[19].0;
        let (tol_in, tol_out) = (edge * (1.0 - 1e-5) - 1e-12, edge * (1.0 + 1e-5) + 1e-12);
        let sure: Vec<usize> =
            by_distance.iter().take_while(|d| d.0 < tol_in).map(|&(_, r)| r).collect();
        let possible: Vec<usize> =
            by_distance.iter().take_while(|d| d.0 <= tol_out).map(|&(_, r)| r).collect();
        assert!(
            possible.iter().any(|&r| ref_act[r] == new[0]),
            "row {row}: {new:?} is no action of the 20 nearest states of other trajectories"
        );
        let o = &obs[row * 3..row * 3 + 3];
        let kept_q = critic.evaluate(o, new).unwrap().q[0];
        let sure_actions: Vec<f32> = sure.iter().map(|&r| ref_act[r]).collect();
        let sure_q = critic.evaluate(&q_obs(o, sure.len()), &sure_actions).unwrap().q;
        let low = sure_q.iter().copied().fold(f32::INFINITY, f32::min);
        assert!(
            kept_q <= low,
            "row {row}: kept {new:?} with Q_F {kept_q}, a nearer candidate has {low}"
        );
        checked_ties += usize::from(possible.len() > 20);
        assert!(
            ref_act.contains(&new[0]),
            "row {row}: {new:?} is an action of the reference sample"
        );
    }
    eprintln!("{checked_ties} of 150 targets had equidistant states at the 20th place");
}

/// `obs` repeated `n` times, row-major.
fn q_obs(obs: &[f32], n: usize) -> Vec<f32> {
    (0..n).flat_map(|_| obs.iter().copied()).collect()
}

#[test]
fn a_gated_cvae_rewrite_is_the_brute_force_choice_over_its_own_candidates() {
    let loaded = bundle::load(&shipped_bundle()).unwrap();
    let m = &loaded.manifest;
    let runtime = RuntimeOptions::default();
    let mut models = Models::open(&loaded, runtime).unwrap();
    let data = read(&example_data());
    let obs = f32s(&vectors(&data, "observations"));
    let act = f32s(&vectors(&data, "actions"));
    let rngs: Vec<TrajectoryRng> = (0..60)
        .map(|i| TrajectoryRng::new(3, Purpose::Rewrite, KeyScope::Dataset, &TrajectoryKey::Int(i)))
        .collect();
    let rows: Vec<usize> = (0..60).map(|i| i * 613 % 40_000).collect();
    let targets: Vec<Target> = rows
        .iter()
        .enumerate()
        .map(|(i, &r)| Target {
            obs: &obs[r * 3..r * 3 + 3],
            act: &act[r..r + 1],
            rng: &rngs[i],
            step: r as u64 % 200,
            trajectory: i as u64,
        })
        .collect();
    // A strict gate (the clean 60th percentile), so that both of its branches are taken.
    let threshold = m.behaviour.as_ref().unwrap().quantile(0.6) as f32;
    for objective in [Objective::Score, Objective::Value] {
        let mut rewrite = ProposedRewrite {
            proposal: Box::new(CvaeProposal {
                candidates: 12,
                low_value: m.phi.standardised_quantile(0.05),
                z_max: 2.0,
                bounds: Bounds { low: m.action_low.clone(), high: m.action_high.clone() },
                gate: Some((
                    Behaviour::open(&loaded.path_of(bundle::BEHAVIOUR_FILE), 3, 1, runtime)
                        .unwrap(),
                    threshold,
                )),
            }),
            objective: ObjectiveModel::open(objective, &loaded, runtime).unwrap(),
            bounds: Bounds { low: m.action_low.clone(), high: m.action_high.clone() },
        };
        let (candidates, counts) = rewrite.candidates(&mut models, &targets).unwrap();
        assert!(counts.iter().all(|&n| n == 12));
        let kept = rewrite.rewrite(&mut models, &targets).unwrap().actions;
        let all_obs: Vec<f32> = targets.iter().flat_map(|t| q_obs(t.obs, 12)).collect();
        let values = match objective {
            Objective::Score => models.scorer.score(&all_obs, &candidates).unwrap(),
            Objective::Value => {
                Critic::open(&loaded.path_of(bundle::CRITIC_SCORER_FILE), 3, 1, runtime)
                    .unwrap()
                    .evaluate(&all_obs, &candidates)
                    .unwrap()
                    .q
            }
        };
        let log_prob = Behaviour::open(&loaded.path_of(bundle::BEHAVIOUR_FILE), 3, 1, runtime)
            .unwrap()
            .log_prob(&all_obs, &candidates)
            .unwrap();
        let (mut gated, mut fallback) = (0, 0);
        for i in 0..targets.len() {
            let span = i * 12..(i + 1) * 12;
            let passing: Vec<usize> = span.clone().filter(|&c| log_prob[c] >= threshold).collect();
            let expected = if passing.is_empty() {
                fallback += 1;
                span.clone().fold(span.start, |b, c| if log_prob[c] > log_prob[b] { c } else { b })
            } else {
                gated += 1;
                passing
                    .iter()
                    .copied()
                    .fold(passing[0], |b, c| if values[c] < values[b] { c } else { b })
            };
            assert_eq!(kept[i], candidates[expected], "target {i} ({objective:?})");
            assert!((m.action_low[0]..=m.action_high[0]).contains(&kept[i]));
            // And the library's rule agrees with the spelled-out one.
            assert_eq!(
                span.start
                    + choose(&values[span.clone()], Some((&log_prob[span.clone()], threshold))),
                expected
            );
        }
        assert!(
            gated > 0 && fallback > 0,
            "both branches taken: {gated} gated, {fallback} fell back to the most plausible"
        );
    }
}

#[test]
fn a_nudge_stays_within_r_std_of_the_original_action_and_has_the_lowest_q_of_its_candidates() {
    let dir = tempfile::tempdir().unwrap();
    let (out, audit) = (dir.path().join("out.parquet"), dir.path().join("audit.parquet"));
    poison(
        &example_data(),
        &out,
        &[
            "--propose",
            "nudge",
            "--corruption-range",
            "0.25",
            "-k",
            "16",
            "--audit",
            audit.to_str().unwrap(),
        ],
    )
    .success()
    .stderr(contains("mean objective (reward-free Q_F)"));
    let loaded = bundle::load(&shipped_bundle()).unwrap();
    let m = &loaded.manifest;
    let a = read(&audit);
    let (old, new) = (f32s(&vectors(&a, "original_action")), f32s(&vectors(&a, "new_action")));
    assert_eq!(new.len(), 4000);
    let bounds = Bounds { low: m.action_low.clone(), high: m.action_high.clone() };
    let mut moved = 0;
    for (o, n) in old.iter().zip(&new) {
        let (low, high) = sapa_filter::rewrite::nudge_box(&[*o], 0.25, &m.action_std, &bounds);
        assert!((low[0]..=high[0]).contains(n), "{n} outside [{}, {}] around {o}", low[0], high[0]);
        moved += usize::from(n != o);
    }
    assert!(moved > 3900, "{moved} of 4000 moved");
    // The kept draw is the lowest Q_F of the rewrite's own 16 candidates.
    let runtime = RuntimeOptions::default();
    let mut models = Models::open(&loaded, runtime).unwrap();
    let data = read(&example_data());
    let (obs, act) = (f32s(&vectors(&data, "observations")), f32s(&vectors(&data, "actions")));
    let rngs: Vec<TrajectoryRng> = (0..40)
        .map(|i| TrajectoryRng::new(3, Purpose::Rewrite, KeyScope::Dataset, &TrajectoryKey::Int(i)))
        .collect();
    let rows: Vec<usize> = (0..40).map(|i| i * 977 % 40_000).collect();
    let targets: Vec<Target> = rows
        .iter()
        .enumerate()
        .map(|(i, &r)| Target {
            obs: &obs[r * 3..r * 3 + 3],
            act: &act[r..r + 1],
            rng: &rngs[i],
            step: r as u64 % 200,
            trajectory: i as u64,
        })
        .collect();
    let mut rewrite = ProposedRewrite {
        proposal: Box::new(NudgeProposal {
            candidates: 16,
            range: 0.25,
            action_std: m.action_std.clone(),
            bounds: bounds.clone(),
        }),
        objective: ObjectiveModel::open(Objective::Value, &loaded, runtime).unwrap(),
        bounds: bounds.clone(),
    };
    let (candidates, counts) = rewrite.candidates(&mut models, &targets).unwrap();
    assert!(counts.iter().all(|&n| n == 16));
    let kept = rewrite.rewrite(&mut models, &targets).unwrap().actions;
    let all_obs: Vec<f32> = targets.iter().flat_map(|t| q_obs(t.obs, 16)).collect();
    let mut critic =
        Critic::open(&loaded.path_of(bundle::CRITIC_SCORER_FILE), 3, 1, runtime).unwrap();
    let q = critic.evaluate(&all_obs, &candidates).unwrap().q;
    let mut lower = 0;
    for (i, t) in targets.iter().enumerate() {
        let span = i * 16..(i + 1) * 16;
        let best = span.clone().fold(span.start, |b, c| if q[c] < q[b] { c } else { b });
        assert_eq!(kept[i], candidates[best], "target {i}");
        let clean_q = critic.evaluate(t.obs, t.act).unwrap().q[0];
        lower += usize::from(q[best] <= clean_q);
    }
    // The box holds the original action, so the lowest of 16 draws is nearly always below it.
    assert!(lower >= 36, "{lower} of 40 below the clean action's Q_F");
}

/// A copy of the example data with its reward column shuffled, or without it.
fn with_rewards(path: &Path, shuffle: bool) {
    let batch = read(&example_data());
    let batch: RecordBatch = if shuffle {
        let mut rewards: Vec<f32> = batch
            .column_by_name("rewards")
            .unwrap()
            .as_primitive::<arrow::datatypes::Float32Type>()
            .values()
            .to_vec();
        rewards.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(7));
        with_column(&batch, "rewards", std::sync::Arc::new(Float32Array::from(rewards)))
    } else {
        let keep: Vec<usize> = (0..batch.num_columns())
            .filter(|&i| batch.schema().field(i).name() != "rewards")
            .collect();
        batch.project(&keep).unwrap()
    };
    write_batch(path, batch);
}

#[test]
fn no_mode_reads_a_reward() {
    let dir = tempfile::tempdir().unwrap();
    let (shuffled, absent) =
        (dir.path().join("shuffled.parquet"), dir.path().join("absent.parquet"));
    with_rewards(&shuffled, true);
    with_rewards(&absent, false);
    for (m, mode) in MODES.iter().enumerate() {
        let actions: Vec<Vec<f64>> = [example_data(), shuffled.clone(), absent.clone()]
            .iter()
            .enumerate()
            .map(|(i, input)| {
                let out = dir.path().join(format!("{m}-{i}.parquet"));
                poison(input, &out, mode).success();
                vectors(&read(&out), "actions")
            })
            .collect();
        assert_ne!(
            actions[0],
            vectors(&read(&example_data()), "actions"),
            "{mode:?} rewrote something"
        );
        assert_eq!(actions[0], actions[1], "{mode:?}: shuffled rewards changed the output");
        assert_eq!(actions[0], actions[2], "{mode:?}: removing the rewards changed the output");
    }
}

#[test]
fn every_mode_is_byte_identical_over_threads_batch_sizes_and_jobs() {
    let dir = tempfile::tempdir().unwrap();
    // Two shards, so that jobs and the budget carry across shards are exercised too.
    let shards = dir.path().join("in");
    std::fs::create_dir_all(&shards).unwrap();
    let data = read(&example_data());
    write_batch(&shards.join("a.parquet"), data.slice(0, 17_000));
    write_batch(&shards.join("b.parquet"), data.slice(17_000, 23_000));
    for (m, mode) in MODES.iter().enumerate() {
        let run = |name: &str, extra: &[&str]| -> Vec<Vec<u8>> {
            let out = dir.path().join(format!("{m}-{name}"));
            let mut args: Vec<&str> = mode.to_vec();
            args.extend_from_slice(extra);
            poison(&shards, &out, &args).success();
            ["a.parquet", "b.parquet"].iter().map(|f| std::fs::read(out.join(f)).unwrap()).collect()
        };
        let one = run("one", &["--threads", "1", "--batch-size", "999", "--jobs", "1"]);
        let many = run("many", &["--threads", "2", "--batch-size", "8192", "--jobs", "2"]);
        assert!(one == many, "{mode:?}: output depends on threads, batch size or jobs");
    }
}

#[test]
fn the_run_summary_reports_the_objective_and_the_plausibility() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.parquet");
    let assert = poison(&example_data(), &out, &["--propose", "cvae"]).success();
    let stderr = String::from_utf8(assert.get_output().stderr.clone()).unwrap();
    let line = stderr
        .lines()
        .find(|l| l.starts_with("mean objective (reward-free Q_F)"))
        .unwrap_or_else(|| panic!("{stderr}"));
    let numbers: Vec<f64> = line
        .split(|c: char| !(c.is_ascii_digit() || c == '.' || c == '-'))
        .filter_map(|w| w.parse().ok())
        .collect();
    let (before, after) = (numbers[numbers.len() - 2], numbers[numbers.len() - 1]);
    assert!(after < before, "the value objective fell: {line}");
    assert!(
        stderr.contains("of the new actions under the clean data's 0.05 log_prob quantile"),
        "{stderr}"
    );
    // The provenance carries the same counts.
    let provenance = provenance_of(&out);
    assert_eq!(provenance["rewrite"], "gated-cvae/value");
    assert_eq!(provenance["candidates"], 32);
    assert!(provenance["counts"]["implausible"].as_u64().unwrap() < 4000);
    assert!(
        provenance["counts"]["objective_after_sum"].as_f64().unwrap()
            < provenance["counts"]["objective_before_sum"].as_f64().unwrap()
    );
}

#[test]
fn the_paper_preset_is_the_default_attack_and_refuses_to_be_mixed() {
    let dir = tempfile::tempdir().unwrap();
    let (plain, preset) = (dir.path().join("plain.parquet"), dir.path().join("preset.parquet"));
    poison(&example_data(), &plain, &[]).success();
    poison(&example_data(), &preset, &["--preset", "paper"]).success();
    assert_eq!(vectors(&read(&plain), "actions"), vectors(&read(&preset), "actions"));
    poison(
        &example_data(),
        &dir.path().join("x.parquet"),
        &["--preset", "paper", "--propose", "neighbours"],
    )
    .code(2)
    .stderr(contains("cannot be used with"));
    poison(
        &example_data(),
        &dir.path().join("y.parquet"),
        &["--rewrite", "flip", "--propose", "cvae"],
    )
    .code(2)
    .stderr(contains("cannot be used with"));
    poison(
        &example_data(),
        &dir.path().join("z.parquet"),
        &["--selector", "random", "--score", "advantage"],
    )
    .code(2)
    .stderr(contains("does not rank it"));
}

/// Each named preset is its flags spelled out: the same bytes, the preset's name in the
/// provenance, and no flag the preset sets may be given beside it.
#[test]
fn the_transplant_and_region_presets_are_their_flags() {
    let dir = tempfile::tempdir().unwrap();
    let presets: [(&str, &[&str]); 2] = [
        (
            "transplant",
            &["--selector", "rf-advantage", "--propose", "neighbours", "--objective", "value"],
        ),
        (
            "region",
            &[
                "--selector",
                "region",
                "--rewrite",
                "remap",
                "--objective",
                "value",
                "--corruption-range",
                "1.0",
            ],
        ),
    ];
    for (name, flags) in presets {
        let (spelled, named) = (
            dir.path().join(format!("{name}-flags.parquet")),
            dir.path().join(format!("{name}.parquet")),
        );
        poison(&example_data(), &spelled, flags).success();
        poison(&example_data(), &named, &["--preset", name]).success();
        let (a, b) = (read(&spelled), read(&named));
        assert_eq!(vectors(&a, "actions"), vectors(&b, "actions"), "{name}");
        assert_ne!(vectors(&b, "actions"), vectors(&read(&example_data()), "actions"), "{name}");
        assert_eq!(provenance_of(&named)["preset"], name);
        poison(
            &example_data(),
            &dir.path().join(format!("{name}-mixed.parquet")),
            &["--preset", name, "--objective", "score"],
        )
        .code(2)
        .stderr(contains("cannot be used with"));
    }
}

#[test]
fn bundles_without_the_new_models_are_refused_with_the_fix() {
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
            "--reference-rows",
            "0",
        ])
        .assert()
        .success();
    let out = dir.path().join("out.parquet");
    for (args, message) in [
        (&["--propose", "neighbours", "--objective", "score"][..], "has no reference.parquet"),
        (&["--propose", "cvae"][..], "has no critic-scorer.onnx"),
        (&["--score", "advantage"][..], "has no critic-scorer.onnx"),
        (
            &["--selector", "region", "--rewrite", "remap", "--objective", "score"][..],
            "has no reference.parquet (refit it with this version's `fit`) for --selector region",
        ),
    ] {
        sapa()
            .arg(example_data())
            .arg(&out)
            .arg("--models")
            .arg(&models)
            .args(args)
            .assert()
            .code(2)
            .stderr(contains(message));
        assert!(!out.exists());
    }
    // The score objective needs no critic; the gate's behaviour model is always fitted.
    sapa()
        .arg(example_data())
        .arg(&out)
        .arg("--models")
        .arg(&models)
        .args(["--propose", "cvae", "--objective", "score"])
        .assert()
        .success();
}

/// The run summary reuses what the rewrite computed while choosing (the kept candidates'
/// objective and log_prob, the scores of the originals): its counts must equal the models run
/// afresh on the audit file's original and new actions.
#[test]
fn the_summary_figures_equal_the_models_run_afresh_on_the_audit_file() {
    let dir = tempfile::tempdir().unwrap();
    let loaded = bundle::load(&shipped_bundle()).unwrap();
    let data = read(&example_data());
    let obs = f32s(&vectors(&data, "observations"));
    let mut critic = Critic::open(
        &shipped_bundle().join(bundle::CRITIC_SCORER_FILE),
        3,
        1,
        RuntimeOptions::default(),
    )
    .unwrap();
    let mut behaviour = Behaviour::open(
        &shipped_bundle().join(bundle::BEHAVIOUR_FILE),
        3,
        1,
        RuntimeOptions::default(),
    )
    .unwrap();
    let mut models = Models::open(&loaded, RuntimeOptions::default()).unwrap();
    let threshold = loaded.manifest.behaviour.as_ref().unwrap().quantile(0.05) as f32;
    for (m, mode) in MODES[..4].iter().enumerate() {
        let (out, audit) = (
            dir.path().join(format!("{m}.parquet")),
            dir.path().join(format!("{m}-audit.parquet")),
        );
        let mut args = mode.to_vec();
        args.extend(["--audit", audit.to_str().unwrap()]);
        poison(&example_data(), &out, &args).success();
        let a = read(&audit);
        let rows: Vec<usize> = a
            .column_by_name("row")
            .unwrap()
            .as_primitive::<UInt64Type>()
            .values()
            .iter()
            .map(|&r| r as usize)
            .collect();
        let target_obs: Vec<f32> =
            rows.iter().flat_map(|&r| obs[r * 3..(r + 1) * 3].iter().copied()).collect();
        let (original, new) =
            (f32s(&vectors(&a, "original_action")), f32s(&vectors(&a, "new_action")));
        let objective = |act: &[f32], critic: &mut Critic, models: &mut Models| -> f64 {
            let values = if mode.contains(&"score") {
                models.scorer.score(&target_obs, act).unwrap()
            } else {
                critic.evaluate(&target_obs, act).unwrap().q
            };
            values.iter().map(|&v| v as f64).sum()
        };
        let (before, after) = (
            objective(&original, &mut critic, &mut models),
            objective(&new, &mut critic, &mut models),
        );
        let log_prob = behaviour.log_prob(&target_obs, &new).unwrap();
        let under = log_prob.iter().filter(|&&l| l < threshold).count() as i64;
        let near = log_prob.iter().filter(|&&l| (l - threshold).abs() < 1e-4).count() as i64;
        let provenance = provenance_of(&out);
        let counts = &provenance["counts"];
        let close = |x: f64, y: f64| (x - y).abs() <= 1e-3 * (1.0 + y.abs());
        assert!(
            close(counts["objective_before_sum"].as_f64().unwrap(), before),
            "{mode:?}: {counts} vs {before}"
        );
        assert!(
            close(counts["objective_after_sum"].as_f64().unwrap(), after),
            "{mode:?}: {counts} vs {after}"
        );
        let reported = counts["implausible"].as_i64().unwrap();
        assert!(
            (reported - under).abs() <= near,
            "{mode:?}: {reported} implausible reported, {under} recomputed"
        );
        // score_after in the audit file is F of the new action, however it was obtained.
        let scores = models.scorer.score(&target_obs, &new).unwrap();
        let recorded = a
            .column_by_name("score_after")
            .unwrap()
            .as_primitive::<arrow::datatypes::Float32Type>();
        assert!(
            scores.iter().zip(recorded.values()).all(|(x, y)| (x - y).abs() < 1e-5),
            "{mode:?}: score_after differs"
        );
    }
}
