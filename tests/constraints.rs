//! Tests of `nlbac::constraint`: the hinge/expectation convention, high-order
//! CBFs of relative degree 1-3 against hand expansions, CLFs on a hand-set
//! linear Lyapunov net, gradient routing, and error messages.

use std::collections::BTreeMap;

use candle_core::{Device, Tensor, Var};
use nlbac::constraint::{linear_barrier, Barrier, Clf, Constraint, ConstraintBatch, ConstraintKind, HighOrderCbf};
use nlbac::nn::{Init, Mlp, Parameterized};
use nlbac::rng::seeded;

const DEV: Device = Device::Cpu;

fn t2(rows: &[&[f32]]) -> Tensor {
    let n = rows[0].len();
    let v: Vec<f32> = rows.iter().flat_map(|r| r.iter().copied()).collect();
    Tensor::from_vec(v, (rows.len(), n), &DEV).unwrap()
}

fn col(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

fn scalar(t: &Tensor) -> f64 {
    t.to_dtype(candle_core::DType::F64).unwrap().to_scalar::<f64>().unwrap()
}

fn batch(states: Vec<Tensor>) -> ConstraintBatch<'static> {
    ConstraintBatch { states, actions: vec![], lyapunov_input: None, lyapunov: None, obs: None, state_map: None }
}

fn close(got: &[f32], want: &[f64], tol: f64, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!((*g as f64 - w).abs() <= tol * (1.0 + w.abs()), "{what}[{i}]: got {g}, want {w}");
    }
}

/// h(x) = x[:,0] - x[:,1] - margin, by hand.
fn h(rows: &[[f64; 2]], margin: f64) -> Vec<f64> {
    rows.iter().map(|r| r[0] - r[1] - margin).collect()
}

fn to_t(rows: &[[f64; 2]]) -> Tensor {
    let v: Vec<f32> = rows.iter().flat_map(|r| [r[0] as f32, r[1] as f32]).collect();
    Tensor::from_vec(v, (rows.len(), 2), &DEV).unwrap()
}

// Values exactly representable in f32.
const X0: [[f64; 2]; 4] = [[5.0, 1.0], [3.0, 2.5], [2.0, 1.0], [4.0, 0.5]];
const X1: [[f64; 2]; 4] = [[4.5, 1.0], [2.5, 2.75], [2.25, 0.5], [1.0, 0.75]];
const X2: [[f64; 2]; 4] = [[4.0, 1.5], [2.0, 3.0], [2.5, 0.25], [0.5, 2.0]];
const X3: [[f64; 2]; 4] = [[3.5, 1.25], [1.0, 3.5], [3.0, 0.0], [0.25, 3.0]];

// ---------------------------------------------------------------------------
// linear_barrier / hinge / expectation
// ---------------------------------------------------------------------------

#[test]
fn linear_barrier_values() {
    let bar = linear_barrier(2, 0, 0.5);
    let x = t2(&[&[1.0, 9.0, 4.0], &[3.0, -1.0, 2.0]]);
    let hv = col(&bar(&x).unwrap());
    assert_eq!(bar(&x).unwrap().dims(), &[2, 1]);
    assert_eq!(hv, vec![2.5, -1.5]);
}

/// `g` = column 0 of predicted state 1.
struct ColumnConstraint;

impl Constraint for ColumnConstraint {
    fn name(&self) -> &str {
        "column"
    }
    fn kind(&self) -> ConstraintKind {
        ConstraintKind::Safety
    }
    fn horizon(&self) -> usize {
        1
    }
    fn violation(&self, batch: &ConstraintBatch) -> nlbac::Result<Tensor> {
        Ok(batch.state(1)?.narrow(1, 0, 1)?)
    }
}

