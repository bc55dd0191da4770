//! The NLBAC training loop (Algorithm 2 with the reference's main loop),
//! checkpoints and exact resumption.
//!
//! At each environment step, *before* choosing the action, the agent does
//! `updates_per_step` updates once the primary memory holds more than
//! `batch_size` transitions. The first `start_steps` actions are uniform in
//! the action box (also while the backup acts; from the run's generator, or
//! gym's seeded sampler with `warmup_actions: "gym"`); afterwards the acting
//! controller samples stochastically. The primary memory stores a transition
//! only while the primary acts; the NODE memory stores every transition.
//! Bootstrap masks follow the task's [`MaskConvention`] (by default 0 at a
//! true terminal, 1 at a time-limit truncation). Constraints, the switching
//! rule, the observation/state map and the masks come from the task
//! ([`crate::task::Task::nlbac_parts`]); the checkpoint records the switching
//! rule's description.
//!
//! Randomness: one [`SeedRng`] per run, seeded by the run seed, draws the
//! initial weights, env resets, warm-up actions, acting noise, batch indices
//! and update noise, in that program order. A checkpoint stores its exact
//! state (seed, stream, word position), both memories go to side files, and
//! checkpoints are taken at episode boundaries, so a resumed run continues
//! bit for bit where the interrupted one stopped.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::Tensor;
use rand::Rng;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::agent::{AgentSpec, NlbacAgent, UpdateInputs, UpdateNoise, UpdateRecord};
use super::config::{NlbacConfig, NodeTime, WarmupActions};
use super::persist::AgentState;
use super::switch::{Acting, BackupSwitch};
use super::trace::{LoopPosition, LoopTrace, StepEvent};
use crate::algo::episode::{run_env_episode, EpisodeSteps};
use crate::algo::progress::{expect_saved_config, run_state, set_run_state, RunProgress};
use crate::algo::EpisodeRecord;
use crate::buffer::{ReplayMemory, Transition, TransitionDims};
use crate::checkpoint::{self, CheckpointMeta};
use crate::env::Env;
use crate::error::{NlbacError, Result};
use crate::rng::{standard_normal_f32, SeedRng};
use crate::task::{MaskConvention, NlbacTaskParts};

/// The algorithm name written into checkpoints.
pub const ALGO: &str = "nlbac";

/// The `state` metadata of an NLBAC checkpoint (the keys every NLBAC
/// checkpoint has had), beside the run's progress ([`crate::algo::progress`]).
#[derive(Serialize, Deserialize)]
struct RunState {
    /// The agent's scalars (multipliers, counters, ...), which
    /// [`NlbacAgent::import_all`] restores.
    agent: AgentState,
    /// The switching rule's description ([`BackupSwitch::describe`]);
    /// absent in checkpoints from before it was recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    switch: Option<Value>,
}

/// File names inside a run directory.
pub const CHECKPOINT_FILE: &str = "checkpoint.safetensors";
/// Side file of the primary replay memory.
pub const MEMORY_FILE: &str = "memory.safetensors";
/// Side file of the NODE memory.
pub const NODE_MEMORY_FILE: &str = "node_memory.safetensors";

/// The loss columns of `progress.csv`, in order: each the episode's mean over
/// the updates that computed it (NaN when none did), as [`update_losses`]
/// gives them.
const LOSS_COLUMNS: [&str; 9] = [
    "loss_qf1",
    "loss_qf2",
    "loss_lyapunov",
    "loss_policy_sac",
    "loss_policy_constraint",
    "loss_backup_sac",
    "loss_backup_constraint",
    "loss_alpha",
    "loss_node",
];

/// One update's losses in [`LOSS_COLUMNS`] order; `None` for a part the
/// update did not run (the backup's between its updates, the NODE's between
/// NODE steps). An inactive constraint part counts as 0.
fn update_losses(rec: &UpdateRecord) -> [Option<f64>; 9] {
    let backup = |v: f64| rec.backup_updated.then_some(v);
    [
        Some(rec.qf1_loss as f64),
        Some(rec.qf2_loss as f64),
        Some(rec.lyapunov_loss as f64),
        Some(rec.primary.sac_loss as f64),
        Some(rec.primary.constraint_loss.unwrap_or(0.0) as f64),
        backup(rec.backup.sac_loss as f64),
        backup(rec.backup.constraint_loss.unwrap_or(0.0) as f64),
        Some(rec.primary.alpha_loss as f64),
        rec.node_mse.map(f64::from),
    ]
}

