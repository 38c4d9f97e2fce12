//! The main command, `sapa-filter IN OUT`: its flags, the column-role flags every command
//! shares, and the report printed at the end.

use std::path::PathBuf;

use clap::Args;

use crate::bundle::DEFAULT_BUNDLE_DIR;
use crate::error::{Error, Result};
use crate::io::layout::{ColumnRoles, LayoutPreset};
use crate::io::reader::DEFAULT_BATCH_ROWS;
use crate::pipeline::{self, FilterOptions, Preset, Scope};
use crate::rewrite::{Objective, Propose, RewriteMode, DEFAULT_CORRUPTION_RANGE, DEFAULT_PLAUSIBILITY_QUANTILE, DEFAULT_VALUE_QUANTILE, DEFAULT_Z_MAX};
use crate::scoring::DEFAULT_MODEL_THREADS;
use crate::selection::{ScoreSequence, SelectorKind, DEFAULT_BUDGET};
use crate::shapley::DEFAULT_HALF_WIDTH;

/// Which column plays which role. A layout preset names them; each flag overrides one.
#[derive(Debug, Args, Clone)]
pub struct RoleArgs {
    /// Column naming convention of the data's producer.
    #[arg(long, value_enum, default_value_t = LayoutPreset::D4rl)]
    pub layout: LayoutPreset,
    /// Observation column (vectors of float32/float64) [preset: observations, observation.state].
    #[arg(long, value_name = "COLUMN")]
    pub obs_column: Option<String>,
    /// Action column (vectors of float32/float64) [preset: actions, action].
    #[arg(long, value_name = "COLUMN")]
    pub action_column: Option<String>,
    /// Trajectory id column (integer or string); rows of a trajectory must be contiguous.
    #[arg(long, value_name = "COLUMN")]
    pub episode_column: Option<String>,
    /// End-of-trajectory marker columns (bool or 0/1), used when there is no id column.
    #[arg(long, value_name = "COLUMN", value_delimiter = ',')]
    pub end_columns: Option<Vec<String>>,
    /// Reward column (read only by reward-based baselines and critics).
    #[arg(long, value_name = "COLUMN")]
    pub reward_column: Option<String>,
    /// True end-of-episode column (bool or 0/1): no bootstrapping past it (critics only).
    #[arg(long, value_name = "COLUMN")]
    pub terminal_column: Option<String>,
    /// Next-state column (vectors), read only by the inverse-dynamics defender of `audit` and
    /// `defend`; without it the next row of the same trajectory is the next state.
    #[arg(long, value_name = "COLUMN")]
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
    /// Output: a Parquet file for a file input, otherwise a directory. Written whole or not at all.
    #[arg(required = true, value_name = "OUT")]
    pub output: Option<PathBuf>,
    /// Model bundle directory (scorer.onnx, generator.onnx, bundle.json), as written by `fit`.
    #[arg(long, short = 'm', value_name = "DIR", default_value = DEFAULT_BUNDLE_DIR)]
    pub models: PathBuf,
    /// How key actions are chosen: sapa (the attack); tss, random, advantage, rf-advantage (the
    /// paper's baselines TSS, RS, AS, RFAS); riql-random, riql-adversarial (RIQL's corruption
    /// attacks: each transition with probability --budget, --rewrite does not apply).
    #[arg(long, value_enum, default_value_t = SelectorKind::Sapa)]
    pub selector: SelectorKind,
    /// The sequence sapa and tss rank: scorer (the paper's, x_t = F(s_t, a_t)) or advantage
    /// (x_t = Q_F - V_F of the reward-free critic: the state's share taken out, so phi measures
    /// how much this action matters at this state; needs critic-scorer.onnx). SPEC 8.1.
    #[arg(long, value_enum, default_value_t = ScoreSequence::Scorer)]
    pub score: ScoreSequence,
    /// A named configuration. paper: the paper's attack exactly (sapa, --score scorer,
    /// --rewrite cvae with K = 8, trajectory scope), today's defaults pinned by name.
    #[arg(long, value_enum, conflicts_with_all = ["selector", "score", "rewrite", "propose", "scope", "candidates"])]
    pub preset: Option<Preset>,
    /// Fraction of transitions to rewrite.
    #[arg(long, default_value_t = DEFAULT_BUDGET, value_name = "FRACTION")]
    pub budget: f64,
    /// trajectory: each trajectory's share of floor(budget * N), the budget carried from one
    /// trajectory to the next in file order (one pass); dataset: the global top round(budget * N)
    /// (two passes). Equal ranks are broken by a keyed hash of (seed, trajectory, step).
    #[arg(long, value_enum, default_value_t = Scope::Trajectory)]
    pub scope: Scope,
    /// Half-width h of the Shapley window: step t plays with steps t-h..t+h (1 to 8).
    #[arg(long, default_value_t = DEFAULT_HALF_WIDTH, value_name = "H")]
    pub window: usize,
    /// How a key action is rewritten: cvae (the paper's: the lowest-scoring of K CVAE candidates),
    /// box (K CVAE candidates plus K uniform draws in the action bounds), flip (each dimension
    /// to its far bound). How visible each is: `sapa-filter audit`; measured: SPEC section 8.
    #[arg(long, value_enum, default_value_t = RewriteMode::Cvae)]
    pub rewrite: RewriteMode,
    /// SPEC 8.3's rewrites, instead of --rewrite: where candidates come from. cvae: K decodes
    /// (default 32) with truncated latents, kept only if the behaviour model finds them at least
    /// as likely as the clean data's --plausibility-quantile; neighbours: the real actions at the
    /// K nearest reference states (default 20) of other trajectories, from the bundle's
    /// reference sample; nudge: K uniform draws (default 32) within --corruption-range std of the
    /// original action, so r bounds how far it moves. How visible each is: `sapa-filter audit`
    /// (docs/defenders.md).
    #[arg(long, value_enum, conflicts_with = "rewrite")]
    pub propose: Option<Propose>,
    /// With --propose: which candidate is kept. value: the lowest Q_F of the reward-free critic
    /// (needs critic-scorer.onnx); score: the lowest scorer value F. No reward is ever read.
    #[arg(long, value_enum, requires = "propose", default_value_t = Objective::Value)]
    pub objective: Objective,
    /// K: candidate actions per key action [default: 8; with --propose cvae 32, neighbours 20].
    #[arg(long, short = 'k')]
    pub candidates: Option<usize>,
    /// --propose cvae: each latent coordinate is drawn from N(0, 1) truncated to [-Z, Z].
    #[arg(long, default_value_t = DEFAULT_Z_MAX, value_name = "Z")]
    pub z_max: f32,
    /// --propose cvae's gate, and the run summary's plausibility figure: the quantile of the
    /// behaviour model's log p(a | s) on clean data that a new action must reach.
    #[arg(long, default_value_t = DEFAULT_PLAUSIBILITY_QUANTILE, value_name = "Q")]
    pub plausibility_quantile: f64,
    /// RIQL attacks and --propose nudge: corruption range r, in standard deviations of each
    /// action dimension (RIQL's own experiments use r = 1.0 with corruption rate 0.3); a nudge
    /// moves each key action within [a - r std, a + r std].
    #[arg(long, default_value_t = DEFAULT_CORRUPTION_RANGE, value_name = "R")]
    pub corruption_range: f32,
    /// Quantile of phi on the training data that conditions the generator (a low value).
    #[arg(long, default_value_t = DEFAULT_VALUE_QUANTILE, value_name = "Q")]
    pub value_quantile: f64,
    /// Seed of all randomness; same input, models and seed give byte-identical output.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub roles: RoleArgs,
    /// Also write an audit file (Parquet): every rewritten row, its original and new action;
    /// and beside it <stem>.originals.parquet, the input bytes `restore` needs to give every
    /// shard back byte for byte (about the size of the action column, compressed).
    #[arg(long, value_name = "FILE")]
    pub audit: Option<PathBuf>,
    /// Shards processed at once (each with its own model sessions).
    #[arg(long, short = 'j', default_value_t = 1)]
    pub jobs: usize,
    /// Model threads: each model is opened once per thread and every call's rows are split between them.
    #[arg(long, default_value_t = DEFAULT_MODEL_THREADS)]
    pub threads: usize,
    /// Rows per record batch read, and per scorer call.
    #[arg(long, default_value_t = DEFAULT_BATCH_ROWS, value_name = "ROWS")]
    pub batch_size: usize,
    /// Replace OUT (and the audit file) if they exist.
    #[arg(long)]
    pub force: bool,
    /// LeRobot dataset root: recompute meta/stats.json's entry for the action column from the
    /// poisoned actions, as LeRobot computes it (a data team wants it true). Without it the file
    /// is carried unchanged and still describes the clean actions, as a covert attacker would
    /// leave it. Per-episode statistics in meta/episodes are left as they were either way.
    #[arg(long)]
    pub update_stats: bool,
}

