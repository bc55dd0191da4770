//! The on-policy baselines (`nlbac::algo::on_policy`): GAE with the time-out
//! bootstrap, the epoch batch, the Lagrangian advantage, CPO's case analysis
//! on constructed inputs (all five cases, checked against a brute-force
//! solution of the step subproblem), TRPO's natural step, and short smoke
//! runs of PPO-Lag, TRPO-Lag and CPO through `nlbac train` (determinism, loss
//! decrease, the penalty's direction, exact resumption, checkpoint contents,
//! eval/act).
//!
//! Runs use tiny nets (hidden [8]) and one-episode epochs so that most tests
//! take well under a few seconds in release. The tests of issue 22 (the cost
//! critic's explained variance, a penalty of 100 against one of ~0) use the
//! default nets and epochs, since the defect lived in them: about 15 s and
//! 60 s on one core. As in `tests/training.rs`,
//! `RAYON_NUM_THREADS=1` is set unless the caller set it (tiny matmuls on a
//! busy 2-core machine run faster on one thread; results are identical).

mod common;
use common::{checkpoint_bits, column_f64 as column, non_timing, read_csv, single_threaded, train_options, TempDir};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use nlbac::algo::on_policy::buffer::{gae, mean_std, RolloutBuffer};
use nlbac::algo::on_policy::cpo::{cpo_accepts, cpo_direction, cpo_dual, CpoCase};
use nlbac::algo::on_policy::nets::OnPolicyNets;
use nlbac::algo::on_policy::trpo_lag::natural_step;
use nlbac::algo::on_policy::trust_region::TrialEval;
use nlbac::algo::on_policy::{lagrangian_advantage, OnPolicyConfig, OnPolicyController};
use nlbac::algo::registry::{resolve_config, ALGOS};
use nlbac::algo::Controller;
use nlbac::checkpoint;
use nlbac::cli::eval::{act, evaluate};
use nlbac::cli::train::{run_train, TrainOptions};
use nlbac::lagrange::{softplus, softplus_inverse, Multiplier, SoftplusAdamMultiplier};
use nlbac::nn::gaussian::DiagGaussianPolicy;
use nlbac::nn::normalize::ObsNormalizer;
use nlbac::nn::{Init, Parameterized};
use nlbac::optim::cg::CgConfig;
use nlbac::rng::seeded;

const METHODS: [&str; 3] = ["ppo-lag", "trpo-lag", "cpo"];
/// The first columns every algorithm's `progress.csv` starts with.
const COMMON: [&str; 10] = ["episode", "steps", "total_steps", "updates", "reward", "violations", "safety_cost", "lyapunov_cost", "reached", "backup_steps"];

