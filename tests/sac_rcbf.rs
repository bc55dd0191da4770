//! SAC-RCBF (`nlbac::algo::sac_rcbf`) through `nlbac train`: both modes run
//! and write the shared columns; the safety layer's GP refits on schedule;
//! same seed, same numbers; resume is bit for bit (GP data included); the
//! checkpoint rebuilds the safety layer for `eval`/`act`; typos are named.

mod common;
use common::{checkpoint_bits, column_f64, f32_rows, non_timing, read_csv, train_options, TempDir};
use std::path::Path;

use nlbac::algo::registry::{load_controller, resolve_config, ALGOS};
use nlbac::checkpoint;
use nlbac::cli::eval::evaluate;
use nlbac::cli::train::{run_train, TrainOptions};
use nlbac::rcbf::layer::{SafetyLayer, SafetyLayerConfig};
use nlbac::rng::seeded;
use nlbac::task::car_following::rcbf as cars;

/// Tiny nets, updates from step 65, 150 random steps, a GP refit every 20 labels.
const TINY: &str = r#"{"batch_size": 64, "hidden": 16, "start_steps": 150, "safety": {"gp_capacity": 200, "label_every": 2, "label_episodes": 100, "qp": {"gamma_b": 4.0, "radius": 4.5, "weight_action": 0.1, "weight_slack": 1e4, "slack_coef": 1.0}}}"#;

fn opts(out: &Path, config: &Path, episodes: u64, checkpoint_every: u64) -> TrainOptions {
    train_options("sac-rcbf", 4, out, config, episodes, checkpoint_every)
}

