//! What names a trajectory: its episode id, or its number in a file that only end markers
//! delimit. Below both the readers (`io`) and the keyed randomness (`randomness`).

/// Identity of a trajectory, from an integer or string episode column.
#[derive(Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum TrajectoryKey {
    Int(i64),
    Text(String),
}

impl TrajectoryKey {
    /// Bytes that key the per-step randomness (stable across runs and platforms).
    pub fn key_bytes(&self) -> Vec<u8> {
        match self {
            TrajectoryKey::Int(v) => [b"i".as_slice(), &v.to_le_bytes()].concat(),
            TrajectoryKey::Text(s) => [b"s".as_slice(), s.as_bytes()].concat(),
        }
    }
}

impl std::fmt::Display for TrajectoryKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            TrajectoryKey::Int(v) => write!(f, "{v}"),
            TrajectoryKey::Text(s) => write!(f, "{s}"),
        }
    }
}
