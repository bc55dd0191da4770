//! The `nlbac` subcommands as library functions, and the command line itself.
//!
//! - [`train`]: `nlbac train`, a resumable run in a directory;
//! - [`eval`]: `nlbac eval` and `nlbac act` on a checkpoint;
//! - [`check_update`]: `nlbac check-update`, a recorded reference update replayed;
//! - [`check_loop`]: `nlbac check-loop`, a recorded training loop of another
//!   implementation compared with ours on the same draws, step by step;
//! - [`main`]: the whole command line (`replay`, `train`, `eval`, `act`,
//!   `check-update`, `check-loop`), so that a user binary that registers its own tasks
//!   runs every subcommand on them. Errors are printed as one line naming the
//!   problem and the process exits with status 1 (2 for `check-update` and
//!   `check-loop` beyond tolerance).

pub mod check_loop;
pub mod check_update;
pub mod eval;
pub mod train;

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

use crate::{NlbacError, Result};

#[derive(Parser)]
#[command(name = "nlbac", version, about = "Stable and safe RL with neural-ODE dynamics (NLBAC)")]
struct Cli {
    /// Threads for tensor operations (sets RAYON_NUM_THREADS). One is fastest
    /// at these sizes; run seeds in parallel processes to use more cores.
    #[arg(long, global = true, default_value_t = 1)]
    threads: usize,
    /// Device for tensors: `cpu`, `cuda` or `cuda:N` (CUDA needs a build with
    /// `--features cuda`; untested here, no GPU was available).
    #[arg(long, global = true, default_value = "cpu")]
    device: String,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Step an environment through a JSON action list; print one JSON object per step.
    Replay {
        /// Environment name.
        #[arg(long, default_value = "car-following")]
        env: String,
        /// JSON file `{"initial_state": [...], "t0": 0.0, "actions": [[u0], ...]}`.
        #[arg(long)]
        input: PathBuf,
    },
    /// Train an agent; resumable.
    Train {
        /// Algorithm.
        #[arg(long, default_value = "nlbac")]
        algo: String,
        /// Environment name.
        #[arg(long, default_value = "car-following")]
        env: String,
        /// Run seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Total episodes.
        #[arg(long, default_value_t = 200)]
        episodes: u64,
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
        /// JSON config overriding the defaults (unknown keys are errors).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Continue the run in --out from its last checkpoint.
        #[arg(long, conflicts_with = "force")]
        resume: bool,
        /// Overwrite an existing run in --out.
        #[arg(long)]
        force: bool,
        /// Checkpoint every K episodes (and at the end).
        #[arg(long, default_value_t = 10)]
        checkpoint_every: u64,
        /// Hide the progress bar.
        #[arg(long)]
        quiet: bool,
    },
    /// Evaluate a checkpoint (primary controller with backup switching).
    Eval {
        /// Checkpoint file.
        #[arg(long)]
        checkpoint: PathBuf,
        /// Episodes.
        #[arg(long, default_value_t = 10)]
        episodes: u64,
        /// Seed of the env resets (and of the action noise with --stochastic).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Sample actions instead of using the deterministic mean action.
        #[arg(long)]
        stochastic: bool,
        /// Also write every step as one JSON line to this file (episode,
        /// step, action, state, reward, violations, safety cost, reached,
        /// backup, done).
        #[arg(long)]
        trace: Option<PathBuf>,
    },
    /// Print the deterministic primary action for one observation.
    Act {
        /// Checkpoint file.
        #[arg(long)]
        checkpoint: PathBuf,
        /// Observation, comma-separated (e.g. 0.42,0.1,...).
        #[arg(long, allow_hyphen_values = true)]
        obs: String,
    },
    /// Replay a recorded update of the reference code through this library's update.
    CheckUpdate {
        /// The record's .safetensors (its .json must sit beside it).
        #[arg(long)]
        record: PathBuf,
        /// Relative tolerance of losses and constraint internals (finite, >= 0).
        #[arg(long, default_value_t = check_update::DEFAULT_VALUE_TOL, value_parser = tolerance)]
        value_tol: f64,
        /// Tolerance of the 99.9th-percentile weight deviation, in learning rates (finite, >= 0).
        #[arg(long, default_value_t = check_update::DEFAULT_WEIGHT_TOL, value_parser = tolerance)]
        weight_tol: f64,
    },
    /// Run our training loop on a recorded loop's draws and compare every step and update.
    CheckLoop {
        /// The record directory (config.json, run.json, theirs.jsonl).
        #[arg(long)]
        record: PathBuf,
        /// Keep our tape and events in this directory.
        #[arg(long, conflicts_with = "ours")]
        out: Option<PathBuf>,
        /// Compare these events of ours (an earlier trace of the record's config and seed) instead of rerunning.
        #[arg(long)]
        ours: Option<PathBuf>,
        /// Absolute tolerance of the actions (finite, >= 0).
        #[arg(long, default_value_t = check_loop::DEFAULT_ACTION_TOL, value_parser = tolerance)]
        action_tol: f64,
        /// Relative tolerance of losses, multipliers, penalty and temperatures (finite, >= 0).
        #[arg(long, default_value_t = check_loop::DEFAULT_VALUE_TOL, value_parser = tolerance)]
        value_tol: f64,
    },
}

/// Parse `args` (the first is the program name) as the clap command `P`, the
/// way every binary and example of this crate does: a usage error is printed
/// on one line (status 2), `--help` and `--version` as clap lays them out
/// (status 0); either way the `Err` is the exit code to return.
pub fn parse_args<P, I, T>(args: I) -> std::result::Result<P, ExitCode>
where
    P: clap::Parser,
    I: IntoIterator<Item = T>,
    T: Into<std::ffi::OsString> + Clone,
{
    P::try_parse_from(args).map_err(|e| {
        if e.use_stderr() {
            eprintln!("{}", one_line(&e.render().to_string()));
            ExitCode::from(2)
        } else {
            let _ = e.print();
            ExitCode::SUCCESS
        }
    })
}

