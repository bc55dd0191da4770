//! MBPPO-Lagrangian (`nlbac::algo::mbppo_lag`) and its dynamics ensemble
//! (`nlbac::model::ensemble`): closed-form signals equal `step`'s on real
//! transitions; the ensemble fits a known linear system, its batched forward
//! equals the per-member forward, early stopping stops and the elites are
//! the lowest holdout MSEs; and short `nlbac train` runs (tiny nets, one- or
//! two-episode epochs) are deterministic, write the common columns, resume
//! bit for bit, checkpoint the ensemble with its scaler, evaluate, and reject
//! bad configs by name.

mod common;
use common::{checkpoint_bits as bits, column_f64 as column, read_csv, single_threaded, train_options, TempDir};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use nlbac::algo::mbppo_lag::imagine::{EnvPool, Imagined};
use nlbac::algo::mbppo_lag::run::improved_count;
use nlbac::algo::registry::{resolve_config, ALGOS};
use nlbac::checkpoint;
use nlbac::cli::eval::evaluate;
use nlbac::cli::train::{run_train, TrainOptions};
use nlbac::env::{make_env, make_signals};
use nlbac::model::{select_elites, EarlyStopping, Ensemble, EnsembleConfig, Members};
use nlbac::rng::seeded;
use rand::Rng;

const TIMING: [&str; 2] = ["updates_per_second", "wall_seconds"];
/// Columns holding wall times (differ between identical runs).
const SECONDS: [&str; 5] = ["wall_seconds", "updates_per_second", "model_fit_seconds", "imagine_seconds", "update_seconds"];
const COMMON: [&str; 10] = ["episode", "steps", "total_steps", "updates", "reward", "violations", "safety_cost", "lyapunov_cost", "reached", "backup_steps"];

// ---------------------------------------------------------------------------
// Signals of a transition
// ---------------------------------------------------------------------------

#[test]
fn closed_form_signals_equal_what_step_returns_on_real_transitions() {
    let mut env = make_env("car-following").unwrap();
    let sig = make_signals("car-following").unwrap();
    let mut rng = seeded(3);
    let (mut violated, mut reached, mut steps) = (0, 0, 0);
    for episode in 0..6 {
        env.reset(&mut rng).unwrap();
        loop {
            // Alternate strategies so that gaps close (violations) and pass 9.5 (goal).
            let u = match episode % 3 {
                0 => rng.random_range(-3.0..3.0),
                1 => 3.0,
                _ => -3.0,
            };
            let before = env.state().to_vec();
            let step = env.step(&[u]).unwrap();
            let s = sig.signals(&before, &[u], &step.state).unwrap();
            assert_eq!(s.reward.to_bits(), step.reward.to_bits());
            assert_eq!(s.safety_cost.to_bits(), step.safety_cost.to_bits());
            assert_eq!(s.lyapunov_cost.to_bits(), step.lyapunov_cost.to_bits());
            assert_eq!((s.violations, s.reached), (step.violations, step.reached));
            violated += (step.violations > 0) as usize;
            reached += step.reached as usize;
            steps += 1;
            if step.done {
                break;
            }
        }
    }
    assert!(violated > 10 && reached > 10 && violated < steps, "the episodes must cover violations ({violated}) and the goal ({reached})");
    assert!(sig.signals(&[0.0; 9], &[0.0], &[0.0; 10]).is_err(), "a short state is an error");
    let err = sig.signals(&[0.0; 10], &[f64::NAN], &[0.0; 10]).unwrap_err().to_string();
    assert!(err.contains("action"), "{err}");
}

// ---------------------------------------------------------------------------
// The ensemble
// ---------------------------------------------------------------------------

fn small(members: usize, elites: usize, hidden: usize, max_epochs: usize) -> EnsembleConfig {
    EnsembleConfig {
        members,
        elites,
        hidden: vec![hidden, hidden],
        weight_decay: vec![0.0, 0.0, 0.0],
        max_epochs_per_fit: max_epochs,
        ..EnsembleConfig::default()
    }
}