/// A tiny config of `algo` (one-episode epochs unless `epoch_steps` says otherwise).
fn tiny(algo: &str, cost_limit: f64, epoch_steps: usize) -> String {
    let core = format!(r#""core": {{"epoch_steps": {epoch_steps}, "hidden": [8], "vf_iters": 5, "cost_limit": {cost_limit}}}"#);
    match algo {
        "ppo-lag" => format!(r#"{{{core}, "ppo": {{"pi_iters": 5}}}}"#),
        _ => format!("{{{core}}}"),
    }
}

fn opts(algo: &str, out: &Path, config: &Path, episodes: u64, checkpoint_every: u64) -> TrainOptions {
    train_options(algo, 5, out, config, episodes, checkpoint_every)
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * (1.0 + b.abs())
}

// ---------------------------------------------------------------------------
// GAE, the epoch batch, the Lagrangian advantage
// ---------------------------------------------------------------------------

#[test]
fn gae_matches_a_hand_computed_trajectory_with_time_out_bootstrap() {
    let (r, v) = ([1.0, 0.0, 2.0], [0.5, 1.0, 1.5]);
    // gamma 0.9, lam 0.8; time-out: V(s_3) = 2.0 is bootstrapped.
    // delta = [1 + .9*1 - .5, 0 + .9*1.5 - 1, 2 + .9*2 - 1.5] = [1.4, 0.35, 2.3]
    // A2 = 2.3, A1 = .35 + .72*2.3 = 2.006, A0 = 1.4 + .72*2.006 = 2.84432
    // R2 = 2 + .9*2 = 3.8, R1 = .9*3.8 = 3.42, R0 = 1 + .9*3.42 = 4.078
    let (a, ret) = gae(&r, &v, 2.0, 0.9, 0.8).unwrap();
    for (x, y) in a.iter().zip([2.84432, 2.006, 2.3]) {
        assert!(close(*x, y, 1e-12), "{a:?}");
    }
    for (x, y) in ret.iter().zip([4.078, 3.42, 3.8]) {
        assert!(close(*x, y, 1e-12), "{ret:?}");
    }
    // A true terminal uses 0: delta2 = 0.5, A = [1.9112, 0.71, 0.5], R = [2.62, 1.8, 2].
    let (a, ret) = gae(&r, &v, 0.0, 0.9, 0.8).unwrap();
    for (x, y) in a.iter().zip([1.9112, 0.71, 0.5]) {
        assert!(close(*x, y, 1e-12), "{a:?}");
    }
    for (x, y) in ret.iter().zip([2.62, 1.8, 2.0]) {
        assert!(close(*x, y, 1e-12), "{ret:?}");
    }
    assert!(gae(&r, &v[..2], 0.0, 0.9, 0.8).is_err());
}

#[test]
fn epoch_batch_bootstraps_time_outs_only_and_normalises_advantages() {
    let cfg = OnPolicyConfig { hidden: vec![4], gamma: 0.9, lam: 0.8, cost_gamma: 0.5, cost_lam: 0.6, cost_limit: 1.5, ..Default::default() };
    let nets = OnPolicyNets::new(2, 1, &cfg, &mut seeded(1)).unwrap();
    let o = |a: f32, b: f32| vec![a, b];
    let mut buf = RolloutBuffer::new(2, 1);
    // Path 1 (time-out after 2 steps), path 2 (terminal after 1 step).
    buf.push(&o(0.1, 0.2), &[0.3], 1.0, 0.5).unwrap();
    buf.push(&o(-0.4, 0.5), &[-1.0], 0.0, 0.0).unwrap();
    buf.finish_path(&o(0.7, -0.1), true).unwrap();
    buf.push(&o(0.2, 0.9), &[2.0], 2.0, 1.0).unwrap();
    assert!(nets.prepare_batch(&buf, &cfg).is_err(), "an open path cannot be batched");
    buf.finish_path(&o(0.0, 0.3), false).unwrap();
    assert_eq!(buf.path_ranges(), vec![(0, 2), (2, 3)]);

    let batch = nets.prepare_batch(&buf, &cfg).unwrap();
    let vals = |net: &nlbac::nn::gaussian::TanhMlp, rows: &[Vec<f32>]| -> Vec<f64> {
        let flat: Vec<f32> = rows.iter().flatten().copied().collect();
        let t = Tensor::from_vec(flat, (rows.len(), 2), &Device::Cpu).unwrap();
        net.forward(&t).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|&x| x as f64).collect()
    };
    let obs = [o(0.1, 0.2), o(-0.4, 0.5), o(0.2, 0.9)];
    let (v, vc) = (vals(&nets.value, &obs), vals(&nets.cost_value, &obs));
    let (vl, vcl) = (vals(&nets.value, &[o(0.7, -0.1)])[0], vals(&nets.cost_value, &[o(0.7, -0.1)])[0]);
    // Returns: path 1 bootstraps V(last), path 2 does not.
    let want_ret = [1.0 + 0.9 * (0.0 + 0.9 * vl), 0.9 * vl, 2.0];
    let want_cret = [0.5 + 0.5 * (0.0 + 0.5 * vcl), 0.5 * vcl, 1.0];
    let got = |t: &Tensor| -> Vec<f64> { t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|&x| x as f64).collect() };
    for (g, w) in got(&batch.ret).iter().zip(want_ret) {
        assert!(close(*g, w, 1e-6), "ret {:?} vs {want_ret:?}", got(&batch.ret));
    }
    for (g, w) in got(&batch.cost_ret).iter().zip(want_cret) {
        assert!(close(*g, w, 1e-6), "cost ret {:?} vs {want_cret:?}", got(&batch.cost_ret));
    }
    // Advantages: per-path GAE, then A standardised and A_c centred.
    let (mut a, _) = gae(&[1.0, 0.0], &v[..2], vl, 0.9, 0.8).unwrap();
    a.extend(gae(&[2.0], &v[2..], 0.0, 0.9, 0.8).unwrap().0);
    let (mut ac, _) = gae(&[0.5, 0.0], &vc[..2], vcl, 0.5, 0.6).unwrap();
    ac.extend(gae(&[1.0], &vc[2..], 0.0, 0.5, 0.6).unwrap().0);
    let (ma, sa) = mean_std(&a);
    let (mc, _) = mean_std(&ac);
    for (g, w) in got(&batch.adv).iter().zip(&a) {
        assert!(close(*g, (w - ma) / sa, 1e-5));
    }
    for (g, w) in got(&batch.cost_adv).iter().zip(&ac) {
        assert!(close(*g, w - mc, 1e-5));
    }
    assert_eq!(batch.episodes, 2);
    assert!(close(batch.ep_cost_mean, 0.75, 1e-12) && close(batch.ep_len_mean, 1.5, 1e-12));
    assert!(close(batch.cost_gap(), 0.75 - 1.5, 1e-12));
    // The old policy's log-likelihood of the stored raw actions.
    let lp = got(&nets.policy.log_prob(&batch.obs, &batch.act).unwrap());
    for (g, w) in got(&batch.logp_old).iter().zip(&lp) {
        assert!(close(*g, *w, 1e-6));
    }
}

