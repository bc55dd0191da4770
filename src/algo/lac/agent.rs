//! The LAC agent and its update (spec `baselines.md` §5.1-5.2).
//!
//! Networks: the shared SAC actor ([`SacActor`]: a tanh-Gaussian policy on
//! `[-1, 1]` with its temperature; the env receives `3 a` for car
//! following), its EMA target, the Lyapunov critic [`LyapunovCritic`]
//! `L(s, a) >= 0` and its EMA target, and `log lambda`.
//!
//! One update, on a batch `(s, a, c, s', m)` with `c` the Lyapunov stage
//! cost `|d' - 9.5|` and `m = 0` at the episode's last step:
//! ```text
//! y      = c + gamma m Lbar(s', abar'),  abar' ~ pibar(s')     (targets)
//! J_L    = MSE(L(s, a), y)
//! dL     = mean[L(s', a'_pi) - L(s, a) + alpha3 c],  a'_pi ~ pi(s') (reparameterised)
//! J_pi   = lambda dL + alpha mean(log pi(a_pi | s)),  a_pi ~ pi(s)
//! J_lam  = -log_lambda dL,   lambda = clip(exp(log_lambda), 0, 1)
//! J_alpha = -mean(log_alpha (log pi + H))
//! ```
//! All four gradients are taken before any optimizer steps; the EMA targets
//! then move `ema_per_update` times by `tau`. `log_lambda` itself is not
//! clamped, so `lambda` can stay pinned at 1 (the original's windup).
//!
//! LAC has **no safety term**: collisions are invisible to it, and many
//! violations are the faithful result on car following.

use std::collections::BTreeMap;

use candle_core::{Tensor, Var};
use rand::Rng;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use super::config::LacConfig;
use crate::algo::sac::controller::PolicyController;
use crate::algo::sac::critic::mse;
use crate::algo::sac::run::{ActContext, OffPolicyAgent, StepAction};
use crate::algo::sac::{context, finite, import_policy, scalar, SacActor, SacActorConfig};
use crate::algo::Controller;
use crate::buffer::ReplayMemory;
use crate::checkpoint::Checkpoint;
use crate::env::{Env, Step};
use crate::error::Result;
use crate::nn::ops::relu;
use crate::nn::{soft_update, Init, Mlp, Parameterized, TanhGaussianPolicy};
use crate::optim::{Adam, AdamConfig};
use crate::rng::{standard_normal_f32, SeedRng};

/// The algorithm name.
pub const LAC: &str = "lac";

/// LAC's Lyapunov critic `L(s, a) = sum_j h_j^2`, `h` the output of the last
/// ReLU layer of an MLP on `[s, a]`, so `L >= 0` by construction.
#[derive(Clone, Debug)]
pub struct LyapunovCritic {
    net: Mlp,
}

impl LyapunovCritic {
    /// A fresh critic with ReLU widths `hidden` on inputs of width
    /// `obs_dim + act_dim`. Initialisation as the original: every weight
    /// Glorot-uniform; the first layer's state and action blocks each with
    /// their own fans and its bias `U(+-sqrt(6 / (1 + n1)))` (non-zero);
    /// later biases 0.
    pub fn new(obs_dim: usize, act_dim: usize, hidden: &[usize], rng: &mut SeedRng) -> Result<Self> {
        let mut dims = vec![obs_dim + act_dim];
        dims.extend_from_slice(hidden);
        let names: Vec<String> = (1..dims.len()).map(|i| format!("linear{i}")).collect();
        let refs: Vec<&str> = names.iter().map(String::as_str).collect();
        let net = Mlp::new(&refs, &dims, Init::XavierUniform { gain: 1.0 }, rng)?;
        let n1 = hidden[0];
        let first = &net.layers()[0];
        let bound = |fan_in: usize| (6.0 / (fan_in + n1) as f64).sqrt();
        let (bs, ba) = (bound(obs_dim), bound(act_dim));
        let mut w = Vec::with_capacity(n1 * (obs_dim + act_dim));
        for _ in 0..n1 {
            w.extend((0..obs_dim).map(|_| rng.random_range(-bs..bs) as f32));
            w.extend((0..act_dim).map(|_| rng.random_range(-ba..ba) as f32));
        }
        let bb = (6.0 / (1 + n1) as f64).sqrt();
        let b: Vec<f32> = (0..n1).map(|_| rng.random_range(-bb..bb) as f32).collect();
        let vars = first.named_vars();
        vars[0].1.set(&Tensor::from_vec(w, (n1, obs_dim + act_dim), &crate::device::current())?)?;
        vars[1].1.set(&Tensor::from_vec(b, n1, &crate::device::current())?)?;
        Ok(Self { net })
    }

