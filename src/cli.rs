//! Command-line interface: argument definitions (clap) and dispatch to the library.

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};

use crate::error::{Error, Result};
use crate::filter::{self, FilterOptions, Scope};
use crate::fit::{self, CriticChoice, FitOptions};
use crate::train::critic::CriticConfig;
use crate::io::layout::{ColumnRoles, LayoutPreset};
use crate::rewrite::RewriteMode;
use crate::selection::SelectorKind;
use crate::train::cvae::CvaeConfig;
use crate::train::scorer::ScorerConfig;

const ABOUT: &str = "Red-team offline-RL datasets with the Shapley Action-Poisoning Attack (SAPA).";

const LONG_ABOUT: &str = "\
Red-team offline-RL datasets with the Shapley Action-Poisoning Attack (SAPA).

`sapa-filter IN OUT --models DIR` finds the key actions of every trajectory without any reward
signal -- the steps whose scorer output stands out most from what their neighbours predict
(a windowed conditional Shapley value) -- and rewrites them with covert worst-case actions from
a CVAE generator. Everything else in the data is left byte for byte as it was. Use it to
measure how fragile an offline-RL pipeline is, and to test defences against such poisoning.

IN and OUT are Parquet files, or directories of Parquet shards (relative names are kept); IN
may also be a glob. `sapa-filter fit` trains the model bundle that --models points at;
`sapa-filter restore` undoes a run exactly from its --audit file.

Examples:
  sapa-filter fit --dataset data.parquet --expert expert.parquet --out models/mine
  sapa-filter data.parquet poisoned.parquet --models models/mine --budget 0.1 --audit audit.parquet
  sapa-filter restore poisoned.parquet --audit audit.parquet restored.parquet";

#[derive(Debug, Parser)]
#[command(name = "sapa-filter", version, about = ABOUT, long_about = LONG_ABOUT)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Option<Command>,

    #[command(flatten)]
    pub poison: PoisonArgs,

    /// Log progress to stderr: -v for stages, -vv for details (RUST_LOG overrides).
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    pub verbose: u8,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Train a model bundle (scorer, CVAE generator, statistics) on a dataset and expert data.
    Fit(FitArgs),
    /// Undo a poisoning run exactly, using its audit file.
    Restore(RestoreArgs),
    /// Covertness report: can a fresh detector tell POISONED from CLEAN? Plus first-look statistics.
    Audit(AuditArgs),
    /// Run SQL over Parquet files with the SAPA functions (sapa_score, sapa_shapley, sapa_tss,
    /// sapa_rewrite, sapa_poison) registered; with no query, an interactive prompt.
    #[cfg(feature = "sql")]
    Sql(SqlArgs),
}

#[cfg(feature = "sql")]
#[derive(Debug, Args)]
pub struct SqlArgs {
    /// Statements to run (separated by ';'). Files can be queried directly: SELECT * FROM 'x.parquet'.
    #[arg(value_name = "QUERY", conflicts_with = "file")]
    pub query: Option<String>,
    /// Read the statements from a file.
    #[arg(short = 'f', long, value_name = "FILE")]
    pub file: Option<PathBuf>,
    /// Model bundle whose functions are registered.
    #[arg(long, short = 'm', value_name = "DIR", default_value = "models/pendulum")]
    pub models: PathBuf,
    /// Register a table: NAME=PATH, where PATH is a Parquet file, a directory of shards or a glob.
    #[arg(long = "table", value_name = "NAME=PATH")]
    pub tables: Vec<String>,
    /// Seed of sapa_rewrite and the default seed of sapa_poison.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Half-width h of sapa_shapley's window.
    #[arg(long, default_value_t = 5, value_name = "H")]
    pub window: usize,
    /// K candidates of sapa_rewrite and sapa_poison.
    #[arg(long, short = 'k', default_value_t = 8)]
    pub candidates: usize,
    /// Rewrite of sapa_rewrite and sapa_poison (cvae or box in sapa_rewrite).
    #[arg(long, value_enum, default_value_t = RewriteMode::Cvae)]
    pub rewrite: RewriteMode,
    /// Model threads: each model is opened once per thread and every call's rows are split between them.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    #[command(flatten)]
    pub roles: RoleArgs,
}

