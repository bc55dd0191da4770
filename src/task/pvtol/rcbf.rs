//! SAC-RCBF's robust CBF-QP for PVTOL, designed for the NLBAC environment
//! in the style of the original's own PVTOL QP (Mod-RL-RCBF) and its robust
//! term (`paper/rcbf_tasks_plan.md` §4.1-4.4; constants and the filter-only
//! check in `paper/rcbf_constants.md`, PVTOL).
//!
//! Nominal model: the env's exact dynamics on the vehicle `s = [x, y, th,
//! vx, vy, F]`, `u = [u_F, w]` ([`drift`] and [`INPUT_GAIN`]): `p = (x, y)`,
//! `v = (vx, vy)`, acceleration `a = (-F sin th, F cos th - 1)`, with the
//! thrust direction `n = (-sin th, cos th)` and `t = (-cos th, -sin th)`, so
//! `da/dt = n u_F + F t w`. The pilot `x_op` is not read: its constraint is
//! replaced by the exact sufficient bound `|vx| <= V` (below).
//!
//! Barriers and their derivatives along the nominal field (a [`Jet`]):
//! - position barriers with `grad h = e`, Hessian `kappa I`: the five
//!   hazards `h = (|p - o_i|^2 - r_c^2) / 2` (`e = p - o_i`, `kappa = 1`)
//!   and the altitude bounds `h = y_bound - y`, `h = y + y_bound` (`e = (0,
//!   -+1)`, `kappa = 0`), relative degree 3:
//!   ```text
//!   dh = e . v,   ddh = kappa |v|^2 + e . a,   h''' = 3 kappa v . a + (e . n) u_F + F (e . t) w
//!   ```
//! - the pilot bounds `h = V - vx` and `h = V + vx` (`sign = +1, -1`),
//!   relative degree 2: `dh = sign F sin th`, `ddh = sign (sin th u_F + F cos
//!   th w)`. With the known pilot law `d+ = 0.3 (d + dt vx)` for `d = x -
//!   x_op` (and `d = 0` at reset), `|vx| <= V = 105` m/s keeps `|d| <= 0.9`
//!   forever, NLBAC's margin on the env's pilot limit 1;
//! - the thrust band `h = (band^2 - (F - 1)^2) / 2` (Mod-RL-RCBF's thrust
//!   row, band 0.5; see [`PvtolQpConfig::thrust_band`]), relative degree 1:
//!   `dh = -(F - 1) u_F`.
//!
//! Each barrier of relative degree `r` is enforced as the exponential
//! (high-order) CBF with an `r`-fold pole at `-gamma`,
//! `sum_k a_k h^(k) + c_eps eps >= 0` with `(s + gamma)^r = sum_k a_k s^k`
//! ([`binomial_poles`]; `h''' + 3 gamma ddh + 3 gamma^2 dh + gamma^3 h` for
//! the position barriers). A disturbance `D_v` of the velocity entries,
//! `dv/dt = a + D_v`, enters `h^(k)` as `dist_k . D_v` to first order
//! (`dist_2 = e`, `dist_3 = 3 kappa v`; pilot: `dist_1 = (-sign, 0)`; the
//! unmodelled `dD/dt` dropped), so the left-hand side holds `c . D_v` with
//! `c = sum_k a_k dist_k`, bounded by [`robust_term`] with the GP's mean and
//! std of `(vx, vy)`. The QP variables are `[du_F, dw, eps]`, one shared
//! slack; the actuator rows are the env's box `[-3.5, 3.5] x [-15, 15]`.
//!
//! The GP models the six vehicle entries on `[x, y, th, vx, vy, F]` with
//! `th` wrapped into `(-pi, pi]` ([`wrap_angle`], labels through
//! [`euler_label`]); the env has no disturbance, so the labels are zero up to
//! rounding (and the wrap jumps the wrapped labels remove).

use serde::{Deserialize, Serialize};

use super::env::{drift, ACT_DIM, GRAVITY, HAZARDS, INPUT_GAIN, STATE_DIM, VEHICLE_DIM};
use crate::error::{NlbacError, Result};
use crate::rcbf::qp::QpRow;
use crate::rcbf::{check_constants, robust_term, GpPrediction, RobustCbfModel};
use crate::task::planar::{euler_label, wrap_angle};

