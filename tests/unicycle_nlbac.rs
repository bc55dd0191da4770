//! NLBAC on Unicycle: the task's constraints, state map and switching rule
//! against the spec's formulas, the resolved per-task defaults, and a short
//! training run through the common entry points.

mod common;
use common::{column_f64, f32_rows, read_csv, tensor_of_rows, train_options_on, TempDir};

use candle_core::{Device, Tensor};
use nlbac::algo::nlbac::switch::{Acting, BackupSwitch};
use nlbac::algo::nlbac::NlbacConfig;
use nlbac::algo::registry::resolve_config;
use nlbac::constraint::{ConstraintBatch, ConstraintKind};
use nlbac::env::{make_env, Step};
use nlbac::nn::{Init, Mlp};
use nlbac::rng::seeded;
use nlbac::task::unicycle::env::{look_ahead, observation, HAZARDS};
use nlbac::task::unicycle::nlbac::{StuckSwitch, StuckSwitchConfig, UnicycleParams, UnicycleStateMap};
use nlbac::task::{BarrierSetParams, StateMap};

fn states() -> Vec<[f64; 3]> {
    vec![[-2.5, -2.5, 0.0], [0.4, -0.2, 2.9], [1.2, 1.7, -3.05], [-1.0, 0.3, 7.0]]
}

/// The per-task defaults are the README command's and the spec's.
#[test]
fn resolved_defaults_are_the_readme_command() {
    let v = resolve_config("nlbac", "unicycle", None).unwrap();
    assert_eq!(v["batch_size"], 128);
    assert_eq!(v["updates_per_step"], 2);
    assert_eq!(v["start_steps"], 1000);
    assert_eq!(v["target_entropy"], -2.0);
    assert_eq!(v["lagrangian"]["lambda_max"], 400.0);
    assert_eq!(v["node_field"]["kind"], "control_affine");
    assert_eq!(v["task"]["gamma_b"], 50.0);
    assert_eq!(v["task"]["backup"]["first_episode"], 4);
}

/// The state map is the env's observation formula one way (f32, to 1e-5)
/// and `[o0, o1, atan2(o3, o2)]` the other.
#[test]
fn the_state_map_matches_the_env() {
    let x = states();
    let obs = f32_rows(&UnicycleStateMap.state_to_obs(&tensor_of_rows(&x)).unwrap());
    for (r, s) in x.iter().enumerate() {
        let want = observation(s);
        for j in 0..7 {
            assert!((obs[r][j] as f64 - want[j]).abs() < 1e-5, "row {r} entry {j}: {} vs {}", obs[r][j], want[j]);
        }
    }
    let back = f32_rows(&UnicycleStateMap.obs_to_state(&UnicycleStateMap.state_to_obs(&tensor_of_rows(&x)).unwrap()).unwrap());
    for (r, s) in x.iter().enumerate() {
        let wrapped = s[2].sin().atan2(s[2].cos());
        assert!((back[r][0] as f64 - s[0]).abs() < 1e-6 && (back[r][1] as f64 - s[1]).abs() < 1e-6);
        assert!((back[r][2] as f64 - wrapped).abs() < 1e-5, "theta {} vs {wrapped}", back[r][2]);
    }
}

