//! The age-based orphan sweeper. At start-up the data-directory lock makes
//! everything in `tmp/` and every study directory without a row an orphan
//! (`sweep_orphans` in `mod.rs`); while serving, a staged upload or a study
//! directory whose row is about to be committed may be live, so the periodic
//! sweep removes only entries untouched for longer than any request may run.

use super::AppState;
use crate::store::blobs::Layout;
use std::path::Path;
use std::time::{Duration, SystemTime};
use uuid::Uuid;

/// What one sweep removed.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Swept {
    /// Entries of `tmp/`.
    pub staged: usize,
    /// Study directories without a database row.
    pub studies: usize,
}

fn older_than(path: &Path, min_age: Duration, now: SystemTime) -> bool {
    std::fs::symlink_metadata(path)
        .and_then(|m| m.modified())
        .is_ok_and(|t| now.duration_since(t).is_ok_and(|age| age > min_age))
}

fn remove(path: &Path) -> std::io::Result<()> {
    if path.is_dir() {
        std::fs::remove_dir_all(path)
    } else {
        std::fs::remove_file(path)
    }
}

/// Removes the entries of `tmp/`, and the study directories whose id is not
/// in `known` (read before the directory is listed), last modified more
/// than `min_age` before `now`.
///
/// # Errors
/// When a directory cannot be listed or an orphan removed.
pub fn sweep(
    layout: &Layout,
    known: &[Uuid],
    min_age: Duration,
    now: SystemTime,
) -> std::io::Result<Swept> {
    let mut swept = Swept::default();
    if let Ok(entries) = std::fs::read_dir(layout.tmp_dir()) {
        for entry in entries {
            let path = entry?.path();
            if older_than(&path, min_age, now) {
                remove(&path)?;
                swept.staged += 1;
            }
        }
    }
    if let Ok(entries) = std::fs::read_dir(layout.studies_dir()) {
        for entry in entries {
            let entry = entry?;
            let has_row = entry
                .file_name()
                .to_str()
                .and_then(|n| Uuid::parse_str(n).ok())
                .is_some_and(|id| known.contains(&id));
            if !has_row && older_than(&entry.path(), min_age, now) {
                remove(&entry.path())?;
                swept.studies += 1;
            }
        }
    }
    Ok(swept)
}

/// Sweeps every `interval` until the server stops; orphans must be older
/// than the longest request (`--request-timeout-ms`) plus the interval.
pub async fn run(state: AppState, interval: Duration) {
    let min_age = Duration::from_millis(state.config.request_timeout_ms) + interval;
    let mut tick = tokio::time::interval(interval);
    tick.tick().await;
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            _ = state.shutdown.cancelled() => return,
        }
        let known = match state.store.study_ids().await {
            Ok(ids) => ids,
            Err(e) => {
                tracing::warn!(error = %e, "orphan sweep skipped: cannot list studies");
                continue;
            }
        };
        let layout = state.store.layout().clone();
        let swept =
            tokio::task::spawn_blocking(move || sweep(&layout, &known, min_age, SystemTime::now()))
                .await;
        match swept {
            Ok(Ok(s)) if s != Swept::default() => {
                tracing::warn!(staged = s.staged, studies = s.studies, "removed orphans")
            }
            Ok(Ok(_)) => {}
            Ok(Err(e)) => tracing::warn!(error = %e, "orphan sweep failed"),
            Err(e) => tracing::warn!(error = %e, "orphan sweep panicked"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_old_orphans_are_removed_and_live_or_recorded_entries_stay() {
        let dir = tempfile::tempdir().unwrap();
        let layout = Layout::new(dir.path());
        std::fs::create_dir_all(layout.tmp_dir()).unwrap();
        std::fs::create_dir_all(layout.studies_dir()).unwrap();
        let staged = layout.tmp_dir().join("study-x");
        std::fs::create_dir(&staged).unwrap();
        let (recorded, orphan) = (Uuid::now_v7(), Uuid::now_v7());
        for id in [recorded, orphan] {
            std::fs::create_dir(layout.study_dir(id)).unwrap();
        }
        let age = Duration::from_secs(60);
        // just written: nothing is old enough
        let now = SystemTime::now();
        assert_eq!(
            sweep(&layout, &[recorded], age, now).unwrap(),
            Swept::default()
        );
        // an hour later: the staged upload and the row-less study go, the recorded one stays
        let later = now + Duration::from_secs(3600);
        assert_eq!(
            sweep(&layout, &[recorded], age, later).unwrap(),
            Swept {
                staged: 1,
                studies: 1
            }
        );
        assert!(!staged.exists());
        assert!(!layout.study_dir(orphan).exists());
        assert!(layout.study_dir(recorded).exists());
    }
}
