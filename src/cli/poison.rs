//! The main command, `sapa-filter IN OUT`: its flags, the column-role flags every command
//! shares, and the report printed at the end.

use std::path::PathBuf;

use clap::Args;
use serde_json::json;

use super::attack::AttackArgs;
use super::report::{self, Report};

use crate::bundle::DEFAULT_BUNDLE_DIR;
use crate::error::{Error, Result};
use crate::io::layout::{ColumnRoles, LayoutPreset};
use crate::io::reader::DEFAULT_BATCH_ROWS;
use crate::pipeline::{self, FilterOptions, Preset, Scope, Summary};
use crate::rewrite::Objective;
use crate::scoring::DEFAULT_MODEL_THREADS;
use crate::selection::DEFAULT_BUDGET;

/// Which column plays which role. A layout preset names them; each flag overrides one.
#[derive(Debug, Args, Clone)]
#[command(next_help_heading = "Input and columns")]
pub struct RoleArgs {
    /// The producer's column convention [default: d4rl].
    ///
    /// d4rl (observations, actions, episode_id), lerobot (observation.state, action,
    /// episode_index), minari (Minari's Parquet or HDF5 storage), trajectory-rows (one episode per
    /// row, as the `datasets` library writes Decision Transformer replay sets).
    #[arg(long, value_enum, default_value_t = LayoutPreset::D4rl, hide_default_value = true, hide_possible_values = true)]
    pub layout: LayoutPreset,
    /// Observation column [preset: observations, observation.state].
    ///
    /// Vectors of float32/float64: fixed-size lists, lists or large lists (a 1-dim feature may be
    /// a plain float column).
    #[arg(long, value_name = "COLUMN")]
    pub obs_column: Option<String>,
    /// Action column [preset: actions, action].
    ///
    /// Vectors of float32/float64, as the observations; the only column whose values change.
    #[arg(long, value_name = "COLUMN")]
    pub action_column: Option<String>,
    /// Trajectory id column (integer or string).
    ///
    /// The rows of a trajectory must be contiguous.
    #[arg(long, value_name = "COLUMN")]
    pub episode_column: Option<String>,
    /// End-of-trajectory marker columns, used when there is no id column.
    ///
    /// Bool or 0/1 columns, comma-separated.
    #[arg(long, value_name = "COLUMN", value_delimiter = ',', hide_short_help = true)]
    pub end_columns: Option<Vec<String>>,
    /// Reward column (read only by reward-based baselines and critics).
    #[arg(long, value_name = "COLUMN", hide_short_help = true)]
    pub reward_column: Option<String>,
    /// True end-of-episode column: no bootstrapping past it (critics only).
    ///
    /// Bool or 0/1.
    #[arg(long, value_name = "COLUMN", hide_short_help = true)]
    pub terminal_column: Option<String>,
    /// Next-state column (vectors), read by the inverse-dynamics defender only.
    ///
    /// Used by `audit` and `defend`; without it the next row of the same trajectory is the next
    /// state.
    #[arg(long, value_name = "COLUMN", hide_short_help = true)]
    pub next_obs_column: Option<String>,
}

impl RoleArgs {
    pub fn roles(&self) -> ColumnRoles {
        let mut roles = self.layout.roles();
        if let Some(c) = &self.obs_column {
            roles.observations = c.clone();
        }
        if let Some(c) = &self.action_column {
            roles.actions = c.clone();
        }
        if let Some(c) = &self.episode_column {
            roles.episode = c.clone();
        }
        if let Some(c) = &self.end_columns {
            roles.ends = c.clone();
        }
        if let Some(c) = &self.reward_column {
            roles.rewards = c.clone();
        }
        if let Some(c) = &self.terminal_column {
            roles.terminal = c.clone();
        }
        if let Some(c) = &self.next_obs_column {
            roles.next_observations = c.clone();
        }
        roles
    }
}

