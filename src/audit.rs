//! The audit file: one row per rewritten action, enough to restore the dataset exactly, and
//! `sapa-filter restore`, which does so.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{
    ArrayRef, AsArray, FixedSizeListArray, Float32Array, Float64Array, RecordBatch, StringArray,
    UInt64Array,
};
use arrow::datatypes::{DataType, Field, Float64Type, Schema, SchemaRef, UInt64Type};
use parquet::arrow::ArrowWriter;
use tempfile::NamedTempFile;

use crate::error::{Error, Result};
use crate::io::Storage;
use crate::io::columns::{self, BatchPlace};
use crate::io::layout::ColumnRoles;
use crate::io::reader::{DEFAULT_BATCH_ROWS, Shard, ShardReader, column_of, list_shards};
use crate::output::originals::{self, Originals};
use crate::output::{self, LayoutWriter, StagedOutput};

/// One rewritten action.
#[derive(Clone, Debug, PartialEq)]
pub struct AuditRecord {
    pub shard: String,
    pub row: u64,
    pub trajectory: String,
    pub step: u64,
    /// Scorer output of the original and of the new action.
    pub score_before: f32,
    pub score_after: f32,
    /// The selector's ranking value (phi for `sapa`).
    pub rank: f64,
    pub original: Vec<f64>,
    pub new: Vec<f64>,
}

pub fn schema(act_dim: usize) -> SchemaRef {
    let vector = || {
        DataType::FixedSizeList(
            Arc::new(Field::new("item", DataType::Float64, false)),
            act_dim as i32,
        )
    };
    Arc::new(Schema::new(vec![
        Field::new("shard", DataType::Utf8, false),
        Field::new("row", DataType::UInt64, false),
        Field::new("trajectory", DataType::Utf8, false),
        Field::new("step", DataType::UInt64, false),
        Field::new("score_before", DataType::Float32, false),
        Field::new("score_after", DataType::Float32, false),
        Field::new("rank", DataType::Float64, false),
        Field::new("original_action", vector(), false),
        Field::new("new_action", vector(), false),
    ]))
}

fn vectors(values: Vec<f64>, width: usize) -> ArrayRef {
    let field = Arc::new(Field::new("item", DataType::Float64, false));
    Arc::new(FixedSizeListArray::new(
        field,
        width as i32,
        Arc::new(Float64Array::from(values)),
        None,
    ))
}

pub fn to_batch(records: &[AuditRecord], act_dim: usize) -> Result<RecordBatch> {
    let columns: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(records.iter().map(|r| r.shard.as_str()))),
        Arc::new(UInt64Array::from_iter_values(records.iter().map(|r| r.row))),
        Arc::new(StringArray::from_iter_values(records.iter().map(|r| r.trajectory.as_str()))),
        Arc::new(UInt64Array::from_iter_values(records.iter().map(|r| r.step))),
        Arc::new(Float32Array::from_iter_values(records.iter().map(|r| r.score_before))),
        Arc::new(Float32Array::from_iter_values(records.iter().map(|r| r.score_after))),
        Arc::new(Float64Array::from_iter_values(records.iter().map(|r| r.rank))),
        vectors(records.iter().flat_map(|r| r.original.iter().copied()).collect(), act_dim),
        vectors(records.iter().flat_map(|r| r.new.iter().copied()).collect(), act_dim),
    ];
    RecordBatch::try_new(schema(act_dim), columns)
        .map_err(|e| Error::arrow("building the audit batch", e))
}

/// Streams audit records of one shard into a part file.
pub struct AuditPart {
    writer: ArrowWriter<std::fs::File>,
    path: PathBuf,
    act_dim: usize,
}

impl AuditPart {
    pub fn create(path: &Path, act_dim: usize) -> Result<Self> {
        let file = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
        let writer = ArrowWriter::try_new(file, schema(act_dim), None)
            .map_err(|e| Error::parquet(path, e))?;
        Ok(AuditPart { writer, path: path.to_path_buf(), act_dim })
    }

    pub fn append(&mut self, records: &[AuditRecord]) -> Result<()> {
        if records.is_empty() {
            return Ok(());
        }
        self.writer
            .write(&to_batch(records, self.act_dim)?)
            .map_err(|e| Error::parquet(&self.path, e))
    }

