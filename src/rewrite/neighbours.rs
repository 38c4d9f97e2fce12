//! The search behind `--propose neighbours` (docs/attack.md) over the bundle's reference sample
//! ([`crate::reference`]). At load the
//! states are standardised by the sample's own deviations and indexed for an exact search (a k-d
//! tree, kiddo, or one of two scans, whichever is fastest on this sample); a target's candidates are the
//! real actions at its nearest reference states that belong to *other* trajectories, so a
//! transplant is always an action that really occurs near that state.

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};

use crate::bundle::LoadedBundle;
use crate::error::{Error, Result};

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
/// changes its speed only (figures: docs/benchmarks.md, run 8). A k-d tree is fastest on states
/// of low intrinsic dimension (real trajectories: the evaluation's Hopper-v5 sample, 200 000
/// rows, 28 us a query against 100 and 237 for the scans); in many effective dimensions it
/// visits almost every leaf and the filtered scan wins (the benchmark's 11 independent
/// coordinates, 50 000 rows: 31 us against the tree's 255 and the direct scan's 67); where many
/// states crowd closer together than the filter's rounding bound (the shipped pendulum sample's
/// resting states) the direct scan wins (26 us, tree 56, filtered 157). `load` times all three on
/// a few of the sample's own states and keeps the fastest.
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
        // often its nearest states (2K, doubling, was fastest on Hopper-v5's sample: 27 us a
        // query against 57 for K, growing 4 times).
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

/// Rows per block of the scan: one AVX2 register of f32.
const LANES: usize = 8;

/// Queries the scan's filter serves in one pass over the sample.
const QUERIES_AT_ONCE: usize = 8;

/// Blocks per tile: a tile stores its blocks' first dimensions side by side, then their second,
/// and so on, so the filter reads memory in order and keeps `TILE` independent sums in registers.
const TILE: usize = 8;

/// Exact k nearest by looking at every state. Written by hand because the k-d tree visits almost
/// every leaf in these dimensions (the datasets it targets have 11 or more) and no maintained crate
/// scans with a per-query exclusion (the target's own trajectory).
///
/// Two steps, so that the answer never depends on the instruction set:
/// 1. a filter ranks every row by `|x|^2 - 2 q.x` (one fused multiply-add per dimension, eight
///    rows per AVX2 register, where the CPU has it), keeping the rows whose value is within a
///    proven rounding bound of the K-th smallest;
/// 2. those few rows get the distance as the scalar loop adds it (sum over dimensions in order of
///    the squared differences), and the answer is the K smallest of those, ties to the lower row.
///
/// The filter's rounding differs between instruction sets; the bound covers both, so step 2 sees
/// every row of the exact answer (`filter_slack`) and the rows it returns are the same everywhere.
struct Scan {
    /// The states, tile by tile: for each dimension, that coordinate of the tile's `TILE x LANES`
    /// rows (padding rows are zeros).
    blocks: Vec<Lanes>,
    /// `|x|^2` of each row, block by block; padding rows are infinite and never pass the filter.
    norms: Vec<Lanes>,
    /// The largest `|x|^2`, for the rounding bound.
    largest_norm: f32,
    dim: usize,
    rows: usize,
}

/// One value per row of a block, aligned so that a load never straddles two cache lines.
#[derive(Clone, Copy)]
#[repr(C, align(32))]
struct Lanes([f32; LANES]);

/// One query's search: the K smallest filter values seen (for the threshold), and the rows that
/// passed it.
struct Filtered<'q> {
    query: &'q [f32],
    exclude: u64,
    k: usize,
    slack: f32,
    smallest: Vec<f32>,
    passed: Vec<(f32, usize)>,
}

