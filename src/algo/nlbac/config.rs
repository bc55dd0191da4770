//! NLBAC's hyperparameters: the agent's, and the task's in the `task` section.
//!
//! The agent's defaults are the authors' reference run (`spec/nlbac.md`, the
//! README flags `--updates_per_step 2 --batch_size 256 --start_steps 200`).
//! Where the paper and the reference differ, the reference wins; each such
//! field says so. The task's constants (CBF gains and margins, the CLF rate,
//! the switching rule) are the task's to define and validate
//! ([`crate::task::Task::nlbac_parts`]); its per-task defaults fill the
//! `task` section of a resolved config.

use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use crate::error::{NlbacError, Result};
use crate::lagrange::AugmentedLagrangianConfig;
use crate::ode::{Adjoint, NodeConfig, NodeFieldKind, NodeLoss, PiController, SolverConfig, SolverKind};

/// Top-level keys of the layout before the task seam that now live in `task`.
const LEGACY_TASK_KEYS: [&str; 4] = ["gamma_b", "clf_beta", "cbf_margin", "backup"];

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

/// Where the warm-up actions (the first `start_steps`) come from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WarmupActions {
    /// Uniform in the action box, drawn from the run's generator (in its
    /// program order, as every other draw).
    #[default]
    Uniform,
    /// gym 0.15.7's `action_space.sample()` seeded with the run seed
    /// ([`crate::task::gym_seeding`]): the authors' warm-up actions, bit for bit.
    Gym,
}

/// The name of every task's default constraint set ([`NlbacConfig::constraints`]).
pub const HAND_WRITTEN: &str = "hand_written";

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
    /// NODE steps only in training episodes (0-based) `<= n`; `null` (the
    /// default): in every episode. PVTOL's reference stops after episode 100.
    pub node_train_episodes: Option<u64>,
    /// The backup policy trains only at updates `0, n, 2n, ...` of the global
    /// counter (default 1: every update; PVTOL's reference: 20).
    pub backup_update_interval: u64,
    /// The backup grows its own penalty coefficient (from `penalty_init`,
    /// once per backup update) instead of sharing the primary's (default false).
    pub backup_own_penalty: bool,
    /// The backup's dual steps at updates that are multiples of this; `null`
    /// (the default): `lagrangian.multiplier_update_interval`. PVTOL's reference: 160.
    pub backup_multiplier_update_interval: Option<u64>,
    /// NODE solver (Euler reproduces the paper; one step per control interval).
    pub node_solver: SolverKind,
    /// Time input stored in the NODE memory (see [`NodeTime`]; ours is a documented deviation).
    pub node_time: NodeTime,
    /// The NODE's field structure; `null` (the default) is the reference's
    /// MLP on `[x, u, t]` with `node_hidden`, e.g. `{"kind":
    /// "control_affine"}` for `f(x) + g(x) u` (the authors' Unicycle/PVTOL model).
    pub node_field: Option<NodeFieldKind>,
    /// Dopri5's step-size controller (tolerances), for `node_solver: "dopri5"`
    /// only; `null` keeps the solver's defaults.
    pub node_step_control: Option<PiController>,
    /// How the NODE's training gradients are computed (backprop through the
    /// solver, or the continuous adjoint).
    pub node_adjoint: Adjoint,
    /// Prediction horizon `h` of the NODE loss: `h` recorded steps of one
    /// episode rolled out open loop from their first state (1: the reference).
    pub node_horizon: usize,
    /// The NODE loss over the horizon: `mse` (the reference, `h = 1`) or
    /// `mae` (the paper's mean absolute error).
    pub node_loss: NodeLoss,
    /// Uniformly random actions for the first `start_steps` environment steps.
    pub start_steps: u64,
    /// Where those warm-up actions come from.
    pub warmup_actions: WarmupActions,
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
    /// SAC target entropy; `None` (JSON `null`) means `-act_dim`, which the
    /// resolved config of a run writes out.
    pub target_entropy: Option<f64>,
    /// Replay capacity of both memories (never evicts in 200 episodes).
    pub replay_capacity: usize,
    /// Xavier-uniform gain of the policies, critics and Lyapunov net.
    pub init_gain: f64,
    /// Augmented-Lagrangian schedule shared by both controllers.
    pub lagrangian: AugmentedLagrangianConfig,
    /// Whether the agent has a backup controller (default true). `false`:
    /// the backup policy is never trained (no sample, constraint part,
    /// multiplier or penalty step for it) and never acts, so the task's
    /// switching rule must be one that never hands over (`"rule":
    /// "never"`); the learned-barrier variant's setting. Its network is
    /// still drawn at the start (the run's random stream is the same either
    /// way) and saved, untrained.
    pub backup_controller: bool,
    /// Which of the task's constraint sets the agent trains with:
    /// `"hand_written"` (the default, the task's CBFs and CLF) or another
    /// set the task offers (Unicycle and PVTOL: `"learned_barrier"`). A set
    /// other than the default brings the task's settings for it
    /// ([`crate::task::Task::nlbac_constraint_set_defaults`]), laid over the
    /// task's defaults and under the user's config.
    pub constraints: String,
    /// The task's parameters (constraint constants, switching rule): a JSON
    /// object the task reads and validates ([`crate::task::Task::nlbac_parts`]);
    /// `{}` takes the task's defaults, which a resolved config writes out.
    pub task: Value,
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
            node_train_episodes: None,
            backup_update_interval: 1,
            backup_own_penalty: false,
            backup_multiplier_update_interval: None,
            node_solver: SolverKind::Euler,
            node_time: NodeTime::StepStart,
            node_field: None,
            node_step_control: None,
            node_adjoint: Adjoint::Backprop,
            node_horizon: 1,
            node_loss: NodeLoss::Mse,
            start_steps: 200,
            warmup_actions: WarmupActions::Uniform,
            critic_lr: 4e-4,
            lyapunov_lr: 4e-4,
            policy_lr: 3e-4,
            alpha_lr: 3e-4,
            node_lr: 1e-3,
            initial_alpha: 0.2,
            target_entropy: None,
            replay_capacity: 10_000_000,
            init_gain: 1.0,
            lagrangian: AugmentedLagrangianConfig::default(),
            backup_controller: true,
            constraints: HAND_WRITTEN.to_string(),
            task: json!({}),
        }
    }
}

