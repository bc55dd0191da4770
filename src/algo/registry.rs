//! Algorithm names and what each provides: its resolved config (with the
//! task's per-task defaults), a fresh or resumed [`TrainingRun`], and a
//! [`Controller`] rebuilt from a checkpoint. Adding an algorithm means adding
//! one arm to each function here; adding a task needs nothing here
//! ([`crate::task::register`]).

use std::path::Path;

use serde::de::DeserializeOwned;
use serde::Serialize;
use serde_json::Value;

use super::lac::{LacAgent, LAC};
use super::mbppo_lag::{self, MbppoLagConfig, MBPPO_LAG};
use super::nlbac::train::{build_agent, check_switch, task_setup, ALGO as NLBAC};
use super::nlbac::{NlbacConfig, NlbacController, NlbacTrainer};
use super::on_policy::{self, ActorUpdate, Cpo, PpoLag, TrpoLag, CPO, PPO_LAG, TRPO_LAG};
use super::sac::run::{self as off_policy, OffPolicyAgent};
use super::sac_rcbf::{SacRcbfAgent, SAC_RCBF};
use super::{Controller, TrainingRun};
use crate::checkpoint;
use crate::env::Env;
use crate::error::{NlbacError, Result};
use crate::rng::seeded;

/// The algorithms `nlbac train` knows.
pub const ALGOS: &[&str] = &[NLBAC, SAC_RCBF, MBPPO_LAG, LAC, CPO, PPO_LAG, TRPO_LAG];

fn unknown(algo: &str) -> NlbacError {
    NlbacError::InvalidArgument(format!("unknown algorithm `{algo}`; known: {}", ALGOS.join(", ")))
}

fn nlbac_config(config: &Value) -> Result<NlbacConfig> {
    NlbacConfig::from_value(config, "nlbac config")
}

/// The full config of `algo` on the registered task `env` as JSON: the
/// algorithm's defaults, the task's per-task defaults for it
/// ([`crate::task::Task::algo_defaults`]) laid over them, and the JSON file
/// `file` over both if given (unknown keys and invalid values are errors).
/// NLBAC's `target_entropy: null` is written out as `-act_dim`.
pub fn resolve_config(algo: &str, env: &str, file: Option<&Path>) -> Result<Value> {
    let task = crate::task::lookup(env)?;
    let mut layers = vec![(task.algo_defaults(algo), format!("the per-task defaults of `{env}`"))];
    if let Some(p) = file {
        let text = std::fs::read_to_string(p).map_err(|e| NlbacError::io(p, e))?;
        let value: Value = serde_json::from_str(&text).map_err(|e| NlbacError::json(p.display().to_string(), e))?;
        layers.push((value, p.display().to_string()));
    }
    match algo {
        NLBAC => {
            for (layer, _) in &mut layers {
                NlbacConfig::migrate_legacy(layer);
            }
            // The chosen constraint set's settings go right above the task's defaults.
            let set = layers.iter().rev().find_map(|(layer, _)| layer.get("constraints").cloned());
            if let Some(set) = set {
                let set = set.as_str().ok_or_else(|| NlbacError::Config(format!("constraints: must be a string naming a constraint set, got {set}")))?;
                let defaults = task.nlbac_constraint_set_defaults(set)?;
                layers.insert(1, (defaults, format!("the `{set}` defaults of `{env}`")));
            }
            let mut cfg: NlbacConfig = super::config_over_layers(&layers)?;
            if cfg.target_entropy.is_none() {
                cfg.target_entropy = Some(-(task.make_env()?.spec().act_dim as f64));
            }
            cfg.validate()?;
            task.nlbac_constraint_set(&cfg.constraints, &cfg.task, task.make_env()?.spec())?;
            serde_json::to_value(cfg).map_err(|e| NlbacError::json("nlbac config", e))
        }
        PPO_LAG => on_policy::resolve_config::<PpoLag>(&layers),
        TRPO_LAG => on_policy::resolve_config::<TrpoLag>(&layers),
        CPO => on_policy::resolve_config::<Cpo>(&layers),
        LAC => off_policy::resolve_config::<LacAgent>(&layers),
        SAC_RCBF => {
            let cfg = off_policy::resolve_config::<SacRcbfAgent>(&layers)?;
            task.robust_cbf(&cfg["safety"]["qp"])?;
            Ok(cfg)
        }
        MBPPO_LAG => mbppo_lag::resolve_config(&layers),
        other => Err(unknown(other)),
    }
}