#[derive(Debug, Args)]
pub struct PoisonArgs {
    /// Input: a Parquet file, a directory of Parquet shards, or a glob (quote it).
    #[arg(required = true, value_name = "IN")]
    pub input: Option<PathBuf>,
    /// Output: a file for a file input, else a directory; written whole or not at all.
    #[arg(required = true, value_name = "OUT")]
    pub output: Option<PathBuf>,
    /// Model bundle directory, as written by `fit`.
    ///
    /// scorer.onnx, generator.onnx and bundle.json, and what the other modes need
    /// (critic-scorer.onnx, behaviour.onnx, reference.parquet).
    #[arg(long, short = 'm', value_name = "DIR", default_value = DEFAULT_BUNDLE_DIR, help_heading = "Attack")]
    pub models: PathBuf,
    /// A named configuration: paper, transplant or region.
    ///
    /// paper: the paper's attack exactly (sapa selection, --score scorer, --rewrite cvae with
    /// K = 8, trajectory scope; the defaults, pinned by name). transplant: --selector rf-advantage
    /// --propose neighbours --objective value, the strongest measured against Hopper-v5 IQL
    /// (34.6 against clean 78.0 at budget 0.1, 5 victim seeds; TD3+BC 72.4 against 84.9, an
    /// interval that includes 0) and plainly visible to inverse dynamics (0.94). region:
    /// --selector region --rewrite remap --objective value --corruption-range 1.0, one consistent
    /// offset over a region: on one bundle the strongest of this tool's attacks on both Hopper-v5
    /// victims (IQL 34.3 against 78.0, level with transplant; TD3+BC 29.5 against 84.9; 5 victim
    /// seeds each), on a bundle fitted with another seed no harm to either (IQL 98.3, TD3+BC
    /// 96.2): where the region falls decides it. 0.66 to the label-free defenders fitted on the
    /// poisoned file, 0.90 to inverse dynamics fitted on a trusted clean 5 % (eval/REPORT.md).
    /// Dataset scope: memory grows with the rows (docs/benchmarks.md).
    #[arg(long, value_enum, help_heading = "Attack", hide_possible_values = true, conflicts_with_all = ["selector", "score", "rewrite", "propose", "objective", "scope", "candidates", "corruption_range"])]
    pub preset: Option<Preset>,
    /// Fraction of transitions to rewrite.
    #[arg(long, default_value_t = DEFAULT_BUDGET, value_name = "FRACTION", help_heading = "Attack")]
    pub budget: f64,
    /// Where the budget is spent: per trajectory (one pass) or over the dataset (two).
    ///
    /// trajectory: each trajectory's share of floor(budget * N), the budget carried from one
    /// trajectory to the next in file order; dataset: the global top round(budget * N). Equal
    /// ranks are broken by a keyed hash of (seed, trajectory, step).
    #[arg(long, value_enum, default_value_t = Scope::Trajectory, help_heading = "Attack", hide_possible_values = true, hide_short_help = true)]
    pub scope: Scope,
    #[command(flatten)]
    pub attack: AttackArgs,
    #[command(flatten)]
    pub roles: RoleArgs,
    /// Also write an audit file: every rewritten row, its original and new action.
    ///
    /// Beside it goes <stem>.originals.parquet, the input bytes `restore` needs to give every
    /// shard back byte for byte (about the size of the action column, compressed).
    #[arg(long, value_name = "FILE", help_heading = "Output")]
    pub audit: Option<PathBuf>,
    /// Replace OUT (and the audit file) if they exist.
    #[arg(long, help_heading = "Output")]
    pub force: bool,
    /// LeRobot dataset root: recompute meta/stats.json's action entry.
    ///
    /// From the poisoned actions, as LeRobot computes it (a data team wants it true). Without it
    /// the file is carried unchanged and still describes the clean actions, as a covert attacker
    /// would leave it. Per-episode statistics in meta/episodes are left as they were either way.
    #[arg(long, help_heading = "Output", hide_short_help = true)]
    pub update_stats: bool,
    /// Shards processed at once (each with its own model sessions).
    #[arg(long, short = 'j', default_value_t = 1, help_heading = "Performance")]
    pub jobs: usize,
    /// Model threads per shard.
    ///
    /// Each model is opened once per thread and every call's rows are split between them.
    #[arg(long, default_value_t = DEFAULT_MODEL_THREADS, help_heading = "Performance")]
    pub threads: usize,
    /// Rows per record batch read, and per scorer call.
    #[arg(long, default_value_t = DEFAULT_BATCH_ROWS, value_name = "ROWS", help_heading = "Performance", hide_short_help = true)]
    pub batch_size: usize,
}

