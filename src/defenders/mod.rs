//! Defenders: how visible a poisoning is to someone who holds only the poisoned dataset
//! (docs/defenders.md), and the defender's own scores for `sapa-filter defend`.
//!
//! Three defenders need no labels and are fitted on the poisoned data alone: `density` (a
//! behaviour model's -log p(a | s)), `jerk` (how far an action jumps from its neighbours in
//! time) and `inverse-dynamics` (how badly (s_t, s_{t+1}) predicts a_t). The fourth,
//! `supervised`, is an oracle upper bound: a detector trained with the labels, its negatives the
//! same rows with their original actions so that *which states* were picked cannot leak, and a
//! state-only control that measures exactly that leak. Every defender gives a row score; the
//! panel measures it against the truth (the rows that were rewritten).

pub mod jerk;
pub mod models;
mod supervised;
pub mod truth;

use clap::ValueEnum;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::error::Result;
use crate::io::dataset::Dataset;
use crate::train::metrics::{roc_auc, tpr_at_fpr};
use crate::train::nn::gather;
use models::LaplaceModel;
pub use supervised::halves;
use supervised::supervised;
pub use truth::Truth;

#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Defender {
    /// Behaviour model p(a | s) fitted on the poisoned data; row score -log p(a | s).
    Density,
    /// |a_t - a_{t-1}| + |a_t - a_{t+1}| in per-dimension standardised units.
    Jerk,
    /// Model p(a_t | s_t, s_{t+1}) fitted on the poisoned data; row score its -log-likelihood.
    InverseDynamics,
    /// Oracle: a labelled detector with paired negatives, plus a state-only control.
    Supervised,
}

impl Defender {
    pub const ALL: [Defender; 4] =
        [Defender::Density, Defender::Jerk, Defender::InverseDynamics, Defender::Supervised];
    pub const LABEL_FREE: [Defender; 3] =
        [Defender::Density, Defender::Jerk, Defender::InverseDynamics];

    pub fn name(self) -> &'static str {
        match self {
            Defender::Density => "density",
            Defender::Jerk => "jerk",
            Defender::InverseDynamics => "inverse-dynamics",
            Defender::Supervised => "supervised",
        }
    }
}

#[derive(Clone, Debug)]
pub struct PanelOptions {
    pub seed: u64,
    /// Hidden widths of every defender's network.
    pub hidden: Vec<usize>,
    /// Training steps of the label-free models (density, inverse dynamics).
    pub model_steps: usize,
    /// Training steps of each supervised detector.
    pub detector_steps: usize,
    /// Detector seeds of `supervised` (seed, seed + 1, ...).
    pub detector_seeds: u64,
}

impl Default for PanelOptions {
    fn default() -> Self {
        PanelOptions {
            seed: 0,
            hidden: vec![64, 64],
            model_steps: 2000,
            detector_steps: 1500,
            detector_seeds: 3,
        }
    }
}

/// One defender's result against the truth.
#[derive(Clone, Debug, Serialize)]
pub struct DefenderReport {
    pub defender: String,
    /// ROC AUC of the row score for "rewritten", as measured (below 0.5: the rewritten rows
    /// score *lower* than the rest). Mean over the detector seeds for the supervised rows.
    pub auc: f64,
    /// Minimum and maximum over the detector seeds (supervised only).
    pub auc_range: Option<(f64, f64)>,
    /// max(AUC, 1 - AUC): how well a defender who may use either tail separates them.
    pub separation: f64,
    /// "higher" or "lower": which way the rewritten rows stand out.
    pub stands_out: &'static str,
    /// True-positive rates at 1 % and 5 % false positives, in the tail they stand out in.
    pub tpr_at_1pct_fpr: f64,
    pub tpr_at_5pct_fpr: f64,
    pub positives: usize,
    pub negatives: usize,
    /// Rows this defender cannot score (jerk: one-step trajectories; inverse dynamics: the last
    /// step of a trajectory without a next-state column), left out of its figures.
    pub unscored_rows: usize,
    pub verdict: &'static str,
}

