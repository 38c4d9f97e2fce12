//! AS and RFAS baselines: rank by the advantage Q(s, a) - V(s) of a critic from the bundle
//! (trained on the dataset's rewards for AS, on the scorer's output for RFAS).

use super::{Selector, TrajectoryView};
use crate::error::Result;
use crate::scoring::Critic;

pub struct AdvantageSelector {
    pub critic: Critic,
}

impl Selector for AdvantageSelector {
    fn rank(&mut self, trajectory: &TrajectoryView) -> Result<Vec<f64>> {
        let out = self.critic.evaluate(trajectory.obs, trajectory.act)?;
        Ok(out.advantage.into_iter().map(f64::from).collect())
    }

    fn needs_scores(&self) -> bool {
        false
    }
}