/// Running means of named update metrics over one episode.
#[derive(Default)]
struct Means(BTreeMap<String, (f64, u64)>);

impl Means {
    fn add(&mut self, name: &str, value: f64) {
        let e = self.0.entry(name.to_string()).or_insert((0.0, 0));
        e.0 += value;
        e.1 += 1;
    }

    fn get(&self, name: &str) -> f64 {
        self.0.get(name).map_or(f64::NAN, |(s, n)| s / *n as f64)
    }

    fn record(&mut self, rec: &UpdateRecord, names: &[String], backup_names: &[String], learned_names: &[String]) {
        for (name, value) in LOSS_COLUMNS.iter().zip(update_losses(rec)) {
            if let Some(v) = value {
                self.add(name, v);
            }
        }
        for (n, loss) in learned_names.iter().zip(&rec.learned_losses) {
            self.add(&format!("loss_{n}"), *loss as f64);
        }
        for (n, f) in names.iter().zip(&rec.primary.expectations) {
            self.add(&format!("f_{n}"), *f);
        }
        for (n, f) in backup_names.iter().zip(&rec.backup.expectations) {
            self.add(&format!("backup_f_{n}"), *f);
        }
    }
}

/// A training run: agent, environment, memories and the run's RNG.
pub struct NlbacTrainer {
    /// The agent.
    pub agent: NlbacAgent,
    env: Box<dyn Env>,
    env_name: String,
    switch: Box<dyn BackupSwitch>,
    masks: MaskConvention,
    /// gym's seeded sampler when `warmup_actions` is `gym`.
    gym_warmup: Option<crate::task::gym_seeding::GymActionSampler>,
    memory: ReplayMemory,
    node_memory: ReplayMemory,
    progress: RunProgress,
    seed: u64,
    /// The loop-level trace, when one is set ([`NlbacTrainer::set_loop_trace`]).
    trace: Option<LoopTrace>,
    /// The step within the current episode (for the trace's positions).
    episode_step: usize,
}

/// The agent's view of an environment: dims, bounds and the control interval.
pub fn agent_spec(env: &dyn Env) -> Result<AgentSpec> {
    let s = env.spec();
    if s.action_low.len() != s.act_dim || s.action_high.len() != s.act_dim {
        return Err(NlbacError::shape(format!("env `{}` action bounds", s.name), s.act_dim, s.action_low.len().min(s.action_high.len())));
    }
    Ok(AgentSpec {
        obs_dim: s.obs_dim,
        act_dim: s.act_dim,
        action_low: s.action_low.clone(),
        action_high: s.action_high.clone(),
        dt: s.dt,
        lyapunov_dim: s.lyapunov_dim,
    })
}

/// The environment of the registered task `env_name` and NLBAC's task side
/// built from the config's `task` section.
pub fn task_setup(env_name: &str, cfg: &NlbacConfig) -> Result<(Box<dyn Env>, NlbacTaskParts)> {
    let task = crate::task::lookup(env_name)?;
    let env = task.make_env()?;
    let parts = task.nlbac_constraint_set(&cfg.constraints, &cfg.task, env.spec())?;
    Ok((env, parts))
}

/// A fresh agent for `env` with the task's `parts` (its constraints and
/// state map), drawn from `rng`.
pub fn build_agent(cfg: NlbacConfig, env: &dyn Env, parts: NlbacTaskParts, rng: &mut SeedRng) -> Result<(NlbacAgent, Box<dyn BackupSwitch>, MaskConvention)> {
    let NlbacTaskParts { constraints, switch, state_map, masks } = parts;
    if !cfg.backup_controller && switch.can_hand_over() {
        return Err(NlbacError::Config(format!(
            "backup_controller: false, but the task's switching rule {} can hand over to a backup; turn the rule off (e.g. task.backup.enabled false)",
            switch.describe()
        )));
    }
    let agent = NlbacAgent::new(cfg, agent_spec(env)?, constraints, state_map, rng)?;
    Ok((agent, switch, masks))
}

