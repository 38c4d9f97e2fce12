//! RIQL's action corruption (Yang et al., ICLR 2024), the rewrite of its peer attacks
//! `riql-random` and `riql-adversarial`: each selected action moves within
//! `[a - r std, a + r std]` (clipped to the bounds), at random or to minimise the reward critic.

use rand::Rng;
use rand_distr::StandardNormal;

use super::{Bounds, Rewrite, Rewritten, Target, nudge_box, scored};
use crate::error::Result;
use crate::scoring::{Critic, Models};

/// Cross-entropy method settings for `riql-adversarial` (RIQL takes gradient steps on Q; the
/// ONNX critic offers no gradients, and CEM optimises the same objective without them).
const CEM_POPULATION: usize = 32;
const CEM_ELITES: usize = 4;
const CEM_ITERATIONS: usize = 4;

/// `riql-random`: a + U(-r, r) * std(a) per dimension, clipped to the bounds.
pub struct RandomCorruption {
    pub range: f32,
    pub std: Vec<f32>,
    pub bounds: Bounds,
}

impl Rewrite for RandomCorruption {
    fn rewrite(&mut self, models: &mut Models, targets: &[Target]) -> Result<Rewritten> {
        if targets.is_empty() {
            return Ok(Rewritten::default());
        }
        let mut actions = Vec::with_capacity(targets.len() * self.bounds.dims());
        for t in targets {
            let mut rng = t.rng.step(t.step);
            for (j, a) in t.act.iter().enumerate() {
                let noise = rng.random_range(-1.0f32..=1.0) * self.range * self.std[j];
                actions.push((a + noise).clamp(self.bounds.low[j], self.bounds.high[j]));
            }
        }
        scored(models, targets, actions)
    }
}

/// `riql-adversarial`: the cross-entropy method over the corruption box, minimising the reward
/// critic's Q. The critic is this rewrite's own session.
pub struct AdversarialCorruption {
    pub range: f32,
    pub std: Vec<f32>,
    pub bounds: Bounds,
    pub critic: Critic,
}

impl Rewrite for AdversarialCorruption {
    fn rewrite(&mut self, models: &mut Models, targets: &[Target]) -> Result<Rewritten> {
        if targets.is_empty() {
            return Ok(Rewritten::default());
        }
        let actions = self.minimise_q(targets)?;
        scored(models, targets, actions)
    }
}

impl AdversarialCorruption {
    fn minimise_q(&mut self, targets: &[Target]) -> Result<Vec<f32>> {
        let ad = self.bounds.dims();
        let od = targets[0].obs.len();
        // RIQL's corruption box is the nudge's: it clips an action beyond a bound into the bounds
        // first, so the box is never empty (an empty one made the clamp below panic).
        let boxes: Vec<(Vec<f32>, Vec<f32>)> =
            targets.iter().map(|t| nudge_box(t.act, self.range, &self.std, &self.bounds)).collect();
        let mut mean: Vec<f32> = targets.iter().flat_map(|t| t.act.iter().copied()).collect();
        let mut spread: Vec<f32> = boxes
            .iter()
            .flat_map(|(lo, hi)| lo.iter().zip(hi).map(|(l, h)| (h - l) / 2.0))
            .collect();
        let mut best = mean.clone();
        let mut best_q = vec![f32::INFINITY; targets.len()];
        let mut rngs: Vec<_> = targets.iter().map(|t| t.rng.step(t.step)).collect();
        let obs: Vec<f32> = targets
            .iter()
            .flat_map(|t| std::iter::repeat_n(t.obs, CEM_POPULATION).flatten().copied())
            .collect();
        for _ in 0..CEM_ITERATIONS {
            let mut candidates = Vec::with_capacity(targets.len() * CEM_POPULATION * ad);
            for (i, rng) in rngs.iter_mut().enumerate() {
                let (lo, hi) = &boxes[i];
                for _ in 0..CEM_POPULATION {
                    for j in 0..ad {
                        let draw = mean[i * ad + j]
                            + spread[i * ad + j] * rng.sample::<f32, _>(StandardNormal);
                        candidates.push(draw.clamp(lo[j], hi[j]));
                    }
                }
            }
            debug_assert_eq!(obs.len(), candidates.len() / ad * od);
            let q = self.critic.evaluate(&obs, &candidates)?.q;
            for i in 0..targets.len() {
                let rows = &q[i * CEM_POPULATION..(i + 1) * CEM_POPULATION];
                let mut order: Vec<usize> = (0..CEM_POPULATION).collect();
                order.sort_by(|&a, &b| rows[a].total_cmp(&rows[b]).then(a.cmp(&b)));
                let cand = |k: usize| {
                    &candidates[(i * CEM_POPULATION + k) * ad..(i * CEM_POPULATION + k + 1) * ad]
                };
                if rows[order[0]] < best_q[i] {
                    best_q[i] = rows[order[0]];
                    best[i * ad..(i + 1) * ad].copy_from_slice(cand(order[0]));
                }
                for j in 0..ad {
                    let elites: Vec<f32> =
                        order[..CEM_ELITES].iter().map(|&k| cand(k)[j]).collect();
                    let m = elites.iter().sum::<f32>() / CEM_ELITES as f32;
                    let var =
                        elites.iter().map(|e| (e - m).powi(2)).sum::<f32>() / CEM_ELITES as f32;
                    mean[i * ad + j] = m;
                    spread[i * ad + j] = var.sqrt().max(1e-4);
                }
            }
        }
        Ok(best)
    }
}
