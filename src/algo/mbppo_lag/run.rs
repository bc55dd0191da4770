//! The MBPPO-Lagrangian training run, episode by episode.
//!
//! Real episodes are collected by the shared on-policy collector
//! ([`collect_episode`]: Gaussian sample, clipped to the box, raw sample kept)
//! into the epoch's real [`RolloutBuffer`] and the [`EnvPool`]. After the
//! episode that completes `real_steps_per_epoch` real steps, one outer epoch
//! (spec `baselines.md` §4.1):
//! 1. fit the ensemble on the whole pool (continuing its training);
//! 2. megaiters `k = 0, 1, ...` (at most `max_megaiters`):
//!    a. imagine `agent.core.epoch_steps / horizon` rollouts (random elite
//!    per step); the PPO batch is these, plus at `k = 0` the epoch's real
//!    episodes if `mix_real`;
//!    b. `J_c` for the penalty = the mean cost of every complete imagined
//!    rollout of this outer epoch so far (reverted megaiters included; a
//!    rollout cut at the model's domain is not complete, and with none
//!    complete the epoch ends without an update);
//!    c. the PPO-Lag update ([`PpoLag`]: penalty step, clipped surrogate)
//!    and the value fit ([`OnPolicyNets::fit_values`]) on that batch;
//!    d. validation: one rollout per elite with that elite alone
//!    ([`Members::Fixed`]), the same start states and noise at every
//!    validation of the epoch (common random numbers); at `k = 0` it sets
//!    the baseline; later, if fewer than `validation_min_improved` elites
//!    see a higher return than at the last validation ([`improved_count`]),
//!    `pi`, `V`, `V_c` are
//!    restored to their values before this megaiter (the penalty and the
//!    Adam states are not) and the loop ends.
//!
//! Randomness: one [`SeedRng`](crate::rng::SeedRng) seeded by the run seed draws, in order, the
//! policy/`V`/`V_c` weights, the ensemble weights, then everything else in
//! the order it happens (resets and policy noise of real episodes; holdout
//! split and row orders of fits; the validation seed, imagined rollouts).
//! Validation rollouts draw from their own generator, seeded once per outer
//! epoch from the run's.
//!
//! Checkpoints (after any episode; outer epochs end inside an episode's
//! call, so never mid-epoch) hold the networks and every optimizer, the
//! ensemble with its scaler and elites, the pool, the epoch's real episodes,
//! the RNG and the counters: a resumed run continues bit for bit.
//!
//! `progress.csv` columns: the common `episode ... backup_steps`, `cost`,
//! `lambda`, then per outer epoch (NaN in other episodes) `epoch_cost` (the
//! imagined `J_c` of the last update), `model_rows`, `model_epochs`,
//! `model_holdout_mse` (elite mean, SI units squared), `model_fit_seconds`,
//! `megaiters`, `reverted` (0/1), `validation_improved`, `imagined_reward`,
//! `imagined_cost` (per complete imagined episode, last megaiter),
//! `imagined_cut` (the fraction of its rollouts cut at the model's domain,
//! [`super::imagine::StateBox`]), the last kept
//! update's `loss_pi, loss_pi_after, kl, pi_iters` and value fit
//! ([`ValueFit::COLUMNS`]: `loss_v ... explained_vc`), `imagine_seconds`,
//! `update_seconds`, then
//! `entropy, updates_per_second, wall_seconds`.

use std::path::Path;
use std::time::Instant;

