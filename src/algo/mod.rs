//! Learning algorithms.
//!
//! - [`nlbac`]: the paper's method (Algorithm 2).

pub mod nlbac;
