//! Lagrange multipliers for constrained policy optimisation.
//!
//! A [`Multiplier`] is a small object fed one measured scalar per dual step.
//! The rules that ship:
//! - [`AugmentedMultiplier`]: NLBAC's augmented-Lagrangian rule
//!   `lambda <- clamp(lambda + c f, lo, hi)` with the primal term
//!   `lambda f + (c/2) f^2` (the penalty `c` is shared, see [`Penalty`]).
//! - [`GradientAscent`]: projected gradient ascent
//!   `lambda <- max(0, lambda + lr (J_c - limit))` with the primal term
//!   `lambda f`.
//! - [`SoftplusAdamMultiplier`]: `lambda = softplus(xi)` with an Adam step on
//!   `xi` per epoch (the Lagrangian baselines, as safety-starter-agents).
//!
//! [`AugmentedLagrangian`] assembles a controller's constraint loss from its
//! hinged expectations in the reference's order: dual step (every
//! `multiplier_update_interval` updates), penalty growth, then the loss with
//! the new values; stability (CLF) terms are balanced by the ratio `rho`.

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use crate::constraint::ConstraintKind;
use crate::error::{NlbacError, Result};

/// A Lagrange multiplier rule.
pub trait Multiplier: Send {
    /// The current multiplier `lambda >= 0`.
    fn value(&self) -> f64;
    /// One dual step on the measured violation `measured` (> 0 violated), with
    /// the current penalty coefficient `penalty` (ignored by plain rules).
    fn update(&mut self, measured: f64, penalty: f64);
    /// The primal term added to the loss for the expectation `f` (a scalar tensor).
    fn loss_term(&self, f: &Tensor, penalty: f64) -> Result<Tensor>;
    /// Overwrite the multiplier (checkpoint restore).
    fn set_value(&mut self, value: f64);
}

/// NLBAC's augmented-Lagrangian multiplier. The dual step is computed in f32,
/// as the reference does (its multipliers are float32 tensors).
#[derive(Clone, Debug, PartialEq)]
pub struct AugmentedMultiplier {
    lambda: f64,
    min: f64,
    max: f64,
}

impl AugmentedMultiplier {
    /// Start at `initial`, clamp every dual step to `[min, max]`.
    pub fn new(initial: f64, min: f64, max: f64) -> Self {
        Self { lambda: initial, min, max }
    }
}

impl Multiplier for AugmentedMultiplier {
    fn value(&self) -> f64 {
        self.lambda
    }

    fn update(&mut self, measured: f64, penalty: f64) {
        let raw = self.lambda as f32 + penalty as f32 * measured as f32;
        self.lambda = raw.max(self.min as f32).min(self.max as f32) as f64;
    }

    fn loss_term(&self, f: &Tensor, penalty: f64) -> Result<Tensor> {
        Ok((f.affine(self.lambda, 0.0)? + (f * f)?.affine(penalty / 2.0, 0.0)?)?)
    }

    fn set_value(&mut self, value: f64) {
        self.lambda = value;
    }
}

/// Projected gradient ascent on `lambda`, optionally capped.
#[derive(Clone, Debug, PartialEq)]
pub struct GradientAscent {
    lambda: f64,
    lr: f64,
    max: Option<f64>,
}

impl GradientAscent {
    /// Start at `initial >= 0` with step size `lr`.
    pub fn new(initial: f64, lr: f64, max: Option<f64>) -> Self {
        Self { lambda: initial.max(0.0), lr, max }
    }
}

impl Multiplier for GradientAscent {
    fn value(&self) -> f64 {
        self.lambda
    }

    fn update(&mut self, measured: f64, _penalty: f64) {
        let next = (self.lambda + self.lr * measured).max(0.0);
        self.lambda = self.max.map_or(next, |m| next.min(m));
    }

    fn loss_term(&self, f: &Tensor, _penalty: f64) -> Result<Tensor> {
        Ok(f.affine(self.lambda, 0.0)?)
    }

