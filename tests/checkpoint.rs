//! Tests of `nlbac::checkpoint`: round trips, atomic writes, rejection of bad
//! files (never a panic), and interoperability with Python's `safetensors`.

use std::collections::{BTreeSet, HashMap};
use std::fs;
use std::path::{Path, PathBuf};
use std::process::Command;

use candle_core::{DType, Device, Tensor};
use nlbac::checkpoint::{self, Checkpoint, CheckpointMeta, FORMAT_VERSION};
use nlbac::provenance::Numerics;
use nlbac::rng::SeedRng;
use nlbac::NlbacError;
use rand::RngCore;
use serde_json::json;

// ---------------------------------------------------------------------------
// Helpers
// ---------------------------------------------------------------------------

/// A fresh, empty directory for one test.
fn test_dir(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("checkpoint-tests").join(name);
    let _ = fs::remove_dir_all(&dir);
    fs::create_dir_all(&dir).unwrap();
    dir
}

fn dir_entries(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    names.sort();
    names
}

/// Small deterministic xorshift generator (no RNG crate needed here).
struct XorShift(u64);
impl XorShift {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn bytes(&mut self, n: usize) -> Vec<u8> {
        (0..n).map(|_| (self.next() >> 24) as u8).collect()
    }
}

/// Doubles that the default serde_json parser does not read back exactly.
const TRICKY_F64: [f64; 6] = [1.0715660391465826e-75, -1.81996730402717e-179, -1.603964615428183e143, 0.1, 5e-324, 1.7976931348623157e308];

fn sample_meta() -> CheckpointMeta {
    let mut rng = XorShift(0x2545_F491_4F6C_DD1D);
    let random_f64: Vec<f64> = std::iter::from_fn(|| Some(f64::from_bits(rng.next()))).filter(|x| x.is_finite()).take(500).collect();
    CheckpointMeta {
        algo: "nlbac".into(),
        env: "car_following".into(),
        seed: 12_345_678_901_234_567_890,
        episode: 17,
        step: 4_321,
        config: json!({
            "algo": "nlbac",
            "lr_policy": 3e-4,
            "gamma": 0.99,
            "hidden": [256, 256],
            "name": "run \"α\" \u{1F600}",
            "nested": {"penalty": 1.5, "enabled": true, "none": null},
        }),
        state: json!({
            "updates": 98_765u64,
            "lambda_cbf": TRICKY_F64,
            "lambda_clf": -0.0,
            "u64_max": u64::MAX,
            "i64_min": i64::MIN,
            "rng": {"seed": [1, 2, 3, 255], "word_pos": 123_456_789u64},
            "random_f64": random_f64,
        }),
        // What `save` records and `load` reads back on this machine.
        numerics: Some(Numerics::current()),
    }
}

fn f32_tensor(values: &[f32], shape: &[usize]) -> Tensor {
    Tensor::from_slice(values, shape, &Device::Cpu).unwrap()
}

/// Three groups and several dtypes, including awkward float values.
fn sample_tensors() -> Vec<(String, Tensor)> {
    let w: Vec<f32> = vec![
        0.5,
        -0.0,
        f32::MIN_POSITIVE / 4.0, // subnormal
        f32::MAX,
        -1.25e-7,
        1.0 / 3.0,
        7.0,
        -8.5,
        f32::EPSILON,
        f32::MIN,
        0.1,
        -2.0,
    ];
    vec![
        ("policy.linear1.weight".into(), f32_tensor(&w, &[4, 3])),
        ("policy.linear1.bias".into(), f32_tensor(&[0.1, 0.2, 0.3, -0.4], &[4])),
        ("critic.linear1.weight".into(), f32_tensor(&[1.5; 6], &[2, 3])),
        ("critic.log_alpha".into(), Tensor::from_slice(&[TRICKY_F64[0], -0.0, 5e-324], &[3], &Device::Cpu).unwrap()),
        ("optim.policy.linear1.weight.exp_avg".into(), f32_tensor(&[1e-30; 12], &[4, 3])),
        ("optim.step".into(), Tensor::from_slice(&[i64::MIN, -1, 0, i64::MAX], &[4], &Device::Cpu).unwrap()),
        ("rng.words".into(), Tensor::from_slice(&[0u32, 1, u32::MAX], &[3], &Device::Cpu).unwrap()),
        ("scalar".into(), Tensor::new(2.5f32, &Device::Cpu).unwrap()),
        ("empty".into(), Tensor::zeros((0, 3), DType::F32, &Device::Cpu).unwrap()),
    ]
}

/// Raw element bits of a tensor (row-major), widened to u64.
fn bits(t: &Tensor) -> Vec<u64> {
    let flat = t.flatten_all().unwrap();
    match t.dtype() {
        DType::F32 => flat.to_vec1::<f32>().unwrap().iter().map(|x| u64::from(x.to_bits())).collect(),
        DType::F64 => flat.to_vec1::<f64>().unwrap().iter().map(|x| x.to_bits()).collect(),
        DType::I64 => flat.to_vec1::<i64>().unwrap().iter().map(|&x| x as u64).collect(),
        DType::I32 => flat.to_vec1::<i32>().unwrap().iter().map(|&x| x as u64).collect(),
        DType::I16 => flat.to_vec1::<i16>().unwrap().iter().map(|&x| x as u64).collect(),
        DType::U32 => flat.to_vec1::<u32>().unwrap().iter().map(|&x| u64::from(x)).collect(),
        DType::U8 => flat.to_vec1::<u8>().unwrap().iter().map(|&x| u64::from(x)).collect(),
        other => panic!("unexpected dtype {other:?}"),
    }
}