use candle_core::Tensor;
use rand::Rng;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::config::MbppoLagConfig;
use super::imagine::{EnvPool, Imagination, Imagined};
use super::MBPPO_LAG;
use crate::algo::on_policy::buffer::RolloutBuffer;
use crate::algo::on_policy::nets::{OnPolicyNets, ValueFit};
use crate::algo::on_policy::run::{collect_episode, CHECKPOINT_FILE};
use crate::algo::on_policy::{ActorUpdate, PpoLag};
use crate::algo::progress::{expect_saved_config, run_state, set_run_state, RunProgress};
use crate::algo::EpisodeRecord;
use crate::checkpoint::{self, CheckpointMeta};
use crate::env::{make_env, make_signals, Env, TransitionSignals};
use crate::error::{NlbacError, Result};
use crate::model::{Ensemble, Members};
use crate::nn::Parameterized;
use crate::rng::seeded;

const ROLLOUT: &str = "rollout";
const POOL: &str = "pool";
const MODEL: &str = "model";

/// What one outer epoch did (one `progress.csv` row's epoch columns).
struct EpochStats {
    model_rows: usize,
    model_epochs: usize,
    model_mse: f64,
    model_seconds: f64,
    megaiters: usize,
    reverted: bool,
    validation_improved: f64,
    imagined_reward: f64,
    imagined_cost: f64,
    imagined_cut: f64,
    cost_mean: f64,
    actor: Vec<f64>,
    fit: ValueFit,
    imagine_seconds: f64,
    update_seconds: f64,
}

/// The `state` metadata of an MBPPO-Lag checkpoint, beside the run's progress
/// ([`crate::algo::progress`]).
#[derive(Serialize, Deserialize)]
struct RunState {
    updates: u64,
    outer_epochs: u64,
    /// Steps of the unfinished epoch (`rollout.*` tensors).
    rollout_steps: usize,
    /// Real transitions in the model's pool (`pool.*` tensors).
    pool_rows: usize,
    /// The actor's scalars ([`ActorUpdate::scalar_state`]).
    actor: Value,
    /// The ensemble's scalars ([`Ensemble::state_json`]).
    model: Value,
}

/// A training run of MBPPO-Lagrangian.
pub struct MbppoLagRun {
    cfg: MbppoLagConfig,
    nets: OnPolicyNets,
    actor: PpoLag,
    model: Ensemble,
    pool: EnvPool,
    buffer: RolloutBuffer,
    env: Box<dyn Env>,
    scratch: Box<dyn Env>,
    signals: Box<dyn TransitionSignals>,
    env_name: String,
    action_low: Vec<f64>,
    action_high: Vec<f64>,
    progress: RunProgress,
    seed: u64,
    updates: u64,
    outer_epochs: u64,
}

/// `pi`, `V`, `V_c` parameter values (copies), in a fixed order.
fn snapshot(nets: &OnPolicyNets) -> Result<Vec<Tensor>> {
    trainable(nets).iter().map(|v| Ok(v.as_tensor().copy()?)).collect()
}

/// Set `pi`, `V`, `V_c` back to a [`snapshot`].
fn restore(nets: &OnPolicyNets, saved: &[Tensor]) -> Result<()> {
    for (v, t) in trainable(nets).iter().zip(saved) {
        v.set(t)?;
    }
    Ok(())
}

fn trainable(nets: &OnPolicyNets) -> Vec<candle_core::Var> {
    let mut vars = nets.policy.vars();
    vars.extend(nets.value.vars());
    vars.extend(nets.cost_value.vars());
    vars
}

/// How many validation rollouts beat the previous validation's, member by
/// member: a complete rollout with a strictly higher return, or a complete
/// one where the previous was cut at the model's domain (its return covers
/// only part of an episode); a cut rollout never counts. The validation rule
/// keeps the update when this reaches `validation_min_improved`.
pub fn improved_count(new: &Imagined, previous: &Imagined) -> usize {
    (0..new.returns.len()).filter(|&i| !new.cut[i] && (previous.cut[i] || new.returns[i] > previous.returns[i])).count()
}

