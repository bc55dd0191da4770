//! The robust-CBF safety layer of SAC-RCBF (Emam et al. 2021): a GP model
//! of the dynamics' disturbance and a CBF-QP that corrects the policy's
//! action, differentiable in the nominal action.
//!
//! - [`gp`]: [`DisturbanceGp`], exact GP regression per state dimension
//!   (pinned lengthscale and outputscales, fitted noise, faer linear algebra);
//! - [`qp`]: the 2-variable QP solved exactly by active-set enumeration,
//!   with the affine form of its solution in the nominal action;
//! - [`RobustCbfModel`]: what a task supplies (its nominal model, the
//!   disturbance label of a transition, the barriers' QP), through
//!   [`crate::task::Task::robust_cbf`];
//! - [`layer`]: [`SafetyLayer`], the GP, its data and the QP together, as
//!   acting, training and evaluation use them.

pub mod gp;
pub mod layer;
pub mod qp;

pub use gp::DisturbanceGp;
pub use layer::SafetyLayer;

use crate::error::Result;

/// A task's nominal model and robust barriers, as SAC-RCBF's safety layer
/// uses them. States are unscaled (`f64`, length [`Self::state_dim`]), the
/// action is one scalar, times are seconds.
pub trait RobustCbfModel: Send + Sync {
    /// Width of the state the GP models.
    fn state_dim(&self) -> usize;
    /// The GP's outputscale prior means per state entry (its std before any
    /// fit), length [`Self::state_dim`].
    fn prior_std(&self) -> Vec<f64>;
    /// The disturbance label `(x' - x - dt (f(x, t) + g(x) u)) / dt` of one
    /// transition (`t` the time before the step, `dt` the step, seconds).
    fn disturbance_label(&self, state: &[f64], u: f64, next_state: &[f64], t: f64, dt: f64) -> Result<Vec<f64>>;
    /// The filtered action in `[u_min, u_max]` for the nominal `u_nom` at
    /// `state` with disturbance stds `sigma`, and the QP solution (its active
    /// set and the affine coefficients of the filtered action in `u_nom`).
    fn filter(&self, state: &[f64], sigma: &[f64], u_nom: f64, u_min: f64, u_max: f64) -> Result<(f64, qp::QpSolution)>;
    /// State entries whose fitted GP noise SAC-RCBF logs, as `(progress.csv
    /// column, entry)`; none by default.
    fn logged_noise(&self) -> Vec<(String, usize)> {
        Vec::new()
    }
}
