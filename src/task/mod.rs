//! Tasks: everything that is specific to one system, behind one seam.
//!
//! A [`Task`] bundles what the generic algorithms must not know:
//! - the environment ([`Task::make_env`]) and the closed-form reward and
//!   costs of a predicted transition ([`Task::signals`], for model-based
//!   methods);
//! - NLBAC's task side ([`Task::nlbac_parts`]): the constraints of each
//!   controller (the primary keeps all of them, the backup those of kind
//!   `Safety`), the backup switching rule, the map between observations and
//!   the NODE's state, the NODE's field structure and the bootstrap-mask
//!   convention of the task's reference;
//! - SAC-RCBF's nominal model and robust barriers ([`Task::robust_cbf`]);
//! - each algorithm's per-task defaults ([`Task::algo_defaults`]): a JSON
//!   object laid over the algorithm's own defaults before the user's config
//!   (the flags the reference uses for that task).
//!
//! Task parameters (constraint constants, switching thresholds) live in the
//! `task` section of NLBAC's config, so they are resolved, written to
//! `config.json` and stored in every checkpoint like any other setting; a
//! task reads and validates its own section.
//!
//! The [registry](register) maps CLI names to tasks. It starts with the
//! built-in tasks: [`car_following`] (the paper's Fig. 1 task, with NLBAC and
//! every baseline), [`unicycle`] and [`pvtol`] (the authors' other two tasks,
//! exact environments with NLBAC's task side and README defaults; PVTOL's
//! NODE predicts the vehicle and [`StateMap::complete`] adds the pilot's
//! known law; [`gym_seeding`] reproduces their warm-up actions); user code adds its own with
//! [`register`] and then uses every entry point (`train`, `eval`, `act`,
//! `replay`, [`crate::cli::main`]) with the new name, without editing the
//! library. See `experiments/custom_task.rs` for a task written that way.

pub mod car_following;
pub mod gym_seeding;
pub mod planar;
pub mod pvtol;
pub mod unicycle;

use std::sync::{Arc, LazyLock, RwLock};

use candle_core::Tensor;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use crate::algo::nlbac::switch::BackupSwitch;
use crate::algo::nlbac::HAND_WRITTEN;
use crate::constraint::{Constraint, LearnedBarrier};
use crate::env::{Env, EnvSpec, Step, TransitionSignals};
use crate::error::{NlbacError, Result};
use crate::rcbf::RobustCbfModel;

/// One system the library can learn on. Object safe: tasks are shared as
/// `Arc<dyn Task>`.
pub trait Task: Send + Sync {
    /// The CLI name (`--env`), e.g. `"car-following"`.
    fn name(&self) -> &str;

    /// A fresh environment of this task.
    fn make_env(&self) -> Result<Box<dyn Env>>;

    /// Closed-form reward and costs of a (possibly predicted) transition;
    /// model-based methods (MBPPO-Lag) need it. The default says the task
    /// has none.
    fn signals(&self) -> Result<Box<dyn TransitionSignals>> {
        Err(NlbacError::InvalidArgument(format!("task `{}` defines no closed-form reward and cost of a transition", self.name())))
    }

    /// Per-task defaults of algorithm `algo` (a JSON object laid over the
    /// algorithm's defaults, below the user's config). NLBAC's should hold the
    /// task's `task` section. The default is no change.
    fn algo_defaults(&self, _algo: &str) -> Value {
        json!({})
    }

    /// NLBAC's task side, built from the resolved `task` section of its
    /// config (`params`), for the task's environment `spec`: its default
    /// constraint set, `"hand_written"`. Errors name a bad or unknown
    /// parameter. The default says the task has none.
    fn nlbac_parts(&self, _params: &Value, _spec: &EnvSpec) -> Result<NlbacTaskParts> {
        Err(NlbacError::InvalidArgument(format!("task `{}` defines no NLBAC constraints", self.name())))
    }

