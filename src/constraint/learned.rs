//! Constraints that learn: parameters, a loss and a target copy of their own.
//!
//! A hand-written [`Constraint`] is a pure function of a [`ConstraintBatch`].
//! A learned one also implements [`LearnedConstraint`] and returns itself from
//! [`Constraint::learned`] and [`Constraint::learned_mut`]. The agent then,
//! without knowing which constraint it is:
//! - creates its parameters ([`LearnedConstraint::initialize`]) after its own
//!   networks, from the run's generator (so a run without learned constraints
//!   draws exactly what it drew before they existed);
//! - trains it once per update ([`LearnedConstraint::train_step`]) on the
//!   update's replay batch, after the critic and Lyapunov steps and before
//!   the policy steps, and moves its targets ([`LearnedConstraint::update_targets`])
//!   with the other targets at the end of the update;
//! - evaluates it in the policy loss like any other constraint, as a
//!   ReLU-hinged expectation on NODE-predicted observations;
//! - saves and restores its whole training state
//!   ([`LearnedConstraint::export_state`], [`LearnedConstraint::import_state`])
//!   under `constraint.<name>.` in the checkpoint, so a resumed run continues
//!   bit for bit.
//!
//! [`LearnedBarrier`] is the learned barrier certificate of the authors'
//! `neural_barrier_certificate` variant (spec `unicycle.md` and `pvtol.md`,
//! "Learned barrier certificate variant"): a network `B(o, a)` trained like
//! a critic on the task's barrier signal (`Step::barrier_signal`, 0 or
//! negative when a hazard is hit),
//! `B(o, a) <- b + m gamma B_target(o', pi(o'))`, so that `B <= 0` estimates
//! the discounted hazard hits ahead, and the discrete first-order barrier
//! condition on it as the constraint:
//! `g = -(B(o'_hat, pi(o'_hat)) - B(o, a)) - gamma_b B(o, a) <= 0`, with `a =
//! pi(o)` the policy's action being trained, `o'_hat` the observation of the
//! NODE's prediction from `(o, a)`, and `B(o, a)` and `pi(o'_hat)` detached:
//! the gradient reaches the policy through `o'_hat` only.

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use super::{Constraint, ConstraintBatch, ConstraintKind};
use crate::algo::sac::critic::mse;
use crate::algo::sac::{context, finite, named, scalar};
use crate::buffer::Batch;
use crate::checkpoint::Checkpoint;
use crate::error::{NlbacError, Result};
use crate::nn::{soft_update, Init, Mlp, Parameterized};
use crate::optim::{Adam, AdamConfig};
use crate::rng::SeedRng;

/// The widths a learned constraint's networks are built for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LearnedDims {
    /// Observation width.
    pub obs: usize,
    /// Action width.
    pub act: usize,
}

/// What a learned constraint trains on in one update.
pub struct TransitionBatch<'a> {
    /// The update's replay batch (its `obs`, `action`, `barrier_signal`,
    /// `mask`, `next_obs`, ...).
    pub batch: &'a Batch,
    /// The primary policy's action at `next_obs` `(B, act)`, detached: the
    /// sample the critic's target used.
    pub next_action: &'a Tensor,
    /// The agent's discount factor.
    pub gamma: f64,
    /// The update counter (for error messages).
    pub update: u64,
}

/// The learning side of a constraint (see the module doc for when the agent
/// calls each method).
pub trait LearnedConstraint: Send + Sync {
    /// Create the parameters (and their targets and optimizer) for
    /// observations and actions of `dims`, drawn from `rng` with `init`.
    /// Called once, before anything else.
    fn initialize(&mut self, dims: LearnedDims, init: Init, rng: &mut SeedRng) -> Result<()>;

    /// One optimizer step on its own loss; returns the loss before the step.
    fn train_step(&mut self, batch: &TransitionBatch) -> Result<f32>;

    /// Polyak-average the targets: `target <- (1 - tau) target + tau online`.
    fn update_targets(&self, tau: f64) -> Result<()>;

