//! NLBAC on PVTOL: the resolved per-task defaults, the state map and the
//! pilot law against the env's formulas, the nine discrete CBFs and the CLF
//! against the spec's formulas, the two-flag switching rule, the completed
//! NODE rollout, a short training run through the common entry points, and
//! exact resumption with the PVTOL schedules.

mod common;
use common::{checkpoint_bits, column_f64, f32_rows, non_timing, read_csv, tensor_of_rows, train_options_on, TempDir};

use candle_core::{Device, Tensor};
use nlbac::algo::nlbac::switch::{Acting, BackupSwitch};
use nlbac::algo::nlbac::train::{build_agent, task_setup};
use nlbac::algo::nlbac::NlbacConfig;
use nlbac::algo::registry::resolve_config;
use nlbac::constraint::{ConstraintBatch, ConstraintKind};
use nlbac::env::Step;
use nlbac::nn::{Init, Mlp};
use nlbac::rng::seeded;
use nlbac::task::pvtol::env::{observation, state_of_observation, HAZARDS};
use nlbac::task::pvtol::nlbac::{PvtolParams, PvtolStateMap, PvtolSwitch, PvtolSwitchConfig};
use nlbac::task::{BarrierSetParams, StateMap};

/// Four states `[x, y, theta, vx, vy, F, x_op]`, the last two near hazards and the altitude bounds.
fn states() -> Vec<[f64; 7]> {
    vec![
        [-4.5, -4.5, 0.0, 0.0, 0.0, 1.0, -4.5],
        [0.4, -0.2, 2.9, 1.5, -0.7, 1.2, 0.1],
        [-2.3, 2.2, -3.05, -0.3, 2.0, 0.8, -1.4],
        [3.9, 88.5, 7.0, 0.2, 0.1, 1.0, 4.6],
    ]
}

/// The per-task defaults are the README command's and the spec's.
#[test]
fn resolved_defaults_are_the_readme_command() {
    let v = resolve_config("nlbac", "pvtol", None).unwrap();
    assert_eq!(v["batch_size"], 256);
    assert_eq!(v["updates_per_step"], 1);
    assert_eq!(v["start_steps"], 1000);
    assert_eq!(v["target_entropy"], -2.0);
    assert_eq!(v["lagrangian"]["lambda_max"], 400.0);
    assert_eq!(v["lagrangian"]["clf_ratio_floor"], 0.002);
    assert_eq!(v["lagrangian"]["multiplier_update_interval"], 8);
    assert_eq!(v["node_update_interval"], 10);
    assert_eq!(v["node_field"]["kind"], "control_affine");
    assert_eq!(v["node_field"]["f_hidden"], serde_json::json!([100, 100, 100, 100]));
    assert_eq!(v["node_train_episodes"], 100);
    assert_eq!(v["backup_update_interval"], 20);
    assert_eq!(v["backup_own_penalty"], true);
    assert_eq!(v["backup_multiplier_update_interval"], 160);
    assert_eq!(v["task"]["gamma_b"], 0.8);
    assert_eq!(v["task"]["clf_beta"], 0.1);
    assert_eq!(v["task"]["backup"]["first_episode"], 3);
    // The generic defaults did not move.
    let d = NlbacConfig::default();
    assert_eq!((d.node_train_episodes, d.backup_update_interval, d.backup_own_penalty, d.backup_multiplier_update_interval), (None, 1, false, None));
}