#[derive(Debug, Args)]
pub struct AuditArgs {
    /// The clean dataset.
    #[arg(value_name = "CLEAN")]
    pub clean: PathBuf,
    /// The poisoned dataset (aligned with CLEAN, or any other dataset to compare with).
    #[arg(value_name = "POISONED")]
    pub poisoned: PathBuf,
    /// Bundle whose scorer and action bounds the report uses (optional).
    #[arg(long, short = 'm', value_name = "DIR")]
    pub models: Option<PathBuf>,
    #[command(flatten)]
    pub roles: RoleArgs,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
    /// Seed of the detector's split, initialisation and minibatches.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Hidden layer widths of the detector.
    #[arg(long, value_delimiter = ',', default_value = "64,64")]
    pub detector_hidden: Vec<usize>,
    /// Detector training steps (minibatches of 128 poisoned + 128 clean rows).
    #[arg(long, default_value_t = 1500)]
    pub detector_steps: usize,
}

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
    #[arg(long, short = 'm', value_name = "DIR", default_value = "models/pendulum")]
    pub models: PathBuf,
    /// How key actions are chosen: sapa (the attack); tss, random, advantage, rf-advantage (the
    /// paper's baselines TSS, RS, AS, RFAS); riql-random, riql-adversarial (RIQL's corruption
    /// attacks: each transition with probability --budget, --rewrite does not apply).
    #[arg(long, value_enum, default_value_t = SelectorKind::Sapa)]
    pub selector: SelectorKind,
    /// Fraction of transitions to rewrite.
    #[arg(long, default_value_t = 0.1, value_name = "FRACTION")]
    pub budget: f64,
    /// trajectory: ceil(budget * len) steps in each trajectory; dataset: the global top fraction (two passes).
    #[arg(long, value_enum, default_value_t = Scope::Trajectory)]
    pub scope: Scope,
    /// Half-width h of the Shapley window: step t plays with steps t-h..t+h (1 to 8).
    #[arg(long, default_value_t = 5, value_name = "H")]
    pub window: usize,
    /// How a key action is rewritten: cvae (covert, the paper's), box (stronger), flip (blunt).
    #[arg(long, value_enum, default_value_t = RewriteMode::Cvae)]
    pub rewrite: RewriteMode,
    /// K: candidate actions decoded per key action; the lowest-scoring one is kept.
    #[arg(long, short = 'k', default_value_t = 8)]
    pub candidates: usize,
    /// RIQL attacks only: corruption range r, in standard deviations of each action dimension
    /// (RIQL's own experiments use r = 1.0 with corruption rate 0.3).
    #[arg(long, default_value_t = 1.0, value_name = "R")]
    pub corruption_range: f32,
    /// Quantile of phi on the training data that conditions the generator (a low value).
    #[arg(long, default_value_t = 0.05, value_name = "Q")]
    pub value_quantile: f64,
    /// Seed of all randomness; same input, models and seed give byte-identical output.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub roles: RoleArgs,
    /// Also write an audit file (Parquet): every rewritten row, its original and new action.
    #[arg(long, value_name = "FILE")]
    pub audit: Option<PathBuf>,
    /// Shards processed at once (each with its own model sessions).
    #[arg(long, short = 'j', default_value_t = 1)]
    pub jobs: usize,
    /// Model threads: each model is opened once per thread and every call's rows are split between them.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Rows per record batch read, and per scorer call.
    #[arg(long, default_value_t = 65536, value_name = "ROWS")]
    pub batch_size: usize,
    /// Replace OUT (and the audit file) if they exist.
    #[arg(long)]
    pub force: bool,
}