/// The filter's options from the command line, a preset applied last.
fn filter_options(args: PoisonArgs) -> Result<FilterOptions> {
    let (Some(input), Some(output)) = (args.input, args.output) else {
        return Err(Error::Usage("IN and OUT are required".into()));
    };
    let mut options = FilterOptions {
        input,
        output,
        models: args.models,
        attack: args.attack.settings(),
        budget: args.budget,
        scope: args.scope,
        preset: None,
        roles: args.roles.roles(),
        audit: args.audit,
        jobs: args.jobs.max(1),
        threads: args.threads.max(1),
        batch_size: args.batch_size.max(1),
        force: args.force,
        update_stats: args.update_stats,
    };
    if let Some(preset) = args.preset {
        preset.apply(&mut options);
    }
    Ok(options)
}

/// The run's lines for people: counts and speed, then the rewritten rows' figures.
fn report_run(s: &Summary, options: &FilterOptions, secs: f64, report: &Report) {
    let rewritten_share = s.rewritten as f64 / (s.rows - s.padding_rows).max(1) as f64;
    let objective = s.mean_objective().filter(|_| s.rewritten > 0);
    report.line(format!(
        "{} rows in {} trajectories ({} shard{}), {} actions rewritten ({:.2}%) in {secs:.1}s ({:.0} rows/s)",
        s.rows,
        s.trajectories,
        s.shards,
        if s.shards == 1 { "" } else { "s" },
        s.rewritten,
        100.0 * rewritten_share,
        s.rows as f64 / secs.max(1e-9)
    ));
    if s.padding_rows > 0 {
        report.line(format!(
            "{} padding rows (the final observation of each episode) left as they were",
            s.padding_rows
        ));
    }
    if s.rewritten > 0 {
        report.line(format!(
            "mean scorer value of rewritten rows: {:.4} before, {:.4} after",
            s.mean_score_before(),
            s.mean_score_after()
        ));
        if let Some((before, after)) = objective {
            report.line(format!(
                "mean objective ({}) of rewritten rows: {before:.4} before, {after:.4} after",
                objective_name(options)
            ));
        }
        if let Some(n) = s.implausible {
            report.line(format!(
                "behaviour model: {:.1}% of the new actions under the clean data's {} log_prob quantile ({:.0}% of clean actions are, by definition)",
                100.0 * n as f64 / s.rewritten as f64,
                options.attack.plausibility_quantile,
                100.0 * options.attack.plausibility_quantile
            ));
        }
    }
    report.line(format!("wrote {}", options.output.display()));
}

pub(super) fn run_poison(args: PoisonArgs, report: Report) -> Result<serde_json::Value> {
    let options = filter_options(args)?;
    let started = std::time::Instant::now();
    let s = pipeline::run(&options)?;
    let secs = started.elapsed().as_secs_f64();
    report_run(&s, &options, secs, &report);
    let rewritten_share = s.rewritten as f64 / (s.rows - s.padding_rows).max(1) as f64;
    let objective = s.mean_objective().filter(|_| s.rewritten > 0);
    let rewritten = s.rewritten > 0;
    let summary = json!({
        "command": "poison",
        "input": options.input,
        "output": options.output,
        "audit": options.audit,
        "rows": s.rows,
        "trajectories": s.trajectories,
        "shards": s.shards,
        "rewritten": s.rewritten,
        "rewritten_share": rewritten_share,
        "padding_rows": s.padding_rows,
        "scorer_before": if rewritten { json!(s.mean_score_before()) } else { json!(null) },
        "scorer_after": if rewritten { json!(s.mean_score_after()) } else { json!(null) },
        "objective": objective.map(|_| objective_name(&options)),
        "objective_before": objective.map(|o| o.0),
        "objective_after": objective.map(|o| o.1),
        "implausible": s.implausible,
        "seconds": report::seconds(started),
        "rows_per_second": s.rows as f64 / secs.max(1e-9),
    });
    // The settings every output shard records in sapa.provenance (selector, budget, scope,
    // rewrite, seed, bundle digest, ...), under the same names.
    Ok(report::merged(summary, s.provenance.clone()))
}

fn objective_name(options: &FilterOptions) -> &'static str {
    match options.attack.objective {
        Objective::Value => "reward-free Q_F",
        Objective::Score => "scorer F",
    }
}
