//! Library-level tests of `nlbac train` / `eval` / `act` (`nlbac::cli`):
//! determinism, exact resumption, run-directory guards, config validation,
//! non-finite detection, checkpoint contents and evaluation.
//!
//! Every run uses a tiny config (hidden 16, batch 32) so that an episode
//! (300 env steps) takes well under a few seconds in release.
//!
//! Candle's CPU matmul runs on rayon with one thread per core; for these tiny
//! matrices on a busy machine the spinning workers make a run about 5x slower
//! (mostly system time). [`single_threaded`] therefore sets
//! `RAYON_NUM_THREADS=1` (read by candle at every matmul) unless the caller
//! already set it; results are deterministic either way.

mod common;
use common::{checkpoint_bits, non_timing, read_csv, single_threaded, train_options, TempDir};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use nlbac::algo::nlbac::train::{build_agent, task_setup};
use nlbac::algo::nlbac::{NlbacAgent, NlbacConfig};
use nlbac::checkpoint;
use nlbac::cli::eval::{act, evaluate};
use nlbac::cli::train::{run_train, TrainOptions};
use nlbac::rng::seeded;
use nlbac::NlbacError;
use serde_json::Value;

/// The tiny config of these tests.
const TINY: &str = r#"{"batch_size": 32, "hidden": 16, "node_hidden": [16], "start_steps": 60, "node_batch_cap": 256, "updates_per_step": 1}"#;

fn opts(out: &Path, config: &Path, seed: u64, episodes: u64, checkpoint_every: u64) -> TrainOptions {
    train_options("nlbac", seed, out, config, episodes, checkpoint_every)
}

fn column(path: &Path, name: &str) -> Vec<String> {
    let (header, rows) = read_csv(path);
    let i = header.iter().position(|h| h == name).unwrap_or_else(|| panic!("no column {name} in {header:?}"));
    rows.iter().map(|r| r[i].clone()).collect()
}

fn assert_same_checkpoints(a: &Path, b: &Path) {
    assert_same_tensors(a, b);
    let (ca, cb) = (checkpoint::load(a).unwrap(), checkpoint::load(b).unwrap());
    assert_eq!(ca.meta.episode, cb.meta.episode);
    assert_eq!(ca.meta.step, cb.meta.step);
    assert_eq!(ca.meta.seed, cb.meta.seed);
    assert_eq!(ca.meta.config, cb.meta.config);
    assert_eq!(ca.meta.state["agent"], cb.meta.state["agent"], "agent scalar state");
    assert_eq!(ca.meta.state["rng"], cb.meta.state["rng"], "rng state");
    assert_eq!(ca.meta.state["total_steps"], cb.meta.state["total_steps"]);
    // The memory side files too.
    for f in ["memory.safetensors", "node_memory.safetensors"] {
        assert_same_tensors(&a.with_file_name(f), &b.with_file_name(f));
        let (ma, mb) = (checkpoint::load(&a.with_file_name(f)).unwrap(), checkpoint::load(&b.with_file_name(f)).unwrap());
        assert_eq!(ma.meta.state, mb.meta.state, "{f} state");
    }
}

/// Same tensor names, dtypes, shapes and bytes.
fn assert_same_tensors(a: &Path, b: &Path) {
    let (ta, tb) = (checkpoint_bits(a), checkpoint_bits(b));
    let na: Vec<&String> = ta.keys().collect();
    let nb: Vec<&String> = tb.keys().collect();
    assert_eq!(na, nb, "tensor names differ");
    for (name, va) in &ta {
        let vb = &tb[name];
        assert_eq!(va.0, vb.0, "dtype of {name}");
        assert_eq!(va.1, vb.1, "shape of {name}");
        assert!(va.2 == vb.2, "tensor {name} of {} differs bit for bit", a.display());
    }
}

/// Copy the plain files of `from` into a new directory `to`.
fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
    }
}

/// Train a tiny 1-episode run into `dir/run`; returns the checkpoint path.
fn tiny_checkpoint(dir: &TempDir) -> PathBuf {
    let cfg = dir.file("tiny.json", TINY);
    let out = dir.path().join("run");
    assert_eq!(run_train(&opts(&out, &cfg, 3, 1, 1)).unwrap(), 1);
    out.join("checkpoint.safetensors")
}