/// The state map is the env's observation formula one way (f32, to 1e-5)
/// and the env's `get_state` the other; the NODE reads the six vehicle
/// entries and the completion appends the pilot's law.
#[test]
fn the_state_map_matches_the_env() {
    let x = states();
    let m = PvtolStateMap;
    assert_eq!((m.state_dim(), m.node_dim()), (7, 6));
    let obs = f32_rows(&m.state_to_obs(&tensor_of_rows(&x)).unwrap());
    for (r, s) in x.iter().enumerate() {
        let want = observation(s);
        for j in 0..11 {
            assert!((obs[r][j] as f64 - want[j]).abs() < 1e-5, "row {r} entry {j}: {} vs {}", obs[r][j], want[j]);
        }
    }
    let back = f32_rows(&m.obs_to_state(&tensor_of_rows(&x.iter().map(observation).collect::<Vec<_>>())).unwrap());
    for (r, s) in x.iter().enumerate() {
        let want = state_of_observation(&observation(s));
        for j in 0..7 {
            assert!((back[r][j] as f64 - want[j]).abs() < 1e-5, "row {r} entry {j}: {} vs {}", back[r][j], want[j]);
        }
    }
    let node = f32_rows(&m.node_state(&tensor_of_rows(&x)).unwrap());
    assert!(node.iter().zip(&x).all(|(n, s)| n.len() == 6 && n.iter().zip(s).all(|(a, b)| (*a as f64 - b).abs() < 1e-6)));
    let pred: Vec<[f64; 6]> = x.iter().map(|s| [s[0] + 0.3, s[1] - 0.1, s[2], s[3], s[4], s[5]]).collect();
    let full = f32_rows(&m.complete(&tensor_of_rows(&x), &tensor_of_rows(&pred)).unwrap());
    for (r, s) in x.iter().enumerate() {
        let want = s[6] + 0.7 * (pred[r][0] - s[6]);
        assert!((full[r][6] as f64 - want).abs() < 1e-5 && (full[r][0] as f64 - pred[r][0]).abs() < 1e-6, "row {r}");
    }
    assert!(m.obs_to_state(&tensor_of_rows(&x)).unwrap_err().to_string().contains("11"));
}

/// Nine discrete relative-degree-3 CBFs on hand-built 4-state trajectories
/// and the discrete CLF on `V(obs)`, against the spec's formulas.
#[test]
fn constraints_follow_the_spec() {
    let cs = PvtolParams::default().constraints();
    assert_eq!(cs.len(), 10);
    assert!(cs[..9].iter().all(|c| c.kind() == ConstraintKind::Safety && c.horizon() == 3));
    assert_eq!((cs[9].kind(), cs[9].name()), (ConstraintKind::Stability, "clf"));
    let traj: Vec<Vec<[f64; 7]>> = (0..4)
        .map(|k| {
            let k = k as f64;
            states().iter().map(|s| [s[0] + 0.05 * k, s[1] - 0.04 * k * k, s[2], s[3], s[4], s[5], s[6] + 0.03 * k]).collect()
        })
        .collect();
    let batch = ConstraintBatch {
        states: traj.iter().map(|t| tensor_of_rows(t)).collect(),
        actions: vec![],
        lyapunov_input: None,
        lyapunov: None,
        obs: None,
        state_map: None,
    };
    let r_c = 1.2 * 0.25;
    let h = |i: usize, s: &[f64; 7]| match i {
        0..=4 => 0.5 * ((s[0] - HAZARDS[i][0]).powi(2) + (s[1] - HAZARDS[i][1]).powi(2) - r_c * r_c),
        5 => s[0] - s[6] + 0.9,
        6 => s[6] - s[0] + 0.9,
        7 => 90.0 - s[1],
        _ => s[1] + 90.0,
    };
    let g = 0.8;
    for (i, c) in cs[..9].iter().enumerate() {
        let got = c.violation(&batch).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for r in 0..4 {
            let mut level: Vec<f64> = (0..4).map(|k| h(i, &traj[k][r])).collect();
            for _ in 0..3 {
                level = level.windows(2).map(|w| w[1] - w[0] + g * w[0]).collect();
            }
            let want = -level[0];
            assert!((got[r] as f64 - want).abs() <= 2e-4 * (1.0 + want.abs()), "{} row {r}: {} vs {want}", c.name(), got[r]);
        }
    }
    // The CLF with a linear V(o) = w . o + 0.1 on the 11-d observation; V(o_t) from the batch.
    let w: Vec<f32> = (0..11).map(|j| 0.1 * (j as f32 - 5.0)).collect();
    let net = Mlp::new(&["l1"], &[11, 1], Init::TorchDefault, &mut seeded(0)).unwrap();
    let mut src = std::collections::BTreeMap::new();
    src.insert("l1.weight".to_string(), Tensor::from_vec(w.clone(), (1, 11), &Device::Cpu).unwrap());
    src.insert("l1.bias".to_string(), Tensor::new(&[0.1f32], &Device::Cpu).unwrap());
    nlbac::nn::Parameterized::import(&net, "v", &src).unwrap();
    let measured: Vec<[f64; 11]> = traj[0].iter().map(observation).collect();
    let batch = ConstraintBatch { lyapunov: Some(&net), lyapunov_input: Some(tensor_of_rows(&measured)), ..batch };
    let got = cs[9].violation(&batch).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let v = |o: &[f64; 11]| o.iter().zip(&w).map(|(a, b)| a * *b as f64).sum::<f64>() + 0.1;
    for r in 0..4 {
        let (v0, v1) = (v(&measured[r]), v(&observation(&traj[1][r])));
        let want = v1 - v0 + 0.1 * v0;
        assert!((got[r] as f64 - want).abs() <= 1e-3 * (1.0 + want.abs()), "clf row {r}: {} vs {want}", got[r]);
    }
}

