//! Typed service settings: every knob is a `serve` flag and a `CARDIOFUSE_*`
//! environment variable, with one doc comment per limit saying what it bounds.

pub mod pacs;

use clap::{Args, ValueEnum};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

/// How log lines are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Default)]
pub enum LogFormat {
    /// Human-readable, coloured when on a terminal.
    #[default]
    Pretty,
    /// One JSON object a line, for log shippers.
    Json,
}

/// Settings of `cardiofuse serve` (and of [`crate::service::Application::build`]).
#[derive(Debug, Clone, Args)]
pub struct Config {
    /// Address to listen on; port 0 picks a free port (tests).
    #[arg(long, env = "CARDIOFUSE_BIND", default_value = "127.0.0.1:8080")]
    pub bind: SocketAddr,

    /// Directory holding the database, studies and job artifacts.
    #[arg(long, env = "CARDIOFUSE_DATA_DIR", default_value = "./data")]
    pub data_dir: PathBuf,

    /// SQLite database file; defaults to `<data-dir>/cardiofuse.db`.
    #[arg(long, env = "CARDIOFUSE_DATABASE")]
    pub database: Option<PathBuf>,

    /// Largest accepted upload request body (all parts together), bytes; larger is 413.
    #[arg(long, env = "CARDIOFUSE_MAX_UPLOAD_BYTES", default_value_t = 2 << 30)]
    pub max_upload_bytes: u64,

    /// Largest JSON request body (job submissions), bytes.
    #[arg(long, env = "CARDIOFUSE_MAX_JSON_BYTES", default_value_t = 64 << 10)]
    pub max_json_bytes: usize,

    /// Most voxels one study may hold (checked from the header before any allocation); more is 422.
    #[arg(long, env = "CARDIOFUSE_MAX_VOXELS", default_value_t = 256 << 20)]
    pub max_voxels: u64,

    /// Most bytes a compressed upload (gzip, zip) may expand to; more is 413.
    #[arg(long, env = "CARDIOFUSE_MAX_DECOMPRESSED_BYTES", default_value_t = 4 << 30)]
    pub max_decompressed_bytes: u64,

    /// Most file parts one upload may carry (a DICOM series is one part per slice).
    #[arg(long, env = "CARDIOFUSE_MAX_UPLOAD_FILES", default_value_t = 4096)]
    pub max_upload_files: usize,

    /// Threads of the dedicated compute (rayon) pool; 0 = one per CPU.
    #[arg(long, env = "CARDIOFUSE_COMPUTE_THREADS", default_value_t = 0)]
    pub compute_threads: usize,

    /// Jobs run at once by this process; 0 runs none (an API-only replica).
    #[arg(long, env = "CARDIOFUSE_MAX_CONCURRENT_JOBS", default_value_t = 1)]
    pub max_concurrent_jobs: usize,

    /// Attempts a job gets before it is recorded as failed (crashes and panics count).
    #[arg(long, env = "CARDIOFUSE_MAX_ATTEMPTS", default_value_t = 3)]
    pub max_attempts: u32,

    /// How long a claimed job stays leased without a heartbeat before another worker may reclaim it, ms.
    #[arg(long, env = "CARDIOFUSE_LEASE_MS", default_value_t = 30_000)]
    pub lease_ms: u64,

    /// Interval between lease renewals of a running job, ms (must be below the lease).
    #[arg(long, env = "CARDIOFUSE_HEARTBEAT_MS", default_value_t = 5_000)]
    pub heartbeat_ms: u64,

    /// First retry delay after a crash or panic, ms; doubles per attempt.
    #[arg(long, env = "CARDIOFUSE_RETRY_BACKOFF_MS", default_value_t = 5_000)]
    pub retry_backoff_ms: u64,

