//! Helpers shared by the integration tests that train: a single-threaded
//! tensor pool and self-removing temporary directories.
#![allow(dead_code)] // each test binary uses its own subset

use std::path::{Path, PathBuf};

/// Set `RAYON_NUM_THREADS=1` once, unless already set: Candle's pool spins idle
/// threads at these sizes, which makes short runs several times slower on a busy
/// machine (results are the same either way).
pub fn single_threaded() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        if std::env::var_os("RAYON_NUM_THREADS").is_none() {
            std::env::set_var("RAYON_NUM_THREADS", "1");
        }
    });
}

/// A fresh directory under the system temp dir, unique per test binary,
/// process and test name, removed on drop.
pub struct TempDir(PathBuf);

impl TempDir {
    pub fn new(test: &str) -> Self {
        single_threaded();
        let path = std::env::temp_dir().join(format!("nlbac_{}_{}_{test}", env!("CARGO_CRATE_NAME"), std::process::id()));
        let _ = std::fs::remove_dir_all(&path);
        std::fs::create_dir_all(&path).unwrap();
        TempDir(path)
    }

    pub fn path(&self) -> &Path {
        &self.0
    }

    /// Write `text` to `name` inside the directory; returns its path.
    pub fn file(&self, name: &str, text: &str) -> PathBuf {
        let p = self.0.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}
