//! The `study_imports` and `dicom_instances` tables (PACS pulls, STOW-RS, QIDO-RS).

use super::studies::Modality;
use super::{Store, StoreError};
use uuid::Uuid;

/// Where an import stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImportState {
    /// Retrieval or decoding is under way.
    Importing,
    /// The study row exists.
    Ready,
    /// Stopped; `error` says why. Nothing of it was kept.
    Failed,
}

impl ImportState {
    /// The stored spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            ImportState::Importing => "importing",
            ImportState::Ready => "ready",
            ImportState::Failed => "failed",
        }
    }

    fn parse(s: &str) -> Option<Self> {
        match s {
            "importing" => Some(ImportState::Importing),
            "ready" => Some(ImportState::Ready),
            "failed" => Some(ImportState::Failed),
            _ => None,
        }
    }
}

/// One pull from a PACS.
#[derive(Debug, Clone, PartialEq)]
pub struct ImportRecord {
    /// The study id it becomes.
    pub id: Uuid,
    /// CT or NM.
    pub modality: Modality,
    /// Configured server name.
    pub pacs: String,
    /// StudyInstanceUID on the PACS.
    pub study_instance_uid: String,
    /// SeriesInstanceUID on the PACS.
    pub series_instance_uid: String,
    /// State.
    pub state: ImportState,
    /// Retrieval attempts made.
    pub attempts: u32,
    /// Problem object (JSON) when failed.
    pub error: Option<serde_json::Value>,
    /// Unix ms.
    pub created_at: i64,
    /// The tenant it belongs to.
    pub tenant: String,
}

#[derive(sqlx::FromRow)]
struct ImportRow {
    id: String,
    modality: String,
    pacs: String,
    study_instance_uid: String,
    series_instance_uid: String,
    state: String,
    attempts: i64,
    error: Option<String>,
    created_at: i64,
    tenant: String,
}

impl TryFrom<ImportRow> for ImportRecord {
    type Error = StoreError;
    fn try_from(r: ImportRow) -> Result<Self, StoreError> {
        Ok(ImportRecord {
            id: Uuid::parse_str(&r.id).map_err(|e| StoreError::Malformed(format!("id: {e}")))?,
            modality: Modality::parse(&r.modality)
                .ok_or_else(|| StoreError::Malformed(format!("modality {}", r.modality)))?,
            pacs: r.pacs,
            study_instance_uid: r.study_instance_uid,
            series_instance_uid: r.series_instance_uid,
            state: ImportState::parse(&r.state)
                .ok_or_else(|| StoreError::Malformed(format!("import state {}", r.state)))?,
            attempts: r.attempts as u32,
            error: r
                .error
                .as_deref()
                .map(|e| super::from_json("error", e))
                .transpose()?,
            created_at: r.created_at,
            tenant: r.tenant,
        })
    }
}

/// One DICOM instance a stored study was built from.
#[derive(Debug, Clone, PartialEq, Eq, sqlx::FromRow)]
pub struct InstanceRecord {
    /// SOPInstanceUID.
    pub sop_instance_uid: String,
    /// The cardiofuse study (text UUID; ignored on insert, which uses the study's id).
    pub study_id: String,
    /// StudyInstanceUID.
    pub study_instance_uid: String,
    /// SeriesInstanceUID.
    pub series_instance_uid: String,
    /// SOPClassUID.
    pub sop_class_uid: String,
    /// Modality.
    pub modality: String,
    /// InstanceNumber, when present.
    pub instance_number: Option<i64>,
    /// NumberOfFrames (1 for single-frame).
    pub number_of_frames: i64,
}

/// A series as QIDO-RS lists it.
#[derive(Debug, Clone, PartialEq, Eq, sqlx::FromRow)]
pub struct SeriesSummaryRow {
    /// StudyInstanceUID.
    pub study_instance_uid: String,
    /// SeriesInstanceUID.
    pub series_instance_uid: String,
    /// Modality.
    pub modality: String,
    /// Instances held.
    pub instances: i64,
    /// The cardiofuse study (text UUID).
    pub study_id: String,
}

/// A DICOM study as QIDO-RS lists it.
#[derive(Debug, Clone, PartialEq, Eq, sqlx::FromRow)]
pub struct DicomStudyRow {
    /// StudyInstanceUID.
    pub study_instance_uid: String,
    /// Modalities, comma-separated.
    pub modalities: String,
    /// Series held.
    pub series: i64,
    /// Instances held.
    pub instances: i64,
}

