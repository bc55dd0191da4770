//! A learned constraint written in user code: a pessimistic pair of learned
//! barriers on Unicycle.
//!
//! `TwinBarrier` holds two of the library's [`LearnedBarrier`]s, drawn from
//! the run's generator one after the other and trained side by side on the
//! same replay batches (each with its own target), and asks the barrier
//! condition of both: `g = max(g_1, g_2) <= 0`, so the policy must satisfy
//! the more pessimistic of two independently fitted certificates (the
//! twin-critic idea applied to the barrier). It implements
//! `nlbac::constraint::Constraint` and `nlbac::constraint::LearnedConstraint`;
//! the agent initialises, trains, checkpoints and restores it without
//! knowing what it is, and nothing in the library changes.
//!
//! The example trains NLBAC on Unicycle twice from the same seed, with the
//! library's `learned_barrier` constraint set (one barrier) and with the
//! twin replacing it (the set's other settings unchanged: no backup, plain
//! CLF terms, `gamma_b` 5), and prints per run the hazard hits, the reward,
//! the goal rate and the barriers' TD loss.
//!
//! `cargo run --release --example learned_constraint -- [--episodes N] [--seed S]`
//!
//! Its test (`cargo test --release --example learned_constraint`) trains the
//! twin for two tiny episodes, checks that both barriers are in the
//! checkpoint, and that a run saved after one episode and resumed is
//! bit-identical to the uninterrupted one.

use candle_core::Tensor;
use nlbac::algo::nlbac::train::task_setup;
use nlbac::algo::nlbac::{NlbacConfig, NlbacTrainer};
use nlbac::algo::registry::resolve_config;
use nlbac::checkpoint::Checkpoint;
use nlbac::constraint::{Constraint, ConstraintBatch, ConstraintKind, LearnedBarrier, LearnedBarrierConfig, LearnedConstraint, LearnedDims, TransitionBatch};
use nlbac::nn::Init;
use nlbac::rng::SeedRng;
use nlbac::task::NlbacTaskParts;
use nlbac::{NlbacError, Result};

/// Two learned barriers; the constraint holds when it holds for both.
struct TwinBarrier {
    barriers: [LearnedBarrier; 2],
}

/// The checkpoint sub-prefixes of the two barriers.
const MEMBERS: [&str; 2] = ["first", "second"];

impl TwinBarrier {
    fn new(gamma_b: f64, cfg: LearnedBarrierConfig) -> Self {
        Self { barriers: [LearnedBarrier::new("first", gamma_b, cfg.clone()), LearnedBarrier::new("second", gamma_b, cfg)] }
    }
}

impl Constraint for TwinBarrier {
    fn name(&self) -> &str {
        "twin_barrier"
    }

    fn kind(&self) -> ConstraintKind {
        ConstraintKind::Safety
    }

    fn horizon(&self) -> usize {
        1
    }

    /// Like each barrier, it reads `pi(o'_hat)` at the predicted state.
    fn action_horizon(&self) -> usize {
        2
    }

    /// `max(g_1, g_2)` `(B, 1)`: the gradient follows the violated-most barrier.
    fn violation(&self, batch: &ConstraintBatch) -> Result<Tensor> {
        let [a, b] = &self.barriers;
        Ok(a.violation(batch)?.maximum(&b.violation(batch)?)?)
    }

    fn learned(&self) -> Option<&dyn LearnedConstraint> {
        Some(self)
    }

    fn learned_mut(&mut self) -> Option<&mut dyn LearnedConstraint> {
        Some(self)
    }
}

impl LearnedConstraint for TwinBarrier {
    fn initialize(&mut self, dims: LearnedDims, init: Init, rng: &mut SeedRng) -> Result<()> {
        self.barriers.iter_mut().try_for_each(|b| b.initialize(dims, init, rng))
    }

    /// Both TD steps; the mean of their losses.
    fn train_step(&mut self, batch: &TransitionBatch) -> Result<f32> {
        let [a, b] = &mut self.barriers;
        Ok((a.train_step(batch)? + b.train_step(batch)?) / 2.0)
    }

    fn update_targets(&self, tau: f64) -> Result<()> {
        self.barriers.iter().try_for_each(|b| b.update_targets(tau))
    }

