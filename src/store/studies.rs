//! The `studies` table: one row per uploaded, decoded and validated study.

use super::{from_json, Store, StoreError};
use serde::{Deserialize, Serialize};
use uuid::Uuid;

/// Imaging modality as DICOM spells it; the API accepts exactly these.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
pub enum Modality {
    /// Computed tomography (the coronary CTA, fixed image).
    #[serde(rename = "CT")]
    Ct,
    /// Nuclear medicine (the SPECT perfusion image, moving image).
    #[serde(rename = "NM")]
    Nm,
}

impl Modality {
    /// The DICOM code (`CT`, `NM`).
    pub fn as_str(self) -> &'static str {
        match self {
            Modality::Ct => "CT",
            Modality::Nm => "NM",
        }
    }

    /// Parses a DICOM code, case-insensitively; `None` for anything else.
    pub fn parse(code: &str) -> Option<Self> {
        match code.trim().to_ascii_uppercase().as_str() {
            "CT" => Some(Modality::Ct),
            "NM" => Some(Modality::Nm),
            _ => None,
        }
    }
}

/// A stored study.
#[derive(Debug, Clone, PartialEq)]
pub struct StudyRecord {
    /// UUIDv7.
    pub id: Uuid,
    /// CT or NM.
    pub modality: Modality,
    /// Detected upload format.
    pub format: String,
    /// Voxels along i, j, k.
    pub dims: [usize; 3],
    /// Voxel size, mm.
    pub spacing: [f64; 3],
    /// Row-major index→LPS-mm affine.
    pub index_to_lps: [[f64; 4]; 4],
    /// Uploaded file parts.
    pub file_count: u32,
    /// Uploaded bytes, all parts.
    pub bytes: u64,
    /// SHA-256 of all uploaded bytes, parts concatenated in upload order
    /// (for a single file, that file's hash).
    pub sha256: String,
    /// Size of `volume.nii.gz`.
    pub volume_bytes: u64,
    /// SHA-256 of `volume.nii.gz`.
    pub volume_sha256: String,
    /// Unix ms.
    pub created_at: i64,
    /// The tenant it belongs to.
    pub tenant: String,
}

#[derive(sqlx::FromRow)]
struct StudyRow {
    id: String,
    modality: String,
    format: String,
    dims: String,
    spacing: String,
    index_to_lps: String,
    file_count: i64,
    bytes: i64,
    sha256: String,
    volume_bytes: i64,
    volume_sha256: String,
    created_at: i64,
    tenant: String,
}

impl TryFrom<StudyRow> for StudyRecord {
    type Error = StoreError;
    fn try_from(r: StudyRow) -> Result<Self, StoreError> {
        Ok(StudyRecord {
            id: Uuid::parse_str(&r.id).map_err(|e| StoreError::Malformed(format!("id: {e}")))?,
            modality: Modality::parse(&r.modality)
                .ok_or_else(|| StoreError::Malformed(format!("modality {}", r.modality)))?,
            format: r.format,
            dims: from_json("dims", &r.dims)?,
            spacing: from_json("spacing", &r.spacing)?,
            index_to_lps: from_json("index_to_lps", &r.index_to_lps)?,
            file_count: r.file_count as u32,
            bytes: r.bytes as u64,
            sha256: r.sha256,
            volume_bytes: r.volume_bytes as u64,
            volume_sha256: r.volume_sha256,
            created_at: r.created_at,
            tenant: r.tenant,
        })
    }
}

/// Inserts one study row inside a caller's transaction.
pub(crate) async fn insert_study_row(
    tx: &mut sqlx::Transaction<'_, sqlx::Sqlite>,
    s: &StudyRecord,
) -> Result<(), StoreError> {
    sqlx::query(
            "INSERT INTO studies (id, modality, format, dims, spacing, index_to_lps, file_count, bytes, sha256, volume_bytes, volume_sha256, created_at, tenant)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13)",
        )
        .bind(s.id.to_string())
        .bind(s.modality.as_str())
        .bind(&s.format)
        .bind(serde_json::to_string(&s.dims).unwrap_or_default())
        .bind(serde_json::to_string(&s.spacing).unwrap_or_default())
        .bind(serde_json::to_string(&s.index_to_lps).unwrap_or_default())
        .bind(s.file_count as i64)
        .bind(s.bytes as i64)
        .bind(&s.sha256)
        .bind(s.volume_bytes as i64)
        .bind(&s.volume_sha256)
        .bind(s.created_at)
        .bind(&s.tenant)
        .execute(&mut **tx)
        .await?;
    Ok(())
}

