//! Request and response bodies of the API (what the OpenAPI document shows).

use super::error::Problem;
use crate::jobs::JobState;
use crate::pipeline::qa::{Confidence, Review, ReviewReason};
use crate::pipeline::{JobOptions, JobSpec};
use crate::store::artifacts::ArtifactRecord;
use crate::store::clock::rfc3339;
use crate::store::jobs::{JobMetric, JobRecord};
use crate::store::studies::{Modality, StudyRecord};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};
use uuid::Uuid;

/// Largest page size.
pub const MAX_PAGE: u32 = 200;
/// Page size when none is asked for.
pub const DEFAULT_PAGE: u32 = 50;

/// A page of a listing, newest first.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct Page<T> {
    /// The items.
    pub items: Vec<T>,
    /// Pass as `cursor` to get the next page; absent on the last page.
    pub next_cursor: Option<String>,
}

/// Pagination query.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct PageQuery {
    /// Items per page, 1–200 (default 50).
    #[param(minimum = 1, maximum = 200)]
    pub limit: Option<u32>,
    /// The `next_cursor` of the previous page.
    #[param(min_length = 1)]
    pub cursor: Option<String>,
}

/// Job listing query.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct JobListQuery {
    /// Only jobs in this state.
    pub state: Option<JobState>,
    /// Items per page, 1–200 (default 50).
    #[param(minimum = 1, maximum = 200)]
    pub limit: Option<u32>,
    /// The `next_cursor` of the previous page.
    #[param(min_length = 1)]
    pub cursor: Option<String>,
}

/// The multipart form of `POST /v1/studies`.
#[derive(Debug, ToSchema)]
#[allow(dead_code)]
pub struct StudyUpload {
    /// One or more files: a `.nii`/`.nii.gz`, DICOM slices, or a zip of a DICOM series.
    #[schema(value_type = Vec<String>, format = Binary)]
    file: Vec<Vec<u8>>,
    /// `CT` (the CTA) or `NM` (the SPECT).
    modality: Modality,
    /// SeriesInstanceUID to load when the files hold several DICOM series.
    series_uid: Option<String>,
}

/// The decoded volume a study stores (what jobs read).
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct VolumeInfo {
    /// Size of `volume.nii.gz`.
    pub bytes: u64,
    /// SHA-256 of `volume.nii.gz`.
    pub sha256: String,
    /// Where to download it.
    pub href: String,
}

/// A stored study.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct Study {
    /// Study id (UUIDv7).
    pub id: Uuid,
    /// `CT` or `NM`.
    pub modality: Modality,
    /// Detected upload format (`nifti`, `dicom_series`, `dicom_multi_frame`).
    pub format: String,
    /// Voxels along i, j, k.
    pub dims: [usize; 3],
    /// Voxel size along i, j, k, mm.
    pub spacing: [f64; 3],
    /// Row-major 4×4 map from voxel index (i, j, k, 1) to LPS mm.
    pub index_to_lps: [[f64; 4]; 4],
    /// File parts uploaded.
    pub file_count: u32,
    /// Uploaded bytes, all parts.
    pub bytes: u64,
    /// SHA-256 of the uploaded bytes (parts concatenated in upload order).
    pub sha256: String,
    /// The canonical decoded volume.
    pub volume: VolumeInfo,
    /// RFC 3339.
    pub created_at: String,
    /// Always `ready` here: decoded, validated, usable by jobs.
    pub state: StudyState,
    /// The PACS series it was pulled from, for a pulled study.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source: Option<PacsSource>,
}

/// Where a study stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum StudyState {
    /// Being retrieved from a PACS and decoded.
    Importing,
    /// Stored and usable by jobs.
    Ready,
    /// The import stopped; `problem` says why. Nothing of it was kept.
    Failed,
}

/// A PACS series (in a pull request and on the study pulled from it).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PacsSource {
    /// A configured server name (`--pacs NAME=URL`).
    pub pacs: String,
    /// StudyInstanceUID on that server.
    pub study_instance_uid: String,
    /// SeriesInstanceUID; optional in a request (the one series of the
    /// requested modality is picked), always given on a study.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub series_instance_uid: Option<String>,
}

