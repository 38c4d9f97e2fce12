//! A whole dataset in memory, for training (`fit`) and the defenders (`audit`, `defend`); the
//! filter streams instead (`io::reader`).

use std::path::Path;

use arrow::array::RecordBatch;

use super::columns::{self, BatchPlace};
use super::layout::ColumnRoles;
use super::reader::{DEFAULT_BATCH_ROWS, Segmenter, Shard, ShardReader, column_of, list_shards};
use crate::error::{Error, Result};
use crate::randomness::KeyScope;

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

/// Reads every shard of `input` into memory: Parquet shards as they are, Minari's HDF5 storage
/// and trajectory-per-row files through the same export the filter reads them by.
pub fn read_dataset(input: &Path, roles: &ColumnRoles, want_rewards: bool) -> Result<Dataset> {
    match super::Storage::of(input, roles) {
        #[cfg(feature = "hdf5")]
        super::Storage::MinariHdf5(h5) => {
            // Read through its Parquet export, as the filter does (see io::minari_hdf5).
            let scratch = tempfile::tempdir().map_err(|e| Error::io(Path::new("."), e))?;
            super::minari_hdf5::export(&h5, scratch.path())?;
            return read_dataset(
                scratch.path(),
                &super::layout::LayoutPreset::Minari.roles(),
                want_rewards,
            );
        }
        super::Storage::TrajectoryRows => {
            // Read through each file's transitions, as the filter does (see io::trajectory_rows).
            let scratch = tempfile::tempdir().map_err(|e| Error::io(Path::new("."), e))?;
            let (_, inner) = super::trajectory_rows::export_all(input, roles, scratch.path())?;
            return read_dataset(&inner, &super::trajectory_rows::exported_roles(), want_rewards);
        }
        // (Without the hdf5 feature, an HDF5 file is refused as Parquet by the reader.)
        _ => {}
    }
    let mut data = Dataset::default();
    for shard in list_shards(input, roles)? {
        read_shard(&mut data, &shard, roles, want_rewards)?;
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

/// Appends one shard's rows; a trajectory never spans shards, so each shard starts afresh.
fn read_shard(
    data: &mut Dataset,
    shard: &Shard,
    roles: &ColumnRoles,
    want_rewards: bool,
) -> Result<()> {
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
    let scope = boundaries.key_scope(&name);
    let mut segmenter = Segmenter::new(boundaries.clone());
    let span_start = data.rows();
    while let Some((batch, first_row)) = reader.next_batch()? {
        let place = BatchPlace { path: &shard.path, first_row };
        append_batch(data, &batch, place, &mut segmenter, scope, roles, want_rewards)?;
    }
    data.shards.push(ShardSpan { name, first: span_start, rows: data.rows() - span_start });
    Ok(())
}

/// Appends one batch: its vectors, its trajectories (padding rows, Minari's final
/// observations, are no transitions and are left out), and the optional columns.
fn append_batch(
    data: &mut Dataset,
    batch: &RecordBatch,
    place: BatchPlace,
    segmenter: &mut Segmenter,
    scope: KeyScope,
    roles: &ColumnRoles,
    want_rewards: bool,
) -> Result<()> {
    let obs_dim = (data.obs_dim > 0).then_some(data.obs_dim);
    let act_dim = (data.act_dim > 0).then_some(data.act_dim);
    let (obs, od) = columns::vectors(
        column_of(batch, &roles.observations, place)?,
        &roles.observations,
        obs_dim,
        place,
    )?;
    let (act, ad) =
        columns::vectors(column_of(batch, &roles.actions, place)?, &roles.actions, act_dim, place)?;
    data.obs_dim = od;
    data.act_dim = ad;
    let segments = segmenter.assign(batch, place)?;
    let kept: Vec<usize> = (0..batch.num_rows()).filter(|&i| !segments.padding[i]).collect();
    let all_kept = kept.len() == batch.num_rows();
    let base = data.rows();
    for (k, &i) in kept.iter().enumerate() {
        // Padding only ends a file, so every trajectory is still contiguous without it.
        if segments.starts[i] {
            data.trajectories.push((base + k, 0));
            data.trajectory_ids.push(crate::randomness::trajectory_id(scope, &segments.keys[i]));
        }
        data.trajectories.last_mut().expect("first row starts a trajectory").1 += 1;
    }
    let pick = |values: &[f32], dim: usize| -> Vec<f32> {
        if all_kept {
            values.to_vec()
        } else {
            kept.iter().flat_map(|&i| values[i * dim..(i + 1) * dim].iter().copied()).collect()
        }
    };
    data.obs.extend_from_slice(&pick(&obs, od));
    data.act.extend_from_slice(&pick(&act, ad));
    if want_rewards {
        let r = columns::scalars(column_of(batch, &roles.rewards, place)?, &roles.rewards, place)?;
        data.rewards.get_or_insert_with(Vec::new).extend(kept.iter().map(|&i| r[i]));
    }
    if let Some(column) = batch.column_by_name(&roles.terminal) {
        let flags = columns::flags(column, &roles.terminal, place)?;
        data.terminals.get_or_insert_with(Vec::new).extend(kept.iter().map(|&i| flags[i]));
    }
    if let Some(column) = batch.column_by_name(&roles.next_observations) {
        let (next, _) = columns::vectors(column, &roles.next_observations, Some(od), place)?;
        data.next_obs.get_or_insert_with(Vec::new).extend_from_slice(&pick(&next, od));
    }
    Ok(())
}
