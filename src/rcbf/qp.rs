//! The 2-variable safety QP of SAC-RCBF, solved exactly by active-set
//! enumeration in f64, with its solution's affine dependence on the
//! nominal action (what makes it a differentiable layer).
//!
//! Variables `z = [u_c, eps]`: the correction added to the nominal action
//! `u_nom` and one slack. Problem:
//! ```text
//! min_z  1/2 (p_u u_c^2 + p_eps eps^2)   s.t.   G_i z <= h0_i + hu_i u_nom,  i = 1..m
//! ```
//! (`m = 4` for car following: two barrier rows, two actuator rows.) For a
//! strictly convex QP the KKT point is unique. Each candidate active set `A`
//! of at most two rows with `G_A` of full row rank gives the point with
//! `G_A z = h_A` and `P z + G_A^T lambda_A = 0`; the solution is the
//! candidate with `lambda_A >= 0` and `G z <= h`. With `A`
//! fixed, `z` is affine in `u_nom`: `u_c = c0 + c1 u_nom`, so the filtered
//! action `clamp(u_nom + u_c)` has derivative `1 + c1` inside the box,
//! which equals the implicit KKT derivative of an interior-point solver at
//! non-degenerate points.

use crate::error::{NlbacError, Result};

/// One inequality row `g . z <= h0 + hu * u_nom`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct QpRow {
    /// Coefficients of `[u_c, eps]`.
    pub g: [f64; 2],
    /// Constant part of the right-hand side.
    pub h0: f64,
    /// Coefficient of `u_nom` in the right-hand side.
    pub hu: f64,
}

/// The QP solution at one `u_nom`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct QpSolution {
    /// `[u_c, eps]`.
    pub z: [f64; 2],
    /// Active rows as a bit set (bit `i` = row `i`).
    pub active: u8,
    /// `u_c = c0 + c1 u_nom` with the active set held fixed.
    pub c0: f64,
    /// See `c0`.
    pub c1: f64,
}

/// Primal and dual feasibility tolerance (relative to the row scale).
const TOL: f64 = 1e-9;

/// Every candidate active set of at most two of `m` rows, as bit sets:
/// the empty set, the singletons, then the pairs.
pub fn candidate_sets(m: usize) -> Vec<u8> {
    let mut out = vec![0u8];
    out.extend((0..m).map(|i| 1u8 << i));
    for i in 0..m {
        for j in i + 1..m {
            out.push((1u8 << i) | (1u8 << j));
        }
    }
    out
}

/// Solve the QP exactly (module doc). `weights = [p_u, p_eps] > 0`;
/// at most 8 rows. Errors if no candidate satisfies the KKT conditions,
/// which for a feasible QP happens only with non-finite inputs.
pub fn solve(weights: [f64; 2], rows: &[QpRow], u_nom: f64) -> Result<QpSolution> {
    if rows.len() > 8 || !(weights[0] > 0.0 && weights[1] > 0.0) {
        return Err(NlbacError::InvalidArgument(format!("QP needs positive weights and at most 8 rows, got {weights:?} and {}", rows.len())));
    }
    let pinv = [1.0 / weights[0], 1.0 / weights[1]];
    let h: Vec<f64> = rows.iter().map(|r| r.h0 + r.hu * u_nom).collect();
    let scale: Vec<f64> = rows.iter().zip(&h).map(|(r, hi)| r.g[0].abs().max(r.g[1].abs()).max(hi.abs()).max(1.0)).collect();
    let mut best: Option<(f64, QpSolution)> = None;
    for set in candidate_sets(rows.len()) {
        let idx: Vec<usize> = (0..rows.len()).filter(|i| set & (1 << i) != 0).collect();
        // One row: lambda = -h / (g P^-1 g^T), z = -P^-1 g^T lambda. Two rows:
        // G_A is square, so z = G_A^-1 h_A directly (better conditioned than
        // through G_A P^-1 G_A^T when the slack weight is large) and
        // lambda = -G_A^-T P z.
        let (z, zu, lambda) = match idx.as_slice() {
            [] => ([0.0; 2], [0.0; 2], vec![]),
            [i] => {
                let g = rows[*i].g;
                let m = g[0] * g[0] * pinv[0] + g[1] * g[1] * pinv[1];
                if m <= f64::EPSILON * scale[*i] * scale[*i] {
                    continue;
                }
                let (l, lu) = (-h[*i] / m, -rows[*i].hu / m);
                ([-pinv[0] * g[0] * l, -pinv[1] * g[1] * l], [-pinv[0] * g[0] * lu, -pinv[1] * g[1] * lu], vec![l])
            }
            [i, j] => {
                let (a, b) = (rows[*i].g, rows[*j].g);
                let det = a[0] * b[1] - a[1] * b[0];
                let norm = (a[0].abs() + a[1].abs()) * (b[0].abs() + b[1].abs());
                if det.abs() <= 1e-12 * norm {
                    continue;
                }
                let solve2 = |r1: f64, r2: f64| [(b[1] * r1 - a[1] * r2) / det, (a[0] * r2 - b[0] * r1) / det];
                let z = solve2(h[*i], h[*j]);
                let zu = solve2(rows[*i].hu, rows[*j].hu);
                // G_A^T lambda = -P z.
                let (q0, q1) = (-weights[0] * z[0], -weights[1] * z[1]);
                let l1 = (b[1] * q0 - b[0] * q1) / det;
                let l2 = (a[0] * q1 - a[1] * q0) / det;
                (z, zu, vec![l1, l2])
            }
            _ => continue,
        };
        if idx.iter().zip(&lambda).any(|(&i, l)| *l < -TOL * scale[i] * scale[i]) {
            continue;
        }
        let feasible = rows.iter().zip(&h).zip(&scale).all(|((r, hi), s)| r.g[0] * z[0] + r.g[1] * z[1] <= hi + TOL * s);
        if !feasible {
            continue;
        }
        let objective = 0.5 * (weights[0] * z[0] * z[0] + weights[1] * z[1] * z[1]);
        let sol = QpSolution { z, active: set, c0: z[0] - zu[0] * u_nom, c1: zu[0] };
        if best.as_ref().is_none_or(|(o, _)| objective < *o - 1e-15 * o.abs()) {
            best = Some((objective, sol));
        }
    }
    best.map(|(_, s)| s).ok_or_else(|| NlbacError::Numerical(format!("the safety QP has no KKT point at u_nom = {u_nom} (rows {rows:?})")))
}
