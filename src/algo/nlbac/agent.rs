//! The NLBAC agent: networks, optimizers, multipliers, and one update.
//!
//! One update (`NlbacAgent::update`) follows the reference's order exactly:
//! NODE step (every `node_update_interval` updates), critic targets, critic
//! step, Lyapunov step, reparameterised samples of both policies, SAC losses
//! with the just-updated critic, the primary's then the backup's constraint
//! part (each with its multiplier and penalty updates), the primary then the
//! backup policy step, both temperature steps, Polyak updates.
//!
//! Learned constraints ([`crate::constraint::LearnedConstraint`]) take one
//! step on their own loss right after the Lyapunov step (with the critic
//! target's sample `pi_p(s')`) and move their targets with the others; their
//! parameters are drawn after every network of the agent.
//!
//! Schedules (all defaults: every update): the NODE step runs only while
//! NODE training is on ([`NlbacAgent::set_episode`] with
//! `node_train_episodes`); the backup's sample, constraint part, policy and
//! temperature steps run only at updates `0, n, 2n, ...` with `n =
//! backup_update_interval`, its multipliers at multiples of
//! `backup_multiplier_update_interval`, and with `backup_own_penalty` it
//! grows its own penalty (`backup_penalty`) instead of the shared one.
//! Without a backup (`backup_controller: false`) none of its parts ever runs.
//!
//! The NODE predicts the task's NODE part of the state
//! ([`StateMap::node_state`]); every predicted step of the constraint
//! rollout is completed to a full state by the task's known remainder
//! ([`StateMap::complete`]), so the constraints read full states.
//!
//! The update takes all of its randomness from the outside (an
//! [`UpdateInputs`]: the batches and every standard-normal draw), so the same
//! code serves seeded training and the replay of a recorded update
//! (`nlbac check-update`).

use candle_core::Tensor;

use super::config::NlbacConfig;
use crate::algo::sac::critic::mse;
use crate::algo::sac::{context, finite, named, scalar, SacActor, SacActorConfig, SacCritic};
use crate::buffer::{Batch, DynamicsBatch};
use crate::constraint::{Constraint, ConstraintBatch, ConstraintKind, LearnedDims, TransitionBatch};
use crate::error::{NlbacError, Result};
use crate::lagrange::{AugmentedLagrangian, Penalty};
use crate::nn::{soft_update, Init, Mlp, TanhGaussianPolicy};
use crate::ode::{NeuralOde, NodeLoss};
use crate::optim::{Adam, AdamConfig};
use crate::rng::{standard_normal_f32, SeedRng};
use crate::task::StateMap;

/// What the agent needs to know about the environment (the NODE's state
/// width comes from the task's [`StateMap`]).
#[derive(Clone, Debug, PartialEq)]
pub struct AgentSpec {
    /// Observation width (= state width for NLBAC's NODE).
    pub obs_dim: usize,
    /// Action width.
    pub act_dim: usize,
    /// Lower action bound per entry (the policy's tanh range is `[low, high]`), length `act_dim`.
    pub action_low: Vec<f64>,
    /// Upper action bound per entry, length `act_dim`.
    pub action_high: Vec<f64>,
    /// Control interval, seconds.
    pub dt: f64,
    /// Lyapunov-net input width.
    pub lyapunov_dim: usize,
}

/// Every standard-normal draw of one update, each `(B, act_dim)`, in the
/// reference's order.
#[derive(Clone, Debug)]
pub struct UpdateNoise {
    /// `pi_p(s')` for the critic target.
    pub target: Tensor,
    /// `pi_p(s)`.
    pub primary: Tensor,
    /// `pi_b(s)`.
    pub backup: Tensor,
    /// `pi_p(obs(x_j))`, `j = 1..H-1`, in the primary constraint part.
    pub primary_rollout: Vec<Tensor>,
    /// `pi_b(obs(x_j))`, `j = 1..H-1`, in the backup constraint part.
    pub backup_rollout: Vec<Tensor>,
}

