//! Model bundles: ONNX written by the project runs in ONNX Runtime exactly as candle computes it,
//! bundles round-trip, mismatches are refused, and the shipped pendulum scorer separates expert
//! from medium pairs.

use std::path::Path;

use crate::common::*;
use predicates::str::contains;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sapa_filter::bundle;
use sapa_filter::onnx::{self, Affine};
use sapa_filter::scoring::{Critic, Generator, RuntimeOptions, Scorer};
use sapa_filter::train::cvae::{Cvae, CvaeConfig};
use sapa_filter::train::metrics::roc_auc;
use sapa_filter::train::nn::MlpNet;
use sapa_filter::train::scorer::ScorerNet;

fn random(rng: &mut ChaCha8Rng, n: usize, scale: f32) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-scale..scale)).collect()
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

fn save(dir: &Path, name: &str, model: &onnx::proto::ModelProto) -> std::path::PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, onnx::encode(model)).unwrap();
    path
}

#[test]
fn onnx_graphs_match_candle_forward_passes() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let (od, ad, rows) = (11, 3, 513);
    let obs_norm = Affine::standardise(
        &random(&mut rng, od, 1.0),
        &random(&mut rng, od, 1.0).iter().map(|v| v.abs() + 0.1).collect::<Vec<_>>(),
    );
    let act_norm = Affine::standardise(&random(&mut rng, ad, 0.5), &vec![0.7; ad]);
    let obs = random(&mut rng, rows * od, 3.0);
    let act = random(&mut rng, rows * ad, 1.0);

    let scorer = ScorerNet::new(obs_norm.clone(), act_norm.clone(), &[256, 256], &mut rng).unwrap();
    let path = save(dir.path(), "scorer.onnx", &scorer.to_onnx().unwrap());
    let ort_scores =
        Scorer::open(&path, od, ad, RuntimeOptions::default()).unwrap().score(&obs, &act).unwrap();
    let diff = max_abs_diff(&ort_scores, &scorer.scores(&obs, &act).unwrap());
    assert!(diff <= 1e-5, "scorer differs by {diff}");

    let config = CvaeConfig {
        hidden: vec![256, 256],
        latent_dim: 6,
        beta: 0.5,
        steps: 0,
        batch_size: 8,
        learning_rate: 1e-3,
    };
    let cvae =
        Cvae::new(obs_norm.clone(), vec![-1.0, -2.0, 0.0], vec![1.0, 2.0, 0.5], &config, &mut rng)
            .unwrap();
    let path = save(dir.path(), "generator.onnx", &cvae.to_onnx().unwrap());
    let value = random(&mut rng, rows, 2.0);
    let z = random(&mut rng, rows * 6, 2.0);
    let ort_actions = Generator::open(&path, od, ad, 6, RuntimeOptions::default())
        .unwrap()
        .generate(&obs, &value, &z)
        .unwrap();
    let diff = max_abs_diff(&ort_actions, &cvae.decode(&obs, &value, &z).unwrap());
    assert!(diff <= 1e-5, "generator differs by {diff}");
    for row in ort_actions.chunks(3) {
        assert!(
            (-1.0..=1.0).contains(&row[0])
                && (-2.0..=2.0).contains(&row[1])
                && (0.0..=0.5).contains(&row[2])
        );
    }

    let q = MlpNet::new(&[od + ad, 64, 1], &mut rng).unwrap();
    let v = MlpNet::new(&[od, 64, 1], &mut rng).unwrap();
    let path = save(
        dir.path(),
        "critic.onnx",
        &onnx::critic_graph(&obs_norm, &act_norm, &q.to_export().unwrap(), &v.to_export().unwrap()),
    );
    let out = Critic::open(&path, od, ad, RuntimeOptions::default())
        .unwrap()
        .evaluate(&obs, &act)
        .unwrap();
    let obs_t = sapa_filter::train::nn::apply_affine(
        &sapa_filter::train::nn::matrix(&obs, od).unwrap(),
        &obs_norm,
    )
    .unwrap();
    let act_t = sapa_filter::train::nn::apply_affine(
        &sapa_filter::train::nn::matrix(&act, ad).unwrap(),
        &act_norm,
    )
    .unwrap();
    let q_c = q
        .forward(&candle_core::Tensor::cat(&[&obs_t, &act_t], 1).unwrap())
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let v_c = v.forward(&obs_t).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!(max_abs_diff(&out.q, &q_c) <= 1e-5);
    let adv: Vec<f32> = q_c.iter().zip(&v_c).map(|(a, b)| a - b).collect();
    assert!(max_abs_diff(&out.advantage, &adv) <= 1e-5);

    // The behaviour model's mixture log-density, column pickers and block sums included.
    let config = sapa_filter::train::behaviour::BehaviourConfig {
        hidden: vec![64, 64],
        components: 4,
        ..Default::default()
    };
    let net = sapa_filter::train::behaviour::BehaviourNet::new(
        obs_norm.clone(),
        act_norm.clone(),
        &config,
        &mut rng,
    )
    .unwrap();
    let path = save(dir.path(), "behaviour.onnx", &net.to_onnx().unwrap());
    let ort_lp = sapa_filter::scoring::Behaviour::open(&path, od, ad, RuntimeOptions::default())
        .unwrap()
        .log_prob(&obs, &act)
        .unwrap();
    let candle_lp = net.log_prob(&obs, &act).unwrap();
    let diff = max_abs_diff(&ort_lp, &candle_lp);
    assert!(
        diff <= 1e-3 * candle_lp.iter().map(|v| v.abs()).fold(1.0, f32::max),
        "behaviour log_prob differs by {diff}"
    );
    assert!(ort_lp.iter().all(|v| v.is_finite()));
}