/// Seven per-second CBFs on the look-ahead point and a per-second CLF on
/// `V(p)`, against the spec's formulas.
#[test]
fn constraints_follow_the_spec() {
    let params = UnicycleParams::default();
    let cs = params.constraints();
    assert_eq!(cs.len(), 8);
    assert!(cs[..7].iter().all(|c| c.kind() == ConstraintKind::Safety && c.horizon() == 1));
    assert_eq!(cs[7].kind(), ConstraintKind::Stability);
    let (x0, x1) = (states(), states().iter().map(|s| [s[0] + 0.01, s[1] - 0.02, s[2] + 0.05]).collect::<Vec<_>>());
    let batch = ConstraintBatch {
        states: vec![tensor_of_rows(&x0), tensor_of_rows(&x1)],
        actions: vec![],
        lyapunov_input: None,
        lyapunov: None,
        obs: None,
        state_map: None,
    };
    let r_c = 1.05 * 0.5;
    let h = |s: &[f64; 3], o: [f64; 2]| {
        let p = look_ahead(s);
        0.5 * ((p[0] - o[0]).powi(2) + (p[1] - o[1]).powi(2) - r_c * r_c)
    };
    for (i, c) in cs[..7].iter().enumerate() {
        let g = c.violation(&batch).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for r in 0..x0.len() {
            let (a, b) = (h(&x0[r], HAZARDS[i]), h(&x1[r], HAZARDS[i]));
            let want = -((b - a) / 0.02 + 50.0 * a);
            assert!((g[r] as f64 - want).abs() <= 2e-3 * (1.0 + want.abs()), "hazard {i} row {r}: {} vs {want}", g[r]);
        }
    }
    // The CLF with a linear V(p) = 0.5 px - 0.25 py + 0.1.
    let net = Mlp::new(&["l1"], &[2, 1], Init::TorchDefault, &mut seeded(0)).unwrap();
    let mut src = std::collections::BTreeMap::new();
    src.insert("l1.weight".to_string(), Tensor::from_vec(vec![0.5f32, -0.25], (1, 2), &Device::Cpu).unwrap());
    src.insert("l1.bias".to_string(), Tensor::new(&[0.1f32], &Device::Cpu).unwrap());
    nlbac::nn::Parameterized::import(&net, "v", &src).unwrap();
    let batch = ConstraintBatch { lyapunov: Some(&net), ..batch };
    let g = cs[7].violation(&batch).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let v = |s: &[f64; 3]| {
        let p = look_ahead(s);
        0.5 * p[0] - 0.25 * p[1] + 0.1
    };
    for r in 0..x0.len() {
        let want = (v(&x1[r]) - v(&x0[r])) / 0.02 + v(&x0[r]);
        assert!((g[r] as f64 - want).abs() <= 1e-3 * (1.0 + want.abs()), "clf row {r}: {} vs {want}", g[r]);
    }
}

fn at(p: [f64; 2]) -> Step {
    Step {
        obs: vec![0.0; 7],
        state: vec![p[0], p[1], 0.0],
        reward: 0.0,
        lyapunov_cost: 0.0,
        safety_cost: 0.0,
        violations: 0,
        reached: false,
        done: false,
        terminated: false,
        barrier_signal: 0.0,
        lyapunov_input_before: p.to_vec(),
        lyapunov_input_after: p.to_vec(),
    }
}

/// The stuck detector: standing still hands over at step 50 + 8 - 1 of an
/// episode from the fifth on (never before), and the backup hands back after
/// 30 steps, or once it has moved 0.6^(1/2) m.
#[test]
fn the_stuck_detector_hands_over_and_back() {
    let mut rule = StuckSwitch::new(StuckSwitchConfig::default());
    rule.reset(Some(3));
    for _ in 0..200 {
        rule.observe(&at([0.0, 0.0]));
    }
    assert_eq!(rule.acting(), Acting::Primary, "not before the fifth episode");
    rule.reset(Some(4));
    let mut first_backup = None;
    for k in 1..=100 {
        rule.observe(&at([0.0, 0.0]));
        if rule.acting() == Acting::Backup && first_backup.is_none() {
            first_backup = Some(k);
        }
        if let (Some(first), Acting::Primary) = (first_backup, rule.acting()) {
            assert_eq!(k - first, 30, "hands back after 30 backup steps");
            break;
        }
    }
    assert_eq!(first_backup, Some(57), "stuck from step 50 on, 8 times");
    // Released by distance: moving 0.8 m away while the backup acts.
    rule.reset(None);
    for _ in 0..57 {
        rule.observe(&at([0.0, 0.0]));
    }
    assert_eq!(rule.acting(), Acting::Backup);
    rule.observe(&at([0.8, 0.0]));
    assert_eq!((rule.acting(), rule.backup_steps()), (Acting::Primary, 1));
}