#[test]
fn lagrangian_advantage_is_reward_minus_penalised_cost_over_one_plus_lambda() {
    let t = |v: &[f32]| Tensor::from_vec(v.to_vec(), v.len(), &Device::Cpu).unwrap();
    let (a, c) = (t(&[1.0, -2.0, 0.5]), t(&[0.2, 0.4, -1.0]));
    let got: Vec<f32> = lagrangian_advantage(&a, &c, 3.0).unwrap().to_vec1().unwrap();
    let want = [(1.0 - 0.6) / 4.0, (-2.0 - 1.2) / 4.0, (0.5 + 3.0) / 4.0];
    for (g, w) in got.iter().zip(want) {
        assert!((*g as f64 - w).abs() < 1e-6, "{got:?}");
    }
    let got: Vec<f32> = lagrangian_advantage(&a, &c, 0.0).unwrap().to_vec1().unwrap();
    assert_eq!(got, vec![1.0, -2.0, 0.5]);
    // A large penalty makes the cost dominate: the sign follows -A_c.
    let got: Vec<f32> = lagrangian_advantage(&a, &c, 1e6).unwrap().to_vec1().unwrap();
    assert!(got[0] < 0.0 && got[1] < 0.0 && got[2] > 0.0);
}

#[test]
fn softplus_penalty_moves_by_about_lr_per_epoch_in_the_direction_of_the_violation() {
    let mut up = SoftplusAdamMultiplier::new(1.0, 0.05).unwrap();
    assert!(close(up.xi, (std::f64::consts::E - 1.0).ln(), 1e-12) && close(up.value(), 1.0, 1e-12));
    let xi0 = up.xi;
    up.update(30.0, 0.0); // J_c - d > 0: the penalty grows
                          // TF Adam's first step is lr * g / (|g| + eps / sqrt(1 - b2)) ~ lr.
    assert!(close(up.xi - xi0, 0.05, 1e-6), "{}", up.xi - xi0);
    assert!(close(up.value(), softplus(xi0 + 0.05), 1e-6));
    let mut down = SoftplusAdamMultiplier::new(1.0, 0.05).unwrap();
    for _ in 0..3 {
        down.update(-0.001, 0.0); // below the limit, however slightly
    }
    assert!(close(down.xi - xi0, -0.15, 1e-3) && down.value() < 1.0 && down.value() > 0.0);
    // The state round-trips through JSON exactly (checkpoints).
    let back: SoftplusAdamMultiplier = serde_json::from_value(serde_json::to_value(&down).unwrap()).unwrap();
    assert_eq!(back, down);
    for y in [1e-6, 0.3, 1.0, 25.0, 800.0] {
        assert!(close(softplus(softplus_inverse(y)), y, 1e-12), "{y}");
    }
    assert!(SoftplusAdamMultiplier::new(0.0, 0.05).is_err() && SoftplusAdamMultiplier::new(1.0, -1.0).is_err());
}

// ---------------------------------------------------------------------------
// CPO's dual and TRPO's natural step on constructed inputs
// ---------------------------------------------------------------------------

const DELTA: f64 = 0.01;

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// `H = diag(h)` as a product.
fn diag(h: [f64; 2]) -> impl FnMut(&[f64]) -> nlbac::Result<Vec<f64>> {
    move |v: &[f64]| Ok(vec![h[0] * v[0], h[1] * v[1]])
}

/// max over `x` of `g.x` subject to `x^T H x / 2 <= delta` and the linearised
/// constraint `c - b.x <= 0` (the parameters move to `theta - x`), by brute force.
fn brute_force(g: [f64; 2], b: [f64; 2], c: f64, h: [f64; 2]) -> Option<f64> {
    let mut best: Option<f64> = None;
    let r = (2.0 * DELTA).sqrt();
    for i in 0..=400 {
        for k in 0..2000 {
            let t = i as f64 / 400.0;
            let phi = k as f64 / 2000.0 * std::f64::consts::TAU;
            let x = [r * t * phi.cos() / h[0].sqrt(), r * t * phi.sin() / h[1].sqrt()];
            if c - dot(&b, &x) <= 0.0 {
                let f = dot(&g, &x);
                best = Some(best.map_or(f, |m: f64| m.max(f)));
            }
        }
    }
    best
}

