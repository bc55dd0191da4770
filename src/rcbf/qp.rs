//! The safety QP of SAC-RCBF for an `n`-dimensional action, solved exactly
//! by active-set enumeration in f64, with its solution's affine dependence
//! on the nominal action (what makes it a differentiable layer).
//!
//! Variables `z = [du_1 .. du_n, eps]` (`V = n + 1` of them): the correction
//! added to the nominal action `u_nom` and one slack. Problem:
//! ```text
//! min_z  1/2 sum_k p_k z_k^2   s.t.   G_i . z <= h0_i + hu_i . u_nom,  i = 1..m
//! ```
//! with positive weights `p = [p_1 .. p_n, p_eps]` (a diagonal `P`). The
//! rows are the task's barrier rows followed by the actuator rows of the
//! action box ([`box_rows`]). For a strictly convex QP the KKT point is
//! unique. Each candidate active set `A` of `k <= V` rows gives the point
//! with `G_A z = h_A` and `P z + G_A^T lambda_A = 0`:
//! - `k = 1 < V`: `lambda = -h_A / (g P^-1 g^T)`, `z = -P^-1 g^T lambda`;
//! - `1 < k < V`: the same least-norm point through a QR factorisation of
//!   the scaled rows `G_A P^-1/2 = R^T Q` (`z P^1/2 = Q^T R^-T h_A`, `R
//!   lambda = -R^-T h_A`; modified Gram-Schmidt, twice). Through the Gram
//!   matrix `G_A P^-1 G_A^T` instead, whose condition number is the square
//!   of theirs, a barrier row and an actuator row of nearly opposite normals
//!   with a slack weight of 1e5 lose most digits of `z`, and the optimum
//!   fails its own feasibility check;
//! - `k = V`: `G_A` is square, so `z = G_A^-1 h_A` directly and `lambda_A =
//!   -G_A^-T P z`, by Cramer's rule with Laplace-expanded determinants (at
//!   most 4 x 4, on the stack).
//!
//! A set whose system is (numerically) singular is skipped: a row that
//! (nearly) vanishes in the `P^-1` metric, rows whose Gram-Schmidt
//! remainders multiply to at most `1e-6` of their lengths (the Gram
//! determinant at most `1e-12` times the product of its diagonal), or a
//! square `G_A` whose determinant is at most `1e-12` times the product of
//! its rows' 1-norms. The solution is the candidate with `lambda_A >= 0` and
//! `G z <= h` (tolerances relative to each row's scale)
//! of least objective. With `A` fixed, `z` is affine in `u_nom`:
//! `du = c0 + C u_nom` (`C` the `n x n` Jacobian), so the filtered action
//! `clamp(u_nom + du)` has Jacobian `I + C` inside the box, which equals the
//! implicit KKT derivative of an interior-point solver at non-degenerate
//! points.
//!
//! For `n = 1` (only single rows and square pairs) every operation is the
//! one of the former scalar solver of `[u_c, eps]`, so a one-dimensional
//! task gets the same bits.

use crate::error::{NlbacError, Result};

/// The largest action dimension `n` the QP takes.
pub const MAX_ACTION_DIM: usize = 3;
/// The largest number of variables `V = n + 1`.
pub const MAX_VARS: usize = MAX_ACTION_DIM + 1;
/// The largest number of rows (active sets are bit sets of a `u32`).
pub const MAX_ROWS: usize = 32;

/// One inequality row `g . z <= h0 + hu . u_nom`; entries past `n` (in `hu`)
/// and past `V` (in `g`) are zero.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct QpRow {
    /// Coefficients of `z = [du_1 .. du_n, eps]`.
    pub g: [f64; MAX_VARS],
    /// Constant part of the right-hand side.
    pub h0: f64,
    /// Coefficients of `u_nom` in the right-hand side.
    pub hu: [f64; MAX_ACTION_DIM],
}

impl QpRow {
    /// The row `g_u . du + g_eps eps <= h0 + hu . u_nom` for an action of
    /// `n = g_u.len()` entries (`hu` as long).
    pub fn new(g_u: &[f64], g_eps: f64, h0: f64, hu: &[f64]) -> Result<Self> {
        let n = g_u.len();
        if n == 0 || n > MAX_ACTION_DIM || hu.len() != n {
            return Err(NlbacError::InvalidArgument(format!(
                "QP row: action coefficients of length 1..={MAX_ACTION_DIM} and equal lengths needed, got {} and {}",
                n,
                hu.len()
            )));
        }
        let (mut g, mut h) = ([0.0; MAX_VARS], [0.0; MAX_ACTION_DIM]);
        g[..n].copy_from_slice(g_u);
        g[n] = g_eps;
        h[..n].copy_from_slice(hu);
        Ok(Self { g, h0, hu: h })
    }