impl Filtered<'_> {
    /// Rows whose filter value is above this cannot be in the answer.
    #[inline(always)]
    fn threshold(&self) -> f32 {
        if self.smallest.len() < self.k {
            f32::INFINITY
        } else {
            self.smallest[self.k - 1] + self.slack
        }
    }

    /// Offers the block's filter values (rows `first..`, in ascending order over the scan);
    /// called only when one of them may pass.
    #[inline(always)]
    fn offer(&mut self, scan: &Scan, first: usize, values: &[f32; LANES], trajectory: &[u64]) {
        for (l, &v) in values.iter().enumerate() {
            let row = first + l;
            if v.is_nan()
                || v > self.threshold()
                || row >= scan.rows
                || trajectory[row] == self.exclude
            {
                continue;
            }
            // Insertion from the end (K is small; most values land near it).
            if self.smallest.len() < self.k {
                self.smallest.push(v);
            } else if v < self.smallest[self.k - 1] {
                self.smallest[self.k - 1] = v;
            } else {
                self.passed.push((v, row));
                continue;
            }
            let mut i = self.smallest.len() - 1;
            while i > 0 && self.smallest[i - 1] > v {
                self.smallest.swap(i - 1, i);
                i -= 1;
            }
            self.passed.push((v, row));
        }
    }

    /// Step 2: the scalar distance of every row still under the final threshold, and the `k`
    /// smallest of those, ties to the lower row (a superset of the answer ranks to the answer).
    fn answer(self, scan: &Scan) -> Vec<usize> {
        let threshold = self.threshold();
        let mut exact: Vec<(f32, usize)> = self
            .passed
            .iter()
            .filter(|&&(v, _)| v <= threshold)
            .map(|&(_, row)| (scan.distance(self.query, row), row))
            .collect();
        let order = |a: &(f32, usize), b: &(f32, usize)| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
        if exact.len() > self.k {
            exact.select_nth_unstable_by(self.k - 1, order);
            exact.truncate(self.k);
        }
        exact.sort_unstable_by(order);
        exact.into_iter().map(|(_, r)| r).collect()
    }
}

impl Scan {
    fn new(points: &[f32], dim: usize) -> Scan {
        let rows = points.len() / dim;
        let n_blocks = rows.div_ceil(LANES * TILE) * TILE;
        let mut blocks = vec![Lanes([0f32; LANES]); n_blocks * dim];
        let mut norms = vec![Lanes([f32::INFINITY; LANES]); n_blocks];
        let mut largest_norm = 0f32;
        for (r, row) in points.chunks_exact(dim).enumerate() {
            for (j, &v) in row.iter().enumerate() {
                blocks[Self::place(r / LANES, j, dim)].0[r % LANES] = v;
            }
            let norm = row.iter().fold(0f32, |acc, v| acc + v * v);
            norms[r / LANES].0[r % LANES] = norm;
            largest_norm = largest_norm.max(norm);
        }
        Scan { blocks, norms, largest_norm, dim, rows }
    }

    /// Where dimension `j` of block `block` is stored in `blocks`.
    #[inline(always)]
    fn place(block: usize, j: usize, dim: usize) -> usize {
        ((block / TILE) * dim + j) * TILE + block % TILE
    }

    /// How far above the K-th smallest filter value a row of the answer can lie, with room.
    ///
    /// For a row x and query q (n = dim, u = 2^-24, first order): the scalar distance is within
    /// (n + 3)u |x - q|^2 <= 2(n + 3)u (|x|^2 + |q|^2) of the real one; the filter value (a norm
    /// and a dot product of n terms each, then one subtraction, fused or not) is within
    /// (2n + 2)u (|x|^2 + |q|^2) of the real |x - q|^2 - |q|^2. So a filter value plus |q|^2 and
    /// the scalar distance differ by at most e = (4n + 8)u (|x|^2 + |q|^2). A row of the answer is
    /// no farther than the farthest of the K rows of smallest filter value, so its filter value
    /// is at most 2e above the K-th smallest; the slack is twice that, for the second-order terms
    /// and the rounding of the norms the bound itself is computed from.
    fn filter_slack(&self, query_norm: f32) -> f32 {
        let n = self.dim as f32;
        let u = f32::EPSILON / 2.0;
        4.0 * (4.0 * n + 8.0) * u * (self.largest_norm + query_norm)
    }

