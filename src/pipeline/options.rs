//! What a filter run is asked to do, its defaults, and the counts it reports.

use std::path::PathBuf;

use clap::ValueEnum;
use serde::Serialize;

use crate::error::{Error, Result};
use crate::io::layout::{ColumnRoles, LayoutPreset};
use crate::io::reader::DEFAULT_BATCH_ROWS;
use crate::rewrite::{
    DEFAULT_CORRUPTION_RANGE, DEFAULT_PLAUSIBILITY_QUANTILE, DEFAULT_VALUE_QUANTILE, DEFAULT_Z_MAX,
    Objective, Propose, RewriteMode,
};
use crate::scoring::DEFAULT_MODEL_THREADS;
use crate::selection::{DEFAULT_BUDGET, ScoreSequence, SelectorKind};
use crate::shapley::DEFAULT_HALF_WIDTH;

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Scope {
    /// Each trajectory's share of floor(budget * N), the budget carried from trajectory to
    /// trajectory in file order (one pass; docs/method.md).
    #[default]
    Trajectory,
    /// The global top fraction of all steps (two passes).
    Dataset,
}

/// Named configurations (`--preset`), each named for what it does; the measured rows are in
/// eval/REPORT.md.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Preset {
    /// The paper's attack exactly: sapa selection over the scorer's sequence, the cvae rewrite
    /// (lowest F of 8 decodes), trajectory scope.
    Paper,
    /// Reward-free advantage selection (the baseline RFAS) with neighbour transplants chosen by
    /// Q_F: real actions of other trajectories at the nearest states (needs critic-scorer.onnx
    /// and reference.parquet, which `fit` writes by default).
    Transplant,
    /// The consistent poisoning of one region: every transition in the ball around a reward-free
    /// centre that holds the budget, each action moved by one offset 0.3 std long, fitted to
    /// lower Q_F among plausible directions (dataset scope).
    Region,
}

impl Preset {
    /// Sets the options this preset names.
    pub fn apply(self, options: &mut FilterOptions) {
        options.score = ScoreSequence::Scorer;
        options.scope = Scope::Trajectory;
        options.candidates = None;
        options.propose = None;
        match self {
            Preset::Paper => {
                options.selector = SelectorKind::Sapa;
                options.rewrite = RewriteMode::Cvae;
            }
            Preset::Transplant => {
                options.selector = SelectorKind::RfAdvantage;
                options.propose = Some(Propose::Neighbours);
                options.objective = Objective::Value;
            }
            Preset::Region => {
                options.selector = SelectorKind::Region;
                options.rewrite = RewriteMode::Remap;
                options.objective = Objective::Value;
                options.corruption_range = 0.3;
            }
        }
        options.preset = Some(self);
    }
}

#[derive(Clone, Debug)]
pub struct FilterOptions {
    pub input: PathBuf,
    pub output: PathBuf,
    pub models: PathBuf,
    pub selector: SelectorKind,
    pub budget: f64,
    pub scope: Scope,
    pub half_width: usize,
    /// The sequence sapa and tss rank (docs/attack.md).
    pub score: ScoreSequence,
    /// K; `None`: the rewrite's own default (8 for the paper's, 32 or 20 for the proposals).
    pub candidates: Option<usize>,
    pub rewrite: RewriteMode,
    /// The proposed rewrites (docs/attack.md): where candidates come from (replaces `rewrite` when given)...
    pub propose: Option<Propose>,
    /// ...and which is kept.
    pub objective: Objective,
    pub z_max: f32,
    pub plausibility_quantile: f64,
    /// The named configuration the options were set from (`--preset`), for the provenance.
    pub preset: Option<Preset>,
    /// RIQL's corruption range r (in standard deviations of each action dimension).
    pub corruption_range: f32,
    pub value_quantile: f64,
    pub seed: u64,
    pub roles: ColumnRoles,
    pub audit: Option<PathBuf>,
    pub jobs: usize,
    pub threads: usize,
    pub batch_size: usize,
    pub force: bool,
    /// Recompute LeRobot's `meta/stats.json` entry of the action column from the output.
    pub update_stats: bool,
}

