//! The learned barrier certificate (`constraint::LearnedBarrier`, the
//! `learned_barrier` constraint set of Unicycle and PVTOL): the resolved
//! variant settings, the constraint's formula and gradient path, its TD step,
//! and training runs through the common CLI that save and resume bit for bit.

mod common;

use candle_core::{Device, Tensor, Var};
use common::{checkpoint_bits, non_timing, train_options, TempDir};
use nlbac::algo::registry::resolve_config;
use nlbac::buffer::Batch;
use nlbac::constraint::{Constraint, ConstraintBatch, ConstraintKind, LearnedBarrier, LearnedBarrierConfig, LearnedConstraint, LearnedDims, TransitionBatch};
use nlbac::nn::Init;
use nlbac::rng::seeded;
use nlbac::task::unicycle::nlbac::UnicycleStateMap;
use nlbac::task::StateMap;

fn t2(rows: &[&[f32]]) -> Tensor {
    let w = rows[0].len();
    Tensor::from_vec(rows.iter().flat_map(|r| r.iter().copied()).collect::<Vec<f32>>(), (rows.len(), w), &Device::Cpu).unwrap()
}

fn col(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

/// A barrier on 7-wide observations and 2-wide actions with an 8-wide net.
fn barrier(gamma_b: f64) -> LearnedBarrier {
    scaled_barrier(gamma_b, 1.0)
}

fn scaled_barrier(gamma_b: f64, signal_scale: f64) -> LearnedBarrier {
    let mut b = LearnedBarrier::new("learned_barrier", gamma_b, LearnedBarrierConfig { hidden: 8, lr: 1e-2, signal_scale });
    b.initialize(LearnedDims { obs: 7, act: 2 }, Init::XavierUniform { gain: 1.0 }, &mut seeded(3)).unwrap();
    b
}

/// `{"constraints": "learned_barrier"}` brings each task's README settings
/// for the variant; a task without the set, or an unknown set, is a one-line
/// error naming the sets there are.
#[test]
fn the_variant_settings_come_with_the_constraint_set() {
    let dir = TempDir::new("variant");
    let file = dir.file("lb.json", r#"{"constraints": "learned_barrier"}"#);
    let u = resolve_config("nlbac", "unicycle", Some(&file)).unwrap();
    assert_eq!(u["constraints"], "learned_barrier");
    assert_eq!(u["backup_controller"], false);
    assert_eq!(u["lagrangian"]["clf_balancing"], false);
    assert_eq!(u["task"]["gamma_b"], 5.0);
    assert_eq!(u["task"]["backup"]["enabled"], false);
    assert_eq!(u["task"]["learned_barrier"]["hidden"], 256);
    assert_eq!(u["batch_size"], 128, "the task's own defaults stay underneath");
    let p = resolve_config("nlbac", "pvtol", Some(&file)).unwrap();
    assert_eq!(
        (p["backup_controller"].clone(), p["lagrangian"]["clf_balancing"].clone(), p["task"]["gamma_b"].clone()),
        (false.into(), true.into(), 1.0.into())
    );
    assert_eq!(p["node_train_episodes"], 100);
    // The user's config still wins over the variant's settings.
    let own = dir.file("own.json", r#"{"constraints": "learned_barrier", "task": {"gamma_b": 2.0}}"#);
    assert_eq!(resolve_config("nlbac", "unicycle", Some(&own)).unwrap()["task"]["gamma_b"], 2.0);
    // The hand-written set is unchanged: no learned_barrier section, a backup.
    let hw = resolve_config("nlbac", "unicycle", None).unwrap();
    assert_eq!((hw["constraints"].clone(), hw["backup_controller"].clone()), ("hand_written".into(), true.into()));
    assert!(hw["task"].get("learned_barrier").is_none());
    let e = resolve_config("nlbac", "car-following", Some(&file)).unwrap_err().to_string();
    assert!(e.contains("no constraint set \"learned_barrier\"") && e.contains("hand_written") && !e.contains('\n'), "{e}");
    let zero = dir.file("zero.json", r#"{"constraints": "learned_barrier", "task": {"learned_barrier": {"signal_scale": 0.0}}}"#);
    let mut o = train_options("nlbac", 0, &dir.path().join("zero"), &zero, 1, 1);
    o.env = "unicycle".into();
    let e = nlbac::cli::train::run_train(&o).unwrap_err().to_string();
    assert!(e.contains("learned_barrier.signal_scale: must be positive") && !e.contains('\n'), "{e}");
    let typo = dir.file("typo.json", r#"{"constraints": "learned_barier"}"#);
    let e = resolve_config("nlbac", "unicycle", Some(&typo)).unwrap_err().to_string();
    assert!(e.contains("\"learned_barier\"") && e.contains("it has hand_written, learned_barrier"), "{e}");
    // No backup controller with a rule that can hand over is refused when the run starts.
    let clash = dir.file("clash.json", r#"{"constraints": "learned_barrier", "task": {"backup": {"enabled": true}}}"#);
    let mut o = train_options("nlbac", 0, &dir.path().join("clash"), &clash, 1, 1);
    o.env = "unicycle".into();
    let e = nlbac::cli::train::run_train(&o).unwrap_err().to_string();
    assert!(e.contains("backup_controller: false") && e.contains("unicycle_stuck"), "{e}");
}

/// `g = -(B(o'_hat, a') - B(o, a)) - gamma_b B(o, a)`, with the gradient
/// reaching the predicted state (through its observation) and nothing else.
#[test]
fn the_constraint_is_the_discrete_barrier_condition_on_b() {
    let b = barrier(0.7);
    assert_eq!((b.kind(), b.horizon(), b.action_horizon()), (ConstraintKind::Safety, 1, 2));
    assert!(b.learned().is_some());
    let x0 = t2(&[&[-2.0, -2.0, 0.3], &[0.5, 1.0, -2.0]]);
    let x1 = Var::from_tensor(&t2(&[&[-1.9, -2.1, 0.35], &[0.6, 0.9, -2.1]])).unwrap();
    let (a0, a1) = (t2(&[&[1.0, -0.5], &[0.2, 0.3]]), t2(&[&[0.4, 0.1], &[-1.0, 0.8]]));
    let map = UnicycleStateMap;
    let obs0 = map.state_to_obs(&x0).unwrap();
    let batch = ConstraintBatch {
        states: vec![x0.clone(), x1.as_tensor().clone()],
        actions: vec![a0.clone(), a1.clone()],
        obs: Some(obs0.clone()),
        state_map: Some(&map),
        lyapunov_input: None,
        lyapunov: None,
    };
    let g = b.violation(&batch).unwrap();
    let now = col(&b.value(&obs0, &a0).unwrap());
    let next = col(&b.value(&map.state_to_obs(x1.as_tensor()).unwrap(), &a1).unwrap());
    for (r, v) in col(&g).iter().enumerate() {
        let want = -(next[r] - now[r]) - 0.7 * now[r];
        assert!((v - want).abs() < 1e-6, "row {r}: {v} vs {want}");
    }
    let grads = g.sum_all().unwrap().backward().unwrap();
    let gx = col(grads.get(x1.as_tensor()).expect("no gradient reaches the predicted state"));
    assert!(gx.iter().any(|v| *v != 0.0), "{gx:?}");
    for (name, var) in nlbac::nn::Parameterized::named_vars(b.network().unwrap()) {
        assert!(grads.get(var.as_tensor()).is_none(), "the constraint's gradient reaches B's parameter {name}");
    }
    // Without the action at the predicted state the batch is refused, naming it.
    let short = ConstraintBatch { actions: vec![a0], ..batch };
    let e = b.violation(&short).unwrap_err().to_string();
    assert!(e.contains("action at step 1"), "{e}");
}

/// The TD step: the returned loss is `MSE(B(o, a), b + m gamma
/// B_target(o', a'))` before the step; repeated steps on terminal
/// transitions (`m = 0`) fit `B` to the signal (to `signal_scale` times it
/// when scaled); the target moves only by `update_targets`.
#[test]
fn the_td_step_fits_the_barrier_signal() {
    let mut b = barrier(1.0);
    let obs = t2(&[&[0.0, 0.1, 1.0, 0.0, 0.5, 0.5, 0.2], &[1.0, -0.4, 0.0, 1.0, -0.5, 0.5, 0.4]]);
    let next_obs = obs.affine(1.0, 0.05).unwrap();
    let action = t2(&[&[0.5, 0.5], &[-0.5, 1.0]]);
    let signal = t2(&[&[0.0], &[-20.0]]);
    let ones = t2(&[&[1.0], &[1.0]]);
    let mk = |mask: Tensor| Batch {
        obs: obs.clone(),
        action: action.clone(),
        reward: ones.zeros_like().unwrap(),
        lyapunov_cost: ones.zeros_like().unwrap(),
        barrier_signal: signal.clone(),
        lyapunov_input: ones.clone(),
        next_lyapunov_input: ones.clone(),
        next_obs: next_obs.clone(),
        mask,
        t: ones.zeros_like().unwrap(),
        next_t: ones.clone(),
    };
    let live = mk(ones.clone());
    // Values, copied now: exported tensors share the parameters' storage.
    let target_w = |b: &LearnedBarrier| col(&b.export_state().unwrap().into_iter().find(|(n, _)| n == "target.linear1.weight").unwrap().1);
    let target_before = target_w(&b);
    let y: Vec<f32> = {
        let exported = b.export_state().unwrap();
        let target = exported.iter().filter(|(n, _)| n.starts_with("target.")).count();
        assert_eq!(target, 6, "three layers of weights and biases in the target");
        // B_target = B before any step.
        let bt = col(&b.value(&next_obs, &action).unwrap());
        col(&signal).iter().zip(&bt).map(|(s, v)| s + 0.99 * v).collect()
    };
    let pred = col(&b.value(&obs, &action).unwrap());
    let want: f32 = pred.iter().zip(&y).map(|(p, t)| (p - t) * (p - t)).sum::<f32>() / 2.0;
    let tb = TransitionBatch { batch: &live, next_action: &action, gamma: 0.99, update: 0 };
    let got = b.train_step(&tb).unwrap();
    assert!((got - want).abs() <= 1e-5 * want.abs().max(1.0), "{got} vs {want}");
    assert_eq!(target_before, target_w(&b), "a train step moved the target");
    let terminal = mk(ones.zeros_like().unwrap());
    let tb = TransitionBatch { batch: &terminal, next_action: &action, gamma: 0.99, update: 1 };
    for _ in 0..400 {
        b.train_step(&tb).unwrap();
    }
    let fitted = col(&b.value(&obs, &action).unwrap());
    assert!(fitted[0].abs() < 0.5 && (fitted[1] + 20.0).abs() < 0.5, "B(o, a) = {fitted:?}, signal [0, -20]");
    b.update_targets(0.5).unwrap();
    assert_ne!(target_w(&b), target_before, "update_targets left the target in place");
    // `signal_scale` scales the target: the same steps fit s times the signal.
    let mut scaled = scaled_barrier(1.0, 0.005);
    for _ in 0..400 {
        scaled.train_step(&tb).unwrap();
    }
    let fitted = col(&scaled.value(&obs, &action).unwrap());
    assert!(fitted[0].abs() < 0.05 && (fitted[1] + 0.1).abs() < 0.05, "B(o, a) = {fitted:?}, scaled signal [0, -0.1]");
}

/// NLBAC with the learned barrier trains on both tasks through the common
/// CLI (no backup: its losses are never computed), its TD loss is logged,
/// the checkpoint holds its state, and a run resumed after one episode is
/// bit-identical to an uninterrupted one (CSV and every checkpoint tensor).
#[test]
fn learned_barrier_runs_train_save_and_resume_bit_for_bit() {
    let dir = TempDir::new("runs");
    let cfg = dir.file(
        "tiny.json",
        r#"{"constraints": "learned_barrier", "hidden": 16, "batch_size": 32, "start_steps": 150, "updates_per_step": 1,
            "node_batch_cap": 256, "node_field": {"kind": "control_affine", "f_hidden": [16], "g_hidden": [16]},
            "task": {"learned_barrier": {"hidden": 16}}}"#,
    );
    let opts = |env: &str, name: &str, episodes: u64| {
        let mut o = train_options("nlbac", 0, &dir.path().join(name), &cfg, episodes, 1);
        o.env = env.into();
        o
    };
    let straight = opts("unicycle", "straight", 2);
    assert_eq!(nlbac::cli::train::run_train(&straight).unwrap(), 2);
    let mut resumed = opts("unicycle", "resumed", 1);
    nlbac::cli::train::run_train(&resumed).unwrap();
    resumed.episodes = 2;
    resumed.resume = true;
    assert_eq!(nlbac::cli::train::run_train(&resumed).unwrap(), 2);
    let a = non_timing(&straight.out.join("progress.csv"));
    assert_eq!(a, non_timing(&resumed.out.join("progress.csv")), "resumed progress.csv differs");
    let row = &a[1];
    assert!(row["loss_learned_barrier"].parse::<f64>().unwrap().is_finite(), "{row:?}");
    assert!(row["f_learned_barrier"].parse::<f64>().unwrap().is_finite() && row["f_clf"].parse::<f64>().unwrap().is_finite());
    assert_eq!((row["loss_backup_sac"].as_str(), row["backup_steps"].as_str()), ("NaN", "0"));
    assert!(!row.contains_key("backup_lambda_learned_barrier") && !row.contains_key("lambda_cbf_hazard_0"), "{row:?}");
    let bits = checkpoint_bits(&straight.out.join("checkpoint.safetensors"));
    assert_eq!(bits, checkpoint_bits(&resumed.out.join("checkpoint.safetensors")), "resumed checkpoint differs");
    for name in [
        "constraint.learned_barrier.net.linear1.weight",
        "constraint.learned_barrier.target.linear3.bias",
        "constraint.learned_barrier.optim.barrier.linear2.weight.exp_avg",
    ] {
        assert!(bits.contains_key(name), "checkpoint lacks {name}");
    }
    let summary = nlbac::cli::eval::evaluate(&straight.out.join("checkpoint.safetensors"), 1, 0, false, &mut std::io::sink()).unwrap();
    assert!(summary["summary"]["reward_mean"].as_f64().unwrap().is_finite());

    let pvtol = opts("pvtol", "pvtol", 1);
    assert_eq!(nlbac::cli::train::run_train(&pvtol).unwrap(), 1);
    let p = &non_timing(&pvtol.out.join("progress.csv"))[0];
    assert!(p["loss_learned_barrier"].parse::<f64>().unwrap().is_finite() && p["f_clf"].parse::<f64>().unwrap().is_finite(), "{p:?}");
}