    /// NLBAC's task side with the constraint set named `set` (the config's
    /// `constraints`). The default knows only `"hand_written"`, which is
    /// [`Task::nlbac_parts`]; a task with other sets (Unicycle's and PVTOL's
    /// `"learned_barrier"`) overrides this and
    /// [`Task::nlbac_constraint_set_defaults`].
    fn nlbac_constraint_set(&self, set: &str, params: &Value, spec: &EnvSpec) -> Result<NlbacTaskParts> {
        match set {
            HAND_WRITTEN => self.nlbac_parts(params, spec),
            other => Err(unknown_constraint_set(self.name(), other, &[HAND_WRITTEN])),
        }
    }

    /// The settings that come with constraint set `set`: a JSON object laid
    /// over [`Task::algo_defaults`] of NLBAC and under the user's config (the
    /// learned-barrier variant turns the backup off and sets its own
    /// `gamma_b`). The default: nothing for `"hand_written"`, an error for
    /// any other set.
    fn nlbac_constraint_set_defaults(&self, set: &str) -> Result<Value> {
        match set {
            HAND_WRITTEN => Ok(json!({})),
            other => Err(unknown_constraint_set(self.name(), other, &[HAND_WRITTEN])),
        }
    }

    /// SAC-RCBF's nominal model and robust barriers, from the `qp` section of
    /// its safety-layer config. The default says the task has none.
    fn robust_cbf(&self, _params: &Value) -> Result<Arc<dyn RobustCbfModel>> {
        Err(NlbacError::InvalidArgument(format!("task `{}` defines no robust CBFs (SAC-RCBF's nominal model and barriers)", self.name())))
    }
}

/// The name of the learned-barrier constraint set of Unicycle and PVTOL
/// (the authors' `neural_barrier_certificate` variant).
pub const LEARNED_BARRIER: &str = "learned_barrier";

/// NLBAC's task parameters of a task that offers both the `hand_written`
/// and the `learned_barrier` constraint sets (Unicycle, PVTOL). Such a
/// task's [`Task::nlbac_parts`], [`Task::nlbac_constraint_set`] and
/// [`Task::nlbac_constraint_set_defaults`] are [`barrier_set_parts`] and
/// [`barrier_set_defaults`] over it.
pub trait BarrierSetParams: Sized + DeserializeOwned {
    /// The task's name, as errors about its `task` section give it.
    const TASK: &'static str;
    /// Reject values that cannot work, naming the field.
    fn validate(&self) -> Result<()>;
    /// The `hand_written` set's constraints: the task's CBFs, then its CLF.
    fn constraints(&self) -> Vec<Box<dyn Constraint>>;
    /// The CLF, which both sets keep.
    fn clf(&self) -> Box<dyn Constraint>;
    /// The `learned_barrier` set's barrier: its gain `gamma_b` and its
    /// network sizes (the defaults where the config names none).
    fn learned_barrier(&self) -> LearnedBarrier;
    /// A set's parts around its constraints: the task's switching rule,
    /// state map and masks, the same for both sets.
    fn parts_with(&self, constraints: Vec<Box<dyn Constraint>>) -> NlbacTaskParts;
    /// The settings that come with the `learned_barrier` set (laid over the
    /// task's NLBAC defaults).
    fn learned_barrier_defaults() -> Value;

    /// The parameters of a resolved `task` section, validated.
    fn parse(params: &Value) -> Result<Self> {
        let p: Self = serde_json::from_value(params.clone()).map_err(|e| NlbacError::json(format!("nlbac config `task` ({})", Self::TASK), e))?;
        p.validate()?;
        Ok(p)
    }

    /// The `hand_written` set's parts: the constraints, the rule, the state map, the masks.
    fn parts(&self) -> NlbacTaskParts {
        self.parts_with(self.constraints())
    }