/// Two short training episodes through `run_train` (tiny networks), then
/// evaluation from the checkpoint with the recorded switching rule.
#[test]
fn nlbac_trains_and_evaluates_on_unicycle() {
    let dir = TempDir::new("unicycle_train_eval");
    let cfg = dir.file(
        "tiny.json",
        r#"{"hidden": 16, "batch_size": 32, "start_steps": 200, "updates_per_step": 1, "node_batch_cap": 256,
            "node_field": {"kind": "control_affine", "f_hidden": [16], "g_hidden": [16]}}"#,
    );
    let out = dir.path().join("run");
    assert_eq!(nlbac::cli::train::run_train(&train_options_on("unicycle", "nlbac", 0, &out, Some(&cfg), 1, 1)).unwrap(), 1);
    let progress = out.join("progress.csv");
    let get = |k: &str| column_f64(&progress, k)[0];
    assert!(get("updates") > 100.0 && get("loss_node").is_finite() && get("f_clf").is_finite(), "{:?}", read_csv(&progress));
    let header = read_csv(&progress).0;
    assert!(header.iter().any(|h| h == "lambda_cbf_hazard_6") && header.iter().any(|h| h == "backup_lambda_cbf_hazard_0"));
    let ck = nlbac::checkpoint::load(&out.join("checkpoint.safetensors")).unwrap();
    assert_eq!(ck.meta.state["switch"]["rule"], "unicycle_stuck");
    let summary = nlbac::cli::eval::evaluate(&out.join("checkpoint.safetensors"), 1, 0, false, &mut std::io::sink()).unwrap();
    assert!(summary["summary"]["reward_mean"].as_f64().unwrap().is_finite());
    let cfg = NlbacConfig::from_value(&ck.meta.config, "ck").unwrap();
    assert_eq!(cfg.task["gamma_b"], 50.0);
    assert_eq!(make_env("unicycle").unwrap().spec().act_dim, 2);
}

/// With the per-task default `warmup_actions: "gym"`, the trainer's first
/// 1000 actions are the authors' (gym 0.15.7 seeded with the run seed): the
/// env passes through the golden warm-up episode's states bit for bit.
#[test]
fn the_warm_up_follows_the_authors_gym_seeding() {
    let golden: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/golden_unicycle_seed0.json")).unwrap()).unwrap();
    let ep = golden["episodes"].as_array().unwrap().iter().find(|e| e["sequence"] == "warmup_uniform").unwrap();
    let want: Vec<Vec<f64>> =
        ep["steps"]["state"].as_array().unwrap().iter().map(|s| s.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect()).collect();
    assert!(want.len() >= 1000, "{} golden warm-up steps", want.len());
    let dir = std::env::temp_dir().join(format!("nlbac-unicycle-warmup-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("cfg.json");
    // No update in the first episode (the memory never exceeds the batch).
    std::fs::write(
        &file,
        r#"{"hidden": 16, "batch_size": 5000, "replay_capacity": 10000, "node_field": {"kind": "control_affine", "f_hidden": [8], "g_hidden": [8]}}"#,
    )
    .unwrap();
    let cfg = NlbacConfig::from_value(&resolve_config("nlbac", "unicycle", Some(&file)).unwrap(), "cfg").unwrap();
    assert_eq!(cfg.warmup_actions, nlbac::algo::nlbac::WarmupActions::Gym);
    let mut run = nlbac::algo::nlbac::NlbacTrainer::with_defaults(cfg, "unicycle", 0).unwrap();
    let mut states = Vec::new();
    run.run_episode_observed(&mut |_, _| {}, &mut |step| states.push(step.state.clone())).unwrap();
    for k in 0..1000 {
        assert_eq!(states[k], want[k], "state after warm-up step {k}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