    /// The barrier condition `lhs0 + lhs_u . u + slack_coef eps >= 0` on
    /// the final action `u = u_nom + du`, as a row: `g = [-lhs_u,
    /// -slack_coef]`, `h0 = lhs0`, `hu = lhs_u`.
    pub fn barrier(lhs0: f64, lhs_u: &[f64], slack_coef: f64) -> Result<Self> {
        let mut g = [0.0; MAX_ACTION_DIM];
        for (gj, l) in g.iter_mut().zip(lhs_u) {
            *gj = -l;
        }
        Self::new(&g[..lhs_u.len().min(MAX_ACTION_DIM)], -slack_coef, lhs0, lhs_u)
    }
}

/// The actuator rows of the box `low <= u_nom + du <= high`, without slack:
/// per entry `j` in order, `du_j <= high_j - u_nom_j` then `-du_j <= u_nom_j - low_j`.
pub fn box_rows(low: &[f64], high: &[f64]) -> Result<Vec<QpRow>> {
    let n = low.len();
    if n != high.len() || n == 0 || n > MAX_ACTION_DIM {
        return Err(NlbacError::InvalidArgument(format!("QP action box: bounds of equal length 1..={MAX_ACTION_DIM} needed, got {n} and {}", high.len())));
    }
    let mut rows = Vec::with_capacity(2 * n);
    for j in 0..n {
        let (mut up, mut down) = ([0.0; MAX_ACTION_DIM], [0.0; MAX_ACTION_DIM]);
        up[j] = 1.0;
        down[j] = -1.0;
        rows.push(QpRow::new(&up[..n], 0.0, high[j], &down[..n])?);
        rows.push(QpRow::new(&down[..n], 0.0, -low[j], &up[..n])?);
    }
    Ok(rows)
}

/// The QP solution at one `u_nom`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct QpSolution {
    /// `[du_1 .. du_n, eps]` (entries past `n + 1` are zero).
    pub z: [f64; MAX_VARS],
    /// The action dimension `n`.
    pub n: usize,
    /// Active rows as a bit set (bit `i` = row `i`).
    pub active: u32,
    /// `du = c0 + C u_nom` with the active set held fixed: `c0`.
    pub c0: [f64; MAX_ACTION_DIM],
    /// ... and `C`, `c[i][j] = d du_i / d u_nom_j`.
    pub c: [[f64; MAX_ACTION_DIM]; MAX_ACTION_DIM],
}

impl QpSolution {
    /// The correction `du` (length `n`).
    pub fn correction(&self) -> &[f64] {
        &self.z[..self.n]
    }

    /// The slack `eps`.
    pub fn slack(&self) -> f64 {
        self.z[self.n]
    }
}

/// Primal and dual feasibility tolerance (relative to the row scale).
const TOL: f64 = 1e-9;

/// A square matrix of at most [`MAX_VARS`] rows, used in its top-left `k x k` block.
type Square = [[f64; MAX_VARS]; MAX_VARS];

/// The determinant of the top-left `k x k` block of `a` (`1 <= k <=
/// MAX_VARS`), by Laplace expansion along the first row, summed left to
/// right (`a00 a11 - a01 a10` for `k = 2`); the sizes up to 3 are written
/// out, with the same operations.
fn det(a: &Square, k: usize) -> f64 {
    match k {
        1 => a[0][0],
        2 => a[0][0] * a[1][1] - a[0][1] * a[1][0],
        3 => {
            let m0 = a[1][1] * a[2][2] - a[1][2] * a[2][1];
            let m1 = a[1][0] * a[2][2] - a[1][2] * a[2][0];
            let m2 = a[1][0] * a[2][1] - a[1][1] * a[2][0];
            a[0][0] * m0 - a[0][1] * m1 + a[0][2] * m2
        }
        _ => {
            let mut total = 0.0;
            for c in 0..k {
                let mut minor: Square = [[0.0; MAX_VARS]; MAX_VARS];
                for r in 1..k {
                    for (cc, col) in (0..k).filter(|&col| col != c).enumerate() {
                        minor[r - 1][cc] = a[r][col];
                    }
                }
                let term = a[0][c] * det(&minor, k - 1);
                total = match c {
                    0 => term,
                    c if c % 2 == 0 => total + term,
                    _ => total - term,
                };
            }
            total
        }
    }
}

