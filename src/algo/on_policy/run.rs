//! The shared epoch loop: one [`OnPolicyRun`] drives any [`ActorUpdate`]
//! episode by episode, with checkpoints and exact resumption.
//!
//! Each step the observation is normalised by the running statistics
//! ([`ObsNormalizer`], when `core.obs_normalize`), and the policy samples
//! `a = mu(s) + sigma eps` (`eps` from the run's RNG); the buffer keeps the
//! normalised observation (what the networks saw) and the raw `a` (its
//! log-likelihood is what the update needs), and the environment receives `a`
//! clipped to the action box
//! (`[-3, 3]` for car following: the env itself does not clip, and neither
//! does safety-starter-agents). The per-step cost is the configured signal
//! ([`CostSignal`]). After an episode, when the buffer holds `epoch_steps`
//! steps, the epoch's update runs (the actor's, then the value fit) and the
//! buffer is cleared; `epoch_steps` is a multiple of the episode length, so
//! epochs end exactly at episode boundaries.
//!
//! Randomness: one [`SeedRng`] per run, seeded by the run seed, draws the
//! initial weights (policy, `V`, `V_c`), then per episode the env reset and
//! one normal per action dimension and step. Updates draw nothing.
//!
//! Checkpoints (after any episode) hold the networks, every optimizer state,
//! the actor's scalars, the RNG state (rand_chacha's serde, [`crate::rng::stored`]: seed, stream, word
//! position), the counters, the normaliser's statistics (`obs_norm.*`) and,
//! when an epoch is under way, the epoch's finished episodes (`rollout.*`
//! tensors in the same file), so a resumed run continues bit for bit. No side
//! files.
//!
//! `progress.csv` columns: `episode, steps, total_steps, updates, reward,
//! violations, safety_cost, lyapunov_cost, reached, backup_steps` (always 0),
//! `cost` (the episode's summed cost signal), the actor's state columns (e.g.
//! `lambda`), `epoch_cost` (the `J_c` its update saw), the actor's update
//! columns, `loss_v, loss_v_after, loss_vc, loss_vc_after, explained_v,
//! explained_vc` ([`ValueFit::COLUMNS`]), `entropy`, then
//! `updates_per_second, wall_seconds`. Update columns are NaN in episodes that
//! end without an update.

use std::path::Path;
use std::time::Instant;

use candle_core::Tensor;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::actor::ActorUpdate;
use super::buffer::RolloutBuffer;
use super::config::CostSignal;
use super::nets::{OnPolicyNets, ValueFit};
use crate::algo::episode::{run_env_episode, EpisodeSteps};
use crate::algo::progress::{expect_saved_config, run_state, set_run_state, RunProgress};
use crate::algo::{EpisodeRecord, EpisodeTotals};
use crate::checkpoint::{self, CheckpointMeta};
use crate::env::{Env, Step};
use crate::error::{NlbacError, Result};
use crate::nn::gaussian::DiagGaussianPolicy;
use crate::nn::normalize::ObsNormalizer;
use crate::record::Row;
use crate::rng::{standard_normal_f32, SeedRng};

/// The checkpoint file inside a run directory (the name `nlbac train` looks for).
pub use crate::algo::nlbac::train::CHECKPOINT_FILE;

/// Checkpoint prefix of the epoch's stored experience.
const ROLLOUT: &str = "rollout";

/// The `state` metadata of an on-policy checkpoint, beside the run's progress
/// ([`crate::algo::progress`]).
#[derive(Serialize, Deserialize)]
struct RunState {
    updates: u64,
    /// Steps of the unfinished epoch (`rollout.*` tensors).
    rollout_steps: usize,
    /// The actor's scalars ([`ActorUpdate::scalar_state`]).
    actor: Value,
}

