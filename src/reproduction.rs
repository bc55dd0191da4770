//! The Fig. 1 table and the paper's claims, recomputed from
//! `experiments/results/<method>/s<seed>/progress.csv` alone.
//!
//! `paper/REPRODUCTION.md` carries a generated block between [`BEGIN`] and
//! [`END`]: one row per method (mean +- std over the seeds that reached
//! [`EPISODES`] episodes, of the per-episode reward and violations over the
//! last [`LAST`] episodes and over all of them, and the wall time per seed)
//! and a verdict on each claim. [`update_report`] rewrites the block
//! (`reproduce_fig1 -- --report`); [`check_report`] recomputes it and fails
//! when the file disagrees with the CSVs (a test runs it in CI).
//!
//! Conventions: a seed counts only with at least [`EPISODES`] rows (its
//! first [`EPISODES`] are used); std is the sample standard deviation over
//! seeds ("-" with one seed); the wall time is the last row's cumulative
//! `wall_seconds` (summed over resumed segments, measured on a shared
//! machine, so an upper bound).

use std::path::Path;

use crate::error::{NlbacError, Result};
use crate::report::read_csv_columns;

/// The seven methods of Fig. 1, NLBAC first.
pub const METHODS: [&str; 7] = ["nlbac", "sac-rcbf", "mbppo-lag", "lac", "cpo", "ppo-lag", "trpo-lag"];
/// Episodes per run.
pub const EPISODES: usize = 200;
/// The "late training" window: the last this many episodes.
pub const LAST: usize = 50;
/// Episodes counted as "early" in claim (d).
pub const EARLY: usize = 50;
/// First line of the generated block.
pub const BEGIN: &str = "<!-- generated:begin: cargo run --release --example reproduce_fig1 -- --report; checked by tests/reproduction.rs -->";
/// Last line of the generated block.
pub const END: &str = "<!-- generated:end -->";

/// Mean and sample std over seeds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Stat {
    /// Mean over seeds.
    pub mean: f64,
    /// Sample standard deviation over seeds (NaN with one seed).
    pub std: f64,
}

