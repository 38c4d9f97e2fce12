//! `sapa-filter sql --engine ballista`: a session whose queries run on the cluster.
//!
//! Order matters (Ballista 55.0.0): connecting captures the plan codec from the session's
//! configuration and then *replaces* the session's scalar and window functions with Ballista's
//! defaults, so the codec is set before and the SAPA functions are registered after.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use arrow::array::RecordBatch;
use ballista::prelude::{SessionConfigExt, SessionContextExt};
use datafusion::error::{DataFusionError, Result as DfResult};
use datafusion::execution::SessionStateBuilder;
use datafusion::prelude::{SessionConfig, SessionContext};
use datafusion::sql::parser::{DFParser, Statement};

use super::codec::{SapaLogicalCodec, SapaPhysicalCodec};
use super::poison::ClusterPoison;
use super::{Catalog, Role, TAG};
use super::{check_reachable, socket_addr};
use crate::error::{Error, Result};
use crate::sql::{SqlOptions, register_functions};

/// Connects to the scheduler at `url` (`df://HOST:PORT` or `HOST:PORT`) with the SAPA functions
/// of `models` for `options`.
pub async fn connect(url: &str, models: &Path, options: &SqlOptions) -> Result<SessionContext> {
    let addr = socket_addr(url.strip_prefix("df://").unwrap_or(url), "--scheduler")?;
    // Ballista connects lazily, at the first query; an unreachable scheduler is reported here.
    check_reachable(addr)?;
    let catalog = Arc::new(Catalog::load(models, Role::Client, options.clone(), None)?);
    let config = SessionConfig::new_with_ballista()
        .with_information_schema(true)
        // Ballista 55.0.0's adaptive planner ranked wrongly in 2 of 4 runs of the plain-SQL
        // attack on one cluster (ROW_NUMBER over phi wrong in 39,857 of 40,000 rows, phi and the
        // shares right); with it off, every run gave the CLI's actions (docs/cluster.md).
        .with_ballista_adaptive_query_planner(false)
        .with_ballista_logical_extension_codec(Arc::new(SapaLogicalCodec::new(catalog.clone())))
        .with_ballista_physical_extension_codec(Arc::new(SapaPhysicalCodec::new(catalog.clone())));
    let state = SessionStateBuilder::new().with_default_features().with_config(config).build();
    let ctx =
        SessionContext::remote_with_state(&format!("df://{addr}"), state).await.map_err(|e| {
            Error::Runtime(format!("{TAG} cannot connect to the scheduler at {addr}: {e}"))
        })?;
    let ctx = ctx.enable_url_table();
    let functions = catalog.functions(&catalog.key_for(options))?;
    register_functions(&ctx, &functions);
    ctx.register_udtf("sapa_poison", Arc::new(ClusterPoison::new(catalog, options.clone())));
    Ok(ctx)
}

/// Runs every statement of `sql` in order on the cluster; returns the batches of each.
///
/// A `COPY ... TO` a local path writes into a staging directory beside the target and is renamed
/// into place once the cluster reports success, so a failed or stopped query leaves no partial
/// output at the target. (The executor that runs the last stage writes the file: on a real
/// cluster the target must be on storage that the client sees too, docs/cluster.md.)
pub async fn run_statements(ctx: &SessionContext, sql: &str) -> DfResult<Vec<Vec<RecordBatch>>> {
    let dialect = datafusion::sql::sqlparser::dialect::GenericDialect {};
    let statements = DFParser::parse_sql_with_dialect(sql, &dialect)?;
    let mut results = Vec::new();
    for mut statement in statements {
        let staging = match &mut statement {
            Statement::CopyTo(copy) if !copy.target.contains("://") => {
                let staging = Staging::new(Path::new(&copy.target))
                    .map_err(|e| DataFusionError::External(Box::new(e)))?;
                copy.target = staging.staged_target().display().to_string();
                Some(staging)
            }
            _ => None,
        };
        let run = async {
            let plan = ctx.state().statement_to_plan(statement).await?;
            ctx.execute_logical_plan(plan).await?.collect().await
        };
        let batches = run.await;
        match (batches, staging) {
            (Ok(batches), Some(staging)) => {
                staging.commit().map_err(|e| DataFusionError::External(Box::new(e)))?;
                results.push(batches);
            }
            (Ok(batches), None) => results.push(batches),
            // `staging` is dropped here: the staging directory goes, the target is untouched.
            (Err(e), _) => return Err(e),
        }
    }
    Ok(results)
}

/// A COPY target's staging directory: `<parent>/.<name>.sapa-staging-<pid>-<n>/<name>`.
/// Dropping it removes the directory: after a commit it is empty, otherwise it holds what a
/// failed query left.
struct Staging {
    dir: PathBuf,
    target: PathBuf,
}

static STAGINGS: AtomicUsize = AtomicUsize::new(0);

impl Staging {
    fn new(target: &Path) -> Result<Self> {
        let target = std::path::absolute(target).map_err(|e| Error::io(target, e))?;
        let (Some(parent), Some(name)) = (target.parent(), target.file_name()) else {
            return Err(Error::Usage(format!("COPY target {} has no file name", target.display())));
        };
        let n = STAGINGS.fetch_add(1, Ordering::Relaxed);
        let dir = parent.join(format!(
            ".{}.sapa-staging-{}-{n}",
            name.to_string_lossy(),
            std::process::id()
        ));
        std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        Ok(Staging { dir, target })
    }

    fn staged_target(&self) -> PathBuf {
        self.dir.join(self.target.file_name().expect("checked in new"))
    }

    fn commit(self) -> Result<()> {
        let staged = self.staged_target();
        if !staged.exists() {
            return Err(Error::Runtime(format!(
                "{TAG} the cluster reported COPY done but {} is missing: is the target on storage that the executors and the client share?",
                staged.display()
            )));
        }
        std::fs::rename(&staged, &self.target).map_err(|e| Error::io(&self.target, e))
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// The `sql --engine ballista` command: tables (absolutised, as every process resolves them),
/// then the statements or the prompt.
pub fn run(
    url: &str,
    models: &Path,
    options: SqlOptions,
    job: crate::sql::prompt::SqlJob,
) -> Result<()> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| Error::Runtime(e.to_string()))?;
    let sql_error =
        |e: DataFusionError| Error::Usage(format!("SQL on the cluster: {}", super::explain(&e)));
    runtime.block_on(async {
        let ctx = connect(url, models, &options).await?;
        crate::sql::session::register_table_args(&ctx, &job.tables, true, sql_error).await?;
        let Some(text) = job.statements else {
            return Err(Error::Usage("--engine ballista runs the given statements (QUERY or --file); the interactive prompt is local only".into()));
        };
        let results = run_statements(&ctx, &text).await.map_err(sql_error)?;
        crate::sql::session::print_results(&results).map_err(sql_error)
    })
}
