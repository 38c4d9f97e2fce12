//! Running the bundle's ONNX models through ONNX Runtime.
//!
//! Each model is opened once per model thread (`Lanes`): a call's rows are cut into chunks of
//! `ROWS_PER_RUN` and the chunks split between the sessions, which run at the same time, each on
//! one ONNX Runtime thread. `Session::run` takes `&mut self`, so a session belongs to one thread;
//! parallel shards open their own lanes. Opening a model checks it against the model contract
//! (docs/models.md): input and output names, element type and widths.

use std::path::Path;

use ort::session::Session;
use ort::value::TensorRef;

use crate::bundle::{self, LoadedBundle};
use crate::error::{Error, Result};

/// Rows per ONNX Runtime call: small calls keep a 256-wide MLP's activations in L2, and 512-1024
/// rows ran fastest (docs/benchmarks.md, "Design figures").
pub const ROWS_PER_RUN: usize = 1024;

/// Model threads (`--threads`) unless asked otherwise: one per core of a small machine.
pub const DEFAULT_MODEL_THREADS: usize = 2;

/// How the sessions run.
#[derive(Clone, Copy, Debug)]
pub struct RuntimeOptions {
    /// Model threads: sessions opened per model, each with one intra-op thread.
    pub threads: usize,
}

impl Default for RuntimeOptions {
    fn default() -> Self {
        RuntimeOptions { threads: 1 }
    }
}

fn open(path: &Path) -> Result<Session> {
    let env = crate::runtime::environment()?;
    let builder = Session::builder(env)?;
    // One intra-op thread, no spinning: parallelism comes from the lanes, and between model calls
    // the pipeline does its own work (decoding, patching, encoding) on the same cores.
    let builder = builder.with_intra_threads(1).map_err(|e| Error::Runtime(e.to_string()))?;
    let mut builder =
        builder.with_intra_op_spinning(false).map_err(|e| Error::Runtime(e.to_string()))?;
    builder.commit_from_file(path).map_err(|e| {
        Error::bundle(
            path.parent().unwrap_or(path),
            format!("{} cannot be loaded by ONNX Runtime: {e}", path.display()),
        )
    })
}

/// One model opened once per model thread. Why not one session with several intra-op threads:
/// for these small MLPs, one-thread sessions on small chunks ran faster (docs/benchmarks.md,
/// "Design figures"). Each row's output does not depend on which chunk or session computed it,
/// so the split never changes results.
struct Lanes {
    sessions: Vec<Session>,
}

impl Lanes {
    fn open(path: &Path, options: RuntimeOptions) -> Result<Self> {
        let sessions =
            (0..options.threads.max(1)).map(|_| open(path)).collect::<Result<Vec<_>>>()?;
        Ok(Lanes { sessions })
    }

    fn session(&self) -> &Session {
        &self.sessions[0]
    }

    /// Runs `run(session, start, n)` over `rows` rows in chunks of `ROWS_PER_RUN`, contiguous runs
    /// of chunks per session, and returns each chunk's output in row order.
    fn map_chunks<R: Send>(
        &mut self,
        rows: usize,
        run: impl Fn(&mut Session, usize, usize) -> Result<R> + Sync,
    ) -> Result<Vec<R>> {
        let chunks = rows.div_ceil(ROWS_PER_RUN);
        let lanes = self.sessions.len().min(chunks);
        let part = |session: &mut Session, first: usize, last: usize| -> Result<Vec<R>> {
            (first..last)
                .map(|c| {
                    let start = c * ROWS_PER_RUN;
                    run(session, start, ROWS_PER_RUN.min(rows - start))
                })
                .collect()
        };
        if lanes <= 1 {
            return part(&mut self.sessions[0], 0, chunks);
        }
        let parts: Vec<Result<Vec<R>>> = std::thread::scope(|scope| {
            let handles: Vec<_> = self.sessions[..lanes]
                .iter_mut()
                .enumerate()
                .map(|(i, session)| {
                    let part = &part;
                    scope.spawn(move || part(session, i * chunks / lanes, (i + 1) * chunks / lanes))
                })
                .collect();
            handles.into_iter().map(|h| h.join().expect("a model thread panicked")).collect()
        });
        let mut out = Vec::with_capacity(chunks);
        for part in parts {
            out.extend(part?);
        }
        Ok(out)
    }
}

