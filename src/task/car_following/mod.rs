//! Simulated Car Following, the paper's task, as one [`crate::task::Task`].
//!
//! - [`env`](mod@env): the environment, bit for bit the authors' (spec `car_following.md`);
//! - [`rcbf`]: SAC-RCBF's nominal model, robust barriers and QP constants for it;
//! - this module: NLBAC's constraints, its backup switching rule, and the
//!   task's parameters ([`CarFollowingParams`], the `task` section of NLBAC's
//!   config; defaults = the reference run, README flag `--gamma_b 0.5`).
//!
//! NLBAC's constraints are the two relative-degree-2 CBFs `h = p3 - p4 -
//! delta` and `h = p4 - p5 - delta` (state entries 4, 6, 8) with class-K
//! gain `gamma_b`, and the CLF on the Lyapunov input `[p3, v3, p4, v4]`
//! (entries 4..8) with decrease rate `beta`. The NODE state is the unscaled
//! state, `obs * [100, 30, ...]`.

pub mod env;
pub mod rcbf;

use std::sync::Arc;

use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

pub use env::{CarFollowing, NAME};

use crate::algo::nlbac::switch::{Acting, BackupSwitch, NeverSwitch};
use crate::constraint::{linear_barrier, Clf, Constraint, HighOrderCbf};
use crate::env::{Env, EnvSpec, Step, TransitionSignals};
use crate::error::{NlbacError, Result};
use crate::rcbf::RobustCbfModel;
use crate::task::{MaskConvention, NlbacTaskParts, ScaleMap, Task};

/// The car-following task.
#[derive(Clone, Copy, Debug, Default)]
pub struct CarFollowingTask;

/// NLBAC's task parameters on car following (the `task` section of its config).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CarFollowingParams {
    /// Linear class-K gain of both CBF levels (README `--gamma_b 0.5`).
    pub gamma_b: f64,
    /// CLF decrease rate `beta` in `L(z1) - L(z) + beta L(z) <= 0`.
    pub clf_beta: f64,
    /// CBF safety margin `delta` in `h = gap - delta`, metres (violations count below 2.5 m).
    pub cbf_margin: f64,
    /// The backup switching rule.
    pub backup: CarFollowingSwitchConfig,
}

impl Default for CarFollowingParams {
    fn default() -> Self {
        Self { gamma_b: 0.5, clf_beta: 0.15, cbf_margin: 4.5, backup: CarFollowingSwitchConfig::default() }
    }
}

impl CarFollowingParams {
    /// Reject values that cannot work, naming the field.
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &str, why: &str| Err(NlbacError::Config(format!("task.{field}: {why}")));
        if !(self.gamma_b > 0.0 && self.gamma_b <= 1.0) {
            return bad("gamma_b", "must lie in (0, 1] (a discrete class-K gain)");
        }
        if !(self.clf_beta > 0.0 && self.clf_beta <= 1.0) {
            return bad("clf_beta", "must lie in (0, 1]");
        }
        if !(self.cbf_margin >= 0.0 && self.cbf_margin.is_finite()) {
            return bad("cbf_margin", "must be finite and >= 0 (metres)");
        }
        let b = &self.backup;
        if !(b.unsafe_gap.is_finite() && b.unsafe_gap >= 0.0) {
            return bad("backup.unsafe_gap", "must be finite and >= 0 (metres)");
        }
        if b.max_steps == 0 {
            return bad("backup.max_steps", "must be at least 1");
        }
        if b.min_steps > b.max_steps {
            return bad("backup.min_steps", "must not exceed backup.max_steps");
        }
        Ok(())
    }

    /// The constraints: `cbf_3_4`, `cbf_4_5` (safety), `clf` (stability).
    pub fn constraints(&self) -> Vec<Box<dyn Constraint>> {
        vec![
            Box::new(HighOrderCbf::new("cbf_3_4", 2, self.gamma_b, linear_barrier(4, 6, self.cbf_margin))),
            Box::new(HighOrderCbf::new("cbf_4_5", 2, self.gamma_b, linear_barrier(6, 8, self.cbf_margin))),
            Box::new(Clf::new("clf", vec![4, 5, 6, 7], self.clf_beta)),
        ]
    }
}

/// The reference's backup switching rule on car following.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CarFollowingSwitchConfig {
    /// Whether the backup controller may take over at all (`false`: [`NeverSwitch`]).
    pub enabled: bool,
    /// Gap threshold, metres: a gap below it counts as unsafe.
    pub unsafe_gap: f64,
    /// The backup hands back after at most this many steps.
    pub max_steps: usize,
    /// ... or after at least this many steps once both gaps exceed `unsafe_gap`.
    pub min_steps: usize,
}

