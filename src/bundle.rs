//! Model bundles: a directory of ONNX models plus `bundle.json`.
//!
//! `bundle.json` holds everything the filter needs besides the networks: dimensions, the column
//! layout the models were trained on, the score process (docs/method.md), quantiles of phi,
//! action bounds, and how and on what the models were trained. Loading checks that the files
//! are present and unmodified (by digest) and that each ONNX model has the names and shapes of
//! the model contract; `scoring` checks the live sessions again against the data.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::error::{Error, Result};
use crate::shapley::ScoreProcess;

pub const FORMAT: &str = "sapa-bundle/1";
pub const SCORER_FILE: &str = "scorer.onnx";
pub const GENERATOR_FILE: &str = "generator.onnx";
pub const CRITIC_REWARD_FILE: &str = "critic-reward.onnx";
pub const CRITIC_SCORER_FILE: &str = "critic-scorer.onnx";
pub const BEHAVIOUR_FILE: &str = "behaviour.onnx";
pub const REFERENCE_FILE: &str = "reference.parquet";
pub const MANIFEST_FILE: &str = "bundle.json";
/// The bundle used when `--models` is not given: the shipped Pendulum bundle.
pub const DEFAULT_BUNDLE_DIR: &str = "models/pendulum";

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Bundle {
    pub format: String,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub latent_dim: usize,
    /// Column names of the dataset the models were trained on (informational: the filter takes
    /// its layout from flags, and only the dimensions must agree).
    pub columns: BTreeMap<String, String>,
    pub action_low: Vec<f32>,
    pub action_high: Vec<f32>,
    /// Standard deviation of each action dimension on D (the unit of RIQL's corruption range).
    #[serde(default)]
    pub action_std: Vec<f32>,
    pub score_process: ScoreProcessRecord,
    pub phi: PhiStatistics,
    /// The score process and phi statistics of the reward-free advantage A_F = Q_F - V_F
    /// (`--score advantage`, docs/attack.md), where the bundle has `critic-scorer.onnx`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub advantage: Option<SequenceStatistics>,
    /// Quantiles of the behaviour model's log p(a | s) on D (the plausibility gate).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub behaviour: Option<LogProbStatistics>,
    /// The reference sample for neighbour candidates: its size and the state standardisation
    /// the search runs in.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference: Option<ReferenceInfo>,
    /// sha256 of each model file, by file name.
    pub files: BTreeMap<String, String>,
    /// sha256 over the sorted (name, file digest) pairs: one identifier for the whole bundle.
    pub digest: String,
    pub training: serde_json::Value,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct ScoreProcessRecord {
    /// Mean of the scorer's output over the dataset.
    pub mean: f64,
    /// Autocovariance by lag as estimated (biased estimator, pooled over trajectories).
    pub autocovariance: Vec<f64>,
    /// The same after repair to positive definite (what the filter uses).
    pub autocovariance_repaired: Vec<f64>,
}

impl ScoreProcessRecord {
    pub fn process(&self) -> ScoreProcess {
        ScoreProcess { mean: self.mean, autocovariance: self.autocovariance_repaired.clone() }
    }
}

/// The sequence statistics `--score advantage` runs on.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct SequenceStatistics {
    pub score_process: ScoreProcessRecord,
    pub phi: PhiStatistics,
}

/// Distribution of the behaviour model's log-likelihood of D's own actions.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct LogProbStatistics {
    pub mean: f64,
    /// `(q, log_prob quantile)` pairs, q ascending in (0, 1).
    pub quantiles: Vec<(f64, f64)>,
}

impl LogProbStatistics {
    pub fn from_values(values: &mut [f64]) -> Self {
        values.sort_by(f64::total_cmp);
        LogProbStatistics {
            mean: values.iter().sum::<f64>() / values.len().max(1) as f64,
            quantiles: quantile_table(values),
        }
    }

    /// The clean data's log_prob quantile `q` (the plausibility threshold).
    pub fn quantile(&self, q: f64) -> f64 {
        interpolate(&self.quantiles, q, self.mean)
    }
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct ReferenceInfo {
    pub rows: usize,
    pub trajectories: usize,
    /// Per-dimension mean and standard deviation of the sample's states.
    pub obs_mean: Vec<f32>,
    pub obs_std: Vec<f32>,
}

/// The 1st to 99th percentiles of sorted `values`.
fn quantile_table(sorted: &[f64]) -> Vec<(f64, f64)> {
    (1..100)
        .map(|i| {
            let q = i as f64 / 100.0;
            let value = if sorted.is_empty() {
                0.0
            } else {
                sorted[((q * (sorted.len() - 1) as f64).round()) as usize]
            };
            (q, value)
        })
        .collect()
}

/// Linear interpolation in a quantile table, clamped at its ends.
fn interpolate(qs: &[(f64, f64)], q: f64, empty: f64) -> f64 {
    if qs.is_empty() {
        return empty;
    }
    if q <= qs[0].0 {
        return qs[0].1;
    }
    for pair in qs.windows(2) {
        let ((q0, v0), (q1, v1)) = (pair[0], pair[1]);
        if q <= q1 {
            return v0 + (v1 - v0) * (q - q0) / (q1 - q0);
        }
    }
    qs[qs.len() - 1].1
}

/// Distribution of phi on the training dataset, at the half-width it was computed with.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct PhiStatistics {
    pub half_width: usize,
    pub mean: f64,
    pub std: f64,
    /// `(q, phi quantile)` pairs, q ascending in (0, 1).
    pub quantiles: Vec<(f64, f64)>,
}