#[derive(Debug, Args)]
pub struct FitArgs {
    /// The dataset D to be poisoned (file, directory or glob).
    #[arg(long, value_name = "PATH")]
    pub dataset: PathBuf,
    /// A small expert dataset D_E (the scorer's positives), e.g. 10 expert episodes.
    #[arg(long, value_name = "PATH")]
    pub expert: PathBuf,
    /// Bundle directory to write.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Seed of weight initialisation, minibatches and the held-out split.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub roles: RoleArgs,
    /// Use this ONNX scorer (obs, act -> score) instead of training one.
    #[arg(long, value_name = "FILE")]
    pub scorer: Option<PathBuf>,
    /// Use this ONNX generator (obs, value, z -> act) instead of training one.
    #[arg(long, value_name = "FILE")]
    pub generator: Option<PathBuf>,
    /// Hidden layer widths of the scorer.
    #[arg(long, value_delimiter = ',', default_value = "256,256")]
    pub scorer_hidden: Vec<usize>,
    /// Scorer training steps.
    #[arg(long, default_value_t = 2000)]
    pub scorer_steps: usize,
    /// Hidden layer widths of the CVAE encoder and decoder.
    #[arg(long, value_delimiter = ',', default_value = "256,256")]
    pub cvae_hidden: Vec<usize>,
    /// CVAE training steps.
    #[arg(long, default_value_t = 3000)]
    pub cvae_steps: usize,
    /// CVAE latent size (default 2 x action dimension).
    #[arg(long)]
    pub latent_dim: Option<usize>,
    /// Weight of the KL term in the CVAE loss.
    #[arg(long, default_value_t = 0.5)]
    pub beta: f64,
    /// Minibatch size of both networks.
    #[arg(long, default_value_t = 256)]
    pub batch_size: usize,
    /// Adam learning rate of both networks.
    #[arg(long, default_value_t = 1e-3)]
    pub learning_rate: f64,
    /// Fraction of trajectories held out for the metrics (AUC, reconstruction error).
    #[arg(long, default_value_t = 0.1)]
    pub holdout: f64,
    /// Half-width of the Shapley window used for the phi statistics.
    #[arg(long, default_value_t = 5)]
    pub window: usize,
    /// Lower action bounds (one value, or one per dimension); default: the data's minimum.
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    pub action_low: Option<Vec<f32>>,
    /// Upper action bounds (one value, or one per dimension); default: the data's maximum.
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    pub action_high: Option<Vec<f32>>,
    /// Model threads for scoring the data (one session per thread).
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// candle threads for training. The networks are small: on 2 cores one thread was ~3x faster
    /// per step than two (RAYON_NUM_THREADS, if set, wins).
    #[arg(long, default_value_t = 1)]
    pub train_threads: usize,
    /// Also train critics for the baselines: AS (reward), RFAS (scorer), or both.
    #[arg(long, value_enum, default_value_t = CriticChoice::None)]
    pub critic: CriticChoice,
    /// Critic training steps.
    #[arg(long, default_value_t = 3000)]
    pub critic_steps: usize,
    /// Hidden layer widths of the critics' Q and V networks.
    #[arg(long, value_delimiter = ',', default_value = "256,256")]
    pub critic_hidden: Vec<usize>,
    /// Expectile of the value regression (IQL's tau).
    #[arg(long, default_value_t = 0.7)]
    pub expectile: f64,
    /// Discount factor of the critics.
    #[arg(long, default_value_t = 0.99)]
    pub discount: f64,
    /// Polyak averaging rate of the target Q.
    #[arg(long, default_value_t = 0.005)]
    pub target_update: f64,
    /// Critic learning rate.
    #[arg(long, default_value_t = 3e-4)]
    pub critic_learning_rate: f64,
    /// Replace OUT if it exists.
    #[arg(long)]
    pub force: bool,
}

#[derive(Debug, Args)]
pub struct RestoreArgs {
    /// The poisoned dataset (file or directory).
    #[arg(value_name = "POISONED")]
    pub poisoned: PathBuf,
    /// The audit file written by the poisoning run.
    #[arg(long, value_name = "FILE")]
    pub audit: PathBuf,
    /// Where to write the restored dataset.
    #[arg(value_name = "OUT")]
    pub output: PathBuf,
    #[command(flatten)]
    pub roles: RoleArgs,
    /// Replace OUT if it exists.
    #[arg(long)]
    pub force: bool,
}