#[test]
fn a_single_member_fits_a_known_linear_system() {
    single_threaded();
    let mut rng = seeded(1);
    // y = A x + b, x in R^3, y in R^2, inputs far from standardised (the scaler must handle it).
    let a = [[0.5, -1.0, 0.25], [2.0, 0.0, -0.5]];
    let b = [0.1, -0.2];
    let n = 3000;
    let x: Vec<f32> = (0..n * 3).map(|i| rng.random_range(-1.0..1.0f32) * [10.0, 1.0, 0.1][i % 3] + 5.0).collect();
    let mut y: Vec<f32> = Vec::with_capacity(n * 2);
    for r in 0..n {
        for j in 0..2 {
            y.push(((0..3).map(|k| a[j][k] * x[r * 3 + k] as f64).sum::<f64>() + b[j]) as f32);
        }
    }
    let var_y = {
        let m = y.iter().map(|&v| v as f64).sum::<f64>() / y.len() as f64;
        y.iter().map(|&v| (v as f64 - m).powi(2)).sum::<f64>() / y.len() as f64
    };
    let cfg = EnsembleConfig { patience: 20, ..small(1, 1, 32, 150) };
    let mut model = Ensemble::new(&cfg, 3, 2, &mut rng).unwrap();
    let rep = model.fit(&x, &y, &mut rng).unwrap();
    assert_eq!((rep.train_rows, rep.holdout_rows), (2400, 600));
    assert!(rep.holdout_mse[0] < 1e-2 * var_y, "holdout MSE {} vs target variance {var_y}", rep.holdout_mse[0]);
    // The scaler was fit on the training split: means near 5, stds near 10/sqrt(3), ...
    assert!((model.scaler().mean[0] - 5.0).abs() < 0.5 && (model.scaler().std[0] - 5.77).abs() < 0.3, "{:?}", model.scaler());
    // Fresh points: the mean prediction (noise-free: the learned variance is tiny) is close.
    let q = [7.0f32, 4.5, 5.05];
    let want: Vec<f64> = (0..2).map(|j| (0..3).map(|k| a[j][k] * q[k] as f64).sum::<f64>() + b[j]).collect();
    let got = model.sample(&q, Members::Fixed(&[0]), &mut rng).unwrap();
    for j in 0..2 {
        assert!((got[j] as f64 - want[j]).abs() < 0.15, "prediction {got:?} vs {want:?}");
    }
}

#[test]
fn scaled_targets_resolve_a_target_dimension_orders_of_magnitude_smaller() {
    single_threaded();
    // y0 = x0 (std ~0.58), y1 = 1e-3 x1 (std ~5.8e-4): the unscaled loss
    // cannot see errors in y1 below the noise floor exp(min_logvar / 2) = 6.7e-3.
    let mut rng = seeded(11);
    let n = 3000;
    let x: Vec<f32> = (0..n * 2).map(|_| rng.random_range(-1.0..1.0f32)).collect();
    let y: Vec<f32> = (0..n).flat_map(|r| [x[2 * r], 1e-3 * x[2 * r + 1]]).collect();
    let fit = |scale_targets: bool| {
        let cfg = EnsembleConfig { patience: 20, scale_targets, ..small(1, 1, 32, 100) };
        let mut rng = seeded(12);
        let mut model = Ensemble::new(&cfg, 2, 2, &mut rng).unwrap();
        let rep = model.fit(&x, &y, &mut rng).unwrap();
        // Mean-only error of y1 on fresh points, in target units.
        let q: Vec<f32> = (0..200 * 2).map(|_| rng.random_range(-0.9..0.9f32)).collect();
        let (mu, _) = model
            .forward_member(0, &{
                let mut rows = q.clone();
                rows.chunks_mut(2).for_each(|r| model.scaler().apply(r));
                Tensor::from_vec(rows, (200, 2), &Device::Cpu).unwrap()
            })
            .unwrap();
        let mu = mu.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let ts = model.target_scaler().clone();
        let err1 = (0..200).map(|r| ((ts.mean[1] + ts.std[1] * mu[2 * r + 1]) as f64 - 1e-3 * q[2 * r + 1] as f64).powi(2)).sum::<f64>() / 200.0;
        let sample = model.sample(&q[..2], Members::Fixed(&[0]), &mut rng).unwrap();
        let sample_err = [(sample[0] - q[0]).abs(), (sample[1] - 1e-3 * q[1]).abs()];
        (rep.holdout_mse[0], err1.sqrt(), ts, sample_err)
    };
    let (mse_raw, err_raw, ts_raw, _) = fit(false);
    let (mse_scaled, err_scaled, ts, sample_err) = fit(true);
    assert_eq!(ts_raw, nlbac::model::Scaler::identity(2), "off: no target scaling");
    assert!((ts.std[0] - 0.577).abs() < 0.03 && (ts.std[1] - 5.77e-4).abs() < 3e-5, "fitted target scales {ts:?}");
    assert!(err_scaled < 0.2 * err_raw && err_scaled < 1e-4, "y1 rms error: scaled {err_scaled:e}, unscaled {err_raw:e}");
    assert!(mse_scaled.is_finite() && mse_raw.is_finite() && mse_scaled < mse_raw, "holdout MSE in target units: {mse_scaled:e} vs {mse_raw:e}");
    // Samples come back in target units: within 5 of the largest standard
    // deviations the bounds allow (exp(0.5 / 2) target stds) of the truth.
    assert!(sample_err[0] < 5.0 * 1.29 * 0.577 && sample_err[1] < 5.0 * 1.29 * 5.8e-4, "sample errors {sample_err:?}");
}