/// `x_c = det(a with column c replaced by b) / d` for `c < k` (Cramer's rule, `d = det(a)`).
fn cramer(a: &Square, k: usize, d: f64, b: &[f64; MAX_VARS]) -> [f64; MAX_VARS] {
    let mut x = [0.0; MAX_VARS];
    for c in 0..k {
        let mut m = *a;
        for r in 0..k {
            m[r][c] = b[r];
        }
        x[c] = det(&m, k) / d;
    }
    x
}

/// `sum_j a_j b_j` over `j < len`, accumulated from the first product.
fn dot(a: &[f64], b: &[f64], len: usize) -> f64 {
    (1..len).fold(a[0] * b[0], |s, j| s + a[j] * b[j])
}

/// Every candidate active set of at most `max_size` of `m` rows, as index
/// lists in the enumeration order of [`solve`]: by size, then
/// lexicographically (the empty set, the singletons, the pairs, ...).
struct Candidates {
    m: usize,
    max_size: usize,
    k: usize,
    idx: [usize; MAX_VARS],
    fresh: bool,
}

impl Candidates {
    fn new(m: usize, max_size: usize) -> Self {
        Self { m, max_size: max_size.min(m).min(MAX_VARS), k: 0, idx: [0; MAX_VARS], fresh: true }
    }

    /// The next set as `(indices, size)`, or `None` after the last.
    fn next_set(&mut self) -> Option<([usize; MAX_VARS], usize)> {
        if self.fresh {
            self.fresh = false;
            return Some((self.idx, 0));
        }
        let k = self.k;
        // Advance the last index that can move, then reset the ones after it.
        if let Some(p) = (0..k).rev().find(|&p| self.idx[p] < self.m - k + p) {
            self.idx[p] += 1;
            for q in p + 1..k {
                self.idx[q] = self.idx[q - 1] + 1;
            }
            return Some((self.idx, k));
        }
        if k == self.max_size {
            return None;
        }
        self.k = k + 1;
        for q in 0..self.k {
            self.idx[q] = q;
        }
        Some((self.idx, self.k))
    }
}

/// Every candidate active set of at most `max_size` of `m` rows (`m <=`
/// [`MAX_ROWS`]), as bit sets, in the order [`solve`] tries them.
pub fn candidate_sets(m: usize, max_size: usize) -> Vec<u32> {
    let mut it = Candidates::new(m.min(MAX_ROWS), max_size);
    let mut out = Vec::new();
    while let Some((idx, k)) = it.next_set() {
        out.push(idx[..k].iter().fold(0u32, |s, &i| s | (1 << i)));
    }
    out
}

/// The linear algebra of one active set of `k` rows (module doc).
enum System {
    /// `k = V`: `G_A` itself and its determinant (Cramer's rule).
    Square { a: Square, det: f64 },
    /// `k = 1 < V`: `m = g P^-1 g^T`.
    Single { m: f64 },
    /// `1 < k < V`: the factors of the scaled rows `G_A P^-1/2 = R^T Q`,
    /// `Q` with `k` orthonormal rows, `R` upper triangular `k x k`.
    Orthogonal { q: Square, r: Square },
}

/// Everything [`solve`] reads, checked.
struct Problem<'a> {
    weights: &'a [f64],
    pinv: [f64; MAX_VARS],
    rows: &'a [QpRow],
    /// The right-hand sides `h0 + hu . u_nom`.
    h: Vec<f64>,
    /// Each row's scale `max(|g|, |h|, 1)`.
    scale: Vec<f64>,
    v: usize,
    n: usize,
}