    /// The `learned_barrier` set's parts: the learned barrier and the CLF,
    /// with the same rule, state map and masks.
    fn learned_barrier_parts(&self) -> NlbacTaskParts {
        self.parts_with(vec![Box::new(self.learned_barrier()), self.clf()])
    }
}

/// The parts of constraint set `set` of task `task`, whose parameters are `P`.
pub fn barrier_set_parts<P: BarrierSetParams>(task: &str, set: &str, params: &Value) -> Result<NlbacTaskParts> {
    match set {
        HAND_WRITTEN => Ok(P::parse(params)?.parts()),
        LEARNED_BARRIER => Ok(P::parse(params)?.learned_barrier_parts()),
        other => Err(unknown_constraint_set(task, other, &[HAND_WRITTEN, LEARNED_BARRIER])),
    }
}

/// The settings of constraint set `set` of task `task`, whose parameters are `P`.
pub fn barrier_set_defaults<P: BarrierSetParams>(task: &str, set: &str) -> Result<Value> {
    match set {
        HAND_WRITTEN => Ok(json!({})),
        LEARNED_BARRIER => Ok(P::learned_barrier_defaults()),
        other => Err(unknown_constraint_set(task, other, &[HAND_WRITTEN, LEARNED_BARRIER])),
    }
}

/// The error for a constraint set `set` that task `task` does not offer;
/// `known` lists those it does.
pub fn unknown_constraint_set(task: &str, set: &str, known: &[&str]) -> NlbacError {
    NlbacError::Config(format!("constraints: task `{task}` has no constraint set {set:?}; it has {}", known.join(", ")))
}

/// What a task's baseline defaults are sized by: its episode length and
/// episode budget, its action dimension and its cost limit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BaselineBudget {
    /// Steps of a full-length episode (the time limit).
    pub episode_steps: usize,
    /// Training episodes of the task's runs (the authors' README count).
    pub episodes: usize,
    /// Action dimension.
    pub act_dim: usize,
    /// Limit of the constrained methods on the episode's summed `safety_cost`.
    pub cost_limit: f64,
}

/// The baselines' per-task defaults, for a task other than car following
/// (whose defaults are the methods' own): the Lagrangian methods with the
/// constraint `J_c <= cost_limit` on the episode's summed `safety_cost`, and
/// LAC; `{}` for every other algorithm. The sizes follow car following's
/// defaults, counted in full-length episodes so that every epoch ends at an
/// episode boundary:
///
/// - PPO-Lag, TRPO-Lag, CPO: `core.epoch_steps = 4 episode_steps` (car
///   following's 1200 = 4 x 300, and safety-starter-agents' 4000-step epoch
///   of 1000-step episodes; with episodes that end at a goal, an epoch holds
///   more, shorter ones);
/// - MBPPO-Lag: `real_steps_per_epoch = 10 episode_steps` (car following's
///   3000), `horizon = episode_steps` (imagined paths as long as a real
///   episode; they end at the task's terminal states as real ones do, and
///   are cut where they leave the real data's state box widened by 10 % of
///   its range, `domain_margin = 0.1`), `model.scale_targets = true` (the
///   state deltas of these tasks differ in scale by orders of magnitude),
///   `agent.core.epoch_steps = 20 horizon` (20 imagined episodes per update,
///   car following's 6000), and `time_input = none`: the model sees no clock,
///   which is exact for time-invariant dynamics with a fixed reset state
///   (Unicycle, PVTOL);
/// - LAC: `target_entropy = -act_dim` (the original's rule) and
///   `max_global_steps = episodes x episode_steps`, the steps over which its
///   learning rates decay to 0 (the original sets it per env; car following's
///   60 000 is its 200 x 300-step budget).
pub fn baseline_defaults(algo: &str, budget: BaselineBudget) -> Value {
    use crate::algo::lac::LAC;
    use crate::algo::mbppo_lag::MBPPO_LAG;
    use crate::algo::on_policy::{CPO, PPO_LAG, TRPO_LAG};
    let BaselineBudget { episode_steps, episodes, act_dim, cost_limit } = budget;
    let core = |epoch_steps: usize| json!({ "epoch_steps": epoch_steps, "cost_limit": cost_limit });
    match algo {
        PPO_LAG | TRPO_LAG | CPO => json!({ "core": core(4 * episode_steps) }),
        MBPPO_LAG => json!({
            "real_steps_per_epoch": 10 * episode_steps,
            "horizon": episode_steps,
            "domain_margin": 0.1,
            "model": { "scale_targets": true },
            "time_input": "none",
            "agent": { "core": core(20 * episode_steps) },
        }),
        LAC => json!({ "target_entropy": -(act_dim as f64), "max_global_steps": episodes * episode_steps }),
        _ => json!({}),
    }
}

