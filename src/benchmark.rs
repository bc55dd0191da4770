//! The three-task benchmark's tables (issue 17): every method of Fig. 1 on
//! Unicycle and PVTOL, recomputed from
//! `experiments/results_<task>/<method>/s<seed>/progress.csv` alone.
//!
//! `paper/BENCHMARK.md` carries a generated block between [`BEGIN`] and
//! [`END`]: per task ([`TASKS`], with NLBAC's episode counts) one row per
//! method ([`crate::reproduction::METHODS`]), with the seeds that reached
//! the task's episode count (of [`SEEDS`] planned), and the mean ± std over
//! them of the per-episode reward, violations and goal rate over the last
//! [`crate::reproduction::LAST`] episodes and over all, and the wall time per
//! seed, the CPU kinds the seeds were trained on ([`cpu_kinds`]: wall times
//! compare only within one), then Fig. 1's four claims judged on that task's rows
//! ([`crate::reproduction::claims_over`]). [`update_benchmark`] rewrites the block (`reproduce_fig1 --
//! --benchmark`); [`check_benchmark`] recomputes it and fails when the file
//! disagrees with the CSVs (a test runs it in CI). The conventions are
//! [`crate::reproduction`]'s.

use std::collections::BTreeMap;
use std::path::Path;

use crate::error::Result;
use crate::provenance::{read_segments, SEGMENTS_FILE};
use crate::reproduction::{check_block, claims_over, claims_table, summarize_runs, update_block, Stat, Windows, EARLY, LAST, METHODS};

/// The benchmark's tasks and their episodes per run (the authors' README
/// counts, NLBAC's on each task).
pub const TASKS: [(&str, usize); 2] = [("unicycle", 200), ("pvtol", 400)];
/// Seeds planned per method and task.
pub const SEEDS: usize = 5;
/// First line of the generated block.
pub const BEGIN: &str = "<!-- generated:begin: cargo run --release --example reproduce_fig1 -- --benchmark; checked by tests/benchmark.rs -->";
/// Last line of the generated block.
pub const END: &str = "<!-- generated:end -->";

/// The results directory of `task` under `root` (`experiments`): `results_<task>`.
pub fn results_dir(root: &Path, task: &str) -> std::path::PathBuf {
    root.join(format!("results_{task}"))
}

/// The CPU kind of a kernel record: faer's kernels follow the CPU whatever
/// the build (`"avx512"` on an AVX-512 CPU, `"avx2+fma"` on an AVX2 one).
fn cpu_kind_of_linalg(linalg_kernels: &str) -> &'static str {
    match linalg_kernels {
        "avx512" => "AVX-512",
        "avx2+fma" => "AVX2",
        _ => "other",
    }
}

/// The CPU kinds that trained the run in `run_dir`, in training order and
/// joined by `", then "` (e.g. `"AVX2, then AVX-512"` for a run resumed on
/// another machine). Read from `segments.json` when the run has one, else
/// from `run.json`'s numerics (or, in the oldest files, its `machine`
/// string, whose parenthesis names the vector extension); `"unrecorded"`
/// without either.
pub fn cpu_kinds(run_dir: &Path) -> Result<String> {
    if run_dir.join(SEGMENTS_FILE).exists() {
        let mut kinds: Vec<&str> = Vec::new();
        for segment in read_segments(run_dir)? {
            let kind = segment.numerics.as_ref().map_or("unrecorded", |n| cpu_kind_of_linalg(&n.linalg_kernels));
            if kinds.last() != Some(&kind) {
                kinds.push(kind);
            }
        }
        return Ok(kinds.join(", then "));
    }
    let path = run_dir.join("run.json");
    if !path.exists() {
        return Ok("unrecorded".into());
    }
    let info = crate::env::replay::read_json(&path)?;
    if let Some(linalg) = info["numerics"]["linalg_kernels"].as_str() {
        return Ok(cpu_kind_of_linalg(linalg).into());
    }
    Ok(match info["machine"].as_str() {
        Some(m) if m.contains("(avx512") => "AVX-512".into(),
        Some(m) if m.contains("(avx2)") => "AVX2".into(),
        _ => "unrecorded".into(),
    })
}

