//! Reading datasets: shards, column roles, typed columns and trajectory boundaries.

pub mod columns;
pub mod dataset;
pub mod decode;
pub mod layout;
pub mod lerobot_stats;
#[cfg(feature = "hdf5")]
pub mod minari_hdf5;
pub mod reader;
pub mod trajectory_rows;

use std::path::{Path, PathBuf};

use layout::ColumnRoles;

/// How IN is stored, which decides how its transitions are read and how new actions go back.
/// Chosen here, once, from the path and the column roles; the filter, `fit`, `audit`, `defend`
/// and `restore` each match on it. A new storage is a variant here and an arm in each of them.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Storage {
    /// Parquet transitions (a file, a directory of shards or a glob): read as they are, the
    /// action column rewritten in place of the old one.
    Transitions,
    /// Minari's HDF5 storage, this file: episodes exported to Minari's Parquet storage
    /// (`minari_hdf5::export`), actions written back into a copy of the file.
    MinariHdf5(PathBuf),
    /// One episode per row (`--layout trajectory-rows`): exported to transitions
    /// (`trajectory_rows::export`), actions patched back into the nested column
    /// (`output::trajectory_rows`).
    TrajectoryRows,
}

impl Storage {
    pub fn of(input: &Path, roles: &ColumnRoles) -> Storage {
        match minari_hdf5_file(input) {
            Some(h5) => Storage::MinariHdf5(h5),
            None if roles.trajectory_rows => Storage::TrajectoryRows,
            None => Storage::Transitions,
        }
    }
}

/// The HDF5 file of IN when IN is Minari's HDF5 storage (a `*.hdf5` file, or a directory that
/// holds `main_data.hdf5`), whether or not this build can read it.
fn minari_hdf5_file(input: &Path) -> Option<PathBuf> {
    if input.is_file() {
        return input
            .extension()
            .is_some_and(|e| e == "hdf5" || e == "h5")
            .then(|| input.to_path_buf());
    }
    // A Minari data directory, or the dataset root above it.
    [input.join("main_data.hdf5"), input.join("data/main_data.hdf5")]
        .into_iter()
        .find(|f| f.is_file())
}