/// `POST /v1/studies` with `Content-Type: application/json`: pull a series from a PACS.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PullStudy {
    /// The PACS series.
    pub source: PacsSource,
    /// `CT` (the CTA) or `NM` (the SPECT).
    pub modality: Modality,
}

/// A study that is not (yet) stored: importing from a PACS, or failed.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct PendingStudy {
    /// Study id (UUIDv7); the stored study keeps it.
    pub id: Uuid,
    /// `CT` or `NM`.
    pub modality: Modality,
    /// `importing` or `failed`.
    pub state: StudyState,
    /// The PACS series.
    pub source: PacsSource,
    /// Retrieval attempts made so far.
    pub attempts: u32,
    /// Why it failed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub problem: Option<Problem>,
    /// RFC 3339.
    pub created_at: String,
}

/// A study resource: stored (`state` `ready`) or pending (`importing`, `failed`).
#[derive(Debug, Serialize, Deserialize, ToSchema)]
#[serde(untagged)]
pub enum StudyResource {
    /// Stored.
    Ready(Box<Study>),
    /// Importing or failed.
    Pending(PendingStudy),
}

impl StudyResource {
    /// The id.
    pub fn id(&self) -> Uuid {
        match self {
            StudyResource::Ready(s) => s.id,
            StudyResource::Pending(p) => p.id,
        }
    }
}

impl From<crate::store::pacs::ImportRecord> for PacsSource {
    fn from(r: crate::store::pacs::ImportRecord) -> Self {
        PacsSource {
            pacs: r.pacs,
            study_instance_uid: r.study_instance_uid,
            series_instance_uid: Some(r.series_instance_uid),
        }
    }
}

impl From<crate::store::pacs::ImportRecord> for PendingStudy {
    fn from(r: crate::store::pacs::ImportRecord) -> Self {
        use crate::store::pacs::ImportState;
        PendingStudy {
            id: r.id,
            modality: r.modality,
            state: match r.state {
                ImportState::Importing => StudyState::Importing,
                ImportState::Ready => StudyState::Ready,
                ImportState::Failed => StudyState::Failed,
            },
            attempts: r.attempts,
            problem: r
                .error
                .clone()
                .and_then(|e| serde_json::from_value::<Problem>(e).ok()),
            created_at: rfc3339(r.created_at),
            source: r.into(),
        }
    }
}

impl From<StudyRecord> for Study {
    fn from(s: StudyRecord) -> Self {
        Study {
            id: s.id,
            modality: s.modality,
            format: s.format,
            dims: s.dims,
            spacing: s.spacing,
            index_to_lps: s.index_to_lps,
            file_count: s.file_count,
            bytes: s.bytes,
            sha256: s.sha256,
            volume: VolumeInfo {
                bytes: s.volume_bytes,
                sha256: s.volume_sha256,
                href: format!("/v1/studies/{}/volume", s.id),
            },
            created_at: rfc3339(s.created_at),
            state: StudyState::Ready,
            source: None,
        }
    }
}

/// `POST /v1/jobs` body: the two studies and, beside them, the job options
/// ([`JobOptions`]: method, parameters, comparisons, …). Unknown keys are refused.
#[derive(Debug, Clone, Serialize)]
pub struct SubmitJob {
    /// The CTA study (modality `CT`): the fixed image whose grid the result uses.
    pub cta_study_id: Uuid,
    /// The SPECT study (modality `NM`): the moving image.
    pub spect_study_id: Uuid,
    /// What to compute, checked by [`crate::pipeline::JobSpec::parse`].
    #[serde(flatten)]
    pub options: JobOptions,
    /// After the job succeeds, push its DICOM artifacts to this PACS.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub deliver: Option<Deliver>,
}

/// A job's `deliver` option: push every `application/dicom` artifact to a
/// configured PACS by STOW-RS after the job succeeds (docs/pacs.md).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Deliver {
    /// A configured server name (`--pacs NAME=URL`).
    pub pacs: String,
}

