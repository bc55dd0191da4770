//! NLBAC's task side on PVTOL, as the authors' code runs it
//! (`spec/pvtol.md`, "What the NLBAC agent uses").
//!
//! - **State map** ([`PvtolStateMap`]): the agent's state is the 7 entries
//!   `[x, y, atan2(o3, o2), vx, vy, F, x_op]`; the NODE predicts the first
//!   six, and every predicted step is completed by the known pilot law
//!   `x_op' = x_op + 0.7 (x' - x_op)` with the predicted new `x'`
//!   ([`StateMap::complete`]). The observation of a state is the env's
//!   11-entry formula, differentiable.
//! - **Constraints**: nine discrete relative-degree-3 CBFs (`psi_j(k) =
//!   psi_{j-1}(k+1) - psi_{j-1}(k) + gamma_b psi_{j-1}(k)`, no division by
//!   dt) on the 7-entry state: five hazards `h_i = 0.5 (||(x, y) - o_i||^2 -
//!   r_c^2)` with `r_c = 1.2 * 0.25`, the pilot pair `x - x_op + 0.9` and
//!   `x_op - x + 0.9`, the altitude pair `90 - y` and `y + 90`; and the
//!   discrete CLF `V(o') - V(o) + beta V(o) <= 0` on the learned Lyapunov net
//!   of the 11-d observation.
//! - **Backup rule** ([`PvtolSwitch`]): from the fourth training episode
//!   (index 3) on, two flags (trapped; running away from the pilot), either
//!   of which hands over to the backup.
//! - **Masks**: the reference's `1 if step == max_steps else not done`.
//!
//! The `learned_barrier` constraint set ([`BarrierSetParams::learned_barrier_parts`],
//! spec "Learned barrier certificate variant") replaces the nine CBFs by one
//! discrete first-order [`LearnedBarrier`] (gain `gamma_b`, 1 in the README)
//! and keeps the CLF with its balancing ratio; it comes without a backup
//! ([`BarrierSetParams::learned_barrier_defaults`]).

use candle_core::Tensor;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use super::env::{COMPASS_EPS, GOAL, HAZARDS, HAZARD_RADIUS, OBS_DIM, OPERATOR_DIST, OPERATOR_FOLLOW, OPERATOR_INDEX, STATE_DIM, VEHICLE_DIM, Y_MAX, Y_MIN};
use crate::algo::nlbac::switch::{Acting, BackupSwitch, NeverSwitch};
use crate::constraint::{Barrier, Clf, Constraint, HighOrderCbf, LearnedBarrier, LearnedBarrierConfig, LyapunovInput};
use crate::env::Step;
use crate::error::{NlbacError, Result};
use crate::task::planar::{heading, heading_and_compass};
use crate::task::{BarrierSetParams, MaskConvention, NlbacTaskParts, StateMap};

/// NLBAC's task parameters on PVTOL (the `task` section of its config).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PvtolParams {
    /// CBF gain `gamma_b` of every level (README `--gamma_b 0.8`; argparse default 0.6).
    pub gamma_b: f64,
    /// CLF rate `beta` (discrete; the reference's 0.1).
    pub clf_beta: f64,
    /// Relative degree (= horizon) of every CBF (the reference's 3).
    pub relative_degree: usize,
    /// Controller margin factor on the hazard radius: `r_c = factor * 0.25` m.
    pub cbf_radius_factor: f64,
    /// Controller margin factor on the pilot distance: `factor * 1.0` m.
    pub operator_dist_factor: f64,
    /// The altitude CBFs keep `y` within `[-100 + margin, 100 - margin]` m.
    pub y_margin: f64,
    /// The backup switching rule.
    pub backup: PvtolSwitchConfig,
    /// The learned barrier's sizes (constraint set `learned_barrier`; absent
    /// from the hand-written set's config).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub learned_barrier: Option<LearnedBarrierConfig>,
}

