//! Update-level parity with the authors' code: replay the recorded updates
//! 0, 1, 2 of `tests/data/golden_update/golden_update_seed0.safetensors` (a
//! copy of the shared spec's record, with its JSON and README, so that the
//! repository tests itself) through
//! `nlbac::cli::check_update::run_check_update` and check the verdict, a few
//! specific numbers and that the check can fail.

use std::path::PathBuf;

use nlbac::cli::check_update::{run_check_update, DEFAULT_VALUE_TOL, DEFAULT_WEIGHT_TOL};
use serde_json::Value;

/// The record; a missing record fails the test.
fn record() -> PathBuf {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/golden_update/golden_update_seed0.safetensors");
    assert!(path.is_file(), "golden update record not found: looked for {} (and its .json beside it)", path.display());
    assert!(path.with_extension("json").is_file(), "golden update record JSON not found: looked for {}", path.with_extension("json").display());
    path
}

/// Run the check; returns the verdict and the parsed JSON lines.
fn check(value_tol: f64, weight_tol: f64) -> (bool, Vec<Value>) {
    let mut buf = Vec::new();
    let ok = run_check_update(&record(), value_tol, weight_tol, &mut buf).unwrap_or_else(|e| panic!("check-update failed: {e}"));
    let text = String::from_utf8(buf).unwrap();
    let lines = text.lines().map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("bad JSON line {l}: {e}"))).collect();
    (ok, lines)
}

/// `values[name]` of a line as `(ours, ref, rel)`.
fn value(line: &Value, name: &str) -> (f64, f64, f64) {
    let v = &line["values"][name];
    let f = |k: &str| v[k].as_f64().unwrap_or_else(|| panic!("values.{name}.{k} missing in update {}: {v}", line["update"]));
    (f("ours"), f("ref"), f("rel"))
}

fn assert_close(what: &str, got: f64, want: f64, rel: f64) {
    assert!((got - want).abs() <= rel * want.abs(), "{what}: got {got}, want {want} (relative tolerance {rel})");
}

#[test]
fn recorded_updates_are_reproduced_within_tolerance() {
    let (ok, lines) = check(DEFAULT_VALUE_TOL, DEFAULT_WEIGHT_TOL);
    assert_eq!(lines.len(), 3, "{lines:?}");
    for (k, line) in lines.iter().enumerate() {
        assert_eq!(line["update"], k as u64);
        assert_eq!(line["pass"], true, "update {k} beyond tolerance: {line}");
        let worst = line["worst_value_rel"].as_f64().unwrap();
        assert!(worst <= DEFAULT_VALUE_TOL, "update {k}: worst value deviation {worst}");
        let worst_w = line["worst_weight_q999_in_lr"].as_f64().unwrap();
        assert!(worst_w <= DEFAULT_WEIGHT_TOL, "update {k}: worst weight deviation {worst_w} lr");
        // Every reported value is within tolerance and finite.
        for (name, v) in line["values"].as_object().unwrap() {
            let rel = v["rel"].as_f64().unwrap_or_else(|| panic!("update {k}: {name} has no rel: {v}"));
            assert!(rel.is_finite() && rel <= DEFAULT_VALUE_TOL, "update {k}: {name} rel {rel}");
        }
        // All seven networks are judged.
        let weights = line["weights"].as_object().unwrap();
        for net in ["policy", "backup_policy", "critic", "critic_target", "lyapunov", "lyapunov_target", "node"] {
            assert!(weights.contains_key(net), "update {k}: no weight deviation for {net}: {weights:?}");
        }
    }
    assert!(ok, "run_check_update returned false although every line passed");

    // Specific facts of update 0 (see the record's README).
    let u0 = &lines[0];
    let (ours, reference, _) = value(u0, "qf1_loss");
    assert_close("record qf1_loss of update 0", reference, 0.05371606722474098, 1e-12);
    assert_close("our qf1_loss of update 0", ours, 0.05371606722474098, 1e-4);
    let (ours, reference, _) = value(u0, "lambda_0");
    assert_close("record lambda_0 after update 0", reference, 0.2939382791519165, 1e-9);
    assert_close("our lambda_0 after update 0", ours, 0.2939382791519165, 1e-4);
    let (ours, reference, _) = value(u0, "penalty");
    assert_close("record penalty after update 0", reference, 1.00100025, 1e-7);
    assert_close("our penalty after update 0", ours, 1.00100025, 1e-6);
    // Update 0 includes a NODE step, updates 1 and 2 do not.
    let (ours, reference, _) = value(u0, "node_mse");
    assert_close("node_mse of update 0", ours, reference, 1e-4);
    assert!(lines[1]["values"].get("node_mse").is_none() && lines[2]["values"].get("node_mse").is_none());
}

#[test]
fn check_can_fail_and_says_so() {
    let (ok, lines) = check(0.0, 0.0);
    assert!(!ok, "a zero tolerance must fail (float32 summation order differs from PyTorch)");
    assert_eq!(lines.len(), 3, "every update is still reported");
    assert!(lines.iter().any(|l| l["pass"] == false), "{lines:?}");
}