impl NlbacTrainer {
    /// A fresh run of `env` with the task's `parts`, seeded by `seed`.
    pub fn new(cfg: NlbacConfig, env: Box<dyn Env>, parts: NlbacTaskParts, seed: u64) -> Result<Self> {
        let mut progress = RunProgress::new(seed);
        let capacity = cfg.replay_capacity;
        let gym_warmup = match cfg.warmup_actions {
            WarmupActions::Uniform => None,
            WarmupActions::Gym => Some(crate::task::gym_seeding::GymActionSampler::for_spec(seed, env.spec())?),
        };
        let (agent, switch, masks) = build_agent(cfg, env.as_ref(), parts, &mut progress.rng)?;
        let spec = agent.spec();
        let dims = TransitionDims { obs: spec.obs_dim, act: spec.act_dim, lyapunov: spec.lyapunov_dim };
        Ok(Self {
            agent,
            env_name: env.spec().name.to_string(),
            env,
            switch,
            masks,
            gym_warmup,
            memory: ReplayMemory::new(dims, capacity),
            node_memory: ReplayMemory::new(dims, capacity),
            progress,
            seed,
            trace: None,
            episode_step: 0,
        })
    }

    /// A fresh run on the registered task `env_name`, its parts built from
    /// the config's `task` section.
    pub fn with_defaults(cfg: NlbacConfig, env_name: &str, seed: u64) -> Result<Self> {
        let (env, parts) = task_setup(env_name, &cfg)?;
        Self::new(cfg, env, parts, seed)
    }

    /// Replace the backup switching rule (the checkpoint records the new one).
    pub fn set_switch(&mut self, switch: Box<dyn BackupSwitch>) {
        self.switch = switch;
    }

    /// The backup switching rule.
    pub fn switch(&self) -> &dyn BackupSwitch {
        self.switch.as_ref()
    }

    /// Trace every random draw and every step and update from now on
    /// ([`super::trace`]).
    pub fn set_loop_trace(&mut self, trace: LoopTrace) {
        self.trace = Some(trace);
    }

    /// Where the loop is, for the trace.
    fn position(&self) -> LoopPosition {
        LoopPosition { episode: self.progress.episode, step: self.episode_step, update: self.agent.updates }
    }

    /// Record a draw in the trace, if one is set.
    fn trace_draw(&mut self, role: &str, shape: &[usize], values: impl IntoIterator<Item = f64>) -> Result<()> {
        let at = self.position();
        match self.trace.as_mut() {
            Some(t) => t.draw(role, at, shape, values),
            None => Ok(()),
        }
    }

    /// The run seed.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Completed episodes, environment steps so far and the run's random stream.
    pub fn progress(&self) -> &RunProgress {
        &self.progress
    }

    /// Seconds of training so far, including earlier sessions of a resumed run.
    pub fn wall_seconds(&self) -> f64 {
        self.progress.wall_seconds()
    }