/// Save the sample checkpoint into `dir` and return its path.
fn save_sample(dir: &Path) -> PathBuf {
    let path = dir.join("ckpt.safetensors");
    checkpoint::save(&path, &sample_meta(), &sample_tensors()).unwrap();
    path
}

/// `load` (and `read_metadata_only`) must fail on `path`; returns load's message.
fn load_err(path: &Path) -> String {
    let err = match checkpoint::load(path) {
        Ok(_) => panic!("loading {} should fail", path.display()),
        Err(e) => e,
    };
    assert!(checkpoint::read_metadata_only(path).is_err(), "read_metadata_only should fail too");
    let msg = err.to_string();
    assert!(msg.contains(&path.display().to_string()), "error should name the path: {msg}");
    msg
}

/// Re-serialize `src` through the safetensors crate directly, with the
/// metadata map changed by `edit` (`None` -> no `__metadata__` at all).
fn rewrite_metadata(src: &Path, dst: &Path, edit: impl FnOnce(&mut HashMap<String, String>) -> bool) {
    let bytes = fs::read(src).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let mut map = header.metadata().clone().unwrap();
    let keep = edit(&mut map);
    let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).unwrap();
    let out = safetensors::serialize(tensors.iter(), if keep { Some(map) } else { None }).unwrap();
    fs::write(dst, out).unwrap();
}

fn assert_contains(msg: &str, needles: &[&str]) {
    for n in needles {
        assert!(msg.contains(n), "expected {n:?} in error message: {msg}");
    }
}

// ---------------------------------------------------------------------------
// Round trip
// ---------------------------------------------------------------------------

#[test]
fn round_trip_is_bit_exact() {
    let dir = test_dir("round_trip");
    let path = save_sample(&dir);
    let ckpt = checkpoint::load(&path).unwrap();

    assert_eq!(ckpt.path, path);
    assert_eq!(ckpt.meta, sample_meta());
    assert_eq!(ckpt.crate_version, env!("CARGO_PKG_VERSION"));

    let saved = sample_tensors();
    let names: BTreeSet<&str> = ckpt.names().collect();
    let expected: BTreeSet<&str> = saved.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, expected);
    assert_eq!(ckpt.len(), saved.len());
    for (name, t) in &saved {
        let got = ckpt.tensor(name, t.dims()).unwrap();
        assert_eq!(got.dtype(), t.dtype(), "{name}");
        assert_eq!(got.dims(), t.dims(), "{name}");
        assert_eq!(bits(&got), bits(t), "{name}");
    }
    ckpt.expect_kind("nlbac", "car_following").unwrap();

    // read_metadata_only agrees with load.
    assert_eq!(checkpoint::read_metadata_only(&path).unwrap(), sample_meta());
}

#[test]
fn state_floats_round_trip_bit_for_bit() {
    let dir = test_dir("state_floats");
    let path = save_sample(&dir);
    let ckpt = checkpoint::load(&path).unwrap();
    let expect = sample_meta().state;
    for key in ["lambda_cbf", "random_f64"] {
        let a = expect[key].as_array().unwrap();
        let b = ckpt.meta.state[key].as_array().unwrap();
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            assert_eq!(x.to_bits(), y.to_bits(), "{key}: {x:e} read back as {y:e}");
        }
    }
    let z = ckpt.meta.state["lambda_clf"].as_f64().unwrap();
    assert!(z == 0.0 && z.is_sign_negative(), "-0.0 must keep its sign");
    assert_eq!(ckpt.meta.state["u64_max"].as_u64(), Some(u64::MAX));
    assert_eq!(ckpt.meta.state["i64_min"].as_i64(), Some(i64::MIN));
    assert_eq!(ckpt.meta.seed, 12_345_678_901_234_567_890);
}

#[test]
fn groups_strip_their_prefix() {
    let dir = test_dir("groups");
    let ckpt = checkpoint::load(&save_sample(&dir)).unwrap();

    let policy = ckpt.group("policy");
    let keys: Vec<&str> = policy.keys().map(String::as_str).collect();
    assert_eq!(keys, ["linear1.bias", "linear1.weight"]);
    assert_eq!(policy["linear1.weight"].dims(), [4, 3]);
    let dotted: Vec<String> = ckpt.group("policy.").into_keys().collect();
    assert_eq!(dotted, keys, "trailing dot is ignored");

    let optim: Vec<String> = ckpt.group("optim").into_keys().collect();
    assert_eq!(optim, ["policy.linear1.weight.exp_avg", "step"]);
    let nested: Vec<String> = ckpt.group("optim.policy").into_keys().collect();
    assert_eq!(nested, ["linear1.weight.exp_avg"]);

    assert!(ckpt.group("poli").is_empty(), "prefix must match a whole segment");
    assert!(ckpt.group("nonexistent").is_empty());
    assert_eq!(ckpt.group("").len(), ckpt.len());
}