#[test]
fn hinge_and_expectation_by_hand_with_gradient() {
    let x1 = Var::from_tensor(&t2(&[&[-1.0], &[0.0], &[2.0], &[3.0]])).unwrap();
    let b = batch(vec![Tensor::zeros((4, 1), candle_core::DType::F32, &DEV).unwrap(), x1.as_tensor().clone()]);
    assert_eq!(b.batch_size().unwrap(), 4);
    let c = ColumnConstraint;
    assert_eq!(col(&c.violation(&b).unwrap()), vec![-1.0, 0.0, 2.0, 3.0]);
    assert_eq!(col(&c.hinge(&b).unwrap()), vec![0.0, 0.0, 2.0, 3.0]);
    let e = c.expectation(&b).unwrap();
    assert_eq!(e.rank(), 0);
    assert_eq!(scalar(&e), 1.25);
    let grads = e.backward().unwrap();
    let g = col(grads.get(x1.as_tensor()).unwrap());
    assert_eq!(g, vec![0.0, 0.0, 0.25, 0.25]);

    // All satisfied: expectation exactly 0, gradient exactly 0.
    let x1 = Var::from_tensor(&t2(&[&[-1.0], &[-0.0], &[-2.0]])).unwrap();
    let b = batch(vec![Tensor::zeros((3, 1), candle_core::DType::F32, &DEV).unwrap(), x1.as_tensor().clone()]);
    let e = c.expectation(&b).unwrap();
    assert_eq!(scalar(&e), 0.0);
    let g = col(e.backward().unwrap().get(x1.as_tensor()).unwrap());
    assert_eq!(g, vec![0.0, 0.0, 0.0]);
}

#[test]
fn batch_state_and_size_errors() {
    let b = batch(vec![]);
    assert!(b.batch_size().is_err());
    let b = batch(vec![Tensor::zeros((2, 3), candle_core::DType::F32, &DEV).unwrap()]);
    assert_eq!(b.batch_size().unwrap(), 2);
    assert!(b.state(0).is_ok());
    let msg = b.state(1).unwrap_err().to_string();
    assert!(msg.contains("predicted step 1") && msg.contains("0 predicted steps"), "{msg}");
}

// ---------------------------------------------------------------------------
// HighOrderCbf
// ---------------------------------------------------------------------------

#[test]
fn cbf_relative_degree_1_by_hand() {
    let (gamma, margin) = (0.25, 0.5);
    let cbf = HighOrderCbf::new("c1", 1, gamma, linear_barrier(0, 1, margin));
    assert_eq!(cbf.relative_degree(), 1);
    assert_eq!(cbf.horizon(), 1);
    assert_eq!(cbf.kind(), ConstraintKind::Safety);
    assert_eq!(cbf.name(), "c1");
    let b = batch(vec![to_t(&X0), to_t(&X1)]);
    let (h0, h1) = (h(&X0, margin), h(&X1, margin));
    let want: Vec<f64> = (0..4).map(|i| -(h1[i] - h0[i] + gamma * h0[i])).collect();
    let g = cbf.violation(&b).unwrap();
    assert_eq!(g.dims(), &[4, 1]);
    close(&col(&g), &want, 1e-6, "r=1 g");
    close(&col(&cbf.psi(&b).unwrap()), &want.iter().map(|v| -v).collect::<Vec<_>>(), 1e-6, "r=1 psi");
    // Mixed satisfied/violated rows, so the hinge test below is meaningful.
    assert!(want.iter().any(|&v| v > 0.0) && want.iter().any(|&v| v < 0.0), "{want:?}");
    let hinge: Vec<f64> = want.iter().map(|v| v.max(0.0)).collect();
    close(&col(&cbf.hinge(&b).unwrap()), &hinge, 1e-6, "r=1 hinge");
    let e = scalar(&cbf.expectation(&b).unwrap());
    assert!((e - hinge.iter().sum::<f64>() / 4.0).abs() < 1e-6);
}

#[test]
fn cbf_relative_degree_2_matches_nlbac_formula() {
    let (gm, margin) = (0.1, 0.75);
    let cbf = HighOrderCbf::new("c2", 2, gm, linear_barrier(0, 1, margin));
    assert_eq!(cbf.horizon(), 2);
    let b = batch(vec![to_t(&X0), to_t(&X1), to_t(&X2)]);
    let (h0, h1, h2) = (h(&X0, margin), h(&X1, margin), h(&X2, margin));
    let want: Vec<f64> = (0..4)
        .map(|i| {
            let psi1_k = h1[i] - h0[i] + gm * h0[i];
            let psi1_k1 = h2[i] - h1[i] + gm * h1[i];
            -(psi1_k1 - psi1_k + gm * psi1_k)
        })
        .collect();
    close(&col(&cbf.violation(&b).unwrap()), &want, 1e-6, "r=2 g");
    // Closed form: -(h2 - (2 - 2 gamma) h1 + (1 - gamma)^2 h0).
    let closed: Vec<f64> = (0..4).map(|i| -(h2[i] - 2.0 * (1.0 - gm) * h1[i] + (1.0 - gm).powi(2) * h0[i])).collect();
    close(&col(&cbf.violation(&b).unwrap()), &closed, 1e-6, "r=2 closed form");

    // Extra predicted states beyond the horizon are ignored.
    let b3 = batch(vec![to_t(&X0), to_t(&X1), to_t(&X2), to_t(&X3)]);
    assert_eq!(col(&cbf.violation(&b3).unwrap()), col(&cbf.violation(&b).unwrap()));
}

