//! Tests of `nlbac::lagrange`: the reference's first multiplier update, the
//! dual-step schedule, penalty growth and cap, the CLF balancing ratio, loss
//! gradients, and the gradient-ascent rule.

use candle_core::{Device, Tensor, Var};
use nlbac::constraint::ConstraintKind::{Safety, Stability};
use nlbac::lagrange::{AugmentedLagrangian, AugmentedLagrangianConfig, AugmentedMultiplier, GradientAscent, Multiplier, Penalty};

const DEV: Device = Device::Cpu;

fn s32(v: f64) -> Tensor {
    Tensor::new(v as f32, &DEV).unwrap()
}

fn val(t: &Tensor) -> f64 {
    t.to_dtype(candle_core::DType::F64).unwrap().to_scalar::<f64>().unwrap()
}

fn rel_close(got: f64, want: f64, tol: f64, what: &str) {
    assert!((got - want).abs() <= tol * want.abs().max(1e-12), "{what}: got {got}, want {want}");
}

#[test]
fn config_defaults_are_the_reference_run() {
    let c = AugmentedLagrangianConfig::default();
    assert_eq!(c.multiplier_update_interval, 8);
    assert_eq!(c.lambda_init, 0.0);
    assert_eq!(c.lambda_min, 0.01);
    assert_eq!(c.lambda_max, 300.0);
    assert_eq!(c.penalty_init, 1.0);
    assert_eq!(c.penalty_growth, 1.0005);
    assert_eq!(c.penalty_max, 200.0);
    assert_eq!(c.clf_ratio_floor, 0.002);
    assert!(c.clf_balancing);
}

#[test]
fn reference_update_zero_and_backup() {
    let cfg = AugmentedLagrangianConfig::default();
    let mut penalty = Penalty(cfg.penalty_init);
    let mut main = AugmentedLagrangian::new(vec![Safety, Safety, Stability], &cfg);
    assert_eq!(main.values(), vec![0.0, 0.0, 0.0]);

    let f0 = 0.2939382791519165f64; // exactly an f32
    let fs = [s32(f0), s32(0.0), s32(0.0)];
    let out = main.assemble(&cfg, &mut penalty, 0, &fs).unwrap();
    assert_eq!(out.expectations, vec![f0, 0.0, 0.0]);
    let lam = main.values();
    assert_eq!(lam[0], 0.2939382791519165);
    assert_eq!(lam[1], 0.009999999776482582);
    assert_eq!(lam[2], 0.009999999776482582);
    assert_eq!(lam[1], 0.01f32 as f64);
    assert_eq!(penalty.0, 1.0005);
    assert!(out.stability_terms_dropped);
    assert_eq!(out.clf_ratio, f64::INFINITY);
    let loss = val(out.loss.as_ref().expect("safety terms give a loss"));
    assert!(loss.is_finite());
    let want = lam[0] * f0 + 1.0005 / 2.0 * f0 * f0;
    rel_close(loss, want, 1e-6, "update-0 loss");

    // The backup controller (two barrier constraints), assembled right after
    // with the same shared penalty: its dual step uses the grown c = 1.0005.
    let mut backup = AugmentedLagrangian::new(vec![Safety, Safety], &cfg);
    let fb = 0.2940739691257477f64 / 1.0005;
    let out_b = backup.assemble(&cfg, &mut penalty, 0, &[s32(fb), s32(0.0)]).unwrap();
    let lb = backup.values();
    assert_eq!(lb[0], 0.2940739691257477, "backup lambda should be f32(1.0005 * f_b)");
    assert_eq!(lb[1], 0.01f32 as f64);
    // Not the multiplier an un-grown penalty (c = 1) or a twice-grown one would give.
    assert!((lb[0] - fb as f32 as f64).abs() > 1e-5);
    assert!((lb[0] - 1.0005f64.powi(2) * fb).abs() > 1e-5);
    rel_close(penalty.0, 1.0005 * 1.0005, 1e-15, "penalty after two assembles");
    assert!(!out_b.stability_terms_dropped);
    assert!(out_b.clf_ratio.is_nan(), "no stability constraint -> ratio NaN, got {}", out_b.clf_ratio);
    let c = penalty.0;
    let fb32 = fb as f32 as f64;
    rel_close(val(out_b.loss.as_ref().unwrap()), lb[0] * fb32 + c / 2.0 * fb32 * fb32, 1e-6, "backup loss");
}