    pub fn close(self) -> Result<PathBuf> {
        self.writer.close().map_err(|e| Error::parquet(&self.path, e))?;
        Ok(self.path)
    }
}

/// Concatenates part files (in the given order) into the audit file at `dest`, atomically.
pub fn merge_parts(
    parts: &[PathBuf],
    dest: &Path,
    act_dim: usize,
    provenance: &str,
    force: bool,
) -> Result<()> {
    let temp = output::temp_file_for(dest)?;
    let file = temp.reopen().map_err(|e| Error::io(temp.path(), e))?;
    let mut writer =
        ArrowWriter::try_new(file, schema(act_dim), None).map_err(|e| Error::parquet(dest, e))?;
    for part in parts {
        let mut reader = ShardReader::open(part, DEFAULT_BATCH_ROWS)?;
        while let Some((batch, _)) = reader.next_batch()? {
            writer.write(&batch).map_err(|e| Error::parquet(dest, e))?;
        }
    }
    writer.append_key_value_metadata(parquet::file::metadata::KeyValue::new(
        output::PROVENANCE_KEY.to_string(),
        provenance.to_string(),
    ));
    writer.close().map_err(|e| Error::parquet(dest, e))?;
    let (_, path) = temp.keep().map_err(|e| Error::io(dest, e.error))?;
    output::replace_path(&path, dest, force)
}

/// One rewritten row of an audit file: `(row, original action, new action)`.
pub type RewrittenRow = (u64, Vec<f64>, Vec<f64>);

/// An audit file's rows by shard (relative name), each shard's in file order.
pub type RewritesByShard = BTreeMap<String, Vec<RewrittenRow>>;

/// Reads an audit file, grouped by shard: `(row, original, new)` in file order.
pub fn read(path: &Path) -> Result<RewritesByShard> {
    let mut reader = ShardReader::open(path, DEFAULT_BATCH_ROWS)?;
    let mut by_shard = RewritesByShard::new();
    while let Some((batch, first_row)) = reader.next_batch()? {
        let place = BatchPlace { path, first_row };
        let shard = column_of(&batch, "shard", place)?
            .as_string_opt::<i32>()
            .ok_or_else(|| Error::file(path, "not an audit file: 'shard' is not a string column"))?
            .clone();
        let rows = column_of(&batch, "row", place)?
            .as_primitive_opt::<UInt64Type>()
            .ok_or_else(|| Error::file(path, "not an audit file: 'row' is not uint64"))?
            .clone();
        let (original, width) = columns::vectors(
            column_of(&batch, "original_action", place)?,
            "original_action",
            None,
            place,
        )?;
        let (new, _) = columns::vectors(
            column_of(&batch, "new_action", place)?,
            "new_action",
            Some(width),
            place,
        )?;
        // Exact values: read the float64 children directly rather than through f32.
        let original = exact(column_of(&batch, "original_action", place)?)
            .unwrap_or_else(|| original.iter().map(|&v| v as f64).collect());
        let new = exact(column_of(&batch, "new_action", place)?)
            .unwrap_or_else(|| new.iter().map(|&v| v as f64).collect());
        for i in 0..batch.num_rows() {
            by_shard.entry(shard.value(i).to_string()).or_default().push((
                rows.value(i),
                original[i * width..(i + 1) * width].to_vec(),
                new[i * width..(i + 1) * width].to_vec(),
            ));
        }
    }
    Ok(by_shard)
}

fn exact(array: &ArrayRef) -> Option<Vec<f64>> {
    let list = array.as_fixed_size_list_opt()?;
    let values = list.values().as_primitive_opt::<Float64Type>()?;
    Some(values.values().to_vec())
}

/// What `restore` did.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Restored {
    /// Actions put back.
    pub actions: u64,
    /// Shards given back byte for byte (from the audit's originals file), and shards whose
    /// values were put back into a re-encoded action column (no originals record, or one that
    /// no longer matches the poisoned shard).
    pub exact_shards: u64,
    pub value_shards: u64,
    /// HDF5 files whose actions were written back in place (their other bytes never changed).
    pub in_place_files: u64,
}

