//! The `jerk` defender: a rewritten action often breaks the smoothness of its neighbours in time.

use crate::io::dataset::Dataset;
use crate::train::nn::moments;

/// `sum_j (|a_t - a_{t-1}| + |a_t - a_{t+1}|) / std_j` per row; a trajectory's first and last
/// steps count their one neighbour twice; NaN for one-step trajectories (no neighbour at all).
pub fn scores(data: &Dataset) -> Vec<f32> {
    let ad = data.act_dim;
    let (_, std) = moments(&data.act, ad);
    let a = |i: usize| &data.act[i * ad..(i + 1) * ad];
    let gap = |i: usize, k: usize| -> f32 {
        a(i).iter().zip(a(k)).zip(&std).map(|((x, y), s)| (x - y).abs() / s.max(1e-6)).sum()
    };
    let mut out = vec![f32::NAN; data.rows()];
    for &(start, len) in &data.trajectories {
        if len < 2 {
            continue;
        }
        for i in start..start + len {
            out[i] = match (i > start, i + 1 < start + len) {
                (true, true) => gap(i, i - 1) + gap(i, i + 1),
                (true, false) => 2.0 * gap(i, i - 1),
                _ => 2.0 * gap(i, i + 1),
            };
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_spike_scores_highest_and_lone_steps_are_not_scored() {
        let data = Dataset {
            obs_dim: 1,
            act_dim: 1,
            obs: vec![0.0; 6],
            act: vec![0.0, 0.0, 5.0, 0.0, 0.0, 1.0],
            trajectories: vec![(0, 5), (5, 1)],
            ..Default::default()
        };
        let s = scores(&data);
        assert!(s[5].is_nan());
        let best = (0..5).max_by(|&i, &k| s[i].total_cmp(&s[k])).unwrap();
        assert_eq!(best, 2);
        assert_eq!(s[0], 0.0);
        assert_eq!(s[1], s[3]);
    }
}