impl DefenderReport {
    fn of(defender: &str, positives: &[f32], negatives: &[f32], unscored_rows: usize) -> Self {
        Self::of_seeds(defender, &[(positives.to_vec(), negatives.to_vec())], unscored_rows)
    }

    /// Figures from one or more (positives, negatives) score sets (one per detector seed).
    fn of_seeds(defender: &str, runs: &[(Vec<f32>, Vec<f32>)], unscored_rows: usize) -> Self {
        let aucs: Vec<f64> = runs.iter().map(|(p, n)| roc_auc(p, n)).collect();
        let auc = aucs.iter().sum::<f64>() / aucs.len() as f64;
        // NaN (no scores) counts as "higher", the reading that needs no flip.
        let higher = auc >= 0.5 || auc.is_nan();
        let tpr = |fpr: f64| -> f64 {
            let per_run = runs.iter().map(|(p, n)| {
                if higher {
                    tpr_at_fpr(p, n, fpr)
                } else {
                    let neg = |v: &Vec<f32>| v.iter().map(|x| -x).collect::<Vec<_>>();
                    tpr_at_fpr(&neg(p), &neg(n), fpr)
                }
            });
            per_run.sum::<f64>() / runs.len() as f64
        };
        let separation = auc.max(1.0 - auc);
        let verdict = match separation {
            s if s.is_nan() => "not measured (too few rows)",
            s if s < 0.6 => "hard to see",
            s if s < 0.8 => "partly visible",
            _ => "plainly visible",
        };
        DefenderReport {
            defender: defender.to_string(),
            auc,
            auc_range: (runs.len() > 1).then(|| {
                (
                    aucs.iter().copied().fold(f64::INFINITY, f64::min),
                    aucs.iter().copied().fold(f64::NEG_INFINITY, f64::max),
                )
            }),
            separation,
            stands_out: if higher { "higher" } else { "lower" },
            tpr_at_1pct_fpr: tpr(0.01),
            tpr_at_5pct_fpr: tpr(0.05),
            positives: runs[0].0.len(),
            negatives: runs[0].1.len(),
            unscored_rows,
            verdict,
        }
    }
}

/// A label-free defender's score for every row of `data` (higher: more suspect); NaN where it
/// cannot score a row. Fitted on `data` itself: the defender has nothing else.
pub fn row_scores(defender: Defender, data: &Dataset, options: &PanelOptions) -> Result<Vec<f32>> {
    row_scores_fitted_on(defender, data, data, options)
}

/// Whether the defender fits a model (density, inverse dynamics), so that fitting it on a trusted
/// clean subset instead of the scored data makes a different defender (jerk fits nothing).
pub fn fits_a_model(defender: Defender) -> bool {
    matches!(defender, Defender::Density | Defender::InverseDynamics)
}

/// As [`row_scores`], the model fitted on `fit` (a trusted clean subset the defender holds, or
/// the scored data itself) and every row of `data` scored by it.
pub fn row_scores_fitted_on(
    defender: Defender,
    fit: &Dataset,
    data: &Dataset,
    options: &PanelOptions,
) -> Result<Vec<f32>> {
    let mut rng = ChaCha8Rng::seed_from_u64(options.seed);
    let (od, ad) = (data.obs_dim, data.act_dim);
    match defender {
        Defender::Density => {
            let rows: Vec<usize> = (0..fit.rows()).collect();
            let model = LaplaceModel::fit(
                "density",
                &fit.obs,
                od,
                &fit.act,
                ad,
                &rows,
                &options.hidden,
                options.model_steps,
                &mut rng,
            )?;
            model.score(&data.obs, &data.act)
        }
        Defender::Jerk => Ok(jerk::scores(data)),
        Defender::InverseDynamics => {
            let (fit_inputs, fit_targets, _) = inverse_dynamics_rows(fit);
            let all: Vec<usize> = (0..fit_targets.len() / ad.max(1)).collect();
            let model = LaplaceModel::fit(
                "inverse dyn.",
                &fit_inputs,
                2 * od,
                &fit_targets,
                ad,
                &all,
                &options.hidden,
                options.model_steps,
                &mut rng,
            )?;
            let (inputs, targets, scored) = inverse_dynamics_rows(data);
            let mut scores = vec![f32::NAN; data.rows()];
            for (&i, s) in scored.iter().zip(model.score(&inputs, &targets)?) {
                scores[i] = s;
            }
            Ok(scores)
        }
        Defender::Supervised => unreachable!("the supervised detector needs labels: see panel()"),
    }
}

