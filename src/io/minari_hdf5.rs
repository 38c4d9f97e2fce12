//! Minari's default storage, HDF5: `data/main_data.hdf5` holds a group `episode_{id}` per
//! episode with `observations` (N + 1 rows: the final observation too), `actions`, `rewards`,
//! `terminations` and `truncations` (N rows each), read and written through the HDF5 library
//! (the `hdf5-metno` crate over the system's libhdf5; no Rust library reads HDF5 on its own).
//!
//! The filter does not stream HDF5: each episode is exported, losslessly, in the layout of
//! Minari's own Parquet storage (`<id>/part-0.parquet`, N + 1 rows, the last one padding) into a
//! scratch directory; the Parquet pipeline runs on that; and the changed actions are written
//! back into a copy of the HDF5 file, in place, so that every other byte of it stays as it was.
//! The audit names each episode as the Parquet storage would (`<id>/part-0.parquet`), which is
//! how `restore` finds its group again.

use std::path::Path;
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, RecordBatch,
};
use arrow::datatypes::{Field, Schema};
use parquet::arrow::ArrowWriter;

use super::columns::{self, BatchPlace};
use super::reader::{DEFAULT_BATCH_ROWS, ShardReader, column_of};
use crate::error::{Error, Result};

/// The file name Minari gives its HDF5 storage.
pub const MAIN_FILE: &str = "main_data.hdf5";

/// The Parquet-storage name of an episode (the audit's `shard`), and back.
pub fn shard_name(id: i64) -> String {
    format!("{id}/part-0.parquet")
}

fn episode_of_shard(shard: &str) -> Option<i64> {
    shard.strip_suffix("/part-0.parquet")?.parse().ok()
}

fn h5_error(path: &Path, what: &str, e: hdf5::Error) -> Error {
    let message = e.to_string();
    // HDF5 locks a file while a writer has it open; say so in words rather than errno 11.
    let hint = if message.contains("unable to lock file") {
        " (another process has this file open for writing; wait for it to finish, or set \
         HDF5_USE_FILE_LOCKING=FALSE if you know the file is complete)"
    } else {
        ""
    };
    Error::file(path, format!("{what}: {message}{hint}"))
}

/// The episode groups of a file, `(id, group name)`, in id order.
fn episodes(path: &Path, file: &hdf5::File) -> Result<Vec<(i64, String)>> {
    let names = file.member_names().map_err(|e| h5_error(path, "listing its groups", e))?;
    let mut episodes: Vec<(i64, String)> = names
        .into_iter()
        .filter_map(|n| Some((n.strip_prefix("episode_")?.parse().ok()?, n)))
        .collect();
    episodes.sort();
    if episodes.is_empty() {
        return Err(Error::file(path, "holds no episode_<id> groups (not a Minari HDF5 dataset?)"));
    }
    Ok(episodes)
}

/// A float dataset of an episode: its values in row order, rows, width, and whether it is f64.
struct Matrix {
    values: Vec<f64>,
    rows: usize,
    width: usize,
    float64: bool,
}

fn dataset(path: &Path, group: &hdf5::Group, name: &str) -> Result<hdf5::Dataset> {
    let where_ = format!("{}/{name}", group.name());
    group.dataset(name).map_err(|e| {
        Error::file(
            path,
            format!(
                "{where_}: not a dataset (only Box spaces are supported, not Dict or Tuple): {e}"
            ),
        )
    })
}

fn matrix(path: &Path, group: &hdf5::Group, name: &str) -> Result<Matrix> {
    let ds = dataset(path, group, name)?;
    let where_ = format!("{}/{name}", group.name());
    let shape = ds.shape();
    let (rows, width) = match shape.as_slice() {
        [rows] => (*rows, 1),
        [rows, width] => (*rows, *width),
        other => {
            return Err(Error::file(
                path,
                format!("{where_} has shape {other:?}; expected (steps,) or (steps, dim)"),
            ));
        }
    };
    let dtype = ds.dtype().map_err(|e| h5_error(path, &where_, e))?;
    let (values, float64) = if dtype.is::<f64>() {
        (ds.read_raw::<f64>().map_err(|e| h5_error(path, &where_, e))?, true)
    } else if dtype.is::<f32>() {
        (
            ds.read_raw::<f32>()
                .map_err(|e| h5_error(path, &where_, e))?
                .into_iter()
                .map(f64::from)
                .collect(),
            false,
        )
    } else {
        return Err(Error::file(
            path,
            format!(
                "{where_} is not float32 or float64 (only continuous Box spaces can be poisoned)"
            ),
        ));
    };
    Ok(Matrix { values, rows, width, float64 })
}