impl UpdateNoise {
    /// Fresh draws from `rng`, in the order of the fields.
    pub fn draw(rng: &mut SeedRng, batch: usize, act_dim: usize, rollout_draws: usize) -> Result<Self> {
        let mut next = || Tensor::from_vec(standard_normal_f32(rng, batch * act_dim), (batch, act_dim), &crate::device::current());
        let target = next()?;
        let primary = next()?;
        let backup = next()?;
        let primary_rollout = (0..rollout_draws).map(|_| next()).collect::<candle_core::Result<_>>()?;
        let backup_rollout = (0..rollout_draws).map(|_| next()).collect::<candle_core::Result<_>>()?;
        Ok(Self { target, primary, backup, primary_rollout, backup_rollout })
    }
}

/// The inputs of one update.
pub struct UpdateInputs<'a> {
    /// The primary-memory batch.
    pub batch: &'a Batch,
    /// The NODE-memory batches of a NODE step, one per step of the horizon
    /// (`node_horizon` of them: row `b` of batch `j` is step `j` of window
    /// `b`); required when a NODE step is due.
    pub node_batch: Option<&'a [DynamicsBatch]>,
    /// The noise.
    pub noise: &'a UpdateNoise,
}

/// The constraint part of one controller in one update.
#[derive(Clone, Debug)]
pub struct ControllerRecord {
    /// `mean(alpha log pi - min Q)`.
    pub sac_loss: f32,
    /// The augmented-Lagrangian part, if any term was active.
    pub constraint_loss: Option<f32>,
    /// Hinged expectations `f_i`, in constraint order.
    pub expectations: Vec<f64>,
    /// The CLF ratio `rho` (NaN without a CLF, inf when `f_clf = 0`).
    pub clf_ratio: f64,
    /// Multipliers after this update.
    pub multipliers: Vec<f64>,
    /// Predicted states `[x, x1, ..., x_H]` (detached), for diagnostics.
    pub predicted_states: Vec<Tensor>,
    /// Temperature loss.
    pub alpha_loss: f32,
}

/// Metrics of one update (returned, never logged by the agent).
#[derive(Clone, Debug)]
pub struct UpdateRecord {
    /// The update counter value this update ran with.
    pub update: u64,
    /// NODE loss before its step (MSE at `node_horizon` 1), when a NODE step ran.
    pub node_mse: Option<f32>,
    /// Critic losses `MSE(Q1, y)`, `MSE(Q2, y)`.
    pub qf1_loss: f32,
    /// See `qf1_loss`.
    pub qf2_loss: f32,
    /// Lyapunov loss `MSE(L(z), y_L)`.
    pub lyapunov_loss: f32,
    /// The loss of each learned constraint before its step, in constraint
    /// order ([`NlbacAgent::learned_constraint_names`]).
    pub learned_losses: Vec<f32>,
    /// The primary controller.
    pub primary: ControllerRecord,
    /// The backup controller (losses NaN, no expectations or states when it
    /// was not trained in this update).
    pub backup: ControllerRecord,
    /// Whether the backup was trained in this update (`backup_update_interval`; never without a backup).
    pub backup_updated: bool,
    /// Temperatures after the update.
    pub alpha: f32,
    /// See `alpha`.
    pub backup_alpha: f32,
    /// Penalty coefficient after the update.
    pub penalty: f64,
    /// The backup's own penalty after the update (`backup_own_penalty`), else `None`.
    pub backup_penalty: Option<f64>,
}

/// One constrained SAC controller: the shared SAC actor (policy, optimizer,
/// temperature) and its augmented Lagrangian.
pub struct Controller {
    /// Policy and temperature (`alpha` is `initial_alpha` before the first update).
    pub actor: SacActor,
    pub(crate) lagrangian: AugmentedLagrangian,
    /// Indices into the agent's constraint list that this controller keeps.
    pub(crate) constraint_ids: Vec<usize>,
}

