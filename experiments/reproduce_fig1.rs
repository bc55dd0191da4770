//! Reproduce the paper's Fig. 1: per-episode reward and safety violations on
//! Simulated Car Following, mean +- std over seeds (or the same comparison on
//! another registered task, `--env`).
//!
//! ```text
//! cargo run --release --example reproduce_fig1                 # short: 2 seeds x 25 episodes -> experiments/results_short, paper/fig1_short.*
//! cargo run --release --example reproduce_fig1 -- --full       # 10 seeds x 200 episodes -> experiments/results, paper/fig1.*
//! cargo run --release --example reproduce_fig1 -- --reference-check   # seeds 0-2 x 60 episodes vs the authors' curves
//! cargo run --release --example reproduce_fig1 -- --plot-only  # redraw from experiments/results/ alone
//! ```
//! Other flags: `--seeds N`, `--episodes N`, `--methods nlbac,...` (default:
//! every registered method; `nlbac+SET` is NLBAC with the task's constraint
//! set `SET`, e.g. `nlbac+learned_barrier`, trained with the config
//! `{"constraints": SET}` that its worker writes into the run directory as
//! `constraint_set.json`),
//! `--report` (redraw `paper/fig1.*` from the complete 200-episode runs in
//! `experiments/results/` and rewrite the generated table and claims of
//! `paper/REPRODUCTION.md`, no training; `--plot-only` also draws runs still
//! going),
//! `--benchmark` (rewrite the generated tables of `paper/BENCHMARK.md`, the
//! three-task benchmark, from `experiments/results_unicycle` and
//! `experiments/results_pvtol`, no training),
//! `--task NAME` (or `--env NAME`: a registered task, default `car-following`; another task
//! writes to `experiments/results_<NAME>` and `paper/fig_<NAME>` unless
//! `--results`/`--figure` say otherwise; `--report` and `--reference-check`
//! are car following's),
//! `--jobs J` (parallel processes, default: the number of cores),
//! `--shard K/N` (run only every N-th job starting at the K-th, 1-based, for
//! job arrays), `--results DIR`, `--figure STEM`. A training job with an
//! explicit `--methods` list and no `--figure` does not redraw the default
//! figure (it would show the subset only); `--plot-only` draws it.
//!
//! Every (method, seed) is an independent single-threaded child process
//! (`RAYON_NUM_THREADS=1`) writing `DIR/<method>/s<seed>/`; complete runs are
//! skipped and partial ones resumed from their last checkpoint. Each run
//! directory gets a `run.json` with the command, the commit, its wall time and
//! its training segments (`segments.json`: the commit and numerics of each
//! session that trained it).

use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::Instant;

use nlbac::algo::registry::ALGOS;
use nlbac::cli::train::{run_train, TrainOptions};
use nlbac::provenance::read_segments;
use nlbac::report::{method_color, plot_learning_curves, read_csv_columns, window_means, Series};
use nlbac::{NlbacError, Result};
use plotters::style::RGBColor;
use serde_json::json;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

struct Args {
    env: String,
    seeds: Vec<u64>,
    episodes: u64,
    methods: Vec<String>,
    jobs: usize,
    shard: (usize, usize),
    plot_only: bool,
    report: bool,
    reference_check: bool,
    results: PathBuf,
    figure: PathBuf,
    /// Whether the job draws its figure: not after training an explicit
    /// `--methods` subset into the default figure, which would replace the
    /// task's figure of every method with one of the subset.
    draw_figure: bool,
}

