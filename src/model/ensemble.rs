//! A probabilistic dynamics ensemble (MBPPO-Lagrangian's `model.py`, after
//! MBPO; spec `baselines.md` §4.2).
//!
//! `E` members, each an MLP `x -> [mu, raw] (2 d)` with Swish (`x sigmoid x`)
//! hidden activations, evaluated together: every layer's weight is one
//! `(E, in, out)` tensor and a forward is one fused op per layer over
//! `(member, batch, features)`. The Gaussian head's log-variance is bounded
//! softly (both bounds fixed):
//! ```text
//! lv = max_lv - softplus(max_lv - raw);   lv = min_lv + softplus(lv - min_lv)
//! ```
//! The bounds are soft: `lv` lies in `[min_lv, max_lv + log(1 + e^-(max_lv -
//! min_lv))]`, the upper end 2.8e-5 above 0.5 with the defaults.
//! Inputs are standardised by a [`Scaler`] fit on the training split of each
//! fit; targets (for dynamics: state deltas `s' - s`) are not scaled (the
//! original), or, with `scale_targets`, standardised by a second scaler
//! fit on the same split: `mu` and `lv` are then in standardised target
//! units (so are the log-variance bounds), and predictions and the holdout
//! MSE are mapped back to target units.
//!
//! Training ([`Ensemble::fit`]): a random holdout split (`holdout_ratio`),
//! then epochs of minibatch Adam in which every member sees all training rows
//! in its own random order (no bootstrap resampling), on the loss
//! ```text
//! sum_e mean_{b, j} [ (mu - y)^2 exp(-lv) + lv ]  +  sum_l c_l sum(W_l^2) / 2
//! ```
//! (`c_l` the per-layer L2 coefficients; biases are not decayed). After each
//! epoch the holdout MSE of every member; training stops after more than
//! `patience` consecutive epochs in which no member improved its best holdout
//! MSE of this fit by more than `min_improvement` (relative), see
//! [`EarlyStopping`]. The elites are the members with the lowest final
//! holdout MSE ([`select_elites`]). Weights, optimizer state and elites carry
//! over from one fit to the next: the model is never re-initialised.
//!
//! Randomness (init, holdout split, row orders, predictive samples) comes from
//! the caller's [`SeedRng`], so a fit is a deterministic function of the seed.
//!
//! Devices: the layers, the L2 penalty and Adam run their fused CPU kernels,
//! or their plain Candle compositions off the CPU or with
//! [`crate::nn::Kernels::Plain`] selected ([`crate::nn::dispatch`]); the
//! minibatches are built on the weights' device. The weights are created on
//! the CPU.

use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use rand::seq::SliceRandom;
use rand::Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use crate::checkpoint::Checkpoint;
use crate::error::{NlbacError, Result};
use crate::nn::fused::{member_linear, member_linear_silu};
use crate::nn::ops::sum_of_squares;
use crate::optim::{Adam, AdamConfig};
use crate::rng::{standard_normal_f32, SeedRng};

/// Hyperparameters of the ensemble. Defaults are MBPPO-Lagrangian's
/// (`model.py`, `mbppo_lagrangian.py`) unless a field says otherwise.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnsembleConfig {
    /// Members `E` (8).
    pub members: usize,
    /// Elites used for prediction (6), `<= members`.
    pub elites: usize,
    /// Hidden widths (original: `[200, 200, 200, 200]`).
    pub hidden: Vec<usize>,
    /// L2 coefficient of each layer's weights, one per layer (hidden layers
    /// then the output layer; original: 2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4).
    pub weight_decay: Vec<f64>,
    /// Adam learning rate (1e-3).
    pub lr: f64,
    /// Minibatch size per member (256).
    pub batch_size: usize,
    /// Fraction of the data held out for early stopping and elites (0.2).
    pub holdout_ratio: f64,
    /// Soft upper bound of the log-variance (0.5).
    pub max_logvar: f64,
    /// Soft lower bound of the log-variance (-10).
    pub min_logvar: f64,
    /// Stop after more than this many consecutive epochs without improvement (5).
    pub patience: usize,
    /// Relative holdout-MSE improvement that counts (0.01).
    pub min_improvement: f64,
    /// Most epochs (passes over the training split) per fit; 0 = no cap (the
    /// original has none). A compute guard, see the MBPPO-Lag config.
    pub max_epochs_per_fit: usize,
    /// Standardise the targets per dimension (see the module docs).
    /// **\[ours\]**, off by default (the original). A task whose target
    /// dimensions differ in scale by orders of magnitude needs it: on
    /// Unicycle the per-step `dy` has std 8e-4 against 1.4e-2 for `dx` and
    /// `dtheta`, below both the unscaled fit's error and the noise floor
    /// `exp(min_logvar / 2)` = 6.7e-3 of the log-variance bound, so imagined
    /// paths random-walk out of the data in `y`.
    pub scale_targets: bool,
}

