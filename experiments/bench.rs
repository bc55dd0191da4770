//! Micro-benchmarks of the hot paths: an NLBAC update at batch 256 / hidden
//! 256 (critic, Lyapunov net, both policies through two NODE steps, targets;
//! no NODE training step), a NODE training step on 32768 samples (forward,
//! backward, Adam), a policy sample at batch 1 (the acting path), replay
//! sampling (a 256-row batch, and a NODE batch of 32768 rows' dynamics
//! fields), one epoch of MBPPO-Lag's dynamics-ensemble fit and one
//! ensemble sample, an update of LAC and of SAC-RCBF (both modes) at their
//! default sizes, a SAC-RCBF GP refit on 2000 labels and one filtered
//! action, one environment step, and NLBAC updates on Unicycle (batch 128)
//! and PVTOL (batch 256, three-step rollout) at their per-task defaults
//! (`--only tasks`).
//!
//! `RAYON_NUM_THREADS=1 cargo run --release --example bench -- [--reps N] [--only NAME]`
//! prints the median and the interquartile range of each, in milliseconds.

use std::time::Instant;

use candle_core::{Device, Tensor};
use nlbac::algo::lac::{LacAgent, LacConfig};
use nlbac::algo::mbppo_lag::MbppoLagConfig;
use nlbac::algo::nlbac::train::{build_agent, task_setup};
use nlbac::algo::nlbac::{NlbacConfig, UpdateInputs, UpdateNoise};
use nlbac::algo::sac::OffPolicyAgent;
use nlbac::algo::sac_rcbf::{RcbfMode, SacRcbfAgent, SacRcbfConfig};
use nlbac::buffer::{ReplayMemory, Transition, TransitionDims};
use nlbac::env::Env;
use nlbac::model::{Ensemble, EnsembleConfig, Members};
use nlbac::rcbf::layer::{SafetyLayer, SafetyLayerConfig};
use nlbac::rng::{seeded, standard_normal_f32, SeedRng};
use rand::Rng;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn quartiles(mut v: Vec<f64>) -> (f64, f64, f64) {
    v.sort_by(|a, b| a.total_cmp(b));
    let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
    (q(0.5), q(0.25), q(0.75))
}

fn time<F: FnMut() -> nlbac::Result<()>>(name: &str, reps: usize, mut f: F) -> nlbac::Result<()> {
    f()?; // warm-up
    let mut t = Vec::with_capacity(reps);
    for _ in 0..reps {
        let s = Instant::now();
        f()?;
        t.push(s.elapsed().as_secs_f64() * 1e3);
    }
    let (med, q1, q3) = quartiles(t);
    println!("{name:<42} median {med:9.3} ms   IQR [{q1:.3}, {q3:.3}]   (n = {reps})");
    Ok(())
}

/// A memory filled with `n` transitions of a rollout with uniformly random
/// actions in the env's action box (f32 draws, entry by entry).
fn filled_memory(env: &mut dyn Env, n: usize, rng: &mut SeedRng) -> nlbac::Result<ReplayMemory> {
    let s = env.spec().clone();
    let mut mem = ReplayMemory::new(TransitionDims { obs: s.obs_dim, act: s.act_dim, lyapunov: s.lyapunov_dim }, n);
    let mut obs = env.reset(rng)?;
    for _ in 0..n {
        let u: Vec<f32> = (0..s.act_dim).map(|j| rng.random_range(s.action_low[j] as f32..s.action_high[j] as f32)).collect();
        let k = env.steps() as f64;
        let step = env.step(&u.iter().map(|&v| v as f64).collect::<Vec<_>>())?;
        mem.push(&Transition::from_step(&obs, &u, &step, k, s.dt, 1.0))?;
        obs = if step.done || step.terminated { env.reset(rng)? } else { step.obs };
    }
    Ok(mem)
}

