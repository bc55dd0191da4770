//! The off-policy episode loop shared by SAC-RCBF and LAC: one
//! [`OffPolicyRun`] drives any [`OffPolicyAgent`] with one replay memory,
//! checkpoints at episode boundaries and exact resumption.
//!
//! Each environment step, in order: the agent's scheduled updates
//! ([`OffPolicyAgent::updates_before_step`], each drawing its batch from the
//! memory), the action ([`OffPolicyAgent::act`]: what the memory stores and
//! what the env receives, which differ when a safety layer or an action
//! scaling sits between them), the env step, the agent's look at the
//! transition ([`OffPolicyAgent::observe`]), and the store with the agent's
//! bootstrap mask. After the episode, [`OffPolicyAgent::end_episode`] runs
//! (learning-rate schedules, model refits).
//!
//! Randomness: one [`SeedRng`] per run, seeded by the run seed, draws the
//! initial weights, then env resets, actions and update batches/noise in
//! program order. The checkpoint stores its exact state; the replay memory
//! goes to the side file `memory.safetensors`, written first, so a
//! checkpoint on disk always has its memory and a resumed run continues bit
//! for bit.
//!
//! `progress.csv` columns: the shared leading columns (see
//! [`crate::algo::EpisodeRecord`]), the agent's state columns, the episode
//! means of its update metrics (NaN without updates), then
//! `updates_per_second, wall_seconds`.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use candle_core::Tensor;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::algo::episode::{run_env_episode, EpisodeSteps};
use crate::algo::nlbac::train::{CHECKPOINT_FILE, MEMORY_FILE};
use crate::algo::progress::{expect_saved_config, run_state, set_run_state, RunProgress};
use crate::algo::{Controller, EpisodeRecord, TrainingRun};
use crate::buffer::{ReplayMemory, Transition, TransitionDims};
use crate::checkpoint::{self, Checkpoint, CheckpointMeta};
use crate::env::{Env, Step};
use crate::error::{NlbacError, Result};
use crate::rng::{seeded, SeedRng};

/// What the agent sees when it acts.
#[derive(Clone, Copy, Debug)]
pub struct ActContext<'a> {
    /// The observation (scaled state).
    pub obs: &'a [f64],
    /// The unscaled state (SI units).
    pub state: &'a [f64],
    /// The env's time in seconds.
    pub t: f64,
    /// Environment steps before this one, over all episodes.
    pub total_steps: u64,
}

/// The action of one step.
#[derive(Clone, Debug, PartialEq)]
pub struct StepAction {
    /// What the replay memory stores (f32, the networks' action space).
    pub stored: Vec<f32>,
    /// What the environment receives (inside its action box).
    pub env: Vec<f64>,
}

