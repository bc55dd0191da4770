//! The paper's "Unicycle" task, as one [`crate::task::Task`].
//!
//! - [`env`]: the environment, as the authors' code runs it
//!   (`../shared/spec/unicycle.md`): a unicycle that must reach `(2.5, 2.5)`
//!   past seven hazards, with the look-ahead point `p(x)` as the Lyapunov
//!   network's input; the goal is a true terminal state;
//! - this module: the task's environment and its closed-form transition
//!   signals (for model-based methods).
//!
//! - [`nlbac`]: NLBAC's task side (the seven hazard CBFs and the CLF on the
//!   look-ahead point, the stuck-detecting backup rule, the observation/state
//!   map, the reference's masks) and its per-task defaults (the README
//!   command). The other algorithms' per-task defaults come with the
//!   three-task benchmark. The reference's warm-up actions come from
//!   [`crate::task::gym_seeding`].

pub mod env;
pub mod nlbac;

pub use env::{Unicycle, NAME};

use serde_json::{json, Value};

use crate::env::{Env, EnvSpec, TransitionSignals};
use crate::error::{NlbacError, Result};
use crate::task::{NlbacTaskParts, Task};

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

    fn algo_defaults(&self, algo: &str) -> Value {
        match algo {
            crate::algo::nlbac::train::ALGO => nlbac::nlbac_defaults(),
            _ => json!({}),
        }
    }

    fn nlbac_parts(&self, params: &Value, _spec: &EnvSpec) -> Result<NlbacTaskParts> {
        let p: nlbac::UnicycleParams = serde_json::from_value(params.clone()).map_err(|e| NlbacError::json("nlbac config `task` (unicycle)", e))?;
        p.validate()?;
        Ok(p.parts())
    }
}