#[test]
fn tensors_with_no_data_and_null_metadata_round_trip() {
    let dir = test_dir("minimal");
    let path = dir.join("m.safetensors");
    let meta = CheckpointMeta::new("sac", "pendulum", 0);
    checkpoint::save(&path, &meta, &[]).unwrap();
    let ckpt = checkpoint::load(&path).unwrap();
    assert_eq!(ckpt.meta, CheckpointMeta { numerics: Some(Numerics::current()), ..meta });
    assert!(ckpt.is_empty());
    let msg = ckpt.tensor("policy.w", &[1]).unwrap_err().to_string();
    assert_contains(&msg, &["policy.w", "no tensors"]);
}

// ---------------------------------------------------------------------------
// Atomic writes and refused saves
// ---------------------------------------------------------------------------

#[test]
fn save_is_atomic_and_leaves_no_temporary_file() {
    let dir = test_dir("atomic");
    let path = save_sample(&dir);
    assert_eq!(dir_entries(&dir), ["ckpt.safetensors"]);

    // Overwriting works and replaces the content.
    let mut meta = sample_meta();
    meta.step = 99;
    let new = vec![("policy.w".to_string(), f32_tensor(&[1.0, 2.0], &[2]))];
    checkpoint::save(&path, &meta, &new).unwrap();
    assert_eq!(dir_entries(&dir), ["ckpt.safetensors"]);
    let ckpt = checkpoint::load(&path).unwrap();
    assert_eq!(ckpt.meta.step, 99);
    assert_eq!(ckpt.names().collect::<Vec<_>>(), ["policy.w"]);
}

#[test]
fn non_finite_tensor_is_refused_and_existing_file_kept() {
    let dir = test_dir("nan");
    let path = save_sample(&dir);
    let before = fs::read(&path).unwrap();

    for (bad_name, bad) in [
        ("policy.linear1.bias", f32_tensor(&[0.0, f32::NAN, 1.0, f32::NAN], &[4])),
        ("critic.log_alpha", Tensor::from_slice(&[1.0f64, f64::INFINITY], &[2], &Device::Cpu).unwrap()),
        ("policy.neg_inf", f32_tensor(&[f32::NEG_INFINITY], &[1])),
    ] {
        let mut tensors = sample_tensors();
        tensors.retain(|(n, _)| n != bad_name);
        tensors.push((bad_name.to_string(), bad));
        let err = checkpoint::save(&path, &sample_meta(), &tensors).unwrap_err();
        assert!(matches!(err, NlbacError::NonFinite(_)), "{err}");
        assert_contains(&err.to_string(), &[bad_name, "non-finite"]);
        assert_eq!(fs::read(&path).unwrap(), before, "existing checkpoint changed");
        assert_eq!(dir_entries(&dir), ["ckpt.safetensors"], "leftover files");
    }
}

#[test]
fn bad_names_and_missing_parent_are_refused() {
    let dir = test_dir("bad_names");
    let path = dir.join("c.safetensors");
    let meta = sample_meta();
    let t = || f32_tensor(&[1.0], &[1]);

    let dup = vec![("policy.w".to_string(), t()), ("policy.w".to_string(), t())];
    let msg = checkpoint::save(&path, &meta, &dup).unwrap_err().to_string();
    assert_contains(&msg, &["duplicate", "policy.w"]);

    for bad in ["", "__metadata__", "policy..w", ".w", "w.", "a\nb"] {
        let r = checkpoint::save(&path, &meta, &[(bad.to_string(), t())]);
        assert!(r.is_err(), "name {bad:?} should be refused");
    }
    assert!(dir_entries(&dir).is_empty(), "nothing may be written");

    let missing = dir.join("no_such_dir").join("c.safetensors");
    let msg = checkpoint::save(&missing, &meta, &[("w".into(), t())]).unwrap_err().to_string();
    assert_contains(&msg, &["no_such_dir", "does not exist"]);
    assert!(!dir.join("no_such_dir").exists(), "parent must not be created");

    let msg = checkpoint::save(&dir, &meta, &[("w".into(), t())]).unwrap_err().to_string();
    assert_contains(&msg, &["directory"]);
}

// ---------------------------------------------------------------------------
// Bad files: always an Err naming the problem, never a panic
// ---------------------------------------------------------------------------

#[test]
fn missing_file() {
    let dir = test_dir("missing");
    let path = dir.join("nope.safetensors");
    let msg = load_err(&path);
    assert!(matches!(checkpoint::load(&path), Err(NlbacError::Io { .. })), "{msg}");
    assert_contains(&msg, &["nope.safetensors"]);
}

#[test]
fn empty_file() {
    let dir = test_dir("empty");
    let path = dir.join("empty.safetensors");
    fs::write(&path, b"").unwrap();
    assert_contains(&load_err(&path), &["empty"]);
}

#[test]
fn truncated_file() {
    let dir = test_dir("truncated");
    let good = fs::read(save_sample(&dir)).unwrap();
    let path = dir.join("half.safetensors");
    fs::write(&path, &good[..good.len() / 2]).unwrap();
    assert_contains(&load_err(&path), &["truncated"]);

    // Header intact, only the last tensor byte missing.
    fs::write(&path, &good[..good.len() - 1]).unwrap();
    assert_contains(&load_err(&path), &["truncated"]);

    // Only 5 bytes.
    fs::write(&path, &good[..5]).unwrap();
    assert_contains(&load_err(&path), &["5 bytes"]);

    // Trailing garbage after a valid file.
    let mut longer = good.clone();
    longer.extend_from_slice(b"junk");
    fs::write(&path, &longer).unwrap();
    assert_contains(&load_err(&path), &["trailing"]);
}

