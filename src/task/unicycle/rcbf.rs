//! SAC-RCBF's robust CBF-QP for the Unicycle: the original's unicycle
//! barrier (yemam3/SAC-RCBF and Mod-RL-RCBF, `rcbf_sac/diff_cbf_qp.py`; the
//! design and the reasons for each constant in `paper/rcbf_tasks_plan.md`
//! §2-3 and `paper/rcbf_constants.md`) on the NLBAC environment.
//!
//! Nominal model: `f = 0`, `g(x) = [[cos th, 0], [sin th, 0], [0, 1]]` on
//! `x = [x, y, th]`, `u = [v, w]` (the env without its "unknown"
//! speed loss, which the GP learns). The barriers sit on the look-ahead
//! point `p(x) = (x + l_p cos th, y + l_p sin th)` ([`super::env::look_ahead`],
//! `l_p = 0.03` m), whose input matrix `g_p = R(th) diag(1, l_p) = [[c, -l_p
//! s], [s, l_p c]]` is invertible: relative degree 1 in both inputs. For
//! hazard `o_i` (all seven, [`super::env::HAZARDS`]) with margin `r_c`:
//! ```text
//! e = p - o_i,   h_i = (|e|^2 - r_c^2) / 2   (m^2)
//! e . mu_p - k_d |e| . sigma_p + e . g_p (u_nom + du) + gamma_b h_i^3 + c_eps eps >= 0
//! ```
//! a cubic class-K condition (the original's `gamma_b * h^3`, `gamma_b` in
//! 1/(s m^4)). The GP disturbance `D = (D_x, D_y, D_th)` enters `p` as
//! `D_p = D_xy + g_p [0, D_th]`, so the mean maps to `mu_p = mu_xy + l_p
//! (-s, c) mu_th` and the std, element-wise through `|g_p|`, to `sigma_p =
//! (sigma_x + l_p |s| sigma_th, sigma_y + l_p |c| sigma_th)`; the robust part
//! is [`crate::rcbf::robust_term`] on `(e, mu_p, sigma_p)`. The QP variables
//! are `[dv, dw, eps]` with `P = diag(weight_action, weight_slack)`; the
//! actuator rows are the env's box `[-3.5, 3.5] x [-12, 12]` (the env does
//! not clip; the original's extra clip to `+-1` does not apply).
//!
//! The GP models all three state entries on `[x, y, th]` with `th` wrapped
//! into `(-pi, pi]` ([`wrap_angle`]); the label's heading difference is
//! wrapped too ([`euler_label`]), so the agent's `atan2` heading crossing
//! `pi` does not read as a turn-rate disturbance of `2 pi / dt`.

use serde::{Deserialize, Serialize};

use super::env::{ACT_DIM, HAZARDS, LOOK_AHEAD, STATE_DIM};
use crate::error::{NlbacError, Result};
use crate::rcbf::qp::QpRow;
use crate::rcbf::{check_constants, robust_term, GpPrediction, RobustCbfModel};
use crate::task::planar::{euler_label, wrap_angle};

/// Index of the heading in the state.
const HEADING: usize = 2;

/// The CBF-QP constants (the `safety.qp` section of SAC-RCBF's config on
/// this task); the defaults are the original's, with the margin rescaled
/// to NLBAC's hazards (`paper/rcbf_constants.md`, Unicycle).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UnicycleQpConfig {
    /// Gain `gamma_b` (1/(s m^4)) of the cubic class-K term `gamma_b h^3`
    /// (the original's README and argparse value, 20).
    pub gamma_b: f64,
    /// Margin `r_c` (m) in `h = (|p - o|^2 - r_c^2) / 2`: both of the
    /// original's rules (1.2 r, r + 0.1) give 0.6 for NLBAC's hazard radius 0.5.
    pub radius: f64,
    /// Objective weights of the corrections `[dv, dw]` (the original's `P`, `[1, 1e-2]`).
    pub weight_action: [f64; ACT_DIM],
    /// Objective weight of the slack (the original's 1e5).
    pub weight_slack: f64,
    /// Coefficient of the slack in each barrier row (the original's 1).
    pub slack_coef: f64,
    /// Confidence multiplier on the GP std (the original's training QP
    /// applies none: 1).
    pub k_d: f64,
}

impl Default for UnicycleQpConfig {
    fn default() -> Self {
        Self { gamma_b: 20.0, radius: 0.6, weight_action: [1.0, 1e-2], weight_slack: 1e5, slack_coef: 1.0, k_d: 1.0 }
    }
}

