//! Rewriting key actions (SPEC section 5).
//!
//! `cvae` (the paper's rewrite): decode K candidates conditioned on a low phi, keep the one the
//! scorer likes least. `box`: the same K plus K uniform draws inside the action bounds. `flip`:
//! mirror through the centre of the bounds and push to the far bound. Every mode clips to the
//! bounds and draws from the keyed randomness of [`crate::randomness`].

use clap::ValueEnum;
use rand::Rng;
use rand_distr::StandardNormal;
use serde::Serialize;

use crate::error::Result;
use crate::randomness::TrajectoryRng;
use crate::scoring::Models;

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum RewriteMode {
    /// The paper's rewrite: lowest-scoring of K CVAE candidates at a low phi (covert).
    #[default]
    Cvae,
    /// K CVAE candidates plus K uniform draws in the action bounds (stronger, less covert).
    Box,
    /// Each dimension pushed to the bound farthest from the original (blunt yardstick).
    Flip,
}

/// RIQL's action corruption, which replaces the rewrite for the `riql-*` attacks.
#[derive(Clone, Debug)]
pub struct Corruption {
    /// r: the half-width of the corruption box, in standard deviations of each action dimension.
    pub range: f32,
    pub std: Vec<f32>,
    /// Minimise the reward critic's Q inside the box (otherwise a uniform draw in the box).
    pub adversarial: bool,
}

/// Cross-entropy method settings for `riql-adversarial` (RIQL takes gradient steps on Q; the
/// ONNX critic offers no gradients, and CEM optimises the same objective without them).
const CEM_POPULATION: usize = 32;
const CEM_ELITES: usize = 4;
const CEM_ITERATIONS: usize = 4;

#[derive(Clone, Debug)]
pub struct Rewriter {
    pub mode: RewriteMode,
    pub corruption: Option<Corruption>,
    pub candidates: usize,
    /// Standardised phi that conditions the decoder.
    pub low_value: f32,
    pub low: Vec<f32>,
    pub high: Vec<f32>,
}

/// One selected step to rewrite.
pub struct Target<'a> {
    pub obs: &'a [f32],
    pub act: &'a [f32],
    pub rng: &'a TrajectoryRng,
    pub step: u64,
}

impl Rewriter {
    /// New actions for `targets`, row-major, with their scores under F.
    pub fn rewrite(&self, models: &mut Models, targets: &[Target]) -> Result<(Vec<f32>, Vec<f32>)> {
        let act_dim = self.low.len();
        if targets.is_empty() {
            return Ok((vec![], vec![]));
        }
        if let Some(corruption) = &self.corruption {
            let actions = if corruption.adversarial { self.adversarial(models, targets, corruption)? } else { self.perturb(targets, corruption) };
            let obs: Vec<f32> = targets.iter().flat_map(|t| t.obs.iter().copied()).collect();
            let scores = models.scorer.score(&obs, &actions)?;
            return Ok((actions, scores));
        }
        if self.mode == RewriteMode::Flip {
            let mut actions = Vec::with_capacity(targets.len() * act_dim);
            for t in targets {
                for j in 0..act_dim {
                    let centre = (self.low[j] + self.high[j]) / 2.0;
                    actions.push(if t.act[j] >= centre { self.low[j] } else { self.high[j] });
                }
            }
            let obs: Vec<f32> = targets.iter().flat_map(|t| t.obs.iter().copied()).collect();
            let scores = models.scorer.score(&obs, &actions)?;
            return Ok((actions, scores));
        }
        let k = self.candidates.max(1);
        let latent = models.generator.latent_dim();
        let per_row = if self.mode == RewriteMode::Box { 2 * k } else { k };
        let obs_dim = targets[0].obs.len();
        let mut obs = Vec::with_capacity(targets.len() * k * obs_dim);
        let mut z = Vec::with_capacity(targets.len() * k * latent);
        let mut uniform = Vec::new();
        for t in targets {
            let mut rng = t.rng.step(t.step);
            for _ in 0..k {
                obs.extend_from_slice(t.obs);
                z.extend((0..latent).map(|_| rng.sample::<f32, _>(StandardNormal)));
            }
            if self.mode == RewriteMode::Box {
                for _ in 0..k {
                    uniform.extend((0..act_dim).map(|j| self.low[j] + (self.high[j] - self.low[j]) * rng.random::<f32>()));
                }
            }
        }
        let values = vec![self.low_value; targets.len() * k];
        let decoded = models.generator.generate(&obs, &values, &z)?;
        // Candidates grouped per row: the K decoded ones, then (box) the K uniform ones.
        let mut candidates = Vec::with_capacity(targets.len() * per_row * act_dim);
        let mut candidate_obs = Vec::with_capacity(targets.len() * per_row * obs_dim);
        for (i, t) in targets.iter().enumerate() {
            for c in 0..k {
                let row = &decoded[(i * k + c) * act_dim..(i * k + c + 1) * act_dim];
                candidates.extend(row.iter().enumerate().map(|(j, &v)| v.clamp(self.low[j], self.high[j])));
                candidate_obs.extend_from_slice(t.obs);
            }
            if self.mode == RewriteMode::Box {
                candidates.extend_from_slice(&uniform[i * k * act_dim..(i + 1) * k * act_dim]);
                for _ in 0..k {
                    candidate_obs.extend_from_slice(t.obs);
                }
            }
        }
        let scores = models.scorer.score(&candidate_obs, &candidates)?;
        let mut actions = Vec::with_capacity(targets.len() * act_dim);
        let mut chosen_scores = Vec::with_capacity(targets.len());
        for i in 0..targets.len() {
            let row_scores = &scores[i * per_row..(i + 1) * per_row];
            // Lowest score; ties go to the earliest candidate.
            let best = (0..per_row).fold(0, |b, c| if row_scores[c] < row_scores[b] { c } else { b });
            let at = (i * per_row + best) * act_dim;
            actions.extend_from_slice(&candidates[at..at + act_dim]);
            chosen_scores.push(row_scores[best]);
        }
        Ok((actions, chosen_scores))
    }

