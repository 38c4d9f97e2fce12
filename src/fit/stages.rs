//! The stages of `fit`, in the order it runs them: the scorer F, D and D_E scored through the
//! exported graph, the generator, the critics, the reward-free advantage's statistics, the
//! behaviour model and the reference sample. Each writes its model into the staging directory and
//! returns what the manifest records about it.

use std::path::{Path, PathBuf};

use rand::seq::SliceRandom;
use serde_json::{Value, json};

use super::{
    CriticChoice, FitOptions, action_bounds, latent_dim_of, score_all, sequence_statistics,
    split_rows, stage_rng, td_links, write_model,
};
use crate::bundle::{self, LogProbStatistics, PhiStatistics, ReferenceInfo, SequenceStatistics};
use crate::error::{Error, Result};
use crate::io::dataset::Dataset;
use crate::onnx::Affine;
use crate::progress;
use crate::scoring::{Behaviour, Generator, RuntimeOptions, Scorer};
use crate::train::behaviour::{BehaviourNet, train_behaviour};
use crate::train::critic::{Critic, Transitions, train_critic};
use crate::train::cvae::{Cvae, train_cvae};
use crate::train::metrics::roc_auc;
use crate::train::nn::moments;
use crate::train::scorer::{Pairs, ScorerNet, train_scorer};

/// What every stage reads: the options, D and D_E with their train / held-out rows (whole
/// trajectories), and the staging directory the models go to.
pub(super) struct Fitting<'a> {
    pub options: &'a FitOptions,
    pub data: Dataset,
    pub expert: Dataset,
    pub d_train: Vec<usize>,
    pub d_held: Vec<usize>,
    pub e_train: Vec<usize>,
    pub e_held: Vec<usize>,
    dir: PathBuf,
    runtime: RuntimeOptions,
}

/// D's and D_E's scores under the exported scorer, and how well it tells them apart.
pub(super) struct Scored {
    pub scores: Vec<f32>,
    pub heldout_auc: f64,
}

/// The generator stage's results: the action bounds it normalises by, its latent width, what the
/// manifest records, and its held-out reconstruction error (NaN for a given generator).
pub(super) struct Generated {
    pub low: Vec<f32>,
    pub high: Vec<f32>,
    pub latent_dim: usize,
    pub info: Value,
    pub heldout_mse: f64,
}

impl<'a> Fitting<'a> {
    pub fn new(options: &'a FitOptions, data: Dataset, expert: Dataset, dir: &Path) -> Self {
        let mut split = stage_rng(options.seed, 1);
        let (d_train, d_held) = split_rows(&data, options.holdout, &mut split);
        let (e_train, e_held) = split_rows(&expert, options.holdout, &mut split);
        Fitting {
            options,
            data,
            expert,
            d_train,
            d_held,
            e_train,
            e_held,
            dir: dir.to_path_buf(),
            runtime: RuntimeOptions { threads: options.threads },
        }
    }

    pub fn dims(&self) -> (usize, usize) {
        (self.data.obs_dim, self.data.act_dim)
    }

    fn path(&self, file: &str) -> PathBuf {
        self.dir.join(file)
    }

    /// D's held-out rows, or its training rows when nothing is held out.
    fn held_or_train(&self) -> &[usize] {
        if self.d_held.is_empty() { &self.d_train } else { &self.d_held }
    }

    /// Stage 1: the scorer F, trained to tell D_E's pairs from D's (or the given ONNX file).
    pub fn scorer(&self) -> Result<Value> {
        let (options, (od, ad)) = (self.options, self.dims());
        let scorer_path = self.path(bundle::SCORER_FILE);
        if let Some(given) = &options.scorer_file {
            std::fs::copy(given, &scorer_path).map_err(|e| Error::io(given, e))?;
            return Ok(json!({ "source": given.display().to_string(), "trained": false }));
        }
        let (data, expert) = (&self.data, &self.expert);
        let both_obs = [data.obs.as_slice(), expert.obs.as_slice()].concat();
        let both_act = [data.act.as_slice(), expert.act.as_slice()].concat();
        let (om, os) = moments(&both_obs, od);
        let (am, as_) = moments(&both_act, ad);
        let mut rng = stage_rng(options.seed, 2);
        let net = ScorerNet::new(
            Affine::standardise(&om, &os),
            Affine::standardise(&am, &as_),
            &options.scorer.hidden,
            &mut rng,
        )?;
        let bar = progress::stage(options.scorer.steps as u64, "scorer");
        let loss = train_scorer(
            &net,
            &Pairs { obs: &expert.obs, act: &expert.act, rows: self.e_train.clone() },
            &Pairs { obs: &data.obs, act: &data.act, rows: self.d_train.clone() },
            &options.scorer,
            &mut rng,
            |step, loss| {
                bar.set_position(step as u64 + 1);
                bar.set_message(format!("bce {loss:.4}"));
            },
        )?;
        bar.finish_and_clear();
        write_model(&scorer_path, &net.to_onnx()?)?;
        Ok(json!({ "trained": true, "config": options.scorer, "final_bce": loss }))
    }