/// The command line (see the module docs; mode-dependent defaults are
/// resolved by [`Cli::resolve`]).
#[derive(clap::Parser)]
#[command(name = "reproduce_fig1", about = "Fig. 1 (or the same comparison on another task): train, resume, plot")]
struct Cli {
    /// 10 seeds x 200 episodes into experiments/results, paper/fig1.*.
    #[arg(long)]
    full: bool,
    /// Redraw from the results alone, no training.
    #[arg(long)]
    plot_only: bool,
    /// Seeds 0-2 x 60 episodes of NLBAC against the authors' curves.
    #[arg(long)]
    reference_check: bool,
    /// Redraw paper/fig1.* from the complete runs and rewrite paper/REPRODUCTION.md's generated part.
    #[arg(long)]
    report: bool,
    /// Rewrite paper/BENCHMARK.md's generated tables from experiments/results_unicycle and
    /// experiments/results_pvtol (the three-task benchmark), no training.
    #[arg(long, conflicts_with_all = ["full", "plot_only", "reference_check", "report"])]
    benchmark: bool,
    /// A registered task (default car-following).
    #[arg(long, alias = "env")]
    task: Option<String>,
    /// Seeds 0..N (default: 2; 10 with --full/--report; 3 with --reference-check).
    #[arg(long)]
    seeds: Option<u64>,
    /// Episodes per seed (default: 25; 200 with --full/--report; 60 with --reference-check).
    #[arg(long)]
    episodes: Option<u64>,
    /// Methods, comma-separated (default: every registered one; nlbac with --reference-check).
    #[arg(long, value_delimiter = ',')]
    methods: Option<Vec<String>>,
    /// Parallel processes (default: the number of cores).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    jobs: Option<u64>,
    /// Run only every N-th job starting at the K-th (1-based), for job arrays.
    #[arg(long, value_name = "K/N", value_parser = parse_shard)]
    shard: Option<(usize, usize)>,
    /// Results directory.
    #[arg(long)]
    results: Option<PathBuf>,
    /// Figure stem (writes STEM.png, STEM.svg, STEM.json).
    #[arg(long)]
    figure: Option<PathBuf>,
}

/// `K/N` with `1 <= K <= N`.
fn parse_shard(text: &str) -> std::result::Result<(usize, usize), String> {
    let parsed = text.split_once('/').and_then(|(k, n)| Some((k.parse::<usize>().ok()?, n.parse::<usize>().ok()?)));
    match parsed {
        Some((k, n)) if 1 <= k && k <= n => Ok((k, n)),
        Some(_) => Err(format!("`{text}`: need 1 <= K <= N")),
        None => Err(format!("`{text}` is not K/N")),
    }
}

impl Cli {
    /// The run plan, with the defaults of the chosen mode.
    fn resolve(self) -> Result<Args> {
        let bad = |m: String| NlbacError::InvalidArgument(m);
        let Cli { full, plot_only, reference_check, report, task, seeds, episodes, methods, jobs, shard, results, figure, benchmark: _ } = self;
        let (default_seeds, default_episodes) = if full || report {
            (10, 200)
        } else if reference_check {
            (3, 60)
        } else {
            (2, 25)
        };
        let n_seeds = seeds.unwrap_or(default_seeds);
        let episodes = episodes.unwrap_or(default_episodes);
        let draw_figure = plot_only || report || methods.is_none() || figure.is_some();
        let methods = methods.unwrap_or_else(|| if reference_check { vec!["nlbac".to_string()] } else { ALGOS.iter().map(|a| a.to_string()).collect() });
        let jobs = jobs.map_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()), |j| j as usize);
        let shard = shard.unwrap_or((1, 1));
        let full = full || report;
        let env = task.unwrap_or_else(|| "car-following".into());
        nlbac::task::lookup(&env)?;
        let paper_task = env == "car-following";
        if !paper_task && (report || reference_check) {
            return Err(bad(format!("--report and --reference-check are Fig. 1's (car following), not `{env}`'s")));
        }
        let task_results = format!("experiments/results_{env}");
        let task_figure = format!("paper/fig_{env}");
        let default_figure = if !paper_task {
            task_figure.as_str()
        } else if reference_check {
            "paper/reference_check"
        } else if full {
            "paper/fig1"
        } else {
            "paper/fig1_short"
        };
        // The short default run keeps its own results, so that it always trains
        // (and never mixes with the full runs' 200-episode CSVs).
        let default_results = if !paper_task {
            task_results.as_str()
        } else if full || reference_check {
            "experiments/results"
        } else {
            "experiments/results_short"
        };
        Ok(Args {
            env: env.clone(),
            seeds: (0..n_seeds).collect(),
            episodes,
            methods,
            jobs: jobs.max(1),
            shard,
            plot_only: plot_only || report,
            report,
            reference_check,
            results: results.unwrap_or_else(|| default_results.into()),
            figure: figure.unwrap_or_else(|| default_figure.into()),
            draw_figure,
        })
    }
}

fn run_dir(results: &Path, method: &str, seed: u64) -> PathBuf {
    results.join(method).join(format!("s{seed}"))
}

fn completed_episodes(dir: &Path) -> usize {
    read_csv_columns(&dir.join("progress.csv")).ok().and_then(|c| c.get("episode").map(Vec::len)).unwrap_or(0)
}

