//! The `jobs`, `job_events` and `job_metrics` tables: the durable queue.
//!
//! Every transition is one `BEGIN IMMEDIATE` transaction that checks the
//! current state (and, for a running job, that the caller still holds the
//! lease for this attempt), so a worker that lost its lease cannot overwrite
//! the work of the worker that reclaimed it.

use super::artifacts::ArtifactRecord;
use super::studies::Modality;
use super::JobState;
use super::{from_json, Store, StoreError};
use sqlx::{Sqlite, Transaction};
use uuid::Uuid;

/// A stored job.
#[derive(Debug, Clone, PartialEq)]
pub struct JobRecord {
    /// UUIDv7.
    pub id: Uuid,
    /// Fixed image.
    pub cta_study_id: Uuid,
    /// Moving image.
    pub spect_study_id: Uuid,
    /// The normalised job body.
    pub request: serde_json::Value,
    /// SHA-256 of the canonical request JSON (idempotency comparison).
    pub request_sha256: String,
    /// Client-chosen key, unique within the tenant.
    pub idempotency_key: Option<String>,
    /// The tenant it belongs to (and with it its artifacts and delivery).
    pub tenant: String,
    /// Lifecycle state.
    pub state: JobState,
    /// Stage now (or last) running.
    pub stage: Option<String>,
    /// 0–1 over the whole pipeline.
    pub progress: f64,
    /// Attempts started so far.
    pub attempts: u32,
    /// Attempts allowed.
    pub max_attempts: u32,
    /// Earliest claim time, Unix ms.
    pub run_at: i64,
    /// Worker holding the lease while running.
    pub lease_owner: Option<String>,
    /// Lease expiry, Unix ms.
    pub lease_expires_at: Option<i64>,
    /// A cancel was asked for.
    pub cancel_requested: bool,
    /// Problem object of a failed job.
    pub error: Option<serde_json::Value>,
    /// Unix ms.
    pub created_at: i64,
    /// First claim, Unix ms.
    pub started_at: Option<i64>,
    /// Terminal transition, Unix ms.
    pub finished_at: Option<i64>,
    /// Last change, Unix ms.
    pub updated_at: i64,
    /// QA verdict of a succeeded automatic job (`{needs_review, review_reasons, confidence}`).
    pub review: Option<serde_json::Value>,
}

#[derive(sqlx::FromRow)]
struct JobRow {
    id: String,
    cta_study_id: String,
    spect_study_id: String,
    request: String,
    request_sha256: String,
    idempotency_key: Option<String>,
    state: String,
    stage: Option<String>,
    progress: f64,
    attempts: i64,
    max_attempts: i64,
    run_at: i64,
    lease_owner: Option<String>,
    lease_expires_at: Option<i64>,
    cancel_requested: i64,
    error: Option<String>,
    created_at: i64,
    started_at: Option<i64>,
    finished_at: Option<i64>,
    updated_at: i64,
    review: Option<String>,
    tenant: String,
}

fn uuid_column(name: &str, s: &str) -> Result<Uuid, StoreError> {
    Uuid::parse_str(s).map_err(|e| StoreError::Malformed(format!("{name}: {e}")))
}

impl TryFrom<JobRow> for JobRecord {
    type Error = StoreError;
    fn try_from(r: JobRow) -> Result<Self, StoreError> {
        Ok(JobRecord {
            id: uuid_column("id", &r.id)?,
            cta_study_id: uuid_column("cta_study_id", &r.cta_study_id)?,
            spect_study_id: uuid_column("spect_study_id", &r.spect_study_id)?,
            request: from_json("request", &r.request)?,
            request_sha256: r.request_sha256,
            idempotency_key: r.idempotency_key,
            tenant: r.tenant,
            state: JobState::parse(&r.state)
                .ok_or_else(|| StoreError::Malformed(format!("state {}", r.state)))?,
            stage: r.stage,
            progress: r.progress,
            attempts: r.attempts as u32,
            max_attempts: r.max_attempts as u32,
            run_at: r.run_at,
            lease_owner: r.lease_owner,
            lease_expires_at: r.lease_expires_at,
            cancel_requested: r.cancel_requested != 0,
            error: r
                .error
                .as_deref()
                .map(|e| from_json("error", e))
                .transpose()?,
            created_at: r.created_at,
            started_at: r.started_at,
            finished_at: r.finished_at,
            updated_at: r.updated_at,
            review: r
                .review
                .as_deref()
                .map(|e| from_json("review", e))
                .transpose()?,
        })
    }
}

