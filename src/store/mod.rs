//! Persistent state: SQLite (through sqlx) for rows, the data directory for blobs.
//!
//! One writer connection serialises every write (`BEGIN IMMEDIATE`), a small
//! read pool serves queries; the database runs in WAL mode with
//! `synchronous=FULL` so a committed row survives power loss. No write
//! transaction is ever held across compute: workers commit a state change, run
//! the pipeline without a transaction, then commit the outcome.

pub mod artifacts;
pub mod blobs;
pub mod clock;
pub mod job_state;
pub mod jobs;
pub mod pacs;
pub mod retention;
pub mod studies;

use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use std::path::Path;
use std::time::Duration;

pub use blobs::Layout;
pub use job_state::JobState;

/// How long a connection waits for a competing writer before `SQLITE_BUSY`.
const BUSY_TIMEOUT: Duration = Duration::from_secs(10);
/// Read connections; SQLite readers do not block the writer in WAL mode.
const READ_POOL_SIZE: u32 = 4;

/// Why a storage operation failed. Callers map `NotFound`/`Conflict` to client
/// errors; the others are server faults to log and retry later.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The database failed (I/O, corruption, busy beyond the timeout).
    #[error("database error: {0}")]
    Database(#[from] sqlx::Error),
    /// Applying the embedded migrations failed; the database is from a newer version or damaged.
    #[error("migration failed: {0}")]
    Migration(#[from] sqlx::migrate::MigrateError),
    /// A file in the data directory could not be read or written.
    #[error("data directory I/O: {0}")]
    Io(#[from] std::io::Error),
    /// A stored JSON column did not parse; the row was written by an incompatible version.
    #[error("stored row is malformed: {0}")]
    Malformed(String),
}

/// Database pools plus the data directory layout.
#[derive(Debug, Clone)]
pub struct Store {
    writer: SqlitePool,
    reader: SqlitePool,
    layout: Layout,
}

impl Store {
    /// Opens (creating when missing) the database and data directory and applies migrations.
    ///
    /// # Errors
    /// [`StoreError`] when the directory or database cannot be created or migrated.
    pub async fn open(data_dir: &Path, database: &Path) -> Result<Self, StoreError> {
        let layout = Layout::new(data_dir);
        layout.create_dirs()?;
        if let Some(parent) = database.parent() {
            if !parent.as_os_str().is_empty() {
                std::fs::create_dir_all(parent)?;
            }
        }
        let options = SqliteConnectOptions::new()
            .filename(database)
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Full)
            .busy_timeout(BUSY_TIMEOUT)
            .foreign_keys(true);
        let writer = SqlitePoolOptions::new()
            .max_connections(1)
            .min_connections(1)
            .connect_with(options.clone())
            .await?;
        sqlx::migrate!("./migrations").run(&writer).await?;
        let reader = SqlitePoolOptions::new()
            .max_connections(READ_POOL_SIZE)
            .connect_with(options.read_only(true))
            .await?;
        Ok(Store {
            writer,
            reader,
            layout,
        })
    }

    /// Where blobs live.
    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    /// The single write connection (use `begin_with("BEGIN IMMEDIATE")`).
    pub(crate) fn writer(&self) -> &SqlitePool {
        &self.writer
    }

    /// The read pool.
    pub(crate) fn reader(&self) -> &SqlitePool {
        &self.reader
    }

    /// Proves the database accepts a write lock right now (used by `/readyz`).
    ///
    /// # Errors
    /// [`StoreError::Database`] when the lock cannot be taken.
    pub async fn check_writable(&self) -> Result<(), StoreError> {
        let tx = self.writer.begin_with("BEGIN IMMEDIATE").await?;
        tx.rollback().await?;
        Ok(())
    }

    /// Closes both pools, flushing the WAL.
    pub async fn close(&self) {
        self.reader.close().await;
        self.writer.close().await;
    }
}

/// Parses a JSON column, mapping failure to [`StoreError::Malformed`].
pub(crate) fn from_json<T: serde::de::DeserializeOwned>(
    column: &str,
    text: &str,
) -> Result<T, StoreError> {
    serde_json::from_str(text).map_err(|e| StoreError::Malformed(format!("{column}: {e}")))
}
