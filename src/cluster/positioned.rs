//! A Parquet input that gives each row its position in file order, for the cluster's attack.
//!
//! The filter takes a trajectory's steps, and carries the budget from one trajectory to the
//! next, in file order: shards sorted by relative path ([`list_shards`]), rows as stored. On a
//! cluster a listing table has no such order (its scan is split into byte ranges and shuffled),
//! and DataFusion's row-number virtual column of the Parquet scan does not survive Ballista's
//! plan serialisation. So `sapa_poison` reads its input through this table instead: one
//! partition per shard, read whole and in order, with a column [`POSITION_COLUMN`] that numbers
//! the rows over all shards (the rows of earlier shards first). Its plan nodes travel between
//! processes as their shard list ([`PositionedParquet::encode`], [`PositionedScan::encode`]).

use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{ArrayRef, Int64Array, RecordBatch, RecordBatchOptions};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use async_trait::async_trait;
use datafusion::catalog::{Session, TableProvider};
use datafusion::common::tree_node::TreeNodeRecursion;
use datafusion::common::{DataFusionError, Result as DfResult, plan_err};
use datafusion::datasource::TableType;
use datafusion::execution::TaskContext;
use datafusion::logical_expr::Expr;
use datafusion::physical_expr::{EquivalenceProperties, PhysicalExpr};
use datafusion::physical_plan::execution_plan::{Boundedness, EmissionType};
use datafusion::physical_plan::stream::RecordBatchStreamAdapter;
use datafusion::physical_plan::{
    DisplayAs, DisplayFormatType, ExecutionPlan, Partitioning, PlanProperties,
    SendableRecordBatchStream,
};
use futures::{StreamExt, TryStreamExt};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::{ParquetRecordBatchStreamBuilder, ProjectionMask};
use serde::{Deserialize, Serialize};

use crate::io::layout::ColumnRoles;
use crate::io::reader::list_shards;

/// The column that numbers the input's rows in file order (0, 1, ...: over all shards).
pub const POSITION_COLUMN: &str = "sapa_position";

/// What starts an encoded table or scan of ours (anything else is Ballista's own).
const TABLE_MAGIC: &[u8] = b"sapa-positioned-table\0";
const SCAN_MAGIC: &[u8] = b"sapa-positioned-scan\0";

/// One shard and the position of its first row.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
struct ShardRows {
    path: PathBuf,
    first_position: i64,
}

/// The file schema every shard shares, read from `path`'s footer.
fn file_schema(path: &Path) -> DfResult<SchemaRef> {
    let file = std::fs::File::open(path)
        .map_err(|e| DataFusionError::Execution(format!("{}: {e}", path.display())))?;
    Ok(ParquetRecordBatchReaderBuilder::try_new(file)?.schema().clone())
}

/// The file's columns followed by [`POSITION_COLUMN`].
fn with_position(file_schema: &Schema) -> SchemaRef {
    let mut fields: Vec<Field> = file_schema.fields().iter().map(|f| f.as_ref().clone()).collect();
    fields.push(Field::new(POSITION_COLUMN, DataType::Int64, false));
    Arc::new(Schema::new_with_metadata(fields, file_schema.metadata().clone()))
}

/// The input table: its shards in file order and the schema with the position column.
#[derive(Debug)]
pub struct PositionedParquet {
    shards: Vec<ShardRows>,
    file_schema: SchemaRef,
    schema: SchemaRef,
}

