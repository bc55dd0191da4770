//! Adaptive Dormand-Prince 5(4) with a standard error-per-step controller.
//!
//! Each attempted step from `(t, x)` with size `dt` evaluates the seven
//! Dormand-Prince stages; the 5th-order solution `x1` is propagated and the
//! difference to the embedded 4th-order solution is the local error
//! estimate `err`. The first stage of the next step is the last stage of the
//! accepted one (FSAL), so an accepted step costs six field evaluations.
//!
//! Controller (computed on detached values, in `f64`):
//! - `scale_i = atol + rtol * max(|x_i|, |x1_i|)`;
//! - `norm = sqrt(mean_i (err_i / scale_i)^2)` over all `B * n` elements
//!   (one norm for the whole batch, so all rows share the step sizes);
//! - accept if `norm <= 1`;
//! - next `dt = dt * clamp(SAFETY * norm^(-1/5), MIN_FACTOR, MAX_FACTOR)`
//!   (`MAX_FACTOR` when `norm == 0`);
//! - the last step is clipped to land exactly on `t1`.
//!
//! Failures: [`NlbacError::Numerical`] when `max_steps` attempts (accepted
//! plus rejected) do not reach `t1`, or the step size underflows;
//! [`NlbacError::NonFinite`] when the state or the error estimate becomes
//! NaN or infinite.
//!
//! Gradients flow through the accepted steps only; the step sizes are
//! constants (they are computed from detached values), as in torchdiffeq's
//! direct backpropagation through `odeint`.

use candle_core::{DType, Tensor};

use super::tableau::{combine, DOPRI5_A, DOPRI5_B, DOPRI5_B_HAT, DOPRI5_C};
use super::{check_field_output, check_inputs, time_tensor, Solver, VectorField};
use crate::{NlbacError, Result};

/// Safety factor of the step-size update.
pub const SAFETY: f64 = 0.9;
/// Smallest allowed ratio of consecutive step sizes.
pub const MIN_FACTOR: f64 = 0.2;
/// Largest allowed ratio of consecutive step sizes.
pub const MAX_FACTOR: f64 = 10.0;

/// The adaptive Dormand-Prince 5(4) solver.
///
/// `rtol >= 0` and `atol > 0` are the relative and absolute tolerances of
/// the error norm (see the module docs); `max_steps` bounds the number of
/// attempted steps (accepted + rejected) per integration; `first_dt` is the
/// magnitude of the first attempted step (`None`: chosen automatically by
/// the Hairer-Norsett-Wanner initial-step heuristic, at the cost of one
/// extra field evaluation).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Dopri5 {
    /// Relative tolerance.
    pub rtol: f64,
    /// Absolute tolerance.
    pub atol: f64,
    /// Maximum number of attempted steps.
    pub max_steps: usize,
    /// Size of the first attempted step; `None` selects it automatically.
    pub first_dt: Option<f64>,
}

impl Default for Dopri5 {
    /// torchdiffeq's default tolerances: `rtol = 1e-7`, `atol = 1e-9`;
    /// `max_steps = 10_000`; automatic first step.
    fn default() -> Self {
        Self {
            rtol: 1e-7,
            atol: 1e-9,
            max_steps: 10_000,
            first_dt: None,
        }
    }
}

/// Step counts of one adaptive integration.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Dopri5Stats {
    /// Accepted steps.
    pub accepted: usize,
    /// Rejected (retried with a smaller step) steps.
    pub rejected: usize,
}

impl Dopri5 {
    /// Default settings with the given tolerances.
    pub fn new(rtol: f64, atol: f64) -> Self {
        Self {
            rtol,
            atol,
            ..Self::default()
        }
    }

    /// Integrate `x0` from `t0` to `t1` (`t1 < t0` integrates backward)
    /// with `u` held constant, and return the final state with the step
    /// statistics.
    ///
    /// Shapes: `x0 (B,n)`, `u (B,m)`; the field sees `t (B,1)`. Returns
    /// `(B,n)` in the dtype of `x0`. `t0 == t1` returns `x0` unchanged.
    pub fn integrate(
        &self,
        field: &dyn VectorField,
        x0: &Tensor,
        u: &Tensor,
        t0: f64,
        t1: f64,
    ) -> Result<(Tensor, Dopri5Stats)> {
        if !t0.is_finite() || !t1.is_finite() {
            return Err(NlbacError::InvalidArgument(format!(
                "dopri5: time interval [{t0}, {t1}] is not finite"
            )));
        }
        let (b, _) = x0
            .dims2()
            .map_err(|_| NlbacError::shape("ODE state x0", "(B, n)", format!("{:?}", x0.dims())))?;
        let t_base = time_tensor(t0, b, x0.dtype(), x0.device())?;
        self.solve(field, &t_base, t0, x0, u, t1 - t0)
    }