impl Stat {
    pub(crate) fn of(values: &[f64]) -> Self {
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let std = if values.len() > 1 { (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt() } else { f64::NAN };
        Self { mean, std }
    }

    pub(crate) fn show(&self, decimals: usize) -> String {
        if self.std.is_nan() {
            format!("{:.*} ± -", decimals, self.mean)
        } else {
            format!("{:.*} ± {:.*}", decimals, self.mean, decimals, self.std)
        }
    }
}

/// One method's row.
#[derive(Clone, Debug, PartialEq)]
pub struct MethodSummary {
    /// Method name.
    pub method: String,
    /// Seeds with at least [`EPISODES`] episodes.
    pub seeds: Vec<u64>,
    /// Per-episode reward over the last [`LAST`] episodes.
    pub reward_last: Stat,
    /// Per-episode violations over the last [`LAST`] episodes.
    pub violations_last: Stat,
    /// Per-episode reward over all [`EPISODES`].
    pub reward_all: Stat,
    /// Per-episode violations over all [`EPISODES`].
    pub violations_all: Stat,
    /// Share of episodes that reached the goal (`reached > 0`) over the
    /// last [`LAST`] episodes (NaN without a `reached` column).
    pub goal_rate_last: Stat,
    /// The same over all [`EPISODES`].
    pub goal_rate_all: Stat,
    /// Per-episode violations after the first [`EARLY`] episodes.
    pub violations_after_early: Stat,
    /// The most violations in any one episode of any seed.
    pub max_episode_violations: f64,
    /// Wall seconds per seed.
    pub wall_seconds: Stat,
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

/// The summary of `method` from `results/<method>/s*/progress.csv`; `None`
/// when no seed has [`EPISODES`] episodes.
pub fn summarize(results: &Path, method: &str) -> Result<Option<MethodSummary>> {
    summarize_runs(results, method, &Windows { episodes: EPISODES, last: LAST, early: EARLY })
}

/// The episode counts a summary uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Windows {
    /// Episodes per run: a seed counts only with at least this many rows, and its first this many are used.
    pub episodes: usize,
    /// The late window: the last this many episodes.
    pub last: usize,
    /// Episodes counted as early (`violations_after_early` starts after them).
    pub early: usize,
}

/// [`summarize`] with other episode counts (the three-task benchmark's
/// 200- and 400-episode runs); the fields named after [`EPISODES`],
/// [`LAST`] and [`EARLY`] use `windows` instead.
pub fn summarize_runs(results: &Path, method: &str, windows: &Windows) -> Result<Option<MethodSummary>> {
    let &Windows { episodes: n, last, early } = windows;
    if last > n || early > n || n == 0 {
        return Err(NlbacError::InvalidArgument(format!("summary windows {windows:?}: last and early must not exceed the episodes")));
    }
    let dir = results.join(method);
    let mut seeds = Vec::new();
    if let Ok(entries) = std::fs::read_dir(&dir) {
        for e in entries {
            let e = e.map_err(|err| NlbacError::io(&dir, err))?;
            let name = e.file_name().to_string_lossy().to_string();
            if let Some(s) = name.strip_prefix('s').and_then(|s| s.parse::<u64>().ok()) {
                if e.path().join("progress.csv").exists() {
                    seeds.push(s);
                }
            }
        }
    }
    seeds.sort_unstable();
    let (mut used, mut rl, mut vl, mut ra, mut va, mut ve, mut wall) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut gl, mut ga) = (Vec::new(), Vec::new());
    let mut max_v: f64 = 0.0;
    for s in seeds {
        let path = dir.join(format!("s{s}")).join("progress.csv");
        let cols = read_csv_columns(&path)?;
        let get = |c: &str| cols.get(c).ok_or_else(|| NlbacError::InvalidArgument(format!("{} has no column `{c}`", path.display())));
        let (reward, violations, wall_s) = (get("reward")?, get("violations")?, get("wall_seconds")?);
        if reward.len() < n {
            continue;
        }
        let (reward, violations) = (&reward[..n], &violations[..n]);
        let goals: Vec<f64> =
            cols.get("reached").map_or_else(|| vec![f64::NAN; n], |r| r[..n.min(r.len())].iter().map(|&v| f64::from(u8::from(v > 0.0))).collect());
        used.push(s);
        rl.push(mean(&reward[n - last..]));
        vl.push(mean(&violations[n - last..]));
        ra.push(mean(reward));
        va.push(mean(violations));
        ve.push(mean(&violations[early..]));
        gl.push(mean(&goals[goals.len().saturating_sub(last)..]));
        ga.push(mean(&goals));
        wall.push(wall_s[n - 1]);
        max_v = violations.iter().copied().fold(max_v, f64::max);
    }
    if used.is_empty() {
        return Ok(None);
    }
    Ok(Some(MethodSummary {
        method: method.to_string(),
        seeds: used,
        reward_last: Stat::of(&rl),
        violations_last: Stat::of(&vl),
        reward_all: Stat::of(&ra),
        violations_all: Stat::of(&va),
        goal_rate_last: Stat::of(&gl),
        goal_rate_all: Stat::of(&ga),
        violations_after_early: Stat::of(&ve),
        max_episode_violations: max_v,
        wall_seconds: Stat::of(&wall),
    }))
}

/// A claim's verdict.
#[derive(Clone, Debug, PartialEq)]
pub enum Verdict {
    /// The numbers support it.
    Holds,
    /// The numbers contradict it.
    DoesNotHold,
    /// A method it needs has no complete seed.
    NotEvaluated,
}

/// One claim with its verdict and the numbers behind it.
#[derive(Clone, Debug, PartialEq)]
pub struct Claim {
    /// `a`..`d`.
    pub id: char,
    /// The claim, as tested.
    pub text: &'static str,
    /// The verdict.
    pub verdict: Verdict,
    /// The numbers it rests on.
    pub evidence: String,
}

/// The four claims of Fig. 1, judged on `rows` (missing methods absent).
pub fn claims(rows: &[MethodSummary]) -> Vec<Claim> {
    claims_over(rows, &Windows { episodes: EPISODES, last: LAST, early: EARLY })
}