impl Default for FilterOptions {
    /// The CLI's defaults (empty input and output paths).
    fn default() -> Self {
        FilterOptions {
            input: PathBuf::new(),
            output: PathBuf::new(),
            models: PathBuf::from(crate::bundle::DEFAULT_BUNDLE_DIR),
            selector: SelectorKind::default(),
            budget: DEFAULT_BUDGET,
            scope: Scope::default(),
            half_width: DEFAULT_HALF_WIDTH,
            score: ScoreSequence::default(),
            candidates: None,
            rewrite: RewriteMode::default(),
            propose: None,
            objective: Objective::default(),
            z_max: DEFAULT_Z_MAX,
            plausibility_quantile: DEFAULT_PLAUSIBILITY_QUANTILE,
            preset: None,
            corruption_range: DEFAULT_CORRUPTION_RANGE,
            value_quantile: DEFAULT_VALUE_QUANTILE,
            seed: 0,
            roles: LayoutPreset::default().roles(),
            audit: None,
            jobs: 1,
            threads: DEFAULT_MODEL_THREADS,
            batch_size: DEFAULT_BATCH_ROWS,
            force: false,
            update_stats: false,
        }
    }
}

impl FilterOptions {
    /// Checks the numbers that need no file to judge.
    pub fn validate(&self) -> Result<()> {
        if !(0.0..=1.0).contains(&self.budget) {
            return Err(Error::Usage(format!("--budget must be in [0, 1], got {}", self.budget)));
        }
        if !(0.0 < self.value_quantile && self.value_quantile < 1.0) {
            return Err(Error::Usage(format!(
                "--value-quantile must be in (0, 1), got {}",
                self.value_quantile
            )));
        }
        if self.candidates == Some(0) {
            return Err(Error::Usage("--candidates must be at least 1".into()));
        }
        if !(0.0 < self.plausibility_quantile && self.plausibility_quantile < 1.0) {
            return Err(Error::Usage(format!(
                "--plausibility-quantile must be in (0, 1), got {}",
                self.plausibility_quantile
            )));
        }
        if !(self.z_max.is_finite() && self.z_max > 0.0) {
            return Err(Error::Usage(format!("--z-max must be positive, got {}", self.z_max)));
        }
        Ok(())
    }
}

/// Counts of one run (or one shard).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Summary {
    pub rows: u64,
    pub trajectories: u64,
    pub rewritten: u64,
    pub score_before_sum: f64,
    pub score_after_sum: f64,
    /// The rewrite's objective (docs/attack.md) summed over the rewritten rows, before and after;
    /// not recorded for the paper's rewrites, whose objective is the scorer (above).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub objective_before_sum: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub objective_after_sum: Option<f64>,
    /// Rewritten actions whose behaviour log_prob is under the clean data's
    /// `--plausibility-quantile` (where the bundle has a behaviour model).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub implausible: Option<u64>,
    pub shards: u64,
    /// Rows of no trajectory (Minari's final observations), written unchanged. Not recorded when
    /// zero, so that other layouts' provenance stays as it was.
    #[serde(skip_serializing_if = "is_zero")]
    pub padding_rows: u64,
    /// The run's settings as its outputs record them (`sapa.provenance` without the counts); set
    /// by [`super::run`] for the whole run, not part of the counts.
    #[serde(skip)]
    pub provenance: Option<serde_json::Value>,
}

fn is_zero(n: &u64) -> bool {
    *n == 0
}

impl Summary {
    pub(super) fn add(&mut self, other: &Summary) {
        self.rows += other.rows;
        self.trajectories += other.trajectories;
        self.rewritten += other.rewritten;
        self.score_before_sum += other.score_before_sum;
        self.score_after_sum += other.score_after_sum;
        let add_f = |a: &mut Option<f64>, b: Option<f64>| {
            if let Some(b) = b {
                *a = Some(a.unwrap_or(0.0) + b);
            }
        };
        add_f(&mut self.objective_before_sum, other.objective_before_sum);
        add_f(&mut self.objective_after_sum, other.objective_after_sum);
        if let Some(n) = other.implausible {
            self.implausible = Some(self.implausible.unwrap_or(0) + n);
        }
        self.shards += other.shards;
        self.padding_rows += other.padding_rows;
    }

    pub fn mean_score_before(&self) -> f64 {
        self.score_before_sum / self.rewritten.max(1) as f64
    }

    pub fn mean_score_after(&self) -> f64 {
        self.score_after_sum / self.rewritten.max(1) as f64
    }

    /// The objective's mean over the rewritten rows, before and after (the proposed rewrites).
    pub fn mean_objective(&self) -> Option<(f64, f64)> {
        let n = self.rewritten.max(1) as f64;
        Some((self.objective_before_sum? / n, self.objective_after_sum? / n))
    }
}