// ---------------------------------------------------------------------------
// 1. Determinism
// ---------------------------------------------------------------------------

#[test]
fn same_seed_same_progress_other_seed_other_rewards() {
    let dir = TempDir::new("determinism");
    let cfg = dir.file("tiny.json", TINY);
    let (a, b, c) = (dir.path().join("a"), dir.path().join("b"), dir.path().join("c"));
    // The three runs are independent: run them side by side (this also checks
    // that concurrent runs in one process do not disturb each other).
    std::thread::scope(|s| {
        let runs = [(&a, 7), (&b, 7), (&c, 8)].map(|(out, seed)| {
            let o = opts(out, &cfg, seed, 3, 10);
            s.spawn(move || run_train(&o))
        });
        for r in runs {
            assert_eq!(r.join().unwrap().unwrap(), 3);
        }
    });

    let (header, rows) = read_csv(&a.join("progress.csv"));
    assert_eq!(rows.len(), 3);
    for col in ["episode", "steps", "reward", "violations", "safety_cost", "reached", "backup_steps", "alpha", "wall_seconds", "updates_per_second"] {
        assert!(header.iter().any(|h| h == col), "header lacks {col}: {header:?}");
    }
    assert!(header.iter().any(|h| h.starts_with("lambda_")), "no lambda_* column: {header:?}");
    assert!(header.iter().any(|h| h.starts_with("loss_")), "no loss_* column: {header:?}");
    assert_eq!(column(&a.join("progress.csv"), "episode"), ["0", "1", "2"]);
    assert_eq!(column(&a.join("progress.csv"), "steps"), ["300", "300", "300"]);

    let (ra, rb) = (non_timing(&a.join("progress.csv")), non_timing(&b.join("progress.csv")));
    assert_eq!(ra, rb, "same seed and config gave different progress.csv");
    // Some update happened and its losses are logged as finite numbers.
    let last = &ra[2];
    let qf1: f64 = last["loss_qf1"].parse().unwrap();
    assert!(qf1.is_finite(), "loss_qf1 of episode 2 is {qf1}");

    let rew_a = column(&a.join("progress.csv"), "reward");
    let rew_c = column(&c.join("progress.csv"), "reward");
    assert_ne!(rew_a, rew_c, "seeds 7 and 8 gave the same rewards");
}

// ---------------------------------------------------------------------------
// 2. Resume equals uninterrupted
// ---------------------------------------------------------------------------

#[test]
fn resume_is_bit_identical_to_an_uninterrupted_run() {
    let dir = TempDir::new("resume");
    let cfg = dir.file("tiny.json", TINY);
    let (a, b, k) = (dir.path().join("a"), dir.path().join("b"), dir.path().join("killed"));

    // A: 4 episodes straight, in its own thread, while B runs 2 episodes.
    std::thread::scope(|s| {
        let oa = opts(&a, &cfg, 11, 4, 2);
        let ta = s.spawn(move || run_train(&oa));
        assert_eq!(run_train(&opts(&b, &cfg, 11, 2, 2)).unwrap(), 2);
        assert_eq!(read_csv(&b.join("progress.csv")).1.len(), 2);
        assert_eq!(checkpoint::load(&b.join("checkpoint.safetensors")).unwrap().meta.episode, 2);

        // B': a run killed after episode 3 was logged but before its
        // checkpoint (progress.csv has 3 rows, the checkpoint is at episode
        // 2). Built from a copy of B's directory at episode 2 plus a bogus
        // third row: resuming must drop that row and re-run the episode.
        copy_dir(&b, &k);
        let csv_k = k.join("progress.csv");
        let (header, rows) = read_csv(&csv_k);
        let mut bogus = rows[1].clone();
        for (col, v) in [("episode", "2"), ("reward", "12345"), ("violations", "999")] {
            bogus[header.iter().position(|h| h == col).unwrap()] = v.into();
        }
        let mut text = std::fs::read_to_string(&csv_k).unwrap();
        text.push_str(&bogus.join(","));
        text.push('\n');
        std::fs::write(&csv_k, text).unwrap();
        assert_eq!(read_csv(&csv_k).1.len(), 3);

        // Resume B and B' to 4 episodes, side by side.
        let mut ok = opts(&k, &cfg, 11, 4, 2);
        ok.resume = true;
        let tk = s.spawn(move || run_train(&ok));
        let mut ob = opts(&b, &cfg, 11, 4, 2);
        ob.resume = true;
        assert_eq!(run_train(&ob).unwrap(), 4);
        assert_eq!(tk.join().unwrap().unwrap(), 4);
        assert_eq!(ta.join().unwrap().unwrap(), 4);
    });

    let csv_a = non_timing(&a.join("progress.csv"));
    assert_eq!(csv_a.len(), 4);
    assert_eq!(csv_a, non_timing(&b.join("progress.csv")), "resumed progress.csv differs");
    assert_same_checkpoints(&a.join("checkpoint.safetensors"), &b.join("checkpoint.safetensors"));

    assert_eq!(csv_a, non_timing(&k.join("progress.csv")), "resume after a kill: progress.csv differs");
    assert_same_checkpoints(&a.join("checkpoint.safetensors"), &k.join("checkpoint.safetensors"));
}

