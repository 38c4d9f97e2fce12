//! The search behind `--propose neighbours` (docs/attack.md) over the bundle's reference sample
//! ([`crate::reference`]). At load the
//! states are standardised by the sample's own deviations and indexed for an exact search (a k-d
//! tree, kiddo, or one of two scans, whichever is fastest on this sample); a target's candidates are the
//! real actions at its nearest reference states that belong to *other* trajectories, so a
//! transplant is always an action that really occurs near that state.

use crate::bundle::LoadedBundle;
use crate::error::{Error, Result};

mod scan;
mod tree;

use scan::Scan;
use tree::Tree;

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

/// Three exact searches; all give the same rows (ties to the lower row), so which one a run uses
/// changes its speed only. A k-d tree is fastest on states of low intrinsic dimension (real
/// trajectories); in many effective dimensions it visits almost every leaf and the filtered scan
/// wins; where many states crowd closer together than the filter's rounding bound (resting
/// states) the direct scan wins (figures: docs/benchmarks.md, runs 7 and 8). `load` times
/// all three on a few of the sample's own states and keeps the fastest.
enum Search {
    Tree(Tree),
    /// The scan, filtered (`Scan::nearest_each`) or not (`Scan::nearest_direct`).
    Scan {
        scan: Scan,
        filtered: bool,
    },
}

/// A search asked for by name (`NeighbourIndex::load_using`), for benchmarks and tests.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SearchKind {
    Tree,
    /// Every distance, in order (`Scan::nearest_direct`).
    DirectScan,
    /// A fused-multiply-add filter first, distances for the few rows that pass.
    FilteredScan,
}

impl SearchKind {
    pub const ALL: [SearchKind; 3] =
        [SearchKind::Tree, SearchKind::DirectScan, SearchKind::FilteredScan];
}

impl std::fmt::Debug for NeighbourIndex {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NeighbourIndex")
            .field("rows", &self.rows)
            .field("act_dim", &self.act_dim)
            .finish_non_exhaustive()
    }
}

impl NeighbourIndex {
    /// Reads the bundle's `reference.parquet` and builds the index with the faster search.
    pub fn load(bundle: &LoadedBundle) -> Result<Self> {
        Self::load_using(bundle, None)
    }

    /// As [`load`](Self::load), with the given search (`None`: the faster one).
    pub fn load_using(bundle: &LoadedBundle, search: Option<SearchKind>) -> Result<Self> {
        let sample = crate::reference::ReferenceSample::load(bundle, "--propose neighbours")?;
        Self::new_using(
            sample.obs,
            sample.act,
            sample.trajectory,
            (sample.obs_dim, sample.act_dim),
            &sample.mean,
            &sample.std,
            search,
        )
    }

    /// An index over the given sample (row-major states and actions, a trajectory id per row),
    /// searched in the state space standardised by `mean` and `std`.
    pub fn new(
        obs: Vec<f32>,
        act: Vec<f32>,
        trajectory: Vec<u64>,
        dims: (usize, usize),
        mean: &[f32],
        std: &[f32],
    ) -> Result<Self> {
        Self::new_using(obs, act, trajectory, dims, mean, std, None)
    }

    /// As [`new`](Self::new), with the given search (`None`: the faster one).
    #[allow(clippy::too_many_arguments)]
    pub fn new_using(
        obs: Vec<f32>,
        act: Vec<f32>,
        trajectory: Vec<u64>,
        dims: (usize, usize),
        mean: &[f32],
        std: &[f32],
        search: Option<SearchKind>,
    ) -> Result<Self> {
        let (od, ad) = dims;
        let rows = trajectory.len();
        if rows == 0 || obs.len() != rows * od || act.len() != rows * ad {
            return Err(Error::Usage(format!(
                "the reference sample needs rows of {od} state and {ad} action values (has {rows} rows)"
            )));
        }
        let inv_std: Vec<f32> = std.iter().map(|s| 1.0 / s.max(1e-6)).collect();
        let shift: Vec<f32> = mean.iter().zip(&inv_std).map(|(m, s)| -m * s).collect();
        let standardised: Vec<f32> =
            obs.chunks_exact(od).flat_map(|row| standardise(row, &inv_std, &shift)).collect();
        let built = match search {
            Some(SearchKind::DirectScan) => {
                Search::Scan { scan: Scan::new(&standardised, od), filtered: false }
            }
            Some(SearchKind::FilteredScan) => {
                Search::Scan { scan: Scan::new(&standardised, od), filtered: true }
            }
            _ => Search::Tree(Tree::build(&standardised, od)?),
        };
        let mut index =
            NeighbourIndex { act, trajectory, act_dim: ad, shift, inv_std, search: built, rows };
        if search.is_none() {
            index.keep_the_faster_search(&standardised, od);
        }
        Ok(index)
    }

