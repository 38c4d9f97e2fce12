//! `--selector region`: one region of the state space, every transition inside it.
//!
//! Scattered rewrites are each a different wrong action against a clean majority at similar
//! states, which is what a detector fitted on the poisoned file learns to see. The region attack
//! instead rewrites *every* transition of one region, so that inside it the poisoned behaviour is
//! the majority. The region is a ball in the state space (standardised by the reference sample's
//! deviations) around a centre chosen reward-free on the bundle's reference sample:
//!
//! 1. each reference row's *stake* is the ranked sequence's value there (the scorer's output F,
//!    or the reward-free advantage with `--score advantage`): the higher, the more the action
//!    there counts for the scorer;
//! 2. among the [`CANDIDATE_CENTRES`] rows of highest stake, the centre is the one whose nearest
//!    `round(budget * R)` reference rows (itself included) have the highest mean stake, so the
//!    region is where key actions crowd, not one outlier;
//! 3. every step of the data is ranked by minus its squared standardised distance to the centre,
//!    and the dataset scope keeps the global top `round(budget * N)`: the region is the ball
//!    around the centre that holds exactly the budget.

use super::{Selector, TrajectoryView};
use crate::error::Result;

/// Rows of highest stake tried as the region's centre.
pub const CANDIDATE_CENTRES: usize = 64;

/// The region's centre, in the data's own state units, and the scale of each dimension.
#[derive(Clone, Debug, PartialEq)]
pub struct Region {
    pub centre: Vec<f32>,
    /// 1 / std of each state dimension (the reference sample's).
    pub inverse_std: Vec<f32>,
    /// The reference rows inside the region (the centre's nearest, nearest first): where the
    /// remap rewrite fits its offset.
    pub members: Vec<usize>,
}

impl Region {
    /// Squared distance of `state` to the centre, in standard deviations.
    pub fn distance2(&self, state: &[f32]) -> f64 {
        distance2(state, &self.centre, &self.inverse_std)
    }
}

/// Squared distance of `a` to `b`, each dimension scaled by `inverse_std`, summed in f64 in
/// dimension order (so every caller gets the same number for the same states).
pub fn distance2(a: &[f32], b: &[f32], inverse_std: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .zip(inverse_std)
        .map(|((&x, &c), &s)| {
            let d = (x as f64 - c as f64) * s as f64;
            d * d
        })
        .sum()
}

/// Chooses the region on a sample of `states` (row-major, `dim` values each) with a stake per
/// row: among the [`CANDIDATE_CENTRES`] rows of highest stake, the one whose `members` nearest
/// rows have the highest mean stake (ties to the lower row, everywhere). Returns the centre's
/// row and its members, nearest first.
pub fn choose_centre(
    states: &[f32],
    dim: usize,
    inverse_std: &[f32],
    stake: &[f64],
    members: usize,
) -> (usize, Vec<usize>) {
    let rows = stake.len();
    let members = members.clamp(1, rows);
    let mut by_stake: Vec<usize> = (0..rows).collect();
    by_stake.sort_by(|&a, &b| stake[b].total_cmp(&stake[a]).then(a.cmp(&b)));
    by_stake.truncate(CANDIDATE_CENTRES);
    let state = |r: usize| &states[r * dim..(r + 1) * dim];
    let mut best: Option<(f64, usize, Vec<usize>)> = None;
    for &candidate in &by_stake {
        let mut order: Vec<(f64, usize)> =
            (0..rows).map(|r| (distance2(state(r), state(candidate), inverse_std), r)).collect();
        let nearest = |a: &(f64, usize), b: &(f64, usize)| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
        if members < rows {
            order.select_nth_unstable_by(members - 1, nearest);
            order.truncate(members);
        }
        order.sort_unstable_by(nearest);
        let mean = order.iter().map(|&(_, r)| stake[r]).sum::<f64>() / members as f64;
        // Candidates come in stake order, so a tie keeps the earlier (higher-stake, lower) one.
        if best.as_ref().is_none_or(|(m, _, _)| mean > *m) {
            best = Some((mean, candidate, order.into_iter().map(|(_, r)| r).collect()));
        }
    }
    let (_, centre, members) = best.expect("a sample has at least one row");
    (centre, members)
}

/// Ranks each step by how near its state is to the region's centre.
pub struct RegionSelector {
    pub region: std::sync::Arc<Region>,
}

impl Selector for RegionSelector {
    fn rank(&mut self, trajectory: &TrajectoryView) -> Result<Vec<f64>> {
        let dim = self.region.centre.len();
        Ok(trajectory.obs.chunks_exact(dim).map(|s| -self.region.distance2(s)).collect())
    }

    fn needs_scores(&self) -> bool {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two clusters on a line: a crowd of high stake around 10, one outlier of the highest stake
    /// at 0 among low-stake neighbours.
    fn sample() -> (Vec<f32>, Vec<f64>) {
        let mut states = vec![0.0, -0.1, 0.1, 0.2];
        let mut stake = vec![5.0, 0.0, 0.0, 0.0];
        for i in 0..6 {
            states.push(10.0 + i as f32 * 0.1);
            stake.push(2.0);
        }
        (states, stake)
    }

    #[test]
    fn the_centre_is_where_high_stakes_crowd_not_the_single_highest() {
        let (states, stake) = sample();
        let (centre, members) = choose_centre(&states, 1, &[1.0], &stake, 4);
        assert!(centre >= 4, "the crowd at 10, not the outlier at 0: {centre}");
        assert_eq!(members.len(), 4);
        assert_eq!(members[0], centre, "the centre is its own nearest");
        assert!(members.iter().all(|&r| r >= 4));
        // One member: the highest stake alone wins.
        assert_eq!(choose_centre(&states, 1, &[1.0], &stake, 1), (0, vec![0]));
        // More members than rows: all rows.
        assert_eq!(choose_centre(&states, 1, &[1.0], &stake, 99).1.len(), 10);
    }

    #[test]
    fn distances_are_scaled_per_dimension() {
        assert_eq!(distance2(&[1.0, 4.0], &[0.0, 0.0], &[1.0, 0.5]), 5.0);
        let region =
            Region { centre: vec![0.0, 0.0], inverse_std: vec![1.0, 0.1], members: vec![] };
        let mut selector = RegionSelector { region: std::sync::Arc::new(region) };
        let rng = crate::randomness::TrajectoryRng::new(
            0,
            crate::randomness::Purpose::RandomSelection,
            crate::randomness::KeyScope::Dataset,
            &crate::trajectory_key::TrajectoryKey::Int(0),
        );
        let view = TrajectoryView {
            key: &crate::trajectory_key::TrajectoryKey::Int(0),
            obs: &[0.0, 0.0, 3.0, 0.0, 0.0, 20.0],
            act: &[0.0; 3],
            scores: &[],
            len: 3,
            rng: &rng,
        };
        let rank = selector.rank(&view).unwrap();
        assert_eq!(rank.len(), 3);
        assert!(rank[0] > rank[2] && rank[2] > rank[1], "{rank:?}");
    }
}
