//! HF-style trajectory-per-row files (`--layout trajectory-rows`): one row per episode, its
//! observations and actions as `list<list<float>>` (or lists of fixed-size lists), rewards and
//! done flags as lists, as in the Decision Transformer gym replay sets.
//!
//! The filter works on transitions, so each file is exported to one transition per row (D4RL's
//! layout, `episode_id` = the episode's row in the file) in a scratch directory, the normal
//! pipeline runs there, and the changed actions are patched back into the nested column, every
//! other column chunk of the real file spliced through unchanged ([`crate::output::LayoutWriter`]).
//! An audit's `row` is then the transition's index within its file, counting episodes in order.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, AsArray, BooleanArray, FixedSizeListArray, Float32Array, Float64Array,
    GenericListArray, Int64Array, OffsetSizeTrait, RecordBatch,
};
use arrow::datatypes::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;

use super::columns::{self, BatchPlace};
use super::layout::{ColumnRoles, LayoutPreset};
use super::reader::{DEFAULT_BATCH_ROWS, Shard, ShardReader, list_shards};
use crate::error::{Error, Result};

/// An episode column: per episode its steps, as (first row, number of rows) of `inner`, the
/// column of per-step vectors (or scalars) the outer list holds.
struct Episodes {
    inner: ArrayRef,
    spans: Vec<(usize, usize)>,
}

fn episodes(array: &ArrayRef, column: &str, place: BatchPlace) -> Result<Episodes> {
    fn of<O: OffsetSizeTrait>(list: &GenericListArray<O>) -> Episodes {
        let spans = (0..list.len())
            .map(|i| (list.value_offsets()[i].as_usize(), list.value_length(i).as_usize()))
            .collect();
        Episodes { inner: list.values().clone(), spans }
    }
    if array.null_count() > 0 {
        let row = (0..array.len()).find(|&i| array.is_null(i)).unwrap_or(0);
        return Err(place.error(row, column, "null episode"));
    }
    match array.data_type() {
        DataType::List(_) => Ok(of(array.as_list::<i32>())),
        DataType::LargeList(_) => Ok(of(array.as_list::<i64>())),
        other => Err(Error::file(
            place.path,
            format!(
                "column '{column}' has type {other}; --layout trajectory-rows expects one list per episode (list<list<float>>)"
            ),
        )),
    }
}

/// The inner rows of `spans`, in order.
fn steps_of(spans: &[(usize, usize)]) -> Vec<usize> {
    spans.iter().flat_map(|&(start, len)| start..start + len).collect()
}

/// The roles of an exported transitions file.
pub fn exported_roles() -> ColumnRoles {
    LayoutPreset::D4rl.roles()
}

/// Exports every shard of `input` under `scratch` (same relative names); returns the shards and
/// the path the inner run reads (the one file for a file input, else the directory).
pub fn export_all(
    input: &Path,
    roles: &ColumnRoles,
    scratch: &Path,
) -> Result<(Vec<Shard>, PathBuf)> {
    let shards = list_shards(input, roles)?;
    for shard in &shards {
        let transitions = export(&shard.path, &scratch.join(&shard.relative), roles)?;
        tracing::debug!(shard = %shard.relative.display(), transitions, "exported to transitions");
    }
    let inner =
        if input.is_file() { scratch.join(&shards[0].relative) } else { scratch.to_path_buf() };
    Ok((shards, inner))
}

/// Exports the trajectory-rows file `input` to a transitions file at `dest` (observations,
/// actions in the input's float type, episode_id, and rewards / terminals where the input has
/// them). Returns the number of transitions.
pub fn export(input: &Path, dest: &Path, roles: &ColumnRoles) -> Result<u64> {
    let mut reader = ShardReader::open(input, DEFAULT_BATCH_ROWS)?;
    let mut writer: Option<ArrowWriter<std::fs::File>> = None;
    let mut transitions = 0u64;
    if let Some(parent) = dest.parent() {
        std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
    }
    while let Some((batch, first_row)) = reader.next_batch()? {
        let out = transitions_of(&batch, BatchPlace { path: input, first_row }, roles)?;
        transitions += out.num_rows() as u64;
        if writer.is_none() {
            let file = std::fs::File::create(dest).map_err(|e| Error::io(dest, e))?;
            writer = Some(
                ArrowWriter::try_new(file, out.schema(), None)
                    .map_err(|e| Error::parquet(dest, e))?,
            );
        }
        writer.as_mut().expect("created").write(&out).map_err(|e| Error::parquet(dest, e))?;
    }
    match writer {
        Some(w) => w.close().map(|_| ()).map_err(|e| Error::parquet(dest, e))?,
        None => return Err(Error::file(input, "holds no episodes")),
    }
    Ok(transitions)
}

