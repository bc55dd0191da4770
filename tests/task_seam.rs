//! The task seam: generic modules hold no task facts, tasks plug in through
//! the registry, NLBAC's switching rule and masks come from the task, and the
//! refactor kept every shipped checkpoint's behaviour.

use std::path::{Path, PathBuf};

use nlbac::algo::nlbac::switch::{Acting, BackupSwitch, NeverSwitch};
use nlbac::algo::nlbac::train::{check_switch, task_setup};
use nlbac::algo::nlbac::{NlbacConfig, NlbacTrainer};
use nlbac::algo::registry::{load_controller, resolve_config, resume_run};
use nlbac::checkpoint;
use nlbac::cli::eval::evaluate;
use nlbac::env::{make_env, EpisodeClock, Step};
use nlbac::rng::SeedRng;
use nlbac::task::car_following::{CarFollowingSwitch, CarFollowingSwitchConfig};
use nlbac::task::MaskConvention;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Every `.rs` file under `dir` (or `dir` itself if it is a file).
fn sources(dir: &Path, out: &mut Vec<PathBuf>) {
    if dir.is_file() {
        out.push(dir.to_path_buf());
        return;
    }
    for entry in std::fs::read_dir(dir).unwrap() {
        let p = entry.unwrap().path();
        if p.is_dir() {
            sources(&p, out);
        } else if p.extension().is_some_and(|e| e == "rs") {
            out.push(p);
        }
    }
}

/// The generic modules name no task: no car-following identifier anywhere
/// (docs included), no constant of its module, and no literal index into an
/// observation or a state in code. Prose may still say where a default came
/// from; the facts themselves live in `src/task/`.
#[test]
fn generic_modules_hold_no_car_following_fact() {
    let mut files = Vec::new();
    for m in ["src/algo", "src/constraint", "src/ode", "src/nn", "src/lagrange", "src/buffer.rs", "src/model", "src/optim", "src/rcbf"] {
        sources(&root().join(m), &mut files);
    }
    assert!(files.len() > 40, "found only {} source files", files.len());
    let identifiers =
        ["car_following", "CarFollowing", "car-following", "STATE_DIM", "POS_SCALE", "VEL_SCALE", "D_DESIRED", "VIOLATION_GAP", "CBF_DELTA", "INPUT_INDEX"];
    let mut hits = Vec::new();
    for f in &files {
        let text = std::fs::read_to_string(f).unwrap();
        for (n, line) in text.lines().enumerate() {
            let at = format!("{}:{}: {}", f.strip_prefix(root()).unwrap().display(), n + 1, line.trim());
            if identifiers.iter().any(|id| line.contains(id)) {
                hits.push(at);
                continue;
            }
            let code = line.split("//").next().unwrap_or("");
            for pattern in ["obs[", "state[", ".obs[", "step.state["] {
                let mut rest = code;
                while let Some(i) = rest.find(pattern) {
                    rest = &rest[i + pattern.len()..];
                    if rest.starts_with(|c: char| c.is_ascii_digit()) {
                        hits.push(at.clone());
                    }
                }
            }
        }
    }
    assert!(hits.is_empty(), "task facts in generic modules:\n{}", hits.join("\n"));
}

/// The check above is not vacuous: the car-following task module trips it.
#[test]
fn the_fact_scan_finds_the_facts_where_they_live() {
    let text = std::fs::read_to_string(root().join("src/task/car_following/mod.rs")).unwrap();
    assert!(text.contains("step.obs[4]") && text.contains("CarFollowing"));
}

/// An unknown environment names the registered ones; a duplicate
/// registration is refused.
#[test]
fn the_registry_names_its_tasks() {
    let err = make_env("no-such-task").err().unwrap().to_string();
    assert!(err.contains("car-following") && err.contains("no-such-task"), "{err}");
    let err = nlbac::task::register(std::sync::Arc::new(nlbac::task::car_following::CarFollowingTask)).unwrap_err().to_string();
    assert!(err.contains("already registered"), "{err}");
    assert!(nlbac::task::names().contains(&"car-following".to_string()));
}