impl NlbacConfig {
    /// The NODE's structure, solver and adjoint as [`NodeConfig`].
    pub fn node_config(&self) -> NodeConfig {
        NodeConfig {
            field: self.node_field.clone().unwrap_or(NodeFieldKind::Mlp { hidden: self.node_hidden.clone() }),
            solver: SolverConfig { kind: self.node_solver, controller: self.node_step_control },
            adjoint: self.node_adjoint,
        }
    }

    /// Parse a JSON config; missing fields take their defaults (at every
    /// depth, [`crate::algo::config_over_defaults`]), unknown ones are errors.
    /// A config in the layout before the task seam is migrated first
    /// ([`NlbacConfig::migrate_legacy`]).
    pub fn from_json(text: &str, context: &str) -> Result<Self> {
        let mut value: Value = serde_json::from_str(text).map_err(|e| NlbacError::json(context, e))?;
        Self::migrate_legacy(&mut value);
        let cfg: Self = crate::algo::config_over_defaults(&value.to_string(), context)?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// A config from a resolved or saved JSON value (a checkpoint's, a run's
    /// `config.json`), migrated first; errors name `context`.
    pub fn from_value(value: &Value, context: &str) -> Result<Self> {
        let mut value = value.clone();
        Self::migrate_legacy(&mut value);
        let cfg: Self = serde_json::from_value(value).map_err(|e| NlbacError::json(context, e))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Move the keys of the layout before the task seam into `task`: the
    /// task constants `gamma_b`, `clf_beta`, `cbf_margin` and the switching
    /// rule `backup` stood at the top level (and `desired_gap`,
    /// which nothing read, is dropped). A config without them is unchanged.
    pub fn migrate_legacy(value: &mut Value) {
        let Some(top) = value.as_object_mut() else { return };
        let moved: Vec<(String, Value)> = LEGACY_TASK_KEYS.iter().filter_map(|&k| top.remove(k).map(|v| (k.to_string(), v))).collect();
        top.remove("desired_gap");
        if moved.is_empty() {
            return;
        }
        let task = top.entry("task").or_insert_with(|| json!({}));
        if let Some(task) = task.as_object_mut() {
            for (k, v) in moved {
                task.entry(k).or_insert(v);
            }
        }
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
        if self.backup_update_interval == 0 {
            return bad("backup_update_interval", "must be positive");
        }
        if self.backup_multiplier_update_interval == Some(0) {
            return bad("backup_multiplier_update_interval", "must be positive (or null for lagrangian.multiplier_update_interval)");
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
        if self.node_horizon == 0 {
            return bad("node_horizon", "must be at least 1");
        }
        self.node_config().solver.validate()?;
        if self.updates_per_step == 0 {
            return bad("updates_per_step", "must be at least 1");
        }
        if !(self.init_gain > 0.0 && self.init_gain.is_finite()) {
            return bad("init_gain", "must be positive and finite");
        }
        if let Some(h) = self.target_entropy {
            if !h.is_finite() {
                return bad("target_entropy", "must be finite (or null for -act_dim)");
            }
        }
        if !self.task.is_object() {
            return bad("task", "must be a JSON object");
        }
        if self.constraints.is_empty() {
            return bad("constraints", "must name a constraint set (\"hand_written\" by default)");
        }
        self.lagrangian.validate()
    }
}
