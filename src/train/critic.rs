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

use super::nn::{MlpNet, apply_affine, gather, matrix};
use crate::error::Result;
use crate::onnx::{self, Affine};

#[derive(Clone, Debug, serde::Serialize)]
pub struct CriticConfig {
    pub hidden: Vec<usize>,
    /// At most this many steps: training stops earlier once the TD loss has flattened.
    pub steps: usize,
    /// Steps before the flattening test starts.
    pub min_steps: usize,
    /// Flat: the mean TD loss of the last `CONVERGENCE_WINDOW` steps within this fraction of the
    /// window's before it.
    pub tolerance: f64,
    pub batch_size: usize,
    pub learning_rate: f64,
    pub expectile: f64,
    pub discount: f64,
    /// Polyak rate of the target Q.
    pub tau: f64,
}

impl Default for CriticConfig {
    fn default() -> Self {
        CriticConfig {
            hidden: vec![128, 128],
            steps: 10_000,
            min_steps: 2000,
            tolerance: 0.05,
            batch_size: 256,
            learning_rate: 3e-4,
            expectile: 0.7,
            discount: 0.99,
            tau: 0.005,
        }
    }
}

/// Steps per window of the flattening test.
pub const CONVERGENCE_WINDOW: usize = 1000;
/// The TD loss is recorded every this many steps.
const LOG_EVERY: usize = 50;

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
    /// Steps trained, and whether the TD loss flattened before `steps` ran out.
    pub steps: usize,
    pub converged: bool,
    /// Mean recorded TD loss over the first and the last tenth of training: how far it fell.
    pub td_loss_first_tenth: f32,
    pub td_loss_last_tenth: f32,
    /// Mean TD loss per window of `CONVERGENCE_WINDOW` steps, in order.
    pub td_loss_curve: Vec<f32>,
    pub final_td_loss: f32,
    pub final_value_loss: f32,
    pub q_min: f32,
    pub q_max: f32,
    pub advantage_mean: f32,
}

impl Critic {
    pub fn new(
        obs_norm: Affine,
        act_norm: Affine,
        config: &CriticConfig,
        rng: &mut ChaCha8Rng,
    ) -> Result<Self> {
        let (od, ad) = (obs_norm.scale.len(), act_norm.scale.len());
        let widths = |input: usize| -> Vec<usize> {
            [input].into_iter().chain(config.hidden.iter().copied()).chain([1]).collect()
        };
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
        Ok(onnx::critic_graph(
            &self.obs_norm,
            &self.act_norm,
            &self.q.to_export()?,
            &self.v.to_export()?,
        ))
    }
}

pub fn train_critic(
    critic: &Critic,
    data: &Transitions,
    config: &CriticConfig,
    rng: &mut ChaCha8Rng,
    mut on_step: impl FnMut(usize, f32, f32),
) -> Result<CriticMetrics> {
    let (od, ad) = (critic.obs_norm.scale.len(), critic.act_norm.scale.len());
    let params = ParamsAdamW { lr: config.learning_rate, weight_decay: 0.0, ..Default::default() };
    let mut q_opt = AdamW::new(critic.q.vars(), params.clone())?;
    let mut v_opt = AdamW::new(critic.v.vars(), params)?;
    let batch = config.batch_size.max(1);
    let (mut td, mut vl) = (f32::NAN, f32::NAN);
    let mut history: Vec<f32> = Vec::new();
    let mut converged = false;
    let mut steps = config.steps;
    for step in 0..config.steps {
        let picked: Vec<usize> =
            (0..batch).map(|_| data.rows[rng.random_range(0..data.rows.len())]).collect();
        let (td_loss, value_loss) = update(critic, data, &picked, config, &mut q_opt, &mut v_opt)?;
        critic.q_target.soft_update(&critic.q, config.tau)?;
        if step % LOG_EVERY == 0 || step + 1 == config.steps {
            td = td_loss.to_scalar()?;
            vl = value_loss.to_scalar()?;
            history.push(td);
            on_step(step, td, vl);
            // Judged at whole windows: `history` then holds one record per LOG_EVERY steps up to
            // and including this one.
            if step >= config.min_steps
                && step % CONVERGENCE_WINDOW == 0
                && flattened(&history[1..], config.tolerance)
            {
                converged = true;
                steps = step + 1;
                break;
            }
        }
    }
    // Value range on (up to) 20k training rows.
    let sample: Vec<usize> =
        data.rows.iter().copied().step_by((data.rows.len() / 20_000).max(1)).collect();
    let (adv, q) =
        critic.evaluate(&gather(data.obs, od, &sample), &gather(data.act, ad, &sample))?;
    let window = CONVERGENCE_WINDOW / LOG_EVERY;
    let tenth = (history.len() / 10).max(1);
    Ok(CriticMetrics {
        steps,
        converged,
        td_loss_first_tenth: mean(&history[..tenth.min(history.len())]),
        td_loss_last_tenth: mean(&history[history.len().saturating_sub(tenth)..]),
        td_loss_curve: history.chunks(window).map(mean).collect(),
        final_td_loss: td,
        final_value_loss: vl,
        q_min: q.iter().copied().fold(f32::INFINITY, f32::min),
        q_max: q.iter().copied().fold(f32::NEG_INFINITY, f32::max),
        advantage_mean: adv.iter().sum::<f32>() / adv.len().max(1) as f32,
    })
}