#[test]
fn cbf_relative_degree_3_matches_hand_expansion() {
    let gains = vec![0.1, 0.2, 0.3];
    let margin = 0.25;
    let cbf = HighOrderCbf::with_gains("c3", gains.clone(), linear_barrier(0, 1, margin));
    assert_eq!(cbf.relative_degree(), 3);
    assert_eq!(cbf.horizon(), 3);
    let b = batch(vec![to_t(&X0), to_t(&X1), to_t(&X2), to_t(&X3)]);
    let hs = [h(&X0, margin), h(&X1, margin), h(&X2, margin), h(&X3, margin)];
    // psi_r(0) = prod_i (E - a_i) h, a_i = 1 - gamma_i:
    // h3 - s1 h2 + s2 h1 - s3 h0 with the elementary symmetric sums of a.
    let a: Vec<f64> = gains.iter().map(|g| 1.0 - g).collect();
    let s1 = a[0] + a[1] + a[2];
    let s2 = a[0] * a[1] + a[0] * a[2] + a[1] * a[2];
    let s3 = a[0] * a[1] * a[2];
    let want: Vec<f64> = (0..4).map(|i| -(hs[3][i] - s1 * hs[2][i] + s2 * hs[1][i] - s3 * hs[0][i])).collect();
    close(&col(&cbf.violation(&b).unwrap()), &want, 1e-5, "r=3 closed form");
    // And the literal recursion.
    let rec: Vec<f64> = (0..4)
        .map(|i| {
            let p1: Vec<f64> = (0..3).map(|j| hs[j + 1][i] - hs[j][i] + gains[0] * hs[j][i]).collect();
            let p2: Vec<f64> = (0..2).map(|j| p1[j + 1] - p1[j] + gains[1] * p1[j]).collect();
            -(p2[1] - p2[0] + gains[2] * p2[0])
        })
        .collect();
    close(&col(&cbf.violation(&b).unwrap()), &rec, 1e-5, "r=3 recursion");
}

#[test]
fn cbf_gradient_wrt_predicted_state_and_none_through_measured_state() {
    let (gamma, margin) = (0.25, 0.5);
    let cbf = HighOrderCbf::new("c1", 1, gamma, linear_barrier(0, 1, margin));
    let x0 = Var::from_tensor(&to_t(&X0)).unwrap();
    let x1 = Var::from_tensor(&to_t(&X1)).unwrap();
    let b = batch(vec![x0.as_tensor().clone(), x1.as_tensor().clone()]);
    let (h0, h1) = (h(&X0, margin), h(&X1, margin));
    let g: Vec<f64> = (0..4).map(|i| -(h1[i] - h0[i] + gamma * h0[i])).collect();
    let grads = cbf.expectation(&b).unwrap().backward().unwrap();
    let dx1 = col(grads.get(x1.as_tensor()).expect("no gradient to states[1]"));
    let mut want = vec![0.0; 8];
    for i in 0..4 {
        if g[i] > 0.0 {
            want[2 * i] = -0.25;
            want[2 * i + 1] = 0.25;
        }
    }
    close(&dx1, &want, 0.0, "d f / d x1");
    assert!(dx1.iter().any(|&v| v != 0.0) && dx1.contains(&0.0));
    if let Some(dx0) = grads.get(x0.as_tensor()) {
        assert!(col(dx0).iter().all(|&v| v == 0.0), "h(x0) carries gradient: {:?}", col(dx0));
    }

    // r = 2: gradient wrt x2 on violated rows is -1/B (col 0), +1/B (col 1);
    // wrt x1 it is +(2 - 2 gamma)/B (col 0).
    let cbf2 = HighOrderCbf::new("c2", 2, gamma, linear_barrier(0, 1, margin));
    let x1 = Var::from_tensor(&to_t(&X1)).unwrap();
    let x2 = Var::from_tensor(&to_t(&X2)).unwrap();
    let x0 = Var::from_tensor(&to_t(&X0)).unwrap();
    let b = batch(vec![x0.as_tensor().clone(), x1.as_tensor().clone(), x2.as_tensor().clone()]);
    let gv = col(&cbf2.violation(&b).unwrap());
    let grads = cbf2.expectation(&b).unwrap().backward().unwrap();
    let dx1 = col(grads.get(x1.as_tensor()).unwrap());
    let dx2 = col(grads.get(x2.as_tensor()).unwrap());
    for i in 0..4 {
        let on = if gv[i] > 0.0 { 1.0 } else { 0.0 };
        assert!((dx2[2 * i] as f64 - on * -0.25).abs() < 1e-7, "dx2 row {i}");
        assert!((dx2[2 * i + 1] as f64 - on * 0.25).abs() < 1e-7, "dx2 row {i}");
        assert!((dx1[2 * i] as f64 - on * 2.0 * (1.0 - gamma) / 4.0).abs() < 1e-6, "dx1 row {i}");
        assert!((dx1[2 * i + 1] as f64 + on * 2.0 * (1.0 - gamma) / 4.0).abs() < 1e-6, "dx1 row {i}");
    }
    assert!(gv.iter().any(|&v| v > 0.0));
    if let Some(dx0) = grads.get(x0.as_tensor()) {
        assert!(col(dx0).iter().all(|&v| v == 0.0));
    }
}

