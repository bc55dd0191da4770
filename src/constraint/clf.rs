//! A discrete-time control Lyapunov function on a learned Lyapunov network.
//!
//! With `L` the agent's Lyapunov network and `z = S x` a selection of state
//! entries, the CLF condition over one step is
//! `L(z_{k+1}) - L(z_k) + beta L(z_k) <= 0`, so `g` is exactly that left-hand
//! side. `z_k` is the measured input (from the batch when stored, otherwise
//! selected from `x_k`) and `L(z_k)` carries no gradient; `z_{k+1}` comes from
//! the NODE prediction `x_{k+1}` and passes gradient back to the action.
//! The network's parameters are constants here (the CLF shapes the policy;
//! the Lyapunov net is trained by its own TD loss).

use candle_core::Tensor;

use super::{Constraint, ConstraintBatch, ConstraintKind};
use crate::error::{NlbacError, Result};

/// CLF constraint `L(z1) - L(z) + beta L(z) <= 0`.
pub struct Clf {
    name: String,
    input_indices: Vec<usize>,
    beta: f64,
}

impl Clf {
    /// `input_indices`: the state entries the Lyapunov network reads;
    /// `beta` in (0, 1]: the required decrease rate.
    pub fn new(name: &str, input_indices: Vec<usize>, beta: f64) -> Self {
        Self { name: name.to_string(), input_indices, beta }
    }

    fn select(&self, x: &Tensor) -> Result<Tensor> {
        let idx = &self.input_indices;
        let first = *idx.first().ok_or_else(|| NlbacError::InvalidArgument("CLF selects no state entries".into()))?;
        if idx.iter().enumerate().all(|(k, &i)| i == first + k) {
            return Ok(x.narrow(1, first, idx.len())?);
        }
        let ids: Vec<u32> = idx.iter().map(|&i| i as u32).collect();
        let ids = Tensor::from_vec(ids, idx.len(), x.device())?;
        Ok(x.index_select(&ids, 1)?)
    }
}

impl Constraint for Clf {
    fn name(&self) -> &str {
        &self.name
    }

    fn kind(&self) -> ConstraintKind {
        ConstraintKind::Stability
    }

    fn horizon(&self) -> usize {
        1
    }

    fn violation(&self, batch: &ConstraintBatch) -> Result<Tensor> {
        let lyapunov = batch.lyapunov.ok_or_else(|| {
            NlbacError::InvalidArgument(format!("CLF `{}` needs a Lyapunov network in the batch", self.name))
        })?;
        let z = match &batch.lyapunov_input {
            Some(z) => z.clone(),
            None => self.select(batch.state(0)?)?,
        };
        let z1 = self.select(batch.state(1)?)?;
        let l0 = lyapunov.forward_frozen(&z)?.detach();
        let l1 = lyapunov.forward_frozen(&z1)?;
        Ok(((l1 - &l0)? + l0.affine(self.beta, 0.0)?)?)
    }
}