/// An off-policy agent the shared loop can drive.
pub trait OffPolicyAgent: Sized {
    /// The algorithm name (checkpoints, `--algo`).
    const ALGO: &'static str;
    /// The update metrics, averaged over an episode into `progress.csv`.
    const METRICS: &'static [&'static str];
    /// Hyperparameters (`deny_unknown_fields`).
    type Config: Clone + std::fmt::Debug + PartialEq + Default + Serialize + DeserializeOwned;

    /// Check a config; errors name the bad field.
    fn validate(cfg: &Self::Config) -> Result<()>;
    /// Replay capacity of a config.
    fn replay_capacity(cfg: &Self::Config) -> usize;
    /// A fresh agent for `env`, weights drawn from `rng`.
    fn new(cfg: Self::Config, env: &dyn Env, rng: &mut SeedRng) -> Result<Self>;
    /// The config.
    fn config(&self) -> &Self::Config;
    /// Updates done so far.
    fn updates(&self) -> u64;
    /// Updates to run before acting at the step with global index
    /// `total_steps` (0-based), the memory holding `memory_len` transitions.
    fn updates_before_step(&self, total_steps: u64, memory_len: usize) -> usize;
    /// One update on batches drawn from `memory` with `rng`; returns values
    /// for [`Self::METRICS`], in order.
    fn update(&mut self, memory: &ReplayMemory, rng: &mut SeedRng) -> Result<Vec<f64>>;
    /// The action at `ctx`, drawn with `rng`.
    fn act(&mut self, ctx: &ActContext, rng: &mut SeedRng) -> Result<StepAction>;
    /// See the transition that `action` produced from `ctx`.
    fn observe(&mut self, ctx: &ActContext, action: &StepAction, step: &Step) -> Result<()>;
    /// The bootstrap mask stored with `step` (0 cuts the bootstrap).
    fn mask(&self, step: &Step) -> f32;
    /// After episode `episode` (0-based) ended at `total_steps`.
    fn end_episode(&mut self, episode: u64, total_steps: u64) -> Result<()>;
    /// `(column, value)` pairs of the agent's state after an episode.
    fn state_columns(&mut self) -> Vec<(String, f64)>;
    /// Every tensor of the training state.
    fn export_tensors(&self) -> Result<Vec<(String, Tensor)>>;
    /// The scalar training state (exact JSON numbers).
    fn scalar_state(&self) -> Value;
    /// Restore what [`Self::export_tensors`] and [`Self::scalar_state`] wrote.
    fn import_all(&mut self, ck: &Checkpoint, state: &Value) -> Result<()>;
    /// The trained controller (evaluation, `nlbac act`).
    fn into_controller(self) -> Result<Box<dyn Controller>>;
}

/// The `state` metadata of an off-policy checkpoint, beside the run's progress
/// ([`crate::algo::progress`]).
#[derive(Serialize, Deserialize)]
struct RunState {
    /// The agent's scalars ([`OffPolicyAgent::scalar_state`]).
    agent: Value,
}

/// A training run of one off-policy agent.
pub struct OffPolicyRun<A: OffPolicyAgent> {
    /// The agent.
    pub agent: A,
    env: Box<dyn Env>,
    env_name: String,
    memory: ReplayMemory,
    dims: TransitionDims,
    progress: RunProgress,
    seed: u64,
}

/// The replay widths for `env`.
fn dims(env: &dyn Env) -> TransitionDims {
    let s = env.spec();
    TransitionDims { obs: s.obs_dim, act: s.act_dim, lyapunov: s.lyapunov_dim }
}

impl<A: OffPolicyAgent> OffPolicyRun<A> {
    /// A fresh run on `env`, seeded by `seed`.
    pub fn new(cfg: A::Config, env: Box<dyn Env>, seed: u64) -> Result<Self> {
        A::validate(&cfg)?;
        let mut progress = RunProgress::new(seed);
        let capacity = A::replay_capacity(&cfg);
        let agent = A::new(cfg, env.as_ref(), &mut progress.rng)?;
        let dims = dims(env.as_ref());
        Ok(Self { agent, env_name: env.spec().name.to_string(), env, memory: ReplayMemory::new(dims, capacity), dims, progress, seed })
    }

    /// Seconds of training so far, including earlier sessions of a resumed run.
    pub fn wall_seconds(&self) -> f64 {
        self.progress.wall_seconds()
    }

    /// Environment steps so far.
    pub fn total_steps(&self) -> u64 {
        self.progress.total_steps
    }

    /// The replay memory.
    pub fn memory(&self) -> &ReplayMemory {
        &self.memory
    }