/// The `safety.qp` section `params` of SAC-RCBF's config on task `task`,
/// parsed as the task's QP constants `T` (unknown fields are errors).
pub fn robust_cbf_params<T: serde::de::DeserializeOwned>(task: &str, params: &Value) -> Result<T> {
    serde_json::from_value(params.clone()).map_err(|e| NlbacError::json(format!("sac-rcbf config `safety.qp` ({task})"), e))
}

/// What NLBAC takes from a task.
pub struct NlbacTaskParts {
    /// Every constraint, in order; the primary keeps all, the backup those of
    /// kind [`crate::constraint::ConstraintKind::Safety`].
    pub constraints: Vec<Box<dyn Constraint>>,
    /// When the backup takes over ([`crate::algo::nlbac::NeverSwitch`] for a
    /// task without a backup).
    pub switch: Box<dyn BackupSwitch>,
    /// Observations to and from the NODE's state.
    pub state_map: Box<dyn StateMap>,
    /// The bootstrap mask the task's memories store.
    pub masks: MaskConvention,
}

/// The map between the observations the networks see and the state the
/// constraints read, on f32 tensors `(B, obs_dim)` and `(B, state_dim)`, and
/// the split of that state into the part the NODE predicts and a known
/// remainder. Both directions must be differentiable where the policy
/// gradient passes (the constraints see `obs -> state`; the rollout feeds
/// `state -> obs` to the policy).
///
/// By default the NODE predicts the whole state. A task with a known
/// sub-model (PVTOL's pilot) overrides [`StateMap::node_dim`],
/// [`StateMap::node_state`] and [`StateMap::complete`]: the NODE is trained
/// on and predicts `node_state(x)` only, and each predicted step is
/// completed to a full state by the known law.
pub trait StateMap: Send + Sync {
    /// Width of the state the constraints read.
    fn state_dim(&self) -> usize;
    /// `(B, obs_dim) -> (B, state_dim)`.
    fn obs_to_state(&self, obs: &Tensor) -> Result<Tensor>;
    /// `(B, state_dim) -> (B, obs_dim)`.
    fn state_to_obs(&self, state: &Tensor) -> Result<Tensor>;
    /// Width of the NODE's state (default: the whole state).
    fn node_dim(&self) -> usize {
        self.state_dim()
    }
    /// The NODE's part of states `(B, state_dim) -> (B, node_dim)` (default: all of it).
    fn node_state(&self, state: &Tensor) -> Result<Tensor> {
        Ok(state.clone())
    }
    /// The full next state from the current full `state` `(B, state_dim)`
    /// and the NODE's prediction of its part `node_next` `(B, node_dim)`,
    /// differentiable in both (default: `node_next`).
    fn complete(&self, _state: &Tensor, node_next: &Tensor) -> Result<Tensor> {
        Ok(node_next.clone())
    }
}

/// `state = obs * scale` element-wise (f32 multiply) and `obs = state /
/// scale` (f32 division), the reference's float32 arithmetic.
pub struct ScaleMap {
    scale: Tensor,
}

