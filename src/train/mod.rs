//! Training the bundle's models in Rust with candle (`sapa-filter fit`).

pub mod behaviour;
pub mod critic;
pub mod cvae;
pub mod metrics;
pub mod nn;
pub mod scorer;
