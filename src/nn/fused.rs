//! A fused linear layer `y = x W^T + b`, optionally followed by a ReLU, as
//! one Candle op.
//!
//! Candle's composition (`matmul`, then a bias added through a ones-column
//! matmul or a broadcast) allocates and zero-fills the product, makes extra
//! passes for the bias, and reduces the bias gradient separately. This op:
//! - forward: fills the output with the bias rows, then one gemm accumulates
//!   `x W^T` into it (`dst = dst + x W^T`, the same rounding as `x W^T + b`);
//! - backward: `dx = G W` and `dW = G^T x` as two gemms, `db` as column sums
//!   of `G`; with `track_params = false` (a frozen network) only `dx` is
//!   computed.
//! - with the ReLU fused in ([`linear_relu`]): the forward clamps the output in
//!   place, and the backward masks the output gradient by `y > 0` (PyTorch's
//!   gradient 0 at 0, as [`super::ops::relu`]) before the three products. The
//!   values equal `relu(linear(..))`, and the graph has one node per layer
//!   instead of two: Candle's backward zero-fills and adds into a fresh
//!   gradient buffer for every node, so each node saved saves two passes over
//!   a `(B, out)` buffer besides the ReLU's own two.
//!
//! Shapes: `x (B, in)`, `W (out, in)` (PyTorch layout), `b (out)`; f32 or f64.
//! The gemms run on the calling thread (`Parallelism::None`): training
//! processes are single-threaded and parallel seeds use the other cores.

use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Storage, Tensor, WithDType};
use gemm::Parallelism;

use super::ops::{contiguous as slice, relu_backward, relu_in_place};

/// `dst (m, n) (+)= lhs (m, k) * rhs (k, n)` with explicit element strides
/// `(row stride, column stride)` for each operand.
#[allow(clippy::too_many_arguments)]
fn gemm_into<T: WithDType + 'static>(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [T],
    accumulate: bool,
    lhs: &[T],
    (lhs_rs, lhs_cs): (usize, usize),
    rhs: &[T],
    (rhs_rs, rhs_cs): (usize, usize),
) -> candle_core::Result<()> {
    let reach = |rows: usize, cols: usize, rs: usize, cs: usize| if rows == 0 || cols == 0 { 0 } else { (rows - 1) * rs + (cols - 1) * cs + 1 };
    if dst.len() < m * n || lhs.len() < reach(m, k, lhs_rs, lhs_cs) || rhs.len() < reach(k, n, rhs_rs, rhs_cs) {
        candle_core::bail!("fused linear: operand too short for a ({m} x {k}) * ({k} x {n}) product");
    }
    if m == 0 || n == 0 {
        return Ok(());
    }
    // SAFETY: every pointer is valid for the strided extent checked above,
    // `dst` is a distinct, exclusively borrowed buffer of m * n elements in
    // row-major order, and the element type is a plain float.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            lhs.as_ptr(),
            lhs_cs as isize,
            lhs_rs as isize,
            rhs.as_ptr(),
            rhs_cs as isize,
            rhs_rs as isize,
            T::one(),
            T::one(),
            false,
            false,
            false,
            Parallelism::None,
        );
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn forward<T: WithDType + Default + 'static>(x: &[T], w: &[T], b: &[T], batch: usize, fan_in: usize, fan_out: usize, relu: bool) -> candle_core::Result<Vec<T>> {
    let mut out = Vec::with_capacity(batch * fan_out);
    for _ in 0..batch {
        out.extend_from_slice(b);
    }
    // x (B, in) * W^T (in, out): W^T[kk][j] = W[j * in + kk].
    gemm_into(batch, fan_out, fan_in, &mut out, true, x, (fan_in, 1), w, (1, fan_in))?;
    if relu {
        relu_in_place(&mut out);
    }
    Ok(out)
}

type Grads = (Option<Tensor>, Option<Tensor>, Option<Tensor>);

/// `(dx, dW, db)` from the gradient `g (B, out)` of the pre-activation
/// `x W^T + b`; only `dx` unless `track_params`.
fn backward<T: WithDType + std::ops::AddAssign + 'static>(
    g: &[T],
    x: &[T],
    w: &[T],
    (batch, fan_in, fan_out): (usize, usize, usize),
    track_params: bool,
    dev: &candle_core::Device,
) -> candle_core::Result<Grads> {
    let zero = T::from_f64(0.0);
    // dx (B, in) = G (B, out) * W (out, in)
    let mut dx = vec![zero; batch * fan_in];
    gemm_into(batch, fan_in, fan_out, &mut dx, false, g, (fan_out, 1), w, (fan_in, 1))?;
    let dx = Tensor::from_vec(dx, (batch, fan_in), dev)?;
    if !track_params {
        return Ok((Some(dx), None, None));
    }
    // dW (out, in) = G^T (out, B) * x (B, in)
    let mut dw = vec![zero; fan_out * fan_in];
    gemm_into(fan_out, fan_in, batch, &mut dw, false, g, (1, fan_out), x, (fan_in, 1))?;
    let mut db = vec![zero; fan_out];
    for row in g.chunks_exact(fan_out.max(1)) {
        for (acc, v) in db.iter_mut().zip(row) {
            *acc += *v;
        }
    }
    Ok((Some(dx), Some(Tensor::from_vec(dw, (fan_out, fan_in), dev)?), Some(Tensor::from_vec(db, fan_out, dev)?)))
}