    fn set_value(&mut self, value: f64) {
        self.lambda = value;
    }
}

/// Hyperparameters of the augmented Lagrangian (defaults: the reference run).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AugmentedLagrangianConfig {
    /// Dual steps happen at updates `0, n, 2n, ...` of the global update counter.
    pub multiplier_update_interval: u64,
    /// Initial multiplier value (lifted to `lambda_min` by the first dual step).
    pub lambda_init: f64,
    /// Lower clamp of every multiplier.
    pub lambda_min: f64,
    /// Upper clamp of every multiplier.
    pub lambda_max: f64,
    /// Initial penalty coefficient `c`.
    pub penalty_init: f64,
    /// `c <- min(c * growth, cap)` each time a constraint loss is assembled.
    pub penalty_growth: f64,
    /// Upper bound of `c`.
    pub penalty_max: f64,
    /// Lower bound of the CLF balancing ratio `rho = |mean f_cbf| / |f_clf|`.
    pub clf_ratio_floor: f64,
    /// Whether stability terms are balanced by `rho` (the reference's
    /// hand-written-CBF runs); `false` weighs them as plain terms, `rho = 1`
    /// (its Unicycle learned-barrier variant).
    pub clf_balancing: bool,
}

impl Default for AugmentedLagrangianConfig {
    fn default() -> Self {
        Self {
            multiplier_update_interval: 8,
            lambda_init: 0.0,
            lambda_min: 0.01,
            lambda_max: 300.0,
            penalty_init: 1.0,
            penalty_growth: 1.0005,
            penalty_max: 200.0,
            clf_ratio_floor: 0.002,
            clf_balancing: true,
        }
    }
}

impl AugmentedLagrangianConfig {
    /// Reject settings that cannot work, naming the field.
    pub fn validate(&self) -> Result<()> {
        let bad = |f: &str, why: &str| Err(NlbacError::Config(format!("lagrangian.{f}: {why}")));
        if !(self.lambda_min >= 0.0 && self.lambda_min <= self.lambda_max) {
            return bad("lambda_min", "must satisfy 0 <= lambda_min <= lambda_max");
        }
        if !(self.lambda_init.is_finite() && self.lambda_max.is_finite()) {
            return bad("lambda_init/lambda_max", "must be finite");
        }
        if !(self.penalty_init > 0.0 && self.penalty_init <= self.penalty_max && self.penalty_max.is_finite()) {
            return bad("penalty_init", "must satisfy 0 < penalty_init <= penalty_max < inf");
        }
        if !(self.penalty_growth >= 1.0 && self.penalty_growth.is_finite()) {
            return bad("penalty_growth", "must be a finite factor >= 1");
        }
        if !(self.clf_ratio_floor >= 0.0 && self.clf_ratio_floor.is_finite()) {
            return bad("clf_ratio_floor", "must be finite and >= 0");
        }
        Ok(())
    }
}

/// The penalty coefficient `c`, shared by every controller of an agent.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Penalty(pub f64);

impl Penalty {
    /// `c <- min(c * growth, cap)` (in f64, as the reference's Python float).
    pub fn grow(&mut self, cfg: &AugmentedLagrangianConfig) {
        self.0 = (self.0 * cfg.penalty_growth).min(cfg.penalty_max);
    }
}

/// The result of assembling one controller's constraint loss.
#[derive(Debug)]
pub struct AssembledLoss {
    /// The constraint part of the policy loss; `None` when no term is active.
    pub loss: Option<Tensor>,
    /// The hinged expectations `f_i` (detached values), in constraint order.
    pub expectations: Vec<f64>,
    /// The CLF balancing ratio used (`inf` when `f_clf = 0`).
    pub clf_ratio: f64,
    /// Whether the stability terms were left out because `f_clf = 0`.
    pub stability_terms_dropped: bool,
}

/// One controller's multipliers, one per constraint.
pub struct AugmentedLagrangian {
    kinds: Vec<ConstraintKind>,
    multipliers: Vec<AugmentedMultiplier>,
}

