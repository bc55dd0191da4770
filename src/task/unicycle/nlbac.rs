//! NLBAC's task side on Unicycle, as the authors' code runs it
//! (`spec/unicycle.md`, "What the NLBAC agent uses").
//!
//! - **State map** ([`UnicycleStateMap`]): the NODE state is `[x, y, atan2(o3,
//!   o2)]` (theta wrapped to `(-pi, pi]`); the observation of a predicted
//!   state is the env's 7-entry formula, differentiable.
//! - **Constraints**: seven relative-degree-1 CBFs, one per hazard, on the
//!   look-ahead point `p(x) = (x + 0.03 cos th, y + 0.03 sin th)`:
//!   `h_i = 0.5 (||p(x) - o_i||^2 - r_c^2)` with `r_c = 1.05 * 0.5`, in the
//!   per-second form `(h_i(x') - h_i(x)) / dt + gamma_b h_i(x) >= 0`; and the
//!   CLF `(V(p(x')) - V(p(x))) / dt + beta V(p(x)) <= 0` on the learned
//!   Lyapunov net of `p`.
//! - **Backup rule** ([`StuckSwitch`]): from the fifth training episode on, the
//!   backup takes over when the look-ahead point has moved less than 0.1 m
//!   over 40 steps on 8 consecutive steps (after step 50), and hands back
//!   after 30 steps or once it is 0.6^(1/2) m from where it took over.
//! - **Masks**: the reference's `1 if step == max_steps else not done`.
//!
//! The `learned_barrier` constraint set ([`BarrierSetParams::learned_barrier_parts`],
//! spec "Learned barrier certificate variant") replaces the seven CBFs by
//! one [`LearnedBarrier`] (discrete, no `/dt`, gain `gamma_b` 5 in the
//! README) and keeps the CLF with `/dt`; it comes without a backup and with
//! plain (unbalanced) CLF terms ([`BarrierSetParams::learned_barrier_defaults`]).

use std::sync::Arc;

use candle_core::Tensor;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use super::env::{COMPASS_EPS, DT, GOAL, HAZARDS, HAZARD_RADIUS, LOOK_AHEAD};
use crate::algo::nlbac::switch::{Acting, BackupSwitch, NeverSwitch};
use crate::constraint::{Clf, Constraint, HighOrderCbf, LearnedBarrier, LearnedBarrierConfig, LyapunovInput};
use crate::env::Step;
use crate::error::{NlbacError, Result};
use crate::task::planar::{heading, heading_and_compass};
use crate::task::{BarrierSetParams, MaskConvention, NlbacTaskParts, StateMap};

/// NLBAC's task parameters on Unicycle (the `task` section of its config).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UnicycleParams {
    /// CBF gain `gamma_b`, 1/s (README `--gamma_b 50`; argparse default 20).
    pub gamma_b: f64,
    /// CLF rate `beta`, 1/s (the reference's `gamma_l = 1.0`).
    pub clf_beta: f64,
    /// Controller margin factor on the hazard radius: `r_c = factor * 0.5` m.
    pub cbf_radius_factor: f64,
    /// The backup switching rule.
    pub backup: StuckSwitchConfig,
    /// The learned barrier's sizes (constraint set `learned_barrier`; absent
    /// from the hand-written set's config).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub learned_barrier: Option<LearnedBarrierConfig>,
}

impl Default for UnicycleParams {
    fn default() -> Self {
        Self { gamma_b: 50.0, clf_beta: 1.0, cbf_radius_factor: 1.05, backup: StuckSwitchConfig::default(), learned_barrier: None }
    }
}

impl BarrierSetParams for UnicycleParams {
    const TASK: &'static str = "unicycle";

    /// Reject values that cannot work, naming the field.
    fn validate(&self) -> Result<()> {
        let bad = |field: &str, why: &str| Err(NlbacError::Config(format!("task.{field}: {why}")));
        for (field, v) in [("gamma_b", self.gamma_b), ("clf_beta", self.clf_beta), ("cbf_radius_factor", self.cbf_radius_factor)] {
            if !(v > 0.0 && v.is_finite()) {
                return bad(field, "must be positive and finite");
            }
        }
        if let Some(lb) = &self.learned_barrier {
            lb.validate("task.learned_barrier")?;
        }
        self.backup.validate()
    }

