//! `sapa-filter fit`: its flags and the report printed at the end.

use std::path::PathBuf;

use clap::Args;

use crate::error::Result;
use crate::fit::{self, CriticChoice, FitOptions};
use crate::reference::DEFAULT_REFERENCE_ROWS;
use crate::scoring::DEFAULT_MODEL_THREADS;
use crate::shapley::DEFAULT_HALF_WIDTH;
use crate::train::behaviour::BehaviourConfig;
use crate::train::critic::CriticConfig;
use crate::train::cvae::CvaeConfig;
use crate::train::scorer::ScorerConfig;

use super::poison::RoleArgs;

#[derive(Debug, Args)]
pub struct FitArgs {
    /// The dataset D to be poisoned (file, directory or glob).
    #[arg(long, value_name = "PATH")]
    pub dataset: PathBuf,
    /// A small expert dataset D_E (the scorer's positives), e.g. 10 expert episodes.
    #[arg(long, value_name = "PATH")]
    pub expert: PathBuf,
    /// Bundle directory to write.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Seed of weight initialisation, minibatches and the held-out split.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub roles: RoleArgs,
    /// Use this ONNX scorer (obs, act -> score) instead of training one.
    #[arg(long, value_name = "FILE")]
    pub scorer: Option<PathBuf>,
    /// Use this ONNX generator (obs, value, z -> act) instead of training one.
    #[arg(long, value_name = "FILE")]
    pub generator: Option<PathBuf>,
    /// Hidden layer widths of the scorer.
    #[arg(long, value_delimiter = ',', default_values_t = ScorerConfig::default().hidden)]
    pub scorer_hidden: Vec<usize>,
    /// Scorer training steps.
    #[arg(long, default_value_t = ScorerConfig::default().steps)]
    pub scorer_steps: usize,
    /// Hidden layer widths of the CVAE encoder and decoder.
    #[arg(long, value_delimiter = ',', default_values_t = CvaeConfig::default().hidden)]
    pub cvae_hidden: Vec<usize>,
    /// CVAE training steps.
    #[arg(long, default_value_t = CvaeConfig::default().steps)]
    pub cvae_steps: usize,
    /// CVAE latent size (default 2 x action dimension).
    #[arg(long)]
    pub latent_dim: Option<usize>,
    /// Weight of the KL term in the CVAE loss.
    #[arg(long, default_value_t = CvaeConfig::default().beta)]
    pub beta: f64,
    /// Minibatch size of both networks.
    #[arg(long, default_value_t = ScorerConfig::default().batch_size)]
    pub batch_size: usize,
    /// Adam learning rate of both networks.
    #[arg(long, default_value_t = ScorerConfig::default().learning_rate)]
    pub learning_rate: f64,
    /// Fraction of trajectories held out for the metrics (AUC, reconstruction error).
    #[arg(long, default_value_t = crate::fit::DEFAULT_HOLDOUT)]
    pub holdout: f64,
    /// Half-width of the Shapley window used for the phi statistics.
    #[arg(long, default_value_t = DEFAULT_HALF_WIDTH)]
    pub window: usize,
    /// Lower action bounds (one value, or one per dimension); default: the data's minimum.
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    pub action_low: Option<Vec<f32>>,
    /// Upper action bounds (one value, or one per dimension); default: the data's maximum.
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    pub action_high: Option<Vec<f32>>,
    /// Model threads for scoring the data (one session per thread).
    #[arg(long, default_value_t = DEFAULT_MODEL_THREADS)]
    pub threads: usize,
    /// candle threads for training. The networks are small, so one thread is the default
    /// (figures in docs/benchmarks.md); RAYON_NUM_THREADS, if set, wins.
    #[arg(long, default_value_t = 1)]
    pub train_threads: usize,
    /// Critics to train: scorer (the reward-free critic, F as reward: --score advantage,
    /// --objective value, baseline RFAS), reward (the dataset's rewards: baseline AS), both, or none.
    #[arg(long, value_enum, default_value_t = CriticChoice::Scorer)]
    pub critic: CriticChoice,
    /// Critic training steps at most: training stops earlier once the TD loss has flattened
    /// (the mean over the last 1000 steps within --critic-tolerance of the 1000 before).
    #[arg(long, default_value_t = CriticConfig::default().steps)]
    pub critic_steps: usize,
    /// Critic steps before the flattening test starts.
    #[arg(long, default_value_t = CriticConfig::default().min_steps)]
    pub critic_min_steps: usize,
    /// Relative change of the windowed TD loss that counts as flat.
    #[arg(long, default_value_t = CriticConfig::default().tolerance)]
    pub critic_tolerance: f64,
    /// Behaviour model (mixture density network) training steps.
    #[arg(long, default_value_t = BehaviourConfig::default().steps)]
    pub behaviour_steps: usize,
    /// Mixture components of the behaviour model.
    #[arg(long, default_value_t = BehaviourConfig::default().components)]
    pub behaviour_components: usize,
    /// Rows of D kept as the reference sample for --propose neighbours (0: none).
    #[arg(long, default_value_t = DEFAULT_REFERENCE_ROWS)]
    pub reference_rows: usize,
    /// Hidden layer widths of the critics' Q and V networks (smaller than the scorer's: fit
    /// trains a critic for thousands of steps, until the TD loss flattens).
    #[arg(long, value_delimiter = ',', default_values_t = CriticConfig::default().hidden)]
    pub critic_hidden: Vec<usize>,
    /// Expectile of the value regression (IQL's tau).
    #[arg(long, default_value_t = CriticConfig::default().expectile)]
    pub expectile: f64,
    /// Discount factor of the critics.
    #[arg(long, default_value_t = CriticConfig::default().discount)]
    pub discount: f64,
    /// Discount factor of the reward-free critic (critic-scorer.onnx). Shorter than the reward
    /// critic's: with F as reward at 0.99 the TD loss was still rising after 12000 steps on the
    /// example data (Q's spread between expert and medium episodes grows towards +-0.3 / (1 -
    /// discount)); at 0.9 it flattens within the step budget (docs/attack.md).
    #[arg(long, default_value_t = crate::fit::DEFAULT_REWARD_FREE_DISCOUNT)]
    pub reward_free_discount: f64,
    /// Polyak averaging rate of the target Q.
    #[arg(long, default_value_t = CriticConfig::default().tau)]
    pub target_update: f64,
    /// Critic learning rate.
    #[arg(long, default_value_t = CriticConfig::default().learning_rate)]
    pub critic_learning_rate: f64,
    /// Replace OUT if it exists.
    #[arg(long)]
    pub force: bool,
}

