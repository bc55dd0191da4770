//! A constraint the library does not ship, added from user code: a speed
//! limit `v4 <= 4.5 m/s` on the robot car, as a relative-degree-1 CBF.
//!
//! The barrier is `h(x) = v_max - v4` (state index 7), and the discrete-time
//! CBF condition over one NODE-predicted step is
//! `h(x1) - h(x) + gamma h(x) >= 0`, i.e. `g = -(h(x1) - (1 - gamma) h(x)) <= 0`.
//! `SpeedLimit` implements `nlbac::constraint::Constraint` directly; nothing
//! in the library changes. It is a safety constraint, so the backup
//! controller keeps it too.
//!
//! The example trains NLBAC twice from the same seed — with the default
//! car-following constraints, and with the speed limit added — and reports
//! how often `v4 > 4.5` during training and in deterministic evaluation.
//!
//! `cargo run --release --example custom_constraint -- [--episodes N] [--eval-episodes M] [--seed S]`

use candle_core::Tensor;
use nlbac::algo::nlbac::train::default_constraints;
use nlbac::algo::nlbac::{NlbacConfig, NlbacController, NlbacTrainer};
use nlbac::cli::eval::run_episodes;
use nlbac::constraint::{Constraint, ConstraintBatch, ConstraintKind};
use nlbac::env::make_env;
use nlbac::Result;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// `v4 <= v_max` as a relative-degree-1 discrete-time CBF.
struct SpeedLimit {
    v_max: f64,
    gamma: f64,
}

impl SpeedLimit {
    /// `h(x) = v_max - v4`, `(B, 1)`.
    fn h(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.narrow(1, 7, 1)?.affine(-1.0, self.v_max)?)
    }
}

impl Constraint for SpeedLimit {
    fn name(&self) -> &str {
        "speed_limit_v4"
    }

    fn kind(&self) -> ConstraintKind {
        ConstraintKind::Safety
    }

    fn horizon(&self) -> usize {
        1
    }

    fn violation(&self, batch: &ConstraintBatch) -> Result<Tensor> {
        let h0 = self.h(batch.state(0)?)?.detach();
        let h1 = self.h(batch.state(1)?)?;
        // g = -(h1 - h0 + gamma h0) <= 0 is satisfied.
        Ok((h1 - h0.affine(1.0 - self.gamma, 0.0)?)?.neg()?)
    }
}

const V_MAX: f64 = 4.5;

/// Train one run and count speed-limit exceedances (steps with v4 > 4.5).
fn run(label: &str, with_limit: bool, seed: u64, episodes: u64, eval_episodes: u64) -> Result<(u64, u64, u64, u64)> {
    let cfg = NlbacConfig::default();
    let mut constraints = default_constraints("car-following", &cfg)?;
    if with_limit {
        constraints.push(Box::new(SpeedLimit { v_max: V_MAX, gamma: cfg.gamma_b }));
    }
    let mut trainer = NlbacTrainer::new(cfg, make_env("car-following")?, constraints, seed)?;
    let (mut train_over, mut train_steps) = (0u64, 0u64);
    for _ in 0..episodes {
        let rec = trainer.run_episode_observed(&mut |_, _| {}, &mut |step| {
            train_steps += 1;
            train_over += (step.state[7] > V_MAX) as u64;
        })?;
        println!("  [{label}] episode {:>3}: reward {:8.2}, violations {:4}", trainer.episode - 1, rec.reward, rec.violations);
    }
    let (mut eval_over, mut eval_steps) = (0u64, 0u64);
    let mut env = make_env("car-following")?;
    run_episodes(&mut NlbacController::new(&trainer.agent), env.as_mut(), eval_episodes, 1000 + seed, false, &mut |step| {
        eval_steps += 1;
        eval_over += (step.state[7] > V_MAX) as u64;
    })?;
    Ok((train_over, train_steps, eval_over, eval_steps))
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let arg = |flag: &str, default: u64| -> u64 {
        args.iter().position(|a| a == flag).and_then(|i| args.get(i + 1)).and_then(|v| v.parse().ok()).unwrap_or(default)
    };
    let (episodes, eval_episodes, seed) = (arg("--episodes", 10), arg("--eval-episodes", 5), arg("--seed", 0));
    println!("Speed limit v4 <= {V_MAX} m/s as a user-defined relative-degree-1 CBF; {episodes} training episodes, seed {seed}.");
    let mut rows = Vec::new();
    for (label, with_limit) in [("without limit", false), ("with limit", true)] {
        rows.push((label, run(label, with_limit, seed, episodes, eval_episodes)?));
    }
    println!("\n| constraints | steps with v4 > {V_MAX} in training | in deterministic evaluation ({eval_episodes} episodes) |");
    println!("|---|---|---|");
    for (label, (to, ts, eo, es)) in rows {
        println!(
            "| {label} | {to} of {ts} ({:.1} %) | {eo} of {es} ({:.1} %) |",
            100.0 * to as f64 / ts.max(1) as f64,
            100.0 * eo as f64 / es.max(1) as f64
        );
    }
    Ok(())
}
