//! The hand-written exact scan (see [`Scan`]): a filter over the whole sample, then exact
//! distances for the few rows that pass.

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
pub(super) struct Scan {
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
    pub(super) fn new(points: &[f32], dim: usize) -> Scan {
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
    pub(super) fn nearest_each(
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
    pub(super) fn distance(&self, query: &[f32], row: usize) -> f32 {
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
    pub(super) fn nearest_direct(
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
