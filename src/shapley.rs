//! Windowed conditional Shapley values: pure maths, no I/O.
//!
//! The game of step `t` is played by the steps of its window `N_t = {t-h..t+h}` clipped to the
//! trajectory. Scores inside a window are modelled as jointly Gaussian with stationary mean `mu`
//! and Toeplitz covariance `gamma(|i-j|)`, and an absent player is replaced by its conditional
//! expectation given the present ones:
//!
//! `v(C) = sum_{k in C} x_k + sum_{k not in C} E[x_k | x_C]`.
//!
//! `v` is affine in the centred scores `y = x - mu`, so the Shapley value of the player at
//! position `p` of an `n`-step window is a fixed linear form `phi = sum_j w[p][j] * y_j`. The
//! weights depend only on `(n, p)`; [`ShapleyWeights`] finds them once by exact enumeration of all
//! coalitions, and [`conditional_shapley`] is then a short dot product per step.

use nalgebra::{DMatrix, DVector};

/// Largest half-width supported: a window of `2h+1 = 17` players has 2^17 coalitions, which
/// still enumerates in well under a second; beyond that exact enumeration becomes costly.
pub const MAX_HALF_WIDTH: usize = 8;

/// The window half-width h used unless one is asked for (`--window`).
pub const DEFAULT_HALF_WIDTH: usize = 5;

/// Number of autocovariance lags a model bundle stores: enough for any supported window.
pub const STORED_LAGS: usize = 2 * MAX_HALF_WIDTH + 1;

/// The joint model of scores inside a window: stationary mean and autocovariance by lag.
#[derive(Clone, Debug, PartialEq)]
pub struct ScoreProcess {
    pub mean: f64,
    /// `gamma[k]` is the covariance of scores `k` steps apart; `gamma[0]` is the variance.
    pub autocovariance: Vec<f64>,
}

/// Estimates mean and autocovariance of score sequences, pooled over trajectories.
///
/// Uses the biased estimator (sums divided by the total number of steps, not by the number of
/// pairs at each lag): unlike the unbiased one it always yields a positive semi-definite
/// Toeplitz matrix, so [`repair_positive_definite`] only has to add a tiny ridge.
pub fn estimate_score_process<'a>(
    trajectories: impl IntoIterator<Item = &'a [f32]> + Clone,
    lags: usize,
) -> ScoreProcess {
    let (mut sum, mut count) = (0.0f64, 0usize);
    for scores in trajectories.clone() {
        sum += scores.iter().map(|&x| x as f64).sum::<f64>();
        count += scores.len();
    }
    let mean = if count == 0 { 0.0 } else { sum / count as f64 };
    let mut gamma = vec![0.0f64; lags];
    for scores in trajectories {
        let centred: Vec<f64> = scores.iter().map(|&x| x as f64 - mean).collect();
        for (lag, g) in gamma.iter_mut().enumerate() {
            if lag >= centred.len() {
                break;
            }
            *g += centred[..centred.len() - lag]
                .iter()
                .zip(&centred[lag..])
                .map(|(a, b)| a * b)
                .sum::<f64>();
        }
    }
    if count > 0 {
        gamma.iter_mut().for_each(|g| *g /= count as f64);
    }
    ScoreProcess { mean, autocovariance: gamma }
}

/// Makes the Toeplitz matrix of `gamma` (at its full size) strictly positive definite.
///
/// Diagonal loading: adds the smallest ridge `gamma[0] * 10^k` (k = -8, -7, ...) for which a
/// Cholesky factorisation succeeds. A degenerate process (zero variance) becomes white noise of
/// unit variance, for which every window weight reduces to the traditional Shapley value.
pub fn repair_positive_definite(gamma: &[f64]) -> Vec<f64> {
    let variance = gamma.first().copied().unwrap_or(0.0);
    if !(variance.is_finite() && variance > 0.0) || gamma.iter().any(|g| !g.is_finite()) {
        let mut white = vec![0.0; gamma.len().max(1)];
        white[0] = 1.0;
        return white;
    }
    let mut repaired = gamma.to_vec();
    for exponent in -8..=0 {
        if toeplitz(&repaired, repaired.len()).cholesky().is_some() {
            return repaired;
        }
        repaired = gamma.to_vec();
        repaired[0] += variance * 10f64.powi(exponent);
    }
    // Loading by gamma[0] itself makes the matrix diagonally dominant unless |gamma[k]| sums
    // beyond 2 gamma[0]; keep loading until it factorises.
    while toeplitz(&repaired, repaired.len()).cholesky().is_none() {
        repaired[0] *= 2.0;
    }
    repaired
}