/// A worker's command line, as the orchestrator spawns it
/// (`--worker --env E --method M --seed S --episodes N --out DIR`).
#[derive(clap::Parser)]
struct WorkerCli {
    /// Marks the worker mode (always first).
    #[arg(long)]
    worker: bool,
    #[arg(long)]
    env: String,
    #[arg(long)]
    method: String,
    #[arg(long)]
    seed: u64,
    #[arg(long)]
    episodes: u64,
    #[arg(long)]
    out: PathBuf,
}

/// The child process: one (method, seed) run, resumable. A method
/// `ALGO+SET` trains `ALGO` with the constraint set `SET`.
fn worker(WorkerCli { env, method, seed, episodes, out, .. }: WorkerCli) -> Result<()> {
    let started = Instant::now();
    let (algo, config) = match method.split_once('+') {
        None => (method, None),
        Some((algo, set)) => {
            let file = out.join("constraint_set.json");
            nlbac::util::write_atomic(&file, json!({ "constraints": set }).to_string().as_bytes())?;
            (algo.to_string(), Some(file))
        }
    };
    let config_flag = config.as_ref().map(|f| format!(" --config {}", f.display())).unwrap_or_default();
    let opts =
        TrainOptions { algo, env: env.clone(), seed, episodes, out: out.clone(), config, resume: true, force: false, checkpoint_every: 10, progress: false };
    run_train(&opts)?;
    let wall = read_csv_columns(&out.join("progress.csv"))?.get("wall_seconds").and_then(|v| v.last().copied()).unwrap_or(f64::NAN);
    let info = json!({
        "command": format!("nlbac train --algo {} --env {env} --seed {seed} --episodes {episodes} --out {}{config_flag} --resume", opts.algo, out.display()),
        "launched_by": "cargo run --release --example reproduce_fig1",
        "commit": nlbac::provenance::recorded_commit(),
        "episodes": episodes,
        "wall_seconds_total": wall,
        "wall_seconds_this_session": started.elapsed().as_secs_f64(),
        "threads": std::env::var("RAYON_NUM_THREADS").unwrap_or_default(),
        "machine": nlbac::provenance::machine(),
        "numerics": nlbac::provenance::Numerics::current(),
        // Which commit and numerics trained which episodes, when the run was
        // resumed across sessions (the fields above describe the last one).
        "segments": read_segments(&out)?,
    });
    let text = serde_json::to_string_pretty(&info).map_err(|e| NlbacError::json("run.json", e))?;
    nlbac::util::write_atomic(&out.join("run.json"), text.as_bytes())
}

/// A private copy of this executable for the workers, so that a rebuild
/// during a long job cannot swap the code under it, and the commit that
/// built it, as recorded in every worker's `run.json`.
struct WorkerExe {
    path: PathBuf,
    commit: String,
}

impl WorkerExe {
    fn snapshot() -> Result<Self> {
        let exe = std::env::current_exe().map_err(|e| NlbacError::io("current_exe", e))?;
        let path = std::env::temp_dir().join(format!("nlbac-reproduce-fig1-{}", std::process::id()));
        std::fs::copy(&exe, &path).map_err(|e| NlbacError::io(&path, e))?;
        Ok(Self { path, commit: nlbac::provenance::commit() })
    }
}

