//! `nlbac eval` and `nlbac act`: run trained controllers from a checkpoint.
//!
//! Evaluation runs an algorithm's [`Controller`] (for NLBAC: the primary
//! policy with the backup switching rule, as in training) with deterministic
//! actions unless `--stochastic` is given. It prints one JSON line per
//! episode and returns a summary (means and population standard deviations).

use std::path::Path;

use serde_json::json;

use crate::algo::registry::load_controller;
use crate::algo::Controller;
use crate::env::{Env, Step};
use crate::error::{NlbacError, Result};
use crate::rng::seeded;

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

/// The deterministic action (for NLBAC: the primary's) for one observation.
pub fn act(path: &Path, obs: &[f64]) -> Result<Vec<f64>> {
    let (mut controller, env) = load_controller(path)?;
    let dim = env.spec().obs_dim;
    if obs.len() != dim {
        return Err(NlbacError::shape("--obs", format!("{dim} comma-separated numbers"), obs.len()));
    }
    if let Some(bad) = obs.iter().find(|v| !v.is_finite()) {
        return Err(NlbacError::NonFinite(format!("--obs contains {bad}")));
    }
    controller.reset();
    controller.act(obs, false, &mut seeded(0))
}

/// One evaluation step as [`run_episodes`] shows it to its `on_step` hook.
#[derive(Clone, Copy, Debug)]
pub struct StepView<'a> {
    /// Episode index.
    pub episode: u64,
    /// Step index within the episode (0-based).
    pub index: usize,
    /// The action applied (the backup's when it acted), in the env's units.
    pub action: &'a [f64],
    /// Whether the backup controller chose this action.
    pub by_backup: bool,
    /// What the environment returned.
    pub step: &'a Step,
}

impl StepView<'_> {
    /// The step as one JSON object: episode, step, action, the post-step
    /// state, reward, violations, safety cost, reached, backup and done
    /// (what `nlbac eval --trace` writes per line).
    pub fn to_json(&self) -> serde_json::Value {
        let s = self.step;
        json!({
            "episode": self.episode, "step": self.index, "action": self.action, "state": s.state,
            "reward": s.reward, "violations": s.violations, "safety_cost": s.safety_cost,
            "reached": s.reached, "backup": self.by_backup, "done": s.done || s.terminated,
        })
    }
}

/// Run `episodes` episodes of `controller` from env resets seeded by `seed`;
/// `on_step` sees every step (for custom metrics or a trace), `on_episode`
/// each episode's totals as soon as it ends (to stream a long evaluation).
pub fn run_episodes(
    controller: &mut dyn Controller,
    env: &mut dyn Env,
    episodes: u64,
    seed: u64,
    stochastic: bool,
    on_step: &mut dyn FnMut(&StepView) -> Result<()>,
    on_episode: &mut dyn FnMut(&EpisodeTotals) -> Result<()>,
) -> Result<Vec<EpisodeTotals>> {
    let mut rng = seeded(seed);
    let mut out = Vec::new();
    for episode in 0..episodes {
        controller.reset();
        let mut obs = env.reset(&mut rng)?;
        let mut tot = EpisodeTotals { episode, reward: 0.0, violations: 0, safety_cost: 0.0, reached: 0, backup_steps: 0 };
        for index in 0.. {
            let backup_before = controller.backup_steps();
            let a = controller.act(&obs, stochastic, &mut rng)?;
            let by_backup = controller.backup_steps() > backup_before;
            let step = env.step(&a)?;
            tot.reward += step.reward;
            tot.violations += step.violations as u64;
            tot.safety_cost += step.safety_cost;
            tot.reached += step.reached as u64;
            controller.observe(&step);
            on_step(&StepView { episode, index, action: &a, by_backup, step: &step })?;
            obs = step.obs;
            if step.done || step.terminated {
                break;
            }
        }
        tot.backup_steps = controller.backup_steps();
        on_episode(&tot)?;
        out.push(tot);
    }
    Ok(out)
}

/// Evaluate a checkpoint: one JSON line per episode to `out`, written and
/// flushed as each episode ends, and the summary object returned.
pub fn evaluate(path: &Path, episodes: u64, seed: u64, stochastic: bool, out: &mut dyn std::io::Write) -> Result<serde_json::Value> {
    evaluate_traced(path, episodes, seed, stochastic, out, None)
}

/// [`evaluate`], with every step also written to `trace` as one JSON line
/// ([`StepView::to_json`]) when given (`nlbac eval --trace FILE`: which step
/// violated what, where the backup acted).
pub fn evaluate_traced(
    path: &Path,
    episodes: u64,
    seed: u64,
    stochastic: bool,
    out: &mut dyn std::io::Write,
    mut trace: Option<(&Path, &mut dyn std::io::Write)>,
) -> Result<serde_json::Value> {
    let (mut controller, mut env) = load_controller(path)?;
    let mut write_line = |t: &EpisodeTotals| -> Result<()> {
        let line = serde_json::to_string(t).map_err(|e| NlbacError::json("episode", e))?;
        writeln!(out, "{line}").and_then(|()| out.flush()).map_err(|e| NlbacError::io("<stdout>", e))
    };
    let mut write_step = |view: &StepView| -> Result<()> {
        match trace.as_mut() {
            Some((name, w)) => writeln!(w, "{}", view.to_json()).map_err(|e| NlbacError::io(*name, e)),
            None => Ok(()),
        }
    };
    let totals = run_episodes(controller.as_mut(), env.as_mut(), episodes, seed, stochastic, &mut write_step, &mut write_line)?;
    if let Some((name, w)) = trace {
        w.flush().map_err(|e| NlbacError::io(name, e))?;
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
