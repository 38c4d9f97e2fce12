//! Command-line interface: argument definitions (clap) and dispatch to the library.

pub mod attack;
#[cfg(feature = "ballista")]
mod cluster;
mod defenders;
mod fit;
mod poison;
pub mod report;

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};

use serde_json::json;

use crate::error::Result;
use report::Report;

#[cfg(feature = "sql")]
use crate::{bundle::DEFAULT_BUNDLE_DIR, scoring::DEFAULT_MODEL_THREADS};
pub use defenders::{AuditArgs, DefendArgs, PanelArgs};
pub use fit::FitArgs;
pub use poison::{PoisonArgs, RoleArgs};

const ABOUT: &str = "Red-team offline-RL datasets with the Shapley Action-Poisoning Attack (SAPA).";

const LONG_ABOUT: &str = "\
Red-team offline-RL datasets with the Shapley Action-Poisoning Attack (SAPA).

`sapa-filter IN OUT --models DIR` finds the key actions of every trajectory without any reward
signal -- the steps whose scorer output stands out most from what their neighbours predict
(a windowed conditional Shapley value) -- and rewrites them with worst-case actions from a
CVAE generator, meant to pass unnoticed (`sapa-filter audit` measures how visible they are). Everything else in the data is left byte for byte as it was. Use it to
measure how fragile an offline-RL pipeline is, and to test defences against such poisoning.

IN and OUT are Parquet files, or directories of Parquet shards (relative names are kept); IN
may also be a glob. `sapa-filter fit` trains the model bundle that --models points at;
`sapa-filter restore` undoes a run exactly from its --audit file.

Examples:
  sapa-filter fit --dataset data.parquet --expert expert.parquet --out models/mine
  sapa-filter data.parquet poisoned.parquet --models models/mine --budget 0.1 --audit audit.parquet
  sapa-filter restore poisoned.parquet --audit audit.parquet restored.parquet";

const EXIT_STATUS: &str = "\
Exit status:
  0        the command did what it was asked
  2        an error: bad input (the message names the file, row and column), bad models, a
           usage error, a failed write; nothing is left at OUT
  129, 130, 143
           stopped by SIGHUP, SIGINT (Ctrl-C) or SIGTERM (128 + the signal); nothing is left at OUT

`-h` lists the flags in a line each; `--help` says more about each one.";

#[derive(Debug, Parser)]
#[command(name = "sapa-filter", version, about = ABOUT, long_about = LONG_ABOUT, after_long_help = EXIT_STATUS)]
#[command(
    args_conflicts_with_subcommands = true,
    subcommand_negates_reqs = true,
    disable_help_subcommand = true
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Option<Command>,

    /// Log to stderr: -v stages, -vv details (RUST_LOG overrides).
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    pub verbose: u8,

    /// Print nothing but errors: no progress bars, no summary lines.
    #[arg(short, long, global = true, conflicts_with = "verbose")]
    pub quiet: bool,

    /// Print the summary as one JSON object on stdout (no progress bars).
    #[arg(long, global = true)]
    pub json: bool,

    #[command(flatten)]
    pub poison: PoisonArgs,
}

impl Cli {
    /// How the command reports what it did.
    pub fn report(&self) -> Report {
        Report { json: self.json, quiet: self.quiet }
    }
}

// The variants are parsed flags, built once per process: boxing the large ones buys nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Train a model bundle (scorer, CVAE generator, statistics) on a dataset and expert data.
    Fit(FitArgs),
    /// Undo a poisoning run exactly, from its audit file.
    ///
    /// Each shard comes back byte for byte when the audit's companion <stem>.originals.parquet is
    /// beside it, else its values.
    Restore(RestoreArgs),
    /// How visible a poisoning is, to a panel of defenders.
    ///
    /// Three label-free defenders and one oracle, against the truth from a clean copy or the
    /// run's audit file, plus first-look statistics.
    Audit(AuditArgs),
    /// The defender's side: drop the rows a label-free detector scores highest.
    Defend(DefendArgs),
    /// Run SQL over Parquet files with the SAPA functions; no query: a prompt.
    ///
    /// sapa_score, sapa_shapley, sapa_tss, sapa_rewrite and sapa_poison are registered.
    #[cfg(feature = "sql")]
    Sql(SqlArgs),
    /// Run a Ballista scheduler or executor that knows the SAPA functions.
    ///
    /// `sql --engine ballista` is the client (docs/cluster.md).
    #[cfg(feature = "ballista")]
    Cluster(cluster::ClusterArgs),
}

/// Where `sapa-filter sql` runs its queries.
#[cfg(feature = "sql")]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum Engine {
    /// In this process (DataFusion).
    #[default]
    Datafusion,
    /// On a Ballista cluster (`--scheduler`; build with the `ballista` feature).
    Ballista,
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
    #[arg(long, short = 'm', value_name = "DIR", default_value = DEFAULT_BUNDLE_DIR)]
    pub models: PathBuf,
    /// Register a table: NAME=PATH, where PATH is a Parquet file, a directory of shards or a glob.
    #[arg(long = "table", value_name = "NAME=PATH")]
    pub tables: Vec<String>,
    /// The attack's settings, as the filter's: sapa_rewrite's rewrite or proposal, the window
    /// and sequence of sapa_shapley and sapa_tss, and sapa_poison's defaults (its selector and
    /// seed arguments override --selector and --seed).
    #[command(flatten)]
    pub attack: attack::AttackArgs,
    /// Model threads: each model is opened once per thread and every call's rows are split between them.
    #[arg(long, default_value_t = DEFAULT_MODEL_THREADS)]
    pub threads: usize,
    #[command(flatten)]
    pub roles: RoleArgs,
    /// Where the queries run: in this process, or on a Ballista cluster (docs/cluster.md).
    #[arg(long, value_enum, default_value_t = Engine::Datafusion)]
    pub engine: Engine,
    /// With --engine ballista: the scheduler, df://HOST:PORT.
    #[arg(long, value_name = "URL")]
    pub scheduler: Option<String>,
}

