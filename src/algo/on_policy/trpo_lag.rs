//! TRPO-Lagrangian (Ray et al. 2019; safety-starter-agents `trpo_lagrangian`).
//!
//! Per epoch:
//! 1. the penalty's dual step on `J_c - d` ([`LagrangePenalty`]);
//! 2. `A_L = (A - lambda A_c) / (1 + lambda)` and the unclipped loss
//!    `-mean(ratio A_L)` with its gradient `g` at `theta_old`;
//! 3. the natural direction `x = (H + damping I)^-1 g` by conjugate gradient
//!    on exact Fisher-vector products, scaled to the KL radius:
//!    `alpha = sqrt(2 delta / (x^T H x + EPS))` ([`natural_step`]);
//! 4. backtracking `theta = theta_old - 0.8^j alpha x`, accepting the first
//!    `j` with `KL <= delta` and `loss <= loss_old`; if none, `theta_old` is kept
//!    (`backtrack_step` = -1 in the row).

use candle_core::Tensor;
use serde_json::Value;

use super::actor::{lagrangian_advantage, ActorUpdate, LagrangePenalty};
use super::config::{OnPolicyConfig, TrpoLagConfig};
use super::nets::EpochBatch;
use super::trust_region::{TrialEval, TrustRegion, EPS};
use crate::checkpoint::Checkpoint;
use crate::error::{NlbacError, Result};
use crate::nn::gaussian::DiagGaussianPolicy;
use crate::optim::cg::{conjugate_gradient, CgConfig};
use crate::optim::line_search::LineSearchOutcome;

/// The registry and checkpoint name.
pub const TRPO_LAG: &str = "trpo-lag";

/// A KL-scaled natural-gradient step.
#[derive(Clone, Debug, PartialEq)]
pub struct NaturalStep {
    /// The full step `alpha x`; the parameters move to `theta_old - fraction * step`.
    pub step: Vec<f64>,
    /// `alpha = sqrt(2 delta / (x^T H x + EPS))`.
    pub alpha: f64,
    /// Conjugate-gradient iterations used.
    pub cg_iters: usize,
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// The natural step for the loss gradient `g` with the (damped) Fisher
/// product `apply`: `x = H^-1 g` by CG, then scaled so that the quadratic
/// KL model `1/2 step^T H step` equals `target_kl`.
pub fn natural_step(mut apply: impl FnMut(&[f64]) -> Result<Vec<f64>>, g: &[f64], target_kl: f64, cg: &CgConfig) -> Result<NaturalStep> {
    let sol = conjugate_gradient(&mut apply, g, cg)?;
    let hx = apply(&sol.x)?;
    let alpha = (2.0 * target_kl / (dot(&sol.x, &hx) + EPS)).sqrt();
    Ok(NaturalStep { step: sol.x.iter().map(|v| alpha * v).collect(), alpha, cg_iters: sol.iterations })
}

/// The TRPO-Lag actor: penalty plus a trust-region natural step.
pub struct TrpoLag {
    penalty: LagrangePenalty,
    trust_region: TrustRegion,
}

impl ActorUpdate for TrpoLag {
    type Config = TrpoLagConfig;
    const ALGO: &'static str = TRPO_LAG;
    const STATE_COLUMNS: &'static [&'static str] = &["lambda"];
    const UPDATE_COLUMNS: &'static [&'static str] = &["loss_pi", "loss_pi_after", "kl", "step_size", "backtrack_step", "cg_iters"];

    fn core(cfg: &TrpoLagConfig) -> &OnPolicyConfig {
        &cfg.core
    }

    fn validate(cfg: &TrpoLagConfig) -> Result<()> {
        cfg.validate()
    }

    fn new(cfg: &TrpoLagConfig, _policy: &DiagGaussianPolicy) -> Result<Self> {
        Ok(Self { penalty: LagrangePenalty::new(&cfg.penalty)?, trust_region: TrustRegion::new(&cfg.trust_region)? })
    }

    fn state_values(&self) -> Vec<f64> {
        vec![self.penalty.value()]
    }

    fn update(&mut self, policy: &DiagGaussianPolicy, batch: &EpochBatch) -> Result<Vec<f64>> {
        let lambda = self.penalty.step(batch);
        let adv = lagrangian_advantage(&batch.adv, &batch.cost_adv, lambda)?;
        let tr = &self.trust_region;
        let delta = tr.config().target_kl;
        let grads = tr.gradients(policy, batch, &adv, false)?;
        let step = {
            let fisher = tr.fisher(policy, batch)?;
            natural_step(|v| fisher.apply(v), &grads.g, delta, &tr.config().cg)?
        };
        let loss_old = grads.at.loss;
        let test = |e: &TrialEval| e.kl <= delta && e.loss <= loss_old;
        let outcome = tr.line_search(policy, batch, &adv, &step.step, &test)?;
        let (after, j) = match outcome {
            LineSearchOutcome::Accepted { iteration, eval, .. } => (eval, iteration as f64),
            LineSearchOutcome::Exhausted { .. } => (grads.at, -1.0),
        };
        Ok(vec![loss_old, after.loss, after.kl, step.alpha, j, step.cg_iters as f64])
    }

    fn export(&self) -> Result<Vec<(String, Tensor)>> {
        Ok(Vec::new())
    }

    fn scalar_state(&self) -> Result<Value> {
        serde_json::to_value(super::actor::PenaltyState { penalty: self.penalty.clone() }).map_err(|e| NlbacError::json("penalty state", e))
    }

    fn import(&mut self, ck: &Checkpoint, scalars: &Value) -> Result<()> {
        self.penalty = ck.parse_state::<super::actor::PenaltyState>("actor state", scalars)?.penalty;
        Ok(())
    }
}
