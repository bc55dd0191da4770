//! Algorithm names and what each provides: its resolved config, a fresh or
//! resumed [`TrainingRun`], and a [`Controller`] rebuilt from a checkpoint.
//! Adding an algorithm means adding one arm to each function here.

use std::path::Path;

use serde_json::Value;

use super::nlbac::train::{agent_spec, default_constraints, ALGO as NLBAC};
use super::nlbac::{NlbacAgent, NlbacConfig, NlbacController, NlbacTrainer};
use super::lac::{LacAgent, LAC};
use super::mbppo_lag::{self, MBPPO_LAG};
use super::on_policy::{self, Cpo, PpoLag, TrpoLag, CPO, PPO_LAG, TRPO_LAG};
use super::sac::run as off_policy;
use super::sac_rcbf::{SacRcbfAgent, SAC_RCBF};
use super::{Controller, TrainingRun};
use crate::checkpoint;
use crate::env::{make_env, Env};
use crate::error::{NlbacError, Result};
use crate::rng::seeded;

/// The algorithms `nlbac train` knows.
pub const ALGOS: &[&str] = &[NLBAC, SAC_RCBF, MBPPO_LAG, LAC, CPO, PPO_LAG, TRPO_LAG];

fn unknown(algo: &str) -> NlbacError {
    NlbacError::InvalidArgument(format!("unknown algorithm `{algo}`; known: {}", ALGOS.join(", ")))
}

fn nlbac_config(config: &Value) -> Result<NlbacConfig> {
    super::parse_config_with(NLBAC, config, NlbacConfig::validate)
}

/// The full config of `algo` as JSON: the defaults, overridden by the JSON
/// file `file` if given (unknown keys and invalid values are errors).
pub fn resolve_config(algo: &str, file: Option<&Path>) -> Result<Value> {
    let text = match file {
        Some(p) => Some((std::fs::read_to_string(p).map_err(|e| NlbacError::io(p, e))?, p.display().to_string())),
        None => None,
    };
    match algo {
        NLBAC => {
            let cfg = match &text {
                Some((t, ctx)) => NlbacConfig::from_json(t, ctx)?,
                None => NlbacConfig::default(),
            };
            serde_json::to_value(cfg).map_err(|e| NlbacError::json("nlbac config", e))
        }
        PPO_LAG => on_policy::resolve_config::<PpoLag>(text.as_ref().map(|(t, c)| (t.as_str(), c.as_str()))),
        TRPO_LAG => on_policy::resolve_config::<TrpoLag>(text.as_ref().map(|(t, c)| (t.as_str(), c.as_str()))),
        CPO => on_policy::resolve_config::<Cpo>(text.as_ref().map(|(t, c)| (t.as_str(), c.as_str()))),
        LAC => off_policy::resolve_config::<LacAgent>(text.as_ref().map(|(t, c)| (t.as_str(), c.as_str()))),
        SAC_RCBF => off_policy::resolve_config::<SacRcbfAgent>(text.as_ref().map(|(t, c)| (t.as_str(), c.as_str()))),
        MBPPO_LAG => mbppo_lag::resolve_config(text.as_ref().map(|(t, c)| (t.as_str(), c.as_str()))),
        other => Err(unknown(other)),
    }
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
            let constraints = default_constraints(env, &cfg)?;
            Ok(Box::new(NlbacTrainer::resume(cfg, make_env(env)?, constraints, dir)?))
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
            let cfg: NlbacConfig = serde_json::from_value(ck.meta.config.clone())
                .map_err(|e| NlbacError::checkpoint(path, format!("its config does not parse: {e}")))?;
            let env = make_env(&ck.meta.env)?;
            let constraints = default_constraints(&ck.meta.env, &cfg)?;
            let agent = NlbacAgent::new(cfg, agent_spec(env.as_ref())?, constraints, &mut seeded(0))?;
            agent.import_networks(&ck)?;
            Ok((Box::new(NlbacController::new(agent)), env))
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