impl PositionedParquet {
    /// The shards of `input` (a file, a directory of shards or a glob, as the filter reads it)
    /// and where each one's rows start; every shard must have the first one's schema.
    pub fn open(input: &Path, roles: &ColumnRoles) -> DfResult<Self> {
        let shards = list_shards(input, roles).map_err(crate::sql::df_error)?;
        let mut rows = Vec::with_capacity(shards.len());
        let mut next = 0i64;
        let mut first_schema: Option<SchemaRef> = None;
        for shard in &shards {
            let file = std::fs::File::open(&shard.path).map_err(|e| {
                DataFusionError::Execution(format!("{}: {e}", shard.path.display()))
            })?;
            let builder = ParquetRecordBatchReaderBuilder::try_new(file)?;
            match &first_schema {
                None => first_schema = Some(builder.schema().clone()),
                Some(first) if first.fields() != builder.schema().fields() => {
                    return plan_err!(
                        "{} has other columns than {} (every shard needs the same schema)",
                        shard.path.display(),
                        shards[0].path.display()
                    );
                }
                Some(_) => {}
            }
            rows.push(ShardRows { path: std::path::absolute(&shard.path)?, first_position: next });
            next += builder.metadata().file_metadata().num_rows();
        }
        let file_schema = first_schema.expect("list_shards returns at least one shard");
        if file_schema.column_with_name(POSITION_COLUMN).is_some() {
            return plan_err!(
                "{} already has a column named {POSITION_COLUMN}",
                shards[0].path.display()
            );
        }
        Ok(Self::from_parts(rows, file_schema))
    }

    fn from_parts(shards: Vec<ShardRows>, file_schema: SchemaRef) -> Self {
        let schema = with_position(&file_schema);
        PositionedParquet { shards, file_schema, schema }
    }

    /// The table as it travels in a logical plan: its shard list.
    pub fn encode(&self) -> Vec<u8> {
        let mut buf = TABLE_MAGIC.to_vec();
        buf.extend(serde_json::to_vec(&self.shards).expect("paths and integers serialise"));
        buf
    }

    /// The table `buf` holds, or `None` when `buf` is not one of ours.
    pub fn decode(buf: &[u8]) -> Option<DfResult<Self>> {
        let json = buf.strip_prefix(TABLE_MAGIC)?;
        Some((|| {
            let shards: Vec<ShardRows> = serde_json::from_slice(json)
                .map_err(|e| DataFusionError::Internal(format!("positioned table: {e}")))?;
            let first = shards.first().ok_or_else(|| {
                DataFusionError::Internal("positioned table without shards".into())
            })?;
            let file_schema = file_schema(&first.path)?;
            Ok(Self::from_parts(shards, file_schema))
        })())
    }
}

#[async_trait]
impl TableProvider for PositionedParquet {
    fn schema(&self) -> SchemaRef {
        self.schema.clone()
    }

    fn table_type(&self) -> TableType {
        TableType::Base
    }

    async fn scan(
        &self,
        _state: &dyn Session,
        projection: Option<&Vec<usize>>,
        _filters: &[Expr],
        _limit: Option<usize>,
    ) -> DfResult<Arc<dyn ExecutionPlan>> {
        let projection =
            projection.cloned().unwrap_or_else(|| (0..self.schema.fields().len()).collect());
        Ok(Arc::new(PositionedScan::new(
            self.shards.clone(),
            self.file_schema.clone(),
            projection,
        )?))
    }
}

/// The scan: partition `i` reads shard `i` whole, in order, and numbers its rows.
#[derive(Debug)]
pub struct PositionedScan {
    shards: Vec<ShardRows>,
    file_schema: SchemaRef,
    /// Columns of the table's schema (the file's, then the position) in output order.
    projection: Vec<usize>,
    schema: SchemaRef,
    properties: Arc<PlanProperties>,
}

#[derive(Serialize, Deserialize)]
struct EncodedScan {
    shards: Vec<ShardRows>,
    projection: Vec<usize>,
}

impl PositionedScan {
    fn new(
        shards: Vec<ShardRows>,
        file_schema: SchemaRef,
        projection: Vec<usize>,
    ) -> DfResult<Self> {
        let schema = Arc::new(with_position(&file_schema).project(&projection)?);
        // One partition per shard, never split or merged: the positions count rows in order.
        let properties = PlanProperties::new(
            EquivalenceProperties::new(schema.clone()),
            Partitioning::UnknownPartitioning(shards.len()),
            EmissionType::Incremental,
            Boundedness::Bounded,
        );
        Ok(PositionedScan {
            shards,
            file_schema,
            projection,
            schema,
            properties: Arc::new(properties),
        })
    }

    /// The scan as it travels to the executors: its shards and projection.
    pub fn encode(&self) -> Vec<u8> {
        let mut buf = SCAN_MAGIC.to_vec();
        let encoded =
            EncodedScan { shards: self.shards.clone(), projection: self.projection.clone() };
        buf.extend(serde_json::to_vec(&encoded).expect("paths and integers serialise"));
        buf
    }

