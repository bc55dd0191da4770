//! The fused ops composed of ordinary Candle ops, for any device and dtype
//! Candle supports ([`super::Kernels::Plain`]; the dispatch is in
//! [`super::dispatch`]).
//!
//! Each function has the signature, shapes and gradient conventions of its
//! fused namesake. The fused kernels were written to reproduce these very
//! compositions (the same gemm, then the bias rows; Candle's SiLU formula
//! and sum), and on the CPU `tests/kernels.rs` finds forward values and
//! gradients equal bit for bit (f32 and f64, its shapes); what is promised
//! is agreement to float rounding, since other shapes or devices may sum in
//! another order (a GPU's matmul will).
//!
//! The ReLU is a selection, `where(x > 0, x, 0)`: its gradient is 0 at 0
//! (PyTorch's convention; Candle's `Tensor::relu` passes 1 there) and exactly
//! 0 where the input is not positive even for a NaN cotangent, as the fused
//! ReLU and [`super::ops::hinge`].

use candle_core::{Result, Tensor};

/// `x`, or `x` detached when its gradient is not wanted.
fn tracked(x: &Tensor, track: bool) -> Tensor {
    if track {
        x.clone()
    } else {
        x.detach()
    }
}

/// `max(x, 0)` as the selection `where(x > 0, x, 0)` (a NaN gives 0);
/// gradient `g` where `x > 0`, else exactly 0.
pub fn relu(x: &Tensor) -> Result<Tensor> {
    x.detach().gt(0.0)?.where_cond(x, &x.zeros_like()?)
}

/// `sum(w^2)` as a scalar: `w.sqr()?.sum_all()`.
pub fn sum_of_squares(w: &Tensor) -> Result<Tensor> {
    w.sqr()?.sum_all()
}

/// `x (B, in) W^T (in, out) + b (out)` with `W (out, in)` (PyTorch layout);
/// gradients to `W` and `b` only when `track_params`.
pub fn linear(x: &Tensor, w: &Tensor, b: &Tensor, track_params: bool) -> Result<Tensor> {
    x.matmul(&tracked(w, track_params).t()?)?.broadcast_add(&tracked(b, track_params))
}

/// `relu(linear(x, W, b))`, the [`relu`] above.
pub fn linear_relu(x: &Tensor, w: &Tensor, b: &Tensor, track_params: bool) -> Result<Tensor> {
    relu(&linear(x, w, b, track_params)?)
}

/// `x_e W_e + b_e` for every member: `x (E, B, in)`, `W (E, in, out)`, `b (E,
/// 1, out)` give `(E, B, out)` (a batched matmul and a broadcast add).
pub fn member_linear(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    x.matmul(w)?.broadcast_add(b)
}

/// `silu(member_linear(x, W, b))`, Candle's `silu`.
pub fn member_linear_silu(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    member_linear(x, w, b)?.silu()
}

/// The ReLU MLP of layers `params = [(W (out, in), b (out)), ...]` on `x (B,
/// in)`, layer by layer with [`linear_relu`] (and [`linear`] for the last
/// layer unless `relu_last`); gradients to the parameters only when
/// `track_params` (`false`: [`super::fused_mlp::mlp_frozen`], `true`:
/// [`super::fused_mlp::mlp_packed`]).
pub fn mlp(x: &Tensor, params: &[(Tensor, Tensor)], relu_last: bool, track_params: bool) -> Result<Tensor> {
    let last = params.len().checked_sub(1).ok_or_else(|| candle_core::Error::Msg("MLP: no layers".into()))?;
    let mut h = x.clone();
    for (l, (w, b)) in params.iter().enumerate() {
        h = if l < last || relu_last { linear_relu(&h, w, b, track_params)? } else { linear(&h, w, b, track_params)? };
    }
    Ok(h)
}
