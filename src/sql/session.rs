//! Sessions and statement execution for `sapa-filter sql` and the sqllogictest suite.

use std::path::Path;

use arrow::array::RecordBatch;
use datafusion::error::{DataFusionError, Result as DfResult};
use datafusion::prelude::{ParquetReadOptions, SessionConfig, SessionContext};

use super::{SqlOptions, register};
use crate::bundle::LoadedBundle;
use crate::error::{Error, Result};

/// A session with the SAPA functions of `bundle` and `'path.parquet'` usable as a table.
pub fn new_session(
    bundle: LoadedBundle,
    options: SqlOptions,
    target_partitions: Option<usize>,
) -> Result<SessionContext> {
    let mut config = SessionConfig::new().with_information_schema(true);
    if let Some(n) = target_partitions {
        config = config.with_target_partitions(n);
    }
    let ctx = SessionContext::new_with_config(config).enable_url_table();
    register(&ctx, bundle, options)?;
    Ok(ctx)
}

/// Registers a Parquet file, a directory of shards or a glob as table `name`.
pub async fn register_table(ctx: &SessionContext, name: &str, path: &Path) -> DfResult<()> {
    let mut location = path.display().to_string();
    if path.is_dir() && !location.ends_with('/') {
        location.push('/');
    }
    ctx.register_parquet(name, &location, ParquetReadOptions::default()).await
}

/// Registers each `--table NAME=PATH` argument. `absolutise` makes every path absolute first: on
/// a cluster each process resolves it, from its own working directory. `sql_error` words a
/// failure for the engine at hand.
pub async fn register_table_args(
    ctx: &SessionContext,
    tables: &[String],
    absolutise: bool,
    sql_error: impl Fn(DataFusionError) -> Error,
) -> Result<()> {
    for table in tables {
        let Some((name, path)) = table.split_once('=') else {
            return Err(Error::Usage(format!("--table takes NAME=PATH, got '{table}'")));
        };
        let path = if absolutise {
            std::path::absolute(path).map_err(|e| Error::io(Path::new(path), e))?
        } else {
            path.into()
        };
        register_table(ctx, name, &path).await.map_err(&sql_error)?;
    }
    Ok(())
}

/// Prints each statement's batches as a table (nothing for a statement without rows).
pub fn print_results(results: &[Vec<RecordBatch>]) -> DfResult<()> {
    for batches in results {
        let table = format(batches)?;
        if !table.is_empty() {
            crate::console::print_line(&table);
        }
    }
    Ok(())
}

/// Runs every statement of `sql` in order; returns the batches of each.
pub async fn run_statements(ctx: &SessionContext, sql: &str) -> DfResult<Vec<Vec<RecordBatch>>> {
    let dialect = datafusion::sql::sqlparser::dialect::GenericDialect {};
    let statements = datafusion::sql::parser::DFParser::parse_sql_with_dialect(sql, &dialect)?;
    let mut results = Vec::new();
    for statement in statements {
        let plan = ctx.state().statement_to_plan(statement).await?;
        let frame = ctx.execute_logical_plan(plan).await?;
        results.push(frame.collect().await?);
    }
    Ok(results)
}

/// Formats batches as a table (empty string for a statement without rows).
pub fn format(batches: &[RecordBatch]) -> DfResult<String> {
    if batches.iter().all(|b| b.num_columns() == 0) {
        return Ok(String::new());
    }
    datafusion::arrow::util::pretty::pretty_format_batches(batches)
        .map(|t| t.to_string())
        .map_err(DataFusionError::from)
}
