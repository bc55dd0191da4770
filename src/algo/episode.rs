//! The environment loop of one training episode, written once for every
//! algorithm.
//!
//! Every method trains in episodes of the same shape: from the reset
//! observation, step after step, the algorithm does its updates, chooses an
//! action, the environment steps, the algorithm stores and observes the
//! transition, and the episode ends at a time limit or a true terminal
//! state. [`run_env_episode`] is that loop, with the checks and sums every
//! method needs (a non-finite action is an error naming the episode; the
//! leading `progress.csv` columns' [`EpisodeTotals`]; the progress callback).
//! What differs between methods is an [`EpisodeSteps`]: NLBAC's switching
//! rule and two memories, SAC's safety filter and replay, the on-policy
//! methods' observation normaliser and rollout buffer.
//!
//! The hooks are called in a fixed order per step, `before_action`, `act`,
//! the environment step, `after_step`, so each method's random draws keep
//! their program order.

use super::EpisodeTotals;
use crate::env::{Env, Step};
use crate::error::{NlbacError, Result};

/// What one algorithm does around each environment step of a training
/// episode (see the module doc for the order).
pub trait EpisodeSteps {
    /// The environment the episode runs in.
    fn env(&mut self) -> &mut dyn Env;

    /// Before step `k` (0-based in the episode) chooses its action: the
    /// algorithm's updates, if any.
    fn before_action(&mut self, _k: usize) -> Result<()> {
        Ok(())
    }

    /// The action to apply at observation `obs`, in the environment's units
    /// (the environment is still before the step: its state and clock are
    /// the step's start).
    fn act(&mut self, obs: &[f64]) -> Result<Vec<f64>>;

    /// After step `k`: `obs` is the observation it started from, `step` what
    /// the environment returned for the action of [`EpisodeSteps::act`].
    fn after_step(&mut self, k: usize, obs: &[f64], step: &Step) -> Result<()>;

    /// Updates so far, for the progress callback.
    fn updates(&self) -> u64;
}

/// Run one episode from the reset observation `obs` with the algorithm's
/// `steps` (training episode `episode`, for error messages);
/// `on_step(step_in_episode, updates)` after every environment step.
/// Returns the episode's sums and its last step.
pub fn run_env_episode(steps: &mut dyn EpisodeSteps, mut obs: Vec<f64>, episode: u64, on_step: &mut dyn FnMut(usize, u64)) -> Result<(EpisodeTotals, Step)> {
    let mut totals = EpisodeTotals::default();
    loop {
        let k = totals.steps;
        steps.before_action(k)?;
        let action = steps.act(&obs)?;
        if let Some(bad) = action.iter().find(|v| !v.is_finite()) {
            return Err(NlbacError::NonFinite(format!("episode {episode}: the agent produced action {bad}")));
        }
        let step = steps.env().step(&action)?;
        steps.after_step(k, &obs, &step)?;
        totals.add(&step);
        on_step(totals.steps, steps.updates());
        if step.done || step.terminated {
            return Ok((totals, step));
        }
        obs = step.obs;
    }
}
