//! Adam with a checkpointable state.
//!
//! `candle_nn::AdamW` keeps its moments private and defaults to weight decay
//! 0.01, so it can neither reproduce PyTorch's `Adam` nor be resumed. This
//! optimizer follows PyTorch's single-tensor `Adam` update exactly, in f32:
//! ```text
//! m <- m + (1 - b1) (g - m)            v <- b2 v + (1 - b2) g g
//! p <- p - lr / (1 - b1^k) * m / (sqrt(v) / sqrt(1 - b2^k) + eps)
//! ```
//! with a per-parameter step counter `k`. A parameter whose gradient is absent
//! from the `GradStore` is skipped, as PyTorch skips parameters with no grad.
//!
//! **Sub-normal moments are flushed to zero.** A parameter whose gradient is
//! exactly 0 for a long time (a dead ReLU unit's weights) has moments that
//! decay into the f32 sub-normal range (below 1.18e-38) and then stick there:
//! `k * 2^-149 * 0.999` rounds back to `k * 2^-149` for `k < 500`. Every later
//! step then does sub-normal arithmetic, which costs a microcode assist per
//! operation on x86; late in a 200-episode NLBAC run 26-30 % of all moments
//! were sub-normal and Adam took a quarter of the training time
//! (`paper/performance.md`). Flushing changes no parameter value in practice:
//! with a sub-normal `v`, `sqrt(v) / sqrt(1 - b2^k) <= 3.4e-18`, below half an
//! ulp of `eps = 1e-8`, so the denominator is bit-identical; a sub-normal `m`
//! moves `p` by at most `1.2e-38 / eps * lr / (1 - b1) ~ 1e-32`, which changes
//! only a parameter with `|p| < 2e-25`. Only the stored moments differ
//! (sub-normal against 0). `tests/adam.rs` checks both statements.

use candle_core::{backprop::GradStore, Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::error::{NlbacError, Result};

/// Adam hyperparameters (PyTorch defaults except the learning rate).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdamConfig {
    /// Learning rate.
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator epsilon.
    pub eps: f64,
}

impl AdamConfig {
    /// PyTorch's defaults with learning rate `lr`.
    pub fn with_lr(lr: f64) -> Self {
        Self { lr, beta1: 0.9, beta2: 0.999, eps: 1e-8 }
    }
}

struct Slot {
    name: String,
    var: Var,
    exp_avg: Vec<f32>,
    exp_avg_sq: Vec<f32>,
    step: u64,
}

/// Moments below the smallest normal f32 become 0 (see the module doc).
#[inline(always)]
fn flush_subnormal(x: f32) -> f32 {
    if x.abs() < f32::MIN_POSITIVE {
        0.0
    } else {
        x
    }
}

/// Adam over a fixed, named list of variables.
pub struct Adam {
    config: AdamConfig,
    slots: Vec<Slot>,
}

impl Adam {
    /// An optimizer over `params` (names are used for checkpoints and errors).
    pub fn new(params: Vec<(String, Var)>, config: AdamConfig) -> Self {
        let slots = params
            .into_iter()
            .map(|(name, var)| {
                let n = var.elem_count();
                Slot { name, var, exp_avg: vec![0.0; n], exp_avg_sq: vec![0.0; n], step: 0 }
            })
            .collect();
        Self { config, slots }
    }

    /// The hyperparameters.
    pub fn config(&self) -> &AdamConfig {
        &self.config
    }

    /// Change the learning rate (schedules).
    pub fn set_lr(&mut self, lr: f64) {
        self.config.lr = lr;
    }

