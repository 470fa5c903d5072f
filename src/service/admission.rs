//! Admission: the per-process resource gates a request must pass before it
//! may use memory or a long-lived connection slot — the decode gate (uploads
//! decoded at once, sized so slots × per-upload budget fits the configured
//! memory budget, see [`Config::validate`]), the event-stream gate, and the
//! free-space check of uploads. A full gate answers 503 with `Retry-After`;
//! admission is kept apart from `/readyz`, so a replica that refuses uploads
//! stays in its Service and keeps serving the DELETEs that free space.

use super::error::AppError;
use crate::config::Config;
use std::path::Path;
use std::sync::Arc;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

/// Seconds a client is asked to wait when a gate is full.
pub const RETRY_AFTER_S: u32 = 5;

/// The gates of one process.
#[derive(Debug)]
pub struct Admission {
    decode: Arc<Semaphore>,
    decode_slots: usize,
    per_upload_bytes: u64,
    events: Arc<Semaphore>,
    max_events: usize,
}

/// A held decode slot: move it into the blocking decode, so that the slot
/// stays taken while the memory is (even when the request was abandoned).
#[derive(Debug)]
pub struct DecodePermit(#[allow(dead_code)] OwnedSemaphorePermit);

/// A held event-stream slot, released when the stream ends.
#[derive(Debug)]
pub struct StreamPermit(#[allow(dead_code)] OwnedSemaphorePermit);

impl Admission {
    /// The gates `config` sizes.
    pub fn new(config: &Config) -> Self {
        Admission {
            decode: Arc::new(Semaphore::new(config.decode_slots)),
            decode_slots: config.decode_slots,
            per_upload_bytes: config.decode_budget_per_upload(),
            events: Arc::new(Semaphore::new(config.max_event_streams)),
            max_events: config.max_event_streams,
        }
    }

    /// A decode slot now, or 503 + Retry-After when all are taken.
    ///
    /// # Errors
    /// [`AppError`] 503 `decode-busy`.
    pub fn try_decode(&self) -> Result<DecodePermit, AppError> {
        Arc::clone(&self.decode)
            .try_acquire_owned()
            .map(DecodePermit)
            .map_err(|_| {
                AppError::client(
                    axum::http::StatusCode::SERVICE_UNAVAILABLE,
                    "decode-busy",
                    "Decoder busy",
                    format!(
                        "all {} decode slots ({} bytes of memory each) are in use; retry in {RETRY_AFTER_S} s",
                        self.decode_slots, self.per_upload_bytes
                    ),
                )
                .with_retry_after(RETRY_AFTER_S)
            })
    }

    /// A decode slot, waiting for one (background imports, which have no
    /// client to ask to retry).
    pub async fn wait_decode(&self) -> DecodePermit {
        // the semaphore is never closed
        DecodePermit(
            Arc::clone(&self.decode)
                .acquire_owned()
                .await
                .expect("decode gate open"),
        )
    }

    /// Free decode slots (for tests and metrics).
    pub fn decode_available(&self) -> usize {
        self.decode.available_permits()
    }

    /// An event-stream slot, or 503 + Retry-After.
    ///
    /// # Errors
    /// [`AppError`] 503 `too-many-streams`.
    pub fn try_stream(&self) -> Result<StreamPermit, AppError> {
        Arc::clone(&self.events)
            .try_acquire_owned()
            .map(StreamPermit)
            .map_err(|_| {
                AppError::client(
                    axum::http::StatusCode::SERVICE_UNAVAILABLE,
                    "too-many-streams",
                    "Too many event streams",
                    format!(
                        "the server holds its maximum of {} event streams; poll GET /v1/jobs/{{id}} or retry in {RETRY_AFTER_S} s",
                        self.max_events
                    ),
                )
                .with_retry_after(RETRY_AFTER_S)
            })
    }
}

/// Bytes free to unprivileged writers on the file system holding `dir`.
///
/// # Errors
/// When `statvfs` fails.
pub fn free_bytes(dir: &Path) -> std::io::Result<u64> {
    let s = rustix::fs::statvfs(dir).map_err(std::io::Error::from)?;
    Ok(s.f_bavail.saturating_mul(s.f_frsize))
}

/// Refuses (507) an upload whose declared length would leave less than
/// `reserve` bytes free, before a byte of it is read. An undeclared length
/// passes: the write itself then meets ENOSPC and answers 507.
///
/// # Errors
/// [`AppError`] 507 `insufficient-storage`.
pub fn check_space(dir: &Path, content_length: Option<u64>, reserve: u64) -> Result<(), AppError> {
    let Some(len) = content_length else {
        return Ok(());
    };
    let free = free_bytes(dir).map_err(AppError::internal)?;
    // the upload is staged, then decoded into a volume of similar size
    if len.saturating_add(reserve) > free {
        tracing::warn!(
            content_length = len,
            free,
            reserve,
            "refusing an upload the disk has no room for"
        );
        return Err(AppError::insufficient_storage(format!(
            "the server cannot store {len} more bytes now (its free-space reserve would be used); \
             nothing was read; retry later"
        ))
        .with_retry_after(60));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(slots: usize) -> Config {
        let mut c = Config::with_data_dir("d", "127.0.0.1:0".parse().unwrap());
        c.decode_slots = slots;
        c.max_event_streams = 1;
        c
    }

    #[test]
    fn a_full_decode_gate_answers_503_with_retry_after_until_a_slot_frees() {
        use axum::response::IntoResponse;
        let a = Admission::new(&config(2));
        let one = a.try_decode().unwrap();
        let _two = a.try_decode().unwrap();
        let r = a.try_decode().unwrap_err().into_response();
        assert_eq!(r.status().as_u16(), 503);
        assert_eq!(r.headers()["retry-after"], RETRY_AFTER_S.to_string());
        drop(one);
        a.try_decode().unwrap();
    }

    #[test]
    fn a_declared_length_past_free_space_minus_the_reserve_is_507() {
        let dir = tempfile::tempdir().unwrap();
        let free = free_bytes(dir.path()).unwrap();
        let err = check_space(dir.path(), Some(free), 1).unwrap_err();
        assert_eq!(err.status().as_u16(), 507);
        check_space(dir.path(), Some(0), 0).unwrap();
        check_space(dir.path(), None, u64::MAX).unwrap();
    }

    #[test]
    fn the_event_stream_gate_refuses_past_its_size() {
        let a = Admission::new(&config(1));
        let s = a.try_stream().unwrap();
        assert_eq!(a.try_stream().unwrap_err().status().as_u16(), 503);
        drop(s);
        a.try_stream().unwrap();
    }
}
