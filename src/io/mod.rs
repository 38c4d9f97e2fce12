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

/// The HDF5 file of IN when IN is Minari's HDF5 storage (a `*.hdf5` file, or a directory that
/// holds `main_data.hdf5`), whether or not this build can read it.
pub fn minari_hdf5_file(input: &std::path::Path) -> Option<std::path::PathBuf> {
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
