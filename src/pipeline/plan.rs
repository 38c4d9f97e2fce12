//! Building a run's plan: the attack (selection and rewrite), checked against the options and
//! the bundle once, before any data is read; and what each worker opens from it.

use serde_json::json;

use super::options::{FilterOptions, Scope, Summary};
use super::settings::Resolved;
use crate::bundle;
use crate::bundle::LoadedBundle;
use crate::error::{Error, Result};
use crate::io::reader::Shard;
use crate::rewrite::{Propose, Rewrite, RewriteKind, RewriteSettings};
use crate::scoring::{Critic, Models, RuntimeOptions};
use crate::selection::{ScoreSequence, Selector, SelectorContext, SelectorKind};
use crate::shapley::ShapleyWeights;

/// What a run does to a dataset: how it picks the key actions and how it rewrites them. A peer
/// attack that brings its own rewrite (RIQL's corruption) is resolved here and nowhere else.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Attack {
    pub selector: SelectorKind,
    pub rewrite: RewriteKind,
    /// `--scope`, except for a selector that picks from the whole dataset (the region).
    pub scope: Scope,
}

impl Attack {
    pub fn from_options(options: &FilterOptions) -> Self {
        let selector = options.attack.selector;
        // RIQL's selectors bring their own corruption (`SelectorKind::brings_own_rewrite`).
        let rewrite = match selector {
            SelectorKind::RiqlRandom => RewriteKind::RiqlRandom,
            SelectorKind::RiqlAdversarial => RewriteKind::RiqlAdversarial,
            _ => options.attack.chosen_rewrite(),
        };
        let scope = if selector.is_global() { Scope::Dataset } else { options.scope };
        Attack { selector, rewrite, scope }
    }

    /// Whether the selector ranks the `--score` sequence (the others ignore it).
    fn ranks_sequence(&self) -> bool {
        matches!(self.selector, SelectorKind::Sapa | SelectorKind::Tss | SelectorKind::Region)
    }

    /// Refuses an attack that the scope or the bundle cannot carry, with the reason.
    fn check(&self, options: &FilterOptions, bundle: &LoadedBundle) -> Result<()> {
        for file in [self.selector.critic_file(), self.rewrite.critic_file()].into_iter().flatten()
        {
            if !bundle.has(file) {
                // Says which `fit --critic` trains the missing file.
                Models::open_critic(bundle, file, RuntimeOptions::default())?;
            }
        }
        if self.scope == Scope::Dataset && !self.selector.supports_dataset_scope() {
            return Err(Error::Usage(format!(
                "--selector {} picks each transition independently; --scope dataset does not apply",
                self.selector.name()
            )));
        }
        let manifest = &bundle.manifest;
        // (A bundle without the advantage's statistics is refused by `AttackSettings::resolve`.)
        if options.attack.score == ScoreSequence::Advantage && !self.ranks_sequence() {
            return Err(Error::Usage(format!(
                "--score advantage is the sequence of sapa, tss and region; --selector {} does not rank it",
                self.selector.name()
            )));
        }
        if let RewriteKind::Proposed { propose, .. } = self.rewrite {
            match propose {
                // Opening says which `fit` trains the missing model (the critics' pattern above).
                Propose::Cvae if !bundle.has(bundle::BEHAVIOUR_FILE) => {
                    drop(Models::open_behaviour(bundle, RuntimeOptions::default())?)
                }
                Propose::Cvae => {}
                Propose::Neighbours if manifest.reference.is_none() => {
                    return Err(Error::bundle(
                        &options.models,
                        format!(
                            "has no {} for --propose neighbours; refit it with this version's `fit`",
                            bundle::REFERENCE_FILE
                        ),
                    ));
                }
                Propose::Neighbours | Propose::Nudge => {}
            }
        }
        if self.rewrite.uses_range() && manifest.action_std.len() != manifest.act_dim {
            return Err(Error::bundle(
                &options.models,
                "has no action_std (written by fit since 0.1); refit the bundle for the riql attacks and --propose nudge",
            ));
        }
        Ok(())
    }
}

/// The `sapa.provenance` record of a run: its settings, then per shard its name and counts.
#[derive(Clone, Debug)]
pub struct Provenance(serde_json::Value);

