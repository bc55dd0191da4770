//! The SAC-RCBF safety layer (`nlbac::rcbf`): the exact active-set QP against
//! an independent solver (the exact reduction to a convex 1-D problem, golden-section search) on 1000 random
//! instances, every realisable active set seen, the derivative of the
//! filtered action against central differences; the GP posterior against the
//! direct dense formulas (faer Cholesky), the likelihood's gradient against
//! finite differences, the noise fit at the likelihood's maximum; the
//! disturbance labels of real transitions; the car barriers' behaviour;
//! the QP in two actions against an independent solver and its Jacobian;
//! the Unicycle and PVTOL rows against finite differences of their envs'
//! own steps; the wrapped heading of the planar labels; shape errors.

use faer::linalg::solvers::Solve;
use faer::{Mat, Side};
use rand::Rng;

use nlbac::env::make_env;
use nlbac::rcbf::gp::{log_marginal_likelihood, log_marginal_likelihood_grad, rbf, DisturbanceGp, NOISE_FLOOR};
use nlbac::rcbf::qp::{box_rows, candidate_sets, solve, QpRow};
use nlbac::rcbf::{filter, GpPrediction, RobustCbfModel};
use nlbac::rng::seeded;
use nlbac::task::car_following::env::UNKNOWN_GAIN;
use nlbac::task::car_following::rcbf::{self as cars, nominal, CarFollowingRcbf, CbfQpConfig, PRIOR_STD as MAX_STD};

/// An independent solver for the car-shaped QP: for a fixed `u_c` the best
/// slack is `eps*(u_c) = max(0, max_i (g_i0 u_c - h_i) / -g_i1)` over the
/// rows with a slack (their `g_i1 < 0`), so the QP reduces to minimising
/// the convex `p_u u_c^2 / 2 + p_eps eps*(u_c)^2 / 2` over the interval the
/// slack-free rows leave; golden-section search to machine precision.
fn reduced_1d(weights: [f64; 2], g: &[[f64; 2]], h: &[f64]) -> [f64; 2] {
    let (mut lo, mut hi) = (-1e9f64, 1e9f64);
    for (gi, hi_) in g.iter().zip(h) {
        if gi[1] == 0.0 {
            if gi[0] > 0.0 {
                hi = hi.min(hi_ / gi[0]);
            } else {
                lo = lo.max(hi_ / gi[0]);
            }
        }
    }
    let eps = |u: f64| g.iter().zip(h).filter(|(gi, _)| gi[1] < 0.0).map(|(gi, hh)| (gi[0] * u - hh) / -gi[1]).fold(0.0f64, f64::max);
    let f = |u: f64| 0.5 * weights[0] * u * u + 0.5 * weights[1] * eps(u).powi(2);
    let r = (5f64.sqrt() - 1.0) / 2.0;
    let (mut a, mut b) = (lo, hi);
    for _ in 0..400 {
        let (c, d) = (b - r * (b - a), a + r * (b - a));
        if f(c) <= f(d) {
            b = d;
        } else {
            a = c;
        }
    }
    let u = 0.5 * (a + b);
    [u, eps(u)]
}

/// A random instance shaped like the car QP: two barrier rows `[-L, -c]`
/// with `L` of either sign, and the actuator rows of `[-3, 3]`.
fn random_instance(rng: &mut impl Rng) -> ([f64; 2], [QpRow; 4], f64) {
    let weights = [rng.random_range(0.05..1.0), 10f64.powf(rng.random_range(-1.0..3.0))];
    let l1 = -rng.random_range(0.5..12.0);
    let l2 = rng.random_range(0.5..12.0);
    let c = 10f64.powf(rng.random_range(-0.5..2.5));
    let box_ = box_rows(&[-3.0], &[3.0]).unwrap();
    let rows = [
        QpRow::new(&[-l1], -c, rng.random_range(-60.0..40.0), &[l1]).unwrap(),
        QpRow::new(&[-l2], -c, rng.random_range(-60.0..40.0), &[l2]).unwrap(),
        box_[0],
        box_[1],
    ];
    (weights, rows, rng.random_range(-5.0..5.0))
}

#[test]
fn active_set_solution_matches_an_independent_solver_and_covers_every_set() {
    let mut rng = seeded(11);
    let mut seen = std::collections::BTreeSet::new();
    for k in 0..1000 {
        let (w, rows, u) = random_instance(&mut rng);
        let sol = solve(&w, &rows, &[u]).unwrap();
        let g: Vec<[f64; 2]> = rows.iter().map(|r| [r.g[0], r.g[1]]).collect();
        let h: Vec<f64> = rows.iter().map(|r| r.h0 + r.hu[0] * u).collect();
        let z = reduced_1d(w, &g, &h);
        for i in 0..2 {
            assert!((sol.z[i] - z[i]).abs() <= 1e-6 * (1.0 + z[i].abs()), "instance {k}: active set {:04b} z {:?}, 1-D reduction {z:?}", sol.active, sol.z);
        }
        seen.insert(sol.active);
    }
    // The pair of actuator rows {3, 4} is parallel (u_c <= a, -u_c <= b) and
    // cannot be active together for a non-empty box: the 10 other sets are realisable.
    let realisable: Vec<u32> = candidate_sets(4, 2).into_iter().filter(|s| *s != 0b1100).collect();
    assert_eq!(realisable.len(), 10);
    for s in realisable {
        assert!(seen.contains(&s), "active set {s:04b} never occurred; seen {seen:?}");
    }
}