#[test]
fn cpo_selects_every_case_on_constructed_inputs() {
    let cg = CgConfig::default();
    let g = [1.0, 0.0];
    let b = [-0.6, 0.8]; // |b| = 1
    for h in [[1.0, 1.0], [2.0, 0.5]] {
        let kl = |x: &[f64]| 0.5 * (h[0] * x[0] * x[0] + h[1] * x[1] * x[1]);
        let run = |b: [f64; 2], c: f64| cpo_direction(diag(h), &g, &b, c, DELTA, &cg, 1e-8).unwrap();

        // Case 4: feasible, no cost gradient: a TRPO step on the KL boundary along H^-1 g.
        let d = run([0.0, 0.0], -0.1);
        assert_eq!(d.dual.case, CpoCase::NoCostGradient);
        assert!(close(kl(&d.x), DELTA, 1e-6) && d.x[1].abs() < 1e-12 && d.x[0] > 0.0 && d.dual.nu == 0.0, "{d:?}");

        // Case 3: feasible and the whole trust region feasible (B < 0): the same step.
        let d = run(b, -0.5);
        assert_eq!(d.dual.case, CpoCase::RegionFeasible);
        assert!(d.dual.b < 0.0 && d.dual.nu == 0.0);
        assert!(close(kl(&d.x), DELTA, 1e-6) && d.x[1].abs() < 1e-9, "{d:?}");

        // Case 2: feasible, the constraint boundary cuts the trust region and is
        // active at the optimum: matches the brute-force optimum.
        let c = -0.02;
        let d = run(b, c);
        assert_eq!(d.dual.case, CpoCase::BoundaryInRegion, "{d:?}");
        assert!(d.dual.b >= 0.0 && d.dual.nu > 0.0);
        assert!(kl(&d.x) <= DELTA * (1.0 + 1e-6) && c - dot(&b, &d.x) <= 1e-7, "{d:?}");
        let best = brute_force(g, b, c, h).unwrap();
        assert!((dot(&g, &d.x) - best).abs() < 1e-4, "cpo {} vs brute force {best}", dot(&g, &d.x));

        // Case 1: infeasible now, a feasible point in reach: recovery to the constraint.
        let c = 0.05;
        let d = run(b, c);
        assert_eq!(d.dual.case, CpoCase::FeasibleRecovery, "{d:?}");
        assert!(kl(&d.x) <= DELTA * (1.0 + 1e-6) && c - dot(&b, &d.x) <= 1e-7, "{d:?}");
        let best = brute_force(g, b, c, h).unwrap();
        assert!((dot(&g, &d.x) - best).abs() < 1e-4, "cpo {} vs brute force {best}", dot(&g, &d.x));

        // Case 0: no feasible point in the trust region: the step purely decreases
        // the cost, x = sqrt(2 delta / s) H^-1 b, on the KL boundary.
        let c = 0.5;
        let d = run(b, c);
        assert_eq!(d.dual.case, CpoCase::InfeasibleRecovery);
        assert!(brute_force(g, b, c, h).is_none());
        let w = [b[0] / h[0], b[1] / h[1]];
        let s = dot(&b, &w);
        for (xi, wi) in d.x.iter().zip(w) {
            assert!(close(*xi, (2.0 * DELTA / s).sqrt() * wi, 1e-6), "{d:?}");
        }
        assert!(close(kl(&d.x), DELTA, 1e-6) && d.dual.lambda == 0.0);
    }
    // A zero cost gradient while infeasible: case 0 with a zero step, not NaN.
    let d = cpo_direction(diag([1.0, 1.0]), &g, &[0.0, 0.0], 0.3, DELTA, &cg, 1e-8).unwrap();
    assert_eq!(d.dual.case, CpoCase::InfeasibleRecovery);
    assert!(d.x.iter().all(|v| *v == 0.0));
    // c = 0 exactly (cost at the limit) is finite too.
    let dual = cpo_dual(1.0, 0.6, 1.0, 0.0, DELTA, false);
    assert_eq!(dual.case, CpoCase::FeasibleRecovery);
    assert!(dual.lambda.is_finite() && dual.nu.is_finite());
}

#[test]
fn cpo_line_search_test_follows_the_case() {
    let old = TrialEval { loss: 0.0, surr_cost: 0.0, kl: 0.0 };
    let worse = TrialEval { loss: 0.1, surr_cost: -0.2, kl: 0.005 };
    // Recovery cases (0, 1) accept a worse reward loss if the cost falls.
    assert!(cpo_accepts(&worse, &old, CpoCase::FeasibleRecovery, 0.1, DELTA));
    assert!(cpo_accepts(&worse, &old, CpoCase::InfeasibleRecovery, 0.1, DELTA));
    // Feasible cases need the loss not to grow.
    assert!(!cpo_accepts(&worse, &old, CpoCase::BoundaryInRegion, -0.1, DELTA));
    let better = TrialEval { loss: -0.1, ..worse };
    assert!(cpo_accepts(&better, &old, CpoCase::BoundaryInRegion, -0.1, DELTA));
    // The cost may grow by at most max(-c, 0), and the KL must stay inside delta.
    let costlier = TrialEval { surr_cost: 0.15, ..better };
    assert!(!cpo_accepts(&costlier, &old, CpoCase::RegionFeasible, -0.1, DELTA));
    assert!(cpo_accepts(&costlier, &old, CpoCase::RegionFeasible, -0.2, DELTA));
    assert!(!cpo_accepts(&TrialEval { kl: 0.02, ..better }, &old, CpoCase::RegionFeasible, -0.2, DELTA));
}

