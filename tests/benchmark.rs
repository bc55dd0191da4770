//! `paper/BENCHMARK.md` agrees with `experiments/results_<task>/`: its
//! generated tables are recomputed from the committed CSVs
//! (`nlbac::benchmark`), Fig. 1's claims are judged per task on its own
//! windows, and a changed number or CSV is caught.

mod common;
use common::TempDir;
use std::path::Path;

use nlbac::benchmark::{check_benchmark, render, update_benchmark, BEGIN, END};

#[test]
fn the_committed_benchmark_matches_the_committed_csvs() {
    check_benchmark(Path::new("paper/BENCHMARK.md"), Path::new("experiments")).unwrap();
}

#[test]
fn the_tables_count_complete_seeds_and_a_tampered_file_is_caught() {
    let dir = TempDir::new("bench");
    let root = dir.path().join("experiments");
    // Unicycle: two complete seeds of 200 episodes (the second reaches the
    // goal in every episode) and one short seed.
    for (seed, episodes, reached) in [(0u64, 200, 0), (1, 200, 1), (2, 150, 1)] {
        let run = root.join("results_unicycle/ppo-lag").join(format!("s{seed}"));
        std::fs::create_dir_all(&run).unwrap();
        let mut csv = String::from("episode,reward,violations,reached,wall_seconds\n");
        for e in 0..episodes {
            csv.push_str(&format!("{e},{},{},{reached},{}\n", 10.0 + seed as f64, seed, 3.0 * (e + 1) as f64));
        }
        std::fs::write(run.join("progress.csv"), csv).unwrap();
    }
    let block = render(&root).unwrap();
    assert!(block.starts_with(BEGIN) && block.ends_with(END));
    assert!(block.contains("### unicycle (200 episodes per seed)") && block.contains("### pvtol (400 episodes per seed)"), "{block}");
    // Mean over seeds 0 and 1: reward 10.5, violations 0.5, goal rate 0.5; wall 600 s = 10 min.
    assert!(block.contains("| ppo-lag | 2 (0, 1) | 10.5 ± 0.7 | 0.50 ± 0.71 | 0.50 ± 0.71 | 10.5 ± 0.7 | 0.50 ± 0.71 | 0.50 ± 0.71 | 10.0 ± 0.0 |"), "{block}");
    assert!(block.contains("| nlbac | 0 | - |"), "{block}");
    // Fig. 1's claims, judged per task; on PVTOL an NLBAC seed of 400 episodes
    // with 2 violations in each of its last 50 fails (b), named by its own window.
    let pvtol = root.join("results_pvtol/nlbac/s0");
    std::fs::create_dir_all(&pvtol).unwrap();
    let mut csv = String::from("episode,reward,violations,reached,wall_seconds\n");
    for e in 0..400 {
        csv.push_str(&format!("{e},1.0,{},1,{}\n", if e >= 350 { 2 } else { 0 }, e + 1));
    }
    std::fs::write(pvtol.join("progress.csv"), csv).unwrap();
    let block = render(&root).unwrap();
    assert_eq!(block.matches("| claim | verdict | numbers |").count(), 2, "{block}");
    assert!(block.contains("| does not hold | NLBAC 2.00 per episode over episodes 350-399 |"), "{block}");
    assert!(
        block.contains("| (c) SAC-RCBF's violations stay at 0 (every episode of every seed) | not evaluated (incomplete) | no complete SAC-RCBF seed |"),
        "{block}"
    );
    std::fs::remove_dir_all(&pvtol).unwrap();
    let report = dir.file("BENCHMARK.md", format!("# Benchmark\n\nprose\n\n{BEGIN}\n{END}\n\nmore\n"));
    update_benchmark(&report, &root).unwrap();
    check_benchmark(&report, &root).unwrap();
    let text = std::fs::read_to_string(&report).unwrap();
    assert!(text.starts_with("# Benchmark\n\nprose\n\n") && text.ends_with("\n\nmore\n"), "the prose around the block changed");
    std::fs::write(&report, text.replace("10.5 ± 0.7", "12.5 ± 0.7")).unwrap();
    let err = check_benchmark(&report, &root).unwrap_err().to_string();
    assert!(err.contains("12.5") && err.contains("--benchmark"), "{err}");
    update_benchmark(&report, &root).unwrap();
    let csv = root.join("results_unicycle/ppo-lag/s1/progress.csv");
    std::fs::write(&csv, std::fs::read_to_string(&csv).unwrap().replacen(",1,1,", ",1,0,", 1)).unwrap();
    assert!(check_benchmark(&report, &root).is_err(), "a changed CSV went unnoticed");
}

