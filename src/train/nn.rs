//! Small candle networks with deterministic initialisation and ONNX export.
//!
//! candle's CPU backend cannot be seeded (`Device::Cpu.set_seed` is unsupported), so weights are
//! drawn from our own seeded generator and wrapped as `Var`s: `fit --seed` is then reproducible.

use candle_core::{Device, Tensor, Var};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::error::Result;
use crate::onnx::{Affine, DenseLayer, Mlp};

/// A multilayer perceptron: ReLU between layers, linear output.
pub struct MlpNet {
    layers: Vec<(Var, Var)>,
}

impl MlpNet {
    /// Layers of the given widths (`widths[0]` inputs, last outputs), initialised like
    /// `torch.nn.Linear`: weights and biases uniform in +-1/sqrt(fan_in).
    pub fn new(widths: &[usize], rng: &mut ChaCha8Rng) -> Result<Self> {
        let mut layers = Vec::new();
        for pair in widths.windows(2) {
            let (inputs, outputs) = (pair[0], pair[1]);
            let bound = 1.0 / (inputs as f32).sqrt();
            let w: Vec<f32> =
                (0..inputs * outputs).map(|_| rng.random_range(-bound..bound)).collect();
            let b: Vec<f32> = (0..outputs).map(|_| rng.random_range(-bound..bound)).collect();
            layers.push((
                Var::from_tensor(&Tensor::from_vec(w, (outputs, inputs), &Device::Cpu)?)?,
                Var::from_tensor(&Tensor::from_vec(b, outputs, &Device::Cpu)?)?,
            ));
        }
        Ok(MlpNet { layers })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        for (i, (w, b)) in self.layers.iter().enumerate() {
            h = h.matmul(&w.as_tensor().t()?)?.broadcast_add(b.as_tensor())?;
            if i + 1 < self.layers.len() {
                h = h.relu()?;
            }
        }
        Ok(h)
    }

    pub fn vars(&self) -> Vec<Var> {
        self.layers.iter().flat_map(|(w, b)| [w.clone(), b.clone()]).collect()
    }

    pub fn to_export(&self) -> Result<Mlp> {
        let mut layers = Vec::new();
        for (w, b) in &self.layers {
            let (outputs, inputs) = w.as_tensor().dims2()?;
            layers.push(DenseLayer {
                weight: w.as_tensor().flatten_all()?.to_vec1::<f32>()?,
                bias: b.as_tensor().to_vec1::<f32>()?,
                inputs,
                outputs,
            });
        }
        Ok(Mlp { layers })
    }

    /// Polyak averaging `self <- (1 - tau) self + tau other`, for target networks.
    pub fn soft_update(&self, other: &MlpNet, tau: f64) -> Result<()> {
        for ((w, b), (ow, ob)) in self.layers.iter().zip(&other.layers) {
            w.set(&((w.as_tensor() * (1.0 - tau))? + (ow.as_tensor() * tau)?)?)?;
            b.set(&((b.as_tensor() * (1.0 - tau))? + (ob.as_tensor() * tau)?)?)?;
        }
        Ok(())
    }

    /// A copy with its own variables.
    pub fn duplicate(&self) -> Result<MlpNet> {
        let layers = self
            .layers
            .iter()
            .map(|(w, b)| {
                Ok((
                    Var::from_tensor(&w.as_tensor().copy()?)?,
                    Var::from_tensor(&b.as_tensor().copy()?)?,
                ))
            })
            .collect::<Result<_>>()?;
        Ok(MlpNet { layers })
    }
}

/// Applies an [`Affine`] normalisation to a `[rows, dim]` tensor.
pub fn apply_affine(x: &Tensor, affine: &Affine) -> Result<Tensor> {
    let dim = affine.scale.len();
    let scale = Tensor::from_slice(&affine.scale, (1, dim), &Device::Cpu)?;
    let shift = Tensor::from_slice(&affine.shift, (1, dim), &Device::Cpu)?;
    Ok(x.broadcast_mul(&scale)?.broadcast_add(&shift)?)
}

