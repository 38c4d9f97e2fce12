//! Choosing the key actions.
//!
//! Every selector ranks the steps of a trajectory by one number; the pipeline then rewrites the
//! highest of each trajectory, as many as [`BudgetCarry`] gives it (trajectory scope), or the
//! global top `round(budget * N)` (dataset scope), ties broken by a keyed hash ([`tie_key`]). Selectors differ only in what they rank, so adding one is a new
//! file implementing [`Selector`], a [`SelectorKind`] variant and its arm in
//! [`SelectorKind::build`].

mod advantage;
mod random;
pub mod region;
mod riql;
mod sapa;
mod tss;

use clap::ValueEnum;
use serde::Serialize;

use crate::bundle::{self, LoadedBundle};
use crate::error::Result;
use crate::randomness::TrajectoryRng;
use crate::scoring::{Models, RuntimeOptions};
use crate::shapley::ShapleyWeights;
use crate::trajectory_key::TrajectoryKey;

pub use advantage::AdvantageSelector;
pub use random::RandomSelector;
pub use region::{Region, RegionSelector};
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

    /// The steps to rewrite in trajectory scope, ascending, with their ranking values; the
    /// budget comes only through the carry. Default: the trajectory's share of the budget
    /// ([`BudgetCarry::next`]) of the highest ranks, ties by [`tie_key`].
    fn select(
        &mut self,
        trajectory: &TrajectoryView,
        budget: &mut BudgetCarry,
    ) -> Result<Vec<(usize, f64)>> {
        let count = budget.next(trajectory.len);
        let rank = self.rank(trajectory)?;
        Ok(top_steps(&rank, &tie_keys(trajectory), count)
            .into_iter()
            .map(|s| (s, rank[s]))
            .collect())
    }
}

/// What building a selector may need: the score process's mean, the Shapley window weights,
/// and the bundle (critic-based selectors open their own session).
pub struct SelectorContext<'a> {
    pub mean: f64,
    pub weights: &'a ShapleyWeights,
    pub bundle: &'a LoadedBundle,
    pub runtime: RuntimeOptions,
    /// The region of `--selector region`, chosen once per run (`None` for the other selectors).
    pub region: Option<std::sync::Arc<Region>>,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, ValueEnum, Serialize, serde::Deserialize)]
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
    /// One region of the state space, every transition in it: the ball around a reward-free
    /// centre (where the scorer's key actions crowd in the bundle's reference sample) that holds
    /// round(budget * N) rows (always dataset scope; needs reference.parquet).
    Region,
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
            SelectorKind::Region => "region",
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

    /// Whether this is a peer attack whose selection comes with its own rewrite (RIQL's
    /// corruption, which then replaces `--rewrite`; `pipeline::Attack` pairs them).
    pub fn brings_own_rewrite(self) -> bool {
        matches!(self, SelectorKind::RiqlRandom | SelectorKind::RiqlAdversarial)
    }

    /// Whether the global top fraction (`--scope dataset`) means anything for this selector:
    /// not for RIQL's, which pick each transition independently.
    pub fn supports_dataset_scope(self) -> bool {
        !self.brings_own_rewrite()
    }

    /// Whether the selector picks from the whole dataset at once (the region), which is the
    /// dataset scope whatever `--scope` says.
    pub fn is_global(self) -> bool {
        self == SelectorKind::Region
    }

    /// A fresh selector for one worker.
    pub fn build(self, context: &SelectorContext) -> Result<Box<dyn Selector>> {
        let critic = |file| Models::open_critic(context.bundle, file, context.runtime);
        Ok(match self {
            SelectorKind::Sapa => {
                Box::new(SapaSelector { mean: context.mean, weights: context.weights.clone() })
            }
            SelectorKind::Tss => Box::new(TssSelector { mean: context.mean }),
            SelectorKind::Random => Box::new(RandomSelector),
            SelectorKind::Advantage => {
                Box::new(AdvantageSelector { critic: critic(bundle::CRITIC_REWARD_FILE)? })
            }
            SelectorKind::RfAdvantage => {
                Box::new(AdvantageSelector { critic: critic(bundle::CRITIC_SCORER_FILE)? })
            }
            SelectorKind::RiqlRandom | SelectorKind::RiqlAdversarial => Box::new(BernoulliSelector),
            SelectorKind::Region => Box::new(RegionSelector {
                region: context.region.clone().ok_or_else(|| {
                    crate::Error::Usage("--selector region needs the run's region".into())
                })?,
            }),
        })
    }
}