impl Provenance {
    fn new(
        options: &FilterOptions,
        attack: &Attack,
        bundle: &LoadedBundle,
        fitted: &serde_json::Map<String, serde_json::Value>,
    ) -> Self {
        let ranged = attack.rewrite.uses_range();
        let settings = &options.attack;
        let mut record = json!({
            "tool": "sapa-filter",
            "version": env!("CARGO_PKG_VERSION"),
            "selector": attack.selector,
            "budget": options.budget,
            "scope": attack.scope,
            "window_half_width": settings.half_width,
            "rewrite": attack.rewrite.name(),
            "corruption_range": if ranged { json!(settings.corruption_range) } else { json!(null) },
            "candidates": settings.candidates.unwrap_or(attack.rewrite.default_candidates()),
            "value_quantile": settings.value_quantile,
            "seed": settings.seed,
            "bundle_digest": bundle.manifest.digest,
        });
        // Recorded only when they differ from the paper's, so that its provenance stays as it was.
        if settings.score != ScoreSequence::Scorer {
            record["score"] = json!(settings.score);
        }
        if let RewriteKind::Proposed { propose, .. } = attack.rewrite {
            if propose == Propose::Cvae {
                record["z_max"] = json!(settings.z_max);
            }
            record["plausibility_quantile"] = json!(settings.plausibility_quantile);
        }
        if let Some(preset) = options.preset {
            record["preset"] = json!(preset);
        }
        for (name, value) in fitted {
            record[name.as_str()] = value.clone();
        }
        Provenance(record)
    }

    /// The record written into one output shard.
    pub fn for_shard(&self, shard: &Shard, counts: &Summary) -> String {
        let mut record = self.0.clone();
        record["shard"] = json!(shard.relative.to_string_lossy());
        record["counts"] = json!(counts);
        record.to_string()
    }

    /// The record of the whole run (the audit file's).
    /// The settings alone, as every output records them.
    pub fn settings(&self) -> serde_json::Value {
        self.0.clone()
    }

    pub fn for_run(&self, counts: &Summary) -> String {
        let mut record = self.0.clone();
        record["counts"] = json!(counts);
        record.to_string()
    }
}

/// Everything the workers share that does not change between shards.
pub struct Plan<'a> {
    pub options: &'a FilterOptions,
    pub bundle: &'a LoadedBundle,
    pub attack: Attack,
    pub provenance: Provenance,
    weights: ShapleyWeights,
    /// Mean of the ranked sequence (the scorer's, or the advantage's).
    mean: f64,
    rewrite: RewriteSettings,
    /// The region of `--selector region`, chosen on the reference sample.
    region: Option<std::sync::Arc<crate::selection::Region>>,
}

/// One worker's models, selector and rewrite (sessions are not shared between threads).
pub struct Worker {
    pub models: Models,
    pub selector: Box<dyn Selector>,
    pub rewrite: Box<dyn Rewrite>,
    /// The reward-free critic whose advantage is the ranked sequence (`--score advantage`).
    pub advantage: Option<Critic>,
}

impl Worker {
    /// The sequence x_t of these rows that the selector ranks (docs/attack.md).
    pub fn sequence(&mut self, obs: &[f32], act: &[f32]) -> Result<Vec<f32>> {
        match &mut self.advantage {
            Some(critic) => Ok(critic.evaluate(obs, act)?.advantage),
            None => self.models.scorer.score(obs, act),
        }
    }

    /// Whether [`Worker::sequence`] is the scorer's output F.
    pub fn sequence_is_scorer(&self) -> bool {
        self.advantage.is_none()
    }
}

impl<'a> Plan<'a> {
    pub fn new(options: &'a FilterOptions, bundle: &'a LoadedBundle) -> Result<Self> {
        let attack = Attack::from_options(options);
        attack.check(options, bundle)?;
        let Resolved { weights, mean, mut rewrite } =
            options.attack.resolve(bundle, &attack.rewrite)?;
        let fitted = super::reference_fit::fit(
            options,
            bundle,
            (attack.selector, &attack.rewrite),
            rewrite.plausibility_threshold,
        )?;
        rewrite.remap_offset = fitted.offset;
        let provenance = Provenance::new(options, &attack, bundle, &fitted.record);
        Ok(Plan {
            options,
            bundle,
            attack,
            provenance,
            weights,
            mean,
            rewrite,
            region: fitted.region,
        })
    }

    /// The plausibility threshold of the run summary: the clean data's log_prob at
    /// `--plausibility-quantile`, where the bundle has a behaviour model.
    pub fn plausibility_threshold(&self) -> Option<f32> {
        self.rewrite.plausibility_threshold
    }

    pub fn open_worker(&self) -> Result<Worker> {
        let runtime = RuntimeOptions { threads: self.options.threads };
        let models = Models::open(self.bundle, runtime)?;
        let context = SelectorContext {
            mean: self.mean,
            weights: &self.weights,
            bundle: self.bundle,
            runtime,
            region: self.region.clone(),
        };
        let selector = self.attack.selector.build(&context)?;
        let rewrite = self.attack.rewrite.build(&self.rewrite, self.bundle, runtime)?;
        let advantage = match self.options.attack.score {
            ScoreSequence::Advantage => {
                Some(Models::open_critic(self.bundle, bundle::CRITIC_SCORER_FILE, runtime)?)
            }
            ScoreSequence::Scorer => None,
        };
        Ok(Worker { models, selector, rewrite, advantage })
    }
}
