//! `nlbac train`: a resumable training run in an output directory.
//!
//! The directory holds `config.json` (the resolved config), `progress.csv`
//! (one row per episode), `checkpoint.safetensors` (every `checkpoint_every`
//! episodes and at the end, atomically), the two memory side files and
//! `segments.json` (which commit and numerics trained which episodes,
//! [`TrainingSegment`]; one entry per process that trained). An
//! existing directory is refused unless `--resume` (continue from the last
//! checkpoint; rows logged after it are dropped and re-run) or `--force`
//! (start over) is given. `--resume` on a directory without a checkpoint
//! starts over and keeps the old `progress.csv` as
//! `progress.before-restart.csv`.
//!
//! The directory has one writer at a time and every save is committed as
//! one unit ([`crate::run_dir`]): after a kill at any instant, `--resume`
//! continues from the last committed save.

use std::path::PathBuf;

use indicatif::{ProgressBar, ProgressStyle};

use crate::algo::nlbac::train::{CHECKPOINT_FILE, MEMORY_FILE, NODE_MEMORY_FILE};
use crate::algo::registry::{migrate_saved_config, resolve_config, resume_run, start_run};
use crate::env::make_env;
use crate::error::{NlbacError, Result};
use crate::provenance::{read_segments, Numerics, TrainingSegment, SEGMENTS_FILE};
use crate::record::CsvLog;
use crate::run_dir::RunDir;
use crate::util::write_atomic;

pub use crate::algo::registry::ALGOS;

/// Options of one training run.
#[derive(Clone, Debug)]
pub struct TrainOptions {
    /// Algorithm name (see [`ALGOS`]).
    pub algo: String,
    /// Environment name.
    pub env: String,
    /// Run seed.
    pub seed: u64,
    /// Total episodes of the run (a resumed run stops at the same total).
    pub episodes: u64,
    /// Output directory.
    pub out: PathBuf,
    /// Optional JSON config (missing fields take the defaults).
    pub config: Option<PathBuf>,
    /// Continue from the last checkpoint in `out`.
    pub resume: bool,
    /// Overwrite an existing `out`.
    pub force: bool,
    /// Checkpoint every this many episodes (and at the end).
    pub checkpoint_every: u64,
    /// Show a progress bar.
    pub progress: bool,
}

/// NLBAC's resolved config on the registered task `env` from the JSON file
/// `path` (missing fields take the defaults; unknown keys and invalid values
/// are errors), or the defaults.
pub fn load_config(env: &str, path: Option<&std::path::Path>) -> Result<crate::algo::nlbac::NlbacConfig> {
    let value = resolve_config(crate::algo::nlbac::train::ALGO, env, path)?;
    crate::algo::nlbac::NlbacConfig::from_value(&value, "nlbac config")
}

/// The files of a run directory (`--force` removes them).
const RUN_FILES: [&str; 6] = ["config.json", "progress.csv", CHECKPOINT_FILE, MEMORY_FILE, NODE_MEMORY_FILE, SEGMENTS_FILE];

/// Record in `out/segments.json` that this process trains from episode
/// `first_episode` on. Segments at or after it belonged to processes whose
/// episodes the resume dropped, and go. A run resumed before segments were
/// recorded gets a reconstructed first segment from episode 0 with the
/// numerics of the checkpoint it resumes from (`saved_numerics`).
fn record_segment(out: &std::path::Path, first_episode: u64, saved_numerics: Option<Numerics>) -> Result<()> {
    let mut segments = read_segments(out)?;
    if segments.is_empty() && first_episode > 0 {
        segments.push(TrainingSegment { first_episode: 0, commit: None, numerics: saved_numerics });
    }
    segments.retain(|s| s.first_episode < first_episode);
    segments.push(TrainingSegment::current(first_episode));
    let text = serde_json::to_string_pretty(&segments).map_err(|e| NlbacError::json(SEGMENTS_FILE, e))?;
    write_atomic(&out.join(SEGMENTS_FILE), text.as_bytes())
}

