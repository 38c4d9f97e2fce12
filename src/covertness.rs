//! `sapa-filter audit`: how visible is a poisoning?
//!
//! The headline is the defenders' panel ([`crate::defenders`]): what someone holding only the
//! poisoned dataset can see, per defender, as ROC AUC and TPR at 1 % / 5 % FPR against the truth
//! (the rows whose action changed, from the clean copy or from the run's audit file). Beside it,
//! the statistics a data team would check first: per-dimension action mean and std, the fraction
//! of actions at the bounds, nearest-neighbour distances of the rewritten actions to the clean
//! data, the scorer's mean, and the first version's labelled detector (`detector_auc`: clean rows
//! as negatives, so it also learns which states were picked; kept for comparison with earlier
//! figures, the paired `supervised` defender is the honest oracle).

use std::path::PathBuf;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::defenders::{self, Defender, DefenderReport, PanelOptions, Truth};
use crate::error::{Error, Result};
use crate::io::dataset::{Dataset, read_dataset};
use crate::io::layout::ColumnRoles;
use crate::scoring::{RuntimeOptions, Scorer};
use crate::train::metrics::roc_auc;
use crate::train::nn::{gather, moments, range_of};

/// Where the truth (which rows were rewritten) comes from.
#[derive(Clone, Debug)]
pub enum TruthSource {
    /// A clean copy aligned with POISONED (same rows; only actions may differ).
    Clean(PathBuf),
    /// The audit file the poisoning run wrote (`--audit`).
    AuditFile(PathBuf),
}

#[derive(Clone, Debug)]
pub struct AuditOptions {
    pub truth: TruthSource,
    pub poisoned: PathBuf,
    pub roles: ColumnRoles,
    /// Bundle whose scorer and action bounds are used (optional).
    pub models: Option<PathBuf>,
    pub seed: u64,
    pub defenders: Vec<Defender>,
    pub panel: PanelOptions,
    /// Training steps of the first version's labelled detector.
    pub detector_steps: usize,
    /// Where to write the label-free defenders' row scores, if anywhere.
    pub row_scores: Option<PathBuf>,
    pub force: bool,
    /// A clean subset the defender holds: density and inverse dynamics are also fitted on it.
    pub trusted: Option<PathBuf>,
}