    /// The seven hazard CBFs (`cbf_hazard_0..6`, in the env's hazard order) and the CLF.
    fn constraints(&self) -> Vec<Box<dyn Constraint>> {
        let r_c = self.cbf_radius_factor * HAZARD_RADIUS;
        let mut out: Vec<Box<dyn Constraint>> = HAZARDS
            .iter()
            .enumerate()
            .map(|(i, &[ox, oy])| {
                let barrier = Arc::new(move |x: &Tensor| -> Result<Tensor> {
                    let p = look_ahead(x)?;
                    let dx = p.narrow(1, 0, 1)?.affine(1.0, -ox)?;
                    let dy = p.narrow(1, 1, 1)?.affine(1.0, -oy)?;
                    Ok((dx.sqr()? + dy.sqr()?)?.affine(0.5, -0.5 * r_c * r_c)?)
                });
                Box::new(HighOrderCbf::new(&format!("cbf_hazard_{i}"), 1, self.gamma_b, barrier).per_second(DT)) as Box<dyn Constraint>
            })
            .collect();
        out.push(self.clf());
        out
    }

    /// The CLF on `V(p(x))`, per second.
    fn clf(&self) -> Box<dyn Constraint> {
        let input: LyapunovInput = Arc::new(look_ahead);
        Box::new(Clf::with_input("clf", input, self.clf_beta).per_second(DT))
    }

    fn parts_with(&self, constraints: Vec<Box<dyn Constraint>>) -> NlbacTaskParts {
        let switch: Box<dyn BackupSwitch> = if self.backup.enabled { Box::new(StuckSwitch::new(self.backup.clone())) } else { Box::new(NeverSwitch) };
        NlbacTaskParts { constraints, switch, state_map: Box::new(UnicycleStateMap), masks: MaskConvention::Reference }
    }

    fn learned_barrier(&self) -> LearnedBarrier {
        LearnedBarrier::new("learned_barrier", self.gamma_b, self.learned_barrier.clone().unwrap_or_default())
    }

    /// The settings of the `learned_barrier` set on Unicycle (its README
    /// command `--gamma_b 5`; no backup policy; the two terms of the loss plain,
    /// no CLF balancing; `B` 9-256-256-1 with Adam 4e-4), laid over
    /// [`nlbac_defaults`].
    fn learned_barrier_defaults() -> Value {
        json!({
            "backup_controller": false,
            "lagrangian": { "clf_balancing": false },
            "task": { "gamma_b": 5.0, "backup": { "enabled": false }, "learned_barrier": LearnedBarrierConfig::default() },
        })
    }
}

/// The per-task defaults of NLBAC on Unicycle: the README command
/// `--gamma_b 50 --updates_per_step 2 --batch_size 128 --start_steps 1000`,
/// the control-affine NODE (f 3-100x4-3, g 3-100x3-6), multipliers clamped to
/// `[0.01, 400]`, and the task section.
pub fn nlbac_defaults() -> Value {
    json!({
        "batch_size": 128,
        "updates_per_step": 2,
        "start_steps": 1000,
        "warmup_actions": "gym",
        "node_field": { "kind": "control_affine", "f_hidden": [100, 100, 100, 100], "g_hidden": [100, 100, 100] },
        "lagrangian": { "lambda_max": 400.0 },
        "task": UnicycleParams::default(),
    })
}

/// `p(x) = (x + l_p cos th, y + l_p sin th)` of states `(B, 3)` -> `(B, 2)`, differentiable.
fn look_ahead(x: &Tensor) -> Result<Tensor> {
    let th = x.narrow(1, 2, 1)?;
    let px = (x.narrow(1, 0, 1)? + th.cos()?.affine(LOOK_AHEAD, 0.0)?)?;
    let py = (x.narrow(1, 1, 1)? + th.sin()?.affine(LOOK_AHEAD, 0.0)?)?;
    Ok(Tensor::cat(&[px, py], 1)?)
}

/// Observations `(B, 7)` to NODE states `(B, 3)` and back (see the module doc).
pub struct UnicycleStateMap;

impl StateMap for UnicycleStateMap {
    fn state_dim(&self) -> usize {
        3
    }

    /// `[o0, o1, atan2(o3, o2)]`; the angle is computed on the host in f32
    /// (Candle has no `atan2`), so no gradient passes (the agent maps only
    /// measured observations this way).
    fn obs_to_state(&self, obs: &Tensor) -> Result<Tensor> {
        let w = obs.dims2()?.1;
        if w != 7 {
            return Err(NlbacError::shape("unicycle observation batch", 7, w));
        }
        Ok(Tensor::cat(&[obs.narrow(1, 0, 2)?, heading(obs, 2)?], 1)?)
    }

    /// The env's observation `[x, y, cos th, sin th, bx/n, by/n, exp(-||goal - (x, y)||)]`.
    fn state_to_obs(&self, state: &Tensor) -> Result<Tensor> {
        let (x, y, th) = (state.narrow(1, 0, 1)?, state.narrow(1, 1, 1)?, state.narrow(1, 2, 1)?);
        let (c, s, compass, closeness) = heading_and_compass(&x, &y, &th, GOAL, COMPASS_EPS)?;
        Ok(Tensor::cat(&[x, y, c, s, compass, closeness], 1)?)
    }
}

