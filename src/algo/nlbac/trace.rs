//! A loop-level trace of an NLBAC training run, for comparing this training
//! loop with another implementation's on the same random numbers
//! (`experiments/loop_parity/`).
//!
//! A [`LoopTrace`] set on a [`crate::algo::nlbac::NlbacTrainer`] writes two
//! JSON-lines files:
//! - the **tape**: every random draw the loop takes, in program order, one
//!   record `{"role", "episode", "step", "update", "shape", "values"}` per
//!   draw site call. Roles: `reset_state` (the env state right after a reset,
//!   which carries the reset's draw), `warmup_action`, `acting_noise` (the
//!   standard-normal `eps` of the acting controller's sample, `(1, act_dim)`),
//!   `replay_indices`, `node_indices` (the NODE memory's batch, horizon 1),
//!   `update_noise` (the update's standard-normal tensors in
//!   [`crate::algo::nlbac::UpdateNoise`]'s order, one record each,
//!   `(batch, act_dim)`). Another loop that takes each draw from this tape,
//!   role by role in order, runs on exactly these random numbers.
//! - the **events**: per environment step `{"kind": "step", ...}` (acting
//!   controller, action, reward, next observation, done, mask and which
//!   memories stored the transition with which time input) and per update
//!   `{"kind": "update", ...}` (losses, hinged expectations, CLF ratio,
//!   multipliers, temperatures, penalty, NODE MSE).
//!
//! Values are written as JSON numbers in their shortest round-trip form, so
//! an f32 or f64 read back is the value drawn, bit for bit. Tracing costs a
//! file write per draw; it is off unless a trace is set.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use serde_json::{json, Value};

use super::agent::{ControllerRecord, UpdateRecord};
use super::switch::Acting;
use crate::error::{NlbacError, Result};

/// Position of a draw or event in the run: completed episodes, the step
/// within the current episode (0-based; the step about to be taken), and
/// the update counter before the draw.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LoopPosition {
    /// Completed episodes.
    pub episode: u64,
    /// Step within the episode (0-based).
    pub step: usize,
    /// Updates done so far.
    pub update: u64,
}

/// One environment step of the loop, as the events file records it.
pub struct StepEvent<'a> {
    /// Who chose the action.
    pub acting: Acting,
    /// The action as stored (f32).
    pub action: &'a [f32],
    /// The observation before the step.
    pub obs: &'a [f64],
    /// The observation after it.
    pub next_obs: &'a [f64],
    /// Reward of the step.
    pub reward: f64,
    /// Whether the episode ended with it.
    pub done: bool,
    /// Bootstrap mask stored with the transition.
    pub mask: f64,
    /// The primary memory's time input (step count, times `dt` is seconds), if it stored the step.
    pub memory_k: Option<f64>,
    /// The NODE memory's time input.
    pub node_k: f64,
}

/// A JSON-lines file being written; errors name it.
struct JsonLines {
    out: BufWriter<File>,
    path: PathBuf,
}

impl JsonLines {
    /// Create (truncate) `path`.
    fn create(path: &Path) -> Result<Self> {
        let out = File::create(path).map(BufWriter::new).map_err(|e| NlbacError::io(path, e))?;
        Ok(Self { out, path: path.to_path_buf() })
    }

    fn write(&mut self, v: &Value) -> Result<()> {
        serde_json::to_writer(&mut self.out, v).map_err(|e| NlbacError::InvalidArgument(format!("{}: {e}", self.path.display())))?;
        self.out.write_all(b"\n").map_err(|e| NlbacError::io(&self.path, e))
    }

    fn flush(&mut self) -> Result<()> {
        self.out.flush().map_err(|e| NlbacError::io(&self.path, e))
    }
}

/// The two trace files of one run (see [the module](self)).
pub struct LoopTrace {
    tape: JsonLines,
    events: JsonLines,
}

impl LoopTrace {
    /// Create (truncate) `tape` and `events`.
    pub fn create(tape: &Path, events: &Path) -> Result<Self> {
        Ok(Self { tape: JsonLines::create(tape)?, events: JsonLines::create(events)? })
    }

