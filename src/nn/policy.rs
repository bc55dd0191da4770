//! The tanh-squashed Gaussian policy of SAC.
//!
//! Architecture (the reference's `GaussianPolicy`): `linear1`, `linear2`
//! (ReLU), then two heads `mean_linear` and `log_std_linear`.
//! `log_std` is clamped to `[-20, 2]`.
//!
//! Sampling is reparameterised with noise supplied by the caller:
//! `x = mean + std * eps`, `y = tanh(x)`, `action = scale * y + bias`, and
//! ```text
//! log pi(a|s) = sum_j [ log N(x_j; mean_j, std_j) - log(scale_j (1 - y_j^2) + 1e-6) ]
//! ```
//! The deterministic action is `scale * tanh(mean) + bias`.

use candle_core::{Tensor, Var};

use super::init::Init;
use super::linear::{Linear, Mlp, Parameterized};
use crate::error::{NlbacError, Result};
use crate::rng::SeedRng;

/// Lower clamp of the log standard deviation.
pub const LOG_STD_MIN: f64 = -20.0;
/// Upper clamp of the log standard deviation.
pub const LOG_STD_MAX: f64 = 2.0;
/// The epsilon inside the tanh correction `log(scale (1 - y^2) + eps)`.
pub const TANH_LOG_EPS: f64 = 1e-6;

/// One reparameterised draw. All tensors are `(B, act_dim)` except `log_prob` `(B, 1)`.
#[derive(Clone, Debug)]
pub struct PolicySample {
    /// `scale * tanh(mean + std * eps) + bias`; carries gradient to the policy.
    pub action: Tensor,
    /// `log pi(action | obs)` with the tanh correction, summed over action dims.
    pub log_prob: Tensor,
    /// The deterministic action `scale * tanh(mean) + bias`.
    pub mean_action: Tensor,
}

/// A tanh-squashed diagonal Gaussian policy `obs (B, obs_dim) -> action (B, act_dim)`.
#[derive(Clone, Debug)]
pub struct TanhGaussianPolicy {
    trunk: Mlp,
    mean: Linear,
    log_std: Linear,
    action_scale: f64,
    action_bias: f64,
}

impl TanhGaussianPolicy {
    /// A fresh policy; actions lie in `[bias - scale, bias + scale]`.
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        hidden: usize,
        action_low: f64,
        action_high: f64,
        init: Init,
        rng: &mut SeedRng,
    ) -> Result<Self> {
        if action_high.partial_cmp(&action_low) != Some(std::cmp::Ordering::Greater) {
            return Err(NlbacError::InvalidArgument(format!(
                "policy action bounds [{action_low}, {action_high}] are empty"
            )));
        }
        let trunk = Mlp::new(&["linear1", "linear2"], &[obs_dim, hidden, hidden], init, rng)?;
        let mean = Linear::new("mean_linear", hidden, act_dim, init, rng)?;
        let log_std = Linear::new("log_std_linear", hidden, act_dim, init, rng)?;
        Ok(Self {
            trunk,
            mean,
            log_std,
            action_scale: (action_high - action_low) / 2.0,
            action_bias: (action_high + action_low) / 2.0,
        })
    }

    /// A deep copy with its own parameter storage (EMA target policies).
    pub fn duplicate(&self) -> Result<Self> {
        Ok(Self {
            trunk: self.trunk.duplicate()?,
            mean: self.mean.duplicate()?,
            log_std: self.log_std.duplicate()?,
            action_scale: self.action_scale,
            action_bias: self.action_bias,
        })
    }

    /// Observation width.
    pub fn obs_dim(&self) -> usize {
        self.trunk.in_dim()
    }

    /// Action width.
    pub fn act_dim(&self) -> usize {
        self.mean.fan_out()
    }

    /// `(mean, log_std)`, both `(B, act_dim)`, `log_std` clamped to `[-20, 2]`.
    pub fn forward(&self, obs: &Tensor) -> Result<(Tensor, Tensor)> {
        // The trunk is an Mlp whose last layer is linear2, with its ReLU fused in.
        let h = self.trunk.forward_relu(obs)?;
        let mean = self.mean.forward(&h)?;
        let log_std = self.log_std.forward(&h)?.clamp(LOG_STD_MIN, LOG_STD_MAX)?;
        Ok((mean, log_std))
    }

    /// A reparameterised sample with standard-normal noise `eps` `(B, act_dim)`.
    pub fn sample(&self, obs: &Tensor, eps: &Tensor) -> Result<PolicySample> {
        let (mean, log_std) = self.forward(obs)?;
        if eps.dims() != mean.dims() {
            return Err(NlbacError::shape("policy noise", format!("{:?}", mean.dims()), format!("{:?}", eps.dims())));
        }
        let std = log_std.exp()?;
        let x = (&mean + (&std * eps)?)?;
        let y = x.tanh()?;
        let action = y.affine(self.action_scale, self.action_bias)?;
        // log N(x; mean, std) = -(x - mean)^2 / (2 var) - log std - log sqrt(2 pi)
        let var = std.sqr()?;
        let log_norm_const = (2.0 * std::f64::consts::PI).sqrt().ln();
        let normal_lp = ((x - &mean)?.sqr()?.neg()? / var.affine(2.0, 0.0)?)?;
        let normal_lp = (normal_lp - log_std)?.affine(1.0, -log_norm_const)?;
        let one_minus_y2 = y.sqr()?.affine(-1.0, 1.0)?;
        let correction = one_minus_y2.affine(self.action_scale, TANH_LOG_EPS)?.log()?;
        let log_prob = (normal_lp - correction)?.sum_keepdim(1)?;
        let mean_action = mean.tanh()?.affine(self.action_scale, self.action_bias)?;
        Ok(PolicySample { action, log_prob, mean_action })
    }

    /// The deterministic action `scale * tanh(mean) + bias`, `(B, act_dim)`.
    pub fn deterministic(&self, obs: &Tensor) -> Result<Tensor> {
        let (mean, _) = self.forward(obs)?;
        Ok(mean.tanh()?.affine(self.action_scale, self.action_bias)?)
    }
}

impl Parameterized for TanhGaussianPolicy {
    fn named_vars(&self) -> Vec<(String, Var)> {
        let mut v = self.trunk.named_vars();
        v.extend(self.mean.named_vars());
        v.extend(self.log_std.named_vars());
        v
    }
}