impl Default for EnsembleConfig {
    fn default() -> Self {
        Self {
            members: 8,
            elites: 6,
            hidden: vec![200; 4],
            weight_decay: vec![2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4],
            lr: 1e-3,
            batch_size: 256,
            holdout_ratio: 0.2,
            max_logvar: 0.5,
            min_logvar: -10.0,
            patience: 5,
            min_improvement: 0.01,
            max_epochs_per_fit: 0,
            scale_targets: false,
        }
    }
}

fn bad<T>(field: &str, why: &str) -> Result<T> {
    Err(NlbacError::Config(format!("model.{field}: {why}")))
}

impl EnsembleConfig {
    /// Reject values that cannot work, naming the field.
    pub fn validate(&self) -> Result<()> {
        if self.members == 0 {
            return bad("members", "must be positive");
        }
        if self.elites == 0 || self.elites > self.members {
            return bad("elites", &format!("must lie in 1..={} (members)", self.members));
        }
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            return bad("hidden", "needs at least one layer, all widths positive");
        }
        if self.weight_decay.len() != self.hidden.len() + 1 {
            return bad(
                "weight_decay",
                &format!("needs one coefficient per layer: {} (hidden {} + output), got {}", self.hidden.len() + 1, self.hidden.len(), self.weight_decay.len()),
            );
        }
        if self.weight_decay.iter().any(|c| !(c.is_finite() && *c >= 0.0)) {
            return bad("weight_decay", "coefficients must be finite and >= 0");
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return bad("lr", "must be positive and finite");
        }
        if self.batch_size == 0 {
            return bad("batch_size", "must be positive");
        }
        if !(self.holdout_ratio > 0.0 && self.holdout_ratio < 1.0) {
            return bad("holdout_ratio", "must lie in (0, 1)");
        }
        if !(self.min_logvar.is_finite() && self.max_logvar.is_finite() && self.min_logvar < self.max_logvar) {
            return bad("min_logvar", "the bounds must be finite with min_logvar < max_logvar");
        }
        if !(self.min_improvement >= 0.0 && self.min_improvement.is_finite()) {
            return bad("min_improvement", "must be finite and >= 0");
        }
        Ok(())
    }
}

/// Per-feature standardisation `(x - mean) / std` (population std; a
/// feature with std below 1e-12 keeps scale 1).
#[derive(Clone, Debug, PartialEq)]
pub struct Scaler {
    /// Feature means `(in_dim)`.
    pub mean: Vec<f32>,
    /// Feature standard deviations `(in_dim)`, all > 0.
    pub std: Vec<f32>,
}

impl Scaler {
    /// The identity scaler of `dim` features.
    pub fn identity(dim: usize) -> Self {
        Self { mean: vec![0.0; dim], std: vec![1.0; dim] }
    }

