//! `box`: the CVAE's K candidates plus K uniform draws inside the action bounds, the
//! lowest-scoring of the 2K kept. Stronger than `cvae` where the decoder stays near the data.

use rand::Rng;

use super::cvae::{CvaeRewrite, keep_lowest};
use super::{Rewrite, Rewritten, Target};
use crate::error::Result;
use crate::scoring::Models;

pub struct BoxRewrite {
    pub cvae: CvaeRewrite,
}

impl Rewrite for BoxRewrite {
    fn rewrite(&mut self, models: &mut Models, targets: &[Target]) -> Result<Rewritten> {
        if targets.is_empty() {
            return Ok(Rewritten::default());
        }
        let (k, bounds) = (self.cvae.candidates, &self.cvae.bounds);
        let dims = bounds.dims();
        // The uniform draws follow each target's latents in the same step stream.
        let (decoded, uniform) = self.cvae.decode(models, targets, |rng, out| {
            for _ in 0..k {
                out.extend((0..dims).map(|j| {
                    bounds.low[j] + (bounds.high[j] - bounds.low[j]) * rng.random::<f32>()
                }));
            }
        })?;
        // Candidates grouped per target: its K decoded ones, then its K uniform ones.
        let row = k * dims;
        let candidates: Vec<f32> = (0..targets.len())
            .flat_map(|i| {
                decoded[i * row..(i + 1) * row]
                    .iter()
                    .chain(&uniform[i * row..(i + 1) * row])
                    .copied()
            })
            .collect();
        keep_lowest(models, targets, &candidates, 2 * k)
    }
}
