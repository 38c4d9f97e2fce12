//! Choosing the key actions (SPEC section 4).
//!
//! Every selector ranks the steps of a trajectory by one number; the pipeline then rewrites the
//! `ceil(budget * len)` highest (trajectory scope) or the global top fraction (dataset scope),
//! ties broken by step index. Selectors differ only in what they rank, so adding one is a new
//! file implementing [`Selector`], a [`SelectorKind`] variant and its arm in
//! [`SelectorKind::build`].

mod advantage;
mod random;
mod riql;
mod sapa;
mod tss;

use clap::ValueEnum;
use serde::Serialize;

use crate::bundle::{self, LoadedBundle};
use crate::error::Result;
use crate::io::columns::TrajectoryKey;
use crate::randomness::TrajectoryRng;
use crate::rewrite::RewriteKind;
use crate::scoring::{Models, RuntimeOptions};
use crate::shapley::ShapleyWeights;

pub use advantage::AdvantageSelector;
pub use random::RandomSelector;
pub use riql::BernoulliSelector;
pub use sapa::SapaSelector;
pub use tss::TssSelector;

/// What a selector sees of one complete trajectory.
pub struct TrajectoryView<'a> {
    pub key: &'a TrajectoryKey,
    pub obs: &'a [f32],
    pub act: &'a [f32],
    /// Scorer outputs x_t (empty when the selector does not need them).
    pub scores: &'a [f32],
    pub len: usize,
    /// Keyed randomness of this trajectory for selection.
    pub rng: &'a TrajectoryRng,
}

pub trait Selector: Send {
    /// Ranking value of each step: higher means more of a key action.
    fn rank(&mut self, trajectory: &TrajectoryView) -> Result<Vec<f64>>;

    /// Whether [`TrajectoryView::scores`] must be filled.
    fn needs_scores(&self) -> bool {
        true
    }

    /// The steps to rewrite in trajectory scope, ascending, with their ranking values.
    /// Default: the `ceil(budget * len)` highest ranks.
    fn select(&mut self, trajectory: &TrajectoryView, budget: f64) -> Result<Vec<(usize, f64)>> {
        let rank = self.rank(trajectory)?;
        Ok(top_steps(&rank, budget_count(budget, trajectory.len)).into_iter().map(|s| (s, rank[s])).collect())
    }
}

/// What building a selector may need: the score process's mean, the Shapley window weights,
/// and the bundle (critic-based selectors open their own session).
pub struct SelectorContext<'a> {
    pub mean: f64,
    pub weights: &'a ShapleyWeights,
    pub bundle: &'a LoadedBundle,
    pub runtime: RuntimeOptions,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum SelectorKind {
    /// Conditional (windowed) Shapley value of the scorer's output: the SAPA attack.
    #[default]
    Sapa,
    /// Traditional Shapley value x_t - mu, ignoring temporal dependence (baseline TSS).
    Tss,
    /// Uniformly random steps (baseline RS).
    Random,
    /// Highest advantage Q - V under the reward critic (baseline AS; needs critic-reward.onnx).
    Advantage,
    /// Highest advantage under the critic trained on the scorer's output (baseline RFAS;
    /// needs critic-scorer.onnx).
    RfAdvantage,
    /// RIQL's random corruption: each transition with probability budget, plus U(-r, r) * std(a).
    RiqlRandom,
    /// RIQL's adversarial corruption: each transition with probability budget, moved within
    /// +-r * std(a) to minimise the reward critic's Q (cross-entropy method; needs critic-reward.onnx).
    RiqlAdversarial,
}

impl SelectorKind {
    pub fn name(self) -> &'static str {
        match self {
            SelectorKind::Sapa => "sapa",
            SelectorKind::Tss => "tss",
            SelectorKind::Random => "random",
            SelectorKind::Advantage => "advantage",
            SelectorKind::RfAdvantage => "rf-advantage",
            SelectorKind::RiqlRandom => "riql-random",
            SelectorKind::RiqlAdversarial => "riql-adversarial",
        }
    }

    /// The critic file this selector ranks with, if any.
    pub fn critic_file(self) -> Option<&'static str> {
        match self {
            SelectorKind::Advantage => Some(bundle::CRITIC_REWARD_FILE),
            SelectorKind::RfAdvantage => Some(bundle::CRITIC_SCORER_FILE),
            _ => None,
        }
    }

    /// The rewrite a peer attack brings with its selection (RIQL's corruption), which then
    /// replaces `--rewrite`; `None` for the paper's selectors.
    pub fn own_rewrite(self) -> Option<RewriteKind> {
        match self {
            SelectorKind::RiqlRandom => Some(RewriteKind::RiqlRandom),
            SelectorKind::RiqlAdversarial => Some(RewriteKind::RiqlAdversarial),
            _ => None,
        }
    }

    /// Whether the global top fraction (`--scope dataset`) means anything for this selector:
    /// not for RIQL's, which pick each transition independently.
    pub fn supports_dataset_scope(self) -> bool {
        self.own_rewrite().is_none()
    }

    /// A fresh selector for one worker.
    pub fn build(self, context: &SelectorContext) -> Result<Box<dyn Selector>> {
        let critic = |file| Models::open_critic(context.bundle, file, context.runtime);
        Ok(match self {
            SelectorKind::Sapa => Box::new(SapaSelector { mean: context.mean, weights: context.weights.clone() }),
            SelectorKind::Tss => Box::new(TssSelector { mean: context.mean }),
            SelectorKind::Random => Box::new(RandomSelector),
            SelectorKind::Advantage => Box::new(AdvantageSelector { critic: critic(bundle::CRITIC_REWARD_FILE)? }),
            SelectorKind::RfAdvantage => Box::new(AdvantageSelector { critic: critic(bundle::CRITIC_SCORER_FILE)? }),
            SelectorKind::RiqlRandom | SelectorKind::RiqlAdversarial => Box::new(BernoulliSelector),
        })
    }
}

/// Fraction of transitions rewritten unless asked otherwise (`--budget`, the paper's 10 %).
pub const DEFAULT_BUDGET: f64 = 0.1;

/// Number of steps a budget rewrites in a trajectory of `len` steps.
pub fn budget_count(budget: f64, len: usize) -> usize {
    ((budget * len as f64) - 1e-9).ceil().clamp(0.0, len as f64) as usize
}

/// Indices of the `count` highest ranks, ties broken by the lower index; returned ascending.
pub fn top_steps(rank: &[f64], count: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..rank.len()).collect();
    order.sort_by(|&a, &b| rank[b].total_cmp(&rank[a]).then(a.cmp(&b)));
    order.truncate(count);
    order.sort_unstable();
    order
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn budget_rounds_up_per_trajectory() {
        assert_eq!(budget_count(0.1, 200), 20);
        assert_eq!(budget_count(0.1, 15), 2);
        assert_eq!(budget_count(0.1, 1), 1);
        assert_eq!(budget_count(0.0, 50), 0);
        assert_eq!(budget_count(1.0, 7), 7);
    }

    #[test]
    fn top_steps_breaks_ties_by_step_index() {
        assert_eq!(top_steps(&[1.0, 3.0, 3.0, 2.0, 3.0], 2), vec![1, 2]);
        assert_eq!(top_steps(&[0.5, 0.5, 0.5], 2), vec![0, 1]);
        assert_eq!(top_steps(&[1.0, 2.0], 5), vec![0, 1]);
    }
}
