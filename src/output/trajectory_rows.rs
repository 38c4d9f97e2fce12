//! `--layout trajectory-rows`, written back: the poisoned transitions' actions patched into a
//! real file's nested action column, every other column chunk spliced through byte for byte
//! (the export is `io::trajectory_rows`).

use std::path::Path;

use super::{LayoutWriter, PROVENANCE_KEY};
use crate::error::{Error, Result};
use crate::io::columns::BatchPlace;
use crate::io::layout::ColumnRoles;
use crate::io::reader::{DEFAULT_BATCH_ROWS, Shard, ShardReader};
use crate::io::trajectory_rows;

/// Writes `shard` with its nested actions set to `actions` (every transition of the file, in
/// order) beside `dest`; the other column chunks are spliced through.
pub fn write_actions(
    shard: &Shard,
    dest: &Path,
    roles: &ColumnRoles,
    actions: &[f64],
    provenance: Option<String>,
) -> Result<LayoutWriter> {
    let mut reader = ShardReader::open(&shard.path, DEFAULT_BATCH_ROWS)?;
    let mut writer = LayoutWriter::create(
        dest,
        &shard.path,
        reader.schema.clone(),
        &reader.metadata,
        &roles.actions,
    )?;
    if let Some(p) = provenance {
        writer.add_metadata(PROVENANCE_KEY, p);
    }
    let (mut transitions, mut width) = (0usize, 0usize);
    while let Some((batch, first_row)) = reader.next_batch()? {
        let place = BatchPlace { path: &shard.path, first_row };
        if width == 0 {
            width = action_width(&batch, &roles.actions, place)?;
        }
        let (patched, steps) = trajectory_rows::with_actions(
            &batch,
            &roles.actions,
            transitions,
            actions,
            width,
            place,
        )?;
        transitions += steps;
        writer.write(&patched)?;
    }
    if width > 0 && transitions * width != actions.len() {
        return Err(Error::file(
            &shard.path,
            format!(
                "holds {transitions} transitions, its poisoned export {}",
                actions.len() / width
            ),
        ));
    }
    Ok(writer)
}

fn action_width(
    batch: &arrow::array::RecordBatch,
    column: &str,
    place: BatchPlace,
) -> Result<usize> {
    use arrow::array::{Array, AsArray};
    let array = batch
        .column_by_name(column)
        .ok_or_else(|| Error::file(place.path, format!("has no column '{column}'")))?;
    let inner = match array.data_type() {
        arrow::datatypes::DataType::List(_) => array.as_list::<i32>().values().clone(),
        arrow::datatypes::DataType::LargeList(_) => array.as_list::<i64>().values().clone(),
        other => {
            return Err(Error::file(
                place.path,
                format!(
                    "column '{column}' has type {other}; --layout trajectory-rows expects list<list<float>>"
                ),
            ));
        }
    };
    if inner.is_empty() {
        return Ok(0);
    }
    Ok(crate::io::columns::vectors(&inner.slice(0, 1), column, None, place)?.1)
}