/// Where a job's delivery stands (`GET /v1/jobs/{id}/delivery`).
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct Delivery {
    /// The job.
    pub job_id: Uuid,
    /// The PACS.
    pub pacs: String,
    /// `pending` (waiting to run), `delivering`, `delivered` or `failed`.
    pub state: String,
    /// STOW-RS attempts made by the last run.
    pub attempts: u32,
    /// DICOM artifacts the PACS stored.
    pub instances: u32,
    /// Why it failed; the job's results are untouched.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub problem: Option<Problem>,
    /// RFC 3339.
    pub updated_at: String,
}

impl From<crate::store::pacs::DeliveryRecord> for Delivery {
    fn from(r: crate::store::pacs::DeliveryRecord) -> Self {
        Delivery {
            job_id: r.job_id,
            pacs: r.pacs,
            state: r.state,
            attempts: r.attempts,
            instances: r.instances,
            problem: r.error.and_then(|e| serde_json::from_value(e).ok()),
            updated_at: rfc3339(r.updated_at),
        }
    }
}

impl<'de> Deserialize<'de> for SubmitJob {
    // by hand: serde's `deny_unknown_fields` does not combine with `flatten`,
    // so the ids are taken out and the rest must be exactly a `JobOptions`
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        use serde::de::Error as _;
        let mut body = serde_json::Map::<String, serde_json::Value>::deserialize(d)?;
        let mut id = |field: &'static str| -> Result<Uuid, D::Error> {
            let value = body
                .remove(field)
                .ok_or_else(|| D::Error::missing_field(field))?;
            serde_json::from_value(value).map_err(|e| D::Error::custom(format!("{field}: {e}")))
        };
        let cta_study_id = id("cta_study_id")?;
        let spect_study_id = id("spect_study_id")?;
        let deliver = body
            .remove("deliver")
            .map(|v| {
                serde_json::from_value::<Deliver>(v)
                    .map_err(|e| D::Error::custom(format!("deliver: {e}")))
            })
            .transpose()?;
        let options =
            JobOptions::deserialize(serde_json::Value::Object(body)).map_err(D::Error::custom)?;
        Ok(SubmitJob {
            cta_study_id,
            spect_study_id,
            options,
            deliver,
        })
    }
}

impl utoipa::PartialSchema for SubmitJob {
    // `JobOptions`' object with the two ids added: one closed object, as the
    // body is parsed (an `allOf` would inherit `additionalProperties: false`
    // and refuse the ids)
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        use utoipa::openapi::schema::{KnownFormat, Object, Schema, SchemaFormat, Type};
        use utoipa::openapi::RefOr;
        let RefOr::T(Schema::Object(mut body)) = <JobOptions as utoipa::PartialSchema>::schema()
        else {
            return <JobOptions as utoipa::PartialSchema>::schema();
        };
        let id = |description: &str| {
            Object::builder()
                .schema_type(Type::String)
                .format(Some(SchemaFormat::KnownFormat(KnownFormat::Uuid)))
                .description(Some(description))
                .into()
        };
        body.properties.insert(
            "cta_study_id".into(),
            id("The CTA study (modality `CT`): the fixed image whose grid the result uses."),
        );
        body.properties.insert(
            "spect_study_id".into(),
            id("The SPECT study (modality `NM`): the moving image."),
        );
        body.properties.insert(
            "deliver".into(),
            Object::builder()
                .schema_type(Type::Object)
                .property("pacs", Object::builder().schema_type(Type::String))
                .required("pacs")
                .additional_properties(Some(utoipa::openapi::schema::AdditionalProperties::FreeForm(false)))
                .description(Some(
                    "After the job succeeds, push every application/dicom artifact to this configured PACS by STOW-RS (retried; a failure never loses the results; POST /v1/jobs/{id}/deliver runs it again).",
                ))
                .into(),
        );
        body.required = vec!["cta_study_id".into(), "spect_study_id".into()];
        body.description = Some(
            "`POST /v1/jobs` body: the two studies and, beside them, the job options (`JobOptions`). Unknown keys are refused."
                .into(),
        );
        RefOr::T(Schema::Object(body))
    }
}