#[test]
fn both_modes_train_refit_the_gp_and_repeat_exactly() {
    let dir = TempDir::new("modes");
    for mode in ["baseline", "diff"] {
        let cfg = dir.file(&format!("{mode}.json"), TINY.replacen('{', &format!(r#"{{"mode": "{mode}", "#), 1));
        let out = dir.path().join(mode);
        assert_eq!(run_train(&opts(&out, &cfg, 2, 100)).unwrap(), 2);
        let csv = out.join("progress.csv");
        let (header, rows) = read_csv(&csv);
        assert_eq!(&header[..3], &["episode", "steps", "total_steps"]);
        assert_eq!(&header[header.len() - 2..], &["updates_per_second", "wall_seconds"]);
        assert_eq!(rows.len(), 2);
        // Updates start once the memory exceeds 64: before steps 65..600.
        assert_eq!(column_f64(&csv, "updates"), vec![235.0, 535.0]);
        // 300 labels in 600 steps, a refit every 20: 7 in episode 0 (150 labels), 15 after both.
        assert_eq!(column_f64(&csv, "gp_fits"), vec![7.0, 15.0]);
        assert_eq!(column_f64(&csv, "gp_points"), vec![140.0, 200.0]);
        for v in column_f64(&csv, "loss_qf1") {
            assert!(v.is_finite() && v >= 0.0);
        }
        let active = column_f64(&csv, "qp_active_fraction");
        if mode == "diff" {
            assert!(active.iter().all(|f| (0.0..=1.0).contains(f)), "{active:?}");
        } else {
            assert!(active.iter().all(|f| f.is_nan()), "baseline mode never runs the QP in updates");
        }
        let again = dir.path().join(format!("{mode}_again"));
        assert_eq!(run_train(&opts(&again, &cfg, 2, 100)).unwrap(), 2);
        assert_eq!(non_timing(&csv), non_timing(&again.join("progress.csv")), "{mode}: same seed, same numbers");
    }
}

#[test]
fn resume_is_bit_identical_and_the_checkpoint_rebuilds_the_filter() {
    let dir = TempDir::new("resume");
    let cfg = dir.file("tiny.json", TINY);
    let full = dir.path().join("full");
    assert_eq!(run_train(&opts(&full, &cfg, 3, 100)).unwrap(), 3);
    let part = dir.path().join("part");
    assert_eq!(run_train(&opts(&part, &cfg, 1, 1)).unwrap(), 1);
    let mut o = opts(&part, &cfg, 3, 1);
    o.resume = true;
    assert_eq!(run_train(&o).unwrap(), 3);
    assert_eq!(non_timing(&full.join("progress.csv")), non_timing(&part.join("progress.csv")));
    let path = full.join("checkpoint.safetensors");
    assert_eq!(checkpoint_bits(&path), checkpoint_bits(&part.join("checkpoint.safetensors")));

    let ck = checkpoint::load(&path).unwrap();
    for (name, shape) in [
        ("policy.linear1.weight", vec![16, 10]),
        ("critic.linear4.weight", vec![16, 11]),
        ("critic_target.linear6.bias", vec![1]),
        ("safety.data.inputs", vec![200, 10]),
        ("safety.fit.targets", vec![200, 10]),
        ("safety.fit.noise", vec![10]),
    ] {
        ck.tensor(name, &shape).unwrap_or_else(|e| panic!("{name}: {e}"));
    }
    // The restored layer filters exactly as one refitted from the saved data.
    let safety = serde_json::from_value::<SafetyLayerConfig>(ck.meta.config["safety"].clone()).unwrap();
    let model = nlbac::task::lookup("car-following").unwrap().robust_cbf(&safety.qp).unwrap();
    let mut layer = SafetyLayer::new(safety, model, &[-3.0], &[3.0]).unwrap();
    layer.import(&ck, "safety", &ck.meta.state["agent"]["safety"]).unwrap();
    let noise = ck.tensor("safety.fit.noise", &[10]).unwrap().to_vec1::<f64>().unwrap();
    assert_eq!(layer.gp().hyper().unwrap().noise, noise);
    let state = [42.0, 3.0, 34.0, 3.0, 22.5, 3.0, 18.0, 5.0, 12.0, 3.0];
    let (u, sol) = layer.filter(&state, &[2.0]).unwrap();
    let gp = layer.gp().predict(&state).unwrap();
    let qp: cars::CbfQpConfig = serde_json::from_value(layer.config().qp.clone()).unwrap();
    assert_eq!(qp, cars::CbfQpConfig::retuned(), "the resolved config holds the per-task QP constants");
    assert_eq!((u.clone(), sol), nlbac::rcbf::filter(&cars::CarFollowingRcbf { qp }, &state, &gp, &[2.0], &[-3.0], &[3.0]).unwrap());
    assert!(u[0] < 2.0, "closing at 2 m/s on car 3 at 4.5 m: the filter brakes ({u:?})");

    // eval and act run the filtered policy from the file alone.
    let (mut controller, _) = load_controller(&path).unwrap();
    let obs: Vec<f64> = state.iter().enumerate().map(|(i, v)| if i % 2 == 0 { v / 100.0 } else { v / 30.0 }).collect();
    let a = controller.act(&obs, false, &mut seeded(0)).unwrap();
    assert!(a[0] <= 2.0 && a[0].abs() <= 3.0);
    let mut out = Vec::new();
    let summary = evaluate(&path, 2, 0, false, &mut out).unwrap();
    assert!(summary["summary"]["reward_mean"].as_f64().unwrap().is_finite());
}

#[test]
fn registry_defaults_and_named_typos() {
    assert!(ALGOS.contains(&"sac-rcbf"));
    let cfg = resolve_config("sac-rcbf", "car-following", None).unwrap();
    assert_eq!(cfg["mode"], "baseline");
    assert_eq!(cfg["batch_size"], 256);
    assert_eq!(cfg["start_steps"], 5000);
    assert_eq!(cfg["safety"]["gp_capacity"], 2000);
    assert_eq!(cfg["safety"]["qp"]["gamma_b"], 4.0);
    let dir = TempDir::new("typos");
    for (text, needle) in [
        (r#"{"mode": "full"}"#, "full"),
        (r#"{"safety": {"qp": {"gamma": 1.0}}}"#, "gamma"),
        (r#"{"safety": {"qp": {"gamma_b": -1.0, "radius": 4.5, "weight_action": 0.1, "weight_slack": 1e4, "slack_coef": 1.0}}}"#, "gamma_b"),
        (r#"{"lr": 0}"#, "lr"),
    ] {
        let p = dir.file("bad.json", text);
        let err = resolve_config("sac-rcbf", "car-following", Some(&p)).unwrap_err().to_string();
        assert!(err.contains(needle), "{text}: {err}");
    }
}

/// Tiny nets and GP on the planar tasks (their QP constants from the task's
/// per-task defaults): updates from step 65, 150 random steps, a GP refit
/// every 20 labels.
const TINY_PLANAR: &str = r#"{"batch_size": 64, "hidden": 16, "start_steps": 150, "safety": {"gp_capacity": 200}}"#;

/// On Unicycle and PVTOL (two-dimensional actions through the same QP):
/// the per-task defaults, training with GP refits, resume bit for bit, the
/// checkpoint's filtered policy in `eval`, and an episode in `diff` mode.
#[test]
fn planar_tasks_train_and_resume_bit_for_bit() {
    use nlbac::task::pvtol::rcbf::PvtolQpConfig;
    use nlbac::task::unicycle::rcbf::UnicycleQpConfig;
    let dir = TempDir::new("planar");
    let cfg = dir.file("tiny.json", TINY_PLANAR);
    for (task, qp, noise) in [
        ("unicycle", serde_json::to_value(UnicycleQpConfig::default()).unwrap(), "gp_noise_x"),
        ("pvtol", serde_json::to_value(PvtolQpConfig::default()).unwrap(), "gp_noise_vx"),
    ] {
        let resolved = resolve_config("sac-rcbf", task, None).unwrap();
        assert_eq!(resolved["target_entropy"], -2.0, "{task}");
        assert_eq!(resolved["safety"]["qp"], qp, "{task}: the task's QP constants");
        let run = |name: &str, episodes: u64, resume: bool| {
            let mut o = opts(&dir.path().join(format!("{task}_{name}")), &cfg, episodes, 1);
            o.env = task.into();
            o.resume = resume;
            assert_eq!(run_train(&o).unwrap_or_else(|e| panic!("{task} {name}: {e}")), episodes);
        };
        run("full", 2, false);
        run("part", 1, false);
        run("part", 2, true);
        let (full, part) = (dir.path().join(format!("{task}_full")), dir.path().join(format!("{task}_part")));
        let csv = full.join("progress.csv");
        assert_eq!(non_timing(&csv), non_timing(&part.join("progress.csv")), "{task}: resume repeats the run");
        let path = full.join("checkpoint.safetensors");
        assert_eq!(checkpoint_bits(&path), checkpoint_bits(&part.join("checkpoint.safetensors")), "{task}");
        let fits = column_f64(&csv, "gp_fits");
        assert!(fits[0] >= 1.0 && fits[1] > fits[0], "{task}: the GP refits on schedule: {fits:?}");
        assert!(column_f64(&csv, noise).iter().all(|v| v.is_finite()), "{task}: {noise}");
        assert!(column_f64(&csv, "loss_qf1").iter().all(|v| v.is_finite()), "{task}");
        let ck = checkpoint::load(&path).unwrap();
        ck.tensor("safety.fit.noise", &[if task == "unicycle" { 3 } else { 6 }]).unwrap();
        let summary = evaluate(&path, 1, 0, false, &mut Vec::new()).unwrap();
        assert!(summary["summary"]["reward_mean"].as_f64().unwrap().is_finite(), "{task}: {summary}");
        // `diff` mode: the QP's affine form in the actor loss and the critic target.
        let diff = dir.file("diff.json", TINY_PLANAR.replacen(r#""batch_size": 64"#, r#""mode": "diff", "batch_size": 32"#, 1));
        let mut o = opts(&dir.path().join(format!("{task}_diff")), &diff, 1, 1);
        o.env = task.into();
        assert_eq!(run_train(&o).unwrap_or_else(|e| panic!("{task} diff: {e}")), 1);
        let csv = dir.path().join(format!("{task}_diff/progress.csv"));
        let active = column_f64(&csv, "qp_active_fraction");
        assert!(active.iter().all(|f| (0.0..=1.0).contains(f)), "{task}: {active:?}");
        assert!(column_f64(&csv, "loss_policy").iter().all(|v| v.is_finite()), "{task}");
    }
}

/// `stored_action: policy` (Mod-RL-RCBF's baseline) stores the nominal action
/// and `filtered` (the default, the original's) the one the env received; the
/// env gets the filtered one either way. With no update in the episode (the
/// memory never exceeds the batch) both runs see the same states, and their
/// stored actions differ exactly where the QP changed an action. `policy`
/// with `mode: diff` is refused by name, and a run whose `config.json`
/// predates the field resumes.
#[test]
fn the_stored_action_is_the_filtered_or_the_nominal_one() {
    let dir = TempDir::new("stored_action");
    let memory = |out: &Path| candle_core::safetensors::load(out.join("memory.safetensors"), &candle_core::Device::Cpu).unwrap();
    let mut stored = Vec::new();
    for kind in ["filtered", "policy"] {
        let cfg = dir.file(&format!("{kind}.json"), TINY.replacen(r#""batch_size": 64"#, &format!(r#""stored_action": "{kind}", "batch_size": 512"#), 1));
        let out = dir.path().join(kind);
        assert_eq!(run_train(&opts(&out, &cfg, 1, 1)).unwrap(), 1);
        assert_eq!(column_f64(&out.join("progress.csv"), "updates"), vec![0.0], "{kind}: no update in the episode");
        stored.push((memory(&out), column_f64(&out.join("progress.csv"), "qp_interventions")[0]));
    }
    let ((filtered, interventions), (policy, _)) = (&stored[0], &stored[1]);
    assert_eq!(f32_rows(&filtered["memory.next_obs"]), f32_rows(&policy["memory.next_obs"]), "the env receives the filtered action either way");
    let (a_filtered, a_policy) = (f32_rows(&filtered["memory.action"]), f32_rows(&policy["memory.action"]));
    let changed = a_filtered.iter().zip(&a_policy).filter(|(f, p)| f != p).count();
    assert!(changed > 0 && changed as f64 <= *interventions, "{changed} stored actions differ, {interventions} QP interventions");

    let bad = dir.file("bad.json", r#"{"mode": "diff", "stored_action": "policy"}"#);
    let err = resolve_config("sac-rcbf", "car-following", Some(&bad)).unwrap_err().to_string();
    assert!(err.contains("stored_action") && err.contains("baseline"), "{err}");

    let out = dir.path().join("filtered");
    let path = out.join("config.json");
    let mut saved: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    assert!(saved.as_object_mut().unwrap().remove("stored_action").is_some());
    std::fs::write(&path, serde_json::to_string_pretty(&saved).unwrap()).unwrap();
    let mut o = opts(&out, &dir.path().join("filtered.json"), 2, 1);
    o.resume = true;
    assert_eq!(run_train(&o).unwrap(), 2, "a config.json without `stored_action` resumes");
}
