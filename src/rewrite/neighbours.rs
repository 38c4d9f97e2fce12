//! The reference sample of SPEC 8.2 and the search behind `--propose neighbours` (SPEC 8.3).
//!
//! `fit` stores up to `--reference-rows` of D's transitions (state, action, trajectory id) as
//! `reference.parquet` in the bundle, so that the filter stays one pass over its input. At load a
//! k-d tree (kiddo) is built over the states, standardised by the sample's own deviations; a
//! target's candidates are the real actions at its nearest reference states that belong to
//! *other* trajectories, so a transplant is always an action that really occurs near that state.

use std::num::NonZeroUsize;
use std::path::Path;
use std::sync::Arc;

use arrow::array::{ArrayRef, FixedSizeListArray, Float32Array, RecordBatch, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema};
use kiddo::{ImmutableKdTree, SquaredEuclidean};

use crate::bundle::{self, LoadedBundle, ReferenceInfo};
use crate::error::{Error, Result};
use crate::io::columns::{self, BatchPlace};
use crate::io::reader::ShardReader;

/// Rows `fit` keeps for the reference sample unless told otherwise (`--reference-rows`).
pub const DEFAULT_REFERENCE_ROWS: usize = 200_000;

/// Writes the rows `rows` of D (ascending) as the bundle's reference sample.
pub fn write_reference(path: &Path, obs: &[f32], act: &[f32], trajectory_of_row: &[u64], rows: &[usize], dims: (usize, usize)) -> Result<ReferenceInfo> {
    let (od, ad) = dims;
    let pick = |values: &[f32], dim: usize| -> Vec<f32> { rows.iter().flat_map(|&r| values[r * dim..(r + 1) * dim].iter().copied()).collect() };
    let (o, a) = (pick(obs, od), pick(act, ad));
    let ids: Vec<u64> = rows.iter().map(|&r| trajectory_of_row[r]).collect();
    let vector = |values: Vec<f32>, dim: usize| -> Result<ArrayRef> {
        let item = Arc::new(Field::new("item", DataType::Float32, false));
        let list = FixedSizeListArray::try_new(item, dim as i32, Arc::new(Float32Array::from(values)), None).map_err(|e| Error::arrow("writing the reference sample", e))?;
        Ok(Arc::new(list))
    };
    let schema = Schema::new(vec![
        Field::new("obs", DataType::FixedSizeList(Arc::new(Field::new("item", DataType::Float32, false)), od as i32), false),
        Field::new("act", DataType::FixedSizeList(Arc::new(Field::new("item", DataType::Float32, false)), ad as i32), false),
        Field::new("trajectory", DataType::UInt64, false),
    ]);
    let (mean, std) = crate::train::nn::moments(&o, od);
    let batch = RecordBatch::try_new(Arc::new(schema), vec![vector(o, od)?, vector(a, ad)?, Arc::new(UInt64Array::from(ids.clone()))])
        .map_err(|e| Error::arrow("writing the reference sample", e))?;
    crate::output::write_table(path, &batch, true)?;
    let mut distinct = ids;
    distinct.sort_unstable();
    distinct.dedup();
    Ok(ReferenceInfo { rows: rows.len(), trajectories: distinct.len(), obs_mean: mean, obs_std: std })
}

/// The reference sample in memory with its state index; shared by every worker of a run.
pub struct NeighbourIndex {
    act: Vec<f32>,
    trajectory: Vec<u64>,
    act_dim: usize,
    shift: Vec<f32>,
    inv_std: Vec<f32>,
    tree: Tree,
    rows: usize,
}

impl std::fmt::Debug for NeighbourIndex {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NeighbourIndex").field("rows", &self.rows).field("act_dim", &self.act_dim).finish_non_exhaustive()
    }
}

