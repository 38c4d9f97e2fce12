//! Finding shards and reading them as trajectories.

use std::collections::HashSet;
use std::fs::File;
use std::path::{Path, PathBuf};

use arrow::array::RecordBatch;
use parquet::arrow::arrow_reader::{ParquetRecordBatchReader, ParquetRecordBatchReaderBuilder};
use parquet::file::metadata::ParquetMetaData;
use std::sync::Arc;

use super::columns::{self, BatchPlace};
use super::layout::{ColumnRoles, TrajectoryBoundaries};
use crate::error::{Error, Result};
use crate::trajectory_key::TrajectoryKey;

/// One input file and the name it keeps under the output directory.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Shard {
    pub path: PathBuf,
    pub relative: PathBuf,
}

/// Which files of a dataset directory are its shards: every Parquet file, or, on a producer's
/// dataset root that has the layout's shard directory (LeRobot's and Minari's `data/`), the
/// Parquet files under it; LeRobot's `meta/episodes/*.parquet` are metadata, not transitions.
struct ShardFiles {
    under: Option<PathBuf>,
}

impl ShardFiles {
    fn of(input: &Path, roles: &ColumnRoles) -> Self {
        let under =
            roles.shard_directory.as_ref().map(PathBuf::from).filter(|d| input.join(d).is_dir());
        ShardFiles { under }
    }

    fn is_shard(&self, path: &Path, relative: &Path) -> bool {
        is_parquet(path) && self.under.as_ref().is_none_or(|d| relative.starts_with(d))
    }
}

/// Resolves IN: a Parquet file, a directory of Parquet shards (searched recursively, sorted by
/// relative path; see [`ShardFiles`]), or a glob pattern.
pub fn list_shards(input: &Path, roles: &ColumnRoles) -> Result<Vec<Shard>> {
    if input.is_file() {
        let name = input.file_name().map(PathBuf::from).unwrap_or_else(|| input.to_path_buf());
        return Ok(vec![Shard { path: input.to_path_buf(), relative: name }]);
    }
    if input.is_dir() {
        let mut shards = Vec::new();
        let files = ShardFiles::of(input, roles);
        walk(input, input, &mut |path, relative| {
            if files.is_shard(&path, &relative) {
                shards.push(Shard { path, relative });
            }
        })?;
        shards.sort_by(|a, b| a.relative.cmp(&b.relative));
        if shards.is_empty() {
            return Err(Error::file(input, "directory holds no .parquet files"));
        }
        return Ok(shards);
    }
    let pattern = input.to_string_lossy();
    if !pattern.contains(['*', '?', '[']) {
        return Err(Error::file(input, "no such file or directory"));
    }
    let paths =
        glob::glob(&pattern).map_err(|e| Error::file(input, format!("bad glob pattern: {e}")))?;
    let mut shards: Vec<Shard> = Vec::new();
    for entry in paths {
        let path = entry.map_err(|e| Error::file(input, format!("glob: {e}")))?;
        if path.is_file() {
            let relative = PathBuf::from(path.file_name().expect("a file has a name"));
            if shards.iter().any(|s| s.relative == relative) {
                return Err(Error::file(
                    &path,
                    "two files matched by the glob share this file name; use a directory as input",
                ));
            }
            shards.push(Shard { path, relative });
        }
    }
    shards.sort_by(|a, b| a.relative.cmp(&b.relative));
    if shards.is_empty() {
        return Err(Error::file(input, "the glob matches no files"));
    }
    Ok(shards)
}

/// Visits every file under `dir` that belongs to the dataset, with its path relative to `root`.
/// Names starting with '.' or '_' are skipped: temporaries, and markers such as _SUCCESS.
fn walk(root: &Path, dir: &Path, visit: &mut impl FnMut(PathBuf, PathBuf)) -> Result<()> {
    let entries = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    for entry in entries {
        let path = entry.map_err(|e| Error::io(dir, e))?.path();
        let hidden = path.file_name().is_some_and(|n| n.to_string_lossy().starts_with(['.', '_']));
        if hidden {
            continue;
        }
        if path.is_dir() {
            walk(root, &path, visit)?;
        } else {
            let relative = path.strip_prefix(root).expect("walked under root").to_path_buf();
            visit(path, relative);
        }
    }
    Ok(())
}