/// `"AVX2: cpo 0-4, lac 0, 1; AVX2, then AVX-512: nlbac 3"`: the
/// [`cpu_kinds`] of every seed in `rows`, grouped by kind.
fn cpu_kinds_line(results: &Path, rows: &[crate::reproduction::MethodSummary]) -> Result<String> {
    let mut by_kind: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for r in rows {
        let mut per_kind: BTreeMap<String, Vec<String>> = BTreeMap::new();
        for seed in &r.seeds {
            let kind = cpu_kinds(&results.join(&r.method).join(format!("s{seed}")))?;
            per_kind.entry(kind).or_default().push(seed.to_string());
        }
        for (kind, seeds) in per_kind {
            by_kind.entry(kind).or_default().push(format!("{} {}", r.method, seeds.join(", ")));
        }
    }
    Ok(by_kind.iter().map(|(kind, runs)| format!("{kind}: {}", runs.join("; "))).collect::<Vec<_>>().join(". "))
}

/// The generated block for the runs under `root` (`experiments`), [`BEGIN`]
/// and [`END`] included.
pub fn render(root: &Path) -> Result<String> {
    let mut s = String::new();
    s.push_str(BEGIN);
    s.push('\n');
    for (task, episodes) in TASKS {
        let results = results_dir(root, task);
        let windows = Windows { episodes, last: LAST, early: EARLY };
        s.push_str(&format!(
            "\n### {task} ({episodes} episodes per seed)\n\n| method | seeds done (of {SEEDS}) | reward, last {LAST} | violations, last {LAST} | goal rate, last {LAST} | reward, all | violations, all | goal rate, all | wall time per seed (min) |\n|---|---|---|---|---|---|---|---|---|\n"
        ));
        let mut total = 0.0;
        let mut rows = Vec::new();
        for m in METHODS {
            match summarize_runs(&results, m, &windows)? {
                Some(r) => {
                    let seeds = r.seeds.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(", ");
                    let wall = Stat { mean: r.wall_seconds.mean / 60.0, std: r.wall_seconds.std / 60.0 };
                    total += r.wall_seconds.mean * r.seeds.len() as f64;
                    s.push_str(&format!(
                        "| {m} | {} ({seeds}) | {} | {} | {} | {} | {} | {} | {} |\n",
                        r.seeds.len(),
                        r.reward_last.show(1),
                        r.violations_last.show(2),
                        r.goal_rate_last.show(2),
                        r.reward_all.show(1),
                        r.violations_all.show(2),
                        r.goal_rate_all.show(2),
                        wall.show(1)
                    ));
                    rows.push(r);
                }
                None => s.push_str(&format!("| {m} | 0 | - | - | - | - | - | - | - |\n")),
            }
        }
        s.push_str(&format!("\nTraining wall time of the {task} runs in the table: {:.1} h.\n", total / 3600.0));
        s.push_str(&format!(
            "\nCPU kinds the seeds were trained on (a run resumed on another kind lists both; wall times compare only within one kind): {}.\n",
            cpu_kinds_line(&results, &rows)?
        ));
        s.push_str(&format!(
            "\nFig. 1's four claims on car following, judged on the {task} seeds above (a verdict counts the seeds done so far; \"incomplete\" means a method it needs has none):\n\n"
        ));
        s.push_str(&claims_table(&claims_over(&rows, &windows)));
    }
    s.push('\n');
    s.push_str(END);
    Ok(s)
}

/// Rewrite the generated block of `report` from the runs under `root` (atomically).
pub fn update_benchmark(report: &Path, root: &Path) -> Result<()> {
    update_block(report, &render(root)?)
}

/// Fail unless the generated block of `report` equals a fresh [`render`] of the runs under `root`.
pub fn check_benchmark(report: &Path, root: &Path) -> Result<()> {
    check_block(report, root, &render(root)?, "cargo run --release --example reproduce_fig1 -- --benchmark")
}
