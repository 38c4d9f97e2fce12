//! SQL: the SAPA functions inside DataFusion (feature `sql`).
//!
//! [`register`] adds, for one model bundle, to a `SessionContext`:
//! - `sapa_score(obs, act [, 'advantage'])`: scalar UDF, the scorer F through ONNX Runtime (one
//!   call per batch), or with `'advantage'` the reward-free advantage A_F = Q_F - V_F of
//!   `critic-scorer.onnx` (docs/attack.md);
//! - `sapa_shapley(score) OVER (PARTITION BY episode ORDER BY step)`: window UDF, the windowed
//!   conditional Shapley value phi, with the score process of the session's `score` sequence
//!   (`sql --score advantage` for phi over `sapa_score(obs, act, 'advantage')`). It declares the +-h rows it needs (`get_range`) and supports
//!   bounded execution, so DataFusion plans a `BoundedWindowAggExec` that streams;
//! - `sapa_tss(score) OVER (...)`: the traditional Shapley value x_t - mu, likewise;
//! - `sapa_rewrite(obs, episode, step [, file])`: scalar UDF, the worst-case action of the
//!   paper's rewrite, or of the session's proposal (`sql --propose neighbours --objective value`),
//!   with the filter's keyed randomness (equal to the CLI's choice for the same seed and mode).
//!   `episode` is the episode id; for data delimited by end markers only, it is the trajectory's
//!   number within its file (0, 1, ...) and `file` the file's path relative to the input, as the
//!   CLI keys such trajectories ([`crate::randomness::KeyScope`]);
//! - `sapa_tie(episode, step [, file])`: the filter's keyed tie-break of a step (UInt64), for
//!   `ORDER BY rank DESC, sapa_tie(...) DESC` in a plain-SQL attack;
//! - `sapa_poison(path, budget [, selector [, seed]])`: table function running the filter itself.
//!
//! Every function reuses the library (scoring, shapley, rewrite, pipeline): nothing is forked.
//! `tests/it/sql.rs` and `tests/sql/*.slt` check them, including agreement with the CLI.

pub mod key;
pub(crate) mod poison;
pub mod prompt;
mod score;
pub mod session;
mod shapley;
mod tie;

use std::sync::{Arc, Mutex};

use datafusion::logical_expr::{ScalarUDF, WindowUDF};
use datafusion::prelude::SessionContext;

use crate::bundle::LoadedBundle;
use crate::error::{Error, Result};
use crate::io::layout::{ColumnRoles, LayoutPreset};
use crate::pipeline::AttackSettings;
use crate::pipeline::settings::Resolved;
use crate::rewrite::{Propose, RewriteKind};
use crate::scoring::{Critic, DEFAULT_MODEL_THREADS, Models, RuntimeOptions};

pub use key::FunctionKey;
pub use poison::PoisonFunction;
pub use score::{RewriteUdf, ScoreUdf};
pub use shapley::{ShapleyKind, ShapleyUdwf};

/// Settings shared by the registered functions (the CLI's defaults unless changed).
#[derive(Clone, Debug)]
pub struct SqlOptions {
    /// The attack's settings, as the filter's (`sapa_poison`'s selector and seed arguments
    /// override theirs).
    pub attack: AttackSettings,
    pub threads: usize,
    /// Column roles of the files `sapa_poison` reads.
    pub roles: ColumnRoles,
}

impl Default for SqlOptions {
    fn default() -> Self {
        SqlOptions {
            attack: AttackSettings::default(),
            threads: DEFAULT_MODEL_THREADS,
            roles: LayoutPreset::default().roles(),
        }
    }
}

/// The bundle's models behind one lock: `Session::run` takes `&mut`, and DataFusion calls UDFs
/// from several threads.
pub(crate) struct SharedModels {
    pub models: Mutex<Models>,
    /// The reward-free critic, where the bundle has one (`sapa_score(obs, act, 'advantage')`).
    pub advantage: Option<Mutex<Critic>>,
    pub bundle: LoadedBundle,
    /// The bundle and settings these functions were built for: their identity (equality,
    /// hashing) and, on a cluster, what travels in the plan instead of the models.
    pub key: Arc<FunctionKey>,
}

impl std::fmt::Debug for SharedModels {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SharedModels")
            .field("bundle", &self.bundle.dir)
            .field("key", &self.key)
            .finish()
    }
}

/// One bundle's SAPA scalar and window functions for one set of settings.
pub struct Functions {
    pub scalars: Vec<ScalarUDF>,
    pub windows: Vec<WindowUDF>,
    pub key: Arc<FunctionKey>,
}

