//! `/v1/studies`: upload (streamed multipart), read, list, delete, volume download.

use super::dto::{
    page_limit, parse_cursor, Page, PageQuery, PendingStudy, PullStudy, Study, StudyResource,
    StudyUpload,
};
use super::error::{AppError, Problem};
use super::files::serve_file;
use super::AppState;
use crate::auth::Principal;
use crate::imaging::{self, LoadOptions, StudyFormat};
use crate::store::blobs::{fsync_dir, sha256_file, StagedFile, STUDY_VOLUME};
use crate::store::clock::now_ms;
use crate::store::pacs::InstanceRecord;
use crate::store::studies::{DeleteStudy, Modality, StudyRecord};
use axum::extract::{Multipart, Path, Query, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Extension;
use axum::Json;
use sha2::{Digest, Sha256};
use std::path::{Path as FsPath, PathBuf};
use uuid::Uuid;

/// Longest accepted text field (`modality`, `series_uid`).
const MAX_TEXT_FIELD: usize = 256;

/// Removes a directory when dropped unless disarmed: a failed upload leaves nothing.
struct RemoveOnDrop(Option<PathBuf>);

impl RemoveOnDrop {
    /// Guards `path` instead (after the directory was renamed there).
    fn retarget(&mut self, path: PathBuf) {
        self.0 = Some(path);
    }

    fn disarm(&mut self) {
        self.0 = None;
    }
}

impl Drop for RemoveOnDrop {
    fn drop(&mut self) {
        if let Some(p) = self.0.take() {
            let _ = std::fs::remove_dir_all(p);
        }
    }
}

/// What the multipart body held.
struct UploadParts {
    files: Vec<tempfile::TempPath>,
    bytes: u64,
    sha256: String,
    modality: Option<String>,
    series_uid: Option<String>,
}

async fn read_text(
    mut field: axum::extract::multipart::Field<'_>,
    name: &str,
) -> Result<String, AppError> {
    let mut buf = Vec::new();
    while let Some(chunk) = field.chunk().await? {
        buf.extend_from_slice(&chunk);
        if buf.len() > MAX_TEXT_FIELD {
            return Err(AppError::unprocessable(format!(
                "form field `{name}` is longer than {MAX_TEXT_FIELD} bytes"
            )));
        }
    }
    String::from_utf8(buf)
        .map_err(|_| AppError::unprocessable(format!("form field `{name}` is not UTF-8")))
}

/// Streams every part to the staging directory, hashing as it goes.
async fn receive(
    multipart: &mut Multipart,
    staging: &FsPath,
    max_files: usize,
) -> Result<UploadParts, AppError> {
    // the text fields may come once each; a flood of tiny parts is refused early
    let max_parts = max_files + 2;
    let mut seen_parts = 0usize;
    let mut parts = UploadParts {
        files: Vec::new(),
        bytes: 0,
        sha256: String::new(),
        modality: None,
        series_uid: None,
    };
    let mut all = Sha256::new();
    while let Some(mut field) = multipart.next_field().await? {
        seen_parts += 1;
        if seen_parts > max_parts {
            return Err(AppError::client(
                StatusCode::PAYLOAD_TOO_LARGE,
                "too-many-parts",
                "Too many parts",
                format!("an upload may carry at most {max_parts} parts (files and fields)"),
            ));
        }
        let name = field.name().unwrap_or_default().to_owned();
        match name.as_str() {
            "file" => {
                if parts.files.len() == max_files {
                    return Err(AppError::client(
                        StatusCode::PAYLOAD_TOO_LARGE,
                        "too-many-files",
                        "Too many files",
                        format!(
                            "an upload may carry at most {max_files} file parts; zip a long series"
                        ),
                    ));
                }
                let mut staged = StagedFile::create(staging).map_err(AppError::io)?;
                while let Some(chunk) = field.chunk().await? {
                    all.update(&chunk);
                    staged.write(&chunk).await.map_err(AppError::io)?;
                }
                let (path, digest) = staged.finish().await.map_err(AppError::io)?;
                parts.bytes += digest.bytes;
                parts.files.push(path);
            }
            "modality" => parts.modality = Some(read_text(field, "modality").await?),
            "series_uid" => parts.series_uid = Some(read_text(field, "series_uid").await?),
            other => {
                return Err(AppError::unprocessable(format!(
                    "unknown form field `{other}`; expected file, modality, series_uid"
                )))
            }
        }
    }
    parts.sha256 = hex::encode(all.finalize());
    Ok(parts)
}

/// What the blocking decode step produced.
struct Decoded {
    format: StudyFormat,
    geometry: imaging::Geometry,
    volume_bytes: u64,
    volume_sha256: String,
}

/// Decodes the staged inputs, checks the modality and writes `volume.nii.gz`
/// beside them (runs on a blocking thread).
fn decode(
    staging: &FsPath,
    inputs: &[PathBuf],
    modality: Modality,
    options: &LoadOptions,
) -> Result<Decoded, AppError> {
    let loaded = imaging::load_study(inputs, options)?;
    if let Some(found) = loaded.metadata.modality.as_deref() {
        if Modality::parse(found) != Some(modality) {
            return Err(AppError::unprocessable(format!(
                "the upload says modality {} but the file's DICOM header says {}",
                modality.as_str(),
                found.trim()
            )));
        }
    }
    let volume_path = staging.join(STUDY_VOLUME);
    imaging::write_nifti_gz(&volume_path, &loaded.volume)?;
    if let Some(source) = &loaded.dicom_source {
        // results are written back as DICOM into this patient's study
        source.write_into(staging).map_err(AppError::io)?;
    }
    let (volume_bytes, volume_sha256) = sha256_file(&volume_path).map_err(AppError::io)?;
    Ok(Decoded {
        format: loaded.format,
        geometry: loaded.volume.geometry,
        volume_bytes,
        volume_sha256,
    })
}

fn format_name(f: StudyFormat) -> String {
    serde_json::to_value(f)
        .ok()
        .and_then(|v| v.as_str().map(str::to_owned))
        .unwrap_or_else(|| format!("{f:?}"))
}

/// Upload a study.
///
/// The body streams to disk; the study is decoded, validated (dimensions,
/// spacing, voxel limit, modality) and stored as a canonical NIfTI volume
/// before the row is recorded. A rejected upload leaves no file and no row.
#[utoipa::path(
    post,
    path = "/v1/studies",
    tag = "studies",
    request_body(content(
        (StudyUpload = "multipart/form-data"),
        (PullStudy = "application/json"),
    )),
    responses(
        (status = 201, description = "Stored", body = Study, headers(("Location" = String, description = "The study's URL"))),
        (status = 202, description = "A PACS pull accepted: the study is `importing`; poll it", body = PendingStudy, headers(("Location" = String, description = "The study's URL"))),
        (status = 400, description = "A malformed multipart body (no boundary, unreadable part headers) or JSON body", body = Problem, content_type = "application/problem+json"),
        (status = 502, description = "The PACS cannot be queried", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Larger than a configured limit", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not a supported format", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Header inconsistent with the data, bad geometry, wrong modality", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn upload_study(
    State(state): State<AppState>,
    Extension(principal): Extension<Principal>,
    request: axum::extract::Request,
) -> Result<Response, AppError> {
    let is_json = request
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|ct| {
            ct.split(';')
                .next()
                .is_some_and(|e| e.trim().eq_ignore_ascii_case("application/json"))
        });
    if is_json {
        let body = axum::body::to_bytes(request.into_body(), state.config.max_json_bytes)
            .await
            .map_err(|_| {
                AppError::client(
                    StatusCode::PAYLOAD_TOO_LARGE,
                    "too-large",
                    "Too large",
                    format!(
                        "a pull request body is at most {} bytes",
                        state.config.max_json_bytes
                    ),
                )
            })?;
        return super::pull::pull_study(state, &principal.tenant, body).await;
    }
    let layout = state.store.layout().clone();
    {
        // refused before a byte is read when the declared length cannot fit
        let declared = request
            .headers()
            .get(header::CONTENT_LENGTH)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.parse::<u64>().ok());
        let (root, reserve) = (layout.root().to_path_buf(), state.config.disk_reserve_bytes);
        tokio::task::spawn_blocking(move || {
            super::admission::check_space(&root, declared, reserve)
        })
        .await
        .map_err(AppError::internal)??;
    }
    let max_header = state.config.max_part_header_bytes;
    let (request, header_cap_hit) = super::multipart_guard::guard(request, max_header);
    let mut multipart = {
        use axum::extract::FromRequest;
        Multipart::from_request(request, &state).await?
    };
    let id = Uuid::now_v7();
    let staging = layout.tmp_dir().join(format!("study-{id}"));
    tokio::fs::create_dir_all(&staging)
        .await
        .map_err(AppError::io)?;
    let mut cleanup = RemoveOnDrop(Some(staging.clone()));

    let parts = receive(&mut multipart, &staging, state.config.max_upload_files)
        .await
        .map_err(|e| {
            if header_cap_hit.load(std::sync::atomic::Ordering::Relaxed) {
                super::multipart_guard::header_too_large(max_header)
            } else {
                e
            }
        })?;
    let modality_text = parts
        .modality
        .as_deref()
        .ok_or_else(|| AppError::unprocessable("form field `modality` (CT or NM) is required"))?;
    let modality = Modality::parse(modality_text).ok_or_else(|| {
        AppError::unprocessable(format!(
            "modality must be CT or NM, not `{}`",
            modality_text.trim()
        ))
    })?;
    if parts.files.is_empty() {
        return Err(AppError::unprocessable(
            "at least one `file` part is required",
        ));
    }

    let file_count = parts.files.len() as u32;
    let (bytes, sha256) = (parts.bytes, parts.sha256.clone());
    let inputs = {
        let staging = staging.clone();
        tokio::task::spawn_blocking(move || -> Result<Vec<PathBuf>, AppError> {
            let mut inputs = Vec::with_capacity(parts.files.len());
            for (i, temp) in parts.files.into_iter().enumerate() {
                let dest = staging.join(format!("input-{i:04}"));
                temp.persist(&dest).map_err(|e| AppError::io(e.error))?;
                inputs.push(dest);
            }
            Ok(inputs)
        })
        .await
        .map_err(AppError::internal)??
    };
    cleanup.disarm();
    let record = ingest_staged(
        &state,
        Ingest {
            id,
            staging,
            inputs,
            modality,
            series_uid: parts.series_uid.clone().filter(|s| !s.trim().is_empty()),
            bytes,
            sha256,
            instances: Vec::new(),
            import_attempts: None,
            tenant: principal.tenant.clone(),
        },
    )
    .await?;
    tracing::info!(study = %id, modality = modality.as_str(), files = file_count, bytes, dims = ?record.dims, "study stored");
    let location = format!("/v1/studies/{id}");
    Ok((
        StatusCode::CREATED,
        [(header::LOCATION, location)],
        Json(Study::from(record)),
    )
        .into_response())
}

