//! The bundle's reference sample: up to `--reference-rows` of the training data's transitions
//! (state, action, trajectory id) that `fit` stores as `reference.parquet`, so that the filter can
//! look at the data's states without a second pass over its input. Neighbour transplants search
//! it (`rewrite::neighbours`); the region attack chooses its region and fits its remap on it
//! (`selection::region`, `rewrite::remap`).

use std::path::Path;
use std::sync::Arc;

use arrow::array::{ArrayRef, FixedSizeListArray, Float32Array, RecordBatch, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema};

use crate::bundle::{self, LoadedBundle, ReferenceInfo};
use crate::error::{Error, Result};
use crate::io::columns::{self, BatchPlace};
use crate::io::reader::ShardReader;

/// Rows `fit` keeps for the reference sample unless told otherwise (`--reference-rows`).
pub const DEFAULT_REFERENCE_ROWS: usize = 200_000;

/// Writes the rows `rows` of D (ascending) as the bundle's reference sample.
pub fn write_reference(
    path: &Path,
    obs: &[f32],
    act: &[f32],
    trajectory_of_row: &[u64],
    rows: &[usize],
    dims: (usize, usize),
) -> Result<ReferenceInfo> {
    let (od, ad) = dims;
    let pick = |values: &[f32], dim: usize| -> Vec<f32> {
        rows.iter().flat_map(|&r| values[r * dim..(r + 1) * dim].iter().copied()).collect()
    };
    let (o, a) = (pick(obs, od), pick(act, ad));
    let ids: Vec<u64> = rows.iter().map(|&r| trajectory_of_row[r]).collect();
    let vector = |values: Vec<f32>, dim: usize| -> Result<ArrayRef> {
        let item = Arc::new(Field::new("item", DataType::Float32, false));
        let list = FixedSizeListArray::try_new(
            item,
            dim as i32,
            Arc::new(Float32Array::from(values)),
            None,
        )
        .map_err(|e| Error::arrow("writing the reference sample", e))?;
        Ok(Arc::new(list))
    };
    let schema = Schema::new(vec![
        Field::new(
            "obs",
            DataType::FixedSizeList(
                Arc::new(Field::new("item", DataType::Float32, false)),
                od as i32,
            ),
            false,
        ),
        Field::new(
            "act",
            DataType::FixedSizeList(
                Arc::new(Field::new("item", DataType::Float32, false)),
                ad as i32,
            ),
            false,
        ),
        Field::new("trajectory", DataType::UInt64, false),
    ]);
    let (mean, std) = crate::train::nn::moments(&o, od);
    let batch = RecordBatch::try_new(
        Arc::new(schema),
        vec![vector(o, od)?, vector(a, ad)?, Arc::new(UInt64Array::from(ids.clone()))],
    )
    .map_err(|e| Error::arrow("writing the reference sample", e))?;
    crate::output::write_table(path, &batch, true)?;
    let mut distinct = ids;
    distinct.sort_unstable();
    distinct.dedup();
    Ok(ReferenceInfo {
        rows: rows.len(),
        trajectories: distinct.len(),
        obs_mean: mean,
        obs_std: std,
    })
}

/// The reference sample in memory, with the state moments `fit` recorded for it.
pub struct ReferenceSample {
    /// Row-major states and actions, and each row's trajectory id.
    pub obs: Vec<f32>,
    pub act: Vec<f32>,
    pub trajectory: Vec<u64>,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Per-dimension mean and standard deviation of the sample's states.
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

impl ReferenceSample {
    /// Reads the bundle's `reference.parquet`; `wanted_by` names the option that needs it, for the
    /// error when the bundle has none.
    pub fn load(bundle: &LoadedBundle, wanted_by: &str) -> Result<Self> {
        let manifest = &bundle.manifest;
        let Some(info) = &manifest.reference else {
            return Err(Error::bundle(
                &bundle.dir,
                format!(
                    "has no {} (refit it with this version's `fit`) for {wanted_by}",
                    bundle::REFERENCE_FILE
                ),
            ));
        };
        let path = bundle.path_of(bundle::REFERENCE_FILE);
        let mut reader = ShardReader::open(&path, 65_536)?;
        let (mut obs, mut act, mut trajectory) = (Vec::new(), Vec::new(), Vec::new());
        while let Some((batch, first_row)) = reader.next_batch()? {
            let place = BatchPlace { path: &path, first_row };
            let column = |name: &str| {
                batch.column_by_name(name).ok_or_else(|| {
                    Error::bundle(
                        &bundle.dir,
                        format!("{} has no column '{name}'", bundle::REFERENCE_FILE),
                    )
                })
            };
            obs.extend(columns::vectors(column("obs")?, "obs", Some(manifest.obs_dim), place)?.0);
            act.extend(columns::vectors(column("act")?, "act", Some(manifest.act_dim), place)?.0);
            let ids =
                column("trajectory")?.as_any().downcast_ref::<UInt64Array>().ok_or_else(|| {
                    Error::bundle(&bundle.dir, "reference column 'trajectory' must be uint64")
                })?;
            trajectory.extend(ids.values().iter().copied());
        }
        Ok(ReferenceSample {
            obs,
            act,
            trajectory,
            obs_dim: manifest.obs_dim,
            act_dim: manifest.act_dim,
            mean: info.obs_mean.clone(),
            std: info.obs_std.clone(),
        })
    }

    pub fn rows(&self) -> usize {
        self.trajectory.len()
    }

    /// The state of row `row`.
    pub fn state(&self, row: usize) -> &[f32] {
        &self.obs[row * self.obs_dim..(row + 1) * self.obs_dim]
    }

    /// The action of row `row`.
    pub fn action(&self, row: usize) -> &[f32] {
        &self.act[row * self.act_dim..(row + 1) * self.act_dim]
    }

    /// 1 / std per state dimension, the scale every state distance of the region attack uses
    /// (a constant dimension counts as std 1e-6, as in the neighbour index).
    pub fn inverse_std(&self) -> Vec<f32> {
        self.std.iter().map(|s| 1.0 / s.max(1e-6)).collect()
    }
}
