//! `nlbac check-update`: replay a recorded update of the authors' code through
//! this library's own update, and report how far every number is.
//!
//! A record (`golden_update_seed0.safetensors` + its `.json`) holds, for
//! updates `k = 0, 1, 2`: all weights before and after, the Adam moments,
//! the batches, the five noise tensors and the intermediates. Each update `k`
//! starts from the record's own state before it (`before` for `k = 0`,
//! `after{k-1}` otherwise), so one update's rounding does not leak into the
//! next and each line judges exactly one call of [`NlbacAgent::update`].
//!
//! # Tolerance
//! Float32 sums differ in order between libraries, so agreement is to float32
//! rounding, not bit for bit:
//! - **losses and constraint internals** (hinged means `f_i`, multipliers,
//!   penalty, predicted states): relative deviation `|ours - ref| / max(|ref|, 1e-6)`
//!   at most [`DEFAULT_VALUE_TOL`] = 1e-4. The floor 1e-6 treats values that
//!   are zero in the reference (e.g. `f_cbf34`) as absolute.
//! - **weights**: Adam's first steps move each element by about `lr` in the
//!   direction of `sign(g)`, so an element whose gradient is at rounding
//!   level may move the other way (a deviation of about `2 lr`, relative
//!   100 %). We therefore measure each network's deviation in units of its
//!   learning rate, `|ours - ref| / lr`, and require its 99.9th percentile to
//!   be at most [`DEFAULT_WEIGHT_TOL`] = 0.01 (1 % of one step) while
//!   reporting the maximum. A wrong formula moves most elements by `O(lr)`,
//!   far above that.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use serde_json::{json, Value};

use crate::algo::nlbac::train::{build_agent, task_setup};
use crate::algo::nlbac::{NlbacAgent, NlbacConfig, UpdateInputs, UpdateNoise, UpdateRecord};
use crate::buffer::Batch;
use crate::error::{NlbacError, Result};
use crate::rng::seeded;

/// Default relative tolerance of losses and constraint internals.
pub const DEFAULT_VALUE_TOL: f64 = 1e-4;
/// Default tolerance of the 99.9th-percentile weight deviation, in learning rates.
pub const DEFAULT_WEIGHT_TOL: f64 = 0.01;

/// Reference module name -> (our network name, its learning rate field).
const NETS: [(&str, &str); 7] = [
    ("policy", "policy"),
    ("backup_policy", "backup_policy"),
    ("critic", "critic"),
    ("critic_target", "critic_target"),
    ("lyapunovNet", "lyapunov"),
    ("lyapunovNet_target", "lyapunov_target"),
    ("neural_ode_model", "node"),
];

/// Reference optimizer name -> (reference module name in `optim.*`, our Adam slot prefix).
const OPTIMS: [(&str, &str, &str); 7] = [
    ("critic_optim", "critic", "critic"),
    ("lyaNet_optim", "lyapunovNet", "lyapunov"),
    ("policy_optim", "policy", "policy"),
    ("backup_policy_optim", "backup_policy", "backup_policy"),
    ("neural_ode_model_optimizer", "neural_ode_model", "node"),
    ("alpha_optim", "log_alpha", "policy_log_alpha"),
    ("backup_alpha_optim", "backup_log_alpha", "backup_policy_log_alpha"),
];

struct Record {
    path: PathBuf,
    tensors: std::collections::HashMap<String, Tensor>,
    json: Value,
}

impl Record {
    fn load(path: &Path) -> Result<Self> {
        let tensors =
            candle_core::safetensors::load(path, &Device::Cpu).map_err(|e| NlbacError::SafeTensors { path: path.to_path_buf(), message: e.to_string() })?;
        let json_path = path.with_extension("json");
        let text = std::fs::read_to_string(&json_path).map_err(|e| NlbacError::io(&json_path, e))?;
        let json = serde_json::from_str(&text).map_err(|e| NlbacError::json(json_path.display().to_string(), e))?;
        Ok(Self { path: path.to_path_buf(), tensors, json })
    }

    fn tensor(&self, name: &str) -> Result<Tensor> {
        self.tensors.get(name).cloned().ok_or_else(|| NlbacError::checkpoint(&self.path, format!("record lacks tensor `{name}`")))
    }