    /// Fit on the rows `idx` of the row-major `(N, dim)` matrix `x` (in f64).
    pub fn fit(x: &[f32], dim: usize, idx: &[usize]) -> Self {
        let n = idx.len().max(1) as f64;
        let mut mean = vec![0.0f64; dim];
        for &r in idx {
            for (j, m) in mean.iter_mut().enumerate() {
                *m += x[r * dim + j] as f64;
            }
        }
        mean.iter_mut().for_each(|m| *m /= n);
        let mut var = vec![0.0f64; dim];
        for &r in idx {
            for (j, v) in var.iter_mut().enumerate() {
                let d = x[r * dim + j] as f64 - mean[j];
                *v += d * d;
            }
        }
        let std = var.iter().map(|v| (v / n).sqrt()).map(|s| if s < 1e-12 { 1.0 } else { s as f32 }).collect();
        Self { mean: mean.iter().map(|&m| m as f32).collect(), std }
    }

    /// Standardise one row in place.
    pub fn apply(&self, row: &mut [f32]) {
        for ((v, m), s) in row.iter_mut().zip(&self.mean).zip(&self.std) {
            *v = (*v - m) / s;
        }
    }
}

/// The holdout early-stopping rule of one fit (MBPO's `_save_best`).
#[derive(Clone, Debug, PartialEq)]
pub struct EarlyStopping {
    best: Vec<f64>,
    since_update: usize,
    patience: usize,
    min_improvement: f64,
}

impl EarlyStopping {
    /// A fresh rule for `members` members (no best yet: the first epoch improves).
    pub fn new(members: usize, patience: usize, min_improvement: f64) -> Self {
        Self { best: vec![f64::INFINITY; members], since_update: 0, patience, min_improvement }
    }

    /// Record one epoch's holdout MSEs; true when training should stop
    /// (more than `patience` consecutive epochs in which no member improved
    /// its best by more than `min_improvement` relative).
    pub fn update(&mut self, holdout_mse: &[f64]) -> bool {
        let mut improved = false;
        for (best, &cur) in self.best.iter_mut().zip(holdout_mse) {
            let better = if best.is_finite() { (*best - cur) / *best > self.min_improvement } else { cur.is_finite() };
            if better {
                *best = cur;
                improved = true;
            }
        }
        self.since_update = if improved { 0 } else { self.since_update + 1 };
        self.since_update > self.patience
    }
}

/// The indices of the `k` lowest holdout MSEs, best first (ties: lower index).
pub fn select_elites(holdout_mse: &[f64], k: usize) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..holdout_mse.len()).collect();
    idx.sort_by(|&a, &b| holdout_mse[a].total_cmp(&holdout_mse[b]).then(a.cmp(&b)));
    idx.truncate(k);
    idx
}

/// What one [`Ensemble::fit`] did.
#[derive(Clone, Debug, PartialEq)]
pub struct FitReport {
    /// Epochs run.
    pub epochs: usize,
    /// Whether the early-stopping rule ended it (false: the epoch cap did).
    pub stopped_early: bool,
    /// Rows in the training / holdout split.
    pub train_rows: usize,
    /// Rows held out.
    pub holdout_rows: usize,
    /// Final holdout MSE per member (mean over rows and target dims, target units squared).
    pub holdout_mse: Vec<f64>,
    /// The elites chosen, best first.
    pub elites: Vec<usize>,
    /// Mean training loss of the last epoch (per minibatch, members summed).
    pub train_loss: f64,
    /// Wall time of the fit, seconds.
    pub seconds: f64,
}

impl FitReport {
    /// Mean holdout MSE over the elites.
    pub fn elite_mse(&self) -> f64 {
        self.elites.iter().map(|&e| self.holdout_mse[e]).sum::<f64>() / self.elites.len().max(1) as f64
    }
}

/// Which member predicts each row of [`Ensemble::sample`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Members<'a> {
    /// A uniformly drawn elite per row (imagined training rollouts).
    RandomElite,
    /// `m[r]` for row `r` (validation rollouts, one member each).
    Fixed(&'a [usize]),
}

struct Layer {
    /// `(E, in, out)`.
    weight: Var,
    /// `(E, 1, out)`.
    bias: Var,
}

