//! Our side of the loop-level comparison with the authors' NLBAC code
//! (`experiments/loop_parity/README.md`): train NLBAC on car following for a
//! few episodes with a [`LoopTrace`] set, and write what the authors' loop
//! needs to run on the same random numbers.
//!
//! `cargo run --release --example loop_parity -- --out DIR [--episodes 3] [--seed 0] [--config FILE]`
//!
//! Writes into `DIR`:
//! - `init/checkpoint.safetensors`: the agent before any step (the initial
//!   weights, under the authors' module names; `run_theirs.py` loads them);
//! - `tape.jsonl`: every draw of the loop ([`nlbac::algo::nlbac::trace`]);
//! - `ours.jsonl`: every step and update of the loop;
//! - `config.json` (the resolved NLBAC config) and `run.json` (command,
//!   commit, machine).
//!
//! The config defaults to the task's defaults with `node_time: "reference"`
//! (the NODE memory's time input of the authors' loop, one step later than
//! the primary memory's; see `paper/NOTES.md`), so that the loops differ in
//! nothing that is a documented choice.

use std::path::PathBuf;

use nlbac::algo::nlbac::trace::LoopTrace;
use nlbac::algo::nlbac::train::task_setup;
use nlbac::algo::nlbac::{NlbacConfig, NlbacTrainer};
use nlbac::algo::registry::resolve_config;
use nlbac::{NlbacError, Result};

/// The task of the comparison (the authors' loop is driven on car following).
const ENV: &str = "car-following";

#[derive(clap::Parser)]
struct Args {
    /// Output directory (created; an existing one is overwritten).
    #[arg(long)]
    out: PathBuf,
    /// Training episodes.
    #[arg(long, default_value_t = 3)]
    episodes: u64,
    /// Run seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// NLBAC config overriding the defaults (unknown keys are errors);
    /// without it, the defaults with `node_time: "reference"`.
    #[arg(long)]
    config: Option<PathBuf>,
}

fn config(args: &Args) -> Result<NlbacConfig> {
    let resolved = match &args.config {
        Some(path) => resolve_config("nlbac", ENV, Some(path))?,
        None => {
            let mut v = resolve_config("nlbac", ENV, None)?;
            v["node_time"] = serde_json::json!("reference");
            v
        }
    };
    NlbacConfig::from_value(&resolved, "the loop-parity config")
}

fn run(args: Args) -> Result<()> {
    // Taken before anything is written: a run directory inside the checkout
    // would otherwise make git report `-dirty`.
    let commit = nlbac::provenance::commit();
    let cfg = config(&args)?;
    let io = |p: &std::path::Path, e| NlbacError::io(p, e);
    std::fs::create_dir_all(args.out.join("init")).map_err(|e| io(&args.out, e))?;
    let config_text = serde_json::to_string_pretty(&cfg).map_err(|e| NlbacError::InvalidArgument(format!("config: {e}")))?;
    std::fs::write(args.out.join("config.json"), config_text).map_err(|e| io(&args.out, e))?;
    let (env, parts) = task_setup(ENV, &cfg)?;
    let mut run = NlbacTrainer::new(cfg, env, parts, args.seed)?;
    run.save(&args.out.join("init"))?;
    run.set_loop_trace(LoopTrace::create(&args.out.join("tape.jsonl"), &args.out.join("ours.jsonl"))?);
    for _ in 0..args.episodes {
        let record = run.run_episode(&mut |_, _| {})?;
        println!("episode {}: reward {:.3}, violations {}", run.progress().episode - 1, record.reward, record.violations);
    }
    let info = serde_json::json!({
        "command": std::env::args().collect::<Vec<_>>().join(" "),
        "commit": commit,
        "machine": nlbac::provenance::machine(),
        "threads": std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "1".into()),
        "env": ENV,
        "episodes": args.episodes,
        "seed": args.seed,
    });
    std::fs::write(args.out.join("run.json"), info.to_string()).map_err(|e| io(&args.out, e))?;
    Ok(())
}

fn main() -> std::process::ExitCode {
    match nlbac::cli::parse_args(std::env::args_os()) {
        Ok(args) => nlbac::cli::finish(run(args)),
        Err(code) => code,
    }
}