impl UnicycleQpConfig {
    /// Check the constants; the error names the bad one.
    pub fn validate(&self) -> Result<()> {
        check_constants(
            &[
                ("gamma_b", self.gamma_b),
                ("radius", self.radius),
                ("weight_action[0]", self.weight_action[0]),
                ("weight_action[1]", self.weight_action[1]),
                ("weight_slack", self.weight_slack),
                ("slack_coef", self.slack_coef),
            ],
            &[("k_d", self.k_d)],
        )
    }
}

/// The GP outputscale prior means on `[x, y, th]` (the original's
/// `MAX_STD['Unicycle']`).
pub const PRIOR_STD: [f64; STATE_DIM] = [0.2, 0.2, 0.2];

/// The state as a fixed-size array (errors on a wrong length).
fn state_array(state: &[f64]) -> Result<[f64; STATE_DIM]> {
    state.try_into().map_err(|_| NlbacError::shape("unicycle state", STATE_DIM, state.len()))
}

/// The nominal field `g(x) u = [c v, s v, w]` (`f = 0`).
pub fn nominal_field(state: &[f64; STATE_DIM], u: &[f64; ACT_DIM]) -> [f64; STATE_DIM] {
    let (s, c) = state[HEADING].sin_cos();
    [c * u[0], s * u[0], u[1]]
}

/// The GP's mean and std on `[x, y, th]` mapped to the look-ahead point at
/// heading `th`: `(mu_p, sigma_p)` (module doc).
pub fn output_disturbance(th: f64, gp: &GpPrediction) -> ([f64; 2], [f64; 2]) {
    let (s, c) = th.sin_cos();
    let (m, d) = (&gp.mean, &gp.std);
    let mu = [m[0] - LOOK_AHEAD * s * m[2], m[1] + LOOK_AHEAD * c * m[2]];
    let sigma = [d[0] + LOOK_AHEAD * s.abs() * d[2], d[1] + LOOK_AHEAD * c.abs() * d[2]];
    (mu, sigma)
}

/// SAC-RCBF's model of the Unicycle with the QP constants `qp`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct UnicycleRcbf {
    /// The QP constants.
    pub qp: UnicycleQpConfig,
}

impl RobustCbfModel for UnicycleRcbf {
    fn state_dim(&self) -> usize {
        STATE_DIM
    }

    fn action_dim(&self) -> usize {
        ACT_DIM
    }

    /// `[x, y, th]` with `th` wrapped into `(-pi, pi]`.
    fn gp_state(&self, state: &[f64]) -> Result<Vec<f64>> {
        let x = state_array(state)?;
        Ok(vec![x[0], x[1], wrap_angle(x[HEADING])])
    }

    fn prior_std(&self) -> Vec<f64> {
        PRIOR_STD.to_vec()
    }

    fn disturbance_label(&self, state: &[f64], u: &[f64], next_state: &[f64], _t: f64, dt: f64) -> Result<Vec<f64>> {
        let (x, xn) = (state_array(state)?, state_array(next_state)?);
        let u: [f64; ACT_DIM] = u.try_into().map_err(|_| NlbacError::shape("unicycle action", ACT_DIM, u.len()))?;
        Ok(euler_label(&x, &xn, &nominal_field(&x, &u), dt, HEADING))
    }

    fn qp_weights(&self) -> Vec<f64> {
        vec![self.qp.weight_action[0], self.qp.weight_action[1], self.qp.weight_slack]
    }

    /// One row per hazard, in [`HAZARDS`] order.
    fn barrier_rows(&self, state: &[f64], gp: &GpPrediction) -> Result<Vec<QpRow>> {
        let x = state_array(state)?;
        if gp.mean.len() != STATE_DIM || gp.std.len() != STATE_DIM {
            return Err(NlbacError::shape("unicycle GP prediction", STATE_DIM, gp.mean.len().min(gp.std.len())));
        }
        let p = super::env::look_ahead(&x);
        let (s, c) = x[HEADING].sin_cos();
        let (mu_p, sigma_p) = output_disturbance(x[HEADING], gp);
        let cfg = &self.qp;
        HAZARDS
            .iter()
            .map(|o| {
                let e = [p[0] - o[0], p[1] - o[1]];
                let h = 0.5 * (e[0] * e[0] + e[1] * e[1] - cfg.radius * cfg.radius);
                // e . g_p: the coefficients of [v, w] in dh/dt.
                let lg = [e[0] * c + e[1] * s, LOOK_AHEAD * (e[1] * c - e[0] * s)];
                let lhs0 = cfg.gamma_b * h * h * h + robust_term(&e, &mu_p, &sigma_p, cfg.k_d);
                QpRow::barrier(lhs0, &lg, cfg.slack_coef)
            })
            .collect()
    }

    fn logged_noise(&self) -> Vec<(String, usize)> {
        vec![("gp_noise_x".into(), 0), ("gp_noise_y".into(), 1)]
    }
}