impl AugmentedLagrangian {
    /// Multipliers for constraints of the given kinds, all at `cfg.lambda_init`.
    pub fn new(kinds: Vec<ConstraintKind>, cfg: &AugmentedLagrangianConfig) -> Self {
        let multipliers = kinds.iter().map(|_| AugmentedMultiplier::new(cfg.lambda_init, cfg.lambda_min, cfg.lambda_max)).collect();
        Self { kinds, multipliers }
    }

    /// Current multiplier values, in constraint order.
    pub fn values(&self) -> Vec<f64> {
        self.multipliers.iter().map(|m| m.value()).collect()
    }

    /// Overwrite the multiplier values (checkpoint restore / replay).
    pub fn set_values(&mut self, values: &[f64]) -> Result<()> {
        if values.len() != self.multipliers.len() {
            return Err(NlbacError::shape("multipliers", self.multipliers.len(), values.len()));
        }
        for (m, v) in self.multipliers.iter_mut().zip(values) {
            m.set_value(*v);
        }
        Ok(())
    }

    /// Dual step (when `update_counter % interval == 0`), penalty growth, then
    /// `sum_safety [lambda f + c/2 f^2] + sum_stability [lambda rho f + rho^2 c/2 f^2]`
    /// with the new values. `expectations[i]` is constraint `i`'s hinged mean.
    ///
    /// `rho = max(floor, |mean_safety f| / |f_clf|)` is a detached scalar
    /// (`rho = 1` without `clf_balancing`, and the stability terms are then
    /// plain `lambda f + c/2 f^2` like the safety terms). When
    /// `f_clf = 0` the ratio is infinite and the reference's loss is NaN in the
    /// forward pass (its CLF gradient is exactly zero); the stability terms are
    /// then left out, which gives the same parameter update with a finite loss.
    pub fn assemble(&mut self, cfg: &AugmentedLagrangianConfig, penalty: &mut Penalty, update_counter: u64, expectations: &[Tensor]) -> Result<AssembledLoss> {
        if expectations.len() != self.multipliers.len() {
            return Err(NlbacError::shape("constraint expectations", self.multipliers.len(), expectations.len()));
        }
        let f: Vec<f64> = expectations.iter().map(|t| Ok(t.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?)).collect::<Result<_>>()?;
        if cfg.multiplier_update_interval > 0 && update_counter.is_multiple_of(cfg.multiplier_update_interval) {
            for (m, fi) in self.multipliers.iter_mut().zip(&f) {
                m.update(*fi, penalty.0);
            }
        }
        penalty.grow(cfg);
        let c = penalty.0;

        let safety: Vec<f64> = self.kinds.iter().zip(&f).filter(|(k, _)| **k == ConstraintKind::Safety).map(|(_, v)| *v).collect();
        let safety_mean = if safety.is_empty() { 0.0 } else { (safety.iter().sum::<f64>() / safety.len() as f64).abs() };

        let mut loss: Option<Tensor> = None;
        let mut clf_ratio = f64::NAN;
        let mut dropped = false;
        for ((kind, m), (t, fi)) in self.kinds.iter().zip(&self.multipliers).zip(expectations.iter().zip(&f)) {
            let term = match kind {
                ConstraintKind::Safety => m.loss_term(t, c)?,
                ConstraintKind::Stability if !cfg.clf_balancing => {
                    clf_ratio = 1.0;
                    m.loss_term(t, c)?
                }
                ConstraintKind::Stability => {
                    if *fi == 0.0 {
                        clf_ratio = f64::INFINITY;
                        dropped = true;
                        continue;
                    }
                    let rho = (safety_mean / fi.abs()).max(cfg.clf_ratio_floor);
                    clf_ratio = rho;
                    (t.affine(m.value() * rho, 0.0)? + (t * t)?.affine(rho * rho * c / 2.0, 0.0)?)?
                }
            };
            loss = Some(match loss {
                None => term,
                Some(acc) => (acc + term)?,
            });
        }
        Ok(AssembledLoss { loss, expectations: f, clf_ratio, stability_terms_dropped: dropped })
    }
}

