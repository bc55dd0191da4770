//! Helpers shared by the integration tests that train: a single-threaded
//! tensor pool and self-removing temporary directories.
#![allow(dead_code)] // each test binary uses its own subset

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Tensor};
use nlbac::checkpoint;
use nlbac::cli::train::TrainOptions;

/// The one `error: ...` line of a command that failed cleanly: exit status
/// `code`, no panic, nothing on stdout and a single stderr line (`what`
/// names the command in failure messages).
pub fn one_error_line(out: &std::process::Output, code: i32, what: &str) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(code), "{what}: exit status {:?}, stderr: {stderr}", out.status);
    assert!(!stderr.contains("panicked"), "{what} panicked: {stderr}");
    let lines: Vec<&str> = stderr.trim_end().lines().collect();
    assert_eq!(lines.len(), 1, "{what}: expected one stderr line, got: {stderr}");
    assert!(lines[0].starts_with("error: "), "{what}: {}", lines[0]);
    assert!(stdout.is_empty(), "{what}: nothing may be printed on stdout: {stdout}");
    lines[0].to_string()
}

/// The `progress.csv` columns that hold wall-clock measurements.
pub const TIMING: [&str; 2] = ["wall_seconds", "updates_per_second"];

/// Set `RAYON_NUM_THREADS=1` once, unless already set: Candle's pool spins idle
/// threads at these sizes, which makes short runs several times slower on a busy
/// machine (results are the same either way).
pub fn single_threaded() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        if std::env::var_os("RAYON_NUM_THREADS").is_none() {
            std::env::set_var("RAYON_NUM_THREADS", "1");
        }
    });
}

/// A fresh directory under the system temp dir, unique per test binary,
/// process and test name, removed on drop.
pub struct TempDir(PathBuf);

impl TempDir {
    pub fn new(test: &str) -> Self {
        single_threaded();
        let path = std::env::temp_dir().join(format!("nlbac_{}_{}_{test}", env!("CARGO_CRATE_NAME"), std::process::id()));
        let _ = std::fs::remove_dir_all(&path);
        std::fs::create_dir_all(&path).unwrap();
        TempDir(path)
    }

    pub fn path(&self) -> &Path {
        &self.0
    }

    /// Write `contents` (text or bytes) to `name` inside the directory; returns its path.
    pub fn file(&self, name: &str, contents: impl AsRef<[u8]>) -> PathBuf {
        let p = self.0.join(name);
        std::fs::write(&p, contents).unwrap();
        p
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// `(header, rows)` of a CSV file, read as the library reads it
/// (`nlbac::record::read_records`: quoted fields allowed).
pub fn read_csv(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let records = nlbac::record::read_records(path).unwrap_or_else(|e| panic!("read {}: {e}", path.display()));
    let mut records = records.iter().map(|r| r.iter().map(str::to_string).collect::<Vec<String>>());
    let header = records.next().expect("empty CSV");
    let rows: Vec<Vec<String>> = records.collect();
    for (i, r) in rows.iter().enumerate() {
        assert_eq!(r.len(), header.len(), "row {i} of {} has {} fields, header {}", path.display(), r.len(), header.len());
    }
    (header, rows)
}

/// Every row as `column -> value`, without the timing columns.
pub fn non_timing(path: &Path) -> Vec<BTreeMap<String, String>> {
    let (header, rows) = read_csv(path);
    rows.iter().map(|r| header.iter().zip(r).filter(|(h, _)| !TIMING.contains(&h.as_str())).map(|(h, v)| (h.clone(), v.clone())).collect()).collect()
}

/// A numeric column of a CSV file.
pub fn column_f64(path: &Path, name: &str) -> Vec<f64> {
    let (header, rows) = read_csv(path);
    let i = header.iter().position(|h| h == name).unwrap_or_else(|| panic!("no column {name} in {header:?}"));
    rows.iter().map(|r| r[i].parse().unwrap_or_else(|e| panic!("{name} = {}: {e}", r[i]))).collect()
}

/// The exact bytes of a tensor (little-endian, by dtype).
pub fn tensor_bytes(t: &Tensor) -> Vec<u8> {
    let flat = t.flatten_all().unwrap();
    match t.dtype() {
        DType::F32 => flat.to_vec1::<f32>().unwrap().iter().flat_map(|v| v.to_le_bytes()).collect(),
        DType::F64 => flat.to_vec1::<f64>().unwrap().iter().flat_map(|v| v.to_le_bytes()).collect(),
        DType::I64 => flat.to_vec1::<i64>().unwrap().iter().flat_map(|v| v.to_le_bytes()).collect(),
        DType::U32 => flat.to_vec1::<u32>().unwrap().iter().flat_map(|v| v.to_le_bytes()).collect(),
        DType::U8 => flat.to_vec1::<u8>().unwrap(),
        other => panic!("unexpected dtype {other:?}"),
    }
}

/// A `(B, N)` f32 tensor on the CPU from `B` rows of `N` f64 values.
pub fn tensor_of_rows<const N: usize>(rows: &[[f64; N]]) -> Tensor {
    let flat: Vec<f32> = rows.iter().flat_map(|r| r.iter().map(|&x| x as f32)).collect();
    Tensor::from_vec(flat, (rows.len(), N), &candle_core::Device::Cpu).unwrap()
}

/// The rows of a 2-d f32 tensor.
pub fn f32_rows(t: &Tensor) -> Vec<Vec<f32>> {
    t.to_vec2::<f32>().unwrap()
}

/// name -> (dtype, shape, bytes) of every tensor of a checkpoint.
pub fn checkpoint_bits(path: &Path) -> BTreeMap<String, (DType, Vec<usize>, Vec<u8>)> {
    let ck = checkpoint::load(path).unwrap_or_else(|e| panic!("load {}: {e}", path.display()));
    ck.names()
        .map(|n| {
            let t = ck.get(n).unwrap();
            (n.to_string(), (t.dtype(), t.dims().to_vec(), tensor_bytes(t)))
        })
        .collect()
}

/// `nlbac train` options for a fresh test run (no resume, no force, no
/// progress bar) of `algo` on environment `env`, from the config file
/// `config` (`None`: the algorithm's per-task defaults alone).
pub fn train_options_on(env: &str, algo: &str, seed: u64, out: &Path, config: Option<&Path>, episodes: u64, checkpoint_every: u64) -> TrainOptions {
    TrainOptions {
        algo: algo.into(),
        env: env.into(),
        seed,
        episodes,
        out: out.to_path_buf(),
        config: config.map(Path::to_path_buf),
        resume: false,
        force: false,
        checkpoint_every,
        progress: false,
    }
}

/// [`train_options_on`] car following, from the config file `config`.
pub fn train_options(algo: &str, seed: u64, out: &Path, config: &Path, episodes: u64, checkpoint_every: u64) -> TrainOptions {
    train_options_on("car-following", algo, seed, out, Some(config), episodes, checkpoint_every)
}