/// Index of the heading in the state.
const HEADING: usize = 2;
/// Indices of `(vx, vy)` in the state (the GP entries of the robust term).
const VELOCITY: [usize; 2] = [3, 4];
/// The largest relative degree of a barrier.
const MAX_DEGREE: usize = 3;

/// The CBF-QP constants (the `safety.qp` section of SAC-RCBF's config on
/// this task); the defaults are the proposal of `paper/rcbf_tasks_plan.md`
/// §4.4 plus the thrust band its table leaves as an option, checked by the
/// filter-only runs of `paper/rcbf_constants.md`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PvtolQpConfig {
    /// The pole `gamma` (1/s) of every row: a triple pole for the position
    /// barriers, a double one for the pilot bounds (Mod-RL-RCBF's PVTOL value, 1.5).
    pub gamma: f64,
    /// Hazard margin `r_c` (m) in `h = (|p - o|^2 - r_c^2) / 2`: 1.2 times
    /// the hazard radius 0.25, also NLBAC's own.
    pub radius: f64,
    /// Altitude bound (m): `|y| <= y_bound` (NLBAC's 90 within the env's 100).
    pub y_bound: f64,
    /// Speed bound `V` (m/s) on `|vx|`, sufficient for the pilot's 0.9 m (module doc).
    pub max_vx: f64,
    /// The thrust band `|F - 1| <= thrust_band` (per unit mass, around
    /// hover), a relative-degree-1 row `h = (band^2 - (F - 1)^2) / 2` with
    /// pole `gamma`; `null` drops it. 0.5 by default, Mod-RL-RCBF's thrust
    /// row for this vehicle. It is no NLBAC constraint, but the env bounds
    /// neither `F` nor the acceleration: without it a nominal policy that
    /// keeps a small bias in `u_F` drives `|F|` to tens, where the box cannot
    /// meet every row at once and the speed and altitude rows are violated
    /// (`paper/rcbf_constants.md`, PVTOL: 38-826 violation steps per
    /// episode under constant nominal actions, none with the band).
    pub thrust_band: Option<f64>,
    /// Objective weights of the corrections `[du_F, dw]` (Mod-RL-RCBF's PVTOL `[1.5, 0.3]`).
    pub weight_action: [f64; ACT_DIM],
    /// Objective weight of the one slack (1e5).
    pub weight_slack: f64,
    /// Coefficient of the slack in each barrier row (1).
    pub slack_coef: f64,
    /// Confidence multiplier on the GP std (1, as the original's training QP).
    pub k_d: f64,
}

impl Default for PvtolQpConfig {
    fn default() -> Self {
        Self {
            gamma: 1.5,
            radius: 0.3,
            y_bound: 90.0,
            max_vx: 105.0,
            thrust_band: Some(0.5),
            weight_action: [1.5, 0.3],
            weight_slack: 1e5,
            slack_coef: 1.0,
            k_d: 1.0,
        }
    }
}

impl PvtolQpConfig {
    /// Check the constants; the error names the bad one.
    pub fn validate(&self) -> Result<()> {
        let mut positive = vec![
            ("gamma", self.gamma),
            ("radius", self.radius),
            ("y_bound", self.y_bound),
            ("max_vx", self.max_vx),
            ("weight_action[0]", self.weight_action[0]),
            ("weight_action[1]", self.weight_action[1]),
            ("weight_slack", self.weight_slack),
            ("slack_coef", self.slack_coef),
        ];
        positive.extend(self.thrust_band.map(|band| ("thrust_band", band)));
        check_constants(&positive, &[("k_d", self.k_d)])
    }
}

/// The GP outputscale prior means on `[x, y, th, vx, vy, F]`: 0 on the
/// integrators the env integrates exactly, 0.2 on the velocities where an
/// unknown force would act (the cars' pattern).
pub const PRIOR_STD: [f64; VEHICLE_DIM] = [0.0, 0.0, 0.0, 0.2, 0.2, 0.0];

/// One barrier's derivatives along the nominal field at a state, up to its
/// relative degree `r` (1 to 3).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Jet {
    /// The relative degree.
    pub degree: usize,
    /// `h^(k)` for `k < degree` (entries past it are 0).
    pub lower: [f64; MAX_DEGREE],
    /// `h^(degree) = top0 + top_u . u`: the part without the input ...
    pub top0: f64,
    /// ... and the coefficients of `[u_F, w]`.
    pub top_u: [f64; ACT_DIM],
    /// `dist[k]`: the coefficients of `D_v = (D_vx, D_vy)` in `h^(k)`, `k <= degree`.
    pub dist: [[f64; 2]; MAX_DEGREE + 1],
}

