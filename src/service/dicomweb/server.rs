//! What cardiofuse serves as a DICOMweb peer: STOW-RS (`POST
//! /dicom-web/studies`) and QIDO-RS over the instances it holds.
//!
//! A STOW-RS body streams part by part to staged files (the upload limits
//! apply to the whole body). Each part is identified on its own: a malformed
//! or hostile part fails that instance only. The good instances are grouped
//! by SeriesInstanceUID; each CT or NM series goes through the same ingest as
//! an upload and becomes one cardiofuse study.

use super::{attr, attr_str, identify_dicom_part, is_dicom_part, read_related, related_boundary};
use super::{MultipartError, DICOM_JSON};
use crate::auth::Principal;
use crate::service::error::{AppError, Problem};
use crate::service::studies::{ingest_staged, Ingest};
use crate::service::AppState;
use crate::store::pacs::InstanceRecord;
use crate::store::studies::Modality;
use axum::body::Body;
use axum::extract::{Path, Query, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Extension;
use serde_json::{json, Map, Value};
use std::collections::BTreeMap;
use std::path::PathBuf;
use uuid::Uuid;

/// STOW-RS failure reasons (PS3.18 table I.2-1 / PS3.4 annex C status codes).
pub mod reason {
    /// Processing failure (the series could not be decoded as a volume).
    pub const PROCESSING_FAILURE: u16 = 0x0110;
    /// Referenced SOP Class not supported (not an image, or not CT/NM).
    pub const SOP_CLASS_NOT_SUPPORTED: u16 = 0x0122;
    /// Out of resources (a limit).
    pub const OUT_OF_RESOURCES: u16 = 0xA700;
    /// Data set does not match the request (another study than the URL names).
    pub const DOES_NOT_MATCH: u16 = 0xA900;
    /// Cannot understand (not a readable DICOM Part 10 file).
    pub const CANNOT_UNDERSTAND: u16 = 0xC000;
}

struct Failed {
    sop_class_uid: Option<String>,
    sop_instance_uid: Option<String>,
    reason: u16,
    why: String,
}

struct Stored {
    sop_class_uid: String,
    sop_instance_uid: String,
    study_instance_uid: String,
    study_id: Uuid,
}

struct Good {
    path: PathBuf,
    bytes: u64,
    identity: crate::imaging::DicomIdentity,
}

fn base_url(headers: &HeaderMap) -> String {
    let host = headers
        .get(header::HOST)
        .and_then(|h| h.to_str().ok())
        .filter(|h| h.bytes().all(|b| b.is_ascii_graphic()))
        .unwrap_or("localhost");
    format!("http://{host}")
}

/// Store instances (STOW-RS).
///
/// The body is `multipart/related; type="application/dicom"`, one DICOM Part
/// 10 file a part. The response is the STOW-RS dicom+json data set:
/// ReferencedSOPSequence (0008,1199) for stored instances, FailedSOPSequence
/// (0008,1198) with a FailureReason per failed one (and a `Warning` header
/// saying why), RetrieveURL (0008,1190) of the cardiofuse study. 200 when all
/// were stored, 202 when some failed, 409 when none was stored.
#[utoipa::path(
    post,
    path = "/dicom-web/studies",
    tag = "dicomweb",
    request_body(content = Vec<u8>, content_type = "multipart/related"),
    responses(
        (status = 200, description = "Every instance stored", content_type = "application/dicom+json"),
        (status = 202, description = "Some instances failed (FailedSOPSequence)", content_type = "application/dicom+json"),
        (status = 409, description = "No instance stored (FailedSOPSequence)", content_type = "application/dicom+json"),
        (status = 400, description = "The multipart body cannot be read", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "More parts or bytes than the upload limits", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not multipart/related of application/dicom", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn stow(
    State(state): State<AppState>,
    Extension(principal): Extension<Principal>,
    headers: HeaderMap,
    body: Body,
) -> Result<Response, AppError> {
    stow_inner(state, &principal.tenant, headers, body, None).await
}

/// Store instances into one study (STOW-RS); an instance of another study fails (0xA900).
#[utoipa::path(
    post,
    path = "/dicom-web/studies/{study}",
    tag = "dicomweb",
    params(("study" = String, Path, description = "StudyInstanceUID every instance must carry", pattern = r"^(0|[1-9][0-9]*)(\.(0|[1-9][0-9]*))*$", max_length = 64)),
    request_body(content = Vec<u8>, content_type = "multipart/related"),
    responses(
        (status = 200, description = "Every instance stored", content_type = "application/dicom+json"),
        (status = 202, description = "Some instances failed", content_type = "application/dicom+json"),
        (status = 409, description = "No instance stored", content_type = "application/dicom+json"),
        (status = 400, body = Problem, content_type = "application/problem+json"),
        (status = 413, body = Problem, content_type = "application/problem+json"),
        (status = 415, body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn stow_study(
    State(state): State<AppState>,
    Extension(principal): Extension<Principal>,
    Path(study): Path<String>,
    headers: HeaderMap,
    body: Body,
) -> Result<Response, AppError> {
    if !super::valid_uid(&study) {
        return Err(AppError::bad_request(format!(
            "`{}` is not a DICOM UID",
            study.chars().take(80).collect::<String>()
        )));
    }
    stow_inner(state, &principal.tenant, headers, body, Some(study)).await
}

async fn stow_inner(
    state: AppState,
    tenant: &str,
    headers: HeaderMap,
    body: Body,
    only_study: Option<String>,
) -> Result<Response, AppError> {
    let ct = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or_default();
    let (boundary, kind) = related_boundary(ct).ok_or_else(|| {
        AppError::client(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported-media-type",
            "Unsupported media type",
            r#"STOW-RS takes multipart/related; type="application/dicom"; boundary=…"#,
        )
    })?;
    if let Some(k) = kind.as_deref() {
        if !k.eq_ignore_ascii_case(super::APPLICATION_DICOM) {
            return Err(AppError::client(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported-media-type",
                "Unsupported media type",
                format!("only type=\"application/dicom\" parts are accepted, not `{k}` (no DICOM JSON or bulk data)"),
            ));
        }
    }
    let request_id = Uuid::now_v7();
    let staging = state
        .store
        .layout()
        .tmp_dir()
        .join(format!("stow-{request_id}"));
    tokio::fs::create_dir_all(&staging)
        .await
        .map_err(AppError::internal)?;
    let _cleanup = RemoveDir(staging.clone());
    let parts = read_related(
        body.into_data_stream(),
        &boundary,
        &staging,
        state.config.max_upload_files,
        state.config.max_upload_bytes,
    )
    .await
    .map_err(|e| match e {
        MultipartError::TooManyParts(_) | MultipartError::TooLarge(_) => AppError::client(
            StatusCode::PAYLOAD_TOO_LARGE,
            "too-large",
            "Too large",
            format!("{e}; split the push (--max-upload-files, --max-upload-bytes)"),
        ),
        MultipartError::Io(e) => AppError::internal(e),
        other => AppError::bad_request(other.to_string()),
    })?;

    // identify each part on its own (blocking: parsing)
    let max_inflated = state.config.max_decompressed_bytes;
    let mut failed = Vec::new();
    let mut good: Vec<Good> = Vec::new();
    for (i, part) in parts.into_iter().enumerate() {
        if !is_dicom_part(part.content_type.as_deref()) {
            failed.push(Failed {
                sop_class_uid: None,
                sop_instance_uid: None,
                reason: reason::CANNOT_UNDERSTAND,
                why: format!(
                    "part {i}: content type {} is not application/dicom",
                    part.content_type.as_deref().unwrap_or("(none)")
                ),
            });
            continue;
        }
        let path = part.path.keep().map_err(AppError::internal)?;
        let (path, identity) = tokio::task::spawn_blocking(move || {
            let id = identify_dicom_part(&path, max_inflated);
            (path, id)
        })
        .await
        .map_err(AppError::internal)?;
        match identity {
            Err(why) => failed.push(Failed {
                sop_class_uid: None,
                sop_instance_uid: None,
                reason: reason::CANNOT_UNDERSTAND,
                why: format!("part {i}: {why}"),
            }),
            Ok(identity) => {
                let fail = |reason, why: String| Failed {
                    sop_class_uid: Some(identity.sop_class_uid.clone()),
                    sop_instance_uid: Some(identity.sop_instance_uid.clone()),
                    reason,
                    why: format!("part {i}: {why}"),
                };
                let modality_ok = identity
                    .modality
                    .as_deref()
                    .and_then(Modality::parse)
                    .is_some();
                if only_study
                    .as_deref()
                    .is_some_and(|s| s != identity.study_instance_uid)
                {
                    failed.push(fail(
                        reason::DOES_NOT_MATCH,
                        "the instance belongs to another study than the URL names".into(),
                    ));
                } else if !identity.has_pixels || !modality_ok {
                    failed.push(fail(
                        reason::SOP_CLASS_NOT_SUPPORTED,
                        format!(
                            "cardiofuse keeps CT and NM images only (modality {}, {})",
                            identity.modality.as_deref().unwrap_or("absent"),
                            if identity.has_pixels {
                                "with pixels"
                            } else {
                                "no PixelData"
                            }
                        ),
                    ));
                } else {
                    good.push(Good {
                        path,
                        bytes: part.bytes,
                        identity,
                    });
                }
            }
        }
    }

    // group by series, one study each
    let mut groups: BTreeMap<String, Vec<Good>> = BTreeMap::new();
    for g in good {
        groups
            .entry(g.identity.series_instance_uid.clone())
            .or_default()
            .push(g);
    }
    let mut stored: Vec<Stored> = Vec::new();
    for (series, members) in groups {
        let uids: Vec<String> = members
            .iter()
            .map(|m| m.identity.sop_instance_uid.clone())
            .collect();
        let known = state.store.known_instances(tenant, &uids).await?;
        if known.len() == uids.len() {
            // a repeated push: already held, nothing new to build
            let existing = state
                .store
                .dicom_series(
                    tenant,
                    Some(&members[0].identity.study_instance_uid),
                    10_000,
                    0,
                )
                .await?
                .into_iter()
                .find(|s| s.series_instance_uid == series)
                .and_then(|s| Uuid::parse_str(&s.study_id).ok());
            if let Some(study_id) = existing {
                stored.extend(members.into_iter().map(|m| Stored {
                    sop_class_uid: m.identity.sop_class_uid,
                    sop_instance_uid: m.identity.sop_instance_uid,
                    study_instance_uid: m.identity.study_instance_uid,
                    study_id,
                }));
                continue;
            }
        }
        let outcome = store_series(&state, tenant, &staging, &series, &members).await;
        match outcome {
            Ok(study_id) => {
                tracing::info!(study = %study_id, instances = members.len(), "STOW-RS series stored as a study");
                stored.extend(members.into_iter().map(|m| Stored {
                    sop_class_uid: m.identity.sop_class_uid,
                    sop_instance_uid: m.identity.sop_instance_uid,
                    study_instance_uid: m.identity.study_instance_uid,
                    study_id,
                }));
            }
            Err(e) => {
                let problem = e.problem();
                let why = problem.detail.unwrap_or(problem.title);
                let code = if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
                    reason::OUT_OF_RESOURCES
                } else {
                    reason::PROCESSING_FAILURE
                };
                tracing::info!(instances = members.len(), reason = %why, "STOW-RS series refused");
                failed.extend(members.into_iter().map(|m| Failed {
                    sop_class_uid: Some(m.identity.sop_class_uid),
                    sop_instance_uid: Some(m.identity.sop_instance_uid),
                    reason: code,
                    why: format!("series {series}: {why}"),
                }));
            }
        }
    }
    Ok(stow_response(&base_url(&headers), &stored, &failed))
}

/// Moves one series' files into their own staging directory and ingests them.
async fn store_series(
    state: &AppState,
    tenant: &str,
    staging: &std::path::Path,
    series: &str,
    members: &[Good],
) -> Result<Uuid, AppError> {
    let id = Uuid::now_v7();
    let dir = staging.join(format!("study-{id}"));
    tokio::fs::create_dir_all(&dir)
        .await
        .map_err(AppError::internal)?;
    let mut inputs = Vec::with_capacity(members.len());
    let mut bytes = 0u64;
    for (i, m) in members.iter().enumerate() {
        let dest = dir.join(format!("input-{i:04}"));
        tokio::fs::rename(&m.path, &dest)
            .await
            .map_err(AppError::internal)?;
        bytes += m.bytes;
        inputs.push(dest);
    }
    let modality = members[0]
        .identity
        .modality
        .as_deref()
        .and_then(Modality::parse)
        .ok_or_else(|| AppError::unprocessable("modality is not CT or NM"))?;
    let instances = members
        .iter()
        .map(|m| InstanceRecord {
            sop_instance_uid: m.identity.sop_instance_uid.clone(),
            study_id: id.to_string(),
            study_instance_uid: m.identity.study_instance_uid.clone(),
            series_instance_uid: m.identity.series_instance_uid.clone(),
            sop_class_uid: m.identity.sop_class_uid.clone(),
            modality: modality.as_str().to_owned(),
            instance_number: m.identity.instance_number,
            number_of_frames: i64::from(m.identity.number_of_frames),
        })
        .collect();
    let sha256 = {
        // the hash of the files as received, concatenated in part order
        use sha2::Digest;
        let mut all = sha2::Sha256::new();
        for p in &inputs {
            let data = tokio::fs::read(p).await.map_err(AppError::internal)?;
            all.update(&data);
        }
        hex::encode(all.finalize())
    };
    ingest_staged(
        state,
        Ingest {
            id,
            staging: dir,
            inputs,
            modality,
            series_uid: Some(series.to_owned()),
            bytes,
            sha256,
            instances,
            import_attempts: None,
            tenant: tenant.to_owned(),
        },
    )
    .await?;
    Ok(id)
}

fn stow_response(base: &str, stored: &[Stored], failed: &[Failed]) -> Response {
    let mut out = Map::new();
    let studies: std::collections::BTreeSet<Uuid> = stored.iter().map(|s| s.study_id).collect();
    if studies.len() == 1 {
        let id = studies.iter().next().expect("one");
        out.insert(
            "00081190".into(),
            attr("UR", vec![json!(format!("{base}/v1/studies/{id}"))]),
        );
    }
    if !failed.is_empty() {
        let items: Vec<Value> = failed
            .iter()
            .map(|f| {
                let mut item = Map::new();
                item.insert(
                    "00081150".into(),
                    attr("UI", f.sop_class_uid.iter().map(|u| json!(u)).collect()),
                );
                item.insert(
                    "00081155".into(),
                    attr("UI", f.sop_instance_uid.iter().map(|u| json!(u)).collect()),
                );
                item.insert("00081197".into(), attr("US", vec![json!(f.reason)]));
                Value::Object(item)
            })
            .collect();
        out.insert("00081198".into(), attr("SQ", items));
    }
    if !stored.is_empty() {
        let items: Vec<Value> = stored
            .iter()
            .map(|s| {
                json!({
                    "00081150": attr_str("UI", &s.sop_class_uid),
                    "00081155": attr_str("UI", &s.sop_instance_uid),
                    "00081190": attr("UR", vec![json!(format!("{base}/v1/studies/{}", s.study_id))]),
                    "0020000D": attr_str("UI", &s.study_instance_uid),
                })
            })
            .collect();
        out.insert("00081199".into(), attr("SQ", items));
    }
    let status = match (stored.is_empty(), failed.is_empty()) {
        (_, true) => StatusCode::OK,
        (false, false) => StatusCode::ACCEPTED,
        (true, false) => StatusCode::CONFLICT,
    };
    let mut resp = (
        status,
        [(header::CONTENT_TYPE, DICOM_JSON)],
        Value::Object(out).to_string(),
    )
        .into_response();
    // PS3.18 §8.4.3: why each instance failed, as Warning headers (bounded)
    for f in failed.iter().take(20) {
        let text: String = f
            .why
            .chars()
            .filter(|c| c.is_ascii_graphic() || *c == ' ')
            .filter(|c| *c != '"')
            .take(300)
            .collect();
        if let Ok(v) = HeaderValue::from_str(&format!("299 cardiofuse \"{text}\"")) {
            resp.headers_mut().append(header::WARNING, v);
        }
    }
    resp
}

/// Removes a staging directory when the request ends, however it ends.
struct RemoveDir(PathBuf);

impl Drop for RemoveDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// QIDO-RS paging and matching.
#[derive(Debug, serde::Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct QidoQuery {
    /// Match one StudyInstanceUID (studies search only).
    #[serde(rename = "StudyInstanceUID", alias = "0020000D")]
    #[param(pattern = r"^(0|[1-9][0-9]*)(\.(0|[1-9][0-9]*))*$", max_length = 64)]
    pub study_instance_uid: Option<String>,
    /// At most this many results (default and cap 1000).
    #[param(minimum = 1, maximum = 1000)]
    pub limit: Option<u32>,
    /// Skip this many.
    #[param(minimum = 0, maximum = 2147483647)]
    pub offset: Option<u32>,
}

/// The page a QIDO query asks for, refused (400) outside the bounds its
/// parameters declare.
fn page(q: &QidoQuery) -> Result<(u32, u32), AppError> {
    let limit = crate::service::dto::bounded_limit(q.limit, 1000, 1000)?;
    let offset = q.offset.unwrap_or(0);
    if i32::try_from(offset).is_err() {
        return Err(AppError::bad_request(format!(
            "offset {offset} is above 2147483647"
        )));
    }
    Ok((limit, offset))
}

fn dicom_json(items: Vec<Value>) -> Response {
    (
        StatusCode::OK,
        [(header::CONTENT_TYPE, DICOM_JSON)],
        Value::Array(items).to_string(),
    )
        .into_response()
}

fn check_uid(uid: &str) -> Result<(), AppError> {
    if super::valid_uid(uid) {
        Ok(())
    } else {
        Err(AppError::bad_request(format!(
            "`{}` is not a DICOM UID",
            uid.chars().take(80).collect::<String>()
        )))
    }
}

/// Search the DICOM studies cardiofuse holds (QIDO-RS).
#[utoipa::path(
    get,
    path = "/dicom-web/studies",
    tag = "dicomweb",
    params(QidoQuery),
    responses(
        (status = 200, description = "DICOM JSON array: StudyInstanceUID, ModalitiesInStudy, NumberOfStudyRelatedSeries/Instances", content_type = "application/dicom+json"),
        (status = 400, body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn qido_studies(
    State(state): State<AppState>,
    Extension(principal): Extension<Principal>,
    query: Result<Query<QidoQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, AppError> {
    let Query(q) = query?;
    if let Some(u) = &q.study_instance_uid {
        check_uid(u)?;
    }
    let (limit, offset) = page(&q)?;
    let rows = state
        .store
        .dicom_studies(
            &principal.tenant,
            q.study_instance_uid.as_deref(),
            limit,
            offset,
        )
        .await?;
    Ok(dicom_json(
        rows.into_iter()
            .map(|r| {
                json!({
                    "0020000D": attr_str("UI", &r.study_instance_uid),
                    "00080061": attr("CS", r.modalities.split(',').map(|m| json!(m)).collect()),
                    "00201206": attr("IS", vec![json!(r.series)]),
                    "00201208": attr("IS", vec![json!(r.instances)]),
                })
            })
            .collect(),
    ))
}

/// Search the series of one DICOM study cardiofuse holds (QIDO-RS).
///
/// RetrieveURL (0008,1190) of each series is the cardiofuse study built from it.
#[utoipa::path(
    get,
    path = "/dicom-web/studies/{study}/series",
    tag = "dicomweb",
    params(("study" = String, Path, description = "StudyInstanceUID", pattern = r"^(0|[1-9][0-9]*)(\.(0|[1-9][0-9]*))*$", max_length = 64), QidoQuery),
    responses(
        (status = 200, description = "DICOM JSON array of series", content_type = "application/dicom+json"),
        (status = 400, body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn qido_series(
    State(state): State<AppState>,
    Extension(principal): Extension<Principal>,
    Path(study): Path<String>,
    headers: HeaderMap,
    query: Result<Query<QidoQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, AppError> {
    let Query(q) = query?;
    check_uid(&study)?;
    let (limit, offset) = page(&q)?;
    let base = base_url(&headers);
    let rows = state
        .store
        .dicom_series(&principal.tenant, Some(&study), limit, offset)
        .await?;
    Ok(dicom_json(
        rows.into_iter()
            .map(|r| {
                json!({
                    "0020000D": attr_str("UI", &r.study_instance_uid),
                    "0020000E": attr_str("UI", &r.series_instance_uid),
                    "00080060": attr_str("CS", &r.modality),
                    "00201209": attr("IS", vec![json!(r.instances)]),
                    "00081190": attr("UR", vec![json!(format!("{base}/v1/studies/{}", r.study_id))]),
                })
            })
            .collect(),
    ))
}

/// Search the instances of one series cardiofuse holds (QIDO-RS).
#[utoipa::path(
    get,
    path = "/dicom-web/studies/{study}/series/{series}/instances",
    tag = "dicomweb",
    params(
        ("study" = String, Path, description = "StudyInstanceUID", pattern = r"^(0|[1-9][0-9]*)(\.(0|[1-9][0-9]*))*$", max_length = 64),
        ("series" = String, Path, description = "SeriesInstanceUID", pattern = r"^(0|[1-9][0-9]*)(\.(0|[1-9][0-9]*))*$", max_length = 64),
        QidoQuery
    ),
    responses(
        (status = 200, description = "DICOM JSON array of instances", content_type = "application/dicom+json"),
        (status = 400, body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn qido_instances(
    State(state): State<AppState>,
    Extension(principal): Extension<Principal>,
    Path((study, series)): Path<(String, String)>,
    query: Result<Query<QidoQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, AppError> {
    let Query(q) = query?;
    check_uid(&study)?;
    check_uid(&series)?;
    let (limit, offset) = page(&q)?;
    let rows = state
        .store
        .dicom_instances(&principal.tenant, &study, &series, limit, offset)
        .await?;
    Ok(dicom_json(
        rows.into_iter()
            .map(|r| {
                let mut o = json!({
                    "00080016": attr_str("UI", &r.sop_class_uid),
                    "00080018": attr_str("UI", &r.sop_instance_uid),
                    "0020000D": attr_str("UI", &r.study_instance_uid),
                    "0020000E": attr_str("UI", &r.series_instance_uid),
                    "00080060": attr_str("CS", &r.modality),
                    "00280008": attr("IS", vec![json!(r.number_of_frames)]),
                });
                if let Some(n) = r.instance_number {
                    o["00200013"] = attr("IS", vec![json!(n)]);
                }
                o
            })
            .collect(),
    ))
}
