//! Loop-level parity with the authors' code: `nlbac check-loop` on the
//! record in `tests/data/loop_parity/` (episode 0 of car following, seed 0:
//! 300 steps, 86 updates with 9 NODE steps and 11 multiplier updates, the
//! authors' `main.py` run on our loop's draws by
//! `experiments/loop_parity/run_theirs.py`), that the check can fail, that
//! tracing a run leaves its numbers unchanged, and that the tape holds every
//! draw the events imply.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nlbac::algo::nlbac::trace::{compare_events, read_events, LoopTrace};
use nlbac::algo::nlbac::NlbacTrainer;
use nlbac::cli::check_loop::{check_loop, OurLoop, DEFAULT_ACTION_TOL, DEFAULT_VALUE_TOL};
use serde_json::Value;

fn record() -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/loop_parity");
    for f in ["config.json", "run.json", "theirs.jsonl"] {
        assert!(dir.join(f).is_file(), "loop-parity record incomplete: {} missing", dir.join(f).display());
    }
    dir
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("nlbac-loop-parity-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Our events of the record's run, kept in `dir` by the check itself.
fn ours_of_check(dir: &Path) -> Vec<Value> {
    let (comparison, pass) =
        check_loop(&record(), OurLoop::Rerun(Some(dir)), DEFAULT_ACTION_TOL, DEFAULT_VALUE_TOL).unwrap_or_else(|e| panic!("check-loop failed: {e}"));
    assert!(pass, "check-loop does not pass on its record:\n{}", comparison.markdown());
    read_events(&dir.join("ours.jsonl")).unwrap()
}

#[test]
fn the_authors_loop_takes_our_decisions_on_our_draws() {
    let dir = scratch("check");
    let (comparison, pass) = check_loop(&record(), OurLoop::Rerun(Some(&dir)), DEFAULT_ACTION_TOL, DEFAULT_VALUE_TOL).unwrap();
    assert!(pass, "{}", comparison.markdown());
    assert_eq!(comparison.first_decision, None);
    assert_eq!(comparison.ours, (300, 86));
    assert_eq!(comparison.theirs, (300, 86));
    // The warm-up (200 steps, before any update) is bit-identical; the first
    // policy actions differ at float32 rounding, growing with the updates.
    assert_eq!(comparison.windows.len(), 3);
    assert_eq!(comparison.windows[0].max_action, 0.0);
    assert_eq!(comparison.windows[1].max_obs, 0.0);
    let last = &comparison.windows[2];
    assert!(last.max_action > 0.0 && last.max_action < 1e-4, "episode-0 action gap {}", last.max_action);
    assert!(last.max_loss < 1e-4 && last.max_other < 1e-5, "episode-0 value gaps {} {}", last.max_loss, last.max_other);
    // Their record carries the constraint internals the comparison covers: the
    // hinged expectations of both controllers (two CBFs and the CLF; the backup
    // has the CBFs only) and the CLF ratio.
    let theirs = read_events(&record().join("theirs.jsonl")).unwrap();
    for u in theirs.iter().filter(|e| e["kind"] == "update") {
        assert_eq!(u["primary"]["expectations"].as_array().map(Vec::len), Some(3), "{u}");
        assert_eq!(u["backup"]["expectations"].as_array().map(Vec::len), Some(2), "{u}");
        assert!(u["primary"]["clf_ratio"].as_f64().is_some_and(|r| r > 0.0), "{u}");
    }
    // The kept events, read back instead of rerun, give the same comparison.
    let (again, _) = check_loop(&record(), OurLoop::Events(&dir.join("ours.jsonl")), DEFAULT_ACTION_TOL, DEFAULT_VALUE_TOL).unwrap();
    assert_eq!(again, comparison);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_check_fails_on_a_different_decision_or_a_gap_beyond_tolerance() {
    let dir = scratch("fail");
    let ours = ours_of_check(&dir);
    let theirs = read_events(&record().join("theirs.jsonl")).unwrap();
    let step_index = |k: u64| theirs.iter().position(|e| e["kind"] == "step" && e["step"] == k).unwrap();

    let mut switched = theirs.clone();
    let i = step_index(250);
    switched[i]["controller"] = Value::from("backup");
    let c = compare_events(&ours, &switched, 100).unwrap();
    let (at, what) = c.first_decision.expect("a different acting controller is a decision difference");
    assert_eq!(at, i);
    assert!(what.contains("controller"), "{what}");

    // An update missing from their schedule.
    let mut skipped = theirs.clone();
    let u = skipped.iter().position(|e| e["kind"] == "update").unwrap();
    skipped.remove(u);
    assert!(compare_events(&ours, &skipped, 100).unwrap().first_decision.is_some());

    // A NODE step they did not take.
    let mut no_node = theirs.clone();
    let n = no_node.iter().position(|e| e["kind"] == "update" && !e["node_mse"].is_null()).unwrap();
    no_node[n]["node_mse"] = Value::Null;
    assert!(compare_events(&ours, &no_node, 100).unwrap().first_decision.unwrap().1.contains("NODE"));

    // A rounding-level gap is not a decision, but it is measured.
    let mut nudged = theirs.clone();
    let j = step_index(280);
    let a = nudged[j]["action"][0].as_f64().unwrap();
    nudged[j]["action"][0] = Value::from(a + 0.01);
    let c = compare_events(&ours, &nudged, 100).unwrap();
    assert_eq!(c.first_decision, None);
    assert!(c.max_action() > 0.009 && c.max_action() > DEFAULT_ACTION_TOL);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A run's progress row without its timing columns.
fn numbers(row: &nlbac::record::Row) -> Vec<(String, String)> {
    row.0.iter().filter(|(n, _)| n != "wall_seconds" && n != "updates_per_second").cloned().collect()
}

#[test]
fn tracing_leaves_the_run_unchanged_and_the_tape_holds_every_draw() {
    let dir = scratch("tape");
    let mut plain = NlbacTrainer::with_defaults(nlbac::algo::nlbac::NlbacConfig::default(), "car-following", 4).unwrap();
    let mut traced = NlbacTrainer::with_defaults(nlbac::algo::nlbac::NlbacConfig::default(), "car-following", 4).unwrap();
    traced.set_loop_trace(LoopTrace::create(&dir.join("tape.jsonl"), &dir.join("events.jsonl")).unwrap());
    let a = plain.run_episode(&mut |_, _| {}).unwrap();
    let b = traced.run_episode(&mut |_, _| {}).unwrap();
    assert_eq!(numbers(&a.row), numbers(&b.row));
    assert_eq!(plain.agent.export_tensors().unwrap().len(), traced.agent.export_tensors().unwrap().len());
    for ((na, ta), (nb, tb)) in plain.agent.export_tensors().unwrap().iter().zip(traced.agent.export_tensors().unwrap().iter()) {
        assert_eq!(na, nb);
        let (va, vb) =
            (ta.flatten_all().unwrap().to_dtype(candle_core::DType::F64).unwrap(), tb.flatten_all().unwrap().to_dtype(candle_core::DType::F64).unwrap());
        assert_eq!(va.to_vec1::<f64>().unwrap(), vb.to_vec1::<f64>().unwrap(), "tensor {na}");
    }
    drop(traced);

    let tape = read_events(&dir.join("tape.jsonl")).unwrap();
    let events = read_events(&dir.join("events.jsonl")).unwrap();
    let mut roles: BTreeMap<String, usize> = BTreeMap::new();
    for d in &tape {
        *roles.entry(d["role"].as_str().unwrap().to_string()).or_default() += 1;
    }
    let cfg = nlbac::algo::nlbac::NlbacConfig::default();
    let steps = events.iter().filter(|e| e["kind"] == "step").count();
    let updates: Vec<&Value> = events.iter().filter(|e| e["kind"] == "update").collect();
    let node_steps = updates.iter().filter(|e| !e["node_mse"].is_null()).count();
    assert_eq!(steps, 300);
    assert_eq!(roles["reset_state"], 1);
    assert_eq!(roles["warmup_action"] as u64, cfg.start_steps);
    assert_eq!(roles["acting_noise"] as u64, steps as u64 - cfg.start_steps);
    assert_eq!(roles["replay_indices"], updates.len());
    assert_eq!(roles["node_indices"], node_steps);
    assert!(node_steps > 0);
    assert_eq!(roles["update_noise"], 5 * updates.len(), "car following draws five noise tensors per update");
    // Each batch: `batch_size` distinct indices into the primary memory as it was.
    for d in tape.iter().filter(|d| d["role"] == "replay_indices") {
        let idx: Vec<u64> = d["values"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as u64).collect();
        assert_eq!(idx.len(), cfg.batch_size);
        let stored = d["step"].as_u64().unwrap();
        assert!(idx.iter().all(|&i| i < stored), "an index beyond the {stored} transitions stored");
        let mut sorted = idx.clone();
        sorted.sort_unstable();
        sorted.dedup();
        assert_eq!(sorted.len(), idx.len(), "indices drawn without replacement");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