/// safety-starter-agents' learned penalty: `lambda = softplus(xi)`, with `xi`
/// moved by Adam on the loss `L(xi) = -xi (J_c - limit)` (its
/// `penalty_param_loss = True`: the loss uses `xi`, not `softplus(xi)`), so
/// `lambda` grows while the measured cost is above the limit and shrinks while
/// it is below. The Adam step is TensorFlow's (`safe_rl` is TF1):
/// ```text
/// g = -(J_c - limit);  m <- b1 m + (1 - b1) g;  v <- b2 v + (1 - b2) g^2;  t <- t + 1
/// xi <- xi - lr sqrt(1 - b2^t) / (1 - b1^t) * m / (sqrt(v) + eps)
/// ```
/// in f64. On a scalar, Adam moves `xi` by about `lr` per step whatever the
/// size of the violation. The whole state is plain data (serde), so a
/// checkpoint restores it exactly.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SoftplusAdamMultiplier {
    /// The raw parameter; `lambda = softplus(xi)`.
    pub xi: f64,
    /// Adam learning rate (safety-starter-agents: 0.05).
    pub lr: f64,
    /// Adam first-moment decay (0.9).
    pub beta1: f64,
    /// Adam second-moment decay (0.999).
    pub beta2: f64,
    /// Adam epsilon (TF's 1e-8).
    pub eps: f64,
    /// First moment.
    pub m: f64,
    /// Second moment.
    pub v: f64,
    /// Steps taken.
    pub t: u64,
}

/// `log(1 + e^x)`, overflow-free.
pub fn softplus(x: f64) -> f64 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

/// The inverse of [`softplus`] for `y > 0`: `log(e^y - 1)`.
pub fn softplus_inverse(y: f64) -> f64 {
    y + (-(-y).exp_m1()).ln()
}

impl SoftplusAdamMultiplier {
    /// Start at `lambda = initial > 0` (`xi = softplus^-1(initial)`; 1.0 gives
    /// safety-starter-agents' `xi0 = log(e - 1)`), Adam with step size `lr`.
    pub fn new(initial: f64, lr: f64) -> Result<Self> {
        if !(initial > 0.0 && initial.is_finite()) {
            return Err(NlbacError::Config(format!("softplus penalty: initial value {initial} must be positive and finite")));
        }
        if !(lr > 0.0 && lr.is_finite()) {
            return Err(NlbacError::Config(format!("softplus penalty: learning rate {lr} must be positive and finite")));
        }
        Ok(Self { xi: softplus_inverse(initial), lr, beta1: 0.9, beta2: 0.999, eps: 1e-8, m: 0.0, v: 0.0, t: 0 })
    }
}

impl Multiplier for SoftplusAdamMultiplier {
    fn value(&self) -> f64 {
        softplus(self.xi)
    }

    /// `measured = J_c - limit` (> 0: the cost is above the limit).
    fn update(&mut self, measured: f64, _penalty: f64) {
        let g = -measured;
        self.t += 1;
        self.m = self.beta1 * self.m + (1.0 - self.beta1) * g;
        self.v = self.beta2 * self.v + (1.0 - self.beta2) * g * g;
        let k = self.t as i32;
        let lr_t = self.lr * (1.0 - self.beta2.powi(k)).sqrt() / (1.0 - self.beta1.powi(k));
        self.xi -= lr_t * self.m / (self.v.sqrt() + self.eps);
    }

    fn loss_term(&self, f: &Tensor, _penalty: f64) -> Result<Tensor> {
        Ok(f.affine(self.value(), 0.0)?)
    }

    /// Sets `xi = softplus^-1(value)`; the Adam moments are kept.
    fn set_value(&mut self, value: f64) {
        self.xi = softplus_inverse(value);
    }
}