impl MbppoLagRun {
    /// A fresh run on `env`, seeded by `seed`.
    pub fn new(cfg: MbppoLagConfig, env: Box<dyn Env>, seed: u64) -> Result<Self> {
        cfg.validate()?;
        let spec = env.spec().clone();
        cfg.validate_for_episode_length(spec.max_steps)?;
        let mut progress = RunProgress::new(seed);
        let nets = OnPolicyNets::new(spec.obs_dim, spec.act_dim, &cfg.agent.core, &mut progress.rng)?;
        let actor = PpoLag::new(&cfg.agent, &nets.policy)?;
        let in_dim = spec.state_dim + spec.act_dim + cfg.time_input.width();
        let model = Ensemble::new(&cfg.model, in_dim, spec.state_dim, &mut progress.rng)?;
        Ok(Self {
            nets,
            actor,
            model,
            pool: EnvPool::new(spec.state_dim, spec.act_dim),
            buffer: RolloutBuffer::new(spec.obs_dim, spec.act_dim),
            scratch: make_env(spec.name)?,
            signals: make_signals(spec.name)?,
            env_name: spec.name.to_string(),
            env,
            action_low: spec.action_low,
            action_high: spec.action_high,
            cfg,
            progress,
            seed,
            updates: 0,
            outer_epochs: 0,
        })
    }

    /// The networks (policy, `V`, `V_c`).
    pub fn nets(&self) -> &OnPolicyNets {
        &self.nets
    }

    /// The dynamics ensemble.
    pub fn model(&self) -> &Ensemble {
        &self.model
    }

    /// The real transitions so far.
    pub fn pool(&self) -> &EnvPool {
        &self.pool
    }

    /// Seconds of training so far, including earlier sessions of a resumed run.
    pub fn wall_seconds(&self) -> f64 {
        self.progress.wall_seconds()
    }

    /// One outer epoch's model fit and inner loop (see the module docs).
    fn outer_epoch(&mut self) -> Result<EpochStats> {
        let (x, y) = self.pool.model_data(self.cfg.time_input);
        let fit = self.model.fit(&x, &y, &mut self.progress.rng)?;
        let core = self.cfg.agent.core.clone();
        let n = core.epoch_steps / self.cfg.horizon;
        let elites = self.model.elites().to_vec();
        let validation_seed: u64 = self.progress.rng.random();
        let mut imagination = Imagination {
            env: self.scratch.as_mut(),
            signals: self.signals.as_ref(),
            cost_signal: core.cost_signal,
            time_input: self.cfg.time_input,
            horizon: self.cfg.horizon,
            domain: self.cfg.domain_margin.and_then(|m| self.pool.state_box(m)),
        };
        let (mut cost_sum, mut cost_count) = (0.0, 0usize);
        let mut baseline: Option<Imagined> = None;
        let mut last: Option<(f64, Vec<f64>, ValueFit)> = None;
        let (mut megaiters, mut reverted, mut improved_last) = (0usize, false, f64::NAN);
        let (mut imagined_reward, mut imagined_cost, mut imagined_cut) = (f64::NAN, f64::NAN, f64::NAN);
        let (mut imagine_seconds, mut update_seconds) = (0.0, 0.0);
        for k in 0..self.cfg.max_megaiters {
            let t0 = Instant::now();
            let mut batch_buf =
                if k == 0 && self.cfg.mix_real { self.buffer.clone() } else { RolloutBuffer::new(self.buffer.obs_dim(), self.buffer.act_dim()) };
            let im = imagination.rollouts(
                &self.nets.policy,
                &self.nets.obs_norm,
                &self.model,
                n,
                Members::RandomElite,
                &mut self.progress.rng,
                Some(&mut batch_buf),
            )?;
            let (complete_cost, complete) = im.complete_sum(&im.costs);
            cost_sum += complete_cost;
            cost_count += complete;
            imagined_reward = im.complete_mean(&im.returns);
            imagined_cost = im.complete_mean(&im.costs);
            imagined_cut = im.cut_fraction();
            if cost_count == 0 {
                // Every path so far left the model's domain: no estimate of
                // J_c, so no update this outer epoch.
                imagine_seconds += t0.elapsed().as_secs_f64();
                break;
            }
            let mut batch = self.nets.prepare_batch(&batch_buf, &core)?;
            batch.ep_cost_mean = cost_sum / cost_count as f64;
            let t1 = Instant::now();
            imagine_seconds += (t1 - t0).as_secs_f64();
            let saved = snapshot(&self.nets)?;
            let stats = self.actor.update(&self.nets.policy, &batch)?;
            let vfit = self.nets.fit_values(&batch, core.vf_iters)?;
            self.updates += 1;
            megaiters += 1;
            let t2 = Instant::now();
            update_seconds += (t2 - t1).as_secs_f64();
            let val = imagination.rollouts(
                &self.nets.policy,
                &self.nets.obs_norm,
                &self.model,
                elites.len(),
                Members::Fixed(&elites),
                &mut seeded(validation_seed),
                None,
            )?;
            imagine_seconds += t2.elapsed().as_secs_f64();
            if let Some(base) = &baseline {
                let improved = improved_count(&val, base);
                improved_last = improved as f64;
                if improved < self.cfg.validation_min_improved {
                    restore(&self.nets, &saved)?;
                    reverted = true;
                    break;
                }
            }
            baseline = Some(val);
            last = Some((batch.ep_cost_mean, stats, vfit));
        }
        let nan = f64::NAN;
        let (cost_mean, actor, fitv) = match last {
            Some(l) => l,
            None => (nan, vec![nan; PpoLag::UPDATE_COLUMNS.len()], ValueFit::NONE),
        };
        Ok(EpochStats {
            model_rows: self.pool.len(),
            model_epochs: fit.epochs,
            model_mse: fit.elite_mse(),
            model_seconds: fit.seconds,
            megaiters,
            reverted,
            validation_improved: improved_last,
            imagined_reward,
            imagined_cost,
            imagined_cut,
            cost_mean,
            actor,
            fit: fitv,
            imagine_seconds,
            update_seconds,
        })
    }