#[test]
fn corrupt_header() {
    let dir = test_dir("corrupt_header");
    let good = fs::read(save_sample(&dir)).unwrap();
    let path = dir.join("corrupt.safetensors");

    let mut ascii = good.clone();
    ascii[8..40].copy_from_slice(b"#not json at all, just garbage!!");
    fs::write(&path, &ascii).unwrap();
    assert_contains(&load_err(&path), &["corrupt header"]);

    let mut binary = good.clone();
    let mut rng = XorShift(7);
    binary[8..40].copy_from_slice(&rng.bytes(32));
    binary[8] = 0xFF; // never valid UTF-8
    fs::write(&path, &binary).unwrap();
    assert_contains(&load_err(&path), &["corrupt header", "UTF-8"]);
}

#[test]
fn random_garbage() {
    let dir = test_dir("garbage");
    let path = dir.join("garbage.safetensors");
    let mut rng = XorShift(42);
    fs::write(&path, rng.bytes(4096)).unwrap();
    assert_contains(&load_err(&path), &["not a safetensors file"]);

    // Garbage with a plausible length prefix.
    let mut g = 100u64.to_le_bytes().to_vec();
    g.extend(rng.bytes(300));
    fs::write(&path, &g).unwrap();
    assert_contains(&load_err(&path), &["corrupt header"]);

    // A text file.
    fs::write(&path, "hello, this is not a checkpoint\n").unwrap();
    load_err(&path);
}

#[test]
fn every_truncation_and_byte_corruption_is_handled_without_panic() {
    let dir = test_dir("fuzz");
    let path = dir.join("small.safetensors");
    let tensors = vec![("policy.w".to_string(), f32_tensor(&[1.0, 2.0, 3.0], &[3])), ("critic.b".to_string(), f32_tensor(&[4.0], &[1]))];
    checkpoint::save(&path, &CheckpointMeta::new("a", "e", 1), &tensors).unwrap();
    let good = fs::read(&path).unwrap();
    let probe = dir.join("probe.safetensors");

    for len in 0..good.len() {
        fs::write(&probe, &good[..len]).unwrap();
        load_err(&probe);
    }
    let mut rng = XorShift(99);
    for i in 0..good.len() {
        let mut b = good.clone();
        b[i] ^= 1 << (rng.next() % 8);
        fs::write(&probe, &b).unwrap();
        // May succeed (e.g. a flipped tensor bit); must not panic.
        let _ = checkpoint::load(&probe);
        let _ = checkpoint::read_metadata_only(&probe);
    }
}

#[test]
fn wrong_format_version() {
    let dir = test_dir("version");
    let good = save_sample(&dir);
    let path = dir.join("v99.safetensors");
    rewrite_metadata(&good, &path, |m| {
        m.insert("format_version".into(), "99".into());
        true
    });
    let msg = load_err(&path);
    assert_contains(&msg, &[&format!("format version 99, this build reads {FORMAT_VERSION}")]);

    rewrite_metadata(&good, &path, |m| {
        m.insert("format_version".into(), "one".into());
        true
    });
    assert_contains(&load_err(&path), &["format_version", "\"one\""]);
}

#[test]
fn plain_safetensors_file_is_not_a_checkpoint() {
    let dir = test_dir("plain");
    let good = save_sample(&dir);
    let path = dir.join("plain.safetensors");
    rewrite_metadata(&good, &path, |_| false);
    assert_contains(&load_err(&path), &["not an nlbac checkpoint"]);

    // Metadata present but from another tool.
    rewrite_metadata(&good, &path, |m| {
        m.clear();
        m.insert("format".into(), "pt".into());
        true
    });
    assert_contains(&load_err(&path), &["not an nlbac checkpoint", "\"pt\""]);

    // candle's own writer (no metadata).
    let t = f32_tensor(&[1.0, 2.0], &[2]);
    t.save_safetensors("w", &path).unwrap();
    assert_contains(&load_err(&path), &["not an nlbac checkpoint"]);
}

#[test]
fn missing_or_malformed_metadata_fields() {
    let dir = test_dir("fields");
    let good = save_sample(&dir);
    let path = dir.join("f.safetensors");

    for key in ["algo", "env", "seed", "episode", "step", "config", "state", "crate_version"] {
        rewrite_metadata(&good, &path, |m| {
            m.remove(key);
            true
        });
        assert_contains(&load_err(&path), &[&format!("`{key}`")]);
    }

    rewrite_metadata(&good, &path, |m| {
        m.insert("seed".into(), "-3".into());
        true
    });
    assert_contains(&load_err(&path), &["seed", "-3"]);

    rewrite_metadata(&good, &path, |m| {
        m.insert("config".into(), "{\"lr\": 0.1,".into());
        true
    });
    assert_contains(&load_err(&path), &["config", "not valid JSON"]);

    rewrite_metadata(&good, &path, |m| {
        m.insert("state".into(), "NaN".into());
        true
    });
    assert_contains(&load_err(&path), &["state", "not valid JSON"]);

    rewrite_metadata(&good, &path, |m| {
        m.insert("numerics".into(), "{\"cpu\": 3}".into());
        true
    });
    assert_contains(&load_err(&path), &["`numerics`", "not a numerics record"]);
}