impl Functions {
    pub fn scalar(&self, name: &str) -> Option<&ScalarUDF> {
        self.scalars.iter().find(|f| f.name() == name)
    }

    pub fn window(&self, name: &str) -> Option<&WindowUDF> {
        self.windows.iter().find(|f| f.name() == name)
    }
}

/// Registers every SAPA function of `bundle` on `ctx`.
pub fn register(ctx: &SessionContext, bundle: LoadedBundle, options: SqlOptions) -> Result<()> {
    let manifest = key::manifest_sha(&bundle)?;
    let functions = build_functions(
        &bundle,
        &options,
        Arc::new(FunctionKey::new(&bundle, &manifest, &options)),
    )?;
    register_functions(ctx, &functions);
    ctx.register_udtf("sapa_poison", Arc::new(PoisonFunction::new(bundle, options)));
    Ok(())
}

/// Adds the scalar and window functions of `functions` to `ctx` (replacing same-named ones).
pub fn register_functions(ctx: &SessionContext, functions: &Functions) {
    for f in &functions.scalars {
        ctx.register_udf(f.clone());
    }
    for f in &functions.windows {
        ctx.register_udwf(f.clone());
    }
}

/// Builds the scalar and window functions of `bundle` for `options`, opening its models;
/// `key` must describe the same bundle and options (see [`FunctionKey::new`]).
pub fn build_functions(
    bundle: &LoadedBundle,
    options: &SqlOptions,
    key: Arc<FunctionKey>,
) -> Result<Functions> {
    let runtime = RuntimeOptions { threads: options.threads };
    let attack = &options.attack;
    attack.validate()?;
    if attack.propose == Some(Propose::Nudge) {
        // sapa_rewrite(obs, seed, step) is given no action to move.
        return Err(Error::Usage("--propose nudge moves each row's original action, which SQL's sapa_rewrite is not given; use the filter".into()));
    }
    let kind = attack.chosen_rewrite();
    // The filter's resolution: window weights, the ranked sequence's mean, the rewrite's settings.
    let Resolved { weights, mean, rewrite: settings } = attack.resolve(bundle, &kind)?;
    let models = Models::open(bundle, runtime)?;
    let advantage = if bundle.has(crate::bundle::CRITIC_SCORER_FILE) {
        Some(Mutex::new(Models::open_critic(bundle, crate::bundle::CRITIC_SCORER_FILE, runtime)?))
    } else {
        None
    };
    let shared = Arc::new(SharedModels {
        models: Mutex::new(models),
        advantage,
        bundle: bundle.clone(),
        key: key.clone(),
    });
    // Built once here so that a missing critic or behaviour model is refused at registration
    // (the remap is fitted per run, by sapa_poison; sapa_rewrite refuses it).
    if !matches!(kind, RewriteKind::Remap { .. }) {
        drop(kind.build(&settings, bundle, runtime)?);
    }
    Ok(Functions {
        scalars: vec![
            ScalarUDF::from(ScoreUdf::new(shared.clone())),
            ScalarUDF::from(RewriteUdf::new(shared.clone(), kind, settings, attack.seed)),
            ScalarUDF::from(tie::TieUdf::new(attack.seed, key.clone())),
        ],
        windows: vec![
            WindowUDF::from(ShapleyUdwf::new(
                ShapleyKind::Conditional(Arc::new(weights)),
                mean,
                key.clone(),
            )),
            WindowUDF::from(ShapleyUdwf::new(ShapleyKind::Traditional, mean, key.clone())),
        ],
        key,
    })
}

/// The key of a SAPA scalar function (`None` for any other function).
pub fn key_of_udf(udf: &ScalarUDF) -> Option<Arc<FunctionKey>> {
    let inner = udf.inner();
    if let Some(f) = inner.downcast_ref::<ScoreUdf>() {
        return Some(f.key());
    }
    if let Some(f) = inner.downcast_ref::<RewriteUdf>() {
        return Some(f.key());
    }
    inner.downcast_ref::<tie::TieUdf>().map(|f| f.key())
}

/// The key of a SAPA window function (`None` for any other function).
pub fn key_of_udwf(udwf: &WindowUDF) -> Option<Arc<FunctionKey>> {
    udwf.inner().downcast_ref::<ShapleyUdwf>().map(|f| f.key())
}

pub(crate) fn df_error(e: Error) -> datafusion::error::DataFusionError {
    datafusion::error::DataFusionError::External(Box::new(e))
}
