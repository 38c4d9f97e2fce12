//! `sapa-filter defend IN OUT`: the defender's side. Scores every row with a label-free defender
//! ([`crate::defenders`]) fitted on IN, drops the top-scored fraction and writes what is left in
//! IN's own layout (its schema, metadata, codecs and row-group size), whole or not at all.
//!
//! What is left of a trajectory stays contiguous and in order: rows are only removed, never
//! moved. A trajectory delimited by end markers alone (no id column) keeps its last row, which
//! carries the end flag: dropping it would join the trajectory to the next one.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{ArrayRef, BooleanArray, Float32Array, RecordBatch, StringArray, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::file::metadata::KeyValue;
use serde_json::json;

use crate::defenders::{self, Defender, PanelOptions};
use crate::error::{Error, Result};
use crate::io::Storage;
use crate::io::dataset::{Dataset, read_dataset};
use crate::io::layout::{ColumnRoles, TrajectoryBoundaries};
use crate::io::reader::{DEFAULT_BATCH_ROWS, Shard, ShardReader, list_shards};
use crate::output::{self, PROVENANCE_KEY, StagedOutput};

#[derive(Clone, Debug)]
pub struct DefendOptions {
    pub input: PathBuf,
    pub output: PathBuf,
    pub roles: ColumnRoles,
    pub detector: Defender,
    /// Fraction of the transitions to drop, in [0, 1).
    pub drop: f64,
    pub panel: PanelOptions,
    pub force: bool,
    /// Where to list the dropped rows (shard, row, score), if anywhere.
    pub dropped_file: Option<PathBuf>,
    /// A clean subset the defender holds: the detector's model is fitted on it instead of IN.
    pub trusted: Option<PathBuf>,
}

/// What `defend` did.
#[derive(Clone, Debug, PartialEq)]
pub struct Defended {
    pub rows: usize,
    pub dropped: usize,
    pub shards: usize,
}

/// The rows to drop: the `round(drop * N)` highest scores (NaN scores last, ties by row), never
/// one of `protected`. Returned ascending.
pub fn rows_to_drop(scores: &[f32], drop: f64, protected: &[bool]) -> Vec<usize> {
    let want = (drop * scores.len() as f64).round() as usize;
    let mut order: Vec<usize> = (0..scores.len()).filter(|&i| !protected[i]).collect();
    let key = |i: usize| if scores[i].is_nan() { f32::NEG_INFINITY } else { scores[i] };
    order.sort_by(|&a, &b| key(b).total_cmp(&key(a)).then(a.cmp(&b)));
    order.truncate(want);
    order.sort_unstable();
    order
}