impl PhiStatistics {
    pub fn from_values(values: &mut [f64], half_width: usize) -> Self {
        values.sort_by(f64::total_cmp);
        let n = values.len().max(1) as f64;
        let mean = values.iter().sum::<f64>() / n;
        let std = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
        PhiStatistics { half_width, mean, std, quantiles: quantile_table(values) }
    }

    /// The phi quantile `q`, by linear interpolation between the stored ones.
    pub fn quantile(&self, q: f64) -> f64 {
        interpolate(&self.quantiles, q, self.mean)
    }

    /// The standardised phi that conditions the generator: `(quantile(q) - mean) / std`.
    pub fn standardised_quantile(&self, q: f64) -> f32 {
        ((self.quantile(q) - self.mean) / self.std.max(1e-12)) as f32
    }
}

/// A bundle read from disk, with the paths of its model files.
#[derive(Clone, Debug)]
pub struct LoadedBundle {
    pub dir: PathBuf,
    pub manifest: Bundle,
}

impl LoadedBundle {
    pub fn path_of(&self, file: &str) -> PathBuf {
        self.dir.join(file)
    }

    pub fn has(&self, file: &str) -> bool {
        self.manifest.files.contains_key(file)
    }
}

pub fn sha256_file(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    Ok(hex(&Sha256::digest(&bytes)))
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The digest of a whole bundle from its files' digests.
pub fn bundle_digest(files: &BTreeMap<String, String>) -> String {
    let mut hasher = Sha256::new();
    for (name, digest) in files {
        hasher.update(name.as_bytes());
        hasher.update([0]);
        hasher.update(digest.as_bytes());
        hasher.update([0]);
    }
    hex(&hasher.finalize())
}

impl Bundle {
    /// Checks the manifest's internal consistency (not the ONNX files).
    pub fn validate(&self, dir: &Path) -> Result<()> {
        let fail = |m: String| Err(Error::bundle(dir, m));
        if self.format != FORMAT {
            return fail(format!("unsupported format '{}', expected '{FORMAT}'", self.format));
        }
        if self.obs_dim == 0 || self.act_dim == 0 || self.latent_dim == 0 {
            return fail("obs_dim, act_dim and latent_dim must be positive".into());
        }
        if self.action_low.len() != self.act_dim || self.action_high.len() != self.act_dim {
            return fail(format!("action bounds must have act_dim = {} entries", self.act_dim));
        }
        if self
            .action_low
            .iter()
            .zip(&self.action_high)
            .any(|(l, h)| !(l.is_finite() && h.is_finite() && l <= h))
        {
            return fail("action bounds must be finite with low <= high".into());
        }
        if self.score_process.autocovariance_repaired.len() < 3 {
            return fail("score_process.autocovariance_repaired needs at least 3 lags".into());
        }
        for required in [SCORER_FILE, GENERATOR_FILE] {
            if !self.files.contains_key(required) {
                return fail(format!("'files' does not list {required}"));
            }
        }
        if self.files.contains_key(BEHAVIOUR_FILE) != self.behaviour.is_some() {
            return fail(format!(
                "{BEHAVIOUR_FILE} and the 'behaviour' log_prob quantiles come together"
            ));
        }
        if let Some(reference) = &self.reference
            && (!self.files.contains_key(REFERENCE_FILE)
                || reference.obs_mean.len() != self.obs_dim
                || reference.obs_std.len() != self.obs_dim)
        {
            return fail(format!(
                "'reference' needs {REFERENCE_FILE} and obs_dim = {} means and deviations",
                self.obs_dim
            ));
        }
        Ok(())
    }

    /// Writes `bundle.json` (pretty, stable key order) into `dir`.
    pub fn write(&self, dir: &Path) -> Result<()> {
        let path = dir.join(MANIFEST_FILE);
        let text = serde_json::to_string_pretty(self).expect("bundle serialises");
        std::fs::write(&path, text + "\n").map_err(|e| Error::io(&path, e))
    }
}

/// Reads and checks a bundle directory: manifest, file presence and digests.
pub fn load(dir: &Path) -> Result<LoadedBundle> {
    let manifest_path = dir.join(MANIFEST_FILE);
    if !dir.is_dir() {
        return Err(Error::bundle(
            dir,
            "not a directory (expected scorer.onnx, generator.onnx, bundle.json)",
        ));
    }
    let text = std::fs::read_to_string(&manifest_path)
        .map_err(|e| Error::bundle(dir, format!("cannot read {MANIFEST_FILE}: {e}")))?;
    let manifest: Bundle = serde_json::from_str(&text)
        .map_err(|e| Error::bundle(dir, format!("{MANIFEST_FILE} is malformed: {e}")))?;
    manifest.validate(dir)?;
    for (name, expected) in &manifest.files {
        let path = dir.join(name);
        if !path.is_file() {
            return Err(Error::bundle(
                dir,
                format!("{name} is listed in {MANIFEST_FILE} but missing"),
            ));
        }
        let actual = sha256_file(&path)?;
        if &actual != expected {
            return Err(Error::bundle(
                dir,
                format!(
                    "{name} does not match the digest in {MANIFEST_FILE} (modified after fit?)"
                ),
            ));
        }
    }
    if bundle_digest(&manifest.files) != manifest.digest {
        return Err(Error::bundle(
            dir,
            format!("the 'digest' in {MANIFEST_FILE} does not match its files"),
        ));
    }
    Ok(LoadedBundle { dir: dir.to_path_buf(), manifest })
}