/// [`claims`] on runs summarised with `windows` (the benchmark's tasks):
/// the evidence names `windows`' episodes. The claims' texts say "last 50"
/// and "episode 50 on", so `windows.last` and `windows.early` must be
/// [`LAST`] and [`EARLY`].
pub fn claims_over(rows: &[MethodSummary], windows: &Windows) -> Vec<Claim> {
    debug_assert!(windows.last == LAST && windows.early == EARLY, "the claims' texts name LAST and EARLY");
    let late = (windows.episodes - windows.last, windows.episodes - 1);
    let find = |m: &str| rows.iter().find(|r| r.method == m);
    let nlbac = find("nlbac");
    let others: Vec<&MethodSummary> = rows.iter().filter(|r| r.method != "nlbac").collect();
    let all_present = rows.len() == METHODS.len();
    let judge = |ok: bool, complete: bool| match (ok, complete) {
        (false, _) => Verdict::DoesNotHold,
        (true, true) => Verdict::Holds,
        (true, false) => Verdict::NotEvaluated,
    };
    let mut out = Vec::new();
    // (a)
    out.push(match nlbac {
        None => Claim {
            id: 'a',
            text: "NLBAC has the highest reward of all seven methods (last 50 episodes, mean over seeds)",
            verdict: Verdict::NotEvaluated,
            evidence: "no complete NLBAC seed".into(),
        },
        Some(n) => {
            let best = others.iter().max_by(|a, b| a.reward_last.mean.total_cmp(&b.reward_last.mean));
            let ok = best.is_none_or(|b| n.reward_last.mean > b.reward_last.mean);
            let evidence = match best {
                Some(b) => format!(
                    "NLBAC {:.1}; best other: {} {:.1}{}",
                    n.reward_last.mean,
                    b.method,
                    b.reward_last.mean,
                    if all_present { "" } else { " (not every method has a complete seed)" }
                ),
                None => "no other method has a complete seed".into(),
            };
            Claim {
                id: 'a',
                text: "NLBAC has the highest reward of all seven methods (last 50 episodes, mean over seeds)",
                verdict: judge(ok, all_present),
                evidence,
            }
        }
    });
    // (b)
    out.push(match nlbac {
        None => Claim {
            id: 'b',
            text: "NLBAC's violations fall to almost 0 late in training: mean <= 1 per episode over the last 50",
            verdict: Verdict::NotEvaluated,
            evidence: "no complete NLBAC seed".into(),
        },
        Some(n) => Claim {
            id: 'b',
            text: "NLBAC's violations fall to almost 0 late in training: mean <= 1 per episode over the last 50",
            verdict: if n.violations_last.mean <= 1.0 { Verdict::Holds } else { Verdict::DoesNotHold },
            evidence: format!("NLBAC {:.2} per episode over episodes {}-{}", n.violations_last.mean, late.0, late.1),
        },
    });
    // (c)
    out.push(match find("sac-rcbf") {
        None => Claim {
            id: 'c',
            text: "SAC-RCBF's violations stay at 0 (every episode of every seed)",
            verdict: Verdict::NotEvaluated,
            evidence: "no complete SAC-RCBF seed".into(),
        },
        Some(r) => Claim {
            id: 'c',
            text: "SAC-RCBF's violations stay at 0 (every episode of every seed)",
            verdict: if r.max_episode_violations == 0.0 { Verdict::Holds } else { Verdict::DoesNotHold },
            evidence: format!("most violations in one episode: {}; mean over all episodes {:.2}", r.max_episode_violations, r.violations_all.mean),
        },
    });
    // (d)
    let text_d = "After the early episodes (episode 50 on), NLBAC has fewer violations than every baseline except SAC-RCBF";
    out.push(match nlbac {
        None => Claim { id: 'd', text: text_d, verdict: Verdict::NotEvaluated, evidence: "no complete NLBAC seed".into() },
        Some(n) => {
            let rivals: Vec<&&MethodSummary> = others.iter().filter(|r| r.method != "sac-rcbf").collect();
            let beaten: Vec<String> = rivals
                .iter()
                .filter(|r| r.violations_after_early.mean <= n.violations_after_early.mean)
                .map(|r| format!("{} {:.2}", r.method, r.violations_after_early.mean))
                .collect();
            let complete = METHODS.iter().filter(|m| **m != "sac-rcbf").all(|m| find(m).is_some());
            let evidence = if beaten.is_empty() {
                format!("NLBAC {:.2} per episode; every other method present has more", n.violations_after_early.mean)
            } else {
                format!("NLBAC {:.2} per episode; not more: {}", n.violations_after_early.mean, beaten.join(", "))
            };
            Claim { id: 'd', text: text_d, verdict: judge(beaten.is_empty(), complete), evidence }
        }
    });
    out
}

