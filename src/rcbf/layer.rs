//! The safety layer as SAC-RCBF runs it: the GP disturbance model, the ring
//! buffer of its labels with the original's refit schedule, and the CBF-QP.
//!
//! Labels `(x, d)` (`x` the GP's state [`super::RobustCbfModel::gp_state`], `d`
//! [`super::RobustCbfModel::disturbance_label`]) are collected on
//! every `label_every`-th environment step of the first `label_episodes`
//! episodes into a ring buffer of `capacity`; after every `capacity / 10`
//! appended labels the GPs are rebuilt from scratch on the whole buffer
//! (spec `baselines.md` §3.3). Before the first fit the model is
//! the prior (mean 0, std [`super::RobustCbfModel::prior_std`]).
//!
//! A checkpoint holds the buffer, the last fit's training data and its
//! fitted noises (`<prefix>.data.*`, `<prefix>.fit.*`), so a restored layer
//! predicts exactly what the saved one did, and evaluation rebuilds the
//! filter from the file alone.

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use std::sync::Arc;

use super::gp::DisturbanceGp;
use super::qp::QpSolution;
use super::{filter, RobustCbfModel};
use crate::checkpoint::Checkpoint;
use crate::error::{NlbacError, Result};

/// The safety layer's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SafetyLayerConfig {
    /// The task's CBF-QP constants, read by the task's
    /// [`crate::task::Task::robust_cbf`] (its per-task defaults fill them in).
    pub qp: Value,
    /// GP label ring-buffer size (`gp_model_size`; 2000 as Mod-RL-RCBF).
    pub gp_capacity: usize,
    /// A label every this many environment steps (the original: 2).
    pub label_every: u64,
    /// Labels are collected during the first this many episodes (`gp_max_episodes`, 100).
    pub label_episodes: u64,
}

impl Default for SafetyLayerConfig {
    fn default() -> Self {
        Self { qp: json!({}), gp_capacity: 2000, label_every: 2, label_episodes: 100 }
    }
}

impl SafetyLayerConfig {
    /// Check the settings; the error names the bad field.
    pub fn validate(&self) -> Result<()> {
        if !self.qp.is_object() {
            return Err(NlbacError::Config(format!("safety `qp` must be a JSON object, got {}", self.qp)));
        }
        if self.gp_capacity < 20 || self.label_every == 0 {
            return Err(NlbacError::Config("safety `gp_capacity` must be >= 20 and `label_every` >= 1".into()));
        }
        Ok(())
    }
}

/// The counters of a [`SafetyLayer`] in a checkpoint.
#[derive(Serialize, Deserialize)]
struct LayerState {
    len: usize,
    position: usize,
    since_fit: usize,
    fits: u64,
}

/// The GP, its labels and the QP.
#[derive(Clone)]
pub struct SafetyLayer {
    cfg: SafetyLayerConfig,
    model: Arc<dyn RobustCbfModel>,
    /// Width of the GP's state ([`RobustCbfModel::gp_dim`]).
    gp_dim: usize,
    gp: DisturbanceGp,
    inputs: Vec<f64>,
    targets: Vec<f64>,
    len: usize,
    position: usize,
    since_fit: usize,
    low: Vec<f64>,
    high: Vec<f64>,
    fits: u64,
}

impl SafetyLayer {
    /// A layer with no labels (the GP prior) of the task's `model` for the
    /// action box `[low, high]` (per entry, length [`RobustCbfModel::action_dim`]).
    pub fn new(cfg: SafetyLayerConfig, model: Arc<dyn RobustCbfModel>, low: &[f64], high: &[f64]) -> Result<Self> {
        cfg.validate()?;
        let (gp_dim, act_dim) = (model.gp_dim(), model.action_dim());
        if model.prior_std().len() != gp_dim {
            return Err(NlbacError::shape("robust-CBF GP prior std", gp_dim, model.prior_std().len()));
        }
        if low.len() != act_dim || high.len() != act_dim {
            return Err(NlbacError::shape("safety-layer action box", act_dim, if low.len() != act_dim { low.len() } else { high.len() }));
        }
        if let Some(j) = (0..act_dim).find(|&j| low[j].partial_cmp(&high[j]) != Some(std::cmp::Ordering::Less)) {
            return Err(NlbacError::InvalidArgument(format!("safety-layer action box entry {j}: [{}, {}] is empty", low[j], high[j])));
        }
        let n = cfg.gp_capacity * gp_dim;
        Ok(Self {
            gp: DisturbanceGp::new(model.prior_std()),
            model,
            gp_dim,
            inputs: vec![0.0; n],
            targets: vec![0.0; n],
            len: 0,
            position: 0,
            since_fit: 0,
            low: low.to_vec(),
            high: high.to_vec(),
            fits: 0,
            cfg,
        })
    }

    /// The settings.
    pub fn config(&self) -> &SafetyLayerConfig {
        &self.cfg
    }

    /// The task's model.
    pub fn model(&self) -> &dyn RobustCbfModel {
        self.model.as_ref()
    }

    /// The GP.
    pub fn gp(&self) -> &DisturbanceGp {
        &self.gp
    }