    /// Every tensor of the training state (parameters, targets, optimizer
    /// moments), named relative to the constraint (the agent adds
    /// `constraint.<name>.`).
    fn export_state(&self) -> Result<Vec<(String, Tensor)>>;

    /// Restore what [`LearnedConstraint::export_state`] wrote, from `ck`'s
    /// tensors under `prefix` (`constraint.<name>`). A missing tensor or
    /// another shape is an error naming it.
    fn import_state(&mut self, prefix: &str, ck: &Checkpoint) -> Result<()>;
}

/// Sizes and learning rate of a [`LearnedBarrier`] (defaults: the authors').
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnedBarrierConfig {
    /// Width of `B`'s two hidden ReLU layers (the reference's `hidden_size`).
    pub hidden: usize,
    /// Adam learning rate of `B` (the reference's `critic_lyapunov_lr`).
    pub lr: f64,
    /// Factor on the env's barrier signal in `B`'s TD target (1: the
    /// authors'). `B`, and with it the constraint's hinge, scale with it, so
    /// it sets how hard the constraint pushes against the policy's SAC term.
    pub signal_scale: f64,
}

impl Default for LearnedBarrierConfig {
    fn default() -> Self {
        Self { hidden: 256, lr: 4e-4, signal_scale: 1.0 }
    }
}

impl LearnedBarrierConfig {
    /// Reject values that cannot work; `section` names the config section in
    /// the message (e.g. `task.learned_barrier`).
    pub fn validate(&self, section: &str) -> Result<()> {
        if self.hidden == 0 {
            return Err(NlbacError::Config(format!("{section}.hidden: must be positive")));
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return Err(NlbacError::Config(format!("{section}.lr: must be positive and finite")));
        }
        if !(self.signal_scale > 0.0 && self.signal_scale.is_finite()) {
            return Err(NlbacError::Config(format!("{section}.signal_scale: must be positive and finite")));
        }
        Ok(())
    }
}

/// `B`, its Polyak target and its Adam (parameters named `barrier.<layer>`).
struct BarrierNets {
    net: Mlp,
    target: Mlp,
    opt: Adam,
}

/// The learned barrier certificate (see the module doc); kind `Safety`.
pub struct LearnedBarrier {
    name: String,
    gamma_b: f64,
    cfg: LearnedBarrierConfig,
    nets: Option<BarrierNets>,
}

impl LearnedBarrier {
    /// A barrier called `name` with class-K gain `gamma_b` (per step: the
    /// condition is discrete, no `/dt`); its network is created by
    /// [`LearnedConstraint::initialize`].
    pub fn new(name: &str, gamma_b: f64, cfg: LearnedBarrierConfig) -> Self {
        Self { name: name.to_string(), gamma_b, cfg, nets: None }
    }

    fn nets(&self) -> Result<&BarrierNets> {
        self.nets.as_ref().ok_or_else(|| NlbacError::InvalidArgument(format!("learned constraint `{}` is used before it was initialised", self.name)))
    }

    /// `B(o, a)` `(B, 1)` of the online network with its parameters frozen
    /// (the gradient reaches `o` and `a` only).
    pub fn value(&self, obs: &Tensor, action: &Tensor) -> Result<Tensor> {
        self.nets()?.net.forward_frozen(&Tensor::cat(&[obs, action], 1)?)
    }

    /// The online network `B` (for analysis: its values over a grid, say).
    pub fn network(&self) -> Result<&Mlp> {
        Ok(&self.nets()?.net)
    }
}

impl Constraint for LearnedBarrier {
    fn name(&self) -> &str {
        &self.name
    }

    fn kind(&self) -> ConstraintKind {
        ConstraintKind::Safety
    }

    fn horizon(&self) -> usize {
        1
    }

    /// It reads `pi(o'_hat)`, the policy's action at the predicted state.
    fn action_horizon(&self) -> usize {
        2
    }