/// The reference's stuck detector (`main.py`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StuckSwitchConfig {
    /// Whether the backup may take over at all (`false`: [`NeverSwitch`]).
    pub enabled: bool,
    /// The first training episode (0-based) in which it may (the reference's `i_episode > 3`).
    pub first_episode: u64,
    /// Steps into an episode before the detector looks (`episode_steps >= 50`).
    pub min_steps: usize,
    /// The look-ahead points compared lie this many records apart minus one (`positions[-40:]`).
    pub window: usize,
    /// A squared displacement (m²) over the window at most this counts as stuck.
    pub stuck_distance_sq: f64,
    /// Consecutive stuck steps that hand over to the backup.
    pub stuck_steps: usize,
    /// The backup hands back after this many steps ...
    pub max_backup_steps: usize,
    /// ... or once its squared distance (m²) from where it took over reaches this.
    pub release_distance_sq: f64,
}

impl Default for StuckSwitchConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            first_episode: 4,
            min_steps: 50,
            window: 40,
            stuck_distance_sq: 0.01,
            stuck_steps: 8,
            max_backup_steps: 30,
            release_distance_sq: 0.6,
        }
    }
}

impl StuckSwitchConfig {
    fn validate(&self) -> Result<()> {
        let bad = |field: &str, why: &str| Err(NlbacError::Config(format!("task.backup.{field}: {why}")));
        if self.window < 2 || self.min_steps < self.window {
            return bad("window", "must be at least 2 and at most min_steps");
        }
        if self.stuck_steps == 0 || self.max_backup_steps == 0 {
            return bad("stuck_steps/max_backup_steps", "must be at least 1");
        }
        for (field, v) in [("stuck_distance_sq", self.stuck_distance_sq), ("release_distance_sq", self.release_distance_sq)] {
            if !(v >= 0.0 && v.is_finite()) {
                return bad(field, "must be finite and >= 0 (m²)");
            }
        }
        Ok(())
    }
}

/// The stuck detector: reads the look-ahead point after each step from
/// `Step::lyapunov_input_after` (the env's `next_center_pos`).
pub struct StuckSwitch {
    cfg: StuckSwitchConfig,
    allowed: bool,
    acting: Acting,
    positions: Vec<[f64; 2]>,
    stuck: usize,
    backup_time: usize,
    anchor: [f64; 2],
    episode_backup_steps: usize,
}

impl StuckSwitch {
    /// A rule with the given thresholds.
    pub fn new(cfg: StuckSwitchConfig) -> Self {
        Self { cfg, allowed: false, acting: Acting::Primary, positions: Vec::new(), stuck: 0, backup_time: 0, anchor: [0.0; 2], episode_backup_steps: 0 }
    }
}

impl BackupSwitch for StuckSwitch {
    fn reset(&mut self, episode: Option<u64>) {
        self.allowed = episode.is_none_or(|e| e >= self.cfg.first_episode);
        self.acting = Acting::Primary;
        self.positions.clear();
        self.stuck = 0;
        self.backup_time = 0;
        self.episode_backup_steps = 0;
    }

    fn acting(&self) -> Acting {
        self.acting
    }

    fn observe(&mut self, step: &Step) {
        if self.acting == Acting::Backup {
            self.backup_time += 1;
            self.episode_backup_steps += 1;
        }
        let p = match step.lyapunov_input_after.as_slice() {
            [x, y] => [*x, *y],
            _ => return,
        };
        self.positions.push(p);
        let n = self.positions.len();
        if n < self.cfg.min_steps || !self.allowed {
            return;
        }
        let old = self.positions[n - self.cfg.window];
        let (dx, dy) = (p[0] - old[0], p[1] - old[1]);
        let moved = dx * dx + dy * dy;
        if self.acting == Acting::Primary {
            if moved <= self.cfg.stuck_distance_sq {
                self.stuck += 1;
                if self.stuck >= self.cfg.stuck_steps {
                    self.acting = Acting::Backup;
                    self.stuck = 0;
                    self.anchor = p;
                }
            }
            if moved > self.cfg.stuck_distance_sq && self.stuck > 0 {
                self.stuck = 0;
            }
        }
        if self.acting == Acting::Backup {
            if self.backup_time >= self.cfg.max_backup_steps {
                self.acting = Acting::Primary;
                self.backup_time = 0;
            }
            let (ax, ay) = (p[0] - self.anchor[0], p[1] - self.anchor[1]);
            if ax * ax + ay * ay >= self.cfg.release_distance_sq {
                self.acting = Acting::Primary;
                self.backup_time = 0;
            }
        }
    }

    fn backup_steps(&self) -> usize {
        self.episode_backup_steps
    }

    fn describe(&self) -> Value {
        json!({ "rule": "unicycle_stuck", "config": self.cfg })
    }
}