impl NeighbourIndex {
    /// Reads the bundle's `reference.parquet` and builds the index.
    pub fn load(bundle: &LoadedBundle) -> Result<Self> {
        let manifest = &bundle.manifest;
        let Some(info) = &manifest.reference else {
            return Err(Error::bundle(&bundle.dir, format!("has no {} (refit it with this version's `fit`) for --propose neighbours", bundle::REFERENCE_FILE)));
        };
        let path = bundle.path_of(bundle::REFERENCE_FILE);
        let mut reader = ShardReader::open(&path, 65_536)?;
        let (mut obs, mut act, mut trajectory) = (Vec::new(), Vec::new(), Vec::new());
        while let Some((batch, first_row)) = reader.next_batch()? {
            let place = BatchPlace { path: &path, first_row };
            let column = |name: &str| batch.column_by_name(name).ok_or_else(|| Error::bundle(&bundle.dir, format!("{} has no column '{name}'", bundle::REFERENCE_FILE)));
            obs.extend(columns::vectors(column("obs")?, "obs", Some(manifest.obs_dim), place)?.0);
            act.extend(columns::vectors(column("act")?, "act", Some(manifest.act_dim), place)?.0);
            let ids = column("trajectory")?.as_any().downcast_ref::<UInt64Array>().ok_or_else(|| Error::bundle(&bundle.dir, "reference column 'trajectory' must be uint64"))?;
            trajectory.extend(ids.values().iter().copied());
        }
        Self::new(obs, act, trajectory, (manifest.obs_dim, manifest.act_dim), &info.obs_mean, &info.obs_std)
    }

    /// An index over the given sample (row-major states and actions, a trajectory id per row),
    /// searched in the state space standardised by `mean` and `std`.
    pub fn new(obs: Vec<f32>, act: Vec<f32>, trajectory: Vec<u64>, dims: (usize, usize), mean: &[f32], std: &[f32]) -> Result<Self> {
        let (od, ad) = dims;
        let rows = trajectory.len();
        if rows == 0 || obs.len() != rows * od || act.len() != rows * ad {
            return Err(Error::Usage(format!("the reference sample needs rows of {od} state and {ad} action values (has {rows} rows)")));
        }
        let inv_std: Vec<f32> = std.iter().map(|s| 1.0 / s.max(1e-6)).collect();
        let shift: Vec<f32> = mean.iter().zip(&inv_std).map(|(m, s)| -m * s).collect();
        let standardised: Vec<f32> = obs.chunks_exact(od).flat_map(|row| row.iter().zip(&inv_std).zip(&shift).map(|((v, s), b)| v * s + b)).collect();
        let tree = Tree::build(&standardised, od)?;
        Ok(NeighbourIndex { act, trajectory, act_dim: ad, shift, inv_std, tree, rows })
    }

    pub fn rows(&self) -> usize {
        self.rows
    }

    /// The action of reference row `row`.
    pub fn action(&self, row: usize) -> &[f32] {
        &self.act[row * self.act_dim..(row + 1) * self.act_dim]
    }

    /// The reference rows of the `k` nearest states to `obs` outside trajectory `exclude`,
    /// nearest first (fewer only when the sample has fewer such rows). The query widens until
    /// it has them: a trajectory's own neighbouring steps are often its nearest states.
    pub fn nearest_other(&self, obs: &[f32], exclude: u64, k: usize) -> Vec<usize> {
        let query: Vec<f32> = obs.iter().zip(&self.inv_std).zip(&self.shift).map(|((v, s), b)| v * s + b).collect();
        let mut asked = k.min(self.rows).max(1);
        loop {
            let found = self.tree.nearest(&query, asked);
            let others: Vec<usize> = found.into_iter().filter(|&r| self.trajectory[r] != exclude).take(k).collect();
            if others.len() == k || asked == self.rows {
                return others;
            }
            asked = (asked * 4).min(self.rows);
        }
    }
}

