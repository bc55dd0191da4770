//! A constraint the library does not ship, added from user code: a speed
//! limit `v4 <= v_max` on the robot car (2.0 m/s by default), as a
//! relative-degree-1 CBF.
//!
//! The barrier is `h(x) = v_max - v4` (state index 7), and the discrete-time
//! CBF condition over one NODE-predicted step is
//! `h(x1) - h(x) + gamma h(x) >= 0`, i.e. `g = -(h(x1) - (1 - gamma) h(x)) <= 0`.
//! `SpeedLimit` implements `nlbac::constraint::Constraint` directly; nothing
//! in the library changes. It is a safety constraint, so the backup
//! controller keeps it too.
//!
//! The example trains NLBAC twice from the same seed (with the default
//! car-following constraints, and with the speed limit added) and reports
//! how often `v4 > v_max` during training and in deterministic evaluation.
//!
//! `cargo run --release --example custom_constraint -- [--episodes N] [--eval-episodes M] [--seed S] [--v-max V]`
//!
//! The default limit binds: without it the policy drives above 2 m/s in a
//! quarter of its evaluation steps (a limit of 4.5 m/s, the first choice,
//! never bound: 0 % of steps above it either way). Made by `cargo run
//! --release --example custom_constraint -- --v-max 2.0` (10 training
//! episodes, 5 evaluation episodes, seed 0) at commit 407a3a5, where 2.0 was
//! not yet the default, on an AMD EPYC (AVX2), one thread:
//!
//! | constraints | steps with v4 > 2 in training | in deterministic evaluation (5 episodes) | max v4 in training / evaluation (m/s) | evaluation reward per episode |
//! |---|---|---|---|---|
//! | without limit | 948 of 3000 (31.6 %) | 393 of 1500 (26.2 %) | 4.07 / 2.94 | 68.41 |
//! | with limit | 791 of 3000 (26.4 %) | 86 of 1500 (5.7 %) | 3.74 / 2.94 | 77.07 |
//!
//! The steps still above the limit are almost all each episode's first
//! ones: `v4` is 3 m/s at reset, and braking at the actuator limit (3 m/s^2,
//! 0.02 s steps) leaves it above 2 m/s for the first 16 steps, so at least
//! 80 of the 86 evaluation steps above the limit cannot be avoided. The training counts include the first episode's random
//! warm-up actions, the same in both runs. The example's test
//! (`cargo test --release --example custom_constraint`) trains 3 episodes
//! with and without the limit and fails unless the limit lowers the steps
//! above it, in training and in evaluation.

use candle_core::Tensor;
use nlbac::algo::nlbac::train::task_setup;
use nlbac::algo::nlbac::{NlbacConfig, NlbacController, NlbacTrainer};
use nlbac::cli::eval::run_episodes;
use nlbac::constraint::{Constraint, ConstraintBatch, ConstraintKind};
use nlbac::task::car_following::CarFollowingParams;
use nlbac::Result;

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

/// Exceedance counts of one run: steps over the limit and steps in total, in
/// training and in evaluation, the largest `v4` seen in each (m/s) and the
/// summed evaluation reward.
struct Counts {
    train_over: u64,
    train_steps: u64,
    eval_over: u64,
    eval_steps: u64,
    train_max_v4: f64,
    eval_max_v4: f64,
    eval_reward: f64,
}

