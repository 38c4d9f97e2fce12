//! The two small models the defenders fit: a Laplace regression (a behaviour model p(a | s) for
//! `density`, an inverse-dynamics model p(a_t | s_t, s_{t+1})) and a binary classifier (the
//! `supervised` detectors). Both are candle MLPs, seeded, trained on minibatches.
//!
//! Why Laplace: the defenders fit the *poisoned* data, a tenth or more of which may be rewritten.
//! A Gaussian fit is pulled towards the rewritten actions; the Laplace likelihood's location is
//! a conditional median, which the clean majority holds in place, and its per-row negative
//! log-likelihood is the row score. A k-nearest-neighbour density was tried first and left: its
//! queries were far too slow on 2M rows of 11-dimensional states (docs/benchmarks.md, "Design
//! figures").

use candle_core::{Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::error::{Error, Result};
use crate::onnx::Affine;
use crate::train::nn::{MlpNet, apply_affine, bce_with_logits, gather, matrix, moments};

const BATCH: usize = 256;
const SCORE_CHUNK: usize = 16384;
/// Bounds of the predicted log-scale, in standardised units: keeps a near-deterministic target
/// (inverse dynamics on a simulator) from driving the loss to minus infinity.
const LOG_SCALE: (f32, f32) = (-7.0, 3.0);

/// `targets | inputs ~ Laplace(mu(inputs), b(inputs))` per dimension, in standardised units.
pub struct LaplaceModel {
    net: MlpNet,
    input_norm: Affine,
    target_norm: Affine,
    input_dim: usize,
    target_dim: usize,
}

impl LaplaceModel {
    /// Fits on the rows `train` of row-major `inputs` and `targets`.
    #[allow(clippy::too_many_arguments)]
    pub fn fit(
        label: &str,
        inputs: &[f32],
        input_dim: usize,
        targets: &[f32],
        target_dim: usize,
        train: &[usize],
        hidden: &[usize],
        steps: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Self> {
        if train.is_empty() {
            return Err(Error::Runtime("defenders: no rows to fit a model on".into()));
        }
        let (im, is) = moments(&gather(inputs, input_dim, train), input_dim);
        let (tm, ts) = moments(&gather(targets, target_dim, train), target_dim);
        let widths: Vec<usize> =
            [input_dim].into_iter().chain(hidden.iter().copied()).chain([2 * target_dim]).collect();
        let model = LaplaceModel {
            net: MlpNet::new(&widths, rng)?,
            input_norm: Affine::standardise(&im, &is),
            target_norm: Affine::standardise(&tm, &ts),
            input_dim,
            target_dim,
        };
        let mut optimiser = AdamW::new(
            model.net.vars(),
            ParamsAdamW { lr: 1e-3, weight_decay: 0.0, ..Default::default() },
        )?;
        let bar = crate::progress::stage(steps as u64, label);
        for _ in 0..steps {
            let rows: Vec<usize> =
                (0..BATCH).map(|_| train[rng.random_range(0..train.len())]).collect();
            let nll = model
                .nll(&gather(inputs, input_dim, &rows), &gather(targets, target_dim, &rows))?;
            optimiser.backward_step(&nll.mean_all()?)?;
            bar.inc(1);
        }
        bar.finish_and_clear();
        Ok(model)
    }

    /// Per-row negative log-likelihood (up to a constant), summed over the target's dimensions.
    fn nll(&self, inputs: &[f32], targets: &[f32]) -> Result<Tensor> {
        let (z, log_b) = self.parts(inputs, targets)?;
        Ok((z + log_b)?.sum_keepdim(1)?)
    }

    /// Per dimension: the standardised deviation |y - mu| / b and log b. (Scoring by the
    /// deviation alone, a robust z-score, was measured too: no better on the example data, e.g.
    /// 0.884 against 0.890 for SAPA-selected flips at 30 %.)
    fn parts(&self, inputs: &[f32], targets: &[f32]) -> Result<(Tensor, Tensor)> {
        let x = apply_affine(&matrix(inputs, self.input_dim)?, &self.input_norm)?;
        let y = apply_affine(&matrix(targets, self.target_dim)?, &self.target_norm)?;
        let out = self.net.forward(&x)?;
        let mu = out.narrow(1, 0, self.target_dim)?;
        let log_b =
            out.narrow(1, self.target_dim, self.target_dim)?.clamp(LOG_SCALE.0, LOG_SCALE.1)?;
        Ok((((y - mu)?.abs()? * log_b.neg()?.exp()?)?, log_b))
    }

    /// The row scores: negative log-likelihood of each row's target.
    pub fn score(&self, inputs: &[f32], targets: &[f32]) -> Result<Vec<f32>> {
        let mut out = Vec::with_capacity(targets.len() / self.target_dim.max(1));
        for (x, y) in inputs
            .chunks(SCORE_CHUNK * self.input_dim)
            .zip(targets.chunks(SCORE_CHUNK * self.target_dim))
        {
            out.extend(self.nll(x, y)?.flatten_all()?.to_vec1::<f32>()?);
        }
        Ok(out)
    }
}

/// Trains a classifier on `train = (positives, negatives)` (row-major, `dim` wide) in balanced
/// minibatches and returns its logits on `test = (positives, negatives)`.
pub fn classifier_scores(
    label: &str,
    train: (&[f32], &[f32]),
    test: (&[f32], &[f32]),
    dim: usize,
    hidden: &[usize],
    steps: usize,
    rng: &mut ChaCha8Rng,
) -> Result<(Vec<f32>, Vec<f32>)> {
    let (train_pos, train_neg) = (train.0.len() / dim, train.1.len() / dim);
    if train_pos == 0 || train_neg == 0 {
        return Err(Error::Runtime("defenders: a classifier needs rows of both classes".into()));
    }
    let (m, s) = moments(&[train.0, train.1].concat(), dim);
    let norm = Affine::standardise(&m, &s);
    let widths: Vec<usize> = [dim].into_iter().chain(hidden.iter().copied()).chain([1]).collect();
    let net = MlpNet::new(&widths, rng)?;
    let logits =
        |x: &[f32]| -> Result<Tensor> { net.forward(&apply_affine(&matrix(x, dim)?, &norm)?) };
    let mut optimiser =
        AdamW::new(net.vars(), ParamsAdamW { lr: 1e-3, weight_decay: 0.0, ..Default::default() })?;
    let half = BATCH / 2;
    let labels = Tensor::from_vec(
        (0..2 * half).map(|i| if i < half { 1f32 } else { 0.0 }).collect::<Vec<_>>(),
        (2 * half, 1),
        &Device::Cpu,
    )?;
    let bar = crate::progress::stage(steps as u64, label);
    for _ in 0..steps {
        let p: Vec<usize> = (0..half).map(|_| rng.random_range(0..train_pos)).collect();
        let n: Vec<usize> = (0..half).map(|_| rng.random_range(0..train_neg)).collect();
        let x = [gather(train.0, dim, &p), gather(train.1, dim, &n)].concat();
        optimiser.backward_step(&bce_with_logits(&logits(&x)?, &labels)?)?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    let score = |x: &[f32]| -> Result<Vec<f32>> {
        let mut out = Vec::with_capacity(x.len() / dim);
        for chunk in x.chunks(SCORE_CHUNK * dim) {
            out.extend(logits(chunk)?.flatten_all()?.to_vec1::<f32>()?);
        }
        Ok(out)
    };
    let (positives, negatives) = (score(test.0)?, score(test.1)?);
    if positives.iter().chain(&negatives).any(|s| !s.is_finite()) {
        return Err(Error::Runtime(
            "defenders: a detector diverged (non-finite scores); try another --seed".into(),
        ));
    }
    Ok((positives, negatives))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn laplace_location_is_held_by_the_clean_majority() {
        // y = 2x on 80 % of rows, y = -2x (a flipped action) on 20 %: the flipped rows score worse.
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let n = 4000;
        let x: Vec<f32> = (0..n).map(|i| (i as f32 / n as f32) * 2.0 - 1.0).collect();
        let y: Vec<f32> = x
            .iter()
            .enumerate()
            .map(|(i, v)| if i % 5 == 0 { -2.0 * v } else { 2.0 * v })
            .collect();
        let rows: Vec<usize> = (0..n).collect();
        let model =
            LaplaceModel::fit("test", &x, 1, &y, 1, &rows, &[32, 32], 1500, &mut rng).unwrap();
        let scores = model.score(&x, &y).unwrap();
        type Scored = Vec<(usize, f32)>;
        let (flipped, kept): (Scored, Scored) =
            scores.iter().copied().enumerate().partition(|(i, _)| i % 5 == 0);
        let auc = crate::train::metrics::roc_auc(
            &flipped.iter().map(|p| p.1).collect::<Vec<_>>(),
            &kept.iter().map(|p| p.1).collect::<Vec<_>>(),
        );
        assert!(auc > 0.85, "AUC {auc}");
    }
}