/// A training run of one on-policy method.
pub struct OnPolicyRun<A: ActorUpdate> {
    cfg: A::Config,
    nets: OnPolicyNets,
    actor: A,
    buffer: RolloutBuffer,
    env: Box<dyn Env>,
    env_name: String,
    action_low: Vec<f64>,
    action_high: Vec<f64>,
    progress: RunProgress,
    seed: u64,
    updates: u64,
}

impl<A: ActorUpdate> OnPolicyRun<A> {
    /// A fresh run on `env`, seeded by `seed`.
    pub fn new(cfg: A::Config, env: Box<dyn Env>, seed: u64) -> Result<Self> {
        A::validate(&cfg)?;
        let spec = env.spec().clone();
        A::core(&cfg).validate_for_episode_length(spec.max_steps)?;
        let mut progress = RunProgress::new(seed);
        let nets = OnPolicyNets::new(spec.obs_dim, spec.act_dim, A::core(&cfg), &mut progress.rng)?;
        let actor = A::new(&cfg, &nets.policy)?;
        Ok(Self {
            cfg,
            nets,
            actor,
            buffer: RolloutBuffer::new(spec.obs_dim, spec.act_dim),
            env_name: spec.name.to_string(),
            env,
            action_low: spec.action_low,
            action_high: spec.action_high,
            progress,
            seed,
            updates: 0,
        })
    }

    /// The networks (policy, `V`, `V_c`).
    pub fn nets(&self) -> &OnPolicyNets {
        &self.nets
    }

    /// The method's actor.
    pub fn actor(&self) -> &A {
        &self.actor
    }

    /// The config.
    pub fn config(&self) -> &A::Config {
        &self.cfg
    }

    /// Policy updates (epochs) done.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// Seconds of training so far, including earlier sessions of a resumed run.
    pub fn wall_seconds(&self) -> f64 {
        self.progress.wall_seconds()
    }

    /// Run one training episode (and the epoch's update if it completes one).
    pub fn run_episode(&mut self, on_step: &mut dyn FnMut(usize, u64)) -> Result<EpisodeRecord> {
        let core = A::core(&self.cfg).clone();
        let episode_start = Instant::now();
        let updates = self.updates;
        let totals = collect_episode(
            &self.nets.policy,
            &mut self.nets.obs_norm,
            self.env.as_mut(),
            &mut self.progress.rng,
            &mut self.buffer,
            core.cost_signal,
            (&self.action_low, &self.action_high),
            self.progress.episode,
            &mut |k| on_step(k, updates),
            &mut |_| Ok(()),
        )?;
        self.progress.total_steps += totals.totals.steps as u64;

        let mut update: Option<(f64, Vec<f64>, ValueFit)> = None;
        if self.buffer.len() >= core.epoch_steps {
            let batch = self.nets.prepare_batch(&self.buffer, &core)?;
            let stats = self.actor.update(&self.nets.policy, &batch)?;
            let fit = self.nets.fit_values(&batch, core.vf_iters)?;
            self.buffer.clear();
            self.updates += 1;
            update = Some((batch.ep_cost_mean, stats, fit));
        }

        let episode = self.progress.episode;
        self.progress.episode += 1;
        let mut row = totals.leading_row(episode, self.progress.total_steps, self.updates);
        for (name, v) in A::STATE_COLUMNS.iter().zip(self.actor.state_values()) {
            row.push(*name, v);
        }
        let nan = f64::NAN;
        let (epoch_cost, stats, fit) = match &update {
            Some((j, s, f)) => (*j, s.clone(), Some(*f)),
            None => (nan, vec![nan; A::UPDATE_COLUMNS.len()], None),
        };
        row.push("epoch_cost", epoch_cost);
        for (name, v) in A::UPDATE_COLUMNS.iter().zip(stats) {
            row.push(*name, v);
        }
        for (name, v) in ValueFit::COLUMNS.iter().zip(fit.unwrap_or(ValueFit::NONE).values()) {
            row.push(*name, v);
        }
        row.push("entropy", self.nets.policy.entropy()?);
        let secs = episode_start.elapsed().as_secs_f64();
        let done_updates = if update.is_some() { 1.0 } else { 0.0 };
        row.push("updates_per_second", format!("{:.3}", done_updates / secs.max(1e-9)));
        row.push("wall_seconds", format!("{:.3}", self.wall_seconds()));
        Ok(EpisodeRecord { row, reward: totals.totals.reward, violations: totals.totals.violations })
    }