/// Row-major slice to a `[rows, dim]` tensor.
pub fn matrix(values: &[f32], dim: usize) -> Result<Tensor> {
    Ok(Tensor::from_slice(values, (values.len() / dim.max(1), dim), &Device::Cpu)?)
}

/// Per-dimension mean and standard deviation of row-major data.
pub fn moments(values: &[f32], dim: usize) -> (Vec<f32>, Vec<f32>) {
    let rows = (values.len() / dim.max(1)).max(1) as f64;
    let mut mean = vec![0f64; dim];
    let mut sq = vec![0f64; dim];
    for row in values.chunks_exact(dim) {
        for (j, &v) in row.iter().enumerate() {
            mean[j] += v as f64;
            sq[j] += (v as f64) * (v as f64);
        }
    }
    let mean: Vec<f64> = mean.iter().map(|m| m / rows).collect();
    let std =
        sq.iter().zip(&mean).map(|(s, m)| ((s / rows - m * m).max(0.0)).sqrt() as f32).collect();
    (mean.into_iter().map(|m| m as f32).collect(), std)
}

/// Per-dimension minimum and maximum of row-major data.
pub fn range_of(values: &[f32], dim: usize) -> (Vec<f32>, Vec<f32>) {
    let mut lo = vec![f32::INFINITY; dim];
    let mut hi = vec![f32::NEG_INFINITY; dim];
    for row in values.chunks_exact(dim) {
        for j in 0..dim {
            lo[j] = lo[j].min(row[j]);
            hi[j] = hi[j].max(row[j]);
        }
    }
    (lo, hi)
}

/// Gathers rows `indices` of row-major data.
pub fn gather(values: &[f32], dim: usize, indices: &[usize]) -> Vec<f32> {
    let mut out = Vec::with_capacity(indices.len() * dim);
    for &i in indices {
        out.extend_from_slice(&values[i * dim..(i + 1) * dim]);
    }
    out
}

/// Mean binary cross-entropy of `logits` against 0/1 `labels`, in the stable form
/// `max(x, 0) - x y + log(1 + exp(-|x|))`. Written here because candle-nn 0.11's
/// `binary_cross_entropy_with_logit` takes `log(sigmoid(x))` and `log(1 - sigmoid(x))`, which is
/// NaN (0 * -inf) once a logit saturates in float32: on easily separated data (a blunt rewrite
/// in `audit`) training then diverged to NaN scores.
pub fn bce_with_logits(logits: &Tensor, labels: &Tensor) -> Result<Tensor> {
    let softplus_neg_abs = (logits.abs()?.neg()?.exp()? + 1.0)?.log()?;
    let loss = ((logits.relu()? - (logits * labels)?)? + softplus_neg_abs)?;
    Ok(loss.mean_all()?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bce_with_logits_is_finite_where_the_sigmoid_saturates() {
        let logits = Tensor::new(&[[200f32], [-200.0], [0.0], [2.0]], &Device::Cpu).unwrap();
        let labels = Tensor::new(&[[0f32], [1.0], [1.0], [0.0]], &Device::Cpu).unwrap();
        let loss = bce_with_logits(&logits, &labels).unwrap().to_scalar::<f32>().unwrap();
        // Per row: 200, 200, ln 2, 2 + ln(1 + e^-2).
        let expected = (200.0 + 200.0 + 2f32.ln() + 2.0 + (1.0 + (-2f32).exp()).ln()) / 4.0;
        assert!((loss - expected).abs() < 1e-3, "{loss} vs {expected}");
        let old = candle_nn::loss::binary_cross_entropy_with_logit(&logits, &labels)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(
            !old.is_finite(),
            "candle's form is not finite here ({old}); the comment above is stale"
        );
    }
}
