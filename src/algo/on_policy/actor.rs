//! The one place the three methods differ: the actor update with its cost
//! handling ([`ActorUpdate`]), and the pieces they share by composition:
//! - [`lagrangian_advantage`]: `(A - lambda A_c) / (1 + lambda)` (PPO-Lag, TRPO-Lag);
//! - [`LagrangePenalty`]: the learned `lambda` and its once-per-epoch dual step
//!   (PPO-Lag, TRPO-Lag);
//! - [`policy_terms`]: the probability ratio, the surrogates and the KL of the
//!   current policy against the epoch's old policy (all three);
//! - the trust region (TRPO-Lag, CPO) in [`super::trust_region`].

use candle_core::{DType, Tensor};
use serde::de::DeserializeOwned;
use serde::Serialize;
use serde_json::Value;

use super::config::{OnPolicyConfig, PenaltyConfig};
use super::nets::EpochBatch;
use crate::checkpoint::Checkpoint;
use crate::error::Result;
use crate::lagrange::{Multiplier, SoftplusAdamMultiplier};
use crate::nn::gaussian::{diagonal_gaussian_kl, gaussian_log_prob, DiagGaussianPolicy};

/// A method's policy update, plugged into the shared epoch loop.
pub trait ActorUpdate: Sized {
    /// The method's full config (the shared part nested as `core`).
    type Config: Clone + PartialEq + Default + Serialize + DeserializeOwned;
    /// The registry and checkpoint name (`ppo-lag`, `trpo-lag`, `cpo`).
    const ALGO: &'static str;
    /// Columns that hold the method's state after every episode (e.g. `lambda`).
    const STATE_COLUMNS: &'static [&'static str];
    /// Columns of one update's statistics (NaN in episodes without an update).
    const UPDATE_COLUMNS: &'static [&'static str];

    /// The shared part of `cfg`.
    fn core(cfg: &Self::Config) -> &OnPolicyConfig;
    /// Reject values that cannot work, naming the field.
    fn validate(cfg: &Self::Config) -> Result<()>;
    /// A fresh actor for `policy` (e.g. its optimizer over the policy's variables).
    fn new(cfg: &Self::Config, policy: &DiagGaussianPolicy) -> Result<Self>;
    /// The values of [`Self::STATE_COLUMNS`].
    fn state_values(&self) -> Vec<f64>;
    /// One epoch's update of `policy` (the cost handling included); returns
    /// the values of [`Self::UPDATE_COLUMNS`].
    fn update(&mut self, policy: &DiagGaussianPolicy, batch: &EpochBatch) -> Result<Vec<f64>>;
    /// Tensors of the actor's own state (optimizer moments), for a checkpoint.
    fn export(&self) -> Result<Vec<(String, Tensor)>>;
    /// Scalars of the actor's own state (exact JSON numbers).
    fn scalar_state(&self) -> Result<Value>;
    /// Restore what [`Self::export`] and [`Self::scalar_state`] wrote.
    fn import(&mut self, ck: &Checkpoint, scalars: &Value) -> Result<()>;
}

/// `(A - lambda A_c) / (1 + lambda)` element-wise: `adv`, `cost_adv` `(N,)`,
/// `lambda >= 0`. The reward advantage minus the penalised cost advantage,
/// rescaled so that the objective's scale stays bounded as `lambda` grows.
pub fn lagrangian_advantage(adv: &Tensor, cost_adv: &Tensor, lambda: f64) -> Result<Tensor> {
    Ok((adv - cost_adv.affine(lambda, 0.0)?)?.affine(1.0 / (1.0 + lambda), 0.0)?)
}

/// The learned penalty `lambda = softplus(xi)` of the Lagrangian methods.
///
/// Once per epoch, before the policy update, one Adam step on
/// `-xi (J_c - d)` with the epoch's mean episode cost `J_c` (raises `lambda`
/// when `J_c > d`). safety-starter-agents' PPO-Lag also moves `xi` by the
/// policy's own Adam (its `train_pi` has no `var_list`); that side effect is
/// dropped on purpose here, for both methods: `lambda` is moved only by its
/// dual step.
/// Its checkpoint form is the multiplier's state (`xi`, Adam moments, step
/// count), as [`PenaltyState`]'s `penalty`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(transparent)]
pub struct LagrangePenalty {
    multiplier: SoftplusAdamMultiplier,
}

/// The checkpoint state of a method whose only scalar state is its
/// [`LagrangePenalty`] (PPO-Lag, TRPO-Lag).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PenaltyState {
    /// The penalty.
    pub penalty: LagrangePenalty,
}

impl LagrangePenalty {
    /// A penalty at `cfg.init` with step size `cfg.lr`.
    pub fn new(cfg: &PenaltyConfig) -> Result<Self> {
        Ok(Self { multiplier: SoftplusAdamMultiplier::new(cfg.init, cfg.lr)? })
    }

    /// The current `lambda >= 0`.
    pub fn value(&self) -> f64 {
        self.multiplier.value()
    }

    /// The dual step on the batch's `J_c - d`; returns the new `lambda`.
    pub fn step(&mut self, batch: &EpochBatch) -> f64 {
        self.multiplier.update(batch.cost_gap(), 0.0);
        self.value()
    }
}

/// The current policy against the epoch's old policy on a batch.
pub struct PolicyTerms {
    /// `pi / pi_old = exp(log pi - log pi_old)`, `(N,)`, attached to the policy.
    pub ratio: Tensor,
    /// Mean `KL(pi || pi_old)`, a scalar tensor attached to the policy.
    pub kl: Tensor,
}

/// [`PolicyTerms`] of `policy` on `batch` (one forward pass).
pub fn policy_terms(policy: &DiagGaussianPolicy, batch: &EpochBatch) -> Result<PolicyTerms> {
    let (mu, ls) = policy.forward(&batch.obs)?;
    let logp = gaussian_log_prob(&batch.act, &mu, &ls)?;
    let ratio = (logp - &batch.logp_old)?.exp()?;
    let kl = diagonal_gaussian_kl(&mu, &ls, &batch.mu_old, &batch.log_std_old)?;
    Ok(PolicyTerms { ratio, kl })
}

/// `mean(ratio * adv)`: the importance-sampled surrogate, a scalar tensor.
pub fn surrogate(ratio: &Tensor, adv: &Tensor) -> Result<Tensor> {
    Ok((ratio * adv)?.mean_all()?)
}

/// A scalar tensor's value in f64.
pub fn scalar(t: &Tensor) -> Result<f64> {
    Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?)
}