/// Files written before the `numerics` key existed (all of `checkpoints/`)
/// still load, with no numerics record; a file without the key loads too.
#[test]
fn checkpoints_without_numerics_load() {
    let committed = Path::new(env!("CARGO_MANIFEST_DIR")).join("checkpoints/nlbac__car-following__s0.safetensors");
    let meta = checkpoint::read_metadata_only(&committed).unwrap();
    assert_eq!(meta.numerics, None);
    let dir = test_dir("no_numerics");
    let good = save_sample(&dir);
    let path = dir.join("old.safetensors");
    rewrite_metadata(&good, &path, |m| m.remove("numerics").is_some());
    let ckpt = checkpoint::load(&path).unwrap();
    assert_eq!(ckpt.meta, CheckpointMeta { numerics: None, ..sample_meta() });
}

// ---------------------------------------------------------------------------
// Accessor errors
// ---------------------------------------------------------------------------

fn loaded_sample(test: &str) -> Checkpoint {
    let dir = test_dir(test);
    checkpoint::load(&save_sample(&dir)).unwrap()
}

#[test]
fn expect_kind_names_both_sides() {
    let ckpt = loaded_sample("kind");
    let msg = ckpt.expect_kind("sac", "car_following").unwrap_err().to_string();
    assert_contains(&msg, &["\"nlbac\"", "\"sac\"", "algo"]);

    let msg = ckpt.expect_kind("nlbac", "pendulum").unwrap_err().to_string();
    assert_contains(&msg, &["\"car_following\"", "\"pendulum\"", "env"]);

    let msg = ckpt.expect_kind("cpo", "quadrotor").unwrap_err().to_string();
    assert_contains(&msg, &["nlbac", "cpo", "car_following", "quadrotor"]);
}

#[test]
fn missing_tensor_lists_similar_names() {
    let ckpt = loaded_sample("missing_tensor");
    let msg = ckpt.tensor("policy.linear1.wieght", &[4, 3]).unwrap_err().to_string();
    assert_contains(&msg, &["policy.linear1.wieght", "policy.linear1.weight"]);

    let msg = ckpt.tensor("zzzzzzzzzzzzzzzzzzzzzzzzzz", &[1]).unwrap_err().to_string();
    assert_contains(&msg, &["zzzzzzzzzzzzzzzzzzzzzzzzzz", "names include"]);
    assert!(ckpt.get("policy.linear1.wieght").is_none());
}

#[test]
fn wrong_shape_names_expected_and_got() {
    let ckpt = loaded_sample("wrong_shape");
    let err = ckpt.tensor("policy.linear1.weight", &[3, 4]).unwrap_err();
    assert!(matches!(err, NlbacError::Shape { .. }), "{err}");
    assert_contains(&err.to_string(), &["policy.linear1.weight", "expected [3, 4]", "got [4, 3]"]);
    assert!(ckpt.tensor("policy.linear1.bias", &[4, 1]).is_err());
    assert!(ckpt.tensor("scalar", &[]).is_ok());
    assert!(ckpt.tensor("scalar", &[1]).is_err());
}

// ---------------------------------------------------------------------------
// Python interoperability
// ---------------------------------------------------------------------------

fn python_has_safetensors() -> bool {
    Command::new("python3").args(["-c", "import safetensors, numpy"]).output().map(|o| o.status.success()).unwrap_or(false)
}