impl ToSchema for SubmitJob {
    fn schemas(
        schemas: &mut Vec<(
            String,
            utoipa::openapi::RefOr<utoipa::openapi::schema::Schema>,
        )>,
    ) {
        <JobOptions as ToSchema>::schemas(schemas);
    }
}

/// A recorded figure.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct Metric {
    /// Dotted name.
    pub name: String,
    /// Value.
    pub value: f64,
    /// Unit.
    pub unit: String,
}

/// Wall time of one pipeline stage.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct StageTiming {
    /// Stage name.
    pub stage: String,
    /// Seconds.
    pub wall_time_s: f64,
}

/// Links of a job.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct JobLinks {
    /// This job.
    #[serde(rename = "self")]
    pub self_: String,
    /// Server-Sent Events of its progress.
    pub events: String,
    /// Its artifacts (once succeeded).
    pub artifacts: String,
    /// Cancel it.
    pub cancel: String,
}

/// A job.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct Job {
    /// Job id (UUIDv7).
    pub id: Uuid,
    /// Fixed image.
    pub cta_study_id: Uuid,
    /// Moving image.
    pub spect_study_id: Uuid,
    /// State.
    pub state: JobState,
    /// Stage running now (or last run).
    pub stage: Option<String>,
    /// 0–1 over the whole pipeline.
    pub progress: f64,
    /// Attempts started.
    pub attempts: u32,
    /// Attempts allowed.
    pub max_attempts: u32,
    /// A cancel was requested.
    pub cancel_requested: bool,
    /// The job options as the job runs them: every default filled in.
    pub options: JobOptions,
    /// Per-stage wall times of the successful attempt.
    pub stage_timings: Vec<StageTiming>,
    /// Recorded figures (stage timings, overlap, later accuracy).
    pub metrics: Vec<Metric>,
    /// Automatic methods, once succeeded: whether a person should check the
    /// registration before use (QA without ground truth); `null` otherwise.
    pub needs_review: Option<bool>,
    /// Why it needs review (empty when it does not, or before it succeeded).
    pub review_reasons: Vec<ReviewReason>,
    /// The truth-free signals the verdict was drawn from; `null` with no verdict.
    pub confidence: Option<Confidence>,
    /// Why it failed (problem object), or the last retried failure.
    pub error: Option<Problem>,
    /// RFC 3339.
    pub created_at: String,
    /// First claimed, RFC 3339.
    pub started_at: Option<String>,
    /// Reached a terminal state, RFC 3339.
    pub finished_at: Option<String>,
    /// Last change, RFC 3339.
    pub updated_at: String,
    /// When a queued job becomes eligible to run (after a retry backoff), RFC 3339.
    pub run_at: Option<String>,
    /// Related resources.
    pub links: JobLinks,
}

impl Job {
    /// Builds the API view of a job and its metrics.
    pub fn new(j: JobRecord, metrics: Vec<JobMetric>) -> Self {
        let stored = &j.request["options"];
        // rows written before the typed spec show in its canonical form too
        let options = serde_json::from_value::<JobSpec>(stored.clone())
            .map(|spec| spec.to_options())
            .or_else(|_| serde_json::from_value(stored.clone()))
            .unwrap_or_default();
        let stage_timings = metrics
            .iter()
            .filter_map(|m| {
                let stage = m.name.strip_prefix("stage.")?.strip_suffix(".wall_time")?;
                Some(StageTiming {
                    stage: stage.to_owned(),
                    wall_time_s: m.value,
                })
            })
            .collect();
        let id = j.id;
        let review: Option<Review> = j
            .review
            .as_ref()
            .and_then(|r| serde_json::from_value(r.clone()).ok());
        Job {
            id,
            cta_study_id: j.cta_study_id,
            spect_study_id: j.spect_study_id,
            state: j.state,
            stage: j.stage,
            progress: j.progress,
            attempts: j.attempts,
            max_attempts: j.max_attempts,
            cancel_requested: j.cancel_requested,
            options,
            stage_timings,
            metrics: metrics
                .into_iter()
                .map(|m| Metric {
                    name: m.name,
                    value: m.value,
                    unit: m.unit,
                })
                .collect(),
            needs_review: review.as_ref().map(|r| r.needs_review),
            review_reasons: review
                .as_ref()
                .map(|r| r.review_reasons.clone())
                .unwrap_or_default(),
            confidence: review.map(|r| r.confidence),
            error: j.error.and_then(|e| serde_json::from_value(e).ok()),
            created_at: rfc3339(j.created_at),
            started_at: j.started_at.map(rfc3339),
            finished_at: j.finished_at.map(rfc3339),
            updated_at: rfc3339(j.updated_at),
            run_at: (j.state == JobState::Queued).then(|| rfc3339(j.run_at)),
            links: JobLinks {
                self_: format!("/v1/jobs/{id}"),
                events: format!("/v1/jobs/{id}/events"),
                artifacts: format!("/v1/jobs/{id}/artifacts"),
                cancel: format!("/v1/jobs/{id}/cancel"),
            },
        }
    }
}