/// A job's delivery to a PACS.
#[derive(Debug, Clone, PartialEq)]
pub struct DeliveryRecord {
    /// The job.
    pub job_id: Uuid,
    /// The PACS name.
    pub pacs: String,
    /// `pending`, `delivering`, `delivered`, `failed`.
    pub state: String,
    /// STOW-RS attempts of the last run.
    pub attempts: u32,
    /// Instances stored by the PACS.
    pub instances: u32,
    /// Problem object when failed.
    pub error: Option<serde_json::Value>,
    /// Unix ms.
    pub updated_at: i64,
}

#[derive(sqlx::FromRow)]
struct DeliveryRow {
    job_id: String,
    pacs: String,
    state: String,
    attempts: i64,
    instances: i64,
    error: Option<String>,
    updated_at: i64,
}

impl TryFrom<DeliveryRow> for DeliveryRecord {
    type Error = StoreError;
    fn try_from(r: DeliveryRow) -> Result<Self, StoreError> {
        Ok(DeliveryRecord {
            job_id: Uuid::parse_str(&r.job_id)
                .map_err(|e| StoreError::Malformed(format!("job_id: {e}")))?,
            pacs: r.pacs,
            state: r.state,
            attempts: r.attempts as u32,
            instances: r.instances as u32,
            error: r
                .error
                .as_deref()
                .map(|e| super::from_json("error", e))
                .transpose()?,
            updated_at: r.updated_at,
        })
    }
}

impl Store {
    /// Creates a `pending` delivery for every succeeded job that asked for
    /// one and has none yet; returns how many.
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn schedule_deliveries(&self) -> Result<u64, StoreError> {
        let done = sqlx::query(
            "INSERT INTO job_deliveries (job_id, pacs, state, updated_at)
             SELECT id, json_extract(request, '$.deliver.pacs'), 'pending', ?1 FROM jobs
             WHERE state = 'succeeded' AND json_extract(request, '$.deliver.pacs') IS NOT NULL
               AND id NOT IN (SELECT job_id FROM job_deliveries)",
        )
        .bind(super::clock::now_ms())
        .execute(self.writer())
        .await?;
        Ok(done.rows_affected())
    }

    /// Takes one `pending` delivery (it becomes `delivering`).
    ///
    /// # Errors
    /// [`StoreError::Database`] or a malformed row.
    pub async fn claim_delivery(&self) -> Result<Option<DeliveryRecord>, StoreError> {
        let row: Option<DeliveryRow> = sqlx::query_as(
            "UPDATE job_deliveries SET state = 'delivering', updated_at = ?1
             WHERE job_id = (SELECT job_id FROM job_deliveries WHERE state = 'pending' ORDER BY updated_at LIMIT 1)
             RETURNING job_id, pacs, state, attempts, instances, error, updated_at",
        )
        .bind(super::clock::now_ms())
        .fetch_optional(self.writer())
        .await?;
        row.map(DeliveryRecord::try_from).transpose()
    }

    /// Records how a delivery ended.
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn finish_delivery(
        &self,
        job_id: Uuid,
        delivered: bool,
        attempts: u32,
        instances: u32,
        error: Option<&serde_json::Value>,
    ) -> Result<(), StoreError> {
        sqlx::query(
            "UPDATE job_deliveries SET state = ?2, attempts = ?3, instances = ?4, error = ?5, updated_at = ?6 WHERE job_id = ?1",
        )
        .bind(job_id.to_string())
        .bind(if delivered { "delivered" } else { "failed" })
        .bind(attempts as i64)
        .bind(instances as i64)
        .bind(error.map(|e| e.to_string()))
        .bind(super::clock::now_ms())
        .execute(self.writer())
        .await?;
        Ok(())
    }

    /// A job's delivery.
    ///
    /// # Errors
    /// [`StoreError::Database`] or a malformed row.
    pub async fn get_delivery(&self, job_id: Uuid) -> Result<Option<DeliveryRecord>, StoreError> {
        let row: Option<DeliveryRow> = sqlx::query_as(
            "SELECT job_id, pacs, state, attempts, instances, error, updated_at FROM job_deliveries WHERE job_id = ?1",
        )
        .bind(job_id.to_string())
        .fetch_optional(self.reader())
        .await?;
        row.map(DeliveryRecord::try_from).transpose()
    }

    /// Puts a finished delivery back to `pending` (`POST /v1/jobs/{id}/deliver`);
    /// `false` when it is pending or delivering already.
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn retry_delivery(&self, job_id: Uuid) -> Result<bool, StoreError> {
        let done = sqlx::query(
            "UPDATE job_deliveries SET state = 'pending', updated_at = ?2
             WHERE job_id = ?1 AND state IN ('delivered', 'failed')",
        )
        .bind(job_id.to_string())
        .bind(super::clock::now_ms())
        .execute(self.writer())
        .await?;
        Ok(done.rows_affected() > 0)
    }