/// One NLBAC update on Unicycle and on PVTOL with each task's per-task
/// defaults (its batch size; PVTOL's three-step rollout through the policy
/// with the pilot's law, and its backup trained every 20th update), NODE
/// steps left out as in the car-following line.
fn other_task_updates(reps: usize) -> nlbac::Result<()> {
    for task in ["unicycle", "pvtol"] {
        let cfg = NlbacConfig::from_value(&nlbac::algo::registry::resolve_config("nlbac", task, None)?, task)?;
        let (batch_size, act_dim) = (cfg.batch_size, nlbac::env::make_env(task)?.spec().act_dim);
        let (mut env, parts) = task_setup(task, &cfg)?;
        let mut rng = seeded(0);
        let (mut agent, _, _) = build_agent(cfg, env.as_ref(), parts, &mut rng)?;
        let memory = filled_memory(env.as_mut(), 4096, &mut rng)?;
        let batch = memory.gather(&memory.sample_indices(&mut rng, batch_size)?)?;
        let label = format!("nlbac update, {task} (batch {batch_size}, no NODE step)");
        time(&label, reps, || {
            if agent.node_step_due() {
                agent.updates += 1;
            }
            let noise = UpdateNoise::draw(&mut rng, batch_size, act_dim, agent.rollout_draws())?;
            agent.update(&UpdateInputs { batch: &batch, node_batch: None, noise: &noise }).map(|_| ())
        })?;
    }
    Ok(())
}

/// Command line.
#[derive(clap::Parser)]
struct Args {
    /// Repetitions per benchmark (after one warm-up call; fewer for the slow ones).
    #[arg(long, default_value_t = 30, value_parser = clap::value_parser!(u64).range(1..))]
    reps: u64,
    /// Run only the benchmarks whose group name contains this
    /// (update, tasks, node, policy, sample, ensemble, lac, sac-rcbf, env).
    #[arg(long)]
    only: Option<String>,
}

fn main() -> std::process::ExitCode {
    nlbac::allocator::keep_freed_memory();
    match nlbac::cli::parse_args(std::env::args_os()) {
        Ok(args) => nlbac::cli::finish(bench(args)),
        Err(code) => code,
    }
}

