//! Where a result came from: the commit and the machine, as every committed
//! result (CSV, figure, checkpoint) records them.
//!
//! # What "bit-identical" covers
//!
//! Two runs give the same bits when the commit, config, seed, thread count
//! and *numerics* ([`Numerics`]) agree. The numerics are the kernel families
//! the matrix products take, chosen at run time from the CPU:
//!
//! - **gemm** (every Candle matmul and the library's fused linear layers):
//!   AVX-512 microkernels on a CPU with AVX-512F when this crate's `avx512`
//!   feature (default) is on, otherwise the AVX2+FMA microkernels, otherwise
//!   scalar code. Building without `avx512`
//!   (`--no-default-features --features cli,report,mimalloc`) gives
//!   *portable numerics*: the AVX2+FMA kernels on every x86-64 CPU that has
//!   them, AVX-512 or not.
//! - **faer** (the Gaussian process of SAC-RCBF only): AVX-512 where the CPU
//!   has it, whatever the build; faer 0.22 offers no switch, so SAC-RCBF runs
//!   stay tied to the vector width.
//!
//! - **the L1 data cache** ([`l1d_cache`]): gemm sums a product's inner
//!   dimension in blocks whose length it derives from the L1d size,
//!   associativity and line length it reads from
//!   `/sys/devices/system/cpu/*/cache`. Products whose inner dimension is at
//!   most 512 (gemm's smallest block) sum in the same order everywhere; longer
//!   ones are split at that length and may sum differently. With the AVX2+FMA f32 kernels the block is 512 on a 32 KiB
//!   8-way L1d and 1024 on a 48 KiB 12-way one. NLBAC's neural-ODE fits are
//!   such products, so NLBAC runs follow the L1d as well as the kernels
//!   (`paper/cross_cpu_numerics.md`: the portable build on a 48 KiB 12-way
//!   AVX-512 EPYC reproduces an AVX2 machine's NLBAC rows only when the
//!   32 KiB 8-way geometry is presented to gemm).

use std::process::Command;

use serde::{Deserialize, Serialize};

/// The tracked paths the code writes rather than reads (git pathspecs from
/// the top of the checkout): results, figures and reports, shipped
/// checkpoints. Changes there do not make [`commit`] `-dirty`.
const OUTPUT_PATHSPECS: [&str; 3] = [":(top,exclude)paper", ":(top,exclude)checkpoints", ":(top,glob,exclude)experiments/results*/**"];

/// `git rev-parse --short HEAD` of the working directory, with `-dirty` when
/// a tracked file other than the outputs (`paper/`, `checkpoints/`,
/// `experiments/results*/`) has changes (so a figure
/// drawn after another one rewrote its tracked files is still recorded as
/// made by the commit's code); `"unknown"` outside a git checkout.
pub fn commit() -> String {
    commit_in(std::path::Path::new("."))
}

/// [`commit`] of the checkout that holds `dir`.
pub fn commit_in(dir: &std::path::Path) -> String {
    let out = |args: &[&str]| Command::new("git").arg("-C").arg(dir).args(args).output().ok().filter(|o| o.status.success());
    let head = out(&["rev-parse", "--short", "HEAD"]).map_or("unknown".into(), |o| String::from_utf8_lossy(&o.stdout).trim().to_string());
    let status = [&["status", "--porcelain", "--untracked-files=no", "--", ":(top)"][..], &OUTPUT_PATHSPECS[..]].concat();
    let dirty = out(&status).is_some_and(|o| !o.stdout.is_empty());
    if dirty {
        format!("{head}-dirty")
    } else {
        head
    }
}

/// The commit to record for this process's results: `NLBAC_COMMIT` when a
/// launcher set it (`reproduce_fig1` runs its workers from a private copy of
/// its executable and passes the commit that built it), else [`commit`].
pub fn recorded_commit() -> String {
    std::env::var("NLBAC_COMMIT").unwrap_or_else(|_| commit())
}

/// The CPU model (from `/proc/cpuinfo` on Linux, else the architecture).
pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("model name")).and_then(|l| l.split_once(':')).map(|(_, v)| v.trim().to_string()))
        .unwrap_or_else(|| std::env::consts::ARCH.to_string())
}