    /// Refits so far.
    pub fn fits(&self) -> u64 {
        self.fits
    }

    /// The filtered action at the unscaled `state` for the nominal `u_nom`
    /// (both per entry), and the QP solution (its active set and affine
    /// coefficients), with the GP's prediction at the state ([`filter`]).
    pub fn filter(&self, state: &[f64], u_nom: &[f64]) -> Result<(Vec<f64>, QpSolution)> {
        let gp = self.gp.predict(&self.model.gp_state(state)?)?;
        filter(self.model.as_ref(), state, &gp, u_nom, &self.low, &self.high)
    }

    /// Whether a label is due at global step `total_steps` of episode `episode`.
    pub fn label_due(&self, episode: u64, total_steps: u64) -> bool {
        episode < self.cfg.label_episodes && total_steps.is_multiple_of(self.cfg.label_every)
    }

    /// Append the label of one transition; refits when due. Returns whether it refitted.
    pub fn add_label(&mut self, state: &[f64], u: &[f64], next_state: &[f64], t: f64, dt: f64) -> Result<bool> {
        let d = self.model.disturbance_label(state, u, next_state, t, dt)?;
        let x = self.model.gp_state(state)?;
        let sd = self.gp_dim;
        if x.len() != sd || d.len() != sd {
            return Err(NlbacError::shape("safety-layer label", sd, if x.len() != sd { x.len() } else { d.len() }));
        }
        let at = self.position * sd;
        self.inputs[at..at + sd].copy_from_slice(&x);
        self.targets[at..at + sd].copy_from_slice(&d);
        self.position = (self.position + 1) % self.cfg.gp_capacity;
        self.len = (self.len + 1).min(self.cfg.gp_capacity);
        self.since_fit += 1;
        if self.since_fit >= self.cfg.gp_capacity / 10 && self.len >= 2 {
            let n = self.len * sd;
            let (x, y) = (self.inputs[..n].to_vec(), self.targets[..n].to_vec());
            self.gp.fit(&x, &y, None)?;
            self.since_fit = 0;
            self.fits += 1;
            return Ok(true);
        }
        Ok(false)
    }

    /// The layer's tensors under `prefix` (f64).
    pub fn export(&self, prefix: &str) -> Result<Vec<(String, Tensor)>> {
        let (dev, sd) = (Device::Cpu, self.gp_dim);
        let n = self.len * sd;
        let mut out = vec![
            (format!("{prefix}.data.inputs"), Tensor::from_vec(self.inputs[..n].to_vec(), (self.len, sd), &dev)?),
            (format!("{prefix}.data.targets"), Tensor::from_vec(self.targets[..n].to_vec(), (self.len, sd), &dev)?),
        ];
        if let (Some((x, y)), Some(h)) = (self.gp.training_data(), self.gp.hyper()) {
            let m = x.len() / sd;
            out.push((format!("{prefix}.fit.inputs"), Tensor::from_vec(x.to_vec(), (m, sd), &dev)?));
            out.push((format!("{prefix}.fit.targets"), Tensor::from_vec(y.to_vec(), (m, sd), &dev)?));
            out.push((format!("{prefix}.fit.noise"), Tensor::from_vec(h.noise.clone(), sd, &dev)?));
        }
        Ok(out)
    }

    /// The layer's scalar state.
    pub fn scalar_state(&self) -> Value {
        json!(LayerState { len: self.len, position: self.position, since_fit: self.since_fit, fits: self.fits })
    }

    /// Restore what [`Self::export`] and [`Self::scalar_state`] wrote.
    pub fn import(&mut self, ck: &Checkpoint, prefix: &str, state: &Value) -> Result<()> {
        let path = &ck.path;
        let LayerState { len, position, since_fit, fits } = ck.parse_state("safety layer state", state)?;
        if len > self.cfg.gp_capacity || position >= self.cfg.gp_capacity {
            return Err(NlbacError::checkpoint(path, format!("safety layer holds {len} labels at {position}, capacity {}", self.cfg.gp_capacity)));
        }
        let values = |name: &str, shape: &[usize]| -> Result<Vec<f64>> {
            Ok(ck.tensor(&format!("{prefix}.{name}"), shape)?.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?)
        };
        let sd = self.gp_dim;
        let n = len * sd;
        self.inputs[..n].copy_from_slice(&values("data.inputs", &[len, sd])?);
        self.targets[..n].copy_from_slice(&values("data.targets", &[len, sd])?);
        self.len = len;
        self.position = position;
        self.since_fit = since_fit;
        self.fits = fits;
        self.gp = DisturbanceGp::new(self.model.prior_std());
        if let Some(t) = ck.get(&format!("{prefix}.fit.inputs")) {
            let m = t.dims().first().copied().unwrap_or(0);
            let x = values("fit.inputs", &[m, sd])?;
            let y = values("fit.targets", &[m, sd])?;
            let noise = values("fit.noise", &[sd])?;
            self.gp.fit(&x, &y, Some(&noise)).map_err(|e| NlbacError::checkpoint(path, format!("its GP does not refit: {e}")))?;
        }
        Ok(())
    }
}