/// A step from state `before` to state `after` (observations as the env's).
fn step(before: [f64; 7], after: [f64; 7]) -> Step {
    Step {
        obs: observation(&after).to_vec(),
        state: after.to_vec(),
        reward: 0.0,
        lyapunov_cost: 0.0,
        safety_cost: 0.0,
        violations: 0,
        reached: false,
        done: false,
        terminated: false,
        barrier_signal: 0.0,
        lyapunov_input_before: observation(&before).to_vec(),
        lyapunov_input_after: observation(&after).to_vec(),
    }
}

fn hover(x: f64, x_op: f64) -> [f64; 7] {
    [x, 0.0, 0.0, 0.0, 0.0, 1.0, x_op]
}

/// The trapped flag: standing still raises it at step 50 + 8 - 1 from
/// episode index 3 on (never before) and drops it after 30 backup steps or
/// 1 m from where it rose. The pilot flag: moving right while more than 1 m
/// ahead of the pilot raises it at once (from step 50), being within 0.9 m
/// drops it, and so do 15 backup steps.
#[test]
fn the_two_flags_rise_and_drop() {
    let still = step(hover(0.0, 0.0), hover(0.0, 0.0));
    let mut rule = PvtolSwitch::new(PvtolSwitchConfig::default());
    rule.reset(Some(2));
    for _ in 0..200 {
        rule.observe(&still);
    }
    assert_eq!(rule.acting(), Acting::Primary, "not before episode index 3");
    rule.reset(Some(3));
    let mut first = None;
    for k in 1..=100 {
        rule.observe(&still);
        if rule.acting() == Acting::Backup && first.is_none() {
            first = Some(k);
            assert_eq!(rule.flags(), (true, false));
        }
        if let (Some(start), Acting::Primary) = (first, rule.acting()) {
            assert_eq!(k - start, 30, "drops after 30 backup steps");
            break;
        }
    }
    assert_eq!(first, Some(57));
    rule.reset(None);
    for _ in 0..57 {
        rule.observe(&still);
    }
    rule.observe(&step(hover(0.0, 0.0), [0.0, 1.1, 0.0, 0.0, 0.0, 1.0, 0.0]));
    assert_eq!((rule.acting(), rule.backup_steps()), (Acting::Primary, 1), "1 m from the anchor");

    // The pilot flag (x moving right, 1.2 m ahead of the pilot), only from step 50.
    let mut rule = PvtolSwitch::new(PvtolSwitchConfig::default());
    rule.reset(Some(3));
    let mut x = 0.0;
    let mut walk = |rule: &mut PvtolSwitch, dx: f64, gap: f64| {
        let before = hover(x, x - gap);
        x += dx;
        rule.observe(&step(before, hover(x, x - gap)));
    };
    for _ in 0..49 {
        walk(&mut rule, 0.01, 1.2);
    }
    assert_eq!(rule.acting(), Acting::Primary, "no check before step 50");
    walk(&mut rule, 0.01, 1.2);
    assert_eq!((rule.acting(), rule.flags()), (Acting::Backup, (false, true)));
    walk(&mut rule, 0.01, 0.95);
    assert_eq!(rule.acting(), Acting::Backup, "0.95 m is not close enough");
    walk(&mut rule, 0.01, 0.85);
    assert_eq!(rule.acting(), Acting::Primary, "within 0.9 m");
    walk(&mut rule, 0.01, 1.2);
    for k in 1..=15 {
        assert_eq!(rule.acting(), Acting::Backup, "backup step {k}");
        walk(&mut rule, 0.0, 1.2);
    }
    assert_eq!(rule.acting(), Acting::Primary, "dropped after 15 backup steps");
    assert_eq!(rule.backup_steps(), 2 + 15);
}

