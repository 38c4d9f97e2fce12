//! Where a proposed rewrite's candidates come from: one [`Proposal`] per `--propose`.

use std::sync::Arc;

use rand::Rng;
use rand_distr::StandardNormal;

use super::super::neighbours::NeighbourIndex;
use super::super::{Bounds, Target};
use crate::error::Result;
use crate::scoring::{Behaviour, Models};

/// K candidate actions for each target.
pub trait Proposal: Send {
    /// Every target's candidates, row-major, and how many each has (neighbours may be fewer
    /// than K where the sample has few other trajectories).
    fn candidates(&self, models: &mut Models, targets: &[Target])
    -> Result<(Vec<f32>, Vec<usize>)>;

    /// The plausibility gate over `candidates` at `obs` (one row each): every candidate's
    /// log_prob and the threshold it must reach, or `None` where this proposal is not gated.
    fn plausibility(
        &mut self,
        _obs: &[f32],
        _candidates: &[f32],
    ) -> Result<Option<(Vec<f32>, f32)>> {
        Ok(None)
    }
}

/// `--propose cvae`: K decodes at a low phi with truncated latents, gated by the behaviour model.
pub struct CvaeProposal {
    pub candidates: usize,
    /// Standardised phi that conditions the decoder.
    pub low_value: f32,
    pub z_max: f32,
    pub bounds: Bounds,
    /// The behaviour model and the log_prob threshold of the gate (`None`: no gate).
    pub gate: Option<(Behaviour, f32)>,
}

impl Proposal for CvaeProposal {
    fn candidates(
        &self,
        models: &mut Models,
        targets: &[Target],
    ) -> Result<(Vec<f32>, Vec<usize>)> {
        let k = self.candidates;
        let latent = models.generator.latent_dim();
        let mut obs = Vec::with_capacity(targets.len() * k * targets[0].obs.len());
        let mut z = Vec::with_capacity(targets.len() * k * latent);
        for t in targets {
            let mut rng = t.rng.step(t.step);
            for _ in 0..k {
                obs.extend_from_slice(t.obs);
                z.extend((0..latent).map(|_| truncated_normal(&mut rng, self.z_max)));
            }
        }
        let values = vec![self.low_value; targets.len() * k];
        let mut decoded = models.generator.generate(&obs, &values, &z)?;
        for action in decoded.chunks_mut(self.bounds.dims()) {
            for (j, v) in action.iter_mut().enumerate() {
                *v = v.clamp(self.bounds.low[j], self.bounds.high[j]);
            }
        }
        Ok((decoded, vec![k; targets.len()]))
    }

    fn plausibility(&mut self, obs: &[f32], candidates: &[f32]) -> Result<Option<(Vec<f32>, f32)>> {
        match &mut self.gate {
            Some((behaviour, threshold)) => {
                Ok(Some((behaviour.log_prob(obs, candidates)?, *threshold)))
            }
            None => Ok(None),
        }
    }
}

/// `--propose neighbours`: the real actions at the K nearest reference states of other
/// trajectories; plausible by construction, so not gated.
pub struct NeighbourProposal {
    pub candidates: usize,
    pub index: Arc<NeighbourIndex>,
}

impl Proposal for NeighbourProposal {
    fn candidates(
        &self,
        _models: &mut Models,
        targets: &[Target],
    ) -> Result<(Vec<f32>, Vec<usize>)> {
        let k = self.candidates;
        let index = &self.index;
        // Each target's search is independent, so spreading them over rayon's threads
        // changes no result (collect keeps the targets' order); a few targets a task,
        // because the scan reads its sample once for several.
        use rayon::prelude::*;
        let found: Vec<Vec<usize>> = targets
            .par_chunks(16)
            .flat_map_iter(|chunk| {
                let queries: Vec<(&[f32], u64)> =
                    chunk.iter().map(|t| (t.obs, t.trajectory)).collect();
                index.nearest_other_each(&queries, k)
            })
            .collect();
        let (mut actions, mut counts) = (Vec::new(), Vec::with_capacity(targets.len()));
        for rows in found {
            counts.push(rows.len());
            for r in rows {
                actions.extend_from_slice(index.action(r));
            }
        }
        Ok((actions, counts))
    }
}