impl Problem<'_> {
    /// The system of the active set `idx` (`1 <= |idx| <= V`), or `None`
    /// when it is (numerically) singular (module doc).
    fn system(&self, idx: &[usize]) -> Option<System> {
        let (k, v) = (idx.len(), self.v);
        if k == v {
            let mut a: Square = [[0.0; MAX_VARS]; MAX_VARS];
            for (r, &i) in idx.iter().enumerate() {
                a[r] = self.rows[i].g;
            }
            let det = det(&a, k);
            let norm = idx.iter().map(|&i| (1..v).fold(self.rows[i].g[0].abs(), |s, j| s + self.rows[i].g[j].abs())).fold(1.0, |p, r| p * r);
            return (det.abs() > 1e-12 * norm).then_some(System::Square { a, det });
        }
        // The rows in the P^-1 metric; one that (nearly) vanishes there is singular.
        let norm2 = |i: usize| {
            let (g, p) = (&self.rows[i].g, &self.pinv);
            (1..v).fold(g[0] * g[0] * p[0], |s, t| s + g[t] * g[t] * p[t])
        };
        if idx.iter().any(|&i| norm2(i) <= f64::EPSILON * self.scale[i] * self.scale[i]) {
            return None;
        }
        if k == 1 {
            return Some(System::Single { m: norm2(idx[0]) });
        }
        // Modified Gram-Schmidt, twice, on the scaled rows a_r = g_r P^-1/2.
        let (mut q, mut r): (Square, Square) = ([[0.0; MAX_VARS]; MAX_VARS], [[0.0; MAX_VARS]; MAX_VARS]);
        let mut independence = 1.0;
        for (c, &i) in idx.iter().enumerate() {
            let mut a = [0.0; MAX_VARS];
            for ((at, g), p) in a.iter_mut().zip(&self.rows[i].g).zip(&self.pinv).take(v) {
                *at = g * p.sqrt();
            }
            for _ in 0..2 {
                for j in 0..c {
                    let d = dot(&q[j], &a, v);
                    r[j][c] += d;
                    for (at, qt) in a.iter_mut().zip(&q[j]).take(v) {
                        *at -= d * qt;
                    }
                }
            }
            r[c][c] = dot(&a, &a, v).sqrt();
            independence *= r[c][c] / norm2(i).sqrt();
            let rcc = r[c][c];
            for (qt, at) in q[c].iter_mut().zip(&a).take(v) {
                *qt = at / rcc;
            }
        }
        (independence > 1e-6).then_some(System::Orthogonal { q, r })
    }

    /// The point with `G_A z = b` on the active rows `idx` and `P z` in the
    /// span of their normals, and (all but square systems) its multipliers.
    fn point(&self, sys: &System, idx: &[usize], b: &[f64; MAX_VARS]) -> ([f64; MAX_VARS], [f64; MAX_VARS]) {
        let k = idx.len();
        let mut z = [0.0; MAX_VARS];
        let mut lambda = [0.0; MAX_VARS];
        match sys {
            System::Square { a, det } => z = cramer(a, k, *det, b),
            System::Single { m } => {
                // lambda = -b / m, z = -P^-1 g^T lambda.
                lambda[0] = -b[0] / m;
                for (var, zv) in z.iter_mut().enumerate().take(self.v) {
                    *zv = -self.pinv[var] * self.rows[idx[0]].g[var] * lambda[0];
                }
            }
            System::Orthogonal { q, r } => {
                // R^T y = b, z P^1/2 = Q^T y, R lambda = -y.
                let mut y = [0.0; MAX_VARS];
                for c in 0..k {
                    y[c] = (0..c).fold(b[c], |s, j| s - r[j][c] * y[j]) / r[c][c];
                }
                for (var, zv) in z.iter_mut().enumerate().take(self.v) {
                    *zv = (0..k).fold(0.0, |s, c| s + q[c][var] * y[c]) * self.pinv[var].sqrt();
                }
                for c in (0..k).rev() {
                    lambda[c] = (c + 1..k).fold(-y[c], |s, j| s - r[c][j] * lambda[j]) / r[c][c];
                }
            }
        }
        (z, lambda)
    }

    /// Whether `z` satisfies every row (within the tolerance).
    fn feasible(&self, z: &[f64; MAX_VARS]) -> bool {
        self.rows.iter().zip(&self.h).zip(&self.scale).all(|((r, hi), s)| dot(&r.g, z, self.v) <= hi + TOL * s)
    }

    /// The KKT point of the active set `idx` and its multipliers, or `None`
    /// when its system is singular or the point violates a row (checked
    /// before the multipliers are computed, which most candidates then skip).
    fn kkt(&self, idx: &[usize]) -> Option<([f64; MAX_VARS], [f64; MAX_VARS])> {
        let k = idx.len();
        if k == 0 {
            let z = [0.0; MAX_VARS];
            return self.feasible(&z).then_some((z, [0.0; MAX_VARS]));
        }
        let sys = self.system(idx)?;
        let mut b = [0.0; MAX_VARS];
        for (r, &i) in idx.iter().enumerate() {
            b[r] = self.h[i];
        }
        let (z, lambda) = self.point(&sys, idx, &b);
        if !self.feasible(&z) {
            return None;
        }
        let System::Square { a, det } = sys else {
            return Some((z, lambda));
        };
        // G_A^T lambda = -P z.
        let mut gt = a;
        for (r, row) in gt.iter_mut().enumerate() {
            for (c, x) in row.iter_mut().enumerate() {
                *x = a[c][r];
            }
        }
        let mut q = [0.0; MAX_VARS];
        for var in 0..self.v {
            q[var] = -self.weights[var] * z[var];
        }
        Some((z, cramer(&gt, k, det, &q)))
    }

    /// `d z / d u_nom_j` on the active set `idx`, one column per action entry `j`.
    fn jacobian(&self, idx: &[usize]) -> [[f64; MAX_VARS]; MAX_ACTION_DIM] {
        let mut columns = [[0.0; MAX_VARS]; MAX_ACTION_DIM];
        let Some(sys) = (!idx.is_empty()).then(|| self.system(idx)).flatten() else {
            return columns;
        };
        for (j, column) in columns.iter_mut().enumerate().take(self.n) {
            let mut b = [0.0; MAX_VARS];
            for (r, &i) in idx.iter().enumerate() {
                b[r] = self.rows[i].hu[j];
            }
            *column = self.point(&sys, idx, &b).0;
        }
        columns
    }
}