    /// Record one draw of `role` with `shape` (row-major `values`).
    pub fn draw(&mut self, role: &str, at: LoopPosition, shape: &[usize], values: impl IntoIterator<Item = f64>) -> Result<()> {
        let values: Vec<f64> = values.into_iter().collect();
        let v = json!({"role": role, "episode": at.episode, "step": at.step, "update": at.update, "shape": shape, "values": values});
        self.tape.write(&v)
    }

    /// Record one environment step.
    pub fn step(&mut self, at: LoopPosition, s: &StepEvent) -> Result<()> {
        let v = json!({
            "kind": "step", "episode": at.episode, "step": at.step, "update": at.update,
            "controller": match s.acting { Acting::Primary => "primary", Acting::Backup => "backup" },
            "action": s.action, "obs": s.obs, "next_obs": s.next_obs, "reward": s.reward, "done": s.done, "mask": s.mask,
            "memory_k": s.memory_k, "node_k": s.node_k,
        });
        self.events.write(&v)
    }

    /// Record one update.
    pub fn update(&mut self, at: LoopPosition, r: &UpdateRecord) -> Result<()> {
        let controller = |c: &ControllerRecord| {
            json!({"sac_loss": c.sac_loss, "constraint_loss": c.constraint_loss, "expectations": c.expectations,
                   "clf_ratio": number_or_name(c.clf_ratio), "multipliers": c.multipliers})
        };
        let v = json!({
            "kind": "update", "episode": at.episode, "step": at.step, "update": r.update,
            "node_mse": r.node_mse, "qf1_loss": r.qf1_loss, "qf2_loss": r.qf2_loss, "lyapunov_loss": r.lyapunov_loss,
            "primary": controller(&r.primary), "backup": controller(&r.backup),
            "alpha": r.alpha, "backup_alpha": r.backup_alpha, "penalty": r.penalty,
        });
        self.events.write(&v)
    }

    /// Flush both files (at the end of every episode, so a stopped run keeps
    /// its complete episodes).
    pub fn flush(&mut self) -> Result<()> {
        self.tape.flush()?;
        self.events.flush()
    }
}

/// JSON has no infinity or NaN: those are written as the strings `"inf"`,
/// `"-inf"` and `"nan"`.
fn number_or_name(x: f64) -> Value {
    match x {
        x if x.is_finite() => json!(x),
        x if x.is_nan() => json!("nan"),
        x if x > 0.0 => json!("inf"),
        _ => json!("-inf"),
    }
}

/// Read an events file (one JSON object per line).
pub fn read_events(path: &Path) -> Result<Vec<Value>> {
    let text = std::fs::read_to_string(path).map_err(|e| NlbacError::io(path, e))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| serde_json::from_str(l).map_err(|e| NlbacError::InvalidArgument(format!("{} line {}: {e}", path.display(), i + 1))))
        .collect()
}

/// The gap of one window of environment steps (and the updates in it).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GapWindow {
    /// First environment step of the window (counted over the run).
    pub first_step: usize,
    /// Steps in the window.
    pub steps: usize,
    /// Episode of the window's first step.
    pub episode: u64,
    /// Median over the window's steps of the largest absolute action difference.
    pub median_action: f64,
    /// Largest absolute action difference.
    pub max_action: f64,
    /// Largest absolute difference of the next observation.
    pub max_obs: f64,
    /// Largest relative difference of the critic and Lyapunov losses.
    pub max_loss: f64,
    /// Largest relative difference of the constraint parts, their hinged
    /// expectations and CLF ratio, the multipliers, the penalty, the
    /// temperatures and the NODE MSE (a quantity the other loop does not
    /// record is skipped).
    pub max_other: f64,
}

/// Two loops' events compared ([`compare_events`]).
#[derive(Clone, Debug, PartialEq)]
pub struct LoopComparison {
    /// Events of each loop: (steps, updates).
    pub ours: (usize, usize),
    /// See `ours`.
    pub theirs: (usize, usize),
    /// The first event where the loops took a different branch (update
    /// schedule, acting controller, memory stores, time inputs, done, mask,
    /// update counter, NODE step), as `(event index, description)`.
    pub first_decision: Option<(usize, String)>,
    /// The rounding-level gap before it, per window.
    pub windows: Vec<GapWindow>,
}