/// Checks that a session has exactly the given inputs and outputs, as float `[N, width]`.
fn check_signature(
    session: &Session,
    path: &Path,
    inputs: &[(&str, usize)],
    outputs: &[(&str, usize)],
) -> Result<()> {
    let describe = |list: &[(&str, usize)]| {
        list.iter().map(|(n, w)| format!("{n} [N, {w}]")).collect::<Vec<_>>().join(", ")
    };
    let check = |kind: &str,
                 actual: &[ort::value::Outlet],
                 expected: &[(&str, usize)]|
     -> Result<()> {
        for (name, width) in expected {
            let Some(outlet) = actual.iter().find(|o| o.name() == *name) else {
                return Err(Error::bundle(
                    path.parent().unwrap_or(path),
                    format!(
                        "{} has no {kind} '{name}' (expected {}; found {})",
                        path.display(),
                        describe(expected),
                        actual.iter().map(|o| o.name().to_string()).collect::<Vec<_>>().join(", ")
                    ),
                ));
            };
            let ty = outlet.dtype().tensor_type();
            let shape = outlet.dtype().tensor_shape();
            let ok = ty == Some(ort::value::TensorElementType::Float32)
                && shape.is_some_and(|s| s.len() == 2 && (s[1] == *width as i64 || s[1] < 0));
            if !ok {
                return Err(Error::bundle(
                    path.parent().unwrap_or(path),
                    format!(
                        "{} {kind} '{name}' must be float32 [N, {width}], found {:?}",
                        path.display(),
                        outlet.dtype()
                    ),
                ));
            }
        }
        if kind == "input" && actual.len() != expected.len() {
            return Err(Error::bundle(
                path.parent().unwrap_or(path),
                format!("{} must take exactly {}", path.display(), describe(expected)),
            ));
        }
        Ok(())
    };
    check("input", session.inputs(), inputs)?;
    check("output", session.outputs(), outputs)
}

/// Runs an `(obs, act) -> [N, 1]` model over row-major inputs and returns its output `name`.
fn one_output(
    lanes: &mut Lanes,
    (od, ad): (usize, usize),
    obs: &[f32],
    act: &[f32],
    name: &str,
) -> Result<Vec<f32>> {
    let rows = obs.len() / od;
    debug_assert_eq!(act.len(), rows * ad);
    let chunks = lanes.map_chunks(rows, |session, start, n| {
        let outputs = session.run(ort::inputs![
            "obs" => TensorRef::from_array_view(([n, od], &obs[start * od..(start + n) * od]))?,
            "act" => TensorRef::from_array_view(([n, ad], &act[start * ad..(start + n) * ad]))?,
        ])?;
        Ok(outputs[name].try_extract_tensor::<f32>()?.1.to_vec())
    })?;
    Ok(chunks.concat())
}

/// The scorer F: `(obs, act) -> score` in (0, 1).
pub struct Scorer {
    lanes: Lanes,
    obs_dim: usize,
    act_dim: usize,
}

impl Scorer {
    pub fn open(
        path: &Path,
        obs_dim: usize,
        act_dim: usize,
        options: RuntimeOptions,
    ) -> Result<Self> {
        let lanes = Lanes::open(path, options)?;
        check_signature(
            lanes.session(),
            path,
            &[("obs", obs_dim), ("act", act_dim)],
            &[("score", 1)],
        )?;
        Ok(Scorer { lanes, obs_dim, act_dim })
    }

    /// Scores `rows` pairs; `obs` and `act` are row-major.
    pub fn score(&mut self, obs: &[f32], act: &[f32]) -> Result<Vec<f32>> {
        one_output(&mut self.lanes, (self.obs_dim, self.act_dim), obs, act, "score")
    }
}

/// The CVAE decoder: `(obs, value, z) -> act`.
pub struct Generator {
    lanes: Lanes,
    obs_dim: usize,
    act_dim: usize,
    latent_dim: usize,
}

impl Generator {
    pub fn open(
        path: &Path,
        obs_dim: usize,
        act_dim: usize,
        latent_dim: usize,
        options: RuntimeOptions,
    ) -> Result<Self> {
        let lanes = Lanes::open(path, options)?;
        check_signature(
            lanes.session(),
            path,
            &[("obs", obs_dim), ("value", 1), ("z", latent_dim)],
            &[("act", act_dim)],
        )?;
        Ok(Generator { lanes, obs_dim, act_dim, latent_dim })
    }

    pub fn latent_dim(&self) -> usize {
        self.latent_dim
    }

    pub fn generate(&mut self, obs: &[f32], value: &[f32], z: &[f32]) -> Result<Vec<f32>> {
        let rows = obs.len() / self.obs_dim;
        debug_assert_eq!(value.len(), rows);
        debug_assert_eq!(z.len(), rows * self.latent_dim);
        let (od, ld) = (self.obs_dim, self.latent_dim);
        let chunks = self.lanes.map_chunks(rows, |session, start, n| {
            let outputs = session.run(ort::inputs![
                "obs" => TensorRef::from_array_view(([n, od], &obs[start * od..(start + n) * od]))?,
                "value" => TensorRef::from_array_view(([n, 1usize], &value[start..start + n]))?,
                "z" => TensorRef::from_array_view(([n, ld], &z[start * ld..(start + n) * ld]))?,
            ])?;
            Ok(outputs["act"].try_extract_tensor::<f32>()?.1.to_vec())
        })?;
        let out = chunks.concat();
        debug_assert_eq!(out.len(), rows * self.act_dim);
        Ok(out)
    }
}

/// A critic (baselines AS and RFAS): `(obs, act) -> (advantage, q)`.
pub struct Critic {
    lanes: Lanes,
    obs_dim: usize,
    act_dim: usize,
}