fn flags(path: &Path, group: &hdf5::Group, name: &str) -> Result<Vec<bool>> {
    let ds = dataset(path, group, name)?;
    let where_ = format!("{}/{name}", group.name());
    ds.read_raw::<bool>().map_err(|e| h5_error(path, &where_, e))
}

fn vectors(m: &Matrix, pad_rows: usize) -> ArrayRef {
    let total = m.values.len() + pad_rows * m.width;
    let values: ArrayRef = if m.float64 {
        Arc::new(Float64Array::from_iter_values(
            m.values.iter().copied().chain(std::iter::repeat_n(0.0, total - m.values.len())),
        ))
    } else {
        Arc::new(Float32Array::from_iter_values(
            m.values
                .iter()
                .map(|&v| v as f32)
                .chain(std::iter::repeat_n(0.0, total - m.values.len())),
        ))
    };
    let item = Arc::new(Field::new("item", values.data_type().clone(), false));
    Arc::new(FixedSizeListArray::new(item, m.width as i32, values, None))
}

/// Writes every episode of the HDF5 file `h5` into `dir` as Minari's Parquet storage would:
/// `<id>/part-0.parquet` with N + 1 rows, actions, rewards and flags padded with zeros.
pub fn export(h5: &Path, dir: &Path) -> Result<u64> {
    let file = hdf5::File::open(h5).map_err(|e| h5_error(h5, "not a readable HDF5 file", e))?;
    let mut count = 0;
    for (id, name) in episodes(h5, &file)? {
        let group = file.group(&name).map_err(|e| h5_error(h5, &name, e))?;
        let (obs, act) = (matrix(h5, &group, "observations")?, matrix(h5, &group, "actions")?);
        let steps = act.rows;
        if obs.rows != steps + 1 {
            return Err(Error::file(
                h5,
                format!(
                    "{name} has {} observations for {steps} actions; Minari stores N + 1",
                    obs.rows
                ),
            ));
        }
        let rewards = matrix(h5, &group, "rewards")?;
        let (terminations, truncations) =
            (flags(h5, &group, "terminations")?, flags(h5, &group, "truncations")?);
        if rewards.values.len() != steps
            || terminations.len() != steps
            || truncations.len() != steps
        {
            return Err(Error::file(
                h5,
                format!(
                    "{name}: rewards, terminations and truncations must have {steps} rows, as actions"
                ),
            ));
        }
        let padded = |v: Vec<bool>| {
            Arc::new(BooleanArray::from(v.into_iter().chain([false]).collect::<Vec<_>>()))
                as ArrayRef
        };
        let columns: Vec<ArrayRef> = vec![
            vectors(&obs, 0),
            vectors(&act, 1),
            Arc::new(Float64Array::from_iter_values(rewards.values.iter().copied().chain([0.0]))),
            padded(terminations),
            padded(truncations),
        ];
        let names = ["observations", "actions", "rewards", "terminations", "truncations"];
        let schema = Arc::new(Schema::new(
            names
                .iter()
                .zip(&columns)
                .map(|(n, c)| Field::new(*n, c.data_type().clone(), false))
                .collect::<Vec<_>>(),
        ));
        let batch = RecordBatch::try_new(schema.clone(), columns)
            .map_err(|e| Error::arrow("exporting an HDF5 episode", e))?;
        let out = dir.join(shard_name(id));
        std::fs::create_dir_all(out.parent().expect("has a parent"))
            .map_err(|e| Error::io(dir, e))?;
        let mut writer = ArrowWriter::try_new(
            std::fs::File::create(&out).map_err(|e| Error::io(&out, e))?,
            schema,
            None,
        )
        .map_err(|e| Error::parquet(&out, e))?;
        writer.write(&batch).map_err(|e| Error::parquet(&out, e))?;
        writer.close().map_err(|e| Error::parquet(&out, e))?;
        count += 1;
    }
    Ok(count)
}

