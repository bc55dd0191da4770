//! Hyperparameters of MBPPO-Lagrangian on car following.
//!
//! Defaults follow MBPPO-Lagrangian's code (`mbppo_lagrangian.py`,
//! `model.py`; spec `baselines.md` §4) where it transfers, and the
//! on-policy baselines of this crate where the car env needs a choice the
//! paper does not make. Fields marked **\[ours\]** are not from the paper or its
//! code; each says why.
//!
//! JSON layout: `{"agent": <PPO-Lag config>, "model": <ensemble config>,
//! "real_steps_per_epoch": 3000, ...}`. Unknown keys are errors; missing keys
//! take the defaults.

use serde::{Deserialize, Serialize};

use crate::algo::on_policy::{CostSignal, OnPolicyConfig, PenaltyConfig, PpoConfig, PpoLagConfig};
use crate::error::{NlbacError, Result};
use crate::lagrange::softplus;
use crate::model::EnsembleConfig;

/// What the dynamics model gets besides `[state, action]`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TimeInput {
    /// Nothing: the model sees only `[s, a]` (the original; car 1's
    /// `sin(t)` target is then unobservable).
    None,
    /// The time `t` before the step, seconds (what NLBAC's NODE gets).
    #[default]
    Time,
    /// `sin(t)`: exactly the term the leader's target depends on
    /// (privileged knowledge of the env's form).
    SinTime,
}

impl TimeInput {
    /// Extra input features this adds (0 or 1).
    pub fn width(self) -> usize {
        match self {
            TimeInput::None => 0,
            TimeInput::Time | TimeInput::SinTime => 1,
        }
    }

    /// Append the feature of time `t` (seconds) to `row`.
    pub fn push(self, t: f64, row: &mut Vec<f32>) {
        match self {
            TimeInput::None => {}
            TimeInput::Time => row.push(t as f32),
            TimeInput::SinTime => row.push(t.sin() as f32),
        }
    }
}

/// MBPPO-Lagrangian; see the module docs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MbppoLagConfig {
    /// The PPO-Lag agent trained on imagined data: policy and value widths,
    /// GAE, the constraint, the penalty and the clipped surrogate. Here
    /// `agent.core.epoch_steps` is the number of **imagined** steps per
    /// PPO-Lag update (one "megaiter"); it must be a multiple of `horizon`.
    /// Defaults (MBPPO-Lag's where it has one): 64-64 tanh nets, log sigma_0
    /// = -0.5, gamma = gamma_c = 0.99, lambda = lambda_c = 0.97, 80 policy
    /// steps at 3e-4 with KL stop 1.2 x 0.01, 80 value steps (at 1e-2 and on
    /// normalised observations, as for the model-free three: issue 22), clip
    /// 0.1 (MBPPO-Lag's, not safety-starter-agents' 0.2), lambda_0 =
    /// softplus(0.5) = 0.974 and Adam lr 0.05 on xi. **\[ours\]**:
    /// `epoch_steps` = 6000 imagined steps = 20 imagined episodes of 300 (the
    /// original's 30 000 costs about 70 s per update here and 3x the real
    /// epoch in the original becomes 2x the 3000-step real epoch below);
    /// `cost_limit` = 2.0 on `safety_cost` per 300-step episode, the same
    /// constraint as PPO-Lag/TRPO-Lag/CPO so that the four Lagrangian
    /// methods are compared on one limit (the original's binary Safety Gym
    /// cost with `d beta` = 0.36 per 80 steps has no analogue in metres).
    pub agent: PpoLagConfig,
    /// The dynamics ensemble: MBPPO-Lag's 8 members / 6 elites, four hidden
    /// layers with Swish, soft log-variance bounds [-10, 0.5], per-layer L2
    /// (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4), 20 % holdout, batch 256, Adam
    /// 1e-3, patience 5 at 1 %. **\[ours\]**, both compute guards for issue 7's
    /// budget of one 200-episode seed in 1 h on one core: hidden width 128
    /// (the original 200; 53k instead of 127k multiply-adds per member and
    /// row) and at most 15 epochs per fit (the original has no cap). Measured
    /// before the change (3 x 200, no cap): 0.25 ms per row-epoch and 12-15
    /// epochs per fit, which projects to about 1900 s of fitting alone over
    /// the 20 fits of a run.
    pub model: EnsembleConfig,
    /// Real env steps per outer epoch (one model fit, then the inner loop).
    /// **\[ours\]** 3000 = 10 episodes, a multiple of the 300-step episode:
    /// the original's 10 000 leaves only 6 model fits in the 200-episode
    /// budget (§4.5); 3000 gives 20.
    pub real_steps_per_epoch: usize,
    /// Imagined rollout length, steps. **\[ours\]** 300, the real episode:
    /// rollouts start at fresh `env.reset()` states, as in the original, so
    /// with the original's 80 steps they would only cover t in [0, 1.6 s] of
    /// the 6 s episode, and the car's gaps only get tight later. A full
    /// episode also makes the imagined episode cost directly comparable to the
    /// real constraint `J_c <= cost_limit`, and at H = 300 the path ends at a
    /// time-out exactly like a real episode (both bootstrap `V`, `V_c`).
    pub horizon: usize,
    /// The model's domain, as a fraction of each state dimension's range:
    /// an imagined path is cut (bootstrapped on its last state inside)
    /// before its first predicted state outside the box of the real states
    /// the model was fit on, widened by `domain_margin` times the range on
    /// each side. A cut rollout does not count in the penalty's `J_c` nor as
    /// an improvement at validation. **\[ours\]**; `null` (the default, and
    /// the original: it has no cut) never cuts. Car following's 300-step
    /// paths need none; Unicycle's and PVTOL's full-episode paths do (their
    /// per-task default is 0.1): without it a 1200-step path of the first
    /// fit leaves the data, the ensemble's extrapolation grows without
    /// bound and the rollout ends in NaN (`paper/benchmark_plan.md`).
    pub domain_margin: Option<f64>,
    /// The time feature of the model's input. **\[ours\]** `time` (t before
    /// the step, as NLBAC's NODE gets): the observation lacks t, yet car 1's
    /// target speed is `3 - 4 sin t`; rollouts start at reset, so t is known
    /// exactly in imagination.
    pub time_input: TimeInput,
    /// Whether the real episodes of the outer epoch (collected by the current
    /// policy, so on-policy) join the first megaiter's PPO batch. The
    /// original mixes its first 1500 real steps; **\[ours\]** all of the
    /// epoch's real episodes (3000 steps), since here they are whole
    /// episodes with time-out bootstraps.
    pub mix_real: bool,
    /// Most megaiters (PPO-Lag updates) per outer epoch. The original has no
    /// cap; **\[ours\]** 6, a compute guard for the 1 h budget (the validation
    /// rule usually ends the loop earlier).
    pub max_megaiters: usize,
    /// The validation rule: after each megaiter but the first, one imagined
    /// rollout per elite (each with that elite alone, the new policy
    /// stochastic, same start states and noise for every validation of an
    /// outer epoch); if fewer than this many elites see a higher imagined
    /// return than at the previous validation, pi, V and V_c are reverted
    /// and the inner loop ends (original: 4 of 6). **\[ours\]**: the
    /// original uses raw member indices 0..5 rather than the elites, and
    /// compares the first validation of an epoch against 0; here the
    /// baseline is the validation of the first megaiter's policy.
    pub validation_min_improved: usize,
}

