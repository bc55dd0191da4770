//! Running observation normalisation, as OmniSafe's `ObsNormalize` wrapper
//! does it (`omnisafe/common/normalizer.py`, `envs/wrapper.py`).
//!
//! The statistics are the exact running mean and sum of squared deviations
//! of every observation pushed so far (Chan, Golub and LeVeque's pairwise
//! update, one row at a time, f64):
//! ```text
//! n' = n + 1,   delta = x - mean,   mean' = mean + delta / n',
//! sumsq' = sumsq + delta^2 n / n'
//! std = max( sqrt(sumsq / (n - 1)), STD_FLOOR )          (sample std, floored)
//! normalize(x) = clamp( (x - mean) / std, -clip, clip )   (identity while n <= 1)
//! ```
//! [`ObsNormalizer::observe`] pushes the observation *then* normalises it
//! (OmniSafe's order: the first observation passes through unchanged);
//! [`ObsNormalizer::normalize`] leaves the statistics alone (acting from a
//! checkpoint, imagined rollouts). A disabled normaliser only converts to f32,
//! so the networks see exactly what they saw before normalisation existed.
//!
//! Checkpoint tensors under `prefix.`: `count` `[1]` i64, `mean` and `sumsq`
//! `[dim]` f64 (nothing when disabled).

use std::collections::BTreeMap;

use candle_core::{Device, Tensor};

use crate::error::{NlbacError, Result};

/// The smallest standard deviation an observation dimension is divided by
/// (OmniSafe's floor; keeps constant dimensions, such as the car positions at
/// reset, from blowing up).
pub const STD_FLOOR: f64 = 1e-2;

/// A running mean/std normaliser of `dim`-wide observations (or a plain f32
/// conversion when disabled).
#[derive(Clone, Debug, PartialEq)]
pub struct ObsNormalizer {
    enabled: bool,
    clip: f64,
    count: u64,
    mean: Vec<f64>,
    sumsq: Vec<f64>,
}

impl ObsNormalizer {
    /// A normaliser with no statistics yet; `clip > 0` bounds the normalised
    /// values to `[-clip, clip]`. `enabled = false`: the identity.
    pub fn new(dim: usize, enabled: bool, clip: f64) -> Result<Self> {
        if enabled && !(clip > 0.0 && clip.is_finite()) {
            return Err(NlbacError::InvalidArgument(format!("observation normaliser: clip {clip} must be positive and finite")));
        }
        Ok(Self { enabled, clip, count: 0, mean: vec![0.0; dim], sumsq: vec![0.0; dim] })
    }

    /// Whether it normalises at all.
    pub fn enabled(&self) -> bool {
        self.enabled
    }

    /// Observations pushed so far.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// The running mean `(dim)`.
    pub fn mean(&self) -> &[f64] {
        &self.mean
    }

    /// The floored sample standard deviation `(dim)` (all 1 while `count <= 1`).
    pub fn std(&self) -> Vec<f64> {
        if self.count <= 1 {
            return vec![1.0; self.mean.len()];
        }
        self.sumsq.iter().map(|s| (s / (self.count - 1) as f64).sqrt().max(STD_FLOOR)).collect()
    }

    fn check(&self, x: &[f64]) -> Result<()> {
        if x.len() != self.mean.len() {
            return Err(NlbacError::shape("observation to normalise", self.mean.len(), x.len()));
        }
        Ok(())
    }

    /// Push `x` into the statistics, then normalise it (see the module docs).
    pub fn observe(&mut self, x: &[f64]) -> Result<Vec<f32>> {
        self.check(x)?;
        if self.enabled {
            let n = self.count as f64;
            let n1 = n + 1.0;
            for ((m, s), &v) in self.mean.iter_mut().zip(self.sumsq.iter_mut()).zip(x) {
                let delta = v - *m;
                *m += delta / n1;
                *s += delta * delta * n / n1;
            }
            self.count += 1;
        }
        self.normalize(x)
    }

    /// `x` normalised with the current statistics, which stay as they are.
    pub fn normalize(&self, x: &[f64]) -> Result<Vec<f32>> {
        self.check(x)?;
        if !self.enabled || self.count <= 1 {
            return Ok(x.iter().map(|&v| v as f32).collect());
        }
        let std = self.std();
        Ok(x.iter().zip(&self.mean).zip(&std).map(|((&v, m), s)| ((v - m) / s).clamp(-self.clip, self.clip) as f32).collect())
    }

    /// The statistics as checkpoint tensors under `prefix.` (none when disabled).
    pub fn export(&self, prefix: &str) -> Result<Vec<(String, Tensor)>> {
        if !self.enabled {
            return Ok(Vec::new());
        }
        let dev = Device::Cpu;
        let d = self.mean.len();
        Ok(vec![
            (format!("{prefix}.count"), Tensor::from_vec(vec![self.count as i64], 1, &dev)?),
            (format!("{prefix}.mean"), Tensor::from_vec(self.mean.clone(), d, &dev)?),
            (format!("{prefix}.sumsq"), Tensor::from_vec(self.sumsq.clone(), d, &dev)?),
        ])
    }

    /// Restore what [`ObsNormalizer::export`] wrote; `tensors` is the
    /// checkpoint's group `prefix` (names without the prefix), `what` names it
    /// in errors. A disabled normaliser needs and reads nothing.
    pub fn import(&mut self, what: &str, tensors: &BTreeMap<String, Tensor>) -> Result<()> {
        if !self.enabled {
            return Ok(());
        }
        let d = self.mean.len();
        let get = |name: &str, shape: &[usize]| -> Result<&Tensor> {
            let t = tensors.get(name).ok_or_else(|| NlbacError::InvalidArgument(format!("{what}: no `{name}` (the run normalises observations)")))?;
            if t.dims() != shape {
                return Err(NlbacError::shape(format!("{what}.{name}"), format!("{shape:?}"), format!("{:?}", t.dims())));
            }
            Ok(t)
        };
        let count = get("count", &[1])?.to_vec1::<i64>()?[0];
        let mean = get("mean", &[d])?.to_vec1::<f64>()?;
        let sumsq = get("sumsq", &[d])?.to_vec1::<f64>()?;
        let count = u64::try_from(count).map_err(|_| NlbacError::InvalidArgument(format!("{what}.count is {count}")))?;
        if mean.iter().chain(&sumsq).any(|v| !v.is_finite()) || sumsq.iter().any(|&s| s < 0.0) {
            return Err(NlbacError::InvalidArgument(format!("{what}: mean or sumsq is not finite, or sumsq is negative")));
        }
        self.count = count;
        self.mean = mean;
        self.sumsq = sumsq;
        Ok(())
    }
}
