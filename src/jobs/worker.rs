//! The dispatcher and attempt supervisor.
//!
//! A tokio task (the dispatcher) reclaims expired leases, claims due jobs up
//! to the concurrency limit and, for each, spawns a supervisor task. The
//! supervisor hands the pipeline to the dedicated rayon pool, then only
//! awaits: progress messages (written to the database, throttled), lease
//! heartbeats (which also carry cancel requests), the shutdown signal, and
//! the result. Tokio threads never run compute; file hashing and renames run
//! on the blocking pool.

use super::problem;
use super::runner::JobRunner;
use super::JobState;
use crate::cancel::CancelFlag;
use crate::config::Config;
use crate::imaging::LoadOptions;
use crate::pipeline::qa::ReviewReason;
use crate::pipeline::{JobSpec, PipelineError, PipelineOutput, PipelineRequest, Progress};
use crate::store::artifacts::ArtifactRecord;
use crate::store::blobs::{fsync_dir, sha256_file};
use crate::store::clock::now_ms;
use crate::store::jobs::{AttemptEnd, Heartbeat, JobMetric, JobRecord, Lease};
use crate::store::{Store, StoreError};
use crate::telemetry::prometheus::Registry;
use std::collections::HashMap;
use std::panic::AssertUnwindSafe;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::{broadcast, mpsc, oneshot, Notify, Semaphore};
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;
use tracing::Instrument;
use uuid::Uuid;

/// Progress is written to the database at most this often per job, unless the stage changes.
const PROGRESS_WRITE_INTERVAL: Duration = Duration::from_millis(250);
/// After the grace period, how long released attempts get to notice the cancel flag.
const RELEASE_WAIT: Duration = Duration::from_secs(10);

/// Why a running attempt's cancel flag was raised.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum StopReason {
    /// The user asked (`POST /v1/jobs/{id}/cancel`).
    User,
    /// The process is shutting down: hand the job back.
    Shutdown,
    /// Another worker holds the lease now: write nothing.
    LeaseLost,
    /// The attempt ran past `--job-deadline-ms`: the job fails.
    Deadline,
}

/// A running attempt as the process sees it.
#[derive(Debug)]
struct Running {
    cancel: CancelFlag,
    reason: Mutex<Option<StopReason>>,
}

impl Running {
    fn stop(&self, reason: StopReason) {
        let mut r = self.reason.lock().unwrap_or_else(|e| e.into_inner());
        r.get_or_insert(reason);
        self.cancel.cancel();
    }

    fn reason(&self) -> Option<StopReason> {
        *self.reason.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// The job system of one process: queue access, workers and change notifications.
pub struct JobSystem {
    store: Store,
    config: Arc<Config>,
    runner: Arc<dyn JobRunner>,
    pool: Arc<rayon::ThreadPool>,
    worker_id: String,
    wake: Notify,
    changes: broadcast::Sender<Uuid>,
    metrics: Arc<Registry>,
    running: Mutex<HashMap<Uuid, Arc<Running>>>,
    stop_claiming: CancellationToken,
    release_running: CancellationToken,
    slots: Arc<Semaphore>,
}

impl std::fmt::Debug for JobSystem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("JobSystem")
            .field("worker_id", &self.worker_id)
            .finish_non_exhaustive()
    }
}