#[test]
fn dual_step_only_every_interval_but_penalty_always_grows() {
    let cfg = AugmentedLagrangianConfig::default();
    let mut penalty = Penalty(1.0);
    let mut al = AugmentedLagrangian::new(vec![Safety], &cfg);
    al.assemble(&cfg, &mut penalty, 0, &[s32(0.5)]).unwrap();
    assert_eq!(al.values(), vec![0.5]);
    let mut c = 1.0005;
    assert_eq!(penalty.0, c);
    for counter in 1..8u64 {
        al.assemble(&cfg, &mut penalty, counter, &[s32(2.0)]).unwrap();
        assert_eq!(al.values(), vec![0.5], "multiplier moved at counter {counter}");
        c *= 1.0005;
        assert_eq!(penalty.0, c, "penalty at counter {counter}");
    }
    // counter 8: lambda = f32(0.5 + f32(c_before) * 0.25)
    let c_before = penalty.0;
    al.assemble(&cfg, &mut penalty, 8, &[s32(0.25)]).unwrap();
    let want = 0.5f32 + c_before as f32 * 0.25f32;
    assert_eq!(al.values()[0], want as f64);
    assert!((al.values()[0] - (0.5 + c_before * 0.25)).abs() < 1e-6);
    al.assemble(&cfg, &mut penalty, 16, &[s32(0.0)]).unwrap();
    assert_eq!(al.values()[0], want as f64, "zero violation keeps lambda");

    // A different interval.
    let cfg3 = AugmentedLagrangianConfig { multiplier_update_interval: 3, ..cfg.clone() };
    let mut al = AugmentedLagrangian::new(vec![Safety], &cfg3);
    let mut p = Penalty(1.0);
    let mut seen = vec![];
    for k in 0..7u64 {
        al.assemble(&cfg3, &mut p, k, &[s32(1.0)]).unwrap();
        seen.push(al.values()[0]);
    }
    // updates at 0, 3, 6 only
    assert!(seen[0] > 0.0 && seen[1] == seen[0] && seen[2] == seen[0]);
    assert!(seen[3] > seen[2] && seen[4] == seen[3] && seen[5] == seen[3]);
    assert!(seen[6] > seen[5]);

    // Interval 0 never steps.
    let cfg0 = AugmentedLagrangianConfig { multiplier_update_interval: 0, ..cfg.clone() };
    let mut al = AugmentedLagrangian::new(vec![Safety], &cfg0);
    al.assemble(&cfg0, &mut Penalty(1.0), 0, &[s32(1.0)]).unwrap();
    assert_eq!(al.values(), vec![0.0]);
}

#[test]
fn penalty_caps_at_max() {
    let cfg = AugmentedLagrangianConfig::default();
    let mut p = Penalty(199.95);
    p.grow(&cfg);
    assert_eq!(p.0, 200.0);
    p.grow(&cfg);
    assert_eq!(p.0, 200.0);
    let mut p = Penalty(100.0);
    p.grow(&cfg);
    assert_eq!(p.0, 100.0 * 1.0005);
    // Through assemble too.
    let mut p = Penalty(200.0);
    let mut al = AugmentedLagrangian::new(vec![Safety], &cfg);
    al.assemble(&cfg, &mut p, 1, &[s32(0.1)]).unwrap();
    assert_eq!(p.0, 200.0);
}

#[test]
fn multiplier_clamps() {
    let cfg = AugmentedLagrangianConfig::default();
    let mut al = AugmentedLagrangian::new(vec![Safety, Safety], &cfg);
    al.set_values(&[299.0, 0.5]).unwrap();
    al.assemble(&cfg, &mut Penalty(10.0), 0, &[s32(1.0), s32(0.0)]).unwrap();
    assert_eq!(al.values()[0], 300.0);
    assert_eq!(al.values()[1], 0.5);
    assert!(al.set_values(&[1.0]).is_err());
    assert!(al.assemble(&cfg, &mut Penalty(1.0), 0, &[s32(1.0)]).is_err());

    let mut m = AugmentedMultiplier::new(0.0, 0.01, 300.0);
    m.update(-5.0, 1.0);
    assert_eq!(m.value(), 0.01f32 as f64);
    m.update(1e9, 1.0);
    assert_eq!(m.value(), 300.0);
    m.set_value(2.0);
    let f = s32(0.5);
    // 2 * 0.5 + 3/2 * 0.25
    assert_eq!(val(&m.loss_term(&f, 3.0).unwrap()), 1.375);
}

