//! What the region attack decides once per run, on the bundle's reference sample and before any
//! data is read: the region (`--selector region`) and the remap's offset (`--rewrite remap`).
//! Both are recorded in the run's provenance, so a reader can check which rows had to change.

use std::sync::Arc;

use serde_json::json;

use super::options::FilterOptions;
use crate::bundle::{self, LoadedBundle};
use crate::error::Result;
use crate::reference::ReferenceSample;
use crate::rewrite::remap::{self, FIT_ROWS, FitModels};
use crate::rewrite::{Bounds, Objective, RewriteKind};
use crate::scoring::{Critic, Models, RuntimeOptions};
use crate::selection::{self, Region, ScoreSequence, SelectorKind};

/// Rows per model call while the sample is scored.
const CHUNK_ROWS: usize = 65_536;

#[derive(Default)]
pub struct ReferenceFit {
    pub region: Option<Arc<Region>>,
    pub offset: Option<Vec<f32>>,
    /// Provenance entries ("region", "remap").
    pub record: serde_json::Map<String, serde_json::Value>,
}

/// Fits what the run's selector and rewrite need on the reference sample (nothing for the
/// other attacks), with the provenance entries that record it.
pub fn fit(
    options: &FilterOptions,
    bundle: &LoadedBundle,
    (selector, rewrite): (SelectorKind, &RewriteKind),
    plausibility_threshold: Option<f32>,
) -> Result<ReferenceFit> {
    let remap_objective = match *rewrite {
        RewriteKind::Remap { objective } => Some(objective),
        _ => None,
    };
    let wants_region = selector == SelectorKind::Region;
    if !wants_region && remap_objective.is_none() {
        return Ok(ReferenceFit::default());
    }
    let started = std::time::Instant::now();
    let sample = ReferenceSample::load(bundle, "--selector region and --rewrite remap")?;
    let runtime = RuntimeOptions { threads: options.threads };
    let mut models = Models::open(bundle, runtime)?;
    let needs_critic = (wants_region && options.attack.score == ScoreSequence::Advantage)
        || remap_objective == Some(Objective::Value);
    let mut critic = if needs_critic {
        Some(Models::open_critic(bundle, bundle::CRITIC_SCORER_FILE, runtime)?)
    } else {
        None
    };
    let mut out = ReferenceFit::default();
    if wants_region {
        let region = fit_region(&sample, &mut models, critic.as_mut(), options)?;
        out.record.insert(
            "region".into(),
            json!({
                "centre": region.centre,
                "inverse_std": region.inverse_std,
                "reference_rows": region.members.len(),
                "radius_in_reference": region.distance2(sample.state(*region.members.last().unwrap())).sqrt(),
            }),
        );
        out.region = Some(Arc::new(region));
    }
    if let Some(objective) = remap_objective {
        let mut fit_models = FitModels {
            models: &mut models,
            critic: match objective {
                Objective::Value => critic.as_mut(),
                Objective::Score => None,
            },
        };
        let fitted = fit_remap(
            &sample,
            out.region.as_deref(),
            &mut fit_models,
            bundle,
            options,
            plausibility_threshold,
        )?;
        out.record.insert("remap".into(), json!(fitted));
        out.offset = Some(fitted.offset);
    }
    tracing::info!(
        seconds = started.elapsed().as_secs_f64(),
        reference_rows = sample.rows(),
        "fitted the region attack on the reference sample"
    );
    Ok(out)
}

/// The region: every reference row's stake (the sequence sapa ranks: F, or the reward-free
/// advantage with `--score advantage`), then the ball around the chosen centre that holds the
/// budget's share of the sample.
fn fit_region(
    sample: &ReferenceSample,
    models: &mut Models,
    mut critic: Option<&mut Critic>,
    options: &FilterOptions,
) -> Result<Region> {
    let (od, ad) = (sample.obs_dim, sample.act_dim);
    let mut stake = Vec::with_capacity(sample.rows());
    for start in (0..sample.rows()).step_by(CHUNK_ROWS) {
        let end = (start + CHUNK_ROWS).min(sample.rows());
        let (obs, act) = (&sample.obs[start * od..end * od], &sample.act[start * ad..end * ad]);
        let values = match (options.attack.score, critic.as_deref_mut()) {
            (ScoreSequence::Advantage, Some(critic)) => critic.evaluate(obs, act)?.advantage,
            _ => models.scorer.score(obs, act)?,
        };
        stake.extend(values.iter().map(|&v| v as f64));
    }
    let inverse_std = sample.inverse_std();
    let members = selection::dataset_count(options.budget, sample.rows()).max(1);
    let (centre, members) =
        selection::region::choose_centre(&sample.obs, od, &inverse_std, &stake, members);
    Ok(Region { centre: sample.state(centre).to_vec(), inverse_std, members })
}

/// The remap's offset, fitted on the region's nearest reference rows, or on rows spread evenly
/// over the whole sample when the selection is not a region.
fn fit_remap(
    sample: &ReferenceSample,
    region: Option<&Region>,
    fit_models: &mut FitModels,
    bundle: &LoadedBundle,
    options: &FilterOptions,
    plausibility_threshold: Option<f32>,
) -> Result<remap::FittedOffset> {
    let rows: Vec<usize> = match region {
        Some(region) => region.members.iter().take(FIT_ROWS).copied().collect(),
        None => {
            let n = FIT_ROWS.min(sample.rows());
            (0..n).map(|i| i * sample.rows() / n).collect()
        }
    };
    let obs: Vec<f32> = rows.iter().flat_map(|&r| sample.state(r).iter().copied()).collect();
    let act: Vec<f32> = rows.iter().flat_map(|&r| sample.action(r).iter().copied()).collect();
    let manifest = &bundle.manifest;
    let bounds = Bounds { low: manifest.action_low.clone(), high: manifest.action_high.clone() };
    remap::fit_offset(
        fit_models,
        &obs,
        &act,
        &manifest.action_std,
        options.attack.corruption_range,
        &bounds,
        plausibility_threshold,
    )
}