/// The compute pool could not be created.
#[derive(Debug, thiserror::Error)]
#[error("could not start the compute pool: {0}")]
pub struct PoolError(#[from] rayon::ThreadPoolBuildError);

impl JobSystem {
    /// Creates the job system and, when `max_concurrent_jobs > 0`, starts its dispatcher.
    ///
    /// # Errors
    /// [`PoolError`] when the rayon pool cannot start.
    pub fn start(
        store: Store,
        config: Arc<Config>,
        runner: Arc<dyn JobRunner>,
        metrics: Arc<Registry>,
    ) -> Result<(Arc<Self>, Option<JoinHandle<()>>), PoolError> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(config.compute_threads)
            .thread_name(|i| format!("cardiofuse-compute-{i}"))
            .build()?;
        let (changes, _) = broadcast::channel(256);
        let system = Arc::new(JobSystem {
            store,
            runner,
            pool: Arc::new(pool),
            worker_id: format!("worker-{}", Uuid::now_v7()),
            wake: Notify::new(),
            changes,
            metrics,
            running: Mutex::new(HashMap::new()),
            stop_claiming: CancellationToken::new(),
            release_running: CancellationToken::new(),
            slots: Arc::new(Semaphore::new(config.max_concurrent_jobs)),
            config,
        });
        let dispatcher = (system.config.max_concurrent_jobs > 0).then(|| {
            let s = Arc::clone(&system);
            tokio::spawn(async move { s.dispatch().await })
        });
        Ok((system, dispatcher))
    }

    /// This process's lease owner id.
    pub fn worker_id(&self) -> &str {
        &self.worker_id
    }

    /// Subscribes to "job changed" notifications (the id of the job).
    pub fn subscribe(&self) -> broadcast::Receiver<Uuid> {
        self.changes.subscribe()
    }

    /// Tells the dispatcher new work is queued.
    pub fn job_submitted(&self, id: Uuid) {
        self.wake.notify_one();
        let _ = self.changes.send(id);
    }

    /// Tells this process a cancel was recorded for `id`; a local attempt stops now
    /// (other processes notice at their next heartbeat).
    pub fn cancel_requested(&self, id: Uuid) {
        if let Some(r) = self.running_attempt(id) {
            r.stop(StopReason::User);
        }
        let _ = self.changes.send(id);
    }

    fn running_attempt(&self, id: Uuid) -> Option<Arc<Running>> {
        self.running
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(&id)
            .cloned()
    }

    fn running_count(&self) -> usize {
        self.running.lock().unwrap_or_else(|e| e.into_inner()).len()
    }

    /// Stops claiming, lets running attempts finish for `grace`, then releases
    /// the rest to the queue (their attempt not counted) and waits for them.
    pub async fn shutdown(&self, grace: Duration) {
        self.stop_claiming.cancel();
        let deadline = Instant::now() + grace;
        while self.running_count() > 0 && Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        if self.running_count() > 0 {
            tracing::info!(
                jobs = self.running_count(),
                "grace period over; releasing running jobs"
            );
            self.release_running.cancel();
            let running: Vec<Arc<Running>> = self
                .running
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .values()
                .cloned()
                .collect();
            for r in running {
                r.stop(StopReason::Shutdown);
            }
            let deadline = Instant::now() + RELEASE_WAIT;
            while self.running_count() > 0 && Instant::now() < deadline {
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            if self.running_count() > 0 {
                tracing::warn!(
                    jobs = self.running_count(),
                    "attempts did not stop in time; their leases will expire and be reclaimed"
                );
            }
        }
    }

    async fn dispatch(self: Arc<Self>) {
        let poll = Duration::from_millis(self.config.poll_ms);
        tracing::info!(worker = %self.worker_id, slots = self.config.max_concurrent_jobs, "dispatcher started");
        loop {
            if self.stop_claiming.is_cancelled() {
                break;
            }
            if let Err(e) = self.reclaim().await {
                tracing::error!(error = %e, "reclaiming expired leases failed");
            }
            let mut claimed = false;
            if let Ok(permit) = Arc::clone(&self.slots).try_acquire_owned() {
                match self
                    .store
                    .claim_next(
                        &self.worker_id,
                        now_ms(),
                        self.config.lease_ms as i64,
                        self.config.quotas.quota_running_jobs,
                    )
                    .await
                {
                    Ok(Some((job, lease))) => {
                        claimed = true;
                        let s = Arc::clone(&self);
                        let span =
                            tracing::info_span!("job", job = %job.id, attempt = lease.attempt);
                        tokio::spawn(
                            async move {
                                s.supervise(job, lease).await;
                                drop(permit);
                                s.wake.notify_one();
                            }
                            .instrument(span),
                        );
                    }
                    Ok(None) => {}
                    Err(e) => tracing::error!(error = %e, "claiming a job failed"),
                }
            }
            if claimed {
                continue;
            }
            tokio::select! {
                _ = self.wake.notified() => {}
                _ = tokio::time::sleep(poll) => {}
                _ = self.stop_claiming.cancelled() => break,
            }
        }
        tracing::info!(worker = %self.worker_id, "dispatcher stopped claiming");
    }

    async fn reclaim(&self) -> Result<(), StoreError> {
        let cfg = Arc::clone(&self.config);
        let touched = self
            .store
            .reclaim_expired(now_ms(), move |attempts| {
                cfg.retry_backoff(attempts).as_millis() as i64
            })
            .await?;
        for (id, state) in touched {
            tracing::warn!(job = %id, state = state.as_str(), "reclaimed a job whose lease expired");
            self.metrics.observe_job_outcome("lease_expired");
            let _ = self.changes.send(id);
        }
        Ok(())
    }

    /// Runs one claimed attempt to its recorded end.
    async fn supervise(&self, job: JobRecord, lease: Lease) {
        let id = job.id;
        let running = Arc::new(Running {
            cancel: CancelFlag::new(),
            reason: Mutex::new(None),
        });
        self.running
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(id, Arc::clone(&running));
        if job.cancel_requested {
            running.stop(StopReason::User);
        }
        let _ = self.changes.send(id);
        tracing::info!("attempt started");

        let end = self.run_attempt(&job, &lease, &running).await;
        let released = matches!(end, Some(AttemptEnd::Released));
        // the QA flags are counted once the success is recorded
        let flagged: Option<Vec<ReviewReason>> = match &end {
            Some(AttemptEnd::Succeeded {
                review: Some(r), ..
            }) => Some(
                r["review_reasons"]
                    .as_array()
                    .into_iter()
                    .flatten()
                    .filter_map(|v| v.as_str().and_then(ReviewReason::from_name))
                    .collect(),
            ),
            _ => None,
        };
        let mut outcome = "lease_lost";
        if let Some(end) = end {
            match self.store.finish_attempt(&lease, end, now_ms()).await {
                Ok(Some(state)) => {
                    tracing::info!(state = state.as_str(), "attempt ended");
                    outcome = match state {
                        JobState::Queued if released => "released",
                        JobState::Queued => "retried",
                        s => s.as_str(),
                    };
                }
                Ok(None) => tracing::warn!("lease lost before the outcome was recorded"),
                Err(e) => {
                    outcome = "unrecorded";
                    tracing::error!(error = %e, "recording the outcome failed; the lease will expire and the job be retried")
                }
            }
        }
        self.metrics.observe_job_outcome(outcome);
        if let (Some(reasons), "succeeded") = (&flagged, outcome) {
            self.metrics.observe_review(reasons);
        }
        if outcome != "succeeded" {
            let work = self.store.layout().job_work_dir(id, lease.attempt);
            let _ = tokio::task::spawn_blocking(move || std::fs::remove_dir_all(work)).await;
        }
        self.running
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .remove(&id);
        let _ = self.changes.send(id);
    }

    /// Runs the pipeline and decides how the attempt ends (`None`: lease lost, record nothing).
    async fn run_attempt(
        &self,
        job: &JobRecord,
        lease: &Lease,
        running: &Arc<Running>,
    ) -> Option<AttemptEnd> {
        let layout = self.store.layout().clone();
        let work_dir = layout.job_work_dir(job.id, lease.attempt);
        let prepared = {
            let dir = work_dir.clone();
            tokio::task::spawn_blocking(move || {
                // earlier attempts' scratch belongs to dead or finished workers: the lease is ours
                if let Some(job_dir) = dir.parent().filter(|d| d.exists()) {
                    for entry in std::fs::read_dir(job_dir)? {
                        let entry = entry?;
                        if entry.file_name().to_string_lossy().starts_with("work-") {
                            std::fs::remove_dir_all(entry.path())?;
                        }
                    }
                }
                std::fs::create_dir_all(&dir)
            })
            .await
        };
        if let Err(e) = prepared.map_err(std::io::Error::other).and_then(|r| r) {
            tracing::error!(job = %job.id, error = %e, "cannot create the work directory");
            return Some(self.retry(
                lease,
                problem::from_pipeline_error(
                    &PipelineError::Output {
                        name: "work directory".into(),
                        source: e,
                    },
                    None,
                ),
            ));
        }
        // the spec was checked at submission; reading it back runs the same parse
        let options = match serde_json::from_value::<JobSpec>(job.request["options"].clone()) {
            Ok(o) => o,
            Err(e) => {
                return Some(AttemptEnd::Failed {
                    error: problem::problem(
                        "invalid-request",
                        "Invalid job request",
                        422,
                        &format!("the stored job options do not parse: {e}"),
                    ),
                })
            }
        };
        let request = PipelineRequest {
            cta_volume: layout.study_volume(job.cta_study_id),
            spect_volume: layout.study_volume(job.spect_study_id),
            options,
            output_dir: work_dir.clone(),
            job_id: job.id.to_string(),
            load_options: LoadOptions {
                max_voxels: self.config.max_voxels,
                max_decompressed_bytes: self.config.max_decompressed_bytes,
                ..LoadOptions::default()
            },
        };

        let (progress_tx, mut progress_rx) = mpsc::unbounded_channel::<(String, f64)>();
        let (done_tx, mut done_rx) = oneshot::channel();
        let runner = Arc::clone(&self.runner);
        let cancel = running.cancel.clone();
        self.pool.spawn(move || {
            let progress = ChannelProgress(progress_tx);
            let result = std::panic::catch_unwind(AssertUnwindSafe(|| {
                runner.run(&request, &progress, &cancel)
            }));
            let _ = done_tx.send(result);
        });

        let mut heartbeat = tokio::time::interval(self.config.heartbeat());
        heartbeat.tick().await;
        let deadline = tokio::time::sleep(Duration::from_millis(self.config.job_deadline_ms));
        tokio::pin!(deadline);
        let mut stage: Option<String> = None;
        let mut last_write = Instant::now() - PROGRESS_WRITE_INTERVAL;
        let mut pending: Option<(String, f64)> = None;
        let result = loop {
            // biased: queued progress is recorded before the result, so every stage shows up
            tokio::select! {
                biased;
                Some((s, fraction)) = progress_rx.recv() => {
                    let changed = stage.as_deref() != Some(s.as_str());
                    if changed || last_write.elapsed() >= PROGRESS_WRITE_INTERVAL {
                        let msg = if changed { format!("stage {s} started") } else { format!("stage {s}") };
                        stage = Some(s.clone());
                        pending = None;
                        last_write = Instant::now();
                        self.write_progress(lease, &s, fraction, &msg, running).await;
                    } else {
                        pending = Some((s, fraction));
                    }
                }
                _ = heartbeat.tick() => {
                    if let Some((s, f)) = pending.take() {
                        self.write_progress(lease, &s, f, &format!("stage {s}"), running).await;
                        last_write = Instant::now();
                    }
                    // past its deadline the attempt keeps no claim: if it ignores
                    // the cancel flag, its lease expires like a dead worker's
                    if running.reason() == Some(StopReason::Deadline) {
                        continue;
                    }
                    match self.store.heartbeat(lease, now_ms(), self.config.lease_ms as i64).await {
                        Ok(Heartbeat::Renewed { cancel_requested: true }) => running.stop(StopReason::User),
                        Ok(Heartbeat::Renewed { .. }) => {}
                        Ok(Heartbeat::Lost) => running.stop(StopReason::LeaseLost),
                        Err(e) => tracing::error!(job = %job.id, error = %e, "lease renewal failed"),
                    }
                }
                _ = self.release_running.cancelled(), if running.reason().is_none() => {
                    running.stop(StopReason::Shutdown);
                }
                _ = &mut deadline, if running.reason().is_none() => {
                    tracing::warn!(job = %job.id, stage = stage.as_deref(), deadline_ms = self.config.job_deadline_ms, "job deadline exceeded; stopping it");
                    running.stop(StopReason::Deadline);
                }
                r = &mut done_rx => break r,
            }
        };
        let stage = stage.as_deref();
        match result {
            Err(_) => {
                // the compute closure never drops the sender without sending
                tracing::error!(job = %job.id, "compute task vanished");
                Some(self.retry(lease, problem::panicked(stage)))
            }
            Ok(Err(panic)) => {
                let msg = panic
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_default();
                tracing::error!(job = %job.id, stage, panic = %msg, "pipeline panicked");
                Some(self.retry(lease, problem::panicked(stage)))
            }
            Ok(Ok(Err(PipelineError::Cancelled))) => match running.reason() {
                Some(StopReason::LeaseLost) => None,
                Some(StopReason::Shutdown) => Some(AttemptEnd::Released),
                Some(StopReason::Deadline) => Some(AttemptEnd::Failed {
                    error: problem::deadline_exceeded(self.config.job_deadline_ms, stage),
                }),
                _ => Some(AttemptEnd::Cancelled),
            },
            Ok(Ok(Err(e))) => {
                if running.reason() == Some(StopReason::LeaseLost) {
                    return None;
                }
                tracing::warn!(job = %job.id, stage, error = %e, retryable = e.is_retryable(), "pipeline failed");
                let error = problem::from_pipeline_error(&e, stage);
                Some(if e.is_retryable() {
                    self.retry(lease, error)
                } else {
                    AttemptEnd::Failed { error }
                })
            }
            Ok(Ok(Ok(output))) => {
                if running.reason() == Some(StopReason::LeaseLost) {
                    return None;
                }
                if let Ok(Heartbeat::Lost) = self
                    .store
                    .heartbeat(lease, now_ms(), self.config.lease_ms as i64)
                    .await
                {
                    return None;
                }
                for (name, seconds) in &output.stage_seconds {
                    self.metrics.observe_stage(name, *seconds);
                }
                let artifacts_dir = layout.job_artifacts_dir(job.id);
                let mut publishing = tokio::task::spawn_blocking(move || {
                    publish(&output, &work_dir, &artifacts_dir).map(|a| (a, output))
                });
                // hashing and fsyncing large results takes a while: keep the lease
                let published = loop {
                    tokio::select! {
                        r = &mut publishing => break r,
                        _ = heartbeat.tick() => {
                            if let Err(e) = self.store.heartbeat(lease, now_ms(), self.config.lease_ms as i64).await {
                                tracing::error!(job = %job.id, error = %e, "lease renewal failed while publishing");
                            }
                        }
                    }
                };
                let published = published.map_err(std::io::Error::other).and_then(|r| r);
                match published {
                    Ok((artifacts, output)) => Some(AttemptEnd::Succeeded {
                        artifacts,
                        review: output
                            .review
                            .as_ref()
                            .and_then(|r| serde_json::to_value(r).ok()),
                        metrics: output
                            .metrics
                            .into_iter()
                            .map(|m| JobMetric {
                                name: m.name,
                                value: m.value,
                                unit: m.unit,
                            })
                            .collect(),
                    }),
                    Err(e) => {
                        tracing::error!(job = %job.id, error = %e, "publishing artifacts failed");
                        Some(self.retry(
                            lease,
                            problem::from_pipeline_error(
                                &PipelineError::Output {
                                    name: "artifacts".into(),
                                    source: e,
                                },
                                Some("publish"),
                            ),
                        ))
                    }
                }
            }
        }
    }

    fn retry(&self, lease: &Lease, error: serde_json::Value) -> AttemptEnd {
        AttemptEnd::Retry {
            error,
            run_at: now_ms() + self.config.retry_backoff(lease.attempt).as_millis() as i64,
        }
    }

    async fn write_progress(
        &self,
        lease: &Lease,
        stage: &str,
        fraction: f64,
        message: &str,
        running: &Running,
    ) {
        match self
            .store
            .record_progress(lease, stage, fraction, message, now_ms())
            .await
        {
            Ok(true) => {
                let _ = self.changes.send(lease.job_id);
            }
            Ok(false) => running.stop(StopReason::LeaseLost),
            Err(e) => tracing::error!(job = %lease.job_id, error = %e, "recording progress failed"),
        }
    }
}

/// Hashes and fsyncs the attempt's files, then renames the work directory to
/// the artifacts directory (replacing a leftover from a crashed attempt).
fn publish(
    output: &PipelineOutput,
    work_dir: &Path,
    artifacts_dir: &Path,
) -> std::io::Result<Vec<ArtifactRecord>> {
    let mut records = Vec::with_capacity(output.artifacts.len());
    for a in &output.artifacts {
        let path = work_dir.join(&a.name);
        std::fs::File::open(&path)?.sync_all()?;
        let (bytes, sha256) = sha256_file(&path)?;
        records.push(ArtifactRecord {
            name: a.name.clone(),
            media_type: a.media_type.clone(),
            bytes,
            sha256,
            created_at: now_ms(),
        });
    }
    fsync_dir(work_dir)?;
    if artifacts_dir.exists() {
        std::fs::remove_dir_all(artifacts_dir)?;
    }
    std::fs::rename(work_dir, artifacts_dir)?;
    if let Some(parent) = artifacts_dir.parent() {
        fsync_dir(parent)?;
    }
    Ok(records)
}

/// Forwards pipeline progress to the supervisor without blocking the compute thread.
struct ChannelProgress(mpsc::UnboundedSender<(String, f64)>);

impl Progress for ChannelProgress {
    fn update(&self, stage: &str, fraction: f64) {
        let _ = self.0.send((stage.to_owned(), fraction));
    }
}
