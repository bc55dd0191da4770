//! PPO-Lagrangian (Ray et al. 2019; safety-starter-agents `ppo_lagrangian`).
//!
//! Per epoch:
//! 1. the penalty's dual step on `J_c - d` ([`LagrangePenalty`]);
//! 2. `A_L = (A - lambda A_c) / (1 + lambda)` ([`lagrangian_advantage`]);
//! 3. up to `pi_iters` full-batch Adam steps on the clipped surrogate
//!    ```text
//!    loss = -mean( min(ratio A_L, clip(ratio, 1 - eps, 1 + eps) A_L) )
//!    ```
//!    (written as safety-starter-agents does: `min(ratio A_L, (1 + eps) A_L if
//!    A_L > 0 else (1 - eps) A_L)`), stopping after a step whose KL, measured in
//!    the same forward pass as its gradient, exceeds `kl_margin * target_kl`.
//!
//! safety-starter-agents clips only the reward part, `(surr_A - lambda
//! mean(ratio A_c)) / (1 + lambda)`; here the whole Lagrangian advantage is
//! clipped, the OmniSafe form, as issue 5 specifies.

use candle_core::Tensor;
use serde_json::Value;

use super::actor::{lagrangian_advantage, policy_terms, scalar, ActorUpdate, LagrangePenalty};
use super::config::{OnPolicyConfig, PpoLagConfig};
use super::nets::EpochBatch;
use crate::checkpoint::Checkpoint;
use crate::error::{NlbacError, Result};
use crate::nn::gaussian::DiagGaussianPolicy;
use crate::nn::Parameterized;
use crate::optim::{Adam, AdamConfig};

/// The registry and checkpoint name.
pub const PPO_LAG: &str = "ppo-lag";

/// The PPO-Lag actor: penalty plus clipped surrogate with its own Adam.
pub struct PpoLag {
    cfg: PpoLagConfig,
    penalty: LagrangePenalty,
    opt: Adam,
}

/// `-mean(min(ratio A, clipped A))` with `clipped = where(A > 0, (1 + eps) A, (1 - eps) A)`.
pub fn clipped_surrogate_loss(ratio: &Tensor, adv: &Tensor, clip_ratio: f64) -> Result<Tensor> {
    let positive = adv.gt(0.0)?;
    let clipped = positive.where_cond(&adv.affine(1.0 + clip_ratio, 0.0)?, &adv.affine(1.0 - clip_ratio, 0.0)?)?;
    Ok((ratio * adv)?.minimum(&clipped)?.mean_all()?.neg()?)
}

impl ActorUpdate for PpoLag {
    type Config = PpoLagConfig;
    const ALGO: &'static str = PPO_LAG;
    const STATE_COLUMNS: &'static [&'static str] = &["lambda"];
    const UPDATE_COLUMNS: &'static [&'static str] = &["loss_pi", "loss_pi_after", "kl", "pi_iters"];

    fn core(cfg: &PpoLagConfig) -> &OnPolicyConfig {
        &cfg.core
    }

    fn validate(cfg: &PpoLagConfig) -> Result<()> {
        cfg.validate()
    }

    fn new(cfg: &PpoLagConfig, policy: &DiagGaussianPolicy) -> Result<Self> {
        let params = policy.named_vars().into_iter().map(|(n, v)| (format!("pi.{n}"), v)).collect();
        Ok(Self { cfg: cfg.clone(), penalty: LagrangePenalty::new(&cfg.penalty)?, opt: Adam::new(params, AdamConfig::with_lr(cfg.ppo.pi_lr)) })
    }

    fn state_values(&self) -> Vec<f64> {
        vec![self.penalty.value()]
    }

    fn update(&mut self, policy: &DiagGaussianPolicy, batch: &EpochBatch) -> Result<Vec<f64>> {
        let lambda = self.penalty.step(batch);
        let adv = lagrangian_advantage(&batch.adv, &batch.cost_adv, lambda)?;
        let p = &self.cfg.ppo;
        let mut loss_before = f64::NAN;
        let mut iters = 0;
        for i in 0..p.pi_iters {
            let t = policy_terms(policy, batch)?;
            let loss = clipped_surrogate_loss(&t.ratio, &adv, p.clip_ratio)?;
            if i == 0 {
                loss_before = scalar(&loss)?;
            }
            let kl = scalar(&t.kl)?;
            self.opt.step(&loss.backward()?)?;
            iters += 1;
            if kl > p.kl_margin * p.target_kl {
                break;
            }
        }
        let t = policy_terms(policy, batch)?;
        let loss_after = scalar(&clipped_surrogate_loss(&t.ratio, &adv, p.clip_ratio)?)?;
        let kl = scalar(&t.kl)?;
        Ok(vec![loss_before, loss_after, kl, iters as f64])
    }

    fn export(&self) -> Result<Vec<(String, Tensor)>> {
        self.opt.export("optim")
    }

    fn scalar_state(&self) -> Result<Value> {
        serde_json::to_value(super::actor::PenaltyState { penalty: self.penalty.clone() }).map_err(|e| NlbacError::json("penalty state", e))
    }

    fn import(&mut self, ck: &Checkpoint, scalars: &Value) -> Result<()> {
        self.opt.import("optim", &|name, shape| ck.tensor(name, shape))?;
        self.penalty = ck.parse_state::<super::actor::PenaltyState>("actor state", scalars)?.penalty;
        Ok(())
    }
}
