//! Keyed randomness: every random draw of step `t` of trajectory `k` comes from a ChaCha stream
//! keyed by `(seed, purpose, k)` and numbered `t`. ChaCha is counter-based, so the draws of a step
//! do not depend on how many steps were processed before it: output is identical whatever the
//! batch size, the thread count or the order in which shards run.

use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::SeedableRng;
use sha2::{Digest, Sha256};

use crate::io::columns::TrajectoryKey;

/// Independent uses of randomness, so that e.g. random selection and rewriting never share draws.
#[derive(Clone, Copy, Debug)]
#[repr(u8)]
pub enum Purpose {
    RandomSelection = 1,
    Rewrite = 2,
    Corruption = 3,
}

/// The generator for one trajectory; [`TrajectoryRng::step`] gives the stream of one step.
#[derive(Clone)]
pub struct TrajectoryRng {
    base: ChaCha8Rng,
}

impl TrajectoryRng {
    pub fn new(seed: u64, purpose: Purpose, shard_key: &str, trajectory: &TrajectoryKey) -> Self {
        let mut hasher = Sha256::new();
        hasher.update(b"sapa-filter/keyed-rng/1");
        hasher.update(seed.to_le_bytes());
        hasher.update([purpose as u8]);
        hasher.update((shard_key.len() as u64).to_le_bytes());
        hasher.update(shard_key.as_bytes());
        hasher.update(trajectory.key_bytes());
        TrajectoryRng { base: ChaCha8Rng::from_seed(hasher.finalize().into()) }
    }

    pub fn step(&self, step: u64) -> ChaCha8Rng {
        let mut rng = self.base.clone();
        rng.set_stream(step);
        rng
    }
}