#[test]
fn shipped_bundle_loads_and_round_trips() {
    let loaded = bundle::load(&shipped_bundle()).unwrap();
    let m = &loaded.manifest;
    assert_eq!((m.obs_dim, m.act_dim, m.latent_dim), (3, 1, 2));
    let dir = tempfile::tempdir().unwrap();
    m.write(dir.path()).unwrap();
    let text = std::fs::read_to_string(dir.path().join("bundle.json")).unwrap();
    let back: bundle::Bundle = serde_json::from_str(&text).unwrap();
    assert_eq!(&back, m);
    let training = &m.training;
    assert!(training["scorer"]["heldout_auc"].as_f64().unwrap() > 0.5);
    assert!(training["generator"]["heldout_reconstruction_mse"].as_f64().is_some());
}

#[test]
fn mismatched_bundles_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let input = example_data();
    let out = dir.path().join("out.parquet");
    let edit = |name: &str, f: &dyn Fn(&mut serde_json::Value)| {
        let b = dir.path().join(name);
        copy_bundle(&b);
        let path = b.join("bundle.json");
        let mut v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        f(&mut v);
        std::fs::write(&path, serde_json::to_string_pretty(&v).unwrap()).unwrap();
        b
    };
    let cases: Vec<(std::path::PathBuf, &str)> = vec![
        (
            edit("dims", &|v| {
                v["obs_dim"] = 4.into();
                v.as_object_mut().unwrap().remove("reference");
            }),
            "input 'obs' must be float32 [N, 4]",
        ),
        (
            edit("reference", &|v| v["reference"]["obs_std"] = serde_json::json!([1.0])),
            "'reference' needs reference.parquet and obs_dim = 3",
        ),
        (
            edit("behaviour", &|v| drop(v.as_object_mut().unwrap().remove("behaviour"))),
            "behaviour.onnx and the 'behaviour' log_prob quantiles come together",
        ),
        (edit("format", &|v| v["format"] = "other/9".into()), "unsupported format"),
        (edit("bounds", &|v| v["action_low"] = serde_json::json!([0.0, 0.0])), "action bounds"),
        (edit("digest", &|v| v["files"]["scorer.onnx"] = "00".into()), "does not match the digest"),
    ];
    for (bundle_dir, message) in cases {
        let assert = sapa().arg(&input).arg(&out).arg("--models").arg(&bundle_dir).assert().code(2);
        let stderr = String::from_utf8(assert.get_output().stderr.clone()).unwrap();
        assert!(stderr.contains(message), "{}: {stderr}", bundle_dir.display());
        assert!(!out.exists());
    }
    // A generator in the scorer's place: names and shapes disagree with the contract.
    let swapped = dir.path().join("swapped");
    copy_bundle(&swapped);
    std::fs::copy(swapped.join("generator.onnx"), swapped.join("scorer.onnx")).unwrap();
    let path = swapped.join("bundle.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let digest = bundle::sha256_file(&swapped.join("scorer.onnx")).unwrap();
    v["files"]["scorer.onnx"] = digest.into();
    let files: std::collections::BTreeMap<String, String> =
        serde_json::from_value(v["files"].clone()).unwrap();
    v["digest"] = bundle::bundle_digest(&files).into();
    std::fs::write(&path, serde_json::to_string(&v).unwrap()).unwrap();
    sapa()
        .arg(&input)
        .arg(&out)
        .arg("--models")
        .arg(&swapped)
        .assert()
        .code(2)
        .stderr(contains("scorer.onnx"));
}

#[test]
fn shipped_scorer_separates_expert_from_medium_pairs() {
    // The example dataset holds medium episodes 0..99 and expert episodes 100..199.
    let data = read(&example_data());
    let obs: Vec<f32> = vectors(&data, "observations").iter().map(|&v| v as f32).collect();
    let act: Vec<f32> = vectors(&data, "actions").iter().map(|&v| v as f32).collect();
    let mut scorer =
        Scorer::open(&shipped_bundle().join("scorer.onnx"), 3, 1, RuntimeOptions::default())
            .unwrap();
    let scores = scorer.score(&obs, &act).unwrap();
    let ids = data.column_by_name("episode_id").unwrap();
    let ids = arrow::array::AsArray::as_primitive::<arrow::datatypes::Int64Type>(ids.as_ref());
    let (mut expert, mut medium) = (Vec::new(), Vec::new());
    for (i, s) in scores.iter().enumerate() {
        if ids.value(i) >= 100 { expert.push(*s) } else { medium.push(*s) }
    }
    let auc = roc_auc(&expert, &medium);
    assert!(auc > 0.9, "expert-vs-medium AUC {auc}");
}

