//! Keyed randomness: every random draw of step `t` of trajectory `k` comes from a ChaCha stream
//! keyed by `(seed, purpose, k)` and numbered `t`. ChaCha is counter-based, so the draws of a step
//! do not depend on how many steps were processed before it: output is identical whatever the
//! batch size, the thread count or the order in which shards run.

use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::SeedableRng;
use sha2::{Digest, Sha256};

use crate::trajectory_key::TrajectoryKey;

/// Independent uses of randomness, so that e.g. random selection and rewriting never share draws.
#[derive(Clone, Copy, Debug)]
#[repr(u8)]
pub enum Purpose {
    RandomSelection = 1,
    Rewrite = 2,
    Corruption = 3,
}

/// Where a trajectory's key is unique, which decides what joins the key in its randomness.
///
/// The one rule shared by the filter and the SQL functions: an episode-id column names a
/// trajectory across the whole dataset, so the id alone keys it; with end markers trajectories
/// are numbered 0, 1, ... within each file, so the file's name (its path relative to IN) joins
/// the number.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum KeyScope<'a> {
    /// Ids from an episode column: unique in the dataset.
    Dataset,
    /// Ordinals from end markers: unique within this file (relative path, as in the audit).
    File(&'a str),
}

impl<'a> KeyScope<'a> {
    fn name(self) -> &'a str {
        match self {
            KeyScope::Dataset => "",
            KeyScope::File(name) => name,
        }
    }
}

/// A 64-bit identity of a trajectory, the same wherever the trajectory is seen: in `fit`'s
/// reading of D (the reference sample's `trajectory` column) and in a filter run (which
/// neighbour candidates must come from *other* trajectories than the target's).
pub fn trajectory_id(scope: KeyScope, trajectory: &TrajectoryKey) -> u64 {
    let scope = scope.name();
    let mut hasher = Sha256::new();
    hasher.update(b"sapa-filter/trajectory-id/1");
    hasher.update((scope.len() as u64).to_le_bytes());
    hasher.update(scope.as_bytes());
    hasher.update(trajectory.key_bytes());
    let digest = hasher.finalize();
    u64::from_le_bytes(digest[..8].try_into().expect("8 bytes"))
}

/// The generator for one trajectory; [`TrajectoryRng::step`] gives the stream of one step.
#[derive(Clone)]
pub struct TrajectoryRng {
    base: ChaCha8Rng,
}

impl TrajectoryRng {
    pub fn new(seed: u64, purpose: Purpose, scope: KeyScope, trajectory: &TrajectoryKey) -> Self {
        let scope = scope.name();
        let mut hasher = Sha256::new();
        hasher.update(b"sapa-filter/keyed-rng/1");
        hasher.update(seed.to_le_bytes());
        hasher.update([purpose as u8]);
        hasher.update((scope.len() as u64).to_le_bytes());
        hasher.update(scope.as_bytes());
        hasher.update(trajectory.key_bytes());
        TrajectoryRng { base: ChaCha8Rng::from_seed(hasher.finalize().into()) }
    }

    pub fn step(&self, step: u64) -> ChaCha8Rng {
        let mut rng = self.base.clone();
        rng.set_stream(step);
        rng
    }
}

#[cfg(test)]
mod tests {
    use rand::Rng;

    use crate::io::layout::TrajectoryBoundaries;

    use super::*;

    fn first_draw(scope: KeyScope, key: i64) -> u64 {
        TrajectoryRng::new(7, Purpose::Rewrite, scope, &TrajectoryKey::Int(key)).step(3).random()
    }

    #[test]
    fn end_marker_trajectories_are_keyed_by_their_file_and_ids_by_themselves() {
        let ids = TrajectoryBoundaries::EpisodeColumn("episode_id".into());
        let ends = TrajectoryBoundaries::EndMarkers(vec!["terminals".into()]);
        assert_eq!(ids.key_scope("a.parquet"), KeyScope::Dataset);
        assert_eq!(ends.key_scope("a.parquet"), KeyScope::File("a.parquet"));
        // The same ordinal in two files draws differently; the same id in two files does not.
        assert_ne!(
            first_draw(KeyScope::File("a.parquet"), 0),
            first_draw(KeyScope::File("b.parquet"), 0)
        );
        assert_eq!(
            first_draw(ids.key_scope("a.parquet"), 0),
            first_draw(ids.key_scope("b.parquet"), 0)
        );
    }
}
