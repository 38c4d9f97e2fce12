//! `cvae`, the paper's rewrite: K candidates from the CVAE generator conditioned on a low phi,
//! the one the scorer likes least kept.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::{Bounds, Rewrite, Rewritten, Target};
use crate::error::Result;
use crate::scoring::Models;

pub struct CvaeRewrite {
    pub candidates: usize,
    /// Standardised phi that conditions the decoder.
    pub low_value: f32,
    pub bounds: Bounds,
}

impl Rewrite for CvaeRewrite {
    fn rewrite(&mut self, models: &mut Models, targets: &[Target]) -> Result<Rewritten> {
        if targets.is_empty() {
            return Ok(Rewritten::default());
        }
        let decoded = self.decode(models, targets, |_, _| {})?.0;
        keep_lowest(models, targets, &decoded, self.candidates)
    }
}

impl CvaeRewrite {
    /// The K decoded candidates of every target, clipped to the bounds and grouped per target.
    /// Each target's latents come first in its step's stream; `more` may then draw from the same
    /// stream (the box rewrite's uniform candidates), and what it pushes is returned beside.
    pub(super) fn decode(
        &self,
        models: &mut Models,
        targets: &[Target],
        mut more: impl FnMut(&mut ChaCha8Rng, &mut Vec<f32>),
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        let k = self.candidates;
        let latent = models.generator.latent_dim();
        let obs_dim = targets[0].obs.len();
        let mut obs = Vec::with_capacity(targets.len() * k * obs_dim);
        let mut z = Vec::with_capacity(targets.len() * k * latent);
        let mut extra = Vec::new();
        for t in targets {
            let mut rng = t.rng.step(t.step);
            for _ in 0..k {
                obs.extend_from_slice(t.obs);
                z.extend((0..latent).map(|_| rng.sample::<f32, _>(StandardNormal)));
            }
            more(&mut rng, &mut extra);
        }
        let values = vec![self.low_value; targets.len() * k];
        let mut decoded = models.generator.generate(&obs, &values, &z)?;
        for action in decoded.chunks_mut(self.bounds.dims()) {
            for (j, v) in action.iter_mut().enumerate() {
                *v = v.clamp(self.bounds.low[j], self.bounds.high[j]);
            }
        }
        Ok((decoded, extra))
    }
}

/// For each target, the lowest-scoring of its `per_row` candidates (grouped per target, row-major);
/// ties go to the earliest candidate.
pub(super) fn keep_lowest(
    models: &mut Models,
    targets: &[Target],
    candidates: &[f32],
    per_row: usize,
) -> Result<Rewritten> {
    let act_dim = candidates.len() / (targets.len() * per_row);
    let mut candidate_obs = Vec::with_capacity(targets.len() * per_row * targets[0].obs.len());
    for t in targets {
        for _ in 0..per_row {
            candidate_obs.extend_from_slice(t.obs);
        }
    }
    let scores = models.scorer.score(&candidate_obs, candidates)?;
    let mut out = Rewritten {
        actions: Vec::with_capacity(targets.len() * act_dim),
        scores: Vec::with_capacity(targets.len()),
        ..Default::default()
    };
    for i in 0..targets.len() {
        let row_scores = &scores[i * per_row..(i + 1) * per_row];
        let best = (0..per_row).fold(0, |b, c| if row_scores[c] < row_scores[b] { c } else { b });
        let at = (i * per_row + best) * act_dim;
        out.actions.extend_from_slice(&candidates[at..at + act_dim]);
        out.scores.push(row_scores[best]);
    }
    Ok(out)
}
