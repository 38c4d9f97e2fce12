//! `sapa-filter cluster scheduler`: Ballista's scheduler with the SAPA codecs and strict
//! executor loss.

use std::path::PathBuf;
use std::sync::Arc;

use ballista_core::utils::{default_config_producer, default_session_builder};
use ballista_scheduler::cluster::BallistaCluster;
use ballista_scheduler::cluster::memory::{InMemoryClusterState, InMemoryJobState};
use ballista_scheduler::config::{SchedulerConfig, TaskDistributionPolicy};
use ballista_scheduler::scheduler_process::{create_scheduler, start_grpc_service_with_listener};
use ballista_scheduler::state::session_manager::share_file_statistics_cache;
use datafusion_proto::protobuf::{LogicalPlanNode, PhysicalPlanNode};

use super::codec::{SapaLogicalCodec, SapaPhysicalCodec};
use super::strict::{LossLedger, StrictJobState, watch_losses};
use super::{Catalog, Role, TAG};
use crate::error::{Error, Result};
use crate::sql::SqlOptions;

pub struct SchedulerOptions {
    /// Address to listen on; port 0 picks a free one (printed).
    pub bind: String,
    pub models: PathBuf,
    /// Seconds without a heartbeat after which an executor counts as lost.
    pub executor_timeout: u64,
    /// Keep Ballista's recovery (re-run lost work) instead of failing the query.
    pub recover: bool,
    pub threads: usize,
}

/// Runs the scheduler until SIGINT or SIGTERM.
pub fn run_scheduler(options: SchedulerOptions) -> Result<()> {
    // The scheduler decodes and plans every query, so it needs the functions (not to run them).
    let catalog = Arc::new(Catalog::load(
        &options.models,
        Role::Scheduler,
        SqlOptions { threads: options.threads, ..SqlOptions::default() },
        None,
    )?);
    let runtime = super::runtime()?;
    let cluster_error =
        |e: ballista_core::error::BallistaError| Error::Runtime(format!("{TAG} scheduler: {e}"));
    runtime.block_on(async {
        let listener = tokio::net::TcpListener::bind(&options.bind).await.map_err(|e| Error::Usage(format!("cannot listen on {}: {e}", options.bind)))?;
        let addr = listener.local_addr().map_err(|e| Error::Runtime(e.to_string()))?;
        let timeout = options.executor_timeout.max(2);
        let config = SchedulerConfig {
            bind_host: addr.ip().to_string(),
            bind_port: addr.port(),
            // What executors are told to call back: the real address, also for port 0.
            external_host: addr.ip().to_string(),
            task_distribution: TaskDistributionPolicy::RoundRobin,
            executor_timeout_seconds: timeout,
            expire_dead_executor_interval_seconds: 1,
            no_executors_grace_period_seconds: timeout,
            override_logical_codec: Some(Arc::new(SapaLogicalCodec::new(catalog.clone()))),
            override_physical_codec: Some(Arc::new(SapaPhysicalCodec::new(catalog.clone()))),
            ..SchedulerConfig::default()
        };
        config.validate().map_err(cluster_error)?;
        let ledger = Arc::new(LossLedger::default());
        let jobs = InMemoryJobState::new(config.scheduler_id.clone(), share_file_statistics_cache(Arc::new(default_session_builder)), Arc::new(default_config_producer));
        let cluster = BallistaCluster::new(Arc::new(InMemoryClusterState::default()), Arc::new(StrictJobState::new(Arc::new(jobs), ledger.clone())));
        let scheduler = create_scheduler::<LogicalPlanNode, PhysicalPlanNode>(cluster, Arc::new(config)).await.map_err(cluster_error)?;
        crate::console::print_line(&format!("{TAG} scheduler listening on {addr} (bundle {})", catalog.bundle.dir.display()));
        let watcher = tokio::spawn(watch_losses(scheduler.clone(), ledger, options.recover));
        tokio::select! {
            served = start_grpc_service_with_listener(listener, scheduler) => served.map_err(cluster_error)?,
            watched = watcher => watched.map_err(|e| Error::Runtime(e.to_string()))?.map_err(cluster_error)?,
            _ = super::shutdown_signal() => eprintln!("{TAG} scheduler stopping"),
        }
        Ok(())
    })
}