/// One artifact of a job.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct Artifact {
    /// Stable name.
    pub name: String,
    /// IANA media type.
    pub media_type: String,
    /// Size.
    pub bytes: u64,
    /// SHA-256, lower-case hex (the ETag is this, quoted).
    pub sha256: String,
    /// Where to download it.
    pub href: String,
}

impl Artifact {
    /// The API view of an artifact row.
    pub fn new(job: Uuid, a: ArtifactRecord) -> Self {
        Artifact {
            href: format!("/v1/jobs/{job}/artifacts/{}", a.name),
            name: a.name,
            media_type: a.media_type,
            bytes: a.bytes,
            sha256: a.sha256,
        }
    }
}

/// A job's artifacts.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct ArtifactList {
    /// By name.
    pub items: Vec<Artifact>,
}

/// One SSE `data:` payload of `GET /v1/jobs/{id}/events`.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct JobEventBody {
    /// Event sequence number (also the SSE id; send it back as `Last-Event-ID`).
    pub seq: i64,
    /// State after the event.
    pub state: JobState,
    /// Stage after the event.
    pub stage: Option<String>,
    /// Progress after the event.
    pub progress: f64,
    /// Attempt.
    pub attempt: u32,
    /// What happened.
    pub message: Option<String>,
    /// RFC 3339.
    pub at: String,
}

/// A registration method.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct MethodDto {
    /// API name.
    pub name: String,
    /// Whether this build runs it.
    pub available: bool,
    /// What it does.
    pub summary: String,
}

/// `/healthz` and `/readyz` bodies.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct Health {
    /// `ok` or `unavailable`.
    pub status: String,
    /// Individual checks (readiness only).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub checks: Vec<HealthCheck>,
}

/// One readiness check.
#[derive(Debug, Serialize, Deserialize, ToSchema)]
pub struct HealthCheck {
    /// `database`, `data_dir`, `disk`, `models`.
    pub name: String,
    /// Whether it passed.
    pub ok: bool,
    /// What was found.
    pub detail: String,
}

/// Parses a listing cursor (an id); a malformed one is a 400.
pub fn parse_cursor(cursor: Option<&str>) -> Result<Option<Uuid>, super::error::AppError> {
    cursor
        .map(|c| {
            Uuid::parse_str(c).map_err(|_| {
                super::error::AppError::bad_request("cursor is not one this server issued")
            })
        })
        .transpose()
}

/// A requested page size of the studies and jobs lists: 1–[`MAX_PAGE`],
/// [`DEFAULT_PAGE`] when not given.
pub fn page_limit(limit: Option<u32>) -> Result<u32, super::error::AppError> {
    bounded_limit(limit, DEFAULT_PAGE, MAX_PAGE)
}

/// A requested page size within 1–`max` (`default` when not given); 400
/// outside it, as every list's `limit` parameter declares.
pub fn bounded_limit(
    limit: Option<u32>,
    default: u32,
    max: u32,
) -> Result<u32, super::error::AppError> {
    match limit {
        None => Ok(default),
        Some(n) if (1..=max).contains(&n) => Ok(n),
        Some(n) => Err(super::error::AppError::bad_request(format!(
            "limit {n} is outside 1–{max}"
        ))),
    }
}