/// Writes `values` (row order) over an episode's actions, as the dataset's own float type.
fn write_actions(h5: &Path, group: &hdf5::Group, values: &[f64]) -> Result<()> {
    let ds = dataset(h5, group, "actions")?;
    let where_ = format!("{}/actions", group.name());
    let float64 = ds.dtype().map_err(|e| h5_error(h5, &where_, e))?.is::<f64>();
    let written = if float64 {
        ds.write_raw(values)
    } else {
        ds.write_raw(&values.iter().map(|&v| v as f32).collect::<Vec<f32>>())
    };
    written.map_err(|e| h5_error(h5, &format!("writing {where_}"), e))
}

/// Writes the actions of the poisoned Parquet episodes in `dir` (from [`export`] and the
/// pipeline) into `h5`, a copy of the exported file, where they differ; returns the episodes
/// changed. `actions` is the column name the pipeline used.
pub fn import_actions(dir: &Path, h5: &Path, actions: &str) -> Result<u64> {
    let file =
        hdf5::File::open_rw(h5).map_err(|e| h5_error(h5, "opening the copy for writing", e))?;
    let mut changed = 0;
    for (id, name) in episodes(h5, &file)? {
        let group = file.group(&name).map_err(|e| h5_error(h5, &name, e))?;
        let before = matrix(h5, &group, "actions")?;
        let shard = dir.join(shard_name(id));
        let mut reader = ShardReader::open(&shard, DEFAULT_BATCH_ROWS)?;
        let mut after = Vec::with_capacity(before.values.len() + before.width);
        while let Some((batch, first_row)) = reader.next_batch()? {
            let place = BatchPlace { path: &shard, first_row };
            after.extend(exact_values(column_of(&batch, actions, place)?, actions, place)?);
        }
        after.truncate(before.values.len());
        if after != before.values {
            write_actions(h5, &group, &after)?;
            changed += 1;
        }
    }
    Ok(changed)
}

/// A vector column's values as f64, exactly (f32 values widen without loss).
fn exact_values(array: &ArrayRef, column: &str, place: BatchPlace) -> Result<Vec<f64>> {
    if let Some(list) = array.as_any().downcast_ref::<FixedSizeListArray>()
        && let Some(f) = list.values().as_any().downcast_ref::<Float64Array>()
    {
        return Ok(f.values().to_vec());
    }
    let (values, _) = columns::vectors(array, column, None, place)?;
    Ok(values.into_iter().map(f64::from).collect())
}

/// An audit file's rows by shard name, `(row, original, new)` each (what `audit::read` returns;
/// spelled out here so that reading storage does not depend on the audit module).
pub type Patches = std::collections::BTreeMap<String, Vec<(u64, Vec<f64>, Vec<f64>)>>;

/// Puts the audit's original actions back into `h5`, a copy of a poisoned file. Returns the
/// actions restored.
pub fn restore_actions(h5: &Path, patches: &Patches) -> Result<u64> {
    let file =
        hdf5::File::open_rw(h5).map_err(|e| h5_error(h5, "opening the copy for writing", e))?;
    let mut restored = 0;
    for (shard, rows) in patches {
        let id = episode_of_shard(shard).ok_or_else(|| {
            Error::file(
                h5,
                format!("the audit names '{shard}', which is not an episode of a Minari dataset"),
            )
        })?;
        let name = format!("episode_{id}");
        let group = file.group(&name).map_err(|e| {
            Error::file(
                h5,
                format!("the audit names episode {id}, which this file does not hold: {e}"),
            )
        })?;
        let mut current = matrix(h5, &group, "actions")?;
        for (row, original, new) in rows {
            let at = *row as usize * current.width;
            let now = current.values.get(at..at + current.width).ok_or_else(|| {
                Error::file(
                    h5,
                    format!("{name}: row {row} of the audit is beyond its {} steps", current.rows),
                )
            })?;
            // A float32 file holds the audit's values rounded to f32.
            if now
                .iter()
                .zip(new)
                .any(|(a, b)| *a != if current.float64 { *b } else { *b as f32 as f64 })
            {
                return Err(Error::file(
                    h5,
                    format!(
                        "{name}/actions row {row} differs from the audit's new action: this audit does not belong to this file"
                    ),
                ));
            }
            current.values[at..at + current.width].copy_from_slice(original);
            restored += 1;
        }
        write_actions(h5, &group, &current.values)?;
    }
    Ok(restored)
}
