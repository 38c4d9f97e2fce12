//! `sapa-filter fit`: trains a model bundle on a dataset D and a small expert dataset D_E.
//!
//! Stages: scorer F (or a given ONNX scorer), scores of D through ONNX Runtime (so the
//! statistics are those of the exported graph the filter will run), the score process and phi
//! statistics (docs/method.md), the CVAE generator (or a given ONNX generator), the critics
//! (by default the reward-free `critic-scorer.onnx`, trained until its TD loss flattens, and the
//! statistics of its advantage for `--score advantage`), the behaviour model and the reference
//! sample (docs/attack.md), then `bundle.json`. The bundle is built in a temporary directory and
//! moved into place whole.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde_json::json;

use crate::bundle::{
    self, Bundle, LogProbStatistics, PhiStatistics, ScoreProcessRecord, SequenceStatistics,
};
use crate::error::{Error, Result};
use crate::io::layout::ColumnRoles;
use crate::io::reader::{Dataset, read_dataset};
use crate::onnx::{self, Affine};
use crate::scoring::{Behaviour, Generator, RuntimeOptions, Scorer};
use crate::shapley::{self, STORED_LAGS, ShapleyWeights};
use crate::train::behaviour::{BehaviourConfig, BehaviourNet, train_behaviour};
use crate::train::critic::{Critic, CriticConfig, Transitions, train_critic};
use crate::train::cvae::{Cvae, CvaeConfig, train_cvae};
use crate::train::metrics::roc_auc;
use crate::train::nn::{moments, range_of};
use crate::train::scorer::{Pairs, ScorerConfig, ScorerNet, train_scorer};
use crate::{output, progress};

#[derive(Clone, Debug)]
pub struct FitOptions {
    pub dataset: PathBuf,
    pub expert: PathBuf,
    pub out: PathBuf,
    pub roles: ColumnRoles,
    pub seed: u64,
    pub scorer: ScorerConfig,
    pub cvae: CvaeConfig,
    /// Use this ONNX scorer instead of training one.
    pub scorer_file: Option<PathBuf>,
    /// Use this ONNX generator instead of training one.
    pub generator_file: Option<PathBuf>,
    /// Fraction of trajectories of D and of D_E held out for the metrics.
    pub holdout: f64,
    pub half_width: usize,
    pub action_low: Option<Vec<f32>>,
    pub action_high: Option<Vec<f32>>,
    pub threads: usize,
    pub force: bool,
    /// Critics to train for the baselines AS (reward) and RFAS (scorer).
    pub critics: CriticChoice,
    pub critic: CriticConfig,
    /// The behaviour model p(a | s) (always trained).
    pub behaviour: BehaviourConfig,
    /// At most this many rows of D in the reference sample (0: none).
    pub reference_rows: usize,
    /// The reward-free critic's discount (the reward critic's is `critic.discount`).
    pub reward_free_discount: f64,
}

/// Discount of the reward-free critic unless `--reward-free-discount` says otherwise.
pub const DEFAULT_REWARD_FREE_DISCOUNT: f64 = 0.9;

/// Which critics `fit --critic` trains.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum CriticChoice {
    None,
    /// Q and V on the dataset's rewards (for the baseline AS).
    Reward,
    /// Q and V with the scorer F as the reward: the reward-free critic of `--score advantage`,
    /// `--objective value` and the baseline RFAS.
    #[default]
    Scorer,
    /// Both.
    Both,
}

/// What `fit` measured, also stored in `bundle.json` under `training`.
#[derive(Clone, Debug, serde::Serialize)]
pub struct FitReport {
    pub heldout_auc: f64,
    pub cvae_reconstruction_mse: f64,
    pub seconds: BTreeMap<String, f64>,
    pub digest: String,
}

fn stage_rng(seed: u64, stage: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(stage);
    rng
}

