//! The `nlbac` binary: every bad input exits non-zero with ONE line
//! `error: ...` on stderr naming the problem (never a panic), and the happy
//! paths of `replay`, `train` and `act` print what they promise.
//!
//! Trainings use a tiny config for one episode, with `RAYON_NUM_THREADS=1`
//! (candle's matmul threads only slow such tiny runs down on a busy machine).

mod common;

use common::TempDir;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use candle_core::{Device, Tensor};
use nlbac::checkpoint::{self, CheckpointMeta};
use serde_json::Value;

const BIN: &str = env!("CARGO_BIN_EXE_nlbac");

const TINY: &str = r#"{"batch_size": 32, "hidden": 16, "node_hidden": [16], "start_steps": 60, "node_batch_cap": 256, "updates_per_step": 1}"#;

/// A valid unscaled initial state of the car-following env.
const STATE: &str = "[42,3.5,34,3.5,26,3.5,18,3,10,3.5]";

fn run(args: &[&str]) -> Output {
    run_with_threads(args, "1")
}

/// Run the binary with `RAYON_NUM_THREADS=threads` (other threads give other numerics).
fn run_with_threads(args: &[&str], threads: &str) -> Output {
    Command::new(BIN).args(args).env("RAYON_NUM_THREADS", threads).output().unwrap_or_else(|e| panic!("cannot run {BIN}: {e}"))
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Run `args`, expect failure with one `error: ...` line naming every word
/// of `words` (case-insensitive); returns that line.
fn fails(args: &[&str], words: &[&str]) -> String {
    let line = common::one_error_line(&run(args), 1, &format!("{args:?}"));
    let lower = line.to_lowercase();
    for w in words {
        assert!(lower.contains(&w.to_lowercase()), "{args:?}: error should mention `{w}`: {line}");
    }
    line
}

/// Train a tiny one-episode run with the binary; returns its checkpoint.
fn train_tiny(dir: &TempDir) -> PathBuf {
    let cfg = dir.file("tiny.json", TINY);
    let out = dir.path().join("run");
    let o = run(&["train", "--config", s(&cfg), "--episodes", "1", "--seed", "2", "--out", s(&out), "--quiet"]);
    assert!(o.status.success(), "tiny train failed: {}", String::from_utf8_lossy(&o.stderr));
    let ck = out.join("checkpoint.safetensors");
    assert!(ck.is_file(), "no checkpoint at {}", ck.display());
    ck
}

/// A tiny one-episode run to resume ([`train_tiny`]): its scratch
/// directory, its run directory and its config file.
fn tiny_run_to_resume(name: &str) -> (TempDir, PathBuf, PathBuf) {
    let dir = TempDir::new(name);
    let out = train_tiny(&dir).parent().unwrap().to_path_buf();
    let cfg = dir.path().join("tiny.json");
    (dir, out, cfg)
}

const OBS: &str = "0.42,0.35,0.34,0.35,0.26,0.35,0.18,0.3,0.1,0.35";

// ---------------------------------------------------------------------------
// replay
// ---------------------------------------------------------------------------

#[test]
fn replay_prints_one_json_line_per_action() {
    let dir = TempDir::new("replay_ok");
    let input = dir.file("in.json", format!(r#"{{"initial_state": {STATE}, "t0": 0.0, "actions": [[1.0], [0.5], [-2.0]]}}"#));
    let out = run(&["replay", "--env", "car-following", "--input", s(&input)]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 3, "{text}");
    assert!(text.ends_with('\n'));
    let mut keys = ["obs", "state", "reward", "lyapunov_cost", "safety_cost", "violations", "reached", "done"];
    keys.sort();
    for l in lines {
        let v: Value = serde_json::from_str(l).unwrap();
        let mut got: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
        got.sort();
        assert_eq!(got, keys, "{l}");
        assert_eq!(v["obs"].as_array().unwrap().len(), 10);
        assert_eq!(v["state"].as_array().unwrap().len(), 10);
        assert!(v["violations"].is_u64() && v["reached"].is_u64() && v["done"].is_boolean(), "{l}");
        assert!(v["reward"].as_f64().unwrap().is_finite());
    }
}

#[test]
fn replay_bad_inputs_are_one_line_errors() {
    let dir = TempDir::new("replay_bad");
    let missing = dir.path().join("missing.json");
    fails(&["replay", "--input", s(&missing)], &["missing.json"]);

    let invalid = dir.file("invalid.json", r#"{"initial_state": [1, 2"#);
    fails(&["replay", "--input", s(&invalid)], &["invalid.json"]);

    let no_actions = dir.file("no_actions.json", format!(r#"{{"initial_state": {STATE}}}"#));
    fails(&["replay", "--input", s(&no_actions)], &["actions"]);

    let short = dir.file("short.json", r#"{"initial_state": [42,3.5,34,3.5,26,3.5,18,3,10], "actions": [[1.0]]}"#);
    fails(&["replay", "--input", s(&short)], &["initial_state", "9"]);

    let huge = dir.file("huge.json", format!(r#"{{"initial_state": {STATE}, "actions": [[1.0], [1e400]]}}"#));
    let line = fails(&["replay", "--input", s(&huge)], &["actions[1]"]);
    assert!(line.contains("non-finite") || line.contains("1e400"), "{line}");

    fails(&["replay", "--env", "moon-landing", "--input", s(&short)], &["moon-landing"]);
}

// ---------------------------------------------------------------------------
// train
// ---------------------------------------------------------------------------

#[test]
fn train_bad_inputs_are_one_line_errors() {
    let dir = TempDir::new("train_bad");
    let out = dir.path().join("run");
    let line = fails(&["train", "--algo", "foo", "--episodes", "1", "--out", s(&out), "--quiet"], &["foo", "nlbac"]);
    assert!(line.contains("known"), "should list the known algorithms: {line}");
    assert!(!out.join("progress.csv").exists());

    let cfg = dir.file("typo.json", r#"{"batch_size": 32, "hiden": 16}"#);
    fails(&["train", "--config", s(&cfg), "--episodes", "1", "--out", s(&out), "--quiet"], &["hiden"]);
    assert!(!out.join("progress.csv").exists());

    let cfg = dir.file("gamma.json", r#"{"gamma": 2.0}"#);
    fails(&["train", "--config", s(&cfg), "--episodes", "1", "--out", s(&out), "--quiet"], &["gamma"]);

    let nope = dir.path().join("nope.json");
    fails(&["train", "--config", s(&nope), "--episodes", "1", "--out", s(&out), "--quiet"], &["nope.json"]);

    let tiny = dir.file("tiny.json", TINY);
    fails(&["train", "--config", s(&tiny), "--checkpoint-every", "0", "--out", s(&out), "--quiet"], &["--checkpoint-every"]);
}

/// Multiplier bounds the wrong way round are accepted by the config check and
/// then panic in `f32::clamp` at the first dual step of training.
#[test]
fn train_with_inverted_multiplier_bounds_is_an_error_not_a_panic() {
    let dir = TempDir::new("train_lambda");
    let out = dir.path().join("run");
    let cfg = dir.file("lam.json", TINY.replace('}', r#", "lagrangian": {"lambda_min": 5.0, "lambda_max": 1.0}}"#));
    fails(&["train", "--config", s(&cfg), "--episodes", "1", "--out", s(&out), "--quiet"], &["lambda_min"]);
}

// ---------------------------------------------------------------------------
// act
// ---------------------------------------------------------------------------

/// A copy of the real checkpoint `ck` with metadata `key` set to `value`.
fn with_metadata(ck: &Path, key: &str, value: &str) -> Vec<u8> {
    let bytes = std::fs::read(ck).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let mut map = meta.metadata().clone().expect("a checkpoint has metadata");
    assert!(map.contains_key(key), "{key} is not a checkpoint metadata key: {map:?}");
    map.insert(key.to_string(), value.to_string());
    safetensors::serialize(st.tensors(), Some(map)).unwrap()
}

#[test]
fn act_prints_the_action_and_rejects_bad_inputs() {
    let dir = TempDir::new("act");
    let ck = train_tiny(&dir);

    // Positive: one finite action in the action box.
    let out = run(&["act", "--checkpoint", s(&ck), "--obs", OBS]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(out.stdout).unwrap();
    assert_eq!(text.lines().count(), 1, "{text}");
    let v: Value = serde_json::from_str(text.trim()).unwrap();
    assert_eq!(v.as_object().unwrap().len(), 1, "{text}");
    let a = v["action"].as_array().unwrap();
    assert_eq!(a.len(), 1, "{text}");
    let x = a[0].as_f64().unwrap();
    assert!(x.is_finite() && (-3.0..=3.0).contains(&x), "{text}");
    // The same as the library's act (what the binary promises to wrap).
    #[allow(clippy::unnecessary_cast)]
    let lib = nlbac::cli::eval::act(&ck, &OBS.split(',').map(|t| t.parse().unwrap()).collect::<Vec<f64>>()).unwrap()[0] as f64;
    assert_eq!(x as f32, lib as f32, "binary {x} vs library {lib}");
    // Negative numbers are accepted as values of --obs.
    let neg = "-0.42,0.35,0.34,0.35,0.26,0.35,0.18,0.3,0.1,-0.35";
    assert!(run(&["act", "--checkpoint", s(&ck), "--obs", neg]).status.success());

    // eval: one JSON line per episode, then the summary.
    let out = run(&["eval", "--checkpoint", s(&ck), "--episodes", "1", "--seed", "3"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 2, "{text}");
    assert!(lines[0]["reward"].as_f64().unwrap().is_finite(), "{text}");
    assert_eq!(lines[1]["summary"]["reward_mean"], lines[0]["reward"], "{text}");

    // Bad observations.
    fails(&["act", "--checkpoint", s(&ck), "--obs", "1,2,3,4,5,6,7,8,9"], &["--obs", "10", "9"]);
    fails(&["act", "--checkpoint", s(&ck), "--obs", "NaN,2,3,4,5,6,7,8,9,10"], &["--obs", "NaN"]);
    fails(&["act", "--checkpoint", s(&ck), "--obs", "1,2,x,4,5,6,7,8,9,10"], &["--obs", "`x`"]);

    // Bad checkpoints.
    let missing = dir.path().join("missing.safetensors");
    fails(&["act", "--checkpoint", s(&missing), "--obs", OBS], &["missing.safetensors"]);

    let bytes = std::fs::read(&ck).unwrap();
    let truncated = dir.file("truncated.safetensors", &bytes[..bytes.len() / 2]);
    fails(&["act", "--checkpoint", s(&truncated), "--obs", OBS], &["truncated.safetensors"]);

    let garbage: Vec<u8> = (0..4096u32).map(|i| (i.wrapping_mul(2654435761) >> 13) as u8).collect();
    let corrupt = dir.file("corrupt.safetensors", &garbage);
    fails(&["act", "--checkpoint", s(&corrupt), "--obs", OBS], &["corrupt.safetensors"]);

    let empty = dir.file("empty.safetensors", b"");
    fails(&["act", "--checkpoint", s(&empty), "--obs", OBS], &["empty.safetensors"]);

    let other_algo = dir.path().join("ppo.safetensors");
    let w = Tensor::zeros((16, 10), candle_core::DType::F32, &Device::Cpu).unwrap();
    checkpoint::save(&other_algo, &CheckpointMeta::new("ppo-lag", "car-following", 0), &[("policy.linear1.weight".to_string(), w)]).unwrap();
    fails(&["act", "--checkpoint", s(&other_algo), "--obs", OBS], &["ppo-lag", "ppo.safetensors"]);

    let v99 = dir.file("v99.safetensors", with_metadata(&ck, "format", "nlbac-checkpoint"));
    // (sanity: a rewritten copy with unchanged metadata still works)
    assert!(run(&["act", "--checkpoint", s(&v99), "--obs", OBS]).status.success());
    let v99 = dir.file("v99.safetensors", with_metadata(&ck, "format_version", "99"));
    fails(&["act", "--checkpoint", s(&v99), "--obs", OBS], &["v99.safetensors", "99", "version"]);

    let not_ours = dir.file("plain.safetensors", with_metadata(&ck, "format", "something-else"));
    fails(&["act", "--checkpoint", s(&not_ours), "--obs", OBS], &["plain.safetensors", "format"]);

    let other_env = dir.file("env.safetensors", with_metadata(&ck, "env", "moon-landing"));
    fails(&["act", "--checkpoint", s(&other_env), "--obs", OBS], &["moon-landing"]);
    fails(&["eval", "--checkpoint", s(&truncated), "--episodes", "1"], &["truncated.safetensors"]);
    fails(&["check-update", "--record", s(&missing)], &["missing.safetensors"]);
}

// ---------------------------------------------------------------------------
// argument errors (clap) and the checks of issue 19
// ---------------------------------------------------------------------------

/// Run `args`; expect a usage error: exit status 2 and one `error: ...` line
/// naming every word of `words`.
fn usage_error(args: &[&str], words: &[&str]) {
    let line = common::one_error_line(&run(args), 2, &format!("{args:?}"));
    for w in words {
        assert!(line.contains(w), "{args:?}: error should mention `{w}`: {line}");
    }
}

#[test]
fn argument_errors_are_one_line_and_tolerances_must_be_finite_and_non_negative() {
    let rec = "tests/data/golden_update/does-not-matter.safetensors";
    for bad in ["-1", "NaN", "inf"] {
        usage_error(&["check-update", "--record", rec, &format!("--value-tol={bad}")], &["--value-tol", "finite"]);
        usage_error(&["check-update", "--record", rec, &format!("--weight-tol={bad}")], &["--weight-tol", "finite"]);
    }
    usage_error(&["train", "--episodes", "1"], &["--out"]);
    usage_error(&["train", "--out", "x", "--resume", "--force"], &["--resume", "--force"]);
    usage_error(&["eval", "--checkpoint", "x", "--episodes", "many"], &["--episodes", "many"]);
}

#[test]
fn resume_names_the_saved_algorithm_and_says_when_nothing_is_left_to_train() {
    let (_dir, out, cfg) = tiny_run_to_resume("resume_algo");
    let out = out.as_path();
    fails(&["train", "--algo", "lac", "--episodes", "2", "--out", s(out), "--resume", "--quiet"], &["holds a nlbac run", "--algo nlbac"]);
    let o = run(&["train", "--config", s(&cfg), "--episodes", "0", "--seed", "2", "--out", s(out), "--resume", "--quiet"]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert!(stderr.contains("already holds 1 episodes, more than --episodes 0"), "{stderr}");
}

/// A run resumed with another thread count (so other numerics than the
/// checkpoint records) trains on, with a note that it is no longer
/// bit-identical to an uninterrupted run.
#[test]
fn resume_with_other_numerics_says_so() {
    let (_dir, out, cfg) = tiny_run_to_resume("resume_numerics");
    let (out, ck) = (out.as_path(), out.join("checkpoint.safetensors"));
    let o = run_with_threads(&["train", "--config", s(&cfg), "--episodes", "2", "--seed", "2", "--out", s(out), "--resume", "--quiet"], "2");
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    assert!(stderr.contains("other numerics (threads 1 -> 2)") && stderr.contains("not be bit-identical"), "{stderr}");
    let meta = nlbac::checkpoint::read_metadata_only(&ck).unwrap();
    assert_eq!(meta.numerics.map(|n| n.threads), Some(2), "the checkpoint records the numerics of its last writer");
}

/// `segments.json` says which process trained which episodes: a fresh run
/// has one segment, a resume adds one from the checkpoint's episode, and a
/// resume of a run made before segments were recorded reconstructs the first
/// from the checkpoint's numerics.
#[test]
fn segments_record_each_process_that_trained_the_run() {
    use nlbac::provenance::{read_segments, SEGMENTS_FILE};
    let (_dir, out, cfg) = tiny_run_to_resume("segments");
    let out = out.as_path();
    let first = read_segments(out).unwrap();
    assert_eq!(first.len(), 1, "{first:?}");
    assert_eq!(first[0].first_episode, 0);
    assert_eq!(first[0].numerics.as_ref().map(|n| n.threads), Some(1));
    assert!(first[0].commit.is_some());

    let resume = |threads: &str, episodes: &str| {
        let o = run_with_threads(&["train", "--config", s(&cfg), "--episodes", episodes, "--seed", "2", "--out", s(out), "--resume", "--quiet"], threads);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    resume("2", "2");
    let two = read_segments(out).unwrap();
    assert_eq!(two.iter().map(|g| g.first_episode).collect::<Vec<_>>(), [0, 1]);
    assert_eq!(two[0], first[0], "the first segment is kept as it was");
    assert_eq!(two[1].numerics.as_ref().map(|n| n.threads), Some(2));
    // Nothing left to train: no segment is added.
    resume("1", "2");
    assert_eq!(read_segments(out).unwrap(), two);

    // A run from before segments.json: its first segment is rebuilt from the
    // checkpoint (saved by the 2-thread process), with no commit.
    std::fs::remove_file(out.join(SEGMENTS_FILE)).unwrap();
    resume("1", "3");
    let rebuilt = read_segments(out).unwrap();
    assert_eq!(rebuilt.iter().map(|g| g.first_episode).collect::<Vec<_>>(), [0, 2]);
    assert_eq!(rebuilt[0].commit, None);
    assert_eq!(rebuilt[0].numerics.as_ref().map(|n| n.threads), Some(2));
    assert_eq!(rebuilt[1].numerics.as_ref().map(|n| n.threads), Some(1));

    // A segment at or after the checkpoint's episode (3) belonged to a
    // process killed before its next save: the resume replaces it.
    let mut killed = rebuilt.clone();
    killed.push(nlbac::provenance::TrainingSegment { first_episode: 3, commit: Some("killed".into()), numerics: None });
    std::fs::write(out.join(SEGMENTS_FILE), serde_json::to_string(&killed).unwrap()).unwrap();
    resume("1", "4");
    let replaced = read_segments(out).unwrap();
    assert_eq!(replaced[..2], rebuilt[..]);
    assert_eq!(replaced.iter().map(|g| g.first_episode).collect::<Vec<_>>(), [0, 2, 3]);
    assert_ne!(replaced[2].commit.as_deref(), Some("killed"));

    // A corrupt record is an error naming the file, and is left as it was.
    std::fs::write(out.join(SEGMENTS_FILE), "[{").unwrap();
    fails(&["train", "--config", s(&cfg), "--episodes", "5", "--seed", "2", "--out", s(out), "--resume", "--quiet"], &[SEGMENTS_FILE]);
    assert_eq!(std::fs::read_to_string(out.join(SEGMENTS_FILE)).unwrap(), "[{");
}

/// A copy of the checkpoint `ck` with the first value of its first float
/// tensor replaced by `value`.
fn with_first_float(ck: &Path, value: f32) -> Vec<u8> {
    let bytes = std::fs::read(ck).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let mut tensors: Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> =
        st.tensors().into_iter().map(|(n, v)| (n, v.dtype(), v.shape().to_vec(), v.data().to_vec())).collect();
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    let first = tensors.iter_mut().find(|t| t.1 == safetensors::Dtype::F32).expect("a float tensor");
    first.3[..4].copy_from_slice(&value.to_le_bytes());
    let views: Vec<(String, safetensors::tensor::TensorView)> =
        tensors.iter().map(|(n, d, sh, data)| (n.clone(), safetensors::tensor::TensorView::new(*d, sh.clone(), data).unwrap())).collect();
    safetensors::serialize(views, meta.metadata().clone()).unwrap()
}

#[test]
fn non_finite_weights_in_a_checkpoint_are_refused_at_load() {
    let dir = TempDir::new("nan_weights");
    let ck = train_tiny(&dir);
    for (name, value) in [("nan", f32::NAN), ("inf", f32::INFINITY)] {
        let bad = dir.file(&format!("{name}.safetensors"), with_first_float(&ck, value));
        fails(&["eval", "--checkpoint", s(&bad), "--episodes", "1"], &["non-finite", "refusing to load"]);
        fails(&["act", "--checkpoint", s(&bad), "--obs", OBS], &["non-finite"]);
    }
    // A finite replacement loads: the check, not the rewriting, fails above.
    let same = dir.file("same.safetensors", with_first_float(&ck, 0.25));
    let o = run(&["act", "--checkpoint", s(&same), "--obs", OBS]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// A writer that records how many lines it held at each flush.
#[derive(Default)]
struct FlushLog {
    text: Vec<u8>,
    lines_at_flush: Vec<usize>,
}

impl std::io::Write for FlushLog {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.text.extend_from_slice(buf);
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.lines_at_flush.push(self.text.iter().filter(|&&b| b == b'\n').count());
        Ok(())
    }
}

#[test]
fn eval_writes_each_episode_as_it_ends() {
    let mut log = FlushLog::default();
    let ck = Path::new("checkpoints/nlbac__car-following__s0.safetensors");
    let summary = nlbac::cli::eval::evaluate(ck, 3, 0, false, &mut log).unwrap();
    assert_eq!(summary["summary"]["episodes"], 3);
    assert_eq!(log.lines_at_flush, vec![1, 2, 3], "one line flushed per finished episode");
}

/// `eval --trace FILE` writes one JSON line per step whose sums are the
/// episode lines' totals; an unwritable trace path is a one-line error.
#[test]
fn eval_trace_has_one_line_per_step_summing_to_the_episode_totals() {
    let dir = TempDir::new("eval_trace");
    let ck = "checkpoints/lac__car-following__s0.safetensors";
    let trace = dir.path().join("trace.jsonl");
    let o = run(&["eval", "--checkpoint", ck, "--episodes", "2", "--seed", "5", "--trace", s(&trace)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let episodes: Vec<serde_json::Value> = String::from_utf8_lossy(&o.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let steps: Vec<serde_json::Value> = std::fs::read_to_string(&trace).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    for e in 0..2u64 {
        let mine: Vec<&serde_json::Value> = steps.iter().filter(|v| v["episode"] == e).collect();
        assert!(!mine.is_empty());
        assert!(mine.iter().enumerate().all(|(i, v)| v["step"] == i as u64), "steps counted from 0");
        assert_eq!(mine.iter().filter(|v| v["done"] == true).count(), 1, "one done step, the last");
        assert_eq!(mine.last().unwrap()["done"], true);
        let reward: f64 = mine.iter().map(|v| v["reward"].as_f64().unwrap()).sum();
        let violations: u64 = mine.iter().map(|v| v["violations"].as_u64().unwrap()).sum();
        assert!((reward - episodes[e as usize]["reward"].as_f64().unwrap()).abs() < 1e-9, "episode {e}: {reward}");
        assert_eq!(violations, episodes[e as usize]["violations"].as_u64().unwrap());
        assert_eq!(mine[0]["action"].as_array().unwrap().len(), 1, "car following has one action");
    }
    assert!(steps.iter().any(|v| v["violations"].as_u64().unwrap() > 0), "LAC's car-following checkpoint violates (4 per 2 episodes)");
    fails(&["eval", "--checkpoint", ck, "--episodes", "1", "--trace", s(dir.path())], &[s(dir.path())]);
}
