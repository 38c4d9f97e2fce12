//! The integration tests, one binary with a module per promise: each separate test binary would
//! link the whole crate with every dependency (DataFusion and Ballista among them), so one binary
//! links once (as ripgrep, DataFusion and delta-rs do).

mod common;

mod attack;
mod baselines;
mod cli;
#[cfg(feature = "ballista")]
mod cluster;
mod covertness;
mod datasets;
mod defenders;
mod filter;
#[cfg(feature = "hdf5")]
mod minari_hdf5;
mod models;
mod readme;
mod region;
mod reliability;
#[cfg(feature = "sql")]
mod sql;
