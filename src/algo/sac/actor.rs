//! The SAC actor: a tanh-Gaussian policy, its Adam, and the entropy
//! temperature `alpha = exp(log_alpha)` with its own Adam.
//!
//! Shared by NLBAC (primary and backup controllers), SAC-RCBF and LAC. The
//! temperature loss is SAC's `J(alpha) = -mean(log_alpha * (log pi + H))`
//! with `H` the target entropy (`-act_dim`) and `log pi` detached.
//!
//! `alpha` is the value the *next* update uses: it starts at a configured
//! value (SAC-RCBF and NLBAC start at `0.2` although `log_alpha` starts at 0,
//! their reference quirk; LAC starts at `alpha = exp(log_alpha) = 2`) and is
//! refreshed to `exp(log_alpha)` after every temperature step.

use std::collections::BTreeMap;

use candle_core::{DType, Tensor, Var};

use crate::checkpoint::Checkpoint;
use crate::error::{NlbacError, Result};
use crate::nn::{Parameterized, TanhGaussianPolicy};
use crate::optim::{Adam, AdamConfig};

/// `(prefix.name, var)` for every parameter of `net`.
pub fn named(prefix: &str, net: &dyn Parameterized) -> Vec<(String, Var)> {
    net.named_vars().into_iter().map(|(n, v)| (format!("{prefix}.{n}"), v)).collect()
}

/// `value` if finite, otherwise a [`NlbacError::NonFinite`] naming the
/// update, the network and the loss.
pub fn finite(value: f32, update: u64, net: &str, loss: &str) -> Result<f32> {
    if value.is_finite() {
        Ok(value)
    } else {
        Err(NlbacError::NonFinite(format!("update {update}, network `{net}`: loss `{loss}` = {value}")))
    }
}

/// The scalar value of a one-element tensor, as f32.
pub fn scalar(t: &Tensor) -> Result<f32> {
    Ok(t.to_dtype(DType::F32)?.to_scalar::<f32>()?)
}

/// Prefix a non-finite error with the update and the network; other errors pass through.
pub fn context(update: u64, net: &str, e: NlbacError) -> NlbacError {
    match e {
        NlbacError::NonFinite(m) => NlbacError::NonFinite(format!("update {update}, network `{net}`: {m}")),
        other => other,
    }
}

/// Learning rates and the temperature start of one [`SacActor`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SacActorConfig {
    /// Policy Adam learning rate.
    pub policy_lr: f64,
    /// Temperature Adam learning rate.
    pub alpha_lr: f64,
    /// Initial value of the parameter `log_alpha`.
    pub log_alpha_init: f64,
    /// Temperature used by the first update.
    pub initial_alpha: f64,
}

/// A tanh-Gaussian policy with its optimizer and an adaptive temperature.
pub struct SacActor {
    /// The policy network.
    pub policy: TanhGaussianPolicy,
    /// The policy's Adam; parameters are named `<tag>.<param>`.
    pub policy_opt: Adam,
    /// `log alpha`, shape `[1]`.
    pub log_alpha: Var,
    /// The temperature's Adam; its one parameter is named `<tag>_log_alpha`.
    pub alpha_opt: Adam,
    /// The temperature the next update uses.
    pub alpha: f32,
}

impl SacActor {
    /// A fresh actor around `policy`; `tag` names its optimizer parameters
    /// (`policy` gives `policy.linear1.weight` and `policy_log_alpha`).
    pub fn new(policy: TanhGaussianPolicy, tag: &str, cfg: SacActorConfig) -> Result<Self> {
        let log_alpha = Var::from_tensor(&Tensor::full(cfg.log_alpha_init as f32, 1, &crate::device::current())?)?;
        Ok(Self {
            policy_opt: Adam::new(named(tag, &policy), AdamConfig::with_lr(cfg.policy_lr)),
            alpha_opt: Adam::new(vec![(format!("{tag}_log_alpha"), log_alpha.clone())], AdamConfig::with_lr(cfg.alpha_lr)),
            log_alpha,
            alpha: cfg.initial_alpha as f32,
            policy,
        })
    }

    /// One Adam step of the policy on `loss` (a scalar tensor).
    pub fn policy_step(&mut self, loss: &Tensor, update: u64, net: &str) -> Result<()> {
        self.policy_opt.step(&loss.backward()?).map_err(|e| context(update, net, e))
    }

    /// `-mean(log_alpha * (log_pi + H).detach())`, one Adam step, then
    /// `alpha = exp(log_alpha)`. `log_prob` is `(B, 1)`. Returns the loss.
    pub fn temperature_step(&mut self, log_prob: &Tensor, target_entropy: f64, update: u64, name: &str) -> Result<f32> {
        let signal = log_prob.detach().affine(1.0, target_entropy)?;
        let loss = self.log_alpha.as_tensor().broadcast_mul(&signal)?.mean_all()?.neg()?;
        let value = finite(scalar(&loss)?, update, name, "alpha_loss")?;
        self.alpha_opt.step(&loss.backward()?).map_err(|e| context(update, name, e))?;
        self.alpha = self.log_alpha.as_tensor().exp()?.to_vec1::<f32>()?[0];
        Ok(value)
    }

    /// Both optimizers (policy, then temperature), for checkpoints.
    pub fn optimizers(&self) -> [&Adam; 2] {
        [&self.policy_opt, &self.alpha_opt]
    }

    /// Both optimizers, mutably (restoring a checkpoint).
    pub fn optimizers_mut(&mut self) -> [&mut Adam; 2] {
        [&mut self.policy_opt, &mut self.alpha_opt]
    }
}

/// Load the policy under `prefix` of `ck` into `policy`.
pub fn import_policy(policy: &TanhGaussianPolicy, ck: &Checkpoint, prefix: &str) -> Result<()> {
    let group: BTreeMap<String, Tensor> = ck.group(prefix);
    policy.import(&format!("{}: {prefix}", ck.path.display()), &group)
}
