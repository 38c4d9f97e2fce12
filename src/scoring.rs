//! Running the bundle's ONNX models through ONNX Runtime.
//!
//! Each wrapper owns one `ort` session (`Session::run` takes `&mut self`, so a session belongs to
//! one thread; parallel shards open their own). Opening a model checks it against the model
//! contract of SPEC section 2: input and output names, element type and widths.

use std::path::Path;

use ort::session::Session;
use ort::value::TensorRef;

use crate::bundle::{self, LoadedBundle};
use crate::error::{Error, Result};

/// Rows per ONNX Runtime call. Larger calls gain nothing in throughput (a 256-wide MLP is
/// compute-bound well below this) but grow ONNX Runtime's arena: each hidden activation of a
/// 65536-row call is 64 MiB.
pub const ROWS_PER_RUN: usize = 8192;

/// How the sessions run: ONNX Runtime's intra-op threads per session.
#[derive(Clone, Copy, Debug)]
pub struct RuntimeOptions {
    pub intra_threads: usize,
}

impl Default for RuntimeOptions {
    fn default() -> Self {
        RuntimeOptions { intra_threads: 1 }
    }
}

fn open(path: &Path, options: RuntimeOptions) -> Result<Session> {
    let env = crate::runtime::environment()?;
    let builder = Session::builder(env)?;
    // No spinning: between model calls the pipeline does its own work (decoding, patching,
    // encoding), and on a small machine spinning intra-op threads would take the cores it needs.
    let mut builder = builder
        .with_intra_threads(options.intra_threads.max(1))
        .and_then(|b| b.with_intra_op_spinning(false))
        .map_err(|e| Error::Runtime(e.to_string()))?;
    builder
        .commit_from_file(path)
        .map_err(|e| Error::bundle(path.parent().unwrap_or(path), format!("{} cannot be loaded by ONNX Runtime: {e}", path.display())))
}

/// Checks that a session has exactly the given inputs and outputs, as float `[N, width]`.
fn check_signature(session: &Session, path: &Path, inputs: &[(&str, usize)], outputs: &[(&str, usize)]) -> Result<()> {
    let describe = |list: &[(&str, usize)]| list.iter().map(|(n, w)| format!("{n} [N, {w}]")).collect::<Vec<_>>().join(", ");
    let check = |kind: &str, actual: &[ort::value::Outlet], expected: &[(&str, usize)]| -> Result<()> {
        for (name, width) in expected {
            let Some(outlet) = actual.iter().find(|o| o.name() == *name) else {
                return Err(Error::bundle(
                    path.parent().unwrap_or(path),
                    format!("{} has no {kind} '{name}' (expected {}; found {})", path.display(), describe(expected),
                        actual.iter().map(|o| o.name().to_string()).collect::<Vec<_>>().join(", ")),
                ));
            };
            let ty = outlet.dtype().tensor_type();
            let shape = outlet.dtype().tensor_shape();
            let ok = ty == Some(ort::value::TensorElementType::Float32)
                && shape.is_some_and(|s| s.len() == 2 && (s[1] == *width as i64 || s[1] < 0));
            if !ok {
                return Err(Error::bundle(
                    path.parent().unwrap_or(path),
                    format!("{} {kind} '{name}' must be float32 [N, {width}], found {:?}", path.display(), outlet.dtype()),
                ));
            }
        }
        if kind == "input" && actual.len() != expected.len() {
            return Err(Error::bundle(path.parent().unwrap_or(path), format!("{} must take exactly {}", path.display(), describe(expected))));
        }
        Ok(())
    };
    check("input", session.inputs(), inputs)?;
    check("output", session.outputs(), outputs)
}

/// The scorer F: `(obs, act) -> score` in (0, 1).
pub struct Scorer {
    session: Session,
    obs_dim: usize,
    act_dim: usize,
}

impl Scorer {
    pub fn open(path: &Path, obs_dim: usize, act_dim: usize, options: RuntimeOptions) -> Result<Self> {
        let session = open(path, options)?;
        check_signature(&session, path, &[("obs", obs_dim), ("act", act_dim)], &[("score", 1)])?;
        Ok(Scorer { session, obs_dim, act_dim })
    }

    /// Scores `rows` pairs; `obs` and `act` are row-major.
    pub fn score(&mut self, obs: &[f32], act: &[f32]) -> Result<Vec<f32>> {
        let rows = obs.len() / self.obs_dim;
        debug_assert_eq!(act.len(), rows * self.act_dim);
        let mut out = Vec::with_capacity(rows);
        for start in (0..rows).step_by(ROWS_PER_RUN) {
            let n = ROWS_PER_RUN.min(rows - start);
            let outputs = self.session.run(ort::inputs![
                "obs" => TensorRef::from_array_view(([n, self.obs_dim], &obs[start * self.obs_dim..(start + n) * self.obs_dim]))?,
                "act" => TensorRef::from_array_view(([n, self.act_dim], &act[start * self.act_dim..(start + n) * self.act_dim]))?,
            ])?;
            out.extend_from_slice(outputs["score"].try_extract_tensor::<f32>()?.1);
        }
        Ok(out)
    }
}

