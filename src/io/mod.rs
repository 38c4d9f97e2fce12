//! Reading datasets: shards, column roles, typed columns and trajectory boundaries.

pub mod columns;
pub mod decode;
pub mod layout;
pub mod reader;