/// Runs a parsed command line.
pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Some(Command::Fit(args)) => run_fit(args),
        Some(Command::Restore(args)) => {
            let restored = crate::audit::restore(&args.poisoned, &args.audit, &args.output, &args.roles.roles(), args.force)?;
            eprintln!("restored {restored} actions into {}", args.output.display());
            Ok(())
        }
        Some(Command::Audit(args)) => {
            set_training_threads(1);
            let report = crate::covertness::audit(&crate::covertness::AuditOptions {
                clean: args.clean,
                poisoned: args.poisoned,
                roles: args.roles.roles(),
                models: args.models,
                seed: args.seed,
                detector_hidden: args.detector_hidden,
                detector_steps: args.detector_steps,
            })?;
            if args.json {
                println!("{}", serde_json::to_string_pretty(&report).expect("report serialises"));
            } else {
                print!("{}", report.to_text());
            }
            Ok(())
        }
        #[cfg(feature = "sql")]
        Some(Command::Sql(args)) => run_sql(args),
        None => run_poison(cli.poison),
    }
}

fn run_poison(args: PoisonArgs) -> Result<()> {
    let (Some(input), Some(output)) = (args.input, args.output) else {
        return Err(Error::Usage("IN and OUT are required".into()));
    };
    let options = FilterOptions {
        input,
        output: output.clone(),
        models: args.models,
        selector: args.selector,
        budget: args.budget,
        scope: args.scope,
        half_width: args.window,
        candidates: args.candidates,
        rewrite: args.rewrite,
        corruption_range: args.corruption_range,
        value_quantile: args.value_quantile,
        seed: args.seed,
        roles: args.roles.roles(),
        audit: args.audit,
        jobs: args.jobs.max(1),
        threads: args.threads.max(1),
        batch_size: args.batch_size.max(1),
        force: args.force,
    };
    let started = std::time::Instant::now();
    let s = filter::run(&options)?;
    let secs = started.elapsed().as_secs_f64();
    eprintln!(
        "{} rows in {} trajectories ({} shard{}), {} actions rewritten ({:.2}%) in {secs:.1}s ({:.0} rows/s)",
        s.rows,
        s.trajectories,
        s.shards,
        if s.shards == 1 { "" } else { "s" },
        s.rewritten,
        100.0 * s.rewritten as f64 / s.rows.max(1) as f64,
        s.rows as f64 / secs.max(1e-9)
    );
    if s.rewritten > 0 {
        eprintln!("mean scorer value of rewritten rows: {:.4} before, {:.4} after", s.mean_score_before(), s.mean_score_after());
    }
    eprintln!("wrote {}", output.display());
    Ok(())
}

/// candle reads its thread count only from RAYON_NUM_THREADS; set it unless the user did.
fn set_training_threads(threads: usize) {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: called before any other thread exists (ONNX Runtime and candle start later).
        unsafe { std::env::set_var("RAYON_NUM_THREADS", threads.max(1).to_string()) };
    }
}

fn run_fit(args: FitArgs) -> Result<()> {
    set_training_threads(args.train_threads);
    let started = std::time::Instant::now();
    let roles = args.roles.roles();
    // Latent size defaults to 2 x act_dim, which needs the data; fit reads the width itself.
    let act_dim_hint = args.latent_dim;
    let options = FitOptions {
        dataset: args.dataset,
        expert: args.expert,
        out: args.out.clone(),
        roles,
        seed: args.seed,
        scorer: ScorerConfig { hidden: args.scorer_hidden, steps: args.scorer_steps, batch_size: args.batch_size, learning_rate: args.learning_rate },
        cvae: CvaeConfig {
            hidden: args.cvae_hidden,
            latent_dim: act_dim_hint.unwrap_or(0),
            beta: args.beta,
            steps: args.cvae_steps,
            batch_size: args.batch_size,
            learning_rate: args.learning_rate,
        },
        scorer_file: args.scorer,
        generator_file: args.generator,
        holdout: args.holdout,
        half_width: args.window,
        action_low: args.action_low,
        action_high: args.action_high,
        threads: args.threads.max(1),
        force: args.force,
        critics: args.critic,
        critic: CriticConfig {
            hidden: args.critic_hidden,
            steps: args.critic_steps,
            batch_size: args.batch_size,
            learning_rate: args.critic_learning_rate,
            expectile: args.expectile,
            discount: args.discount,
            tau: args.target_update,
        },
    };
    let report = fit::fit(&options)?;
    let stages: Vec<String> = report.seconds.iter().map(|(k, v)| format!("{k} {v:.1}s")).collect();
    eprintln!("stages: {}", stages.join(", "));
    eprintln!("wrote bundle {} (digest {}) in {:.1}s", args.out.display(), &report.digest[..12], started.elapsed().as_secs_f64());
    Ok(())
}