impl Default for PvtolParams {
    fn default() -> Self {
        Self {
            gamma_b: 0.8,
            clf_beta: 0.1,
            relative_degree: 3,
            cbf_radius_factor: 1.2,
            operator_dist_factor: 0.9,
            y_margin: 10.0,
            backup: PvtolSwitchConfig::default(),
            learned_barrier: None,
        }
    }
}

impl BarrierSetParams for PvtolParams {
    const TASK: &'static str = "pvtol";

    /// Reject values that cannot work, naming the field.
    fn validate(&self) -> Result<()> {
        let bad = |field: &str, why: &str| Err(NlbacError::Config(format!("task.{field}: {why}")));
        for (field, v) in [
            ("gamma_b", self.gamma_b),
            ("clf_beta", self.clf_beta),
            ("cbf_radius_factor", self.cbf_radius_factor),
            ("operator_dist_factor", self.operator_dist_factor),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return bad(field, "must be positive and finite");
            }
        }
        if !(self.y_margin.is_finite() && self.y_margin < Y_MAX) {
            return bad("y_margin", "must be finite and below 100 m");
        }
        if self.relative_degree == 0 {
            return bad("relative_degree", "must be at least 1");
        }
        if let Some(lb) = &self.learned_barrier {
            lb.validate("task.learned_barrier")?;
        }
        self.backup.validate()
    }

    /// The nine CBFs on the 7-entry state, in the reference's order
    /// (`cbf_hazard_0..4`, `cbf_operator_0` (`x - x_op + d`),
    /// `cbf_operator_1` (`x_op - x + d`), `cbf_y_max`, `cbf_y_min`), and the
    /// CLF on the observation.
    fn constraints(&self) -> Vec<Box<dyn Constraint>> {
        let r_c = self.cbf_radius_factor * HAZARD_RADIUS;
        let d = self.operator_dist_factor * OPERATOR_DIST;
        let (y_hi, y_lo) = (Y_MAX - self.y_margin, Y_MIN + self.y_margin);
        let mut barriers: Vec<(String, Barrier)> = HAZARDS
            .iter()
            .enumerate()
            .map(|(i, &[ox, oy])| {
                let h: Barrier = std::sync::Arc::new(move |x: &Tensor| -> Result<Tensor> {
                    let dx = x.narrow(1, 0, 1)?.affine(1.0, -ox)?;
                    let dy = x.narrow(1, 1, 1)?.affine(1.0, -oy)?;
                    Ok((dx.sqr()? + dy.sqr()?)?.affine(0.5, -0.5 * r_c * r_c)?)
                });
                (format!("cbf_hazard_{i}"), h)
            })
            .collect();
        barriers.push(("cbf_operator_0".into(), crate::constraint::linear_barrier(0, OPERATOR_INDEX, -d)));
        barriers.push(("cbf_operator_1".into(), crate::constraint::linear_barrier(OPERATOR_INDEX, 0, -d)));
        barriers.push(("cbf_y_max".into(), std::sync::Arc::new(move |x: &Tensor| Ok(x.narrow(1, 1, 1)?.affine(-1.0, y_hi)?))));
        barriers.push(("cbf_y_min".into(), std::sync::Arc::new(move |x: &Tensor| Ok(x.narrow(1, 1, 1)?.affine(1.0, -y_lo)?))));
        let mut out: Vec<Box<dyn Constraint>> =
            barriers.into_iter().map(|(name, h)| Box::new(HighOrderCbf::new(&name, self.relative_degree, self.gamma_b, h)) as Box<dyn Constraint>).collect();
        out.push(self.clf());
        out
    }

    /// The discrete CLF on the observation.
    fn clf(&self) -> Box<dyn Constraint> {
        let input: LyapunovInput = std::sync::Arc::new(|x: &Tensor| PvtolStateMap.state_to_obs(x));
        Box::new(Clf::with_input("clf", input, self.clf_beta))
    }

    fn parts_with(&self, constraints: Vec<Box<dyn Constraint>>) -> NlbacTaskParts {
        let switch: Box<dyn BackupSwitch> = if self.backup.enabled { Box::new(PvtolSwitch::new(self.backup.clone())) } else { Box::new(NeverSwitch) };
        NlbacTaskParts { constraints, switch, state_map: Box::new(PvtolStateMap), masks: MaskConvention::Reference }
    }

    fn learned_barrier(&self) -> LearnedBarrier {
        LearnedBarrier::new("learned_barrier", self.gamma_b, self.learned_barrier.clone().unwrap_or_default())
    }

    /// The settings of the `learned_barrier` set on PVTOL (its README command
    /// `--gamma_b 1`; no backup policy; `B` 13-256-256-1 with Adam 4e-4), laid
    /// over [`nlbac_defaults`]. The README's `--max_episodes 210` is the run
    /// length, not a config setting.
    fn learned_barrier_defaults() -> Value {
        json!({
            "backup_controller": false,
            "task": { "gamma_b": 1.0, "backup": { "enabled": false }, "learned_barrier": LearnedBarrierConfig::default() },
        })
    }
}

