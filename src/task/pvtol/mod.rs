//! PVTOL (planar vertical take-off and landing), the paper's second
//! benchmark, as one [`crate::task::Task`].
//!
//! - [`env`](mod@env): the environment, exact to the authors' `PvtolEnv`
//!   (spec `pvtol.md`): the vehicle, the safety pilot that follows
//!   it in x, five hazards, the altitude bounds and the goal terminal;
//! - this module: [`PvtolTask`], registered as `pvtol`, with the environment
//!   and its closed-form signals ([`crate::env::TransitionSignals`]).
//!
//! - [`rcbf`]: SAC-RCBF's nominal model and robust barriers (triple-pole
//!   exponential CBFs on the hazards and the altitude, the pilot as a speed
//!   bound, a thrust band) and their QP constants;
//! - [`nlbac`]: NLBAC's task side (the nine discrete relative-degree-3 CBFs,
//!   the discrete CLF on the 11-d observation, the state map `obs -> [x, y,
//!   atan2, vx, vy, F, x_op]` whose first six entries the NODE predicts while
//!   the pilot follows its known law, the two-flag backup switching rule,
//!   the reference mask convention) and its per-task defaults (the README
//!   command); the baselines' defaults (Lagrangian methods, LAC) come from
//!   [`crate::task::baseline_defaults`]. Constraint sets:
//!   `hand_written` (the default) and `learned_barrier` (the authors'
//!   learned barrier variant).

pub mod env;
pub mod nlbac;
pub mod rcbf;

pub use env::{Pvtol, NAME};

use std::sync::Arc;

use serde_json::{json, Value};

use crate::algo::nlbac::HAND_WRITTEN;
use crate::env::{Env, EnvSpec, TransitionSignals};
use crate::error::Result;
use crate::rcbf::RobustCbfModel;
use crate::task::{barrier_set_defaults, barrier_set_parts, NlbacTaskParts, Task};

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

    fn algo_defaults(&self, algo: &str) -> Value {
        match algo {
            crate::algo::nlbac::train::ALGO => nlbac::nlbac_defaults(),
            // SAC's target entropy -act_dim, and the task's QP constants.
            crate::algo::sac_rcbf::SAC_RCBF => json!({ "target_entropy": -(env::ACT_DIM as f64), "safety": { "qp": rcbf::PvtolQpConfig::default() } }),
            // Cost limit 10.0: a step costs the relative depth in each hit
            // hazard plus the metres outside the pilot's 1 m band and the
            // altitude bounds, so 10 is e.g. 10 steps (0.2 s) 1 m outside the
            // pilot's band per episode. Untrained policies cost far more
            // (PPO-Lag seed 0: 2.4e6, 4.3e4, 4.0e4, 885 in its first 4
            // episodes, falling out of the altitude bounds), so the
            // constraint binds from the start.
            algo => crate::task::baseline_defaults(
                algo,
                crate::task::BaselineBudget { episode_steps: env::MAX_STEPS, episodes: 400, act_dim: env::ACT_DIM, cost_limit: 10.0 },
            ),
        }
    }

    fn nlbac_parts(&self, params: &Value, _spec: &EnvSpec) -> Result<NlbacTaskParts> {
        barrier_set_parts::<nlbac::PvtolParams>(NAME, HAND_WRITTEN, params)
    }

    fn nlbac_constraint_set(&self, set: &str, params: &Value, _spec: &EnvSpec) -> Result<NlbacTaskParts> {
        barrier_set_parts::<nlbac::PvtolParams>(NAME, set, params)
    }

    fn nlbac_constraint_set_defaults(&self, set: &str) -> Result<Value> {
        barrier_set_defaults::<nlbac::PvtolParams>(NAME, set)
    }

    fn robust_cbf(&self, params: &Value) -> Result<Arc<dyn RobustCbfModel>> {
        let qp: rcbf::PvtolQpConfig = crate::task::robust_cbf_params(NAME, params)?;
        qp.validate()?;
        Ok(Arc::new(rcbf::PvtolRcbf { qp }))
    }
}