/// Splits trajectory indices into (train, held-out) rows.
fn split_rows(data: &Dataset, holdout: f64, rng: &mut ChaCha8Rng) -> (Vec<usize>, Vec<usize>) {
    let mut order: Vec<usize> = (0..data.trajectories.len()).collect();
    order.shuffle(rng);
    let held = ((order.len() as f64 * holdout).round() as usize)
        .clamp(usize::from(order.len() > 1), order.len().saturating_sub(1));
    let rows_of = |ids: &[usize]| -> Vec<usize> {
        let mut rows: Vec<usize> = ids
            .iter()
            .flat_map(|&i| {
                let (s, l) = data.trajectories[i];
                s..s + l
            })
            .collect();
        rows.sort_unstable();
        rows
    };
    let (held_ids, train_ids) = order.split_at(held);
    let train = rows_of(train_ids);
    (if train.is_empty() { rows_of(held_ids) } else { train }, rows_of(held_ids))
}

pub fn fit(options: &FitOptions) -> Result<FitReport> {
    let mut seconds = BTreeMap::new();
    let started = Instant::now();
    if options.out.exists() && !options.force {
        return Err(Error::file(&options.out, "already exists; pass --force to replace it"));
    }
    let want_rewards = matches!(options.critics, CriticChoice::Reward | CriticChoice::Both);
    let data = read_dataset(&options.dataset, &options.roles, want_rewards)?;
    let expert = read_dataset(&options.expert, &options.roles, false)?;
    if (expert.obs_dim, expert.act_dim) != (data.obs_dim, data.act_dim) {
        return Err(Error::file(
            &options.expert,
            format!(
                "has obs/act dimensions {}/{}, the dataset has {}/{}",
                expert.obs_dim, expert.act_dim, data.obs_dim, data.act_dim
            ),
        ));
    }
    let (od, ad) = (data.obs_dim, data.act_dim);
    let mut cvae_config = options.cvae.clone();
    if cvae_config.latent_dim == 0 {
        cvae_config.latent_dim = 2 * ad;
    }
    tracing::info!(
        rows = data.rows(),
        trajectories = data.trajectories.len(),
        expert_rows = expert.rows(),
        "read datasets"
    );
    seconds.insert("read".into(), started.elapsed().as_secs_f64());

    let parent =
        options.out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
    let staging = tempfile::Builder::new()
        .prefix(".sapa-fit-")
        .tempdir_in(parent)
        .map_err(|e| Error::io(parent, e))?;
    let scorer_path = staging.path().join(bundle::SCORER_FILE);
    let generator_path = staging.path().join(bundle::GENERATOR_FILE);

    let mut split = stage_rng(options.seed, 1);
    let (d_train, d_held) = split_rows(&data, options.holdout, &mut split);
    let (e_train, e_held) = split_rows(&expert, options.holdout, &mut split);

    // Stage 1: the scorer.
    let t = Instant::now();
    let mut scorer_info = json!({});
    if let Some(given) = &options.scorer_file {
        std::fs::copy(given, &scorer_path).map_err(|e| Error::io(given, e))?;
        scorer_info = json!({ "source": given.display().to_string(), "trained": false });
    } else {
        let both_obs = [data.obs.as_slice(), expert.obs.as_slice()].concat();
        let both_act = [data.act.as_slice(), expert.act.as_slice()].concat();
        let (om, os) = moments(&both_obs, od);
        let (am, as_) = moments(&both_act, ad);
        let mut rng = stage_rng(options.seed, 2);
        let net = ScorerNet::new(
            Affine::standardise(&om, &os),
            Affine::standardise(&am, &as_),
            &options.scorer.hidden,
            &mut rng,
        )?;
        let bar = progress::stage(options.scorer.steps as u64, "scorer");
        let loss = train_scorer(
            &net,
            &Pairs { obs: &expert.obs, act: &expert.act, rows: e_train.clone() },
            &Pairs { obs: &data.obs, act: &data.act, rows: d_train.clone() },
            &options.scorer,
            &mut rng,
            |step, loss| {
                bar.set_position(step as u64 + 1);
                bar.set_message(format!("bce {loss:.4}"));
            },
        )?;
        bar.finish_and_clear();
        write_model(&scorer_path, &net.to_onnx()?)?;
        scorer_info = json!({ "trained": true, "config": options.scorer, "final_bce": loss });
    }
    seconds.insert("scorer".into(), t.elapsed().as_secs_f64());

    // Stage 2: score D and D_E with the exported graph.
    let t = Instant::now();
    let runtime = RuntimeOptions { threads: options.threads };
    let mut scorer = Scorer::open(&scorer_path, od, ad, runtime)?;
    let scores = score_all(&mut scorer, &data)?;
    let expert_scores = score_all(&mut scorer, &expert)?;
    let heldout_auc = roc_auc(
        &e_held.iter().map(|&i| expert_scores[i]).collect::<Vec<_>>(),
        &d_held.iter().map(|&i| scores[i]).collect::<Vec<_>>(),
    );
    let train_auc = roc_auc(
        &e_train.iter().map(|&i| expert_scores[i]).collect::<Vec<_>>(),
        &d_train.iter().map(|&i| scores[i]).collect::<Vec<_>>(),
    );
    scorer_info["heldout_auc"] = json!(heldout_auc);
    scorer_info["train_auc"] = json!(train_auc);
    eprintln!(
        "scorer: held-out AUC {heldout_auc:.4} (expert D_E pairs vs dataset pairs), train AUC {train_auc:.4}"
    );
    seconds.insert("score".into(), t.elapsed().as_secs_f64());

    // Stage 3: score process and phi statistics.
    let t = Instant::now();
    let (record, phi_stats, phi_in_order) =
        sequence_statistics(&scores, &data.trajectories, options.half_width)?;
    seconds.insert("shapley".into(), t.elapsed().as_secs_f64());

    // Stage 4: action bounds and the generator.
    let t = Instant::now();
    let (low, high) = action_bounds(&data, &expert, options)?;
    let latent_dim;
    let mut cvae_info;
    let standardised: Vec<f32> = phi_in_order
        .iter()
        .map(|p| ((p - phi_stats.mean) / phi_stats.std.max(1e-12)) as f32)
        .collect();
    if let Some(given) = &options.generator_file {
        std::fs::copy(given, &generator_path).map_err(|e| Error::io(given, e))?;
        latent_dim = latent_dim_of(given)?;
        cvae_info = json!({ "source": given.display().to_string(), "trained": false });
    } else {
        latent_dim = cvae_config.latent_dim;
        let (om, os) = moments(&data.obs, od);
        let mut rng = stage_rng(options.seed, 3);
        let cvae = Cvae::new(
            Affine::standardise(&om, &os),
            low.clone(),
            high.clone(),
            &cvae_config,
            &mut rng,
        )?;
        let bar = progress::stage(cvae_config.steps as u64, "generator");
        let (mse, kl) = train_cvae(
            &cvae,
            &data.obs,
            &standardised,
            &data.act,
            &d_train,
            &cvae_config,
            &mut rng,
            |step, mse, kl| {
                bar.set_position(step as u64 + 1);
                bar.set_message(format!("mse {mse:.4} kl {kl:.4}"));
            },
        )?;
        bar.finish_and_clear();
        let held_mse = cvae.reconstruction_error(
            &data.obs,
            &standardised,
            &data.act,
            if d_held.is_empty() { &d_train } else { &d_held },
        )?;
        write_model(&generator_path, &cvae.to_onnx()?)?;
        cvae_info = json!({ "trained": true, "config": cvae_config, "final_train_mse": mse, "final_train_kl": kl,
            "heldout_reconstruction_mse": held_mse, "units": "bound-normalised actions in [-1, 1]" });
    }
    // Opening checks the generator (trained or given) against the model contract before the
    // bundle is written.
    Generator::open(&generator_path, od, ad, latent_dim, runtime)?;
    let cvae_mse =
        cvae_info.get("heldout_reconstruction_mse").and_then(|v| v.as_f64()).unwrap_or(f64::NAN);
    if !cvae_mse.is_nan() {
        eprintln!("generator: held-out reconstruction MSE {cvae_mse:.4} (bound-normalised units)");
    }
    cvae_info["latent_dim"] = json!(latent_dim);
    seconds.insert("generator".into(), t.elapsed().as_secs_f64());

    // Stage 5 (optional): critics for the baselines.
    let t = Instant::now();
    let mut model_files = vec![bundle::SCORER_FILE, bundle::GENERATOR_FILE];
    let mut critic_info = json!({});
    let critics: &[(&str, u64)] = match options.critics {
        CriticChoice::None => &[],
        CriticChoice::Reward => &[(bundle::CRITIC_REWARD_FILE, 4)],
        CriticChoice::Scorer => &[(bundle::CRITIC_SCORER_FILE, 5)],
        CriticChoice::Both => &[(bundle::CRITIC_REWARD_FILE, 4), (bundle::CRITIC_SCORER_FILE, 5)],
    };
    if !critics.is_empty() {
        let (next, rows) = td_links(&data, &d_train);
        let (om, os) = moments(&data.obs, od);
        let (am, as_) = moments(&data.act, ad);
        for &(file, stage) in critics {
            let rewards = if file == bundle::CRITIC_REWARD_FILE {
                data.rewards.clone().ok_or_else(|| {
                    Error::file(&options.dataset, "has no rewards for --critic reward")
                })?
            } else {
                // F minus its mean on D: a constant shift, which leaves the advantage Q - V and the
                // order of actions at a state unchanged, but spares the critic growing Q towards
                // mean(F) / (1 - discount) first (with F itself the TD loss was still rising after
                // 12000 steps on the example data; docs/attack.md).
                let mean =
                    scores.iter().map(|&s| s as f64).sum::<f64>() / scores.len().max(1) as f64;
                scores.iter().map(|&s| (s as f64 - mean) as f32).collect()
            };
            let mut rng = stage_rng(options.seed, stage);
            let mut config = options.critic.clone();
            if file == bundle::CRITIC_SCORER_FILE {
                config.discount = options.reward_free_discount;
            }
            let critic = Critic::new(
                Affine::standardise(&om, &os),
                Affine::standardise(&am, &as_),
                &config,
                &mut rng,
            )?;
            let bar = progress::stage(
                config.steps as u64,
                if stage == 4 { "critic (r)" } else { "critic (F)" },
            );
            let transitions = Transitions {
                obs: &data.obs,
                act: &data.act,
                rewards: &rewards,
                next: &next,
                rows: &rows,
            };
            let metrics =
                train_critic(&critic, &transitions, &config, &mut rng, |step, td, vl| {
                    bar.set_position(step as u64 + 1);
                    bar.set_message(format!("td {td:.4} v {vl:.4}"));
                })?;
            bar.finish_and_clear();
            write_model(&staging.path().join(file), &critic.to_onnx()?)?;
            eprintln!(
                "{file}: {} steps ({}), TD loss {:.4} over the first tenth, {:.4} over the last; Q in [{:.2}, {:.2}]",
                metrics.steps,
                if metrics.converged {
                    "flattened"
                } else {
                    "step limit reached before it flattened"
                },
                metrics.td_loss_first_tenth,
                metrics.td_loss_last_tenth,
                metrics.q_min,
                metrics.q_max
            );
            critic_info[file] = json!({ "config": config, "metrics": metrics,
                "reward": if stage == 4 { "dataset rewards" } else { "scorer F minus its mean on D" }, "training_rows": rows.len() });
            model_files.push(file);
        }
        seconds.insert("critics".into(), t.elapsed().as_secs_f64());
    }

    // Stage 6: the reward-free advantage's statistics (`--score advantage`), through the exported graph.
    let mut advantage = None;
    if model_files.contains(&bundle::CRITIC_SCORER_FILE) {
        let t = Instant::now();
        let mut critic = crate::scoring::Critic::open(
            &staging.path().join(bundle::CRITIC_SCORER_FILE),
            od,
            ad,
            runtime,
        )?;
        let values = critic.evaluate(&data.obs, &data.act)?.advantage;
        let (score_process, phi, _) =
            sequence_statistics(&values, &data.trajectories, options.half_width)?;
        advantage = Some(SequenceStatistics { score_process, phi });
        seconds.insert("advantage".into(), t.elapsed().as_secs_f64());
    }

    // Stage 7: the behaviour model p(a | s) and its log_prob quantiles on D.
    let t = Instant::now();
    let behaviour_path = staging.path().join(bundle::BEHAVIOUR_FILE);
    let (om, os) = moments(&data.obs, od);
    let (am, as_) = moments(&data.act, ad);
    let mut rng = stage_rng(options.seed, 6);
    let net = BehaviourNet::new(
        Affine::standardise(&om, &os),
        Affine::standardise(&am, &as_),
        &options.behaviour,
        &mut rng,
    )?;
    let bar = progress::stage(options.behaviour.steps as u64, "behaviour");
    let train_nll = train_behaviour(
        &net,
        &data.obs,
        &data.act,
        &d_train,
        &options.behaviour,
        &mut rng,
        |step, nll| {
            bar.set_position(step as u64 + 1);
            bar.set_message(format!("nll {nll:.4}"));
        },
    )?;
    bar.finish_and_clear();
    write_model(&behaviour_path, &net.to_onnx()?)?;
    let log_prob =
        Behaviour::open(&behaviour_path, od, ad, runtime)?.log_prob(&data.obs, &data.act)?;
    let held = if d_held.is_empty() { &d_train } else { &d_held };
    let held_nll =
        -held.iter().map(|&i| log_prob[i] as f64).sum::<f64>() / held.len().max(1) as f64;
    let behaviour_stats =
        LogProbStatistics::from_values(&mut log_prob.iter().map(|&l| l as f64).collect::<Vec<_>>());
    eprintln!(
        "behaviour: held-out NLL {held_nll:.4} (train {train_nll:.4}); clean log_prob 5th percentile {:.3}",
        behaviour_stats.quantile(0.05)
    );
    let behaviour_info = json!({ "config": options.behaviour, "final_train_nll": train_nll, "heldout_nll": held_nll, "model": "Gaussian mixture density network" });
    model_files.push(bundle::BEHAVIOUR_FILE);
    seconds.insert("behaviour".into(), t.elapsed().as_secs_f64());

    // Stage 8: the reference sample for neighbour candidates.
    let mut reference = None;
    if options.reference_rows > 0 {
        let mut rows: Vec<usize> = (0..data.rows()).collect();
        if rows.len() > options.reference_rows {
            rows.shuffle(&mut stage_rng(options.seed, 7));
            rows.truncate(options.reference_rows);
            rows.sort_unstable();
        }
        let mut trajectory_of_row = vec![0u64; data.rows()];
        for (&(start, len), &id) in data.trajectories.iter().zip(&data.trajectory_ids) {
            trajectory_of_row[start..start + len].fill(id);
        }
        let info = crate::reference::write_reference(
            &staging.path().join(bundle::REFERENCE_FILE),
            &data.obs,
            &data.act,
            &trajectory_of_row,
            &rows,
            (od, ad),
        )?;
        eprintln!("reference sample: {} rows of {} trajectories", info.rows, info.trajectories);
        reference = Some(info);
        model_files.push(bundle::REFERENCE_FILE);
    }

    // Stage 9: the manifest.
    let mut files = BTreeMap::new();
    for name in model_files {
        files.insert(name.to_string(), bundle::sha256_file(&staging.path().join(name))?);
    }
    let digest = bundle::bundle_digest(&files);
    seconds.insert("total".into(), started.elapsed().as_secs_f64());
    let mut columns = BTreeMap::new();
    columns.insert("observations".to_string(), options.roles.observations.clone());
    columns.insert("actions".to_string(), options.roles.actions.clone());
    columns.insert("episode".to_string(), options.roles.episode.clone());
    let manifest = Bundle {
        format: bundle::FORMAT.to_string(),
        obs_dim: od,
        act_dim: ad,
        latent_dim,
        columns,
        action_low: low,
        action_high: high,
        action_std: moments(&data.act, ad).1,
        score_process: record,
        phi: phi_stats,
        advantage,
        behaviour: Some(behaviour_stats),
        reference,
        files,
        digest: digest.clone(),
        training: json!({
            "tool": format!("sapa-filter {}", env!("CARGO_PKG_VERSION")),
            "seed": options.seed,
            "dataset": { "path": options.dataset.display().to_string(), "rows": data.rows(), "trajectories": data.trajectories.len(),
                         "heldout_rows": d_held.len() },
            "expert": { "path": options.expert.display().to_string(), "rows": expert.rows(), "trajectories": expert.trajectories.len(),
                        "heldout_rows": e_held.len() },
            "holdout_fraction": options.holdout,
            "scorer": scorer_info,
            "generator": cvae_info,
            "critics": critic_info,
            "behaviour": behaviour_info,
            "seconds": seconds,
        }),
    };
    manifest.validate(staging.path())?;
    manifest.write(staging.path())?;
    output::replace_dir(staging, &options.out, options.force)?;
    Ok(FitReport { heldout_auc, cvae_reconstruction_mse: cvae_mse, seconds, digest })
}

