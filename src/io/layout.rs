//! Column roles and the layout presets of common dataset producers (SPEC section 1).

use arrow::datatypes::Schema;
use clap::ValueEnum;
use serde::{Deserialize, Serialize};

/// Named column conventions of common offline-RL dataset producers.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, ValueEnum, Serialize, Deserialize)]
pub enum LayoutPreset {
    /// D4RL-style: observations, actions, episode_id, terminals, timeouts, rewards.
    #[default]
    D4rl,
    /// LeRobot: observation.state, action, episode_index, next.done, next.reward.
    Lerobot,
    /// Minari: observations, actions, episode_id, terminations, truncations, rewards.
    Minari,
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
            },
            LayoutPreset::Lerobot => ColumnRoles {
                observations: s("observation.state"),
                actions: s("action"),
                episode: s("episode_index"),
                ends: vec![s("next.done")],
                rewards: s("next.reward"),
                terminal: s("next.done"),
            },
            LayoutPreset::Minari => ColumnRoles {
                observations: s("observations"),
                actions: s("actions"),
                episode: s("episode_id"),
                ends: vec![s("terminations"), s("truncations")],
                rewards: s("rewards"),
                terminal: s("terminations"),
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
}

impl ColumnRoles {
    pub fn boundaries(&self, schema: &Schema) -> Option<TrajectoryBoundaries> {
        if schema.column_with_name(&self.episode).is_some() {
            return Some(TrajectoryBoundaries::EpisodeColumn(self.episode.clone()));
        }
        let ends: Vec<String> = self.ends.iter().filter(|c| schema.column_with_name(c).is_some()).cloned().collect();
        (!ends.is_empty()).then_some(TrajectoryBoundaries::EndMarkers(ends))
    }
}