    /// Longest retry delay, ms.
    #[arg(
        long,
        env = "CARDIOFUSE_RETRY_BACKOFF_MAX_MS",
        default_value_t = 300_000
    )]
    pub retry_backoff_max_ms: u64,

    /// How often the dispatcher looks for due work when nothing woke it, ms.
    #[arg(long, env = "CARDIOFUSE_POLL_MS", default_value_t = 1_000)]
    pub poll_ms: u64,

    /// `/readyz` fails when the data directory's file system has less free space, bytes.
    #[arg(long, env = "CARDIOFUSE_MIN_FREE_DISK_BYTES", default_value_t = 1 << 30)]
    pub min_free_disk_bytes: u64,

    /// On SIGTERM/Ctrl-C, how long running jobs may finish before they are released to the queue, ms.
    #[arg(long, env = "CARDIOFUSE_SHUTDOWN_GRACE_MS", default_value_t = 20_000)]
    pub shutdown_grace_ms: u64,

    /// A connection must deliver a whole request head within this time, ms; hyper
    /// starts the same timer when a kept-alive connection waits for its next
    /// request, so it is also the idle timeout (slowloris clients are closed).
    #[arg(
        long,
        env = "CARDIOFUSE_HEADER_READ_TIMEOUT_MS",
        default_value_t = 10_000
    )]
    pub header_read_timeout_ms: u64,

    /// Longest time one request (body upload and handler) may take, ms; then 408.
    #[arg(
        long,
        env = "CARDIOFUSE_REQUEST_TIMEOUT_MS",
        default_value_t = 1_800_000
    )]
    pub request_timeout_ms: u64,

    /// Slowest accepted request body, bytes per second averaged over each
    /// `--body-rate-window-ms`; slower bodies end in 408 (0 disables).
    #[arg(long, env = "CARDIOFUSE_MIN_BODY_RATE", default_value_t = 4_096)]
    pub min_body_rate: u64,

    /// Window over which the body rate is measured, ms.
    #[arg(long, env = "CARDIOFUSE_BODY_RATE_WINDOW_MS", default_value_t = 10_000)]
    pub body_rate_window_ms: u64,

    /// Most open client connections; more are answered 503 and closed at once.
    #[arg(long, env = "CARDIOFUSE_MAX_CONNECTIONS", default_value_t = 512)]
    pub max_connections: usize,

    /// On shutdown, how long open connections may finish their request before they are cut, ms.
    #[arg(long, env = "CARDIOFUSE_SHUTDOWN_DRAIN_MS", default_value_t = 10_000)]
    pub shutdown_drain_ms: u64,

    /// Uploads decoded at once (each may hold `--max-decompressed-bytes` plus
    /// four bytes per voxel of `--max-voxels`); a full gate answers 503 with Retry-After.
    #[arg(long, env = "CARDIOFUSE_DECODE_SLOTS", default_value_t = 2)]
    pub decode_slots: usize,

    /// Memory the decode slots may use together, bytes; the server refuses to
    /// start when `--decode-slots` × the per-upload decode budget exceeds it.
    #[arg(long, env = "CARDIOFUSE_DECODE_MEMORY_BUDGET_BYTES", default_value_t = 12 << 30)]
    pub decode_memory_budget_bytes: u64,

    /// Largest header block of one multipart part, bytes; more is 400.
    #[arg(long, env = "CARDIOFUSE_MAX_PART_HEADER_BYTES", default_value_t = 8 << 10)]
    pub max_part_header_bytes: usize,

    /// Free space kept on the data directory's file system: an upload whose
    /// Content-Length would eat into it is refused with 507 before it is read, bytes.
    #[arg(long, env = "CARDIOFUSE_DISK_RESERVE_BYTES", default_value_t = 256 << 20)]
    pub disk_reserve_bytes: u64,

    /// Longest wall-clock time one job attempt may run before it fails with
    /// `urn:cardiofuse:problem:deadline-exceeded` (its lease is no longer renewed), ms.
    #[arg(long, env = "CARDIOFUSE_JOB_DEADLINE_MS", default_value_t = 3_600_000)]
    pub job_deadline_ms: u64,

    /// How often staged uploads and row-less study directories older than
    /// `--request-timeout-ms` plus this interval are removed, ms.
    #[arg(
        long,
        env = "CARDIOFUSE_ORPHAN_SWEEP_INTERVAL_MS",
        default_value_t = 600_000
    )]
    pub orphan_sweep_interval_ms: u64,

    /// Server-sent event streams open at once; more are 503.
    #[arg(long, env = "CARDIOFUSE_MAX_EVENT_STREAMS", default_value_t = 64)]
    pub max_event_streams: usize,

    /// Longest life of one server-sent event stream, ms; the client reconnects.
    #[arg(
        long,
        env = "CARDIOFUSE_EVENT_STREAM_MAX_MS",
        default_value_t = 600_000
    )]
    pub event_stream_max_ms: u64,

    /// ONNX Runtime library (`libonnxruntime.so`) for the segmentation U-Nets;
    /// default: `ORT_DYLIB_PATH`, else the one `scripts/setup.sh` installs in `./.venv`.
    #[arg(long, env = "ORT_DYLIB_PATH")]
    pub ort_dylib_path: Option<PathBuf>,

    /// Model card of the CTA LV/RV U-Net (the model file sits beside it; its sha256 is checked at start).
    #[arg(
        long,
        env = "CARDIOFUSE_CTA_MODEL_CARD",
        default_value = "models/cta_unet.json"
    )]
    pub cta_model_card: PathBuf,

    /// Model card of the SPECT polar LV U-Net.
    #[arg(
        long,
        env = "CARDIOFUSE_SPECT_MODEL_CARD",
        default_value = "models/spect_unet.json"
    )]
    pub spect_model_card: PathBuf,

    /// ONNX Runtime intra-op threads per inference session; 0 = compute threads / concurrent jobs.
    #[arg(long, env = "CARDIOFUSE_MODEL_THREADS", default_value_t = 0)]
    pub model_threads: usize,

    /// Log line format.
    #[arg(long, env = "CARDIOFUSE_LOG_FORMAT", value_enum, default_value_t = LogFormat::Pretty)]
    pub log_format: LogFormat,

    /// A DICOMweb server to pull studies from: `NAME=URL [profile=orthanc|dcm4chee]
    /// [auth=basic|bearer user=U secret-file=PATH|secret-env=VAR] [timeout-ms=N]
    /// [retries=N]` (repeatable; `;`-separated in the environment; docs/pacs.md).
    #[arg(long = "pacs", env = "CARDIOFUSE_PACS", value_delimiter = ';')]
    pub pacs: Vec<String>,

    /// A browser origin (`https://host[:port]`, exact, no wildcard) whose pages may
    /// call the API (CORS); repeatable, `,`-separated in the environment. None: CORS off.
    #[arg(
        long = "cors-origin",
        env = "CARDIOFUSE_CORS_ORIGIN",
        value_delimiter = ','
    )]
    pub cors_origin: Vec<String>,
    /// Authentication, tenants, the audit trail and raw-input retention (docs/security.md).
    #[command(flatten)]
    pub auth: crate::auth::AuthSettings,

    /// Per-tenant quotas (docs/security.md).
    #[command(flatten)]
    pub quotas: crate::auth::quota::QuotaSettings,
}

