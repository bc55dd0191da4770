//! A task the library does not ship, written entirely in user code and
//! trained with NLBAC through the public API: a double integrator that must
//! reach a target next to a wall.
//!
//! - State `x = [p, v]` (m, m/s), observed as is; action `a` in `[-1, 1]`
//!   m/s²; one explicit Euler step of `dt = 0.1` s (`p += dt v; v += dt a`);
//!   100 steps per episode; reset `p ~ U(-2, -1)`, `v = 0`.
//! - Target `p* = 1`, wall `p <= p_max = 1.25`. Reward `-|p - p*| - a² /
//!   10`, plus 1 while `|p - p*| < 0.1` (the goal region); the Lyapunov stage
//!   cost is `|p - p*|`; a violation is `p > p_max`, its safety cost `p - p_max`.
//! - NLBAC's constraints: the wall as a relative-degree-2 CBF `h = p_max - p`
//!   (gain `gamma_b`), and a CLF with rate `beta` on the learned Lyapunov net
//!   of `[p - p*, v]`. No backup switching rule ([`NeverSwitch`]).
//!
//! The task is registered under `double-integrator` ([`nlbac::task::register`]);
//! from then on every entry point takes it by name: `run_train`, `evaluate`,
//! `act`, `replay` and the whole command line ([`nlbac::cli::main_from`]).
//!
//! `cargo run --release --example custom_task` trains 30 episodes and
//! evaluates them against the untrained policy; `cargo run --release
//! --example custom_task -- nlbac train --env double-integrator --out DIR`
//! (or any other `nlbac` subcommand after `--`) runs the command line with
//! the task registered. `cargo test --release --example custom_task` runs its
//! test.

use std::path::Path;
use std::sync::Arc;

use candle_core::Tensor;
use nlbac::algo::nlbac::NeverSwitch;
use nlbac::constraint::{Clf, HighOrderCbf};
use nlbac::env::signals::check_vector;
use nlbac::env::{Env, EnvSpec, EpisodeClock, Signals, Step, TransitionSignals};
use nlbac::task::{MaskConvention, NlbacTaskParts, ScaleMap, Task};
use nlbac::{NlbacError, Result};
use rand::Rng;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

/// The task's CLI name.
const NAME: &str = "double-integrator";
/// Control interval, seconds.
const DT: f64 = 0.1;
/// Episode length in steps.
const MAX_STEPS: usize = 100;
/// Target position, metres.
const TARGET: f64 = 1.0;
/// The wall: positions above it are violations, metres.
const WALL: f64 = 1.25;
/// Half-width of the goal region around the target, metres.
const GOAL_TOLERANCE: f64 = 0.1;

/// Reward and costs of the transition into `next = [p, v]` with action `a`.
fn signals_of(a: f64, next: &[f64]) -> Signals {
    let distance = (next[0] - TARGET).abs();
    let reached = distance < GOAL_TOLERANCE;
    let over = next[0] - WALL;
    Signals {
        reward: -distance - a * a / 10.0 + if reached { 1.0 } else { 0.0 },
        lyapunov_cost: distance,
        safety_cost: over.max(0.0),
        violations: (over > 0.0) as u32,
        reached,
        terminated: false,
    }
}

/// The Lyapunov net's input `[p - p*, v]`.
fn lyapunov_input(x: &[f64]) -> Vec<f64> {
    vec![x[0] - TARGET, x[1]]
}

/// The double-integrator environment.
struct DoubleIntegrator {
    spec: EnvSpec,
    state: Vec<f64>,
    clock: EpisodeClock,
}

impl DoubleIntegrator {
    fn new() -> Self {
        let spec = EnvSpec {
            name: NAME,
            state_dim: 2,
            obs_dim: 2,
            act_dim: 1,
            action_low: vec![-1.0],
            action_high: vec![1.0],
            dt: DT,
            max_steps: MAX_STEPS,
            lyapunov_dim: 2,
        };
        Self { spec, state: vec![-1.5, 0.0], clock: EpisodeClock::default() }
    }
}

