//! `sapa-filter cluster scheduler|executor` (feature `ballista`).

use std::path::PathBuf;

use clap::{Args, Subcommand};

use crate::bundle::DEFAULT_BUNDLE_DIR;
use crate::error::Result;
use crate::scoring::DEFAULT_MODEL_THREADS;

#[derive(Debug, Args)]
#[command(after_help = "Example, three processes on one machine (docs/cluster.md for several):
  sapa-filter cluster scheduler --bind 127.0.0.1:50050 --models models/pendulum
  sapa-filter cluster executor --scheduler 127.0.0.1:50050 --models models/pendulum --bind 127.0.0.1:50051 --grpc-port 50052 --id e1
  sapa-filter sql --engine ballista --scheduler df://127.0.0.1:50050 --models models/pendulum \\
      \"COPY (SELECT * FROM sapa_poison('/data/steps.parquet', 0.1)) TO '/data/poisoned.parquet'\"

Every process must load the same bundle: a function travels as its name and the bundle's
digests, and a process with another bundle refuses it. Paths in queries must mean the same
file on every machine (shared storage).")]
pub struct ClusterArgs {
    #[command(subcommand)]
    pub role: ClusterRole,
}

#[derive(Debug, Subcommand)]
pub enum ClusterRole {
    /// Plan queries and hand their tasks to executors. Prints `sapa-cluster: scheduler listening
    /// on HOST:PORT`, then a line for each executor that registers or is lost.
    Scheduler(SchedulerArgs),
    /// Run tasks for a scheduler.
    Executor(ExecutorArgs),
}

#[derive(Debug, Args)]
pub struct SchedulerArgs {
    /// Address to listen on (port 0: any free port, printed).
    #[arg(long, default_value = "127.0.0.1:50050", value_name = "HOST:PORT")]
    pub bind: String,
    /// Model bundle: the scheduler decodes and plans the SAPA functions.
    #[arg(long, short = 'm', value_name = "DIR", default_value = DEFAULT_BUNDLE_DIR)]
    pub models: PathBuf,
    /// Seconds without a heartbeat before an executor counts as lost.
    #[arg(long, default_value_t = 10, value_name = "SECONDS")]
    pub executor_timeout: u64,
    /// When an executor is lost, re-run its work elsewhere (Ballista's behaviour) instead of
    /// failing the queries that were running.
    #[arg(long)]
    pub recover: bool,
}

#[derive(Debug, Args)]
pub struct ExecutorArgs {
    /// The scheduler's address.
    #[arg(long, value_name = "HOST:PORT")]
    pub scheduler: String,
    /// Model bundle: the same bundle as the scheduler's and the client's.
    #[arg(long, short = 'm', value_name = "DIR", default_value = DEFAULT_BUNDLE_DIR)]
    pub models: PathBuf,
    /// Address of the data (Arrow Flight) service, as other processes reach it; a fixed port.
    #[arg(long, default_value = "127.0.0.1:50051", value_name = "HOST:PORT")]
    pub bind: String,
    /// Port of the task service, on the same host.
    #[arg(long, default_value_t = 50052, value_name = "PORT")]
    pub grpc_port: u16,
    /// Name in the scheduler's messages and errors.
    #[arg(long, default_value = "executor")]
    pub id: String,
    /// Tasks run at once.
    #[arg(long, default_value_t = 1, value_name = "N")]
    pub concurrency: usize,
    /// Model threads of each ONNX session.
    #[arg(long, default_value_t = DEFAULT_MODEL_THREADS)]
    pub threads: usize,
    /// Seconds between heartbeats to the scheduler.
    #[arg(long, default_value_t = 2, value_name = "SECONDS")]
    pub heartbeat: u64,
    /// Directory for shuffle files (default: a temporary directory).
    #[arg(long, value_name = "DIR")]
    pub work_dir: Option<PathBuf>,
    /// Test hook: sapa_score announces itself on stdout and sleeps this long per batch.
    #[arg(long, hide = true, value_name = "MS")]
    pub test_delay_ms: Option<u64>,
}

pub fn run_cluster(args: ClusterArgs) -> Result<()> {
    use crate::cluster::{executor, scheduler};
    match args.role {
        ClusterRole::Scheduler(a) => scheduler::run_scheduler(scheduler::SchedulerOptions {
            bind: a.bind,
            models: a.models,
            executor_timeout: a.executor_timeout,
            recover: a.recover,
            threads: DEFAULT_MODEL_THREADS,
        }),
        ClusterRole::Executor(a) => executor::run_executor(executor::ExecutorOptions {
            scheduler: a.scheduler,
            models: a.models,
            bind: a.bind,
            grpc_port: a.grpc_port,
            id: a.id,
            concurrency: a.concurrency,
            threads: a.threads.max(1),
            heartbeat_seconds: a.heartbeat,
            work_dir: a.work_dir,
            test_delay: a.test_delay_ms.map(std::time::Duration::from_millis),
        }),
    }
}