/// A setting combination that cannot work; the message names the flags.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("invalid configuration: {0}")]
pub struct ConfigError(pub String);

impl Config {
    /// The embedded defaults with a given data directory and bind address.
    pub fn with_data_dir(data_dir: impl Into<PathBuf>, bind: SocketAddr) -> Self {
        use clap::FromArgMatches;
        let cmd = <Self as Args>::augment_args(clap::Command::new("defaults"));
        // parsing an empty command line cannot fail: every field has a default
        let matches = cmd
            .no_binary_name(true)
            .get_matches_from(Vec::<String>::new());
        let mut cfg = Self::from_arg_matches(&matches).expect("defaults parse");
        cfg.data_dir = data_dir.into();
        cfg.bind = bind;
        cfg
    }

    /// The database file actually used.
    pub fn database_path(&self) -> PathBuf {
        self.database
            .clone()
            .unwrap_or_else(|| self.data_dir.join("cardiofuse.db"))
    }

    /// Lease duration.
    pub fn lease(&self) -> Duration {
        Duration::from_millis(self.lease_ms)
    }

    /// Heartbeat interval.
    pub fn heartbeat(&self) -> Duration {
        Duration::from_millis(self.heartbeat_ms)
    }

    /// Delay before attempt `attempts + 1` after `attempts` failed ones.
    pub fn retry_backoff(&self, attempts: u32) -> Duration {
        let factor = 1u64 << attempts.saturating_sub(1).min(20);
        Duration::from_millis(
            self.retry_backoff_ms
                .saturating_mul(factor)
                .min(self.retry_backoff_max_ms),
        )
    }