#[test]
fn cbf_with_custom_barrier_closure() {
    // h(x) = 1 - x0^2 (nonlinear); r = 1.
    let bar: Barrier = std::sync::Arc::new(|x: &Tensor| Ok(x.narrow(1, 0, 1)?.sqr()?.affine(-1.0, 1.0)?));
    let cbf = HighOrderCbf::new("circle", 1, 0.5, bar);
    let x0 = t2(&[&[0.5], &[0.0]]);
    let x1 = Var::from_tensor(&t2(&[&[0.9], &[0.25]])).unwrap();
    let b = batch(vec![x0, x1.as_tensor().clone()]);
    // g = -(h1 - 0.5 h0): row0 h0 = .75, h1 = .19 -> g = 0.185; row1 h0 = 1, h1 = .9375 -> -0.4375
    close(&col(&cbf.violation(&b).unwrap()), &[0.185, -0.4375], 1e-6, "g");
    let grads = cbf.expectation(&b).unwrap().backward().unwrap();
    // d/dx1 of g row0 = 2 x1 = 1.8, /B = 0.9
    close(&col(grads.get(x1.as_tensor()).unwrap()), &[0.9, 0.0], 1e-6, "grad");
}

#[test]
fn cbf_needs_enough_predicted_steps() {
    let cbf = HighOrderCbf::new("cbf_3_4", 2, 0.1, linear_barrier(0, 1, 0.0));
    let b = batch(vec![to_t(&X0), to_t(&X1)]);
    let msg = match cbf.violation(&b) {
        Ok(_) => panic!("r=2 CBF accepted a batch with one predicted step"),
        Err(e) => e.to_string(),
    };
    assert!(msg.contains("step 2"), "error does not mention the missing step: {msg}");
    assert!(cbf.expectation(&b).is_err());
    let zero = HighOrderCbf::with_gains("z", vec![], linear_barrier(0, 1, 0.0));
    assert!(zero.violation(&b).is_err());
}

// ---------------------------------------------------------------------------
// Clf
// ---------------------------------------------------------------------------

/// L(z) = w . z + b as a one-layer Mlp named `l1`.
fn linear_lyapunov(w: &[f32], b: f32) -> Mlp {
    let m = Mlp::new(&["l1"], &[w.len(), 1], Init::TorchDefault, &mut seeded(0)).unwrap();
    let mut src = BTreeMap::new();
    src.insert("l1.weight".to_string(), Tensor::from_vec(w.to_vec(), (1, w.len()), &DEV).unwrap());
    src.insert("l1.bias".to_string(), Tensor::new(&[b], &DEV).unwrap());
    m.import("lyapunov", &src).unwrap();
    m
}

fn lin(w: &[f64], b: f64, z: &[f64]) -> f64 {
    w.iter().zip(z).map(|(a, c)| a * c).sum::<f64>() + b
}