    /// A record field `(B,)` or `(B, w)` as a `(B, w)` f32 tensor.
    fn column(&self, name: &str) -> Result<Tensor> {
        let t = self.tensor(name)?.to_dtype(DType::F32)?;
        Ok(if t.rank() == 1 { t.unsqueeze(1)? } else { t })
    }

    fn batch(&self, prefix: &str) -> Result<Batch> {
        let c = |f: &str| self.column(&format!("{prefix}.{f}"));
        let reward = c("reward")?;
        Ok(Batch {
            obs: c("state")?,
            action: c("action")?,
            // Car following's record: no learned barrier, so no barrier signal.
            barrier_signal: reward.zeros_like()?,
            reward,
            lyapunov_cost: c("constraint")?,
            lyapunov_input: c("previous_positions")?,
            next_lyapunov_input: c("next_positions")?,
            next_obs: c("next_state")?,
            mask: c("mask")?,
            t: c("t")?,
            next_t: c("next_t")?,
        })
    }

    fn json_at(&self, pointer: &str) -> Result<&Value> {
        self.json.pointer(pointer).ok_or_else(|| NlbacError::checkpoint(&self.path, format!("record JSON lacks `{pointer}`")))
    }

    fn f64_at(&self, pointer: &str) -> Result<f64> {
        let v = self.json_at(pointer)?;
        match v {
            Value::String(s) if s == "nan" => Ok(f64::NAN),
            Value::String(s) if s == "inf" => Ok(f64::INFINITY),
            _ => v.as_f64().ok_or_else(|| NlbacError::checkpoint(&self.path, format!("`{pointer}` is not a number"))),
        }
    }

    fn list_at(&self, pointer: &str) -> Result<Vec<f64>> {
        let v = self.json_at(pointer)?;
        v.as_array()
            .map(|a| a.iter().filter_map(Value::as_f64).collect())
            .ok_or_else(|| NlbacError::checkpoint(&self.path, format!("`{pointer}` is not a list")))
    }
}

fn rel(ours: f64, reference: f64) -> f64 {
    if ours == reference || (ours.is_nan() && reference.is_nan()) {
        return 0.0;
    }
    (ours - reference).abs() / reference.abs().max(1e-6)
}

fn tensor_rel(ours: &Tensor, reference: &Tensor) -> Result<f64> {
    let a = ours.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?;
    let b = reference.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?;
    if a.len() != b.len() {
        return Err(NlbacError::shape("predicted states", b.len(), a.len()));
    }
    let scale = b.iter().fold(0.0f64, |m, v| m.max(v.abs())).max(1e-6);
    Ok(a.iter().zip(&b).fold(0.0f64, |m, (x, y)| m.max((x - y).abs())) / scale)
}

/// Load the record's state before update `k` into a fresh agent.
fn agent_before(rec: &Record, k: usize) -> Result<NlbacAgent> {
    let cfg = NlbacConfig::default();
    let (env, parts) = task_setup(crate::task::car_following::NAME, &cfg)?;
    let (mut agent, _, _) = build_agent(cfg, env.as_ref(), parts, &mut seeded(0))?;
    let snap = if k == 0 { "before".to_string() } else { format!("after{}", k - 1) };
    for (theirs, ours) in NETS {
        let prefix = format!("{snap}.{theirs}.");
        let group: BTreeMap<String, Tensor> =
            rec.tensors.iter().filter_map(|(n, t)| n.strip_prefix(&prefix).map(|rest| (rest.to_string(), t.clone()))).collect();
        agent.network(ours)?.import(&format!("record {prefix}"), &group)?;
    }
    agent.primary.actor.log_alpha.set(&rec.tensor(&format!("{snap}.log_alpha"))?.to_dtype(DType::F32)?.reshape(1)?)?;
    agent.backup.actor.log_alpha.set(&rec.tensor(&format!("{snap}.backup_log_alpha"))?.to_dtype(DType::F32)?.reshape(1)?)?;
    let scalars = format!("/snapshots_scalars/{snap}");
    agent.primary.actor.alpha = rec.f64_at(&format!("{scalars}/alpha"))? as f32;
    agent.backup.actor.alpha = rec.f64_at(&format!("{scalars}/backup_alpha"))? as f32;
    agent.penalty.0 = rec.f64_at(&format!("{scalars}/augmented_term"))?;
    agent.primary.lagrangian.set_values(&rec.list_at(&format!("{scalars}/lambda_values"))?)?;
    agent.backup.lagrangian.set_values(&rec.list_at(&format!("{scalars}/backup_lambda_values"))?)?;
    if k > 0 {
        for (optim, theirs, ours) in OPTIMS {
            let step = rec.f64_at(&format!("/optimizer_steps/{snap}/{optim}"))? as u64;
            let adam = agent.optimizer(ours)?;
            let names: Vec<String> = adam.state().map(|(n, ..)| n.to_string()).collect();
            for name in names {
                let param = name.strip_prefix(ours).unwrap_or(&name).trim_start_matches('.');
                let base = if param.is_empty() { format!("{snap}.optim.{theirs}") } else { format!("{snap}.optim.{theirs}.{param}") };
                let m = rec.tensor(&format!("{base}.exp_avg"))?.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()?;
                let v = rec.tensor(&format!("{base}.exp_avg_sq"))?.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()?;
                adam.set_state(&name, m, v, step)?;
            }
        }
    }
    agent.updates = k as u64;
    Ok(agent)
}