/// The CPU model, its widest usable vector extension and the logical core
/// count, e.g. `"AMD EPYC 9B14 (avx2), 2 logical cores"`.
pub fn machine() -> String {
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    format!("{} ({}), {cores} logical cores", cpu_model(), vector_extension())
}

/// The level-1 data cache as gemm reads it (the first level-1 `Data` or
/// `Unified` cache of `/sys/devices/system/cpu/cpu0/cache`), e.g.
/// `"48K, 12-way, 64 B lines"`; `None` where that directory is missing or
/// unreadable (other systems, sandboxes).
pub fn l1d_cache() -> Option<String> {
    l1d_cache_in(std::path::Path::new("/sys/devices/system/cpu/cpu0/cache"))
}

/// [`l1d_cache`] read from the sysfs-style cache directory `dir` (its
/// `index*` subdirectories, each with `level`, `type`, `size`,
/// `ways_of_associativity` and `coherency_line_size`).
pub fn l1d_cache_in(dir: &std::path::Path) -> Option<String> {
    let mut indices: Vec<_> = std::fs::read_dir(dir).ok()?.filter_map(|e| e.ok().map(|e| e.path())).collect();
    indices.sort();
    indices.into_iter().find_map(|index| {
        let read = |name: &str| std::fs::read_to_string(index.join(name)).ok().map(|v| v.trim().to_string());
        if read("level")? != "1" || !matches!(read("type")?.as_str(), "Data" | "Unified") {
            return None;
        }
        Some(format!("{}, {}-way, {} B lines", read("size")?, read("ways_of_associativity")?, read("coherency_line_size")?))
    })
}

/// The x86 vector features the kernel choices below depend on.
#[derive(Clone, Copy)]
struct X86Features {
    avx512f: bool,
    avx2: bool,
    fma: bool,
}

/// This process's [`X86Features`]; `None` off x86-64.
fn x86_features() -> Option<X86Features> {
    #[cfg(target_arch = "x86_64")]
    {
        Some(X86Features {
            avx512f: std::arch::is_x86_feature_detected!("avx512f"),
            avx2: std::arch::is_x86_feature_detected!("avx2"),
            fma: std::arch::is_x86_feature_detected!("fma"),
        })
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        None
    }
}

/// The widest x86 vector extension this process can use (`avx512f`, `avx2`,
/// or `sse2`); the architecture's name elsewhere.
pub fn vector_extension() -> &'static str {
    match x86_features() {
        None => std::env::consts::ARCH,
        Some(f) if f.avx512f => "avx512f",
        Some(f) if f.avx2 => "avx2",
        Some(_) => "sse2",
    }
}

/// The microkernel family gemm 0.19 picks in this build on this CPU:
/// `"avx512f"`, `"fma"` or `"scalar"` on x86-64 (the same test, in the same
/// order, as gemm's own dispatch), the architecture's name elsewhere.
pub fn gemm_kernels() -> &'static str {
    match x86_features() {
        None => std::env::consts::ARCH,
        Some(f) if cfg!(feature = "avx512") && f.avx512f => "avx512f",
        Some(f) if f.fma => "fma",
        Some(_) => "scalar",
    }
}

/// The kernel family faer 0.22 picks on this CPU (whatever the build):
/// `"avx512"`, `"avx2+fma"` or `"scalar"` on x86-64, the architecture's name
/// elsewhere.
pub fn linalg_kernels() -> &'static str {
    match x86_features() {
        None => std::env::consts::ARCH,
        Some(f) if f.avx512f => "avx512",
        Some(f) if f.avx2 && f.fma => "avx2+fma",
        Some(_) => "scalar",
    }
}