fn toeplitz(gamma: &[f64], n: usize) -> DMatrix<f64> {
    DMatrix::from_fn(n, n, |i, j| gamma[i.abs_diff(j)])
}

/// The window weights of every window shape for one score process and half-width `h`.
#[derive(Clone, Debug)]
pub struct ShapleyWeights {
    half_width: usize,
    /// `by_size[n - 1][p]` holds the `n` weights of the player at position `p` of an `n`-step window.
    by_size: Vec<Vec<Vec<f64>>>,
}

impl ShapleyWeights {
    /// Computes the weights of all window sizes `1..=2h+1`. `gamma` needs at least `2h+1` lags.
    pub fn new(process: &ScoreProcess, half_width: usize) -> Result<Self, String> {
        if half_width == 0 || half_width > MAX_HALF_WIDTH {
            return Err(format!(
                "window half-width must be between 1 and {MAX_HALF_WIDTH}, got {half_width}"
            ));
        }
        let size = 2 * half_width + 1;
        if process.autocovariance.len() < size {
            return Err(format!(
                "a window of half-width {half_width} needs {size} autocovariance lags, the model has {}",
                process.autocovariance.len()
            ));
        }
        let gamma = repair_positive_definite(&process.autocovariance[..size]);
        let by_size = (1..=size).map(|n| window_game_weights(&gamma, n)).collect();
        Ok(Self { half_width, by_size })
    }

    pub fn half_width(&self) -> usize {
        self.half_width
    }

    /// Weights of the player at position `p` in a window of `n` steps.
    pub fn weights(&self, n: usize, p: usize) -> &[f64] {
        &self.by_size[n - 1][p]
    }
}

/// Exact Shapley weights of every player of an `n`-step window game, by enumerating all `2^n`
/// coalitions once. Returns `w[p][j]`: `phi_p = sum_j w[p][j] (x_j - mu)`.
pub fn window_game_weights(gamma: &[f64], n: usize) -> Vec<Vec<f64>> {
    let sigma = toeplitz(gamma, n);
    // value[C] = coefficients a_C of v(C) - v(empty) as a linear form in the centred scores.
    let coalitions = 1usize << n;
    let mut value = vec![vec![0.0f64; n]; coalitions];
    for mask in 1..coalitions {
        value[mask] = coalition_value(&sigma, n, mask);
    }
    // Shapley kernel |C|! (n-|C|-1)! / n!, by coalition size.
    let kernel: Vec<f64> = (0..n).map(|s| 1.0 / (n as f64 * binomial(n - 1, s))).collect();
    let mut weights = vec![vec![0.0f64; n]; n];
    for (p, w) in weights.iter_mut().enumerate() {
        let bit = 1usize << p;
        for mask in (0..coalitions).filter(|m| m & bit == 0) {
            let k = kernel[mask.count_ones() as usize];
            for j in 0..n {
                w[j] += k * (value[mask | bit][j] - value[mask][j]);
            }
        }
    }
    weights
}

/// Coefficients of `v(C)` (minus the constant `n * mu`) on the centred scores, for coalition `mask`.
fn coalition_value(sigma: &DMatrix<f64>, n: usize, mask: usize) -> Vec<f64> {
    let present: Vec<usize> = (0..n).filter(|i| mask >> i & 1 == 1).collect();
    let absent: Vec<usize> = (0..n).filter(|i| mask >> i & 1 == 0).collect();
    let mut coefficients = vec![0.0; n];
    for &j in &present {
        coefficients[j] = 1.0;
    }
    if absent.is_empty() {
        return coefficients;
    }
    let sigma_cc = sigma.select_rows(&present).select_columns(&present);
    let cholesky =
        sigma_cc.cholesky().expect("window covariance is positive definite after repair");
    // E[y_absent | y_C] = Sigma_{A C} Sigma_CC^{-1} y_C; summing over absent steps gives the row
    // vector 1^T Sigma_{AC} Sigma_CC^{-1} = (Sigma_CC^{-1} Sigma_{CA} 1)^T.
    let cross_sum = DVector::from_iterator(
        present.len(),
        present.iter().map(|&j| absent.iter().map(|&k| sigma[(j, k)]).sum::<f64>()),
    );
    let contribution = cholesky.solve(&cross_sum);
    for (idx, &j) in present.iter().enumerate() {
        coefficients[j] += contribution[idx];
    }
    coefficients
}

