//! PVTOL (planar vertical take-off and landing), the paper's second
//! benchmark, as one [`crate::task::Task`].
//!
//! - [`env`]: the environment, exact to the authors' `PvtolEnv`
//!   (`../shared/spec/pvtol.md`): the vehicle, the safety pilot that follows
//!   it in x, five hazards, the altitude bounds and the goal terminal;
//! - this module: [`PvtolTask`], registered as `pvtol`, with the environment
//!   and its closed-form signals ([`crate::env::TransitionSignals`]).
//!
//! NLBAC's task side (the nine discrete high-order CBFs, the CLF on the
//! 11-d observation, the NODE state map `obs -> [x, y, atan2, vx, vy, F]`
//! with the known pilot law, the two-flag backup switching rule, the
//! reference mask convention) and the per-algorithm defaults come next:
//! until then [`crate::task::Task::nlbac_parts`] and
//! [`crate::task::Task::algo_defaults`] keep the trait defaults (NLBAC
//! refuses the task with a one-line error; `nlbac replay --env pvtol`, which
//! only needs the environment, works).

pub mod env;

pub use env::{Pvtol, NAME};

use crate::env::{Env, TransitionSignals};
use crate::error::Result;
use crate::task::Task;

/// The PVTOL task.
#[derive(Clone, Copy, Debug, Default)]
pub struct PvtolTask;

impl Task for PvtolTask {
    fn name(&self) -> &str {
        NAME
    }

    fn make_env(&self) -> Result<Box<dyn Env>> {
        Ok(Box::new(Pvtol::new()))
    }

    fn signals(&self) -> Result<Box<dyn TransitionSignals>> {
        Ok(Box::new(Pvtol::new()))
    }
}