// the key a client sees is the per-tenant one (migration 20261225000100)
const SELECT_JOB: &str = "SELECT id, cta_study_id, spect_study_id, request, request_sha256, tenant_idempotency_key AS idempotency_key, state, stage, progress, attempts, max_attempts, run_at, lease_owner, lease_expires_at, cancel_requested, error, created_at, started_at, finished_at, updated_at, review, tenant FROM jobs";

/// One row of a job's history (what SSE streams).
#[derive(Debug, Clone, PartialEq)]
pub struct JobEvent {
    /// Monotonic sequence number (global).
    pub seq: i64,
    /// Job.
    pub job_id: Uuid,
    /// Unix ms.
    pub at: i64,
    /// State after the event.
    pub state: JobState,
    /// Stage after the event.
    pub stage: Option<String>,
    /// Progress after the event.
    pub progress: f64,
    /// Attempt the event belongs to.
    pub attempt: u32,
    /// What happened, in words (no patient data).
    pub message: Option<String>,
}

#[derive(sqlx::FromRow)]
struct EventRow {
    seq: i64,
    job_id: String,
    at: i64,
    state: String,
    stage: Option<String>,
    progress: f64,
    attempt: i64,
    message: Option<String>,
}

impl TryFrom<EventRow> for JobEvent {
    type Error = StoreError;
    fn try_from(r: EventRow) -> Result<Self, StoreError> {
        Ok(JobEvent {
            seq: r.seq,
            job_id: uuid_column("job_id", &r.job_id)?,
            at: r.at,
            state: JobState::parse(&r.state)
                .ok_or_else(|| StoreError::Malformed(format!("event state {}", r.state)))?,
            stage: r.stage,
            progress: r.progress,
            attempt: r.attempt as u32,
            message: r.message,
        })
    }
}

/// A named figure recorded for a job (stage timings now, accuracy later).
#[derive(Debug, Clone, PartialEq, sqlx::FromRow)]
pub struct JobMetric {
    /// Dotted name, e.g. `stage.resample.wall_time`.
    pub name: String,
    /// Value.
    pub value: f64,
    /// Unit (`s`, `mm`, `1`).
    pub unit: String,
}

/// A job to insert.
#[derive(Debug, Clone)]
pub struct NewJob {
    /// Fixed image (must be a CT study).
    pub cta_study_id: Uuid,
    /// Moving image (must be an NM study).
    pub spect_study_id: Uuid,
    /// Normalised body.
    pub request: serde_json::Value,
    /// SHA-256 of the canonical body.
    pub request_sha256: String,
    /// Optional idempotency key (scoped to the tenant).
    pub idempotency_key: Option<String>,
    /// Attempts allowed.
    pub max_attempts: u32,
    /// The submitter's tenant: both studies must be its own.
    pub tenant: String,
    /// Most queued jobs the tenant may have (0 = no limit).
    pub max_queued: u32,
}

/// Which study of a submission is unusable.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StudyRole {
    /// `cta_study_id`.
    Cta,
    /// `spect_study_id`.
    Spect,
}

/// Outcome of [`Store::submit_job`].
#[derive(Debug, Clone, PartialEq)]
pub enum Submission {
    /// A new job was queued.
    Created(JobRecord),
    /// The idempotency key was seen with the same body: the original job.
    Replayed(JobRecord),
    /// The idempotency key was seen with a different body.
    KeyReused,
    /// A referenced study does not exist.
    MissingStudy(StudyRole),
    /// A referenced study has the other modality.
    WrongModality(StudyRole, Modality),
    /// The tenant already has this many jobs queued (its quota).
    QueueFull(u32),
}

/// Outcome of [`Store::request_cancel`].
#[derive(Debug, Clone, PartialEq)]
pub enum CancelRequest {
    /// The job was queued and is now cancelled.
    Cancelled(JobRecord),
    /// The job is running; its worker stops at the next check.
    Requested(JobRecord),
    /// The job had already finished; nothing changed.
    AlreadyFinished(JobRecord),
    /// No such job.
    NotFound,
}

