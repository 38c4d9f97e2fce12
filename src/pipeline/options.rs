//! What a filter run is asked to do, its defaults, and the counts it reports.

use std::path::PathBuf;

use clap::ValueEnum;
use serde::Serialize;

use super::settings::AttackSettings;
use crate::error::{Error, Result};
use crate::io::layout::{ColumnRoles, LayoutPreset};
use crate::io::reader::DEFAULT_BATCH_ROWS;
use crate::rewrite::{Objective, Propose, RewriteMode};
use crate::scoring::DEFAULT_MODEL_THREADS;
use crate::selection::{DEFAULT_BUDGET, ScoreSequence, SelectorKind};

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
    /// centre that holds the budget, each action moved by one offset 1 std long, fitted to
    /// lower Q_F among plausible directions (dataset scope).
    Region,
}

impl Preset {
    /// Sets the options this preset names.
    pub fn apply(self, options: &mut FilterOptions) {
        options.scope = Scope::Trajectory;
        let attack = &mut options.attack;
        attack.score = ScoreSequence::Scorer;
        attack.candidates = None;
        attack.propose = None;
        match self {
            Preset::Paper => {
                attack.selector = SelectorKind::Sapa;
                attack.rewrite = RewriteMode::Cvae;
            }
            Preset::Transplant => {
                attack.selector = SelectorKind::RfAdvantage;
                attack.propose = Some(Propose::Neighbours);
                attack.objective = Objective::Value;
            }
            Preset::Region => {
                attack.selector = SelectorKind::Region;
                attack.rewrite = RewriteMode::Remap;
                attack.objective = Objective::Value;
                attack.corruption_range = 1.0;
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
    /// What the attack computes (the settings SQL and the cluster hold too).
    pub attack: AttackSettings,
    pub budget: f64,
    pub scope: Scope,
    /// The named configuration the options were set from (`--preset`), for the provenance.
    pub preset: Option<Preset>,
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
            attack: AttackSettings::default(),
            budget: DEFAULT_BUDGET,
            scope: Scope::default(),
            preset: None,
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
        self.attack.validate()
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