#[test]
fn clf_ratio_and_stability_terms_by_hand() {
    let cfg = AugmentedLagrangianConfig::default();
    let mut al = AugmentedLagrangian::new(vec![Safety, Safety, Stability], &cfg);
    al.set_values(&[1.0, 2.0, 3.0]).unwrap();
    let mut p = Penalty(2.0);
    let fv = [0.3f32 as f64, 0.1f32 as f64, 0.5];
    let out = al.assemble(&cfg, &mut p, 1, &[s32(fv[0]), s32(fv[1]), s32(fv[2])]).unwrap();
    assert_eq!(al.values(), vec![1.0, 2.0, 3.0]);
    let c = 2.0 * 1.0005;
    assert_eq!(p.0, c);
    let rho = ((fv[0] + fv[1]) / 2.0) / fv[2];
    rel_close(out.clf_ratio, rho, 1e-12, "rho");
    assert!(!out.stability_terms_dropped);
    let want = 1.0 * fv[0] + c / 2.0 * fv[0] * fv[0] + 2.0 * fv[1] + c / 2.0 * fv[1] * fv[1] + 3.0 * rho * fv[2] + rho * rho * c / 2.0 * fv[2] * fv[2];
    rel_close(val(out.loss.as_ref().unwrap()), want, 1e-6, "loss with CLF");

    // Floor: tiny barrier violations, large CLF violation.
    let mut al = AugmentedLagrangian::new(vec![Safety, Stability], &cfg);
    al.set_values(&[1.0, 4.0]).unwrap();
    let mut p = Penalty(1.0);
    let out = al.assemble(&cfg, &mut p, 1, &[s32(0.001), s32(10.0)]).unwrap();
    assert_eq!(out.clf_ratio, 0.002);
    let f0 = 0.001f32 as f64;
    let c = 1.0005;
    let want = f0 + c / 2.0 * f0 * f0 + 4.0 * 0.002 * 10.0 + 0.002f64.powi(2) * c / 2.0 * 100.0;
    rel_close(val(out.loss.as_ref().unwrap()), want, 1e-6, "floored loss");

    // Only a stability constraint with f_clf = 0: no loss at all.
    let mut al = AugmentedLagrangian::new(vec![Stability], &cfg);
    let out = al.assemble(&cfg, &mut Penalty(1.0), 1, &[s32(0.0)]).unwrap();
    assert!(out.loss.is_none());
    assert!(out.stability_terms_dropped);
}

#[test]
fn loss_gradient_wrt_expectations() {
    let cfg = AugmentedLagrangianConfig::default();
    let mut al = AugmentedLagrangian::new(vec![Safety, Safety, Stability], &cfg);
    let fv = [0.25f64, 0.75, 0.5];
    let vars: Vec<Var> = fv.iter().map(|&f| Var::new(f as f32, &DEV).unwrap()).collect();
    let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let mut p = Penalty(4.0);
    // counter 0: dual step with c = 4 first, then c grows.
    let out = al.assemble(&cfg, &mut p, 0, &ts).unwrap();
    let lam = al.values();
    assert_eq!(lam[0], (0.25f32 * 4.0f32) as f64);
    assert_eq!(lam[1], (0.75f32 * 4.0f32) as f64);
    assert_eq!(lam[2], (0.5f32 * 4.0f32) as f64);
    let c = 4.0 * 1.0005;
    let grads = out.loss.unwrap().backward().unwrap();
    let g: Vec<f64> = vars.iter().map(|v| val(grads.get(v.as_tensor()).unwrap())).collect();
    rel_close(g[0], lam[0] + c * fv[0], 1e-6, "d/df0");
    rel_close(g[1], lam[1] + c * fv[1], 1e-6, "d/df1");
    let rho = ((fv[0] + fv[1]) / 2.0) / fv[2];
    rel_close(out.clf_ratio, rho, 1e-12, "rho");
    // rho is a constant: d/df_clf = lambda rho + rho^2 c f
    rel_close(g[2], lam[2] * rho + rho * rho * c * fv[2], 1e-6, "d/df_clf");
}