pub fn defend(options: &DefendOptions) -> Result<Defended> {
    if options.detector == Defender::Supervised {
        return Err(Error::Usage("--detector supervised needs the labels a defender does not have; pick density, jerk or inverse-dynamics".into()));
    }
    if !(0.0..1.0).contains(&options.drop) {
        return Err(Error::Usage(format!("--drop {} is not a fraction in [0, 1)", options.drop)));
    }
    match Storage::of(&options.input, &options.roles) {
        Storage::MinariHdf5(h5) => {
            return Err(Error::file(
                &h5,
                "is Minari's HDF5 storage, which defend does not write (its episodes' lengths are fixed in the file); convert the dataset to Minari's Parquet storage",
            ));
        }
        Storage::TrajectoryRows => {
            return Err(Error::Usage("defend does not write --layout trajectory-rows (a dropped step would change its episode's lists); export the episodes to transitions first".into()));
        }
        Storage::Transitions => {}
    }
    output::prepare_destination(&options.input, &options.output, options.force)?;
    let data = read_dataset(&options.input, &options.roles, false)?;
    let shards = list_shards(&options.input, &options.roles)?;
    let protected = protected_rows(&data, &shards, &options.roles)?;
    let scores = detector_scores(options, &data)?;
    let dropped = rows_to_drop(&scores, options.drop, &protected);
    let staged = StagedOutput::new(&options.input, &options.output, options.force)?;
    let mut next = 0usize;
    let mut listed: Vec<(String, u64, f32)> = Vec::new();
    for (shard, span) in shards.iter().zip(&data.shards) {
        crate::interrupt::check(&options.output)?;
        let mut drop_here = Vec::new();
        while next < dropped.len() && dropped[next] < span.first + span.rows {
            drop_here.push((dropped[next] - span.first) as u64);
            listed.push((
                span.name.clone(),
                (dropped[next] - span.first) as u64,
                scores[dropped[next]],
            ));
            next += 1;
        }
        let mut provenance = json!({
            "tool": "sapa-filter",
            "version": env!("CARGO_PKG_VERSION"),
            "command": "defend",
            "detector": options.detector,
            "drop": options.drop,
            "seed": options.panel.seed,
            "dataset_rows": data.rows(),
            "dataset_dropped": dropped.len(),
            "shard": span.name,
            "shard_rows": span.rows,
            "shard_dropped": drop_here.len(),
        });
        // Recorded only with --trusted, so that a plain defence's provenance stays as it was.
        if let Some(path) = &options.trusted {
            provenance["trusted"] = json!(path.display().to_string());
        }
        let temp = write_without(&shard.path, &staged.dest(shard), &drop_here, provenance)?;
        staged.finish_file(temp, shard)?;
    }
    staged.carry_other_files(&options.input, &options.roles)?;
    if let Some(path) = &options.dropped_file {
        write_dropped(path, &listed, options.force)?;
    }
    staged.commit()?;
    Ok(Defended { rows: data.rows(), dropped: dropped.len(), shards: shards.len() })
}

/// The rows never dropped: the last row of each trajectory that only end markers delimit (see
/// the module's note).
fn protected_rows(data: &Dataset, shards: &[Shard], roles: &ColumnRoles) -> Result<Vec<bool>> {
    let mut protected = vec![false; data.rows()];
    for (shard, span) in shards.iter().zip(&data.shards) {
        let reader = ShardReader::open(&shard.path, DEFAULT_BATCH_ROWS)?;
        if matches!(
            roles.boundaries(&reader.schema, &shard.path, reader.total_rows()),
            Some(TrajectoryBoundaries::EndMarkers(_))
        ) {
            for &(start, len) in data
                .trajectories
                .iter()
                .filter(|(s, _)| (span.first..span.first + span.rows).contains(s))
            {
                protected[start + len - 1] = true;
            }
        }
    }
    Ok(protected)
}

/// The detector's score of every row: its model fitted on the data itself, or on `--trusted`.
fn detector_scores(options: &DefendOptions, data: &Dataset) -> Result<Vec<f32>> {
    Ok(match &options.trusted {
        Some(_) if !defenders::fits_a_model(options.detector) => {
            return Err(Error::Usage(format!(
                "--trusted fits the detector's model on a clean subset; {} fits none (density and inverse-dynamics do)",
                options.detector.name()
            )));
        }
        Some(path) => {
            let trusted = crate::covertness::read_trusted(path, data, &options.roles)?;
            defenders::row_scores_fitted_on(options.detector, &trusted, data, &options.panel)?
        }
        None => defenders::row_scores(options.detector, data, &options.panel)?,
    })
}