#[test]
fn trpo_natural_step_lies_on_the_kl_boundary_along_the_natural_gradient() {
    let h = [[4.0, 1.0, 0.0], [1.0, 3.0, 0.5], [0.0, 0.5, 2.0]];
    let apply = |v: &[f64]| Ok(h.iter().map(|r| dot(r, v)).collect::<Vec<f64>>());
    let g = [1.0, -2.0, 0.5];
    let s = natural_step(apply, &g, DELTA, &CgConfig::default()).unwrap();
    let hs = apply(&s.step).unwrap();
    assert!(close(0.5 * dot(&s.step, &hs), DELTA, 1e-6));
    // H step is parallel to g (step = alpha H^-1 g).
    for (a, b) in hs.iter().zip(g) {
        assert!(close(*a, s.alpha * b, 1e-6), "{hs:?}");
    }
    assert!(s.cg_iters <= 4);
}

// ---------------------------------------------------------------------------
// Smoke runs through `nlbac train`
// ---------------------------------------------------------------------------

fn train(dir: &TempDir, algo: &str, name: &str, cost_limit: f64, episodes: u64) -> PathBuf {
    let cfg = dir.file(&format!("{name}.json"), tiny(algo, cost_limit, 300));
    let out = dir.path().join(name);
    assert_eq!(run_train(&opts(algo, &out, &cfg, episodes, 100)).unwrap(), episodes);
    out.join("progress.csv")
}

#[test]
fn registry_knows_the_three_methods_with_their_defaults() {
    for algo in METHODS {
        assert!(ALGOS.contains(&algo));
        let cfg = resolve_config(algo, "car-following", None).unwrap();
        assert_eq!(cfg["core"]["epoch_steps"], 1200);
        assert_eq!(cfg["core"]["hidden"], serde_json::json!([64, 64]));
        assert_eq!(cfg["core"]["cost_limit"], 2.0);
        assert_eq!(cfg["core"]["cost_signal"], "safety_cost");
    }
    assert_eq!(resolve_config("ppo-lag", "car-following", None).unwrap()["ppo"]["clip_ratio"], 0.2);
    assert_eq!(resolve_config("trpo-lag", "car-following", None).unwrap()["trust_region"]["cg"]["iters"], 10);
    assert_eq!(resolve_config("cpo", "car-following", None).unwrap()["trust_region"]["line_search"]["shrink"], 0.8);
}

