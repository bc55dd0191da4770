//! A training run's directory: one writer at a time, saved as one unit.
//!
//! A save writes several files (the checkpoint and the algorithm's side
//! files, e.g. replay memories) that only make sense together. Renaming each
//! file atomically is not enough: a kill between two renames leaves files of
//! two different episodes. [`RunDir::save`] therefore commits a save the way
//! a database commits a transaction:
//!
//! 1. the run writes every file into the staging folder `.staging/` (each
//!    fsynced), which is fsynced too;
//! 2. the list of staged names is written atomically to `.commit` (the
//!    commit point);
//! 3. each staged file is renamed over its counterpart in the directory,
//!    then `.commit` and `.staging/` are removed.
//!
//! [`RunDir::lock`] (every writer's entry point) recovers an interrupted
//! save before anything else reads the directory: with a `.commit` present
//! it finishes step 3 (renames are idempotent: a staged file already moved
//! is simply absent), without one it discards `.staging/`; either way it
//! removes the temporaries (`*.tmp-*`) that interrupted atomic writes leave.
//! After a kill at any instant the directory holds exactly the last
//! committed save.
//!
//! One writer: [`RunDir::lock`] takes an exclusive OS lock on `.lock`
//! (`flock` on Unix, `LockFileEx` on Windows, through the standard library's
//! `File::try_lock`, so no crate is needed). A second writer fails at once;
//! the OS drops the lock when its holder exits, however it exits, so a
//! killed run never blocks the next one.

use std::fs::{self, File};
use std::path::{Path, PathBuf};

use crate::error::{NlbacError, Result};
use crate::util::write_atomic;

/// The lock file, the staging folder and the commit record inside a run directory.
pub const LOCK_FILE: &str = ".lock";
/// See [`LOCK_FILE`].
pub const STAGING_DIR: &str = ".staging";
/// See [`LOCK_FILE`].
pub const COMMIT_FILE: &str = ".commit";

/// A run directory held for writing by this process.
#[derive(Debug)]
pub struct RunDir {
    path: PathBuf,
    /// Holds the OS lock until dropped.
    lock_file: File,
}

impl Drop for RunDir {
    /// Releases the lock before the file closes. A child process that another
    /// thread is starting shares this open file, and with it the lock, from
    /// its fork to its exec; closing alone would leave the lock held until
    /// then, and a writer that comes next at once would be refused.
    fn drop(&mut self) {
        let _ = self.lock_file.unlock();
    }
}

impl RunDir {
    /// Create `path` if needed, take its writer lock (failing at once if
    /// another process holds it) and recover an interrupted save.
    pub fn lock(path: &Path) -> Result<Self> {
        fs::create_dir_all(path).map_err(|e| NlbacError::io(path, e))?;
        let lock_path = path.join(LOCK_FILE);
        let file = File::options().create(true).truncate(false).write(true).open(&lock_path).map_err(|e| NlbacError::io(&lock_path, e))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(fs::TryLockError::WouldBlock) => {
                return Err(NlbacError::InvalidArgument(format!(
                    "{} is in use by another nlbac process (it holds {}); wait for it to finish or choose another --out",
                    path.display(),
                    lock_path.display()
                )))
            }
            Err(fs::TryLockError::Error(e)) => return Err(NlbacError::io(&lock_path, e)),
        }
        let dir = RunDir { path: path.to_path_buf(), lock_file: file };
        dir.recover()?;
        Ok(dir)
    }

    /// Save as one unit: `write(staging)` writes every file of the save into
    /// the staging folder, then the save is committed (see the module doc).
    /// On an error before the commit point the directory keeps the previous
    /// save.
    pub fn save(&self, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
        let staging = self.path.join(STAGING_DIR);
        remove_dir_if_present(&staging)?;
        fs::create_dir(&staging).map_err(|e| NlbacError::io(&staging, e))?;
        write(&staging)?;
        let mut names = Vec::new();
        for entry in fs::read_dir(&staging).map_err(|e| NlbacError::io(&staging, e))? {
            let entry = entry.map_err(|e| NlbacError::io(&staging, e))?;
            let name = entry.file_name().into_string().map_err(|n| NlbacError::InvalidArgument(format!("staged file name {n:?} is not UTF-8")))?;
            if !entry.file_type().map_err(|e| NlbacError::io(entry.path(), e))?.is_file() || name.contains('\n') {
                return Err(NlbacError::InvalidArgument(format!("{}: a save may stage plain files only", entry.path().display())));
            }
            names.push(name);
        }
        names.sort();
        sync_dir(&staging)?;
        write_atomic(&self.path.join(COMMIT_FILE), names.join("\n").as_bytes())?;
        sync_dir(&self.path)?;
        self.finish_commit()
    }

    /// Finish or discard an interrupted save and remove stray temporaries.
    fn recover(&self) -> Result<()> {
        if self.path.join(COMMIT_FILE).exists() {
            self.finish_commit()?;
        }
        remove_dir_if_present(&self.path.join(STAGING_DIR))?;
        for entry in fs::read_dir(&self.path).map_err(|e| NlbacError::io(&self.path, e))? {
            let entry = entry.map_err(|e| NlbacError::io(&self.path, e))?;
            if entry.file_name().to_string_lossy().contains(".tmp-") && entry.file_type().is_ok_and(|t| t.is_file()) {
                fs::remove_file(entry.path()).map_err(|e| NlbacError::io(entry.path(), e))?;
            }
        }
        Ok(())
    }

    /// Step 3 of a save whose `.commit` is on disk: move every staged file
    /// still in `.staging/` into place, then drop the record and the folder.
    fn finish_commit(&self) -> Result<()> {
        let commit = self.path.join(COMMIT_FILE);
        let staging = self.path.join(STAGING_DIR);
        let names = fs::read_to_string(&commit).map_err(|e| NlbacError::io(&commit, e))?;
        for name in names.lines().filter(|n| !n.is_empty()) {
            if name.contains('/') || name.contains('\\') || name == ".." {
                return Err(NlbacError::checkpoint(&commit, format!("names `{name}`, which is not a file of the staging folder")));
            }
            let staged = staging.join(name);
            if staged.exists() {
                let target = self.path.join(name);
                fs::rename(&staged, &target).map_err(|e| NlbacError::io(&target, e))?;
            }
        }
        sync_dir(&self.path)?;
        fs::remove_file(&commit).map_err(|e| NlbacError::io(&commit, e))?;
        remove_dir_if_present(&staging)
    }
}

fn remove_dir_if_present(dir: &Path) -> Result<()> {
    match fs::remove_dir_all(dir) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(NlbacError::io(dir, e)),
        _ => Ok(()),
    }
}

/// fsync a directory, so that the renames and creations inside it are
/// durable (a no-op where directories cannot be opened as files).
fn sync_dir(dir: &Path) -> Result<()> {
    #[cfg(unix)]
    {
        File::open(dir).and_then(|f| f.sync_all()).map_err(|e| NlbacError::io(dir, e))?;
    }
    #[cfg(not(unix))]
    let _ = dir;
    Ok(())
}
