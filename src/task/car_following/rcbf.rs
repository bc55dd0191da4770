//! SAC-RCBF's robust CBF-QP for car following, re-derived for the NLBAC
//! environment (spec `baselines.md` §3.2, §3.4).
//!
//! The nominal model is the env's drift with gain 1 instead of the unknown
//! 1.1 ([`drift_with_gain`]): `v_des = 3` (car 1: `3 - 4 sin t`), brake
//! thresholds 6.5 and 13, car 4 a double integrator with input gain
//! `g = 1`. (The original QP hard-codes `v_des = 30`, thresholds 6 and
//! `g = 50` for its own env; left as is, its barrier would be loosened by
//! ~10^3 here.) The disturbance label of a transition is
//! `d = (x' - x - dt (f(x, t) + g u)) / dt`, in units of `dx/dt`.
//!
//! Barriers on the gaps to car 3 (ahead) and car 5 (behind), radius `r`:
//! ```text
//! h1 = ((p3 - p4)^2 - r^2) / 2,  dh1 = (p4 - p3)(v4 - v3),
//! Lf2h1 = (v4 - v3)^2 + (p4 - p3)(a4 - a3),  LgLfh1 = (p4 - p3) g,
//! R1 = |p3 - p4| (sigma_v3 + sigma_v4)                    (robust term, GP std only)
//! ```
//! (`h2` likewise with car 5), enforced as the exponential CBF with a double
//! pole at `-gamma_b`: `Lf2h - R + 2 gamma_b dh + gamma_b^2 h + LgLfh (u_nom + u_c) + c_eps eps >= 0`.
//! With the actuator rows `u_min <= u_nom + u_c <= u_max` (no slack, so the
//! QP is always feasible) this is [`crate::rcbf::qp`]'s problem with `n = 1`;
//! the filtered action is `clamp(u_nom + u_c, u_min, u_max)`
//! ([`crate::rcbf::filter`]). The GP's mean does not enter (the original's
//! car rows use its std only).

use serde::{Deserialize, Serialize};

use super::env::{drift_with_gain, INPUT_INDEX, STATE_DIM};
use crate::error::{NlbacError, Result};
use crate::rcbf::qp::QpRow;
use crate::rcbf::{check_constants, GpPrediction, RobustCbfModel};

/// The CBF-QP constants.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CbfQpConfig {
    /// Pole `gamma_b` (1/s) of the exponential CBF `ddh + 2 gamma_b dh + gamma_b^2 h >= 0`.
    pub gamma_b: f64,
    /// Collision radius `r` (m) in `h = (gap^2 - r^2) / 2`.
    pub radius: f64,
    /// Objective weight of the action correction, `P[0, 0]`.
    pub weight_action: f64,
    /// Objective weight of the slack, `P[1, 1]`.
    pub weight_slack: f64,
    /// Coefficient of the slack in each barrier row.
    pub slack_coef: f64,
}

impl CbfQpConfig {
    /// The original constants (`diff_cbf_qp.py`, README `--gamma_b 20`),
    /// tuned for the SAC-RCBF env (`g = 50`, `v ~ 30` m/s).
    pub fn original() -> Self {
        Self { gamma_b: 20.0, radius: 3.5, weight_action: 0.1, weight_slack: 10.0, slack_coef: 200.0 }
    }

    /// Our constants for the NLBAC env (`g = 1`, `v ~ 3` m/s, `|u| <= 3`),
    /// chosen from the filter-only sweep `cargo run --release --example
    /// rcbf_constants` (`paper/rcbf_constants.md`): no learning, the GP at
    /// its prior, 20 episodes per cell.
    ///
    /// - `weight_slack = 1e4`, `slack_coef = 1`: relaxing a barrier row by 1
    ///   through the slack costs `weight_slack / slack_coef^2 / 2 = 5e3`,
    ///   through the action about `0.1 / 2 / |LgLfh|^2 ~ 5e-4` at a 9.5 m
    ///   gap, so the slack is used only when the actuator limits make the
    ///   barriers infeasible. With the original 10 / 200^2 the slack is ~31x
    ///   cheaper than the action at `g = 1` and the filter mostly relaxes
    ///   the constraint (§3.4).
    /// - `gamma_b = 4`: cars 2, 3 and 5 brake with `k = 20` behind a
    ///   threshold, so the nominal `a3`, `a5` (inside `Lf2h`) swing by tens
    ///   of m/s^2 within a step; a small pole lets those swings decide the
    ///   row (and makes it infeasible), a large one (20) lets the gap close
    ///   within a few steps. In the sweep, 4 is the only pole with 0
    ///   violations under random and zero nominal actions at radius 4.5.
    /// - `radius = 4.5` m: NLBAC's own CBF margin; 3-3.5 m leaves 10-17
    ///   violations per episode at `gamma_b = 4`, and 4.5 m still lets a
    ///   simple gap tracker earn 146 reward per episode through the filter
    ///   (132 without it): the rewarded band stays reachable.
    pub fn retuned() -> Self {
        Self { gamma_b: 4.0, radius: 4.5, weight_action: 0.1, weight_slack: 1e4, slack_coef: 1.0 }
    }