#[cfg(feature = "sql")]
fn run_sql(args: SqlArgs) -> Result<()> {
    use crate::sql::session;
    let bundle = crate::bundle::load(&args.models)?;
    let options = crate::sql::SqlOptions {
        seed: args.seed,
        half_width: args.window,
        candidates: args.candidates,
        rewrite: args.rewrite,
        value_quantile: 0.05,
        threads: args.threads.max(1),
        roles: args.roles.roles(),
    };
    let ctx = session::new_session(bundle, options, None)?;
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build().map_err(|e| Error::Runtime(e.to_string()))?;
    let sql_error = |e: datafusion::error::DataFusionError| Error::Usage(format!("SQL: {e}"));
    runtime.block_on(async {
        for table in &args.tables {
            let Some((name, path)) = table.split_once('=') else {
                return Err(Error::Usage(format!("--table takes NAME=PATH, got '{table}'")));
            };
            session::register_table(&ctx, name, std::path::Path::new(path)).await.map_err(sql_error)?;
        }
        let text = match (&args.query, &args.file) {
            (Some(q), _) => Some(q.clone()),
            (None, Some(f)) => Some(std::fs::read_to_string(f).map_err(|e| Error::io(f, e))?),
            (None, None) => None,
        };
        if let Some(text) = text {
            for batches in session::run_statements(&ctx, &text).await.map_err(sql_error)? {
                let table = session::format(&batches).map_err(sql_error)?;
                if !table.is_empty() {
                    println!("{table}");
                }
            }
            return Ok(());
        }
        repl(&ctx).await
    })
}

/// The interactive prompt: statements end with ';', history in ~/.sapa_filter_history.
#[cfg(feature = "sql")]
async fn repl(ctx: &datafusion::prelude::SessionContext) -> Result<()> {
    use rustyline::error::ReadlineError;
    let mut editor = rustyline::DefaultEditor::new().map_err(|e| Error::Runtime(e.to_string()))?;
    let history = std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".sapa_filter_history"));
    if let Some(h) = &history {
        let _ = editor.load_history(h);
    }
    eprintln!("sapa-filter SQL: end statements with ';', Ctrl-D to quit. Functions: sapa_score, sapa_shapley, sapa_tss, sapa_rewrite, sapa_poison.");
    let mut buffer = String::new();
    loop {
        let prompt = if buffer.is_empty() { "sapa> " } else { "  ... " };
        match editor.readline(prompt) {
            Ok(line) => {
                buffer.push_str(&line);
                buffer.push('\n');
                if !line.trim_end().ends_with(';') {
                    continue;
                }
                let _ = editor.add_history_entry(buffer.trim());
                match crate::sql::session::run_statements(ctx, &buffer).await {
                    Ok(results) => {
                        for batches in results {
                            match crate::sql::session::format(&batches) {
                                Ok(t) if !t.is_empty() => println!("{t}"),
                                Ok(_) => {}
                                Err(e) => eprintln!("error: {e}"),
                            }
                        }
                    }
                    Err(e) => eprintln!("error: {e}"),
                }
                buffer.clear();
            }
            Err(ReadlineError::Interrupted) => buffer.clear(),
            Err(ReadlineError::Eof) => break,
            Err(e) => return Err(Error::Runtime(e.to_string())),
        }
    }
    if let Some(h) = &history {
        let _ = editor.save_history(h);
    }
    Ok(())
}