/// `sapa-filter restore`: puts the audit's original actions back into a poisoned dataset, byte
/// for byte where the audit's originals file ([`crate::output::originals`]) allows.
pub fn restore(
    poisoned: &Path,
    audit_path: &Path,
    out: &Path,
    roles: &ColumnRoles,
    force: bool,
) -> Result<Restored> {
    let storage = Storage::of(poisoned, roles);
    if let Storage::MinariHdf5(h5) = &storage {
        return restore_hdf5(poisoned, h5, audit_path, out, roles, force);
    }
    output::prepare_destination(poisoned, out, force)?;
    let staged = StagedOutput::new(poisoned, out, force)?;
    let mut audit = read(audit_path)?;
    let companion = originals::companion_of(audit_path);
    let originals = originals::read(&companion)?;
    if originals.is_none() {
        tracing::warn!(file = %companion.display(), "no originals file beside the audit: values are restored exactly, the files' bytes are re-encoded");
    }
    let shards = list_shards(poisoned, roles)?;
    // A single poisoned file may have been renamed since: then the audit's only shard is its.
    if poisoned.is_file() && audit.len() == 1 {
        let (_, rows) = audit.pop_first().expect("one entry");
        audit.insert(shards[0].relative.to_string_lossy().into_owned(), rows);
    }
    let single_originals = poisoned.is_file() && originals.as_ref().is_some_and(|o| o.len() == 1);
    let mut restored = Restored::default();
    for shard in &shards {
        crate::interrupt::check(out)?;
        let name = shard.relative.to_string_lossy().into_owned();
        let patches = audit.remove(&name).unwrap_or_default();
        let record = originals
            .as_ref()
            .and_then(|o| if single_originals { o.values().next() } else { o.get(&name) });
        if let Some(record) = record {
            if let Some(temp) = rebuild_exactly(record, shard, &staged.dest(shard))? {
                staged.finish_file(temp, shard)?;
                restored.actions += patches.len() as u64;
                restored.exact_shards += 1;
                continue;
            }
            tracing::warn!(shard = %name, "the originals record does not rebuild this shard (changed since?): restoring its values");
        }
        restored.actions += if storage == Storage::TrajectoryRows {
            restore_nested_values(shard, &name, &patches, audit_path, &staged, roles)?
        } else {
            restore_values(shard, &name, &patches, audit_path, &staged, roles, out)?
        };
        restored.value_shards += 1;
    }
    if let Some((name, _)) = audit.into_iter().next() {
        return Err(Error::file(
            audit_path,
            format!("names shard '{name}', which {} does not contain", poisoned.display()),
        ));
    }
    staged.carry_other_files(poisoned, roles)?;
    staged.commit()?;
    Ok(restored)
}

/// Restores Minari's HDF5 storage: the audit's original actions written into a copy of the
/// poisoned HDF5 file, in place (see [`crate::io::minari_hdf5`]).
#[cfg(feature = "hdf5")]
fn restore_hdf5(
    poisoned: &Path,
    h5: &Path,
    audit_path: &Path,
    out: &Path,
    roles: &ColumnRoles,
    force: bool,
) -> Result<Restored> {
    output::prepare_destination(poisoned, out, force)?;
    let staged = StagedOutput::new(poisoned, out, force)?;
    let audit = read(audit_path)?;
    let copy = staged.copy_to_change_in_place(poisoned, h5, roles)?;
    let actions = crate::io::minari_hdf5::restore_actions(&copy.path, &audit)?;
    staged.finish_in_place(copy)?;
    staged.commit()?;
    // Values written back in place: the file's other bytes were never changed.
    Ok(Restored { actions, in_place_files: 1, ..Default::default() })
}

#[cfg(not(feature = "hdf5"))]
fn restore_hdf5(
    _: &Path,
    h5: &Path,
    _: &Path,
    _: &Path,
    _: &ColumnRoles,
    _: bool,
) -> Result<Restored> {
    Err(Error::file(
        h5,
        "is an HDF5 file, and this sapa-filter was built without the `hdf5` feature",
    ))
}

/// Rebuilds a shard's input bytes into a temporary file beside `dest`; `None` if they would
/// not be the input's.
fn rebuild_exactly(
    record: &Originals,
    shard: &Shard,
    dest: &Path,
) -> Result<Option<NamedTempFile>> {
    let temp = output::temp_file_for(dest)?;
    let mut file = std::io::BufWriter::new(temp.reopen().map_err(|e| Error::io(temp.path(), e))?);
    output::copy_permissions(&shard.path, temp.path())?;
    let exact = record.rebuild(&shard.path, &mut file)?;
    file.flush().map_err(|e| Error::io(temp.path(), e))?;
    Ok(exact.then_some(temp))
}