/// The ensemble; see the module docs.
pub struct Ensemble {
    cfg: EnsembleConfig,
    in_dim: usize,
    out_dim: usize,
    layers: Vec<Layer>,
    opt: Adam,
    scaler: Scaler,
    /// Identity unless `scale_targets`; the identity changes no value where
    /// it is applied (`(y - 0) / 1 = y` on targets, `0 + 1 z = z` on samples).
    target_scaler: Scaler,
    elites: Vec<usize>,
    fits: u64,
}

/// `softplus(x) = relu(x) + log(1 + exp(-|x|))` (stable for any `x`).
fn softplus(x: &Tensor) -> Result<Tensor> {
    Ok((x.relu()? + x.abs()?.neg()?.exp()?.affine(1.0, 1.0)?.log()?)?)
}

impl Ensemble {
    /// A fresh ensemble `in_dim -> out_dim` (weights `N(0, (1 / (2 sqrt(fan_in)))^2)`,
    /// zero biases, drawn from `rng` layer by layer, member by member), identity
    /// scaler, elites `0..elites`.
    pub fn new(cfg: &EnsembleConfig, in_dim: usize, out_dim: usize, rng: &mut SeedRng) -> Result<Self> {
        cfg.validate()?;
        if in_dim == 0 || out_dim == 0 {
            return Err(NlbacError::InvalidArgument(format!("ensemble: dimensions must be positive, got {in_dim} -> {out_dim}")));
        }
        let e = cfg.members;
        let mut dims = vec![in_dim];
        dims.extend_from_slice(&cfg.hidden);
        dims.push(2 * out_dim);
        let mut layers = Vec::with_capacity(dims.len() - 1);
        let mut params = Vec::new();
        for (l, w) in dims.windows(2).enumerate() {
            let (fi, fo) = (w[0], w[1]);
            let normal = Normal::new(0.0f64, 1.0 / (2.0 * (fi as f64).sqrt())).map_err(|err| NlbacError::InvalidArgument(format!("ensemble init: {err}")))?;
            let values: Vec<f32> = (0..e * fi * fo).map(|_| normal.sample(rng) as f32).collect();
            let weight = Var::from_tensor(&Tensor::from_vec(values, (e, fi, fo), &crate::device::current())?)?;
            let bias = Var::from_tensor(&Tensor::zeros((e, 1, fo), DType::F32, &crate::device::current())?)?;
            params.push((format!("layer{l}.weight"), weight.clone()));
            params.push((format!("layer{l}.bias"), bias.clone()));
            layers.push(Layer { weight, bias });
        }
        let opt = Adam::new(params, AdamConfig::with_lr(cfg.lr));
        Ok(Self {
            cfg: cfg.clone(),
            in_dim,
            out_dim,
            layers,
            opt,
            scaler: Scaler::identity(in_dim),
            target_scaler: Scaler::identity(out_dim),
            elites: (0..cfg.elites).collect(),
            fits: 0,
        })
    }

    /// The config.
    pub fn config(&self) -> &EnsembleConfig {
        &self.cfg
    }

    /// Input width.
    pub fn in_dim(&self) -> usize {
        self.in_dim
    }

    /// Target width `d`.
    pub fn out_dim(&self) -> usize {
        self.out_dim
    }

    /// The current elites, best first.
    pub fn elites(&self) -> &[usize] {
        &self.elites
    }

    /// The input scaler of the last fit.
    pub fn scaler(&self) -> &Scaler {
        &self.scaler
    }

    /// The target scaler of the last fit (the identity unless `scale_targets`).
    pub fn target_scaler(&self) -> &Scaler {
        &self.target_scaler
    }

    /// Fits done so far.
    pub fn fits(&self) -> u64 {
        self.fits
    }

    fn head(&self, out: &Tensor) -> Result<(Tensor, Tensor)> {
        let d = self.out_dim;
        let last = out.rank() - 1;
        let mean = out.narrow(last, 0, d)?;
        let raw = out.narrow(last, d, d)?;
        let (hi, lo) = (self.cfg.max_logvar, self.cfg.min_logvar);
        let lv = softplus(&raw.affine(-1.0, hi)?)?.affine(-1.0, hi)?;
        let lv = softplus(&lv.affine(1.0, -lo)?)?.affine(1.0, lo)?;
        Ok((mean, lv))
    }