fn bench(Args { reps, only }: Args) -> nlbac::Result<()> {
    let reps = reps as usize;
    let run = |name: &str| only.as_deref().is_none_or(|o| name.contains(o));

    let cfg = NlbacConfig::default();
    let (mut env, parts) = task_setup("car-following", &cfg)?;
    let mut rng = seeded(0);
    let (mut agent, _, _) = build_agent(cfg, env.as_ref(), parts, &mut rng)?;
    let memory = filled_memory(env.as_mut(), 32768, &mut rng)?;
    let batch = memory.gather(&memory.sample_indices(&mut rng, 256)?)?;
    let node_batch = memory.gather_dynamics(&memory.sample_indices(&mut rng, 32768)?)?;
    println!("RAYON_NUM_THREADS={}", std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "unset".into()));
    println!("numerics: {:?}", nlbac::provenance::Numerics::current());

    if run("update") {
        time("nlbac update (batch 256, no NODE step)", reps, || {
            if agent.node_step_due() {
                agent.updates += 1;
            }
            let noise = UpdateNoise::draw(&mut rng, 256, 1, agent.rollout_draws())?;
            agent.update(&UpdateInputs { batch: &batch, node_batch: None, noise: &noise }).map(|_| ())
        })?;
    }
    if run("tasks") {
        other_task_updates(reps)?;
    }
    if run("node") {
        time("NODE training step (32768 samples)", reps.min(20), || agent.node_step(&node_batch).map(|_| ()))?;
    }
    if run("policy") {
        let obs = Tensor::from_vec(vec![0.3f32; 10], (1, 10), &Device::Cpu)?;
        time("policy sample, batch 1 (acting)", reps * 10, || {
            let eps = Tensor::from_vec(standard_normal_f32(&mut rng, 1), (1, 1), &Device::Cpu)?;
            agent.primary.actor.policy.sample(&obs, &eps).map(|_| ())
        })?;
    }
    if run("sample") {
        time("replay sample + gather (256 of 32768)", reps * 10, || {
            let idx = memory.sample_indices(&mut rng, 256)?;
            memory.gather(&idx).map(|_| ())
        })?;
        time("NODE batch sample + gather (32768 of 32768, dynamics fields)", reps, || {
            let idx = memory.sample_indices(&mut rng, 32768)?;
            memory.gather_dynamics(&idx).map(|_| ())
        })?;
    }
    if run("ensemble") {
        // MBPPO-Lag's dynamics ensemble as Fig. 1's runs use it (8 members,
        // 4 x 128, car following's 12 inputs and 10 targets): one epoch of a
        // fit on 3200 rows (2560 train = 10 minibatches of 256, 640 holdout),
        // and one imagined step of 20 parallel rollouts.
        let ecfg = EnsembleConfig { max_epochs_per_fit: 1, ..MbppoLagConfig::default().model };
        let mut model = Ensemble::new(&ecfg, 12, 10, &mut rng)?;
        let x: Vec<f32> = (0..3200 * 12).map(|_| rng.random_range(-1.0..1.0f32)).collect();
        let y: Vec<f32> = (0..3200 * 10).map(|_| rng.random_range(-0.1..0.1f32)).collect();
        time("ensemble fit, 1 epoch (2560 train + 640 holdout rows)", reps.min(10), || model.fit(&x, &y, &mut rng).map(|_| ()))?;
        time("ensemble sample (20 rows, all 8 members)", reps * 10, || model.sample(&x[..20 * 12], Members::RandomElite, &mut rng).map(|_| ()))?;
    }
    if run("lac") {
        let mut lac = LacAgent::new(LacConfig::default(), env.as_ref(), &mut rng)?;
        time("lac update (batch 256, [64, 64, 16] critic)", reps, || lac.update(&memory, &mut rng).map(|_| ()))?;
    }
    if run("sac-rcbf") {
        for mode in [RcbfMode::Baseline, RcbfMode::Diff] {
            let mut cfg = SacRcbfConfig { mode, ..SacRcbfConfig::default() };
            cfg.safety.gp_capacity = 2000;
            let mut agent = SacRcbfAgent::new(cfg, env.as_ref(), &mut rng)?;
            let label = match mode {
                RcbfMode::Baseline => "sac-rcbf update, baseline (batch 256)",
                RcbfMode::Diff => "sac-rcbf update, diff, GP prior (batch 256)",
            };
            time(label, reps, || agent.update(&memory, &mut rng).map(|_| ()))?;
        }
        // The GP on 2000 labels of a random-action rollout: one refit
        // (eigendecomposition + noise fits) and one filtered action.
        let model = nlbac::task::lookup("car-following")?.robust_cbf(&serde_json::json!({}))?;
        let mut layer = SafetyLayer::new(SafetyLayerConfig { label_every: 1, ..SafetyLayerConfig::default() }, model, &[-3.0], &[3.0])?;
        env.reset(&mut rng)?;
        for _ in 0..1999 {
            let (x, t) = (env.state().to_vec(), env.time());
            let u = rng.random_range(-3.0..3.0);
            let step = env.step(&[u])?;
            layer.add_label(&x, &[u], &step.state, t, 0.02)?;
            if step.done {
                env.reset(&mut rng)?;
            }
        }
        let (x, t) = (env.state().to_vec(), env.time());
        let step = env.step(&[0.0])?;
        let mut refit = layer.clone();
        time("sac-rcbf GP refit (2000 labels, 10 dims)", reps.min(5), || {
            refit = layer.clone();
            refit.add_label(&x, &[0.0], &step.state, t, 0.02).map(|_| ())
        })?;
        time("sac-rcbf filtered action (GP 2000 + QP)", reps * 10, || refit.filter(&x, &[1.0]).map(|_| ()))?;
    }
    if run("env") {
        env.reset(&mut rng)?;
        time("env step (x1000)", reps, || {
            for _ in 0..1000 {
                if env.step(&[0.1])?.done {
                    env.reset(&mut rng)?;
                }
            }
            Ok(())
        })?;
    }
    Ok(())
}