    /// Deliveries left `delivering` by a stopped process go back to `pending`.
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn requeue_interrupted_deliveries(&self) -> Result<u64, StoreError> {
        let done =
            sqlx::query("UPDATE job_deliveries SET state = 'pending' WHERE state = 'delivering'")
                .execute(self.writer())
                .await?;
        Ok(done.rows_affected())
    }

    /// Records a new import in state `importing`.
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn insert_import(&self, r: &ImportRecord) -> Result<(), StoreError> {
        sqlx::query(
            "INSERT INTO study_imports (id, modality, pacs, study_instance_uid, series_instance_uid, state, attempts, error, created_at, updated_at, tenant)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?9, ?10)",
        )
        .bind(r.id.to_string())
        .bind(r.modality.as_str())
        .bind(&r.pacs)
        .bind(&r.study_instance_uid)
        .bind(&r.series_instance_uid)
        .bind(r.state.as_str())
        .bind(r.attempts as i64)
        .bind(r.error.as_ref().map(|e| e.to_string()))
        .bind(r.created_at)
        .bind(&r.tenant)
        .execute(self.writer())
        .await?;
        Ok(())
    }

    /// Moves an import to `state` (with its problem when failed).
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn finish_import(
        &self,
        id: Uuid,
        state: ImportState,
        attempts: u32,
        error: Option<&serde_json::Value>,
    ) -> Result<(), StoreError> {
        sqlx::query(
            "UPDATE study_imports SET state = ?2, attempts = ?3, error = ?4, updated_at = ?5 WHERE id = ?1",
        )
        .bind(id.to_string())
        .bind(state.as_str())
        .bind(attempts as i64)
        .bind(error.map(|e| e.to_string()))
        .bind(super::clock::now_ms())
        .execute(self.writer())
        .await?;
        Ok(())
    }

    /// One import.
    ///
    /// # Errors
    /// [`StoreError::Database`] or a malformed row.
    pub async fn get_import(&self, id: Uuid) -> Result<Option<ImportRecord>, StoreError> {
        let row: Option<ImportRow> = sqlx::query_as(
            "SELECT id, modality, pacs, study_instance_uid, series_instance_uid, state, attempts, error, created_at, tenant FROM study_imports WHERE id = ?1",
        )
        .bind(id.to_string())
        .fetch_optional(self.reader())
        .await?;
        row.map(ImportRecord::try_from).transpose()
    }

    /// Imports without a study row (importing or failed), newest first,
    /// strictly older than `before` when given.
    ///
    /// # Errors
    /// [`StoreError::Database`] or a malformed row.
    pub async fn list_pending_imports(
        &self,
        tenant: &str,
        before: Option<Uuid>,
        limit: u32,
    ) -> Result<Vec<ImportRecord>, StoreError> {
        let rows: Vec<ImportRow> = sqlx::query_as(
            "SELECT id, modality, pacs, study_instance_uid, series_instance_uid, state, attempts, error, created_at, tenant FROM study_imports
             WHERE state != 'ready' AND (?1 IS NULL OR id < ?1) AND tenant = ?3 ORDER BY id DESC LIMIT ?2",
        )
        .bind(before.map(|u| u.to_string()))
        .bind(limit as i64)
        .bind(tenant)
        .fetch_all(self.reader())
        .await?;
        rows.into_iter().map(ImportRecord::try_from).collect()
    }

    /// Deletes an import row that has no study (a failed one); `true` when one went.
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn delete_failed_import(&self, id: Uuid) -> Result<bool, StoreError> {
        let done = sqlx::query("DELETE FROM study_imports WHERE id = ?1 AND state = 'failed'")
            .bind(id.to_string())
            .execute(self.writer())
            .await?;
        Ok(done.rows_affected() > 0)
    }

    /// Marks every import left `importing` by a previous process as failed
    /// with `problem` (its staged files were swept); returns how many.
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn fail_interrupted_imports(
        &self,
        problem: &serde_json::Value,
    ) -> Result<u64, StoreError> {
        let done = sqlx::query(
            "UPDATE study_imports SET state = 'failed', error = ?1, updated_at = ?2 WHERE state = 'importing'",
        )
        .bind(problem.to_string())
        .bind(super::clock::now_ms())
        .execute(self.writer())
        .await?;
        Ok(done.rows_affected())
    }

