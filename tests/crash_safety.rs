//! Runs that survive a crash (issue 19): a training killed with SIGKILL at
//! random instants, inside saves included, always resumes and ends equal to
//! an uninterrupted run; one writer per run directory; a full disk stops a
//! run with one line and loses nothing.

mod common;

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::{checkpoint_bits, non_timing, TempDir};
use rand::{Rng, SeedableRng};

const TINY: &str = r#"{"batch_size": 32, "hidden": 16, "node_hidden": [16], "start_steps": 60, "node_batch_cap": 256, "updates_per_step": 1}"#;
const EPISODES: u64 = 8;
const RUN_FILES: [&str; 3] = ["checkpoint.safetensors", "memory.safetensors", "node_memory.safetensors"];

/// `nlbac train --resume` of the tiny run in `out`, to `episodes` episodes,
/// saving after each.
fn train_command(out: &Path, config: &Path, episodes: u64) -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_nlbac"));
    command
        .args(["train", "--algo", "nlbac", "--env", "car-following", "--seed", "5", "--episodes", &episodes.to_string(), "--checkpoint-every", "1", "--resume"])
        .arg("--out")
        .arg(out)
        .arg("--config")
        .arg(config)
        .env("RAYON_NUM_THREADS", "1")
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    command
}

/// [`train_command`] to [`EPISODES`], started.
fn train(out: &Path, config: &Path) -> Child {
    train_command(out, config, EPISODES).spawn().expect("spawn nlbac train")
}

/// Wait for `child`; panic with its stderr unless it succeeded.
fn expect_success(child: Child, what: &str) {
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "{what} failed: {}", String::from_utf8_lossy(&out.stderr));
}

/// Whether a save is under way in `dir`: its staging folder, its commit
/// record or the temporary of a safetensors file being written exists (the
/// last also shows the saves of a writer that writes files in place).
fn saving(dir: &Path) -> bool {
    dir.join(".staging").exists()
        || dir.join(".commit").exists()
        || std::fs::read_dir(dir).is_ok_and(|d| d.flatten().any(|e| e.file_name().to_string_lossy().contains(".safetensors.tmp-")))
}

/// Wait for `child` (which must succeed) while watching `dir`; returns the
/// run's wall time and the durations of the saves seen (sorted).
fn watch(mut child: Child, dir: &Path) -> (Duration, Vec<Duration>) {
    let started = Instant::now();
    let (mut saves, mut save_started) = (Vec::new(), None);
    while child.try_wait().unwrap().is_none() {
        match (saving(dir), save_started) {
            (true, None) => save_started = Some(Instant::now()),
            (false, Some(t)) => {
                saves.push(t.elapsed());
                save_started = None;
            }
            _ => {}
        }
        std::thread::sleep(Duration::from_micros(50));
    }
    let run_time = started.elapsed();
    expect_success(child, "the uninterrupted run");
    saves.sort();
    (run_time, saves)
}

#[test]
fn kills_at_random_instants_always_resume_to_the_uninterrupted_run() {
    let tmp = TempDir::new("kills");
    let config = tmp.file("tiny.json", TINY);
    let (reference, killed) = (tmp.path().join("reference"), tmp.path().join("killed"));
    let (run_time, save_times) = watch(train(&reference, &config), &reference);
    assert!(!save_times.is_empty(), "no save of the uninterrupted run was seen");
    // Kills inside a save wait a random part of a typical save after seeing
    // it start, so that they land in it on a fast machine as on a slow one.
    let save_time = save_times[save_times.len() / 2].max(Duration::from_micros(100));

    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(19);
    let (mut kills, mut kills_in_saves, mut attempts) = (0, 0, 0);
    loop {
        attempts += 1;
        assert!(attempts < 400, "the killed run made no progress in {attempts} attempts");
        let mut child = train(&killed, &config);
        // Alternate: a kill at a uniform instant of the whole run, and a kill
        // at a uniform instant of the typical save after a save has started.
        let in_save = kills % 2 == 1;
        let deadline = if in_save { Instant::now() + run_time * 2 } else { Instant::now() + run_time.mul_f64(rng.random_range(0.0..0.6)) };
        let mut finished = false;
        // A save left by the previous kill is recovered first: wait for the
        // directory to be idle before looking for a new save.
        let mut idle_seen = false;
        while Instant::now() < deadline {
            if child.try_wait().unwrap().is_some() {
                finished = true;
                break;
            }
            let now_saving = saving(&killed);
            idle_seen |= !now_saving;
            if in_save && idle_seen && now_saving {
                std::thread::sleep(save_time.mul_f64(rng.random_range(0.0..1.0)));
                break;
            }
            std::thread::sleep(Duration::from_micros(200));
        }
        if finished || child.try_wait().unwrap().is_some() {
            expect_success(child, "a resumed run");
            if kills >= 20 {
                break;
            }
            // Done before enough kills: start the killed run over.
            std::fs::remove_dir_all(&killed).unwrap();
            continue;
        }
        child.kill().unwrap();
        child.wait().unwrap();
        kills += 1;
        kills_in_saves += saving(&killed) as usize;
        if kills >= 20 {
            // Let the last resume run to the end.
            expect_success(train(&killed, &config), "the final resume");
            break;
        }
    }
    assert!(kills >= 20, "{kills} kills");
    assert!(kills_in_saves >= 3, "only {kills_in_saves} of {kills} kills interrupted a save");
    assert_eq!(non_timing(&killed.join("progress.csv")), non_timing(&reference.join("progress.csv")), "progress.csv after {kills} kills");
    for f in RUN_FILES {
        assert_eq!(checkpoint_bits(&killed.join(f)), checkpoint_bits(&reference.join(f)), "{f} after {kills} kills");
    }
    let leftovers: Vec<String> = std::fs::read_dir(&killed)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .filter(|n| n.contains(".tmp-") || n == ".staging" || n == ".commit")
        .collect();
    assert!(leftovers.is_empty(), "temporaries left after the run: {leftovers:?}");
    eprintln!("{kills} kills ({kills_in_saves} inside a save, typical save {save_time:?}), {attempts} starts");
}