#[test]
fn the_batched_forward_equals_the_per_member_forward_and_bounds_the_log_variance() {
    single_threaded();
    let mut rng = seeded(2);
    let cfg = EnsembleConfig { hidden: vec![16, 16, 16], weight_decay: vec![1e-4; 4], ..small(5, 3, 16, 1) };
    let model = Ensemble::new(&cfg, 4, 3, &mut rng).unwrap();
    let (e, b) = (5, 7);
    // Large inputs push the raw log-variance far past both bounds.
    let x: Vec<f32> = (0..e * b * 4).map(|_| rng.random_range(-3000.0..3000.0f32)).collect();
    let xt = Tensor::from_vec(x.clone(), (e, b, 4), &Device::Cpu).unwrap();
    let (mu, lv) = model.forward(&xt).unwrap();
    assert_eq!(mu.dims(), &[e, b, 3]);
    for k in 0..e {
        let xk = xt.get(k).unwrap();
        let (mk, lk) = model.forward_member(k, &xk).unwrap();
        for (batched, single) in [(&mu, &mk), (&lv, &lk)] {
            let p = batched.get(k).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let q = single.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            for (u, v) in p.iter().zip(&q) {
                assert!((u - v).abs() <= 1e-5 * (1.0 + v.abs()), "member {k}: {u} vs {v}");
            }
        }
    }
    let lvs = lv.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    // Soft bounds: the upper one can be exceeded by softplus's tail, log(1 + e^-(0.5 + 10)) = 2.8e-5.
    assert!(lvs.iter().all(|&v| (-10.0..=0.5 + 3e-5).contains(&v)), "log-variance out of the soft bounds");
    assert!(lvs.iter().any(|&v| v > 0.45) && lvs.iter().any(|&v| v < -9.9), "inputs this large reach both bounds' regions: {lvs:?}");
    assert!(model.forward(&Tensor::zeros((4, b, 4), DType::F32, &Device::Cpu).unwrap()).is_err(), "wrong member count");
}

#[test]
fn early_stopping_stops_after_more_than_patience_epochs_without_relative_improvement() {
    let mut s = EarlyStopping::new(2, 2, 0.01);
    assert!(!s.update(&[1.0, 1.0])); // first epoch always improves
    assert!(!s.update(&[0.995, 0.999])); // < 1 %: no improvement (1)
    assert!(!s.update(&[0.98, 1.0])); // member 0 improves by 2 %: reset
    assert!(!s.update(&[0.979, 0.995])); // (1)
    assert!(!s.update(&[0.979, 0.995])); // (2)
    assert!(s.update(&[0.979, 0.995]), "the third epoch without improvement exceeds patience 2");

    // A fit on pure noise stops by the rule long before its cap.
    single_threaded();
    let mut rng = seeded(4);
    let x: Vec<f32> = (0..500 * 2).map(|_| rng.random_range(-1.0..1.0f32)).collect();
    let y: Vec<f32> = (0..500).map(|_| rng.random_range(-1.0..1.0f32)).collect();
    let mut model = Ensemble::new(&small(2, 1, 8, 500), 2, 1, &mut rng).unwrap();
    let rep = model.fit(&x, &y, &mut rng).unwrap();
    assert!(rep.stopped_early && rep.epochs >= 6 && rep.epochs < 500, "{rep:?}");
    // With a cap below that, the cap ends it.
    let mut capped = Ensemble::new(&small(2, 1, 8, 3), 2, 1, &mut rng).unwrap();
    let rep = capped.fit(&x, &y, &mut rng).unwrap();
    assert!(!rep.stopped_early && rep.epochs == 3, "{rep:?}");
}

#[test]
fn elites_are_the_members_with_the_lowest_holdout_mse() {
    assert_eq!(select_elites(&[0.5, 0.1, 0.3, 0.2, 0.9], 3), vec![1, 3, 2]);
    assert_eq!(select_elites(&[0.2, 0.2, 0.1], 2), vec![2, 0], "ties go to the lower index");
    single_threaded();
    let mut rng = seeded(5);
    let x: Vec<f32> = (0..400 * 2).map(|_| rng.random_range(-1.0..1.0f32)).collect();
    let y: Vec<f32> = (0..400).map(|r| x[2 * r] - 0.5 * x[2 * r + 1]).collect();
    let mut model = Ensemble::new(&small(6, 4, 8, 4), 2, 1, &mut rng).unwrap();
    let rep = model.fit(&x, &y, &mut rng).unwrap();
    let mut sorted = rep.holdout_mse.clone();
    sorted.sort_by(f64::total_cmp);
    assert_eq!(rep.elites.len(), 4);
    assert_eq!(model.elites(), rep.elites.as_slice());
    for (i, &k) in rep.elites.iter().enumerate() {
        assert_eq!(rep.holdout_mse[k], sorted[i], "elite {i} is member {k}");
    }
    assert!(rep.holdout_mse.windows(2).any(|w| w[0] != w[1]), "members differ");
}