    /// One Adam step with the gradients found in `grads`. The step is
    /// transactional: every new parameter value and moment is computed first,
    /// and nothing (values, moments, step counts) changes if any parameter
    /// would become non-finite.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        let AdamConfig { lr, beta1, beta2, eps } = self.config;
        let (b1, b2) = ((1.0 - beta1) as f32, beta2 as f32);
        let one_minus_b2 = (1.0 - beta2) as f32;
        let eps = eps as f32;
        let mut staged = Vec::with_capacity(self.slots.len());
        for (idx, slot) in self.slots.iter().enumerate() {
            let Some(g) = grads.get(slot.var.as_tensor()) else { continue };
            let g = g.flatten_all()?.to_vec1::<f32>()?;
            let mut p = slot.var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
            if g.len() != p.len() {
                return Err(NlbacError::shape(format!("gradient of `{}`", slot.name), p.len(), g.len()));
            }
            let k = (slot.step + 1) as i32;
            let step_size = (lr / (1.0 - beta1.powi(k))) as f32;
            let bc2_sqrt = ((1.0 - beta2.powi(k)).sqrt()) as f32;
            let mut m = vec![0.0f32; p.len()];
            let mut v = vec![0.0f32; p.len()];
            let old = slot.exp_avg.iter().zip(&slot.exp_avg_sq);
            for ((((p, m), v), g), (m_old, v_old)) in p.iter_mut().zip(&mut m).zip(&mut v).zip(&g).zip(old) {
                let m_new = m_old + b1 * (g - m_old);
                let v_new = v_old * b2 + one_minus_b2 * g * g;
                let denom = v_new.sqrt() / bc2_sqrt + eps;
                *p += -step_size * (m_new / denom);
                *m = flush_subnormal(m_new);
                *v = flush_subnormal(v_new);
            }
            if let Some(bad) = p.iter().position(|x| !x.is_finite()) {
                return Err(NlbacError::NonFinite(format!(
                    "parameter `{}` element {bad} would become {} (gradient {}); the step was not applied",
                    slot.name, p[bad], g[bad]
                )));
            }
            staged.push((idx, p, m, v));
        }
        for (idx, p, m, v) in staged {
            let slot = &mut self.slots[idx];
            slot.var.set(&Tensor::from_vec(p, slot.var.shape(), slot.var.device())?)?;
            slot.exp_avg = m;
            slot.exp_avg_sq = v;
            slot.step += 1;
        }
        Ok(())
    }

    /// The state as checkpoint tensors: `prefix.<name>.exp_avg|exp_avg_sq` (f32,
    /// the parameter's shape) and `prefix.<name>.step` (a 1-element f64; exact
    /// for counts below 2^53).
    pub fn export(&self, prefix: &str) -> Result<Vec<(String, Tensor)>> {
        let mut out = Vec::with_capacity(self.slots.len() * 3);
        for s in &self.slots {
            let shape = s.var.shape();
            let dev = s.var.device();
            out.push((format!("{prefix}.{}.exp_avg", s.name), Tensor::from_vec(s.exp_avg.clone(), shape, dev)?));
            out.push((format!("{prefix}.{}.exp_avg_sq", s.name), Tensor::from_vec(s.exp_avg_sq.clone(), shape, dev)?));
            out.push((format!("{prefix}.{}.step", s.name), Tensor::from_vec(vec![s.step as f64], 1, dev)?));
        }
        Ok(out)
    }

    /// Restore the state written by [`Adam::export`]; `lookup(name, shape)`
    /// returns the stored tensor (and errors, naming it, when it is absent or
    /// has another shape).
    pub fn import(&mut self, prefix: &str, lookup: &dyn Fn(&str, &[usize]) -> Result<Tensor>) -> Result<()> {
        for s in &mut self.slots {
            let dims = s.var.dims().to_vec();
            let m = lookup(&format!("{prefix}.{}.exp_avg", s.name), &dims)?;
            let v = lookup(&format!("{prefix}.{}.exp_avg_sq", s.name), &dims)?;
            let k = lookup(&format!("{prefix}.{}.step", s.name), &[1])?;
            s.exp_avg = m.flatten_all()?.to_vec1::<f32>()?;
            s.exp_avg_sq = v.flatten_all()?.to_vec1::<f32>()?;
            let k = k.to_vec1::<f64>()?[0];
            if !(k >= 0.0 && k.fract() == 0.0) {
                return Err(NlbacError::InvalidArgument(format!("{prefix}.{}.step = {k} is not a count", s.name)));
            }
            s.step = k as u64;
        }
        Ok(())
    }

    /// Set the moments and step of one parameter directly (used to replay a
    /// recorded optimizer state).
    pub fn set_state(&mut self, name: &str, exp_avg: Vec<f32>, exp_avg_sq: Vec<f32>, step: u64) -> Result<()> {
        let slot = self
            .slots
            .iter_mut()
            .find(|s| s.name == name)
            .ok_or_else(|| NlbacError::InvalidArgument(format!("Adam has no parameter `{name}`")))?;
        if exp_avg.len() != slot.exp_avg.len() || exp_avg_sq.len() != slot.exp_avg.len() {
            return Err(NlbacError::shape(format!("Adam state of {name}"), slot.exp_avg.len(), exp_avg.len()));
        }
        slot.exp_avg = exp_avg;
        slot.exp_avg_sq = exp_avg_sq;
        slot.step = step;
        Ok(())
    }

    /// `(name, exp_avg, exp_avg_sq, step)` of every parameter.
    pub fn state(&self) -> impl Iterator<Item = (&str, &[f32], &[f32], u64)> {
        self.slots.iter().map(|s| (s.name.as_str(), s.exp_avg.as_slice(), s.exp_avg_sq.as_slice(), s.step))
    }
}