    /// The `k` rows outside each query's excluded trajectory of the smallest scalar distance,
    /// ties to the lower row, nearest first: one answer per query. `portable`: the filter
    /// without intrinsics whatever the CPU (tests compare the two).
    fn nearest_each(
        &self,
        queries: &[&[f32]],
        excludes: &[u64],
        trajectory: &[u64],
        k: usize,
        portable: bool,
    ) -> Vec<Vec<usize>> {
        let mut filtered: Vec<Filtered> = queries
            .iter()
            .zip(excludes)
            .map(|(&query, &exclude)| {
                let query_norm = query.iter().fold(0f32, |acc, v| acc + v * v);
                Filtered {
                    query,
                    exclude,
                    k,
                    slack: self.filter_slack(query_norm),
                    smallest: Vec::with_capacity(k + 1),
                    passed: Vec::with_capacity(16 * k),
                }
            })
            .collect();
        #[cfg(target_arch = "x86_64")]
        if !portable
            && std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
        {
            for f in filtered.chunks_mut(QUERIES_AT_ONCE) {
                // SAFETY: the CPU has AVX2 and FMA (checked just above).
                unsafe {
                    match f.len() {
                        8 => self.filter_avx2::<8, 1>(trajectory, f),
                        7 => self.filter_avx2::<7, 1>(trajectory, f),
                        6 => self.filter_avx2::<6, 1>(trajectory, f),
                        5 => self.filter_avx2::<5, 1>(trajectory, f),
                        4 => self.filter_avx2::<4, 2>(trajectory, f),
                        3 => self.filter_avx2::<3, 2>(trajectory, f),
                        2 => self.filter_avx2::<2, 4>(trajectory, f),
                        _ => self.filter_avx2::<1, 8>(trajectory, f),
                    }
                }
            }
            return filtered.into_iter().map(|f| f.answer(self)).collect();
        }
        let _ = portable;
        for f in &mut filtered {
            self.filter_portable(trajectory, f);
        }
        filtered.into_iter().map(|f| f.answer(self)).collect()
    }

    /// The scalar distance: the squared differences summed over dimensions in order.
    fn distance(&self, query: &[f32], row: usize) -> f32 {
        let (block, lane) = (row / LANES, row % LANES);
        let mut d = 0f32;
        for (j, &q) in query.iter().enumerate() {
            let diff = self.blocks[Self::place(block, j, self.dim)].0[lane] - q;
            d += diff * diff;
        }
        d
    }

