//! Pieces shared by the planar tasks (Unicycle, PVTOL): for their state
//! maps, the heading recovered from an observation's `(cos, sin)` pair and
//! the observation's heading and goal-compass entries of a predicted state
//! (tensors); for their SAC-RCBF models, the heading wrap and the
//! disturbance label with a wrapped heading difference.

use candle_core::Tensor;

use crate::error::Result;

/// The heading `atan2(sin, cos)` `(B, 1)` of observation columns `cos_col`
/// (cos) and `cos_col + 1` (sin), in `(-pi, pi]`. Computed on the host in f32
/// (Candle has no `atan2`), so no gradient passes: the agents map only
/// measured observations this way.
pub fn heading(obs: &Tensor, cos_col: usize) -> Result<Tensor> {
    let b = obs.dims2()?.0;
    let rows = obs.to_dtype(candle_core::DType::F32)?.to_vec2::<f32>()?;
    let theta: Vec<f32> = rows.iter().map(|r| r[cos_col + 1].atan2(r[cos_col])).collect();
    Ok(Tensor::from_vec(theta, (b, 1), obs.device())?.to_dtype(obs.dtype())?)
}

/// The heading and goal entries of a planar observation, differentiable:
/// `(cos th, sin th, [bx/n, by/n], exp(-||goal - (x, y)||))`, each `(B, 1)`
/// but the compass `(B, 2)`, with `r = goal - (x, y)`, the body-frame goal
/// direction `(bx, by) = (c rx + s ry, c ry - s rx)` and `n = ||b|| + eps`.
pub fn heading_and_compass(x: &Tensor, y: &Tensor, th: &Tensor, goal: [f64; 2], eps: f64) -> Result<(Tensor, Tensor, Tensor, Tensor)> {
    let (c, s) = (th.cos()?, th.sin()?);
    let (rx, ry) = (x.affine(-1.0, goal[0])?, y.affine(-1.0, goal[1])?);
    let goal_dist = (rx.sqr()? + ry.sqr()?)?.sqrt()?;
    let bx = ((&rx * &c)? + (&ry * &s)?)?;
    let by = ((&ry * &c)? - (&rx * &s)?)?;
    let n = (bx.sqr()? + by.sqr()?)?.sqrt()?.affine(1.0, eps)?;
    let compass = Tensor::cat(&[bx.broadcast_div(&n)?, by.broadcast_div(&n)?], 1)?;
    Ok((c, s, compass, goal_dist.neg()?.exp()?))
}

/// `a` wrapped into `(-pi, pi]`; returned unchanged (bit for bit) when it
/// already lies there.
pub fn wrap_angle(a: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    if a > -PI && a <= PI {
        return a;
    }
    let w = a - TAU * ((a + PI) / TAU).floor();
    // `w` lies in [-pi, pi) up to rounding; move the ends into (-pi, pi].
    if w <= -PI {
        w + TAU
    } else if w > PI {
        w - TAU
    } else {
        w
    }
}

/// The disturbance label `(x' - x - dt xdot) / dt` of one explicit-Euler
/// transition `state -> next` under the nominal field `xdot` (all of the
/// same length, the first `xdot.len()` entries of the states), with the
/// difference of entry `heading` (an angle) wrapped into `(-pi, pi]`: a
/// heading that is itself wrapped (as the agent's `atan2` of an
/// observation) jumps by `2 pi` when it crosses `pi`, which must not read as
/// a disturbance of `2 pi / dt`. SAC-RCBF's labels, in units of `dx/dt`.
pub fn euler_label(state: &[f64], next: &[f64], xdot: &[f64], dt: f64, heading: usize) -> Vec<f64> {
    (0..xdot.len())
        .map(|i| {
            let residual = next[i] - state[i] - dt * xdot[i];
            if i == heading {
                wrap_angle(residual) / dt
            } else {
                residual / dt
            }
        })
        .collect()
}
