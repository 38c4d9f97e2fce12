//! The reference sample of SPEC 8.2 and the search behind `--propose neighbours` (SPEC 8.3).
//!
//! `fit` stores up to `--reference-rows` of D's transitions (state, action, trajectory id) as
//! `reference.parquet` in the bundle, so that the filter stays one pass over its input. At load the
//! states are standardised by the sample's own deviations and indexed for an exact search (a k-d
//! tree, kiddo, or a scan, whichever is faster on this sample); a target's candidates are the
//! real actions at its nearest reference states that belong to *other* trajectories, so a
//! transplant is always an action that really occurs near that state.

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
    search: Search,
    rows: usize,
}

/// The two exact searches; both give the same rows (ties to the lower row), so which one a run
/// uses changes its speed only. A k-d tree is fastest on states of low intrinsic dimension
/// (real trajectories: the evaluation's Hopper-v5 sample, 200 000 rows, 27 us a query against
/// the scan's 206); in many effective dimensions it visits almost every leaf and the scan wins
/// (the benchmark's 11 independent coordinates, 50 000 rows: 254 us against 56). `load` times
/// both on a few of the sample's own states and keeps the faster.
enum Search {
    Tree(Tree),
    Scan(Scan),
}

/// A search asked for by name (`NeighbourIndex::load_using`), for benchmarks and tests.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SearchKind {
    Tree,
    Scan,
}

impl std::fmt::Debug for NeighbourIndex {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NeighbourIndex").field("rows", &self.rows).field("act_dim", &self.act_dim).finish_non_exhaustive()
    }
}

impl NeighbourIndex {
    /// Reads the bundle's `reference.parquet` and builds the index with the faster search.
    pub fn load(bundle: &LoadedBundle) -> Result<Self> {
        Self::load_using(bundle, None)
    }

    /// As [`load`](Self::load), with the given search (`None`: the faster one).
    pub fn load_using(bundle: &LoadedBundle, search: Option<SearchKind>) -> Result<Self> {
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
        Self::new_using(obs, act, trajectory, (manifest.obs_dim, manifest.act_dim), &info.obs_mean, &info.obs_std, search)
    }

    /// An index over the given sample (row-major states and actions, a trajectory id per row),
    /// searched in the state space standardised by `mean` and `std`.
    pub fn new(obs: Vec<f32>, act: Vec<f32>, trajectory: Vec<u64>, dims: (usize, usize), mean: &[f32], std: &[f32]) -> Result<Self> {
        Self::new_using(obs, act, trajectory, dims, mean, std, None)
    }

    /// As [`new`](Self::new), with the given search (`None`: the faster one).
    #[allow(clippy::too_many_arguments)]
    pub fn new_using(obs: Vec<f32>, act: Vec<f32>, trajectory: Vec<u64>, dims: (usize, usize), mean: &[f32], std: &[f32], search: Option<SearchKind>) -> Result<Self> {
        let (od, ad) = dims;
        let rows = trajectory.len();
        if rows == 0 || obs.len() != rows * od || act.len() != rows * ad {
            return Err(Error::Usage(format!("the reference sample needs rows of {od} state and {ad} action values (has {rows} rows)")));
        }
        let inv_std: Vec<f32> = std.iter().map(|s| 1.0 / s.max(1e-6)).collect();
        let shift: Vec<f32> = mean.iter().zip(&inv_std).map(|(m, s)| -m * s).collect();
        let standardised: Vec<f32> = obs.chunks_exact(od).flat_map(|row| standardise(row, &inv_std, &shift)).collect();
        let built = match search {
            Some(SearchKind::Scan) => Search::Scan(Scan::new(&standardised, od)),
            _ => Search::Tree(Tree::build(&standardised, od)?),
        };
        let mut index = NeighbourIndex { act, trajectory, act_dim: ad, shift, inv_std, search: built, rows };
        if search.is_none() {
            index.keep_the_faster_search(&standardised, od);
        }
        Ok(index)
    }

    /// Times the tree and the scan on up to 64 of the sample's own states (each outside its own
    /// trajectory, K = 20) and keeps the faster. Timing decides speed only, never a result.
    fn keep_the_faster_search(&mut self, standardised: &[f32], od: usize) {
        let n = 64.min(self.rows);
        let probes: Vec<usize> = (0..n).map(|i| i * self.rows / n).collect();
        let time = |index: &NeighbourIndex| {
            let start = std::time::Instant::now();
            for &r in &probes {
                std::hint::black_box(index.search_standardised(&standardised[r * od..(r + 1) * od], index.trajectory[r], 20));
            }
            start.elapsed()
        };
        let tree_time = time(self);
        let tree = std::mem::replace(&mut self.search, Search::Scan(Scan::new(standardised, od)));
        let scan_time = time(self);
        tracing::debug!(rows = self.rows, ?tree_time, ?scan_time, "neighbour search: {} probes each", probes.len());
        if tree_time < scan_time {
            self.search = tree;
        }
    }