    /// `-(B(o'_hat, pi(o'_hat)) - B(o, a)) - gamma_b B(o, a)` `(B, 1)`.
    fn violation(&self, batch: &ConstraintBatch) -> Result<Tensor> {
        let now = self.value(&batch.observation(0)?.detach(), &batch.action(0)?.detach())?.detach();
        let next = self.value(&batch.observation(1)?, &batch.action(1)?.detach())?;
        Ok(((next - &now)?.neg()? - now.affine(self.gamma_b, 0.0)?)?)
    }

    fn learned(&self) -> Option<&dyn LearnedConstraint> {
        Some(self)
    }

    fn learned_mut(&mut self) -> Option<&mut dyn LearnedConstraint> {
        Some(self)
    }
}

impl LearnedConstraint for LearnedBarrier {
    /// `B`: `[obs, act] -> hidden -> hidden -> 1` (ReLU), layers `linear1..3`;
    /// the target starts as a copy.
    fn initialize(&mut self, dims: LearnedDims, init: Init, rng: &mut SeedRng) -> Result<()> {
        let h = self.cfg.hidden;
        let net = Mlp::new(&["linear1", "linear2", "linear3"], &[dims.obs + dims.act, h, h, 1], init, rng)?;
        let target = net.duplicate()?;
        let opt = Adam::new(named("barrier", &net), AdamConfig::with_lr(self.cfg.lr));
        self.nets = Some(BarrierNets { net, target, opt });
        Ok(())
    }

    /// One Adam step on `MSE(B(o, a), s b + m gamma B_target(o', a'))`, `s`
    /// the config's `signal_scale` (`x * 1.0` is exact, so the default
    /// leaves the authors' numbers unchanged).
    fn train_step(&mut self, tb: &TransitionBatch) -> Result<f32> {
        let (k, name) = (tb.update, &self.name);
        let nets =
            self.nets.as_mut().ok_or_else(|| NlbacError::InvalidArgument(format!("learned constraint `{name}` is trained before it was initialised")))?;
        let b = tb.batch;
        let next = nets.target.forward(&Tensor::cat(&[&b.next_obs, tb.next_action], 1)?)?;
        let discount = b.mask.affine(tb.gamma, 0.0)?;
        let y = (b.barrier_signal.affine(self.cfg.signal_scale, 0.0)? + (&discount * next)?)?.detach();
        let loss = mse(&nets.net.forward(&Tensor::cat(&[&b.obs, &b.action], 1)?)?, &y)?;
        let value = finite(scalar(&loss)?, k, name, "barrier_td")?;
        nets.opt.step(&loss.backward()?).map_err(|e| context(k, name, e))?;
        Ok(value)
    }

    fn update_targets(&self, tau: f64) -> Result<()> {
        let nets = self.nets()?;
        soft_update(&nets.target, &nets.net, tau)
    }

    /// `net.*`, `target.*` (`linear1..3`) and `optim.barrier.*`.
    fn export_state(&self) -> Result<Vec<(String, Tensor)>> {
        let nets = self.nets()?;
        let mut out = nets.net.export("net");
        out.extend(nets.target.export("target"));
        out.extend(nets.opt.export("optim")?);
        Ok(out)
    }

    fn import_state(&mut self, prefix: &str, ck: &Checkpoint) -> Result<()> {
        let what = format!("{}: {prefix}", ck.path.display());
        let nets =
            self.nets.as_mut().ok_or_else(|| NlbacError::InvalidArgument(format!("learned constraint `{prefix}` is restored before it was initialised")))?;
        nets.net.import(&format!("{what}.net"), &ck.group(&format!("{prefix}.net")))?;
        nets.target.import(&format!("{what}.target"), &ck.group(&format!("{prefix}.target")))?;
        nets.opt.import(&format!("{prefix}.optim"), &|name: &str, shape: &[usize]| ck.tensor(name, shape))?;
        Ok(())
    }
}