/// A kill between writing the memory side files and the checkpoint leaves
/// memories newer than the checkpoint (`NlbacTrainer::save` writes the
/// memories first). Resuming from such a directory must be refused, not
/// silently continue with transitions from episodes the checkpoint has not
/// seen (which breaks the bit-for-bit promise without any sign).
#[test]
fn resume_refuses_memories_newer_than_the_checkpoint() {
    let dir = TempDir::new("stale_checkpoint");
    let cfg = dir.file("tiny.json", TINY);
    let out = dir.path().join("run");
    assert_eq!(run_train(&opts(&out, &cfg, 13, 1, 1)).unwrap(), 1);
    let ck1 = std::fs::read(out.join("checkpoint.safetensors")).unwrap();
    let mut o = opts(&out, &cfg, 13, 2, 1);
    o.resume = true;
    assert_eq!(run_train(&o).unwrap(), 2);
    // Simulate the kill: memories of episode 2, checkpoint of episode 1.
    std::fs::write(out.join("checkpoint.safetensors"), &ck1).unwrap();
    let mem = checkpoint::load(&out.join("memory.safetensors")).unwrap();
    assert_eq!((mem.meta.episode, checkpoint::load(&out.join("checkpoint.safetensors")).unwrap().meta.episode), (2, 1));
    match run_train(&o) {
        Err(e) => {
            let msg = e.to_string();
            assert!(msg.contains("memory"), "the error should name the memory side file: {msg}");
        }
        Ok(n) => panic!("resumed to episode {n} from a checkpoint at episode 1 with memories of episode 2"),
    }
}

// ---------------------------------------------------------------------------
// 3./4. Run-directory guards
// ---------------------------------------------------------------------------

#[test]
fn existing_run_needs_resume_or_force() {
    let dir = TempDir::new("guards");
    let cfg = dir.file("tiny.json", TINY);
    let out = dir.path().join("run");
    assert_eq!(run_train(&opts(&out, &cfg, 1, 1, 1)).unwrap(), 1);

    let err = run_train(&opts(&out, &cfg, 1, 2, 1)).unwrap_err().to_string();
    assert!(err.contains("--resume") && err.contains("--force"), "{err}");
    assert_eq!(read_csv(&out.join("progress.csv")).1.len(), 1, "a refused run must not touch the directory");

    let mut force = opts(&out, &cfg, 1, 1, 1);
    force.force = true;
    assert_eq!(run_train(&force).unwrap(), 1);
    let (_, rows) = read_csv(&out.join("progress.csv"));
    assert_eq!(rows.len(), 1, "--force must start over");
    assert_eq!(checkpoint::load(&out.join("checkpoint.safetensors")).unwrap().meta.episode, 1);
}