#[test]
fn clf_with_stored_lyapunov_input() {
    let (w, bias, beta) = ([0.5f32, -1.0], 0.25f32, 0.1);
    let lyap = linear_lyapunov(&w, bias);
    let clf = Clf::new("clf", vec![1, 2], beta);
    assert_eq!(clf.kind(), ConstraintKind::Stability);
    assert_eq!(clf.horizon(), 1);
    assert_eq!(clf.name(), "clf");
    // states: 3 columns; the CLF reads columns 1, 2.
    let x0 = t2(&[&[9.0, 9.0, 9.0], &[9.0, 9.0, 9.0]]); // must NOT be used
    let x1 = Var::from_tensor(&t2(&[&[7.0, 1.0, 2.0], &[7.0, -3.0, 0.5]])).unwrap();
    let z = Var::from_tensor(&t2(&[&[2.0, 1.0], &[-1.0, 4.0]])).unwrap();
    let b = ConstraintBatch {
        states: vec![x0, x1.as_tensor().clone()],
        actions: vec![],
        lyapunov_input: Some(z.as_tensor().clone()),
        lyapunov: Some(&lyap),
        obs: None,
        state_map: None,
    };
    let wd = [0.5, -1.0];
    let zs = [[2.0, 1.0], [-1.0, 4.0]];
    let z1s = [[1.0, 2.0], [-3.0, 0.5]];
    let want: Vec<f64> = (0..2)
        .map(|i| {
            let l0 = lin(&wd, 0.25, &zs[i]);
            lin(&wd, 0.25, &z1s[i]) - l0 + beta * l0
        })
        .collect();
    let g = clf.violation(&b).unwrap();
    assert_eq!(g.dims(), &[2, 1]);
    close(&col(&g), &want, 1e-6, "clf g");

    // Gradient: to states[1] (w on the selected columns, 0 on column 0),
    // none through L(z): z gets no gradient, and none reaches L's parameters.
    let grads = g.sum_all().unwrap().backward().unwrap();
    let dx1 = col(grads.get(x1.as_tensor()).expect("no gradient to states[1]"));
    assert_eq!(dx1, vec![0.0, 0.5, -1.0, 0.0, 0.5, -1.0]);
    if let Some(dz) = grads.get(z.as_tensor()) {
        assert!(col(dz).iter().all(|&v| v == 0.0), "gradient through L(z): {:?}", col(dz));
    }
    // The Lyapunov net's parameters are constants inside the CLF (it is
    // trained by its own TD loss): no gradient reaches them.
    for (name, var) in lyap.named_vars() {
        if let Some(g) = grads.get(var.as_tensor()) {
            assert!(col(g).iter().all(|&v| v == 0.0), "gradient reached Lyapunov parameter {name}");
        }
    }
}

#[test]
fn clf_selects_from_measured_state_when_no_input_stored() {
    let (w, bias, beta) = ([2.0f32, 1.0, -0.5], -1.0f32, 0.2);
    let lyap = linear_lyapunov(&w, bias);
    let wd = [2.0, 1.0, -0.5];
    let x0 = t2(&[&[1.0, 2.0, 3.0, 4.0], &[-1.0, 0.5, 0.0, 2.0]]);
    let x1 = t2(&[&[0.5, 1.0, 1.5, 2.0], &[0.0, 0.0, 1.0, -1.0]]);
    let x0r = [[1.0, 2.0, 3.0, 4.0], [-1.0, 0.5, 0.0, 2.0]];
    let x1r = [[0.5, 1.0, 1.5, 2.0], [0.0, 0.0, 1.0, -1.0]];
    for idx in [vec![1usize, 2, 3], vec![3, 0, 2]] {
        let clf = Clf::new("clf", idx.clone(), beta);
        let b =
            ConstraintBatch { states: vec![x0.clone(), x1.clone()], actions: vec![], lyapunov_input: None, lyapunov: Some(&lyap), obs: None, state_map: None };
        let want: Vec<f64> = (0..2)
            .map(|r| {
                let z: Vec<f64> = idx.iter().map(|&i| x0r[r][i]).collect();
                let z1: Vec<f64> = idx.iter().map(|&i| x1r[r][i]).collect();
                let l0 = lin(&wd, -1.0, &z);
                lin(&wd, -1.0, &z1) - l0 + beta * l0
            })
            .collect();
        close(&col(&clf.violation(&b).unwrap()), &want, 1e-6, &format!("clf g idx {idx:?}"));
        let hinge: Vec<f64> = want.iter().map(|v| v.max(0.0)).collect();
        let e = scalar(&clf.expectation(&b).unwrap());
        assert!((e - hinge.iter().sum::<f64>() / 2.0).abs() < 1e-6);
    }
}