/// The CPU kinds of a run come from its `segments.json` (in training order),
/// else from `run.json`'s numerics or, in the oldest files, its `machine`;
/// the table names them per seed, and a corrupt record is an error.
#[test]
fn cpu_kinds_follow_the_segments_then_run_json() {
    use nlbac::benchmark::cpu_kinds;
    let dir = TempDir::new("bench_cpu");
    let run = |name: &str| {
        let d = dir.path().join(name);
        std::fs::create_dir_all(&d).unwrap();
        d
    };
    let numerics = |linalg: &str| format!(r#"{{"cpu":"AMD EPYC","gemm_kernels":"fma","linalg_kernels":"{linalg}","threads":1}}"#);
    let resumed = run("resumed");
    let segments = format!(
        r#"[{{"first_episode":0,"commit":null,"numerics":{}}},{{"first_episode":30,"commit":"a","numerics":{}}},{{"first_episode":60,"commit":"b","numerics":{}}}]"#,
        numerics("avx2+fma"),
        numerics("avx512"),
        numerics("avx512")
    );
    std::fs::write(resumed.join("segments.json"), segments).unwrap();
    // segments.json wins over run.json, which describes only the last process.
    std::fs::write(resumed.join("run.json"), format!(r#"{{"numerics":{}}}"#, numerics("avx512"))).unwrap();
    assert_eq!(cpu_kinds(&resumed).unwrap(), "AVX2, then AVX-512");
    let plain = run("plain");
    std::fs::write(plain.join("run.json"), format!(r#"{{"numerics":{}}}"#, numerics("avx2+fma"))).unwrap();
    assert_eq!(cpu_kinds(&plain).unwrap(), "AVX2");
    let old = run("old");
    std::fs::write(old.join("run.json"), r#"{"machine":"AMD EPYC (avx512f), 2 logical cores"}"#).unwrap();
    assert_eq!(cpu_kinds(&old).unwrap(), "AVX-512");
    assert_eq!(cpu_kinds(&run("none")).unwrap(), "unrecorded");
    std::fs::write(run("corrupt").join("segments.json"), "[").unwrap();
    let err = cpu_kinds(&dir.path().join("corrupt")).unwrap_err().to_string();
    assert!(err.contains("segments.json") && !err.contains('\n'), "{err}");

    // In the table: one line per task, seeds grouped by kind.
    let root = dir.path().join("experiments");
    for (seed, linalg) in [(0u64, "avx2+fma"), (1, "avx512")] {
        let d = root.join("results_unicycle/lac").join(format!("s{seed}"));
        std::fs::create_dir_all(&d).unwrap();
        let mut csv = String::from("episode,reward,violations,reached,wall_seconds\n");
        for e in 0..200 {
            csv.push_str(&format!("{e},1.0,0,0,{}\n", e + 1));
        }
        std::fs::write(d.join("progress.csv"), csv).unwrap();
        std::fs::write(d.join("run.json"), format!(r#"{{"numerics":{}}}"#, numerics(linalg))).unwrap();
    }
    let block = render(&root).unwrap();
    assert!(block.contains("wall times compare only within one kind): AVX-512: lac 1. AVX2: lac 0.\n"), "{block}");
}