/// The NLBAC agent.
pub struct NlbacAgent {
    pub(crate) cfg: NlbacConfig,
    pub(crate) spec: AgentSpec,
    /// The primary controller (all constraints).
    pub primary: Controller,
    /// The backup controller (safety constraints only).
    pub backup: Controller,
    /// Twin critics with their target and optimizer, shared by both controllers.
    pub critic: SacCritic,
    /// The Lyapunov network `L(z)`.
    pub lyapunov: Mlp,
    pub(crate) lyapunov_target: Mlp,
    pub(crate) lyapunov_opt: Adam,
    /// The NODE dynamics model.
    pub node: NeuralOde,
    pub(crate) node_opt: Adam,
    pub(crate) constraints: Vec<Box<dyn Constraint>>,
    /// The shared penalty coefficient `c` (the primary's alone with `backup_own_penalty`).
    pub penalty: Penalty,
    /// The backup's own penalty coefficient, used only with `backup_own_penalty`.
    pub backup_penalty: Penalty,
    /// The global update counter.
    pub updates: u64,
    /// Whether NODE steps are on (see [`NlbacAgent::set_episode`]).
    node_training: bool,
    state_map: Box<dyn StateMap>,
}

impl NlbacAgent {
    /// A fresh agent; the networks are drawn from `rng` in a fixed order
    /// (critic, Lyapunov net, primary policy, backup policy, NODE; targets are
    /// copies). `constraints` is the full list (the primary keeps all, the
    /// backup only those of kind `Safety`); `state_map` maps observations to
    /// the NODE's state and back. Learned constraints are initialised last,
    /// in constraint order.
    pub fn new(cfg: NlbacConfig, spec: AgentSpec, mut constraints: Vec<Box<dyn Constraint>>, state_map: Box<dyn StateMap>, rng: &mut SeedRng) -> Result<Self> {
        cfg.validate()?;
        if constraints.is_empty() {
            return Err(NlbacError::Config("NLBAC needs at least one constraint".into()));
        }
        if let Some(c) = constraints.iter().find(|c| c.action_horizon() > c.horizon() + 1) {
            return Err(NlbacError::InvalidArgument(format!(
                "constraint `{}` reads {} actions over {} predicted steps; at most one action past the last predicted state exists",
                c.name(),
                c.action_horizon(),
                c.horizon()
            )));
        }
        let init = Init::XavierUniform { gain: cfg.init_gain };
        let (o, a, h) = (spec.obs_dim, spec.act_dim, cfg.hidden);
        let critic = SacCritic::new(o, a, h, init, cfg.critic_lr, rng)?;
        let lyap_names = ["linear1", "linear2", "linear3"];
        let lyapunov = Mlp::new(&lyap_names, &[spec.lyapunov_dim, h, h, 1], init, rng)?;
        let lyapunov_target = lyapunov.duplicate()?;
        let policy_p = TanhGaussianPolicy::with_box(o, a, h, &spec.action_low, &spec.action_high, init, rng)?;
        let policy_b = TanhGaussianPolicy::with_box(o, a, h, &spec.action_low, &spec.action_high, init, rng)?;
        let node = NeuralOde::from_config(&cfg.node_config(), state_map.node_dim(), a, spec.dt, rng)?;
        for c in constraints.iter_mut() {
            if let Some(learned) = c.learned_mut() {
                learned.initialize(LearnedDims { obs: o, act: a }, init, rng)?;
            }
        }

        let all: Vec<usize> = (0..constraints.len()).collect();
        let safety: Vec<usize> =
            if cfg.backup_controller { all.iter().copied().filter(|&i| constraints[i].kind() == ConstraintKind::Safety).collect() } else { Vec::new() };
        let actor_cfg = SacActorConfig { policy_lr: cfg.policy_lr, alpha_lr: cfg.alpha_lr, log_alpha_init: 0.0, initial_alpha: cfg.initial_alpha };
        let controller = |policy: TanhGaussianPolicy, ids: Vec<usize>, tag: &str| -> Result<Controller> {
            let kinds = ids.iter().map(|&i| constraints[i].kind()).collect();
            Ok(Controller { actor: SacActor::new(policy, tag, actor_cfg)?, lagrangian: AugmentedLagrangian::new(kinds, &cfg.lagrangian), constraint_ids: ids })
        };
        let primary = controller(policy_p, all, "policy")?;
        let backup = controller(policy_b, safety, "backup_policy")?;
        Ok(Self {
            lyapunov_opt: Adam::new(named("lyapunov", &lyapunov), AdamConfig::with_lr(cfg.lyapunov_lr)),
            node_opt: Adam::new(named("node", &node), AdamConfig::with_lr(cfg.node_lr)),
            penalty: Penalty(cfg.lagrangian.penalty_init),
            backup_penalty: Penalty(cfg.lagrangian.penalty_init),
            node_training: true,
            state_map,
            cfg,
            spec,
            primary,
            backup,
            critic,
            lyapunov,
            lyapunov_target,
            node,
            constraints,
            updates: 0,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &NlbacConfig {
        &self.cfg
    }

    /// The task description.
    pub fn spec(&self) -> &AgentSpec {
        &self.spec
    }

    /// The constraint list.
    pub fn constraints(&self) -> &[Box<dyn Constraint>] {
        &self.constraints
    }

    /// Tell the agent the (0-based) training episode that is starting: NODE
    /// steps stay on while `episode <= node_train_episodes` (always without
    /// the option), the reference's `i_episode <= 100`.
    pub fn set_episode(&mut self, episode: u64) {
        self.node_training = self.cfg.node_train_episodes.is_none_or(|n| episode <= n);
    }

    /// Whether the next update includes a NODE step: NODE training is on and
    /// the update counter is a multiple of `node_update_interval`.
    pub fn node_step_due(&self) -> bool {
        self.node_training && self.updates.is_multiple_of(self.cfg.node_update_interval)
    }

    /// Whether the next update trains the backup: there is one and the
    /// update counter is a multiple of `backup_update_interval`.
    pub fn backup_step_due(&self) -> bool {
        self.cfg.backup_controller && self.updates.is_multiple_of(self.cfg.backup_update_interval)
    }

    /// The number of extra (detached) policy draws per controller in the
    /// constraint part: the most actions a constraint reads, minus one.
    pub fn rollout_draws(&self) -> usize {
        self.horizon().max(self.action_horizon()).saturating_sub(1)
    }

    fn horizon(&self) -> usize {
        self.constraints.iter().map(|c| c.horizon()).max().unwrap_or(1)
    }

    fn action_horizon(&self) -> usize {
        self.constraints.iter().map(|c| c.action_horizon()).max().unwrap_or(1)
    }

    /// The names of the learned constraints, in constraint order (the order
    /// of [`UpdateRecord::learned_losses`]).
    pub fn learned_constraint_names(&self) -> Vec<String> {
        self.constraints.iter().filter(|c| c.learned().is_some()).map(|c| c.name().to_string()).collect()
    }

    /// The task's observation -> NODE-state map, `(B, obs_dim) -> (B, n)`.
    pub fn obs_to_state(&self, obs: &Tensor) -> Result<Tensor> {
        self.state_map.obs_to_state(obs)
    }

    /// The task's NODE-state -> observation map, `(B, n) -> (B, obs_dim)`.
    pub fn state_to_obs(&self, state: &Tensor) -> Result<Tensor> {
        self.state_map.state_to_obs(state)
    }

    /// The NODE's part of observations: `node_state(obs_to_state(obs))`.
    fn obs_to_node(&self, obs: &Tensor) -> Result<Tensor> {
        self.state_map.node_state(&self.state_map.obs_to_state(obs)?)
    }

    /// Roll the NODE out from the full state `x` `(B, state_dim)`: action
    /// `first_action` at step 0, `policy(j, x_j)` at step `j >= 1`, one
    /// frozen NODE step on the NODE part of each state, completed to the
    /// next full state by the task's known law. `times[j]` is step `j`'s
    /// time input. Returns `([x, x_1, ..., x_H], [a_0, ..., a_{H-1}])`.
    pub fn rollout(
        &self,
        x: &Tensor,
        first_action: &Tensor,
        times: &[Tensor],
        policy: &mut dyn FnMut(usize, &Tensor) -> Result<Tensor>,
    ) -> Result<(Vec<Tensor>, Vec<Tensor>)> {
        let mut states = vec![x.clone()];
        let mut actions = vec![first_action.clone()];
        for (j, t) in times.iter().enumerate() {
            if j > 0 {
                let a = policy(j, &states[j])?;
                actions.push(a);
            }
            let node_next = self.node.predict_frozen(&self.state_map.node_state(&states[j])?, &actions[j], t)?;
            let next = self.state_map.complete(&states[j], &node_next)?;
            states.push(next);
        }
        Ok((states, actions))
    }

    /// The SAC target entropy: the configured one, or `-act_dim`.
    pub fn target_entropy(&self) -> f64 {
        self.cfg.target_entropy.unwrap_or(-(self.spec.act_dim as f64))
    }

    /// One full-batch Adam step of the NODE on `nb` (observations are mapped
    /// to states); returns the MSE before the step.
    pub fn node_step(&mut self, nb: &DynamicsBatch) -> Result<f32> {
        self.node_step_window(std::slice::from_ref(nb))
    }

    /// One full-batch Adam step of the NODE on the windows `nb` (one batch
    /// per horizon step, see [`UpdateInputs::node_batch`]) with the
    /// configured loss; returns the loss before the step. One step of MSE is
    /// the reference's update.
    pub fn node_step_window(&mut self, nb: &[DynamicsBatch]) -> Result<f32> {
        let k = self.updates;
        let first = nb.first().ok_or_else(|| NlbacError::InvalidArgument(format!("update {k}: an empty NODE window")))?;
        let x = self.obs_to_node(&first.obs)?;
        let loss = if let ([one], NodeLoss::Mse) = (nb, self.cfg.node_loss) {
            let x_next = self.obs_to_node(&one.next_obs)?;
            self.node.train_step(&mut self.node_opt, &x, &one.action, &one.t, &x_next)
        } else {
            let actions: Vec<Tensor> = nb.iter().map(|b| b.action.clone()).collect();
            let times: Vec<Tensor> = nb.iter().map(|b| b.t.clone()).collect();
            let targets = nb.iter().map(|b| self.obs_to_node(&b.next_obs)).collect::<Result<Vec<_>>>()?;
            self.node.train_step_multi(&mut self.node_opt, &x, &actions, &times, &targets, self.cfg.node_loss)
        };
        finite(loss.map_err(|e| context(k, "node", e))?, k, "node", "node_loss")
    }

    /// One NLBAC update. See the module doc for the order of operations.
    pub fn update(&mut self, inputs: &UpdateInputs) -> Result<UpdateRecord> {
        let k = self.updates;
        let b = inputs.batch;
        let noise = inputs.noise;
        let gamma = self.cfg.gamma;

        // 1. NODE step.
        let node_mse = if self.node_step_due() {
            let nb = inputs.node_batch.ok_or_else(|| NlbacError::InvalidArgument(format!("update {k} is a NODE step but no NODE batch was given")))?;
            Some(self.node_step_window(nb)?)
        } else {
            None
        };

        // 2. Targets (no gradient).
        let next = self.primary.actor.policy.sample(&b.next_obs, &noise.target)?;
        let y_q = self.critic.soft_target(b, gamma, &next.action, &next.log_prob, self.primary.actor.alpha)?;
        let discount = b.mask.affine(gamma, 0.0)?;
        let l_next = self.lyapunov_target.forward(&b.next_lyapunov_input)?;
        let y_l = (&b.lyapunov_cost + (&discount * l_next)?)?.detach();

        // 3. Critic step, then the Lyapunov step.
        let (qf1_loss, qf2_loss) = self.critic.step(&b.obs, &b.action, &y_q, k)?;
        let lf = mse(&self.lyapunov.forward(&b.lyapunov_input)?, &y_l)?;
        let lyapunov_loss = finite(scalar(&lf)?, k, "lyapunov", "lf")?;
        self.lyapunov_opt.step(&lf.backward()?).map_err(|e| context(k, "lyapunov", e))?;
        let transitions = TransitionBatch { batch: b, next_action: &next.action, gamma, update: k };
        let learned_losses = self.constraints.iter_mut().filter_map(|c| c.learned_mut()).map(|l| l.train_step(&transitions)).collect::<Result<Vec<f32>>>()?;

        // 4. Reparameterised samples and SAC parts with the updated critic
        // (the backup's only when it trains in this update).
        let backup_updated = self.backup_step_due();
        let pi = self.primary.actor.policy.sample(&b.obs, &noise.primary)?;
        let backup_pi = if backup_updated { Some(self.backup.actor.policy.sample(&b.obs, &noise.backup)?) } else { None };
        let sac_p = self.critic.policy_loss(&b.obs, &pi.action, &pi.log_prob, self.primary.actor.alpha)?;
        let sac_b = match &backup_pi {
            Some(pi_b) => Some(self.critic.policy_loss(&b.obs, &pi_b.action, &pi_b.log_prob, self.backup.actor.alpha)?),
            None => None,
        };

        // 5. Constraint parts: primary, then backup (the penalty grows in each).
        let x = self.obs_to_state(&b.obs)?;
        let (cons_p, rec_p) = self.constraint_part(true, b, &x, &pi.action, &noise.primary_rollout)?;
        let backup_part = match &backup_pi {
            Some(pi_b) => Some(self.constraint_part(false, b, &x, &pi_b.action, &noise.backup_rollout)?),
            None => None,
        };

        // 6. Policy steps.
        let sac_p_value = finite(scalar(&sac_p)?, k, "policy", "policy_loss_1")?;
        let (loss_p, cons_p_value) = with_constraint(sac_p, cons_p, k, "policy")?;
        let backup_loss = match (sac_b, backup_part) {
            (Some(sac_b), Some((cons_b, rec_b))) => {
                let sac_b_value = finite(scalar(&sac_b)?, k, "backup_policy", "backup_policy_loss_1")?;
                let (loss_b, cons_b_value) = with_constraint(sac_b, cons_b, k, "backup_policy")?;
                Some((loss_b, sac_b_value, cons_b_value, rec_b))
            }
            _ => None,
        };
        self.primary.actor.policy_step(&loss_p, k, "policy")?;
        if let Some((loss_b, ..)) = &backup_loss {
            self.backup.actor.policy_step(loss_b, k, "backup_policy")?;
        }

        // 7. Temperatures, primary then backup.
        let target_entropy = self.target_entropy();
        let alpha_loss_p = self.primary.actor.temperature_step(&pi.log_prob, target_entropy, k, "log_alpha")?;
        let backup = match (backup_pi, backup_loss) {
            (Some(pi_b), Some((_, sac_loss, constraint_loss, rec_b))) => {
                let alpha_loss = self.backup.actor.temperature_step(&pi_b.log_prob, target_entropy, k, "backup_log_alpha")?;
                ControllerRecord { sac_loss, constraint_loss, alpha_loss, ..rec_b }
            }
            _ => ControllerRecord {
                sac_loss: f32::NAN,
                constraint_loss: None,
                expectations: Vec::new(),
                clf_ratio: f64::NAN,
                multipliers: self.backup.lagrangian.values(),
                predicted_states: Vec::new(),
                alpha_loss: f32::NAN,
            },
        };

        // 8. Targets.
        self.critic.update_target(self.cfg.tau)?;
        soft_update(&self.lyapunov_target, &self.lyapunov, self.cfg.tau)?;
        for learned in self.constraints.iter().filter_map(|c| c.learned()) {
            learned.update_targets(self.cfg.tau)?;
        }
        self.updates += 1;

        Ok(UpdateRecord {
            update: k,
            node_mse,
            qf1_loss,
            qf2_loss,
            lyapunov_loss,
            learned_losses,
            primary: ControllerRecord { sac_loss: sac_p_value, constraint_loss: cons_p_value, alpha_loss: alpha_loss_p, ..rec_p },
            backup,
            backup_updated,
            alpha: self.primary.actor.alpha,
            backup_alpha: self.backup.actor.alpha,
            penalty: self.penalty.0,
            backup_penalty: self.cfg.backup_own_penalty.then_some(self.backup_penalty.0),
        })
    }

    /// Roll the NODE out from the measured state `x` with the controller's
    /// policy, evaluate its constraints and assemble its augmented-Lagrangian
    /// part (updating its multipliers and the shared penalty).
    fn constraint_part(
        &mut self,
        primary: bool,
        b: &Batch,
        x: &Tensor,
        action: &Tensor,
        rollout_noise: &[Tensor],
    ) -> Result<(Option<Tensor>, ControllerRecord)> {
        let k = self.updates;
        let horizon = self.horizon();
        if rollout_noise.len() < self.rollout_draws() {
            return Err(NlbacError::InvalidArgument(format!(
                "update {k}: {} rollout noise draws, the constraints need {}",
                rollout_noise.len(),
                self.rollout_draws()
            )));
        }
        let mut times = vec![b.t.clone(), b.next_t.clone()];
        while times.len() < horizon {
            let last = times[times.len() - 1].affine(1.0, self.spec.dt)?;
            times.push(last);
        }
        times.truncate(horizon);
        let ctrl = if primary { &self.primary } else { &self.backup };
        let state_map = &self.state_map;
        let mut policy = |j: usize, xj: &Tensor| -> Result<Tensor> {
            let obs = state_map.state_to_obs(&xj.detach())?;
            Ok(ctrl.actor.policy.sample(&obs, &rollout_noise[j - 1])?.action.detach())
        };
        let (states, mut actions) = self.rollout(x, action, &times, &mut policy)?;
        while actions.len() < self.action_horizon() {
            let j = actions.len();
            actions.push(policy(j, &states[j])?);
        }
        let cbatch = ConstraintBatch {
            states,
            actions,
            obs: Some(b.obs.clone()),
            state_map: Some(self.state_map.as_ref()),
            lyapunov_input: Some(b.lyapunov_input.clone()),
            lyapunov: Some(&self.lyapunov),
        };
        let expectations = ctrl.constraint_ids.iter().map(|&i| self.constraints[i].expectation(&cbatch)).collect::<Result<Vec<_>>>()?;
        let predicted_states = cbatch.states.iter().map(|s| s.detach()).collect();
        let (ctrl, lagrangian_cfg, penalty) = if primary {
            (&mut self.primary, self.cfg.lagrangian.clone(), &mut self.penalty)
        } else {
            let mut c = self.cfg.lagrangian.clone();
            if let Some(n) = self.cfg.backup_multiplier_update_interval {
                c.multiplier_update_interval = n;
            }
            let penalty = if self.cfg.backup_own_penalty { &mut self.backup_penalty } else { &mut self.penalty };
            (&mut self.backup, c, penalty)
        };
        let assembled = ctrl.lagrangian.assemble(&lagrangian_cfg, penalty, k, &expectations)?;
        if let Some(bad) = assembled.expectations.iter().position(|f| !f.is_finite()) {
            let name = self.constraints[ctrl.constraint_ids[bad]].name().to_string();
            let net = if primary { "policy" } else { "backup_policy" };
            return Err(NlbacError::NonFinite(format!("update {k}, network `{net}`: constraint `{name}` expectation is not finite")));
        }
        let record = ControllerRecord {
            sac_loss: f32::NAN,
            constraint_loss: None,
            expectations: assembled.expectations,
            clf_ratio: assembled.clf_ratio,
            multipliers: ctrl.lagrangian.values(),
            predicted_states,
            alpha_loss: f32::NAN,
        };
        Ok((assembled.loss, record))
    }
}

/// `sac + constraint`, checking the constraint part is finite.
fn with_constraint(sac: Tensor, cons: Option<Tensor>, k: u64, net: &str) -> Result<(Tensor, Option<f32>)> {
    match cons {
        None => Ok((sac, None)),
        Some(c) => {
            let v = finite(scalar(&c)?, k, net, "constraint_part")?;
            Ok(((sac + c)?, Some(v)))
        }
    }
}