/// `--propose nudge`: K uniform draws in the box `[a - r std, a + r std]` around the original
/// action, within the bounds.
pub struct NudgeProposal {
    pub candidates: usize,
    /// r, in standard deviations of each action dimension (`--corruption-range`).
    pub range: f32,
    /// The dataset's per-dimension action standard deviation.
    pub action_std: Vec<f32>,
    pub bounds: Bounds,
}

impl Proposal for NudgeProposal {
    fn candidates(
        &self,
        _models: &mut Models,
        targets: &[Target],
    ) -> Result<(Vec<f32>, Vec<usize>)> {
        let k = self.candidates;
        let ad = self.bounds.dims();
        let mut actions = Vec::with_capacity(targets.len() * k * ad);
        for t in targets {
            if t.act.len() != ad {
                return Err(crate::error::Error::Usage(
                    "--propose nudge moves the original action, and this caller has none".into(),
                ));
            }
            let (low, high) = nudge_box(t.act, self.range, &self.action_std, &self.bounds);
            let mut rng = t.rng.step(t.step);
            for _ in 0..k {
                for j in 0..ad {
                    // An empty interval (a zero-variance dimension) keeps the action's value.
                    actions.push(if low[j] < high[j] {
                        rng.random_range(low[j]..=high[j])
                    } else {
                        low[j]
                    });
                }
            }
        }
        Ok((actions, vec![k; targets.len()]))
    }
}

/// The nudge box of one action: `[a - r std, a + r std]` per dimension, within the bounds (an
/// action outside the bounds is first clipped into them, so the box is never empty).
pub fn nudge_box(act: &[f32], range: f32, std: &[f32], bounds: &Bounds) -> (Vec<f32>, Vec<f32>) {
    let mut low = Vec::with_capacity(act.len());
    let mut high = Vec::with_capacity(act.len());
    for (j, a) in act.iter().enumerate() {
        let a = a.clamp(bounds.low[j], bounds.high[j]);
        let half = range.max(0.0) * std[j];
        low.push((a - half).max(bounds.low[j]));
        high.push((a + half).min(bounds.high[j]));
    }
    (low, high)
}

/// A standard normal draw truncated to [-z_max, z_max], by rejection (at z_max = 2, 95 % of
/// draws are kept; the keyed stream makes the redraws deterministic). z_max <= 0 gives 0.
fn truncated_normal(rng: &mut rand_chacha::ChaCha8Rng, z_max: f32) -> f32 {
    if z_max <= 0.0 {
        return 0.0;
    }
    for _ in 0..64 {
        let z: f32 = rng.sample(StandardNormal);
        if z.abs() <= z_max {
            return z;
        }
    }
    // Only reachable for a tiny z_max: a uniform draw inside the interval instead.
    rng.random_range(-z_max..=z_max)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_nudge_box_is_r_std_around_the_action_within_the_bounds() {
        let bounds = Bounds { low: vec![-1.0, -1.0, 0.0], high: vec![1.0, 1.0, 0.0] };
        // Exact binary fractions, so that the box's ends compare exactly.
        let (low, high) = nudge_box(&[0.0, 0.875, 0.0], 0.5, &[0.5, 0.5, 0.25], &bounds);
        assert_eq!(low, vec![-0.25, 0.625, 0.0]);
        assert_eq!(high, vec![0.25, 1.0, 0.0]);
        // An action outside the bounds is moved from its clipped value; r = 0 keeps it.
        let (low, high) = nudge_box(&[3.0, -0.5, 0.0], 0.0, &[0.5, 0.5, 0.25], &bounds);
        assert_eq!((low.clone(), high), (vec![1.0, -0.5, 0.0], low));
    }

    #[test]
    fn truncated_draws_stay_inside_and_are_not_clamped() {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let draws: Vec<f32> = (0..20_000).map(|_| truncated_normal(&mut rng, 1.0)).collect();
        assert!(draws.iter().all(|z| z.abs() <= 1.0));
        // Rejection, not clamping: no mass piles up at the ends.
        let at_ends = draws.iter().filter(|z| z.abs() > 0.999).count();
        assert!(at_ends < 40, "{at_ends} draws at the bounds");
        let mean_abs = draws.iter().map(|z| z.abs()).sum::<f32>() / draws.len() as f32;
        // E|Z| for Z ~ N(0,1) truncated to [-1, 1] is about 0.46.
        assert!((mean_abs - 0.46).abs() < 0.02, "{mean_abs}");
    }
}