/// What decides the bits of a run besides its commit, config and seed:
/// recorded in every checkpoint's metadata and in `reproduce_fig1`'s
/// `run.json`. Two runs with equal `Numerics` (and the same commit, config
/// and seed) are bit-identical, up to the L1-geometry caveat in the module
/// overview.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Numerics {
    /// CPU model name, e.g. `"AMD EPYC"`.
    pub cpu: String,
    /// gemm's microkernels ([`gemm_kernels`]).
    pub gemm_kernels: String,
    /// faer's kernels ([`linalg_kernels`]), used by SAC-RCBF's GP.
    pub linalg_kernels: String,
    /// Threads of Candle's CPU ops (`RAYON_NUM_THREADS`, else the logical
    /// core count).
    pub threads: usize,
    /// The L1 data cache gemm blocks long products by ([`l1d_cache`]);
    /// `None` in records written before it was kept, or where it cannot be read.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub l1d_cache: Option<String>,
}

impl Numerics {
    /// The numerics of this process.
    pub fn current() -> Self {
        Numerics {
            cpu: cpu_model(),
            gemm_kernels: gemm_kernels().to_string(),
            linalg_kernels: linalg_kernels().to_string(),
            threads: candle_core::utils::get_num_threads(),
            l1d_cache: l1d_cache(),
        }
    }

    /// What differs from `other` that can change the bits (the kernel
    /// families, the threads and, where both records have it, the L1d; the
    /// CPU name alone does not), as `"gemm avx512f -> fma"` parts joined by
    /// `", "`; `None` when nothing does.
    pub fn bit_relevant_difference(&self, other: &Numerics) -> Option<String> {
        let mut parts = Vec::new();
        if self.gemm_kernels != other.gemm_kernels {
            parts.push(format!("gemm {} -> {}", self.gemm_kernels, other.gemm_kernels));
        }
        if self.linalg_kernels != other.linalg_kernels {
            parts.push(format!("faer {} -> {}", self.linalg_kernels, other.linalg_kernels));
        }
        if self.threads != other.threads {
            parts.push(format!("threads {} -> {}", self.threads, other.threads));
        }
        if let (Some(a), Some(b)) = (&self.l1d_cache, &other.l1d_cache) {
            if a != b {
                parts.push(format!("L1d {a} -> {b}"));
            }
        }
        (!parts.is_empty()).then(|| parts.join(", "))
    }
}

/// One stretch of a training run made by one process: the episodes from
/// `first_episode` up to the next segment's `first_episode` (or the end)
/// were trained at `commit` with `numerics`.
///
/// A run resumed on another CPU kind, with other threads or at another
/// commit has several segments, and only a run with one segment (or with
/// segments of equal commit and [`Numerics::bit_relevant_difference`]-free
/// numerics) is bit-identical to an uninterrupted one. `nlbac train` keeps
/// them, in order, in the run directory's `segments.json`.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct TrainingSegment {
    /// The first episode (0-based) this segment trained.
    pub first_episode: u64,
    /// The commit that trained it ([`recorded_commit`]); `None` for a
    /// segment reconstructed when a run that predates `segments.json` was
    /// resumed (then `numerics` are those of the checkpoint it resumed from,
    /// and the segment may stand for several earlier processes).
    pub commit: Option<String>,
    /// The numerics it trained with; `None` only for a reconstructed segment
    /// whose checkpoint predates the numerics record.
    pub numerics: Option<Numerics>,
}

impl TrainingSegment {
    /// The segment this process starts at episode `first_episode`.
    pub fn current(first_episode: u64) -> Self {
        TrainingSegment { first_episode, commit: Some(recorded_commit()), numerics: Some(Numerics::current()) }
    }
}

/// The run directory's record of its training segments ([`TrainingSegment`],
/// a JSON array in episode order), written by `nlbac train`.
pub const SEGMENTS_FILE: &str = "segments.json";

/// The training segments recorded in the run directory `run_dir` (empty
/// when it has no [`SEGMENTS_FILE`]); a malformed file is an error naming it.
pub fn read_segments(run_dir: &std::path::Path) -> crate::error::Result<Vec<TrainingSegment>> {
    let path = run_dir.join(SEGMENTS_FILE);
    if !path.exists() {
        return Ok(Vec::new());
    }
    let text = std::fs::read_to_string(&path).map_err(|e| crate::error::NlbacError::io(&path, e))?;
    serde_json::from_str(&text).map_err(|e| crate::error::NlbacError::json(path.display().to_string(), e))
}