#[test]
fn clf_gradient_through_index_select() {
    let lyap = linear_lyapunov(&[2.0, 1.0], 0.0);
    let clf = Clf::new("clf", vec![2, 0], 0.5);
    let x0 = t2(&[&[1.0, 1.0, 1.0]]);
    let x1 = Var::from_tensor(&t2(&[&[3.0, 4.0, 5.0]])).unwrap();
    let b =
        ConstraintBatch { states: vec![x0, x1.as_tensor().clone()], actions: vec![], lyapunov_input: None, lyapunov: Some(&lyap), obs: None, state_map: None };
    // z1 = [x1[2], x1[0]] -> L = 2*5 + 3 = 13; z = [1,1] -> L = 3; g = 13 - 3 + 1.5 = 11.5
    let g = clf.violation(&b).unwrap();
    close(&col(&g), &[11.5], 1e-6, "g");
    let grads = clf.expectation(&b).unwrap().backward().unwrap();
    assert_eq!(col(grads.get(x1.as_tensor()).unwrap()), vec![1.0, 0.0, 2.0]);
}

#[test]
fn clf_errors() {
    let clf = Clf::new("my_clf", vec![0, 1], 0.1);
    let b = batch(vec![t2(&[&[1.0, 2.0]]), t2(&[&[1.0, 2.0]])]);
    let msg = clf.violation(&b).unwrap_err().to_string();
    assert!(msg.contains("my_clf") && msg.to_lowercase().contains("lyapunov"), "{msg}");
    // Lyapunov net present but no predicted step.
    let lyap = linear_lyapunov(&[1.0, 1.0], 0.0);
    let b = ConstraintBatch { states: vec![t2(&[&[1.0, 2.0]])], actions: vec![], lyapunov_input: None, lyapunov: Some(&lyap), obs: None, state_map: None };
    let msg = clf.violation(&b).unwrap_err().to_string();
    assert!(msg.contains("step 1"), "{msg}");
    // No indices.
    let empty = Clf::new("e", vec![], 0.1);
    let b = ConstraintBatch {
        states: vec![t2(&[&[1.0, 2.0]]), t2(&[&[1.0, 2.0]])],
        actions: vec![],
        lyapunov_input: None,
        lyapunov: Some(&lyap),
        obs: None,
        state_map: None,
    };
    assert!(empty.violation(&b).is_err());
}

// ---------------------------------------------------------------------------
// the car-following task's constraints
// ---------------------------------------------------------------------------

#[test]
fn car_following_constraint_set() {
    let (delta, gamma, beta) = (9.0, 0.1, 0.1);
    let params = nlbac::task::car_following::CarFollowingParams { cbf_margin: delta, gamma_b: gamma, clf_beta: beta, ..Default::default() };
    let cs = params.constraints();
    let names: Vec<&str> = cs.iter().map(|c| c.name()).collect();
    assert_eq!(names, ["cbf_3_4", "cbf_4_5", "clf"]);
    let kinds: Vec<ConstraintKind> = cs.iter().map(|c| c.kind()).collect();
    assert_eq!(kinds, [ConstraintKind::Safety, ConstraintKind::Safety, ConstraintKind::Stability]);
    let hz: Vec<usize> = cs.iter().map(|c| c.horizon()).collect();
    assert_eq!(hz, [2, 2, 1]);

    // 10-wide states; p3 at 4, p4 at 6, p5 at 8; v3, v4 at 5, 7.
    let mk = |p3: f32, p4: f32, p5: f32| {
        let mut v = vec![0.0f32; 10];
        v[4] = p3;
        v[5] = 1.0;
        v[6] = p4;
        v[7] = 2.0;
        v[8] = p5;
        Tensor::from_vec(v, (1, 10), &DEV).unwrap()
    };
    let xs = [mk(30.0, 20.0, 5.0), mk(29.0, 19.5, 6.0), mk(28.0, 19.25, 8.0)];
    let lyap = linear_lyapunov(&[1.0, 0.5, -1.0, 0.25], 0.5);
    let b = ConstraintBatch { states: xs.to_vec(), actions: vec![], lyapunov_input: None, lyapunov: Some(&lyap), obs: None, state_map: None };
    let pr = [(30.0, 20.0, 5.0), (29.0, 19.5, 6.0), (28.0, 19.25, 8.0)];
    let cbf = |i: usize| -> f64 {
        let hv: Vec<f64> = pr.iter().map(|&(p3, p4, p5)| if i == 0 { p3 - p4 - delta } else { p4 - p5 - delta }).collect();
        let p1k = hv[1] - hv[0] + gamma * hv[0];
        let p1k1 = hv[2] - hv[1] + gamma * hv[1];
        -(p1k1 - p1k + gamma * p1k)
    };
    close(&col(&cs[0].violation(&b).unwrap()), &[cbf(0)], 1e-5, "cbf_3_4");
    close(&col(&cs[1].violation(&b).unwrap()), &[cbf(1)], 1e-5, "cbf_4_5");
    let l = |p3: f64, p4: f64| p3 + 0.5 * 1.0 - p4 + 0.25 * 2.0 + 0.5;
    let l0 = l(30.0, 20.0);
    let l1 = l(29.0, 19.5);
    close(&col(&cs[2].violation(&b).unwrap()), &[l1 - l0 + beta * l0], 1e-5, "clf");
}