    /// Which search this index uses ("k-d tree" or "scan").
    pub fn search_name(&self) -> &'static str {
        match self.search {
            Search::Tree(_) => "k-d tree",
            Search::Scan(_) => "scan",
        }
    }

    pub fn rows(&self) -> usize {
        self.rows
    }

    /// The action of reference row `row`.
    pub fn action(&self, row: usize) -> &[f32] {
        &self.act[row * self.act_dim..(row + 1) * self.act_dim]
    }

    /// The reference rows of the `k` nearest states to `obs` outside trajectory `exclude`,
    /// nearest first, equal distances by row (fewer only when the sample has fewer such rows).
    pub fn nearest_other(&self, obs: &[f32], exclude: u64, k: usize) -> Vec<usize> {
        let query = standardise(obs, &self.inv_std, &self.shift);
        self.search_standardised(&query, exclude, k)
    }

    fn search_standardised(&self, query: &[f32], exclude: u64, k: usize) -> Vec<usize> {
        if k == 0 {
            return Vec::new();
        }
        match &self.search {
            Search::Scan(scan) => scan.nearest(query, &self.trajectory, exclude, k),
            Search::Tree(tree) => {
                // The query widens until it holds the answer: a trajectory's own neighbouring
                // steps are often its nearest states (2K, doubling, was fastest on Hopper-v5's
                // sample: 27 us a query against 57 for K, growing 4 times).
                let mut asked = (2 * k).min(self.rows);
                loop {
                    let mut found = tree.nearest(query, asked);
                    found.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                    let farthest = found.last().map_or(f32::INFINITY, |f| f.0);
                    let others: Vec<(f32, usize)> = found.into_iter().filter(|&(_, r)| self.trajectory[r] != exclude).take(k).collect();
                    // Complete when the k-th is strictly nearer than every state not returned
                    // (those are at least `farthest` away), so no tie at the edge is cut.
                    if asked == self.rows || (others.len() == k && others[k - 1].0 < farthest) {
                        return others.into_iter().map(|(_, r)| r).collect();
                    }
                    asked = (asked * 2).min(self.rows);
                }
            }
        }
    }
}

/// A state in the index's standardised space (`v * inv_std + shift`, dimension by dimension).
fn standardise(row: &[f32], inv_std: &[f32], shift: &[f32]) -> Vec<f32> {
    row.iter().zip(inv_std).zip(shift).map(|((v, s), b)| v * s + b).collect()
}

/// Rows per block of the scan: one AVX2 register of f32.
const LANES: usize = 8;

/// Exact k nearest by computing every distance. Written by hand because the k-d tree visits
/// almost every leaf in these dimensions (SPEC 8.3's states have 11 or more) and no maintained
/// crate scans with a per-query exclusion (the target's own trajectory). The states are stored
/// block by block (`LANES` rows x every dimension), so the compiler computes `LANES` distances at
/// once; each distance is still the sum over dimensions in order, as a scalar loop would add it,
/// so the result does not depend on the instruction set.
struct Scan {
    blocks: Vec<[f32; LANES]>,
    dim: usize,
    rows: usize,
}

impl Scan {
    fn new(points: &[f32], dim: usize) -> Scan {
        let rows = points.len() / dim;
        let mut blocks = vec![[0f32; LANES]; rows.div_ceil(LANES) * dim];
        for (r, row) in points.chunks_exact(dim).enumerate() {
            for (j, &v) in row.iter().enumerate() {
                blocks[(r / LANES) * dim + j][r % LANES] = v;
            }
        }
        Scan { blocks, dim, rows }
    }