#[test]
fn python_safetensors_reads_the_checkpoint() {
    if !python_has_safetensors() {
        eprintln!(
            "note: skipping Python interop check: `python3 -c \"import safetensors, numpy\"` \
             failed (pip install safetensors numpy to run it)"
        );
        return;
    }
    let dir = test_dir("python");
    let path = save_sample(&dir);
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/check_checkpoint.py");
    let out = Command::new("python3").arg(&script).arg(&path).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "check_checkpoint.py failed ({}):\nstdout: {stdout}\nstderr: {}", out.status, String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(report["problems"], json!([]));

    // Names, shapes, dtypes and values (bits of the first few elements).
    let py = report["tensors"].as_object().unwrap();
    let saved = sample_tensors();
    let py_names: BTreeSet<&str> = py.keys().map(String::as_str).collect();
    let names: BTreeSet<&str> = saved.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(py_names, names);
    for (name, t) in &saved {
        let entry = &py[name.as_str()];
        let shape: Vec<usize> = serde_json::from_value(entry["shape"].clone()).unwrap();
        assert_eq!(shape, t.dims(), "{name}");
        let dtype = match t.dtype() {
            DType::F32 => "float32",
            DType::F64 => "float64",
            DType::I64 => "int64",
            DType::U32 => "uint32",
            other => panic!("{other:?}"),
        };
        assert_eq!(entry["dtype"], dtype, "{name}");
        let py_bits: Vec<u64> = entry["head_bits"].as_array().unwrap().iter().map(|b| u64::from_str_radix(b.as_str().unwrap(), 16).unwrap()).collect();
        let ours: Vec<u64> = bits(t).into_iter().take(8).collect();
        assert_eq!(py_bits, ours, "{name}");
    }
    let head = &py["policy.linear1.bias"]["head"];
    assert_eq!(head[3].as_f64(), Some(f64::from(-0.4f32)));
    assert_eq!(py["optim.step"]["head"][0].as_i64(), Some(i64::MIN));

    // Metadata keys and values.
    let meta = report["metadata"].as_object().unwrap();
    let keys: BTreeSet<&str> = meta.keys().map(String::as_str).collect();
    let expected_keys: BTreeSet<&str> =
        ["format", "format_version", "crate_version", "algo", "env", "seed", "episode", "step", "config", "state", "numerics"].into_iter().collect();
    assert_eq!(keys, expected_keys);
    assert_eq!(meta["format"], "nlbac-checkpoint");
    assert_eq!(meta["format_version"], FORMAT_VERSION.to_string());
    assert_eq!(meta["crate_version"], env!("CARGO_PKG_VERSION"));
    assert_eq!(meta["algo"], "nlbac");
    assert_eq!(meta["env"], "car_following");
    assert_eq!(meta["seed"], "12345678901234567890");
    assert_eq!(meta["episode"], "17");
    assert_eq!(meta["step"], "4321");
    let numerics: serde_json::Value = serde_json::from_str(meta["numerics"].as_str().unwrap()).unwrap();
    assert_eq!(numerics, serde_json::to_value(Numerics::current()).unwrap());
    // Python's JSON reading of `config` agrees with ours (its floats are short).
    assert_eq!(report["parsed"]["config"], sample_meta().config);
    assert_eq!(report["parsed"]["state"]["u64_max"].as_u64(), Some(u64::MAX));
}

// ---------------------------------------------------------------------------
// RNG state (`nlbac::rng::stored`)
// ---------------------------------------------------------------------------

/// The hex form checkpoints held before rand_chacha's serde form.
fn hex_form(rng: &SeedRng) -> serde_json::Value {
    let seed: String = rng.get_seed().iter().map(|b| format!("{b:02x}")).collect();
    json!({ "seed": seed, "stream": rng.get_stream(), "word_pos": rng.get_word_pos().to_string() })
}

fn next_draws(rng: &mut SeedRng) -> (Vec<u64>, Vec<f32>) {
    ((0..50).map(|_| rng.next_u64()).collect(), nlbac::rng::standard_normal_f32(rng, 50))
}

/// New checkpoints hold rand_chacha's own serde form; the old hex form and
/// the serde form of one generator restore the same generator, which
/// continues the stream exactly where the saved one stopped.
#[test]
fn rng_state_in_either_form_continues_the_same_stream() {
    for stream in [0, 5] {
        let mut rng = nlbac::rng::seeded(7);
        rng.set_stream(stream);
        let _ = next_draws(&mut rng);
        let _ = rng.next_u32(); // an odd word position
        let serde_form = nlbac::rng::stored::serialize(&rng, serde_json::value::Serializer).unwrap();
        assert_eq!(serde_form, serde_json::to_value(&rng).unwrap(), "rand_chacha's own serde form");
        assert!(serde_form["seed"].is_array() && serde_form["word_pos"].is_u64());
        let mut from_serde: SeedRng = nlbac::rng::stored::deserialize(&serde_form).unwrap();
        let mut from_hex: SeedRng = nlbac::rng::stored::deserialize(&hex_form(&rng)).unwrap();
        assert_eq!(from_serde, rng);
        assert_eq!(from_hex, rng);
        let expected = next_draws(&mut rng);
        assert_eq!(next_draws(&mut from_serde), expected);
        assert_eq!(next_draws(&mut from_hex), expected);
    }
}

/// Two real checkpoints of one seed-0 PPO-Lag run at the same word position,
/// one per form (`checkpoints/` holds the hex form,
/// `tests/data/ppo_lag_before_issue22.safetensors` the serde form), restore
/// the same generator.
#[test]
fn shipped_rng_states_of_both_forms_restore_the_same_generator() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let rng_of = |file: &str| checkpoint::load(&root.join(file)).unwrap().meta.state["rng"].clone();
    let (hex, serde_form) = (rng_of("checkpoints/ppo-lag__car-following__s0.safetensors"), rng_of("tests/data/ppo_lag_before_issue22.safetensors"));
    assert!(hex["seed"].is_string() && serde_form["seed"].is_array(), "{hex} {serde_form}");
    let (mut a, mut b): (SeedRng, SeedRng) = (nlbac::rng::stored::deserialize(&hex).unwrap(), nlbac::rng::stored::deserialize(&serde_form).unwrap());
    assert_eq!(a, b);
    assert_eq!(a.get_seed(), nlbac::rng::seeded(0).get_seed());
    assert_eq!(next_draws(&mut a), next_draws(&mut b));
}