    /// The segmentation models' settings: one session set per concurrent job,
    /// threads shared out so sessions × threads fits the compute pool.
    pub fn models(&self) -> crate::segmentation::ModelsConfig {
        let sessions = self.max_concurrent_jobs.max(1);
        let cores = if self.compute_threads > 0 {
            self.compute_threads
        } else {
            std::thread::available_parallelism().map_or(1, |n| n.get())
        };
        let threads = if self.model_threads > 0 {
            self.model_threads
        } else {
            (cores / sessions).max(1)
        };
        crate::segmentation::ModelsConfig {
            ort_dylib_path: self.ort_dylib_path.clone(),
            cta_card: self.cta_model_card.clone(),
            spect_card: self.spect_model_card.clone(),
            intra_threads: threads,
            sessions,
            ..crate::segmentation::ModelsConfig::default()
        }
    }

    /// The most memory one upload's decode may hold: every byte read or
    /// inflated (charged to `--max-decompressed-bytes`) plus the `f32` volume
    /// (`--max-voxels` × 4).
    pub fn decode_budget_per_upload(&self) -> u64 {
        self.max_decompressed_bytes
            .saturating_add(self.max_voxels.saturating_mul(4))
    }

    /// The `--pacs` servers, secrets read.
    ///
    /// # Errors
    /// [`ConfigError`] naming the `--pacs` value and option to change.
    pub fn pacs_endpoints(&self) -> Result<Vec<pacs::PacsEndpoint>, ConfigError> {
        pacs::parse_endpoints(&self.pacs).map_err(|e| ConfigError(e.to_string()))
    }