/// One update on the rows `picked`: V by expectile regression towards the target Q, then Q by
/// one-step TD towards r + gamma V(s'). Returns the TD and value losses.
fn update(
    critic: &Critic,
    data: &Transitions,
    picked: &[usize],
    config: &CriticConfig,
    q_opt: &mut AdamW,
    v_opt: &mut AdamW,
) -> Result<(Tensor, Tensor)> {
    let (od, ad) = (critic.obs_norm.scale.len(), critic.act_norm.scale.len());
    let batch = picked.len();
    let next: Vec<usize> = picked.iter().map(|&i| data.next[i].unwrap_or(i)).collect();
    let not_done: Vec<f32> =
        picked.iter().map(|&i| if data.next[i].is_some() { 1.0 } else { 0.0 }).collect();
    let obs_n = apply_affine(&matrix(&gather(data.obs, od, picked), od)?, &critic.obs_norm)?;
    let next_n = apply_affine(&matrix(&gather(data.obs, od, &next), od)?, &critic.obs_norm)?;
    let act = matrix(&gather(data.act, ad, picked), ad)?;
    let reward = matrix(&gather(data.rewards, 1, picked), 1)?;
    let not_done = Tensor::from_vec(not_done, (batch, 1), &Device::Cpu)?;

    // Value: expectile regression towards the target Q.
    let target_q = critic.q_of(&critic.q_target, &obs_n, &act)?.detach();
    let diff = (target_q - critic.v.forward(&obs_n)?)?;
    let weight = diff
        .lt(0f32)?
        .to_dtype(candle_core::DType::F32)?
        .affine(-1.0, 0.0)?
        .affine(1.0, config.expectile)?
        .abs()?;
    let value_loss = (weight * diff.sqr()?)?.mean_all()?;
    v_opt.backward_step(&value_loss)?;

    // Q: one-step TD towards r + gamma V(s').
    let next_v = critic.v.forward(&next_n)?.detach();
    let target = (reward + (not_done * next_v)?.affine(config.discount, 0.0)?)?;
    let td_loss = (critic.q_of(&critic.q, &obs_n, &act)? - target)?.sqr()?.mean_all()?;
    q_opt.backward_step(&td_loss)?;
    Ok((td_loss, value_loss))
}

fn mean(values: &[f32]) -> f32 {
    values.iter().sum::<f32>() / values.len().max(1) as f32
}

/// Whether the last window's mean TD loss is within `tolerance` of the window's before it.
fn flattened(history: &[f32], tolerance: f64) -> bool {
    let window = CONVERGENCE_WINDOW / LOG_EVERY;
    if history.len() < 2 * window {
        return false;
    }
    let last = mean(&history[history.len() - window..]) as f64;
    let before = mean(&history[history.len() - 2 * window..history.len() - window]) as f64;
    (last - before).abs() <= tolerance * before.abs().max(1e-12)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flat_means_two_windows_within_the_tolerance() {
        let w = CONVERGENCE_WINDOW / LOG_EVERY;
        let falling: Vec<f32> = (0..2 * w).map(|i| 10.0 - i as f32 * 0.2).collect();
        assert!(!flattened(&falling, 0.05));
        let flat: Vec<f32> =
            (0..2 * w).map(|i| 1.0 + if i % 2 == 0 { 0.1 } else { -0.1 }).collect();
        assert!(flattened(&flat, 0.05));
        assert!(!flattened(&flat[..w], 0.05), "one window is not enough to judge");
    }
}
