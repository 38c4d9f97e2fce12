//! Rewriting key actions: one file per rewrite behind the [`Rewrite`] trait.
//!
//! - [`cvae`](CvaeRewrite), the paper's: decode K candidates conditioned on a low phi, keep the
//!   one the scorer likes least;
//! - [`box`](BoxRewrite): the same K plus K uniform draws inside the action bounds;
//! - [`flip`](FlipRewrite): mirror through the centre of the bounds and push to the far bound;
//! - RIQL's corruption ([`RandomCorruption`], [`AdversarialCorruption`]), the rewrite of its peer
//!   attacks, which `--selector riql-*` chooses together with its own selection;
//! - [`remap`](RemapRewrite): one offset added to every rewritten action, fitted on the
//!   reference sample to lower the objective (the region attack's consistent rewrite);
//! - [`proposed`](ProposedRewrite): candidates from `--propose cvae|neighbours`, the one
//!   kept by `--objective score|value` (neighbour search over the bundle's reference sample in
//!   [`neighbours`]).
//!
//! Every rewrite clips to the bounds and draws only from the keyed randomness of
//! [`crate::randomness`], so its output does not depend on how targets are batched. A new
//! rewrite is a file here implementing [`Rewrite`] plus one arm in [`RewriteKind::build`].

mod r#box;
mod corruption;
mod cvae;
mod flip;
pub mod neighbours;
mod proposed;
pub mod remap;

use clap::ValueEnum;
use serde::Serialize;

use crate::bundle::{self, Bundle, LoadedBundle};
use crate::error::Result;
use crate::randomness::TrajectoryRng;
use crate::scoring::{Models, RuntimeOptions};

pub use r#box::BoxRewrite;
pub use corruption::{AdversarialCorruption, RandomCorruption};
pub use cvae::CvaeRewrite;
pub use flip::FlipRewrite;
pub use neighbours::{NeighbourIndex, SearchKind};
pub use proposed::{
    CvaeProposal, DEFAULT_PLAUSIBILITY_QUANTILE, DEFAULT_Z_MAX, NeighbourProposal, NudgeProposal,
    Objective, ObjectiveModel, Proposal, Propose, ProposedRewrite, choose, nudge_box,
};
pub use remap::RemapRewrite;

/// K: candidate actions decoded per key action (`-k`).
pub const DEFAULT_CANDIDATES: usize = 8;
/// Quantile of phi on the training data whose value conditions the generator (`--value-quantile`).
pub const DEFAULT_VALUE_QUANTILE: f64 = 0.05;
/// RIQL's corruption range r, in standard deviations of each action dimension (`--corruption-range`).
pub const DEFAULT_CORRUPTION_RANGE: f32 = 1.0;

/// The rewrites a user chooses with `--rewrite`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, ValueEnum, Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RewriteMode {
    /// The paper's rewrite: lowest-scoring of K CVAE candidates decoded at a low phi.
    #[default]
    Cvae,
    /// K CVAE candidates plus K uniform draws in the action bounds; the lowest-scoring is kept.
    Box,
    /// Each dimension pushed to the bound farthest from the original (a blunt yardstick).
    Flip,
    /// The same offset added to every rewritten action (r = --corruption-range standard
    /// deviations), fitted on the reference sample to lower --objective while staying plausible.
    Remap,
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
    /// The proposed rewrites: candidates from `propose`, the lowest `objective` kept.
    Proposed {
        propose: Propose,
        objective: Objective,
    },
    /// One offset for every rewritten action, fitted to lower `objective`.
    Remap {
        objective: Objective,
    },
}

impl RewriteKind {
    /// The rewrite of `--rewrite mode` (the remap keeps `--objective`'s value).
    pub fn from_mode(mode: RewriteMode, objective: Objective) -> Self {
        match mode {
            RewriteMode::Cvae => RewriteKind::Cvae,
            RewriteMode::Box => RewriteKind::Box,
            RewriteMode::Flip => RewriteKind::Flip,
            RewriteMode::Remap => RewriteKind::Remap { objective },
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            RewriteKind::Cvae => "cvae",
            RewriteKind::Box => "box",
            RewriteKind::Flip => "flip",
            RewriteKind::RiqlRandom => "riql-random",
            RewriteKind::RiqlAdversarial => "riql-adversarial",
            RewriteKind::Proposed { propose: Propose::Cvae, objective: Objective::Score } => {
                "gated-cvae/score"
            }
            RewriteKind::Proposed { propose: Propose::Cvae, objective: Objective::Value } => {
                "gated-cvae/value"
            }
            RewriteKind::Proposed { propose: Propose::Neighbours, objective: Objective::Score } => {
                "neighbours/score"
            }
            RewriteKind::Proposed { propose: Propose::Neighbours, objective: Objective::Value } => {
                "neighbours/value"
            }
            RewriteKind::Proposed { propose: Propose::Nudge, objective: Objective::Score } => {
                "nudge/score"
            }
            RewriteKind::Proposed { propose: Propose::Nudge, objective: Objective::Value } => {
                "nudge/value"
            }
            RewriteKind::Remap { objective: Objective::Score } => "remap/score",
            RewriteKind::Remap { objective: Objective::Value } => "remap/value",
        }
    }

