//! NLBAC's hyperparameters.
//!
//! Defaults are the authors' reference run on Simulated Car Following
//! (`../shared/spec/nlbac.md`, the README flags `--gamma_b 0.5
//! --updates_per_step 2 --batch_size 256 --start_steps 200`). Where the paper
//! and the reference differ, the reference wins; each such field says so.

use serde::{Deserialize, Serialize};

use crate::error::{NlbacError, Result};
use crate::lagrange::AugmentedLagrangianConfig;
use crate::ode::SolverKind;

/// Which time input the NODE memory stores for the transition of step `k`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NodeTime {
    /// `k dt`, the same convention the constraint part queries with (our default).
    #[default]
    StepStart,
    /// `(k + 1) dt`, the reference's off-by-one (its NODE is trained one dt late).
    Reference,
}

/// All NLBAC hyperparameters; `deny_unknown_fields` turns a typo into an error.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NlbacConfig {
    /// Discount factor of both the critic and the Lyapunov net.
    pub gamma: f64,
    /// Polyak coefficient of the critic and Lyapunov targets.
    pub tau: f64,
    /// Primary replay batch size.
    pub batch_size: usize,
    /// Hidden width of the policies, critics and Lyapunov net (two layers).
    pub hidden: usize,
    /// Hidden widths of the NODE vector field.
    pub node_hidden: Vec<usize>,
    /// Agent updates per environment step (once the memory exceeds `batch_size`).
    pub updates_per_step: usize,
    /// A NODE step happens at updates `0, n, 2n, ...` of the global counter.
    pub node_update_interval: u64,
    /// Most NODE-memory transitions per NODE step (sampled without replacement).
    pub node_batch_cap: usize,
    /// NODE solver (Euler reproduces the paper; one step per control interval).
    pub node_solver: SolverKind,
    /// Time input stored in the NODE memory (see [`NodeTime`]; ours is a documented deviation).
    pub node_time: NodeTime,
    /// Uniformly random actions for the first `start_steps` environment steps.
    pub start_steps: u64,
    /// Critic learning rate (the reference hard-codes 4e-4).
    pub critic_lr: f64,
    /// Lyapunov-net learning rate (the reference hard-codes 4e-4).
    pub lyapunov_lr: f64,
    /// Learning rate of both policies.
    pub policy_lr: f64,
    /// Learning rate of both temperatures.
    pub alpha_lr: f64,
    /// NODE learning rate.
    pub node_lr: f64,
    /// Temperature used by the very first update (the reference's `--alpha` default);
    /// afterwards `alpha = exp(log_alpha)` with `log_alpha` starting at 0.
    pub initial_alpha: f64,
    /// SAC target entropy (`-act_dim`).
    pub target_entropy: f64,
    /// Linear class-K gain of both CBF levels.
    pub gamma_b: f64,
    /// CLF decrease rate `beta` in `L(z1) - L(z) + beta L(z) <= 0`.
    pub clf_beta: f64,
    /// CBF safety margin `delta` in `h = gap - delta`, metres (violations count below 2.5 m).
    pub cbf_margin: f64,
    /// Target gap of the CLF stage cost, metres (the env's desired region centre).
    pub desired_gap: f64,
    /// Replay capacity of both memories (never evicts in 200 episodes).
    pub replay_capacity: usize,
    /// Xavier-uniform gain of the policies, critics and Lyapunov net.
    pub init_gain: f64,
    /// Augmented-Lagrangian schedule shared by both controllers.
    pub lagrangian: AugmentedLagrangianConfig,
    /// Backup switching rule.
    pub backup: BackupSwitchConfig,
}

/// The car-following backup switching rule (see [`crate::algo::nlbac::CarFollowingSwitch`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BackupSwitchConfig {
    /// Whether the backup controller may take over at all.
    pub enabled: bool,
    /// Gap threshold, metres: a gap below it counts as unsafe.
    pub unsafe_gap: f64,
    /// The backup hands back after at most this many steps.
    pub max_steps: usize,
    /// ... or after at least this many steps once both gaps exceed `unsafe_gap`.
    pub min_steps: usize,
}

impl Default for BackupSwitchConfig {
    fn default() -> Self {
        Self { enabled: true, unsafe_gap: 2.5, max_steps: 15, min_steps: 5 }
    }
}

impl Default for NlbacConfig {
    fn default() -> Self {
        Self {
            gamma: 0.99,
            tau: 0.005,
            batch_size: 256,
            hidden: 256,
            node_hidden: vec![64, 64, 64],
            updates_per_step: 2,
            node_update_interval: 10,
            node_batch_cap: 32768,
            node_solver: SolverKind::Euler,
            node_time: NodeTime::StepStart,
            start_steps: 200,
            critic_lr: 4e-4,
            lyapunov_lr: 4e-4,
            policy_lr: 3e-4,
            alpha_lr: 3e-4,
            node_lr: 1e-3,
            initial_alpha: 0.2,
            target_entropy: -1.0,
            gamma_b: 0.5,
            clf_beta: 0.15,
            cbf_margin: 4.5,
            desired_gap: 9.5,
            replay_capacity: 10_000_000,
            init_gain: 1.0,
            lagrangian: AugmentedLagrangianConfig::default(),
            backup: BackupSwitchConfig::default(),
        }
    }
}

impl NlbacConfig {
    /// Parse a JSON config; missing fields take their defaults (at every
    /// depth, [`crate::algo::config_over_defaults`]), unknown ones are errors.
    pub fn from_json(text: &str, context: &str) -> Result<Self> {
        let cfg: Self = crate::algo::config_over_defaults(text, context)?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Reject values that cannot work, naming the field.
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &str, why: &str| Err(NlbacError::Config(format!("{field}: {why}")));
        if !(0.0..=1.0).contains(&self.gamma) {
            return bad("gamma", "must lie in [0, 1]");
        }
        if !(0.0..=1.0).contains(&self.tau) {
            return bad("tau", "must lie in [0, 1]");
        }
        if self.batch_size == 0 {
            return bad("batch_size", "must be positive");
        }
        if self.hidden == 0 || self.node_hidden.contains(&0) {
            return bad("hidden/node_hidden", "widths must be positive");
        }
        if self.node_update_interval == 0 {
            return bad("node_update_interval", "must be positive");
        }
        if self.node_batch_cap == 0 {
            return bad("node_batch_cap", "must be positive");
        }
        for (f, v) in [
            ("critic_lr", self.critic_lr),
            ("lyapunov_lr", self.lyapunov_lr),
            ("policy_lr", self.policy_lr),
            ("alpha_lr", self.alpha_lr),
            ("node_lr", self.node_lr),
            ("initial_alpha", self.initial_alpha),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return bad(f, "must be positive and finite");
            }
        }
        if self.replay_capacity < self.batch_size {
            return bad("replay_capacity", "must hold at least one batch");
        }
        if self.backup.min_steps > self.backup.max_steps {
            return bad("backup.min_steps", "must not exceed backup.max_steps");
        }
        self.lagrangian.validate()
    }
}
