//! The scorer F (paper Eq. 3): a discriminator between expert pairs (label 1) and pairs of the
//! dataset to be poisoned (label 0), trained with binary cross-entropy on balanced minibatches.

use candle_core::Tensor;
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::nn::{MlpNet, apply_affine, gather, matrix};
use crate::error::Result;
use crate::onnx::{self, Affine};

#[derive(Clone, Debug, serde::Serialize)]
pub struct ScorerConfig {
    pub hidden: Vec<usize>,
    pub steps: usize,
    pub batch_size: usize,
    pub learning_rate: f64,
}

impl Default for ScorerConfig {
    fn default() -> Self {
        ScorerConfig { hidden: vec![256, 256], steps: 2000, batch_size: 256, learning_rate: 1e-3 }
    }
}

/// A scorer network together with the input normalisation baked into its ONNX graph.
pub struct ScorerNet {
    pub obs_norm: Affine,
    pub act_norm: Affine,
    pub mlp: MlpNet,
}

impl ScorerNet {
    pub fn new(
        obs_norm: Affine,
        act_norm: Affine,
        hidden: &[usize],
        rng: &mut ChaCha8Rng,
    ) -> Result<Self> {
        let widths: Vec<usize> = [obs_norm.scale.len() + act_norm.scale.len()]
            .into_iter()
            .chain(hidden.iter().copied())
            .chain([1])
            .collect();
        Ok(ScorerNet { mlp: MlpNet::new(&widths, rng)?, obs_norm, act_norm })
    }

    /// Logits for raw observations and actions (`[rows, 1]`).
    pub fn logits(&self, obs: &Tensor, act: &Tensor) -> Result<Tensor> {
        let features = Tensor::cat(
            &[apply_affine(obs, &self.obs_norm)?, apply_affine(act, &self.act_norm)?],
            1,
        )?;
        self.mlp.forward(&features)
    }

    /// Scores in (0, 1), as the ONNX graph computes them.
    pub fn scores(&self, obs: &[f32], act: &[f32]) -> Result<Vec<f32>> {
        let (od, ad) = (self.obs_norm.scale.len(), self.act_norm.scale.len());
        let logits = self.logits(&matrix(obs, od)?, &matrix(act, ad)?)?;
        Ok(candle_nn::ops::sigmoid(&logits)?.flatten_all()?.to_vec1::<f32>()?)
    }

    pub fn to_onnx(&self) -> Result<onnx::proto::ModelProto> {
        Ok(onnx::scorer_graph(&self.obs_norm, &self.act_norm, &self.mlp.to_export()?))
    }
}

/// Rows of one side of the discriminator's training data.
pub struct Pairs<'a> {
    pub obs: &'a [f32],
    pub act: &'a [f32],
    pub rows: Vec<usize>,
}

/// Trains the scorer; `on_step(step, loss)` reports progress.
pub fn train_scorer(
    net: &ScorerNet,
    expert: &Pairs,
    dataset: &Pairs,
    config: &ScorerConfig,
    rng: &mut ChaCha8Rng,
    mut on_step: impl FnMut(usize, f32),
) -> Result<f32> {
    let (od, ad) = (net.obs_norm.scale.len(), net.act_norm.scale.len());
    let mut optimiser = AdamW::new(
        net.mlp.vars(),
        ParamsAdamW { lr: config.learning_rate, weight_decay: 0.0, ..Default::default() },
    )?;
    let half = (config.batch_size / 2).max(1);
    let labels: Vec<f32> = (0..2 * half).map(|i| if i < half { 1.0 } else { 0.0 }).collect();
    let labels = Tensor::from_vec(labels, (2 * half, 1), &candle_core::Device::Cpu)?;
    let mut last = f32::NAN;
    for step in 0..config.steps {
        let pick = |pairs: &Pairs, rng: &mut ChaCha8Rng| -> Vec<usize> {
            (0..half).map(|_| pairs.rows[rng.random_range(0..pairs.rows.len())]).collect()
        };
        let e = pick(expert, rng);
        let d = pick(dataset, rng);
        let obs = [gather(expert.obs, od, &e), gather(dataset.obs, od, &d)].concat();
        let act = [gather(expert.act, ad, &e), gather(dataset.act, ad, &d)].concat();
        let logits = net.logits(&matrix(&obs, od)?, &matrix(&act, ad)?)?;
        let loss = crate::train::nn::bce_with_logits(&logits, &labels)?;
        optimiser.backward_step(&loss)?;
        if step % 50 == 0 || step + 1 == config.steps {
            last = loss.to_scalar::<f32>()?;
            on_step(step, last);
        }
    }
    Ok(last)
}