/// Every task keeps time and steps through the shared [`EpisodeClock`]:
/// `reset_to` starts it at the given time, each step adds `dt` by repeated
/// float addition, `done` comes exactly at `max_steps`, and a rejected
/// `reset_to` (a non-finite time) names the time and leaves the clock alone.
#[test]
fn every_task_keeps_the_shared_episode_clock() {
    let err = EpisodeClock::starting_at("probe time", f64::NAN).unwrap_err().to_string();
    assert!(err.contains("probe time is NaN"), "{err}");
    let mut clock = EpisodeClock::starting_at("probe time", 0.25).unwrap();
    clock.tick(0.1);
    clock.tick(0.1);
    assert_eq!((clock.time(), clock.steps()), (0.25 + 0.1 + 0.1, 2));
    assert!(clock.time_limit_reached(2) && !clock.time_limit_reached(3));
    assert_eq!(EpisodeClock::default(), EpisodeClock::starting_at("probe time", 0.0).unwrap());

    for name in ["car-following", "unicycle", "pvtol"] {
        let mut env = make_env(name).unwrap();
        let spec = env.spec().clone();
        let start = env.state().to_vec();
        let mid: Vec<f64> = spec.action_low.iter().zip(&spec.action_high).map(|(lo, hi)| 0.5 * (lo + hi)).collect();
        env.reset_to(&start, 1.5).unwrap();
        let mut want_time = 1.5;
        for k in 1..=spec.max_steps {
            let step = env.step(&mid).unwrap();
            want_time += spec.dt;
            assert_eq!((env.steps(), env.time()), (k, want_time), "{name} after {k} steps");
            assert_eq!(step.done, k == spec.max_steps, "{name}: done after {k} of {} steps", spec.max_steps);
        }
        let err = env.reset_to(&start, f64::INFINITY).unwrap_err().to_string();
        assert!(err.contains("reset_to time is inf"), "{name}: {err}");
        assert_eq!((env.steps(), env.time()), (spec.max_steps, want_time), "{name}: a rejected reset_to keeps the clock");
    }
}