impl Env for DoubleIntegrator {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, rng: &mut dyn rand::RngCore) -> Result<Vec<f64>> {
        let p = rng.random_range(-2.0..-1.0);
        self.reset_to(&[p, 0.0], 0.0)
    }

    fn reset_to(&mut self, state: &[f64], t: f64) -> Result<Vec<f64>> {
        check_vector("double-integrator state", state, 2)?;
        self.clock = EpisodeClock::starting_at("double-integrator reset time", t)?;
        self.state = state.to_vec();
        Ok(self.state.clone())
    }

    fn step(&mut self, action: &[f64]) -> Result<Step> {
        check_vector("double-integrator action", action, 1)?;
        let before = lyapunov_input(&self.state);
        let (p, v) = (self.state[0], self.state[1]);
        self.state = vec![p + DT * v, v + DT * action[0]];
        self.clock.tick(DT);
        let s = signals_of(action[0], &self.state);
        Ok(Step {
            obs: self.state.clone(),
            state: self.state.clone(),
            reward: s.reward,
            lyapunov_cost: s.lyapunov_cost,
            safety_cost: s.safety_cost,
            violations: s.violations,
            reached: s.reached,
            done: self.clock.time_limit_reached(MAX_STEPS),
            terminated: false,
            barrier_signal: 0.0,
            lyapunov_input_before: before,
            lyapunov_input_after: lyapunov_input(&self.state),
        })
    }

    fn state(&self) -> &[f64] {
        &self.state
    }

    fn clock(&self) -> &EpisodeClock {
        &self.clock
    }

    fn state_to_obs(&self, state: &[f64]) -> Vec<f64> {
        state.to_vec()
    }

    fn obs_to_state(&self, obs: &[f64]) -> Vec<f64> {
        obs.to_vec()
    }

    fn state_to_obs_f32(&self, state: &[f32]) -> Vec<f32> {
        state.to_vec()
    }

    fn obs_to_state_f32(&self, obs: &[f32]) -> Vec<f32> {
        obs.to_vec()
    }
}

impl TransitionSignals for DoubleIntegrator {
    fn signals(&self, _state: &[f64], action: &[f64], next_state: &[f64]) -> Result<Signals> {
        check_vector("action", action, 1)?;
        check_vector("next state", next_state, 2)?;
        Ok(signals_of(action[0], next_state))
    }
}

/// NLBAC's task parameters (the `task` section of its config).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct Params {
    /// Class-K gain of both levels of the wall CBF, in (0, 1].
    gamma_b: f64,
    /// CLF decrease rate, in (0, 1].
    clf_beta: f64,
}

impl Default for Params {
    fn default() -> Self {
        Self { gamma_b: 0.3, clf_beta: 0.1 }
    }
}

/// The task: the environment, its NLBAC parts, its per-task defaults.
struct DoubleIntegratorTask;

impl Task for DoubleIntegratorTask {
    fn name(&self) -> &str {
        NAME
    }

    fn make_env(&self) -> Result<Box<dyn Env>> {
        Ok(Box::new(DoubleIntegrator::new()))
    }

    fn signals(&self) -> Result<Box<dyn TransitionSignals>> {
        Ok(Box::new(DoubleIntegrator::new()))
    }

    fn algo_defaults(&self, algo: &str) -> Value {
        match algo {
            // A small system: small networks, short warm-up, small batches.
            "nlbac" => json!({
                "hidden": 64,
                "node_hidden": [32, 32],
                "batch_size": 64,
                "start_steps": 100,
                "updates_per_step": 1,
                "task": Params::default(),
            }),
            _ => json!({}),
        }
    }

    fn nlbac_parts(&self, params: &Value, _spec: &EnvSpec) -> Result<NlbacTaskParts> {
        let p: Params = serde_json::from_value(params.clone()).map_err(|e| NlbacError::json("double-integrator task section", e))?;
        for (name, v) in [("gamma_b", p.gamma_b), ("clf_beta", p.clf_beta)] {
            if !(v > 0.0 && v <= 1.0) {
                return Err(NlbacError::Config(format!("task.{name}: must lie in (0, 1], got {v}")));
            }
        }
        let wall = Arc::new(|x: &Tensor| Ok(x.narrow(1, 0, 1)?.affine(-1.0, WALL)?));
        Ok(NlbacTaskParts {
            constraints: vec![Box::new(HighOrderCbf::new("wall", 2, p.gamma_b, wall)), Box::new(Clf::new("clf", vec![0, 1], p.clf_beta))],
            switch: Box::new(NeverSwitch),
            state_map: Box::new(ScaleMap::new(&[1.0, 1.0])?),
            masks: MaskConvention::Terminal,
        })
    }
}

/// Register the task once per process (later calls are no-ops).
fn register() -> Result<()> {
    if !nlbac::task::names().iter().any(|n| n == NAME) {
        nlbac::task::register(Arc::new(DoubleIntegratorTask))?;
    }
    Ok(())
}

