//! The robust-CBF safety layer of SAC-RCBF (Emam et al. 2021): a GP model
//! of the dynamics' disturbance and a CBF-QP that corrects the policy's
//! action, differentiable in the nominal action.
//!
//! - [`gp`]: [`DisturbanceGp`], exact GP regression per state dimension
//!   (pinned lengthscale and outputscales, fitted noise, faer linear algebra);
//! - [`qp`]: the QP in `[du_1 .. du_n, eps]` for an `n`-dimensional action,
//!   solved exactly by active-set enumeration, with the affine form of its
//!   solution in the nominal action;
//! - [`RobustCbfModel`]: what a task supplies (its nominal model, the
//!   disturbance label of a transition, the barriers' QP rows and weights),
//!   through [`crate::task::Task::robust_cbf`]; [`filter`] adds the
//!   actuator rows of the action box, solves and clamps, the same for every
//!   task, and [`differentiable_filter`] is its affine form on a batch of
//!   tensors (the actor loss of SAC-RCBF's `diff` mode);
//! - [`robust_term`]: the GP's part of a robust barrier row, shared by the
//!   tasks;
//! - [`layer`]: [`SafetyLayer`], the GP, its data and the QP together, as
//!   acting, training and evaluation use them.

pub mod gp;
pub mod layer;
pub mod qp;

pub use gp::{DisturbanceGp, GpPrediction};
pub use layer::SafetyLayer;

use candle_core::Tensor;

use crate::error::{NlbacError, Result};
use qp::{QpRow, QpSolution};

/// A task's nominal model and robust barriers, as SAC-RCBF's safety layer
/// uses them. States are the environment's unscaled states (`f64`, length
/// [`Self::state_dim`]; [`crate::env::Env::state`] when acting, the image of
/// an observation under [`crate::env::Env::obs_to_state`] in training
/// updates and evaluation, so a model must accept both, e.g. a heading
/// wrapped or not). The GP models the disturbance on its own state
/// ([`Self::gp_state`], length [`Self::gp_dim`]). Actions have
/// [`Self::action_dim`] entries; times are seconds.
pub trait RobustCbfModel: Send + Sync {
    /// Width of the environment state the model reads.
    fn state_dim(&self) -> usize;
    /// Width of the action.
    fn action_dim(&self) -> usize;
    /// Width of the GP's state: the state entries whose disturbance it models.
    fn gp_dim(&self) -> usize {
        self.state_dim()
    }
    /// The GP's input of an environment state, length [`Self::gp_dim`]
    /// (default: the state itself).
    fn gp_state(&self, state: &[f64]) -> Result<Vec<f64>> {
        if state.len() != self.state_dim() {
            return Err(NlbacError::shape("robust-CBF state", self.state_dim(), state.len()));
        }
        Ok(state.to_vec())
    }
    /// The GP's outputscale prior means per GP-state entry (its std before
    /// any fit), length [`Self::gp_dim`].
    fn prior_std(&self) -> Vec<f64>;
    /// The disturbance label `(x' - x - dt (f(x, t) + g(x) u)) / dt` of one
    /// transition on the GP's state entries (`t` the time before the step,
    /// `dt` the step, seconds), length [`Self::gp_dim`].
    fn disturbance_label(&self, state: &[f64], u: &[f64], next_state: &[f64], t: f64, dt: f64) -> Result<Vec<f64>>;
    /// The QP's objective weights `[p_1 .. p_n, p_eps]` (length
    /// [`Self::action_dim`] + 1, all positive).
    fn qp_weights(&self) -> Vec<f64>;
    /// The barrier rows of the QP at `state`, with the GP's prediction `gp`
    /// at [`Self::gp_state`] of it (the actuator rows are added by [`filter`]).
    fn barrier_rows(&self, state: &[f64], gp: &GpPrediction) -> Result<Vec<QpRow>>;
    /// State entries whose fitted GP noise SAC-RCBF logs, as `(progress.csv
    /// column, GP-state entry)`; none by default.
    fn logged_noise(&self) -> Vec<(String, usize)> {
        Vec::new()
    }
}