#[derive(Debug, Args)]
pub struct RestoreArgs {
    /// The poisoned dataset (file or directory).
    #[arg(value_name = "POISONED")]
    pub poisoned: PathBuf,
    /// The audit file written by the poisoning run (its companion <stem>.originals.parquet,
    /// written beside it, makes the restored shards the original files byte for byte).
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

/// Runs a parsed command line as the binary does: signal handlers for the commands that write a
/// dataset, then [`execute`], then its summary on stdout with `--json`.
pub fn run(cli: Cli) -> Result<()> {
    let report = cli.report();
    if matches!(cli.command, None | Some(Command::Restore(_) | Command::Defend(_))) {
        crate::interrupt::install()?;
    }
    let pretty = matches!(cli.command, Some(Command::Audit(_)));
    let summary = execute(cli)?;
    if report.json && !summary.is_null() {
        let text = if pretty {
            serde_json::to_string_pretty(&summary)
        } else {
            serde_json::to_string(&summary)
        };
        report::print_stdout(&text.expect("a summary serialises"));
    }
    Ok(())
}

/// Runs a parsed command and returns its summary: what `--json` prints (null for `sql` and
/// `cluster`, which print their own results). Installs no signal handler: a host that embeds the
/// library (the Python module) stops a run with [`crate::interrupt::request`].
pub fn execute(cli: Cli) -> Result<serde_json::Value> {
    let report = cli.report();
    match cli.command {
        Some(Command::Fit(args)) => fit::run_fit(args, report),
        Some(Command::Restore(args)) => run_restore(args, report),
        Some(Command::Audit(args)) => defenders::run_audit(args, report),
        Some(Command::Defend(args)) => defenders::run_defend(args, report),
        #[cfg(feature = "sql")]
        Some(Command::Sql(args)) => run_sql(args).map(|()| serde_json::Value::Null),
        #[cfg(feature = "ballista")]
        Some(Command::Cluster(args)) => {
            cluster::run_cluster(args).map(|()| serde_json::Value::Null)
        }
        None => poison::run_poison(cli.poison, report),
    }
}

fn run_restore(args: RestoreArgs, report: Report) -> Result<serde_json::Value> {
    let started = std::time::Instant::now();
    let restored = crate::audit::restore(
        &args.poisoned,
        &args.audit,
        &args.output,
        &args.roles.roles(),
        args.force,
    )?;
    let shards = restored.exact_shards + restored.value_shards;
    if restored.in_place_files > 0 {
        report.line(format!(
            "restored {} actions into {}: written back in place into its HDF5 file",
            restored.actions,
            args.output.display()
        ));
    } else {
        report.line(format!(
            "restored {} actions into {}: {} of {shards} shard{} byte for byte",
            restored.actions,
            args.output.display(),
            restored.exact_shards,
            if shards == 1 { "" } else { "s" }
        ));
        if restored.value_shards > 0 {
            let companion = crate::output::originals::companion_of(&args.audit);
            report.line(format!("{} shard{} restored by value (the action column re-encoded): no matching record in {}", restored.value_shards, if restored.value_shards == 1 { "" } else { "s" }, companion.display()));
        }
    }
    Ok(json!({
        "command": "restore",
        "poisoned": args.poisoned,
        "audit": args.audit,
        "output": args.output,
        "actions": restored.actions,
        "exact_shards": restored.exact_shards,
        "value_shards": restored.value_shards,
        "in_place_files": restored.in_place_files,
        "seconds": report::seconds(started),
    }))
}

#[cfg(feature = "sql")]
fn run_sql(args: SqlArgs) -> Result<()> {
    let options = crate::sql::SqlOptions {
        attack: args.attack.settings(),
        threads: args.threads.max(1),
        roles: args.roles.roles(),
    };
    let statements = match (args.query, &args.file) {
        (Some(q), _) => Some(q),
        (None, Some(f)) => Some(std::fs::read_to_string(f).map_err(|e| crate::Error::io(f, e))?),
        (None, None) => None,
    };
    let job = crate::sql::prompt::SqlJob { tables: args.tables, statements };
    match (args.engine, args.scheduler) {
        (Engine::Datafusion, None) => crate::sql::prompt::run(crate::bundle::load(&args.models)?, options, job),
        (Engine::Datafusion, Some(_)) => Err(crate::Error::Usage("--scheduler goes with --engine ballista".into())),
        (Engine::Ballista, None) => Err(crate::Error::Usage("--engine ballista needs --scheduler df://HOST:PORT".into())),
        #[cfg(feature = "ballista")]
        (Engine::Ballista, Some(url)) => crate::cluster::client::run(&url, &args.models, options, job),
        #[cfg(not(feature = "ballista"))]
        (Engine::Ballista, Some(_)) => Err(crate::Error::Usage("this sapa-filter was built without the cluster engine: rebuild with `--features ballista`".into())),
    }
}