    /// Stage 2: D and D_E scored with the exported graph (so the statistics are those of the
    /// graph the filter will run); the AUCs go into `scorer_info`.
    pub fn score(&self, scorer_info: &mut Value) -> Result<Scored> {
        let (od, ad) = self.dims();
        let mut scorer = Scorer::open(&self.path(bundle::SCORER_FILE), od, ad, self.runtime)?;
        let scores = score_all(&mut scorer, &self.data)?;
        let expert_scores = score_all(&mut scorer, &self.expert)?;
        let auc = |expert_rows: &[usize], rows: &[usize]| {
            roc_auc(
                &expert_rows.iter().map(|&i| expert_scores[i]).collect::<Vec<_>>(),
                &rows.iter().map(|&i| scores[i]).collect::<Vec<_>>(),
            )
        };
        let heldout_auc = auc(&self.e_held, &self.d_held);
        let train_auc = auc(&self.e_train, &self.d_train);
        scorer_info["heldout_auc"] = json!(heldout_auc);
        scorer_info["train_auc"] = json!(train_auc);
        eprintln!(
            "scorer: held-out AUC {heldout_auc:.4} (expert D_E pairs vs dataset pairs), train AUC {train_auc:.4}"
        );
        Ok(Scored { scores, heldout_auc })
    }

    /// Stage 4: the action bounds and the CVAE generator, conditioned on standardised phi (or the
    /// given ONNX file, checked against the model contract either way).
    pub fn generator(&self, phi_in_order: &[f64], phi_stats: &PhiStatistics) -> Result<Generated> {
        let (options, (od, ad)) = (self.options, self.dims());
        let generator_path = self.path(bundle::GENERATOR_FILE);
        let (low, high) = action_bounds(&self.data, &self.expert, options)?;
        let latent_dim;
        let mut info;
        if let Some(given) = &options.generator_file {
            std::fs::copy(given, &generator_path).map_err(|e| Error::io(given, e))?;
            latent_dim = latent_dim_of(given)?;
            info = json!({ "source": given.display().to_string(), "trained": false });
        } else {
            let mut config = options.cvae.clone();
            if config.latent_dim == 0 {
                config.latent_dim = 2 * ad;
            }
            latent_dim = config.latent_dim;
            let standardised: Vec<f32> = phi_in_order
                .iter()
                .map(|p| ((p - phi_stats.mean) / phi_stats.std.max(1e-12)) as f32)
                .collect();
            let data = &self.data;
            let (om, os) = moments(&data.obs, od);
            let mut rng = stage_rng(options.seed, 3);
            let cvae = Cvae::new(
                Affine::standardise(&om, &os),
                low.clone(),
                high.clone(),
                &config,
                &mut rng,
            )?;
            let bar = progress::stage(config.steps as u64, "generator");
            let (mse, kl) = train_cvae(
                &cvae,
                &data.obs,
                &standardised,
                &data.act,
                &self.d_train,
                &config,
                &mut rng,
                |step, mse, kl| {
                    bar.set_position(step as u64 + 1);
                    bar.set_message(format!("mse {mse:.4} kl {kl:.4}"));
                },
            )?;
            bar.finish_and_clear();
            let held_mse = cvae.reconstruction_error(
                &data.obs,
                &standardised,
                &data.act,
                self.held_or_train(),
            )?;
            write_model(&generator_path, &cvae.to_onnx()?)?;
            info = json!({ "trained": true, "config": config, "final_train_mse": mse, "final_train_kl": kl,
                "heldout_reconstruction_mse": held_mse, "units": "bound-normalised actions in [-1, 1]" });
        }
        Generator::open(&generator_path, od, ad, latent_dim, self.runtime)?;
        let heldout_mse =
            info.get("heldout_reconstruction_mse").and_then(|v| v.as_f64()).unwrap_or(f64::NAN);
        if !heldout_mse.is_nan() {
            eprintln!(
                "generator: held-out reconstruction MSE {heldout_mse:.4} (bound-normalised units)"
            );
        }
        info["latent_dim"] = json!(latent_dim);
        Ok(Generated { low, high, latent_dim, info, heldout_mse })
    }