/// Train one run and count speed-limit exceedances (steps with `v4 > v_max`).
fn run(label: &str, v_max: Option<f64>, limit: f64, seed: u64, episodes: u64, eval_episodes: u64) -> Result<Counts> {
    let cfg = NlbacConfig::default();
    let (env, mut parts) = task_setup("car-following", &cfg)?;
    if let Some(v_max) = v_max {
        parts.constraints.push(Box::new(SpeedLimit { v_max, gamma: CarFollowingParams::default().gamma_b }));
    }
    let mut trainer = NlbacTrainer::new(cfg.clone(), env, parts, seed)?;
    let mut c = Counts {
        train_over: 0,
        train_steps: 0,
        eval_over: 0,
        eval_steps: 0,
        train_max_v4: f64::NEG_INFINITY,
        eval_max_v4: f64::NEG_INFINITY,
        eval_reward: 0.0,
    };
    for _ in 0..episodes {
        let rec = trainer.run_episode_observed(&mut |_, _| {}, &mut |step| {
            c.train_steps += 1;
            c.train_over += (step.state[7] > limit) as u64;
            c.train_max_v4 = c.train_max_v4.max(step.state[7]);
        })?;
        println!("  [{label}] episode {:>3}: reward {:8.2}, violations {:4}", trainer.progress().episode - 1, rec.reward, rec.violations);
    }
    let (mut env, parts) = task_setup("car-following", &cfg)?;
    run_episodes(
        &mut NlbacController::new(&trainer.agent, parts.switch),
        env.as_mut(),
        eval_episodes,
        1000 + seed,
        false,
        &mut |view| {
            let step = view.step;
            c.eval_steps += 1;
            c.eval_over += (step.state[7] > limit) as u64;
            c.eval_max_v4 = c.eval_max_v4.max(step.state[7]);
            c.eval_reward += step.reward;
            Ok(())
        },
        &mut |_| Ok(()),
    )?;
    Ok(c)
}

/// Command line (defaults: the committed table of the module docs).
#[derive(clap::Parser)]
struct Args {
    /// Training episodes per run.
    #[arg(long, default_value_t = 10)]
    episodes: u64,
    /// Deterministic evaluation episodes after training.
    #[arg(long, default_value_t = 5)]
    eval_episodes: u64,
    /// Run seed (evaluation seeds start at 1000 + seed).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The speed limit on v4, m/s.
    #[arg(long, default_value_t = 2.0)]
    v_max: f64,
}

fn main() -> std::process::ExitCode {
    match nlbac::cli::parse_args(std::env::args_os()) {
        Ok(args) => nlbac::cli::finish(compare(args)),
        Err(code) => code,
    }
}

/// Train with and without the limit and print the table.
fn compare(Args { episodes, eval_episodes, seed, v_max }: Args) -> Result<()> {
    println!("Speed limit v4 <= {v_max} m/s as a user-defined relative-degree-1 CBF; {episodes} training episodes, seed {seed}.");
    let mut rows = Vec::new();
    for (label, limit) in [("without limit", None), ("with limit", Some(v_max))] {
        rows.push((label, run(label, limit, v_max, seed, episodes, eval_episodes)?));
    }
    println!("\n| constraints | steps with v4 > {v_max} in training | in deterministic evaluation ({eval_episodes} episodes) | max v4 in training / evaluation (m/s) | evaluation reward per episode |");
    println!("|---|---|---|---|---|");
    let pct = |a: u64, b: u64| 100.0 * a as f64 / b.max(1) as f64;
    for (label, c) in rows {
        println!(
            "| {label} | {} of {} ({:.1} %) | {} of {} ({:.1} %) | {:.2} / {:.2} | {:.2} |",
            c.train_over,
            c.train_steps,
            pct(c.train_over, c.train_steps),
            c.eval_over,
            c.eval_steps,
            pct(c.eval_over, c.eval_steps),
            c.train_max_v4,
            c.eval_max_v4,
            c.eval_reward / eval_episodes.max(1) as f64
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::run;

    /// The limit must change what the policy does: fewer steps above it, in
    /// training and in deterministic evaluation (3 training episodes: 725
    /// and 61 steps above 2 m/s without the limit, 657 and 38 with it, when
    /// this test was written).
    #[test]
    fn the_speed_limit_lowers_the_steps_above_it() {
        std::env::set_var("RAYON_NUM_THREADS", "1");
        let (episodes, eval_episodes, v_max) = (3, 2, 2.0);
        let without = run("without limit", None, v_max, 0, episodes, eval_episodes).unwrap();
        let with = run("with limit", Some(v_max), v_max, 0, episodes, eval_episodes).unwrap();
        assert_eq!((without.train_steps, with.train_steps), (900, 900));
        assert!(with.train_over < without.train_over, "training: {} steps above with the limit, {} without", with.train_over, without.train_over);
        assert!(with.eval_over < without.eval_over, "evaluation: {} steps above with the limit, {} without", with.eval_over, without.eval_over);
    }
}
