//! What an NLBAC checkpoint holds, and how it maps onto the agent.
//!
//! Tensor names (f32, PyTorch `nn.Linear` layout, the reference's module
//! names so that a plain PyTorch module loads them):
//! `policy.*`, `backup_policy.*` (`linear1`, `linear2`, `mean_linear`,
//! `log_std_linear`), `critic.*`, `critic_target.*` (`linear1..6`, Q1 then
//! Q2), `lyapunov.*`, `lyapunov_target.*` (`linear1..3`), `node.*`
//! (`net.0`, `net.2`, `net.4`, `net.6`), `log_alpha`, `backup_log_alpha`
//! (`[1]`), every Adam state under `optim.<param>.exp_avg|exp_avg_sq|step`,
//! and each learned constraint's training state under `constraint.<name>.`
//! ([`crate::constraint::LearnedConstraint::export_state`]).
//! Scalars that must survive exactly (counters, multipliers, penalty,
//! temperatures) go in the metadata `state.agent` as JSON numbers
//! ([`AgentState`]).

use std::collections::BTreeMap;

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use super::agent::NlbacAgent;
use crate::checkpoint::Checkpoint;
use crate::error::{NlbacError, Result};
use crate::nn::Parameterized;

/// The agent's scalar state in a checkpoint (`state.agent`), with the keys
/// every NLBAC checkpoint has had.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AgentState {
    /// The global update counter.
    pub updates: u64,
    /// The shared penalty coefficient.
    pub penalty: f64,
    /// The backup's own penalty, with `backup_own_penalty` only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub backup_penalty: Option<f64>,
    /// The primary's temperature.
    pub alpha: f32,
    /// The backup's temperature.
    pub backup_alpha: f32,
    /// The primary's multipliers, in constraint order.
    pub multipliers: Vec<f64>,
    /// The backup's multipliers, in the order of its constraints.
    pub backup_multipliers: Vec<f64>,
    /// The constraint names, in order (checked on restore).
    #[serde(default)]
    pub constraints: Vec<String>,
}

impl NlbacAgent {
    fn networks(&self) -> Vec<(&'static str, &dyn Parameterized)> {
        vec![
            ("policy", &self.primary.actor.policy as &dyn Parameterized),
            ("backup_policy", &self.backup.actor.policy),
            ("critic", &self.critic.q),
            ("critic_target", &self.critic.target),
            ("lyapunov", &self.lyapunov),
            ("lyapunov_target", &self.lyapunov_target),
            ("node", &self.node),
        ]
    }

    /// A network by its checkpoint prefix (`policy`, `critic_target`, `node`, ...).
    pub fn network(&self, name: &str) -> Result<&dyn Parameterized> {
        self.networks()
            .into_iter()
            .find(|(n, _)| *n == name)
            .map(|(_, net)| net)
            .ok_or_else(|| NlbacError::InvalidArgument(format!("NLBAC has no network `{name}`")))
    }

    /// The optimizer whose parameter names start with `prefix` (`policy`,
    /// `critic`, `policy_log_alpha`, ...).
    pub fn optimizer(&mut self, prefix: &str) -> Result<&mut crate::optim::Adam> {
        let opt = match prefix {
            "critic" => &mut self.critic.opt,
            "lyapunov" => &mut self.lyapunov_opt,
            "node" => &mut self.node_opt,
            "policy" => &mut self.primary.actor.policy_opt,
            "backup_policy" => &mut self.backup.actor.policy_opt,
            "policy_log_alpha" => &mut self.primary.actor.alpha_opt,
            "backup_policy_log_alpha" => &mut self.backup.actor.alpha_opt,
            other => return Err(NlbacError::InvalidArgument(format!("NLBAC has no optimizer `{other}`"))),
        };
        Ok(opt)
    }

    /// The learning rate of a network's optimizer. Targets report their
    /// source's rate (they move by `tau` times the source's step), so weight
    /// deviations can be expressed in units of one optimizer step.
    pub fn learning_rate(&self, name: &str) -> Result<f64> {
        let c = &self.cfg;
        Ok(match name {
            "policy" | "backup_policy" => c.policy_lr,
            "critic" | "critic_target" => c.critic_lr,
            "lyapunov" | "lyapunov_target" => c.lyapunov_lr,
            "node" => c.node_lr,
            other => return Err(NlbacError::InvalidArgument(format!("NLBAC has no network `{other}`"))),
        })
    }