    /// All members on standardised inputs `x (E, B, in)` (one fused
    /// [`member_linear_silu`] per hidden layer, [`member_linear`] for the
    /// head; the values of Candle's batched `matmul`, `broadcast_add` and
    /// `silu`): `(mean (E, B, d), log-variance (E, B, d))`.
    pub fn forward(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        let dims = x.dims();
        if dims.len() != 3 || dims[0] != self.cfg.members || dims[2] != self.in_dim {
            return Err(NlbacError::shape("ensemble input", format!("[{}, B, {}]", self.cfg.members, self.in_dim), format!("{dims:?}")));
        }
        let mut h = x.clone();
        let n = self.layers.len();
        for (i, l) in self.layers.iter().enumerate() {
            let (w, b) = (l.weight.as_tensor(), l.bias.as_tensor());
            h = if i + 1 < n { member_linear_silu(&h, w, b)? } else { member_linear(&h, w, b)? };
        }
        self.head(&h)
    }

    /// Member `k` alone on standardised inputs `x (B, in)`:
    /// `(mean (B, d), log-variance (B, d))` (a plain per-member MLP; the
    /// reference the batched [`Ensemble::forward`] is tested against).
    pub fn forward_member(&self, k: usize, x: &Tensor) -> Result<(Tensor, Tensor)> {
        if k >= self.cfg.members {
            return Err(NlbacError::InvalidArgument(format!("ensemble member {k} of {}", self.cfg.members)));
        }
        let mut h = x.clone();
        let n = self.layers.len();
        for (i, l) in self.layers.iter().enumerate() {
            let w = l.weight.as_tensor().get(k)?;
            let b = l.bias.as_tensor().get(k)?;
            h = h.matmul(&w)?.broadcast_add(&b)?;
            if i + 1 < n {
                h = h.silu()?;
            }
        }
        self.head(&h)
    }

    /// The device of the weights, where batches are built.
    fn device(&self) -> &Device {
        self.layers[0].weight.device()
    }

    /// `(E, rows, in)` standardised inputs: member `e` gets rows `idx[e]`.
    fn gather(&self, x: &[f32], idx: &[&[usize]]) -> Result<Tensor> {
        let (e, b) = (idx.len(), idx.first().map_or(0, |i| i.len()));
        let mut out = Vec::with_capacity(e * b * self.in_dim);
        for rows in idx {
            for &r in rows.iter() {
                let start = out.len();
                out.extend_from_slice(&x[r * self.in_dim..(r + 1) * self.in_dim]);
                self.scaler.apply(&mut out[start..]);
            }
        }
        Ok(Tensor::from_vec(out, (e, b, self.in_dim), self.device())?)
    }

    /// `(E, rows, d)` targets standardised by the target scaler: member `e`
    /// gets rows `idx[e]`.
    fn gather_targets(&self, y: &[f32], idx: &[&[usize]]) -> Result<Tensor> {
        let (e, b, d) = (idx.len(), idx.first().map_or(0, |i| i.len()), self.out_dim);
        let mut out = Vec::with_capacity(e * b * d);
        for rows in idx {
            for &r in rows.iter() {
                let start = out.len();
                out.extend_from_slice(&y[r * d..(r + 1) * d]);
                self.target_scaler.apply(&mut out[start..]);
            }
        }
        Ok(Tensor::from_vec(out, (e, b, d), self.device())?)
    }

    fn check_data(&self, x: &[f32], y: &[f32]) -> Result<usize> {
        if !x.len().is_multiple_of(self.in_dim) {
            return Err(NlbacError::shape("ensemble inputs (row-major)", format!("a multiple of {}", self.in_dim), x.len()));
        }
        let n = x.len() / self.in_dim;
        if y.len() != n * self.out_dim {
            return Err(NlbacError::shape("ensemble targets (row-major)", n * self.out_dim, y.len()));
        }
        if let Some(i) = x.iter().position(|v| !v.is_finite()) {
            return Err(NlbacError::NonFinite(format!("ensemble input row {} feature {} is {}", i / self.in_dim, i % self.in_dim, x[i])));
        }
        if let Some(i) = y.iter().position(|v| !v.is_finite()) {
            return Err(NlbacError::NonFinite(format!("ensemble target row {} dim {} is {}", i / self.out_dim, i % self.out_dim, y[i])));
        }
        Ok(n)
    }