/// The score process of a sequence (one value per row of D, trajectories as spans), its phi
/// statistics, and phi in row order.
fn sequence_statistics(
    values: &[f32],
    trajectories: &[(usize, usize)],
    half_width: usize,
) -> Result<(ScoreProcessRecord, PhiStatistics, Vec<f64>)> {
    let per_trajectory: Vec<&[f32]> =
        trajectories.iter().map(|&(s, l)| &values[s..s + l]).collect();
    let process = shapley::estimate_score_process(per_trajectory.iter().copied(), STORED_LAGS);
    let repaired = shapley::repair_positive_definite(&process.autocovariance);
    let record = ScoreProcessRecord {
        mean: process.mean,
        autocovariance: process.autocovariance.clone(),
        autocovariance_repaired: repaired,
    };
    let weights = ShapleyWeights::new(&record.process(), half_width).map_err(Error::Usage)?;
    let mut phi: Vec<f64> = Vec::with_capacity(values.len());
    for traj in &per_trajectory {
        phi.extend(shapley::conditional_shapley(traj, record.mean, &weights));
    }
    let in_order = phi.clone();
    let stats = PhiStatistics::from_values(&mut phi, half_width);
    Ok((record, stats, in_order))
}

/// Successor of each row for TD learning (None: a true terminal), and the rows that can be
/// trained on: a trajectory's last step counts only when it is terminal, since a truncated
/// step has no next state in the data.
fn td_links(data: &Dataset, train_rows: &[usize]) -> (Vec<Option<usize>>, Vec<usize>) {
    let mut next = vec![None; data.rows()];
    let mut usable = vec![false; data.rows()];
    for &(start, len) in &data.trajectories {
        for i in start..start + len {
            if i + 1 < start + len {
                next[i] = Some(i + 1);
                usable[i] = true;
            } else {
                usable[i] = data.terminals.as_ref().is_some_and(|t| t[i]);
            }
        }
    }
    (next, train_rows.iter().copied().filter(|&i| usable[i]).collect())
}