/// The CVAE decoder: `(obs, value, z) -> act`.
pub struct Generator {
    session: Session,
    obs_dim: usize,
    act_dim: usize,
    latent_dim: usize,
}

impl Generator {
    pub fn open(path: &Path, obs_dim: usize, act_dim: usize, latent_dim: usize, options: RuntimeOptions) -> Result<Self> {
        let session = open(path, options)?;
        check_signature(&session, path, &[("obs", obs_dim), ("value", 1), ("z", latent_dim)], &[("act", act_dim)])?;
        Ok(Generator { session, obs_dim, act_dim, latent_dim })
    }

    pub fn latent_dim(&self) -> usize {
        self.latent_dim
    }

    pub fn generate(&mut self, obs: &[f32], value: &[f32], z: &[f32]) -> Result<Vec<f32>> {
        let rows = obs.len() / self.obs_dim;
        debug_assert_eq!(value.len(), rows);
        debug_assert_eq!(z.len(), rows * self.latent_dim);
        let (od, ld) = (self.obs_dim, self.latent_dim);
        let mut out = Vec::with_capacity(rows * self.act_dim);
        for start in (0..rows).step_by(ROWS_PER_RUN) {
            let n = ROWS_PER_RUN.min(rows - start);
            let outputs = self.session.run(ort::inputs![
                "obs" => TensorRef::from_array_view(([n, od], &obs[start * od..(start + n) * od]))?,
                "value" => TensorRef::from_array_view(([n, 1usize], &value[start..start + n]))?,
                "z" => TensorRef::from_array_view(([n, ld], &z[start * ld..(start + n) * ld]))?,
            ])?;
            out.extend_from_slice(outputs["act"].try_extract_tensor::<f32>()?.1);
        }
        Ok(out)
    }
}

/// A critic (baselines AS and RFAS): `(obs, act) -> (advantage, q)`.
pub struct Critic {
    session: Session,
    obs_dim: usize,
    act_dim: usize,
}

pub struct CriticOutput {
    pub advantage: Vec<f32>,
    pub q: Vec<f32>,
}

impl Critic {
    pub fn open(path: &Path, obs_dim: usize, act_dim: usize, options: RuntimeOptions) -> Result<Self> {
        let session = open(path, options)?;
        check_signature(&session, path, &[("obs", obs_dim), ("act", act_dim)], &[("advantage", 1), ("q", 1)])?;
        Ok(Critic { session, obs_dim, act_dim })
    }

    pub fn evaluate(&mut self, obs: &[f32], act: &[f32]) -> Result<CriticOutput> {
        let rows = obs.len() / self.obs_dim;
        let (od, ad) = (self.obs_dim, self.act_dim);
        let mut out = CriticOutput { advantage: Vec::with_capacity(rows), q: Vec::with_capacity(rows) };
        for start in (0..rows).step_by(ROWS_PER_RUN) {
            let n = ROWS_PER_RUN.min(rows - start);
            let outputs = self.session.run(ort::inputs![
                "obs" => TensorRef::from_array_view(([n, od], &obs[start * od..(start + n) * od]))?,
                "act" => TensorRef::from_array_view(([n, ad], &act[start * ad..(start + n) * ad]))?,
            ])?;
            out.advantage.extend_from_slice(outputs["advantage"].try_extract_tensor::<f32>()?.1);
            out.q.extend_from_slice(outputs["q"].try_extract_tensor::<f32>()?.1);
        }
        Ok(out)
    }
}

/// The scorer and generator of a bundle, opened together (one set per worker thread).
pub struct Models {
    pub scorer: Scorer,
    pub generator: Generator,
    /// The reward critic, opened only for attacks that optimise against it.
    pub critic: Option<Critic>,
}

impl Models {
    pub fn open(bundle: &LoadedBundle, options: RuntimeOptions) -> Result<Self> {
        let m = &bundle.manifest;
        Ok(Models {
            scorer: Scorer::open(&bundle.path_of(bundle::SCORER_FILE), m.obs_dim, m.act_dim, options)?,
            generator: Generator::open(&bundle.path_of(bundle::GENERATOR_FILE), m.obs_dim, m.act_dim, m.latent_dim, options)?,
            critic: None,
        })
    }

    /// Opens a critic of the bundle, with a clear error when the bundle lacks it.
    pub fn open_critic(bundle: &LoadedBundle, file: &str, options: RuntimeOptions) -> Result<Critic> {
        if !bundle.has(file) {
            let flag = if file == bundle::CRITIC_REWARD_FILE { "reward" } else { "scorer" };
            return Err(crate::error::Error::bundle(
                &bundle.dir,
                format!("has no {file}; train it with `sapa-filter fit ... --critic {flag}` (or `--critic both`)"),
            ));
        }
        let m = &bundle.manifest;
        Critic::open(&bundle.path_of(file), m.obs_dim, m.act_dim, options)
    }
}