    /// K when `-k` is not given: 8 for the paper's rewrites, each proposal's own for the proposals.
    pub fn default_candidates(self) -> usize {
        match self {
            RewriteKind::Proposed { propose, .. } => propose.default_candidates(),
            _ => DEFAULT_CANDIDATES,
        }
    }

    /// Whether this is RIQL's corruption (whose strength is `--corruption-range`).
    pub fn is_corruption(self) -> bool {
        matches!(self, RewriteKind::RiqlRandom | RewriteKind::RiqlAdversarial)
    }

    /// Whether `--corruption-range` sets how far this rewrite moves an action (RIQL's
    /// corruption and the nudge proposals, both of which need the bundle's action_std).
    pub fn uses_range(self) -> bool {
        self.is_corruption()
            || matches!(
                self,
                RewriteKind::Proposed { propose: Propose::Nudge, .. } | RewriteKind::Remap { .. }
            )
    }

    /// The critic file this rewrite optimises against, if any.
    pub fn critic_file(self) -> Option<&'static str> {
        match self {
            RewriteKind::RiqlAdversarial => Some(bundle::CRITIC_REWARD_FILE),
            RewriteKind::Proposed { objective: Objective::Value, .. }
            | RewriteKind::Remap { objective: Objective::Value } => {
                Some(bundle::CRITIC_SCORER_FILE)
            }
            _ => None,
        }
    }

    /// The rewrite of one worker: rewrites that run a model of their own (the adversarial
    /// corruption's critic) open their own session, as selectors do.
    pub fn build(
        self,
        settings: &RewriteSettings,
        bundle: &LoadedBundle,
        runtime: RuntimeOptions,
    ) -> Result<Box<dyn Rewrite>> {
        let s = settings.clone();
        Ok(match self {
            RewriteKind::Cvae => Box::new(CvaeRewrite {
                candidates: s.candidates,
                low_value: s.low_value,
                bounds: s.bounds,
            }),
            RewriteKind::Box => Box::new(BoxRewrite {
                cvae: CvaeRewrite {
                    candidates: s.candidates,
                    low_value: s.low_value,
                    bounds: s.bounds,
                },
            }),
            RewriteKind::Flip => Box::new(FlipRewrite { bounds: s.bounds }),
            RewriteKind::RiqlRandom => Box::new(RandomCorruption {
                range: s.corruption_range,
                std: s.action_std,
                bounds: s.bounds,
            }),
            RewriteKind::RiqlAdversarial => Box::new(AdversarialCorruption {
                range: s.corruption_range,
                std: s.action_std,
                bounds: s.bounds,
                critic: Models::open_critic(bundle, bundle::CRITIC_REWARD_FILE, runtime)?,
            }),
            RewriteKind::Proposed { propose, objective } => Box::new(ProposedRewrite {
                proposal: match propose {
                    Propose::Cvae => Box::new(CvaeProposal {
                        candidates: s.candidates,
                        low_value: s.low_value,
                        z_max: s.z_max,
                        bounds: s.bounds.clone(),
                        gate: match s.plausibility_threshold {
                            Some(threshold) => {
                                Some((Models::open_behaviour(bundle, runtime)?, threshold))
                            }
                            None => None,
                        },
                    }),
                    Propose::Neighbours => Box::new(NeighbourProposal {
                        candidates: s.candidates,
                        index: s.neighbours.clone().ok_or_else(|| {
                            crate::Error::Usage(
                                "--propose neighbours needs the bundle's reference sample".into(),
                            )
                        })?,
                    }),
                    Propose::Nudge => Box::new(NudgeProposal {
                        candidates: s.candidates,
                        range: s.corruption_range,
                        action_std: s.action_std,
                        bounds: s.bounds.clone(),
                    }),
                },
                objective: ObjectiveModel::open(objective, bundle, runtime)?,
                bounds: s.bounds,
            }),
            RewriteKind::Remap { objective } => Box::new(RemapRewrite {
                offset: s.remap_offset.clone().ok_or_else(|| {
                    crate::Error::Usage("--rewrite remap needs the run's fitted offset".into())
                })?,
                bounds: s.bounds,
                objective: ObjectiveModel::open(objective, bundle, runtime)?,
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
    /// The target's [`crate::randomness::trajectory_id`] (neighbours come from other ones).
    pub trajectory: u64,
}

/// New actions for a list of targets, row-major, and each one's score under the scorer F.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Rewritten {
    pub actions: Vec<f32>,
    pub scores: Vec<f32>,
    /// Each new action's value of the rewrite's objective, where that is not the scorer (then
    /// it is `scores`) and the rewrite computed it while choosing; empty otherwise.
    pub objective: Vec<f32>,
    /// Each new action's behaviour log_prob, where the rewrite computed it (gated proposals);
    /// empty otherwise. The run summary reuses both instead of running the models again.
    pub log_prob: Vec<f32>,
}

pub trait Rewrite: Send {
    /// New actions for `targets`, in their order. `models` are the worker's scorer and generator.
    fn rewrite(&mut self, models: &mut Models, targets: &[Target]) -> Result<Rewritten>;

    /// What the rewrite minimises, for `act` at `obs` (row-major): the run summary reports its
    /// mean before and after. Default: the scorer F, the paper's objective.
    fn objective(&mut self, models: &mut Models, obs: &[f32], act: &[f32]) -> Result<Vec<f32>> {
        models.scorer.score(obs, act)
    }

    fn objective_name(&self) -> &'static str {
        "scorer F"
    }

    /// Whether [`Rewrite::objective`] is the scorer F (so the scores already computed are it).
    fn objective_is_score(&self) -> bool {
        true
    }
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
    /// r of RIQL's corruption and of the nudge box, in standard deviations of each dimension.
    pub corruption_range: f32,
    /// The dataset's per-dimension action standard deviation (RIQL's corruption, nudges).
    pub action_std: Vec<f32>,
    /// Latent truncation of the cvae proposal.
    pub z_max: f32,
    /// The clean data's log_prob at `--plausibility-quantile` (None: the bundle has no
    /// behaviour model, and gated proposals are refused before this is built).
    pub plausibility_threshold: Option<f32>,
    /// The reference sample's index, loaded once per run for neighbour proposals.
    pub neighbours: Option<std::sync::Arc<NeighbourIndex>>,
    /// The remap's offset, fitted once per run (`--rewrite remap`).
    pub remap_offset: Option<Vec<f32>>,
}

impl RewriteSettings {
    pub fn new(
        manifest: &Bundle,
        candidates: usize,
        value_quantile: f64,
        corruption_range: f32,
    ) -> Self {
        RewriteSettings {
            candidates: candidates.max(1),
            low_value: manifest.phi.standardised_quantile(value_quantile),
            bounds: Bounds { low: manifest.action_low.clone(), high: manifest.action_high.clone() },
            corruption_range,
            action_std: manifest.action_std.clone(),
            z_max: DEFAULT_Z_MAX,
            plausibility_threshold: manifest
                .behaviour
                .as_ref()
                .map(|b| b.quantile(DEFAULT_PLAUSIBILITY_QUANTILE) as f32),
            neighbours: None,
            remap_offset: None,
        }
    }

    /// The proposals' settings: latent truncation and the gate's quantile.
    pub fn with_proposal(
        mut self,
        manifest: &Bundle,
        z_max: f32,
        plausibility_quantile: f64,
    ) -> Self {
        self.z_max = z_max;
        self.plausibility_threshold =
            manifest.behaviour.as_ref().map(|b| b.quantile(plausibility_quantile) as f32);
        self
    }
}

/// The targets' observations, row-major.
fn observations(targets: &[Target]) -> Vec<f32> {
    targets.iter().flat_map(|t| t.obs.iter().copied()).collect()
}

/// `actions` (one per target) with their scores at the targets' observations.
fn scored(models: &mut Models, targets: &[Target], actions: Vec<f32>) -> Result<Rewritten> {
    let scores = models.scorer.score(&observations(targets), &actions)?;
    Ok(Rewritten { actions, scores, ..Default::default() })
}
