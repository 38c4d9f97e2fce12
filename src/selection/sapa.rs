//! SAPA: rank by the windowed conditional Shapley value.

use super::{Selector, TrajectoryView};
use crate::error::Result;
use crate::shapley::{ShapleyWeights, conditional_shapley};

pub struct SapaSelector {
    pub mean: f64,
    pub weights: ShapleyWeights,
}

impl Selector for SapaSelector {
    fn rank(&mut self, trajectory: &TrajectoryView) -> Result<Vec<f64>> {
        Ok(conditional_shapley(trajectory.scores, self.mean, &self.weights))
    }
}