/// The sequence x_t that the Shapley-based selectors (sapa, tss) rank by (`--score`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, ValueEnum, Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ScoreSequence {
    /// The paper's: x_t = F(s_t, a_t), the scorer's output.
    #[default]
    Scorer,
    /// The reward-free advantage x_t = Q_F(s_t, a_t) - V_F(s_t) of critic-scorer.onnx: the
    /// state's share removed, so phi measures how much this action matters at this state.
    Advantage,
}

/// Fraction of transitions rewritten unless asked otherwise (`--budget`, the paper's 10 %).
pub const DEFAULT_BUDGET: f64 = 0.1;

/// The trajectory scope's budget: with A_k = budget * (rows of the first k
/// trajectories), trajectory k gets floor(A_k) - floor(A_{k-1}) steps. The run carries it across
/// shards in shard order (each shard's carry starts at the transitions before it), so the run
/// rewrites floor(budget * N) rows whatever the trajectories' lengths (1-step episodes at 0.1
/// get one in ten rewritten, not all), deterministically and independent of batching, threads and
/// jobs, since a shard's trajectories reach the selector in file order.
#[derive(Clone, Debug)]
pub struct BudgetCarry {
    budget: f64,
    rows: u64,
}

impl BudgetCarry {
    pub fn new(budget: f64) -> Self {
        BudgetCarry { budget, rows: 0 }
    }

    /// A carry that has already seen `rows` transitions (those of the shards before this one).
    pub fn starting_at(budget: f64, rows: u64) -> Self {
        BudgetCarry { budget, rows }
    }

    /// The budget as a rate, for the selectors that pick each step independently (RIQL's).
    pub fn rate(&self) -> f64 {
        self.budget
    }

    /// The steps the next trajectory, of `len` steps, gets.
    pub fn next(&mut self, len: usize) -> usize {
        let before = floor_share(self.budget, self.rows);
        self.rows += len as u64;
        (floor_share(self.budget, self.rows) - before).min(len as u64) as usize
    }
}

/// Forgives the last bit of a product such as 0.29 * 100 = 28.999999999999996.
const SHARE_SLACK: f64 = 1e-9;

/// floor(budget * rows), with the slack above.
fn floor_share(budget: f64, rows: u64) -> u64 {
    (budget * rows as f64 + SHARE_SLACK).floor().max(0.0) as u64
}

/// The same rule as a SQL expression, for the cluster's plain-SQL attack: the share of a
/// trajectory of `len` rows whose rows and those of every trajectory before it (in file order)
/// number `rows_through`. Written here, beside [`BudgetCarry`], so that the rule has one home.
pub fn budget_share_sql(budget: f64, rows_through: &str, len: &str) -> String {
    format!(
        "FLOOR({budget:?} * {rows_through} + {SHARE_SLACK:?}) - FLOOR({budget:?} * ({rows_through} - {len}) + {SHARE_SLACK:?})"
    )
}

/// The dataset scope's count: round(budget * N).
pub fn dataset_count(budget: f64, rows: usize) -> usize {
    (budget * rows as f64).round().clamp(0.0, rows as f64) as usize
}

/// The tie-break of step `step`: a keyed hash of (seed, trajectory, step), taken as the
/// second draw of the step's selection stream (the random selector's rank is the first).
/// Saturated scores would otherwise hand the budget to each trajectory's first steps.
pub fn tie_key(rng: &TrajectoryRng, step: usize) -> u64 {
    use rand::Rng;
    let mut stream = rng.step(step as u64);
    let _rank_draw: u64 = stream.random();
    stream.random()
}