    /// A deep copy (EMA targets).
    pub fn duplicate(&self) -> Result<Self> {
        Ok(Self { net: self.net.duplicate()? })
    }

    /// `L(s, a)` `(B, 1)` from `obs (B, obs_dim)` and `action (B, act_dim)`.
    pub fn forward(&self, obs: &Tensor, action: &Tensor) -> Result<Tensor> {
        let h = relu(&self.net.forward(&Tensor::cat(&[obs, action], 1)?)?)?;
        Ok(h.sqr()?.sum_keepdim(1)?)
    }

    /// [`Self::forward`] with the parameters treated as constants.
    pub fn forward_frozen(&self, obs: &Tensor, action: &Tensor) -> Result<Tensor> {
        let h = relu(&self.net.forward_frozen(&Tensor::cat(&[obs, action], 1)?)?)?;
        Ok(h.sqr()?.sum_keepdim(1)?)
    }
}

impl Parameterized for LyapunovCritic {
    fn named_vars(&self) -> Vec<(String, Var)> {
        self.net.named_vars()
    }
}

/// The agent's part of a LAC checkpoint's state.
#[derive(Serialize, Deserialize)]
struct AgentState {
    updates: u64,
    alpha: f32,
    lambda: f32,
    /// The step training started at (`null` before).
    training_start: Option<u64>,
    /// Learning rates of the policy, temperature and Lyapunov optimizers.
    lr: [f64; 3],
}

/// The LAC agent.
pub struct LacAgent {
    cfg: LacConfig,
    /// The actor (policy on `[-1, 1]`, temperature).
    pub actor: SacActor,
    actor_target: TanhGaussianPolicy,
    /// The Lyapunov critic.
    pub lyapunov: LyapunovCritic,
    lyapunov_target: LyapunovCritic,
    lyapunov_opt: Adam,
    /// `log lambda`, shape `[1]`.
    log_lambda: Var,
    lambda_opt: Adam,
    lambda: f32,
    act_dim: usize,
    action_low: Vec<f64>,
    action_high: Vec<f64>,
    updates: u64,
    /// The global step at which training started (the decay's origin).
    training_start: Option<u64>,
}

impl LacAgent {
    /// `lambda = clip(exp(log_lambda), 0, 1)` after the last update.
    pub fn lambda(&self) -> f32 {
        self.lambda
    }

    /// The env action for a policy action `a` in `[-1, 1]`: `low + (a + 1)(high - low) / 2`.
    fn env_action(&self, a: &[f32]) -> Vec<f64> {
        a.iter().zip(self.action_low.iter().zip(&self.action_high)).map(|(&v, (&lo, &hi))| lo + (v as f64 + 1.0) * (hi - lo) / 2.0).collect()
    }

    fn noise(&self, rng: &mut SeedRng, rows: usize) -> Result<Tensor> {
        Ok(Tensor::from_vec(standard_normal_f32(rng, rows * self.act_dim), (rows, self.act_dim), &crate::device::current())?)
    }
}