    fn check_settings(&self) -> Result<()> {
        let bad = |msg: String| Err(NlbacError::InvalidArgument(format!("dopri5: {msg}")));
        if !(self.rtol.is_finite() && self.rtol >= 0.0) {
            return bad(format!("rtol must be finite and >= 0, got {}", self.rtol));
        }
        if !(self.atol.is_finite() && self.atol > 0.0) {
            return bad(format!("atol must be finite and > 0, got {}", self.atol));
        }
        if self.max_steps == 0 {
            return bad("max_steps must be at least 1".into());
        }
        if let Some(h) = self.first_dt {
            if !(h.is_finite() && h != 0.0) {
                return bad(format!("first_dt must be finite and non-zero, got {h}"));
            }
        }
        Ok(())
    }

    /// Core loop. Times seen by the field are `t_base + offset` with
    /// `offset` in `[0, span]` (or `[span, 0]`); `t_origin` is the scalar
    /// start time used only in messages.
    fn solve(
        &self,
        field: &dyn VectorField,
        t_base: &Tensor,
        t_origin: f64,
        x0: &Tensor,
        u: &Tensor,
        span: f64,
    ) -> Result<(Tensor, Dopri5Stats)> {
        self.check_settings()?;
        check_inputs(t_base, x0, u)?;
        let mut stats = Dopri5Stats::default();
        if !span.is_finite() {
            return Err(NlbacError::InvalidArgument(format!(
                "dopri5: integration span {span} is not finite"
            )));
        }
        if span == 0.0 {
            return Ok((x0.clone(), stats));
        }
        let dir = span.signum();
        let total = span.abs();
        let time_at = |offset: f64| -> Result<Tensor> {
            if offset == 0.0 {
                Ok(t_base.clone())
            } else {
                Ok(t_base.affine(1.0, offset)?)
            }
        };

        let mut x = x0.clone();
        let mut k1 = field.eval(t_base, &x, u)?;
        check_field_output(&k1, &x, "dopri5")?;
        let mut h = match self.first_dt {
            Some(h) => h.abs(),
            None => self.initial_step(field, t_base, &x, u, &k1, dir)?,
        }
        .min(total);
        // Elapsed |t - t0|.
        let mut s = 0.0_f64;
        let mut attempts = 0_usize;

        while s < total {
            if attempts >= self.max_steps {
                return Err(NlbacError::Numerical(format!(
                    "dopri5: max_steps = {} exceeded ({} accepted, {} rejected); reached t = {} of [{}, {}]",
                    self.max_steps,
                    stats.accepted,
                    stats.rejected,
                    t_origin + dir * s,
                    t_origin,
                    t_origin + span
                )));
            }
            attempts += 1;
            let last = total - (s + h) <= 1e-12 * total;
            let h_step = if last { total - s } else { h };
            if h_step <= 1e-14 * total {
                return Err(NlbacError::Numerical(format!(
                    "dopri5: step size underflow (dt = {h_step:e}) at t = {}",
                    t_origin + dir * s
                )));
            }
            let dt = dir * h_step;
            let t_off = dir * s;

            // Stages 2..7; stage 7 is evaluated at the 5th-order solution.
            let mut ks: Vec<Option<Tensor>> = Vec::with_capacity(7);
            ks.push(Some(k1.clone()));
            for i in 1..6 {
                let xi = combine(&x, &ks, &DOPRI5_A[i][..i], dt)?;
                let ti = time_at(t_off + DOPRI5_C[i] * dt)?;
                let k = field.eval(&ti, &xi, u)?;
                check_field_output(&k, &x, "dopri5")?;
                ks.push(Some(k));
            }
            // The 5th-order solution is the input of stage 7 (FSAL: the
            // last row of `a` equals `b`, and `b_7 = 0`).
            let x1 = combine(&x, &ks, &DOPRI5_B[..6], dt)?;
            let t_end = time_at(t_off + DOPRI5_C[6] * dt)?;
            let k7 = field.eval(&t_end, &x1, u)?;
            check_field_output(&k7, &x, "dopri5")?;
            ks.push(Some(k7));

            let norm = self.error_norm(&x, &x1, &ks, dt)?;
            if !norm.is_finite() {
                return Err(NlbacError::NonFinite(format!(
                    "dopri5: error estimate is {norm} for the step from t = {} with dt = {dt:e} \
                     (the state or the vector field is not finite)",
                    t_origin + t_off
                )));
            }
            let factor = if norm == 0.0 {
                MAX_FACTOR
            } else {
                (SAFETY * norm.powf(-0.2)).clamp(MIN_FACTOR, MAX_FACTOR)
            };
            if norm <= 1.0 {
                stats.accepted += 1;
                x = x1;
                k1 = ks.pop().flatten().ok_or_else(|| {
                    NlbacError::Numerical("dopri5: missing last stage (FSAL)".into())
                })?;
                s = if last { total } else { s + h_step };
            } else {
                stats.rejected += 1;
            }
            h = h_step * factor;
        }
        Ok((x, stats))
    }