/// The vehicle state as a fixed-size array from a 7-entry env state (errors
/// on a wrong length).
fn vehicle(state: &[f64]) -> Result<[f64; VEHICLE_DIM]> {
    if state.len() != STATE_DIM {
        return Err(NlbacError::shape("pvtol state", STATE_DIM, state.len()));
    }
    let mut s = [0.0; VEHICLE_DIM];
    s.copy_from_slice(&state[..VEHICLE_DIM]);
    Ok(s)
}

/// The nominal field `f(s) + g u` on the vehicle state (the env's own [`drift`] and [`INPUT_GAIN`]).
pub fn nominal_field(s: &[f64; VEHICLE_DIM], u: &[f64; ACT_DIM]) -> [f64; VEHICLE_DIM] {
    let f = drift(s);
    let mut out = [0.0; VEHICLE_DIM];
    for i in 0..VEHICLE_DIM {
        out[i] = f[i] + INPUT_GAIN[i][0] * u[0] + INPUT_GAIN[i][1] * u[1];
    }
    out
}

/// The jet of a position barrier with value `h`, gradient `e` and Hessian
/// `kappa I` at vehicle state `s` (module doc).
fn position_jet(s: &[f64; VEHICLE_DIM], h: f64, e: [f64; 2], kappa: f64) -> Jet {
    let (sn, cs) = s[HEADING].sin_cos();
    let (v, f) = ([s[3], s[4]], s[5]);
    let a = [-f * sn, f * cs - 1.0];
    let (n, t) = ([-sn, cs], [-cs, -sn]);
    let dot = |p: [f64; 2], q: [f64; 2]| p[0] * q[0] + p[1] * q[1];
    Jet {
        degree: 3,
        lower: [h, dot(e, v), kappa * dot(v, v) + dot(e, a)],
        top0: 3.0 * kappa * dot(v, a),
        top_u: [dot(e, n), f * dot(e, t)],
        dist: [[0.0; 2], [0.0; 2], e, [3.0 * kappa * v[0], 3.0 * kappa * v[1]]],
    }
}

/// The jet of the pilot bound `h = max_vx - sign vx` (`sign = +-1`) at vehicle state `s`.
fn pilot_jet(s: &[f64; VEHICLE_DIM], max_vx: f64, sign: f64) -> Jet {
    let (sn, cs) = s[HEADING].sin_cos();
    let f = s[5];
    Jet {
        degree: 2,
        lower: [max_vx - sign * s[3], sign * f * sn, 0.0],
        top0: 0.0,
        top_u: [sign * sn, sign * f * cs],
        dist: [[0.0; 2], [-sign, 0.0], [0.0; 2], [0.0; 2]],
    }
}

/// The jet of the thrust band `h = (band^2 - (F - 1)^2) / 2` at vehicle
/// state `s`: relative degree 1, `dh = -(F - 1) u_F`.
fn thrust_jet(s: &[f64; VEHICLE_DIM], band: f64) -> Jet {
    let df = s[5] - GRAVITY;
    Jet { degree: 1, lower: [0.5 * (band * band - df * df), 0.0, 0.0], top0: 0.0, top_u: [-df, 0.0], dist: [[0.0; 2]; MAX_DEGREE + 1] }
}

/// The jets of every barrier at the 7-entry env `state`, in row order: the
/// hazards in [`HAZARDS`] order, `y <= y_bound`, `y >= -y_bound`, `vx <=
/// max_vx`, `vx >= -max_vx`, and the thrust band if set.
pub fn jets(cfg: &PvtolQpConfig, state: &[f64]) -> Result<Vec<Jet>> {
    let s = vehicle(state)?;
    let (x, y) = (s[0], s[1]);
    let mut out: Vec<Jet> = HAZARDS
        .iter()
        .map(|o| {
            let e = [x - o[0], y - o[1]];
            position_jet(&s, 0.5 * (e[0] * e[0] + e[1] * e[1] - cfg.radius * cfg.radius), e, 1.0)
        })
        .collect();
    out.push(position_jet(&s, cfg.y_bound - y, [0.0, -1.0], 0.0));
    out.push(position_jet(&s, y + cfg.y_bound, [0.0, 1.0], 0.0));
    out.push(pilot_jet(&s, cfg.max_vx, 1.0));
    out.push(pilot_jet(&s, cfg.max_vx, -1.0));
    out.extend(cfg.thrust_band.map(|band| thrust_jet(&s, band)));
    Ok(out)
}