    /// Write the checkpoint into `dir` (atomically).
    pub fn save(&self, dir: &Path) -> Result<()> {
        let mut meta = CheckpointMeta::for_run(A::ALGO, &self.env_name, self.seed, self.progress.episode, self.progress.total_steps, &self.cfg)?;
        set_run_state(&mut meta, &self.progress, &RunState { updates: self.updates, rollout_steps: self.buffer.len(), actor: self.actor.scalar_state()? })?;
        let mut tensors = self.nets.export()?;
        tensors.extend(self.actor.export()?);
        tensors.extend(self.buffer.export(ROLLOUT)?);
        checkpoint::save(&dir.join(CHECKPOINT_FILE), &meta, &tensors)
    }

    /// Continue the run saved in `dir`; `cfg` must equal the saved config.
    pub fn resume(cfg: A::Config, env: Box<dyn Env>, dir: &Path) -> Result<Self> {
        let path = dir.join(CHECKPOINT_FILE);
        let ck = checkpoint::load(&path)?;
        ck.expect_kind(A::ALGO, env.spec().name)?;
        let saved: A::Config = super::saved_config(&ck, A::ALGO, &["core"])?;
        expect_saved_config(&path, &saved, &cfg)?;
        let (progress, state): (_, RunState) = run_state(&ck)?;
        let mut run = Self::new(cfg, env, ck.meta.seed)?;
        run.nets.import(&ck)?;
        run.actor.import(&ck, &state.actor)?;
        run.progress = RunProgress::resumed(progress);
        run.updates = state.updates;
        run.buffer.import(&ck, ROLLOUT, state.rollout_steps)?;
        Ok(run)
    }
}

/// The sums of one real episode: the shared totals and the summed cost signal.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CostedTotals {
    /// The sums every method logs.
    pub totals: EpisodeTotals,
    /// Summed cost signal (what the constraint sees).
    pub cost: f64,
}

impl CostedTotals {
    /// The row's leading columns (see [`EpisodeTotals::leading_row`];
    /// `backup_steps` is always 0) and `cost`.
    pub fn leading_row(&self, episode: u64, total_steps: u64, updates: u64) -> Row {
        let mut row = self.totals.leading_row(episode, total_steps, updates, 0);
        row.push("cost", self.cost);
        row
    }
}

/// One real transition, as model-based methods record it.
pub struct RealTransition<'a> {
    /// The unscaled state the action was taken in.
    pub state: &'a [f64],
    /// The time before the step, seconds.
    pub time: f64,
    /// The action the env received (clipped to the box).
    pub action: &'a [f64],
    /// What the step returned (the new state included).
    pub step: &'a Step,
}

/// Run one real episode of `policy` in `env` (see the module docs for the
/// sampling, clipping and cost conventions), storing every step in `buffer`
/// and finishing its path. Every observation goes through `obs_norm`
/// ([`ObsNormalizer::observe`]: the statistics take it in, then the policy and
/// the buffer get it normalised). `episode` names the episode in errors;
/// `on_step` gets the step count after every step, `on_transition` every
/// transition.
#[allow(clippy::too_many_arguments)]
pub fn collect_episode(
    policy: &DiagGaussianPolicy,
    obs_norm: &mut ObsNormalizer,
    env: &mut dyn Env,
    rng: &mut SeedRng,
    buffer: &mut RolloutBuffer,
    cost_signal: CostSignal,
    (low, high): (&[f64], &[f64]),
    episode: u64,
    on_step: &mut dyn FnMut(usize),
    on_transition: &mut dyn FnMut(&RealTransition) -> Result<()>,
) -> Result<CostedTotals> {
    let obs = env.reset(rng)?;
    let obs32 = obs_norm.observe(&obs)?;
    let mut steps = RolloutEpisode {
        policy,
        obs_norm,
        env,
        rng,
        buffer,
        cost_signal,
        low,
        high,
        episode,
        on_transition,
        obs32,
        raw: Vec::new(),
        action: Vec::new(),
        state_before: Vec::new(),
        time_before: 0.0,
        cost: 0.0,
    };
    let (totals, last) = run_env_episode(&mut steps, obs, episode, &mut |k, _| on_step(k))?;
    steps.buffer.finish_path(&steps.obs32, !last.terminated)?;
    Ok(CostedTotals { totals, cost: steps.cost })
}