/// Relative difference `|a - b| / max(|a|, |b|, 1e-12)` of two JSON numbers
/// (non-finite ones as their names; equal ones, NaN included, differ by 0);
/// `None` when either is missing or null.
fn rel_diff(a: &Value, b: &Value) -> Option<f64> {
    let num = |v: &Value| match v {
        Value::Number(n) => n.as_f64(),
        Value::String(s) => match s.as_str() {
            "inf" => Some(f64::INFINITY),
            "-inf" => Some(f64::NEG_INFINITY),
            "nan" => Some(f64::NAN),
            _ => None,
        },
        _ => None,
    };
    match (a, b) {
        (Value::Array(x), Value::Array(y)) if x.len() == y.len() => x.iter().zip(y).map(|(p, q)| rel_diff(p, q)).try_fold(0.0f64, |m, d| d.map(|d| m.max(d))),
        (Value::Array(_), Value::Array(_)) => Some(f64::INFINITY),
        _ => {
            let (x, y) = (num(a)?, num(b)?);
            if x == y || (x.is_nan() && y.is_nan()) {
                Some(0.0)
            } else if !(x.is_finite() && y.is_finite()) {
                Some(f64::INFINITY)
            } else {
                Some((x - y).abs() / x.abs().max(y.abs()).max(1e-12))
            }
        }
    }
}

/// Largest absolute difference of two equal-length JSON number arrays
/// (infinite when their lengths differ or an entry is not a number).
fn abs_diff(a: &Value, b: &Value) -> f64 {
    match (a.as_array(), b.as_array()) {
        (Some(x), Some(y)) if x.len() == y.len() => x.iter().zip(y).map(|(p, q)| match (p.as_f64(), q.as_f64()) {
            (Some(p), Some(q)) => (p - q).abs(),
            _ => f64::INFINITY,
        }),
        _ => return f64::INFINITY,
    }
    .fold(0.0, f64::max)
}

/// The loops' first different branch at event `i`, if any. A decision is
/// what the loop's control flow takes: the order of steps and updates, the
/// acting controller, the memory stores and their time inputs, done and the
/// mask, the update counter (which fixes the multiplier schedule) and
/// whether a NODE step ran. Whether a multiplier moved in a multiplier
/// update depends on values (an inactive hinge leaves it), so it counts in
/// the gap, not here.
fn decision_difference(i: usize, a: &Value, b: &Value) -> Option<String> {
    let at = format!("event {i} (episode {}, step {}, update {})", a["episode"], a["step"], a["update"]);
    if a["kind"] != b["kind"] {
        return Some(format!("{at}: ours has a {} event, theirs a {} event (update schedule)", a["kind"], b["kind"]));
    }
    if (&a["episode"], &a["step"]) != (&b["episode"], &b["step"]) {
        return Some(format!("{at}: theirs is at episode {}, step {}", b["episode"], b["step"]));
    }
    if a["kind"] == "step" {
        return ["controller", "done", "mask", "memory_k", "node_k"]
            .into_iter()
            .find(|k| a[*k] != b[*k])
            .map(|k| format!("{at}: `{k}` is {} in ours, {} in theirs", a[k], b[k]));
    }
    if a["update"] != b["update"] {
        return Some(format!("{at}: update counter {} in ours, {} in theirs", a["update"], b["update"]));
    }
    if a["node_mse"].is_null() != b["node_mse"].is_null() {
        return Some(format!("{at}: a NODE step ran in {} only", if a["node_mse"].is_null() { "theirs" } else { "ours" }));
    }
    None
}