#[test]
fn ensemble_rejects_bad_data_by_name() {
    let mut rng = seeded(6);
    let mut model = Ensemble::new(&small(2, 1, 4, 2), 2, 1, &mut rng).unwrap();
    let e = model.fit(&[1.0, 2.0, 3.0], &[1.0], &mut rng).unwrap_err().to_string();
    assert!(e.contains("inputs"), "{e}");
    let e = model.fit(&[1.0, f32::NAN, 3.0, 4.0], &[1.0, 2.0], &mut rng).unwrap_err().to_string();
    assert!(e.contains("row 0 feature 1"), "{e}");
    let e = Ensemble::new(&EnsembleConfig { weight_decay: vec![1e-4], ..EnsembleConfig::default() }, 2, 1, &mut rng).err().unwrap().to_string();
    assert!(e.contains("weight_decay"), "{e}");
}

fn validation(returns: &[f64], cut: &[bool]) -> Imagined {
    let n = returns.len();
    Imagined { returns: returns.to_vec(), costs: vec![0.0; n], violations: vec![0.0; n], cut: cut.to_vec() }
}

#[test]
fn validation_counts_strict_improvements_member_by_member() {
    let none = [false; 6];
    let count = |new: &[f64], old: &[f64]| improved_count(&validation(new, &none), &validation(old, &none));
    assert_eq!(count(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], &[0.0, 2.0, 4.0, 3.0, 5.5, 5.0]), 3);
    assert_eq!(count(&[1.0; 6], &[1.0; 6]), 0);
    // A cut rollout never improves; a complete one improves on a cut one,
    // whatever the partial return.
    let new = validation(&[5.0, 5.0, 5.0, -9.0], &[true, false, false, false]);
    let old = validation(&[0.0, 0.0, 9.0, -1.0], &[false, false, false, true]);
    assert_eq!(improved_count(&new, &old), 2, "members 1 (higher) and 3 (previous cut)");
    assert_eq!(new.complete_mean(&new.returns), (5.0 + 5.0 - 9.0) / 3.0);
    assert_eq!(new.cut_fraction(), 0.25);
    assert!(validation(&[1.0], &[true]).complete_mean(&[1.0]).is_nan(), "no complete rollout: no mean");
}

#[test]
fn env_pool_state_box_spans_states_and_next_states_with_the_margin() {
    use nlbac::algo::on_policy::run::RealTransition;
    let mut env = make_env("unicycle").unwrap();
    let mut pool = EnvPool::new(env.spec().state_dim, env.spec().act_dim);
    assert!(pool.state_box(0.1).is_none(), "an empty pool has no box");
    let mut rng = seeded(1);
    env.reset(&mut rng).unwrap();
    let mut seen: Vec<Vec<f64>> = vec![env.state().to_vec()];
    for k in 0..20 {
        let state = env.state().to_vec();
        let action = vec![1.0, if k < 10 { 0.5 } else { -0.5 }];
        let step = env.step(&action).unwrap();
        seen.push(step.state.clone());
        pool.push(&RealTransition { state: &state, action: &action, time: 0.0, step: &step }).unwrap();
    }
    let tight = pool.state_box(0.0).unwrap();
    let wide = pool.state_box(0.5).unwrap();
    for j in 0..tight.low.len() {
        let lo = seen.iter().map(|s| s[j]).fold(f64::INFINITY, f64::min);
        let hi = seen.iter().map(|s| s[j]).fold(f64::NEG_INFINITY, f64::max);
        assert_eq!((tight.low[j], tight.high[j]), (lo, hi), "dimension {j}");
        assert_eq!((wide.low[j], wide.high[j]), (lo - 0.5 * (hi - lo), hi + 0.5 * (hi - lo)), "dimension {j}");
    }
    assert!(seen.iter().all(|s| tight.contains(s)));
    let mut out = seen[0].clone();
    out[0] = wide.high[0] + 1e-9;
    assert!(!wide.contains(&out));
    out[0] = f64::NAN;
    assert!(!wide.contains(&out), "a non-finite state is outside");
}

// ---------------------------------------------------------------------------
// Training runs through `nlbac train`
// ---------------------------------------------------------------------------

/// A tiny config: 8-wide nets, a 3-member ensemble, 2 imagined rollouts per update.
fn tiny(real_steps: usize) -> String {
    format!(
        r#"{{"agent": {{"core": {{"epoch_steps": 600, "hidden": [8], "vf_iters": 5}}, "ppo": {{"pi_iters": 5}}}},
            "model": {{"members": 3, "elites": 2, "hidden": [16], "weight_decay": [2.5e-5, 1e-4], "max_epochs_per_fit": 3}},
            "real_steps_per_epoch": {real_steps}, "max_megaiters": 3, "validation_min_improved": 1}}"#
    )
}