/// kiddo's trees take their dimension as a const generic; the state's dimension is known only at
/// run time, so states are zero-padded to the next of a few widths (padding with zeros changes no
/// Euclidean distance) and one tree type per width is compiled.
macro_rules! padded_trees {
    ($($variant:ident = $width:literal),+) => {
        enum Tree {
            $($variant(ImmutableKdTree<f32, $width>),)+
        }

        impl Tree {
            fn build(points: &[f32], dim: usize) -> Result<Tree> {
                $(
                    if dim <= $width {
                        let padded: Vec<[f32; $width]> = points.chunks_exact(dim).map(|row| {
                            let mut p = [0f32; $width];
                            p[..dim].copy_from_slice(row);
                            p
                        }).collect();
                        let tree = ImmutableKdTree::new_from_slice(&padded).map_err(|e| Error::Runtime(format!("building the reference index: {e:?}")))?;
                        return Ok(Tree::$variant(tree));
                    }
                )+
                Err(Error::Usage(format!("--propose neighbours supports states of up to 64 dimensions, these have {dim}")))
            }

            /// Reference rows of the `n` nearest points, nearest first.
            fn nearest(&self, query: &[f32], n: usize) -> Vec<usize> {
                let n = NonZeroUsize::new(n).expect("at least one neighbour");
                match self {
                    $(Tree::$variant(tree) => {
                        let mut p = [0f32; $width];
                        p[..query.len()].copy_from_slice(query);
                        tree.query(&p).nearest_n::<SquaredEuclidean<f32>>(n).execute().into_iter().map(|r| r.item as usize).collect()
                    })+
                }
            }
        }
    };
}

padded_trees!(W4 = 4, W8 = 8, W12 = 12, W16 = 16, W24 = 24, W32 = 32, W48 = 48, W64 = 64);

#[cfg(test)]
mod tests {
    use super::*;

    /// Brute force: rows of other trajectories by standardised distance (ties by row).
    fn brute(obs: &[f32], traj: &[u64], od: usize, std: &[f32], q: &[f32], exclude: u64, k: usize) -> Vec<usize> {
        let mut rows: Vec<(f32, usize)> = (0..traj.len())
            .filter(|&r| traj[r] != exclude)
            .map(|r| ((0..od).map(|j| ((obs[r * od + j] - q[j]) / std[j]).powi(2)).sum::<f32>(), r))
            .collect();
        rows.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        rows.into_iter().take(k).map(|(_, r)| r).collect()
    }

    #[test]
    fn neighbours_are_the_nearest_states_of_other_trajectories() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        for od in [3usize, 11] {
            let rows = 3000;
            let obs: Vec<f32> = (0..rows * od).map(|i| rng.random_range(-1.0f32..1.0) * (1 + i % od) as f32).collect();
            let act: Vec<f32> = (0..rows).map(|r| r as f32).collect();
            // Trajectories of 50 consecutive rows.
            let traj: Vec<u64> = (0..rows).map(|r| (r / 50) as u64).collect();
            let (mean, std) = crate::train::nn::moments(&obs, od);
            let index = NeighbourIndex::new(obs.clone(), act, traj.clone(), (od, 1), &mean, &std).unwrap();
            for target in [0usize, 777, 2999] {
                let q = &obs[target * od..(target + 1) * od];
                let found = index.nearest_other(q, traj[target], 20);
                assert_eq!(found.len(), 20);
                assert!(found.iter().all(|&r| traj[r] != traj[target]));
                assert_eq!(found, brute(&obs, &traj, od, &std, q, traj[target], 20), "od {od}, target {target}");
                assert_eq!(index.action(found[0]), &[found[0] as f32]);
            }
        }
    }

    #[test]
    fn a_sample_of_one_trajectory_has_no_neighbours_for_it() {
        let index = NeighbourIndex::new(vec![0.0, 1.0, 2.0], vec![0.0; 3], vec![7, 7, 7], (1, 1), &[1.0], &[1.0]).unwrap();
        assert!(index.nearest_other(&[0.5], 7, 5).is_empty());
        assert_eq!(index.nearest_other(&[0.5], 8, 5).len(), 3);
    }
}