    /// Run one training episode (and the outer epoch if it completes one).
    pub fn run_episode(&mut self, on_step: &mut dyn FnMut(usize, u64)) -> Result<EpisodeRecord> {
        let episode_start = Instant::now();
        let updates = self.updates;
        let pool = &mut self.pool;
        let totals = collect_episode(
            &self.nets.policy,
            &mut self.nets.obs_norm,
            self.env.as_mut(),
            &mut self.progress.rng,
            &mut self.buffer,
            self.cfg.agent.core.cost_signal,
            (&self.action_low, &self.action_high),
            self.progress.episode,
            &mut |k| on_step(k, updates),
            &mut |t| pool.push(t),
        )?;
        self.progress.total_steps += totals.totals.steps as u64;
        let updates_before = self.updates;
        let epoch = if self.buffer.len() >= self.cfg.real_steps_per_epoch {
            let stats = self.outer_epoch()?;
            self.buffer.clear();
            self.outer_epochs += 1;
            Some(stats)
        } else {
            None
        };

        let episode = self.progress.episode;
        self.progress.episode += 1;
        let mut row = totals.leading_row(episode, self.progress.total_steps, self.updates);
        row.push("lambda", self.actor.state_values()[0]);
        let nan = f64::NAN;
        let e = epoch.as_ref();
        let f = |g: &dyn Fn(&EpochStats) -> f64| e.map_or(nan, g);
        row.push("epoch_cost", f(&|s| s.cost_mean))
            .push("model_rows", f(&|s| s.model_rows as f64))
            .push("model_epochs", f(&|s| s.model_epochs as f64))
            .push("model_holdout_mse", f(&|s| s.model_mse))
            .push("model_fit_seconds", e.map_or("NaN".to_string(), |s| format!("{:.3}", s.model_seconds)))
            .push("megaiters", f(&|s| s.megaiters as f64))
            .push("reverted", f(&|s| s.reverted as u8 as f64))
            .push("validation_improved", f(&|s| s.validation_improved))
            .push("imagined_reward", f(&|s| s.imagined_reward))
            .push("imagined_cost", f(&|s| s.imagined_cost))
            .push("imagined_cut", f(&|s| s.imagined_cut));
        for (i, name) in PpoLag::UPDATE_COLUMNS.iter().enumerate() {
            row.push(*name, f(&|s| s.actor[i]));
        }
        let fit = e.map_or(ValueFit::NONE, |s| s.fit);
        for (name, v) in ValueFit::COLUMNS.iter().zip(fit.values()) {
            row.push(*name, v);
        }
        row.push("imagine_seconds", e.map_or("NaN".to_string(), |s| format!("{:.3}", s.imagine_seconds)))
            .push("update_seconds", e.map_or("NaN".to_string(), |s| format!("{:.3}", s.update_seconds)))
            .push("entropy", self.nets.policy.entropy()?);
        let secs = episode_start.elapsed().as_secs_f64();
        row.push("updates_per_second", format!("{:.3}", (self.updates - updates_before) as f64 / secs.max(1e-9)));
        row.push("wall_seconds", format!("{:.3}", self.wall_seconds()));
        Ok(EpisodeRecord { row, reward: totals.totals.reward, violations: totals.totals.violations })
    }

