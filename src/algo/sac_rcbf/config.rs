//! SAC-RCBF's hyperparameters: the SAC part from the original `main.py`
//! (spec `baselines.md` §3.5), the safety layer's from §3.3-3.4
//! with the QP constants the task's per-task defaults give (`safety.qp`, read
//! by [`crate::task::Task::robust_cbf`]).

use serde::{Deserialize, Serialize};

use crate::error::{NlbacError, Result};
use crate::rcbf::layer::SafetyLayerConfig;

/// Where the CBF-QP acts.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RcbfMode {
    /// Only when acting (the original `--no_diff_qp` / Mod-RL-RCBF
    /// `cbf_mode=baseline`, the README's baseline command). Our default:
    /// safety comes from the acting-time filter in both modes, and this one
    /// queries the GP once per env step instead of `2 B` times per update.
    #[default]
    Baseline,
    /// Also in the actor loss (gradients through the QP with its active set
    /// held fixed) and on `a'` in the critic target (the original's "diff
    /// QP", Mod-RL-RCBF `cbf_mode=full`).
    Diff,
}

/// Which action of a step the replay memory stores (the critics learn `Q(s, a)` of it).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StoredAction {
    /// The QP-filtered action the env received (the original SAC-RCBF repo,
    /// spec `baselines.md` §3.5). In `baseline` mode the actor and the
    /// critic target then query the critics at the policy's unfiltered
    /// actions, which the memory holds only where the filter let them pass.
    #[default]
    Filtered,
    /// The policy's own action before the filter (Mod-RL-RCBF's real buffer
    /// in `cbf_mode=baseline`): the filter becomes part of the environment
    /// the critics learn, and they are queried only at actions of the kind
    /// they were fitted on. `baseline` mode only: `diff` mode evaluates the
    /// critics at filtered actions.
    Policy,
}

/// All SAC-RCBF hyperparameters; `deny_unknown_fields` turns a typo into an error.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SacRcbfConfig {
    /// Where the QP acts.
    pub mode: RcbfMode,
    /// Which action the replay memory stores.
    pub stored_action: StoredAction,
    /// Discount.
    pub gamma: f64,
    /// Polyak rate of the target critics (every update).
    pub tau: f64,
    /// Learning rate of the critics, the policy and the temperature.
    pub lr: f64,
    /// Temperature of the first update; `log alpha` starts at 0, so alpha
    /// jumps to ~1 after it (the original's quirk).
    pub initial_alpha: f64,
    /// SAC target entropy (`-act_dim`).
    pub target_entropy: f64,
    /// Batch size.
    pub batch_size: usize,
    /// Hidden width of the policy and critics (two layers).
    pub hidden: usize,
    /// Updates per environment step once the memory exceeds `batch_size`.
    pub updates_per_step: usize,
    /// Uniformly random nominal actions for the first `start_steps` steps
    /// (they still pass through the QP).
    pub start_steps: u64,
    /// Replay capacity.
    pub replay_capacity: usize,
    /// Xavier-uniform gain of the policy and critics.
    pub init_gain: f64,
    /// The GP and the CBF-QP.
    pub safety: SafetyLayerConfig,
}

impl Default for SacRcbfConfig {
    fn default() -> Self {
        Self {
            mode: RcbfMode::Baseline,
            stored_action: StoredAction::Filtered,
            gamma: 0.99,
            tau: 0.005,
            lr: 3e-4,
            initial_alpha: 0.2,
            target_entropy: -1.0,
            batch_size: 256,
            hidden: 256,
            updates_per_step: 1,
            start_steps: 5000,
            replay_capacity: 1_000_000,
            init_gain: 1.0,
            safety: SafetyLayerConfig::default(),
        }
    }
}

impl SacRcbfConfig {
    /// Check every field; the error names the first bad one.
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &str, why: &str| Err(NlbacError::Config(format!("sac-rcbf config `{field}`: {why}")));
        for (name, v) in [("lr", self.lr), ("initial_alpha", self.initial_alpha), ("init_gain", self.init_gain)] {
            if !(v.is_finite() && v > 0.0) {
                return bad(name, "must be a positive number");
            }
        }
        if !(0.0..=1.0).contains(&self.gamma) {
            return bad("gamma", "must lie in [0, 1]");
        }
        if !(self.tau > 0.0 && self.tau <= 1.0) {
            return bad("tau", "must lie in (0, 1]");
        }
        if self.batch_size == 0 || self.hidden == 0 || self.replay_capacity <= self.batch_size {
            return bad("batch_size/hidden/replay_capacity", "must be positive, the capacity above the batch size");
        }
        if !self.target_entropy.is_finite() {
            return bad("target_entropy", "must be finite");
        }
        if self.stored_action == StoredAction::Policy && self.mode == RcbfMode::Diff {
            return bad("stored_action", "`policy` needs `mode: baseline` (`diff` mode evaluates the critics at filtered actions)");
        }
        self.safety.validate()
    }
}