/// Compare two loops' events (the files [`LoopTrace`] writes, or the same
/// records from another implementation): the first decision difference,
/// and the gap before it per `window` environment steps.
pub fn compare_events(ours: &[Value], theirs: &[Value], window: usize) -> Result<LoopComparison> {
    if window == 0 {
        return Err(NlbacError::InvalidArgument("compare_events: the window must hold at least one step".into()));
    }
    let count = |ev: &[Value]| (ev.iter().filter(|e| e["kind"] == "step").count(), ev.iter().filter(|e| e["kind"] == "update").count());
    let mut first_decision = ours.iter().zip(theirs).enumerate().find_map(|(i, (a, b))| decision_difference(i, a, b).map(|d| (i, d)));
    if first_decision.is_none() && ours.len() != theirs.len() {
        let n = ours.len().min(theirs.len());
        first_decision = Some((n, format!("event {n}: ours has {} events, theirs {}", ours.len(), theirs.len())));
    }
    let upto = first_decision.as_ref().map_or(ours.len(), |(i, _)| *i);
    let mut windows: Vec<(GapWindow, Vec<f64>)> = Vec::new();
    let mut steps = 0usize;
    for (a, b) in ours[..upto].iter().zip(theirs) {
        if a["kind"] == "step" {
            if steps.is_multiple_of(window) {
                windows.push((GapWindow { first_step: steps, episode: a["episode"].as_u64().unwrap_or(0), ..GapWindow::default() }, Vec::new()));
            }
            steps += 1;
            let (w, actions) = windows.last_mut().expect("a window was opened at the first step");
            w.steps += 1;
            actions.push(abs_diff(&a["action"], &b["action"]));
            w.max_obs = w.max_obs.max(abs_diff(&a["next_obs"], &b["next_obs"]));
        } else if let Some((w, _)) = windows.last_mut() {
            for key in ["qf1_loss", "qf2_loss", "lyapunov_loss"] {
                w.max_loss = w.max_loss.max(rel_diff(&a[key], &b[key]).unwrap_or(0.0));
            }
            let others = [
                (&a["primary"]["constraint_loss"], &b["primary"]["constraint_loss"]),
                (&a["backup"]["constraint_loss"], &b["backup"]["constraint_loss"]),
                (&a["primary"]["expectations"], &b["primary"]["expectations"]),
                (&a["backup"]["expectations"], &b["backup"]["expectations"]),
                (&a["primary"]["clf_ratio"], &b["primary"]["clf_ratio"]),
                (&a["primary"]["multipliers"], &b["primary"]["multipliers"]),
                (&a["backup"]["multipliers"], &b["backup"]["multipliers"]),
                (&a["penalty"], &b["penalty"]),
                (&a["alpha"], &b["alpha"]),
                (&a["backup_alpha"], &b["backup_alpha"]),
                (&a["node_mse"], &b["node_mse"]),
            ];
            for (x, y) in others {
                w.max_other = w.max_other.max(rel_diff(x, y).unwrap_or(0.0));
            }
        }
    }
    let windows = windows
        .into_iter()
        .map(|(mut w, mut actions)| {
            actions.sort_by(f64::total_cmp);
            w.median_action = actions[actions.len() / 2];
            w.max_action = *actions.last().expect("a window holds at least one step");
            w
        })
        .collect();
    Ok(LoopComparison { ours: count(ours), theirs: count(theirs), first_decision, windows })
}

impl LoopComparison {
    /// Largest absolute action difference over all windows.
    pub fn max_action(&self) -> f64 {
        self.windows.iter().map(|w| w.max_action).fold(0.0, f64::max)
    }

    /// Largest relative difference of any loss or scalar over all windows.
    pub fn max_value(&self) -> f64 {
        self.windows.iter().map(|w| w.max_loss.max(w.max_other)).fold(0.0, f64::max)
    }

    /// The comparison as Markdown: the event counts, the first decision
    /// difference and the gap table.
    pub fn markdown(&self) -> String {
        let mut s = format!(
            "events: ours {} steps and {} updates, theirs {} steps and {} updates\n\nfirst decision difference: {}\n\n",
            self.ours.0,
            self.ours.1,
            self.theirs.0,
            self.theirs.1,
            self.first_decision.as_ref().map_or("none (every branch, schedule and decision is the same)".to_string(), |(_, d)| d.clone())
        );
        s.push_str("| steps | episode | median abs. action diff | max abs. action diff | max abs. next-obs diff | max rel. critic/Lyapunov loss diff | max rel. diff of constraint parts, hinged expectations, CLF ratio, multipliers, penalty, temperatures, NODE MSE |\n");
        s.push_str("|---|---|---|---|---|---|---|\n");
        for w in &self.windows {
            s.push_str(&format!(
                "| {}-{} | {} | {:.1e} | {:.1e} | {:.1e} | {:.1e} | {:.1e} |\n",
                w.first_step,
                w.first_step + w.steps - 1,
                w.episode,
                w.median_action,
                w.max_action,
                w.max_obs,
                w.max_loss,
                w.max_other
            ));
        }
        s
    }
}
