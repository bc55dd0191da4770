//! Learning algorithms and the interfaces the command line drives them by.
//!
//! - [`nlbac`]: the paper's method (Algorithm 2).
//! - [`on_policy`]: PPO-Lagrangian, TRPO-Lagrangian and CPO on one shared core.
//! - [`mbppo_lag`]: MBPPO-Lagrangian, PPO-Lag on a learned dynamics ensemble.
//! - [`registry`]: algorithm names -> configs, fresh runs, resumed runs and
//!   trained controllers loaded from checkpoints.
//!
//! Every algorithm provides a [`TrainingRun`] (episode by episode, with
//! checkpoints at episode boundaries) and a [`Controller`] (acting from a
//! checkpoint), so `nlbac train`, `nlbac eval`, `nlbac act` and
//! `reproduce_fig1` treat all methods alike and write the same
//! `progress.csv` columns.

pub mod episode;
pub mod lac;
pub mod mbppo_lag;
pub mod nlbac;
pub mod on_policy;
pub mod progress;
pub mod registry;
pub mod sac;
pub mod sac_rcbf;

use std::path::Path;

use crate::env::Step;
use crate::error::Result;
use crate::record::Row;
use crate::rng::SeedRng;

/// Metrics of one training episode (one `progress.csv` row).
#[derive(Clone, Debug)]
pub struct EpisodeRecord {
    /// The CSV row, columns in a fixed order. Every algorithm starts with
    /// `episode, steps, total_steps, updates, reward, violations,
    /// safety_cost, lyapunov_cost, reached, backup_steps` and ends with the
    /// timing columns `updates_per_second, wall_seconds`.
    pub row: Row,
    /// Cumulative reward.
    pub reward: f64,
    /// Sum of per-step safety violations.
    pub violations: u64,
}

/// A training run driven episode by episode.
pub trait TrainingRun {
    /// Run one training episode; `on_step(step_in_episode, updates_so_far)`
    /// is called after every environment step.
    fn run_episode(&mut self, on_step: &mut dyn FnMut(usize, u64)) -> Result<EpisodeRecord>;
    /// Completed episodes.
    fn episodes_done(&self) -> u64;
    /// The run seed.
    fn seed(&self) -> u64;
    /// Write the checkpoint (and any side files) into `dir`, atomically.
    fn save(&self, dir: &Path) -> Result<()>;
}

/// `impl TrainingRun for $run` by delegation: `run_episode` and `save` call
/// the type's inherent methods of those names, `episodes_done` and `seed`
/// read its `progress.episode` and `seed` fields. A generic run names its parameter's
/// bound after the type: `impl_training_run!(OnPolicyRun<A> where A: ActorUpdate)`.
macro_rules! impl_training_run {
    ($run:ty $(where $param:ident: $bound:path)?) => {
        impl$(<$param: $bound>)? $crate::algo::TrainingRun for $run {
            fn run_episode(&mut self, on_step: &mut dyn FnMut(usize, u64)) -> $crate::error::Result<$crate::algo::EpisodeRecord> {
                <$run>::run_episode(self, on_step)
            }

            fn episodes_done(&self) -> u64 {
                self.progress.episode
            }

            fn seed(&self) -> u64 {
                self.seed
            }

            fn save(&self, dir: &std::path::Path) -> $crate::error::Result<()> {
                <$run>::save(self, dir)
            }
        }
    };
}
pub(crate) use impl_training_run;

/// Trained controllers acting in an environment (evaluation, `nlbac act`).
pub trait Controller {
    /// Start of an episode.
    fn reset(&mut self);
    /// The action for observation `obs`: the deterministic one, or a sample
    /// drawn with `rng` when `stochastic`.
    fn act(&mut self, obs: &[f64], stochastic: bool, rng: &mut SeedRng) -> Result<Vec<f64>>;
    /// See the step the last action produced (e.g. for a switching rule).
    fn observe(&mut self, step: &Step);
    /// Steps taken by a backup controller in the current episode (0 if none).
    fn backup_steps(&self) -> usize {
        0
    }
}

/// Per-episode sums of the signals every method logs: the leading
/// `progress.csv` columns.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EpisodeTotals {
    /// Environment steps in the episode.
    pub steps: usize,
    /// Summed reward.
    pub reward: f64,
    /// Summed violation counts.
    pub violations: u64,
    /// Summed safety cost.
    pub safety_cost: f64,
    /// Summed Lyapunov stage cost.
    pub lyapunov_cost: f64,
    /// Steps ending in the goal region.
    pub reached: u64,
}