/// The fused op; `track_params` says whether `W` and `b` need gradients,
/// `relu` whether a ReLU follows the affine map.
struct FusedLinear {
    track_params: bool,
    relu: bool,
}

fn dims(l1: &Layout, l2: &Layout, l3: &Layout) -> candle_core::Result<(usize, usize, usize)> {
    let (batch, fan_in) = l1.shape().dims2()?;
    let (fan_out, w_in) = l2.shape().dims2()?;
    let b_out = l3.shape().dims1()?;
    if w_in != fan_in || b_out != fan_out {
        candle_core::bail!("fused linear: x {:?}, W {:?}, b {:?} do not fit", l1.shape(), l2.shape(), l3.shape());
    }
    Ok((batch, fan_in, fan_out))
}

impl CustomOp3 for FusedLinear {
    fn name(&self) -> &'static str {
        if self.relu {
            "nlbac-fused-linear-relu"
        } else {
            "nlbac-fused-linear"
        }
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (batch, fan_in, fan_out) = dims(l1, l2, l3)?;
        let out = match (s1, s2, s3) {
            (CpuStorage::F32(x), CpuStorage::F32(w), CpuStorage::F32(b)) => CpuStorage::F32(forward(
                slice(x, l1, "fused linear x")?,
                slice(w, l2, "fused linear W")?,
                slice(b, l3, "fused linear b")?,
                batch,
                fan_in,
                fan_out,
                self.relu,
            )?),
            (CpuStorage::F64(x), CpuStorage::F64(w), CpuStorage::F64(b)) => CpuStorage::F64(forward(
                slice(x, l1, "fused linear x")?,
                slice(w, l2, "fused linear W")?,
                slice(b, l3, "fused linear b")?,
                batch,
                fan_in,
                fan_out,
                self.relu,
            )?),
            _ => candle_core::bail!("fused linear: x, W, b must all be f32 or all f64"),
        };
        Ok((out, Shape::from((batch, fan_out))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Grads> {
        let (batch, fan_in) = x.dims2()?;
        let fan_out = w.dim(0)?;
        let grad = if self.relu { relu_backward(res, grad)? } else { grad.contiguous()? };
        let x = x.contiguous()?;
        let w = w.contiguous()?;
        let (gs, gl) = grad.storage_and_layout();
        let (xs, xl) = x.storage_and_layout();
        let (ws, wl) = w.storage_and_layout();
        let dev = x.device().clone();
        let sizes = (batch, fan_in, fan_out);
        match (&*gs, &*xs, &*ws) {
            (Storage::Cpu(CpuStorage::F32(g)), Storage::Cpu(CpuStorage::F32(xv)), Storage::Cpu(CpuStorage::F32(wv))) => backward(
                slice(g, gl, "fused linear grad")?,
                slice(xv, xl, "fused linear x")?,
                slice(wv, wl, "fused linear W")?,
                sizes,
                self.track_params,
                &dev,
            ),
            (Storage::Cpu(CpuStorage::F64(g)), Storage::Cpu(CpuStorage::F64(xv)), Storage::Cpu(CpuStorage::F64(wv))) => backward(
                slice(g, gl, "fused linear grad")?,
                slice(xv, xl, "fused linear x")?,
                slice(wv, wl, "fused linear W")?,
                sizes,
                self.track_params,
                &dev,
            ),
            _ => candle_core::bail!("fused linear backward: CPU f32 or f64 tensors expected"),
        }
    }
}

/// `x W^T + b` as one op; gradients flow to `x`, and to `W` and `b` unless
/// `track_params` is false.
pub fn linear(x: &Tensor, w: &Tensor, b: &Tensor, track_params: bool) -> candle_core::Result<Tensor> {
    x.contiguous()?.apply_op3(w, b, FusedLinear { track_params, relu: false })
}

/// `relu(x W^T + b)` as one op, with the values of `relu(linear(..))` and
/// gradient 0 where the output is 0; gradients as in [`linear`].
pub fn linear_relu(x: &Tensor, w: &Tensor, b: &Tensor, track_params: bool) -> candle_core::Result<Tensor> {
    x.contiguous()?.apply_op3(w, b, FusedLinear { track_params, relu: true })
}
