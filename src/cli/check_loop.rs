//! `nlbac check-loop`: run this library's NLBAC training loop on the random
//! numbers of a recorded loop of another implementation and compare every
//! step and update (the loop-level counterpart of `check-update`).
//!
//! A record is a directory with
//! - `config.json`: the NLBAC config both loops ran (this library's keys);
//! - `run.json`: at least `{"env", "seed", "episodes"}`;
//! - `theirs.jsonl`: the other loop's step and update events
//!   ([`crate::algo::nlbac::trace`]'s format), made on the draws of this
//!   library's loop with that config and seed
//!   (`experiments/loop_parity/run_theirs.py` for the authors' code).
//!
//! The check reruns our loop (its draws are a function of the seed alone
//! while the two loops take the same decisions) or reads its events from an
//! earlier trace, compares the events with
//! [`compare_events`], and passes when no decision differs and the gaps are
//! within the tolerances: the largest absolute action difference within
//! `action_tol`, the largest relative difference of every loss and scalar
//! within `value_tol`.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::algo::nlbac::trace::{compare_events, read_events, LoopComparison, LoopTrace};
use crate::algo::nlbac::train::task_setup;
use crate::algo::nlbac::{NlbacConfig, NlbacTrainer};
use crate::error::{NlbacError, Result};

/// Default absolute tolerance of the actions (units of the action).
pub const DEFAULT_ACTION_TOL: f64 = 1e-3;
/// Default relative tolerance of losses, multipliers, penalty and temperatures.
pub const DEFAULT_VALUE_TOL: f64 = 1e-3;
/// Environment steps per row of the printed gap table.
const WINDOW: usize = 100;

/// What `run.json` of a record must hold.
#[derive(Deserialize)]
struct RecordRun {
    env: String,
    seed: u64,
    episodes: u64,
}

/// Where our side of a [`check_loop`] comes from.
pub enum OurLoop<'a> {
    /// Rerun it, keeping its tape and events in the directory when given
    /// (else in a temporary directory, removed afterwards).
    Rerun(Option<&'a Path>),
    /// Read its events from this file (written by an earlier trace of the
    /// same config and seed, e.g. `experiments/loop_parity.rs`).
    Events(&'a Path),
}

/// Compare our loop, as the record in `record` describes it, with the
/// record's events. Returns the comparison and whether it passed.
pub fn check_loop(record: &Path, ours: OurLoop, action_tol: f64, value_tol: f64) -> Result<(LoopComparison, bool)> {
    let read = |name: &str| -> Result<serde_json::Value> {
        let path = record.join(name);
        let text = std::fs::read_to_string(&path).map_err(|e| NlbacError::io(&path, e))?;
        serde_json::from_str(&text).map_err(|e| NlbacError::json(path.display().to_string(), e))
    };
    let run_info: RecordRun =
        crate::util::from_json_value(&read("run.json")?).map_err(|e| NlbacError::InvalidArgument(format!("{}: {e}", record.join("run.json").display())))?;
    let cfg = NlbacConfig::from_value(&read("config.json")?, &record.join("config.json").display().to_string())?;
    let theirs = read_events(&record.join("theirs.jsonl"))?;
    let ours = match ours {
        OurLoop::Events(path) => read_events(path)?,
        OurLoop::Rerun(keep) => rerun(&run_info, cfg, keep)?,
    };
    let comparison = compare_events(&ours, &theirs, WINDOW)?;
    let pass = comparison.first_decision.is_none() && comparison.max_action() <= action_tol && comparison.max_value() <= value_tol;
    Ok((comparison, pass))
}

/// Our loop's events on the record's run, traced into `keep` (or a
/// temporary directory).
fn rerun(run_info: &RecordRun, cfg: NlbacConfig, keep: Option<&Path>) -> Result<Vec<serde_json::Value>> {
    let temp;
    let out: &Path = match keep {
        Some(dir) => dir,
        None => {
            temp = std::env::temp_dir().join(format!("nlbac-check-loop-{}", std::process::id()));
            &temp
        }
    };
    std::fs::create_dir_all(out).map_err(|e| NlbacError::io(out, e))?;
    let (env, parts) = task_setup(&run_info.env, &cfg)?;
    let mut run = NlbacTrainer::new(cfg, env, parts, run_info.seed)?;
    let ours_path: PathBuf = out.join("ours.jsonl");
    run.set_loop_trace(LoopTrace::create(&out.join("tape.jsonl"), &ours_path)?);
    for _ in 0..run_info.episodes {
        run.run_episode(&mut |_, _| {})?;
    }
    drop(run);
    let ours = read_events(&ours_path)?;
    if keep.is_none() {
        let _ = std::fs::remove_dir_all(out);
    }
    Ok(ours)
}