fn is_parquet(path: &Path) -> bool {
    path.extension().is_some_and(|e| e == "parquet")
}

/// The files of a dataset directory that are not Parquet shards (metadata, videos, ...), relative
/// to it, sorted: the filter and `restore` carry them to OUT unchanged. Empty for a file or glob.
pub fn list_carried_files(input: &Path, roles: &ColumnRoles) -> Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    if input.is_dir() {
        let shards = ShardFiles::of(input, roles);
        walk(input, input, &mut |path, relative| {
            if !shards.is_shard(&path, &relative) {
                files.push(relative);
            }
        })?;
    }
    files.sort();
    Ok(files)
}

/// Rows per record batch read (`--batch-size`, and every reader that is not the filter's).
pub const DEFAULT_BATCH_ROWS: usize = 65536;

/// An open Parquet file read as record batches.
pub struct ShardReader {
    pub path: PathBuf,
    pub metadata: Arc<ParquetMetaData>,
    pub schema: arrow::datatypes::SchemaRef,
    reader: ParquetRecordBatchReader,
    next_row: u64,
}

thread_local! {
    /// Whether this thread is inside [`guarded`], whose panics become errors.
    static GUARDING: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// The default panic hook prints a panic and its backtrace before `catch_unwind` can turn it into
/// an error, so a user would read a crash above the error. This hook, installed once, stays
/// silent for panics inside [`guarded`] and hands every other one to the hook it replaced.
fn quiet_inside_guarded() {
    static INSTALL: std::sync::Once = std::sync::Once::new();
    INSTALL.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if !GUARDING.with(|g| g.get()) {
                previous(info)
            }
        }));
    });
}

/// Runs a call into the Parquet reader, turning a panic on damaged data into an error that names
/// the file. The parquet crate asserts on some impossible footers (a negative column offset, found
/// by the fuzz test in tests/it/reliability.rs) and on some damaged pages (a dictionary page
/// whose header was overwritten: "Decoder for dict should have been set") instead of returning
/// an error.
fn guarded<T>(
    path: &Path,
    what: impl FnOnce() -> String,
    call: impl FnOnce() -> Result<T>,
) -> Result<T> {
    quiet_inside_guarded();
    let outer = GUARDING.with(|g| g.replace(true));
    let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(call));
    GUARDING.with(|g| g.set(outer));
    outcome.unwrap_or_else(|panic| {
        let message = panic
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| panic.downcast_ref::<String>().cloned())
            .unwrap_or_default();
        Err(Error::file(
            path,
            format!("{} (damaged file?): the Parquet reader failed: {message}", what()),
        ))
    })
}

impl ShardReader {
    pub fn open(path: &Path, batch_size: usize) -> Result<Self> {
        let file = File::open(path).map_err(|e| Error::io(path, e))?;
        guarded(
            path,
            || "not a readable Parquet file".into(),
            || {
                let builder = ParquetRecordBatchReaderBuilder::try_new(file)
                    .map_err(|e| Error::file(path, format!("not a readable Parquet file: {e}")))?;
                let metadata = builder.metadata().clone();
                let schema = builder.schema().clone();
                let reader = builder
                    .with_batch_size(batch_size.max(1))
                    .build()
                    .map_err(|e| Error::parquet(path, e))?;
                Ok(ShardReader { path: path.to_path_buf(), metadata, schema, reader, next_row: 0 })
            },
        )
    }

    pub fn total_rows(&self) -> u64 {
        self.metadata.file_metadata().num_rows() as u64
    }

    /// The next batch and the file row number of its first row.
    pub fn next_batch(&mut self) -> Result<Option<(RecordBatch, u64)>> {
        let (reader, row) = (&mut self.reader, self.next_row);
        let next =
            guarded(&self.path, || format!("cannot read row {row} onwards"), || Ok(reader.next()))?;
        match next {
            None => Ok(None),
            Some(Err(e)) => Err(Error::file(
                &self.path,
                format!(
                    "cannot read row {} onwards (truncated or corrupt file?): {e}",
                    self.next_row
                ),
            )),
            Some(Ok(batch)) => {
                let first = self.next_row;
                self.next_row += batch.num_rows() as u64;
                Ok(Some((batch, first)))
            }
        }
    }
}

