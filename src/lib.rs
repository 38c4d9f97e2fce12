//! sapa-filter: the Shapley Action-Poisoning Attack (SAPA) for red-teaming offline-RL datasets.
//!
//! The modules follow the data (see ARCHITECTURE.md):
//! [`io`] reads shards and trajectories -> [`scoring`] runs the bundle's ONNX models ->
//! [`shapley`] computes windowed conditional Shapley values (pure maths) -> [`selection`] picks
//! key actions -> [`rewrite`] replaces them -> [`output`] writes the result whole or not at all.
//! [`pipeline`] drives that path; [`fit`] and [`train`] build model bundles; [`onnx`] writes
//! ONNX; [`audit`] records and restores runs; [`covertness`] measures how visible a run is,
//! with the [`defenders`]' panel; [`defend`] is the defender's side. `sql` puts the functions in
//! DataFusion, and `cluster` (feature `ballista`) on a Ballista cluster.

pub mod audit;
pub mod bundle;
pub mod cli;
#[cfg(feature = "ballista")]
pub mod cluster;
pub mod console;
pub mod covertness;
pub mod defend;
pub mod defenders;
pub mod error;
pub mod fit;
pub mod interrupt;
pub mod io;
pub mod onnx;
pub mod output;
pub mod pipeline;
pub mod progress;
pub mod randomness;
pub mod reference;
pub mod rewrite;
pub mod runtime;
pub mod scoring;
pub mod selection;
pub mod shapley;
#[cfg(feature = "sql")]
pub mod sql;
pub mod train;
pub mod trajectory_key;

pub use error::{Error, Result};
