//! `sapa-filter cluster executor`: a Ballista executor with the SAPA codecs and this process's
//! copy of the bundle.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use ballista_executor::executor_process::{ExecutorProcessConfig, start_executor_process};

use super::codec::{SapaLogicalCodec, SapaPhysicalCodec};
use super::{Catalog, Role, TAG, check_reachable, runtime, socket_addr};
use crate::error::{Error, Result};
use crate::sql::SqlOptions;

pub struct ExecutorOptions {
    /// The scheduler, HOST:PORT.
    pub scheduler: String,
    pub models: PathBuf,
    /// Where the Arrow Flight service (shuffle data, results) listens, HOST:PORT.
    pub bind: String,
    /// The port of the task gRPC service (on the same host).
    pub grpc_port: u16,
    pub id: String,
    /// Tasks run at once.
    pub concurrency: usize,
    pub threads: usize,
    pub heartbeat_seconds: u64,
    pub work_dir: Option<PathBuf>,
    /// Test hook: `sapa_score` announces itself and sleeps this long per batch.
    pub test_delay: Option<Duration>,
}

/// Runs the executor until SIGINT or SIGTERM (Ballista's own handler) or the scheduler stops it.
pub fn run_executor(options: ExecutorOptions) -> Result<()> {
    let scheduler = socket_addr(&options.scheduler, "--scheduler")?;
    let bind = socket_addr(&options.bind, "--bind")?;
    if bind.port() == 0 || options.grpc_port == 0 {
        // Ballista advertises the configured ports, so they must be real ones.
        return Err(Error::Usage(
            "an executor needs fixed ports: --bind HOST:PORT and --grpc-port with PORT > 0".into(),
        ));
    }
    check_reachable(scheduler)?;
    let role = Role::Executor { id: options.id.clone(), addr: bind.to_string() };
    let catalog = Arc::new(Catalog::load(
        &options.models,
        role,
        SqlOptions { threads: options.threads, ..SqlOptions::default() },
        options.test_delay,
    )?);
    let config = ExecutorProcessConfig {
        executor_id: options.id.clone(),
        bind_host: bind.ip().to_string(),
        external_host: Some(bind.ip().to_string()),
        port: bind.port(),
        grpc_port: options.grpc_port,
        scheduler_host: scheduler.ip().to_string(),
        scheduler_port: scheduler.port(),
        scheduler_connect_timeout_seconds: 0,
        vcores: options.concurrency.max(1),
        work_dir: options.work_dir.as_ref().map(|d| d.display().to_string()),
        executor_heartbeat_interval_seconds: options.heartbeat_seconds.max(1),
        override_function_registry: Some(Arc::new(catalog.registry())),
        override_logical_codec: Some(Arc::new(SapaLogicalCodec::new(catalog.clone()))),
        override_physical_codec: Some(Arc::new(SapaPhysicalCodec::new(catalog.clone()))),
        ..ExecutorProcessConfig::default()
    };
    crate::console::print_line(&format!(
        "{TAG} executor {} starting ({bind}, task port {}, bundle {})",
        options.id,
        options.grpc_port,
        catalog.bundle.dir.display()
    ));
    runtime()?
        .block_on(start_executor_process(Arc::new(config)))
        .map_err(|e| Error::Runtime(format!("{TAG} executor {}: {e}", options.id)))
}