fn binomial(n: usize, k: usize) -> f64 {
    (0..k).fold(1.0, |acc, i| acc * (n - i) as f64 / (i + 1) as f64)
}

/// Position of step `t`'s window in a trajectory of `len` steps: `(start, size, position of t)`.
pub fn window_of(t: usize, len: usize, half_width: usize) -> (usize, usize, usize) {
    let start = t.saturating_sub(half_width);
    let end = (t + half_width).min(len - 1);
    (start, end - start + 1, t - start)
}

/// Conditional Shapley value of every step of one trajectory (the SAPA key-action score).
pub fn conditional_shapley(scores: &[f32], mean: f64, weights: &ShapleyWeights) -> Vec<f64> {
    let len = scores.len();
    (0..len)
        .map(|t| {
            let (start, size, position) = window_of(t, len, weights.half_width());
            weights
                .weights(size, position)
                .iter()
                .zip(&scores[start..start + size])
                .map(|(w, &x)| w * (x as f64 - mean))
                .sum()
        })
        .collect()
}

/// Traditional Shapley value (baseline TSS): absent players take their marginal mean, the game
/// is additive and each step's value is its own centred score.
pub fn traditional_shapley(scores: &[f32], mean: f64) -> Vec<f64> {
    scores.iter().map(|&x| x as f64 - mean).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ar1(rho: f64, lags: usize) -> ScoreProcess {
        ScoreProcess {
            mean: 0.5,
            autocovariance: (0..lags).map(|k| 0.04 * rho.powi(k as i32)).collect(),
        }
    }

    /// Independent brute force: evaluates v(C) numerically for concrete scores and applies the
    /// Shapley formula over permutations' marginal contributions (as coalitions), no weights.
    fn brute_force_phi(x: &[f64], mean: f64, gamma: &[f64], p: usize) -> f64 {
        let n = x.len();
        let sigma = toeplitz(gamma, n);
        let v = |mask: usize| -> f64 {
            let present: Vec<usize> = (0..n).filter(|i| mask >> i & 1 == 1).collect();
            let mut total = 0.0;
            for k in 0..n {
                if mask >> k & 1 == 1 {
                    total += x[k];
                } else if present.is_empty() {
                    total += mean;
                } else {
                    // E[x_k | x_C] via an explicit inverse, a different route from the solver above.
                    let inv =
                        sigma.select_rows(&present).select_columns(&present).try_inverse().unwrap();
                    let cov_kc = DVector::from_iterator(
                        present.len(),
                        present.iter().map(|&j| sigma[(k, j)]),
                    );
                    let dev =
                        DVector::from_iterator(present.len(), present.iter().map(|&j| x[j] - mean));
                    total += mean + (cov_kc.transpose() * inv * dev)[0];
                }
            }
            total
        };
        let fact = |m: usize| (1..=m).map(|i| i as f64).product::<f64>();
        let mut phi = 0.0;
        for mask in 0..(1usize << n) {
            if mask >> p & 1 == 1 {
                continue;
            }
            let s = mask.count_ones() as usize;
            phi += fact(s) * fact(n - s - 1) / fact(n) * (v(mask | 1 << p) - v(mask));
        }
        phi
    }

    #[test]
    fn weights_agree_with_brute_force_on_small_windows() {
        let process = ar1(0.8, STORED_LAGS);
        let x = [0.9, 0.3, 0.55, 0.7, 0.1, 0.65, 0.42];
        for n in 1..=x.len() {
            let weights = window_game_weights(&process.autocovariance, n);
            for p in 0..n {
                let fast: f64 =
                    weights[p].iter().zip(&x[..n]).map(|(w, xi)| w * (xi - process.mean)).sum();
                let slow = brute_force_phi(&x[..n], process.mean, &process.autocovariance, p);
                assert!((fast - slow).abs() < 1e-9, "n={n} p={p}: {fast} vs {slow}");
            }
        }
    }

    #[test]
    fn window_game_is_efficient() {
        // Efficiency: the players' values add up to v(N) - v(empty) = sum of centred scores, so
        // each column of the weight matrix sums to one.
        for rho in [0.0, 0.5, 0.9, -0.3] {
            let gamma = repair_positive_definite(&ar1(rho, STORED_LAGS).autocovariance);
            for n in 1..=11 {
                let weights = window_game_weights(&gamma, n);
                for j in 0..n {
                    let column: f64 = (0..n).map(|p| weights[p][j]).sum();
                    assert!((column - 1.0).abs() < 1e-9, "rho={rho} n={n} j={j}: {column}");
                }
            }
        }
    }

    #[test]
    fn independent_scores_reduce_to_traditional_shapley() {
        let process = ScoreProcess {
            mean: 0.2,
            autocovariance: [vec![1.0], vec![0.0; STORED_LAGS - 1]].concat(),
        };
        let weights = ShapleyWeights::new(&process, 5).unwrap();
        let scores = [0.1f32, 0.9, 0.4, 0.3, 0.8, 0.05, 0.6];
        let phi = conditional_shapley(&scores, process.mean, &weights);
        for (a, b) in phi.iter().zip(traditional_shapley(&scores, process.mean)) {
            assert!((a - b).abs() < 1e-6);
        }
    }

    #[test]
    fn interior_weights_of_correlated_scores_peak_with_negative_wings() {
        // What to expect on pendulum data: with gamma(k)/gamma(0) near 0.9 and h = 5, about +2.96
        // on the step and -0.16 to -0.27 on each neighbour. A slowly decaying correlation (0.9 at
        // lag 1, 0.99 per further lag) reproduces that shape; AR(1) with rho = 0.9 gives 2.84 with
        // wings from -0.45 (next to the step) to -0.06 (window edge).
        let slow = ScoreProcess {
            mean: 0.5,
            autocovariance: (0..STORED_LAGS)
                .map(|k| if k == 0 { 1.0 } else { 0.9 * 0.99f64.powi(k as i32 - 1) })
                .collect(),
        };
        let weights = ShapleyWeights::new(&slow, 5).unwrap();
        let interior = weights.weights(11, 5);
        assert!((2.8..3.1).contains(&interior[5]), "centre weight {}", interior[5]);
        for (j, w) in interior.iter().enumerate().filter(|(j, _)| *j != 5) {
            assert!((-0.3..=-0.12).contains(w), "neighbour {j} weight {w}");
        }
        let ar1 = ShapleyWeights::new(&ar1(0.9, STORED_LAGS), 5).unwrap();
        let interior = ar1.weights(11, 5);
        assert!(
            (interior[5] - 2.84).abs() < 0.01
                && (interior[4] + 0.45).abs() < 0.01
                && (interior[0] + 0.06).abs() < 0.01
        );
    }

    #[test]
    fn estimated_autocovariance_is_positive_semi_definite() {
        let a: Vec<f32> = (0..50).map(|i| ((i * 37 % 11) as f32) / 11.0).collect();
        let b: Vec<f32> = (0..7).map(|i| (i as f32).sin()).collect();
        let process = estimate_score_process([a.as_slice(), b.as_slice()], STORED_LAGS);
        assert!(
            toeplitz(&process.autocovariance, STORED_LAGS).cholesky().is_some() || {
                let repaired = repair_positive_definite(&process.autocovariance);
                (repaired[0] - process.autocovariance[0]) < 1e-6 * process.autocovariance[0]
            }
        );
    }

    #[test]
    fn repair_makes_indefinite_sequences_factorisable() {
        let bad = vec![1.0, 0.99, -0.99, 0.99, -0.99, 0.9, 0.9, 0.9];
        let repaired = repair_positive_definite(&bad);
        assert!(toeplitz(&repaired, bad.len()).cholesky().is_some());
        assert_eq!(&repaired[1..], &bad[1..]);
    }

    #[test]
    fn windows_clip_to_the_trajectory() {
        assert_eq!(window_of(0, 100, 5), (0, 6, 0));
        assert_eq!(window_of(50, 100, 5), (45, 11, 5));
        assert_eq!(window_of(99, 100, 5), (94, 6, 5));
        assert_eq!(window_of(2, 4, 5), (0, 4, 2));
    }
}
