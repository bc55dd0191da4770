//! Constraints as ReLU-hinged expectations.
//!
//! Convention: a constraint is a per-sample function `g` of a batch, with
//! **`g <= 0` satisfied** and `g > 0` violated. The policy loss sees the
//! hinged expectation `f = (1/B) sum_b max(g_b, 0)`: zero when every sample
//! satisfies the constraint, and differentiable in the policy's action
//! through the NODE-predicted states.
//!
//! A [`ConstraintBatch`] carries what a constraint may look at: the measured
//! state `x_k`, the NODE-predicted states `x_{k+1}, ..., x_{k+H}` and the
//! actions that produced them, their observations, and (for CLFs) the
//! agent's Lyapunov network. New constraints are new `impl Constraint` in
//! user code; see `experiments/custom_constraint.rs` for a speed limit
//! written that way. A task's own constraint list is its business
//! ([`crate::task::Task::nlbac_parts`]).
//!
//! A constraint may also learn ([`learned`]): one that owns parameters,
//! trains them on its own loss from the replay memory at every update and is
//! saved with the run implements [`LearnedConstraint`] and hands itself out
//! through [`Constraint::learned`] and [`Constraint::learned_mut`]; the agent
//! drives it without knowing which constraint it is. [`LearnedBarrier`] is
//! the authors' learned barrier certificate written that way.

mod cbf;
mod clf;
pub mod learned;

pub use cbf::{linear_barrier, Barrier, HighOrderCbf};
pub use clf::{select_entries, Clf, LyapunovInput};
pub use learned::{LearnedBarrier, LearnedBarrierConfig, LearnedConstraint, LearnedDims, TransitionBatch};

use candle_core::Tensor;

use crate::error::{NlbacError, Result};
use crate::nn::{ops::hinge, Mlp};
use crate::task::StateMap;

/// What a constraint protects; it decides how the augmented Lagrangian
/// weighs it and which controllers keep it (the backup keeps only `Safety`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum ConstraintKind {
    /// A control barrier function (safety).
    Safety,
    /// A control Lyapunov function (stability), balanced by the CLF ratio.
    Stability,
}

/// One batch of predicted trajectories, all f32 tensors on the same device.
pub struct ConstraintBatch<'a> {
    /// `states[0]` is the measured state `x_k` `(B, n)` (no gradient);
    /// `states[j]` is the NODE prediction of `x_{k+j}` `(B, n)`.
    pub states: Vec<Tensor>,
    /// `actions[j]` `(B, m)` is the action applied at step `k + j`;
    /// `actions[0]` carries the gradient to the policy being trained, the
    /// later ones are the policy's (detached) samples at the predicted
    /// states. There are as many as the longest
    /// [`Constraint::action_horizon`] asks for: `H`, or `H + 1` when a
    /// constraint reads the action at the last predicted state.
    pub actions: Vec<Tensor>,
    /// The measured observation at step `k` `(B, obs_dim)` (no gradient),
    /// when the caller has it (NLBAC: the batch's `obs`).
    pub obs: Option<Tensor>,
    /// The task's map from states to observations, for
    /// [`ConstraintBatch::observation`] of predicted states.
    pub state_map: Option<&'a dyn StateMap>,
    /// The measured Lyapunov-net input at step `k` `(B, l)`, when the memory
    /// stores it (NLBAC stores the env's `Step::lyapunov_input_before`).
    pub lyapunov_input: Option<Tensor>,
    /// The agent's current Lyapunov network, for CLF constraints.
    pub lyapunov: Option<&'a Mlp>,
}

impl ConstraintBatch<'_> {
    /// Batch size `B`.
    pub fn batch_size(&self) -> Result<usize> {
        let x = self.states.first().ok_or_else(|| NlbacError::InvalidArgument("constraint batch holds no states".into()))?;
        Ok(x.dim(0)?)
    }

    /// The state at predicted step `j` (0 = measured), or an error saying how
    /// many steps the batch holds.
    pub fn state(&self, j: usize) -> Result<&Tensor> {
        self.states.get(j).ok_or_else(|| {
            NlbacError::InvalidArgument(format!("constraint needs predicted step {j}, the batch holds {} predicted steps", self.states.len().saturating_sub(1)))
        })
    }

    /// The action applied at step `k + j`, or an error saying how many the
    /// batch holds.
    pub fn action(&self, j: usize) -> Result<&Tensor> {
        self.actions
            .get(j)
            .ok_or_else(|| NlbacError::InvalidArgument(format!("constraint needs the action at step {j}, the batch holds {}", self.actions.len())))
    }

    /// The observation at step `k + j` `(B, obs_dim)`: the measured one for
    /// `j = 0`, the task's observation of the predicted state otherwise
    /// (differentiable: the policy gradient passes through it).
    pub fn observation(&self, j: usize) -> Result<Tensor> {
        if j == 0 {
            return self.obs.clone().ok_or_else(|| NlbacError::InvalidArgument("constraint needs the measured observation, the batch holds none".into()));
        }
        let map = self
            .state_map
            .ok_or_else(|| NlbacError::InvalidArgument("constraint needs observations of predicted states, the batch has no state map".into()))?;
        map.state_to_obs(self.state(j)?)
    }
}

/// A differentiable constraint, `g <= 0` satisfied.
pub trait Constraint: Send + Sync {
    /// A short name for logs and CSV columns (e.g. `cbf_3_4`).
    fn name(&self) -> &str;

    /// Safety (CBF) or stability (CLF).
    fn kind(&self) -> ConstraintKind;

    /// How many NODE-predicted steps the constraint reads (a relative-degree-r
    /// CBF needs r, a CLF needs 1).
    fn horizon(&self) -> usize;

    /// How many actions `a_k, ..., a_{k+n-1}` it reads: by default one per
    /// predicted step; `horizon() + 1` for one that also reads the policy's
    /// action at the last predicted state (a learned barrier `B(o', pi(o'))`).
    fn action_horizon(&self) -> usize {
        self.horizon()
    }

    /// The constraint's learning side, if it has one (see [`learned`]);
    /// hand-written constraints have none.
    fn learned(&self) -> Option<&dyn LearnedConstraint> {
        None
    }

    /// [`Constraint::learned`], mutably (to initialise, train and restore it).
    fn learned_mut(&mut self) -> Option<&mut dyn LearnedConstraint> {
        None
    }

    /// Per-sample values `g` `(B, 1)`; `g <= 0` is satisfied.
    fn violation(&self, batch: &ConstraintBatch) -> Result<Tensor>;

    /// `max(g, 0)` `(B, 1)`, as a selection (zero gradient where satisfied).
    fn hinge(&self, batch: &ConstraintBatch) -> Result<Tensor> {
        Ok(hinge(&self.violation(batch)?)?)
    }

    /// The hinged expectation `(1/B) sum_b max(g_b, 0)`, a differentiable scalar.
    fn expectation(&self, batch: &ConstraintBatch) -> Result<Tensor> {
        let b = batch.batch_size()? as f64;
        Ok((self.hinge(batch)?.sum_all()? / b)?)
    }
}