    /// Check the constants; the error names the bad one.
    pub fn validate(&self) -> Result<()> {
        check_constants(
            &[
                ("gamma_b", self.gamma_b),
                ("radius", self.radius),
                ("weight_action", self.weight_action),
                ("weight_slack", self.weight_slack),
                ("slack_coef", self.slack_coef),
            ],
            &[],
        )
    }
}

impl Default for CbfQpConfig {
    fn default() -> Self {
        Self::retuned()
    }
}

/// The state as a fixed-size array (errors on a wrong length).
pub fn state_array(state: &[f64]) -> Result<[f64; STATE_DIM]> {
    state.try_into().map_err(|_| NlbacError::shape("car-following state", STATE_DIM, state.len()))
}

/// The nominal drift `f(x, t)` and the input column `g` (`g[v4] = 1`).
pub fn nominal(state: &[f64; STATE_DIM], t: f64) -> ([f64; STATE_DIM], [f64; STATE_DIM]) {
    let mut g = [0.0; STATE_DIM];
    g[INPUT_INDEX] = 1.0;
    (drift_with_gain(state, t, 1.0), g)
}

/// The disturbance label `(x' - x - dt (f(x, t) + g u)) / dt` of one
/// transition (`t` the time before the step, seconds; `u` car 4's acceleration).
pub fn disturbance_label(state: &[f64], u: f64, next_state: &[f64], t: f64, dt: f64) -> Result<[f64; STATE_DIM]> {
    let x = state_array(state)?;
    let xn = state_array(next_state)?;
    let (f, g) = nominal(&x, t);
    let mut d = [0.0; STATE_DIM];
    for i in 0..STATE_DIM {
        d[i] = (xn[i] - x[i] - dt * (f[i] + g[i] * u)) / dt;
    }
    Ok(d)
}

/// The two barrier rows at `state` with disturbance stds `sigma` (length
/// 10): to car 3, then to car 5 (the actuator rows of the box come from
/// [`crate::rcbf::filter`]).
pub fn qp_rows(cfg: &CbfQpConfig, state: &[f64], sigma: &[f64]) -> Result<[QpRow; 2]> {
    let x = state_array(state)?;
    if sigma.len() != STATE_DIM {
        return Err(NlbacError::shape("disturbance std", STATE_DIM, sigma.len()));
    }
    let (f, g) = nominal(&x, 0.0);
    let gain = g[7];
    let (p4, v4, a4) = (x[6], x[7], f[7]);
    let barrier = |p: f64, v: f64, a: f64, sigma_other: f64| -> Result<QpRow> {
        let h = 0.5 * ((p - p4) * (p - p4) - cfg.radius * cfg.radius);
        let dh = (p4 - p) * (v4 - v);
        let lf2h = (v4 - v) * (v4 - v) + (p4 - p) * (a4 - a);
        let lglfh = (p4 - p) * gain;
        let robust = (p - p4).abs() * (sigma_other + sigma[7]);
        QpRow::barrier(lf2h - robust + 2.0 * cfg.gamma_b * dh + cfg.gamma_b * cfg.gamma_b * h, &[lglfh], cfg.slack_coef)
    };
    Ok([barrier(x[4], x[5], f[5], sigma[5])?, barrier(x[8], x[9], f[9], sigma[9])?])
}

/// The GP outputscale prior means of the original, per state entry
/// `[p1 v1 ... p5 v5]`: 0.2 for velocities, 0 for positions.
pub const PRIOR_STD: [f64; STATE_DIM] = [0.0, 0.2, 0.0, 0.2, 0.0, 0.2, 0.0, 0.2, 0.0, 0.2];

/// The car-following robust CBFs with the QP constants `qp`: SAC-RCBF's
/// model of this task.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CarFollowingRcbf {
    /// The QP constants.
    pub qp: CbfQpConfig,
}

impl RobustCbfModel for CarFollowingRcbf {
    fn state_dim(&self) -> usize {
        STATE_DIM
    }

    fn action_dim(&self) -> usize {
        1
    }

    fn prior_std(&self) -> Vec<f64> {
        PRIOR_STD.to_vec()
    }

    fn disturbance_label(&self, state: &[f64], u: &[f64], next_state: &[f64], t: f64, dt: f64) -> Result<Vec<f64>> {
        match u {
            [u] => Ok(disturbance_label(state, *u, next_state, t, dt)?.to_vec()),
            other => Err(NlbacError::shape("car-following action", 1, other.len())),
        }
    }

    fn qp_weights(&self) -> Vec<f64> {
        vec![self.qp.weight_action, self.qp.weight_slack]
    }

    fn barrier_rows(&self, state: &[f64], gp: &GpPrediction) -> Result<Vec<QpRow>> {
        Ok(qp_rows(&self.qp, state, &gp.std)?.to_vec())
    }

    fn logged_noise(&self) -> Vec<(String, usize)> {
        vec![("gp_noise_v3".into(), 5), ("gp_noise_v4".into(), 7)]
    }
}
