//! Environments.
//!
//! An environment implements the object-safe [`Env`] trait: random or explicit
//! reset, one-step simulation returning a [`Step`] with every signal the
//! learners need (reward, the Lyapunov stage cost, the safety cost and the
//! violation count, goal-reaching, time-limit truncation, and the Lyapunov
//! network's inputs before and after the step), and the maps between the
//! unscaled *state* and the scaled *observation*.
//!
//! Environments belong to tasks ([`crate::task`]); [`make_env`] builds the
//! environment of a registered task from its CLI name, [`replay`] steps an
//! environment through a recorded action sequence (the `nlbac replay`
//! sub-command), and [`signals`] defines the closed-form reward and costs of
//! a predicted transition (for learned models).
//!
//! Conventions shared by all environments:
//! - states are unscaled (SI units: metres, m/s) and `f64`;
//! - observations are the scaled states fed to the networks;
//! - time `t` is in seconds and grows by `dt` (repeated float addition) per step;
//! - `done` is a time-limit truncation (`steps >= max_steps`), `terminated`
//!   a true terminal state; stepping past `max_steps` is allowed.
//!
//! The time and step counter live in an [`EpisodeClock`], which every
//! environment keeps and exposes through [`Env::clock`], so that these
//! conventions are written once rather than per task.

pub mod replay;
pub mod signals;

pub use signals::{make_signals, Signals, TransitionSignals};

use crate::Result;

/// Static facts about an environment.
#[derive(Clone, Debug, PartialEq)]
pub struct EnvSpec {
    /// CLI name, e.g. `"car-following"`.
    pub name: &'static str,
    /// Length of the unscaled state vector.
    pub state_dim: usize,
    /// Length of the observation vector.
    pub obs_dim: usize,
    /// Length of the action vector.
    pub act_dim: usize,
    /// Lower bound of the action space, per component (the env itself does not clip).
    pub action_low: Vec<f64>,
    /// Upper bound of the action space, per component (the env itself does not clip).
    pub action_high: Vec<f64>,
    /// Time step in seconds.
    pub dt: f64,
    /// Episode length in steps (`done` once the step counter reaches it).
    pub max_steps: usize,
    /// Length of the Lyapunov network's input vector.
    pub lyapunov_dim: usize,
}

/// What one step returns; all signals are computed from the NEW state.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Step {
    /// Observation of the new state (length `obs_dim`).
    pub obs: Vec<f64>,
    /// The new unscaled state (length `state_dim`).
    pub state: Vec<f64>,
    /// Reward of the transition.
    pub reward: f64,
    /// Lyapunov stage cost (the reference's `constraint` signal), >= 0.
    pub lyapunov_cost: f64,
    /// Safety cost: sum over the violated constraints of the violation magnitude, >= 0.
    pub safety_cost: f64,
    /// Number of violated safety constraints in the new state.
    pub violations: u32,
    /// Whether the new state lies in the goal region.
    pub reached: bool,
    /// Time-limit truncation: `steps >= max_steps` after this step.
    pub done: bool,
    /// True terminal state (always `false` for car following).
    pub terminated: bool,
    /// The per-step signal of the authors' learned-barrier variant (<= 0,
    /// 0 when safe): Unicycle -20 per hazard hit; PVTOL -0.1 for any hazard
    /// hit, plus -0.1 each for the pilot and the two altitude bounds; always
    /// 0 for car following, where the authors have no such variant.
    pub barrier_signal: f64,
    /// Lyapunov network input of the state before the step (length `lyapunov_dim`).
    pub lyapunov_input_before: Vec<f64>,
    /// Lyapunov network input of the state after the step (length `lyapunov_dim`).
    pub lyapunov_input_after: Vec<f64>,
}

/// An episode's clock: the time in seconds and the number of steps since the
/// last reset.
///
/// [`EpisodeClock::default`] is time 0, step 0 (a fresh episode).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EpisodeClock {
    t: f64,
    steps: usize,
}

impl EpisodeClock {
    /// A clock at time `t` (seconds), step 0: the clock of [`Env::reset_to`].
    /// Errors with [`crate::NlbacError::NonFinite`] ("`what` is `t`") if `t`
    /// is not finite.
    pub fn starting_at(what: &str, t: f64) -> Result<Self> {
        if !t.is_finite() {
            return Err(crate::NlbacError::NonFinite(format!("{what} is {t}")));
        }
        Ok(EpisodeClock { t, steps: 0 })
    }

    /// One step of `dt` seconds: `t += dt` (repeated float addition, as the
    /// reference environments do) and one more step.
    pub fn tick(&mut self, dt: f64) {
        self.t += dt;
        self.steps += 1;
    }

    /// The time in seconds.
    pub fn time(&self) -> f64 {
        self.t
    }

    /// Steps taken since the last reset.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// The time-limit truncation [`Step::done`]: `steps >= max_steps`.
    pub fn time_limit_reached(&self, max_steps: usize) -> bool {
        self.steps >= max_steps
    }
}

/// A simulated environment. Object safe: use it as `Box<dyn Env>`.
pub trait Env: Send {
    /// Static facts (dimensions, action bounds, `dt`, episode length).
    fn spec(&self) -> &EnvSpec;

    /// Random reset (time 0, step counter 0); returns the observation.
    fn reset(&mut self, rng: &mut dyn rand::RngCore) -> Result<Vec<f64>>;

    /// Reset to a given unscaled `state` and time `t` (seconds); step counter 0.
    /// Returns the observation. Errors on a wrong length or a non-finite value.
    fn reset_to(&mut self, state: &[f64], t: f64) -> Result<Vec<f64>>;

    /// Advance one step with `action` (length `act_dim`, not clipped).
    /// Errors on a wrong length or a non-finite action. Stepping past
    /// `max_steps` is allowed (`done` stays true), like the reference.
    fn step(&mut self, action: &[f64]) -> Result<Step>;

    /// The current unscaled state.
    fn state(&self) -> &[f64];

    /// The episode's clock (time and step counter).
    fn clock(&self) -> &EpisodeClock;

    /// The current time in seconds.
    fn time(&self) -> f64 {
        self.clock().time()
    }

    /// Steps taken since the last reset.
    fn steps(&self) -> usize {
        self.clock().steps()
    }

    /// Unscaled state -> observation, in `f64`.
    fn state_to_obs(&self, state: &[f64]) -> Vec<f64>;

    /// Observation -> unscaled state, in `f64`.
    fn obs_to_state(&self, obs: &[f64]) -> Vec<f64>;

    /// Unscaled state -> observation, computed in `f32` the way the reference
    /// does it on its float32 tensors.
    fn state_to_obs_f32(&self, state: &[f32]) -> Vec<f32>;

    /// Observation -> unscaled state, computed in `f32` the way the reference
    /// does it on its float32 tensors.
    fn obs_to_state_f32(&self, obs: &[f32]) -> Vec<f32>;
}

/// The environment of the registered task `name` ([`crate::task::lookup`]).
///
/// An unknown name gives [`crate::NlbacError::InvalidArgument`] listing the known names.
pub fn make_env(name: &str) -> Result<Box<dyn Env>> {
    crate::task::lookup(name)?.make_env()
}