#[test]
fn a_second_writer_is_refused_at_once_and_a_killed_writer_does_not_block() {
    let tmp = TempDir::new("lock");
    let config = tmp.file("tiny.json", TINY);
    let out = tmp.path().join("run");
    let mut first = train(&out, &config);
    let wait_start = Instant::now();
    while !out.join("config.json").exists() {
        assert!(wait_start.elapsed() < Duration::from_secs(60), "the first run did not start");
        std::thread::sleep(Duration::from_millis(5));
    }
    let second_start = Instant::now();
    let second = train(&out, &config).wait_with_output().unwrap();
    let message = String::from_utf8_lossy(&second.stderr);
    assert!(!second.status.success(), "a second writer into {} succeeded", out.display());
    assert!(message.contains("in use by another nlbac process") && message.lines().count() == 1, "{message}");
    assert!(second_start.elapsed() < Duration::from_secs(5), "the second writer waited {:?}", second_start.elapsed());
    assert!(first.try_wait().unwrap().is_none(), "the first run ended before the check; lengthen it");
    first.kill().unwrap();
    first.wait().unwrap();
    expect_success(train(&out, &config), "a resume after the writer was killed");
    let rows = non_timing(&out.join("progress.csv"));
    assert_eq!(rows.len() as u64, EPISODES);
    assert_eq!(rows.iter().map(|r| r["episode"].clone()).collect::<Vec<_>>(), (0..EPISODES).map(|e| e.to_string()).collect::<Vec<_>>());
}