/// What a lease renewal found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Heartbeat {
    /// Still ours; `cancel_requested` tells whether to stop.
    Renewed {
        /// A cancel was asked for.
        cancel_requested: bool,
    },
    /// Another worker reclaimed the job or it finished: stop without writing.
    Lost,
}

/// How a running attempt ended, as recorded by [`Store::finish_attempt`].
#[derive(Debug, Clone, PartialEq)]
pub enum AttemptEnd {
    /// Pipeline finished; record artifacts and metrics.
    Succeeded {
        /// Artifact rows (files already renamed into place).
        artifacts: Vec<ArtifactRecord>,
        /// Metrics to record.
        metrics: Vec<JobMetric>,
        /// QA verdict to record (automatic methods).
        review: Option<serde_json::Value>,
    },
    /// Failed for good (`error` is a problem object).
    Failed {
        /// Problem object.
        error: serde_json::Value,
    },
    /// Failed transiently: queue again at `run_at` unless attempts are exhausted,
    /// in which case it fails with `error`.
    Retry {
        /// Problem object describing the failure.
        error: serde_json::Value,
        /// Next claim time, Unix ms.
        run_at: i64,
    },
    /// Stopped because a cancel was asked for.
    Cancelled,
    /// Handed back (shutdown): queued again now, the attempt not counted.
    Released,
}

/// The lease a worker holds on one attempt.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Lease {
    /// Job.
    pub job_id: Uuid,
    /// Worker id.
    pub owner: String,
    /// Attempt number (1-based).
    pub attempt: u32,
}

async fn insert_event(
    tx: &mut Transaction<'_, Sqlite>,
    job_id: &str,
    at: i64,
    message: &str,
) -> Result<(), StoreError> {
    // the event copies the row's state after the change, so readers need no join
    sqlx::query(
        "INSERT INTO job_events (job_id, at, state, stage, progress, attempt, message)
         SELECT id, ?2, state, stage, progress, attempts, ?3 FROM jobs WHERE id = ?1",
    )
    .bind(job_id)
    .bind(at)
    .bind(message)
    .execute(&mut **tx)
    .await?;
    Ok(())
}

async fn fetch_job(
    tx: &mut Transaction<'_, Sqlite>,
    id: &str,
) -> Result<Option<JobRecord>, StoreError> {
    let row: Option<JobRow> =
        sqlx::query_as(sqlx::AssertSqlSafe(format!("{SELECT_JOB} WHERE id = ?1")))
            .bind(id)
            .fetch_optional(&mut **tx)
            .await?;
    row.map(JobRecord::try_from).transpose()
}

async fn study_modality(
    tx: &mut Transaction<'_, Sqlite>,
    id: Uuid,
    tenant: &str,
) -> Result<Option<Modality>, StoreError> {
    // another tenant's study is as missing as one that does not exist
    let m: Option<String> =
        sqlx::query_scalar("SELECT modality FROM studies WHERE id = ?1 AND tenant = ?2")
            .bind(id.to_string())
            .bind(tenant)
            .fetch_optional(&mut **tx)
            .await?;
    Ok(m.as_deref().and_then(Modality::parse))
}