/// Solve the QP exactly (module doc). `weights = [p_1 .. p_n, p_eps] > 0`
/// (`2..=MAX_VARS` of them), `u_nom` of length `n`, at most [`MAX_ROWS`]
/// rows. Errors on bad sizes or weights, and if no candidate satisfies the
/// KKT conditions, which for a feasible QP happens only with non-finite
/// inputs.
pub fn solve(weights: &[f64], rows: &[QpRow], u_nom: &[f64]) -> Result<QpSolution> {
    let v = weights.len();
    if !(2..=MAX_VARS).contains(&v) || u_nom.len() + 1 != v || rows.len() > MAX_ROWS || !weights.iter().all(|w| *w > 0.0) {
        return Err(NlbacError::InvalidArgument(format!(
            "QP needs 2..={MAX_VARS} positive weights, one more than the {} nominal action entries, and at most {MAX_ROWS} rows; got weights {weights:?} and {} rows",
            u_nom.len(),
            rows.len()
        )));
    }
    let n = v - 1;
    let mut pinv = [0.0; MAX_VARS];
    for (p, w) in pinv.iter_mut().zip(weights) {
        *p = 1.0 / w;
    }
    let h: Vec<f64> = rows.iter().map(|r| r.h0 + dot(&r.hu, u_nom, n)).collect();
    let scale = rows.iter().zip(&h).map(|(r, hi)| (1..v).fold(r.g[0].abs(), |s, j| s.max(r.g[j].abs())).max(hi.abs()).max(1.0)).collect();
    let problem = Problem { weights, pinv, rows, h, scale, v, n };
    let mut best: Option<(f64, [f64; MAX_VARS], [usize; MAX_VARS], usize)> = None;
    let mut sets = Candidates::new(rows.len(), v);
    while let Some((set, k)) = sets.next_set() {
        let idx = &set[..k];
        let Some((z, lambda)) = problem.kkt(idx) else {
            continue;
        };
        let scale = &problem.scale;
        if idx.iter().enumerate().any(|(r, &i)| lambda[r] < -TOL * scale[i] * scale[i]) {
            continue;
        }
        let objective = 0.5 * (1..v).fold(weights[0] * z[0] * z[0], |s, j| s + weights[j] * z[j] * z[j]);
        if best.as_ref().is_none_or(|(o, ..)| objective < *o - 1e-15 * o.abs()) {
            best = Some((objective, z, set, k));
        }
    }
    let (_, z, set, k) =
        best.ok_or_else(|| NlbacError::Numerical(format!("the safety QP has no KKT point at u_nom = {u_nom:?} ({} rows, weights {weights:?})", rows.len())))?;
    let idx = &set[..k];
    let columns = problem.jacobian(idx);
    let mut sol =
        QpSolution { z, n, active: idx.iter().fold(0u32, |s, &i| s | (1 << i)), c0: [0.0; MAX_ACTION_DIM], c: [[0.0; MAX_ACTION_DIM]; MAX_ACTION_DIM] };
    for (i, row) in sol.c.iter_mut().enumerate().take(n) {
        for (j, cij) in row.iter_mut().enumerate().take(n) {
            *cij = columns[j][i];
        }
        sol.c0[i] = z[i] - (1..n).fold(columns[0][i] * u_nom[0], |s, j| s + columns[j][i] * u_nom[j]);
    }
    Ok(sol)
}