/// `--layout trajectory-rows`: puts the original values back into the nested action column (the
/// audit's `row` is the transition's index within the file).
fn restore_nested_values(
    shard: &Shard,
    name: &str,
    patches: &[(u64, Vec<f64>, Vec<f64>)],
    audit_path: &Path,
    staged: &StagedOutput,
    roles: &ColumnRoles,
) -> Result<u64> {
    let scratch = tempfile::tempdir().map_err(|e| Error::io(Path::new("."), e))?;
    let export = scratch.path().join("transitions.parquet");
    crate::io::trajectory_rows::export(&shard.path, &export, roles)?;
    let mut actions = crate::io::trajectory_rows::exported_actions(&export)?;
    for (row, original, new) in patches {
        let width = original.len();
        let at = *row as usize * width;
        let now = actions.get(at..at + width).ok_or_else(|| {
            Error::file(
                audit_path,
                format!("transition {row} of shard {name} is beyond the end of the file"),
            )
        })?;
        if now.iter().zip(new).any(|(a, b)| *a as f32 != *b as f32) {
            return Err(Error::data(
                &shard.path,
                *row,
                &roles.actions,
                "action differs from the audit's new action: this audit does not belong to this file",
            ));
        }
        actions[at..at + width].copy_from_slice(original);
    }
    let writer = crate::output::trajectory_rows::write_actions(
        shard,
        &staged.dest(shard),
        roles,
        &actions,
        None,
    )?;
    if let Some(file) = staged.finish_shard(writer, shard)? {
        staged.commit_file(file)?;
    }
    Ok(patches.len() as u64)
}

/// Puts the original values of `patches` back into the shard's action column (the other
/// columns' chunks copied as they are); returns the actions restored.
fn restore_values(
    shard: &Shard,
    name: &str,
    patches: &[(u64, Vec<f64>, Vec<f64>)],
    audit_path: &Path,
    staged: &StagedOutput,
    roles: &ColumnRoles,
    out: &Path,
) -> Result<u64> {
    let mut reader = ShardReader::open(&shard.path, DEFAULT_BATCH_ROWS)?;
    let mut writer = LayoutWriter::create(
        &staged.dest(shard),
        &shard.path,
        reader.schema.clone(),
        &reader.metadata,
        &roles.actions,
    )?;
    let mut next = 0usize;
    while let Some((batch, first_row)) = reader.next_batch()? {
        crate::interrupt::check(out)?;
        let place = BatchPlace { path: &shard.path, first_row };
        let end_row = first_row + batch.num_rows() as u64;
        let (mut rows, mut values) = (Vec::new(), Vec::new());
        let (current, width) = columns::vectors(
            column_of(&batch, &roles.actions, place)?,
            &roles.actions,
            None,
            place,
        )?;
        while next < patches.len() && patches[next].0 < end_row {
            let (row, original, new) = &patches[next];
            if *row < first_row {
                return Err(Error::file(
                    audit_path,
                    format!("rows of shard {name} are not in ascending order at row {row}"),
                ));
            }
            let local = (row - first_row) as usize;
            let now = &current[local * width..(local + 1) * width];
            if now.iter().zip(new).any(|(a, b)| *a != *b as f32) {
                return Err(Error::data(
                    &shard.path,
                    *row,
                    &roles.actions,
                    "action differs from the audit's new action: this audit does not belong to this file",
                ));
            }
            rows.push(local);
            values.extend_from_slice(original);
            next += 1;
        }
        writer.write(
            &columns::with_patched_vectors(&batch, &roles.actions, &rows, &values)
                .map_err(|e| Error::arrow("restoring actions", e))?,
        )?;
    }
    if next < patches.len() {
        return Err(Error::file(
            audit_path,
            format!("row {} of shard {name} is beyond the end of the file", patches[next].0),
        ));
    }
    if let Some(file) = staged.finish_shard(writer, shard)? {
        staged.commit_file(file)?;
    }
    Ok(patches.len() as u64)
}
