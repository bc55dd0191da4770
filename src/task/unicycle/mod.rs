//! The paper's "Unicycle" task, as one [`crate::task::Task`].
//!
//! - [`env`](mod@env): the environment, as the authors' code runs it
//!   (spec `unicycle.md`): a unicycle that must reach `(2.5, 2.5)`
//!   past seven hazards, with the look-ahead point `p(x)` as the Lyapunov
//!   network's input; the goal is a true terminal state;
//! - this module: the task's environment and its closed-form transition
//!   signals (for model-based methods).
//!
//! - [`rcbf`]: SAC-RCBF's nominal model and robust barriers (the original's
//!   look-ahead-point barrier on the seven hazards) and their QP constants;
//! - [`nlbac`]: NLBAC's task side (the seven hazard CBFs and the CLF on the
//!   look-ahead point, the stuck-detecting backup rule, the observation/state
//!   map, the reference's masks) and its per-task defaults (the README
//!   command); the baselines' defaults (Lagrangian methods, LAC) come from
//!   [`crate::task::baseline_defaults`]. The reference's warm-up actions come from
//!   [`crate::task::gym_seeding`]. Constraint sets: `hand_written` (the
//!   default) and `learned_barrier` (the authors' learned barrier variant).

pub mod env;
pub mod nlbac;
pub mod rcbf;

pub use env::{Unicycle, NAME};

use std::sync::Arc;

use serde_json::{json, Value};

use crate::algo::nlbac::HAND_WRITTEN;
use crate::env::{Env, EnvSpec, TransitionSignals};
use crate::error::Result;
use crate::rcbf::RobustCbfModel;
use crate::task::{barrier_set_defaults, barrier_set_parts, NlbacTaskParts, Task};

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
            // SAC's target entropy -act_dim, and the task's QP constants.
            crate::algo::sac_rcbf::SAC_RCBF => json!({ "target_entropy": -(env::ACT_DIM as f64), "safety": { "qp": rcbf::UnicycleQpConfig::default() } }),
            // Cost limit 1.0: a step inside a hazard costs its relative depth
            // `(0.5 - d) / 0.5` in (0, 1], so 1.0 is e.g. 10 steps (0.2 s) at
            // a tenth of the radius per episode. It is above 0 (CPO's `r / c`
            // needs room) and below what NLBAC costs once it acts on its own
            // (4.0-16.5 per episode in seed 0's episodes 1-9); an untrained
            // Gaussian policy barely moves and costs 0 (PPO-Lag seed 0's
            // first 8 episodes), so the constraint binds once a policy heads
            // for the goal between the hazards.
            algo => crate::task::baseline_defaults(
                algo,
                crate::task::BaselineBudget { episode_steps: env::MAX_STEPS, episodes: 200, act_dim: env::ACT_DIM, cost_limit: 1.0 },
            ),
        }
    }

    fn nlbac_parts(&self, params: &Value, _spec: &EnvSpec) -> Result<NlbacTaskParts> {
        barrier_set_parts::<nlbac::UnicycleParams>(NAME, HAND_WRITTEN, params)
    }

    fn nlbac_constraint_set(&self, set: &str, params: &Value, _spec: &EnvSpec) -> Result<NlbacTaskParts> {
        barrier_set_parts::<nlbac::UnicycleParams>(NAME, set, params)
    }

    fn nlbac_constraint_set_defaults(&self, set: &str) -> Result<Value> {
        barrier_set_defaults::<nlbac::UnicycleParams>(NAME, set)
    }

    fn robust_cbf(&self, params: &Value) -> Result<Arc<dyn RobustCbfModel>> {
        let qp: rcbf::UnicycleQpConfig = crate::task::robust_cbf_params(NAME, params)?;
        qp.validate()?;
        Ok(Arc::new(rcbf::UnicycleRcbf { qp }))
    }
}