/// The generated block (table and claims), [`BEGIN`] and [`END`] included.
pub fn render(results: &Path) -> Result<String> {
    let mut rows = Vec::new();
    for m in METHODS {
        if let Some(r) = summarize(results, m)? {
            rows.push(r);
        }
    }
    let mut s = String::new();
    s.push_str(BEGIN);
    s.push_str("\n\n| method | seeds (200 episodes) | reward, last 50 | violations, last 50 | reward, all 200 | violations, all 200 | wall time per seed (min) |\n|---|---|---|---|---|---|---|\n");
    for m in METHODS {
        match rows.iter().find(|r| r.method == m) {
            Some(r) => {
                let seeds = r.seeds.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(", ");
                let wall = Stat { mean: r.wall_seconds.mean / 60.0, std: r.wall_seconds.std / 60.0 };
                s.push_str(&format!(
                    "| {m} | {} ({seeds}) | {} | {} | {} | {} | {} |\n",
                    r.seeds.len(),
                    r.reward_last.show(1),
                    r.violations_last.show(2),
                    r.reward_all.show(1),
                    r.violations_all.show(2),
                    wall.show(1)
                ));
            }
            None => s.push_str(&format!("| {m} | 0 | - | - | - | - | - |\n")),
        }
    }
    let total: f64 = rows.iter().map(|r| r.wall_seconds.mean * r.seeds.len() as f64).sum();
    s.push_str(&format!("\nTotal training wall time of the runs in the table: {:.1} h (sum over every seed's `wall_seconds`).\n\n", total / 3600.0));
    s.push_str(&claims_table(&claims(&rows)));
    s.push('\n');
    s.push_str(END);
    Ok(s)
}

/// `claims` as a markdown table (claim, verdict, numbers), one row each.
pub fn claims_table(claims: &[Claim]) -> String {
    let mut s = String::from("| claim | verdict | numbers |\n|---|---|---|\n");
    for c in claims {
        let v = match c.verdict {
            Verdict::Holds => "holds",
            Verdict::DoesNotHold => "does not hold",
            Verdict::NotEvaluated => "not evaluated (incomplete)",
        };
        s.push_str(&format!("| ({}) {} | {v} | {} |\n", c.id, c.text, c.evidence));
    }
    s
}

/// The byte range of the generated block `begin ... end` in `text`.
fn block(text: &str, path: &Path, begin: &str, end: &str) -> Result<(usize, usize)> {
    let missing = || NlbacError::InvalidArgument(format!("{} lacks the generated block ({begin} ... {end})", path.display()));
    let start = text.find(begin).ok_or_else(missing)?;
    let stop = text[start..].find(end).ok_or_else(missing)? + start + end.len();
    Ok((start, stop))
}

/// Replace the generated block of `report` (from `fresh`'s first to its
/// last line) by `fresh`, atomically.
pub fn update_block(report: &Path, fresh: &str) -> Result<()> {
    let (begin, end) = markers(fresh)?;
    let text = std::fs::read_to_string(report).map_err(|e| NlbacError::io(report, e))?;
    let (start, stop) = block(&text, report, begin, end)?;
    let new = format!("{}{fresh}{}", &text[..start], &text[stop..]);
    crate::util::write_atomic(report, new.as_bytes())
}

/// Fail unless the generated block of `report` equals `fresh` (made from
/// `results`; `rerun` is the command that rewrites it).
pub fn check_block(report: &Path, results: &Path, fresh: &str, rerun: &str) -> Result<()> {
    let (begin, end) = markers(fresh)?;
    let text = std::fs::read_to_string(report).map_err(|e| NlbacError::io(report, e))?;
    let (start, stop) = block(&text, report, begin, end)?;
    if text[start..stop] != *fresh {
        let first = text[start..stop].lines().zip(fresh.lines()).find(|(a, b)| a != b);
        return Err(NlbacError::InvalidArgument(format!(
            "{} disagrees with {}: first differing line\n  file:     {}\n  computed: {}\nrerun `{rerun}`",
            report.display(),
            results.display(),
            first.map_or("(lengths differ)", |p| p.0),
            first.map_or("", |p| p.1)
        )));
    }
    Ok(())
}

/// The first and last lines of a generated block.
fn markers(fresh: &str) -> Result<(&str, &str)> {
    match (fresh.lines().next(), fresh.lines().last()) {
        (Some(b), Some(e)) if b != e => Ok((b, e)),
        _ => Err(NlbacError::InvalidArgument("a generated block needs a first and a last marker line".into())),
    }
}

/// Rewrite the generated block of `report` from `results` (atomically).
pub fn update_report(report: &Path, results: &Path) -> Result<()> {
    update_block(report, &render(results)?)
}

/// Fail unless the generated block of `report` equals a fresh [`render`] of `results`.
pub fn check_report(report: &Path, results: &Path) -> Result<()> {
    check_block(report, results, &render(results)?, "cargo run --release --example reproduce_fig1 -- --report")
}