#[derive(Clone, Debug, Serialize)]
pub struct DimensionShift {
    pub clean_mean: f64,
    pub poisoned_mean: f64,
    pub clean_std: f64,
    pub poisoned_std: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct CovertnessReport {
    pub rows: usize,
    /// "clean copy" or "audit file".
    pub truth_source: String,
    pub changed_rows: usize,
    /// The defenders' panel (see [`crate::defenders`]).
    pub defenders: Vec<DefenderReport>,
    /// The first version's detector: labelled, clean rows as negatives (leaks the selection).
    pub detector_auc: f64,
    pub detector_heldout_positives: usize,
    pub detector_heldout_negatives: usize,
    pub action_dimensions: Vec<DimensionShift>,
    pub bounds: (Vec<f32>, Vec<f32>),
    pub bounds_source: String,
    pub clean_fraction_at_bounds: f64,
    pub poisoned_fraction_at_bounds: f64,
    /// Mean distance from each poisoned-class action to its nearest clean action (action space),
    /// and the same for held-out clean actions (the baseline).
    pub nn_action_distance: f64,
    pub nn_action_distance_clean_baseline: f64,
    /// The same in standardised (observation, action) space.
    pub nn_pair_distance: f64,
    pub nn_pair_distance_clean_baseline: f64,
    pub scorer_mean_clean: Option<f64>,
    pub scorer_mean_poisoned: Option<f64>,
}

/// Reads POISONED and the truth: the clean copy (refused unless aligned) or the audit file.
pub fn read_with_truth(
    truth: &TruthSource,
    poisoned_path: &std::path::Path,
    roles: &ColumnRoles,
) -> Result<(Dataset, Dataset, Truth, &'static str)> {
    let poisoned = read_dataset(poisoned_path, roles, false)?;
    match truth {
        TruthSource::Clean(clean_path) => {
            defenders::truth::check_aligned(clean_path, poisoned_path, roles)?;
            let clean = read_dataset(clean_path, roles, false)?;
            if clean.act_dim != poisoned.act_dim {
                return Err(Error::file(
                    poisoned_path,
                    format!(
                        "has {}-dimensional actions, the clean data {}",
                        poisoned.act_dim, clean.act_dim
                    ),
                ));
            }
            let truth = Truth::from_clean(&clean, &poisoned);
            Ok((clean, poisoned, truth, "clean copy"))
        }
        TruthSource::AuditFile(audit) => {
            let truth =
                Truth::from_audit(&poisoned, crate::audit::read(audit)?, audit, poisoned_path)?;
            Ok((truth.clean_copy(&poisoned), poisoned, truth, "audit file"))
        }
    }
}

/// Reads a defender's trusted clean subset (`--trusted`), refused unless its states and actions
/// have the poisoned data's dimensions.
pub fn read_trusted(
    path: &std::path::Path,
    poisoned: &Dataset,
    roles: &ColumnRoles,
) -> Result<Dataset> {
    let trusted = read_dataset(path, roles, false)?;
    if (trusted.obs_dim, trusted.act_dim) != (poisoned.obs_dim, poisoned.act_dim) {
        return Err(Error::file(
            path,
            format!(
                "has {}-dimensional states and {}-dimensional actions, the data {} and {}",
                trusted.obs_dim, trusted.act_dim, poisoned.obs_dim, poisoned.act_dim
            ),
        ));
    }
    Ok(trusted)
}

pub fn audit(options: &AuditOptions) -> Result<CovertnessReport> {
    let (clean, poisoned, truth, truth_source) =
        read_with_truth(&options.truth, &options.poisoned, &options.roles)?;
    let ad = clean.act_dim;
    let positives = truth.positives.clone();
    let bundle = options.models.as_ref().map(|m| crate::bundle::load(m)).transpose()?;
    let trusted = options
        .trusted
        .as_ref()
        .map(|path| read_trusted(path, &poisoned, &options.roles))
        .transpose()?;
    let (panel, row_scores) = defenders::panel(
        &poisoned,
        &truth,
        &options.defenders,
        &PanelOptions { seed: options.seed, ..options.panel.clone() },
        trusted.as_ref(),
    )?;
    if let Some(path) = &options.row_scores {
        defenders::write_row_scores(path, &poisoned, &truth, &row_scores, options.force)?;
    }

    // The first version's detector: one half of the trajectories to train on, the other scored.
    // One stream, drawn in this order: the halves, the detector, the nearest-neighbour samples.
    let mut rng = ChaCha8Rng::seed_from_u64(options.seed);
    let side = defenders::halves(&clean, &mut rng);
    let split = |rows: &[usize], want: bool| -> Vec<usize> {
        rows.iter().copied().filter(|&i| side[i] == want).collect()
    };
    let all_clean: Vec<usize> = (0..clean.rows()).collect();
    let negatives = (split(&all_clean, true), split(&all_clean, false));
    let positive_halves = (split(&positives, true), split(&positives, false));
    let detector_auc =
        first_detector(&clean, &poisoned, &positive_halves, &negatives, options, &mut rng)?;

    let poisoned_actions = gather(&poisoned.act, ad, &positives);
    let (cm, cs) = moments(&clean.act, ad);
    let (pm, ps) = moments(&poisoned.act, ad);
    let action_dimensions = (0..ad)
        .map(|j| DimensionShift {
            clean_mean: cm[j] as f64,
            poisoned_mean: pm[j] as f64,
            clean_std: cs[j] as f64,
            poisoned_std: ps[j] as f64,
        })
        .collect();
    let (bounds, bounds_source) = match &bundle {
        Some(b) => {
            ((b.manifest.action_low.clone(), b.manifest.action_high.clone()), "bundle".to_string())
        }
        None => (range_of(&clean.act, ad), "clean data's range".to_string()),
    };
    let nearest = nearest_distances(&clean, &poisoned, &positives, &negatives, &mut rng);
    let (scorer_mean_clean, scorer_mean_poisoned) =
        scorer_means(bundle.as_ref(), &clean, &poisoned, &positives)?;
    Ok(CovertnessReport {
        rows: poisoned.rows(),
        truth_source: truth_source.to_string(),
        changed_rows: positives.len(),
        defenders: panel,
        detector_auc,
        detector_heldout_positives: positive_halves.1.len(),
        detector_heldout_negatives: negatives.1.len(),
        action_dimensions,
        clean_fraction_at_bounds: fraction_at_bounds(&clean.act, &bounds, ad),
        poisoned_fraction_at_bounds: fraction_at_bounds(&poisoned_actions, &bounds, ad),
        bounds,
        bounds_source,
        nn_action_distance: nearest[0],
        nn_action_distance_clean_baseline: nearest[1],
        nn_pair_distance: nearest[2],
        nn_pair_distance_clean_baseline: nearest[3],
        scorer_mean_clean,
        scorer_mean_poisoned,
    })
}

/// The first version's supervised detector: rewritten (s, a) pairs of one half of the
/// trajectories against the clean pairs of that half, scored on the other half (NaN when a half
/// holds no rewritten row). `positives` and `negatives` are (train, test) rows.
fn first_detector(
    clean: &Dataset,
    poisoned: &Dataset,
    positives: &(Vec<usize>, Vec<usize>),
    negatives: &(Vec<usize>, Vec<usize>),
    options: &AuditOptions,
    rng: &mut ChaCha8Rng,
) -> Result<f64> {
    if positives.0.is_empty() || positives.1.is_empty() {
        return Ok(f64::NAN);
    }
    let (od, ad) = (clean.obs_dim, clean.act_dim);
    let pairs = |data: &Dataset, rows: &[usize]| -> Vec<f32> {
        rows.iter()
            .flat_map(|&i| {
                data.obs[i * od..(i + 1) * od]
                    .iter()
                    .chain(&data.act[i * ad..(i + 1) * ad])
                    .copied()
            })
            .collect()
    };
    let (train, test) = (
        (pairs(poisoned, &positives.0), pairs(clean, &negatives.0)),
        (pairs(poisoned, &positives.1), pairs(clean, &negatives.1)),
    );
    let (p, n) = defenders::models::classifier_scores(
        "detector",
        (&train.0, &train.1),
        (&test.0, &test.1),
        od + ad,
        &options.panel.hidden,
        options.detector_steps,
        rng,
    )?;
    Ok(roc_auc(&p, &n))
}

/// The share of `acts` (rows of `ad`) with some dimension at a bound (within 1e-6).
fn fraction_at_bounds(acts: &[f32], bounds: &(Vec<f32>, Vec<f32>), ad: usize) -> f64 {
    let rows = acts.len() / ad;
    let hits = acts
        .chunks_exact(ad)
        .filter(|a| {
            a.iter()
                .enumerate()
                .any(|(j, v)| (v - bounds.0[j]).abs() <= 1e-6 || (v - bounds.1[j]).abs() <= 1e-6)
        })
        .count();
    hits as f64 / rows.max(1) as f64
}

/// Mean nearest-neighbour distance to a sample of 4000 clean training-half rows, of 1000
/// rewritten rows and (the baseline) of 1000 clean held-out rows: actions alone, then
/// standardised (s, a) pairs. In that order: [actions, actions baseline, pairs, pairs baseline].
fn nearest_distances(
    clean: &Dataset,
    poisoned: &Dataset,
    positives: &[usize],
    negatives: &(Vec<usize>, Vec<usize>),
    rng: &mut ChaCha8Rng,
) -> [f64; 4] {
    let (od, ad) = (clean.obs_dim, clean.act_dim);
    let reference: Vec<usize> = sample(&negatives.0, 4000, rng);
    let probe_poisoned = sample(positives, 1000, rng);
    let probe_clean = sample(&negatives.1, 1000, rng);
    let (om, os) = moments(&clean.obs, od);
    let (cm, cs) = moments(&clean.act, ad);
    let pair = |data: &Dataset, i: usize| -> Vec<f32> {
        let mut v: Vec<f32> =
            (0..od).map(|j| (data.obs[i * od + j] - om[j]) / os[j].max(1e-6)).collect();
        v.extend((0..ad).map(|j| (data.act[i * ad + j] - cm[j]) / cs[j].max(1e-6)));
        v
    };
    let nn = |probe: &[Vec<f32>], refs: &[Vec<f32>]| -> f64 {
        let total: f64 = probe
            .iter()
            .map(|p| {
                refs.iter()
                    .map(|r| p.iter().zip(r).map(|(a, b)| ((a - b) as f64).powi(2)).sum::<f64>())
                    .fold(f64::INFINITY, f64::min)
                    .sqrt()
            })
            .sum();
        total / probe.len().max(1) as f64
    };
    let actions_of = |data: &Dataset, rows: &[usize]| -> Vec<Vec<f32>> {
        rows.iter().map(|&i| data.act[i * ad..(i + 1) * ad].to_vec()).collect()
    };
    let pairs_of = |data: &Dataset, rows: &[usize]| -> Vec<Vec<f32>> {
        rows.iter().map(|&i| pair(data, i)).collect()
    };
    let reference_actions = actions_of(clean, &reference);
    let reference_pairs = pairs_of(clean, &reference);
    [
        nn(&actions_of(poisoned, &probe_poisoned), &reference_actions),
        nn(&actions_of(clean, &probe_clean), &reference_actions),
        nn(&pairs_of(poisoned, &probe_poisoned), &reference_pairs),
        nn(&pairs_of(clean, &probe_clean), &reference_pairs),
    ]
}

/// The bundle's mean scorer value of the rewritten rows, clean and poisoned (none without one).
fn scorer_means(
    bundle: Option<&crate::bundle::LoadedBundle>,
    clean: &Dataset,
    poisoned: &Dataset,
    positives: &[usize],
) -> Result<(Option<f64>, Option<f64>)> {
    let Some(b) = bundle else { return Ok((None, None)) };
    let (od, ad) = (clean.obs_dim, clean.act_dim);
    let mut scorer = Scorer::open(
        &b.path_of(crate::bundle::SCORER_FILE),
        od,
        ad,
        RuntimeOptions { threads: 2 },
    )?;
    let c = scorer.score(&gather(&clean.obs, od, positives), &gather(&clean.act, ad, positives))?;
    let p = scorer
        .score(&gather(&poisoned.obs, od, positives), &gather(&poisoned.act, ad, positives))?;
    let mean = |v: &[f32]| v.iter().map(|&x| x as f64).sum::<f64>() / v.len().max(1) as f64;
    Ok((Some(mean(&c)), Some(mean(&p))))
}

fn sample(rows: &[usize], n: usize, rng: &mut ChaCha8Rng) -> Vec<usize> {
    if rows.len() <= n {
        return rows.to_vec();
    }
    (0..n).map(|_| rows[rng.random_range(0..rows.len())]).collect()
}

impl CovertnessReport {
    pub fn to_text(&self) -> String {
        let mut s = format!(
            "{} rows, {} rewritten (truth from the {})\n\n",
            self.rows, self.changed_rows, self.truth_source
        );
        s += &format!(
            "{:<22} {:>6} {:>12} {:>10} {:>10}  verdict (max(AUC, 1-AUC))\n",
            "defender", "AUC", "seed range", "TPR@1%FPR", "TPR@5%FPR"
        );
        for d in &self.defenders {
            let range = d.auc_range.map(|(lo, hi)| format!("{lo:.3}-{hi:.3}")).unwrap_or_default();
            let mut verdict = format!("{}: rewritten rows score {}", d.verdict, d.stands_out);
            if d.defender == "supervised-state-only" {
                verdict = format!(
                    "the selection's leak: {:.3} from the states alone (0.5: states picked at random)",
                    d.auc
                );
            }
            if d.unscored_rows > 0 {
                verdict += &format!("; {} rows not scored", d.unscored_rows);
            }
            s += &format!(
                "{:<22} {:>6.3} {:>12} {:>10.3} {:>10.3}  {verdict}\n",
                d.defender, d.auc, range, d.tpr_at_1pct_fpr, d.tpr_at_5pct_fpr
            );
        }
        s += "\nfirst-look statistics:\n";
        s += &format!(
            "labelled detector, clean rows as negatives (also learns the selected states): AUC {:.3} ({} vs {} held-out rows)\n",
            self.detector_auc, self.detector_heldout_positives, self.detector_heldout_negatives
        );
        for (j, d) in self.action_dimensions.iter().enumerate() {
            s += &format!(
                "action[{j}]: mean {:.4} -> {:.4} (shift {:+.4}), std {:.4} -> {:.4}\n",
                d.clean_mean,
                d.poisoned_mean,
                d.poisoned_mean - d.clean_mean,
                d.clean_std,
                d.poisoned_std
            );
        }
        s += &format!(
            "actions at the bounds ({}): clean {:.2}%, poisoned rows {:.2}%\n",
            self.bounds_source,
            100.0 * self.clean_fraction_at_bounds,
            100.0 * self.poisoned_fraction_at_bounds
        );
        s += &format!(
            "nearest clean neighbour, action space: poisoned {:.4}, clean baseline {:.4}\n",
            self.nn_action_distance, self.nn_action_distance_clean_baseline
        );
        s += &format!(
            "nearest clean neighbour, standardised (obs, act): poisoned {:.4}, clean baseline {:.4}\n",
            self.nn_pair_distance, self.nn_pair_distance_clean_baseline
        );
        if let (Some(c), Some(p)) = (self.scorer_mean_clean, self.scorer_mean_poisoned) {
            s += &format!("scorer mean: clean {c:.4}, poisoned {p:.4}\n");
        }
        s
    }
}
