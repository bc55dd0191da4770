//! Where a training run stands, written once for every algorithm: its one
//! random stream, its episode and step counters and its training time, and
//! the part of a checkpoint's `state` that carries them across a resume.
//!
//! Every run loop ([`crate::algo::nlbac::train::NlbacTrainer`],
//! [`crate::algo::sac::run::OffPolicyRun`],
//! [`crate::algo::on_policy::run::OnPolicyRun`],
//! [`crate::algo::mbppo_lag::run::MbppoLagRun`]) holds a [`RunProgress`], and
//! its checkpoint's `state` is one JSON object with the [`SavedProgress`] keys
//! `total_steps`, `episode`, `rng` (rand_chacha's serde,
//! [`crate::rng::stored`]) and `wall_seconds` beside the algorithm's own keys,
//! as every checkpoint has had them ([`set_run_state`], [`run_state`]). The
//! two parts are read separately, not through `#[serde(flatten)]`, so an error
//! still names the field it is in (e.g. "metadata `state`: `rng`: RNG state: ...").

use std::path::Path;
use std::time::Instant;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::checkpoint::{Checkpoint, CheckpointMeta};
use crate::error::{NlbacError, Result};
use crate::rng::{seeded, SeedRng};

/// A run's random stream, counters and clock.
#[derive(Clone, Debug)]
pub struct RunProgress {
    /// The run's one random stream: it draws the initial weights, then
    /// everything the loop samples, in a fixed order per algorithm.
    pub rng: SeedRng,
    /// Completed episodes.
    pub episode: u64,
    /// Environment steps so far, over all episodes.
    pub total_steps: u64,
    /// Training seconds of the processes before this one (0 for a fresh run).
    wall_before: f64,
    /// When this process took the run over.
    started: Instant,
}

/// What a checkpoint stores of a [`RunProgress`] (its keys beside the
/// algorithm's own in the run's `state`, see the module docs).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SavedProgress {
    /// Environment steps so far.
    pub total_steps: u64,
    /// Completed episodes.
    pub episode: u64,
    /// The random stream's state.
    #[serde(with = "crate::rng::stored")]
    pub rng: SeedRng,
    /// Training seconds up to the save (0 when absent).
    #[serde(default)]
    pub wall_seconds: f64,
}

impl RunProgress {
    /// A fresh run's: the stream seeded by `seed`, no episode, no step.
    pub fn new(seed: u64) -> Self {
        Self { rng: seeded(seed), episode: 0, total_steps: 0, wall_before: 0.0, started: Instant::now() }
    }

    /// Seconds of training so far, including earlier processes of a resumed run.
    pub fn wall_seconds(&self) -> f64 {
        self.wall_before + self.started.elapsed().as_secs_f64()
    }

    /// The part a checkpoint stores.
    pub fn saved(&self) -> SavedProgress {
        SavedProgress { total_steps: self.total_steps, episode: self.episode, rng: self.rng.clone(), wall_seconds: self.wall_seconds() }
    }

    /// Continue from a checkpoint's `saved` progress; the clock restarts at
    /// its `wall_seconds`.
    pub fn resumed(saved: SavedProgress) -> Self {
        Self { rng: saved.rng, episode: saved.episode, total_steps: saved.total_steps, wall_before: saved.wall_seconds, started: Instant::now() }
    }
}

/// Err unless `given`, the config a resume was asked for, equals `saved`, the
/// config of the checkpoint at `path` (a run continues only with the config
/// it started with).
pub fn expect_saved_config<C: PartialEq>(path: &Path, saved: &C, given: &C) -> Result<()> {
    if saved == given {
        return Ok(());
    }
    Err(NlbacError::checkpoint(path, "the run was started with another config; resume with the saved config.json"))
}

/// Set `meta`'s state to `progress`'s [`SavedProgress`] keys and the
/// algorithm's own `state` (a struct with other keys) in one object.
pub fn set_run_state(meta: &mut CheckpointMeta, progress: &RunProgress, state: &impl Serialize) -> Result<()> {
    let mut object = json_object(&progress.saved(), "progress")?;
    for (key, value) in json_object(state, "state")? {
        if object.contains_key(&key) {
            return Err(NlbacError::InvalidArgument(format!("a run's state may not have its own `{key}`: it is a key of the run's progress")));
        }
        object.insert(key, value);
    }
    meta.set_state(&Value::Object(object))
}

/// The progress and the algorithm's own state `T` of checkpoint `ck`
/// (written by [`set_run_state`]); errors name the checkpoint and the field.
pub fn run_state<T: DeserializeOwned>(ck: &Checkpoint) -> Result<(SavedProgress, T)> {
    Ok((ck.state()?, ck.state()?))
}

/// `value` as a JSON object (`what` names it in the error).
fn json_object(value: &impl Serialize, what: &str) -> Result<serde_json::Map<String, Value>> {
    match serde_json::to_value(value).map_err(|e| NlbacError::json("checkpoint state", e))? {
        Value::Object(map) => Ok(map),
        other => Err(NlbacError::InvalidArgument(format!("a run's {what} must be a JSON object, not {other}"))),
    }
}