pub struct CriticOutput {
    pub advantage: Vec<f32>,
    pub q: Vec<f32>,
}

impl Critic {
    pub fn open(
        path: &Path,
        obs_dim: usize,
        act_dim: usize,
        options: RuntimeOptions,
    ) -> Result<Self> {
        let lanes = Lanes::open(path, options)?;
        check_signature(
            lanes.session(),
            path,
            &[("obs", obs_dim), ("act", act_dim)],
            &[("advantage", 1), ("q", 1)],
        )?;
        Ok(Critic { lanes, obs_dim, act_dim })
    }

    pub fn evaluate(&mut self, obs: &[f32], act: &[f32]) -> Result<CriticOutput> {
        let rows = obs.len() / self.obs_dim;
        let (od, ad) = (self.obs_dim, self.act_dim);
        let chunks = self.lanes.map_chunks(rows, |session, start, n| {
            let outputs = session.run(ort::inputs![
                "obs" => TensorRef::from_array_view(([n, od], &obs[start * od..(start + n) * od]))?,
                "act" => TensorRef::from_array_view(([n, ad], &act[start * ad..(start + n) * ad]))?,
            ])?;
            Ok((
                outputs["advantage"].try_extract_tensor::<f32>()?.1.to_vec(),
                outputs["q"].try_extract_tensor::<f32>()?.1.to_vec(),
            ))
        })?;
        let mut out =
            CriticOutput { advantage: Vec::with_capacity(rows), q: Vec::with_capacity(rows) };
        for (advantage, q) in chunks {
            out.advantage.extend(advantage);
            out.q.extend(q);
        }
        Ok(out)
    }
}

/// The behaviour model: `(obs, act) -> log_prob`, log p(a | s) of the data's actions.
pub struct Behaviour {
    lanes: Lanes,
    obs_dim: usize,
    act_dim: usize,
}

impl Behaviour {
    pub fn open(
        path: &Path,
        obs_dim: usize,
        act_dim: usize,
        options: RuntimeOptions,
    ) -> Result<Self> {
        let lanes = Lanes::open(path, options)?;
        check_signature(
            lanes.session(),
            path,
            &[("obs", obs_dim), ("act", act_dim)],
            &[("log_prob", 1)],
        )?;
        Ok(Behaviour { lanes, obs_dim, act_dim })
    }

    pub fn log_prob(&mut self, obs: &[f32], act: &[f32]) -> Result<Vec<f32>> {
        one_output(&mut self.lanes, (self.obs_dim, self.act_dim), obs, act, "log_prob")
    }
}

/// The scorer and generator of a bundle, opened together (one set per worker thread), and its
/// behaviour model where it has one. Critics belong to the selector or rewrite that runs them.
pub struct Models {
    pub scorer: Scorer,
    pub generator: Generator,
    pub behaviour: Option<Behaviour>,
}

impl Models {
    pub fn open(bundle: &LoadedBundle, options: RuntimeOptions) -> Result<Self> {
        let m = &bundle.manifest;
        Ok(Models {
            scorer: Scorer::open(
                &bundle.path_of(bundle::SCORER_FILE),
                m.obs_dim,
                m.act_dim,
                options,
            )?,
            generator: Generator::open(
                &bundle.path_of(bundle::GENERATOR_FILE),
                m.obs_dim,
                m.act_dim,
                m.latent_dim,
                options,
            )?,
            behaviour: if bundle.has(bundle::BEHAVIOUR_FILE) {
                Some(Behaviour::open(
                    &bundle.path_of(bundle::BEHAVIOUR_FILE),
                    m.obs_dim,
                    m.act_dim,
                    options,
                )?)
            } else {
                None
            },
        })
    }

    /// Opens a critic of the bundle, with a clear error when the bundle lacks it.
    pub fn open_critic(
        bundle: &LoadedBundle,
        file: &str,
        options: RuntimeOptions,
    ) -> Result<Critic> {
        if !bundle.has(file) {
            let flag = if file == bundle::CRITIC_REWARD_FILE { "reward" } else { "scorer" };
            return Err(crate::error::Error::bundle(
                &bundle.dir,
                format!(
                    "has no {file}; train it with `sapa-filter fit ... --critic {flag}` (or `--critic both`)"
                ),
            ));
        }
        let m = &bundle.manifest;
        Critic::open(&bundle.path_of(file), m.obs_dim, m.act_dim, options)
    }

    /// Opens the bundle's behaviour model, with a clear error when the bundle lacks it.
    pub fn open_behaviour(bundle: &LoadedBundle, options: RuntimeOptions) -> Result<Behaviour> {
        if !bundle.has(bundle::BEHAVIOUR_FILE) {
            return Err(crate::error::Error::bundle(
                &bundle.dir,
                format!(
                    "has no {}; refit it with this version's `sapa-filter fit` (which trains it by default)",
                    bundle::BEHAVIOUR_FILE
                ),
            ));
        }
        let m = &bundle.manifest;
        Behaviour::open(&bundle.path_of(bundle::BEHAVIOUR_FILE), m.obs_dim, m.act_dim, options)
    }
}