fn weight_deviation(agent: &NlbacAgent, rec: &Record, k: usize) -> Result<Value> {
    let mut out = serde_json::Map::new();
    for (theirs, ours) in NETS {
        let lr = agent.learning_rate(ours)?;
        let mut devs = Vec::new();
        for (name, var) in agent.network(ours)?.named_vars() {
            let reference = rec.tensor(&format!("after{k}.{theirs}.{name}"))?.to_dtype(DType::F32)?;
            let a = var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
            let b = reference.flatten_all()?.to_vec1::<f32>()?;
            devs.extend(a.iter().zip(&b).map(|(x, y)| ((x - y).abs() as f64) / lr));
        }
        devs.sort_by(|a, b| a.total_cmp(b));
        let q = devs[((devs.len() as f64 * 0.999) as usize).min(devs.len().saturating_sub(1))];
        let max = devs.last().copied().unwrap_or(0.0);
        out.insert(ours.to_string(), json!({ "q999_in_lr": q, "max_in_lr": max }));
    }
    Ok(Value::Object(out))
}

fn compare(rec: &Record, k: usize, r: &UpdateRecord) -> Result<Value> {
    let u = format!("/updates/{k}");
    let mut values = serde_json::Map::new();
    let mut put = |name: &str, ours: f64, reference: f64| {
        values.insert(name.to_string(), json!({ "ours": ours, "ref": reference, "rel": rel(ours, reference) }));
    };
    put("qf1_loss", r.qf1_loss as f64, rec.f64_at(&format!("{u}/returned/qf1_loss"))?);
    put("qf2_loss", r.qf2_loss as f64, rec.f64_at(&format!("{u}/returned/qf2_loss"))?);
    put("lf_loss", r.lyapunov_loss as f64, rec.f64_at(&format!("{u}/returned/lf_loss"))?);
    put("policy_loss_1", r.primary.sac_loss as f64, rec.f64_at(&format!("{u}/returned/policy_loss_1"))?);
    put("backup_policy_loss_1", r.backup.sac_loss as f64, rec.f64_at(&format!("{u}/losses_and_locals/backup_policy_loss_1"))?);
    put("alpha_loss", r.primary.alpha_loss as f64, rec.f64_at(&format!("{u}/returned/alpha_loss"))?);
    put("backup_alpha_loss", r.backup.alpha_loss as f64, rec.f64_at(&format!("{u}/losses_and_locals/backup_alpha_loss"))?);
    put("alpha", r.alpha as f64, rec.f64_at(&format!("{u}/returned/alpha"))?);
    put("backup_policy_loss_2", r.backup.constraint_loss.unwrap_or(0.0) as f64, rec.f64_at(&format!("{u}/losses_and_locals/backup_policy_loss_2"))?);
    let p2 = rec.f64_at(&format!("{u}/losses_and_locals/policy_loss_2"))?;
    if p2.is_finite() {
        put("policy_loss_2", r.primary.constraint_loss.unwrap_or(0.0) as f64, p2);
    }
    if let Some(m) = r.node_mse {
        put("node_mse", m as f64, rec.f64_at(&format!("{u}/node_train_step/mse_loss"))?);
    }
    let pc = format!("{u}/primary_constraint_part");
    let bc = format!("{u}/backup_constraint_part");
    for (i, f) in ["f_cbf23", "f_cbf34", "f_clf"].iter().enumerate() {
        put(f, r.primary.expectations[i], rec.f64_at(&format!("{pc}/{f}"))?);
    }
    for (i, f) in ["f_cbf23", "f_cbf34"].iter().enumerate() {
        put(&format!("backup_{f}"), r.backup.expectations[i], rec.f64_at(&format!("{bc}/{f}"))?);
    }
    let ratio = rec.f64_at(&format!("{pc}/ratio_used"))?;
    put("clf_ratio", r.primary.clf_ratio, ratio);
    for (i, l) in rec.list_at(&format!("{pc}/lambda_values_after"))?.iter().enumerate() {
        put(&format!("lambda_{i}"), r.primary.multipliers[i], *l);
    }
    for (i, l) in rec.list_at(&format!("{bc}/backup_lambda_values_after"))?.iter().enumerate() {
        put(&format!("backup_lambda_{i}"), r.backup.multipliers[i], *l);
    }
    put("penalty", r.penalty, rec.f64_at(&format!("{bc}/augmented_term_after"))?);
    for (name, states, prefix) in [("primary", &r.primary.predicted_states, "cbf"), ("backup", &r.backup.predicted_states, "bcbf")] {
        for (j, field) in [(1, "next_state_pred"), (2, "next_next_state_pred")] {
            let reference = rec.tensor(&format!("u{k}.{prefix}.{field}"))?;
            let d = tensor_rel(&states[j], &reference)?;
            values.insert(format!("{name}_x{j}"), json!({ "rel": d }));
        }
    }
    Ok(Value::Object(values))
}