/// [`train_command`] run to its end with every file it writes capped at
/// `limit` bytes (`RLIMIT_FSIZE`, with `SIGXFSZ` ignored): a write past the
/// cap fails with EFBIG ("File too large") where a full disk fails with
/// ENOSPC, after taking what fits, as a full disk does.
#[cfg(unix)]
fn train_with_file_size_cap(out: &Path, config: &Path, limit: u64) -> std::process::Output {
    use std::os::unix::process::CommandExt;
    let mut command = train_command(out, config, EPISODES);
    // SAFETY: between fork and exec the closure calls only `signal` and
    // `setrlimit`, which are async-signal-safe, and allocates nothing.
    unsafe {
        command.pre_exec(move || {
            libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
            let cap = libc::rlimit { rlim_cur: limit as libc::rlim_t, rlim_max: limit as libc::rlim_t };
            if libc::setrlimit(libc::RLIMIT_FSIZE, &cap) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    command.output().expect("run nlbac train")
}

/// The one `error: ...` line of a run that failed ([`common::one_error_line`]), checked to name `words`.
fn one_error_line(out: &std::process::Output, words: &[&str]) -> String {
    let line = common::one_error_line(out, 1, "nlbac train");
    for w in words {
        assert!(line.contains(w), "the error should name `{w}`: {line}");
    }
    line
}

/// A disk that fills up while a run writes its log row, then while it saves,
/// then a kill inside a log write: each stops the run with one error line,
/// leaves the log whole (or, for the kill, with a cut-off last line) and
/// the last save intact, and the resumed run ends equal to an
/// uninterrupted one.
#[test]
#[cfg(unix)]
fn a_full_disk_stops_the_run_with_one_line_and_the_resume_loses_nothing() {
    let tmp = TempDir::new("full_disk");
    let config = tmp.file("tiny.json", TINY);
    let (reference, run) = (tmp.path().join("reference"), tmp.path().join("run"));
    expect_success(train(&reference, &config), "the uninterrupted run");
    // Each line of the finished log: the header, then one per episode. A row's
    // timing columns make its length vary by a few bytes from run to run, so
    // the caps below take the run's own log as it is, plus a reference row's
    // length with room to spare.
    let reference_text = std::fs::read_to_string(reference.join("progress.csv")).unwrap();
    let reference_lines: Vec<&str> = reference_text.split_inclusive('\n').collect();
    let row_bytes = |episode: usize| reference_lines[episode + 1].len() as u64;
    // The log's lines, checked to be whole (each ends with a line end).
    let whole_lines = |log: &[u8]| {
        assert!(log.ends_with(b"\n"), "the log must end with a whole row");
        log.iter().filter(|&&b| b == b'\n').count()
    };

    expect_success(train_command(&run, &config, 2).spawn().unwrap(), "the first two episodes");
    let read = |name: &str| std::fs::read(run.join(name)).unwrap();
    let (log_after_2, checkpoint_after_2) = (read("progress.csv"), checkpoint_bits(&run.join("checkpoint.safetensors")));
    assert_eq!(whole_lines(&log_after_2), 3, "the header and two rows");
    let log_bytes_after_2 = log_after_2.len() as u64;

    // Room for half of episode 2's row: the append fails inside the row.
    let out = train_with_file_size_cap(&run, &config, log_bytes_after_2 + row_bytes(2) / 2);
    one_error_line(&out, &["progress.csv", "File too large"]);
    assert_eq!(read("progress.csv"), log_after_2, "the log must hold whole rows after a failed append");
    assert_eq!(checkpoint_bits(&run.join("checkpoint.safetensors")), checkpoint_after_2);

    // Room for the row but not the checkpoint: the save fails, the last one stays.
    let out = train_with_file_size_cap(&run, &config, log_bytes_after_2 + row_bytes(2) + 64);
    one_error_line(&out, &["safetensors", "File too large"]);
    assert_eq!(whole_lines(&read("progress.csv")), 4, "episode 2's row is logged before its save");
    assert_eq!(checkpoint_bits(&run.join("checkpoint.safetensors")), checkpoint_after_2, "a failed save must leave the last one");

    // A kill inside a log write leaves a row cut short, with no line end.
    let mut log = read("progress.csv");
    let next_row = reference_lines[4].as_bytes();
    log.extend_from_slice(&next_row[..next_row.len() / 2]);
    std::fs::write(run.join("progress.csv"), &log).unwrap();

    expect_success(train(&run, &config), "the resume after the full disk");
    assert_eq!(non_timing(&run.join("progress.csv")), non_timing(&reference.join("progress.csv")), "progress.csv after the full disk");
    for f in RUN_FILES {
        assert_eq!(checkpoint_bits(&run.join(f)), checkpoint_bits(&reference.join(f)), "{f} after the full disk");
    }
}

/// A run directory is free for the next writer as soon as its writer lets it
/// go, even while other threads of the process start child processes (each
/// shares the lock's open file from its fork to its exec; `nlbac train`
/// starts `git` to record its commit, and tests train in parallel threads).
#[test]
fn a_released_run_directory_can_be_taken_at_once_while_threads_start_processes() {
    use nlbac::run_dir::RunDir;
    let tmp = TempDir::new("relock");
    let run = tmp.path().join("run");
    let stop = std::sync::atomic::AtomicBool::new(false);
    std::thread::scope(|s| {
        for _ in 0..2 {
            s.spawn(|| {
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    Command::new("true").status().expect("run `true`");
                }
            });
        }
        let started = Instant::now();
        let mut takes = 0;
        while started.elapsed() < Duration::from_secs(2) {
            let held = RunDir::lock(&run);
            // Stop the spawners before a failure panics, or the scope would wait on them forever.
            stop.store(held.is_err(), std::sync::atomic::Ordering::Relaxed);
            held.unwrap_or_else(|e| panic!("take {takes}: {e}"));
            takes += 1;
        }
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        eprintln!("{takes} takes");
    });
}