/// Run (or continue) a training run; returns the number of episodes done.
pub fn run_train(opts: &TrainOptions) -> Result<u64> {
    if opts.checkpoint_every == 0 {
        return Err(NlbacError::InvalidArgument("--checkpoint-every must be at least 1".into()));
    }
    let out = &opts.out;
    let cfg = resolve_config(&opts.algo, &opts.env, opts.config.as_deref())?;
    let run_dir = RunDir::lock(out)?;
    let has_run = RUN_FILES.iter().any(|f| out.join(f).exists());
    let csv_path = out.join("progress.csv");
    let config_path = out.join("config.json");

    let (mut trainer, saved_numerics) = if has_run && opts.resume && out.join(CHECKPOINT_FILE).exists() {
        let meta = crate::checkpoint::read_metadata_only(&out.join(CHECKPOINT_FILE))?;
        if let Some(diff) = meta.numerics.as_ref().and_then(|saved| saved.bit_relevant_difference(&Numerics::current())) {
            eprintln!("note: {} was saved with other numerics ({diff}); the resumed run will not be bit-identical to an uninterrupted one", out.display());
        }
        if (meta.algo.as_str(), meta.env.as_str()) != (opts.algo.as_str(), opts.env.as_str()) {
            return Err(NlbacError::InvalidArgument(format!(
                "{} holds a {} run on {}; resume it with --algo {} --env {}",
                out.display(),
                meta.algo,
                meta.env,
                meta.algo,
                meta.env
            )));
        }
        let saved = std::fs::read_to_string(&config_path).map_err(|e| NlbacError::io(&config_path, e))?;
        let saved_cfg: serde_json::Value = serde_json::from_str(&saved).map_err(|e| NlbacError::json(config_path.display().to_string(), e))?;
        let saved_cfg = migrate_saved_config(&opts.algo, saved_cfg);
        if saved_cfg != cfg {
            return Err(NlbacError::Config(format!("{} differs from the config given now; resume with the same --config", config_path.display())));
        }
        let t = resume_run(&opts.algo, &opts.env, &cfg, out)?;
        if t.seed() != opts.seed {
            return Err(NlbacError::Config(format!("{} was trained with seed {}, not {}", out.display(), t.seed(), opts.seed)));
        }
        CsvLog::truncate_rows(&csv_path, t.episodes_done() as usize)?;
        (t, meta.numerics)
    } else {
        if has_run && !opts.resume && !opts.force {
            return Err(NlbacError::InvalidArgument(format!("{} already holds a run; pass --resume to continue it or --force to start over", out.display())));
        }
        let t = start_run(&opts.algo, &opts.env, &cfg, opts.seed)?;
        if has_run && opts.resume && csv_path.exists() {
            // --resume without a checkpoint cannot continue; it starts over,
            // keeping the old log beside the new one rather than deleting it.
            let kept = out.join("progress.before-restart.csv");
            std::fs::rename(&csv_path, &kept).map_err(|e| NlbacError::io(&kept, e))?;
            eprintln!("warning: {} has no checkpoint to resume; starting over (old log kept as {})", out.display(), kept.display());
        }
        for f in RUN_FILES {
            let p = out.join(f);
            if p.exists() {
                std::fs::remove_file(&p).map_err(|e| NlbacError::io(&p, e))?;
            }
        }
        let text = serde_json::to_string_pretty(&cfg).map_err(|e| NlbacError::json("config", e))?;
        write_atomic(&config_path, text.as_bytes())?;
        (t, None)
    };

    if trainer.episodes_done() >= opts.episodes {
        if trainer.episodes_done() > opts.episodes {
            eprintln!(
                "note: {} already holds {} episodes, more than --episodes {}; nothing to train (the run is left as it is)",
                out.display(),
                trainer.episodes_done(),
                opts.episodes
            );
        }
        return Ok(trainer.episodes_done());
    }
    record_segment(out, trainer.episodes_done(), saved_numerics)?;
    let mut csv = CsvLog::open(&csv_path)?;
    let max_steps = make_env(&opts.env)?.spec().max_steps as u64;
    let bar = if opts.progress {
        let b = ProgressBar::new(opts.episodes * max_steps);
        b.set_style(
            ProgressStyle::with_template("{bar:30} ep {msg} [{elapsed_precise} < {eta_precise}]").map_err(|e| NlbacError::InvalidArgument(e.to_string()))?,
        );
        b.set_position(trainer.episodes_done() * max_steps);
        b
    } else {
        ProgressBar::hidden()
    };
    let mut last = String::new();
    while trainer.episodes_done() < opts.episodes {
        let ep = trainer.episodes_done();
        let mut on_step = |step: usize, updates: u64| {
            if step.is_multiple_of(25) {
                bar.set_position(ep * max_steps + step as u64);
                bar.set_message(format!("{}/{} {last} updates {updates}", ep + 1, opts.episodes));
            }
        };
        let rec = trainer.run_episode(&mut on_step)?;
        csv.append(&rec.row)?;
        let ups = rec.row.get("updates_per_second").unwrap_or("?");
        last = format!("| last: reward {:.1}, violations {}, {ups} upd/s", rec.reward, rec.violations);
        let done = trainer.episodes_done();
        if done % opts.checkpoint_every == 0 || done == opts.episodes {
            run_dir.save(|staging| trainer.save(staging))?;
        }
    }
    bar.finish_and_clear();
    Ok(trainer.episodes_done())
}