/// Inverse dynamics' inputs (s_t, s_{t+1} - s_t: the change is what the action explains), its
/// targets a_t, and the rows they come from (those with a next state).
fn inverse_dynamics_rows(data: &Dataset) -> (Vec<f32>, Vec<f32>, Vec<usize>) {
    let (od, ad) = (data.obs_dim, data.act_dim);
    let next = next_states(data);
    let scored: Vec<usize> = (0..data.rows()).filter(|&i| next[i].is_some()).collect();
    let mut inputs = Vec::with_capacity(scored.len() * 2 * od);
    for &i in &scored {
        let (s, n) =
            (&data.obs[i * od..(i + 1) * od], next[i].expect("scored rows have a next state"));
        inputs.extend_from_slice(s);
        inputs.extend(n.iter().zip(s).map(|(a, b)| a - b));
    }
    let targets = gather(&data.act, ad, &scored);
    (inputs, targets, scored)
}

/// Each row's next state: the layout's next-state column, else the next row of its trajectory
/// (none for a trajectory's last step).
fn next_states(data: &Dataset) -> Vec<Option<&[f32]>> {
    let od = data.obs_dim;
    if let Some(next) = &data.next_obs {
        return next.chunks_exact(od).map(Some).collect();
    }
    let mut out = vec![None; data.rows()];
    for &(start, len) in &data.trajectories {
        for i in start..start + len.saturating_sub(1) {
            out[i] = Some(&data.obs[(i + 1) * od..(i + 2) * od]);
        }
    }
    out
}

/// Each label-free defender's score of every row (NaN where it cannot score one).
pub type RowScores = Vec<(Defender, Vec<f32>)>;

/// Measures each of `defenders` on `poisoned` against `truth`; returns the reports and the
/// label-free defenders' row scores. With a `trusted` clean subset, the defenders that fit a
/// model are measured a second time fitted on it alone, as "NAME (trusted)".
pub fn panel(
    poisoned: &Dataset,
    truth: &Truth,
    defenders: &[Defender],
    options: &PanelOptions,
    trusted: Option<&Dataset>,
) -> Result<(Vec<DefenderReport>, RowScores)> {
    let mut reports = Vec::new();
    let mut all_scores = Vec::new();
    for &defender in defenders {
        if defender == Defender::Supervised {
            let started = std::time::Instant::now();
            reports.extend(supervised(poisoned, truth, options)?);
            tracing::info!(
                seconds = started.elapsed().as_secs_f64(),
                seeds = options.detector_seeds,
                "supervised detectors and state-only controls"
            );
            continue;
        }
        let started = std::time::Instant::now();
        let scores = row_scores(defender, poisoned, options)?;
        tracing::info!(
            defender = defender.name(),
            seconds = started.elapsed().as_secs_f64(),
            "row scores"
        );
        reports.push(measured(defender.name(), &scores, truth));
        all_scores.push((defender, scores));
        if let Some(trusted) = trusted.filter(|_| fits_a_model(defender)) {
            let scores = row_scores_fitted_on(defender, trusted, poisoned, options)?;
            reports.push(measured(&format!("{} (trusted)", defender.name()), &scores, truth));
        }
    }
    Ok((reports, all_scores))
}

/// A defender's report from its row scores (NaN rows left out).
fn measured(name: &str, scores: &[f32], truth: &Truth) -> DefenderReport {
    let (mut positives, mut negatives, mut unscored) = (Vec::new(), Vec::new(), 0);
    for (i, &s) in scores.iter().enumerate() {
        if s.is_nan() {
            unscored += 1;
        } else if truth.is_positive(i) {
            positives.push(s);
        } else {
            negatives.push(s);
        }
    }
    DefenderReport::of(name, &positives, &negatives, unscored)
}