/// A saved config of `algo` (a run's `config.json`) in today's layout, so
/// that it compares equal to a freshly resolved one: NLBAC's old layout is
/// migrated ([`NlbacConfig::migrate_legacy`]), and every algorithm's config
/// is completed with the defaults of fields added since it was written (a
/// config that does not parse is returned as it is, and then differs).
pub fn migrate_saved_config(algo: &str, mut config: Value) -> Value {
    if algo == NLBAC {
        NlbacConfig::migrate_legacy(&mut config);
    }
    let completed = match algo {
        NLBAC => completed::<NlbacConfig>(&config),
        PPO_LAG => completed::<<PpoLag as ActorUpdate>::Config>(&config),
        TRPO_LAG => completed::<<TrpoLag as ActorUpdate>::Config>(&config),
        CPO => completed::<<Cpo as ActorUpdate>::Config>(&config),
        LAC => completed::<<LacAgent as OffPolicyAgent>::Config>(&config),
        SAC_RCBF => completed::<<SacRcbfAgent as OffPolicyAgent>::Config>(&config),
        MBPPO_LAG => completed::<MbppoLagConfig>(&config),
        _ => None,
    };
    completed.unwrap_or(config)
}

/// `config` read as a `C` (missing fields at their defaults) and written
/// back; `None` if it does not parse.
fn completed<C: DeserializeOwned + Serialize>(config: &Value) -> Option<Value> {
    serde_json::from_value::<C>(config.clone()).and_then(serde_json::to_value).ok()
}

/// A fresh run of `algo` on `env` with a resolved `config`.
pub fn start_run(algo: &str, env: &str, config: &Value, seed: u64) -> Result<Box<dyn TrainingRun>> {
    match algo {
        NLBAC => Ok(Box::new(NlbacTrainer::with_defaults(nlbac_config(config)?, env, seed)?)),
        PPO_LAG => on_policy::start_run::<PpoLag>(config, env, seed),
        TRPO_LAG => on_policy::start_run::<TrpoLag>(config, env, seed),
        CPO => on_policy::start_run::<Cpo>(config, env, seed),
        LAC => off_policy::start_run::<LacAgent>(config, env, seed),
        SAC_RCBF => off_policy::start_run::<SacRcbfAgent>(config, env, seed),
        MBPPO_LAG => mbppo_lag::start_run(config, env, seed),
        other => Err(unknown(other)),
    }
}

/// Continue the run of `algo` saved in `dir`.
pub fn resume_run(algo: &str, env: &str, config: &Value, dir: &Path) -> Result<Box<dyn TrainingRun>> {
    match algo {
        NLBAC => {
            let cfg = nlbac_config(config)?;
            let (env, parts) = task_setup(env, &cfg)?;
            Ok(Box::new(NlbacTrainer::resume(cfg, env, parts, dir)?))
        }
        PPO_LAG => on_policy::resume_run::<PpoLag>(config, env, dir),
        TRPO_LAG => on_policy::resume_run::<TrpoLag>(config, env, dir),
        CPO => on_policy::resume_run::<Cpo>(config, env, dir),
        LAC => off_policy::resume_run::<LacAgent>(config, env, dir),
        SAC_RCBF => off_policy::resume_run::<SacRcbfAgent>(config, env, dir),
        MBPPO_LAG => mbppo_lag::resume_run(config, env, dir),
        other => Err(unknown(other)),
    }
}

/// The trained controller stored in a checkpoint, and its environment.
pub fn load_controller(path: &Path) -> Result<(Box<dyn Controller>, Box<dyn Env>)> {
    let meta = checkpoint::read_metadata_only(path)?;
    match meta.algo.as_str() {
        NLBAC => {
            let ck = checkpoint::load(path)?;
            let cfg = NlbacConfig::from_value(&ck.meta.config, &format!("{}: its config", path.display()))?;
            let (env, parts) = task_setup(&ck.meta.env, &cfg)?;
            check_switch(&ck, parts.switch.as_ref())?;
            let (agent, switch, _) = build_agent(cfg, env.as_ref(), parts, &mut seeded(0))?;
            agent.import_networks(&ck)?;
            Ok((Box::new(NlbacController::new(agent, switch)), env))
        }
        PPO_LAG => on_policy::load_controller::<PpoLag>(&checkpoint::load(path)?),
        TRPO_LAG => on_policy::load_controller::<TrpoLag>(&checkpoint::load(path)?),
        CPO => on_policy::load_controller::<Cpo>(&checkpoint::load(path)?),
        LAC => off_policy::load_controller::<LacAgent>(&checkpoint::load(path)?),
        SAC_RCBF => off_policy::load_controller::<SacRcbfAgent>(&checkpoint::load(path)?),
        MBPPO_LAG => mbppo_lag::load_controller(&checkpoint::load(path)?),
        other => Err(NlbacError::checkpoint(path, format!("holds algorithm `{other}`, which this build cannot run; known: {}", ALGOS.join(", ")))),
    }
}
