//! Strict executor loss: a query that was running when an executor left the cluster fails, with
//! a message naming the executor.
//!
//! Ballista 55.0.0 recovers instead: it re-runs the lost tasks (and the stages whose shuffle
//! output lived there) on the executors left. That result would be correct (every SAPA value is
//! a function of the input, bundle and seed), but a data job that lost a machine should say so,
//! not slow down silently; `cluster scheduler --recover` keeps Ballista's behaviour.
//!
//! How: [`watch_losses`] listens to the cluster's events; when an executor is removed it records
//! a message for every running job and cancels it. [`StrictJobState`] wraps the in-memory job
//! state and, when a recorded job is saved as failed (a cancelled job is saved as "Cancelled"),
//! saves it with the recorded message instead; that save is what notifies the waiting client.

use std::collections::{HashMap, HashSet};
use std::sync::{Arc, Mutex};

use ballista_core::error::Result;
use ballista_core::serde::protobuf::{JobStatus, job_status};
use ballista_core::{JobId, JobStatusSubscriber};
use ballista_scheduler::cluster::{ClusterStateEvent, JobState, JobStateEventStream};
use ballista_scheduler::scheduler_server::SchedulerServer;
use ballista_scheduler::state::execution_graph::ExecutionGraphBox;
use datafusion::prelude::{SessionConfig, SessionContext};
use datafusion_proto::protobuf::{LogicalPlanNode, PhysicalPlanNode};
use futures::StreamExt;

use super::TAG;

/// Messages of the jobs stopped because an executor left, by job.
#[derive(Default)]
pub struct LossLedger {
    messages: Mutex<HashMap<JobId, String>>,
}

impl LossLedger {
    fn record(&self, job: JobId, message: String) {
        self.messages.lock().unwrap().entry(job).or_insert(message);
    }

    fn message(&self, job: &JobId) -> Option<String> {
        self.messages.lock().unwrap().get(job).cloned()
    }
}

/// The in-memory job state, with the failures of [`LossLedger`]'s jobs re-worded.
pub struct StrictJobState {
    inner: Arc<dyn JobState>,
    ledger: Arc<LossLedger>,
}

impl StrictJobState {
    pub fn new(inner: Arc<dyn JobState>, ledger: Arc<LossLedger>) -> Self {
        StrictJobState { inner, ledger }
    }
}

fn is_failed(status: &JobStatus) -> bool {
    matches!(status.status, Some(job_status::Status::Failed(_)))
}

#[async_trait::async_trait]
impl JobState for StrictJobState {
    fn accept_job(&self, job_id: &JobId, job_name: &str, queued_at: u64) -> Result<()> {
        self.inner.accept_job(job_id, job_name, queued_at)
    }

    fn pending_job_number(&self) -> usize {
        self.inner.pending_job_number()
    }

    async fn submit_job(
        &self,
        job_id: JobId,
        graph: &ExecutionGraphBox,
        subscriber: Option<JobStatusSubscriber>,
    ) -> Result<()> {
        self.inner.submit_job(job_id, graph, subscriber).await
    }

    async fn get_jobs(&self) -> Result<HashSet<JobId>> {
        self.inner.get_jobs().await
    }

    async fn get_all_jobs(&self) -> Result<HashSet<JobId>> {
        self.inner.get_all_jobs().await
    }

    async fn get_job_status(&self, job_id: &JobId) -> Result<Option<JobStatus>> {
        let mut status = self.inner.get_job_status(job_id).await?;
        if let (Some(s), Some(message)) = (status.as_mut(), self.ledger.message(job_id))
            && let Some(job_status::Status::Failed(failed)) = s.status.as_mut()
        {
            failed.error = message;
        }
        Ok(status)
    }

    async fn get_execution_graph(&self, job_id: &JobId) -> Result<Option<ExecutionGraphBox>> {
        self.inner.get_execution_graph(job_id).await
    }

    async fn save_job(&self, job_id: &JobId, graph: &ExecutionGraphBox) -> Result<()> {
        match self.ledger.message(job_id) {
            Some(message) if is_failed(graph.status()) => {
                let mut reworded = graph.cloned();
                reworded.fail_job(message);
                self.inner.save_job(job_id, &reworded).await
            }
            _ => self.inner.save_job(job_id, graph).await,
        }
    }

    async fn fail_unscheduled_job(&self, job_id: &JobId, reason: String) -> Result<()> {
        self.inner.fail_unscheduled_job(job_id, reason).await
    }

    async fn remove_job(&self, job_id: &JobId) -> Result<()> {
        self.inner.remove_job(job_id).await
    }

    async fn try_acquire_job(&self, job_id: &JobId) -> Result<Option<ExecutionGraphBox>> {
        self.inner.try_acquire_job(job_id).await
    }

    async fn job_state_events(&self) -> Result<JobStateEventStream> {
        self.inner.job_state_events().await
    }

    async fn create_or_update_session(
        &self,
        session_id: &str,
        config: &SessionConfig,
    ) -> Result<Arc<SessionContext>> {
        self.inner.create_or_update_session(session_id, config).await
    }

    async fn remove_session(&self, session_id: &str) -> Result<()> {
        self.inner.remove_session(session_id).await
    }

    fn produce_config(&self) -> SessionConfig {
        self.inner.produce_config()
    }
}

/// Prints executors joining and leaving (the lines tests and operators wait for) and, unless
/// `recover`, stops the running jobs of an executor that left.
pub async fn watch_losses(
    scheduler: SchedulerServer<LogicalPlanNode, PhysicalPlanNode>,
    ledger: Arc<LossLedger>,
    recover: bool,
) -> Result<()> {
    let mut events = scheduler.cluster_state_events().await?;
    let mut addresses: HashMap<String, String> = HashMap::new();
    while let Some(event) = events.next().await {
        match event {
            ClusterStateEvent::RegisteredExecutor { executor_id } => {
                let addr = match scheduler
                    .state
                    .executor_manager
                    .get_executor_metadata(&executor_id)
                    .await
                {
                    Ok(m) => format!("{}:{}", m.host, m.port),
                    Err(_) => "address unknown".into(),
                };
                crate::console::print_line(&format!(
                    "{TAG} executor {executor_id} registered ({addr})"
                ));
                addresses.insert(executor_id, addr);
            }
            ClusterStateEvent::RemovedExecutor { executor_id } => {
                let addr =
                    addresses.remove(&executor_id).unwrap_or_else(|| "address unknown".into());
                crate::console::print_line(&format!("{TAG} executor {executor_id} lost ({addr})"));
                if recover {
                    continue;
                }
                let running: Vec<JobId> =
                    scheduler.state.task_manager.get_running_job_cache().keys().cloned().collect();
                for job_id in running {
                    let message = format!(
                        "{TAG} executor {executor_id} ({addr}) left the cluster while this query ran; the query was stopped (start the scheduler with --recover to re-run lost work instead)"
                    );
                    eprintln!("{TAG} stopping job {job_id}: executor {executor_id} left");
                    ledger.record(job_id.clone(), message);
                    scheduler.cancel_job(job_id).await?;
                }
            }
        }
    }
    Ok(())
}