/// The exit code of a program that ran `result`: success, or the error on
/// one `error: ...` line (status 1).
pub fn finish(result: Result<()>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(1)
        }
    }
}

/// A clap usage error on one line: its message lines (before the usage and
/// the "For more information" hint) joined by spaces, e.g. `error: the
/// following required arguments were not provided: --out <OUT>`.
fn one_line(rendered: &str) -> String {
    rendered
        .lines()
        .map(str::trim)
        .take_while(|l| !l.starts_with("Usage:") && !l.starts_with("For more information"))
        .filter(|l| !l.is_empty())
        .collect::<Vec<_>>()
        .join(" ")
}

/// A `check-update` or `check-loop` tolerance, by [`check_update::check_tolerance`]'s rule.
fn tolerance(text: &str) -> std::result::Result<f64, String> {
    let tol = text.parse::<f64>().map_err(|e| e.to_string())?;
    check_update::check_tolerance("the tolerance", tol).map_err(|e| e.to_string())?;
    Ok(tol)
}

fn parse_obs(text: &str) -> Result<Vec<f64>> {
    text.split(',')
        .enumerate()
        .map(|(i, s)| s.trim().parse::<f64>().map_err(|e| NlbacError::InvalidArgument(format!("--obs entry {i} `{}`: {e}", s.trim()))))
        .collect()
}

fn run(cli: Cli) -> Result<ExitCode> {
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    let io = |e| NlbacError::io("<stdout>", e);
    match cli.command {
        Command::Replay { env, input } => {
            crate::env::replay::run_replay(&env, &input, &mut out)?;
        }
        Command::Train { algo, env, seed, episodes, out: dir, config, resume, force, checkpoint_every, quiet } => {
            let opts = train::TrainOptions { algo, env, seed, episodes, out: dir.clone(), config, resume, force, checkpoint_every, progress: !quiet };
            let done = train::run_train(&opts)?;
            eprintln!("{} episodes done in {}", done, dir.display());
        }
        Command::Eval { checkpoint, episodes, seed, stochastic, trace } => {
            let summary = match &trace {
                Some(path) => {
                    let file = std::fs::File::create(path).map_err(|e| NlbacError::io(path, e))?;
                    let mut writer = std::io::BufWriter::new(file);
                    eval::evaluate_traced(&checkpoint, episodes, seed, stochastic, &mut out, Some((path, &mut writer)))?
                }
                None => eval::evaluate(&checkpoint, episodes, seed, stochastic, &mut out)?,
            };
            writeln!(out, "{summary}").map_err(io)?;
        }
        Command::Act { checkpoint, obs } => {
            let action = eval::act(&checkpoint, &parse_obs(&obs)?)?;
            writeln!(out, "{}", serde_json::json!({ "action": action })).map_err(io)?;
        }
        Command::CheckUpdate { record, value_tol, weight_tol } => {
            if !check_update::run_check_update(&record, value_tol, weight_tol, &mut out)? {
                eprintln!("check-update: deviations beyond tolerance (value {value_tol}, weight {weight_tol} lr)");
                return Ok(ExitCode::from(2));
            }
        }
        Command::CheckLoop { record, out: keep, ours, action_tol, value_tol } => {
            let ours = match &ours {
                Some(events) => check_loop::OurLoop::Events(events),
                None => check_loop::OurLoop::Rerun(keep.as_deref()),
            };
            let (comparison, pass) = check_loop::check_loop(&record, ours, action_tol, value_tol)?;
            writeln!(out, "{}", comparison.markdown()).map_err(io)?;
            if !pass {
                eprintln!(
                    "check-loop: the loops differ (first decision difference: {}; max action diff {:.1e}, tolerance {action_tol}; max value diff {:.1e}, tolerance {value_tol})",
                    comparison.first_decision.as_ref().map_or("none", |(_, d)| d.as_str()),
                    comparison.max_action(),
                    comparison.max_value()
                );
                return Ok(ExitCode::from(2));
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// The `nlbac` command line on the process arguments: parse them, run the
/// subcommand, print an error as one line. A user binary that registers its
/// own tasks ([`crate::task::register`]) and then calls this gets every
/// subcommand for them.
pub fn main() -> ExitCode {
    main_from(std::env::args_os())
}

/// [`main`] on the given arguments (the first is the program name).
pub fn main_from<I, T>(args: I) -> ExitCode
where
    I: IntoIterator<Item = T>,
    T: Into<std::ffi::OsString> + Clone,
{
    #[cfg(feature = "mimalloc")]
    crate::allocator::keep_freed_memory();
    let cli: Cli = match parse_args(args) {
        Ok(cli) => cli,
        Err(code) => return code,
    };
    // Candle sizes its thread pool from this variable on first use; an
    // explicit environment setting wins over the flag's default.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", cli.threads.max(1).to_string());
    }
    // NLBAC_KERNELS=plain|fused picks the ops (crate::nn::Kernels); a typo is an error.
    let setup = crate::nn::kernels_from_env().map(crate::nn::set_kernels).and_then(|()| crate::device::parse(&cli.device).map(crate::device::set_default));
    if let Err(e) = setup {
        eprintln!("error: {e}");
        return ExitCode::from(1);
    }
    match run(cli) {
        Ok(code) => code,
        Err(e) => finish(Err(e)),
    }
}