/// One real on-policy episode's side of the shared loop
/// ([`run_env_episode`]): the policy's sample at the normalised observation,
/// clipped to the box; each step into the rollout buffer with its cost
/// signal.
struct RolloutEpisode<'a> {
    policy: &'a DiagGaussianPolicy,
    obs_norm: &'a mut ObsNormalizer,
    env: &'a mut dyn Env,
    rng: &'a mut SeedRng,
    buffer: &'a mut RolloutBuffer,
    cost_signal: CostSignal,
    low: &'a [f64],
    high: &'a [f64],
    episode: u64,
    on_transition: &'a mut dyn FnMut(&RealTransition) -> Result<()>,
    /// The normalised observation of the current step and the raw sample
    /// taken there (what the buffer stores).
    obs32: Vec<f32>,
    raw: Vec<f32>,
    /// The clipped action the env receives, and its state and clock before
    /// the step (for `on_transition`).
    action: Vec<f64>,
    state_before: Vec<f64>,
    time_before: f64,
    /// Summed cost signal.
    cost: f64,
}

impl EpisodeSteps for RolloutEpisode<'_> {
    fn env(&mut self) -> &mut dyn Env {
        self.env
    }

    fn act(&mut self, _obs: &[f64]) -> Result<Vec<f64>> {
        let (act_dim, obs_dim) = (self.low.len(), self.buffer.obs_dim());
        let obs_t = Tensor::from_vec(self.obs32.clone(), (1, obs_dim), &crate::device::current())?;
        let eps = Tensor::from_vec(standard_normal_f32(self.rng, act_dim), (1, act_dim), &crate::device::current())?;
        self.raw = self.policy.sample(&obs_t, &eps)?.flatten_all()?.to_vec1::<f32>()?;
        if let Some(bad) = self.raw.iter().find(|v| !v.is_finite()) {
            return Err(NlbacError::NonFinite(format!("episode {}: the policy produced action {bad}", self.episode)));
        }
        self.action = clip_action(&self.raw, self.low, self.high);
        self.state_before.clear();
        self.state_before.extend_from_slice(self.env.state());
        self.time_before = self.env.time();
        Ok(self.action.clone())
    }

    fn after_step(&mut self, _k: usize, _obs: &[f64], step: &Step) -> Result<()> {
        (self.on_transition)(&RealTransition { state: &self.state_before, time: self.time_before, action: &self.action, step })?;
        let c = self.cost_signal.pick(step.safety_cost, step.violations);
        self.buffer.push(&self.obs32, &self.raw, step.reward, c)?;
        self.cost += c;
        self.obs32 = self.obs_norm.observe(&step.obs)?;
        Ok(())
    }

    fn updates(&self) -> u64 {
        0
    }
}

/// The raw policy sample clipped to the box `[low, high]`, in f64.
pub fn clip_action(raw: &[f32], low: &[f64], high: &[f64]) -> Vec<f64> {
    raw.iter().zip(low.iter().zip(high)).map(|(&a, (&lo, &hi))| (a as f64).clamp(lo, hi)).collect()
}

crate::algo::impl_training_run!(OnPolicyRun<A> where A: ActorUpdate);