/// A tolerance must be a finite number `>= 0`: an infinite or NaN one would
/// make the check pass or fail whatever the replay gives.
pub fn check_tolerance(name: &str, tol: f64) -> Result<()> {
    if tol.is_finite() && tol >= 0.0 {
        Ok(())
    } else {
        Err(NlbacError::InvalidArgument(format!("{name} = {tol}: must be a finite number >= 0")))
    }
}

/// Replay every update of the record; print one JSON line per update to
/// `out`; return whether all were within tolerance.
pub fn run_check_update(record: &Path, value_tol: f64, weight_tol: f64, out: &mut dyn std::io::Write) -> Result<bool> {
    check_tolerance("value_tol", value_tol)?;
    check_tolerance("weight_tol", weight_tol)?;
    let rec = Record::load(record)?;
    let n = rec.json_at("/updates")?.as_array().map_or(0, Vec::len);
    if n == 0 {
        return Err(NlbacError::checkpoint(record, "record holds no updates"));
    }
    let mut all_ok = true;
    for k in 0..n {
        let mut agent = agent_before(&rec, k)?;
        let batch = rec.batch(&format!("u{k}.batch"))?;
        let node_batch = if agent.node_step_due() { Some(vec![rec.batch(&format!("u{k}.node_batch"))?.dynamics()]) } else { None };
        let noise = UpdateNoise {
            target: rec.column(&format!("u{k}.noise.0"))?,
            primary: rec.column(&format!("u{k}.noise.1"))?,
            backup: rec.column(&format!("u{k}.noise.2"))?,
            primary_rollout: vec![rec.column(&format!("u{k}.noise.3"))?],
            backup_rollout: vec![rec.column(&format!("u{k}.noise.4"))?],
        };
        let r = agent.update(&UpdateInputs { batch: &batch, node_batch: node_batch.as_deref(), noise: &noise })?;
        let values = compare(&rec, k, &r)?;
        let weights = weight_deviation(&agent, &rec, k)?;
        let worst_value =
            values.as_object().map(|m| m.values().filter_map(|v| v.get("rel").and_then(Value::as_f64)).fold(0.0, f64::max)).unwrap_or(f64::INFINITY);
        let worst_weight =
            weights.as_object().map(|m| m.values().filter_map(|v| v.get("q999_in_lr").and_then(Value::as_f64)).fold(0.0, f64::max)).unwrap_or(f64::INFINITY);
        let ok = worst_value <= value_tol && worst_weight <= weight_tol;
        all_ok &= ok;
        let line = json!({
            "update": k,
            "pass": ok,
            "worst_value_rel": worst_value,
            "worst_weight_q999_in_lr": worst_weight,
            "values": values,
            "weights": weights,
        });
        writeln!(out, "{line}").map_err(|e| NlbacError::io("<stdout>", e))?;
    }
    Ok(all_ok)
}