/// The coefficients `[a_0 .. a_r]` of `(s + gamma)^r` (`a_k` that of `s^k`,
/// `a_r = 1`): the exponential CBF of relative degree `r` with an `r`-fold
/// pole at `-gamma` is `sum_k a_k h^(k) >= 0`.
pub fn binomial_poles(gamma: f64, r: usize) -> Vec<f64> {
    let mut a = vec![1.0];
    for _ in 0..r {
        let mut next = vec![0.0; a.len() + 1];
        for (k, ak) in a.iter().enumerate() {
            next[k] += gamma * ak;
            next[k + 1] += ak;
        }
        a = next;
    }
    a
}

/// SAC-RCBF's model of PVTOL with the QP constants `qp`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PvtolRcbf {
    /// The QP constants.
    pub qp: PvtolQpConfig,
}

impl RobustCbfModel for PvtolRcbf {
    fn state_dim(&self) -> usize {
        STATE_DIM
    }

    fn action_dim(&self) -> usize {
        ACT_DIM
    }

    fn gp_dim(&self) -> usize {
        VEHICLE_DIM
    }

    /// The vehicle `[x, y, th, vx, vy, F]` with `th` wrapped into `(-pi, pi]`.
    fn gp_state(&self, state: &[f64]) -> Result<Vec<f64>> {
        let mut s = vehicle(state)?;
        s[HEADING] = wrap_angle(s[HEADING]);
        Ok(s.to_vec())
    }

    fn prior_std(&self) -> Vec<f64> {
        PRIOR_STD.to_vec()
    }

    fn disturbance_label(&self, state: &[f64], u: &[f64], next_state: &[f64], _t: f64, dt: f64) -> Result<Vec<f64>> {
        let (s, sn) = (vehicle(state)?, vehicle(next_state)?);
        let u: [f64; ACT_DIM] = u.try_into().map_err(|_| NlbacError::shape("pvtol action", ACT_DIM, u.len()))?;
        Ok(euler_label(&s, &sn, &nominal_field(&s, &u), dt, HEADING))
    }

    fn qp_weights(&self) -> Vec<f64> {
        vec![self.qp.weight_action[0], self.qp.weight_action[1], self.qp.weight_slack]
    }

    /// One row per [`jets`] entry, in its order.
    fn barrier_rows(&self, state: &[f64], gp: &GpPrediction) -> Result<Vec<QpRow>> {
        if gp.mean.len() != VEHICLE_DIM || gp.std.len() != VEHICLE_DIM {
            return Err(NlbacError::shape("pvtol GP prediction", VEHICLE_DIM, gp.mean.len().min(gp.std.len())));
        }
        let cfg = &self.qp;
        let mu = VELOCITY.map(|i| gp.mean[i]);
        let sigma = VELOCITY.map(|i| gp.std[i]);
        let poles: Vec<Vec<f64>> = (0..=MAX_DEGREE).map(|r| binomial_poles(cfg.gamma, r)).collect();
        jets(cfg, state)?
            .iter()
            .map(|jet| {
                let a = &poles[jet.degree];
                let mut c = [0.0; 2];
                for (k, ak) in a.iter().enumerate() {
                    c[0] += ak * jet.dist[k][0];
                    c[1] += ak * jet.dist[k][1];
                }
                let lhs0 = (0..jet.degree).map(|k| a[k] * jet.lower[k]).sum::<f64>() + jet.top0 + robust_term(&c, &mu, &sigma, cfg.k_d);
                QpRow::barrier(lhs0, &jet.top_u, cfg.slack_coef)
            })
            .collect()
    }

    fn logged_noise(&self) -> Vec<(String, usize)> {
        vec![("gp_noise_vx".into(), VELOCITY[0]), ("gp_noise_vy".into(), VELOCITY[1])]
    }
}