    /// Each barrier's state under `first.` and `second.`.
    fn export_state(&self) -> Result<Vec<(String, Tensor)>> {
        let mut out = Vec::new();
        for (member, b) in MEMBERS.iter().zip(&self.barriers) {
            out.extend(b.export_state()?.into_iter().map(|(n, t)| (format!("{member}.{n}"), t)));
        }
        Ok(out)
    }

    fn import_state(&mut self, prefix: &str, ck: &Checkpoint) -> Result<()> {
        for (member, b) in MEMBERS.iter().zip(&mut self.barriers) {
            b.import_state(&format!("{prefix}.{member}"), ck)?;
        }
        Ok(())
    }
}

/// NLBAC's resolved Unicycle config for the `learned_barrier` set, with
/// `overrides` (a JSON object) laid over it.
fn learned_barrier_config(overrides: &str) -> Result<NlbacConfig> {
    let file = std::env::temp_dir().join(format!("nlbac-learned-constraint-{}.json", std::process::id()));
    let mut layer: serde_json::Value = serde_json::from_str(overrides).map_err(|e| NlbacError::json("overrides", e))?;
    layer["constraints"] = "learned_barrier".into();
    std::fs::write(&file, layer.to_string()).map_err(|e| NlbacError::io(&file, e))?;
    let resolved = resolve_config("nlbac", "unicycle", Some(&file));
    let _ = std::fs::remove_file(&file);
    NlbacConfig::from_value(&resolved?, "the learned-barrier config")
}

/// The set's parts with the twin in place of the library's barrier (the CLF stays).
fn twin_parts(cfg: &NlbacConfig) -> Result<(Box<dyn nlbac::env::Env>, NlbacTaskParts)> {
    let (env, mut parts) = task_setup("unicycle", cfg)?;
    let gamma_b = cfg.task["gamma_b"].as_f64().ok_or_else(|| NlbacError::Config("task.gamma_b missing".into()))?;
    let sizes: LearnedBarrierConfig = serde_json::from_value(cfg.task["learned_barrier"].clone()).map_err(|e| NlbacError::json("task.learned_barrier", e))?;
    let slot =
        parts.constraints.iter().position(|c| c.name() == "learned_barrier").ok_or_else(|| NlbacError::Config("the set has no learned_barrier".into()))?;
    parts.constraints[slot] = Box::new(TwinBarrier::new(gamma_b, sizes));
    Ok((env, parts))
}

/// Per-run totals over the training episodes.
#[derive(Debug, Default)]
struct Totals {
    episodes: u64,
    hazard_hits: u64,
    reward: f64,
    goals: u64,
    last_td_loss: f64,
}

/// A fresh run with the library's barrier (`twin` false) or the twin,
/// trained for `episodes` episodes.
fn train(cfg: &NlbacConfig, twin: bool, seed: u64, episodes: u64) -> Result<(NlbacTrainer, Totals)> {
    let (env, parts) = if twin { twin_parts(cfg)? } else { task_setup("unicycle", cfg)? };
    let mut trainer = NlbacTrainer::new(cfg.clone(), env, parts, seed)?;
    let totals = train_more(&mut trainer, episodes)?;
    Ok((trainer, totals))
}

fn train_more(trainer: &mut NlbacTrainer, episodes: u64) -> Result<Totals> {
    let loss_column = format!("loss_{}", trainer.agent.learned_constraint_names().join("_"));
    let mut t = Totals::default();
    for _ in 0..episodes {
        let rec = trainer.run_episode(&mut |_, _| {})?;
        t.episodes += 1;
        t.hazard_hits += rec.violations;
        t.reward += rec.reward;
        t.goals += rec.row.get("reached").and_then(|v| v.parse::<f64>().ok()).is_some_and(|r| r > 0.0) as u64;
        t.last_td_loss = rec.row.get(&loss_column).and_then(|v| v.parse().ok()).unwrap_or(f64::NAN);
        println!(
            "  episode {:>3}: reward {:8.2}, hazard hits {:4}, {loss_column} {:.4}",
            trainer.progress().episode - 1,
            rec.reward,
            rec.violations,
            t.last_td_loss
        );
    }
    Ok(t)
}