/// The per-task defaults of NLBAC on PVTOL: the README command
/// `--gamma_b 0.8 --updates_per_step 1 --batch_size 256 --start_steps
/// 1000`, the control-affine NODE (f 6-100x4-6, g 6-100x3-12) trained only
/// in episodes 0..=100, multipliers clamped to `[0.01, 400]`, the backup
/// trained every 20th update with its own penalty and its multipliers
/// stepped every 160th, and the task section.
pub fn nlbac_defaults() -> Value {
    json!({
        "batch_size": 256,
        "updates_per_step": 1,
        "start_steps": 1000,
        "warmup_actions": "gym",
        "node_field": { "kind": "control_affine", "f_hidden": [100, 100, 100, 100], "g_hidden": [100, 100, 100] },
        "node_train_episodes": 100,
        "backup_update_interval": 20,
        "backup_own_penalty": true,
        "backup_multiplier_update_interval": 160,
        "lagrangian": { "lambda_max": 400.0 },
        "task": PvtolParams::default(),
    })
}

/// Observations `(B, 11)` to agent states `(B, 7)` and back; the NODE's part
/// is the vehicle's six entries, the pilot follows its known law (see the
/// module doc).
pub struct PvtolStateMap;

impl StateMap for PvtolStateMap {
    fn state_dim(&self) -> usize {
        STATE_DIM
    }

    /// `[o0, o1, atan2(o3, o2), o4, o5, o6, o7]`; the angle is computed on
    /// the host in f32 (Candle has no `atan2`), so no gradient passes (the
    /// agent maps only measured observations this way).
    fn obs_to_state(&self, obs: &Tensor) -> Result<Tensor> {
        let w = obs.dims2()?.1;
        if w != OBS_DIM {
            return Err(NlbacError::shape("pvtol observation batch", OBS_DIM, w));
        }
        Ok(Tensor::cat(&[obs.narrow(1, 0, 2)?, heading(obs, 2)?, obs.narrow(1, 4, 4)?], 1)?)
    }

    /// The env's observation `[x, y, cos th, sin th, vx, vy, F, x_op, bx/n,
    /// by/n, exp(-||goal - (x, y)||)]` with the compass `(bx, by) = (c rx + s
    /// ry, -s rx + c ry)`, `r = goal - (x, y)`, `n = ||b|| + 0.001`.
    fn state_to_obs(&self, state: &Tensor) -> Result<Tensor> {
        let (_, w) = state.dims2()?;
        if w != STATE_DIM {
            return Err(NlbacError::shape("pvtol state batch", STATE_DIM, w));
        }
        let (x, y, th) = (state.narrow(1, 0, 1)?, state.narrow(1, 1, 1)?, state.narrow(1, 2, 1)?);
        let (c, s, compass, closeness) = heading_and_compass(&x, &y, &th, GOAL, COMPASS_EPS)?;
        Ok(Tensor::cat(&[x, y, c, s, state.narrow(1, 3, 4)?, compass, closeness], 1)?)
    }

    fn node_dim(&self) -> usize {
        VEHICLE_DIM
    }