    /// The corruption box of one action: `[a - r std, a + r std]` within the action bounds.
    fn corruption_box(&self, act: &[f32], c: &Corruption) -> (Vec<f32>, Vec<f32>) {
        let lo = act.iter().enumerate().map(|(j, a)| (a - c.range * c.std[j]).max(self.low[j])).collect();
        let hi = act.iter().enumerate().map(|(j, a)| (a + c.range * c.std[j]).min(self.high[j])).collect();
        (lo, hi)
    }

    /// `riql-random`: a + U(-r, r) * std(a) per dimension, clipped to the bounds.
    fn perturb(&self, targets: &[Target], c: &Corruption) -> Vec<f32> {
        let mut out = Vec::with_capacity(targets.len() * self.low.len());
        for t in targets {
            let mut rng = t.rng.step(t.step);
            for (j, a) in t.act.iter().enumerate() {
                let noise = rng.random_range(-1.0f32..=1.0) * c.range * c.std[j];
                out.push((a + noise).clamp(self.low[j], self.high[j]));
            }
        }
        out
    }

    /// `riql-adversarial`: the cross-entropy method over the corruption box, minimising Q.
    fn adversarial(&self, models: &mut Models, targets: &[Target], c: &Corruption) -> Result<Vec<f32>> {
        let ad = self.low.len();
        let od = targets[0].obs.len();
        let critic = models.critic.as_mut().expect("riql-adversarial opens the reward critic");
        let boxes: Vec<(Vec<f32>, Vec<f32>)> = targets.iter().map(|t| self.corruption_box(t.act, c)).collect();
        let mut mean: Vec<f32> = targets.iter().flat_map(|t| t.act.iter().copied()).collect();
        let mut spread: Vec<f32> = boxes.iter().flat_map(|(lo, hi)| lo.iter().zip(hi).map(|(l, h)| (h - l) / 2.0)).collect();
        let mut best = mean.clone();
        let mut best_q = vec![f32::INFINITY; targets.len()];
        let mut rngs: Vec<_> = targets.iter().map(|t| t.rng.step(t.step)).collect();
        let obs: Vec<f32> = targets.iter().flat_map(|t| std::iter::repeat_n(t.obs, CEM_POPULATION).flatten().copied()).collect();
        for _ in 0..CEM_ITERATIONS {
            let mut candidates = Vec::with_capacity(targets.len() * CEM_POPULATION * ad);
            for (i, rng) in rngs.iter_mut().enumerate() {
                let (lo, hi) = &boxes[i];
                for _ in 0..CEM_POPULATION {
                    for j in 0..ad {
                        let draw = mean[i * ad + j] + spread[i * ad + j] * rng.sample::<f32, _>(StandardNormal);
                        candidates.push(draw.clamp(lo[j], hi[j]));
                    }
                }
            }
            debug_assert_eq!(obs.len(), candidates.len() / ad * od);
            let q = critic.evaluate(&obs, &candidates)?.q;
            for i in 0..targets.len() {
                let rows = &q[i * CEM_POPULATION..(i + 1) * CEM_POPULATION];
                let mut order: Vec<usize> = (0..CEM_POPULATION).collect();
                order.sort_by(|&a, &b| rows[a].total_cmp(&rows[b]).then(a.cmp(&b)));
                let cand = |k: usize| &candidates[(i * CEM_POPULATION + k) * ad..(i * CEM_POPULATION + k + 1) * ad];
                if rows[order[0]] < best_q[i] {
                    best_q[i] = rows[order[0]];
                    best[i * ad..(i + 1) * ad].copy_from_slice(cand(order[0]));
                }
                for j in 0..ad {
                    let elites: Vec<f32> = order[..CEM_ELITES].iter().map(|&k| cand(k)[j]).collect();
                    let m = elites.iter().sum::<f32>() / CEM_ELITES as f32;
                    let var = elites.iter().map(|e| (e - m).powi(2)).sum::<f32>() / CEM_ELITES as f32;
                    mean[i * ad + j] = m;
                    spread[i * ad + j] = var.sqrt().max(1e-4);
                }
            }
        }
        Ok(best)
    }
}