/// Mean reward, mean final distance to the target (m) and violations per
/// episode of the deterministic controller of `checkpoint` over `episodes`
/// episodes (the controller and its environment rebuilt from the file alone).
fn evaluate(checkpoint: &Path, episodes: u64) -> Result<(f64, f64, f64)> {
    let (mut controller, mut env) = nlbac::algo::registry::load_controller(checkpoint)?;
    let mut final_distance = 0.0;
    let totals = nlbac::cli::eval::run_episodes(
        controller.as_mut(),
        env.as_mut(),
        episodes,
        7,
        false,
        &mut |view| {
            if view.step.done {
                final_distance += (view.step.state[0] - TARGET).abs();
            }
            Ok(())
        },
        &mut |_| Ok(()),
    )?;
    let n = totals.len().max(1) as f64;
    let reward = totals.iter().map(|t| t.reward).sum::<f64>() / n;
    let violations = totals.iter().map(|t| t.violations as f64).sum::<f64>() / n;
    Ok((reward, final_distance / n, violations))
}

/// Train `episodes` episodes of NLBAC on the task into `out` (checkpointing
/// after episode 0 as well, to evaluate the untrained policy).
fn train(out: &Path, episodes: u64, seed: u64) -> Result<()> {
    let opts = |episodes: u64| nlbac::cli::train::TrainOptions {
        algo: "nlbac".into(),
        env: NAME.into(),
        seed,
        episodes,
        out: out.to_path_buf(),
        config: None,
        resume: true,
        force: false,
        checkpoint_every: 1,
        progress: false,
    };
    nlbac::cli::train::run_train(&opts(episodes))?;
    Ok(())
}

fn main() -> std::process::ExitCode {
    if let Err(e) = register() {
        return nlbac::cli::finish(Err(e));
    }
    let args: Vec<String> = std::env::args().collect();
    if args.len() > 1 {
        // `-- nlbac <subcommand> ...`: the command line with the task registered.
        return nlbac::cli::main_from(args.into_iter().skip(1));
    }
    nlbac::cli::finish(demo())
}

/// Train, then compare the trained controller with the untrained one.
fn demo() -> Result<()> {
    let dir = std::env::temp_dir().join(format!("nlbac-custom-task-{}", std::process::id()));
    let episodes = 30;
    train(&dir, 1, 0)?;
    let untrained = evaluate(&dir.join("checkpoint.safetensors"), 5)?;
    train(&dir, episodes, 0)?;
    let trained = evaluate(&dir.join("checkpoint.safetensors"), 5)?;
    println!("| policy | mean reward | mean final |p - p*| (m) | violations per episode |");
    println!("|---|---|---|---|");
    for (label, (r, d, v)) in [("after 1 episode", untrained), (&format!("after {episodes} episodes") as &str, trained)] {
        println!("| {label} | {r:.2} | {d:.3} | {v:.2} |");
    }
    println!("run directory: {}", dir.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The user-defined task trains and evaluates through the library's entry
    /// points with no library edit, and NLBAC learns on it: after 20
    /// episodes the deterministic controller ends much closer to the target
    /// and earns much more than the policy after one (warm-up) episode.
    #[test]
    fn a_task_written_outside_the_library_trains_and_learns() {
        register().unwrap();
        let dir = std::env::temp_dir().join(format!("nlbac-custom-task-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        train(&dir, 1, 0).unwrap();
        let (r0, d0, _) = evaluate(&dir.join("checkpoint.safetensors"), 3).unwrap();
        train(&dir, 20, 0).unwrap();
        let (r1, d1, v1) = evaluate(&dir.join("checkpoint.safetensors"), 3).unwrap();
        eprintln!("untrained: reward {r0:.3}, final distance {d0:.3}; trained: reward {r1:.3}, final distance {d1:.3}, violations {v1}");
        assert!(d1 < 0.25 * d0, "the trained controller ends nearer the target: {d1} vs {d0}");
        assert!(r1 > 0.5 * r0, "and earns more (rewards are negative): {r1} vs {r0}");
        // The config written for the run holds the task's per-task defaults.
        let cfg: Value = serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
        assert_eq!(cfg["task"]["gamma_b"], 0.3);
        assert_eq!(cfg["target_entropy"], -1.0);
        // `act` and `replay` take the task by name too.
        let a = nlbac::cli::eval::act(&dir.join("checkpoint.safetensors"), &[0.0, 0.0]).unwrap();
        assert!(a.len() == 1 && a[0].abs() <= 1.0);
        let input = dir.join("replay.json");
        std::fs::write(&input, r#"{"initial_state": [0.0, 1.0], "t0": 0.0, "actions": [[0.5], [0.5]]}"#).unwrap();
        let mut out = Vec::new();
        nlbac::env::replay::run_replay(NAME, &input, &mut out).unwrap();
        let last: Value = serde_json::from_str(String::from_utf8(out).unwrap().lines().last().unwrap()).unwrap();
        assert!((last["state"][0].as_f64().unwrap() - 0.205).abs() < 1e-12, "{last}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