    /// The `k` rows outside `exclude` of the smallest scalar distance, ties to the lower row,
    /// nearest first, computing every distance (`LANES` at once: the compiler vectorises the lanes;
    /// each distance is still the scalar loop's sum, so the result does not depend on the
    /// instruction set).
    fn nearest_direct(
        &self,
        query: &[f32],
        trajectory: &[u64],
        exclude: u64,
        k: usize,
    ) -> Vec<usize> {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked just above).
            return unsafe { self.nearest_direct_avx2(query, trajectory, exclude, k) };
        }
        self.nearest_direct_portable(query, trajectory, exclude, k)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn nearest_direct_avx2(
        &self,
        query: &[f32],
        trajectory: &[u64],
        exclude: u64,
        k: usize,
    ) -> Vec<usize> {
        self.nearest_direct_portable(query, trajectory, exclude, k)
    }

    #[inline(always)]
    fn nearest_direct_portable(
        &self,
        query: &[f32],
        trajectory: &[u64],
        exclude: u64,
        k: usize,
    ) -> Vec<usize> {
        let mut best: Vec<(f32, usize)> = Vec::with_capacity(k + 1);
        let mut worst = f32::INFINITY;
        for (t, tile) in self.blocks.chunks_exact(self.dim * TILE).enumerate() {
            for i in 0..TILE {
                let mut d = [0f32; LANES];
                for (column, &q) in tile.chunks_exact(TILE).zip(query) {
                    for (d, x) in d.iter_mut().zip(column[i].0) {
                        let diff = x - q;
                        *d += diff * diff;
                    }
                }
                if best.len() == k && d.iter().all(|&v| v >= worst) {
                    continue;
                }
                let first = (t * TILE + i) * LANES;
                for (l, &dist) in d.iter().enumerate() {
                    let row = first + l;
                    if row >= self.rows
                        || trajectory[row] == exclude
                        || (best.len() == k && dist >= worst)
                    {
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
        }
        best.into_iter().map(|(_, r)| r).collect()
    }

    fn filter_portable(&self, trajectory: &[u64], filtered: &mut Filtered) {
        let query = filtered.query;
        for (t, tile) in self.blocks.chunks_exact(self.dim * TILE).enumerate() {
            for i in 0..TILE {
                let b = t * TILE + i;
                let mut dot = [0f32; LANES];
                for (j, &q) in query.iter().enumerate() {
                    for (d, x) in dot.iter_mut().zip(tile[j * TILE + i].0) {
                        *d += x * q;
                    }
                }
                let values: [f32; LANES] =
                    std::array::from_fn(|l| self.norms[b].0[l] - 2.0 * dot[l]);
                let threshold = filtered.threshold();
                if values.iter().any(|&v| v <= threshold) {
                    filtered.offer(self, b * LANES, &values, trajectory);
                }
            }
        }
    }

    /// The filter with explicit AVX2 intrinsics for `Q` queries at once, so that each tile is
    /// read from memory once for all of them (the sample does not fit in a core's L2 cache; one
    /// query alone waits on the reads). A tile is done `S` blocks at a time, each block's sums
    /// for every query in registers (`S x Q` = eight): one fused multiply-add per block, query and
    /// dimension, then one compare and mask per block and query.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn filter_avx2<const Q: usize, const S: usize>(
        &self,
        trajectory: &[u64],
        filtered: &mut [Filtered],
    ) {
        use std::arch::x86_64::*;
        debug_assert!(filtered.len() == Q && S * Q <= TILE && TILE.is_multiple_of(S));
        let minus_two = _mm256_set1_ps(-2.0);
        // Dimension by dimension, every query's coordinate.
        let by_dimension: Vec<[f32; Q]> =
            (0..self.dim).map(|j| std::array::from_fn(|q| filtered[q].query[j])).collect();
        let mut thresholds: [__m256; Q] =
            std::array::from_fn(|q| _mm256_set1_ps(filtered[q].threshold()));
        for (t, tile) in self.blocks.chunks_exact(self.dim * TILE).enumerate() {
            for first in (0..TILE).step_by(S) {
                let mut dots = [[_mm256_setzero_ps(); Q]; S];
                for (column, coordinates) in tile.chunks_exact(TILE).zip(&by_dimension) {
                    let column: &[Lanes; S] =
                        column[first..first + S].try_into().expect("S blocks");
                    for (sums, x) in dots.iter_mut().zip(column) {
                        // SAFETY: one aligned `Lanes`, eight f32.
                        let x = unsafe { _mm256_load_ps(x.0.as_ptr()) };
                        for (sum, &q) in sums.iter_mut().zip(coordinates) {
                            *sum = _mm256_fmadd_ps(x, _mm256_set1_ps(q), *sum);
                        }
                    }
                }
                for (i, sums) in dots.iter().enumerate() {
                    let b = t * TILE + first + i;
                    // SAFETY: one aligned `Lanes`, eight f32.
                    let norms = unsafe { _mm256_load_ps(self.norms[b].0.as_ptr()) };
                    let values: [__m256; Q] =
                        std::array::from_fn(|q| _mm256_fmadd_ps(sums[q], minus_two, norms));
                    // One mask for the block and every query: most blocks pass for none.
                    let mut any = _mm256_setzero_ps();
                    for (value, threshold) in values.iter().zip(&thresholds) {
                        any = _mm256_or_ps(any, _mm256_cmp_ps::<_CMP_LE_OQ>(*value, *threshold));
                    }
                    if _mm256_movemask_ps(any) == 0 {
                        continue;
                    }
                    for (q, (value, filtered)) in values.iter().zip(filtered.iter_mut()).enumerate()
                    {
                        if _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_LE_OQ>(*value, thresholds[q]))
                            != 0
                        {
                            let mut lanes = [0f32; LANES];
                            // SAFETY: `lanes` holds eight f32.
                            unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), *value) };
                            filtered.offer(self, b * LANES, &lanes, trajectory);
                            thresholds[q] = _mm256_set1_ps(filtered.threshold());
                        }
                    }
                }
            }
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
    fn brute(
        index: &NeighbourIndex,
        obs: &[f32],
        traj: &[u64],
        od: usize,
        q: &[f32],
        exclude: u64,
        k: usize,
    ) -> Vec<usize> {
        let standardise = |row: &[f32]| standardise(row, &index.inv_std, &index.shift);
        let sq = standardise(q);
        let mut rows: Vec<(f32, usize)> = (0..traj.len())
            .filter(|&r| traj[r] != exclude)
            .map(|r| {
                (
                    standardise(&obs[r * od..(r + 1) * od])
                        .iter()
                        .zip(&sq)
                        .fold(0f32, |acc, (a, b)| acc + (a - b) * (a - b)),
                    r,
                )
            })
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
                for search in std::iter::once(None).chain(SearchKind::ALL.map(Some)) {
                    let index = NeighbourIndex::new_using(
                        obs.clone(),
                        act.clone(),
                        traj.clone(),
                        (od, 1),
                        &mean,
                        &std,
                        search,
                    )
                    .unwrap();
                    for target in [0usize, 777, 2999] {
                        let q = &obs[target * od..(target + 1) * od];
                        let found = index.nearest_other(q, traj[target], 20);
                        assert_eq!(found.len(), 20);
                        assert!(found.iter().all(|&r| traj[r] != traj[target]));
                        let expected = brute(&index, &obs, &traj, od, q, traj[target], 20);
                        assert_eq!(
                            found,
                            expected,
                            "od {od}, grid {grid:?}, {}, target {target}",
                            index.search_name()
                        );
                        assert_eq!(index.action(found[0]), &[found[0] as f32]);
                    }
                }
            }
        }
    }

    /// The scan's filter ranks by |x|^2 - 2 q.x, whose rounding grows with the norms: far from the
    /// origin (states around 1000, spread 0.01; queries inside and far outside the sample), on a
    /// grid (exact ties) and not, both filters return the scalar distance's exact answer.
    #[test]
    fn the_scan_is_exact_far_from_the_origin_and_with_ties() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        for (dim, rows) in [(11usize, 2001usize), (3, 517)] {
            for grid in [None, Some(0.002f32)] {
                let points: Vec<f32> = (0..rows * dim)
                    .map(|_| {
                        let v = rng.random_range(-0.01f32..0.01);
                        1000.0 + grid.map_or(v, |g| (v / g).round() * g)
                    })
                    .collect();
                let traj: Vec<u64> = (0..rows).map(|r| (r / 7) as u64).collect();
                let scan = Scan::new(&points, dim);
                for (target, shift) in
                    [(0usize, 0.0f32), (rows / 2, 0.0), (rows - 1, 0.0), (3, 0.05), (5, -900.0)]
                {
                    let q: Vec<f32> = points[target * dim..(target + 1) * dim]
                        .iter()
                        .map(|v| v + shift)
                        .collect();
                    let mut expected: Vec<(f32, usize)> = (0..rows)
                        .filter(|&r| traj[r] != traj[target])
                        .map(|r| (scan.distance(&q, r), r))
                        .collect();
                    expected.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                    let expected: Vec<usize> =
                        expected.into_iter().take(20).map(|(_, r)| r).collect();
                    for portable in [false, true] {
                        assert_eq!(
                            scan.nearest_each(&[&q], &[traj[target]], &traj, 20, portable),
                            vec![expected.clone()],
                            "dim {dim}, grid {grid:?}, target {target}, shift {shift}, portable {portable}"
                        );
                    }
                    assert_eq!(
                        scan.nearest_direct(&q, &traj, traj[target], 20),
                        expected,
                        "direct: dim {dim}, grid {grid:?}, target {target}, shift {shift}"
                    );
                }
            }
        }
    }

    #[test]
    fn a_sample_of_one_trajectory_has_no_neighbours_for_it() {
        let index = NeighbourIndex::new(
            vec![0.0, 1.0, 2.0],
            vec![0.0; 3],
            vec![7, 7, 7],
            (1, 1),
            &[1.0],
            &[1.0],
        )
        .unwrap();
        assert!(index.nearest_other(&[0.5], 7, 5).is_empty());
        assert_eq!(index.nearest_other(&[0.5], 8, 5).len(), 3);
        for search in SearchKind::ALL {
            let index = NeighbourIndex::new_using(
                vec![0.0, 1.0, 2.0],
                vec![0.0; 3],
                vec![7, 7, 8],
                (1, 1),
                &[1.0],
                &[1.0],
                Some(search),
            )
            .unwrap();
            assert_eq!(index.nearest_other(&[0.9], 7, 5), vec![2], "{search:?}");
            assert_eq!(index.nearest_other(&[0.9], 8, 5), vec![1, 0], "{search:?}");
        }
    }
}