    /// Checks the combinations clap cannot.
    ///
    /// # Errors
    /// [`ConfigError`] naming the flags to change.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.heartbeat_ms == 0 || self.heartbeat_ms >= self.lease_ms {
            return Err(ConfigError(format!(
                "--heartbeat-ms ({}) must be positive and below --lease-ms ({})",
                self.heartbeat_ms, self.lease_ms
            )));
        }
        if self.max_attempts == 0 {
            return Err(ConfigError("--max-attempts must be at least 1".into()));
        }
        if self.poll_ms == 0 {
            return Err(ConfigError("--poll-ms must be positive".into()));
        }
        if self.max_upload_files == 0 {
            return Err(ConfigError("--max-upload-files must be at least 1".into()));
        }
        for (flag, v) in [
            ("--header-read-timeout-ms", self.header_read_timeout_ms),
            ("--request-timeout-ms", self.request_timeout_ms),
            ("--body-rate-window-ms", self.body_rate_window_ms),
            ("--shutdown-drain-ms", self.shutdown_drain_ms),
            ("--job-deadline-ms", self.job_deadline_ms),
            ("--event-stream-max-ms", self.event_stream_max_ms),
            ("--orphan-sweep-interval-ms", self.orphan_sweep_interval_ms),
        ] {
            if v == 0 {
                return Err(ConfigError(format!("{flag} must be positive")));
            }
        }
        if self.max_connections == 0 || self.decode_slots == 0 || self.max_event_streams == 0 {
            return Err(ConfigError(
                "--max-connections, --decode-slots and --max-event-streams must be at least 1"
                    .into(),
            ));
        }
        let per_upload = self.decode_budget_per_upload();
        let needed = per_upload.saturating_mul(self.decode_slots as u64);
        if needed > self.decode_memory_budget_bytes {
            return Err(ConfigError(format!(
                "--decode-slots ({}) x the per-upload decode budget ({per_upload} bytes: \
                 --max-decompressed-bytes {} + 4 x --max-voxels {}) = {needed} bytes exceeds \
                 --decode-memory-budget-bytes ({}); lower the slots or the limits, or raise the budget",
                self.decode_slots,
                self.max_decompressed_bytes,
                self.max_voxels,
                self.decode_memory_budget_bytes
            )));
        }
        self.pacs_endpoints()?;
        crate::service::ui::cors_layer(&self.cors_origin)
            .map_err(|e| ConfigError(e.to_string()))?;
        self.auth.validate(self.bind).map_err(ConfigError)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_match_the_documented_ones_and_validate() {
        let cfg = Config::with_data_dir("./data", "127.0.0.1:8080".parse().unwrap());
        assert_eq!(cfg.database_path(), PathBuf::from("./data/cardiofuse.db"));
        assert_eq!(cfg.max_attempts, 3);
        cfg.validate().unwrap();
    }

    #[test]
    fn backoff_doubles_per_attempt_up_to_the_cap() {
        let mut cfg = Config::with_data_dir("d", "127.0.0.1:0".parse().unwrap());
        cfg.retry_backoff_ms = 100;
        cfg.retry_backoff_max_ms = 350;
        assert_eq!(cfg.retry_backoff(1), Duration::from_millis(100));
        assert_eq!(cfg.retry_backoff(2), Duration::from_millis(200));
        assert_eq!(cfg.retry_backoff(3), Duration::from_millis(350));
        assert_eq!(cfg.retry_backoff(60), Duration::from_millis(350));
    }

    #[test]
    fn decode_slots_that_do_not_fit_the_memory_budget_are_refused_naming_the_flags() {
        let mut cfg = Config::with_data_dir("d", "127.0.0.1:0".parse().unwrap());
        cfg.max_decompressed_bytes = 1 << 30;
        cfg.max_voxels = 1 << 20;
        let per_upload = (1u64 << 30) + (4 << 20);
        cfg.decode_slots = 3;
        cfg.decode_memory_budget_bytes = 3 * per_upload;
        cfg.validate().unwrap();
        cfg.decode_memory_budget_bytes = 3 * per_upload - 1;
        let err = cfg.validate().unwrap_err().to_string();
        assert!(err.contains("--decode-slots (3)"), "{err}");
        assert!(err.contains("--decode-memory-budget-bytes"), "{err}");
    }

    #[test]
    fn zero_timeouts_are_refused() {
        let mut cfg = Config::with_data_dir("d", "127.0.0.1:0".parse().unwrap());
        cfg.header_read_timeout_ms = 0;
        assert!(cfg
            .validate()
            .unwrap_err()
            .to_string()
            .contains("--header-read-timeout-ms"));
    }

    #[test]
    fn no_auth_off_loopback_refuses_to_start_unless_insecure() {
        let mut cfg = Config::with_data_dir("d", "0.0.0.0:8080".parse().unwrap());
        let e = cfg.validate().unwrap_err();
        assert!(e.0.contains("--insecure-allow-no-auth"), "{e}");
        cfg.auth.insecure_allow_no_auth = true;
        cfg.validate().unwrap();
        cfg.auth.insecure_allow_no_auth = false;
        cfg.auth.mode = crate::auth::AuthMode::Static;
        cfg.validate().unwrap();
        cfg.auth.mode = crate::auth::AuthMode::Oidc;
        assert!(cfg.validate().is_err(), "oidc needs issuer and audience");
    }

    #[test]
    fn heartbeat_not_below_lease_is_rejected() {
        let mut cfg = Config::with_data_dir("d", "127.0.0.1:0".parse().unwrap());
        cfg.heartbeat_ms = cfg.lease_ms;
        assert!(cfg.validate().is_err());
    }
}
