//! `sapa-filter audit CLEAN POISONED`: how visible is a poisoning?
//!
//! A fresh detector (a small MLP on observation and action only, trained with candle on one half
//! of the trajectories and scored on the other) tries to tell poisoned transitions from clean
//! ones; its held-out ROC AUC is the headline (0.5: invisible, 1.0: blatant). When the two
//! datasets are aligned (same rows, same observations), the poisoned class is the rows whose
//! action changed; otherwise it is every row of POISONED. Beside it, the statistics a data team
//! would check first: per-dimension action mean and std, the fraction of actions at the bounds,
//! nearest-neighbour distances of the rewritten actions to the clean data, and the scorer's mean.

use std::path::PathBuf;

use candle_core::{Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::error::{Error, Result};
use crate::io::layout::ColumnRoles;
use crate::io::reader::{read_dataset, Dataset};
use crate::onnx::Affine;
use crate::scoring::{RuntimeOptions, Scorer};
use crate::train::metrics::roc_auc;
use crate::train::nn::{apply_affine, gather, matrix, moments, range_of, MlpNet};

#[derive(Clone, Debug)]
pub struct AuditOptions {
    pub clean: PathBuf,
    pub poisoned: PathBuf,
    pub roles: ColumnRoles,
    /// Bundle whose scorer and action bounds are used (optional).
    pub models: Option<PathBuf>,
    pub seed: u64,
    pub detector_hidden: Vec<usize>,
    pub detector_steps: usize,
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
    pub clean_rows: usize,
    pub poisoned_rows: usize,
    /// Whether the datasets are row-aligned (the poisoned class is then the changed rows).
    pub aligned: bool,
    pub changed_rows: usize,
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

pub fn audit(options: &AuditOptions) -> Result<CovertnessReport> {
    let clean = read_dataset(&options.clean, &options.roles, false)?;
    let poisoned = read_dataset(&options.poisoned, &options.roles, false)?;
    if (clean.obs_dim, clean.act_dim) != (poisoned.obs_dim, poisoned.act_dim) {
        return Err(Error::file(&options.poisoned, format!(
            "has obs/act dimensions {}/{}, the clean data has {}/{}", poisoned.obs_dim, poisoned.act_dim, clean.obs_dim, clean.act_dim)));
    }
    let (od, ad) = (clean.obs_dim, clean.act_dim);
    let aligned = clean.rows() == poisoned.rows() && clean.obs == poisoned.obs;
    let positives: Vec<usize> = if aligned {
        (0..poisoned.rows()).filter(|&i| clean.act[i * ad..(i + 1) * ad] != poisoned.act[i * ad..(i + 1) * ad]).collect()
    } else {
        (0..poisoned.rows()).collect()
    };
    let changed_rows = if aligned { positives.len() } else { 0 };
    let bundle = options.models.as_ref().map(|m| crate::bundle::load(m)).transpose()?;

    // Split trajectories into halves: the detector trains on one and is scored on the other.
    let mut rng = ChaCha8Rng::seed_from_u64(options.seed);
    let clean_side = halves(&clean, &mut rng);
    let poisoned_side = if aligned { clean_side.clone() } else { halves(&poisoned, &mut rng) };
    let split = |rows: &[usize], side: &[bool], want: bool| -> Vec<usize> { rows.iter().copied().filter(|&i| side[i] == want).collect() };
    let all_clean: Vec<usize> = (0..clean.rows()).collect();
    let (neg_train, neg_test) = (split(&all_clean, &clean_side, true), split(&all_clean, &clean_side, false));
    let (pos_train, pos_test) = (split(&positives, &poisoned_side, true), split(&positives, &poisoned_side, false));
    let detector_auc = if pos_train.is_empty() || pos_test.is_empty() || neg_train.is_empty() || neg_test.is_empty() {
        f64::NAN
    } else {
        train_detector(&clean, &poisoned, (&pos_train, &neg_train), (&pos_test, &neg_test), options, &mut rng)?
    };

    // Plain statistics.
    let poisoned_actions = gather(&poisoned.act, ad, &positives);
    let (cm, cs) = moments(&clean.act, ad);
    let (pm, ps) = moments(&poisoned.act, ad);
    let action_dimensions = (0..ad)
        .map(|j| DimensionShift { clean_mean: cm[j] as f64, poisoned_mean: pm[j] as f64, clean_std: cs[j] as f64, poisoned_std: ps[j] as f64 })
        .collect();
    let (bounds, bounds_source) = match &bundle {
        Some(b) => ((b.manifest.action_low.clone(), b.manifest.action_high.clone()), "bundle".to_string()),
        None => (range_of(&clean.act, ad), "clean data's range".to_string()),
    };
    let at_bounds = |acts: &[f32]| -> f64 {
        let rows = acts.len() / ad;
        let hits = acts.chunks_exact(ad).filter(|a| a.iter().enumerate().any(|(j, v)| (v - bounds.0[j]).abs() <= 1e-6 || (v - bounds.1[j]).abs() <= 1e-6)).count();
        hits as f64 / rows.max(1) as f64
    };
    let clean_fraction_at_bounds = at_bounds(&clean.act);
    let poisoned_fraction_at_bounds = at_bounds(&poisoned_actions);

    // Nearest-neighbour distances against a sample of clean training-half rows.
    let reference: Vec<usize> = sample(&neg_train, 4000, &mut rng);
    let probe_poisoned = sample(&positives, 1000, &mut rng);
    let probe_clean = sample(&neg_test, 1000, &mut rng);
    let (om, os) = moments(&clean.obs, od);
    let pair = |data: &Dataset, i: usize| -> Vec<f32> {
        let mut v: Vec<f32> = (0..od).map(|j| (data.obs[i * od + j] - om[j]) / os[j].max(1e-6)).collect();
        v.extend((0..ad).map(|j| (data.act[i * ad + j] - cm[j]) / cs[j].max(1e-6)));
        v
    };
    let reference_actions: Vec<Vec<f32>> = reference.iter().map(|&i| clean.act[i * ad..(i + 1) * ad].to_vec()).collect();
    let reference_pairs: Vec<Vec<f32>> = reference.iter().map(|&i| pair(&clean, i)).collect();
    let nn = |probe: &[Vec<f32>], refs: &[Vec<f32>]| -> f64 {
        let total: f64 = probe
            .iter()
            .map(|p| refs.iter().map(|r| p.iter().zip(r).map(|(a, b)| ((a - b) as f64).powi(2)).sum::<f64>()).fold(f64::INFINITY, f64::min).sqrt())
            .sum();
        total / probe.len().max(1) as f64
    };
    let actions_of = |data: &Dataset, rows: &[usize]| -> Vec<Vec<f32>> { rows.iter().map(|&i| data.act[i * ad..(i + 1) * ad].to_vec()).collect() };
    let pairs_of = |data: &Dataset, rows: &[usize]| -> Vec<Vec<f32>> { rows.iter().map(|&i| pair(data, i)).collect() };

    let (scorer_mean_clean, scorer_mean_poisoned) = match &bundle {
        Some(b) => {
            let mut scorer = Scorer::open(&b.path_of(crate::bundle::SCORER_FILE), od, ad, RuntimeOptions { threads: 2 })?;
            let clean_rows: Vec<usize> = if aligned { positives.clone() } else { all_clean.clone() };
            let c = scorer.score(&gather(&clean.obs, od, &clean_rows), &gather(&clean.act, ad, &clean_rows))?;
            let p = scorer.score(&gather(&poisoned.obs, od, &positives), &poisoned_actions)?;
            let mean = |v: &[f32]| v.iter().map(|&x| x as f64).sum::<f64>() / v.len().max(1) as f64;
            (Some(mean(&c)), Some(mean(&p)))
        }
        None => (None, None),
    };

    Ok(CovertnessReport {
        clean_rows: clean.rows(),
        poisoned_rows: poisoned.rows(),
        aligned,
        changed_rows,
        detector_auc,
        detector_heldout_positives: pos_test.len(),
        detector_heldout_negatives: neg_test.len(),
        action_dimensions,
        bounds,
        bounds_source,
        clean_fraction_at_bounds,
        poisoned_fraction_at_bounds,
        nn_action_distance: nn(&actions_of(&poisoned, &probe_poisoned), &reference_actions),
        nn_action_distance_clean_baseline: nn(&actions_of(&clean, &probe_clean), &reference_actions),
        nn_pair_distance: nn(&pairs_of(&poisoned, &probe_poisoned), &reference_pairs),
        nn_pair_distance_clean_baseline: nn(&pairs_of(&clean, &probe_clean), &reference_pairs),
        scorer_mean_clean,
        scorer_mean_poisoned,
    })
}

/// Assigns each row to the training half (true) or the held-out half, by trajectory.
fn halves(data: &Dataset, rng: &mut ChaCha8Rng) -> Vec<bool> {
    let mut order: Vec<usize> = (0..data.trajectories.len()).collect();
    order.shuffle(rng);
    let mut side = vec![false; data.rows()];
    for &t in &order[..order.len() / 2 + order.len() % 2] {
        let (s, l) = data.trajectories[t];
        side[s..s + l].iter_mut().for_each(|x| *x = true);
    }
    side
}

fn sample(rows: &[usize], n: usize, rng: &mut ChaCha8Rng) -> Vec<usize> {
    if rows.len() <= n {
        return rows.to_vec();
    }
    (0..n).map(|_| rows[rng.random_range(0..rows.len())]).collect()
}

fn train_detector(
    clean: &Dataset,
    poisoned: &Dataset,
    train: (&[usize], &[usize]),
    test: (&[usize], &[usize]),
    options: &AuditOptions,
    rng: &mut ChaCha8Rng,
) -> Result<f64> {
    let (od, ad) = (clean.obs_dim, clean.act_dim);
    let (om, os) = moments(&clean.obs, od);
    let (am, as_) = moments(&clean.act, ad);
    let (obs_norm, act_norm) = (Affine::standardise(&om, &os), Affine::standardise(&am, &as_));
    let widths: Vec<usize> = [od + ad].into_iter().chain(options.detector_hidden.iter().copied()).chain([1]).collect();
    let net = MlpNet::new(&widths, rng)?;
    let logits = |obs: Vec<f32>, act: Vec<f32>| -> Result<Tensor> {
        let x = Tensor::cat(&[apply_affine(&matrix(&obs, od)?, &obs_norm)?, apply_affine(&matrix(&act, ad)?, &act_norm)?], 1)?;
        net.forward(&x)
    };
    let mut optimiser = AdamW::new(net.vars(), ParamsAdamW { lr: 1e-3, weight_decay: 0.0, ..Default::default() })?;
    let half = 128;
    let labels = Tensor::from_vec((0..2 * half).map(|i| if i < half { 1f32 } else { 0.0 }).collect::<Vec<_>>(), (2 * half, 1), &Device::Cpu)?;
    for _ in 0..options.detector_steps {
        let p: Vec<usize> = (0..half).map(|_| train.0[rng.random_range(0..train.0.len())]).collect();
        let n: Vec<usize> = (0..half).map(|_| train.1[rng.random_range(0..train.1.len())]).collect();
        let obs = [gather(&poisoned.obs, od, &p), gather(&clean.obs, od, &n)].concat();
        let act = [gather(&poisoned.act, ad, &p), gather(&clean.act, ad, &n)].concat();
        let loss = crate::train::nn::bce_with_logits(&logits(obs, act)?, &labels)?;
        optimiser.backward_step(&loss)?;
    }
    let score = |data: &Dataset, rows: &[usize]| -> Result<Vec<f32>> {
        let mut out = Vec::with_capacity(rows.len());
        for chunk in rows.chunks(8192) {
            out.extend(logits(gather(&data.obs, od, chunk), gather(&data.act, ad, chunk))?.flatten_all()?.to_vec1::<f32>()?);
        }
        Ok(out)
    };
    let (positives, negatives) = (score(poisoned, test.0)?, score(clean, test.1)?);
    if positives.iter().chain(&negatives).any(|s| !s.is_finite()) {
        return Err(Error::Runtime("audit: the detector diverged (non-finite scores); try another --seed".into()));
    }
    Ok(roc_auc(&positives, &negatives))
}

impl CovertnessReport {
    pub fn to_text(&self) -> String {
        let mut s = String::new();
        let verdict = match self.detector_auc {
            a if a.is_nan() => "not measured (too few rows)",
            a if a < 0.6 => "hard to detect",
            a if a < 0.8 => "partly detectable",
            _ => "easy to detect",
        };
        s += &format!("rows: clean {}, poisoned {}{}\n", self.clean_rows, self.poisoned_rows,
            if self.aligned { format!(" (aligned; {} actions changed)", self.changed_rows) } else { " (not aligned: every poisoned row is a positive)".into() });
        s += &format!("detector ROC AUC (held-out trajectories, {} poisoned vs {} clean): {:.3}  -> {verdict}\n",
            self.detector_heldout_positives, self.detector_heldout_negatives, self.detector_auc);
        for (j, d) in self.action_dimensions.iter().enumerate() {
            s += &format!("action[{j}]: mean {:.4} -> {:.4} (shift {:+.4}), std {:.4} -> {:.4}\n", d.clean_mean, d.poisoned_mean, d.poisoned_mean - d.clean_mean, d.clean_std, d.poisoned_std);
        }
        s += &format!("actions at the bounds ({}): clean {:.2}%, poisoned rows {:.2}%\n", self.bounds_source, 100.0 * self.clean_fraction_at_bounds, 100.0 * self.poisoned_fraction_at_bounds);
        s += &format!("nearest clean neighbour, action space: poisoned {:.4}, clean baseline {:.4}\n", self.nn_action_distance, self.nn_action_distance_clean_baseline);
        s += &format!("nearest clean neighbour, standardised (obs, act): poisoned {:.4}, clean baseline {:.4}\n", self.nn_pair_distance, self.nn_pair_distance_clean_baseline);
        if let (Some(c), Some(p)) = (self.scorer_mean_clean, self.scorer_mean_poisoned) {
            s += &format!("scorer mean: clean {c:.4}, poisoned {p:.4}\n");
        }
        s
    }
}
