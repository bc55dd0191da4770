//! A trained tanh-Gaussian policy acting in an environment, optionally
//! through a safety filter: the controller of LAC and SAC-RCBF checkpoints.
//!
//! The policy's action entry `a_j` in `[policy_low_j, policy_high_j]` maps
//! affinely onto the env's box `[low_j, high_j]` (identity when the two
//! agree, `3 a` for LAC's `[-1, 1]` policy on car following). A filter
//! ([`ActionFilter`]) then replaces the env action by a safe one, given the
//! observation.

use candle_core::Tensor;

use crate::algo::Controller;
use crate::env::Step;
use crate::error::{NlbacError, Result};
use crate::nn::TanhGaussianPolicy;
use crate::rng::{standard_normal_f32, SeedRng};

/// A map from a proposed env action to the one applied.
pub trait ActionFilter: Send {
    /// The applied action for `action` at the observation `obs`.
    fn filter(&self, obs: &[f64], action: &[f64]) -> Result<Vec<f64>>;
}

/// A policy (and optional filter) acting from observations.
pub struct PolicyController {
    policy: TanhGaussianPolicy,
    low: Vec<f64>,
    high: Vec<f64>,
    policy_low: Vec<f64>,
    policy_high: Vec<f64>,
    filter: Option<Box<dyn ActionFilter>>,
}

impl PolicyController {
    /// A controller for the env box `[low, high]` of a policy whose action
    /// entries lie in `[policy_low, policy_high]` (all four per entry, of the
    /// policy's action width), with an optional `filter`.
    pub fn new(
        policy: TanhGaussianPolicy,
        low: Vec<f64>,
        high: Vec<f64>,
        policy_low: Vec<f64>,
        policy_high: Vec<f64>,
        filter: Option<Box<dyn ActionFilter>>,
    ) -> Result<Self> {
        let n = policy.act_dim();
        if let Some(len) = [low.len(), high.len(), policy_low.len(), policy_high.len()].into_iter().find(|&l| l != n) {
            return Err(NlbacError::shape("action bounds", n, len));
        }
        if let Some(j) = (0..n).find(|&j| policy_high[j].partial_cmp(&policy_low[j]) != Some(std::cmp::Ordering::Greater)) {
            return Err(NlbacError::InvalidArgument(format!("policy range [{}, {}] of action entry {j} is empty", policy_low[j], policy_high[j])));
        }
        Ok(Self { policy, low, high, policy_low, policy_high, filter })
    }
}

impl Controller for PolicyController {
    fn reset(&mut self) {}

    fn act(&mut self, obs: &[f64], stochastic: bool, rng: &mut SeedRng) -> Result<Vec<f64>> {
        let o = crate::algo::observation_row(obs, self.policy.obs_dim())?;
        let a = if stochastic {
            let m = self.policy.act_dim();
            let eps = Tensor::from_vec(standard_normal_f32(rng, m), (1, m), &crate::device::current())?;
            self.policy.sample(&o, &eps)?.action
        } else {
            self.policy.deterministic(&o)?
        };
        let action: Vec<f64> = a
            .flatten_all()?
            .to_vec1::<f32>()?
            .iter()
            .enumerate()
            .map(|(j, &v)| {
                let (lo, hi, p_lo) = (self.low[j], self.high[j], self.policy_low[j]);
                let span = self.policy_high[j] - p_lo;
                (lo + (v as f64 - p_lo) * (hi - lo) / span).clamp(lo, hi)
            })
            .collect();
        match &self.filter {
            None => Ok(action),
            Some(filter) => filter.filter(obs, &action),
        }
    }

    fn observe(&mut self, _step: &Step) {}
}