impl ScaleMap {
    /// A map with per-entry `scale` (length = observation width = state width).
    pub fn new(scale: &[f64]) -> Result<Self> {
        if scale.is_empty() || scale.iter().any(|s| !(s.is_finite() && *s != 0.0)) {
            return Err(NlbacError::InvalidArgument(format!("ScaleMap: every scale must be finite and non-zero, got {scale:?}")));
        }
        let s: Vec<f32> = scale.iter().map(|&s| s as f32).collect();
        Ok(Self { scale: Tensor::from_vec(s, (1, scale.len()), &candle_core::Device::Cpu)? })
    }

    /// The scale of an environment whose `obs_to_state` is linear and
    /// diagonal: its image of the all-ones observation.
    pub fn of_env(env: &dyn Env) -> Result<Self> {
        Self::new(&env.obs_to_state(&vec![1.0; env.spec().obs_dim]))
    }

    fn on(&self, x: &Tensor) -> Result<Tensor> {
        Ok(self.scale.to_device(x.device())?)
    }
}

impl StateMap for ScaleMap {
    fn state_dim(&self) -> usize {
        self.scale.dims()[1]
    }

    fn obs_to_state(&self, obs: &Tensor) -> Result<Tensor> {
        Ok(obs.broadcast_mul(&self.on(obs)?)?)
    }

    fn state_to_obs(&self, state: &Tensor) -> Result<Tensor> {
        Ok(state.broadcast_div(&self.on(state)?)?)
    }
}

/// Which bootstrap mask a memory stores with a transition.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MaskConvention {
    /// 0 at a true terminal state (`Step::terminated`), 1 otherwise: a
    /// time-limit truncation bootstraps.
    #[default]
    Terminal,
    /// The convention of the authors' Unicycle and PVTOL code: `1 if step ==
    /// max_steps else not done`, with `done` = terminal or time limit.
    Reference,
}

impl MaskConvention {
    /// The mask of `step`, the `steps`-th step of its episode (1-based) in an
    /// episode of at most `max_steps` steps.
    pub fn mask(self, step: &Step, steps: usize, max_steps: usize) -> f32 {
        match self {
            MaskConvention::Terminal => (!step.terminated) as u8 as f32,
            MaskConvention::Reference => {
                if steps == max_steps {
                    1.0
                } else {
                    (!(step.terminated || step.done)) as u8 as f32
                }
            }
        }
    }
}

static REGISTRY: LazyLock<RwLock<Vec<Arc<dyn Task>>>> = LazyLock::new(|| {
    RwLock::new(vec![Arc::new(car_following::CarFollowingTask) as Arc<dyn Task>, Arc::new(unicycle::UnicycleTask), Arc::new(pvtol::PvtolTask)])
});

/// Add `task` to the registry (process-wide). Errors when its name is taken.
pub fn register(task: Arc<dyn Task>) -> Result<()> {
    let mut tasks = REGISTRY.write().map_err(|_| NlbacError::InvalidArgument("the task registry is poisoned".into()))?;
    if tasks.iter().any(|t| t.name() == task.name()) {
        return Err(NlbacError::InvalidArgument(format!("a task named `{}` is already registered", task.name())));
    }
    tasks.push(task);
    Ok(())
}

/// The task named `name`; the error lists the registered names.
pub fn lookup(name: &str) -> Result<Arc<dyn Task>> {
    let tasks = REGISTRY.read().map_err(|_| NlbacError::InvalidArgument("the task registry is poisoned".into()))?;
    tasks.iter().find(|t| t.name() == name).cloned().ok_or_else(|| {
        let names: Vec<&str> = tasks.iter().map(|t| t.name()).collect();
        NlbacError::InvalidArgument(format!("unknown environment {name:?}; known environments: {}", names.join(", ")))
    })
}

/// The registered task names, in registration order.
pub fn names() -> Vec<String> {
    REGISTRY.read().map(|t| t.iter().map(|t| t.name().to_string()).collect()).unwrap_or_default()
}