impl Default for MbppoLagConfig {
    fn default() -> Self {
        let core = OnPolicyConfig { epoch_steps: 6000, cost_limit: 2.0, cost_signal: CostSignal::SafetyCost, ..OnPolicyConfig::default() };
        let agent = PpoLagConfig { core, penalty: PenaltyConfig { init: softplus(0.5), lr: 0.05 }, ppo: PpoConfig { clip_ratio: 0.1, ..PpoConfig::default() } };
        let model = EnsembleConfig { hidden: vec![128; 4], max_epochs_per_fit: 15, ..EnsembleConfig::default() };
        Self {
            agent,
            model,
            real_steps_per_epoch: 3000,
            horizon: 300,
            domain_margin: None,
            time_input: TimeInput::Time,
            mix_real: true,
            max_megaiters: 6,
            validation_min_improved: 4,
        }
    }
}

fn bad<T>(field: &str, why: &str) -> Result<T> {
    Err(NlbacError::Config(format!("{field}: {why}")))
}

impl MbppoLagConfig {
    /// Reject values that cannot work, naming the field.
    pub fn validate(&self) -> Result<()> {
        self.agent.validate().map_err(|e| NlbacError::Config(format!("agent.{}", e.to_string().trim_start_matches("invalid configuration: "))))?;
        self.model.validate()?;
        if self.horizon == 0 {
            return bad("horizon", "must be positive");
        }
        if !self.agent.core.epoch_steps.is_multiple_of(self.horizon) {
            return bad(
                "agent.core.epoch_steps",
                &format!("{} imagined steps are not a multiple of the horizon {}", self.agent.core.epoch_steps, self.horizon),
            );
        }
        if let Some(m) = self.domain_margin {
            if !m.is_finite() || m < 0.0 {
                return bad("domain_margin", &format!("{m} is not a finite fraction >= 0 (null: never cut)"));
            }
        }
        if self.max_megaiters == 0 {
            return bad("max_megaiters", "must be positive");
        }
        if self.validation_min_improved > self.model.elites {
            return bad("validation_min_improved", &format!("{} exceeds the {} elites", self.validation_min_improved, self.model.elites));
        }
        Ok(())
    }

    /// Check the real epoch against the environment's episode length.
    pub fn validate_for_episode_length(&self, max_steps: usize) -> Result<()> {
        if max_steps == 0 || self.real_steps_per_epoch == 0 || !self.real_steps_per_epoch.is_multiple_of(max_steps) {
            return bad("real_steps_per_epoch", &format!("{} is not a positive multiple of the episode length {max_steps}", self.real_steps_per_epoch));
        }
        Ok(())
    }
}
