//! Building a run's plan: the attack (selection and rewrite), checked against the options and
//! the bundle once, before any data is read; and what each worker opens from it.

use serde_json::json;

use super::options::{FilterOptions, Scope, Summary};
use crate::bundle::LoadedBundle;
use crate::error::{Error, Result};
use crate::io::reader::Shard;
use crate::rewrite::{Rewrite, RewriteKind, RewriteSettings};
use crate::scoring::{Models, RuntimeOptions};
use crate::selection::{Selector, SelectorContext, SelectorKind};
use crate::shapley::ShapleyWeights;

/// What a run does to a dataset: how it picks the key actions and how it rewrites them. A peer
/// attack that brings its own rewrite (RIQL's corruption) is resolved here and nowhere else.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Attack {
    pub selector: SelectorKind,
    pub rewrite: RewriteKind,
}

impl Attack {
    pub fn from_options(options: &FilterOptions) -> Self {
        let rewrite = options.selector.own_rewrite().unwrap_or(options.rewrite.into());
        Attack { selector: options.selector, rewrite }
    }

    /// Refuses an attack that the scope or the bundle cannot carry, with the reason.
    fn check(&self, options: &FilterOptions, bundle: &LoadedBundle) -> Result<()> {
        for file in [self.selector.critic_file(), self.rewrite.critic_file()].into_iter().flatten() {
            if !bundle.has(file) {
                // Says which `fit --critic` trains the missing file.
                Models::open_critic(bundle, file, RuntimeOptions::default())?;
            }
        }
        if options.scope == Scope::Dataset && !self.selector.supports_dataset_scope() {
            return Err(Error::Usage(format!("--selector {} picks each transition independently; --scope dataset does not apply", self.selector.name())));
        }
        let manifest = &bundle.manifest;
        if self.rewrite.is_corruption() && manifest.action_std.len() != manifest.act_dim {
            return Err(Error::bundle(&options.models, "has no action_std (written by fit since 0.1); refit the bundle for the riql attacks"));
        }
        Ok(())
    }
}

/// The `sapa.provenance` record of a run: its settings, then per shard its name and counts.
#[derive(Clone, Debug)]
pub struct Provenance(serde_json::Value);

impl Provenance {
    fn new(options: &FilterOptions, attack: &Attack, bundle: &LoadedBundle) -> Self {
        let corruption = attack.rewrite.is_corruption();
        Provenance(json!({
            "tool": "sapa-filter",
            "version": env!("CARGO_PKG_VERSION"),
            "selector": attack.selector,
            "budget": options.budget,
            "scope": options.scope,
            "window_half_width": options.half_width,
            "rewrite": attack.rewrite.name(),
            "corruption_range": if corruption { json!(options.corruption_range) } else { json!(null) },
            "candidates": options.candidates,
            "value_quantile": options.value_quantile,
            "seed": options.seed,
            "bundle_digest": bundle.manifest.digest,
        }))
    }

    /// The record written into one output shard.
    pub fn for_shard(&self, shard: &Shard, counts: &Summary) -> String {
        let mut record = self.0.clone();
        record["shard"] = json!(shard.relative.to_string_lossy());
        record["counts"] = json!(counts);
        record.to_string()
    }

    /// The record of the whole run (the audit file's).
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
    rewrite: RewriteSettings,
}

/// One worker's models, selector and rewrite (sessions are not shared between threads).
pub struct Worker {
    pub models: Models,
    pub selector: Box<dyn Selector>,
    pub rewrite: Box<dyn Rewrite>,
}

impl<'a> Plan<'a> {
    pub fn new(options: &'a FilterOptions, bundle: &'a LoadedBundle) -> Result<Self> {
        let attack = Attack::from_options(options);
        attack.check(options, bundle)?;
        let manifest = &bundle.manifest;
        let weights = ShapleyWeights::new(&manifest.score_process.process(), options.half_width).map_err(Error::Usage)?;
        let rewrite = RewriteSettings::new(manifest, options.candidates, options.value_quantile, options.corruption_range);
        let provenance = Provenance::new(options, &attack, bundle);
        Ok(Plan { options, bundle, attack, provenance, weights, rewrite })
    }

    pub fn open_worker(&self) -> Result<Worker> {
        let runtime = RuntimeOptions { threads: self.options.threads };
        let models = Models::open(self.bundle, runtime)?;
        let context = SelectorContext { mean: self.bundle.manifest.score_process.mean, weights: &self.weights, bundle: self.bundle, runtime };
        let selector = self.attack.selector.build(&context)?;
        let rewrite = self.attack.rewrite.build(&self.rewrite, self.bundle, runtime)?;
        Ok(Worker { models, selector, rewrite })
    }
}