/// Splits a stream of rows into trajectories, checking that each trajectory is contiguous.
pub struct Segmenter {
    boundaries: TrajectoryBoundaries,
    current: Option<TrajectoryKey>,
    finished: HashSet<TrajectoryKey>,
    next_ordinal: i64,
    previous_ended: bool,
}

/// Where each row of a batch belongs: `starts[i]` is true where a new trajectory begins;
/// `padding[i]` where the row belongs to no trajectory (Minari's final-observation row).
pub struct Segments {
    pub keys: Vec<TrajectoryKey>,
    pub starts: Vec<bool>,
    pub padding: Vec<bool>,
}

impl Segments {
    /// `(first row, length)` of each trajectory in `starts`, leaving out padding rows; a first
    /// row that continues a trajectory of an earlier batch starts a span here.
    pub fn spans(starts: &[bool], padding: &[bool]) -> Vec<(usize, usize)> {
        let mut spans: Vec<(usize, usize)> = Vec::new();
        let mut open = false;
        for (row, (&start, &pad)) in starts.iter().zip(padding).enumerate() {
            if pad {
                open = false;
                continue;
            }
            if start || !open {
                spans.push((row, 0));
                open = true;
            }
            spans.last_mut().expect("a span is open").1 += 1;
        }
        spans
    }
}

impl Segmenter {
    pub fn new(boundaries: TrajectoryBoundaries) -> Self {
        Segmenter {
            boundaries,
            current: None,
            finished: HashSet::new(),
            next_ordinal: 0,
            previous_ended: true,
        }
    }

    pub fn boundaries(&self) -> &TrajectoryBoundaries {
        &self.boundaries
    }

    pub fn assign(&mut self, batch: &RecordBatch, place: BatchPlace) -> Result<Segments> {
        let rows = batch.num_rows();
        let mut keys = Vec::with_capacity(rows);
        let mut starts = Vec::with_capacity(rows);
        let mut padding = vec![false; rows];
        match self.boundaries.clone() {
            TrajectoryBoundaries::EpisodeFile { key, steps } => {
                for (row, pad) in padding.iter_mut().enumerate() {
                    let file_row = place.first_row + row as u64;
                    *pad = file_row >= steps;
                    starts.push(file_row == 0 && steps > 0);
                    keys.push(key.clone());
                }
            }
            TrajectoryBoundaries::EpisodeColumn(column) => {
                let array = column_of(batch, &column, place)?;
                for (row, key) in
                    columns::trajectory_keys(array, &column, place)?.into_iter().enumerate()
                {
                    let start = self.current.as_ref() != Some(&key);
                    if start {
                        if let Some(previous) = self.current.take() {
                            self.finished.insert(previous);
                        }
                        if self.finished.contains(&key) {
                            return Err(place.error(
                                row,
                                &column,
                                format!("trajectory {key} reappears after another trajectory; rows of a trajectory must be contiguous"),
                            ));
                        }
                        self.current = Some(key.clone());
                    }
                    starts.push(start);
                    keys.push(key);
                }
            }
            TrajectoryBoundaries::EndMarkers(markers) => {
                let mut ends = vec![false; rows];
                for column in &markers {
                    let array = column_of(batch, column, place)?;
                    for (end, flag) in ends.iter_mut().zip(columns::flags(array, column, place)?) {
                        *end |= flag;
                    }
                }
                for end in ends {
                    let start = self.previous_ended;
                    if start {
                        self.next_ordinal += 1;
                    }
                    starts.push(start);
                    keys.push(TrajectoryKey::Int(self.next_ordinal - 1));
                    self.previous_ended = end;
                }
            }
        }
        Ok(Segments { keys, starts, padding })
    }
}

pub fn column_of<'b>(
    batch: &'b RecordBatch,
    column: &str,
    place: BatchPlace,
) -> Result<&'b arrow::array::ArrayRef> {
    batch
        .column_by_name(column)
        .ok_or_else(|| Error::file(place.path, format!("has no column '{column}'")))
}