#[test]
fn resume_with_another_config_or_seed_is_refused() {
    let dir = TempDir::new("resume_mismatch");
    let cfg = dir.file("tiny.json", TINY);
    let other = dir.file("other.json", TINY.replace("\"hidden\": 16", "\"hidden\": 8"));
    let out = dir.path().join("run");
    assert_eq!(run_train(&opts(&out, &cfg, 5, 1, 1)).unwrap(), 1);

    let mut o = opts(&out, &other, 5, 2, 1);
    o.resume = true;
    let err = run_train(&o).unwrap_err();
    assert!(matches!(err, NlbacError::Config(_)), "{err:?}");
    assert!(err.to_string().contains("config"), "{err}");

    let mut s = opts(&out, &cfg, 6, 2, 1);
    s.resume = true;
    let err = run_train(&s).unwrap_err().to_string();
    assert!(err.contains("seed"), "{err}");
    assert!(err.contains('5') && err.contains('6'), "message should name both seeds: {err}");

    // Neither refusal touched the run.
    assert_eq!(read_csv(&out.join("progress.csv")).1.len(), 1);
    assert_eq!(checkpoint::load(&out.join("checkpoint.safetensors")).unwrap().meta.episode, 1);

    // A config file that spells out a default resolves to the same config: accepted.
    let same = dir.file("same.json", TINY.replace('}', r#", "gamma": 0.99}"#));
    let mut o = opts(&out, &same, 5, 2, 1);
    o.resume = true;
    assert_eq!(run_train(&o).unwrap(), 2);
    assert_eq!(read_csv(&out.join("progress.csv")).1.len(), 2);
}

// ---------------------------------------------------------------------------
// 5. Config validation
// ---------------------------------------------------------------------------

#[test]
fn config_typos_and_bad_values_are_named() {
    let dir = TempDir::new("config");
    let typo = dir.file("typo.json", r#"{"batch_sise": 32}"#);
    let gamma = dir.file("gamma.json", r#"{"gamma": 2.0}"#);
    let nested = dir.file("nested.json", r#"{"backup": {"max_step": 3}}"#);
    for (file, word) in [(&typo, "batch_sise"), (&gamma, "gamma"), (&nested, "max_step")] {
        let out = dir.path().join("run");
        let err = run_train(&opts(&out, file, 0, 1, 1)).unwrap_err();
        let msg = err.to_string();
        assert!(matches!(err, NlbacError::Json { .. } | NlbacError::Config(_)), "{err:?}");
        assert!(msg.contains(word), "error should name `{word}`: {msg}");
        assert!(!out.join("progress.csv").exists() && !out.join("config.json").exists(), "nothing may be written");
    }
    // The same through the config parser itself.
    let err = NlbacConfig::from_json(r#"{"batch_sise": 32}"#, "cfg").unwrap_err().to_string();
    assert!(err.contains("batch_sise"), "{err}");
    let err = NlbacConfig::from_json(r#"{"gamma": 2.0}"#, "cfg").unwrap_err().to_string();
    assert!(err.contains("gamma"), "{err}");

    // A missing config file names the path.
    let missing = dir.path().join("nope.json");
    let err = run_train(&opts(&dir.path().join("run"), &missing, 0, 1, 1)).unwrap_err().to_string();
    assert!(err.contains("nope.json"), "{err}");

    // The tiny config itself is fine and overrides only what it names.
    let c = NlbacConfig::from_json(TINY, "tiny").unwrap();
    assert_eq!((c.batch_size, c.hidden, c.node_hidden.clone()), (32, 16, vec![16]));
    assert_eq!(c.gamma, NlbacConfig::default().gamma);
}

// ---------------------------------------------------------------------------
// 6. Non-finite detection
// ---------------------------------------------------------------------------

fn assert_nonfinite_stop(dir: &TempDir, name: &str, config: &str) {
    let cfg = dir.file(&format!("{name}.json"), config);
    let out = dir.path().join(name);
    let err = run_train(&opts(&out, &cfg, 0, 3, 1)).expect_err("a 1e30 learning rate must diverge");
    let msg = err.to_string();
    eprintln!("{name}: {msg}");
    assert!(matches!(err, NlbacError::NonFinite(_)), "{name}: expected NonFinite, got {err:?}");
    assert!(msg.contains("update"), "{name}: {msg}");
    assert!(["critic", "lyapunov", "policy", "node"].iter().any(|n| msg.contains(n)), "{name}: message names no network: {msg}");
    let ck_path = out.join("checkpoint.safetensors");
    if ck_path.exists() {
        let ck = checkpoint::load(&ck_path).unwrap();
        for n in ck.names() {
            let t = ck.get(n).unwrap();
            let v = t.flatten_all().unwrap().to_dtype(DType::F64).unwrap().to_vec1::<f64>().unwrap();
            assert!(v.iter().all(|x| x.is_finite()), "{name}: checkpoint tensor {n} is not finite");
        }
        // It still drives the controller.
        let a = act_f64(&ck_path, &[0.0; 10]);
        assert!(a[0].is_finite(), "{name}: action {a:?}");
    }
}

#[test]
fn diverging_run_stops_with_nonfinite_error() {
    let dir = TempDir::new("nonfinite");
    let lr = r#""critic_lr": 1e30, "lyapunov_lr": 1e30"#;
    // Updates start in episode 0: no checkpoint before the failure.
    assert_nonfinite_stop(&dir, "early", &TINY.replace('}', &format!(", {lr}}}")));
    // batch 320 > 300 steps: no update in episode 0, whose checkpoint is written,
    // then the run diverges in episode 1.
    let late = TINY.replace("\"batch_size\": 32", "\"batch_size\": 320").replace('}', &format!(", {lr}}}"));
    assert_nonfinite_stop(&dir, "late", &late);
    let ck = checkpoint::load(&dir.path().join("late/checkpoint.safetensors")).expect("episode-0 checkpoint");
    assert_eq!(ck.meta.episode, 1);
    // Other networks diverging are caught too.
    assert_nonfinite_stop(&dir, "policy", &TINY.replace('}', r#", "policy_lr": 1e30}"#));
    assert_nonfinite_stop(&dir, "node", &TINY.replace('}', r#", "node_lr": 1e30}"#));
}

// ---------------------------------------------------------------------------
// 7. Checkpoint contents
// ---------------------------------------------------------------------------

#[test]
fn checkpoint_holds_every_network_optimizer_and_scalar_state() {
    let dir = TempDir::new("contents");
    let path = tiny_checkpoint(&dir);
    let ck = checkpoint::load(&path).unwrap();
    let names: Vec<&str> = ck.names().collect();
    for prefix in ["policy.", "backup_policy.", "critic.", "critic_target.", "lyapunov.", "lyapunov_target.", "node.", "optim."] {
        assert!(names.iter().any(|n| n.starts_with(prefix)), "no tensor under {prefix}: {names:?}");
    }
    assert!(names.contains(&"log_alpha") && names.contains(&"backup_log_alpha"), "{names:?}");
    assert_eq!(ck.get("log_alpha").unwrap().dims(), [1]);

    // Every parameter of every network, with [out, in] f32 weights.
    let expect: &[(&str, &[usize])] = &[
        ("policy.linear1.weight", &[16, 10]),
        ("policy.linear1.bias", &[16]),
        ("policy.linear2.weight", &[16, 16]),
        ("policy.mean_linear.weight", &[1, 16]),
        ("policy.log_std_linear.weight", &[1, 16]),
        ("backup_policy.linear1.weight", &[16, 10]),
        ("critic.linear1.weight", &[16, 11]),
        ("critic.linear3.weight", &[1, 16]),
        ("critic.linear4.weight", &[16, 11]),
        ("critic.linear6.weight", &[1, 16]),
        ("critic_target.linear1.weight", &[16, 11]),
        ("lyapunov.linear3.weight", &[1, 16]),
        ("lyapunov_target.linear3.weight", &[1, 16]),
    ];
    for (name, shape) in expect {
        let t = ck.tensor(name, shape).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(t.dtype(), DType::F32, "{name}");
    }
    // Lyapunov input width = linear1's in.
    let l1 = ck.get("lyapunov.linear1.weight").unwrap();
    assert_eq!(l1.dims()[0], 16);
    // The NODE vector field: one hidden layer of 16.
    let node: Vec<&str> = names.iter().copied().filter(|n| n.starts_with("node.")).collect();
    assert!(node.iter().any(|n| n.ends_with(".weight")), "{node:?}");
    for n in &node {
        if n.ends_with(".weight") {
            let d = ck.get(n).unwrap().dims();
            assert!(d[0] == 16 || d[1] == 16, "{n}: {d:?}");
        }
    }
    // Every trained parameter has its Adam moments and step.
    for n in ["policy.linear1.weight", "critic.linear1.weight", "lyapunov.linear1.weight", node[0]] {
        for s in ["exp_avg", "exp_avg_sq"] {
            let m = ck.get(&format!("optim.{n}.{s}")).unwrap_or_else(|| panic!("no optim.{n}.{s}: {names:?}"));
            assert_eq!(m.dims(), ck.get(n).unwrap().dims(), "optim.{n}.{s}");
        }
        assert!(ck.get(&format!("optim.{n}.step")).is_some(), "no optim.{n}.step");
    }
    assert!(names.iter().any(|n| n.starts_with("optim.") && n.contains("log_alpha")), "no temperature Adam state");
    // After 1 episode with batch 32 the networks were updated.
    let step = ck.get("optim.critic.linear1.weight.step").unwrap().to_dtype(DType::F64).unwrap().to_vec1::<f64>().unwrap()[0];
    assert!(step > 0.0, "critic Adam step {step}");

    // Metadata.
    assert_eq!(ck.meta.algo, "nlbac");
    assert_eq!(ck.meta.env, "car-following");
    assert_eq!(ck.meta.episode, 1);
    assert_eq!(ck.meta.step, 300);
    assert_eq!(ck.meta.seed, 3);
    let cfg: NlbacConfig = serde_json::from_value(ck.meta.config.clone()).unwrap();
    // The saved config is the resolved one: TINY over the defaults, with the
    // task's section and `target_entropy = -act_dim` written out.
    let resolved = nlbac::cli::train::load_config("car-following", Some(&dir.file("again.json", TINY))).unwrap();
    assert_eq!(cfg, resolved);
    assert_eq!((cfg.task["gamma_b"].as_f64(), cfg.target_entropy), (Some(0.5), Some(-1.0)));
    let saved_json = std::fs::read_to_string(path.with_file_name("config.json")).unwrap();
    assert_eq!(NlbacConfig::from_json(&saved_json, "config.json").unwrap(), cfg);
    let agent = &ck.meta.state["agent"];
    for key in ["updates", "penalty", "alpha", "backup_alpha", "multipliers", "backup_multipliers", "constraints"] {
        assert!(!agent[key].is_null(), "agent state lacks {key}: {agent}");
    }
    assert_eq!(agent["multipliers"].as_array().unwrap().len(), 3);
    assert_eq!(agent["backup_multipliers"].as_array().unwrap().len(), 2);
    assert_eq!(agent["updates"].as_u64().unwrap() as f64, step, "agent updates vs critic Adam step");
    assert!(ck.meta.state["rng"].is_object());
    assert_eq!(ck.meta.state["total_steps"], 300);
}

// ---------------------------------------------------------------------------
// 8. eval / act
// ---------------------------------------------------------------------------

/// `act` with its action as f64 (whatever float type it returns).
#[allow(clippy::unnecessary_cast)]
fn act_f64(path: &Path, obs: &[f64]) -> Vec<f64> {
    act(path, obs).unwrap_or_else(|e| panic!("act {}: {e}", path.display())).into_iter().map(|v| v as f64).collect()
}

/// An agent rebuilt from a checkpoint's config and networks.
fn agent_from(ck: &checkpoint::Checkpoint) -> NlbacAgent {
    let cfg = NlbacConfig::from_value(&ck.meta.config, "checkpoint config").unwrap();
    let (env, parts) = task_setup(&ck.meta.env, &cfg).unwrap();
    let (agent, _, _) = build_agent(cfg, env.as_ref(), parts, &mut seeded(0)).unwrap();
    agent.import_networks(ck).unwrap();
    agent
}

/// `scale * tanh(mean(obs))` computed in f64 from the checkpoint's weights.
fn manual_action(ck: &checkpoint::Checkpoint, obs: &[f64]) -> f64 {
    let get = |n: &str| -> (Vec<usize>, Vec<f64>) {
        let t = ck.get(n).unwrap();
        (t.dims().to_vec(), t.flatten_all().unwrap().to_dtype(DType::F64).unwrap().to_vec1::<f64>().unwrap())
    };
    let layer = |x: &[f64], name: &str, relu: bool| -> Vec<f64> {
        let (wd, w) = get(&format!("policy.{name}.weight"));
        let (_, b) = get(&format!("policy.{name}.bias"));
        (0..wd[0])
            .map(|o| {
                let s = b[o] + (0..wd[1]).map(|i| w[o * wd[1] + i] * x[i]).sum::<f64>();
                if relu {
                    s.max(0.0)
                } else {
                    s
                }
            })
            .collect()
    };
    let h = layer(obs, "linear1", true);
    let h = layer(&h, "linear2", true);
    let m = layer(&h, "mean_linear", false);
    3.0 * m[0].tanh()
}

#[test]
fn act_and_evaluate_run_the_trained_policy() {
    let dir = TempDir::new("eval");
    let path = tiny_checkpoint(&dir);
    let ck = checkpoint::load(&path).unwrap();
    let agent = agent_from(&ck);
    for obs in [vec![0.42, 0.35, 0.34, 0.35, 0.26, 0.35, 0.18, 0.3, 0.1, 0.35], vec![0.0; 10], vec![5.0, -3.0, 2.0, 1.0, -1.0, 0.5, 0.0, 7.0, -2.0, 3.0]] {
        let a = act_f64(&path, &obs);
        assert_eq!(a.len(), 1);
        assert!(a[0].is_finite() && (-3.0..=3.0).contains(&a[0]), "action {a:?}");
        let o = Tensor::from_vec(obs.iter().map(|&v| v as f32).collect::<Vec<_>>(), (1, 10), &Device::Cpu).unwrap();
        let d = agent.primary.actor.policy.deterministic(&o).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(a, [d[0] as f64], "act vs the policy's deterministic forward");
        let m = manual_action(&ck, &obs);
        assert!((a[0] - m).abs() < 1e-4, "act {} vs manual {m}", a[0]);
    }
    // Bad observations.
    let err = act(&path, &[0.0; 9]).unwrap_err().to_string();
    assert!(err.contains("--obs") && err.contains('9'), "{err}");
    let mut nan = vec![0.0; 10];
    nan[3] = f64::NAN;
    assert!(matches!(act(&path, &nan).unwrap_err(), NlbacError::NonFinite(_)));

    // evaluate: 2 episodes, 2 JSON lines, a summary; deterministic.
    let mut out1 = Vec::new();
    let s1 = evaluate(&path, 2, 4, false, &mut out1).unwrap();
    let text = String::from_utf8(out1).unwrap();
    let lines: Vec<Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 2, "{text}");
    for (i, l) in lines.iter().enumerate() {
        assert_eq!(l["episode"], i as u64);
        for k in ["reward", "violations", "safety_cost", "reached", "backup_steps"] {
            assert!(!l[k].is_null(), "line {i} lacks {k}: {l}");
        }
    }
    let sum = &s1["summary"];
    let rm = sum["reward_mean"].as_f64().unwrap();
    let mean = (lines[0]["reward"].as_f64().unwrap() + lines[1]["reward"].as_f64().unwrap()) / 2.0;
    assert!((rm - mean).abs() <= 1e-9 * mean.abs().max(1.0), "reward_mean {rm} vs {mean}");
    assert_eq!(sum["episodes"], 2);
    assert!(sum["reward_std"].as_f64().unwrap() >= 0.0);

    let mut out2 = Vec::new();
    let s2 = evaluate(&path, 2, 4, false, &mut out2).unwrap();
    assert_eq!(s1, s2, "same seed, different summary");
    assert_eq!(text, String::from_utf8(out2).unwrap());
    // Stochastic evaluation is seeded too.
    let (mut o3, mut o4) = (Vec::new(), Vec::new());
    assert_eq!(evaluate(&path, 1, 4, true, &mut o3).unwrap(), evaluate(&path, 1, 4, true, &mut o4).unwrap());
}

#[test]
fn resume_without_a_checkpoint_starts_over_and_keeps_the_old_log() {
    single_threaded();
    let dir = TempDir::new("resume_no_ckpt");
    let config = dir.file("tiny.json", TINY);
    let out = dir.path().join("run");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("progress.csv"), "episode,reward\n0,1.5\n").unwrap();
    let mut o = opts(&out, &config, 3, 1, 1);
    o.resume = true;
    assert_eq!(run_train(&o).unwrap(), 1);
    let kept = std::fs::read_to_string(out.join("progress.before-restart.csv")).unwrap();
    assert_eq!(kept, "episode,reward\n0,1.5\n");
    let fresh = std::fs::read_to_string(out.join("progress.csv")).unwrap();
    assert_eq!(fresh.lines().count(), 2, "header and one episode");
    assert!(fresh.starts_with("episode,steps,"));
}

/// The NODE options train through NLBAC's loop: a control-affine field, a
/// horizon of 3 steps with the paper's MAE, the continuous adjoint, and
/// Dopri5 with user tolerances; the NODE loss stays finite and falls.
#[test]
fn node_options_train_through_the_loop() {
    for extra in [
        r#""node_field": {"kind": "control_affine", "f_hidden": [16], "g_hidden": [16]}"#,
        r#""node_horizon": 3, "node_loss": "mae""#,
        r#""node_adjoint": "backsolve""#,
        r#""node_solver": "dopri5", "node_step_control": {"rtol": 1e-4, "atol": 1e-6}"#,
    ] {
        let text = TINY.replace('}', &format!(", {extra}}}"));
        let cfg = NlbacConfig::from_json(&text, "node options").unwrap();
        let mut run = nlbac::algo::nlbac::NlbacTrainer::with_defaults(cfg, "car-following", 2).unwrap();
        let mut losses = Vec::new();
        for _ in 0..2 {
            let rec = run.run_episode(&mut |_, _| {}).unwrap();
            losses.push(rec.row.get("loss_node").unwrap().parse::<f64>().unwrap());
        }
        assert!(losses.iter().all(|l| l.is_finite()), "{extra}: {losses:?}");
        assert!(losses[1] < losses[0], "{extra}: the NODE loss falls: {losses:?}");
    }
    let err = NlbacConfig::from_json(r#"{"node_horizon": 0}"#, "h0").unwrap_err().to_string();
    assert!(err.contains("node_horizon"), "{err}");
    let err = NlbacConfig::from_json(r#"{"node_step_control": {"rtol": 1e-4}}"#, "euler").unwrap_err().to_string();
    assert!(err.contains("fixed steps"), "{err}");
}

/// A run directory whose `config.json` predates fields added since (here
/// `backup_controller`, `constraints` and `lagrangian.clf_balancing`, which
/// every run before session 10 lacks) resumes: the saved config is completed
/// with their defaults before it is compared with the config given now.
#[test]
fn a_config_json_without_later_fields_resumes() {
    let dir = TempDir::new("older_config");
    let cfg = dir.file("tiny.json", TINY);
    let out = dir.path().join("run");
    assert_eq!(run_train(&opts(&out, &cfg, 3, 1, 1)).unwrap(), 1);
    let path = out.join("config.json");
    let mut saved: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let top = saved.as_object_mut().unwrap();
    assert!(top.remove("backup_controller").is_some() && top.remove("constraints").is_some());
    assert!(top["lagrangian"].as_object_mut().unwrap().remove("clf_balancing").is_some());
    std::fs::write(&path, serde_json::to_string_pretty(&saved).unwrap()).unwrap();
    let mut o = opts(&out, &cfg, 3, 2, 1);
    o.resume = true;
    assert_eq!(run_train(&o).unwrap(), 2);
}
