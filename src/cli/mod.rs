//! The `nlbac` command's subcommands, as library functions (so that tests and
//! experiments call exactly what the binary runs).
//!
//! - [`train`]: `nlbac train`, resumable runs in an output directory.
//! - [`eval`]: `nlbac eval` and `nlbac act`, running trained controllers.
//! - [`check_update`]: `nlbac check-update`, update-level parity with a record
//!   of the authors' code.
//! - `nlbac replay` lives in [`crate::env::replay`].

pub mod check_update;
pub mod eval;
pub mod train;