impl Default for CarFollowingSwitchConfig {
    fn default() -> Self {
        Self { enabled: true, unsafe_gap: 2.5, max_steps: 15, min_steps: 5 }
    }
}

/// The reference's rule: after a primary step, hand over to the backup when
/// the rear gap `p4 - p5` is below `unsafe_gap` while the CLF target is
/// reached (`|d - 9.5| < 0.5`, the step's `reached`), i.e. when safety and
/// stability conflict; the backup hands back after `max_steps`, or after at
/// least `min_steps` once both gaps exceed `unsafe_gap`. Gaps are read from
/// the new observation times 100 (positions are observed divided by 100).
pub struct CarFollowingSwitch {
    cfg: CarFollowingSwitchConfig,
    acting: Acting,
    streak: usize,
    episode_backup_steps: usize,
}

impl CarFollowingSwitch {
    /// A switch with the given thresholds.
    pub fn new(cfg: CarFollowingSwitchConfig) -> Self {
        Self { cfg, acting: Acting::Primary, streak: 0, episode_backup_steps: 0 }
    }
}

impl BackupSwitch for CarFollowingSwitch {
    fn reset(&mut self, _episode: Option<u64>) {
        self.acting = Acting::Primary;
        self.streak = 0;
        self.episode_backup_steps = 0;
    }

    fn acting(&self) -> Acting {
        self.acting
    }

    fn observe(&mut self, step: &Step) {
        let gap_front = step.obs[4] * 100.0 - step.obs[6] * 100.0;
        let gap_rear = step.obs[6] * 100.0 - step.obs[8] * 100.0;
        let unsafe_gap = self.cfg.unsafe_gap;
        match self.acting {
            Acting::Primary => {
                if gap_rear < unsafe_gap && step.reached {
                    self.acting = Acting::Backup;
                }
            }
            Acting::Backup => {
                self.streak += 1;
                self.episode_backup_steps += 1;
                let both_safe = gap_front > unsafe_gap && gap_rear > unsafe_gap;
                if self.streak >= self.cfg.max_steps || (self.streak >= self.cfg.min_steps && both_safe) {
                    self.acting = Acting::Primary;
                    self.streak = 0;
                }
            }
        }
    }

    fn backup_steps(&self) -> usize {
        self.episode_backup_steps
    }

    fn describe(&self) -> Value {
        json!({
            "rule": "car_following",
            "unsafe_gap": self.cfg.unsafe_gap,
            "max_steps": self.cfg.max_steps,
            "min_steps": self.cfg.min_steps,
        })
    }
}

impl Task for CarFollowingTask {
    fn name(&self) -> &str {
        NAME
    }

    fn make_env(&self) -> Result<Box<dyn Env>> {
        Ok(Box::new(CarFollowing::new()))
    }

    fn signals(&self) -> Result<Box<dyn TransitionSignals>> {
        Ok(Box::new(CarFollowing::new()))
    }

    fn algo_defaults(&self, algo: &str) -> Value {
        match algo {
            crate::algo::nlbac::train::ALGO => json!({ "task": CarFollowingParams::default() }),
            crate::algo::sac_rcbf::SAC_RCBF => json!({ "safety": { "qp": rcbf::CbfQpConfig::retuned() } }),
            _ => json!({}),
        }
    }

    fn nlbac_parts(&self, params: &Value, _spec: &EnvSpec) -> Result<NlbacTaskParts> {
        let p: CarFollowingParams = serde_json::from_value(params.clone()).map_err(|e| NlbacError::json("nlbac config `task` (car-following)", e))?;
        p.validate()?;
        let env = CarFollowing::new();
        let switch: Box<dyn BackupSwitch> = if p.backup.enabled { Box::new(CarFollowingSwitch::new(p.backup.clone())) } else { Box::new(NeverSwitch) };
        Ok(NlbacTaskParts { constraints: p.constraints(), switch, state_map: Box::new(ScaleMap::of_env(&env)?), masks: MaskConvention::Terminal })
    }

    fn robust_cbf(&self, params: &Value) -> Result<Arc<dyn RobustCbfModel>> {
        let qp: rcbf::CbfQpConfig = crate::task::robust_cbf_params(NAME, params)?;
        qp.validate()?;
        Ok(Arc::new(rcbf::CarFollowingRcbf { qp }))
    }
}
