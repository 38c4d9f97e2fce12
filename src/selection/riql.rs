//! RIQL's selection (Yang et al., ICLR 2024): every transition is corrupted independently with
//! probability `budget`, so the count per trajectory is random (binomial), unlike the ranked
//! selectors, which rewrite exactly their share of the budget (`selection::BudgetCarry`).

use super::{BudgetCarry, RandomSelector, Selector, TrajectoryView};
use crate::error::Result;

pub struct BernoulliSelector;

impl Selector for BernoulliSelector {
    /// The keyed uniform draw of each step (the random selector's); a step is picked when its
    /// draw is below the budget.
    fn rank(&mut self, trajectory: &TrajectoryView) -> Result<Vec<f64>> {
        RandomSelector.rank(trajectory)
    }

    fn needs_scores(&self) -> bool {
        false
    }

    fn select(
        &mut self,
        trajectory: &TrajectoryView,
        budget: &mut BudgetCarry,
    ) -> Result<Vec<(usize, f64)>> {
        let (draws, rate) = (self.rank(trajectory)?, budget.rate());
        Ok(draws.into_iter().enumerate().filter(|(_, u)| *u < rate).collect())
    }
}
