//! `audit` and `defend`: the defenders' flags and what each command prints.

use std::path::PathBuf;

use clap::Args;
use serde_json::json;

use super::report::{self, Report};
use super::{RoleArgs, fit};
use crate::defenders::PanelOptions;
use crate::error::Result;

#[derive(Debug, Args)]
#[command(after_help = "Examples:
  sapa-filter audit clean.parquet poisoned.parquet --models models/pendulum
  sapa-filter audit poisoned.parquet --audit-file poisoned.audit.parquet --defenders density,inverse-dynamics --json

The defenders (docs/defenders.md): density, jerk and inverse-dynamics see only POISONED, as a real
defender would; supervised is an oracle trained with the labels, its negatives the same rows with
their original actions, with a state-only control that measures how much the selection of states
alone gives away. AUC below 0.5 means the rewritten rows score lower than the rest (too typical):
the verdict reads max(AUC, 1 - AUC).")]
pub struct AuditArgs {
    /// The clean dataset, then the poisoned one (aligned: only actions may differ); or only the
    /// poisoned dataset, with --audit-file.
    #[arg(value_name = "CLEAN", required = true)]
    pub first: PathBuf,
    #[arg(value_name = "POISONED")]
    pub second: Option<PathBuf>,
    /// The poisoning run's audit file (--audit): the truth, when no clean copy is at hand.
    #[arg(long, value_name = "FILE", conflicts_with = "second")]
    pub audit_file: Option<PathBuf>,
    /// Defenders to run (default: all).
    #[arg(long, value_enum, value_delimiter = ',', value_name = "NAME")]
    pub defenders: Option<Vec<crate::defenders::Defender>>,
    /// Bundle whose scorer and action bounds the first-look statistics use (optional).
    #[arg(long, short = 'm', value_name = "DIR")]
    pub models: Option<PathBuf>,
    #[command(flatten)]
    pub roles: RoleArgs,
    /// Seed of the defenders' models and the detectors' splits (the supervised detectors use
    /// SEED, SEED+1, ...).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub panel: PanelArgs,
    /// Supervised detector seeds (mean and range are reported).
    #[arg(long, default_value_t = PanelOptions::default().detector_seeds, value_name = "N")]
    pub detector_seeds: u64,
    /// Training steps of each supervised detector (minibatches of 128 + 128 rows).
    #[arg(long, default_value_t = PanelOptions::default().detector_steps)]
    pub detector_steps: usize,
    /// Also write every row's label-free defender scores (shard, row, rewritten, one column per
    /// defender) to this Parquet file: what `defend --detector NAME` ranks by.
    #[arg(long, value_name = "FILE")]
    pub row_scores: Option<PathBuf>,
    /// Replace the --row-scores file if it exists.
    #[arg(long)]
    pub force: bool,
    /// A clean subset the defender holds (say 5 % of the trajectories): density and inverse
    /// dynamics are also fitted on it alone and score POISONED, reported as "NAME (trusted)".
    #[arg(long, value_name = "FILE")]
    pub trusted: Option<PathBuf>,
}

/// The defenders' model settings, shared by `audit` and `defend`.
#[derive(Debug, Args)]
pub struct PanelArgs {
    /// Hidden layer widths of the defenders' networks.
    #[arg(long, value_delimiter = ',', default_values_t = PanelOptions::default().hidden, value_name = "W,W")]
    pub detector_hidden: Vec<usize>,
    /// Training steps of the density and inverse-dynamics models (minibatches of 256 rows).
    #[arg(long, default_value_t = PanelOptions::default().model_steps)]
    pub model_steps: usize,
}

#[derive(Debug, Args)]
#[command(after_help = "Example:
  sapa-filter defend poisoned.parquet defended.parquet --detector inverse-dynamics --drop 0.1 --dropped dropped.parquet