impl Store {
    /// Queues a job after checking its studies and idempotency key, in one transaction.
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn submit_job(&self, job: NewJob, now: i64) -> Result<Submission, StoreError> {
        let mut tx = self.writer().begin_with("BEGIN IMMEDIATE").await?;
        if let Some(key) = &job.idempotency_key {
            let row: Option<JobRow> = sqlx::query_as(sqlx::AssertSqlSafe(format!(
                "{SELECT_JOB} WHERE tenant = ?1 AND tenant_idempotency_key = ?2"
            )))
            .bind(&job.tenant)
            .bind(key)
            .fetch_optional(&mut *tx)
            .await?;
            if let Some(existing) = row.map(JobRecord::try_from).transpose()? {
                return Ok(if existing.request_sha256 == job.request_sha256 {
                    Submission::Replayed(existing)
                } else {
                    Submission::KeyReused
                });
            }
        }
        if job.max_queued > 0 {
            // under the write lock: concurrent submissions cannot both pass
            let queued: i64 = sqlx::query_scalar(
                "SELECT COUNT(*) FROM jobs WHERE tenant = ?1 AND state = 'queued'",
            )
            .bind(&job.tenant)
            .fetch_one(&mut *tx)
            .await?;
            if queued >= i64::from(job.max_queued) {
                return Ok(Submission::QueueFull(job.max_queued));
            }
        }
        for (role, id, want) in [
            (StudyRole::Cta, job.cta_study_id, Modality::Ct),
            (StudyRole::Spect, job.spect_study_id, Modality::Nm),
        ] {
            match study_modality(&mut tx, id, &job.tenant).await? {
                None => return Ok(Submission::MissingStudy(role)),
                Some(m) if m != want => return Ok(Submission::WrongModality(role, m)),
                Some(_) => {}
            }
        }
        let id = Uuid::now_v7().to_string();
        sqlx::query(
            "INSERT INTO jobs (id, cta_study_id, spect_study_id, request, request_sha256, tenant_idempotency_key,
                               state, max_attempts, run_at, created_at, updated_at, tenant)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, 'queued', ?7, ?8, ?8, ?8, ?9)",
        )
        .bind(&id)
        .bind(job.cta_study_id.to_string())
        .bind(job.spect_study_id.to_string())
        .bind(job.request.to_string())
        .bind(&job.request_sha256)
        .bind(&job.idempotency_key)
        .bind(job.max_attempts as i64)
        .bind(now)
        .bind(&job.tenant)
        .execute(&mut *tx)
        .await?;
        insert_event(&mut tx, &id, now, "submitted").await?;
        let created = fetch_job(&mut tx, &id)
            .await?
            .ok_or_else(|| StoreError::Malformed("inserted job vanished".into()))?;
        tx.commit().await?;
        Ok(Submission::Created(created))
    }

    /// One job.
    ///
    /// # Errors
    /// [`StoreError::Database`] or a malformed row.
    pub async fn get_job(&self, id: Uuid) -> Result<Option<JobRecord>, StoreError> {
        let row: Option<JobRow> =
            sqlx::query_as(sqlx::AssertSqlSafe(format!("{SELECT_JOB} WHERE id = ?1")))
                .bind(id.to_string())
                .fetch_optional(self.reader())
                .await?;
        row.map(JobRecord::try_from).transpose()
    }

    /// A tenant's jobs newest first, optionally in one state, strictly older than `before`.
    ///
    /// # Errors
    /// [`StoreError::Database`] or a malformed row.
    pub async fn list_jobs(
        &self,
        tenant: &str,
        state: Option<JobState>,
        before: Option<Uuid>,
        limit: u32,
    ) -> Result<Vec<JobRecord>, StoreError> {
        let rows: Vec<JobRow> = sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "{SELECT_JOB} WHERE (?1 IS NULL OR state = ?1) AND (?2 IS NULL OR id < ?2) AND tenant = ?4
             ORDER BY id DESC LIMIT ?3"
        )))
        .bind(state.map(JobState::as_str))
        .bind(before.map(|u| u.to_string()))
        .bind(limit as i64)
        .bind(tenant)
        .fetch_all(self.reader())
        .await?;
        rows.into_iter().map(JobRecord::try_from).collect()
    }

    /// Cancels a queued job at once, or flags a running one for its worker.
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn request_cancel(&self, id: Uuid, now: i64) -> Result<CancelRequest, StoreError> {
        let id = id.to_string();
        let mut tx = self.writer().begin_with("BEGIN IMMEDIATE").await?;
        let Some(job) = fetch_job(&mut tx, &id).await? else {
            return Ok(CancelRequest::NotFound);
        };
        let outcome = match job.state {
            JobState::Queued => {
                sqlx::query(
                    "UPDATE jobs SET state = 'cancelled', cancel_requested = 1, finished_at = ?2,
                     updated_at = ?2 WHERE id = ?1",
                )
                .bind(&id)
                .bind(now)
                .execute(&mut *tx)
                .await?;
                insert_event(&mut tx, &id, now, "cancelled while queued").await?;
                CancelRequest::Cancelled
            }
            JobState::Running => {
                sqlx::query("UPDATE jobs SET cancel_requested = 1, updated_at = ?2 WHERE id = ?1")
                    .bind(&id)
                    .bind(now)
                    .execute(&mut *tx)
                    .await?;
                insert_event(&mut tx, &id, now, "cancel requested").await?;
                CancelRequest::Requested
            }
            _ => return Ok(CancelRequest::AlreadyFinished(job)),
        };
        let job = fetch_job(&mut tx, &id)
            .await?
            .ok_or_else(|| StoreError::Malformed("job vanished".into()))?;
        tx.commit().await?;
        Ok(outcome(job))
    }

    /// Requeues (with backoff), fails or cancels every running job whose lease
    /// expired: its worker died or hung. Returns the ids touched.
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn reclaim_expired(
        &self,
        now: i64,
        backoff_ms: impl Fn(u32) -> i64,
    ) -> Result<Vec<(Uuid, JobState)>, StoreError> {
        let mut tx = self.writer().begin_with("BEGIN IMMEDIATE").await?;
        let rows: Vec<JobRow> = sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "{SELECT_JOB} WHERE state = 'running' AND lease_expires_at <= ?1"
        )))
        .bind(now)
        .fetch_all(&mut *tx)
        .await?;
        let mut touched = Vec::new();
        for row in rows {
            let job = JobRecord::try_from(row)?;
            let id = job.id.to_string();
            let next = if job.cancel_requested {
                JobState::Cancelled
            } else if job.attempts >= job.max_attempts {
                JobState::Failed
            } else {
                JobState::Queued
            };
            let error = (next == JobState::Failed).then(|| {
                serde_json::json!({
                    "type": "urn:cardiofuse:problem:worker-lost",
                    "title": "Worker lost",
                    "status": 500,
                    "detail": format!("the worker running attempt {} stopped renewing its lease; no attempts left", job.attempts),
                })
                .to_string()
            });
            sqlx::query(
                "UPDATE jobs SET state = ?2, lease_owner = NULL, lease_expires_at = NULL,
                   run_at = ?3, error = COALESCE(?4, error),
                   finished_at = CASE WHEN ?2 = 'queued' THEN NULL ELSE ?5 END, updated_at = ?5
                 WHERE id = ?1",
            )
            .bind(&id)
            .bind(next.as_str())
            .bind(now + backoff_ms(job.attempts))
            .bind(error)
            .bind(now)
            .execute(&mut *tx)
            .await?;
            let message = match next {
                JobState::Queued => "lease expired; requeued with backoff",
                JobState::Failed => "lease expired; attempts exhausted",
                _ => "lease expired; cancelled as requested",
            };
            insert_event(&mut tx, &id, now, message).await?;
            touched.push((job.id, next));
        }
        tx.commit().await?;
        Ok(touched)
    }

    /// Leases the oldest due queued job to `owner`, counting an attempt,
    /// skipping tenants that already run `max_running_per_tenant` jobs (0 = no limit).
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn claim_next(
        &self,
        owner: &str,
        now: i64,
        lease_ms: i64,
        max_running_per_tenant: u32,
    ) -> Result<Option<(JobRecord, Lease)>, StoreError> {
        let mut tx = self.writer().begin_with("BEGIN IMMEDIATE").await?;
        let id: Option<String> = sqlx::query_scalar(
            "SELECT id FROM jobs j WHERE state = 'queued' AND run_at <= ?1
               AND (?2 = 0 OR (SELECT COUNT(*) FROM jobs r WHERE r.state = 'running' AND r.tenant = j.tenant) < ?2)
             ORDER BY run_at, id LIMIT 1",
        )
        .bind(now)
        .bind(i64::from(max_running_per_tenant))
        .fetch_optional(&mut *tx)
        .await?;
        let Some(id) = id else {
            return Ok(None);
        };
        sqlx::query(
            "UPDATE jobs SET state = 'running', attempts = attempts + 1, lease_owner = ?2,
               lease_expires_at = ?3, stage = NULL, progress = 0,
               started_at = COALESCE(started_at, ?4), updated_at = ?4
             WHERE id = ?1",
        )
        .bind(&id)
        .bind(owner)
        .bind(now + lease_ms)
        .bind(now)
        .execute(&mut *tx)
        .await?;
        insert_event(&mut tx, &id, now, "claimed").await?;
        let job = fetch_job(&mut tx, &id)
            .await?
            .ok_or_else(|| StoreError::Malformed("claimed job vanished".into()))?;
        tx.commit().await?;
        let lease = Lease {
            job_id: job.id,
            owner: owner.to_owned(),
            attempt: job.attempts,
        };
        Ok(Some((job, lease)))
    }

    /// Extends the lease of a running attempt.
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn heartbeat(
        &self,
        lease: &Lease,
        now: i64,
        lease_ms: i64,
    ) -> Result<Heartbeat, StoreError> {
        let cancel: Option<i64> = sqlx::query_scalar(
            "UPDATE jobs SET lease_expires_at = ?4, updated_at = ?5
             WHERE id = ?1 AND state = 'running' AND lease_owner = ?2 AND attempts = ?3
             RETURNING cancel_requested",
        )
        .bind(lease.job_id.to_string())
        .bind(&lease.owner)
        .bind(lease.attempt as i64)
        .bind(now + lease_ms)
        .bind(now)
        .fetch_optional(self.writer())
        .await?;
        Ok(match cancel {
            Some(c) => Heartbeat::Renewed {
                cancel_requested: c != 0,
            },
            None => Heartbeat::Lost,
        })
    }

    /// Records the stage and progress of a running attempt (and an event).
    /// Returns `false` when the lease is no longer held.
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn record_progress(
        &self,
        lease: &Lease,
        stage: &str,
        progress: f64,
        message: &str,
        now: i64,
    ) -> Result<bool, StoreError> {
        let id = lease.job_id.to_string();
        let mut tx = self.writer().begin_with("BEGIN IMMEDIATE").await?;
        let updated = sqlx::query(
            "UPDATE jobs SET stage = ?4, progress = ?5, updated_at = ?6
             WHERE id = ?1 AND state = 'running' AND lease_owner = ?2 AND attempts = ?3",
        )
        .bind(&id)
        .bind(&lease.owner)
        .bind(lease.attempt as i64)
        .bind(stage)
        .bind(progress.clamp(0.0, 1.0))
        .bind(now)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        if updated == 0 {
            return Ok(false);
        }
        insert_event(&mut tx, &id, now, message).await?;
        tx.commit().await?;
        Ok(true)
    }

    /// Records how an attempt ended. Returns the new state, or `None` when the
    /// lease was lost (another worker owns the job now; nothing is written).
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn finish_attempt(
        &self,
        lease: &Lease,
        end: AttemptEnd,
        now: i64,
    ) -> Result<Option<JobState>, StoreError> {
        let id = lease.job_id.to_string();
        let mut tx = self.writer().begin_with("BEGIN IMMEDIATE").await?;
        let Some(job) = fetch_job(&mut tx, &id).await? else {
            return Ok(None);
        };
        if job.state != JobState::Running
            || job.lease_owner.as_deref() != Some(lease.owner.as_str())
            || job.attempts != lease.attempt
        {
            return Ok(None);
        }
        let (state, error, run_at, attempts, message): (
            JobState,
            Option<String>,
            i64,
            u32,
            String,
        ) = match &end {
            AttemptEnd::Succeeded { .. } => (
                JobState::Succeeded,
                None,
                job.run_at,
                job.attempts,
                "succeeded".into(),
            ),
            AttemptEnd::Failed { error } => (
                JobState::Failed,
                Some(error.to_string()),
                job.run_at,
                job.attempts,
                "failed".into(),
            ),
            AttemptEnd::Retry { error, run_at } if job.attempts < job.max_attempts => (
                JobState::Queued,
                Some(error.to_string()),
                *run_at,
                job.attempts,
                format!("attempt {} failed; retrying", job.attempts),
            ),
            AttemptEnd::Retry { error, .. } => (
                JobState::Failed,
                Some(error.to_string()),
                job.run_at,
                job.attempts,
                format!("attempt {} failed; attempts exhausted", job.attempts),
            ),
            AttemptEnd::Cancelled => (
                JobState::Cancelled,
                None,
                job.run_at,
                job.attempts,
                "cancelled".into(),
            ),
            AttemptEnd::Released => (
                JobState::Queued,
                None,
                now,
                job.attempts.saturating_sub(1),
                "released by a stopping worker".into(),
            ),
        };
        let progress = if state == JobState::Succeeded {
            1.0
        } else {
            job.progress
        };
        sqlx::query(
            "UPDATE jobs SET state = ?2, error = COALESCE(?3, error), run_at = ?4, attempts = ?5,
               progress = ?6, lease_owner = NULL, lease_expires_at = NULL,
               finished_at = CASE WHEN ?2 = 'queued' THEN NULL ELSE ?7 END, updated_at = ?7
             WHERE id = ?1",
        )
        .bind(&id)
        .bind(state.as_str())
        .bind(error)
        .bind(run_at)
        .bind(attempts as i64)
        .bind(progress)
        .bind(now)
        .execute(&mut *tx)
        .await?;
        if let AttemptEnd::Succeeded {
            artifacts,
            metrics,
            review,
        } = &end
        {
            sqlx::query("UPDATE jobs SET review = ?2 WHERE id = ?1")
                .bind(&id)
                .bind(review.as_ref().map(|r| r.to_string()))
                .execute(&mut *tx)
                .await?;
            sqlx::query("DELETE FROM artifacts WHERE job_id = ?1")
                .bind(&id)
                .execute(&mut *tx)
                .await?;
            for a in artifacts {
                sqlx::query(
                    "INSERT INTO artifacts (job_id, name, media_type, bytes, sha256, created_at)
                     VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
                )
                .bind(&id)
                .bind(&a.name)
                .bind(&a.media_type)
                .bind(a.bytes as i64)
                .bind(&a.sha256)
                .bind(now)
                .execute(&mut *tx)
                .await?;
            }
            for m in metrics {
                sqlx::query(
                    "INSERT OR REPLACE INTO job_metrics (job_id, name, value, unit) VALUES (?1, ?2, ?3, ?4)",
                )
                .bind(&id)
                .bind(&m.name)
                .bind(m.value)
                .bind(&m.unit)
                .execute(&mut *tx)
                .await?;
            }
        }
        insert_event(&mut tx, &id, now, &message).await?;
        tx.commit().await?;
        Ok(Some(state))
    }

    /// A job's events after sequence number `after`, oldest first.
    ///
    /// # Errors
    /// [`StoreError::Database`] or a malformed row.
    pub async fn job_events(&self, id: Uuid, after: i64) -> Result<Vec<JobEvent>, StoreError> {
        let rows: Vec<EventRow> = sqlx::query_as(
            "SELECT seq, job_id, at, state, stage, progress, attempt, message FROM job_events
             WHERE job_id = ?1 AND seq > ?2 ORDER BY seq",
        )
        .bind(id.to_string())
        .bind(after)
        .fetch_all(self.reader())
        .await?;
        rows.into_iter().map(JobEvent::try_from).collect()
    }

    /// A job's recorded metrics, in the order they were recorded (stages in run order).
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn job_metrics(&self, id: Uuid) -> Result<Vec<JobMetric>, StoreError> {
        Ok(sqlx::query_as(
            "SELECT name, value, unit FROM job_metrics WHERE job_id = ?1 ORDER BY rowid",
        )
        .bind(id.to_string())
        .fetch_all(self.reader())
        .await?)
    }

    /// Number of jobs in each state (every state present, zero when empty).
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn job_counts(&self) -> Result<Vec<(JobState, i64)>, StoreError> {
        let rows: Vec<(String, i64)> =
            sqlx::query_as("SELECT state, COUNT(*) FROM jobs GROUP BY state")
                .fetch_all(self.reader())
                .await?;
        Ok(JobState::ALL
            .into_iter()
            .map(|s| {
                let n = rows
                    .iter()
                    .find(|(name, _)| name == s.as_str())
                    .map_or(0, |(_, n)| *n);
                (s, n)
            })
            .collect())
    }

    /// Queued jobs already due (what the workers have yet to pick up).
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn queue_depth(&self, now: i64) -> Result<i64, StoreError> {
        Ok(
            sqlx::query_scalar("SELECT COUNT(*) FROM jobs WHERE state = 'queued' AND run_at <= ?1")
                .bind(now)
                .fetch_one(self.reader())
                .await?,
        )
    }
}