impl EpisodeTotals {
    /// Add one environment step.
    pub fn add(&mut self, step: &Step) {
        self.steps += 1;
        self.reward += step.reward;
        self.violations += step.violations as u64;
        self.safety_cost += step.safety_cost;
        self.lyapunov_cost += step.lyapunov_cost;
        self.reached += step.reached as u64;
    }

    /// A row with the leading columns `episode, steps, total_steps, updates,
    /// reward, violations, safety_cost, lyapunov_cost, reached, backup_steps`.
    pub fn leading_row(&self, episode: u64, total_steps: u64, updates: u64, backup_steps: usize) -> Row {
        let mut row = Row::default();
        row.push("episode", episode)
            .push("steps", self.steps)
            .push("total_steps", total_steps)
            .push("updates", updates)
            .push("reward", self.reward)
            .push("violations", self.violations)
            .push("safety_cost", self.safety_cost)
            .push("lyapunov_cost", self.lyapunov_cost)
            .push("reached", self.reached)
            .push("backup_steps", backup_steps);
        row
    }
}

/// One observation as a `(1, dim)` f32 row, the acting path's network
/// input; errors naming the observation when its length is not `dim`.
pub fn observation_row(obs: &[f64], dim: usize) -> Result<candle_core::Tensor> {
    if obs.len() != dim {
        return Err(crate::error::NlbacError::shape("observation", dim, obs.len()));
    }
    Ok(candle_core::Tensor::from_vec(obs.iter().map(|&v| v as f32).collect::<Vec<_>>(), (1, dim), &crate::device::current())?)
}

/// A config of type `C` from a resolved JSON value, checked by `validate`;
/// errors name the algorithm `algo`.
pub fn parse_config_with<C: serde::de::DeserializeOwned>(algo: &str, config: &serde_json::Value, validate: impl Fn(&C) -> Result<()>) -> Result<C> {
    let cfg: C = serde_json::from_value(config.clone()).map_err(|e| crate::error::NlbacError::json(format!("{algo} config"), e))?;
    validate(&cfg)?;
    Ok(cfg)
}

/// The config `C::default()` with the JSON objects `layers` laid over it in
/// order (each `(value, context for errors)`): objects merge key by key at
/// every depth, any other value replaces the one below. So a nested section
/// given in part keeps the defaults for the rest (`{"agent": {"core":
/// {"vf_lr": 1e-3}}}` changes MBPPO-Lag's value step size and nothing else),
/// where plain deserialisation would fill the section from the nested type's
/// own defaults. Unknown keys stay errors (the config types deny them); a
/// layer that is not an object is an error naming it.
pub fn config_over_layers<C: serde::de::DeserializeOwned + serde::Serialize + Default>(layers: &[(serde_json::Value, String)]) -> Result<C> {
    use serde_json::Value;
    fn overlay(base: &mut Value, top: &Value) {
        match (base, top) {
            (Value::Object(b), Value::Object(t)) => {
                for (k, v) in t {
                    match b.get_mut(k) {
                        Some(slot) => overlay(slot, v),
                        None => {
                            b.insert(k.clone(), v.clone());
                        }
                    }
                }
            }
            (slot, v) => *slot = v.clone(),
        }
    }
    let mut merged = serde_json::to_value(C::default()).map_err(|e| crate::error::NlbacError::json("defaults", e))?;
    for (layer, context) in layers {
        if !layer.is_object() {
            return Err(crate::error::NlbacError::Config(format!("{context}: a config must be a JSON object, got {layer}")));
        }
        overlay(&mut merged, layer);
    }
    let context = layers.last().map_or("defaults", |(_, c)| c.as_str());
    serde_json::from_value(merged).map_err(|e| crate::error::NlbacError::json(context, e))
}

/// [`config_over_layers`] with one layer, the JSON text `text` (`context`
/// names it in errors).
pub fn config_over_defaults<C: serde::de::DeserializeOwned + serde::Serialize + Default>(text: &str, context: &str) -> Result<C> {
    let top: serde_json::Value = serde_json::from_str(text).map_err(|e| crate::error::NlbacError::json(context, e))?;
    config_over_layers(&[(top, context.to_string())])
}

/// A full config of type `C` as JSON: the defaults with `layers` laid over
/// them ([`config_over_layers`]), checked by `validate`.
pub fn resolve_config_with<C: serde::de::DeserializeOwned + serde::Serialize + Default>(
    algo: &str,
    layers: &[(serde_json::Value, String)],
    validate: impl Fn(&C) -> Result<()>,
) -> Result<serde_json::Value> {
    let cfg: C = config_over_layers(layers)?;
    validate(&cfg)?;
    serde_json::to_value(cfg).map_err(|e| crate::error::NlbacError::json(format!("{algo} config"), e))
}