The detector is fitted on IN alone (no labels). round(FRACTION * N) rows are dropped, the
highest-scored first; what is left keeps IN's layout and each trajectory's order. The output's
sapa.provenance records the detector, the fraction and the counts.")]
pub struct DefendArgs {
    /// The dataset to defend (file, directory or glob).
    #[arg(value_name = "IN")]
    pub input: PathBuf,
    /// Where the defended dataset goes: written whole or not at all.
    #[arg(value_name = "OUT")]
    pub output: PathBuf,
    /// The label-free defender whose row scores decide what is dropped.
    #[arg(long, value_enum)]
    pub detector: crate::defenders::Defender,
    /// Fraction of the transitions to drop.
    #[arg(long, value_name = "FRACTION")]
    pub drop: f64,
    /// Also list the dropped rows (shard, row, score) in this Parquet file.
    #[arg(long, value_name = "FILE")]
    pub dropped: Option<PathBuf>,
    /// Seed of the defender's model.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// A clean subset the defender holds: the detector's model (density, inverse dynamics) is
    /// fitted on it alone instead of on IN, then scores IN's rows.
    #[arg(long, value_name = "FILE")]
    pub trusted: Option<PathBuf>,
    #[command(flatten)]
    pub panel: PanelArgs,
    #[command(flatten)]
    pub roles: RoleArgs,
    /// Replace OUT (and the --dropped file) if they exist.
    #[arg(long)]
    pub force: bool,
}

impl PanelArgs {
    pub fn options(&self, seed: u64) -> crate::defenders::PanelOptions {
        crate::defenders::PanelOptions {
            seed,
            hidden: self.detector_hidden.clone(),
            model_steps: self.model_steps,
            ..Default::default()
        }
    }
}

pub(super) fn run_audit(args: AuditArgs, report: Report) -> Result<serde_json::Value> {
    fit::set_training_threads(1);
    let (truth, poisoned) = match (args.second, args.audit_file) {
        (Some(poisoned), _) => (crate::covertness::TruthSource::Clean(args.first), poisoned),
        (None, Some(audit)) => (crate::covertness::TruthSource::AuditFile(audit), args.first),
        (None, None) => {
            return Err(crate::Error::Usage(
                "audit needs CLEAN and POISONED, or POISONED with --audit-file FILE".into(),
            ));
        }
    };
    let audited = crate::covertness::audit(&crate::covertness::AuditOptions {
        truth,
        poisoned,
        roles: args.roles.roles(),
        models: args.models,
        seed: args.seed,
        defenders: args.defenders.unwrap_or_else(|| crate::defenders::Defender::ALL.to_vec()),
        panel: crate::defenders::PanelOptions {
            detector_seeds: args.detector_seeds,
            detector_steps: args.detector_steps,
            ..args.panel.options(args.seed)
        },
        detector_steps: args.detector_steps,
        row_scores: args.row_scores,
        force: args.force,
        trusted: args.trusted,
    })?;
    // The report is audit's result: printed whatever -q says (as JSON with --json).
    if !report.json {
        report::print_stdout(audited.to_text().trim_end());
    }
    Ok(serde_json::to_value(&audited).expect("report serialises"))
}

pub(super) fn run_defend(args: DefendArgs, report: Report) -> Result<serde_json::Value> {
    fit::set_training_threads(1);
    let started = std::time::Instant::now();
    let defended = crate::defend::defend(&crate::defend::DefendOptions {
        input: args.input.clone(),
        output: args.output.clone(),
        roles: args.roles.roles(),
        detector: args.detector,
        drop: args.drop,
        panel: args.panel.options(args.seed),
        force: args.force,
        dropped_file: args.dropped.clone(),
        trusted: args.trusted.clone(),
    })?;
    report.line(format!(
        "dropped {} of {} rows ({}) into {}",
        defended.dropped,
        defended.rows,
        args.detector.name(),
        args.output.display()
    ));
    Ok(json!({
        "command": "defend",
        "input": args.input,
        "output": args.output,
        "dropped_file": args.dropped,
        "detector": args.detector.name(),
        "drop": args.drop,
        "seed": args.seed,
        "rows": defended.rows,
        "dropped": defended.dropped,
        "shards": defended.shards,
        "seconds": report::seconds(started),
    }))
}