/// The filtered action `clamp(u_nom + du, low, high)` of `model` at `state`
/// for the nominal `u_nom`, with the GP's prediction `gp`, and the QP
/// solution: the task's barrier rows, then the actuator rows of the box
/// `[low, high]` ([`qp::box_rows`]), solved by [`qp::solve`].
pub fn filter(model: &dyn RobustCbfModel, state: &[f64], gp: &GpPrediction, u_nom: &[f64], low: &[f64], high: &[f64]) -> Result<(Vec<f64>, QpSolution)> {
    let n = model.action_dim();
    if u_nom.len() != n || low.len() != n || high.len() != n {
        return Err(NlbacError::shape(
            "safety filter action (nominal, low, high)",
            n,
            [u_nom.len(), low.len(), high.len()].into_iter().find(|&l| l != n).unwrap_or(n),
        ));
    }
    let mut rows = model.barrier_rows(state, gp)?;
    rows.extend(qp::box_rows(low, high)?);
    let sol = qp::solve(&model.qp_weights(), &rows, u_nom)?;
    let u = (0..n).map(|j| (u_nom[j] + sol.z[j]).clamp(low[j], high[j])).collect();
    Ok((u, sol))
}

/// The filtered actions of a batch as a differentiable function of the
/// nominal actions `action` `(B, n)` (f32) with each row's active set held
/// fixed: `clamp(c0 + (I + C) a, low, high)` per row, with `c0` and `C` of
/// that row's QP solution `solutions[b]` ([`QpSolution::c0`],
/// [`QpSolution::c`]) and the box per entry. Built column by column, `sum_j
/// a_j J_j` with `J_j = e_j + C e_j`, so for `n = 1` it is `clamp(a (1 +
/// c) + c0)`. The gradient to `action` is `I + C` inside the box and 0 on
/// a clamped entry; the solutions are constants.
pub fn differentiable_filter(action: &Tensor, solutions: &[QpSolution], low: &[f64], high: &[f64]) -> Result<Tensor> {
    let (b, n) = action.dims2()?;
    if solutions.len() != b || low.len() != n || high.len() != n || solutions.iter().any(|s| s.n != n) {
        return Err(NlbacError::shape(
            "differentiable filter (solutions, box, action entries)",
            format!("{b} solutions of {n} entries"),
            format!("{} solutions, box of {}", solutions.len(), low.len()),
        ));
    }
    let dev = action.device();
    let c0: Vec<f32> = solutions.iter().flat_map(|s| s.c0[..n].iter().map(|&c| c as f32)).collect();
    let mut sum: Option<Tensor> = None;
    for j in 0..n {
        let column: Vec<f32> = solutions.iter().flat_map(|s| (0..n).map(move |i| ((i == j) as u8 as f64 + s.c[i][j]) as f32)).collect();
        let term = action.narrow(1, j, 1)?.broadcast_mul(&Tensor::from_vec(column, (b, n), dev)?)?;
        sum = Some(match sum {
            None => term,
            Some(s) => (s + term)?,
        });
    }
    let row = |v: &[f64]| Tensor::from_vec(v.iter().map(|&x| x as f32).collect::<Vec<f32>>(), (1, n), dev);
    let sum = sum.ok_or_else(|| NlbacError::shape("differentiable filter action entries", "at least 1", 0))?;
    Ok(sum.add(&Tensor::from_vec(c0, (b, n), dev)?)?.broadcast_maximum(&row(low)?)?.broadcast_minimum(&row(high)?)?)
}

/// The robust part `c . mu - k_d |c| . sigma` of a barrier row whose
/// left-hand side holds `c . D` for a disturbance `D` with GP mean `mu` and
/// std `sigma` (`|c|` element-wise): its worst case over the box `|D - mu|
/// <= k_d sigma`, SAC-RCBF's rule. All three of the same length.
pub fn robust_term(c: &[f64], mu: &[f64], sigma: &[f64], k_d: f64) -> f64 {
    c.iter().zip(mu).zip(sigma).map(|((c, m), s)| c * m - k_d * c.abs() * s).sum()
}

/// Check a task's QP constants (its `safety.qp` section): each `positive`
/// entry finite and `> 0`, each `non_negative` one finite and `>= 0`, given
/// as `(field, value)`; the error names the first bad field.
pub fn check_constants(positive: &[(&str, f64)], non_negative: &[(&str, f64)]) -> Result<()> {
    for (name, v) in positive {
        if !(v.is_finite() && *v > 0.0) {
            return Err(NlbacError::Config(format!("safety.qp `{name}` = {v}: must be a positive number")));
        }
    }
    for (name, v) in non_negative {
        if !(v.is_finite() && *v >= 0.0) {
            return Err(NlbacError::Config(format!("safety.qp `{name}` = {v}: must be a finite number >= 0")));
        }
    }
    Ok(())
}
