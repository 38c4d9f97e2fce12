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

use crate::bundle::{self, Bundle, PhiStatistics, ScoreProcessRecord};
use crate::error::{Error, Result};
use crate::io::dataset::{Dataset, read_dataset};
use crate::io::layout::ColumnRoles;
use crate::onnx;
use crate::output;
use crate::scoring::Scorer;
use crate::shapley::{self, STORED_LAGS, ShapleyWeights};
use crate::train::behaviour::BehaviourConfig;
use crate::train::critic::CriticConfig;
use crate::train::cvae::CvaeConfig;
use crate::train::nn::{moments, range_of};
use crate::train::scorer::ScorerConfig;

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

/// Fraction of trajectories held out for the metrics unless `--holdout` says otherwise.
pub const DEFAULT_HOLDOUT: f64 = 0.1;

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

mod stages;

use stages::Fitting;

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

/// Trains the bundle stage by stage into a staging directory beside `options.out`, then moves it
/// into place whole. Each stage draws from its own random stream, so the models do not depend on
/// which other stages ran.
pub fn fit(options: &FitOptions) -> Result<FitReport> {
    let started = Instant::now();
    let mut seconds = BTreeMap::new();
    if options.out.exists() && !options.force {
        return Err(Error::file(&options.out, "already exists; pass --force to replace it"));
    }
    let (data, expert) = read_inputs(options)?;
    seconds.insert("read".into(), started.elapsed().as_secs_f64());
    let staging = staging_dir(&options.out)?;
    let fitting = Fitting::new(options, data, expert, staging.path());

    let mut scorer_info = timed(&mut seconds, "scorer", || fitting.scorer())?;
    let scored = timed(&mut seconds, "score", || fitting.score(&mut scorer_info))?;
    let (record, phi_stats, phi_in_order) = timed(&mut seconds, "shapley", || {
        sequence_statistics(&scored.scores, &fitting.data.trajectories, options.half_width)
    })?;
    let generator =
        timed(&mut seconds, "generator", || fitting.generator(&phi_in_order, &phi_stats))?;
    let mut model_files = vec![bundle::SCORER_FILE, bundle::GENERATOR_FILE];
    let critics = fitting.critics_to_train();
    let critic_info = match critics {
        [] => json!({}),
        _ => timed(&mut seconds, "critics", || {
            fitting.critics(critics, &scored.scores, &mut model_files)
        })?,
    };
    let advantage = (model_files.contains(&bundle::CRITIC_SCORER_FILE))
        .then(|| timed(&mut seconds, "advantage", || fitting.advantage_statistics()))
        .transpose()?;
    let (behaviour_stats, behaviour_info) =
        timed(&mut seconds, "behaviour", || fitting.behaviour())?;
    model_files.push(bundle::BEHAVIOUR_FILE);
    let reference = fitting.reference_sample()?;
    if reference.is_some() {
        model_files.push(bundle::REFERENCE_FILE);
    }

    let (files, digest) = file_digests(staging.path(), &model_files)?;
    seconds.insert("total".into(), started.elapsed().as_secs_f64());
    let training = training_record(
        &fitting,
        StageRecords {
            scorer: scorer_info,
            generator: generator.info,
            critics: critic_info,
            behaviour: behaviour_info,
        },
        &seconds,
    );
    let (od, ad) = fitting.dims();
    let manifest = Bundle {
        format: bundle::FORMAT.to_string(),
        obs_dim: od,
        act_dim: ad,
        latent_dim: generator.latent_dim,
        columns: column_names(&options.roles),
        action_low: generator.low,
        action_high: generator.high,
        action_std: moments(&fitting.data.act, ad).1,
        score_process: record,
        phi: phi_stats,
        advantage,
        behaviour: Some(behaviour_stats),
        reference,
        files,
        digest: digest.clone(),
        training,
    };
    commit(&manifest, staging, options)?;
    Ok(FitReport {
        heldout_auc: scored.heldout_auc,
        cvae_reconstruction_mse: generator.heldout_mse,
        seconds,
        digest,
    })
}

/// Each model file's SHA-256 and the bundle's digest over them.
fn file_digests(dir: &Path, names: &[&str]) -> Result<(BTreeMap<String, String>, String)> {
    let files = names
        .iter()
        .map(|name| Ok((name.to_string(), bundle::sha256_file(&dir.join(name))?)))
        .collect::<Result<BTreeMap<_, _>>>()?;
    let digest = bundle::bundle_digest(&files);
    Ok((files, digest))
}

/// Checks the staged bundle against its manifest, writes `bundle.json` and moves the directory
/// into place whole.
fn commit(manifest: &Bundle, staging: tempfile::TempDir, options: &FitOptions) -> Result<()> {
    manifest.validate(staging.path())?;
    manifest.write(staging.path())?;
    output::replace_dir(staging, &options.out, options.force)
}

/// What each stage recorded about its model, for the manifest's `training`.
struct StageRecords {
    scorer: serde_json::Value,
    generator: serde_json::Value,
    critics: serde_json::Value,
    behaviour: serde_json::Value,
}

/// The manifest's `training`: the tool, the seed, the data each model learned from, each stage's
/// record and its seconds.
fn training_record(
    fitting: &Fitting,
    stages: StageRecords,
    seconds: &BTreeMap<String, f64>,
) -> serde_json::Value {
    let options = fitting.options;
    json!({
        "tool": format!("sapa-filter {}", env!("CARGO_PKG_VERSION")),
        "seed": options.seed,
        "dataset": { "path": options.dataset.display().to_string(), "rows": fitting.data.rows(),
                     "trajectories": fitting.data.trajectories.len(), "heldout_rows": fitting.d_held.len() },
        "expert": { "path": options.expert.display().to_string(), "rows": fitting.expert.rows(),
                    "trajectories": fitting.expert.trajectories.len(), "heldout_rows": fitting.e_held.len() },
        "holdout_fraction": options.holdout,
        "scorer": stages.scorer,
        "generator": stages.generator,
        "critics": stages.critics,
        "behaviour": stages.behaviour,
        "seconds": seconds,
    })
}

/// Runs one stage and records its seconds under `name`.
fn timed<T>(
    seconds: &mut BTreeMap<String, f64>,
    name: &str,
    stage: impl FnOnce() -> Result<T>,
) -> Result<T> {
    let t = Instant::now();
    let out = stage()?;
    seconds.insert(name.into(), t.elapsed().as_secs_f64());
    Ok(out)
}

/// Reads D (with rewards when a reward critic is asked for) and D_E, which must agree in shape.
fn read_inputs(options: &FitOptions) -> Result<(Dataset, Dataset)> {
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
    tracing::info!(
        rows = data.rows(),
        trajectories = data.trajectories.len(),
        expert_rows = expert.rows(),
        "read datasets"
    );
    Ok((data, expert))
}

/// A temporary directory beside `out`, on the same file system, so the finished bundle moves
/// into place in one rename.
fn staging_dir(out: &Path) -> Result<tempfile::TempDir> {
    let parent = out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
    tempfile::Builder::new()
        .prefix(".sapa-fit-")
        .tempdir_in(parent)
        .map_err(|e| Error::io(parent, e))
}

fn column_names(roles: &ColumnRoles) -> BTreeMap<String, String> {
    let mut columns = BTreeMap::new();
    columns.insert("observations".to_string(), roles.observations.clone());
    columns.insert("actions".to_string(), roles.actions.clone());
    columns.insert("episode".to_string(), roles.episode.clone());
    columns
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
