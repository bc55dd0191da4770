//! The robust-CBF safety layer of SAC-RCBF (Emam et al. 2021): a GP model
//! of the dynamics' disturbance and a CBF-QP that corrects the policy's
//! action, differentiable in the nominal action.
//!
//! - [`gp`]: [`DisturbanceGp`], exact GP regression per state dimension
//!   (pinned lengthscale and outputscales, fitted noise, faer linear algebra);
//! - [`qp`]: the 2-variable QP solved exactly by active-set enumeration,
//!   with the affine form of its solution in the nominal action;
//! - [`cars`]: the car-following barriers, nominal model, disturbance labels
//!   and QP constants ([`CbfQpConfig`]), re-derived for the NLBAC env;
//! - [`layer`]: [`SafetyLayer`], the GP, its data and the QP together, as
//!   acting, training and evaluation use them.

pub mod cars;
pub mod gp;
pub mod layer;
pub mod qp;

pub use cars::CbfQpConfig;
pub use gp::DisturbanceGp;
pub use layer::SafetyLayer;