#[test]
fn bad_rng_states_are_one_line_errors_naming_the_field() {
    let rng = nlbac::rng::seeded(3);
    let mut cases: Vec<(serde_json::Value, Vec<&str>)> = Vec::new();
    let mut v = hex_form(&rng);
    v["seed"] = "00ff".into();
    cases.push((v, vec!["64 hex digits"]));
    let mut v = hex_form(&rng);
    v["seed"] = "zz".repeat(32).into();
    cases.push((v, vec!["not hex"]));
    let mut v = hex_form(&rng);
    v["word_pos"] = "12x".into();
    cases.push((v, vec!["`word_pos`", "12x"]));
    let mut v = serde_json::to_value(&rng).unwrap();
    v.as_object_mut().unwrap().remove("stream");
    cases.push((v, vec!["missing field `stream`"]));
    let mut v = serde_json::to_value(&rng).unwrap();
    v["seed"] = json!([1, 2, 3]);
    cases.push((v, vec!["`seed`"]));
    cases.push((json!(null), vec!["RNG state"]));
    for (v, needles) in cases {
        let err = nlbac::rng::stored::deserialize(&v).unwrap_err().to_string();
        assert!(err.starts_with("RNG state: ") && !err.contains('\n'), "{err}");
        for n in needles {
            assert!(err.contains(n), "expected {n:?} in {err}");
        }
    }
}

/// All seven supported dtypes round-trip through candle's safetensors views;
/// others are refused on save, and on load (a file from another writer).
#[test]
fn every_supported_dtype_round_trips_and_others_are_refused() {
    let dir = test_dir("dtypes");
    let dev = Device::Cpu;
    let tensors: Vec<(String, Tensor)> = vec![
        ("f32".into(), Tensor::from_slice(&[1.5f32, -0.0], 2, &dev).unwrap()),
        ("f64".into(), Tensor::from_slice(&[TRICKY_F64[0], 5e-324], 2, &dev).unwrap()),
        ("i64".into(), Tensor::from_slice(&[i64::MIN, i64::MAX], 2, &dev).unwrap()),
        ("i32".into(), Tensor::from_slice(&[i32::MIN, 7], 2, &dev).unwrap()),
        ("i16".into(), Tensor::from_slice(&[i16::MIN, i16::MAX], 2, &dev).unwrap()),
        ("u32".into(), Tensor::from_slice(&[0u32, u32::MAX], 2, &dev).unwrap()),
        ("u8".into(), Tensor::from_slice(&[0u8, 255], 2, &dev).unwrap()),
        // A transposed (non-contiguous) view is stored in its logical order.
        ("t".into(), Tensor::from_slice(&[1f32, 2., 3., 4., 5., 6.], (2, 3), &dev).unwrap().t().unwrap()),
    ];
    let path = dir.join("dtypes.safetensors");
    checkpoint::save(&path, &sample_meta(), &tensors).unwrap();
    let ck = checkpoint::load(&path).unwrap();
    for (name, t) in &tensors {
        let got = ck.tensor(name, t.dims()).unwrap();
        assert_eq!((got.dtype(), bits(&got)), (t.dtype(), bits(t)), "{name}");
    }

    let bf16 = vec![("w".to_string(), Tensor::from_slice(&[1f32, 2.], 2, &dev).unwrap().to_dtype(DType::BF16).unwrap())];
    let msg = checkpoint::save(&path, &sample_meta(), &bf16).unwrap_err().to_string();
    assert_contains(&msg, &["`w`", "BF16", "not supported"]);
    assert!(checkpoint::load(&path).is_ok(), "the refused save left the file as it was");

    // A BF16 tensor under a valid nlbac header (another writer).
    let bytes = fs::read(save_sample(&dir)).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let foreign = dir.join("bf16.safetensors");
    fs::write(&foreign, safetensors::serialize([("w", &bf16[0].1)], header.metadata().clone()).unwrap()).unwrap();
    let msg = checkpoint::load(&foreign).unwrap_err().to_string();
    assert_contains(&msg, &["bf16.safetensors", "`w`", "unsupported dtype BF16"]);
}

