//! The bundle's behaviour model (docs/attack.md): a mixture density network (Bishop, 1994) for
//! p(a | s), the data's own actions given the state. A Gaussian mixture rather than one Gaussian
//! because the data of an offline-RL dataset mixes policies (expert and medium episodes act
//! differently at the same state), and a unimodal density would call every second mode
//! implausible.
//!
//! Trained by maximum likelihood; exported as `behaviour.onnx` (`obs`, `act` -> `log_prob`, see
//! [`crate::onnx::behaviour_graph`]), whose graph computes exactly [`BehaviourNet::log_prob`].

use candle_core::{D, Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::nn::{MlpNet, apply_affine, gather, matrix};
use crate::error::Result;
use crate::onnx::{self, Affine, MixtureShape};

#[derive(Clone, Debug, serde::Serialize)]
pub struct BehaviourConfig {
    pub hidden: Vec<usize>,
    /// Mixture components.
    pub components: usize,
    pub steps: usize,
    pub batch_size: usize,
    pub learning_rate: f64,
}

impl Default for BehaviourConfig {
    fn default() -> Self {
        BehaviourConfig {
            hidden: vec![256, 256],
            components: 5,
            steps: 3000,
            batch_size: 256,
            learning_rate: 1e-3,
        }
    }
}

/// Log standard deviations of a component, in standardised action units: from a sharp e^-5
/// (actions repeated exactly, as a scripted expert's clipped ones) to a broad e^1.
const LOG_STD_RANGE: (f32, f32) = (-5.0, 1.0);

pub struct BehaviourNet {
    pub obs_norm: Affine,
    pub act_norm: Affine,
    pub net: MlpNet,
    pub shape: MixtureShape,
}

impl BehaviourNet {
    pub fn new(
        obs_norm: Affine,
        act_norm: Affine,
        config: &BehaviourConfig,
        rng: &mut ChaCha8Rng,
    ) -> Result<Self> {
        let (od, ad) = (obs_norm.scale.len(), act_norm.scale.len());
        let shape = MixtureShape {
            components: config.components.max(1),
            act_dim: ad,
            log_std_min: LOG_STD_RANGE.0,
            log_std_max: LOG_STD_RANGE.1,
        };
        let widths: Vec<usize> = [od]
            .into_iter()
            .chain(config.hidden.iter().copied())
            .chain([shape.outputs()])
            .collect();
        Ok(BehaviourNet { net: MlpNet::new(&widths, rng)?, obs_norm, act_norm, shape })
    }

    /// log p(act | obs) per row, `[rows, 1]`, as the ONNX graph computes it.
    fn log_prob_tensor(&self, obs: &Tensor, act: &Tensor) -> Result<Tensor> {
        let (m, a) = (self.shape.components, self.shape.act_dim);
        let out = self.net.forward(&apply_affine(obs, &self.obs_norm)?)?;
        let rows = out.dim(0)?;
        let logits = out.narrow(1, 0, m)?;
        let means = out.narrow(1, m, m * a)?;
        let half = (self.shape.log_std_max - self.shape.log_std_min) as f64 / 2.0;
        let log_std = out
            .narrow(1, m + m * a, m * a)?
            .tanh()?
            .affine(half, self.shape.log_std_min as f64 + half)?;
        let act_n = apply_affine(act, &self.act_norm)?.repeat((1, m))?;
        let z = ((act_n - means)? * log_std.neg()?.exp()?)?;
        let per_dim = ((z.sqr()? * -0.5)? - log_std)?;
        let per_component = per_dim.reshape((rows, m, a))?.sum(D::Minus1)?;
        let joint = (per_component + candle_nn::ops::log_softmax(&logits, D::Minus1)?)?;
        let top = joint.max_keepdim(D::Minus1)?;
        let mixture = (joint.broadcast_sub(&top)?.exp()?.sum_keepdim(D::Minus1)?.log()? + top)?;
        let jacobian: f32 = self.act_norm.scale.iter().map(|s| s.abs().ln()).sum();
        Ok((mixture + (jacobian - 0.5 * a as f32 * (2.0 * std::f32::consts::PI).ln()) as f64)?)
    }

    /// log p(act | obs) for raw row-major inputs.
    pub fn log_prob(&self, obs: &[f32], act: &[f32]) -> Result<Vec<f32>> {
        let (od, ad) = (self.obs_norm.scale.len(), self.act_norm.scale.len());
        Ok(self.log_prob_tensor(&matrix(obs, od)?, &matrix(act, ad)?)?.flatten_all()?.to_vec1()?)
    }

    pub fn to_onnx(&self) -> Result<onnx::proto::ModelProto> {
        Ok(onnx::behaviour_graph(
            &self.obs_norm,
            &self.act_norm,
            &self.net.to_export()?,
            self.shape,
        ))
    }
}

/// Trains by minimising the mean negative log-likelihood of minibatches of `rows`; returns the
/// last logged training NLL. `on_step(step, nll)` every 50 steps.
pub fn train_behaviour(
    net: &BehaviourNet,
    obs: &[f32],
    act: &[f32],
    rows: &[usize],
    config: &BehaviourConfig,
    rng: &mut ChaCha8Rng,
    mut on_step: impl FnMut(usize, f32),
) -> Result<f32> {
    let (od, ad) = (net.obs_norm.scale.len(), net.act_norm.scale.len());
    let params = ParamsAdamW { lr: config.learning_rate, weight_decay: 0.0, ..Default::default() };
    let mut opt = AdamW::new(net.net.vars(), params)?;
    let batch = config.batch_size.max(1);
    let mut last = f32::NAN;
    for step in 0..config.steps {
        let picked: Vec<usize> =
            (0..batch).map(|_| rows[rng.random_range(0..rows.len())]).collect();
        let o = Tensor::from_vec(gather(obs, od, &picked), (batch, od), &Device::Cpu)?;
        let a = Tensor::from_vec(gather(act, ad, &picked), (batch, ad), &Device::Cpu)?;
        let nll = net.log_prob_tensor(&o, &a)?.mean_all()?.neg()?;
        opt.backward_step(&nll)?;
        if step % 50 == 0 || step + 1 == config.steps {
            last = nll.to_scalar()?;
            on_step(step, last);
        }
    }
    Ok(last)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn an_untrained_mixture_is_a_density_that_integrates_to_one() {
        // 1-D actions: integrate p(a | s) numerically over a wide grid.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let config = BehaviourConfig { hidden: vec![8], components: 3, ..Default::default() };
        let net = BehaviourNet::new(
            Affine::identity(2),
            Affine::standardise(&[0.5], &[2.0]),
            &config,
            &mut rng,
        )
        .unwrap();
        let grid: Vec<f32> = (0..40_000).map(|i| -200.0 + i as f32 * 0.01).collect();
        let obs: Vec<f32> = grid.iter().flat_map(|_| [0.3f32, -1.0]).collect();
        let total: f64 =
            net.log_prob(&obs, &grid).unwrap().iter().map(|&l| (l as f64).exp() * 0.01).sum();
        assert!((total - 1.0).abs() < 1e-2, "integral {total}");
    }

    #[test]
    fn training_finds_both_modes_of_a_bimodal_policy() {
        // At every state half the actions are -1 and half +1: both modes must end up far more
        // likely than the empty middle.
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let rows = 2000;
        let obs: Vec<f32> = (0..rows).map(|i| (i % 10) as f32 / 10.0).collect();
        let act: Vec<f32> = (0..rows).map(|i| if i % 2 == 0 { -1.0 } else { 1.0 }).collect();
        let config = BehaviourConfig {
            hidden: vec![32],
            components: 3,
            steps: 1500,
            batch_size: 128,
            learning_rate: 3e-3,
        };
        let (am, as_) = crate::train::nn::moments(&act, 1);
        let net = BehaviourNet::new(
            Affine::identity(1),
            Affine::standardise(&am, &as_),
            &config,
            &mut rng,
        )
        .unwrap();
        train_behaviour(
            &net,
            &obs,
            &act,
            &(0..rows).collect::<Vec<_>>(),
            &config,
            &mut rng,
            |_, _| {},
        )
        .unwrap();
        let lp = net.log_prob(&[0.5, 0.5, 0.5], &[-1.0, 0.0, 1.0]).unwrap();
        assert!(lp[0] > lp[1] + 2.0 && lp[2] > lp[1] + 2.0, "log p at -1, 0, 1: {lp:?}");
    }
}