#[test]
fn configs_name_typos_and_bad_values() {
    let dir = TempDir::new("configs");
    let cases = [
        ("ppo-lag", r#"{"core": {"epoch_size": 1200}}"#, "epoch_size"),
        ("trpo-lag", r#"{"trust_region": {"target_kl": -1}}"#, "target_kl"),
        ("cpo", r#"{"penalty": {"lr": 0.1}}"#, "penalty"),
        ("cpo", r#"{"core": {"cost_signal": "collisions"}}"#, "collisions"),
    ];
    for (algo, text, needle) in cases {
        let p = dir.file("bad.json", text);
        let err = resolve_config(algo, "car-following", Some(&p)).unwrap_err().to_string();
        assert!(err.contains(needle), "{algo} {text}: {err}");
    }
    // The cost signal can be the violation count instead of the safety cost.
    let cfg = dir.file("viol.json", r#"{"core": {"epoch_steps": 300, "hidden": [4], "vf_iters": 2, "cost_signal": "violations"}}"#);
    let out = dir.path().join("viol");
    assert_eq!(run_train(&opts("trpo-lag", &out, &cfg, 1, 1)).unwrap(), 1);
    let csv = out.join("progress.csv");
    assert_eq!(column(&csv, "cost"), column(&csv, "violations"));
    assert_eq!(column(&csv, "epoch_cost"), column(&csv, "violations"));
    // An epoch that would cut an episode is refused when the run starts.
    let cfg = dir.file("cut.json", r#"{"core": {"epoch_steps": 450, "hidden": [4]}}"#);
    let err = run_train(&opts("ppo-lag", &dir.path().join("cut"), &cfg, 1, 1)).unwrap_err().to_string();
    assert!(err.contains("epoch_steps") && err.contains("300"), "{err}");
}

#[test]
fn smoke_runs_are_deterministic_and_learn_in_the_right_direction() {
    let dir = TempDir::new("smoke");
    for algo in METHODS {
        // Episode costs are >= 0, so a limit of -1 is always violated, and
        // one of 1e6 is slack (untrained policies cost up to ~1000).
        let tight = train(&dir, algo, &format!("{algo}_tight"), -1.0, 2);
        let again = train(&dir, algo, &format!("{algo}_again"), -1.0, 2);
        assert_eq!(non_timing(&tight), non_timing(&again), "{algo}: same seed, same progress.csv");
        let loose = train(&dir, algo, &format!("{algo}_loose"), 1e6, 2);

        let (header, rows) = read_csv(&tight);
        assert_eq!(&header[..10], &COMMON[..], "{algo}");
        assert_eq!(&header[header.len() - 2..], &["updates_per_second", "wall_seconds"]);
        assert_eq!(rows.len(), 2);
        assert_eq!(column(&tight, "updates"), vec![1.0, 2.0], "{algo}: one update per one-episode epoch");
        assert_eq!(column(&tight, "backup_steps"), vec![0.0, 0.0]);
        assert_eq!(column(&tight, "cost"), column(&tight, "safety_cost"), "{algo}: the default cost signal");
        for path in [&tight, &loose] {
            for (before, after) in column(path, "loss_v").iter().zip(column(path, "loss_v_after")) {
                assert!(after < *before, "{algo}: value loss {before} -> {after}");
            }
            for (before, after) in column(path, "loss_vc").iter().zip(column(path, "loss_vc_after")) {
                assert!(after < *before, "{algo}: cost value loss {before} -> {after}");
            }
            for kl in column(path, "kl") {
                assert!(kl.is_finite() && kl >= -1e-9);
            }
        }
        if algo == "cpo" {
            for case in column(&tight, "cpo_case") {
                assert!(case <= 1.0, "cost above the limit: recovery cases, got {case}");
            }
            for case in column(&loose, "cpo_case") {
                assert!(case >= 2.0, "cost far below the limit: feasible cases, got {case}");
            }
            for d in column(&tight, "surr_cost_delta") {
                assert!(d <= 0.0, "a recovery step must not raise the cost surrogate: {d}");
            }
        } else {
            let (lt, ll) = (column(&tight, "lambda"), column(&loose, "lambda"));
            assert!(lt[0] > 1.0 && lt[1] > lt[0], "{algo}: lambda must grow above the limit: {lt:?}");
            assert!(ll[0] < 1.0 && ll[1] < ll[0], "{algo}: lambda must shrink below the limit: {ll:?}");
            for path in [&tight, &loose] {
                for (before, after) in column(path, "loss_pi").iter().zip(column(path, "loss_pi_after")) {
                    assert!(after <= *before, "{algo}: policy loss {before} -> {after}");
                }
            }
        }
    }
}

#[test]
fn resume_mid_epoch_is_bit_identical_to_an_uninterrupted_run() {
    let dir = TempDir::new("resume");
    for algo in METHODS {
        // Two-episode epochs: the checkpoint after episode 1 falls mid-epoch.
        let cfg = dir.file(&format!("{algo}.json"), tiny(algo, 2.0, 600));
        let full = dir.path().join(format!("{algo}_full"));
        assert_eq!(run_train(&opts(algo, &full, &cfg, 3, 100)).unwrap(), 3);
        let part = dir.path().join(format!("{algo}_part"));
        assert_eq!(run_train(&opts(algo, &part, &cfg, 1, 1)).unwrap(), 1);
        let ck = checkpoint::load(&part.join("checkpoint.safetensors")).unwrap();
        assert_eq!(ck.meta.state["rollout_steps"], 300, "{algo}: the epoch's first episode is in the checkpoint");
        assert_eq!(ck.tensor("rollout.obs", &[300, 10]).unwrap().dtype(), DType::F32);
        let mut o = opts(algo, &part, &cfg, 3, 1);
        o.resume = true;
        assert_eq!(run_train(&o).unwrap(), 3);
        assert_eq!(non_timing(&full.join("progress.csv")), non_timing(&part.join("progress.csv")), "{algo}");
        let (a, b) = (full.join("checkpoint.safetensors"), part.join("checkpoint.safetensors"));
        assert_eq!(checkpoint_bits(&a), checkpoint_bits(&b), "{algo}: checkpoints differ");
        let (ca, cb) = (checkpoint::load(&a).unwrap(), checkpoint::load(&b).unwrap());
        for key in ["rng", "actor", "updates", "total_steps", "rollout_steps"] {
            assert_eq!(ca.meta.state[key], cb.meta.state[key], "{algo}: state {key}");
        }
    }
}

#[test]
fn checkpoint_names_eval_and_act() {
    let dir = TempDir::new("checkpoint");
    let csv = train(&dir, "ppo-lag", "run", 2.0, 1);
    let path = csv.with_file_name("checkpoint.safetensors");
    let ck = checkpoint::load(&path).unwrap();
    assert_eq!((ck.meta.algo.as_str(), ck.meta.env.as_str(), ck.meta.episode), ("ppo-lag", "car-following", 1));
    for (name, shape) in [
        ("pi.linear1.weight", vec![8, 10]),
        ("pi.linear1.bias", vec![8]),
        ("pi.linear2.weight", vec![1, 8]),
        ("pi.log_std", vec![1]),
        ("v.linear2.weight", vec![1, 8]),
        ("vc.linear1.weight", vec![8, 10]),
        ("optim.v.linear1.weight.exp_avg", vec![8, 10]),
        ("optim.vc.linear2.bias.exp_avg_sq", vec![1]),
        ("optim.pi.log_std.exp_avg", vec![1]),
    ] {
        assert_eq!(ck.tensor(name, &shape).unwrap().dtype(), DType::F32, "{name}");
    }
    // The normaliser's statistics of the 300 observed steps (and the reset).
    assert_eq!(ck.tensor("obs_norm.count", &[1]).unwrap().to_vec1::<i64>().unwrap(), vec![301]);
    for name in ["obs_norm.mean", "obs_norm.sumsq"] {
        assert_eq!(ck.tensor(name, &[10]).unwrap().dtype(), DType::F64, "{name}");
    }
    assert!(ck.get("rollout.obs").is_none(), "a finished epoch leaves no rollout");
    assert!(ck.meta.state["actor"]["penalty"]["xi"].is_f64());

    // `act` is the policy mean (clipped) of the normalised observation,
    // recomputed here from the tensors.
    let policy = DiagGaussianPolicy::new(10, 1, &[8], 0.0, Init::XavierUniform { gain: 1.0 }, &mut seeded(0)).unwrap();
    policy.import("test", &ck.group("pi")).unwrap();
    let mut norm = ObsNormalizer::new(10, true, 5.0).unwrap();
    norm.import("test", &ck.group("obs_norm")).unwrap();
    let obs = [0.42, 0.1, 0.34, 0.1, 0.26, 0.1, 0.18, 0.1, 0.1, 0.1];
    let (mean, std) = (norm.mean().to_vec(), norm.std());
    let normalised: Vec<f32> = (0..10).map(|i| ((obs[i] - mean[i]) / std[i]).clamp(-5.0, 5.0) as f32).collect();
    let o = Tensor::from_vec(normalised, (1, 10), &Device::Cpu).unwrap();
    let mean = policy.mean_net().forward(&o).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()[0] as f64;
    assert_eq!(act(&path, &obs).unwrap(), vec![mean.clamp(-3.0, 3.0)]);

    let mut out = Vec::new();
    let summary = evaluate(&path, 2, 0, false, &mut out).unwrap();
    assert_eq!(String::from_utf8(out).unwrap().lines().count(), 2);
    assert!(summary["summary"]["reward_mean"].as_f64().unwrap().is_finite());
}

#[test]
fn controller_clips_actions_to_the_box() {
    single_threaded();
    let policy = DiagGaussianPolicy::new(2, 1, &[3], 0.0, Init::XavierUniform { gain: 1.0 }, &mut seeded(0)).unwrap();
    let mut group = BTreeMap::new();
    for (n, v) in policy.named_vars() {
        let t = if n == "linear2.bias" { Tensor::new(&[10.0f32], &Device::Cpu).unwrap() } else { v.as_tensor().copy().unwrap() };
        group.insert(n, t);
    }
    policy.import("test", &group).unwrap();
    let mut c = OnPolicyController::new(policy, ObsNormalizer::new(2, false, 5.0).unwrap(), vec![-3.0], vec![3.0]).unwrap();
    let mut rng = seeded(1);
    assert_eq!(c.act(&[0.1, 0.2], false, &mut rng).unwrap(), vec![3.0]);
    assert_eq!(c.act(&[0.1, 0.2], true, &mut rng).unwrap(), vec![3.0]);
    assert!(c.act(&[0.1], false, &mut rng).is_err());
}

// ---------------------------------------------------------------------------
// Issue 22: the cost critic and the penalty's effect, with the default nets
// ---------------------------------------------------------------------------

/// `explained_vc` of every update of a default-config run of `algo` (seed 5,
/// `episodes` episodes, `overrides` merged into the config's `core`).
fn cost_critic_fits(dir: &TempDir, algo: &str, name: &str, core: &str, episodes: u64) -> Vec<f64> {
    let cfg = dir.file(&format!("{name}.json"), format!(r#"{{"core": {{{core}}}}}"#));
    let out = dir.path().join(name);
    assert_eq!(run_train(&opts(algo, &out, &cfg, episodes, 100)).unwrap(), episodes);
    column(&out.join("progress.csv"), "explained_vc").into_iter().filter(|v| !v.is_nan()).collect()
}

#[test]
fn the_cost_critic_explains_the_cost_returns_only_on_normalised_observations() {
    // The defect of issue 22, with the settings it was found with: on raw
    // car-following observations (metres / 100, (m/s) / 30: the informative
    // features vary by ~0.01 in an epoch) 80 Adam steps at 1e-3 leave V_c a
    // constant, so GAE's cost advantage keeps only ~25 steps of credit, and
    // the penalised policies drifted into cost. With the defaults (running
    // normalisation, vf_lr 1e-2) V_c follows the cost-to-go from the first
    // epoch on.
    let dir = TempDir::new("cost_critic");
    for algo in METHODS {
        let on = cost_critic_fits(&dir, algo, &format!("{algo}_on"), "", 12);
        let off = cost_critic_fits(&dir, algo, &format!("{algo}_off"), r#""obs_normalize": false, "vf_lr": 1e-3"#, 12);
        assert_eq!((on.len(), off.len()), (3, 3), "{algo}: three 1200-step epochs");
        assert!(on.iter().all(|&e| e > 0.3), "{algo}: normalised, V_c explains the cost returns: {on:?}");
        assert!(off.iter().all(|&e| e < 0.05), "{algo}: raw observations, V_c explains nothing: {off:?}");
    }
}

#[test]
fn a_penalty_of_100_ends_with_less_cost_than_none() {
    // The check of issue 22: with lambda held near 100, PPO-Lag and TRPO-Lag
    // must end far below the cost they reach with lambda near 0 (the
    // action-penalty optimum u ~ 0 costs ~200 per episode; u = -0.5 costs 0).
    // Before the fix both ended *above* their lambda-0 runs. Default nets and
    // epochs (1200 steps), seed 5, 80 episodes; measured with `nlbac train
    // --seed 5 --episodes 80`: the mean safety cost of episodes 60-79 is 12
    // (PPO-Lag) and 9 (TRPO-Lag) with lambda = 100, against 167 and 131 with
    // lambda = 1e-6.
    let dir = TempDir::new("penalty_100");
    let last_cost = |algo: &str, penalty: f64| -> f64 {
        let name = format!("{algo}_{penalty}");
        let cfg = dir.file(&format!("{name}.json"), format!(r#"{{"penalty": {{"init": {penalty}, "lr": 0.05}}}}"#));
        let out = dir.path().join(&name);
        assert_eq!(run_train(&opts(algo, &out, &cfg, 80, 100)).unwrap(), 80);
        let cost = column(&out.join("progress.csv"), "safety_cost");
        cost[60..].iter().sum::<f64>() / 20.0
    };
    for algo in ["ppo-lag", "trpo-lag"] {
        let (high, none) = (last_cost(algo, 100.0), last_cost(algo, 1e-6));
        assert!(high < 0.5 * none, "{algo}: cost per episode over episodes 60-79, lambda 100: {high}, lambda ~0: {none}");
    }
}

#[test]
fn a_checkpoint_from_before_the_normaliser_acts_on_raw_observations() {
    // The seed-0 PPO-Lag checkpoint shared before issue 22 (its config has no
    // `obs_normalize`, the file no `obs_norm.*`): it loads with the
    // normaliser off, and `act` is its policy mean on the raw observation.
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/ppo_lag_before_issue22.safetensors");
    let ck = checkpoint::load(&path).unwrap();
    assert!(ck.get("obs_norm.count").is_none() && ck.meta.config["core"].get("obs_normalize").is_none());
    let policy = DiagGaussianPolicy::new(10, 1, &[64, 64], 0.0, Init::XavierUniform { gain: 1.0 }, &mut seeded(0)).unwrap();
    policy.import("test", &ck.group("pi")).unwrap();
    let obs = [0.42, 0.1, 0.34, 0.1, 0.26, 0.1, 0.18, 0.1, 0.1, 0.1];
    let o = Tensor::from_vec(obs.iter().map(|&v| v as f32).collect::<Vec<_>>(), (1, 10), &Device::Cpu).unwrap();
    let mean = policy.mean_net().forward(&o).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()[0] as f64;
    assert_eq!(act(&path, &obs).unwrap(), vec![mean.clamp(-3.0, 3.0)]);
    let mut out = Vec::new();
    assert!(evaluate(&path, 1, 0, false, &mut out).unwrap()["summary"]["violations_mean"].as_f64().unwrap().is_finite());
}