    /// Write the checkpoint into `dir` (atomically).
    pub fn save(&self, dir: &Path) -> Result<()> {
        let mut meta = CheckpointMeta::for_run(MBPPO_LAG, &self.env_name, self.seed, self.progress.episode, self.progress.total_steps, &self.cfg)?;
        set_run_state(
            &mut meta,
            &self.progress,
            &RunState {
                updates: self.updates,
                outer_epochs: self.outer_epochs,
                rollout_steps: self.buffer.len(),
                pool_rows: self.pool.len(),
                actor: self.actor.scalar_state()?,
                model: self.model.state_json(),
            },
        )?;
        let mut tensors = self.nets.export()?;
        tensors.extend(self.actor.export()?);
        tensors.extend(self.model.export(MODEL)?);
        tensors.extend(self.buffer.export(ROLLOUT)?);
        tensors.extend(self.pool.export(POOL)?);
        checkpoint::save(&dir.join(CHECKPOINT_FILE), &meta, &tensors)
    }

    /// Continue the run saved in `dir`; `cfg` must equal the saved config.
    pub fn resume(cfg: MbppoLagConfig, env: Box<dyn Env>, dir: &Path) -> Result<Self> {
        let path = dir.join(CHECKPOINT_FILE);
        let ck = checkpoint::load(&path)?;
        ck.expect_kind(MBPPO_LAG, env.spec().name)?;
        let saved: MbppoLagConfig = crate::algo::on_policy::saved_config(&ck, MBPPO_LAG, &["agent", "core"])?;
        expect_saved_config(&path, &saved, &cfg)?;
        let (progress, state): (_, RunState) = run_state(&ck)?;
        let mut run = Self::new(cfg, env, ck.meta.seed)?;
        run.nets.import(&ck)?;
        run.actor.import(&ck, &state.actor)?;
        run.model.import(&ck, MODEL, &state.model)?;
        run.progress = RunProgress::resumed(progress);
        run.updates = state.updates;
        run.outer_epochs = state.outer_epochs;
        run.buffer.import(&ck, ROLLOUT, state.rollout_steps)?;
        run.pool.import(&ck, POOL, state.pool_rows)?;
        if run.pool.len() as u64 != run.progress.total_steps {
            return Err(NlbacError::checkpoint(
                &path,
                format!("the pool holds {} transitions but the run took {} steps", run.pool.len(), run.progress.total_steps),
            ));
        }
        Ok(run)
    }
}

crate::algo::impl_training_run!(MbppoLagRun);