/// Staged inputs ready for [`ingest_staged`].
pub(crate) struct Ingest {
    /// The study id.
    pub id: Uuid,
    /// The staging directory holding `inputs` (removed on failure).
    pub staging: PathBuf,
    /// The staged files.
    pub inputs: Vec<PathBuf>,
    /// Declared modality (checked against the DICOM header).
    pub modality: Modality,
    /// Series to load when the inputs hold several.
    pub series_uid: Option<String>,
    /// Bytes received.
    pub bytes: u64,
    /// SHA-256 of the bytes received.
    pub sha256: String,
    /// DICOM instances to record with the study.
    pub instances: Vec<InstanceRecord>,
    /// For a pull: the attempts it took (its import moves to `ready` with the row).
    pub import_attempts: Option<u32>,
    /// The tenant the study belongs to.
    pub tenant: String,
}

/// The one ingest every route shares (upload, PACS pull, STOW-RS): decodes the
/// staged inputs with every configured limit, writes the canonical volume,
/// moves the staging directory into place and records the study in one
/// transaction. A failure leaves no file and no row.
///
/// The decode passes the admission gate first: a request (upload, STOW-RS)
/// is refused with 503 + Retry-After when every slot is taken; a background
/// PACS pull (`import_attempts` set) waits for a slot instead.
pub(crate) async fn ingest_staged(state: &AppState, job: Ingest) -> Result<StudyRecord, AppError> {
    let mut cleanup = RemoveOnDrop(Some(job.staging.clone()));
    let permit = if job.import_attempts.is_some() {
        state.admission.wait_decode().await
    } else {
        state.admission.try_decode()?
    };
    let options = LoadOptions {
        max_voxels: state.config.max_voxels,
        max_decompressed_bytes: state.config.max_decompressed_bytes,
        series_uid: job.series_uid.clone(),
        keep_patient_identity: false,
        ..LoadOptions::default()
    };
    let file_count = job.inputs.len() as u32;
    let keep_raw = state.config.auth.keep_raw_inputs;
    let decoded = {
        let staging = job.staging.clone();
        let inputs = job.inputs.clone();
        let modality = job.modality;
        tokio::task::spawn_blocking(move || -> Result<Decoded, AppError> {
            // held while the decode's memory is, even if the request is dropped
            let _permit = permit;
            let decoded = decode(&staging, &inputs, modality, &options)?;
            if !keep_raw {
                // the raw files carry the full patient headers; the volume and
                // the de-identified DICOM sidecar are all later steps read
                for input in &inputs {
                    std::fs::remove_file(input).map_err(AppError::io)?;
                }
            }
            fsync_dir(&staging).map_err(AppError::io)?;
            Ok(decoded)
        })
        .await
        .map_err(AppError::internal)??
    };

    let layout = state.store.layout().clone();
    let final_dir = layout.study_dir(job.id);
    {
        let (from, to, parent) = (job.staging.clone(), final_dir.clone(), layout.studies_dir());
        tokio::task::spawn_blocking(move || {
            std::fs::rename(&from, &to)?;
            fsync_dir(&parent)
        })
        .await
        .map_err(AppError::internal)?
        .map_err(AppError::io)?;
    }
    cleanup.retarget(final_dir);

    let record = StudyRecord {
        id: job.id,
        modality: job.modality,
        format: format_name(decoded.format),
        dims: decoded.geometry.dims,
        spacing: decoded.geometry.spacing,
        index_to_lps: {
            let m = decoded.geometry.index_to_world();
            std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
        },
        file_count,
        bytes: job.bytes,
        sha256: job.sha256,
        volume_bytes: decoded.volume_bytes,
        volume_sha256: decoded.volume_sha256,
        created_at: now_ms(),
        tenant: job.tenant,
    };
    state
        .store
        .insert_study_with_instances(&record, &job.instances, job.import_attempts)
        .await?;
    cleanup.disarm();
    Ok(record)
}