impl Drop for WorkerExe {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

fn spawn(exe: &WorkerExe, env: &str, method: &str, seed: u64, episodes: u64, dir: &Path) -> Result<Child> {
    Command::new(&exe.path)
        .args(["--worker", "--env", env, "--method", method, "--seed", &seed.to_string(), "--episodes", &episodes.to_string()])
        .arg("--out")
        .arg(dir)
        .env("RAYON_NUM_THREADS", "1")
        .env("NLBAC_COMMIT", &exe.commit)
        .spawn()
        .map_err(|e| NlbacError::io("spawn worker", e))
}

fn train_all(args: &Args) -> Result<()> {
    let exe = WorkerExe::snapshot()?;
    let jobs: Vec<(String, u64)> = args
        .methods
        .iter()
        .flat_map(|m| args.seeds.iter().map(move |s| (m.clone(), *s)))
        .enumerate()
        .filter(|(i, _)| i % args.shard.1 == args.shard.0 - 1)
        .map(|(_, j)| j)
        .collect();
    let started = Instant::now();
    let mut pending: Vec<(String, u64)> = Vec::new();
    for (m, s) in jobs {
        let dir = run_dir(&args.results, &m, s);
        let done = completed_episodes(&dir);
        // A finished run is recorded by its worker's `run.json`, or by a
        // `HISTORY.md` for a run made in segments by hand.
        if done as u64 >= args.episodes && (dir.join("run.json").exists() || dir.join("HISTORY.md").exists()) {
            println!("{m} seed {s}: complete ({done} episodes), skipped");
        } else {
            println!("{m} seed {s}: {} ({done} of {} episodes logged)", if done > 0 { "resuming" } else { "starting" }, args.episodes);
            pending.push((m, s));
        }
    }
    let mut running: Vec<(String, u64, Child)> = Vec::new();
    let mut failures = Vec::new();
    while !pending.is_empty() || !running.is_empty() {
        while running.len() < args.jobs && !pending.is_empty() {
            let (m, s) = pending.remove(0);
            let dir = run_dir(&args.results, &m, s);
            std::fs::create_dir_all(&dir).map_err(|e| NlbacError::io(&dir, e))?;
            running.push((m.clone(), s, spawn(&exe, &args.env, &m, s, args.episodes, &dir)?));
        }
        let (m, s, mut child) = running.remove(0);
        let status = child.wait().map_err(|e| NlbacError::io("wait worker", e))?;
        if status.success() {
            println!("{m} seed {s}: finished ({:.0} s into the job)", started.elapsed().as_secs_f64());
        } else {
            failures.push(format!("{m} seed {s}: {status}"));
        }
    }
    println!("training wall time of the whole job: {:.1} s ({} parallel processes)", started.elapsed().as_secs_f64(), args.jobs);
    if failures.is_empty() {
        Ok(())
    } else {
        Err(NlbacError::InvalidArgument(format!("runs failed: {}", failures.join("; "))))
    }
}

fn load_series(args: &Args, method: &str) -> Result<Series> {
    let (mut reward, mut violations, mut goal) = (Vec::new(), Vec::new(), Vec::new());
    for &s in &args.seeds {
        let path = run_dir(&args.results, method, s).join("progress.csv");
        if !path.exists() {
            continue;
        }
        let cols = read_csv_columns(&path)?;
        let take = |name: &str| -> Vec<f64> { cols.get(name).map(|v| v.iter().take(args.episodes as usize).copied().collect()).unwrap_or_default() };
        let seed_reward = take("reward");
        // The report's figure shows the seeds its table counts: complete ones
        // (a run still going has CSV rows that no commit holds yet).
        if args.report && (seed_reward.len() as u64) < args.episodes {
            continue;
        }
        reward.push(seed_reward);
        violations.push(take("violations"));
        goal.push(take("reached").iter().map(|&r| f64::from(u8::from(r > 0.0))).collect());
    }
    // Seeds may stop at different episodes (runs still going); say so.
    let full = reward.iter().filter(|r| r.len() as u64 >= args.episodes).count();
    let label = if full == reward.len() {
        format!("{} ({} seeds)", method.to_uppercase(), reward.len())
    } else {
        let last = reward.iter().map(Vec::len).max().unwrap_or(0);
        let at_last = reward.iter().filter(|r| r.len() == last).count();
        format!("{} ({} seeds; {} up to episode {})", method.to_uppercase(), reward.len(), at_last, last.saturating_sub(1))
    };
    Ok(Series { label, color: method_color(method), reward, violations, goal })
}

fn reference_series(dir: &Path) -> Result<Series> {
    let (mut reward, mut violations) = (Vec::new(), Vec::new());
    for s in 0..3 {
        let cols = read_csv_columns(&dir.join(format!("seed{s}.csv")))?;
        reward.push(cols.get("reward").cloned().unwrap_or_default());
        violations.push(cols.get("violations").cloned().unwrap_or_default());
    }
    Ok(Series { label: "authors' PyTorch code (3 seeds)".into(), color: RGBColor(90, 90, 90), reward, violations, goal: Vec::new() })
}

/// Window-mean table of ours vs the reference, per seed and window of 10.
fn reference_table(ours: &Series, theirs: &Series) -> String {
    let mut md = String::from("| seed | source | 0-9 | 10-19 | 20-29 | 30-39 | 40-49 | 50-59 |\n|---|---|---|---|---|---|---|---|\n");
    for s in 0..3 {
        for (name, src) in [("ours", ours), ("reference", theirs)] {
            let (Some(r), Some(v)) = (src.reward.get(s), src.violations.get(s)) else { continue };
            let cells: Vec<String> = window_means(r, 10).iter().zip(window_means(v, 10)).map(|(a, b)| format!("{a:.1} / {b:.1}")).collect();
            md.push_str(&format!("| {s} | {name} | {} |\n", cells.join(" | ")));
        }
    }
    md
}

/// `--benchmark`: the generated tables of `paper/BENCHMARK.md`.
fn benchmark() -> Result<()> {
    let report = Path::new("paper/BENCHMARK.md");
    nlbac::benchmark::update_benchmark(report, Path::new("experiments"))?;
    println!("benchmark: {} (generated block rewritten from experiments/results_<task>)", report.display());
    Ok(())
}

fn main() -> std::process::ExitCode {
    nlbac::allocator::keep_freed_memory();
    let argv: Vec<String> = std::env::args().collect();
    if argv.get(1).is_some_and(|a| a == "--worker") {
        return match nlbac::cli::parse_args(&argv) {
            Ok(w) => nlbac::cli::finish(worker(w)),
            Err(code) => code,
        };
    }
    match nlbac::cli::parse_args::<Cli, _, _>(&argv) {
        Ok(cli) if cli.benchmark => nlbac::cli::finish(benchmark()),
        Ok(cli) => nlbac::cli::finish(cli.resolve().and_then(|args| orchestrate(&args, &argv[1..]))),
        Err(code) => code,
    }
}

/// Train what is missing (unless `--plot-only`), then draw the figure (and
/// the report or the reference table); `argv` is the command line, recorded
/// with the figure.
fn orchestrate(args: &Args, argv: &[String]) -> Result<()> {
    // The commit of the code that draws the figure (changes to results,
    // figures and reports do not count as changed code: `provenance::commit`).
    let code_commit = nlbac::provenance::commit();
    if !args.plot_only {
        train_all(args)?;
    }
    if !args.draw_figure {
        println!("figure not redrawn: --methods trained a subset; draw every method with `--plot-only` (or name a --figure) once the runs are in");
        return Ok(());
    }
    let mut series: Vec<Series> =
        args.methods.iter().map(|m| load_series(args, m)).collect::<Result<Vec<_>>>()?.into_iter().filter(|s| !s.reward.is_empty()).collect();
    if series.is_empty() {
        return Err(NlbacError::InvalidArgument(format!("no progress.csv under {}", args.results.display())));
    }
    let command = format!("cargo run --release --example reproduce_fig1 -- {}", argv.join(" "));
    let title;
    let mut extra = serde_json::Value::Null;
    if args.reference_check {
        let reference = reference_series(Path::new("experiments/authors_code/curves/car_following"))?;
        let table = reference_table(&series[0], &reference);
        println!("{table}");
        let md_path = args.figure.with_extension("md");
        let md =
            format!("# NLBAC vs the authors' code, windows of 10 episodes (reward / violations)\n\nMade by `{command}` at commit {code_commit}.\n\n{table}");
        nlbac::util::write_atomic(&md_path, md.as_bytes())?;
        extra = json!({ "table": md_path.display().to_string() });
        series.push(reference);
        title = "NLBAC (ours, Rust) vs the authors' PyTorch code, Simulated Car Following".to_string();
    } else {
        let task = if args.env == "car-following" { "Simulated Car Following".to_string() } else { args.env.clone() };
        title = format!("{task}: mean +- 1 std over seeds (seeds per method in the legend)");
    }
    // Unicycle's and PVTOL's episodes end at their goal, so `reached` is a
    // per-episode goal flag there; car following's counts steps in its goal
    // band and gets no goal-rate panel (Fig. 1 has two).
    let goal_rate = args.env != "car-following";
    plot_learning_curves(&args.figure, &title, &series, args.episodes as usize, goal_rate)?;
    // The machine that drew it; the runs' own machines are in their `run.json`.
    let meta = json!({ "command": command, "commit": code_commit, "machine": nlbac::provenance::machine(), "seeds": args.seeds, "episodes": args.episodes,
                       "methods": args.methods, "results": args.results.display().to_string(), "extra": extra });
    let text = serde_json::to_string_pretty(&meta).map_err(|e| NlbacError::json("figure meta", e))?;
    nlbac::util::write_atomic(&args.figure.with_extension("json"), text.as_bytes())?;
    println!("figure: {}.png / .svg", args.figure.display());
    if args.report {
        let report = Path::new("paper/REPRODUCTION.md");
        nlbac::reproduction::update_report(report, &args.results)?;
        println!("report: {} (generated block rewritten from {})", report.display(), args.results.display());
    }
    Ok(())
}