/// The resolved NLBAC config holds the task's section and an explicit
/// `target_entropy = -act_dim`; a config in the old flat layout reads the same.
#[test]
fn resolved_config_holds_the_task_section_and_old_layouts_migrate() {
    let v = resolve_config("nlbac", "car-following", None).unwrap();
    assert_eq!(v["task"]["gamma_b"], 0.5);
    assert_eq!(v["task"]["backup"]["unsafe_gap"], 2.5);
    assert_eq!(v["target_entropy"], -1.0);
    assert!(v.get("gamma_b").is_none() && v.get("desired_gap").is_none());
    let old = NlbacConfig::from_json(r#"{"gamma_b": 0.3, "desired_gap": 9.5, "backup": {"max_steps": 9}, "batch_size": 64}"#, "old").unwrap();
    assert_eq!(old.task["gamma_b"], 0.3);
    assert_eq!(old.task["backup"]["max_steps"], 9);
    assert_eq!(old.batch_size, 64);
    // Task values are checked by the task, naming the field.
    let dir = std::env::temp_dir().join(format!("nlbac-seam-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for (text, needle) in [
        (r#"{"task": {"gamma_b": -1}}"#, "task.gamma_b"),
        (r#"{"task": {"gama_b": 0.5}}"#, "gama_b"),
        (r#"{"task": {"backup": {"max_steps": 0}}}"#, "backup.max_steps"),
        (r#"{"task": 3}"#, "task"),
        (r#"{"updates_per_step": 0}"#, "updates_per_step"),
    ] {
        let p = dir.join("bad.json");
        std::fs::write(&p, text).unwrap();
        let err = resolve_config("nlbac", "car-following", Some(&p)).unwrap_err().to_string();
        assert!(err.contains(needle), "{text}: {err}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

fn step_with(obs: Vec<f64>, reached: bool, done: bool, terminated: bool) -> Step {
    Step {
        state: obs.clone(),
        obs,
        reward: 0.0,
        lyapunov_cost: 0.0,
        safety_cost: 0.0,
        violations: 0,
        reached,
        done,
        terminated,
        barrier_signal: 0.0,
        lyapunov_input_before: vec![],
        lyapunov_input_after: vec![],
    }
}

/// Masks: 0 only at a true terminal by default; the reference convention of
/// the authors' other tasks bootstraps at the last step even when terminal.
#[test]
fn masks_follow_the_task_convention() {
    let terminal = step_with(vec![0.0], true, false, true);
    let truncated = step_with(vec![0.0], false, true, false);
    let plain = step_with(vec![0.0], false, false, false);
    assert_eq!(MaskConvention::Terminal.mask(&terminal, 10, 300), 0.0);
    assert_eq!(MaskConvention::Terminal.mask(&truncated, 300, 300), 1.0);
    assert_eq!(MaskConvention::Terminal.mask(&plain, 10, 300), 1.0);
    assert_eq!(MaskConvention::Reference.mask(&terminal, 10, 300), 0.0);
    assert_eq!(MaskConvention::Reference.mask(&step_with(vec![0.0], true, true, true), 300, 300), 1.0);
    assert_eq!(MaskConvention::Reference.mask(&plain, 10, 300), 1.0);
}

/// The car-following rule hands over when the rear gap is unsafe at the
/// CLF target and back after `max_steps`; `NeverSwitch` never does.
#[test]
fn switching_rules_hand_over_and_back() {
    let mut rule = CarFollowingSwitch::new(CarFollowingSwitchConfig { max_steps: 3, ..CarFollowingSwitchConfig::default() });
    rule.reset(Some(0));
    // Positions / 100: p3 = 0.3, p4 = 0.2, p5 = 0.19 (rear gap 1 m < 2.5 m).
    let unsafe_rear = step_with(vec![0.0, 0.0, 0.0, 0.0, 0.30, 0.0, 0.20, 0.0, 0.19, 0.0], true, false, false);
    rule.observe(&unsafe_rear);
    assert_eq!(rule.acting(), Acting::Backup);
    for _ in 0..3 {
        rule.observe(&unsafe_rear);
    }
    assert_eq!((rule.acting(), rule.backup_steps()), (Acting::Primary, 3));
    let mut never = NeverSwitch;
    never.observe(&unsafe_rear);
    assert_eq!(never.acting(), Acting::Primary);
    assert_eq!(rule.describe()["rule"], "car_following");
}

/// A run records its switching rule; a controller built with another rule
/// is refused with a one-line error, and `set_switch` is what gets recorded.
#[test]
fn the_checkpoint_records_the_switching_rule() {
    let dir = std::env::temp_dir().join(format!("nlbac-seam-switch-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = NlbacConfig::from_json(r#"{"hidden": 16, "node_hidden": [8], "batch_size": 16, "start_steps": 20, "replay_capacity": 4096}"#, "tiny").unwrap();
    let mut run = NlbacTrainer::with_defaults(cfg.clone(), "car-following", 1).unwrap();
    run.save(&dir).unwrap();
    let ck = checkpoint::load(&dir.join("checkpoint.safetensors")).unwrap();
    assert_eq!(ck.meta.state["switch"]["rule"], "car_following");
    assert_eq!(ck.meta.state["switch"]["max_steps"], 15);
    check_switch(&ck, task_setup("car-following", &cfg).unwrap().1.switch.as_ref()).unwrap();
    let err = check_switch(&ck, &NeverSwitch).unwrap_err().to_string();
    assert!(err.contains("switching rule") && !err.contains('\n'), "{err}");
    run.set_switch(Box::new(NeverSwitch));
    run.save(&dir).unwrap();
    let ck = checkpoint::load(&dir.join("checkpoint.safetensors")).unwrap();
    assert_eq!(ck.meta.state["switch"]["rule"], "never");
    let err = load_controller(&dir.join("checkpoint.safetensors")).err().unwrap().to_string();
    assert!(err.contains("switching rule"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Every shipped checkpoint (NLBAC's in the config layout before the task
/// seam, all with the RNG state in the hex form of before rand_chacha's serde)
/// loads and evaluates to the numbers the code before the refactor printed
/// (`nlbac eval --checkpoint F --episodes 2 --seed 5` at e5fc524, on an AVX2
/// machine; on other numerics the rewards are checked to 1e-5, see below). The list is
/// every file of `checkpoints/` (the benchmark's files on the other tasks,
/// written later, are checked against `checkpoints/README.md`'s table); run checkpoints under
/// `experiments/results*/<algo>/s<seed>/` (none is committed) load and
/// evaluate too.
#[test]
fn shipped_checkpoints_evaluate_as_before_the_refactor() {
    let expected = [
        ("cpo", -0.0450901351362204, 22.0),
        ("lac", 54.589121584158754, 4.0),
        ("mbppo-lag", -0.0735625112264996, 0.0),
        ("nlbac", 243.48790635687482, 0.0),
        ("ppo-lag", 70.62809512631077, 0.0),
        ("sac-rcbf", 71.90673141450613, 0.0),
        ("trpo-lag", -0.0578566759614645, 23.0),
    ];
    let mut shipped: Vec<String> = std::fs::read_dir(root().join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".safetensors"))
        .collect();
    shipped.sort();
    // The benchmark's seed-0 checkpoints on the other tasks (checkpoints/README.md): both tasks
    // reset to a fixed state, so a deterministic episode is the README's 10-episode mean.
    let other_tasks = [
        ("cpo", "pvtol", -373.69649343474174, 866.0),
        ("cpo", "unicycle", -372.0278656352035, 0.0),
        ("lac", "pvtol", 1487.5528335607507, 0.0),
        ("lac", "unicycle", -761.789264515541, 0.0),
        ("mbppo-lag", "pvtol", -230.14727684148775, 588.0),
        ("mbppo-lag", "unicycle", -57.42903660414173, 0.0),
        ("nlbac", "pvtol", 1498.0491069756254, 6.0),
        ("nlbac", "unicycle", 694.2985464598937, 5.0),
        ("ppo-lag", "pvtol", -550.660356995989, 950.0),
        ("ppo-lag", "unicycle", 658.3676990774801, 0.0),
        ("sac-rcbf", "pvtol", 1493.5786914366236, 0.0),
        ("sac-rcbf", "unicycle", -676.6597542631246, 0.0),
        ("trpo-lag", "pvtol", -775.0430822875004, 1064.0),
        ("trpo-lag", "unicycle", 528.4208766564227, 0.0),
    ];
    let mut listed: Vec<String> = expected.iter().map(|(algo, ..)| format!("{algo}__car-following__s0.safetensors")).collect();
    listed.extend(other_tasks.iter().map(|(algo, task, ..)| format!("{algo}__{task}__s0.safetensors")));
    listed.sort();
    assert_eq!(shipped, listed, "every file of checkpoints/ is checked");
    // The numbers were printed with gemm's AVX2+FMA kernels and faer's AVX2
    // ones (an AVX2 CPU). With those numerics they hold to 1e-9; with others
    // (an AVX-512 CPU rounds its products differently) the rewards of these
    // closed-loop episodes move in the 8th-10th digit (at most 6e-7 relative,
    // SAC-RCBF on Unicycle, seen on an AVX-512 AMD EPYC), so 1e-5 there. The
    // violation counts hold exactly on both.
    let numerics = nlbac::provenance::Numerics::current();
    let recorded_numerics = numerics.gemm_kernels == "fma" && numerics.linalg_kernels == "avx2+fma";
    let rel_tol = if recorded_numerics { 1e-9 } else { 1e-5 };
    let mut off = Vec::new();
    let mut check = |name: String, path: &Path, episodes: u64, reward_mean: f64, violations_mean: f64| {
        let s = evaluate(path, episodes, 5, false, &mut std::io::sink()).unwrap()["summary"].clone();
        let (r, v) = (s["reward_mean"].as_f64().unwrap(), s["violations_mean"].as_f64().unwrap());
        if (r - reward_mean).abs() > rel_tol * reward_mean.abs().max(1.0) || v != violations_mean {
            off.push(format!("{name}: reward {r} vs {reward_mean}, violations {v} vs {violations_mean}"));
        }
    };
    for (algo, task, reward_mean, violations_mean) in other_tasks {
        let path = root().join(format!("checkpoints/{algo}__{task}__s0.safetensors"));
        check(format!("{algo} on {task}"), &path, 1, reward_mean, violations_mean);
    }
    for (algo, reward_mean, violations_mean) in expected {
        let path = root().join(format!("checkpoints/{algo}__car-following__s0.safetensors"));
        assert!(checkpoint::load(&path).unwrap().meta.state["rng"]["seed"].is_string(), "{algo}: the old RNG form");
        check(algo.to_string(), &path, 2, reward_mean, violations_mean);
    }
    assert!(off.is_empty(), "off by more than {rel_tol:e} (relative) with {numerics:?}: {off:#?}");
    for results in std::fs::read_dir(root().join("experiments")).unwrap().map(|e| e.unwrap().path()) {
        if !results.file_name().unwrap().to_string_lossy().starts_with("results") || !results.is_dir() {
            continue;
        }
        for run in std::fs::read_dir(&results).unwrap().flat_map(|algo| std::fs::read_dir(algo.unwrap().path()).into_iter().flatten()) {
            let path = run.unwrap().path().join("checkpoint.safetensors");
            if path.is_file() {
                let s = evaluate(&path, 1, 5, false, &mut std::io::sink()).unwrap()["summary"].clone();
                assert!(s["reward_mean"].as_f64().unwrap().is_finite(), "{}", path.display());
            }
        }
    }
}

/// The shipped files that need no side file (on-policy methods, MBPPO-Lag)
/// resume, with their run state typed and the RNG in the old hex form, and
/// the resumed episode is the same when the file's RNG state is first
/// rewritten in rand_chacha's serde form (what this build writes). A missing
/// or malformed state field is a one-line error naming the file and the field.
#[test]
fn shipped_checkpoints_resume_from_either_rng_form() {
    let dir = std::env::temp_dir().join(format!("nlbac-seam-resume-{}", std::process::id()));
    let episode = |algo: &str, run_dir: &Path, ck: &checkpoint::Checkpoint| {
        let mut run = resume_run(algo, "car-following", &ck.meta.config, run_dir)?;
        let row = run.run_episode(&mut |_, _| {})?.row;
        Ok::<_, nlbac::NlbacError>(row.0.into_iter().filter(|(k, _)| !k.ends_with("_second") && !k.ends_with("_seconds")).collect::<Vec<_>>())
    };
    // Rewrite the checkpoint of `src` into `run_dir` with its state edited.
    let rewrite = |src: &checkpoint::Checkpoint, run_dir: &Path, edit: &dyn Fn(&mut serde_json::Value)| {
        std::fs::create_dir_all(run_dir).unwrap();
        let mut meta = src.meta.clone();
        edit(&mut meta.state);
        let tensors: Vec<_> = src.names().map(|n| (n.to_string(), src.get(n).unwrap().clone())).collect();
        checkpoint::save(&run_dir.join("checkpoint.safetensors"), &meta, &tensors).unwrap();
    };
    for algo in ["cpo", "ppo-lag", "trpo-lag", "mbppo-lag"] {
        let ck = checkpoint::load(&root().join(format!("checkpoints/{algo}__car-following__s0.safetensors"))).unwrap();
        let (hex, serde_form) = (dir.join(format!("{algo}-hex")), dir.join(format!("{algo}-serde")));
        rewrite(&ck, &hex, &|_| {});
        rewrite(&ck, &serde_form, &|state| {
            let rng: SeedRng = nlbac::rng::stored::deserialize(&state["rng"]).unwrap();
            state["rng"] = serde_json::to_value(&rng).unwrap();
        });
        assert!(checkpoint::load(&serde_form.join("checkpoint.safetensors")).unwrap().meta.state["rng"]["seed"].is_array());
        let (a, b) = (episode(algo, &hex, &ck).unwrap(), episode(algo, &serde_form, &ck).unwrap());
        assert_eq!(a, b, "{algo}: the episode after resuming");
        assert!(a.iter().any(|(k, v)| k == "episode" && v == "200"), "{algo}: {a:?}");
    }
    let ck = checkpoint::load(&root().join("checkpoints/ppo-lag__car-following__s0.safetensors")).unwrap();
    let bad = dir.join("bad");
    for (edit, needles) in [
        (
            &(|s: &mut serde_json::Value| drop(s.as_object_mut().unwrap().remove("episode"))) as &dyn Fn(&mut serde_json::Value),
            &["missing field `episode`"][..],
        ),
        (&|s: &mut serde_json::Value| s["updates"] = "many".into(), &["`updates`", "invalid type"]),
        (&|s: &mut serde_json::Value| s["rng"]["stream"] = (-1).into(), &["`rng`", "RNG state", "stream"]),
        (&|s: &mut serde_json::Value| s["rng"]["seed"] = "abc".into(), &["`rng`", "64 hex digits"]),
    ] {
        rewrite(&ck, &bad, edit);
        let err = episode("ppo-lag", &bad, &ck).unwrap_err().to_string();
        assert!(!err.contains('\n') && err.contains(&bad.join("checkpoint.safetensors").display().to_string()), "{err}");
        for n in needles {
            assert!(err.contains(n), "expected {n:?} in {err}");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}