    fn do_update(&mut self) -> Result<UpdateRecord> {
        let cfg = self.agent.config();
        let (batch_size, node_cap, horizon) = (cfg.batch_size, cfg.node_batch_cap, cfg.node_horizon);
        let idx = self.memory.sample_indices(&mut self.progress.rng, batch_size)?;
        self.trace_draw("replay_indices", &[idx.len()], idx.iter().map(|&i| i as f64))?;
        let batch = self.memory.gather(&idx)?;
        let node_batch = if !self.agent.node_step_due() {
            None
        } else if horizon == 1 {
            let n = self.node_memory.len().min(node_cap);
            let idx = self.node_memory.sample_indices(&mut self.progress.rng, n)?;
            self.trace_draw("node_indices", &[idx.len()], idx.iter().map(|&i| i as f64))?;
            Some(vec![self.node_memory.gather_dynamics(&idx)?])
        } else {
            let starts = self.node_memory.window_starts(horizon);
            if starts.is_empty() {
                return Err(NlbacError::InvalidArgument(format!("node_horizon {horizon}: the NODE memory holds no run of {horizon} consecutive steps")));
            }
            let n = starts.len().min(node_cap);
            let picks = rand::seq::index::sample(&mut self.progress.rng, starts.len(), n).into_vec();
            let first: Vec<usize> = picks.iter().map(|&p| starts[p]).collect();
            Some(self.node_memory.gather_windows(&first, horizon)?)
        };
        let act_dim = self.agent.spec().act_dim;
        let noise = UpdateNoise::draw(&mut self.progress.rng, batch_size, act_dim, self.agent.rollout_draws())?;
        if self.trace.is_some() {
            let tensors = [&noise.target, &noise.primary, &noise.backup].into_iter().chain(&noise.primary_rollout).chain(&noise.backup_rollout);
            for t in tensors {
                let values = t.flatten_all()?.to_vec1::<f32>()?;
                self.trace_draw("update_noise", t.dims(), values.into_iter().map(f64::from))?;
            }
        }
        let at = self.position();
        let record = self.agent.update(&UpdateInputs { batch: &batch, node_batch: node_batch.as_deref(), noise: &noise })?;
        if let Some(t) = self.trace.as_mut() {
            t.update(at, &record)?;
        }
        Ok(record)
    }

    fn choose_action(&mut self, obs: &[f64], acting: Acting) -> Result<Vec<f32>> {
        let spec = self.agent.spec().clone();
        if self.progress.total_steps < self.agent.config().start_steps {
            let action = match self.gym_warmup.as_mut() {
                Some(gym) => gym.sample(),
                None => (0..spec.act_dim).map(|j| self.progress.rng.random_range(spec.action_low[j]..spec.action_high[j]) as f32).collect(),
            };
            self.trace_draw("warmup_action", &[spec.act_dim], action.iter().map(|&v| f64::from(v)))?;
            return Ok(action);
        }
        let obs32: Vec<f32> = obs.iter().map(|&v| v as f32).collect();
        let obs_t = Tensor::from_vec(obs32, (1, spec.obs_dim), &crate::device::current())?;
        let eps_values = standard_normal_f32(&mut self.progress.rng, spec.act_dim);
        self.trace_draw("acting_noise", &[1, spec.act_dim], eps_values.iter().map(|&v| f64::from(v)))?;
        let eps = Tensor::from_vec(eps_values, (1, spec.act_dim), &crate::device::current())?;
        let policy = match acting {
            Acting::Primary => &self.agent.primary.actor.policy,
            Acting::Backup => &self.agent.backup.actor.policy,
        };
        Ok(policy.sample(&obs_t, &eps)?.action.flatten_all()?.to_vec1::<f32>()?)
    }

    /// Run one training episode; `on_step(step_in_episode, updates_so_far)` is
    /// called after every environment step (for progress display).
    pub fn run_episode(&mut self, on_step: &mut dyn FnMut(usize, u64)) -> Result<EpisodeRecord> {
        self.run_episode_observed(on_step, &mut |_| {})
    }

