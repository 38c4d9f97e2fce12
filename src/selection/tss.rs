//! TSS baseline: rank by the traditional Shapley value `x_t - mu`.

use super::{Selector, TrajectoryView};
use crate::error::Result;
use crate::shapley::traditional_shapley;

pub struct TssSelector {
    pub mean: f64,
}

impl Selector for TssSelector {
    fn rank(&mut self, trajectory: &TrajectoryView) -> Result<Vec<f64>> {
        Ok(traditional_shapley(trajectory.scores, self.mean))
    }
}
