//! The exact Fisher-vector product of a diagonal Gaussian policy, without
//! second-order autodiff.
//!
//! For `pi_theta(a|s) = N(mu_theta(s), diag(sigma^2))` with a state-independent
//! `log sigma`, the Hessian at `theta_old` of the mean KL the policies use,
//! ```text
//! KL(theta) = 1/N sum_i sum_j [ ((mu_old - mu)^2 + sigma^2) / (2 (sigma_old^2 + eps)) - 1/2
//!                               + log sigma_old - log sigma ]       (eps = 1e-8)
//! ```
//! is block diagonal (the cross terms vanish at `theta_old`):
//! ```text
//! H = [ 1/N sum_i J_i^T M J_i     0                      ]    M = diag(1 / (sigma^2 + eps))
//!     [ 0                         diag(2 sigma^2 / (sigma^2 + eps)) ]
//! ```
//! with `J_i = d mu(s_i) / d theta_mu`. [`GaussianFisher::apply`] returns
//! `(H + damping I) v` as
//! 1. `u = J v_mu`, a Jacobian-vector product by forward tangents (exact;
//!    [`GaussianMean::mean_jvp`]);
//! 2. `J^T (M u) / N` by ONE ordinary backward of `sum(mu * stopgrad(M u)) / N`;
//! 3. the log-std block `2 sigma^2 / (sigma^2 + eps) v_log_std`, and `+ damping v`.
//!
//! Candle detaches intermediate gradients by default, so double backprop
//! silently yields zeros; this product needs none. The flat order is the
//! mean network's variables, then the log-std vector (that is
//! [`GaussianMean::mean_vars`] followed by the log-std `Var`).

use candle_core::{Tensor, Var};

use super::flat::{flat_grads, flat_len, unflatten};
use crate::error::{NlbacError, Result};

/// What the Fisher product needs of a diagonal Gaussian policy.
pub trait GaussianMean {
    /// The variables of the mean network `mu_theta`, in flat order.
    fn mean_vars(&self) -> Vec<Var>;
    /// `mu_theta(obs)`: `(N, act_dim)`, attached to [`GaussianMean::mean_vars`].
    fn mean(&self, obs: &Tensor) -> Result<Tensor>;
    /// `J v`: the directional derivative of `mu_theta(obs)` along `tangents`
    /// (one tensor per mean variable, same shapes), `(N, act_dim)`, detached.
    fn mean_jvp(&self, obs: &Tensor, tangents: &[Tensor]) -> Result<Tensor>;
    /// The current log standard deviations, one per action dimension.
    fn log_std_values(&self) -> Result<Vec<f64>>;
}

/// `(H + damping I) v` for one batch of observations at the current
/// parameters (taken as `theta_old`).
pub struct GaussianFisher<'a> {
    model: &'a dyn GaussianMean,
    obs: Tensor,
    mean_vars: Vec<Var>,
    mu: Tensor,
    inv_var: Tensor,
    log_std_diag: Vec<f64>,
    n_mean: usize,
    damping: f64,
}

impl<'a> GaussianFisher<'a> {
    /// The product at the model's current parameters on `obs` `(N, obs_dim)`;
    /// `kl_eps` is the epsilon of the KL's variance denominator (1e-8 in
    /// [`crate::nn::gaussian::diagonal_gaussian_kl`]).
    pub fn new(model: &'a dyn GaussianMean, obs: &Tensor, damping: f64, kl_eps: f64) -> Result<Self> {
        if !(damping >= 0.0 && damping.is_finite()) {
            return Err(NlbacError::InvalidArgument(format!("Fisher damping {damping} must be finite and >= 0")));
        }
        let mean_vars = model.mean_vars();
        let mu = model.mean(obs)?;
        let log_std = model.log_std_values()?;
        if mu.dims().get(1) != Some(&log_std.len()) {
            return Err(NlbacError::shape("Fisher: mean width vs log-std length", log_std.len(), format!("{:?}", mu.dims())));
        }
        let var: Vec<f64> = log_std.iter().map(|l| (2.0 * l).exp()).collect();
        let inv: Vec<f32> = var.iter().map(|v| (1.0 / (v + kl_eps)) as f32).collect();
        let inv_var = Tensor::from_vec(inv, (1, log_std.len()), obs.device())?;
        let log_std_diag = var.iter().map(|v| 2.0 * v / (v + kl_eps)).collect();
        let n_mean = flat_len(&mean_vars);
        Ok(Self { model, obs: obs.detach(), mean_vars, mu, inv_var, log_std_diag, n_mean, damping })
    }

    /// Length of the flat vectors (mean-network parameters + log-std).
    pub fn dim(&self) -> usize {
        self.n_mean + self.log_std_diag.len()
    }

    /// `(H + damping I) v` (see the module docs); `v` has length [`Self::dim`].
    pub fn apply(&self, v: &[f64]) -> Result<Vec<f64>> {
        if v.len() != self.dim() {
            return Err(NlbacError::shape("Fisher-vector product input", self.dim(), v.len()));
        }
        let (v_mu, v_ls) = v.split_at(self.n_mean);
        let tangents = unflatten(&self.mean_vars, v_mu)?;
        let u = self.model.mean_jvp(&self.obs, &tangents)?;
        let n = self.mu.dim(0)? as f64;
        let w = u.broadcast_mul(&self.inv_var)?.affine(1.0 / n, 0.0)?.detach();
        let grads = (&self.mu * &w)?.sum_all()?.backward()?;
        let mut out = flat_grads(&grads, &self.mean_vars)?;
        out.extend(v_ls.iter().zip(&self.log_std_diag).map(|(x, d)| d * x));
        for (o, x) in out.iter_mut().zip(v) {
            *o += self.damping * x;
        }
        Ok(out)
    }
}