    /// Run one training episode; `on_step(step_in_episode, updates_so_far)`
    /// is called after every environment step.
    pub fn run_episode(&mut self, on_step: &mut dyn FnMut(usize, u64)) -> Result<EpisodeRecord> {
        let started = Instant::now();
        let updates_before = self.agent.updates();
        let obs = self.env.reset(&mut self.progress.rng)?;
        let state = self.env.state().to_vec();
        let episode = self.progress.episode;
        let mut steps = OffPolicyEpisode { run: self, sums: BTreeMap::new(), state, t: 0.0, action: None };
        let (totals, _) = run_env_episode(&mut steps, obs, episode, on_step)?;
        let sums = steps.sums;
        let episode = self.progress.episode;
        self.progress.episode += 1;
        self.agent.end_episode(episode, self.progress.total_steps)?;
        let updates = self.agent.updates();
        let mut row = totals.leading_row(episode, self.progress.total_steps, updates, 0);
        for (name, v) in self.agent.state_columns() {
            row.push(name, v);
        }
        for name in A::METRICS {
            row.push(*name, sums.get(name).map_or(f64::NAN, |(s, n)| s / *n as f64));
        }
        let secs = started.elapsed().as_secs_f64();
        row.push("updates_per_second", format!("{:.1}", (updates - updates_before) as f64 / secs.max(1e-9)));
        row.push("wall_seconds", format!("{:.3}", self.wall_seconds()));
        Ok(EpisodeRecord { row, reward: totals.reward, violations: totals.violations })
    }

    fn meta(&self) -> Result<CheckpointMeta> {
        CheckpointMeta::for_run(A::ALGO, &self.env_name, self.seed, self.progress.episode, self.progress.total_steps, self.agent.config())
    }

    /// Write the memory side file, then the checkpoint, into `dir` (each atomically).
    pub fn save(&self, dir: &Path) -> Result<()> {
        let mut meta = self.meta()?;
        self.memory.save(&dir.join(MEMORY_FILE), &meta)?;
        set_run_state(&mut meta, &self.progress, &RunState { agent: self.agent.scalar_state() })?;
        checkpoint::save(&dir.join(CHECKPOINT_FILE), &meta, &self.agent.export_tensors()?)
    }

    /// Continue the run saved in `dir`; `cfg` must equal the saved config.
    pub fn resume(cfg: A::Config, env: Box<dyn Env>, dir: &Path) -> Result<Self> {
        let path = dir.join(CHECKPOINT_FILE);
        let ck = checkpoint::load(&path)?;
        ck.expect_kind(A::ALGO, env.spec().name)?;
        let saved: A::Config =
            serde_json::from_value(ck.meta.config.clone()).map_err(|e| NlbacError::checkpoint(&path, format!("its {} config does not parse: {e}", A::ALGO)))?;
        expect_saved_config(&path, &saved, &cfg)?;
        let (progress, state): (_, RunState) = run_state(&ck)?;
        let mut run = Self::new(cfg, env, ck.meta.seed)?;
        run.agent.import_all(&ck, &state.agent)?;
        run.progress = RunProgress::resumed(progress);
        let side_path = dir.join(MEMORY_FILE);
        checkpoint::check_side_file(&side_path, &ck.meta)?;
        run.memory = ReplayMemory::load(&side_path, run.dims, A::replay_capacity(run.agent.config()))?;
        Ok(run)
    }
}

/// One off-policy training episode's side of the shared loop
/// ([`run_env_episode`]): the agent's scheduled updates (their metrics
/// summed for the episode means), its action, its look at the transition
/// and the store.
struct OffPolicyEpisode<'a, A: OffPolicyAgent> {
    run: &'a mut OffPolicyRun<A>,
    sums: BTreeMap<&'static str, (f64, u64)>,
    /// The unscaled state and the env's clock at the current step's start.
    state: Vec<f64>,
    t: f64,
    action: Option<StepAction>,
}