impl OffPolicyAgent for LacAgent {
    const ALGO: &'static str = LAC;
    const METRICS: &'static [&'static str] = &["loss_lyapunov", "lyapunov_decrease", "loss_policy", "loss_lambda", "loss_alpha", "entropy"];
    type Config = LacConfig;

    fn validate(cfg: &LacConfig) -> Result<()> {
        cfg.validate()
    }

    fn replay_capacity(cfg: &LacConfig) -> usize {
        cfg.replay_capacity
    }

    fn new(cfg: LacConfig, env: &dyn Env, rng: &mut SeedRng) -> Result<Self> {
        cfg.validate()?;
        let spec = env.spec();
        let init = Init::XavierUniform { gain: 1.0 };
        let policy = TanhGaussianPolicy::new(spec.obs_dim, spec.act_dim, cfg.actor_hidden, -1.0, 1.0, init, rng)?;
        let actor_target = policy.duplicate()?;
        let lyapunov = LyapunovCritic::new(spec.obs_dim, spec.act_dim, &cfg.lyapunov_hidden, rng)?;
        let lyapunov_target = lyapunov.duplicate()?;
        let actor = SacActor::new(
            policy,
            "policy",
            SacActorConfig { policy_lr: cfg.actor_lr, alpha_lr: cfg.actor_lr, log_alpha_init: cfg.initial_alpha.ln(), initial_alpha: cfg.initial_alpha },
        )?;
        let named = |prefix: &str, net: &dyn Parameterized| crate::algo::sac::named(prefix, net);
        let log_lambda = Var::from_tensor(&Tensor::full(cfg.initial_lambda.ln() as f32, 1, &crate::device::current())?)?;
        Ok(Self {
            lyapunov_opt: Adam::new(named("lyapunov", &lyapunov), AdamConfig::with_lr(cfg.lyapunov_lr)),
            lambda_opt: Adam::new(vec![("log_lambda".into(), log_lambda.clone())], AdamConfig::with_lr(cfg.lambda_lr)),
            lambda: cfg.initial_lambda as f32,
            log_lambda,
            actor,
            actor_target,
            lyapunov,
            lyapunov_target,
            act_dim: spec.act_dim,
            action_low: spec.action_low.clone(),
            action_high: spec.action_high.clone(),
            updates: 0,
            training_start: None,
            cfg,
        })
    }

    fn config(&self) -> &LacConfig {
        &self.cfg
    }

    fn updates(&self) -> u64 {
        self.updates
    }

    fn updates_before_step(&self, total_steps: u64, memory_len: usize) -> usize {
        if memory_len >= self.cfg.min_memory && total_steps.is_multiple_of(self.cfg.steps_per_cycle) {
            self.cfg.train_per_cycle
        } else {
            0
        }
    }

    fn update(&mut self, memory: &ReplayMemory, rng: &mut SeedRng) -> Result<Vec<f64>> {
        let k = self.updates;
        let b = memory.gather(&memory.sample_indices(rng, self.cfg.batch_size)?)?;
        let rows = self.cfg.batch_size;
        let (eps_target, eps_now, eps_next) = (self.noise(rng, rows)?, self.noise(rng, rows)?, self.noise(rng, rows)?);
        let cost = &b.lyapunov_cost;

        // Targets.
        let target_next = self.actor_target.sample(&b.next_obs, &eps_target)?;
        let l_next_target = self.lyapunov_target.forward(&b.next_obs, &target_next.action)?;
        let y = (cost + (b.mask.affine(self.cfg.gamma, 0.0)? * l_next_target)?)?.detach();

        // Losses, all from the current parameters.
        let l_now = self.lyapunov.forward(&b.obs, &b.action)?;
        let critic_loss = mse(&l_now, &y)?;
        let pi_now = self.actor.policy.sample(&b.obs, &eps_now)?;
        let pi_next = self.actor.policy.sample(&b.next_obs, &eps_next)?;
        let l_next = self.lyapunov.forward_frozen(&b.next_obs, &pi_next.action)?;
        let decrease = ((l_next - l_now.detach())? + cost.affine(self.cfg.alpha3, 0.0)?)?.mean_all()?;
        let decrease_value = finite(scalar(&decrease)?, k, "lyapunov", "lyapunov_decrease")?;
        let log_pi_mean = pi_now.log_prob.mean_all()?;
        let policy_loss = (decrease.affine(self.lambda as f64, 0.0)? + log_pi_mean.affine(self.actor.alpha as f64, 0.0)?)?;
        let lambda_loss = self.log_lambda.as_tensor().affine(-(decrease_value as f64), 0.0)?.sum_all()?;
        let critic_value = finite(scalar(&critic_loss)?, k, "lyapunov", "loss_lyapunov")?;
        let policy_value = finite(scalar(&policy_loss)?, k, "policy", "loss_policy")?;
        let lambda_value = finite(scalar(&lambda_loss)?, k, "log_lambda", "loss_lambda")?;
        let entropy = -(scalar(&log_pi_mean)? as f64);

        // Every gradient before any step.
        let critic_grads = critic_loss.backward()?;
        let policy_grads = policy_loss.backward()?;
        let lambda_grads = lambda_loss.backward()?;
        self.lyapunov_opt.step(&critic_grads).map_err(|e| context(k, "lyapunov", e))?;
        self.actor.policy_opt.step(&policy_grads).map_err(|e| context(k, "policy", e))?;
        self.lambda_opt.step(&lambda_grads).map_err(|e| context(k, "log_lambda", e))?;
        let alpha_value = self.actor.temperature_step(&pi_now.log_prob, self.cfg.target_entropy, k, "log_alpha")?;
        self.lambda = self.log_lambda.as_tensor().exp()?.clamp(0.0, 1.0)?.to_vec1::<f32>()?[0];

        for _ in 0..self.cfg.ema_per_update {
            soft_update(&self.actor_target, &self.actor.policy, self.cfg.tau)?;
            soft_update(&self.lyapunov_target, &self.lyapunov, self.cfg.tau)?;
        }
        self.updates += 1;
        Ok(vec![critic_value as f64, decrease_value as f64, policy_value as f64, lambda_value as f64, alpha_value as f64, entropy])
    }

    fn act(&mut self, ctx: &ActContext, rng: &mut SeedRng) -> Result<StepAction> {
        let obs = Tensor::from_vec(ctx.obs.iter().map(|&v| v as f32).collect::<Vec<_>>(), (1, ctx.obs.len()), &crate::device::current())?;
        let eps = self.noise(rng, 1)?;
        let stored = self.actor.policy.sample(&obs, &eps)?.action.flatten_all()?.to_vec1::<f32>()?;
        Ok(StepAction { env: self.env_action(&stored), stored })
    }

    fn observe(&mut self, ctx: &ActContext, _action: &StepAction, _step: &Step) -> Result<()> {
        if self.training_start.is_none() && self.updates > 0 {
            self.training_start = Some(ctx.total_steps);
        }
        Ok(())
    }

    fn mask(&self, step: &Step) -> f32 {
        let terminal = step.terminated || (step.done && self.cfg.terminal_at_time_limit);
        if terminal {
            0.0
        } else {
            1.0
        }
    }

    /// Linear decay at each episode end: `lr (1 - (n - 1) / max_global_steps)`,
    /// `n` the steps since training started (the actor's, the temperature's
    /// and the critic's rates; `lambda`'s stays at its initial value).
    fn end_episode(&mut self, _episode: u64, total_steps: u64) -> Result<()> {
        if let Some(start) = self.training_start {
            let n = total_steps.saturating_sub(start) as f64;
            let frac = (1.0 - (n - 1.0) / self.cfg.max_global_steps as f64).clamp(0.0, 1.0);
            self.actor.policy_opt.set_lr(self.cfg.actor_lr * frac);
            self.actor.alpha_opt.set_lr(self.cfg.actor_lr * frac);
            self.lyapunov_opt.set_lr(self.cfg.lyapunov_lr * frac);
        }
        Ok(())
    }

    fn state_columns(&mut self) -> Vec<(String, f64)> {
        vec![("alpha".into(), self.actor.alpha as f64), ("lambda".into(), self.lambda as f64), ("actor_lr".into(), self.actor.policy_opt.config().lr)]
    }

    fn export_tensors(&self) -> Result<Vec<(String, Tensor)>> {
        let mut out = self.actor.policy.export("policy");
        out.extend(self.actor_target.export("policy_target"));
        out.extend(self.lyapunov.export("lyapunov"));
        out.extend(self.lyapunov_target.export("lyapunov_target"));
        out.push(("log_alpha".into(), self.actor.log_alpha.as_tensor().clone()));
        out.push(("log_lambda".into(), self.log_lambda.as_tensor().clone()));
        for opt in [&self.actor.policy_opt, &self.actor.alpha_opt, &self.lyapunov_opt, &self.lambda_opt] {
            out.extend(opt.export("optim")?);
        }
        Ok(out)
    }

    fn scalar_state(&self) -> Value {
        json!(AgentState {
            updates: self.updates,
            alpha: self.actor.alpha,
            lambda: self.lambda,
            training_start: self.training_start,
            lr: [self.actor.policy_opt.config().lr, self.actor.alpha_opt.config().lr, self.lyapunov_opt.config().lr],
        })
    }

    fn import_all(&mut self, ck: &Checkpoint, state: &Value) -> Result<()> {
        let path = ck.path.clone();
        import_policy(&self.actor.policy, ck, "policy")?;
        import_policy(&self.actor_target, ck, "policy_target")?;
        for (prefix, net) in [("lyapunov", &self.lyapunov), ("lyapunov_target", &self.lyapunov_target)] {
            let group: BTreeMap<String, Tensor> = ck.group(prefix);
            net.import(&format!("{}: {prefix}", path.display()), &group)?;
        }
        crate::nn::set_var(&self.actor.log_alpha, &ck.tensor("log_alpha", &[1])?)?;
        crate::nn::set_var(&self.log_lambda, &ck.tensor("log_lambda", &[1])?)?;
        let lookup = |name: &str, shape: &[usize]| ck.tensor(name, shape);
        for opt in [&mut self.actor.policy_opt, &mut self.actor.alpha_opt, &mut self.lyapunov_opt, &mut self.lambda_opt] {
            opt.import("optim", &lookup)?;
        }
        let state: AgentState = ck.parse_state("state.agent", state)?;
        self.updates = state.updates;
        self.actor.alpha = state.alpha;
        self.lambda = state.lambda;
        self.training_start = state.training_start;
        let [policy_lr, alpha_lr, lyapunov_lr] = state.lr;
        self.actor.policy_opt.set_lr(policy_lr);
        self.actor.alpha_opt.set_lr(alpha_lr);
        self.lyapunov_opt.set_lr(lyapunov_lr);
        Ok(())
    }

    fn into_controller(self) -> Result<Box<dyn Controller>> {
        let n = self.action_low.len();
        Ok(Box::new(PolicyController::new(self.actor.policy, self.action_low, self.action_high, vec![-1.0; n], vec![1.0; n], None)?))
    }
}