/// The numerics name what can change the bits: the kernel families, the
/// threads and the L1d (where both records have it), not the CPU's name; a
/// record written before the L1d was kept reads with none.
#[test]
fn numerics_differences_name_kernels_threads_and_the_l1d() {
    use nlbac::provenance::Numerics;
    let old: Numerics = serde_json::from_str(r#"{"cpu":"AMD EPYC","gemm_kernels":"fma","linalg_kernels":"avx2+fma","threads":1}"#).unwrap();
    assert_eq!(old.l1d_cache, None);
    let mut zen3 = old.clone();
    zen3.l1d_cache = Some("32K, 8-way, 64 B lines".into());
    assert_eq!(old.bit_relevant_difference(&zen3), None, "an old record has no L1d to compare");
    let mut zen5 = zen3.clone();
    zen5.l1d_cache = Some("48K, 12-way, 64 B lines".into());
    zen5.cpu = "another name".into();
    assert_eq!(zen3.bit_relevant_difference(&zen5).as_deref(), Some("L1d 32K, 8-way, 64 B lines -> 48K, 12-way, 64 B lines"));
    zen5.gemm_kernels = "avx512f".into();
    zen5.threads = 2;
    assert_eq!(
        zen3.bit_relevant_difference(&zen5).as_deref(),
        Some("gemm fma -> avx512f, threads 1 -> 2, L1d 32K, 8-way, 64 B lines -> 48K, 12-way, 64 B lines")
    );
    let text = serde_json::to_string(&old).unwrap();
    assert!(!text.contains("l1d_cache"), "no L1d key when there is none: {text}");
}

/// The L1d is the first level-1 cache that holds data: an instruction cache
/// listed before it is skipped, and a tree without one gives none.
#[test]
fn the_l1d_is_read_from_the_first_level_one_data_cache() {
    use nlbac::provenance::l1d_cache_in;
    let dir = std::env::temp_dir().join(format!("nlbac-l1d-{}", std::process::id()));
    let write = |index: &str, level: &str, kind: &str, size: &str, ways: &str| {
        let d = dir.join(index);
        std::fs::create_dir_all(&d).unwrap();
        for (name, value) in [("level", level), ("type", kind), ("size", size), ("ways_of_associativity", ways), ("coherency_line_size", "64")] {
            std::fs::write(d.join(name), format!("{value}\n")).unwrap();
        }
    };
    write("index0", "1", "Instruction", "32K", "8");
    assert_eq!(l1d_cache_in(&dir), None, "an instruction cache is not the L1d");
    write("index1", "1", "Data", "48K", "12");
    write("index2", "2", "Unified", "1024K", "16");
    assert_eq!(l1d_cache_in(&dir).as_deref(), Some("48K, 12-way, 64 B lines"));
    assert_eq!(l1d_cache_in(&dir.join("missing")), None);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A checkout's commit is `-dirty` when its code has changes, not when only
/// what the code writes (results, figures and reports, shipped checkpoints)
/// has.
#[test]
fn a_commit_is_dirty_when_its_code_changed_not_its_outputs() {
    use nlbac::provenance::commit_in;
    let dir = std::env::temp_dir().join(format!("nlbac-commit-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let files = ["src/lib.rs", "paper/fig.json", "checkpoints/a.safetensors", "experiments/results_pvtol/lac/s0/progress.csv", "experiments/run.rs"];
    for f in files {
        std::fs::create_dir_all(dir.join(f).parent().unwrap()).unwrap();
        std::fs::write(dir.join(f), "0\n").unwrap();
    }
    let git = |args: &[&str]| {
        let out = std::process::Command::new("git").arg("-C").arg(&dir).args(args).output().expect("run git");
        assert!(out.status.success(), "git {args:?}: {}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8_lossy(&out.stdout).trim().to_string()
    };
    git(&["init", "-q"]);
    git(&["add", "."]);
    git(&["-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "files"]);
    let head = git(&["rev-parse", "--short", "HEAD"]);
    assert_eq!(commit_in(&dir), head);
    for output in &files[1..4] {
        std::fs::write(dir.join(output), "1\n").unwrap();
    }
    assert_eq!(commit_in(&dir), head, "outputs changed, code not");
    assert_eq!(commit_in(&dir.join("experiments")), head, "from a subdirectory too");
    for code in [files[0], files[4]] {
        git(&["checkout", "-q", "--", "."]);
        std::fs::write(dir.join(code), "1\n").unwrap();
        assert_eq!(commit_in(&dir), format!("{head}-dirty"), "{code} changed");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A run's progress and its algorithm's own state share one `state` object:
/// they round-trip through a saved file (the stream continues where it
/// stopped), an own key that is a progress key is refused, and an error in
/// either part names its field.
#[test]
fn run_state_keeps_the_progress_beside_the_algorithms_own_keys() {
    use nlbac::algo::progress::{run_state, set_run_state, RunProgress};
    use rand::Rng;

    #[derive(serde::Serialize, serde::Deserialize, PartialEq, Debug)]
    struct Own {
        updates: u64,
    }
    let dir = test_dir("run_state");
    let mut progress = RunProgress::new(5);
    progress.episode = 3;
    progress.total_steps = 900;
    let _: u64 = progress.rng.random();
    let mut meta = sample_meta();
    set_run_state(&mut meta, &progress, &Own { updates: 7 }).unwrap();
    let keys: BTreeSet<&str> = meta.state.as_object().unwrap().keys().map(String::as_str).collect();
    assert_eq!(keys, BTreeSet::from(["episode", "rng", "total_steps", "updates", "wall_seconds"]));
    let path = dir.join("ck.safetensors");
    checkpoint::save(&path, &meta, &sample_tensors()).unwrap();
    let (saved, own): (_, Own) = run_state(&checkpoint::load(&path).unwrap()).unwrap();
    assert_eq!(own, Own { updates: 7 });
    let mut resumed = RunProgress::resumed(saved);
    assert_eq!((resumed.episode, resumed.total_steps), (3, 900));
    assert_eq!(resumed.rng.random::<u64>(), progress.rng.random::<u64>());

    #[derive(serde::Serialize)]
    struct Clashing {
        episode: u64,
    }
    let err = set_run_state(&mut meta, &progress, &Clashing { episode: 1 }).unwrap_err().to_string();
    assert_contains(&err, &["`episode`", "progress"]);

    for (key, bad, field) in [("rng", json!({"seed": 1}), "`rng`"), ("updates", json!("many"), "`updates`")] {
        let mut edited = meta.clone();
        set_run_state(&mut edited, &progress, &Own { updates: 7 }).unwrap();
        edited.state[key] = bad;
        checkpoint::save(&path, &edited, &sample_tensors()).unwrap();
        let err = run_state::<Own>(&checkpoint::load(&path).unwrap()).unwrap_err().to_string();
        assert_contains(&err, &[field, "ck.safetensors"]);
    }
}
