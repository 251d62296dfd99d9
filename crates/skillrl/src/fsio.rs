//! Files that are never half written: every artifact (dataset, checkpoint, optimizer state,
//! config, metrics) goes through a temporary sibling, an fsync and a rename, so a reader sees the
//! old file or the new one, never a truncated one, and a failed write leaves the old file intact.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use crate::error::{Error, Result};

/// A unique temporary sibling of `path`: same directory, because a rename is only atomic within
/// one filesystem (`*.tmp` is git-ignored).
fn temp_sibling(path: &Path) -> Result<PathBuf> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let name = path.file_name().ok_or_else(|| {
        Error::config(
            format!("`{}` has no file name", path.display()),
            "give a file path such as runs/x/latest.safetensors",
        )
    })?;
    let unique = format!(
        ".{}.{}-{}.tmp",
        name.to_string_lossy(),
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::Relaxed)
    );
    Ok(path.with_file_name(unique))
}

/// Writes `path` through `write(temp)`, creating the parent directory if needed. On success the
/// temporary file is synced and renamed over `path` (then the directory is synced, so the rename
/// itself is durable); on any failure it is removed and `path` keeps its old contents.
pub fn write_with<E: From<Error>>(path: &Path, write: impl FnOnce(&Path) -> std::result::Result<(), E>) -> std::result::Result<(), E> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
    let temp = temp_sibling(path)?;
    let result = write(&temp).and_then(|()| {
        let synced = std::fs::File::open(&temp).and_then(|f| f.sync_all());
        synced.map_err(|e| Error::io(&temp, e))?;
        std::fs::rename(&temp, path).map_err(|e| E::from(Error::io(path, e)))
    });
    if result.is_err() {
        let _ = std::fs::remove_file(&temp);
        return result;
    }
    // Failing to sync the directory does not make the file wrong (some filesystems refuse to
    // open directories), so it is not an error.
    if let Ok(d) = std::fs::File::open(&dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// Writes `bytes` to `path` atomically.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_with(path, |temp| {
        let mut file = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(temp)
            .map_err(|e| Error::io(temp, e))?;
        file.write_all(bytes).map_err(|e| Error::io(temp, e))
    })
}