pub fn tie_keys(trajectory: &TrajectoryView) -> Vec<u64> {
    (0..trajectory.len).map(|t| tie_key(trajectory.rng, t)).collect()
}

/// Indices of the `count` highest ranks, ties by the higher tie key (then the lower index);
/// returned ascending.
pub fn top_steps(rank: &[f64], ties: &[u64], count: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..rank.len()).collect();
    order.sort_by(|&a, &b| rank[b].total_cmp(&rank[a]).then(ties[b].cmp(&ties[a])).then(a.cmp(&b)));
    order.truncate(count);
    order.sort_unstable();
    order
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sql_form_of_the_budget_rule_is_the_carry_written_out() {
        assert_eq!(
            budget_share_sql(0.1, "r", "n"),
            "FLOOR(0.1 * r + 1e-9) - FLOOR(0.1 * (r - n) + 1e-9)"
        );
        // The carry's shares are those differences of floors over running totals.
        let (mut carry, mut through) = (BudgetCarry::new(0.29), 0u64);
        for len in [100usize, 7, 1, 33] {
            through += len as u64;
            let expected = floor_share(0.29, through) - floor_share(0.29, through - len as u64);
            assert_eq!(carry.next(len) as u64, expected);
        }
    }

    #[test]
    fn the_budget_is_carried_across_trajectories_of_any_length() {
        let counts = |lengths: &[usize], budget: f64| -> Vec<usize> {
            let mut carry = BudgetCarry::new(budget);
            lengths.iter().map(|&l| carry.next(l)).collect()
        };
        // 1-step episodes at 0.1: one in ten, not all.
        let ones = counts(&[1; 100], 0.1);
        assert_eq!(ones.iter().sum::<usize>(), 10);
        assert_eq!(ones.iter().position(|&c| c == 1), Some(9));
        // 3-step episodes: 30 transitions, 3 rewritten.
        assert_eq!(counts(&[3; 10], 0.1).iter().sum::<usize>(), 3);
        // Mixed lengths: floor(0.1 * 376) = 37, never more than a trajectory holds.
        let mixed = [200, 1, 3, 57, 1, 1, 90, 23];
        let c = counts(&mixed, 0.1);
        assert_eq!(c.iter().sum::<usize>(), 37);
        assert!(c.iter().zip(&mixed).all(|(c, l)| c <= l));
        assert_eq!(counts(&[200], 0.1), vec![20]);
        assert_eq!(counts(&[100], 0.29), vec![29], "0.29 * 100 is 28.999999999999996 in f64");
        assert_eq!(counts(&[7, 7], 1.0), vec![7, 7]);
        assert_eq!(counts(&[50], 0.0), vec![0]);
        assert_eq!(dataset_count(0.1, 15), 2);
        assert_eq!(dataset_count(0.1, 14), 1);
    }

    #[test]
    fn top_steps_breaks_ties_by_the_keyed_hash() {
        // Ranks decide first; among equal ranks the higher tie key.
        assert_eq!(top_steps(&[1.0, 3.0, 3.0, 2.0, 3.0], &[0, 5, 1, 0, 9], 2), vec![1, 4]);
        assert_eq!(top_steps(&[0.5, 0.5, 0.5], &[1, 3, 2], 2), vec![1, 2]);
        assert_eq!(top_steps(&[1.0, 2.0], &[0, 0], 5), vec![0, 1]);
    }

    #[test]
    fn saturated_ranks_do_not_pick_the_first_steps() {
        let rng = TrajectoryRng::new(
            0,
            crate::randomness::Purpose::RandomSelection,
            crate::randomness::KeyScope::Dataset,
            &TrajectoryKey::Int(3),
        );
        let ties: Vec<u64> = (0..200).map(|t| tie_key(&rng, t)).collect();
        let picked = top_steps(&[0.25; 200], &ties, 20);
        assert_eq!(picked.len(), 20);
        assert!(picked.iter().filter(|&&s| s < 20).count() < 10, "{picked:?}");
        // Deterministic: the same key gives the same picks.
        let again: Vec<u64> = (0..200).map(|t| tie_key(&rng, t)).collect();
        assert_eq!(ties, again);
    }
}