    /// The scan `buf` holds, or `None` when `buf` is not one of ours.
    pub fn decode(buf: &[u8]) -> Option<DfResult<Self>> {
        let json = buf.strip_prefix(SCAN_MAGIC)?;
        Some((|| {
            let scan: EncodedScan = serde_json::from_slice(json)
                .map_err(|e| DataFusionError::Internal(format!("positioned scan: {e}")))?;
            let first = scan.shards.first().ok_or_else(|| {
                DataFusionError::Internal("positioned scan without shards".into())
            })?;
            let file_schema = file_schema(&first.path)?;
            PositionedScan::new(scan.shards, file_schema, scan.projection)
        })())
    }
}

impl DisplayAs for PositionedScan {
    fn fmt_as(&self, _t: DisplayFormatType, f: &mut fmt::Formatter) -> fmt::Result {
        write!(f, "PositionedScan: {} shards, projection {:?}", self.shards.len(), self.projection)
    }
}

impl ExecutionPlan for PositionedScan {
    fn name(&self) -> &str {
        "PositionedScan"
    }

    fn properties(&self) -> &Arc<PlanProperties> {
        &self.properties
    }

    fn children(&self) -> Vec<&Arc<dyn ExecutionPlan>> {
        vec![]
    }

    fn apply_expressions(
        &self,
        _f: &mut dyn FnMut(&Arc<dyn PhysicalExpr>) -> DfResult<TreeNodeRecursion>,
    ) -> DfResult<TreeNodeRecursion> {
        Ok(TreeNodeRecursion::Continue)
    }

    fn with_new_children(
        self: Arc<Self>,
        _children: Vec<Arc<dyn ExecutionPlan>>,
    ) -> DfResult<Arc<dyn ExecutionPlan>> {
        Ok(self)
    }

    fn execute(
        &self,
        partition: usize,
        context: Arc<TaskContext>,
    ) -> DfResult<SendableRecordBatchStream> {
        let Some(shard) = self.shards.get(partition).cloned() else {
            return Err(DataFusionError::Internal(format!(
                "PositionedScan has {} partitions, asked for {partition}",
                self.shards.len()
            )));
        };
        let position_index = self.file_schema.fields().len();
        // The reader yields the chosen file columns in file order; `order` puts them (and the
        // position) in the projection's order.
        let mut file_columns: Vec<usize> =
            self.projection.iter().copied().filter(|&c| c != position_index).collect();
        file_columns.sort_unstable();
        file_columns.dedup();
        let order: Vec<Option<usize>> =
            self.projection.iter().map(|c| file_columns.iter().position(|f| f == c)).collect();
        let schema = self.schema.clone();
        let batch_size = context.session_config().batch_size();
        let path = shard.path.clone();
        let batches = futures::stream::once(async move {
            let file = tokio::fs::File::open(&path)
                .await
                .map_err(|e| DataFusionError::Execution(format!("{}: {e}", path.display())))?;
            let builder = ParquetRecordBatchStreamBuilder::new(file).await?;
            let mask = ProjectionMask::roots(builder.parquet_schema(), file_columns);
            Ok::<_, DataFusionError>(
                builder
                    .with_projection(mask)
                    .with_batch_size(batch_size)
                    .build()?
                    .map_err(DataFusionError::from),
            )
        })
        .try_flatten();
        let mut next = shard.first_position;
        let out_schema = schema.clone();
        let positioned = batches.map(move |batch| {
            let batch = batch?;
            let rows = batch.num_rows() as i64;
            let positions: ArrayRef = Arc::new(Int64Array::from_iter_values(next..next + rows));
            next += rows;
            let columns: Vec<ArrayRef> = order
                .iter()
                .map(|o| o.map_or_else(|| positions.clone(), |i| batch.column(i).clone()))
                .collect();
            let options = RecordBatchOptions::new().with_row_count(Some(rows as usize));
            Ok(RecordBatch::try_new_with_options(out_schema.clone(), columns, &options)?)
        });
        Ok(Box::pin(RecordBatchStreamAdapter::new(schema, positioned)))
    }
}
