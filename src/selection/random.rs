//! RS baseline: rank by a keyed uniform draw per step, so picks are uniformly random yet
//! reproducible.

use rand::Rng;

use super::{Selector, TrajectoryView};
use crate::error::Result;

pub struct RandomSelector;

impl Selector for RandomSelector {
    fn rank(&mut self, trajectory: &TrajectoryView) -> Result<Vec<f64>> {
        Ok((0..trajectory.len).map(|t| trajectory.rng.step(t as u64).random::<f64>()).collect())
    }

    fn needs_scores(&self) -> bool {
        false
    }
}