    /// Holdout MSE per member on rows `idx` of raw inputs `x (N, in)` and
    /// targets `y (N, d)`, both row-major: mean over rows and dims of
    /// `(mu - y)^2` in target units (every member sees the same rows;
    /// chunks of 2048).
    pub fn mse(&self, x: &[f32], y: &[f32], idx: &[usize]) -> Result<Vec<f64>> {
        self.check_data(x, y)?;
        let e = self.cfg.members;
        let target_std = Tensor::from_vec(self.target_scaler.std.clone(), self.out_dim, self.device())?;
        let mut sums = vec![0.0f64; e];
        for chunk in idx.chunks(2048) {
            let rows: Vec<&[usize]> = vec![chunk; e];
            let xs = self.gather(x, &rows)?;
            let ys = self.gather_targets(y, &rows)?;
            let (mu, _) = self.forward(&xs)?;
            let sq = (mu - ys)?.broadcast_mul(&target_std)?.sqr()?.sum(2)?.sum(1)?.to_dtype(DType::F64)?.to_vec1::<f64>()?;
            for (s, v) in sums.iter_mut().zip(sq) {
                *s += v;
            }
        }
        let denom = (idx.len() * self.out_dim).max(1) as f64;
        Ok(sums.iter().map(|s| s / denom).collect())
    }

    fn loss(&self, xs: &Tensor, ys: &Tensor) -> Result<Tensor> {
        let (mu, lv) = self.forward(xs)?;
        let (_, b, d) = mu.dims3()?;
        let nll = ((mu - ys)?.sqr()? * lv.neg()?.exp()?)? + &lv;
        let mut loss = nll?.sum_all()?.affine(1.0 / (b * d) as f64, 0.0)?;
        for (l, c) in self.layers.iter().zip(&self.cfg.weight_decay) {
            if *c > 0.0 {
                loss = (loss + sum_of_squares(l.weight.as_tensor())?.affine(c / 2.0, 0.0)?)?;
            }
        }
        Ok(loss)
    }

    /// Train on raw inputs `x (N, in)` and targets `y (N, d)` (row-major f32),
    /// continuing from the current weights and optimizer state; see the
    /// module docs. Refits the scaler on the training split and re-selects
    /// the elites. Needs at least 2 rows (one held out, one to train on).
    pub fn fit(&mut self, x: &[f32], y: &[f32], rng: &mut SeedRng) -> Result<FitReport> {
        let started = Instant::now();
        let n = self.check_data(x, y)?;
        let holdout = ((n as f64 * self.cfg.holdout_ratio) as usize).max(1);
        if n < 2 || holdout >= n {
            return Err(NlbacError::InvalidArgument(format!("ensemble fit: {n} rows leave nothing to train on after a {holdout}-row holdout")));
        }
        let mut perm: Vec<usize> = (0..n).collect();
        perm.shuffle(rng);
        let (hold, train) = perm.split_at(holdout);
        let (hold, train) = (hold.to_vec(), train.to_vec());
        self.scaler = Scaler::fit(x, self.in_dim, &train);
        if self.cfg.scale_targets {
            self.target_scaler = Scaler::fit(y, self.out_dim, &train);
        }
        let e = self.cfg.members;
        let mut stop = EarlyStopping::new(e, self.cfg.patience, self.cfg.min_improvement);
        let (mut epochs, mut stopped_early) = (0usize, false);
        let (mut mse, mut train_loss);
        loop {
            let orders: Vec<Vec<usize>> = (0..e)
                .map(|_| {
                    let mut o = train.clone();
                    o.shuffle(rng);
                    o
                })
                .collect();
            let (mut loss_sum, mut batches) = (0.0, 0usize);
            for start in (0..train.len()).step_by(self.cfg.batch_size) {
                let end = (start + self.cfg.batch_size).min(train.len());
                let rows: Vec<&[usize]> = orders.iter().map(|o| &o[start..end]).collect();
                let xs = self.gather(x, &rows)?;
                let ys = self.gather_targets(y, &rows)?;
                let loss = self.loss(&xs, &ys)?;
                let lv = loss.to_dtype(DType::F64)?.to_scalar::<f64>()?;
                if !lv.is_finite() {
                    return Err(NlbacError::NonFinite(format!("ensemble fit {}: loss {lv} at epoch {epochs}", self.fits)));
                }
                loss_sum += lv;
                batches += 1;
                self.opt.step(&loss.backward()?)?;
            }
            train_loss = loss_sum / batches.max(1) as f64;
            epochs += 1;
            mse = self.mse(x, y, &hold)?;
            if stop.update(&mse) {
                stopped_early = true;
                break;
            }
            if self.cfg.max_epochs_per_fit > 0 && epochs >= self.cfg.max_epochs_per_fit {
                break;
            }
        }
        self.elites = select_elites(&mse, self.cfg.elites);
        self.fits += 1;
        Ok(FitReport {
            epochs,
            stopped_early,
            train_rows: train.len(),
            holdout_rows: hold.len(),
            holdout_mse: mse,
            elites: self.elites.clone(),
            train_loss,
            seconds: started.elapsed().as_secs_f64(),
        })
    }

