//! `nlbac eval` and `nlbac act`: run trained controllers from a checkpoint.
//!
//! Evaluation runs the primary controller with the backup switching rule, as
//! in training, with deterministic actions (`scale * tanh(mean)`) unless
//! `--stochastic` is given. It prints one JSON line per episode and a summary
//! line (means and standard deviations over episodes).

use std::path::Path;

use candle_core::{Device, Tensor};
use serde_json::json;

use crate::algo::nlbac::train::{agent_spec, default_constraints, ALGO};
use crate::algo::nlbac::{Acting, BackupSwitch, CarFollowingSwitch, NlbacAgent, NlbacConfig};
use crate::checkpoint;
use crate::env::{make_env, Env};
use crate::error::{NlbacError, Result};
use crate::rng::{seeded, standard_normal_f32};

/// An agent and its environment rebuilt from a checkpoint's networks and config.
pub fn load_agent(path: &Path) -> Result<(NlbacAgent, Box<dyn Env>)> {
    let ck = checkpoint::load(path)?;
    ck.expect_kind(ALGO, &ck.meta.env)?;
    if ck.meta.algo != ALGO {
        return Err(NlbacError::checkpoint(path, format!("holds algo `{}`, this command runs `{ALGO}`", ck.meta.algo)));
    }
    let cfg: NlbacConfig = serde_json::from_value(ck.meta.config.clone())
        .map_err(|e| NlbacError::checkpoint(path, format!("its config does not parse: {e}")))?;
    let env = make_env(&ck.meta.env)?;
    let constraints = default_constraints(&ck.meta.env, &cfg)?;
    let agent = NlbacAgent::new(cfg, agent_spec(env.as_ref())?, constraints, &mut seeded(0))?;
    agent.import_networks(&ck)?;
    Ok((agent, env))
}

fn obs_tensor(obs: &[f64]) -> Result<Tensor> {
    let v: Vec<f32> = obs.iter().map(|&x| x as f32).collect();
    Ok(Tensor::from_vec(v, (1, obs.len()), &Device::Cpu)?)
}

/// The deterministic primary action for one observation.
pub fn act(path: &Path, obs: &[f64]) -> Result<Vec<f32>> {
    let (agent, env) = load_agent(path)?;
    let dim = env.spec().obs_dim;
    if obs.len() != dim {
        return Err(NlbacError::shape("--obs", format!("{dim} comma-separated numbers"), obs.len()));
    }
    if let Some(bad) = obs.iter().find(|v| !v.is_finite()) {
        return Err(NlbacError::NonFinite(format!("--obs contains {bad}")));
    }
    Ok(agent.primary.policy.deterministic(&obs_tensor(obs)?)?.flatten_all()?.to_vec1::<f32>()?)
}

/// Totals of one evaluation episode.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct EpisodeTotals {
    /// Episode index.
    pub episode: u64,
    /// Cumulative reward.
    pub reward: f64,
    /// Sum of per-step safety violations.
    pub violations: u64,
    /// Sum of per-step safety costs.
    pub safety_cost: f64,
    /// Steps inside the desired region.
    pub reached: u64,
    /// Steps taken by the backup controller.
    pub backup_steps: usize,
}

/// Run `episodes` episodes of the trained controllers (primary with the
/// backup switching rule) from env resets seeded by `seed`; `on_step` sees
/// every step (for custom metrics).
pub fn run_episodes(
    agent: &NlbacAgent,
    env: &mut dyn Env,
    episodes: u64,
    seed: u64,
    stochastic: bool,
    on_step: &mut dyn FnMut(&crate::env::Step),
) -> Result<Vec<EpisodeTotals>> {
    let mut rng = seeded(seed);
    let mut switch = CarFollowingSwitch::new(agent.config().backup.clone());
    let act_dim = env.spec().act_dim;
    let mut out = Vec::new();
    for episode in 0..episodes {
        switch.reset();
        let mut obs = env.reset(&mut rng)?;
        let mut tot = EpisodeTotals { episode, reward: 0.0, violations: 0, safety_cost: 0.0, reached: 0, backup_steps: 0 };
        loop {
            let policy = match switch.acting() {
                Acting::Primary => &agent.primary.policy,
                Acting::Backup => &agent.backup.policy,
            };
            let o = obs_tensor(&obs)?;
            let a = if stochastic {
                let eps = Tensor::from_vec(standard_normal_f32(&mut rng, act_dim), (1, act_dim), &Device::Cpu)?;
                policy.sample(&o, &eps)?.action
            } else {
                policy.deterministic(&o)?
            };
            let a: Vec<f64> = a.flatten_all()?.to_vec1::<f32>()?.iter().map(|&v| v as f64).collect();
            let step = env.step(&a)?;
            tot.reward += step.reward;
            tot.violations += step.violations as u64;
            tot.safety_cost += step.safety_cost;
            tot.reached += step.reached as u64;
            switch.observe(&step);
            on_step(&step);
            obs = step.obs;
            if step.done || step.terminated {
                break;
            }
        }
        tot.backup_steps = switch.backup_steps();
        out.push(tot);
    }
    Ok(out)
}

/// Evaluate a checkpoint: one JSON line per episode to `out`, and the
/// summary object (means and population standard deviations) returned.
pub fn evaluate(path: &Path, episodes: u64, seed: u64, stochastic: bool, out: &mut dyn std::io::Write) -> Result<serde_json::Value> {
    let (agent, mut env) = load_agent(path)?;
    let totals = run_episodes(&agent, env.as_mut(), episodes, seed, stochastic, &mut |_| {})?;
    for t in &totals {
        let line = serde_json::to_string(t).map_err(|e| NlbacError::json("episode", e))?;
        writeln!(out, "{line}").map_err(|e| NlbacError::io("<stdout>", e))?;
    }
    let stats = |v: Vec<f64>| {
        let n = v.len().max(1) as f64;
        let m = v.iter().sum::<f64>() / n;
        let s = (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n).sqrt();
        (m, s)
    };
    let (rm, rs) = stats(totals.iter().map(|t| t.reward).collect());
    let (vm, vs) = stats(totals.iter().map(|t| t.violations as f64).collect());
    Ok(json!({"summary": {"episodes": episodes, "seed": seed, "stochastic": stochastic,
              "reward_mean": rm, "reward_std": rs, "violations_mean": vm, "violations_std": vs}}))
}
