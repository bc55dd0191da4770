//! The SAC-RCBF agent: the shared SAC actor and twin critics
//! ([`crate::algo::sac`]) with the robust CBF-QP safety layer
//! ([`crate::rcbf::SafetyLayer`]) between the policy and the env.
//!
//! Acting: the nominal action `u_nom` (the policy's sample, uniform during
//! the first `start_steps`) goes through the QP at the measured state; the
//! env receives the filtered action, and the memory stores it (as the
//! original SAC-RCBF repo stores the final, safe action) or, with
//! `stored_action: policy`, the nominal one (Mod-RL-RCBF's baseline). Every `label_every`-th
//! step of the first `label_episodes` episodes adds a GP label.
//!
//! One update on a batch `(s, a, r, s', m)`:
//! ```text
//! a' ~ pi(s'),  at' = QP(s', a') in `diff` mode (values only), a' otherwise
//! y  = r + gamma m (min_j Qbar_j(s', at') - alpha log pi(a'|s'))
//! J_Q = MSE(Q1(s, a), y) + MSE(Q2(s, a), y)
//! a_pi ~ pi(s) (reparameterised);  at = clamp(c0 + (I + C) a_pi) in `diff` mode, a_pi otherwise
//! J_pi = mean(alpha log pi(a_pi|s) - min_j Q_j(s, at))
//! ```
//! then the temperature step and the Polyak update. In `diff` mode
//! `du = c0 + C u_nom` (`C` the `n x n` Jacobian) is the QP solution with its
//! active set held fixed ([`crate::rcbf::qp`]), so the gradient through the
//! QP is exact wherever the active set is locally constant. The clamp is to
//! the env's box, per action entry.
//!
//! Nothing here is task specific: the task supplies the nominal model and
//! the barriers ([`crate::task::Task::robust_cbf`]), its environment the map
//! from observations to the states the model reads
//! ([`crate::env::Env::obs_to_state`]), for the batches of an update and for
//! the evaluation controller.

use std::collections::BTreeMap;

use candle_core::Tensor;
use rand::Rng;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use super::config::{RcbfMode, SacRcbfConfig, StoredAction};
use crate::algo::sac::controller::{ActionFilter, PolicyController};
use crate::algo::sac::run::{ActContext, OffPolicyAgent, StepAction};
use crate::algo::sac::{import_policy, SacActor, SacActorConfig, SacCritic};
use crate::algo::Controller;
use crate::buffer::ReplayMemory;
use crate::checkpoint::Checkpoint;
use crate::env::{Env, Step};
use crate::error::{NlbacError, Result};
use crate::nn::{Init, Parameterized, TanhGaussianPolicy};
use crate::rcbf::SafetyLayer;
use crate::rng::{standard_normal_f32, SeedRng};

/// The algorithm name.
pub const SAC_RCBF: &str = "sac-rcbf";

/// Checkpoint prefix of the safety layer.
const SAFETY: &str = "safety";

/// The agent's part of a SAC-RCBF checkpoint's state.
#[derive(Serialize, Deserialize)]
struct AgentState {
    updates: u64,
    episode: u64,
    alpha: f32,
    /// The safety layer's scalars ([`SafetyLayer::scalar_state`]).
    safety: Value,
}

/// The SAC-RCBF agent.
pub struct SacRcbfAgent {
    cfg: SacRcbfConfig,
    /// The actor (policy on the action box, temperature).
    pub actor: SacActor,
    /// Twin critics with their target.
    pub critic: SacCritic,
    /// The GP and the QP.
    pub safety: SafetyLayer,
    /// The task's environment, for its map from observations to states.
    states_of: Box<dyn Env>,
    act_dim: usize,
    low: Vec<f64>,
    high: Vec<f64>,
    dt: f64,
    updates: u64,
    episode: u64,
    /// Acting steps of the current episode where the QP changed the action.
    interventions: u64,
}

/// The safety layer on observations: the evaluation controller's filter.
struct ObservedSafetyLayer {
    layer: SafetyLayer,
    /// The task's environment, for its map from observations to states.
    states_of: Box<dyn Env>,
}

impl ActionFilter for ObservedSafetyLayer {
    fn filter(&self, obs: &[f64], action: &[f64]) -> Result<Vec<f64>> {
        Ok(self.layer.filter(&self.states_of.obs_to_state(obs), action)?.0)
    }
}

impl SacRcbfAgent {
    fn noise(&self, rng: &mut SeedRng, rows: usize) -> Result<Tensor> {
        Ok(Tensor::from_vec(standard_normal_f32(rng, rows * self.act_dim), (rows, self.act_dim), &crate::device::current())?)
    }

    /// Unscaled states of a batch of observations `(B, obs_dim)` (the
    /// environment's [`Env::obs_to_state`] of each row, in f64).
    fn states(&self, obs: &Tensor) -> Result<Vec<Vec<f64>>> {
        Ok(obs.to_vec2::<f32>()?.into_iter().map(|row| self.states_of.obs_to_state(&row.iter().map(|&o| o as f64).collect::<Vec<f64>>())).collect())
    }