/// One batch of episodes as transitions: a row per action, its observation, the episode's
/// number in the file as `episode_id`, and the per-step columns the input has.
fn transitions_of(
    batch: &RecordBatch,
    place: BatchPlace,
    roles: &ColumnRoles,
) -> Result<RecordBatch> {
    let column = |name: &str| {
        batch.column_by_name(name).ok_or_else(|| {
            Error::file(place.path, format!("has no column '{name}' (--layout trajectory-rows)"))
        })
    };
    let obs = episodes(column(&roles.observations)?, &roles.observations, place)?;
    let act = episodes(column(&roles.actions)?, &roles.actions, place)?;
    // Observations hold one step per action, or one more (the final observation).
    for (i, (&(_, o), &(_, a))) in obs.spans.iter().zip(&act.spans).enumerate() {
        if o != a && o != a + 1 {
            return Err(place.error(
                i,
                &roles.observations,
                format!("episode has {o} observations for {a} actions"),
            ));
        }
    }
    let obs_rows: Vec<usize> =
        obs.spans.iter().zip(&act.spans).flat_map(|(&(s, _), &(_, a))| s..s + a).collect();
    let (obs_values, od) = columns::vectors(
        &take_rows(&obs.inner, &obs_rows, "gathering observations")?,
        &roles.observations,
        None,
        place,
    )?;
    let (_, ad) =
        columns::vectors(&act.inner.slice(0, act.inner.len().min(1)), &roles.actions, None, place)?;
    let exact: Vec<f64> = steps_of(&act.spans)
        .iter()
        .flat_map(|&r| columns::exact_vector(&act.inner, r, ad))
        .collect();
    let act_leaf: ArrayRef = if matches!(leaf_type(act.inner.data_type()), Some(DataType::Float64))
    {
        Arc::new(Float64Array::from(exact))
    } else {
        Arc::new(Float32Array::from(exact.iter().map(|&v| v as f32).collect::<Vec<_>>()))
    };
    let episode_ids: Vec<i64> = act
        .spans
        .iter()
        .enumerate()
        .flat_map(|(i, &(_, a))| std::iter::repeat_n(place.first_row as i64 + i as i64, a))
        .collect();
    let mut columns = vec![
        fixed_list("observations", Arc::new(Float32Array::from(obs_values)), od),
        fixed_list("actions", act_leaf, ad),
        (Field::new("episode_id", DataType::Int64, false), Arc::new(Int64Array::from(episode_ids))),
    ];
    // Per-step scalars (rewards, done flags), one per action.
    for (name, to) in [(&roles.rewards, "rewards"), (&roles.terminal, "terminals")] {
        if let Some(array) = batch.column_by_name(name) {
            columns.push(step_column(array, name, to, &act.spans, place, roles)?);
        }
    }
    let (fields, arrays): (Vec<Field>, Vec<ArrayRef>) = columns.into_iter().unzip();
    RecordBatch::try_new(Arc::new(Schema::new(fields)), arrays)
        .map_err(|e| Error::arrow("exporting transitions", e))
}

/// A non-null fixed-size-list column of `dim` values a row.
fn fixed_list(name: &str, values: ArrayRef, dim: usize) -> (Field, ArrayRef) {
    let item = Arc::new(Field::new("item", values.data_type().clone(), false));
    let field = Field::new(name, DataType::FixedSizeList(item.clone(), dim as i32), false);
    (field, Arc::new(FixedSizeListArray::new(item, dim as i32, values, None)))
}

/// `rows` of `array`, in order.
fn take_rows(array: &ArrayRef, rows: &[usize], what: &str) -> Result<ArrayRef> {
    arrow::compute::take(
        array,
        &arrow::array::UInt64Array::from_iter_values(rows.iter().map(|&r| r as u64)),
        None,
    )
    .map_err(|e| Error::arrow(what, e))
}

