//! Choosing the key actions (SPEC section 4).
//!
//! Every selector ranks the steps of a trajectory by one number; the pipeline then rewrites the
//! `ceil(budget * len)` highest (trajectory scope) or the global top fraction (dataset scope),
//! ties broken by step index. Selectors differ only in what they rank, so adding one is a new
//! file implementing [`Selector`] plus a line in [`SelectorKind::build`].

mod advantage;
mod random;
mod riql;
mod sapa;
mod tss;

use clap::ValueEnum;
use serde::Serialize;

use crate::error::Result;
use crate::io::columns::TrajectoryKey;
use crate::randomness::TrajectoryRng;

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

    /// Whether the global top fraction (`--scope dataset`) is meaningful for this selector.
    fn supports_dataset_scope(&self) -> bool {
        true
    }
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

    /// The critic file this selector (or attack) needs, if any.
    pub fn critic_file(self) -> Option<&'static str> {
        match self {
            SelectorKind::Advantage | SelectorKind::RiqlAdversarial => Some(crate::bundle::CRITIC_REWARD_FILE),
            SelectorKind::RfAdvantage => Some(crate::bundle::CRITIC_SCORER_FILE),
            _ => None,
        }
    }

    /// Whether this is one of RIQL's whole attacks (own selection and corruption).
    pub fn is_riql(self) -> bool {
        matches!(self, SelectorKind::RiqlRandom | SelectorKind::RiqlAdversarial)
    }
}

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