/// Outcome of [`Store::delete_study`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DeleteStudy {
    /// The row is gone, with the finished jobs made from it (their ids:
    /// remove their directories too); the study's files are removed next.
    Deleted(Vec<Uuid>),
    /// No such study.
    NotFound,
    /// A queued or running job uses it; cancel or wait for the job.
    InUse,
}

impl Store {
    /// Records a study whose files are already in place.
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn insert_study(&self, s: &StudyRecord) -> Result<(), StoreError> {
        let mut tx = self.writer().begin_with("BEGIN IMMEDIATE").await?;
        insert_study_row(&mut tx, s).await?;
        tx.commit().await?;
        Ok(())
    }

    /// One study.
    ///
    /// # Errors
    /// [`StoreError::Database`] or a malformed row.
    pub async fn get_study(&self, id: Uuid) -> Result<Option<StudyRecord>, StoreError> {
        let row: Option<StudyRow> = sqlx::query_as(
            "SELECT id, modality, format, dims, spacing, index_to_lps, file_count, bytes, sha256, volume_bytes, volume_sha256, created_at, tenant
             FROM studies WHERE id = ?1",
        )
            .bind(id.to_string())
            .fetch_optional(self.reader())
            .await?;
        row.map(StudyRecord::try_from).transpose()
    }

    /// A tenant's studies newest first, strictly older than `before` when given.
    ///
    /// # Errors
    /// [`StoreError::Database`] or a malformed row.
    pub async fn list_studies(
        &self,
        tenant: &str,
        before: Option<Uuid>,
        limit: u32,
    ) -> Result<Vec<StudyRecord>, StoreError> {
        let rows: Vec<StudyRow> = sqlx::query_as(
            "SELECT id, modality, format, dims, spacing, index_to_lps, file_count, bytes, sha256, volume_bytes, volume_sha256, created_at, tenant
             FROM studies WHERE (?1 IS NULL OR id < ?1) AND tenant = ?3 ORDER BY id DESC LIMIT ?2",
        )
        .bind(before.map(|u| u.to_string()))
        .bind(limit as i64)
        .bind(tenant)
        .fetch_all(self.reader())
        .await?;
        rows.into_iter().map(StudyRecord::try_from).collect()
    }

    /// Deletes a study's row unless a live job uses it (checked under the write lock,
    /// so no job can be submitted against it in between), and with it every
    /// finished job made from it: their artifacts derive from this patient's
    /// data and must not outlive it.
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn delete_study(&self, id: Uuid) -> Result<DeleteStudy, StoreError> {
        let id = id.to_string();
        let mut tx = self.writer().begin_with("BEGIN IMMEDIATE").await?;
        let exists: Option<i64> = sqlx::query_scalar("SELECT 1 FROM studies WHERE id = ?1")
            .bind(&id)
            .fetch_optional(&mut *tx)
            .await?;
        if exists.is_none() {
            return Ok(DeleteStudy::NotFound);
        }
        let live: i64 = sqlx::query_scalar(
            "SELECT COUNT(*) FROM jobs WHERE (cta_study_id = ?1 OR spect_study_id = ?1)
             AND state IN ('queued', 'running')",
        )
        .bind(&id)
        .fetch_one(&mut *tx)
        .await?;
        if live > 0 {
            return Ok(DeleteStudy::InUse);
        }
        // events, metrics, artifacts and deliveries go with their job (ON DELETE CASCADE)
        let jobs: Vec<String> = sqlx::query_scalar(
            "DELETE FROM jobs WHERE cta_study_id = ?1 OR spect_study_id = ?1 RETURNING id",
        )
        .bind(&id)
        .fetch_all(&mut *tx)
        .await?;
        sqlx::query("DELETE FROM studies WHERE id = ?1")
            .bind(&id)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(DeleteStudy::Deleted(
            jobs.iter()
                .filter_map(|j| Uuid::parse_str(j).ok())
                .collect(),
        ))
    }

    /// Every stored study id (for the start-up sweep of orphaned directories).
    ///
    /// # Errors
    /// [`StoreError::Database`].
    pub async fn study_ids(&self) -> Result<Vec<Uuid>, StoreError> {
        let ids: Vec<String> = sqlx::query_scalar("SELECT id FROM studies")
            .fetch_all(self.reader())
            .await?;
        Ok(ids.iter().filter_map(|s| Uuid::parse_str(s).ok()).collect())
    }
}