#[test]
fn fit_is_deterministic_and_writes_a_complete_bundle() {
    let dir = tempfile::tempdir().unwrap();
    let mut digests = Vec::new();
    for run in 0..2 {
        let out = dir.path().join(format!("b{run}"));
        fit(&example_data(), &example_expert(), &out)
            .args([
                "--seed",
                "5",
                "--scorer-steps",
                "150",
                "--cvae-steps",
                "150",
                "--scorer-hidden",
                "64,64",
                "--cvae-hidden",
                "64,64",
            ])
            .args(["--critic-steps", "200", "--critic-hidden", "32", "--reference-rows", "5000"])
            .assert()
            .success()
            .stderr(contains("held-out AUC"));
        let loaded = bundle::load(&out).unwrap();
        digests.push(loaded.manifest.digest.clone());
    }
    assert_eq!(digests[0], digests[1], "same data and seed give the same models");
    // The fresh bundle drives the filter.
    let poisoned = dir.path().join("p.parquet");
    sapa()
        .arg(example_data())
        .arg(&poisoned)
        .arg("--models")
        .arg(dir.path().join("b0"))
        .assert()
        .success();
    // An existing bundle is not overwritten without --force.
    fit(&example_data(), &example_expert(), &dir.path().join("b0"))
        .assert()
        .code(2)
        .stderr(contains("already exists"));
}

#[test]
fn fit_wraps_given_onnx_models() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("wrapped");
    fit(&example_data(), &example_expert(), &out)
        .arg("--scorer")
        .arg(shipped_bundle().join("scorer.onnx"))
        .arg("--generator")
        .arg(shipped_bundle().join("generator.onnx"))
        .args(["--critic", "none"])
        .assert()
        .success();
    let wrapped = bundle::load(&out).unwrap().manifest;
    let shipped = bundle::load(&shipped_bundle()).unwrap().manifest;
    for file in ["scorer.onnx", "generator.onnx"] {
        assert_eq!(wrapped.files[file], shipped.files[file], "{file} is used as it is");
    }
    assert_eq!(wrapped.training["scorer"]["trained"], false);
    assert!(
        (wrapped.score_process.mean - shipped.score_process.mean).abs() < 1e-9,
        "statistics recomputed from the same scorer agree"
    );
}

#[test]
fn missing_onnx_runtime_is_one_clear_line() {
    let dir = tempfile::tempdir().unwrap();
    sapa()
        .env("ORT_DYLIB_PATH", dir.path().join("nothing.so"))
        .arg(example_data())
        .arg(dir.path().join("out.parquet"))
        .assert()
        .code(2)
        .stderr(contains("cannot load ONNX Runtime").and(contains("install-onnxruntime.sh")));
}

use predicates::prelude::PredicateBooleanExt;

#[test]
fn model_threads_split_rows_without_changing_any_output() {
    // Rows are cut into chunks of ROWS_PER_RUN and the chunks split between the sessions: odd
    // row counts and more threads than chunks must give the single thread's outputs bit for bit.
    let loaded = bundle::load(&shipped_bundle()).unwrap();
    let m = &loaded.manifest;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let open = |threads| {
        let options = RuntimeOptions { threads };
        let scorer =
            Scorer::open(&loaded.path_of(bundle::SCORER_FILE), m.obs_dim, m.act_dim, options)
                .unwrap();
        let generator = Generator::open(
            &loaded.path_of(bundle::GENERATOR_FILE),
            m.obs_dim,
            m.act_dim,
            m.latent_dim,
            options,
        )
        .unwrap();
        (scorer, generator)
    };
    let (mut scorer_1, mut generator_1) = open(1);
    for threads in [2, 3, 8] {
        let (mut scorer_n, mut generator_n) = open(threads);
        for rows in [
            1,
            sapa_filter::scoring::ROWS_PER_RUN,
            2 * sapa_filter::scoring::ROWS_PER_RUN + 1,
            5003,
        ] {
            let obs = random(&mut rng, rows * m.obs_dim, 2.0);
            let act = random(&mut rng, rows * m.act_dim, 1.0);
            let value = random(&mut rng, rows, 2.0);
            let z = random(&mut rng, rows * m.latent_dim, 2.0);
            let one = scorer_1.score(&obs, &act).unwrap();
            assert_eq!(one.len(), rows);
            assert_eq!(
                one,
                scorer_n.score(&obs, &act).unwrap(),
                "scorer, {threads} threads, {rows} rows"
            );
            let one = generator_1.generate(&obs, &value, &z).unwrap();
            assert_eq!(one.len(), rows * m.act_dim);
            assert_eq!(
                one,
                generator_n.generate(&obs, &value, &z).unwrap(),
                "generator, {threads} threads, {rows} rows"
            );
        }
    }
}