/// The car-following filter (through the generic [`filter`]) with GP mean 0
/// and std `sigma`, on the box `[-3, 3]`: `(u, solution)`.
fn car_filter(cfg: &CbfQpConfig, state: &[f64], sigma: &[f64], u_nom: f64) -> (f64, nlbac::rcbf::qp::QpSolution) {
    let gp = GpPrediction { mean: vec![0.0; sigma.len()], std: sigma.to_vec() };
    let (u, sol) = filter(&CarFollowingRcbf { qp: *cfg }, state, &gp, &[u_nom], &[-3.0], &[3.0]).unwrap();
    (u[0], sol)
}

/// A car state with car 4 at 18 m: gaps to car 3 (ahead) and car 5
/// (behind), car 4's closing speed on car 3 (cars 1-3 at the nominal
/// 3 m/s, so car 3 neither accelerates nor brakes) and car 5's on car 4.
fn car_state(gap_ahead: f64, closing: f64, gap_behind: f64, closing_behind: f64) -> Vec<f64> {
    let (p4, v4) = (18.0, 3.0 + closing);
    vec![42.0, 3.0, 34.0, 3.0, p4 + gap_ahead, 3.0, p4, v4, p4 - gap_behind, v4 + closing_behind]
}

#[test]
fn filtered_action_derivative_matches_central_differences() {
    let sigma = [0.0, 0.2, 0.0, 0.2, 0.0, 0.2, 0.0, 0.05, 0.0, 0.2];
    let mut rng = seeded(3);
    let mut checked = 0;
    for cfg in [CbfQpConfig::retuned(), CbfQpConfig::original()] {
        for _ in 0..300 {
            let state = car_state(rng.random_range(2.6..12.0), rng.random_range(-2.0..2.0), rng.random_range(2.6..8.0), rng.random_range(-2.0..2.0));
            let u = rng.random_range(-3.5..3.5);
            let (_, sol) = car_filter(&cfg, &state, &sigma, u);
            let eps = 1e-6;
            let (up, sp) = car_filter(&cfg, &state, &sigma, u + eps);
            let (dn, sn) = car_filter(&cfg, &state, &sigma, u - eps);
            if sp.active != sol.active || sn.active != sol.active {
                continue; // at an active-set change the derivative is one-sided
            }
            let fd = (up - dn) / (2.0 * eps);
            let final_u = u + sol.z[0];
            if (final_u.abs() - 3.0).abs() < 1e-5 {
                continue; // on the clamp's kink
            }
            let inside = final_u.abs() < 3.0;
            let analytic = if inside { 1.0 + sol.c[0][0] } else { 0.0 };
            assert!((fd - analytic).abs() < 1e-6, "state {state:?} u {u}: fd {fd}, analytic {analytic}");
            checked += 1;
        }
    }
    assert!(checked > 300, "only {checked} points checked");
}

#[test]
fn barriers_brake_when_closing_and_leave_safe_actions_alone() {
    let cfg = CbfQpConfig::retuned();
    let sigma = MAX_STD;
    // Far from both cars, driving level: the policy's action passes unchanged.
    let (u, sol) = car_filter(&cfg, &car_state(9.5, 0.0, 5.5, 0.0), &sigma, 1.0);
    assert_eq!((u, sol.active), (1.0, 0));
    // Closing on car 3 fast at 5.5 m: accelerating is replaced by braking.
    let (u, sol) = car_filter(&cfg, &car_state(5.5, 2.0, 8.0, 0.0), &sigma, 2.0);
    assert!(u < 0.0 && sol.active & 1 == 1, "u {u}, active {:04b}", sol.active);
    // Whatever the nominal action, the filtered one satisfies both barrier
    // rows without slack when the box allows it.
    let mut rng = seeded(9);
    for _ in 0..500 {
        let state = car_state(rng.random_range(3.0..12.0), rng.random_range(-1.0..1.0), rng.random_range(3.0..6.0), rng.random_range(-1.0..1.0));
        let rows = cars::qp_rows(&cfg, &state, &sigma).unwrap();
        let (u, sol) = car_filter(&cfg, &state, &sigma, rng.random_range(-3.0..3.0));
        let feasible_without_slack = [-3.0f64, 3.0].iter().any(|&v| rows.iter().all(|r| r.g[0] * 0.0 <= r.h0 + r.hu[0] * v));
        if feasible_without_slack && sol.z[1].abs() < 1e-9 {
            for r in &rows {
                assert!(-r.hu[0] * u <= r.h0 + 1e-9, "row {r:?} violated by u {u}");
            }
        }
    }
    // The original constants relax the barrier through the slack instead (§3.4).
    let (u_orig, sol) = car_filter(&CbfQpConfig::original(), &car_state(3.6, 2.0, 8.0, 0.0), &sigma, 2.0);
    assert!(sol.z[1] > 0.1 && u_orig > 0.0, "original constants: u {u_orig}, slack {}", sol.z[1]);
}

#[test]
fn labels_of_real_transitions_are_the_unknown_gain_error() {
    let mut env = make_env("car-following").unwrap();
    env.reset(&mut seeded(2)).unwrap();
    for k in 0..100 {
        let x = env.state().to_vec();
        let t = env.time();
        let u = ((k as f64) * 0.3).sin() * 2.5;
        let step = env.step(&[u]).unwrap();
        let d = cars::disturbance_label(&x, u, &step.state, t, 0.02).unwrap();
        let (f, _) = nominal(&x.clone().try_into().unwrap(), t);
        for i in 0..10 {
            let expected = if i % 2 == 1 && i != 7 { (UNKNOWN_GAIN - 1.0) * f[i] } else { 0.0 };
            assert!((d[i] - expected).abs() < 1e-9, "step {k} dim {i}: {} vs {expected}", d[i]);
        }
    }
}