    /// [`NlbacTrainer::run_episode`], also handing every environment step to
    /// `observe` (for user metrics, e.g. a custom constraint's exceedances).
    pub fn run_episode_observed(&mut self, on_step: &mut dyn FnMut(usize, u64), observe: &mut dyn FnMut(&crate::env::Step)) -> Result<EpisodeRecord> {
        let names: Vec<String> = self.agent.constraints().iter().map(|c| c.name().to_string()).collect();
        let backup_names: Vec<String> = self.agent.backup.constraint_ids.iter().map(|&i| names[i].clone()).collect();
        let learned_names = self.agent.learned_constraint_names();
        self.switch.reset(Some(self.progress.episode));
        self.agent.set_episode(self.progress.episode);
        let obs = self.env.reset(&mut self.progress.rng)?;
        self.episode_step = 0;
        let reset_state = self.env.state().to_vec();
        self.trace_draw("reset_state", &[reset_state.len()], reset_state)?;
        let updates_before = self.agent.updates;
        let episode_start = Instant::now();
        let episode = self.progress.episode;
        let mut steps = NlbacEpisode {
            run: self,
            names: &names,
            backup_names: &backup_names,
            learned_names: &learned_names,
            means: Means::default(),
            acting: Acting::Primary,
            action: Vec::new(),
            observe,
        };
        let (totals, _) = run_env_episode(&mut steps, obs, episode, on_step)?;
        let means = steps.means;
        if let Some(t) = self.trace.as_mut() {
            t.flush()?;
        }
        let episode = self.progress.episode;
        self.progress.episode += 1;
        let updates = self.agent.updates - updates_before;
        let mut row = totals.leading_row(episode, self.progress.total_steps, self.agent.updates, self.switch.backup_steps());
        row.push("alpha", self.agent.primary.actor.alpha).push("backup_alpha", self.agent.backup.actor.alpha).push("penalty", self.agent.penalty.0);
        if self.agent.config().backup_own_penalty {
            row.push("backup_penalty", self.agent.backup_penalty.0);
        }
        for (n, v) in names.iter().zip(self.agent.primary.lagrangian.values()) {
            row.push(format!("lambda_{n}"), v);
        }
        for (n, v) in backup_names.iter().zip(self.agent.backup.lagrangian.values()) {
            row.push(format!("backup_lambda_{n}"), v);
        }
        for col in LOSS_COLUMNS {
            row.push(col, means.get(col));
        }
        for n in &learned_names {
            row.push(format!("loss_{n}"), means.get(&format!("loss_{n}")));
        }
        for n in &names {
            row.push(format!("f_{n}"), means.get(&format!("f_{n}")));
        }
        for n in &backup_names {
            row.push(format!("backup_f_{n}"), means.get(&format!("backup_f_{n}")));
        }
        let secs = episode_start.elapsed().as_secs_f64();
        row.push("updates_per_second", format!("{:.1}", updates as f64 / secs.max(1e-9)));
        row.push("wall_seconds", format!("{:.3}", self.wall_seconds()));
        Ok(EpisodeRecord { row, reward: totals.reward, violations: totals.violations })
    }

    fn meta(&self) -> Result<CheckpointMeta> {
        CheckpointMeta::for_run(ALGO, &self.env_name, self.seed, self.progress.episode, self.progress.total_steps, self.agent.config())
    }

    /// Write the checkpoint and both memory side files into `dir` (each atomically).
    /// Memories go first, so a checkpoint on disk always has its memories.
    pub fn save(&self, dir: &Path) -> Result<()> {
        let mut meta = self.meta()?;
        self.memory.save(&dir.join(MEMORY_FILE), &meta)?;
        self.node_memory.save(&dir.join(NODE_MEMORY_FILE), &meta)?;
        set_run_state(&mut meta, &self.progress, &RunState { agent: self.agent.scalar_state(), switch: Some(self.switch.describe()) })?;
        checkpoint::save(&dir.join(CHECKPOINT_FILE), &meta, &self.agent.export_tensors()?)
    }

    /// Continue the run saved in `dir` with the task's `parts`; `cfg` must
    /// equal the saved config, and the switching rule the saved one.
    pub fn resume(cfg: NlbacConfig, env: Box<dyn Env>, parts: NlbacTaskParts, dir: &Path) -> Result<Self> {
        let path: PathBuf = dir.join(CHECKPOINT_FILE);
        let ck = checkpoint::load(&path)?;
        ck.expect_kind(ALGO, env.spec().name)?;
        let saved = NlbacConfig::from_value(&ck.meta.config, &format!("{}: its config", path.display()))?;
        expect_saved_config(&path, &saved, &cfg)?;
        check_switch(&ck, parts.switch.as_ref())?;
        let (progress, state): (_, RunState) = run_state(&ck)?;
        let mut run = Self::new(cfg, env, parts, ck.meta.seed)?;
        run.agent.import_all(&ck, &state.agent)?;
        run.progress = RunProgress::resumed(progress);
        if let Some(gym) = run.gym_warmup.as_mut() {
            // The sampler is a function of the seed alone: replay the draws taken.
            for _ in 0..run.progress.total_steps.min(run.agent.config().start_steps) {
                gym.sample();
            }
        }
        let dims = TransitionDims { obs: run.agent.spec().obs_dim, act: run.agent.spec().act_dim, lyapunov: run.agent.spec().lyapunov_dim };
        let capacity = run.agent.config().replay_capacity;
        for file in [MEMORY_FILE, NODE_MEMORY_FILE] {
            checkpoint::check_side_file(&dir.join(file), &ck.meta)?;
        }
        run.memory = ReplayMemory::load(&dir.join(MEMORY_FILE), dims, capacity)?;
        run.node_memory = ReplayMemory::load(&dir.join(NODE_MEMORY_FILE), dims, capacity)?;
        Ok(run)
    }
}

