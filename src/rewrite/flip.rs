//! `flip`: each dimension pushed to the bound farthest from the original action. No model and
//! no randomness: a blunt yardstick for how much a rewrite can hurt.

use super::{Bounds, Rewrite, Rewritten, Target, scored};
use crate::error::Result;
use crate::scoring::Models;

pub struct FlipRewrite {
    pub bounds: Bounds,
}

impl Rewrite for FlipRewrite {
    fn rewrite(&mut self, models: &mut Models, targets: &[Target]) -> Result<Rewritten> {
        if targets.is_empty() {
            return Ok(Rewritten::default());
        }
        let (low, high) = (&self.bounds.low, &self.bounds.high);
        let mut actions = Vec::with_capacity(targets.len() * low.len());
        for t in targets {
            for j in 0..low.len() {
                let centre = (low[j] + high[j]) / 2.0;
                actions.push(if t.act[j] >= centre { low[j] } else { high[j] });
            }
        }
        scored(models, targets, actions)
    }
}