/// Random GP data: inputs `(n, dim)` and targets.
fn gp_data(n: usize, dim: usize, seed: u64) -> (Vec<f64>, Vec<f64>) {
    let mut rng = seeded(seed);
    let x: Vec<f64> = (0..n * dim).map(|_| rng.random_range(-2.0..2.0)).collect();
    let y: Vec<f64> = (0..n * dim).map(|k| (x[(k / dim) * dim] * ((k % dim) as f64 + 1.0)).sin() + 0.3 + rng.random_range(-0.1..0.1)).collect();
    (x, y)
}

fn std_unbiased(v: &[f64]) -> f64 {
    let m = v.iter().sum::<f64>() / v.len() as f64;
    (v.iter().map(|a| (a - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt()
}

#[test]
fn posterior_matches_the_dense_direct_formula() {
    let (n, dim) = (40, 3);
    let (x, y) = gp_data(n, dim, 5);
    let prior = vec![0.5, 0.2, 0.0];
    for lengthscale in [1.5, 1e5] {
        let mut gp = DisturbanceGp::with_lengthscale(prior.clone(), lengthscale);
        gp.fit(&x, &y, None).unwrap();
        let hyper = gp.hyper().unwrap().clone();
        let sx: Vec<f64> = (0..dim).map(|c| std_unbiased(&(0..n).map(|r| x[r * dim + c]).collect::<Vec<_>>())).collect();
        let z: Vec<Vec<f64>> = (0..n).map(|r| (0..dim).map(|c| x[r * dim + c] / (sx[c] + 1e-8)).collect()).collect();
        let query = [0.3, -1.1, 0.7];
        let zq: Vec<f64> = query.iter().zip(&sx).map(|(q, s)| q / s).collect();
        let pred = gp.predict(&query).unwrap();
        for d in 0..dim {
            let col: Vec<f64> = (0..n).map(|r| y[r * dim + d]).collect();
            let sy = std_unbiased(&col) + 1e-8;
            let (s, noise) = (hyper.outputscale[d], hyper.noise[d]);
            let k = Mat::<f64>::from_fn(n, n, |i, j| s * rbf(&z[i], &z[j], lengthscale) + if i == j { noise } else { 0.0 });
            let llt = k.llt(Side::Lower).unwrap();
            let yv = Mat::<f64>::from_fn(n, 1, |i, _| col[i] / sy);
            let kq = Mat::<f64>::from_fn(n, 1, |i, _| s * rbf(&zq, &z[i], lengthscale));
            let alpha = llt.solve(&yv);
            let kinv_kq = llt.solve(&kq);
            let mean: f64 = (0..n).map(|i| kq[(i, 0)] * alpha[(i, 0)]).sum::<f64>() * sy;
            let var = s - (0..n).map(|i| kq[(i, 0)] * kinv_kq[(i, 0)]).sum::<f64>() + noise;
            let std = var.max(0.0).sqrt() * sy;
            assert!((pred.mean[d] - mean).abs() < 1e-7 * (1.0 + mean.abs()), "l {lengthscale} dim {d}: mean {} vs {mean}", pred.mean[d]);
            assert!((pred.std[d] - std).abs() < 1e-7 * (1.0 + std), "l {lengthscale} dim {d}: std {} vs {std}", pred.std[d]);
            // The likelihood in eigen form equals the dense one, and the fit is its maximum.
            let logdet: f64 = (0..n).map(|i| 2.0 * llt.L()[(i, i)].ln()).sum();
            let quad: f64 = (0..n).map(|i| yv[(i, 0)] * alpha[(i, 0)]).sum();
            let dense = -0.5 * quad - 0.5 * logdet - 0.5 * n as f64 * (2.0 * std::f64::consts::PI).ln();
            let kernel = Mat::<f64>::from_fn(n, n, |i, j| rbf(&z[i], &z[j], lengthscale));
            let evd = kernel.self_adjoint_eigen(Side::Lower).unwrap();
            let lam: Vec<f64> = (0..n).map(|j| evd.S().column_vector()[j].max(0.0)).collect();
            let uty: Vec<f64> = (0..n).map(|j| (0..n).map(|r| evd.U()[(r, j)] * yv[(r, 0)]).sum()).collect();
            let eig = log_marginal_likelihood(&uty, &lam, s, noise);
            assert!((eig - dense).abs() < 1e-8 * dense.abs(), "dim {d}: {eig} vs {dense}");
            let at = |v: f64| log_marginal_likelihood(&uty, &lam, s, v);
            if noise > NOISE_FLOOR {
                assert!(at(noise) >= at(noise * 1.01) && at(noise) >= at(noise / 1.01), "dim {d}: noise {noise} is not the maximum");
            } else {
                assert!(at(noise) >= at(noise * 1.01), "dim {d}: at the floor the likelihood falls upwards");
            }
            // The gradient in log noise against central differences.
            for v in [0.01, 0.3, 2.0] {
                let h: f64 = 1e-5;
                let fd = (at(v * h.exp()) - at(v * (-h).exp())) / (2.0 * h);
                let g = log_marginal_likelihood_grad(&uty, &lam, s, v);
                assert!((fd - g).abs() < 1e-5 * (1.0 + g.abs()), "dim {d} noise {v}: fd {fd} vs {g}");
            }
        }
    }
}

#[test]
fn prior_before_the_first_fit_and_shape_errors() {
    let gp = DisturbanceGp::new(MAX_STD.to_vec());
    let p = gp.predict(&[1.0; 10]).unwrap();
    assert_eq!(p.std, MAX_STD.to_vec());
    assert_eq!(p.mean, vec![0.0; 10]);
    let err = gp.predict(&[1.0; 3]).unwrap_err().to_string();
    assert!(err.contains("GP query"), "{err}");
    let mut gp = DisturbanceGp::new(MAX_STD.to_vec());
    let err = gp.fit(&[1.0; 10], &[1.0; 10], None).unwrap_err().to_string();
    assert!(err.contains("at least 2"), "{err}");
    let err = gp.fit(&[f64::NAN; 20], &[1.0; 20], None).unwrap_err().to_string();
    assert!(err.contains("NaN"), "{err}");
}

/// The minimiser of the convex `f` on `[a, b]` by golden-section search.
fn golden(f: impl Fn(f64) -> f64, mut a: f64, mut b: f64, iters: usize) -> f64 {
    let r = (5f64.sqrt() - 1.0) / 2.0;
    for _ in 0..iters {
        let (c, d) = (b - r * (b - a), a + r * (b - a));
        if f(c) <= f(d) {
            b = d;
        } else {
            a = c;
        }
    }
    0.5 * (a + b)
}

/// An independent solver for a QP in `[du1, du2, eps]` whose barrier rows
/// have a slack coefficient `g[2] < 0` and whose other rows are the box
/// `lo <= du <= hi`: for fixed `du` the best slack is `max(0, max_i
/// (g_i . du - h_i) / -g_i2)`, so the QP reduces to a convex function of `du`,
/// minimised over the box by nested golden-section searches.
fn reduced_2d(w: [f64; 3], barriers: &[QpRow], h: &[f64], lo: [f64; 2], hi: [f64; 2]) -> [f64; 3] {
    let eps = |d: [f64; 2]| barriers.iter().zip(h).map(|(r, hh)| (r.g[0] * d[0] + r.g[1] * d[1] - hh) / -r.g[2]).fold(0.0f64, f64::max);
    let f = |d: [f64; 2]| 0.5 * (w[0] * d[0] * d[0] + w[1] * d[1] * d[1] + w[2] * eps(d).powi(2));
    let inner = |d0: f64| golden(|d1| f([d0, d1]), lo[1], hi[1], 120);
    let d0 = golden(|d0| f([d0, inner(d0)]), lo[0], hi[0], 120);
    let d = [d0, inner(d0)];
    [d[0], d[1], eps(d)]
}

/// The QP in `[du1, du2, eps]` against the nested reduction on 400 random
/// instances shaped like the planar tasks' (2-7 barrier rows with one
/// shared slack, the box rows of `[-3.5, 3.5] x [-12, 12]`); active sets of
/// every size up to 3 occur.
#[test]
fn two_dimensional_qp_matches_an_independent_solver() {
    let mut rng = seeded(17);
    let (lo, hi) = ([-3.5, -12.0], [3.5, 12.0]);
    let mut sizes = [0usize; 4];
    for k in 0..400 {
        let w = [rng.random_range(0.1..2.0), 10f64.powf(rng.random_range(-3.0..0.0)), 10f64.powf(rng.random_range(1.0..5.0))];
        let barriers: Vec<QpRow> = (0..rng.random_range(2..8))
            .map(|_| {
                let lg = [rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0)];
                QpRow::barrier(rng.random_range(-20.0..10.0), &lg, 10f64.powf(rng.random_range(-0.5..1.0))).unwrap()
            })
            .collect();
        let u = [rng.random_range(-4.5..4.5), rng.random_range(-14.0..14.0)];
        let mut rows = barriers.clone();
        rows.extend(box_rows(&lo, &hi).unwrap());
        let sol = solve(&w, &rows, &u).unwrap();
        let h: Vec<f64> = barriers.iter().map(|r| r.h0 + r.hu[0] * u[0] + r.hu[1] * u[1]).collect();
        let z = reduced_2d(w, &barriers, &h, [lo[0] - u[0], lo[1] - u[1]], [hi[0] - u[0], hi[1] - u[1]]);
        for i in 0..3 {
            assert!((sol.z[i] - z[i]).abs() <= 1e-6 * (1.0 + z[i].abs()), "instance {k}: active {:b} z {:?}, reduction {z:?}", sol.active, sol.z);
        }
        assert_eq!((sol.correction(), sol.slack()), (&sol.z[..2], sol.z[2]));
        sizes[sol.active.count_ones() as usize] += 1;
    }
    assert!(sizes.iter().all(|&c| c > 5), "active-set sizes 0..=3 seen {sizes:?} times");
}

/// GP predictions with the given mean and std.
fn prediction(mean: &[f64], std: &[f64]) -> GpPrediction {
    GpPrediction { mean: mean.to_vec(), std: std.to_vec() }
}

/// The unicycle filter's 2 x 2 Jacobian `I + C` against central differences
/// of the filtered action, at random states near the hazards.
#[test]
fn unicycle_filtered_action_jacobian_matches_central_differences() {
    use nlbac::task::unicycle::rcbf::{UnicycleQpConfig, UnicycleRcbf, PRIOR_STD};
    let model = UnicycleRcbf { qp: UnicycleQpConfig::default() };
    let gp = prediction(&[0.0; 3], &PRIOR_STD);
    let (lo, hi) = ([-3.5, -12.0], [3.5, 12.0]);
    let mut rng = seeded(21);
    let mut checked = 0;
    for _ in 0..600 {
        let state = [rng.random_range(-2.5..2.5), rng.random_range(-2.5..2.5), rng.random_range(-4.0..4.0)];
        let u = [rng.random_range(-3.5..3.5), rng.random_range(-12.0..12.0)];
        let (f, sol) = filter(&model, &state, &gp, &u, &lo, &hi).unwrap();
        if sol.active == 0 || f.iter().zip(lo.iter().zip(&hi)).any(|(v, (l, h))| (v - l).abs() < 1e-5 || (v - h).abs() < 1e-5) {
            continue; // nothing to differentiate, or on the clamp's kink
        }
        let eps = 1e-6;
        let mut ok = true;
        let mut fd = [[0.0; 2]; 2];
        for j in 0..2 {
            let (mut up, mut dn) = (u, u);
            up[j] += eps;
            dn[j] -= eps;
            let (fu, su) = filter(&model, &state, &gp, &up, &lo, &hi).unwrap();
            let (fdn, sdn) = filter(&model, &state, &gp, &dn, &lo, &hi).unwrap();
            ok &= su.active == sol.active && sdn.active == sol.active;
            for i in 0..2 {
                fd[i][j] = (fu[i] - fdn[i]) / (2.0 * eps);
            }
        }
        if !ok {
            continue; // at an active-set change the derivative is one-sided
        }
        for (i, fd_row) in fd.iter().enumerate() {
            for (j, fd_ij) in fd_row.iter().enumerate() {
                let analytic = (i == j) as u8 as f64 + sol.c[i][j];
                assert!((fd_ij - analytic).abs() < 1e-5 * (1.0 + analytic.abs()), "state {state:?} u {u:?}: d u_{i}/d a_{j} fd {fd_ij}, analytic {analytic}");
            }
            // The affine form reproduces the correction itself.
            let du = sol.c0[i] + sol.c[i][0] * u[0] + sol.c[i][1] * u[1];
            assert!((du - sol.z[i]).abs() < 1e-9 * (1.0 + du.abs()));
        }
        checked += 1;
    }
    assert!(checked > 50, "only {checked} points checked");
}

/// The unicycle rows' Lie derivative and GP-mean mapping against central
/// differences of `h(p(x))` along the field of the env's own step (its
/// "unknown" speed loss included, given to the row as the GP mean through
/// the transition's label); the std mapping is a lower bound of `e . D_p`
/// over the whole box `|D| <= sigma`, tight when `sigma_th = 0`.
#[test]
fn unicycle_rows_are_the_barrier_derivative_along_the_env_step() {
    use nlbac::task::unicycle::env::{dynamics_step, look_ahead, HAZARDS, LOOK_AHEAD};
    use nlbac::task::unicycle::rcbf::{UnicycleQpConfig, UnicycleRcbf};
    let cfg = UnicycleQpConfig::default();
    let model = UnicycleRcbf { qp: cfg };
    let dt = 0.02;
    let mut rng = seeded(4);
    for _ in 0..200 {
        let x = [rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0), rng.random_range(-9.0..9.0)];
        let u = [rng.random_range(-3.5..3.5), rng.random_range(-12.0..12.0)];
        let next = dynamics_step(&x, u);
        let field: Vec<f64> = (0..3).map(|i| (next[i] - x[i]) / dt).collect();
        let d = model.disturbance_label(&x, &u, &next, 0.0, dt).unwrap();
        assert!(d[2].abs() < 1e-9 && d[0].abs() <= 0.1 + 1e-9, "the env only slows the unicycle down: {d:?}");
        let rows = model.barrier_rows(&x, &prediction(&d, &[0.0; 3])).unwrap();
        assert_eq!(rows.len(), HAZARDS.len());
        for (row, o) in rows.iter().zip(&HAZARDS) {
            let h = |s: [f64; 3]| {
                let p = look_ahead(&s);
                0.5 * ((p[0] - o[0]).powi(2) + (p[1] - o[1]).powi(2) - cfg.radius * cfg.radius)
            };
            let e = 1e-6;
            let shifted = |sign: f64| [x[0] + sign * e * field[0], x[1] + sign * e * field[1], x[2] + sign * e * field[2]];
            let fd = (h(shifted(1.0)) - h(shifted(-1.0))) / (2.0 * e);
            let model_dh = row.h0 - cfg.gamma_b * h(x).powi(3) + row.hu[0] * u[0] + row.hu[1] * u[1];
            assert!((fd - model_dh).abs() < 1e-6 * (1.0 + fd.abs()), "x {x:?} u {u:?} hazard {o:?}: fd {fd}, row {model_dh}");
            assert_eq!((row.g[0], row.g[1], row.g[2]), (-row.hu[0], -row.hu[1], -cfg.slack_coef));
        }
        // The std: a lower bound over the box of D, exact without sigma_th.
        for sigma in [[0.2, 0.1, 0.0], [0.05, 0.2, 3.0]] {
            let rows = model.barrier_rows(&x, &prediction(&[0.0; 3], &sigma)).unwrap();
            let plain = model.barrier_rows(&x, &prediction(&[0.0; 3], &[0.0; 3])).unwrap();
            for ((row, base), o) in rows.iter().zip(&plain).zip(&HAZARDS) {
                let robust = row.h0 - base.h0;
                let p = look_ahead(&x);
                let ev = [p[0] - o[0], p[1] - o[1]];
                let (s, c) = x[2].sin_cos();
                let mut worst = f64::INFINITY;
                for corner in 0..8 {
                    let dd: Vec<f64> = (0..3).map(|i| if corner >> i & 1 == 1 { sigma[i] } else { -sigma[i] }).collect();
                    let dp = [dd[0] - LOOK_AHEAD * s * dd[2], dd[1] + LOOK_AHEAD * c * dd[2]];
                    worst = worst.min(ev[0] * dp[0] + ev[1] * dp[1]);
                }
                assert!(robust <= worst + 1e-9, "the robust term {robust} is no bound ({worst})");
                if sigma[2] == 0.0 {
                    assert!((robust - worst).abs() < 1e-9, "tight without sigma_th: {robust} vs {worst}");
                }
            }
        }
    }
}

/// The PVTOL jets against central differences along the field of the env's
/// own transition, with and without a constant velocity disturbance `D`
/// (whose first-order coefficients `dist_k` the jets carry), and the rows
/// as `sum_k a_k h^(k)` with `(s + gamma)^r`'s coefficients.
#[test]
fn pvtol_jets_are_the_derivatives_along_the_env_transition() {
    use nlbac::task::pvtol::env::transition;
    use nlbac::task::pvtol::rcbf::{jets, PvtolQpConfig, PvtolRcbf};
    let mut rng = seeded(8);
    for case in 0..200 {
        // Every other case with the optional thrust band (a tenth row).
        let cfg = PvtolQpConfig { thrust_band: (case % 2 == 1).then_some(2.0), ..PvtolQpConfig::default() };
        let model = PvtolRcbf { qp: cfg };
        let dt = 0.02;
        let s = [
            rng.random_range(-6.0..6.0),
            rng.random_range(-6.0..6.0),
            rng.random_range(-7.0..7.0),
            rng.random_range(-4.0..4.0),
            rng.random_range(-4.0..4.0),
            rng.random_range(-1.0..3.0),
            rng.random_range(-6.0..6.0),
        ];
        let u = [rng.random_range(-3.5..3.5), rng.random_range(-15.0..15.0)];
        let next = transition(&s, &u);
        let label = model.disturbance_label(&s, &u, &next, 0.0, dt).unwrap();
        assert!(label.iter().all(|d| d.abs() < 1e-9), "the nominal model is the env's: {label:?}");
        for dv in [[0.0, 0.0], [0.3, -0.2]] {
            let mut field: Vec<f64> = (0..6).map(|i| (next[i] - s[i]) / dt).collect();
            field[3] += dv[0];
            field[4] += dv[1];
            let e = 1e-6;
            let at = |sign: f64| {
                let mut t = s;
                for i in 0..6 {
                    t[i] += sign * e * field[i];
                }
                jets(&cfg, &t).unwrap()
            };
            let (up, dn, here) = (at(1.0), at(-1.0), jets(&cfg, &s).unwrap());
            assert_eq!(here.len(), 9 + case % 2);
            for (j, jet) in here.iter().enumerate() {
                // h^(k) of the disturbed system, to first order in D: lower_k + dist_k . D.
                let with_d = |jet: &nlbac::task::pvtol::rcbf::Jet, k: usize| {
                    let base = if k < jet.degree { jet.lower[k] } else { jet.top0 + jet.top_u[0] * u[0] + jet.top_u[1] * u[1] };
                    base + jet.dist[k][0] * dv[0] + jet.dist[k][1] * dv[1]
                };
                for k in 0..jet.degree {
                    let fd = (with_d(&up[j], k) - with_d(&dn[j], k)) / (2.0 * e);
                    let want = with_d(jet, k + 1);
                    assert!((fd - want).abs() < 1e-6 * (1.0 + want.abs()), "row {j} level {}: fd {fd}, jet {want} (s {s:?}, u {u:?}, D {dv:?})", k + 1);
                }
                // The row at u with GP mean D (std 0) is the HOCBF's left-hand side.
                let g = cfg.gamma;
                let a: Vec<f64> = match jet.degree {
                    3 => vec![g * g * g, 3.0 * g * g, 3.0 * g, 1.0],
                    2 => vec![g * g, 2.0 * g, 1.0],
                    _ => vec![g, 1.0],
                };
                let lhs: f64 = (0..=jet.degree).map(|k| a[k] * with_d(jet, k)).sum();
                let row = model.barrier_rows(&s, &prediction(&[0.0, 0.0, 0.0, dv[0], dv[1], 0.0], &[0.0; 6])).unwrap()[j];
                let row_lhs = row.h0 + row.hu[0] * u[0] + row.hu[1] * u[1];
                assert!((lhs - row_lhs).abs() < 1e-9 * (1.0 + lhs.abs()), "row {j}: {row_lhs} vs {lhs}");
            }
        }
    }
}

/// `|vx| <= 105` m/s keeps the pilot within 0.9 m under the env's own pilot
/// law (the PVTOL model's replacement of the pilot constraint), and a speed
/// somewhat above it breaks the env's 1 m limit.
#[test]
fn pvtol_speed_bound_keeps_the_pilot_within_its_margin() {
    use nlbac::task::pvtol::env::{operator_follow, DT, OPERATOR_DIST};
    use nlbac::task::pvtol::rcbf::PvtolQpConfig;
    let v = PvtolQpConfig::default().max_vx;
    let run = |vx: f64| {
        let (mut x, mut x_op, mut worst) = (0.0f64, 0.0f64, 0.0f64);
        for _ in 0..500 {
            x += DT * vx;
            x_op = operator_follow(x_op, x);
            worst = worst.max((x - x_op).abs());
        }
        worst
    };
    assert!(run(v) <= 0.9 + 1e-9 && run(-v) <= 0.9 + 1e-9 && run(v) > 0.89, "{} {}", run(v), run(-v));
    assert!(run(1.15 * v) >= OPERATOR_DIST);
}

/// The GP state and the labels wrap the heading: a wrapped heading crossing
/// pi gives the same label as the unwrapped one, not a 2 pi / dt jump.
#[test]
fn planar_labels_wrap_the_heading() {
    use nlbac::task::pvtol::rcbf::{PvtolQpConfig, PvtolRcbf};
    use nlbac::task::unicycle::rcbf::{UnicycleQpConfig, UnicycleRcbf};
    use std::f64::consts::PI;
    let uni = UnicycleRcbf { qp: UnicycleQpConfig::default() };
    let (x, u) = ([0.5, -1.0, PI - 0.01], [1.0, 2.0]);
    let next = nlbac::task::unicycle::env::dynamics_step(&x, u);
    let wrapped_next = [next[0], next[1], next[2] - 2.0 * PI];
    let a = uni.disturbance_label(&x, &u, &next, 0.0, 0.02).unwrap();
    let b = uni.disturbance_label(&x, &u, &wrapped_next, 0.0, 0.02).unwrap();
    assert!((a[2] - b[2]).abs() < 1e-9 && a[2].abs() < 1e-9, "{a:?} vs {b:?}");
    assert_eq!(uni.gp_state(&[1.0, 2.0, 3.0 * PI]).unwrap(), vec![1.0, 2.0, 3.0 * PI - 2.0 * PI]);
    let pv = PvtolRcbf { qp: PvtolQpConfig::default() };
    let s = [0.0, 0.0, -PI + 0.01, 1.0, 0.0, 1.0, 0.0];
    let u = [0.0, -2.0];
    let mut n = nlbac::task::pvtol::env::transition(&s, &u);
    n[2] += 2.0 * PI;
    let d = pv.disturbance_label(&s, &u, &n, 0.0, 0.02).unwrap();
    assert!(d.iter().all(|v| v.abs() < 1e-9), "{d:?}");
    assert_eq!(pv.gp_state(&s).unwrap().len(), 6);
}

/// Bad input is a one-line error, never a panic.
#[test]
fn qp_and_model_shape_errors() {
    use nlbac::task::unicycle::rcbf::{UnicycleQpConfig, UnicycleRcbf};
    let one_line = |e: nlbac::NlbacError| {
        let t = e.to_string();
        assert!(!t.contains('\n'), "{t}");
        t
    };
    one_line(QpRow::new(&[1.0; 4], -1.0, 0.0, &[1.0; 4]).unwrap_err());
    one_line(QpRow::new(&[1.0, 2.0], -1.0, 0.0, &[1.0]).unwrap_err());
    one_line(box_rows(&[-1.0], &[1.0, 2.0]).unwrap_err());
    let rows = box_rows(&[-1.0], &[1.0]).unwrap();
    one_line(solve(&[1.0], &rows, &[]).unwrap_err());
    one_line(solve(&[1.0, 1.0], &rows, &[0.0, 0.0]).unwrap_err());
    one_line(solve(&[1.0, -1.0], &rows, &[0.0]).unwrap_err());
    // Contradictory rows without a slack (du <= -2 and du >= 2): no KKT point.
    let infeasible = [QpRow::new(&[1.0], 0.0, -2.0, &[0.0]).unwrap(), QpRow::new(&[-1.0], 0.0, -2.0, &[0.0]).unwrap()];
    assert!(one_line(solve(&[1.0, 1.0], &infeasible, &[0.0]).unwrap_err()).contains("no KKT point"));
    let model = UnicycleRcbf { qp: UnicycleQpConfig::default() };
    let gp = prediction(&[0.0; 3], &[0.2; 3]);
    one_line(filter(&model, &[0.0; 3], &gp, &[0.0], &[-1.0], &[1.0]).unwrap_err());
    one_line(filter(&model, &[0.0; 4], &gp, &[0.0; 2], &[-1.0; 2], &[1.0; 2]).unwrap_err());
    one_line(model.barrier_rows(&[0.0; 3], &prediction(&[0.0; 2], &[0.0; 2])).unwrap_err());
    one_line(model.disturbance_label(&[0.0; 3], &[0.0], &[0.0; 3], 0.0, 0.02).unwrap_err());
    for (task, text, needle) in [("unicycle", r#"{"gamma_b": 0}"#, "gamma_b"), ("pvtol", r#"{"max_vx": -1}"#, "max_vx"), ("pvtol", r#"{"gama": 1}"#, "gama")] {
        let params: serde_json::Value = serde_json::from_str(text).unwrap();
        let err = nlbac::task::lookup(task).unwrap().robust_cbf(&params).err().unwrap();
        assert!(one_line(err).contains(needle));
    }
}

/// Hildreth's dual coordinate ascent for `min z P z / 2 s.t. G z <= h`
/// (diagonal `P` = `w`), an independent solver for any size: `lambda_i <-
/// max(0, lambda_i - (G_i z(lambda) - h_i) / M_ii)` with `z(lambda) = -P^-1
/// G^T lambda`.
fn hildreth(w: &[f64], g: &[Vec<f64>], h: &[f64], sweeps: usize) -> Vec<f64> {
    let v = w.len();
    let mut lambda = vec![0.0; g.len()];
    let mut z = vec![0.0; v];
    for _ in 0..sweeps {
        for i in 0..g.len() {
            let m: f64 = (0..v).map(|j| g[i][j] * g[i][j] / w[j]).sum();
            let gz: f64 = (0..v).map(|j| g[i][j] * z[j]).sum();
            let new = (lambda[i] + (gz - h[i]) / m).max(0.0);
            let delta = new - lambda[i];
            lambda[i] = new;
            for j in 0..v {
                z[j] -= delta * g[i][j] / w[j];
            }
        }
    }
    z
}

/// Three actions (4 x 4 active sets): the QP against Hildreth's method on
/// random instances with a few barrier rows and the box rows.
#[test]
fn three_dimensional_qp_matches_dual_coordinate_ascent() {
    let mut rng = seeded(29);
    let (lo, hi) = ([-2.0, -3.0, -1.0], [2.0, 3.0, 1.0]);
    let mut largest = 0;
    for k in 0..150 {
        let w = [rng.random_range(0.2..2.0), rng.random_range(0.2..2.0), rng.random_range(0.2..2.0), rng.random_range(5.0..50.0)];
        let mut rows: Vec<QpRow> = (0..rng.random_range(1..4))
            .map(|_| {
                let lg = [rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0)];
                QpRow::barrier(rng.random_range(-8.0..4.0), &lg, rng.random_range(0.5..2.0)).unwrap()
            })
            .collect();
        rows.extend(box_rows(&lo, &hi).unwrap());
        let u = [rng.random_range(-2.5..2.5), rng.random_range(-3.5..3.5), rng.random_range(-1.5..1.5)];
        let sol = solve(&w, &rows, &u).unwrap();
        let g: Vec<Vec<f64>> = rows.iter().map(|r| r.g.to_vec()).collect();
        let h: Vec<f64> = rows.iter().map(|r| r.h0 + r.hu[0] * u[0] + r.hu[1] * u[1] + r.hu[2] * u[2]).collect();
        let z = hildreth(&w, &g, &h, 20000);
        for i in 0..4 {
            assert!((sol.z[i] - z[i]).abs() <= 1e-6 * (1.0 + z[i].abs()), "instance {k}: active {:b} z {:?}, dual ascent {z:?}", sol.active, sol.z);
        }
        largest = largest.max(sol.active.count_ones());
    }
    assert_eq!(largest, 4, "a square 4 x 4 active set occurred");
}

/// A falling PVTOL (level, `F = -3.4`, `vy = -41`, below the altitude
/// bound; no thrust band) under full negative thrust rate: the optimum pairs the altitude
/// row with the thrust actuator row, nearly opposite normals in the `P^-1`
/// metric with the slack weight 1e5. Through the Gram matrix it lost its
/// digits and failed its own feasibility check ("no KKT point"); the
/// solution is full thrust up and the rest through the slack.
#[test]
fn ill_conditioned_pair_of_a_falling_pvtol_solves() {
    use nlbac::task::pvtol::rcbf::{PvtolQpConfig, PvtolRcbf, PRIOR_STD};
    let model = PvtolRcbf { qp: PvtolQpConfig { thrust_band: None, ..PvtolQpConfig::default() } };
    let state = [-4.5, -104.90998161301172, 0.0, 0.0, -41.0940389279713, -3.4349225137330097, -4.5];
    let (u, sol) = filter(&model, &state, &prediction(&[0.0; 6], &PRIOR_STD), &[-3.5, 0.0], &[-3.5, -15.0], &[3.5, 15.0]).unwrap();
    assert_eq!(sol.active.count_ones(), 2, "active {:b}", sol.active);
    assert!((u[0] - 3.5).abs() < 1e-9 && u[1].abs() < 1e-9, "{u:?}");
    // The altitude row y >= -90 holds with the slack: (du_F + eps) = its deficit.
    let rows = model.barrier_rows(&state, &prediction(&[0.0; 6], &PRIOR_STD)).unwrap();
    let deficit = -(rows[6].h0 + rows[6].hu[0] * -3.5);
    assert!((sol.z[0] + sol.slack() - deficit).abs() < 1e-6 * deficit, "du {} eps {} deficit {deficit}", sol.z[0], sol.slack());
}

/// The batch form of the filter (SAC-RCBF's `diff`-mode actor loss) on the
/// Unicycle's two actions: its values are the filtered actions, and its
/// gradient in the nominal actions is `I + C` of each row's QP (0 on a
/// clamped entry), by Candle's backward pass.
#[test]
fn differentiable_filter_is_the_filter_with_its_jacobian() {
    use candle_core::{Device, Tensor, Var};
    use nlbac::rcbf::differentiable_filter;
    use nlbac::task::unicycle::rcbf::{UnicycleQpConfig, UnicycleRcbf, PRIOR_STD};
    let model = UnicycleRcbf { qp: UnicycleQpConfig::default() };
    let gp = prediction(&[0.0; 3], &PRIOR_STD);
    let (lo, hi) = ([-3.5, -12.0], [3.5, 12.0]);
    let mut rng = seeded(33);
    let b = 300;
    let states: Vec<[f64; 3]> = (0..b).map(|_| [rng.random_range(-2.5..2.5), rng.random_range(-2.5..2.5), rng.random_range(-4.0..4.0)]).collect();
    let actions: Vec<f32> = (0..b).flat_map(|_| [rng.random_range(-3.5f32..3.5), rng.random_range(-12.0f32..12.0)]).collect();
    let mut filtered = Vec::new();
    let mut solutions = Vec::new();
    for (s, a) in states.iter().zip(actions.chunks(2)) {
        let (u, sol) = filter(&model, s, &gp, &[a[0] as f64, a[1] as f64], &lo, &hi).unwrap();
        filtered.push(u);
        solutions.push(sol);
    }
    assert!(solutions.iter().filter(|s| s.active != 0).count() > 30, "the QP acts on some rows");
    let var = Var::from_tensor(&Tensor::from_vec(actions.clone(), (b, 2), &Device::Cpu).unwrap()).unwrap();
    let out = differentiable_filter(var.as_tensor(), &solutions, &lo, &hi).unwrap();
    let values = out.to_vec2::<f32>().unwrap();
    for (k, (v, u)) in values.iter().zip(&filtered).enumerate() {
        for i in 0..2 {
            assert!((v[i] as f64 - u[i]).abs() < 1e-4 * (1.0 + u[i].abs()), "row {k} entry {i}: {} vs {}", v[i], u[i]);
        }
    }
    for i in 0..2 {
        let grads = out.narrow(1, i, 1).unwrap().sum_all().unwrap().backward().unwrap();
        let g = grads.get(var.as_tensor()).unwrap().to_vec2::<f32>().unwrap();
        for (k, sol) in solutions.iter().enumerate() {
            let clamped = values[k][i] as f64 <= lo[i] || values[k][i] as f64 >= hi[i];
            for (j, &gkj) in g[k].iter().enumerate() {
                let want = if clamped { 0.0 } else { (i == j) as u8 as f64 + sol.c[i][j] };
                assert!((gkj as f64 - want).abs() < 1e-5 * (1.0 + want.abs()), "row {k}: d u_{i} / d a_{j} = {gkj} vs {want}");
            }
        }
    }
    let err = differentiable_filter(var.as_tensor(), &solutions[1..], &lo, &hi).unwrap_err().to_string();
    assert!(!err.contains('\n'), "{err}");
}