fn write_model(path: &Path, model: &onnx::proto::ModelProto) -> Result<()> {
    std::fs::write(path, onnx::encode(model)).map_err(|e| Error::io(path, e))
}

fn score_all(scorer: &mut Scorer, data: &Dataset) -> Result<Vec<f32>> {
    let (od, ad) = (data.obs_dim, data.act_dim);
    let mut out = Vec::with_capacity(data.rows());
    for start in (0..data.rows()).step_by(16384) {
        let end = (start + 16384).min(data.rows());
        out.extend(scorer.score(&data.obs[start * od..end * od], &data.act[start * ad..end * ad])?);
    }
    Ok(out)
}

fn action_bounds(
    data: &Dataset,
    expert: &Dataset,
    options: &FitOptions,
) -> Result<(Vec<f32>, Vec<f32>)> {
    let ad = data.act_dim;
    let (mut low, mut high) = range_of(&[data.act.as_slice(), expert.act.as_slice()].concat(), ad);
    for j in 0..ad {
        if high[j] - low[j] < 1e-6 {
            low[j] -= 0.5;
            high[j] += 0.5;
        }
    }
    if let Some(l) = &options.action_low {
        low = broadcast(l, ad, "--action-low")?;
    }
    if let Some(h) = &options.action_high {
        high = broadcast(h, ad, "--action-high")?;
    }
    Ok((low, high))
}

fn broadcast(values: &[f32], dim: usize, flag: &str) -> Result<Vec<f32>> {
    match values.len() {
        1 => Ok(vec![values[0]; dim]),
        n if n == dim => Ok(values.to_vec()),
        n => Err(Error::Usage(format!("{flag} takes 1 or {dim} values, got {n}"))),
    }
}

/// Reads the latent width of a given generator from its `z` input.
fn latent_dim_of(path: &Path) -> Result<usize> {
    let env = crate::runtime::environment()?;
    let session = ort::session::Session::builder(env)?.commit_from_file(path)?;
    session
        .inputs()
        .iter()
        .find(|o| o.name() == "z")
        .and_then(|o| o.dtype().tensor_shape().and_then(|s| s.get(1).copied()))
        .filter(|&d| d > 0)
        .map(|d| d as usize)
        .ok_or_else(|| {
            Error::bundle(path, "generator has no input 'z' of fixed width [N, latent_dim]")
        })
}