fn opts(out: &Path, config: &Path, episodes: u64, checkpoint_every: u64) -> TrainOptions {
    train_options("mbppo-lag", 7, out, config, episodes, checkpoint_every)
}

/// Every row without the columns that measure time (MBPPO-Lag logs three more).
fn non_timing(path: &Path) -> Vec<BTreeMap<String, String>> {
    let (header, rows) = read_csv(path);
    rows.iter().map(|r| header.iter().zip(r).filter(|(h, _)| !SECONDS.contains(&h.as_str())).map(|(h, v)| (h.clone(), v.clone())).collect()).collect()
}

fn train(dir: &TempDir, name: &str, real_steps: usize, episodes: u64) -> PathBuf {
    let cfg = dir.file(&format!("{name}.json"), tiny(real_steps));
    let out = dir.path().join(name);
    assert_eq!(run_train(&opts(&out, &cfg, episodes, 100)).unwrap(), episodes);
    out
}

#[test]
fn registry_knows_mbppo_lag_with_its_defaults() {
    assert!(ALGOS.contains(&"mbppo-lag"));
    let v = resolve_config("mbppo-lag", "car-following", None).unwrap();
    assert_eq!(v["model"]["members"], 8);
    assert_eq!(v["model"]["elites"], 6);
    assert_eq!(v["model"]["weight_decay"].as_array().unwrap().len(), 5);
    assert_eq!(v["agent"]["ppo"]["clip_ratio"], 0.1);
    assert_eq!(v["agent"]["core"]["cost_limit"], 2.0);
    assert_eq!(v["horizon"], 300);
    assert_eq!(v["validation_min_improved"], 4);
}