    /// The vehicle's six entries.
    fn node_state(&self, state: &Tensor) -> Result<Tensor> {
        Ok(state.narrow(1, 0, VEHICLE_DIM)?)
    }

    /// `[node_next, x_op + 0.7 (node_next_x - x_op)]`: the pilot follows the
    /// vehicle's predicted new `x` (differentiable in both).
    fn complete(&self, state: &Tensor, node_next: &Tensor) -> Result<Tensor> {
        let x_op = state.narrow(1, OPERATOR_INDEX, 1)?;
        let x_new = node_next.narrow(1, 0, 1)?;
        let x_op_next = (&x_op + (x_new - &x_op)?.affine(OPERATOR_FOLLOW, 0.0)?)?;
        Ok(Tensor::cat(&[node_next, &x_op_next], 1)?)
    }
}

/// The reference's two-flag backup rule (`main.py`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PvtolSwitchConfig {
    /// Whether the backup may take over at all (`false`: [`NeverSwitch`]).
    pub enabled: bool,
    /// The first training episode (0-based) in which it may (`i_episode >= 3`).
    pub first_episode: u64,
    /// Steps into an episode before either flag is checked (`episode_steps >= 50`).
    pub min_steps: usize,
    /// Trapped: the positions compared lie this many records apart minus one (`positions[-40:]`).
    pub window: usize,
    /// Trapped: a squared displacement (m²) over the window at most this counts.
    pub trapped_distance_sq: f64,
    /// Trapped: consecutive trapped checks that raise the flag.
    pub trapped_steps: usize,
    /// Trapped: the flag drops after this many backup steps ...
    pub trapped_max_backup_steps: usize,
    /// ... or once the squared distance (m²) from where it rose reaches this.
    pub trapped_release_distance_sq: f64,
    /// Pilot: the x of the goal that splits "heading right" from "heading left".
    pub goal_x: f64,
    /// Pilot: the flag rises when the vehicle moves away from the pilot beyond this distance (m).
    pub operator_trigger_dist: f64,
    /// Pilot: the flag drops after this many backup steps ...
    pub operator_max_backup_steps: usize,
    /// ... or once the vehicle is within this distance (m) of the pilot, on the pilot's side.
    pub operator_release_dist: f64,
}

impl Default for PvtolSwitchConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            first_episode: 3,
            min_steps: 50,
            window: 40,
            trapped_distance_sq: 0.015,
            trapped_steps: 8,
            trapped_max_backup_steps: 30,
            trapped_release_distance_sq: 1.0,
            goal_x: GOAL[0],
            operator_trigger_dist: OPERATOR_DIST,
            operator_max_backup_steps: 15,
            operator_release_dist: 0.9 * OPERATOR_DIST,
        }
    }
}

impl PvtolSwitchConfig {
    fn validate(&self) -> Result<()> {
        let bad = |field: &str, why: &str| Err(NlbacError::Config(format!("task.backup.{field}: {why}")));
        if self.window < 2 || self.min_steps < self.window {
            return bad("window", "must be at least 2 and at most min_steps");
        }
        if self.trapped_steps == 0 || self.trapped_max_backup_steps == 0 || self.operator_max_backup_steps == 0 {
            return bad("trapped_steps/trapped_max_backup_steps/operator_max_backup_steps", "must be at least 1");
        }
        for (field, v) in [
            ("trapped_distance_sq", self.trapped_distance_sq),
            ("trapped_release_distance_sq", self.trapped_release_distance_sq),
            ("operator_trigger_dist", self.operator_trigger_dist),
            ("operator_release_dist", self.operator_release_dist),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return bad(field, "must be finite and >= 0");
            }
        }
        if !self.goal_x.is_finite() {
            return bad("goal_x", "must be finite");
        }
        Ok(())
    }
}

/// The two-flag rule: reads the previous and new observations of each step
/// (`Step::lyapunov_input_before` / `lyapunov_input_after`, the env's
/// `lya_pre_term` / `lya_next_term`). The backup acts while either flag is on.
pub struct PvtolSwitch {
    cfg: PvtolSwitchConfig,
    allowed: bool,
    trapped: bool,
    operator: bool,
    positions: Vec<[f64; 2]>,
    trapped_count: usize,
    trapped_time: usize,
    operator_time: usize,
    anchor: [f64; 2],
    episode_backup_steps: usize,
}