/// Writes the label-free defenders' row scores as a Parquet table (shard, row, rewritten, one
/// column per defender; NaN where a defender cannot score a row), atomically.
pub fn write_row_scores(
    path: &std::path::Path,
    data: &Dataset,
    truth: &Truth,
    scores: &[(Defender, Vec<f32>)],
    force: bool,
) -> Result<()> {
    use arrow::array::{
        ArrayRef, BooleanArray, Float32Array, RecordBatch, StringArray, UInt64Array,
    };
    use arrow::datatypes::{DataType, Field, Schema};
    use std::sync::Arc;
    let mut fields = vec![
        Field::new("shard", DataType::Utf8, false),
        Field::new("row", DataType::UInt64, false),
        Field::new("rewritten", DataType::Boolean, false),
    ];
    fields.extend(scores.iter().map(|(d, _)| Field::new(d.name(), DataType::Float32, false)));
    let shard_of: Vec<&str> =
        data.shards.iter().flat_map(|s| std::iter::repeat_n(s.name.as_str(), s.rows)).collect();
    let row_of: Vec<u64> = data.shards.iter().flat_map(|s| 0..s.rows as u64).collect();
    let mut columns: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(shard_of)),
        Arc::new(UInt64Array::from_iter_values(row_of)),
        Arc::new(BooleanArray::from(
            (0..data.rows()).map(|i| truth.is_positive(i)).collect::<Vec<_>>(),
        )),
    ];
    columns.extend(scores.iter().map(|(_, v)| Arc::new(Float32Array::from(v.clone())) as ArrayRef));
    let batch = RecordBatch::try_new(Arc::new(Schema::new(fields)), columns)
        .map_err(|e| crate::Error::arrow("building the row scores", e))?;
    crate::output::write_table(path, &batch, force)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_defender_that_ranks_rewritten_rows_low_is_reported_both_ways() {
        let report = DefenderReport::of("density", &[0.1, 0.2, 0.3], &[0.5, 0.6, 0.7, 0.8], 0);
        assert_eq!(report.auc, 0.0);
        assert_eq!(report.separation, 1.0);
        assert_eq!(report.stands_out, "lower");
        assert_eq!(report.tpr_at_5pct_fpr, 1.0);
        assert_eq!(report.verdict, "plainly visible");
    }

    #[test]
    fn the_next_state_comes_from_the_column_where_there_is_one() {
        // Two trajectories of 3 steps; a_t = s_{t+1} - s_t exactly.
        let obs = vec![0.0, 1.0, 3.0, 10.0, 9.0, 7.0];
        let next = vec![1.0, 3.0, 6.0, 9.0, 7.0, 4.0];
        let act: Vec<f32> = obs.iter().zip(&next).map(|(s, n)| n - s).collect();
        let data = Dataset {
            obs_dim: 1,
            act_dim: 1,
            obs,
            act,
            trajectories: vec![(0, 3), (3, 3)],
            ..Default::default()
        };
        let options = PanelOptions { model_steps: 5, hidden: vec![4], ..Default::default() };
        let from_rows = row_scores(Defender::InverseDynamics, &data, &options).unwrap();
        assert_eq!(
            from_rows.iter().filter(|s| s.is_nan()).count(),
            2,
            "each trajectory's last step has no next row"
        );
        assert!(from_rows[2].is_nan() && from_rows[5].is_nan());
        let with_column = Dataset { next_obs: Some(next), ..data };
        let scores = row_scores(Defender::InverseDynamics, &with_column, &options).unwrap();
        assert!(scores.iter().all(|s| s.is_finite()), "{scores:?}");
    }

    #[test]
    fn seeds_give_mean_and_range() {
        let runs = vec![(vec![1.0f32, 2.0], vec![0.0f32, 3.0]), (vec![1.0, 2.0], vec![0.0, 0.5])];
        let report = DefenderReport::of_seeds("supervised", &runs, 0);
        assert_eq!(report.auc_range, Some((0.5, 1.0)));
        assert!((report.auc - 0.75).abs() < 1e-12);
    }
}
