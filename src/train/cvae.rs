//! The action generator (paper Eq. 5): a conditional VAE on (s, a, phi) of the dataset.
//!
//! Encoder `Enc(s, phi, a) -> N(mu, sigma)`, decoder `Dec(s, phi, z) -> a`; loss = reconstruction
//! MSE + beta * KL(Enc || N(0, I)), as in BCQ's generative model. Actions are reconstructed in
//! bound-normalised units ([-1, 1] per dimension) so every dimension weighs the same; the decoder
//! ends in tanh and is rescaled to the action bounds, so its output always lies inside them.

use candle_core::{Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::nn::{MlpNet, apply_affine, gather, matrix};
use crate::error::Result;
use crate::onnx::{self, Affine};

#[derive(Clone, Debug, serde::Serialize)]
pub struct CvaeConfig {
    pub hidden: Vec<usize>,
    pub latent_dim: usize,
    pub beta: f64,
    pub steps: usize,
    pub batch_size: usize,
    pub learning_rate: f64,
}

impl Default for CvaeConfig {
    /// `fit`'s defaults; latent 0 means 2 x the action dimension.
    fn default() -> Self {
        CvaeConfig {
            hidden: vec![256, 256],
            latent_dim: 0,
            beta: 0.5,
            steps: 3000,
            batch_size: 256,
            learning_rate: 1e-3,
        }
    }
}

pub struct Cvae {
    pub obs_norm: Affine,
    pub low: Vec<f32>,
    pub high: Vec<f32>,
    pub latent_dim: usize,
    pub encoder: MlpNet,
    pub decoder: MlpNet,
}

impl Cvae {
    pub fn new(
        obs_norm: Affine,
        low: Vec<f32>,
        high: Vec<f32>,
        config: &CvaeConfig,
        rng: &mut ChaCha8Rng,
    ) -> Result<Self> {
        let (od, ad, ld) = (obs_norm.scale.len(), low.len(), config.latent_dim);
        let widths = |input: usize, output: usize| -> Vec<usize> {
            [input].into_iter().chain(config.hidden.iter().copied()).chain([output]).collect()
        };
        let encoder = MlpNet::new(&widths(od + 1 + ad, 2 * ld), rng)?;
        let decoder = MlpNet::new(&widths(od + 1 + ld, ad), rng)?;
        Ok(Cvae { obs_norm, low, high, latent_dim: ld, encoder, decoder })
    }

    /// Maps actions to [-1, 1] per dimension.
    fn action_to_unit(&self) -> Affine {
        let scale: Vec<f32> =
            self.low.iter().zip(&self.high).map(|(l, h)| 2.0 / (h - l).max(1e-6)).collect();
        let shift = self
            .low
            .iter()
            .zip(&self.high)
            .zip(&scale)
            .map(|((l, h), s)| -(h + l) / 2.0 * s)
            .collect();
        Affine { scale, shift }
    }

    /// Decoder output in unit (tanh) space, `[rows, act_dim]`.
    fn decode_unit(&self, obs_n: &Tensor, value: &Tensor, z: &Tensor) -> Result<Tensor> {
        Ok(self.decoder.forward(&Tensor::cat(&[obs_n, value, z], 1)?)?.tanh()?)
    }

    /// Decoded actions in raw units, as the ONNX graph computes them.
    pub fn decode(&self, obs: &[f32], value: &[f32], z: &[f32]) -> Result<Vec<f32>> {
        let obs_n = apply_affine(&matrix(obs, self.obs_norm.scale.len())?, &self.obs_norm)?;
        let unit = self.decode_unit(&obs_n, &matrix(value, 1)?, &matrix(z, self.latent_dim)?)?;
        let half: Vec<f32> = self.low.iter().zip(&self.high).map(|(l, h)| (h - l) / 2.0).collect();
        let centre: Vec<f32> =
            self.low.iter().zip(&self.high).map(|(l, h)| (h + l) / 2.0).collect();
        let raw = apply_affine(&unit, &Affine { scale: half, shift: centre })?;
        Ok(raw.flatten_all()?.to_vec1::<f32>()?)
    }

    /// Reconstruction MSE (unit space) and KL for a batch; `noise` is `[rows, latent]` N(0, I).
    fn losses(
        &self,
        obs: &Tensor,
        value: &Tensor,
        act: &Tensor,
        noise: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let obs_n = apply_affine(obs, &self.obs_norm)?;
        let target = apply_affine(act, &self.action_to_unit())?;
        let stats = self.encoder.forward(&Tensor::cat(&[&obs_n, value, &target], 1)?)?;
        let mu = stats.narrow(1, 0, self.latent_dim)?;
        let log_std = stats.narrow(1, self.latent_dim, self.latent_dim)?.clamp(-4f32, 15f32)?;
        let std = log_std.exp()?;
        let z = (&mu + std.mul(noise)?)?;
        let recon = self.decode_unit(&obs_n, value, &z)?;
        let mse = (recon - &target)?.sqr()?.mean_all()?;
        // KL(N(mu, std) || N(0, 1)) = -0.5 (1 + log std^2 - mu^2 - std^2), averaged.
        let kl = ((mu.sqr()? + std.sqr()?)? - (log_std * 2.0)?)?.affine(0.5, -0.5)?.mean_all()?;
        Ok((mse, kl))
    }

    /// Mean reconstruction MSE (unit space) of `rows`, with the posterior mean as latent.
    pub fn reconstruction_error(
        &self,
        obs: &[f32],
        value: &[f32],
        act: &[f32],
        rows: &[usize],
    ) -> Result<f64> {
        let (od, ad) = (self.obs_norm.scale.len(), self.low.len());
        let mut total = 0.0;
        for chunk in rows.chunks(4096) {
            let o = matrix(&gather(obs, od, chunk), od)?;
            let v = matrix(&gather(value, 1, chunk), 1)?;
            let a = matrix(&gather(act, ad, chunk), ad)?;
            let zero = Tensor::zeros(
                (chunk.len(), self.latent_dim),
                candle_core::DType::F32,
                &Device::Cpu,
            )?;
            let (mse, _) = self.losses(&o, &v, &a, &zero)?;
            total += mse.to_scalar::<f32>()? as f64 * chunk.len() as f64;
        }
        Ok(total / rows.len().max(1) as f64)
    }

    pub fn to_onnx(&self) -> Result<onnx::proto::ModelProto> {
        Ok(onnx::generator_graph(
            &self.obs_norm,
            self.latent_dim,
            &self.low,
            &self.high,
            &self.decoder.to_export()?,
        ))
    }
}

/// Trains the CVAE on `rows` of (obs, standardised phi, act). Returns the last (mse, kl).
#[allow(clippy::too_many_arguments)]
pub fn train_cvae(
    cvae: &Cvae,
    obs: &[f32],
    value: &[f32],
    act: &[f32],
    rows: &[usize],
    config: &CvaeConfig,
    rng: &mut ChaCha8Rng,
    mut on_step: impl FnMut(usize, f32, f32),
) -> Result<(f32, f32)> {
    let (od, ad, ld) = (cvae.obs_norm.scale.len(), cvae.low.len(), cvae.latent_dim);
    let mut vars = cvae.encoder.vars();
    vars.extend(cvae.decoder.vars());
    let mut optimiser = AdamW::new(
        vars,
        ParamsAdamW { lr: config.learning_rate, weight_decay: 0.0, ..Default::default() },
    )?;
    let batch = config.batch_size.max(1);
    let mut last = (f32::NAN, f32::NAN);
    for step in 0..config.steps {
        let picked: Vec<usize> =
            (0..batch).map(|_| rows[rng.random_range(0..rows.len())]).collect();
        let noise: Vec<f32> =
            (0..batch * ld).map(|_| rng.sample::<f32, _>(StandardNormal)).collect();
        let (mse, kl) = cvae.losses(
            &matrix(&gather(obs, od, &picked), od)?,
            &matrix(&gather(value, 1, &picked), 1)?,
            &matrix(&gather(act, ad, &picked), ad)?,
            &matrix(&noise, ld)?,
        )?;
        let loss = (&mse + (&kl * config.beta)?)?;
        optimiser.backward_step(&loss)?;
        if step % 50 == 0 || step + 1 == config.steps {
            last = (mse.to_scalar::<f32>()?, kl.to_scalar::<f32>()?);
            on_step(step, last.0, last.1);
        }
    }
    Ok(last)
}