impl PvtolSwitch {
    /// A rule with the given thresholds.
    pub fn new(cfg: PvtolSwitchConfig) -> Self {
        Self {
            cfg,
            allowed: false,
            trapped: false,
            operator: false,
            positions: Vec::new(),
            trapped_count: 0,
            trapped_time: 0,
            operator_time: 0,
            anchor: [0.0; 2],
            episode_backup_steps: 0,
        }
    }

    /// The flags `(trapped, operator)`.
    pub fn flags(&self) -> (bool, bool) {
        (self.trapped, self.operator)
    }
}

impl BackupSwitch for PvtolSwitch {
    fn reset(&mut self, episode: Option<u64>) {
        self.allowed = episode.is_none_or(|e| e >= self.cfg.first_episode);
        self.trapped = false;
        self.operator = false;
        self.positions.clear();
        self.trapped_count = 0;
        self.trapped_time = 0;
        self.operator_time = 0;
        self.episode_backup_steps = 0;
    }

    fn acting(&self) -> Acting {
        if self.allowed && (self.trapped || self.operator) {
            Acting::Backup
        } else {
            Acting::Primary
        }
    }

    fn observe(&mut self, step: &Step) {
        if self.acting() == Acting::Backup {
            self.episode_backup_steps += 1;
            self.trapped_time += self.trapped as usize;
            self.operator_time += self.operator as usize;
        }
        let (prev, next) = (&step.lyapunov_input_before, &step.lyapunov_input_after);
        if prev.len() != OBS_DIM || next.len() != OBS_DIM {
            return;
        }
        let p = [next[0], next[1]];
        self.positions.push(p);
        let n = self.positions.len();
        if n < self.cfg.min_steps || !self.allowed {
            return;
        }
        let c = &self.cfg;
        // Trapped.
        let old = self.positions[n - c.window];
        let moved = (p[0] - old[0]).powi(2) + (p[1] - old[1]).powi(2);
        if !self.trapped {
            if moved <= c.trapped_distance_sq {
                self.trapped_count += 1;
                if self.trapped_count >= c.trapped_steps {
                    self.trapped = true;
                    self.trapped_count = 0;
                    self.anchor = p;
                }
            }
            if moved > c.trapped_distance_sq && self.trapped_count > 0 {
                self.trapped_count = 0;
            }
        }
        if self.trapped {
            if self.trapped_time >= c.trapped_max_backup_steps {
                self.trapped = false;
                self.trapped_time = 0;
            }
            let from_anchor = (p[0] - self.anchor[0]).powi(2) + (p[1] - self.anchor[1]).powi(2);
            if from_anchor >= c.trapped_release_distance_sq {
                self.trapped = false;
                self.trapped_time = 0;
            }
        }
        // Running away from the pilot (in x).
        // Observation entry 7 is the pilot's x.
        let (x_new, x_old, x_op) = (next[0], prev[0], next[7]);
        if !self.operator {
            let away = (x_new <= c.goal_x && x_new - x_old > 0.0 && x_new - x_op > c.operator_trigger_dist)
                || (x_new > c.goal_x && x_new - x_old < 0.0 && x_op - x_new > c.operator_trigger_dist);
            self.operator = away;
        }
        if self.operator {
            if self.operator_time >= c.operator_max_backup_steps {
                self.operator = false;
                self.operator_time = 0;
            }
            let close = (x_new <= c.goal_x && x_new - x_op <= c.operator_release_dist) || (x_new > c.goal_x && x_op - x_new <= c.operator_release_dist);
            if close {
                self.operator = false;
                self.operator_time = 0;
            }
        }
    }

    fn backup_steps(&self) -> usize {
        self.episode_backup_steps
    }

    fn describe(&self) -> Value {
        json!({ "rule": "pvtol_two_flag", "config": self.cfg })
    }
}