/// The agent's rollout predicts the six vehicle entries with the NODE and
/// completes each step with the pilot law on the predicted x; the NODE
/// trains only up to episode index 100.
#[test]
fn the_rollout_completes_with_the_pilot_law() {
    let cfg = NlbacConfig::from_value(&resolve_config("nlbac", "pvtol", None).unwrap(), "pvtol").unwrap();
    let (env, parts) = task_setup("pvtol", &cfg).unwrap();
    let (mut agent, switch, _) = build_agent(cfg, env.as_ref(), parts, &mut seeded(1)).unwrap();
    assert_eq!(switch.describe()["rule"], "pvtol_two_flag");
    // NODE training only in episodes 0..=100; the backup trains at update 0 (of every 20).
    agent.set_episode(100);
    assert!(agent.node_step_due() && agent.backup_step_due());
    agent.set_episode(101);
    assert!(!agent.node_step_due());
    assert_eq!((agent.node.state_dim(), agent.node.act_dim()), (6, 2));
    let x = tensor_of_rows(&states());
    let a = Tensor::from_vec(vec![0.5f32, 2.0, -1.0, 10.0, 0.0, 0.0, 3.0, -7.0], (4, 2), &Device::Cpu).unwrap();
    let times: Vec<Tensor> = (0..3).map(|k| Tensor::full(0.02f32 * k as f32, (4, 1), &Device::Cpu).unwrap()).collect();
    let mut policy = |_j: usize, _x: &Tensor| -> nlbac::Result<Tensor> { Ok(a.clone()) };
    let (xs, acts) = agent.rollout(&x, &a, &times, &mut policy).unwrap();
    assert_eq!((xs.len(), acts.len()), (4, 3));
    for j in 0..3 {
        let pred = f32_rows(&agent.node.predict(&xs[j].narrow(1, 0, 6).unwrap(), &a, &times[j]).unwrap());
        let (cur, next) = (f32_rows(&xs[j]), f32_rows(&xs[j + 1]));
        for r in 0..4 {
            assert_eq!(next[r].len(), 7);
            assert_eq!(&next[r][..6], &pred[r][..], "step {j} row {r}: the NODE's prediction");
            let want = cur[r][6] + 0.7 * (next[r][0] - cur[r][6]);
            assert!((next[r][6] - want).abs() < 1e-5, "step {j} row {r}: pilot {} vs {want}", next[r][6]);
        }
    }
}