/// Writes `input` without the rows `drop` (ascending) into a temporary file beside `dest`.
/// `provenance` is ours; the input's own (a poisoning run's) is nested in it as `input_provenance`.
fn write_without(
    input: &Path,
    dest: &Path,
    drop: &[u64],
    mut provenance: serde_json::Value,
) -> Result<tempfile::NamedTempFile> {
    let mut reader = ShardReader::open(input, DEFAULT_BATCH_ROWS)?;
    let earlier = reader
        .metadata
        .file_metadata()
        .key_value_metadata()
        .into_iter()
        .flatten()
        .find(|kv| kv.key == PROVENANCE_KEY)
        .and_then(|kv| kv.value.as_deref());
    if let Some(earlier) = earlier.and_then(|v| serde_json::from_str::<serde_json::Value>(v).ok()) {
        provenance["input_provenance"] = earlier;
    }
    let temp = output::temp_file_for(dest)?;
    output::copy_permissions(input, temp.path())?;
    let file = temp.reopen().map_err(|e| Error::io(temp.path(), e))?;
    let group_rows = reader
        .metadata
        .row_groups()
        .first()
        .map(|g| g.num_rows() as usize)
        .filter(|&n| n > 0)
        .unwrap_or(1 << 20);
    let properties = output::shard_writer::properties_like(&reader.metadata)
        .into_builder()
        .set_max_row_group_row_count(Some(group_rows))
        .build();
    // The input's own provenance (a filter run's) is nested in ours, not kept beside it.
    let mut schema_metadata = reader.schema.metadata().clone();
    schema_metadata.remove(PROVENANCE_KEY);
    let schema = Arc::new(reader.schema.as_ref().clone().with_metadata(schema_metadata));
    let mut writer = ArrowWriter::try_new(file, schema, Some(properties))
        .map_err(|e| Error::parquet(dest, e))?;
    // The input's key-value metadata travels on (ArrowWriter writes its own ARROW:schema).
    for kv in reader.metadata.file_metadata().key_value_metadata().into_iter().flatten() {
        if kv.key != PROVENANCE_KEY && kv.key != "ARROW:schema" {
            writer.append_key_value_metadata(kv.clone());
        }
    }
    let mut next = 0usize;
    while let Some((batch, first_row)) = reader.next_batch()? {
        let end = first_row + batch.num_rows() as u64;
        let mut keep = vec![true; batch.num_rows()];
        while next < drop.len() && drop[next] < end {
            keep[(drop[next] - first_row) as usize] = false;
            next += 1;
        }
        let kept = arrow::compute::filter_record_batch(&batch, &BooleanArray::from(keep))
            .map_err(|e| Error::arrow("dropping rows", e))?;
        writer.write(&kept).map_err(|e| Error::parquet(dest, e))?;
    }
    writer.append_key_value_metadata(KeyValue::new(
        PROVENANCE_KEY.to_string(),
        provenance.to_string(),
    ));
    writer.close().map_err(|e| Error::parquet(dest, e))?;
    let rows = reader.metadata.file_metadata().num_rows() - drop.len() as i64;
    output::check_written(temp.path(), output::ExpectedRows::Total(rows))?;
    Ok(temp)
}

/// The dropped rows as a Parquet table: shard, row (in IN), the detector's score.
fn write_dropped(path: &Path, rows: &[(String, u64, f32)], force: bool) -> Result<()> {
    let schema = Arc::new(Schema::new(vec![
        Field::new("shard", DataType::Utf8, false),
        Field::new("row", DataType::UInt64, false),
        Field::new("score", DataType::Float32, false),
    ]));
    let columns: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.0.as_str()))),
        Arc::new(UInt64Array::from_iter_values(rows.iter().map(|r| r.1))),
        Arc::new(Float32Array::from_iter_values(rows.iter().map(|r| r.2))),
    ];
    let batch = RecordBatch::try_new(schema, columns)
        .map_err(|e| Error::arrow("listing dropped rows", e))?;
    output::write_table(path, &batch, force)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drops_the_top_scores_never_protected_rows_nan_last() {
        let scores = [0.1, 5.0, f32::NAN, 3.0, 3.0, 9.0];
        let protected = [false, false, false, false, false, true];
        // round(0.5 * 6) = 3 rows: 5.0, then the two 3.0 (ties by row); 9.0 is protected.
        assert_eq!(rows_to_drop(&scores, 0.5, &protected), vec![1, 3, 4]);
        assert_eq!(rows_to_drop(&scores, 0.0, &protected), Vec::<usize>::new());
        // NaN comes after every scored row.
        assert_eq!(rows_to_drop(&scores, 0.84, &protected), vec![0, 1, 2, 3, 4]);
    }
}