/// candle reads its thread count only from RAYON_NUM_THREADS; set it unless the user did.
pub(super) fn set_training_threads(threads: usize) {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        // SAFETY: called before any other thread exists (ONNX Runtime and candle start later).
        unsafe { std::env::set_var("RAYON_NUM_THREADS", threads.max(1).to_string()) };
    }
}

pub(super) fn run_fit(args: FitArgs, report: super::report::Report) -> Result<serde_json::Value> {
    set_training_threads(args.train_threads);
    let started = std::time::Instant::now();
    let roles = args.roles.roles();
    // Latent size defaults to 2 x act_dim, which needs the data; fit reads the width itself.
    let act_dim_hint = args.latent_dim;
    let options = FitOptions {
        dataset: args.dataset,
        expert: args.expert,
        out: args.out.clone(),
        roles,
        seed: args.seed,
        scorer: ScorerConfig {
            hidden: args.scorer_hidden,
            steps: args.scorer_steps,
            batch_size: args.batch_size,
            learning_rate: args.learning_rate,
        },
        cvae: CvaeConfig {
            hidden: args.cvae_hidden,
            latent_dim: act_dim_hint.unwrap_or(0),
            beta: args.beta,
            steps: args.cvae_steps,
            batch_size: args.batch_size,
            learning_rate: args.learning_rate,
        },
        scorer_file: args.scorer,
        generator_file: args.generator,
        holdout: args.holdout,
        half_width: args.window,
        action_low: args.action_low,
        action_high: args.action_high,
        threads: args.threads.max(1),
        force: args.force,
        critics: args.critic,
        critic: CriticConfig {
            hidden: args.critic_hidden,
            steps: args.critic_steps,
            min_steps: args.critic_min_steps,
            tolerance: args.critic_tolerance,
            batch_size: args.batch_size,
            learning_rate: args.critic_learning_rate,
            expectile: args.expectile,
            discount: args.discount,
            tau: args.target_update,
        },
        behaviour: BehaviourConfig {
            steps: args.behaviour_steps,
            components: args.behaviour_components,
            ..BehaviourConfig::default()
        },
        reference_rows: args.reference_rows,
        reward_free_discount: args.reward_free_discount,
    };
    let fitted = fit::fit(&options)?;
    let stages: Vec<String> = fitted.seconds.iter().map(|(k, v)| format!("{k} {v:.1}s")).collect();
    report.line(format!("stages: {}", stages.join(", ")));
    report.line(format!(
        "wrote bundle {} (digest {}) in {:.1}s",
        args.out.display(),
        &fitted.digest[..12],
        started.elapsed().as_secs_f64()
    ));
    Ok(serde_json::json!({
        "command": "fit",
        "out": args.out,
        "bundle_digest": fitted.digest,
        "heldout_auc": fitted.heldout_auc,
        "cvae_reconstruction_mse": fitted.cvae_reconstruction_mse,
        "stage_seconds": fitted.seconds,
        "seconds": super::report::seconds(started),
    }))
}