/// One short training episode through `run_train` (tiny networks): the NODE
/// trains, the backup trains every 20th update with its own penalty (saved
/// in the checkpoint); then evaluation from the checkpoint.
#[test]
fn nlbac_trains_and_evaluates_on_pvtol() {
    let dir = TempDir::new("pvtol_train_eval");
    let cfg = dir.file(
        "tiny.json",
        r#"{"hidden": 16, "batch_size": 32, "start_steps": 100, "node_batch_cap": 256,
            "node_field": {"kind": "control_affine", "f_hidden": [16], "g_hidden": [16]}}"#,
    );
    let out = dir.path().join("run");
    assert_eq!(nlbac::cli::train::run_train(&train_options_on("pvtol", "nlbac", 0, &out, Some(&cfg), 1, 1)).unwrap(), 1);
    let progress = out.join("progress.csv");
    let get = |k: &str| column_f64(&progress, k)[0];
    let (header, _) = read_csv(&progress);
    let updates = get("updates");
    assert!(updates > 20.0 && get("loss_node").is_finite() && get("f_clf").is_finite() && get("loss_backup_sac").is_finite(), "{header:?}");
    assert!(header.iter().any(|h| h == "lambda_cbf_y_min") && header.iter().any(|h| h == "backup_lambda_cbf_operator_1"));
    let backup_updates = (updates / 20.0).ceil() as i32;
    let (p, pb) = (get("penalty"), get("backup_penalty"));
    assert!((p / 1.0005f64.powi(updates as i32) - 1.0).abs() < 1e-9, "penalty {p} after {updates} updates");
    assert!((pb / 1.0005f64.powi(backup_updates) - 1.0).abs() < 1e-9, "backup penalty {pb} after {backup_updates} backup updates");
    let ck = nlbac::checkpoint::load(&out.join("checkpoint.safetensors")).unwrap();
    assert_eq!(ck.meta.state["switch"]["rule"], "pvtol_two_flag");
    assert_eq!(ck.meta.state["agent"]["backup_penalty"].as_f64(), Some(pb));
    let summary = nlbac::cli::eval::evaluate(&out.join("checkpoint.safetensors"), 1, 0, false, &mut std::io::sink()).unwrap();
    assert!(summary["summary"]["reward_mean"].as_f64().unwrap().is_finite());
    let cfg = NlbacConfig::from_value(&ck.meta.config, "ck").unwrap();
    assert_eq!((cfg.task["gamma_b"].as_f64(), cfg.backup_update_interval), (Some(0.8), 20));
}

/// Two episodes straight and one plus a resumed one are bit-identical with
/// the PVTOL schedules: the NODE stops after episode index 0 (across the
/// resume), the backup trains every 20th update with its own penalty,
/// which the checkpoint restores.
#[test]
fn resume_is_bit_identical_with_the_pvtol_schedules() {
    let dir = TempDir::new("pvtol_resume");
    let cfg = dir.file(
        "tiny.json",
        r#"{"hidden": 16, "batch_size": 32, "start_steps": 100, "node_batch_cap": 256, "node_train_episodes": 0,
            "node_field": {"kind": "control_affine", "f_hidden": [16], "g_hidden": [16]}}"#,
    );
    let opts = |out: &std::path::Path, episodes: u64, resume: bool| nlbac::cli::train::TrainOptions {
        resume,
        ..train_options_on("pvtol", "nlbac", 5, out, Some(&cfg), episodes, 1)
    };
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    assert_eq!(nlbac::cli::train::run_train(&opts(&a, 2, false)).unwrap(), 2);
    assert_eq!(nlbac::cli::train::run_train(&opts(&b, 1, false)).unwrap(), 1);
    assert_eq!(nlbac::cli::train::run_train(&opts(&b, 2, true)).unwrap(), 2);
    let rows = non_timing(&a.join("progress.csv"));
    assert_eq!(rows, non_timing(&b.join("progress.csv")), "resumed progress.csv differs");
    assert!(rows[0]["loss_node"].parse::<f64>().unwrap().is_finite() && rows[1]["loss_node"] == "NaN", "NODE only in episode 0: {rows:?}");
    let (ca, cb) = (a.join("checkpoint.safetensors"), b.join("checkpoint.safetensors"));
    assert!(checkpoint_bits(&ca) == checkpoint_bits(&cb), "checkpoint tensors differ");
    let (ka, kb) = (nlbac::checkpoint::load(&ca).unwrap(), nlbac::checkpoint::load(&cb).unwrap());
    assert_eq!(ka.meta.state["agent"], kb.meta.state["agent"]);
    assert!(ka.meta.state["agent"]["backup_penalty"].as_f64().unwrap() > 1.0);
}