    /// Times the three searches on up to 64 of the sample's own states (each outside its own
    /// trajectory, K = 20) and keeps the fastest. Timing decides speed only, never a result.
    fn keep_the_faster_search(&mut self, standardised: &[f32], od: usize) {
        let n = 64.min(self.rows);
        let probes: Vec<usize> = (0..n).map(|i| i * self.rows / n).collect();
        let queries: Vec<Vec<f32>> =
            probes.iter().map(|&r| standardised[r * od..(r + 1) * od].to_vec()).collect();
        let excludes: Vec<u64> = probes.iter().map(|&r| self.trajectory[r]).collect();
        let time = |index: &NeighbourIndex| {
            let start = std::time::Instant::now();
            std::hint::black_box(index.search_standardised(&queries, &excludes, 20));
            start.elapsed()
        };
        let tree_time = time(self);
        let tree = std::mem::replace(
            &mut self.search,
            Search::Scan { scan: Scan::new(standardised, od), filtered: false },
        );
        let direct_time = time(self);
        if let Search::Scan { filtered, .. } = &mut self.search {
            *filtered = true;
        }
        let filtered_time = time(self);
        tracing::debug!(
            rows = self.rows,
            ?tree_time,
            ?direct_time,
            ?filtered_time,
            "neighbour search: {} probes each",
            probes.len()
        );
        if tree_time < direct_time.min(filtered_time) {
            self.search = tree;
        } else if let Search::Scan { filtered, .. } = &mut self.search {
            *filtered = filtered_time < direct_time;
        }
    }

    /// Which search this index uses ("k-d tree", "direct scan" or "filtered scan").
    pub fn search_name(&self) -> &'static str {
        match self.search {
            Search::Tree(_) => "k-d tree",
            Search::Scan { filtered: false, .. } => "direct scan",
            Search::Scan { filtered: true, .. } => "filtered scan",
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
        self.nearest_other_each(&[(obs, exclude)], k).pop().expect("one answer per query")
    }

    /// [`nearest_other`](Self::nearest_other) for each (state, excluded trajectory): the same
    /// answers, faster together (the scan reads the sample once for several queries).
    pub fn nearest_other_each(&self, queries: &[(&[f32], u64)], k: usize) -> Vec<Vec<usize>> {
        let standardised: Vec<Vec<f32>> =
            queries.iter().map(|(obs, _)| standardise(obs, &self.inv_std, &self.shift)).collect();
        let excludes: Vec<u64> = queries.iter().map(|&(_, e)| e).collect();
        self.search_standardised(&standardised, &excludes, k)
    }

    fn search_standardised(
        &self,
        queries: &[Vec<f32>],
        excludes: &[u64],
        k: usize,
    ) -> Vec<Vec<usize>> {
        if k == 0 {
            return vec![Vec::new(); queries.len()];
        }
        match &self.search {
            Search::Scan { scan, filtered: true } => {
                let queries: Vec<&[f32]> = queries.iter().map(Vec::as_slice).collect();
                scan.nearest_each(&queries, excludes, &self.trajectory, k, false)
            }
            Search::Scan { scan, filtered: false } => queries
                .iter()
                .zip(excludes)
                .map(|(q, &e)| scan.nearest_direct(q, &self.trajectory, e, k))
                .collect(),
            Search::Tree(tree) => queries
                .iter()
                .zip(excludes)
                .map(|(q, &e)| self.tree_nearest(tree, q, e, k))
                .collect(),
        }
    }

    fn tree_nearest(&self, tree: &Tree, query: &[f32], exclude: u64, k: usize) -> Vec<usize> {
        // The query widens until it holds the answer: a trajectory's own neighbouring steps are
        // often its nearest states (starting at 2K and doubling was the fastest schedule measured,
        // docs/benchmarks.md).
        let mut asked = (2 * k).min(self.rows);
        loop {
            let mut found = tree.nearest(query, asked);
            found.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            let farthest = found.last().map_or(f32::INFINITY, |f| f.0);
            let others: Vec<(f32, usize)> =
                found.into_iter().filter(|&(_, r)| self.trajectory[r] != exclude).take(k).collect();
            // Complete when the k-th is strictly nearer than every state not returned (those
            // are at least `farthest` away), so no tie at the edge is cut.
            if asked == self.rows || (others.len() == k && others[k - 1].0 < farthest) {
                return others.into_iter().map(|(_, r)| r).collect();
            }
            asked = (asked * 2).min(self.rows);
        }
    }
}

/// A state in the index's standardised space (`v * inv_std + shift`, dimension by dimension).
fn standardise(row: &[f32], inv_std: &[f32], shift: &[f32]) -> Vec<f32> {
    row.iter().zip(inv_std).zip(shift).map(|((v, s), b)| v * s + b).collect()
}

#[cfg(test)]
mod tests;