    /// Every network, temperature and optimizer state as named tensors.
    pub fn export_tensors(&self) -> Result<Vec<(String, Tensor)>> {
        let mut out = Vec::new();
        for (prefix, net) in self.networks() {
            out.extend(net.export(prefix));
        }
        out.push(("log_alpha".into(), self.primary.actor.log_alpha.as_tensor().clone()));
        out.push(("backup_log_alpha".into(), self.backup.actor.log_alpha.as_tensor().clone()));
        for opt in [
            &self.critic.opt,
            &self.lyapunov_opt,
            &self.node_opt,
            &self.primary.actor.policy_opt,
            &self.backup.actor.policy_opt,
            &self.primary.actor.alpha_opt,
            &self.backup.actor.alpha_opt,
        ] {
            out.extend(opt.export("optim")?);
        }
        for c in &self.constraints {
            if let Some(learned) = c.learned() {
                out.extend(learned.export_state()?.into_iter().map(|(n, t)| (format!("constraint.{}.{n}", c.name()), t)));
            }
        }
        Ok(out)
    }

    /// The scalar state (exact JSON numbers); `backup_penalty` only with
    /// `backup_own_penalty`.
    pub fn scalar_state(&self) -> AgentState {
        AgentState {
            updates: self.updates,
            penalty: self.penalty.0,
            backup_penalty: self.cfg.backup_own_penalty.then_some(self.backup_penalty.0),
            alpha: self.primary.actor.alpha,
            backup_alpha: self.backup.actor.alpha,
            multipliers: self.primary.lagrangian.values(),
            backup_multipliers: self.backup.lagrangian.values(),
            constraints: self.constraints.iter().map(|c| c.name().to_string()).collect(),
        }
    }

    /// Load only the networks (enough for acting and evaluation).
    pub fn import_networks(&self, ck: &Checkpoint) -> Result<()> {
        for (prefix, net) in self.networks() {
            let group: BTreeMap<String, Tensor> = ck.group(prefix);
            net.import(&format!("{}: {prefix}", ck.path.display()), &group)?;
        }
        Ok(())
    }

    /// Restore the complete training state written by [`NlbacAgent::export_tensors`]
    /// (the tensors of `ck`) and [`NlbacAgent::scalar_state`] (`state`, the
    /// checkpoint's `state.agent`).
    pub fn import_all(&mut self, ck: &Checkpoint, state: &AgentState) -> Result<()> {
        self.import_networks(ck)?;
        let path = ck.path.clone();
        let lookup = |name: &str, shape: &[usize]| ck.tensor(name, shape);
        crate::nn::set_var(&self.primary.actor.log_alpha, &lookup("log_alpha", &[1])?)?;
        crate::nn::set_var(&self.backup.actor.log_alpha, &lookup("backup_log_alpha", &[1])?)?;
        for opt in [
            &mut self.critic.opt,
            &mut self.lyapunov_opt,
            &mut self.node_opt,
            &mut self.primary.actor.policy_opt,
            &mut self.backup.actor.policy_opt,
            &mut self.primary.actor.alpha_opt,
            &mut self.backup.actor.alpha_opt,
        ] {
            opt.import("optim", &lookup)?;
        }
        let ours: Vec<String> = self.constraints.iter().map(|c| c.name().to_string()).collect();
        if state.constraints != ours {
            return Err(NlbacError::checkpoint(&path, format!("checkpoint was trained with constraints {:?}, this agent has {ours:?}", state.constraints)));
        }
        self.updates = state.updates;
        self.penalty.0 = state.penalty;
        if self.cfg.backup_own_penalty {
            self.backup_penalty.0 = state.backup_penalty.ok_or_else(|| NlbacError::checkpoint(&path, "agent state lacks `backup_penalty`"))?;
        }
        self.primary.actor.alpha = state.alpha;
        self.backup.actor.alpha = state.backup_alpha;
        self.primary.lagrangian.set_values(&state.multipliers)?;
        self.backup.lagrangian.set_values(&state.backup_multipliers)?;
        for c in self.constraints.iter_mut() {
            let prefix = format!("constraint.{}", c.name());
            if let Some(learned) = c.learned_mut() {
                learned.import_state(&prefix, ck)?;
            }
        }
        Ok(())
    }
}