    /// Sample next-step targets for raw inputs `x (B, in)` (row-major):
    /// row `r` uses member `members.member(r)` (an elite drawn uniformly from
    /// `rng`, or a fixed member), then `mu + exp(lv / 2) eps` with
    /// `eps ~ N(0, I)` from `rng` (then mapped back to target units with
    /// `scale_targets`). Returns `(B, d)` row-major. All members are
    /// evaluated in one batched forward; each row keeps its member's output.
    pub fn sample(&self, x: &[f32], members: Members, rng: &mut SeedRng) -> Result<Vec<f32>> {
        if !x.len().is_multiple_of(self.in_dim) {
            return Err(NlbacError::shape("ensemble sample inputs", format!("a multiple of {}", self.in_dim), x.len()));
        }
        let b = x.len() / self.in_dim;
        if let Members::Fixed(m) = members {
            if m.len() != b || m.iter().any(|&k| k >= self.cfg.members) {
                return Err(NlbacError::InvalidArgument(format!("ensemble sample: members {m:?} for {b} rows of {} members", self.cfg.members)));
            }
        }
        let all: Vec<usize> = (0..b).collect();
        let rows: Vec<&[usize]> = vec![&all; self.cfg.members];
        let (mu, lv) = self.forward(&self.gather(x, &rows)?)?;
        let mu = mu.flatten_all()?.to_vec1::<f32>()?;
        let lv = lv.flatten_all()?.to_vec1::<f32>()?;
        let d = self.out_dim;
        let mut out = Vec::with_capacity(b * d);
        for r in 0..b {
            let k = match members {
                Members::RandomElite => self.elites[rng.random_range(0..self.elites.len())],
                Members::Fixed(m) => m[r],
            };
            let eps = standard_normal_f32(rng, d);
            let base = (k * b + r) * d;
            for j in 0..d {
                let z = mu[base + j] + (0.5 * lv[base + j]).exp() * eps[j];
                out.push(self.target_scaler.mean[j] + self.target_scaler.std[j] * z);
            }
        }
        if let Some(i) = out.iter().position(|v| !v.is_finite()) {
            return Err(NlbacError::NonFinite(format!("ensemble sample row {} dim {} is {}", i / d, i % d, out[i])));
        }
        Ok(out)
    }

