//! The paper's "Unicycle" task, as one [`crate::task::Task`].
//!
//! - [`env`]: the environment, as the authors' code runs it
//!   (`../shared/spec/unicycle.md`): a unicycle that must reach `(2.5, 2.5)`
//!   past seven hazards, with the look-ahead point `p(x)` as the Lyapunov
//!   network's input; the goal is a true terminal state;
//! - this module: the task's environment and its closed-form transition
//!   signals (for model-based methods).
//!
//! NLBAC's task side is not defined yet ([`Task::nlbac_parts`] keeps the
//! trait's default error): the seven hazard CBFs `h_i = 0.5 (||p(x) - o_i||^2
//! - 0.525^2)`, the CLF on `V(p(x))`, the backup switching rule and the
//! reference's mask convention ([`crate::task::MaskConvention::Reference`])
//! come next, together with the per-algorithm defaults. The reference's
//! warm-up actions come from [`crate::task::gym_seeding`].

pub mod env;

pub use env::{Unicycle, NAME};

use crate::env::{Env, TransitionSignals};
use crate::error::Result;
use crate::task::Task;

/// The Unicycle task.
#[derive(Clone, Copy, Debug, Default)]
pub struct UnicycleTask;

impl Task for UnicycleTask {
    fn name(&self) -> &str {
        NAME
    }

    fn make_env(&self) -> Result<Box<dyn Env>> {
        Ok(Box::new(Unicycle::new()))
    }

    fn signals(&self) -> Result<Box<dyn TransitionSignals>> {
        Ok(Box::new(Unicycle::new()))
    }
}
