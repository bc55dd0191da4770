//! Flat parameter vectors: a list of `Var`s seen as one `f64` vector.
//!
//! Trust-region methods work on `theta` as a single vector: the gradient, the
//! conjugate-gradient solution and the line-search step are flat. The order is
//! the order of the `vars` slice (for a network: its `named_vars` order), each
//! `Var` flattened row-major; values are stored as f32 in the `Var`s and
//! converted to and from f64 here.

use candle_core::{backprop::GradStore, DType, Tensor, Var};

use crate::error::{NlbacError, Result};

/// Total number of scalars in `vars`.
pub fn flat_len(vars: &[Var]) -> usize {
    vars.iter().map(|v| v.elem_count()).sum()
}

/// The current values of `vars`, concatenated.
pub fn flat_values(vars: &[Var]) -> Result<Vec<f64>> {
    let mut out = Vec::with_capacity(flat_len(vars));
    for v in vars {
        out.extend(v.as_tensor().flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?);
    }
    Ok(out)
}

/// The gradients of `vars` in `grads`, concatenated; a variable without a
/// gradient contributes zeros (it did not influence the loss).
pub fn flat_grads(grads: &GradStore, vars: &[Var]) -> Result<Vec<f64>> {
    let mut out = Vec::with_capacity(flat_len(vars));
    for v in vars {
        match grads.get(v.as_tensor()) {
            Some(g) => out.extend(g.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?),
            None => out.extend(std::iter::repeat_n(0.0, v.elem_count())),
        }
    }
    Ok(out)
}

/// Split `flat` into f32 tensors shaped like `vars` (e.g. tangents for a JVP).
pub fn unflatten(vars: &[Var], flat: &[f64]) -> Result<Vec<Tensor>> {
    let n = flat_len(vars);
    if flat.len() != n {
        return Err(NlbacError::shape("flat parameter vector", n, flat.len()));
    }
    let mut offset = 0;
    let mut out = Vec::with_capacity(vars.len());
    for v in vars {
        let k = v.elem_count();
        let chunk: Vec<f32> = flat[offset..offset + k].iter().map(|&x| x as f32).collect();
        out.push(Tensor::from_vec(chunk, v.shape(), v.device())?);
        offset += k;
    }
    Ok(out)
}

/// Overwrite `vars` with `flat` (converted to f32); nothing is written when
/// the length is wrong or a value is not finite.
pub fn assign_flat(vars: &[Var], flat: &[f64]) -> Result<()> {
    if let Some(i) = flat.iter().position(|x| !x.is_finite()) {
        return Err(NlbacError::NonFinite(format!("flat parameter {i} would become {}", flat[i])));
    }
    let values = unflatten(vars, flat)?;
    for (v, t) in vars.iter().zip(&values) {
        v.set(t)?;
    }
    Ok(())
}