/// Check that `switch` is the rule the checkpoint `ck` was trained with
/// (checkpoints from before the record was kept pass; a run state that does
/// not parse is an error).
pub fn check_switch(ck: &checkpoint::Checkpoint, switch: &dyn BackupSwitch) -> Result<()> {
    match ck.state::<RunState>()?.switch {
        Some(saved) if saved != switch.describe() => Err(NlbacError::checkpoint(
            &ck.path,
            format!("was trained with the switching rule {saved}, not {}; build the controller with that rule", switch.describe()),
        )),
        _ => Ok(()),
    }
}

/// One NLBAC training episode's side of the shared loop
/// ([`run_env_episode`]): `updates_per_step` updates once the primary memory
/// holds more than a batch, the acting controller's action, both memories
/// and the switching rule.
struct NlbacEpisode<'a> {
    run: &'a mut NlbacTrainer,
    names: &'a [String],
    backup_names: &'a [String],
    learned_names: &'a [String],
    means: Means,
    /// Who chose the current step's action, and that action (f32, as stored).
    acting: Acting,
    action: Vec<f32>,
    observe: &'a mut dyn FnMut(&crate::env::Step),
}

impl EpisodeSteps for NlbacEpisode<'_> {
    fn env(&mut self) -> &mut dyn Env {
        self.run.env.as_mut()
    }

    fn before_action(&mut self, _k: usize) -> Result<()> {
        if self.run.memory.len() > self.run.agent.config().batch_size {
            for _ in 0..self.run.agent.config().updates_per_step {
                let rec = self.run.do_update()?;
                self.means.record(&rec, self.names, self.backup_names, self.learned_names);
            }
        }
        Ok(())
    }

    fn act(&mut self, obs: &[f64]) -> Result<Vec<f64>> {
        self.acting = self.run.switch.acting();
        self.action = self.run.choose_action(obs, self.acting)?;
        Ok(self.action.iter().map(|&v| v as f64).collect())
    }

    fn after_step(&mut self, k: usize, obs: &[f64], step: &crate::env::Step) -> Result<()> {
        let run = &mut *self.run;
        let (dt, max_steps) = (run.env.spec().dt, run.env.spec().max_steps);
        let mask = run.masks.mask(step, k + 1, max_steps);
        let transition = |k: f64| Transition::from_step(obs, &self.action, step, k, dt, mask);
        let memory_k = (self.acting == Acting::Primary).then_some(k as f64);
        if let Some(k) = memory_k {
            run.memory.push(&transition(k))?;
        }
        let node_k = match run.agent.config().node_time {
            NodeTime::StepStart => k as f64,
            NodeTime::Reference => k as f64 + 1.0,
        };
        run.node_memory.push(&transition(node_k))?;
        let at = run.position();
        if let Some(t) = run.trace.as_mut() {
            let event = StepEvent {
                acting: self.acting,
                action: &self.action,
                obs,
                next_obs: &step.obs,
                reward: step.reward,
                done: step.done,
                mask: f64::from(mask),
                memory_k,
                node_k,
            };
            t.step(at, &event)?;
        }
        run.episode_step = k + 1;
        run.switch.observe(step);
        (self.observe)(step);
        run.progress.total_steps += 1;
        Ok(())
    }

    fn updates(&self) -> u64 {
        self.run.agent.updates
    }
}

crate::algo::impl_training_run!(NlbacTrainer);