#[test]
fn gradient_ascent_rule() {
    let mut m = GradientAscent::new(-1.0, 0.1, None);
    assert_eq!(m.value(), 0.0, "initial value is projected to >= 0");
    m.set_value(1.0);
    m.update(2.0, 123.0); // penalty ignored
    rel_close(m.value(), 1.2, 1e-15, "lambda + lr * measured");
    m.update(-5.0, 0.0);
    rel_close(m.value(), 0.7, 1e-12, "negative measurement lowers lambda");
    m.update(-100.0, 0.0);
    assert_eq!(m.value(), 0.0, "never negative");
    m.update(-1.0, 0.0);
    assert_eq!(m.value(), 0.0);

    let mut capped = GradientAscent::new(1.0, 0.1, Some(1.5));
    capped.update(2.0, 0.0);
    rel_close(capped.value(), 1.2, 1e-15, "below cap");
    capped.update(10.0, 0.0);
    assert_eq!(capped.value(), 1.5);
    capped.update(-1.0, 0.0);
    rel_close(capped.value(), 1.4, 1e-12, "from the cap");

    // Primal term is lambda f with no penalty.
    let f = Var::new(0.5f32, &DEV).unwrap();
    let term = capped.loss_term(f.as_tensor(), 1000.0).unwrap();
    rel_close(val(&term), 1.4 * 0.5, 1e-6, "loss term");
    let g = val(term.backward().unwrap().get(f.as_tensor()).unwrap());
    rel_close(g, 1.4, 1e-6, "d term / d f");

    // Usable through the trait object.
    let mut boxed: Vec<Box<dyn Multiplier>> = vec![Box::new(GradientAscent::new(0.0, 1.0, None)), Box::new(AugmentedMultiplier::new(0.0, 0.0, 10.0))];
    for m in boxed.iter_mut() {
        m.update(0.5, 2.0);
    }
    assert_eq!(boxed[0].value(), 0.5);
    assert_eq!(boxed[1].value(), 1.0);
}

/// Without `clf_balancing` a stability term is a plain `lambda f + c/2 f^2`
/// like a safety term (ratio 1), also when `f_clf` is zero; with it, the
/// same expectations give the `rho`-weighted term.
#[test]
fn plain_clf_terms_without_balancing() {
    let (fb, fl) = (0.25f64, 2.0f64);
    let assemble = |balancing: bool| {
        let cfg = AugmentedLagrangianConfig { clf_balancing: balancing, ..AugmentedLagrangianConfig::default() };
        let mut al = AugmentedLagrangian::new(vec![Safety, Stability], &cfg);
        let mut penalty = Penalty(1.0);
        let out = al.assemble(&cfg, &mut penalty, 0, &[s32(fb), s32(fl)]).unwrap();
        (val(out.loss.as_ref().unwrap()), out.clf_ratio, al.values(), penalty.0)
    };
    let (plain, ratio, lam, c) = assemble(false);
    assert_eq!(ratio, 1.0);
    rel_close(plain, lam[0] * fb + c / 2.0 * fb * fb + lam[1] * fl + c / 2.0 * fl * fl, 1e-6, "plain loss");
    let (balanced, rho, lam, c) = assemble(true);
    rel_close(rho, fb / fl, 1e-12, "rho");
    rel_close(balanced, lam[0] * fb + c / 2.0 * fb * fb + lam[1] * rho * fl + rho * rho * c / 2.0 * fl * fl, 1e-6, "balanced loss");
    let cfg = AugmentedLagrangianConfig { clf_balancing: false, ..AugmentedLagrangianConfig::default() };
    let out = AugmentedLagrangian::new(vec![Safety, Stability], &cfg).assemble(&cfg, &mut Penalty(1.0), 0, &[s32(fb), s32(0.0)]).unwrap();
    assert!(!out.stability_terms_dropped && out.clf_ratio == 1.0);
}
