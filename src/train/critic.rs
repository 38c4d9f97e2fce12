//! Critics for the baselines AS and RFAS: Q(s, a) and V(s) trained with expectile regression as
//! in IQL (Kostrikov et al., 2022), on the dataset's rewards (AS) or with the scorer F as the
//! reward (RFAS).
//!
//! V minimises the expectile loss |tau - 1(u < 0)| u^2 of u = Q_target(s, a) - V(s); Q minimises
//! (r + gamma (1 - done) V(s') - Q(s, a))^2; Q_target follows Q by Polyak averaging. The exported
//! graph outputs `advantage` = Q - V and `q`.

use candle_core::{Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::nn::{apply_affine, gather, matrix, MlpNet};
use crate::error::Result;
use crate::onnx::{self, Affine};

#[derive(Clone, Debug, serde::Serialize)]
pub struct CriticConfig {
    pub hidden: Vec<usize>,
    pub steps: usize,
    pub batch_size: usize,
    pub learning_rate: f64,
    pub expectile: f64,
    pub discount: f64,
    /// Polyak rate of the target Q.
    pub tau: f64,
}

impl Default for CriticConfig {
    fn default() -> Self {
        CriticConfig { hidden: vec![256, 256], steps: 3000, batch_size: 256, learning_rate: 3e-4, expectile: 0.7, discount: 0.99, tau: 0.005 }
    }
}

/// Transitions for TD learning: row `i` goes to `next[i]` (None: terminal, no bootstrap).
pub struct Transitions<'a> {
    pub obs: &'a [f32],
    pub act: &'a [f32],
    pub rewards: &'a [f32],
    pub next: &'a [Option<usize>],
    /// Rows usable for training (e.g. excluding truncated last steps without a next state).
    pub rows: &'a [usize],
}

pub struct Critic {
    pub obs_norm: Affine,
    pub act_norm: Affine,
    pub q: MlpNet,
    pub q_target: MlpNet,
    pub v: MlpNet,
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct CriticMetrics {
    pub final_td_loss: f32,
    pub final_value_loss: f32,
    pub q_min: f32,
    pub q_max: f32,
    pub advantage_mean: f32,
}

impl Critic {
    pub fn new(obs_norm: Affine, act_norm: Affine, config: &CriticConfig, rng: &mut ChaCha8Rng) -> Result<Self> {
        let (od, ad) = (obs_norm.scale.len(), act_norm.scale.len());
        let widths = |input: usize| -> Vec<usize> { [input].into_iter().chain(config.hidden.iter().copied()).chain([1]).collect() };
        let q = MlpNet::new(&widths(od + ad), rng)?;
        let q_target = q.duplicate()?;
        let v = MlpNet::new(&widths(od), rng)?;
        Ok(Critic { obs_norm, act_norm, q, q_target, v })
    }

    fn q_of(&self, net: &MlpNet, obs_n: &Tensor, act: &Tensor) -> Result<Tensor> {
        net.forward(&Tensor::cat(&[obs_n, &apply_affine(act, &self.act_norm)?], 1)?)
    }

    /// (advantage, q) for raw inputs, as the ONNX graph computes them.
    pub fn evaluate(&self, obs: &[f32], act: &[f32]) -> Result<(Vec<f32>, Vec<f32>)> {
        let (od, ad) = (self.obs_norm.scale.len(), self.act_norm.scale.len());
        let obs_n = apply_affine(&matrix(obs, od)?, &self.obs_norm)?;
        let q = self.q_of(&self.q, &obs_n, &matrix(act, ad)?)?;
        let v = self.v.forward(&obs_n)?;
        let adv = (&q - &v)?;
        Ok((adv.flatten_all()?.to_vec1()?, q.flatten_all()?.to_vec1()?))
    }

    pub fn to_onnx(&self) -> Result<onnx::proto::ModelProto> {
        Ok(onnx::critic_graph(&self.obs_norm, &self.act_norm, &self.q.to_export()?, &self.v.to_export()?))
    }
}

pub fn train_critic(critic: &Critic, data: &Transitions, config: &CriticConfig, rng: &mut ChaCha8Rng, mut on_step: impl FnMut(usize, f32, f32)) -> Result<CriticMetrics> {
    let (od, ad) = (critic.obs_norm.scale.len(), critic.act_norm.scale.len());
    let params = ParamsAdamW { lr: config.learning_rate, weight_decay: 0.0, ..Default::default() };
    let mut q_opt = AdamW::new(critic.q.vars(), params.clone())?;
    let mut v_opt = AdamW::new(critic.v.vars(), params)?;
    let batch = config.batch_size.max(1);
    let (mut td, mut vl) = (f32::NAN, f32::NAN);
    for step in 0..config.steps {
        let picked: Vec<usize> = (0..batch).map(|_| data.rows[rng.random_range(0..data.rows.len())]).collect();
        let next: Vec<usize> = picked.iter().map(|&i| data.next[i].unwrap_or(i)).collect();
        let not_done: Vec<f32> = picked.iter().map(|&i| if data.next[i].is_some() { 1.0 } else { 0.0 }).collect();
        let obs_n = apply_affine(&matrix(&gather(data.obs, od, &picked), od)?, &critic.obs_norm)?;
        let next_n = apply_affine(&matrix(&gather(data.obs, od, &next), od)?, &critic.obs_norm)?;
        let act = matrix(&gather(data.act, ad, &picked), ad)?;
        let reward = matrix(&gather(data.rewards, 1, &picked), 1)?;
        let not_done = Tensor::from_vec(not_done, (batch, 1), &Device::Cpu)?;

        // Value: expectile regression towards the target Q.
        let target_q = critic.q_of(&critic.q_target, &obs_n, &act)?.detach();
        let diff = (target_q - critic.v.forward(&obs_n)?)?;
        let weight = diff.lt(0f32)?.to_dtype(candle_core::DType::F32)?.affine(-1.0, 0.0)?.affine(1.0, config.expectile)?.abs()?;
        let value_loss = (weight * diff.sqr()?)?.mean_all()?;
        v_opt.backward_step(&value_loss)?;

        // Q: one-step TD towards r + gamma V(s').
        let next_v = critic.v.forward(&next_n)?.detach();
        let target = (reward + (not_done * next_v)?.affine(config.discount, 0.0)?)?;
        let td_loss = (critic.q_of(&critic.q, &obs_n, &act)? - target)?.sqr()?.mean_all()?;
        q_opt.backward_step(&td_loss)?;
        critic.q_target.soft_update(&critic.q, config.tau)?;
        if step % 50 == 0 || step + 1 == config.steps {
            td = td_loss.to_scalar()?;
            vl = value_loss.to_scalar()?;
            on_step(step, td, vl);
        }
    }
    // Value range on (up to) 20k training rows.
    let sample: Vec<usize> = data.rows.iter().copied().step_by((data.rows.len() / 20_000).max(1)).collect();
    let (adv, q) = critic.evaluate(&gather(data.obs, od, &sample), &gather(data.act, ad, &sample))?;
    Ok(CriticMetrics {
        final_td_loss: td,
        final_value_loss: vl,
        q_min: q.iter().copied().fold(f32::INFINITY, f32::min),
        q_max: q.iter().copied().fold(f32::NEG_INFINITY, f32::max),
        advantage_mean: adv.iter().sum::<f32>() / adv.len().max(1) as f32,
    })
}
