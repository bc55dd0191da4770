//! Small helpers shared by the writers and readers of files.

use std::io::Write;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};

use serde::de::DeserializeOwned;

use crate::error::{NlbacError, Result};

/// `T` from the JSON `value`; the error names the field it failed at
/// ("`rng.stream`: invalid type: ..."; serde's own message when it is the
/// whole value, e.g. "missing field `episode`").
pub(crate) fn from_json_value<T: DeserializeOwned>(value: &serde_json::Value) -> std::result::Result<T, String> {
    serde_path_to_error::deserialize(value).map_err(|e| {
        if e.path().iter().next().is_none() {
            e.inner().to_string()
        } else {
            format!("`{}`: {}", e.path(), e.inner())
        }
    })
}

/// Distinguishes the temporary files of concurrent writes within a process.
static TMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// Write `bytes` to `path` atomically, the one writer of every file this
/// crate saves (checkpoints, memories, configs, logs, records): a temporary
/// sibling `.<name>.tmp-<pid>-<n>` (`n` unique within the process), fsynced,
/// renamed over `path`, then the directory fsynced (best effort: some file
/// systems cannot, and the rename is atomic either way). A reader, or a
/// crash, sees the old file or the new one, never a mix. On any failure (a
/// full disk included) the old file is left as it was and the temporary
/// file is removed; the error names the file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let file_name = path.file_name().ok_or_else(|| NlbacError::InvalidArgument(format!("{} has no file name", path.display())))?.to_string_lossy().to_string();
    let seq = TMP_COUNTER.fetch_add(1, Ordering::Relaxed);
    let tmp = path.with_file_name(format!(".{file_name}.tmp-{}-{seq}", std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp).map_err(|e| NlbacError::io(&tmp, e))?;
        f.write_all(bytes).map_err(|e| NlbacError::io(&tmp, e))?;
        f.sync_all().map_err(|e| NlbacError::io(&tmp, e))?;
        std::fs::rename(&tmp, path).map_err(|e| NlbacError::io(path, e))
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    } else if let Some(dir) = path.parent() {
        sync_dir(if dir.as_os_str().is_empty() { Path::new(".") } else { dir });
    }
    result
}

/// Fsync a directory so that a rename inside it is durable (best effort).
fn sync_dir(dir: &Path) {
    #[cfg(unix)]
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
    #[cfg(not(unix))]
    let _ = dir;
}