/// Parses a path id; anything that is not a UUID names no resource (404).
pub fn parse_id(what: &str, raw: &str) -> Result<Uuid, AppError> {
    Uuid::parse_str(raw).map_err(|_| AppError::not_found(what, raw))
}

/// Get a study.
#[utoipa::path(
    get,
    path = "/v1/studies/{id}",
    tag = "studies",
    params(("id" = String, Path, description = "Study id")),
    responses(
        (status = 200, description = "A stored study (`state` ready) or an import (`importing`, `failed` with `problem`)", body = StudyResource),
        (status = 404, body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn get_study(
    State(state): State<AppState>,
    Path(raw): Path<String>,
) -> Result<Json<StudyResource>, AppError> {
    let id = parse_id("study", &raw)?;
    if let Some(s) = state.store.get_study(id).await? {
        return Ok(Json(StudyResource::Ready(Box::new(
            with_source(&state, s).await?,
        ))));
    }
    let pending = state
        .store
        .get_import(id)
        .await?
        .ok_or_else(|| AppError::not_found("study", &raw))?;
    Ok(Json(StudyResource::Pending(pending.into())))
}

/// A stored study's DTO, with its PACS source when it was pulled.
async fn with_source(state: &AppState, s: StudyRecord) -> Result<Study, AppError> {
    let import = state.store.get_import(s.id).await?;
    let mut dto = Study::from(s);
    dto.source = import.map(Into::into);
    Ok(dto)
}

/// List studies, newest first.
#[utoipa::path(
    get,
    path = "/v1/studies",
    tag = "studies",
    params(PageQuery),
    responses(
        (status = 200, description = "Stored studies and pending imports, newest first", body = Page<StudyResource>),
        (status = 400, body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn list_studies(
    State(state): State<AppState>,
    Extension(principal): Extension<Principal>,
    query: Result<Query<PageQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Json<Page<StudyResource>>, AppError> {
    let Query(q) = query?;
    let limit = page_limit(q.limit)?;
    let before = parse_cursor(q.cursor.as_deref())?;
    let tenant = &principal.tenant;
    let stored = state.store.list_studies(tenant, before, limit + 1).await?;
    let pending = state
        .store
        .list_pending_imports(tenant, before, limit + 1)
        .await?;
    let mut items = Vec::with_capacity(stored.len() + pending.len());
    for s in stored {
        items.push(StudyResource::Ready(Box::new(
            with_source(&state, s).await?,
        )));
    }
    items.extend(
        pending
            .into_iter()
            .map(|p| StudyResource::Pending(p.into())),
    );
    // both are UUIDv7 ids from one sequence: merge newest first
    items.sort_by_key(|r| std::cmp::Reverse(r.id()));
    let next_cursor = (items.len() > limit as usize).then(|| {
        items.truncate(limit as usize);
        items.last().map(|s| s.id().to_string()).unwrap_or_default()
    });
    Ok(Json(Page { items, next_cursor }))
}

/// Delete a study and its files, with the finished jobs made from it and
/// their artifacts (409 while a queued or running job uses it).
#[utoipa::path(
    delete,
    path = "/v1/studies/{id}",
    tag = "studies",
    params(("id" = String, Path, description = "Study id")),
    responses(
        (status = 204, description = "Deleted"),
        (status = 404, body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "A live job uses the study", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn delete_study(
    State(state): State<AppState>,
    Path(raw): Path<String>,
) -> Result<StatusCode, AppError> {
    let id = parse_id("study", &raw)?;
    match state.store.delete_study(id).await? {
        DeleteStudy::NotFound if state.store.delete_failed_import(id).await? => {
            Ok(StatusCode::NO_CONTENT)
        }
        DeleteStudy::NotFound => match state.store.get_import(id).await? {
            Some(_) => Err(AppError::conflict(
                "the study is still importing from its PACS; wait for `ready` or `failed`",
            )),
            None => Err(AppError::not_found("study", &raw)),
        },
        DeleteStudy::InUse => Err(AppError::conflict(
            "a queued or running job uses this study; cancel it or wait for it to finish",
        )),
        DeleteStudy::Deleted(jobs) => {
            let layout = state.store.layout();
            let mut dirs = vec![layout.study_dir(id)];
            dirs.extend(jobs.iter().map(|j| layout.job_dir(*j)));
            remove_dirs(dirs).await?;
            tracing::info!(study = %id, jobs = jobs.len(), "study deleted with the jobs made from it");
            Ok(StatusCode::NO_CONTENT)
        }
    }
}

/// Removes directories (a missing one is already gone).
pub(crate) async fn remove_dirs(dirs: Vec<PathBuf>) -> Result<(), AppError> {
    tokio::task::spawn_blocking(move || -> std::io::Result<()> {
        for dir in dirs {
            match std::fs::remove_dir_all(&dir) {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(e),
                _ => {}
            }
        }
        Ok(())
    })
    .await
    .map_err(AppError::internal)?
    .map_err(AppError::internal)
}

/// Download a study's canonical volume (NIfTI-1, gzip; LPS geometry written as RAS).
#[utoipa::path(
    get,
    path = "/v1/studies/{id}/volume",
    tag = "studies",
    params(("id" = String, Path, description = "Study id")),
    responses(
        (status = 200, description = "The volume", content_type = "application/gzip"),
        (status = 206, description = "Partial content (Range)"),
        (status = 304, description = "Not modified (If-None-Match)"),
        (status = 404, body = Problem, content_type = "application/problem+json"),
        (status = 416, body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn get_study_volume(
    State(state): State<AppState>,
    Path(raw): Path<String>,
    headers: HeaderMap,
) -> Result<Response, AppError> {
    let id = parse_id("study", &raw)?;
    let s = state
        .store
        .get_study(id)
        .await?
        .ok_or_else(|| AppError::not_found("study", &raw))?;
    serve_file(
        &state.store.layout().study_volume(id),
        "application/gzip",
        s.volume_bytes,
        &s.volume_sha256,
        STUDY_VOLUME,
        &headers,
    )
    .await
}