    /// The critics `--critic` asks for: (file, random stream).
    pub fn critics_to_train(&self) -> &'static [(&'static str, u64)] {
        match self.options.critics {
            CriticChoice::None => &[],
            CriticChoice::Reward => &[(bundle::CRITIC_REWARD_FILE, 4)],
            CriticChoice::Scorer => &[(bundle::CRITIC_SCORER_FILE, 5)],
            CriticChoice::Both => {
                &[(bundle::CRITIC_REWARD_FILE, 4), (bundle::CRITIC_SCORER_FILE, 5)]
            }
        }
    }

    /// Stage 5: the critics for the baselines and the value objective, each added to
    /// `model_files`; returns what the manifest records about them.
    pub fn critics(
        &self,
        critics: &[(&'static str, u64)],
        scores: &[f32],
        model_files: &mut Vec<&'static str>,
    ) -> Result<Value> {
        let (next, rows) = td_links(&self.data, &self.d_train);
        let mut info = json!({});
        for &(file, stage) in critics {
            info[file] = self.critic(file, stage, scores, &next, &rows)?;
            model_files.push(file);
        }
        Ok(info)
    }

    /// One critic: Q and V on the dataset's rewards, or on F minus its mean (the reward-free one).
    fn critic(
        &self,
        file: &str,
        stage: u64,
        scores: &[f32],
        next: &[Option<usize>],
        rows: &[usize],
    ) -> Result<Value> {
        let (options, data, (od, ad)) = (self.options, &self.data, self.dims());
        let reward_free = file == bundle::CRITIC_SCORER_FILE;
        let rewards = if reward_free {
            // F minus its mean on D: a constant shift, which leaves the advantage Q - V and the
            // order of actions at a state unchanged, but spares the critic growing Q towards
            // mean(F) / (1 - discount) first (with F itself the TD loss was still rising after
            // 12000 steps on the example data; docs/attack.md).
            let mean = scores.iter().map(|&s| s as f64).sum::<f64>() / scores.len().max(1) as f64;
            scores.iter().map(|&s| (s as f64 - mean) as f32).collect()
        } else {
            data.rewards.clone().ok_or_else(|| {
                Error::file(&options.dataset, "has no rewards for --critic reward")
            })?
        };
        let (om, os) = moments(&data.obs, od);
        let (am, as_) = moments(&data.act, ad);
        let mut rng = stage_rng(options.seed, stage);
        let mut config = options.critic.clone();
        if reward_free {
            config.discount = options.reward_free_discount;
        }
        let critic = Critic::new(
            Affine::standardise(&om, &os),
            Affine::standardise(&am, &as_),
            &config,
            &mut rng,
        )?;
        let bar = progress::stage(
            config.steps as u64,
            if reward_free { "critic (F)" } else { "critic (r)" },
        );
        let transitions =
            Transitions { obs: &data.obs, act: &data.act, rewards: &rewards, next, rows };
        let metrics = train_critic(&critic, &transitions, &config, &mut rng, |step, td, vl| {
            bar.set_position(step as u64 + 1);
            bar.set_message(format!("td {td:.4} v {vl:.4}"));
        })?;
        bar.finish_and_clear();
        write_model(&self.path(file), &critic.to_onnx()?)?;
        eprintln!(
            "{file}: {} steps ({}), TD loss {:.4} over the first tenth, {:.4} over the last; Q in [{:.2}, {:.2}]",
            metrics.steps,
            if metrics.converged { "flattened" } else { "step limit reached before it flattened" },
            metrics.td_loss_first_tenth,
            metrics.td_loss_last_tenth,
            metrics.q_min,
            metrics.q_max
        );
        Ok(json!({ "config": config, "metrics": metrics,
            "reward": if reward_free { "scorer F minus its mean on D" } else { "dataset rewards" },
            "training_rows": rows.len() }))
    }

    /// Stage 6: the reward-free advantage's score process and phi statistics
    /// (`--score advantage`), through the exported critic.
    pub fn advantage_statistics(&self) -> Result<SequenceStatistics> {
        let (od, ad) = self.dims();
        let mut critic = crate::scoring::Critic::open(
            &self.path(bundle::CRITIC_SCORER_FILE),
            od,
            ad,
            self.runtime,
        )?;
        let values = critic.evaluate(&self.data.obs, &self.data.act)?.advantage;
        let (score_process, phi, _) =
            sequence_statistics(&values, &self.data.trajectories, self.options.half_width)?;
        Ok(SequenceStatistics { score_process, phi })
    }

    /// Stage 7: the behaviour model p(a | s) and the quantiles of its log_prob on D.
    pub fn behaviour(&self) -> Result<(LogProbStatistics, Value)> {
        let (options, data, (od, ad)) = (self.options, &self.data, self.dims());
        let behaviour_path = self.path(bundle::BEHAVIOUR_FILE);
        let (om, os) = moments(&data.obs, od);
        let (am, as_) = moments(&data.act, ad);
        let mut rng = stage_rng(options.seed, 6);
        let net = BehaviourNet::new(
            Affine::standardise(&om, &os),
            Affine::standardise(&am, &as_),
            &options.behaviour,
            &mut rng,
        )?;
        let bar = progress::stage(options.behaviour.steps as u64, "behaviour");
        let train_nll = train_behaviour(
            &net,
            &data.obs,
            &data.act,
            &self.d_train,
            &options.behaviour,
            &mut rng,
            |step, nll| {
                bar.set_position(step as u64 + 1);
                bar.set_message(format!("nll {nll:.4}"));
            },
        )?;
        bar.finish_and_clear();
        write_model(&behaviour_path, &net.to_onnx()?)?;
        let log_prob = Behaviour::open(&behaviour_path, od, ad, self.runtime)?
            .log_prob(&data.obs, &data.act)?;
        let held = self.held_or_train();
        let held_nll =
            -held.iter().map(|&i| log_prob[i] as f64).sum::<f64>() / held.len().max(1) as f64;
        let stats = LogProbStatistics::from_values(
            &mut log_prob.iter().map(|&l| l as f64).collect::<Vec<_>>(),
        );
        eprintln!(
            "behaviour: held-out NLL {held_nll:.4} (train {train_nll:.4}); clean log_prob 5th percentile {:.3}",
            stats.quantile(0.05)
        );
        let info = json!({ "config": options.behaviour, "final_train_nll": train_nll,
            "heldout_nll": held_nll, "model": "Gaussian mixture density network" });
        Ok((stats, info))
    }

    /// Stage 8: the reference sample (at most `--reference-rows` rows of D, drawn by seed, in
    /// row order) for the neighbour proposals, the region and the remap; `None` when 0 rows.
    pub fn reference_sample(&self) -> Result<Option<ReferenceInfo>> {
        let (options, data) = (self.options, &self.data);
        if options.reference_rows == 0 {
            return Ok(None);
        }
        let mut rows: Vec<usize> = (0..data.rows()).collect();
        if rows.len() > options.reference_rows {
            rows.shuffle(&mut stage_rng(options.seed, 7));
            rows.truncate(options.reference_rows);
            rows.sort_unstable();
        }
        let mut trajectory_of_row = vec![0u64; data.rows()];
        for (&(start, len), &id) in data.trajectories.iter().zip(&data.trajectory_ids) {
            trajectory_of_row[start..start + len].fill(id);
        }
        let info = crate::reference::write_reference(
            &self.path(bundle::REFERENCE_FILE),
            &data.obs,
            &data.act,
            &trajectory_of_row,
            &rows,
            self.dims(),
        )?;
        eprintln!("reference sample: {} rows of {} trajectories", info.rows, info.trajectories);
        Ok(Some(info))
    }
}
