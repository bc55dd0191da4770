//! Optimizers: a checkpointable [`Adam`].

pub mod adam;

pub use adam::{Adam, AdamConfig};