    /// Records a study whose files are in place, the DICOM instances it was
    /// built from, and (for a pull) its import's move to `ready`, in one
    /// transaction: either all of it is visible or none.
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn insert_study_with_instances(
        &self,
        study: &super::studies::StudyRecord,
        rows: &[InstanceRecord],
        import_attempts: Option<u32>,
    ) -> Result<(), StoreError> {
        let mut tx = self.writer().begin_with("BEGIN IMMEDIATE").await?;
        super::studies::insert_study_row(&mut tx, study).await?;
        for r in rows {
            sqlx::query(
                "INSERT OR IGNORE INTO dicom_instances (sop_instance_uid, study_id, study_instance_uid, series_instance_uid, sop_class_uid, modality, instance_number, number_of_frames)
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)",
            )
            .bind(&r.sop_instance_uid)
            .bind(study.id.to_string())
            .bind(&r.study_instance_uid)
            .bind(&r.series_instance_uid)
            .bind(&r.sop_class_uid)
            .bind(&r.modality)
            .bind(r.instance_number)
            .bind(r.number_of_frames)
            .execute(&mut *tx)
            .await?;
        }
        if let Some(attempts) = import_attempts {
            sqlx::query(
                "UPDATE study_imports SET state = 'ready', attempts = ?2, error = NULL, updated_at = ?3 WHERE id = ?1",
            )
            .bind(study.id.to_string())
            .bind(attempts as i64)
            .bind(super::clock::now_ms())
            .execute(&mut *tx)
            .await?;
        }
        tx.commit().await?;
        Ok(())
    }

    /// Which of these SOP instance UIDs are already held.
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn known_instances(
        &self,
        tenant: &str,
        uids: &[String],
    ) -> Result<Vec<String>, StoreError> {
        let mut known = Vec::new();
        for uid in uids {
            let hit: Option<String> = sqlx::query_scalar(
                "SELECT sop_instance_uid FROM dicom_instances WHERE sop_instance_uid = ?1
                 AND study_id IN (SELECT id FROM studies WHERE tenant = ?2) LIMIT 1",
            )
            .bind(uid)
            .bind(tenant)
            .fetch_optional(self.reader())
            .await?;
            known.extend(hit);
        }
        Ok(known)
    }

    /// Series held, optionally of one DICOM study, at most `limit`.
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn dicom_series(
        &self,
        tenant: &str,
        study_instance_uid: Option<&str>,
        limit: u32,
        offset: u32,
    ) -> Result<Vec<SeriesSummaryRow>, StoreError> {
        Ok(sqlx::query_as(
            "SELECT study_instance_uid, series_instance_uid, MIN(modality) AS modality,
                    COUNT(DISTINCT sop_instance_uid) AS instances, MAX(study_id) AS study_id
             FROM dicom_instances WHERE (?1 IS NULL OR study_instance_uid = ?1)
               AND study_id IN (SELECT id FROM studies WHERE tenant = ?4)
             GROUP BY study_instance_uid, series_instance_uid
             ORDER BY study_instance_uid, series_instance_uid LIMIT ?2 OFFSET ?3",
        )
        .bind(study_instance_uid)
        .bind(limit as i64)
        .bind(offset as i64)
        .bind(tenant)
        .fetch_all(self.reader())
        .await?)
    }

    /// DICOM studies held, optionally only one.
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn dicom_studies(
        &self,
        tenant: &str,
        study_instance_uid: Option<&str>,
        limit: u32,
        offset: u32,
    ) -> Result<Vec<DicomStudyRow>, StoreError> {
        Ok(sqlx::query_as(
            "SELECT study_instance_uid, GROUP_CONCAT(DISTINCT modality) AS modalities,
                    COUNT(DISTINCT series_instance_uid) AS series,
                    COUNT(DISTINCT sop_instance_uid) AS instances
             FROM dicom_instances WHERE (?1 IS NULL OR study_instance_uid = ?1)
               AND study_id IN (SELECT id FROM studies WHERE tenant = ?4)
             GROUP BY study_instance_uid ORDER BY study_instance_uid LIMIT ?2 OFFSET ?3",
        )
        .bind(study_instance_uid)
        .bind(limit as i64)
        .bind(offset as i64)
        .bind(tenant)
        .fetch_all(self.reader())
        .await?)
    }

    /// Instances of one series.
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn dicom_instances(
        &self,
        tenant: &str,
        study_instance_uid: &str,
        series_instance_uid: &str,
        limit: u32,
        offset: u32,
    ) -> Result<Vec<InstanceRecord>, StoreError> {
        Ok(sqlx::query_as(
            "SELECT sop_instance_uid, MAX(study_id) AS study_id, study_instance_uid, series_instance_uid,
                    sop_class_uid, modality, instance_number, number_of_frames
             FROM dicom_instances WHERE study_instance_uid = ?1 AND series_instance_uid = ?2
               AND study_id IN (SELECT id FROM studies WHERE tenant = ?5)
             GROUP BY sop_instance_uid
             ORDER BY instance_number, sop_instance_uid LIMIT ?3 OFFSET ?4",
        )
        .bind(study_instance_uid)
        .bind(series_instance_uid)
        .bind(limit as i64)
        .bind(offset as i64)
        .bind(tenant)
        .fetch_all(self.reader())
        .await?)
    }
}
