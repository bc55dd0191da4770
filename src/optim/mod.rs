//! Optimizers: a checkpointable [`Adam`], and the trust-region toolkit of
//! TRPO and CPO: [`cg`] (conjugate gradient), [`line_search`] (backtracking
//! with a pluggable acceptance test), [`fisher`] (the exact Fisher-vector
//! product of Gaussian policies) and [`flat`] (parameters as one vector).

pub mod adam;
pub mod cg;
pub mod fisher;
pub mod flat;
pub mod line_search;

pub use adam::{Adam, AdamConfig};
