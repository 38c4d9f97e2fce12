//! Finding shards and reading them as trajectories.

use std::collections::HashSet;
use std::fs::File;
use std::path::{Path, PathBuf};

use arrow::array::RecordBatch;
use parquet::arrow::arrow_reader::{ParquetRecordBatchReader, ParquetRecordBatchReaderBuilder};
use parquet::file::metadata::ParquetMetaData;
use std::sync::Arc;

use super::columns::{self, BatchPlace, TrajectoryKey};
use super::layout::{ColumnRoles, TrajectoryBoundaries};
use crate::error::{Error, Result};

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

/// A whole dataset in memory, for training (`fit`); the filter streams instead.
#[derive(Clone, Debug, Default)]
pub struct Dataset {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub obs: Vec<f32>,
    pub act: Vec<f32>,
    pub rewards: Option<Vec<f32>>,
    /// True end-of-episode flags, when the data has the terminal column.
    pub terminals: Option<Vec<bool>>,
    /// `(start row, length)` of each trajectory, in order.
    pub trajectories: Vec<(usize, usize)>,
    /// Each trajectory's [`crate::randomness::trajectory_id`], in the same order.
    pub trajectory_ids: Vec<u64>,
    /// The layout's next-state column, where the data has one (`roles.next_observations`).
    pub next_obs: Option<Vec<f32>>,
    /// Where the rows came from: each shard's name and its first row here, in order. A shard's
    /// row `r` is row `first + r` here (padding rows end a shard, so they shift nothing).
    pub shards: Vec<ShardSpan>,
}

#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct ShardSpan {
    /// The shard's path relative to the input (the audit file's `shard`).
    pub name: String,
    pub first: usize,
    pub rows: usize,
}

impl Dataset {
    pub fn rows(&self) -> usize {
        self.act.len() / self.act_dim.max(1)
    }
}

/// Reads every shard of `input` into memory.
pub fn read_dataset(input: &Path, roles: &ColumnRoles, want_rewards: bool) -> Result<Dataset> {
    #[cfg(feature = "hdf5")]
    if let Some(h5) = super::minari_hdf5_file(input) {
        // Read through its Parquet export, as the filter does (see io::minari_hdf5).
        let scratch = tempfile::tempdir().map_err(|e| Error::io(Path::new("."), e))?;
        super::minari_hdf5::export(&h5, scratch.path())?;
        return read_dataset(
            scratch.path(),
            &super::layout::LayoutPreset::Minari.roles(),
            want_rewards,
        );
    }
    if roles.trajectory_rows {
        // Read through each file's transitions, as the filter does (see io::trajectory_rows).
        let scratch = tempfile::tempdir().map_err(|e| Error::io(Path::new("."), e))?;
        let (_, inner) =
            crate::pipeline::trajectory_rows::export_all(input, roles, scratch.path())?;
        return read_dataset(
            &inner,
            &crate::pipeline::trajectory_rows::exported_roles(),
            want_rewards,
        );
    }
    let mut data = Dataset::default();
    for shard in list_shards(input, roles)? {
        let mut reader = ShardReader::open(&shard.path, DEFAULT_BATCH_ROWS)?;
        let boundaries = roles
            .boundaries(&reader.schema, &shard.path, reader.total_rows())
            .ok_or_else(|| super::decode::missing_boundaries(&shard.path, roles))?;
        let has_rewards = reader.schema.column_with_name(&roles.rewards).is_some();
        if want_rewards && !has_rewards {
            return Err(Error::file(
                &shard.path,
                format!(
                    "has no reward column '{}' (needed by --critic reward, the baseline AS)",
                    roles.rewards
                ),
            ));
        }
        let name = shard.relative.to_string_lossy().into_owned();
        let scope = crate::randomness::KeyScope::of(&boundaries, &name);
        let mut segmenter = Segmenter::new(boundaries.clone());
        let span_start = data.rows();
        while let Some((batch, first_row)) = reader.next_batch()? {
            let place = BatchPlace { path: &shard.path, first_row };
            let obs_dim = (data.obs_dim > 0).then_some(data.obs_dim);
            let act_dim = (data.act_dim > 0).then_some(data.act_dim);
            let (obs, od) = columns::vectors(
                column_of(&batch, &roles.observations, place)?,
                &roles.observations,
                obs_dim,
                place,
            )?;
            let (act, ad) = columns::vectors(
                column_of(&batch, &roles.actions, place)?,
                &roles.actions,
                act_dim,
                place,
            )?;
            data.obs_dim = od;
            data.act_dim = ad;
            let segments = segmenter.assign(&batch, place)?;
            // Padding rows (Minari's final observations) are no transitions: left out entirely.
            let kept: Vec<usize> =
                (0..batch.num_rows()).filter(|&i| !segments.padding[i]).collect();
            let all_kept = kept.len() == batch.num_rows();
            let base = data.rows();
            for (k, &i) in kept.iter().enumerate() {
                // Padding only ends a file, so every trajectory is still contiguous without it.
                if segments.starts[i] {
                    data.trajectories.push((base + k, 0));
                    data.trajectory_ids
                        .push(crate::randomness::trajectory_id(scope, &segments.keys[i]));
                }
                data.trajectories.last_mut().expect("first row starts a trajectory").1 += 1;
            }
            let pick = |values: &[f32], dim: usize| -> Vec<f32> {
                if all_kept {
                    values.to_vec()
                } else {
                    kept.iter()
                        .flat_map(|&i| values[i * dim..(i + 1) * dim].iter().copied())
                        .collect()
                }
            };
            data.obs.extend_from_slice(&pick(&obs, od));
            data.act.extend_from_slice(&pick(&act, ad));
            if want_rewards {
                let r = columns::scalars(
                    column_of(&batch, &roles.rewards, place)?,
                    &roles.rewards,
                    place,
                )?;
                data.rewards.get_or_insert_with(Vec::new).extend(kept.iter().map(|&i| r[i]));
            }
            if let Some(column) = batch.column_by_name(&roles.terminal) {
                let flags = columns::flags(column, &roles.terminal, place)?;
                data.terminals.get_or_insert_with(Vec::new).extend(kept.iter().map(|&i| flags[i]));
            }
            if let Some(column) = batch.column_by_name(&roles.next_observations) {
                let (next, _) =
                    columns::vectors(column, &roles.next_observations, Some(od), place)?;
                data.next_obs.get_or_insert_with(Vec::new).extend_from_slice(&pick(&next, od));
            }
        }
        // A trajectory never spans shards: the next shard starts afresh.
        let name = shard.relative.to_string_lossy().into_owned();
        data.shards.push(ShardSpan { name, first: span_start, rows: data.rows() - span_start });
    }
    if data.rows() == 0 {
        return Err(Error::file(input, "holds no rows"));
    }
    // A next-state column in only some shards is no next state for the dataset.
    if data.next_obs.as_ref().is_some_and(|n| n.len() != data.obs.len()) {
        data.next_obs = None;
    }
    Ok(data)
}