    /// `clamp(c0 + (I + C) a, low, high)` at every row of `obs` for the
    /// actions `action` `(B, n)`, differentiable in `action` with each row's
    /// QP active set held fixed ([`crate::rcbf::differentiable_filter`]), and
    /// the fraction of rows where the QP is active.
    fn filtered(&self, obs: &Tensor, action: &Tensor) -> Result<(Tensor, f64)> {
        let states = self.states(obs)?;
        let u = action.to_vec2::<f32>()?;
        let mut solutions = Vec::with_capacity(u.len());
        for (s, row) in states.iter().zip(&u) {
            let un: Vec<f64> = row.iter().map(|&v| v as f64).collect();
            solutions.push(self.safety.filter(s, &un)?.1);
        }
        let active = solutions.iter().filter(|sol| sol.active != 0).count();
        Ok((crate::rcbf::differentiable_filter(action, &solutions, &self.low, &self.high)?, active as f64 / u.len().max(1) as f64))
    }
}

impl OffPolicyAgent for SacRcbfAgent {
    const ALGO: &'static str = SAC_RCBF;
    const METRICS: &'static [&'static str] = &["loss_qf1", "loss_qf2", "loss_policy", "loss_alpha", "qp_active_fraction"];
    type Config = SacRcbfConfig;

    fn validate(cfg: &SacRcbfConfig) -> Result<()> {
        cfg.validate()
    }

    fn replay_capacity(cfg: &SacRcbfConfig) -> usize {
        cfg.replay_capacity
    }

    fn new(cfg: SacRcbfConfig, env: &dyn Env, rng: &mut SeedRng) -> Result<Self> {
        cfg.validate()?;
        let spec = env.spec();
        let (low, high) = (spec.action_low.clone(), spec.action_high.clone());
        let task = crate::task::lookup(spec.name)?;
        let model = task.robust_cbf(&cfg.safety.qp)?;
        if model.state_dim() != spec.state_dim || model.action_dim() != spec.act_dim {
            return Err(NlbacError::InvalidArgument(format!(
                "task `{}`: SAC-RCBF's model reads states of {} and actions of {} entries, the env has {} and {}",
                spec.name,
                model.state_dim(),
                model.action_dim(),
                spec.state_dim,
                spec.act_dim
            )));
        }
        let init = Init::XavierUniform { gain: cfg.init_gain };
        let critic = SacCritic::new(spec.obs_dim, spec.act_dim, cfg.hidden, init, cfg.lr, rng)?;
        let policy = TanhGaussianPolicy::with_box(spec.obs_dim, spec.act_dim, cfg.hidden, &low, &high, init, rng)?;
        let actor =
            SacActor::new(policy, "policy", SacActorConfig { policy_lr: cfg.lr, alpha_lr: cfg.lr, log_alpha_init: 0.0, initial_alpha: cfg.initial_alpha })?;
        Ok(Self {
            safety: SafetyLayer::new(cfg.safety.clone(), model, &low, &high)?,
            states_of: task.make_env()?,
            act_dim: spec.act_dim,
            low,
            high,
            dt: spec.dt,
            actor,
            critic,
            updates: 0,
            episode: 0,
            interventions: 0,
            cfg,
        })
    }

    fn config(&self) -> &SacRcbfConfig {
        &self.cfg
    }

    fn updates(&self) -> u64 {
        self.updates
    }

    fn updates_before_step(&self, _total_steps: u64, memory_len: usize) -> usize {
        if memory_len > self.cfg.batch_size {
            self.cfg.updates_per_step
        } else {
            0
        }
    }

    fn update(&mut self, memory: &ReplayMemory, rng: &mut SeedRng) -> Result<Vec<f64>> {
        let k = self.updates;
        let rows = self.cfg.batch_size;
        let b = memory.gather(&memory.sample_indices(rng, rows)?)?;
        let (eps_next, eps_now) = (self.noise(rng, rows)?, self.noise(rng, rows)?);
        let diff = self.cfg.mode == RcbfMode::Diff;

        let next = self.actor.policy.sample(&b.next_obs, &eps_next)?;
        let next_action = if diff { self.filtered(&b.next_obs, &next.action)?.0.detach() } else { next.action.clone() };
        let y = self.critic.soft_target(&b, self.cfg.gamma, &next_action, &next.log_prob, self.actor.alpha)?;
        let (qf1, qf2) = self.critic.step(&b.obs, &b.action, &y, k)?;

        let pi = self.actor.policy.sample(&b.obs, &eps_now)?;
        let (acted, active_fraction) = if diff { self.filtered(&b.obs, &pi.action)? } else { (pi.action.clone(), f64::NAN) };
        let policy_loss = self.critic.policy_loss(&b.obs, &acted, &pi.log_prob, self.actor.alpha)?;
        let policy_value = crate::algo::sac::finite(crate::algo::sac::scalar(&policy_loss)?, k, "policy", "loss_policy")?;
        self.actor.policy_step(&policy_loss, k, "policy")?;
        let alpha_loss = self.actor.temperature_step(&pi.log_prob, self.cfg.target_entropy, k, "log_alpha")?;
        self.critic.update_target(self.cfg.tau)?;
        self.updates += 1;
        Ok(vec![qf1 as f64, qf2 as f64, policy_value as f64, alpha_loss as f64, active_fraction])
    }

    fn act(&mut self, ctx: &ActContext, rng: &mut SeedRng) -> Result<StepAction> {
        let u_nom: Vec<f64> = if ctx.total_steps < self.cfg.start_steps {
            self.low.iter().zip(&self.high).map(|(&l, &h)| rng.random_range(l..h)).collect()
        } else {
            let obs = Tensor::from_vec(ctx.obs.iter().map(|&v| v as f32).collect::<Vec<_>>(), (1, ctx.obs.len()), &crate::device::current())?;
            let eps = self.noise(rng, 1)?;
            self.actor.policy.sample(&obs, &eps)?.action.flatten_all()?.to_vec1::<f32>()?.into_iter().map(f64::from).collect()
        };
        let (u, sol) = self.safety.filter(ctx.state, &u_nom)?;
        self.interventions += (sol.active != 0) as u64;
        let stored = match self.cfg.stored_action {
            StoredAction::Filtered => &u,
            StoredAction::Policy => &u_nom,
        };
        Ok(StepAction { stored: stored.iter().map(|&v| v as f32).collect(), env: u })
    }

    fn observe(&mut self, ctx: &ActContext, action: &StepAction, step: &Step) -> Result<()> {
        if self.safety.label_due(self.episode, ctx.total_steps) {
            self.safety.add_label(ctx.state, &action.env, &step.state, ctx.t, self.dt)?;
        }
        Ok(())
    }

    fn mask(&self, step: &Step) -> f32 {
        if step.terminated {
            0.0
        } else {
            1.0
        }
    }

    fn end_episode(&mut self, episode: u64, _total_steps: u64) -> Result<()> {
        self.episode = episode + 1;
        Ok(())
    }

    fn state_columns(&mut self) -> Vec<(String, f64)> {
        let interventions = std::mem::take(&mut self.interventions);
        let noise = |d: usize| self.safety.gp().hyper().map_or(f64::NAN, |h| h.noise[d]);
        let mut columns = vec![
            ("alpha".into(), self.actor.alpha as f64),
            ("qp_interventions".into(), interventions as f64),
            ("gp_fits".into(), self.safety.fits() as f64),
            ("gp_points".into(), self.safety.gp().len() as f64),
        ];
        columns.extend(self.safety.model().logged_noise().into_iter().map(|(name, d)| (name, noise(d))));
        columns
    }

    fn export_tensors(&self) -> Result<Vec<(String, Tensor)>> {
        let mut out = self.actor.policy.export("policy");
        out.extend(self.critic.q.export("critic"));
        out.extend(self.critic.target.export("critic_target"));
        out.push(("log_alpha".into(), self.actor.log_alpha.as_tensor().clone()));
        for opt in [&self.critic.opt, &self.actor.policy_opt, &self.actor.alpha_opt] {
            out.extend(opt.export("optim")?);
        }
        out.extend(self.safety.export(SAFETY)?);
        Ok(out)
    }

    fn scalar_state(&self) -> Value {
        json!(AgentState { updates: self.updates, episode: self.episode, alpha: self.actor.alpha, safety: self.safety.scalar_state() })
    }

    fn import_all(&mut self, ck: &Checkpoint, state: &Value) -> Result<()> {
        let path = ck.path.clone();
        import_policy(&self.actor.policy, ck, "policy")?;
        for (prefix, net) in [("critic", &self.critic.q), ("critic_target", &self.critic.target)] {
            let group: BTreeMap<String, Tensor> = ck.group(prefix);
            net.import(&format!("{}: {prefix}", path.display()), &group)?;
        }
        crate::nn::set_var(&self.actor.log_alpha, &ck.tensor("log_alpha", &[1])?)?;
        let lookup = |name: &str, shape: &[usize]| ck.tensor(name, shape);
        for opt in [&mut self.critic.opt, &mut self.actor.policy_opt, &mut self.actor.alpha_opt] {
            opt.import("optim", &lookup)?;
        }
        let state: AgentState = ck.parse_state("state.agent", state)?;
        self.updates = state.updates;
        self.episode = state.episode;
        self.actor.alpha = state.alpha;
        self.safety.import(ck, SAFETY, &state.safety)
    }

    fn into_controller(self) -> Result<Box<dyn Controller>> {
        let filter: Box<dyn ActionFilter> = Box::new(ObservedSafetyLayer { layer: self.safety, states_of: self.states_of });
        Ok(Box::new(PolicyController::new(self.actor.policy, self.low.clone(), self.high.clone(), self.low, self.high, Some(filter))?))
    }
}