    /// Weights (`prefix.layer{l}.weight (E, in, out)`, `.bias (E, 1, out)`),
    /// the scaler (`prefix.scaler.mean|std (in)`), with `scale_targets` the
    /// target scaler (`prefix.target_scaler.mean|std (d)`), and the Adam state
    /// (`prefix_optim.*`) as checkpoint tensors.
    pub fn export(&self, prefix: &str) -> Result<Vec<(String, Tensor)>> {
        let mut out = Vec::new();
        for (l, layer) in self.layers.iter().enumerate() {
            out.push((format!("{prefix}.layer{l}.weight"), layer.weight.as_tensor().copy()?));
            out.push((format!("{prefix}.layer{l}.bias"), layer.bias.as_tensor().copy()?));
        }
        let dev = Device::Cpu;
        out.push((format!("{prefix}.scaler.mean"), Tensor::from_vec(self.scaler.mean.clone(), self.in_dim, &dev)?));
        out.push((format!("{prefix}.scaler.std"), Tensor::from_vec(self.scaler.std.clone(), self.in_dim, &dev)?));
        if self.cfg.scale_targets {
            out.push((format!("{prefix}.target_scaler.mean"), Tensor::from_vec(self.target_scaler.mean.clone(), self.out_dim, &dev)?));
            out.push((format!("{prefix}.target_scaler.std"), Tensor::from_vec(self.target_scaler.std.clone(), self.out_dim, &dev)?));
        }
        out.extend(self.opt.export(&format!("{prefix}_optim"))?);
        Ok(out)
    }

    /// The elites and the fit count as JSON.
    pub fn state_json(&self) -> Value {
        json!({ "elites": self.elites, "fits": self.fits })
    }

    /// Restore what [`Ensemble::export`] and [`Ensemble::state_json`] wrote;
    /// errors name the missing or malformed tensor or field.
    pub fn import(&mut self, ck: &Checkpoint, prefix: &str, state: &Value) -> Result<()> {
        let mut values = Vec::new();
        for (l, layer) in self.layers.iter().enumerate() {
            let w = ck.tensor(&format!("{prefix}.layer{l}.weight"), layer.weight.dims())?;
            let b = ck.tensor(&format!("{prefix}.layer{l}.bias"), layer.bias.dims())?;
            values.push((w.to_dtype(DType::F32)?, b.to_dtype(DType::F32)?));
        }
        let read_scaler = |name: &str, dim: usize| -> Result<Scaler> {
            let mean = ck.tensor(&format!("{prefix}.{name}.mean"), &[dim])?.to_dtype(DType::F32)?.to_vec1::<f32>()?;
            let std = ck.tensor(&format!("{prefix}.{name}.std"), &[dim])?.to_dtype(DType::F32)?.to_vec1::<f32>()?;
            if let Some(i) = std.iter().position(|s| !(*s > 0.0 && s.is_finite())) {
                return Err(NlbacError::checkpoint(&ck.path, format!("`{prefix}.{name}.std[{i}]` is {}, not a positive scale", std[i])));
            }
            Ok(Scaler { mean, std })
        };
        let scaler = read_scaler("scaler", self.in_dim)?;
        let target_scaler = if self.cfg.scale_targets { read_scaler("target_scaler", self.out_dim)? } else { Scaler::identity(self.out_dim) };
        /// What [`Ensemble::state_json`] writes.
        #[derive(serde::Deserialize)]
        struct ModelState {
            elites: Vec<usize>,
            fits: u64,
        }
        let ModelState { elites, fits } = ck.parse_state(&format!("model state of `{prefix}`"), state)?;
        if elites.len() != self.cfg.elites || elites.iter().any(|&k| k >= self.cfg.members) {
            return Err(NlbacError::checkpoint(
                &ck.path,
                format!("model elites {elites:?} do not fit {} elites of {} members", self.cfg.elites, self.cfg.members),
            ));
        }
        self.opt.import(&format!("{prefix}_optim"), &|name, shape| ck.tensor(name, shape))?;
        for (layer, (w, b)) in self.layers.iter().zip(values) {
            crate::nn::set_var(&layer.weight, &w)?;
            crate::nn::set_var(&layer.bias, &b)?;
        }
        self.scaler = scaler;
        self.target_scaler = target_scaler;
        self.elites = elites;
        self.fits = fits;
        Ok(())
    }
}
