//! Rewriting key actions (SPEC section 5): one file per rewrite behind the [`Rewrite`] trait.
//!
//! - [`cvae`](CvaeRewrite), the paper's: decode K candidates conditioned on a low phi, keep the
//!   one the scorer likes least;
//! - [`box`](BoxRewrite): the same K plus K uniform draws inside the action bounds;
//! - [`flip`](FlipRewrite): mirror through the centre of the bounds and push to the far bound;
//! - RIQL's corruption ([`RandomCorruption`], [`AdversarialCorruption`]), the rewrite of its peer
//!   attacks, which `--selector riql-*` chooses together with its own selection.
//!
//! Every rewrite clips to the bounds and draws only from the keyed randomness of
//! [`crate::randomness`], so its output does not depend on how targets are batched. A new
//! rewrite is a file here implementing [`Rewrite`] plus one arm in [`RewriteKind::build`].

mod r#box;
mod corruption;
mod cvae;
mod flip;

use clap::ValueEnum;
use serde::Serialize;

use crate::bundle::{self, Bundle, LoadedBundle};
use crate::error::Result;
use crate::randomness::TrajectoryRng;
use crate::scoring::{Models, RuntimeOptions};

pub use corruption::{AdversarialCorruption, RandomCorruption};
pub use cvae::CvaeRewrite;
pub use flip::FlipRewrite;
pub use r#box::BoxRewrite;

/// K: candidate actions decoded per key action (`-k`).
pub const DEFAULT_CANDIDATES: usize = 8;
/// Quantile of phi on the training data whose value conditions the generator (`--value-quantile`).
pub const DEFAULT_VALUE_QUANTILE: f64 = 0.05;
/// RIQL's corruption range r, in standard deviations of each action dimension (`--corruption-range`).
pub const DEFAULT_CORRUPTION_RANGE: f32 = 1.0;

/// The rewrites a user chooses with `--rewrite`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum RewriteMode {
    /// The paper's rewrite: lowest-scoring of K CVAE candidates decoded at a low phi.
    #[default]
    Cvae,
    /// K CVAE candidates plus K uniform draws in the action bounds; the lowest-scoring is kept.
    Box,
    /// Each dimension pushed to the bound farthest from the original (a blunt yardstick).
    Flip,
}

/// Which rewrite a run applies: the user's `--rewrite`, or a peer attack's own corruption.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum RewriteKind {
    Cvae,
    Box,
    Flip,
    /// RIQL's random corruption: a + U(-r, r) * std(a) per dimension.
    RiqlRandom,
    /// RIQL's adversarial corruption: within +-r * std(a), minimise the reward critic's Q.
    RiqlAdversarial,
}

impl From<RewriteMode> for RewriteKind {
    fn from(mode: RewriteMode) -> Self {
        match mode {
            RewriteMode::Cvae => RewriteKind::Cvae,
            RewriteMode::Box => RewriteKind::Box,
            RewriteMode::Flip => RewriteKind::Flip,
        }
    }
}

impl RewriteKind {
    pub fn name(self) -> &'static str {
        match self {
            RewriteKind::Cvae => "cvae",
            RewriteKind::Box => "box",
            RewriteKind::Flip => "flip",
            RewriteKind::RiqlRandom => "riql-random",
            RewriteKind::RiqlAdversarial => "riql-adversarial",
        }
    }

    /// Whether this is RIQL's corruption (whose strength is `--corruption-range`).
    pub fn is_corruption(self) -> bool {
        matches!(self, RewriteKind::RiqlRandom | RewriteKind::RiqlAdversarial)
    }

    /// The critic file this rewrite optimises against, if any.
    pub fn critic_file(self) -> Option<&'static str> {
        (self == RewriteKind::RiqlAdversarial).then_some(bundle::CRITIC_REWARD_FILE)
    }

    /// The rewrite of one worker: rewrites that run a model of their own (the adversarial
    /// corruption's critic) open their own session, as selectors do.
    pub fn build(self, settings: &RewriteSettings, bundle: &LoadedBundle, runtime: RuntimeOptions) -> Result<Box<dyn Rewrite>> {
        let s = settings.clone();
        Ok(match self {
            RewriteKind::Cvae => Box::new(CvaeRewrite { candidates: s.candidates, low_value: s.low_value, bounds: s.bounds }),
            RewriteKind::Box => Box::new(BoxRewrite { cvae: CvaeRewrite { candidates: s.candidates, low_value: s.low_value, bounds: s.bounds } }),
            RewriteKind::Flip => Box::new(FlipRewrite { bounds: s.bounds }),
            RewriteKind::RiqlRandom => Box::new(RandomCorruption { range: s.corruption_range, std: s.action_std, bounds: s.bounds }),
            RewriteKind::RiqlAdversarial => Box::new(AdversarialCorruption {
                range: s.corruption_range,
                std: s.action_std,
                bounds: s.bounds,
                critic: Models::open_critic(bundle, bundle::CRITIC_REWARD_FILE, runtime)?,
            }),
        })
    }
}

/// One selected step to rewrite.
pub struct Target<'a> {
    pub obs: &'a [f32],
    /// The original action (empty where the caller has none, as `sapa_rewrite` in SQL).
    pub act: &'a [f32],
    pub rng: &'a TrajectoryRng,
    pub step: u64,
}

/// New actions for a list of targets, row-major, and each one's score under the scorer F.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Rewritten {
    pub actions: Vec<f32>,
    pub scores: Vec<f32>,
}

pub trait Rewrite: Send {
    /// New actions for `targets`, in their order. `models` are the worker's scorer and generator.
    fn rewrite(&mut self, models: &mut Models, targets: &[Target]) -> Result<Rewritten>;
}

/// The action bounds every rewrite clips to (from the bundle).
#[derive(Clone, Debug, PartialEq)]
pub struct Bounds {
    pub low: Vec<f32>,
    pub high: Vec<f32>,
}

impl Bounds {
    fn dims(&self) -> usize {
        self.low.len()
    }
}

/// Everything the rewrites read, resolved once from the options and the bundle.
#[derive(Clone, Debug)]
pub struct RewriteSettings {
    /// K candidates (cvae, box).
    pub candidates: usize,
    /// Standardised phi that conditions the decoder (cvae, box).
    pub low_value: f32,
    pub bounds: Bounds,
    /// r of RIQL's corruption, in standard deviations of each dimension.
    pub corruption_range: f32,
    /// The dataset's per-dimension action standard deviation (RIQL's corruption).
    pub action_std: Vec<f32>,
}

impl RewriteSettings {
    pub fn new(manifest: &Bundle, candidates: usize, value_quantile: f64, corruption_range: f32) -> Self {
        RewriteSettings {
            candidates: candidates.max(1),
            low_value: manifest.phi.standardised_quantile(value_quantile),
            bounds: Bounds { low: manifest.action_low.clone(), high: manifest.action_high.clone() },
            corruption_range,
            action_std: manifest.action_std.clone(),
        }
    }
}

/// The targets' observations, row-major.
fn observations(targets: &[Target]) -> Vec<f32> {
    targets.iter().flat_map(|t| t.obs.iter().copied()).collect()
}

/// `actions` (one per target) with their scores at the targets' observations.
fn scored(models: &mut Models, targets: &[Target], actions: Vec<f32>) -> Result<Rewritten> {
    let scores = models.scorer.score(&observations(targets), &actions)?;
    Ok(Rewritten { actions, scores })
}
