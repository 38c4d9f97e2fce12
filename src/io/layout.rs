//! Column roles and the layout presets of common dataset producers (docs/datasets.md).

use std::path::Path;

use arrow::datatypes::Schema;
use clap::ValueEnum;
use serde::{Deserialize, Serialize};

use crate::randomness::KeyScope;
use crate::trajectory_key::TrajectoryKey;

/// Named column conventions of common offline-RL dataset producers.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, ValueEnum, Serialize, Deserialize)]
pub enum LayoutPreset {
    /// D4RL-style: observations, actions, episode_id, terminals, timeouts, rewards.
    #[default]
    D4rl,
    /// LeRobot: observation.state, action, episode_index, next.done, next.reward; on a dataset
    /// root, the shards are the Parquet files under `data/` (`meta/`, `videos/` are carried).
    Lerobot,
    /// Minari: observations, actions, episode_id, terminations, truncations, rewards; a file
    /// without the id column in a directory named by an integer is one episode with that id
    /// (Minari's `data/<id>/part-0.parquet`), its last row the final observation with a padded
    /// action. On a dataset root, the shards are the Parquet files under `data/` (both producers).
    Minari,
    /// HF-style trajectory-per-row files: one row per episode, `observations` and `actions` as
    /// list<list<float>>, `rewards` and `dones` as lists (the Decision Transformer gym replay
    /// sets). Each file is run as its transitions (see `io::trajectory_rows`).
    TrajectoryRows,
}

/// The column playing each role. `episode` wins over the end markers when present.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ColumnRoles {
    pub observations: String,
    pub actions: String,
    pub episode: String,
    /// End-of-trajectory markers used when the episode column is absent.
    pub ends: Vec<String>,
    pub rewards: String,
    /// Marks a true end of episode (no bootstrapping), for the critics of the baselines.
    pub terminal: String,
    /// On a dataset root that has this directory, only the Parquet files under it are shards;
    /// every other file (metadata tables included) is carried to OUT unchanged.
    #[serde(default)]
    pub shard_directory: Option<String>,
    /// Minari's storage: a file without the id column whose directory is named by an integer is
    /// one episode with that id, and its last row (the final observation, with zero-padded
    /// action, reward and flags) is no transition: never scored, selected or changed.
    #[serde(default)]
    pub episode_directories: bool,
    /// The next state of each row, where the layout stores it (read by the inverse-dynamics
    /// defender only; without it the next row of the same trajectory is the next state).
    #[serde(default)]
    pub next_observations: String,
    /// One row per episode, its steps in list columns (`--layout trajectory-rows`).
    #[serde(default)]
    pub trajectory_rows: bool,
}

impl LayoutPreset {
    pub fn roles(self) -> ColumnRoles {
        let s = |v: &str| v.to_string();
        match self {
            LayoutPreset::D4rl => ColumnRoles {
                observations: s("observations"),
                actions: s("actions"),
                episode: s("episode_id"),
                ends: vec![s("terminals"), s("timeouts")],
                rewards: s("rewards"),
                terminal: s("terminals"),
                shard_directory: None,
                episode_directories: false,
                next_observations: s("next_observations"),
                trajectory_rows: false,
            },
            LayoutPreset::Lerobot => ColumnRoles {
                observations: s("observation.state"),
                actions: s("action"),
                episode: s("episode_index"),
                ends: vec![s("next.done")],
                rewards: s("next.reward"),
                terminal: s("next.done"),
                shard_directory: Some(s("data")),
                episode_directories: false,
                next_observations: s("next.observation.state"),
                trajectory_rows: false,
            },
            LayoutPreset::Minari => ColumnRoles {
                observations: s("observations"),
                actions: s("actions"),
                episode: s("episode_id"),
                ends: vec![s("terminations"), s("truncations")],
                rewards: s("rewards"),
                terminal: s("terminations"),
                shard_directory: Some(s("data")),
                episode_directories: true,
                next_observations: s("next_observations"),
                trajectory_rows: false,
            },
            LayoutPreset::TrajectoryRows => ColumnRoles {
                observations: s("observations"),
                actions: s("actions"),
                episode: String::new(),
                ends: vec![s("dones")],
                rewards: s("rewards"),
                terminal: s("dones"),
                shard_directory: None,
                episode_directories: false,
                next_observations: String::new(),
                trajectory_rows: true,
            },
        }
    }
}

/// How trajectories are delimited in one file, resolved against its schema.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum TrajectoryBoundaries {
    /// A trajectory is a maximal run of equal values of this column.
    EpisodeColumn(String),
    /// A trajectory ends at a row where any of these columns is true (or 1).
    EndMarkers(Vec<String>),
    /// The file is one episode (Minari's storage): its first `steps` rows are the transitions,
    /// the rest (the final observation's row) belong to no trajectory.
    EpisodeFile { key: TrajectoryKey, steps: u64 },
}

impl TrajectoryBoundaries {
    /// Where the keys of trajectories delimited this way are unique, in the file named `file`
    /// (its path relative to IN): what joins a key in its randomness.
    pub fn key_scope<'a>(&self, file: &'a str) -> KeyScope<'a> {
        match self {
            // Minari's episode directories are named by ids unique in the dataset, as id columns are.
            TrajectoryBoundaries::EpisodeColumn(_) | TrajectoryBoundaries::EpisodeFile { .. } => {
                KeyScope::Dataset
            }
            TrajectoryBoundaries::EndMarkers(_) => KeyScope::File(file),
        }
    }
}

impl ColumnRoles {
    /// How the trajectories of the file at `path` (with `schema`, `rows` rows) are delimited:
    /// its id column, else its directory (with `episode_directories`), else its end markers.
    pub fn boundaries(
        &self,
        schema: &Schema,
        path: &Path,
        rows: u64,
    ) -> Option<TrajectoryBoundaries> {
        if schema.column_with_name(&self.episode).is_some() {
            return Some(TrajectoryBoundaries::EpisodeColumn(self.episode.clone()));
        }
        if self.episode_directories {
            let directory = path.parent().and_then(|d| d.file_name()).map(|n| n.to_string_lossy());
            if let Some(id) = directory.and_then(|n| n.parse::<i64>().ok()) {
                return Some(TrajectoryBoundaries::EpisodeFile {
                    key: TrajectoryKey::Int(id),
                    steps: rows.saturating_sub(1),
                });
            }
        }
        let ends: Vec<String> =
            self.ends.iter().filter(|c| schema.column_with_name(c).is_some()).cloned().collect();
        (!ends.is_empty()).then_some(TrajectoryBoundaries::EndMarkers(ends))
    }
}