// ---------------------------------------------------------------------------
// per-second forms (differences divided by the control interval)
// ---------------------------------------------------------------------------

/// `(h(x1) - h(x)) / dt + gamma h(x) >= 0`, the form of the authors' Unicycle
/// CBFs, by hand; the discrete form is its `dt = 1` case.
#[test]
fn per_second_cbf_divides_each_difference_by_dt() {
    let (gamma, dt, margin) = (50.0, 0.02, 0.5);
    let cbf = HighOrderCbf::new("ps", 1, gamma, linear_barrier(0, 1, margin)).per_second(dt);
    let g = col(&cbf.violation(&batch(vec![to_t(&X0), to_t(&X1)])).unwrap());
    let (h0, h1) = (h(&X0, margin), h(&X1, margin));
    let want: Vec<f64> = h0.iter().zip(&h1).map(|(a, b)| -((b - a) / dt + gamma * a)).collect();
    close(&g, &want, 1e-6, "per-second rd1");
    let unit = HighOrderCbf::new("u", 1, 0.3, linear_barrier(0, 1, margin)).per_second(1.0);
    let plain = HighOrderCbf::new("p", 1, 0.3, linear_barrier(0, 1, margin));
    let b = batch(vec![to_t(&X0), to_t(&X1)]);
    assert_eq!(col(&unit.violation(&b).unwrap()), col(&plain.violation(&b).unwrap()));
}

/// `(L(S(x1)) - L(S(x))) / dt + beta L(S(x)) <= 0` with a nonlinear input map
/// `S(x) = [x0 + x1, x0 x1]`, by hand with a linear `L`.
#[test]
fn per_second_clf_with_an_input_map() {
    let (w, b0, beta, dt) = ([0.5f32, -0.25], 0.125f32, 1.0, 0.02);
    let net = linear_lyapunov(&w, b0);
    let map: nlbac::constraint::LyapunovInput = std::sync::Arc::new(|x: &Tensor| {
        let (a, c) = (x.narrow(1, 0, 1)?, x.narrow(1, 1, 1)?);
        Ok(Tensor::cat(&[(&a + &c)?, (&a * &c)?], 1)?)
    });
    let clf = Clf::with_input("clf_map", map, beta).per_second(dt);
    let cb = ConstraintBatch { states: vec![to_t(&X0), to_t(&X1)], actions: vec![], lyapunov_input: None, lyapunov: Some(&net), obs: None, state_map: None };
    let g = col(&clf.violation(&cb).unwrap());
    let s = |r: &[f64; 2]| [r[0] + r[1], r[0] * r[1]];
    let want: Vec<f64> = X0
        .iter()
        .zip(&X1)
        .map(|(x0, x1)| {
            let (l0, l1) = (lin(&[0.5, -0.25], 0.125, &s(x0)), lin(&[0.5, -0.25], 0.125, &s(x1)));
            (l1 - l0) / dt + beta * l0
        })
        .collect();
    close(&g, &want, 1e-5, "per-second clf");
}
