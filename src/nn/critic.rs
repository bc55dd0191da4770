//! Twin Q networks (clipped double Q).
//!
//! The reference's `QNetwork`: Q1 is `linear1 -> linear2 -> linear3`, Q2 is
//! `linear4 -> linear5 -> linear6`, both on `[obs, action]` with ReLU hidden
//! layers.

use candle_core::{Tensor, Var};

use super::init::Init;
use super::linear::{Mlp, Parameterized};
use crate::error::Result;
use crate::rng::SeedRng;

/// Two independent Q heads on `[obs (B, obs_dim), action (B, act_dim)]`.
#[derive(Clone, Debug)]
pub struct TwinQ {
    q1: Mlp,
    q2: Mlp,
}

impl TwinQ {
    /// Fresh twin critics; Q1 is drawn before Q2.
    pub fn new(obs_dim: usize, act_dim: usize, hidden: usize, init: Init, rng: &mut SeedRng) -> Result<Self> {
        let dims = [obs_dim + act_dim, hidden, hidden, 1];
        let q1 = Mlp::new(&["linear1", "linear2", "linear3"], &dims, init, rng)?;
        let q2 = Mlp::new(&["linear4", "linear5", "linear6"], &dims, init, rng)?;
        Ok(Self { q1, q2 })
    }

    /// A deep copy with its own parameter storage (targets start as copies).
    pub fn duplicate(&self) -> Result<Self> {
        Ok(Self { q1: self.q1.duplicate()?, q2: self.q2.duplicate()? })
    }

    /// `(Q1, Q2)`, each `(B, 1)`.
    pub fn forward(&self, obs: &Tensor, action: &Tensor) -> Result<(Tensor, Tensor)> {
        let xu = Tensor::cat(&[obs, action], 1)?;
        Ok((self.q1.forward(&xu)?, self.q2.forward(&xu)?))
    }

    /// `min(Q1, Q2)` `(B, 1)` with the critics' parameters treated as
    /// constants: the gradient reaches `obs` and `action` only (the policy loss).
    pub fn min_q_frozen(&self, obs: &Tensor, action: &Tensor) -> Result<Tensor> {
        let xu = Tensor::cat(&[obs, action], 1)?;
        Ok(self.q1.forward_frozen(&xu)?.minimum(&self.q2.forward_frozen(&xu)?)?)
    }

    /// `min(Q1, Q2)`, `(B, 1)`.
    pub fn min_q(&self, obs: &Tensor, action: &Tensor) -> Result<Tensor> {
        let (a, b) = self.forward(obs, action)?;
        Ok(a.minimum(&b)?)
    }
}

impl Parameterized for TwinQ {
    fn named_vars(&self) -> Vec<(String, Var)> {
        let mut v = self.q1.named_vars();
        v.extend(self.q2.named_vars());
        v
    }
}