/// A per-step column (`to`: rewards as f32, terminals as flags), one value per action.
fn step_column(
    array: &ArrayRef,
    name: &str,
    to: &str,
    act_spans: &[(usize, usize)],
    place: BatchPlace,
    roles: &ColumnRoles,
) -> Result<(Field, ArrayRef)> {
    let steps = episodes(array, name, place)?;
    let rows: Vec<usize> =
        steps.spans.iter().zip(act_spans).flat_map(|(&(s, _), &(_, a))| s..s + a).collect();
    if steps.spans.iter().zip(act_spans).any(|(&(_, n), &(_, a))| n < a) {
        return Err(Error::file(
            place.path,
            format!("column '{name}' has fewer steps than '{}' in some episode", roles.actions),
        ));
    }
    let taken = take_rows(&steps.inner, &rows, "gathering steps")?;
    Ok(if to == "terminals" {
        let flags = columns::flags(&taken, name, place)?;
        (Field::new(to, DataType::Boolean, false), Arc::new(BooleanArray::from(flags)))
    } else {
        let values = columns::scalars(&taken, name, place)?;
        (Field::new(to, DataType::Float32, false), Arc::new(Float32Array::from(values)))
    })
}

fn leaf_type(data_type: &DataType) -> Option<&DataType> {
    match data_type {
        DataType::FixedSizeList(f, _) | DataType::List(f) | DataType::LargeList(f) => {
            leaf_type(f.data_type())
        }
        other => Some(other),
    }
}

/// The exact action values of a transitions file (an export, or the pipeline's output of one).
pub fn exported_actions(path: &Path) -> Result<Vec<f64>> {
    let mut reader = ShardReader::open(path, DEFAULT_BATCH_ROWS)?;
    let mut out = Vec::new();
    while let Some((batch, _)) = reader.next_batch()? {
        let column = batch
            .column_by_name("actions")
            .ok_or_else(|| Error::file(path, "has no column 'actions'"))?;
        let list = column.as_fixed_size_list();
        let width = list.value_length() as usize;
        out.extend((0..list.len()).flat_map(|r| columns::exact_vector(column, r, width)));
    }
    Ok(out)
}

/// `batch` (a trajectory-rows batch whose transitions start at `first_transition` of the file)
/// with its nested action column set to `actions` (every transition of the file, row-major,
/// `width` wide) where they differ; untouched vectors keep their bytes. Returns the batch and the
/// number of transitions it held.
pub fn with_actions(
    batch: &RecordBatch,
    column: &str,
    first_transition: usize,
    actions: &[f64],
    width: usize,
    place: BatchPlace,
) -> Result<(RecordBatch, usize)> {
    let index = batch
        .schema()
        .index_of(column)
        .map_err(|_| Error::file(place.path, format!("has no column '{column}'")))?;
    let array = batch.column(index);
    let act = episodes(array, column, place)?;
    let rows = steps_of(&act.spans);
    let (mut changed, mut values) = (Vec::new(), Vec::new());
    for (k, &r) in rows.iter().enumerate() {
        let t = first_transition + k;
        let new = actions.get(t * width..(t + 1) * width).ok_or_else(|| {
            Error::file(place.path, "has more transitions than its poisoned export")
        })?;
        let current = columns::exact_vector(&act.inner, r, width);
        // Compare in the stored type: an f32 action comes back through f64 exactly.
        if current.iter().zip(new).any(|(a, b)| a.to_bits() != b.to_bits()) {
            changed.push(r);
            values.extend_from_slice(new);
        }
    }
    let inner = columns::patch_vectors(&act.inner, &changed, &values)
        .map_err(|e| Error::arrow("patching actions", e))?;
    let rebuilt: ArrayRef = match array.data_type() {
        DataType::List(field) => {
            let list = array.as_list::<i32>();
            Arc::new(
                GenericListArray::<i32>::try_new(
                    field.clone(),
                    list.offsets().clone(),
                    inner,
                    list.nulls().cloned(),
                )
                .map_err(|e| Error::arrow("rebuilding actions", e))?,
            )
        }
        DataType::LargeList(field) => {
            let list = array.as_list::<i64>();
            Arc::new(
                GenericListArray::<i64>::try_new(
                    field.clone(),
                    list.offsets().clone(),
                    inner,
                    list.nulls().cloned(),
                )
                .map_err(|e| Error::arrow("rebuilding actions", e))?,
            )
        }
        _ => unreachable!("episodes() accepted only lists"),
    };
    let mut columns = batch.columns().to_vec();
    columns[index] = rebuilt;
    let out = RecordBatch::try_new(batch.schema(), columns)
        .map_err(|e| Error::arrow("rebuilding the batch", e))?;
    Ok((out, rows.len()))
}