    fn nearest(&self, query: &[f32], trajectory: &[u64], exclude: u64, k: usize) -> Vec<usize> {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked just above).
            return unsafe { self.nearest_avx2(query, trajectory, exclude, k) };
        }
        self.nearest_portable(query, trajectory, exclude, k)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn nearest_avx2(&self, query: &[f32], trajectory: &[u64], exclude: u64, k: usize) -> Vec<usize> {
        self.nearest_portable(query, trajectory, exclude, k)
    }

    /// The `k` rows outside `exclude` of the smallest distance, ties to the lower row, nearest first.
    #[inline(always)]
    fn nearest_portable(&self, query: &[f32], trajectory: &[u64], exclude: u64, k: usize) -> Vec<usize> {
        // k > 0: `search_standardised` answers k = 0 itself.
        let mut best: Vec<(f32, usize)> = Vec::with_capacity(k + 1);
        let mut worst = f32::INFINITY;
        for (b, block) in self.blocks.chunks_exact(self.dim).enumerate() {
            let mut d = [0f32; LANES];
            for (lanes, &q) in block.iter().zip(query) {
                for l in 0..LANES {
                    let diff = lanes[l] - q;
                    d[l] += diff * diff;
                }
            }
            if best.len() == k && d.iter().all(|&v| v >= worst) {
                continue;
            }
            for (l, &dist) in d.iter().enumerate() {
                let row = b * LANES + l;
                if row >= self.rows || trajectory[row] == exclude || (best.len() == k && dist >= worst) {
                    continue;
                }
                // After every equal distance: rows come in ascending order, so ties go to the lower row.
                let at = best.partition_point(|&(v, _)| v <= dist);
                best.insert(at, (dist, row));
                best.truncate(k);
                if best.len() == k {
                    worst = best[k - 1].0;
                }
            }
        }
        best.into_iter().map(|(_, r)| r).collect()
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

            /// (squared distance, reference row) of the `n` nearest points.
            fn nearest(&self, query: &[f32], n: usize) -> Vec<(f32, usize)> {
                let n = NonZeroUsize::new(n).expect("at least one neighbour");
                match self {
                    $(Tree::$variant(tree) => {
                        let mut p = [0f32; $width];
                        p[..query.len()].copy_from_slice(query);
                        tree.query(&p).nearest_n::<SquaredEuclidean<f32>>(n).execute().into_iter().map(|r| (r.distance, r.item as usize)).collect()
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

    /// Brute force: rows of other trajectories by distance in the index's standardised space
    /// (each state standardised as the index does it, so that equal states tie exactly), ties by row.
    fn brute(index: &NeighbourIndex, obs: &[f32], traj: &[u64], od: usize, q: &[f32], exclude: u64, k: usize) -> Vec<usize> {
        let standardise = |row: &[f32]| standardise(row, &index.inv_std, &index.shift);
        let sq = standardise(q);
        let mut rows: Vec<(f32, usize)> = (0..traj.len())
            .filter(|&r| traj[r] != exclude)
            .map(|r| (standardise(&obs[r * od..(r + 1) * od]).iter().zip(&sq).fold(0f32, |acc, (a, b)| acc + (a - b) * (a - b)), r))
            .collect();
        rows.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        rows.into_iter().take(k).map(|(_, r)| r).collect()
    }

    #[test]
    fn neighbours_are_the_nearest_states_of_other_trajectories() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        for od in [3usize, 11] {
            // Continuous states, then states on a coarse grid (many exact ties, as in data with
            // repeated states): every search gives brute force's rows, ties to the lower row.
            for grid in [None, Some(2.0f32)] {
                let rows = 3000;
                let obs: Vec<f32> = (0..rows * od)
                    .map(|i| {
                        let v = rng.random_range(-1.0f32..1.0) * (1 + i % od) as f32;
                        grid.map_or(v, |g| (v * g).round() / g)
                    })
                    .collect();
                let act: Vec<f32> = (0..rows).map(|r| r as f32).collect();
                // Trajectories of 50 consecutive rows.
                let traj: Vec<u64> = (0..rows).map(|r| (r / 50) as u64).collect();
                let (mean, std) = crate::train::nn::moments(&obs, od);
                for search in [None, Some(SearchKind::Tree), Some(SearchKind::Scan)] {
                    let index = NeighbourIndex::new_using(obs.clone(), act.clone(), traj.clone(), (od, 1), &mean, &std, search).unwrap();
                    for target in [0usize, 777, 2999] {
                        let q = &obs[target * od..(target + 1) * od];
                        let found = index.nearest_other(q, traj[target], 20);
                        assert_eq!(found.len(), 20);
                        assert!(found.iter().all(|&r| traj[r] != traj[target]));
                        let expected = brute(&index, &obs, &traj, od, q, traj[target], 20);
                        assert_eq!(found, expected, "od {od}, grid {grid:?}, {}, target {target}", index.search_name());
                        assert_eq!(index.action(found[0]), &[found[0] as f32]);
                    }
                }
            }
        }
    }

    #[test]
    fn a_sample_of_one_trajectory_has_no_neighbours_for_it() {
        let index = NeighbourIndex::new(vec![0.0, 1.0, 2.0], vec![0.0; 3], vec![7, 7, 7], (1, 1), &[1.0], &[1.0]).unwrap();
        assert!(index.nearest_other(&[0.5], 7, 5).is_empty());
        assert_eq!(index.nearest_other(&[0.5], 8, 5).len(), 3);
        for search in [SearchKind::Tree, SearchKind::Scan] {
            let index = NeighbourIndex::new_using(vec![0.0, 1.0, 2.0], vec![0.0; 3], vec![7, 7, 8], (1, 1), &[1.0], &[1.0], Some(search)).unwrap();
            assert_eq!(index.nearest_other(&[0.9], 7, 5), vec![2], "{search:?}");
            assert_eq!(index.nearest_other(&[0.9], 8, 5), vec![1, 0], "{search:?}");
        }
    }
}