/// Command line (defaults: a short comparison at the set's full sizes).
#[derive(clap::Parser)]
struct Args {
    /// Training episodes per run.
    #[arg(long, default_value_t = 5)]
    episodes: u64,
    /// Run seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

fn main() -> std::process::ExitCode {
    match nlbac::cli::parse_args(std::env::args_os()) {
        Ok(args) => nlbac::cli::finish(compare(args)),
        Err(code) => code,
    }
}

/// Train with one barrier and with the twin, and print the table.
fn compare(Args { episodes, seed }: Args) -> Result<()> {
    let cfg = learned_barrier_config("{}")?;
    println!("NLBAC on Unicycle with a learned barrier: the library's, then a user-defined pessimistic twin; {episodes} episodes, seed {seed}.");
    let mut rows = Vec::new();
    for (label, twin) in [("learned_barrier (library)", false), ("twin_barrier (this example)", true)] {
        println!("{label}:");
        rows.push((label, train(&cfg, twin, seed, episodes)?.1));
    }
    println!("\n| constraint | hazard hits per episode | reward per episode | goal rate | TD loss, last episode |");
    println!("|---|---|---|---|---|");
    for (label, t) in rows {
        let n = t.episodes.max(1) as f64;
        println!("| {label} | {:.1} | {:.1} | {:.2} | {:.4} |", t.hazard_hits as f64 / n, t.reward / n, t.goals as f64 / n, t.last_td_loss);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::*;

    /// Save `trainer` into `dir` (created).
    fn save(trainer: &NlbacTrainer, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| NlbacError::io(dir, e))?;
        trainer.save(dir)
    }

    /// The twin trains through the unchanged agent, both barriers are saved,
    /// and a run saved after one episode and resumed with the user's parts
    /// continues bit for bit (episode rows and every checkpoint tensor).
    #[test]
    fn the_user_defined_learned_constraint_trains_and_resumes_bit_for_bit() {
        std::env::set_var("RAYON_NUM_THREADS", "1");
        let cfg = learned_barrier_config(
            r#"{"hidden": 16, "batch_size": 32, "start_steps": 150, "updates_per_step": 1, "node_batch_cap": 256,
                "node_field": {"kind": "control_affine", "f_hidden": [16], "g_hidden": [16]}, "task": {"learned_barrier": {"hidden": 16}}}"#,
        )
        .unwrap();
        let root = std::env::temp_dir().join(format!("nlbac-learned-constraint-test-{}", std::process::id()));
        let (straight, half) = (root.join("straight"), root.join("half"));

        let (mut a, first) = train(&cfg, true, 0, 1).unwrap();
        assert!(first.last_td_loss.is_finite(), "{first:?}");
        save(&a, &half).unwrap();
        let second = train_more(&mut a, 1).unwrap();
        save(&a, &straight).unwrap();

        let (env, parts) = twin_parts(&cfg).unwrap();
        let mut b = NlbacTrainer::resume(cfg.clone(), env, parts, &half).unwrap();
        let resumed = train_more(&mut b, 1).unwrap();
        assert_eq!(
            (resumed.hazard_hits, resumed.reward.to_bits(), resumed.last_td_loss.to_bits()),
            (second.hazard_hits, second.reward.to_bits(), second.last_td_loss.to_bits())
        );
        save(&b, &half).unwrap();

        let load = |dir: &Path| nlbac::checkpoint::load(&dir.join("checkpoint.safetensors")).unwrap();
        let (ck_a, ck_b) = (load(&straight), load(&half));
        for member in MEMBERS {
            let name = format!("constraint.twin_barrier.{member}.net.linear1.weight");
            assert!(ck_a.get(&name).is_some(), "checkpoint lacks {name}");
        }
        let names: Vec<&str> = ck_a.names().collect();
        assert_eq!(names, ck_b.names().collect::<Vec<_>>());
        for n in names {
            let bits = |ck: &Checkpoint| ck.get(n).unwrap().flatten_all().unwrap().to_dtype(candle_core::DType::F64).unwrap().to_vec1::<f64>().unwrap();
            assert_eq!(bits(&ck_a), bits(&ck_b), "tensor {n} differs after resuming");
        }
        let _ = std::fs::remove_dir_all(&root);
    }
}