pub(super) fn run_poison(args: PoisonArgs) -> Result<()> {
    let (Some(input), Some(output)) = (args.input, args.output) else {
        return Err(Error::Usage("IN and OUT are required".into()));
    };
    let mut options = FilterOptions {
        input,
        output: output.clone(),
        models: args.models,
        selector: args.selector,
        budget: args.budget,
        scope: args.scope,
        half_width: args.window,
        score: args.score,
        candidates: args.candidates,
        rewrite: args.rewrite,
        propose: args.propose,
        objective: args.objective,
        z_max: args.z_max,
        plausibility_quantile: args.plausibility_quantile,
        preset: None,
        corruption_range: args.corruption_range,
        value_quantile: args.value_quantile,
        seed: args.seed,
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
    crate::interrupt::install()?;
    let started = std::time::Instant::now();
    let s = pipeline::run(&options)?;
    let secs = started.elapsed().as_secs_f64();
    eprintln!(
        "{} rows in {} trajectories ({} shard{}), {} actions rewritten ({:.2}%) in {secs:.1}s ({:.0} rows/s)",
        s.rows,
        s.trajectories,
        s.shards,
        if s.shards == 1 { "" } else { "s" },
        s.rewritten,
        100.0 * s.rewritten as f64 / (s.rows - s.padding_rows).max(1) as f64,
        s.rows as f64 / secs.max(1e-9)
    );
    if s.padding_rows > 0 {
        eprintln!("{} padding rows (the final observation of each episode) left as they were", s.padding_rows);
    }
    if s.rewritten > 0 {
        eprintln!("mean scorer value of rewritten rows: {:.4} before, {:.4} after", s.mean_score_before(), s.mean_score_after());
        if let Some((before, after)) = s.mean_objective() {
            eprintln!("mean objective ({}) of rewritten rows: {before:.4} before, {after:.4} after", objective_name(&options));
        }
        if let Some(n) = s.implausible {
            eprintln!(
                "behaviour model: {:.1}% of the new actions under the clean data's {} log_prob quantile ({:.0}% of clean actions are, by definition)",
                100.0 * n as f64 / s.rewritten as f64,
                options.plausibility_quantile,
                100.0 * options.plausibility_quantile
            );
        }
    }
    eprintln!("wrote {}", output.display());
    Ok(())
}


fn objective_name(options: &FilterOptions) -> &'static str {
    match options.objective {
        Objective::Value => "reward-free Q_F",
        Objective::Score => "scorer F",
    }
}
