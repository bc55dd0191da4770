//! SAC's twin critics: `Q1`, `Q2` ([`TwinQ`]), their Polyak target and
//! their Adam, shared by NLBAC and SAC-RCBF.
//!
//! The soft Bellman target is
//! `y = r + gamma * m * (min_j Qbar_j(s', a') - alpha * log pi(a'|s'))`
//! with `m` the bootstrap mask (0 only at a true terminal) and `a'` drawn
//! from the policy at `s'` (SAC-RCBF's `diff` mode passes the
//! safety-filtered `a'` with the raw sample's `log pi`). The critic loss is
//! `MSE(Q1, y) + MSE(Q2, y)`, one Adam step for both heads.

use candle_core::Tensor;

use super::actor::{context, finite, named, scalar};
use crate::buffer::Batch;
use crate::error::Result;
use crate::nn::{soft_update, Init, TwinQ};
use crate::optim::{Adam, AdamConfig};
use crate::rng::SeedRng;

/// Twin critics with a Polyak target and one optimizer.
pub struct SacCritic {
    /// The online critics.
    pub q: TwinQ,
    /// The Polyak-averaged target critics (start as a copy of `q`).
    pub target: TwinQ,
    /// Adam over both heads; parameters are named `critic.<param>`.
    pub opt: Adam,
}

/// `mean((a - b)^2)` as a scalar tensor.
pub fn mse(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    Ok((a - b)?.sqr()?.mean_all()?)
}

impl SacCritic {
    /// Fresh critics on `[obs (obs_dim), action (act_dim)]` with two hidden
    /// layers of width `hidden`, drawn from `rng` (Q1 then Q2).
    pub fn new(obs_dim: usize, act_dim: usize, hidden: usize, init: Init, lr: f64, rng: &mut SeedRng) -> Result<Self> {
        let q = TwinQ::new(obs_dim, act_dim, hidden, init, rng)?;
        let target = q.duplicate()?;
        Ok(Self { opt: Adam::new(named("critic", &q), AdamConfig::with_lr(lr)), q, target })
    }

    /// The soft Bellman target `y` `(B, 1)` (detached) of the batch `b`
    /// (its `reward`, `mask` and `next_obs`); `next_action` `(B, act_dim)`
    /// and `next_log_prob` `(B, 1)` come from the policy at `s'`.
    pub fn soft_target(&self, b: &Batch, gamma: f64, next_action: &Tensor, next_log_prob: &Tensor, alpha: f32) -> Result<Tensor> {
        let q_next = self.target.min_q(&b.next_obs, next_action)?;
        let soft_v = (q_next - next_log_prob.affine(alpha as f64, 0.0)?)?;
        let discount = b.mask.affine(gamma, 0.0)?;
        Ok((&b.reward + (&discount * soft_v)?)?.detach())
    }

    /// One Adam step on `MSE(Q1(s, a), y) + MSE(Q2(s, a), y)`; returns both
    /// losses before the step.
    pub fn step(&mut self, obs: &Tensor, action: &Tensor, y: &Tensor, update: u64) -> Result<(f32, f32)> {
        let (q1, q2) = self.q.forward(obs, action)?;
        let qf1 = mse(&q1, y)?;
        let qf2 = mse(&q2, y)?;
        let qf1_loss = finite(scalar(&qf1)?, update, "critic", "qf1")?;
        let qf2_loss = finite(scalar(&qf2)?, update, "critic", "qf2")?;
        self.opt.step(&(qf1 + qf2)?.backward()?).map_err(|e| context(update, "critic", e))?;
        Ok((qf1_loss, qf2_loss))
    }

    /// The SAC policy loss `mean(alpha log pi - min_j Q_j(s, a))` with the
    /// critics frozen (the gradient reaches `action` and `log_prob` only).
    pub fn policy_loss(&self, obs: &Tensor, action: &Tensor, log_prob: &Tensor, alpha: f32) -> Result<Tensor> {
        let q = self.q.min_q_frozen(obs, action)?;
        Ok((log_prob.affine(alpha as f64, 0.0)? - q)?.mean_all()?)
    }

    /// `target <- (1 - tau) target + tau q`.
    pub fn update_target(&self, tau: f64) -> Result<()> {
        soft_update(&self.target, &self.q, tau)
    }
}
