//! Where a result came from: the commit and the machine, as every committed
//! result (CSV, figure, checkpoint) records them.
//!
//! Runs on CPUs with different vector units are not bit-identical (the
//! kernels take AVX-512 or AVX2 paths), so the machine line names the widest
//! one this process can use next to the CPU model.

use std::process::Command;

/// `git rev-parse --short HEAD` of the working directory, with `-dirty` when
/// tracked files have changes; `"unknown"` outside a git checkout.
pub fn commit() -> String {
    let out = |args: &[&str]| Command::new("git").args(args).output().ok().filter(|o| o.status.success());
    let head = out(&["rev-parse", "--short", "HEAD"]).map_or("unknown".into(), |o| String::from_utf8_lossy(&o.stdout).trim().to_string());
    let dirty = out(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|o| !o.stdout.is_empty());
    if dirty {
        format!("{head}-dirty")
    } else {
        head
    }
}

/// The CPU model (from `/proc/cpuinfo` on Linux, else the architecture), its
/// widest usable vector extension and the logical core count, e.g.
/// `"AMD EPYC 9B14 (avx2), 2 logical cores"`.
pub fn machine() -> String {
    let model = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("model name")).and_then(|l| l.split_once(':')).map(|(_, v)| v.trim().to_string()))
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    format!("{model} ({}), {cores} logical cores", vector_extension())
}

/// The widest x86 vector extension this process can use (`avx512f`, `avx2`,
/// or `sse2`); the architecture's name elsewhere.
pub fn vector_extension() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return "avx512f";
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            return "avx2";
        }
        "sse2"
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        std::env::consts::ARCH
    }
}