impl<A: OffPolicyAgent> EpisodeSteps for OffPolicyEpisode<'_, A> {
    fn env(&mut self) -> &mut dyn Env {
        self.run.env.as_mut()
    }

    fn before_action(&mut self, _k: usize) -> Result<()> {
        let run = &mut *self.run;
        for _ in 0..run.agent.updates_before_step(run.progress.total_steps, run.memory.len()) {
            let values = run.agent.update(&run.memory, &mut run.progress.rng)?;
            for (name, v) in A::METRICS.iter().zip(values) {
                let e = self.sums.entry(name).or_insert((0.0, 0));
                e.0 += v;
                e.1 += 1;
            }
        }
        Ok(())
    }

    fn act(&mut self, obs: &[f64]) -> Result<Vec<f64>> {
        let run = &mut *self.run;
        self.t = run.env.time();
        let ctx = ActContext { obs, state: &self.state, t: self.t, total_steps: run.progress.total_steps };
        let action = run.agent.act(&ctx, &mut run.progress.rng)?;
        if let Some(bad) = action.stored.iter().find(|v| !v.is_finite()) {
            return Err(NlbacError::NonFinite(format!("episode {}: the agent stored action {bad}", run.progress.episode)));
        }
        let env_action = action.env.clone();
        self.action = Some(action);
        Ok(env_action)
    }

    fn after_step(&mut self, k: usize, obs: &[f64], step: &Step) -> Result<()> {
        let run = &mut *self.run;
        let action = self.action.take().ok_or_else(|| NlbacError::InvalidArgument("an environment step without an action".into()))?;
        let ctx = ActContext { obs, state: &self.state, t: self.t, total_steps: run.progress.total_steps };
        run.agent.observe(&ctx, &action, step)?;
        let transition = Transition::from_step(obs, &action.stored, step, k as f64, run.env.spec().dt, run.agent.mask(step));
        run.memory.push(&transition)?;
        run.progress.total_steps += 1;
        self.state.clone_from(&step.state);
        Ok(())
    }

    fn updates(&self) -> u64 {
        self.run.agent.updates()
    }
}

crate::algo::impl_training_run!(OffPolicyRun<A> where A: OffPolicyAgent);

/// `A`'s config from a resolved JSON value (validated).
pub fn parse_config<A: OffPolicyAgent>(config: &Value) -> Result<A::Config> {
    crate::algo::parse_config_with(A::ALGO, config, A::validate)
}

/// `A`'s full config as JSON: the defaults with the JSON `layers`
/// (`(value, context for errors)`: per-task defaults, the user's file) laid over them.
pub fn resolve_config<A: OffPolicyAgent>(layers: &[(Value, String)]) -> Result<Value> {
    crate::algo::resolve_config_with(A::ALGO, layers, A::validate)
}

/// A fresh run of `A` on the environment named `env`.
pub fn start_run<A: OffPolicyAgent + 'static>(config: &Value, env: &str, seed: u64) -> Result<Box<dyn TrainingRun>> {
    Ok(Box::new(OffPolicyRun::<A>::new(parse_config::<A>(config)?, crate::env::make_env(env)?, seed)?))
}

/// Continue the run of `A` saved in `dir`.
pub fn resume_run<A: OffPolicyAgent + 'static>(config: &Value, env: &str, dir: &Path) -> Result<Box<dyn TrainingRun>> {
    Ok(Box::new(OffPolicyRun::<A>::resume(parse_config::<A>(config)?, crate::env::make_env(env)?, dir)?))
}

/// The trained controller of an `A` checkpoint, and its environment.
pub fn load_controller<A: OffPolicyAgent>(ck: &Checkpoint) -> Result<(Box<dyn Controller>, Box<dyn Env>)> {
    ck.expect_kind(A::ALGO, &ck.meta.env)?;
    let cfg = parse_config::<A>(&ck.meta.config).map_err(|e| NlbacError::checkpoint(&ck.path, format!("its {} config does not parse: {e}", A::ALGO)))?;
    let env = crate::env::make_env(&ck.meta.env)?;
    let mut agent = A::new(cfg, env.as_ref(), &mut seeded(0))?;
    agent.import_all(ck, &ck.state::<RunState>()?.agent)?;
    Ok((agent.into_controller()?, env))
}
