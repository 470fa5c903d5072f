//! Deleting patient data: one job (`DELETE /v1/jobs/{id}`), and each
//! tenant's usage for the admins.

use super::{Store, StoreError};
use uuid::Uuid;

/// Outcome of [`Store::delete_job`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeleteJob {
    /// The row is gone with its events, metrics, artifacts and delivery; remove its directory next.
    Deleted,
    /// No such job.
    NotFound,
    /// Queued or running: cancel it first.
    Live,
}

/// One tenant's holdings.
#[derive(Debug, Clone, PartialEq, Eq, sqlx::FromRow, serde::Serialize, utoipa::ToSchema)]
pub struct TenantUsage {
    /// Tenant.
    pub tenant: String,
    /// Stored studies.
    pub studies: i64,
    /// Bytes of stored studies (uploads plus canonical volumes).
    pub study_bytes: i64,
    /// Jobs queued.
    pub jobs_queued: i64,
    /// Jobs running.
    pub jobs_running: i64,
    /// Jobs in any state.
    pub jobs: i64,
    /// Bytes of artifacts.
    pub artifact_bytes: i64,
}

impl Store {
    /// Studies created before `cutoff` (Unix ms), oldest first.
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn studies_created_before(&self, cutoff: i64) -> Result<Vec<Uuid>, StoreError> {
        let ids: Vec<String> =
            sqlx::query_scalar("SELECT id FROM studies WHERE created_at < ?1 ORDER BY id")
                .bind(cutoff)
                .fetch_all(self.reader())
                .await?;
        Ok(ids.iter().filter_map(|s| Uuid::parse_str(s).ok()).collect())
    }

    /// Finished jobs that finished before `cutoff` (Unix ms).
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn jobs_finished_before(&self, cutoff: i64) -> Result<Vec<Uuid>, StoreError> {
        let ids: Vec<String> = sqlx::query_scalar(
            "SELECT id FROM jobs WHERE state IN ('succeeded', 'failed', 'cancelled') AND finished_at < ?1 ORDER BY id",
        )
        .bind(cutoff)
        .fetch_all(self.reader())
        .await?;
        Ok(ids.iter().filter_map(|s| Uuid::parse_str(s).ok()).collect())
    }

    /// Deletes failed imports last changed before `cutoff`; returns how many.
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn delete_failed_imports_before(&self, cutoff: i64) -> Result<u64, StoreError> {
        let done =
            sqlx::query("DELETE FROM study_imports WHERE state = 'failed' AND updated_at < ?1")
                .bind(cutoff)
                .execute(self.writer())
                .await?;
        Ok(done.rows_affected())
    }

    /// Deletes a finished job's rows (checked under the write lock).
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn delete_job(&self, id: Uuid) -> Result<DeleteJob, StoreError> {
        let id = id.to_string();
        let mut tx = self.writer().begin_with("BEGIN IMMEDIATE").await?;
        let state: Option<String> = sqlx::query_scalar("SELECT state FROM jobs WHERE id = ?1")
            .bind(&id)
            .fetch_optional(&mut *tx)
            .await?;
        match state.as_deref() {
            None => return Ok(DeleteJob::NotFound),
            Some("queued" | "running") => return Ok(DeleteJob::Live),
            Some(_) => {}
        }
        sqlx::query("DELETE FROM jobs WHERE id = ?1")
            .bind(&id)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(DeleteJob::Deleted)
    }

    /// Bytes a tenant holds: its studies (uploads and volumes) and its jobs' artifacts.
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn tenant_stored_bytes(&self, tenant: &str) -> Result<u64, StoreError> {
        let n: i64 = sqlx::query_scalar(
            "SELECT (SELECT COALESCE(SUM(bytes + volume_bytes), 0) FROM studies WHERE tenant = ?1)
                  + (SELECT COALESCE(SUM(a.bytes), 0) FROM artifacts a JOIN jobs j ON j.id = a.job_id WHERE j.tenant = ?1)",
        )
        .bind(tenant)
        .fetch_one(self.reader())
        .await?;
        Ok(u64::try_from(n).unwrap_or(0))
    }

    /// Every tenant's usage, by tenant name.
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn tenant_usage(&self) -> Result<Vec<TenantUsage>, StoreError> {
        Ok(sqlx::query_as(
            "WITH t AS (SELECT tenant FROM studies UNION SELECT tenant FROM jobs UNION SELECT tenant FROM api_tokens)
             SELECT t.tenant AS tenant,
               (SELECT COUNT(*) FROM studies s WHERE s.tenant = t.tenant) AS studies,
               (SELECT COALESCE(SUM(s.bytes + s.volume_bytes), 0) FROM studies s WHERE s.tenant = t.tenant) AS study_bytes,
               (SELECT COUNT(*) FROM jobs j WHERE j.tenant = t.tenant AND j.state = 'queued') AS jobs_queued,
               (SELECT COUNT(*) FROM jobs j WHERE j.tenant = t.tenant AND j.state = 'running') AS jobs_running,
               (SELECT COUNT(*) FROM jobs j WHERE j.tenant = t.tenant) AS jobs,
               (SELECT COALESCE(SUM(a.bytes), 0) FROM artifacts a JOIN jobs j ON j.id = a.job_id WHERE j.tenant = t.tenant) AS artifact_bytes
             FROM t ORDER BY t.tenant",
        )
        .fetch_all(self.reader())
        .await?)
    }
}