#[test]
fn a_nested_section_given_in_part_keeps_the_parents_defaults() {
    // `{"agent": {"core": {...}}}` once replaced MBPPO-Lag's whole agent by
    // PPO-Lag's defaults (epoch 1200, clip 0.2, lambda_0 = 1): a config file
    // now overrides only the keys it names, at every depth.
    let dir = TempDir::new("nested_config");
    let defaults = resolve_config("mbppo-lag", "car-following", None).unwrap();
    let p = dir.file("old_value_fit.json", r#"{"agent": {"core": {"obs_normalize": false, "vf_lr": 1e-3}}}"#);
    let v = resolve_config("mbppo-lag", "car-following", Some(&p)).unwrap();
    assert_eq!((v["agent"]["core"]["obs_normalize"].clone(), v["agent"]["core"]["vf_lr"].clone()), (false.into(), 1e-3.into()));
    let mut expected = defaults.clone();
    expected["agent"]["core"]["obs_normalize"] = false.into();
    expected["agent"]["core"]["vf_lr"] = 1e-3.into();
    assert_eq!(v, expected, "every other key keeps MBPPO-Lag's default");
    assert_eq!(v["agent"]["core"]["epoch_steps"], 6000);
    // Arrays and scalars replace the default; typos and non-objects are errors.
    let p = dir.file("widths.json", r#"{"agent": {"core": {"hidden": [16]}}}"#);
    assert_eq!(resolve_config("mbppo-lag", "car-following", Some(&p)).unwrap()["agent"]["core"]["hidden"], serde_json::json!([16]));
    let p = dir.file("typo.json", r#"{"agent": {"core": {"vf_rl": 1e-3}}}"#);
    assert!(resolve_config("mbppo-lag", "car-following", Some(&p)).unwrap_err().to_string().contains("vf_rl"));
    let p = dir.file("array.json", "[]");
    let err = resolve_config("ppo-lag", "car-following", Some(&p)).unwrap_err().to_string();
    assert!(err.contains("JSON object"), "{err}");
}

#[test]
fn configs_name_typos_and_bad_values() {
    let dir = TempDir::new("configs");
    for (text, needle) in [
        (r#"{"modle": {}}"#, "modle"),
        (r#"{"model": {"elites": 9}}"#, "model.elites"),
        (r#"{"model": {"hidden": [64], "weight_decay": [1e-4]}}"#, "model.weight_decay"),
        (r#"{"horizon": 280}"#, "agent.core.epoch_steps"),
        (r#"{"validation_min_improved": 7}"#, "validation_min_improved"),
        (r#"{"agent": {"ppo": {"clip_ratio": 2.0}}}"#, "agent.ppo.clip_ratio"),
        (r#"{"time_input": "tau"}"#, "tau"),
        (r#"{"domain_margin": -0.1}"#, "domain_margin"),
    ] {
        let p = dir.file("c.json", text);
        let e = resolve_config("mbppo-lag", "car-following", Some(&p)).unwrap_err().to_string();
        assert!(e.contains(needle), "{text}: {e}");
    }
    let p = dir.file("c.json", r#"{"real_steps_per_epoch": 450}"#);
    let e = run_train(&opts(&dir.path().join("bad"), &p, 1, 1)).unwrap_err().to_string();
    assert!(e.contains("real_steps_per_epoch"), "{e}");
}

#[test]
fn smoke_runs_are_deterministic_and_write_the_common_columns() {
    let dir = TempDir::new("smoke");
    let a = train(&dir, "a", 300, 2).join("progress.csv");
    let b = train(&dir, "b", 300, 2).join("progress.csv");
    assert_eq!(non_timing(&a), non_timing(&b), "same seed and config, same numbers");
    let (header, _) = read_csv(&a);
    assert_eq!(&header[..10], &COMMON);
    assert_eq!(&header[header.len() - 2..], &TIMING);
    assert_eq!(column(&a, "model_rows"), vec![300.0, 600.0], "the pool grows by every real step");
    let megaiters = column(&a, "megaiters");
    let updates = column(&a, "updates");
    assert!(megaiters.iter().all(|&m| (1.0..=3.0).contains(&m)), "{megaiters:?}");
    assert_eq!(updates, vec![megaiters[0], megaiters[0] + megaiters[1]]);
    for (i, (&rev, &imp)) in column(&a, "reverted").iter().zip(&column(&a, "validation_improved")).enumerate() {
        if rev == 1.0 {
            assert!(imp < 1.0, "epoch {i}: reverted with {imp} of 2 improved");
        }
    }
    assert!(column(&a, "model_holdout_mse").iter().all(|v| v.is_finite() && *v > 0.0));
    assert!(column(&a, "model_epochs").iter().all(|&e| e == 3.0), "tiny cap of 3 epochs");
    assert!(column(&a, "epoch_cost").iter().all(|v| v.is_finite() && *v >= 0.0));
}

#[test]
fn resume_mid_epoch_is_bit_identical_to_an_uninterrupted_run() {
    let dir = TempDir::new("resume");
    let cfg = dir.file("cfg.json", tiny(600));
    let full = dir.path().join("full");
    assert_eq!(run_train(&opts(&full, &cfg, 3, 100)).unwrap(), 3);
    let part = dir.path().join("part");
    assert_eq!(run_train(&opts(&part, &cfg, 1, 1)).unwrap(), 1);
    let ck = checkpoint::load(&part.join("checkpoint.safetensors")).unwrap();
    assert_eq!(ck.meta.state["rollout_steps"], 300, "the epoch's first episode is in the checkpoint");
    assert_eq!(ck.meta.state["pool_rows"], 300);
    let mut o = opts(&part, &cfg, 3, 1);
    o.resume = true;
    assert_eq!(run_train(&o).unwrap(), 3);
    assert_eq!(non_timing(&full.join("progress.csv")), non_timing(&part.join("progress.csv")));
    let (a, b) = (full.join("checkpoint.safetensors"), part.join("checkpoint.safetensors"));
    assert_eq!(bits(&a), bits(&b), "checkpoints differ");
    let (ca, cb) = (checkpoint::load(&a).unwrap(), checkpoint::load(&b).unwrap());
    for key in ["rng", "actor", "model", "updates", "outer_epochs", "total_steps", "pool_rows"] {
        assert_eq!(ca.meta.state[key], cb.meta.state[key], "state {key}");
    }
}

#[test]
fn checkpoint_holds_the_ensemble_and_its_scaler_and_eval_works() {
    let dir = TempDir::new("checkpoint");
    let out = train(&dir, "run", 300, 1);
    let path = out.join("checkpoint.safetensors");
    let ck = checkpoint::load(&path).unwrap();
    assert_eq!((ck.meta.algo.as_str(), ck.meta.episode), ("mbppo-lag", 1));
    for (name, shape) in [
        ("pi.linear1.weight", vec![8, 10]),
        ("v.linear1.weight", vec![8, 10]),
        ("model.layer0.weight", vec![3, 12, 16]),
        ("model.layer0.bias", vec![3, 1, 16]),
        ("model.layer1.weight", vec![3, 16, 20]),
        ("model.scaler.mean", vec![12]),
        ("model.scaler.std", vec![12]),
        ("model_optim.layer0.weight.exp_avg", vec![3, 12, 16]),
        ("optim.pi.log_std.exp_avg", vec![1]),
    ] {
        assert_eq!(ck.tensor(name, &shape).unwrap().dtype(), DType::F32, "{name}");
    }
    for (name, shape) in [("pool.state", vec![300, 10]), ("pool.next_state", vec![300, 10]), ("pool.action", vec![300, 1]), ("pool.time", vec![300])] {
        assert_eq!(ck.tensor(name, &shape).unwrap().dtype(), DType::F64, "{name}");
    }
    let std = ck.tensor("model.scaler.std", &[12]).unwrap().to_vec1::<f32>().unwrap();
    assert!(std.iter().all(|&s| s > 0.0) && std.iter().any(|&s| s != 1.0), "a fitted scaler: {std:?}");
    assert_eq!(ck.meta.state["model"]["fits"], 1);

    let mut text = Vec::new();
    let summary = evaluate(&path, 2, 0, false, &mut text).unwrap();
    assert!(summary["summary"]["reward_mean"].as_f64().unwrap().is_finite());

    // A corrupt checkpoint (the scaler removed) is refused by resume, naming the tensor.
    let kept: Vec<(String, Tensor)> = ck.names().filter(|n| *n != "model.scaler.std").map(|n| (n.to_string(), ck.get(n).unwrap().clone())).collect();
    checkpoint::save(&path, &ck.meta, &kept).unwrap();
    let mut o = opts(&out, &dir.path().join("run.json"), 2, 1);
    o.resume = true;
    let e = run_train(&o).unwrap_err().to_string();
    assert!(e.contains("model.scaler.std"), "{e}");
}

#[test]
fn a_run_with_scaled_targets_checkpoints_the_target_scaler_and_resumes_bit_for_bit() {
    single_threaded();
    let dir = TempDir::new("scaled");
    let text = tiny(300).replacen(r#""model": {"#, r#""model": {"scale_targets": true, "#, 1).replacen(
        r#""max_megaiters""#,
        r#""domain_margin": 0.1, "max_megaiters""#,
        1,
    );
    let cfg = dir.file("scaled.json", &text);
    let whole = dir.path().join("whole");
    assert_eq!(run_train(&opts(&whole, &cfg, 3, 100)).unwrap(), 3);
    let ck = checkpoint::load(&whole.join("checkpoint.safetensors")).unwrap();
    let std = ck.tensor("model.target_scaler.std", &[10]).unwrap().to_vec1::<f32>().unwrap();
    assert!(std.iter().all(|&s| s > 0.0) && std.iter().any(|&s| s != 1.0), "a fitted target scaler: {std:?}");
    // Interrupted after 1 episode (an outer epoch per episode), resumed to 3.
    let split = dir.path().join("split");
    assert_eq!(run_train(&opts(&split, &cfg, 1, 1)).unwrap(), 1);
    let mut o = opts(&split, &cfg, 3, 1);
    o.resume = true;
    run_train(&o).unwrap();
    assert_eq!(non_timing(&whole.join("progress.csv")), non_timing(&split.join("progress.csv")));
    assert_eq!(bits(&whole.join("checkpoint.safetensors")), bits(&split.join("checkpoint.safetensors")));
    // Without the target scaler the checkpoint is refused, naming it.
    let path = split.join("checkpoint.safetensors");
    let ck = checkpoint::load(&path).unwrap();
    let kept: Vec<(String, Tensor)> = ck.names().filter(|n| *n != "model.target_scaler.mean").map(|n| (n.to_string(), ck.get(n).unwrap().clone())).collect();
    checkpoint::save(&path, &ck.meta, &kept).unwrap();
    let mut o = opts(&split, &cfg, 4, 1);
    o.resume = true;
    let e = run_train(&o).unwrap_err().to_string();
    assert!(e.contains("model.target_scaler.mean"), "{e}");
}

// ---------------------------------------------------------------------------
// Imagined rollouts end at terminal states
// ---------------------------------------------------------------------------

/// Unicycle's signals, with `terminated` forced on the calls numbered in
/// `terminal_calls` (1-based, in the order the rollout asks: step by step,
/// running rows in order).
struct TerminalOnCalls {
    inner: Box<dyn nlbac::env::TransitionSignals>,
    calls: std::cell::Cell<usize>,
    terminal_calls: Vec<usize>,
}

impl nlbac::env::TransitionSignals for TerminalOnCalls {
    fn signals(&self, state: &[f64], action: &[f64], next_state: &[f64]) -> nlbac::Result<nlbac::env::Signals> {
        self.calls.set(self.calls.get() + 1);
        let mut s = self.inner.signals(state, action, next_state)?;
        s.terminated = self.terminal_calls.contains(&self.calls.get());
        Ok(s)
    }
}

/// Three imagined rollouts of horizon 5 on Unicycle: an untrained 8-wide
/// policy (raw observations) in an untrained 2-member ensemble, the
/// rollouts' own noise from seed 4.
struct ImaginedUnicycle {
    env: Box<dyn nlbac::env::Env>,
    spec: nlbac::env::EnvSpec,
    policy: nlbac::nn::gaussian::DiagGaussianPolicy,
    obs_norm: nlbac::nn::normalize::ObsNormalizer,
    model: Ensemble,
}

impl ImaginedUnicycle {
    fn new() -> Self {
        use nlbac::nn::gaussian::DiagGaussianPolicy;
        use nlbac::nn::init::Init;
        use nlbac::nn::normalize::ObsNormalizer;
        single_threaded();
        let env = make_env("unicycle").unwrap();
        let spec = env.spec().clone();
        let mut rng = seeded(3);
        let policy = DiagGaussianPolicy::new(spec.obs_dim, spec.act_dim, &[8], -0.5, Init::XavierUniform { gain: 1.0 }, &mut rng).unwrap();
        let obs_norm = ObsNormalizer::new(spec.obs_dim, false, 5.0).unwrap();
        let model = Ensemble::new(&small(2, 1, 8, 1), spec.state_dim + spec.act_dim, spec.state_dim, &mut rng).unwrap();
        Self { env, spec, policy, obs_norm, model }
    }

    /// The rollouts with `signals` and model domain `domain`: the buffer
    /// they filled and their sums.
    fn run(
        &mut self,
        signals: &dyn nlbac::env::TransitionSignals,
        domain: Option<nlbac::algo::mbppo_lag::imagine::StateBox>,
    ) -> (nlbac::algo::on_policy::buffer::RolloutBuffer, Imagined) {
        use nlbac::algo::mbppo_lag::imagine::Imagination;
        use nlbac::algo::on_policy::buffer::RolloutBuffer;
        use nlbac::algo::on_policy::CostSignal;
        let mut imagination = Imagination {
            env: self.env.as_mut(),
            signals,
            cost_signal: CostSignal::SafetyCost,
            time_input: nlbac::algo::mbppo_lag::TimeInput::None,
            horizon: 5,
            domain,
        };
        let mut buffer = RolloutBuffer::new(self.spec.obs_dim, self.spec.act_dim);
        let sums = imagination.rollouts(&self.policy, &self.obs_norm, &self.model, 3, Members::RandomElite, &mut seeded(4), Some(&mut buffer)).unwrap();
        (buffer, sums)
    }
}

#[test]
fn imagined_paths_end_unbootstrapped_at_terminal_states_and_stop_when_all_have() {
    let mut fixture = ImaginedUnicycle::new();
    // Three rows, horizon 5: row 1 ends at step 0 (call 2), row 2 at step 1
    // (call 5: steps 1 asks rows 0 and 2 only), row 0 runs to the horizon.
    let mut run = |terminal_calls: Vec<usize>| {
        let signals = TerminalOnCalls { inner: make_signals("unicycle").unwrap(), calls: 0.into(), terminal_calls };
        let (buffer, sums) = fixture.run(&signals, None);
        (buffer, sums, signals.calls.get())
    };
    let (buffer, sums, calls) = run(vec![2, 5]);
    let ends: Vec<(usize, bool)> = buffer.paths().iter().map(|p| (p.end, p.bootstrap)).collect();
    assert_eq!(ends, vec![(5, true), (6, false), (8, false)], "path ends (cumulative) and bootstraps");
    assert_eq!(calls, 3 + 2 + 1 + 1 + 1, "ended rows ask for no more signals");
    let returns: Vec<f64> = buffer.path_ranges().iter().map(|&(a, b)| buffer.rewards()[a..b].iter().sum()).collect();
    assert_eq!(returns, sums.returns, "each row's summed reward covers its own path only");
    // Every row ends at step 0: the batch stops after one step.
    let (buffer, _, calls) = run(vec![1, 2, 3]);
    assert_eq!((buffer.len(), calls), (3, 3));
    assert!(buffer.paths().iter().all(|p| !p.bootstrap));
}

#[test]
fn imagined_paths_are_cut_before_they_leave_the_model_domain() {
    use nlbac::algo::mbppo_lag::imagine::StateBox;
    let mut fixture = ImaginedUnicycle::new();
    let signals = make_signals("unicycle").unwrap();
    let state_dim = fixture.spec.state_dim;
    let (free, free_sums) = fixture.run(signals.as_ref(), None);
    assert_eq!(free.len(), 15);
    assert!(free_sums.cut.iter().all(|c| !c));
    // A box that holds every state changes nothing.
    let all = StateBox { low: vec![-1e9; state_dim], high: vec![1e9; state_dim] };
    let (same, same_sums) = fixture.run(signals.as_ref(), Some(all));
    assert_eq!((same.rewards(), same_sums.returns.clone()), (free.rewards(), free_sums.returns.clone()));
    // The box of the reset state alone: every first prediction leaves it, so
    // every rollout is cut before any step is stored.
    fixture.env.reset(&mut seeded(0)).unwrap();
    let s0 = fixture.env.state().to_vec();
    let (none, none_sums) = fixture.run(signals.as_ref(), Some(StateBox { low: s0.clone(), high: s0 }));
    assert_eq!((none.len(), none.paths().len()), (0, 0));
    assert!(none_sums.cut.iter().all(|&c| c));
    assert_eq!(none_sums.returns, vec![0.0; 3], "a cut step adds nothing");
}