    /// RMS of `err / (atol + rtol * max(|x|, |x1|))` over all elements, on
    /// detached values in `f64`, where `err = dt * sum_i (b_i - bhat_i) k_i`.
    fn error_norm(&self, x: &Tensor, x1: &Tensor, ks: &[Option<Tensor>], dt: f64) -> Result<f64> {
        let mut err: Option<Tensor> = None;
        for (i, k) in ks.iter().enumerate() {
            let e = DOPRI5_B[i] - DOPRI5_B_HAT[i];
            if e == 0.0 {
                continue;
            }
            let k = k
                .as_ref()
                .ok_or_else(|| NlbacError::Numerical(format!("dopri5: stage {i} missing")))?;
            let term = k.detach().to_dtype(DType::F64)?.affine(e * dt, 0.0)?;
            err = Some(match err {
                None => term,
                Some(acc) => acc.add(&term)?,
            });
        }
        let err = match err {
            Some(e) => e,
            None => return Ok(0.0),
        };
        let xa = x.detach().to_dtype(DType::F64)?.abs()?;
        let x1a = x1.detach().to_dtype(DType::F64)?.abs()?;
        let scale = xa.maximum(&x1a)?.affine(self.rtol, self.atol)?;
        rms(&err, &scale)
    }

    /// Hairer-Norsett-Wanner initial step (as in torchdiffeq), on detached
    /// values; returns a positive magnitude.
    fn initial_step(
        &self,
        field: &dyn VectorField,
        t_base: &Tensor,
        x0: &Tensor,
        u: &Tensor,
        f0: &Tensor,
        dir: f64,
    ) -> Result<f64> {
        let x0d = x0.detach();
        let f0d = f0.detach();
        let x64 = x0d.to_dtype(DType::F64)?;
        let f64t = f0d.to_dtype(DType::F64)?;
        let scale = x64.abs()?.affine(self.rtol, self.atol)?;
        let d0 = rms(&x64, &scale)?;
        let d1 = rms(&f64t, &scale)?;
        let h0 = if d0 < 1e-5 || d1 < 1e-5 {
            1e-6
        } else {
            0.01 * d0 / d1
        };
        let x_e = x0d.add(&f0d.affine(dir * h0, 0.0)?)?;
        let t_e = t_base.affine(1.0, dir * h0)?;
        let f1 = field.eval(&t_e, &x_e, u)?.detach();
        check_field_output(&f1, x0, "dopri5")?;
        let diff = f1.to_dtype(DType::F64)?.sub(&f64t)?;
        let d2 = rms(&diff, &scale)? / h0;
        let dmax = d1.max(d2);
        let h1 = if !dmax.is_finite() {
            return Err(NlbacError::NonFinite(
                "dopri5: the vector field is not finite at the initial state".into(),
            ));
        } else if dmax <= 1e-15 {
            (h0 * 1e-3).max(1e-6)
        } else {
            (0.01 / dmax).powf(0.2)
        };
        Ok((100.0 * h0).min(h1))
    }
}

/// `sqrt(mean((v / scale)^2))` of two same-shaped F64 tensors.
fn rms(v: &Tensor, scale: &Tensor) -> Result<f64> {
    if v.elem_count() == 0 {
        return Ok(0.0);
    }
    Ok(v.div(scale)?
        .sqr()?
        .mean_all()?
        .sqrt()?
        .to_scalar::<f64>()?)
}

impl Solver for Dopri5 {
    /// Integrate adaptively over `[t, t + dt]` (per-row times `t (B,1)`);
    /// the step statistics are discarded.
    fn step(
        &self,
        field: &dyn VectorField,
        t: &Tensor,
        dt: f64,
        x: &Tensor,
        u: &Tensor,
    ) -> Result<Tensor> {
        let t0 = t
            .flatten_all()?
            .get(0)
            .and_then(|v| v.to_dtype(DType::F64))
            .and_then(|v| v.to_scalar::<f64>())
            .unwrap_or(f64::NAN);
        Ok(self.solve(field, t, t0, x, u, dt)?.0)
    }

    fn order(&self) -> usize {
        5
    }

    fn name(&self) -> &str {
        "dopri5"
    }
}
