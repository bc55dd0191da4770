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
//! seed, then Fig. 1's four claims judged on that task's rows
//! ([`crate::reproduction::claims_over`]). [`update_benchmark`] rewrites the block (`reproduce_fig1 --
//! --benchmark`); [`check_benchmark`] recomputes it and fails when the file
//! disagrees with the CSVs (a test runs it in CI). The conventions are
//! [`crate::reproduction`]'s.

use std::path::Path;

use crate::error::Result;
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
