//! The exclusive lock on the data directory: a second process on the same
//! directory would sweep the first one's staged uploads and fresh studies
//! as orphans, so it refuses to start instead.

use std::fs::{File, OpenOptions, TryLockError};
use std::path::{Path, PathBuf};

/// Name of the lock file inside the data directory.
pub const LOCK_FILE: &str = "cardiofuse.lock";

/// Held for the life of the process; the lock goes with the file handle
/// (dropping it, or the process dying, releases it).
#[derive(Debug)]
pub struct DataDirLock {
    _file: File,
}

/// Why the lock could not be taken.
#[derive(Debug, thiserror::Error)]
pub enum LockError {
    /// Another process holds it: stop that process or pass another `--data-dir`.
    #[error(
        "the data directory {} is in use by another cardiofuse process (it holds {}); \
         stop that process or pass another --data-dir",
        dir.display(), dir.join(LOCK_FILE).display()
    )]
    InUse {
        /// The data directory.
        dir: PathBuf,
    },
    /// The directory or lock file cannot be created or locked: check its permissions.
    #[error("cannot lock the data directory {}: {source}", dir.display())]
    Io {
        /// The data directory.
        dir: PathBuf,
        /// Why.
        source: std::io::Error,
    },
}

/// Takes the exclusive lock on `dir` (created when missing), without waiting.
///
/// # Errors
/// [`LockError::InUse`] when another process (or another open handle in this
/// one) holds it; [`LockError::Io`] otherwise.
pub fn lock(dir: &Path) -> Result<DataDirLock, LockError> {
    let io = |source| LockError::Io {
        dir: dir.to_path_buf(),
        source,
    };
    std::fs::create_dir_all(dir).map_err(io)?;
    let file = OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(dir.join(LOCK_FILE))
        .map_err(io)?;
    match file.try_lock() {
        Ok(()) => Ok(DataDirLock { _file: file }),
        Err(TryLockError::WouldBlock) => Err(LockError::InUse {
            dir: dir.to_path_buf(),
        }),
        Err(TryLockError::Error(e)) => Err(io(e)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_on_the_same_directory_is_refused_until_the_first_is_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let first = lock(dir.path()).unwrap();
        let err = lock(dir.path()).unwrap_err();
        assert!(matches!(err, LockError::InUse { .. }), "{err}");
        assert!(err.to_string().contains("--data-dir"), "{err}");
        drop(first);
        lock(dir.path()).unwrap();
    }
}
