//! `POST /v1/studies` with a JSON body: pull one series from a configured PACS.
//!
//! The request is answered once the series is known (QIDO-RS, so an unknown
//! or ambiguous series is a 422 before anything is created); the retrieval
//! (WADO-RS, streamed to disk) and the ingest run in the background while
//! the study shows `importing`. Transient PACS faults (refused connection,
//! 5xx, a stall past the read timeout, a truncated body) are retried
//! `retries` times with the job backoff; then the study is `failed` with a
//! problem object and nothing of it is kept.

use super::dicomweb::client::{PacsClient, PacsError, RemoteSeries};
use super::dicomweb::identify_dicom_part;
use super::dto::{PendingStudy, PullStudy};
use super::error::{AppError, Problem};
use super::studies::{ingest_staged, Ingest};
use super::AppState;
use crate::store::clock::now_ms;
use crate::store::pacs::{ImportRecord, ImportState, InstanceRecord};
use crate::store::studies::Modality;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use sha2::{Digest, Sha256};
use uuid::Uuid;

/// Runs `op` until it succeeds, fails permanently or has been tried `1 + retries` times.
async fn with_retries<T, F, Fut>(
    state: &AppState,
    retries: u32,
    mut op: F,
) -> (Result<T, PacsError>, u32)
where
    F: FnMut(u32) -> Fut,
    Fut: std::future::Future<Output = Result<T, PacsError>>,
{
    let mut attempt = 1;
    loop {
        match op(attempt).await {
            Ok(v) => return (Ok(v), attempt),
            Err(e) if e.transient() && attempt <= retries => {
                tracing::warn!(attempt, error = %e, "PACS request failed; retrying");
                tokio::time::sleep(state.config.retry_backoff(attempt)).await;
                attempt += 1;
            }
            Err(e) => return (Err(e), attempt),
        }
    }
}

fn describe(series: &[RemoteSeries]) -> String {
    if series.is_empty() {
        return "none".into();
    }
    series
        .iter()
        .map(|s| {
            format!(
                "{} ({}, {} instances{})",
                s.series_instance_uid,
                s.modality.as_deref().unwrap_or("no modality"),
                s.instances.map_or("?".into(), |n| n.to_string()),
                s.description
                    .as_deref()
                    .map(|d| format!(", \"{d}\""))
                    .unwrap_or_default()
            )
        })
        .collect::<Vec<_>>()
        .join("; ")
}

/// Picks the series to pull: the one named, or the one of the modality.
fn pick_series(
    listed: &[RemoteSeries],
    wanted: Option<&str>,
    modality: Modality,
) -> Result<String, AppError> {
    let of_modality = |s: &&RemoteSeries| {
        s.modality
            .as_deref()
            .and_then(Modality::parse)
            .is_some_and(|m| m == modality)
    };
    match wanted {
        Some(uid) => {
            let found = listed
                .iter()
                .find(|s| s.series_instance_uid == uid)
                .ok_or_else(|| {
                    AppError::unprocessable(format!(
                        "the PACS holds no series {uid} in that study; its series: {}",
                        describe(listed)
                    ))
                })?;
            if let Some(m) = found.modality.as_deref() {
                if Modality::parse(m) != Some(modality) {
                    return Err(AppError::unprocessable(format!(
                        "series {uid} has modality {m}, not {}",
                        modality.as_str()
                    )));
                }
            }
            Ok(uid.to_owned())
        }
        None => {
            let matching: Vec<&RemoteSeries> = listed.iter().filter(of_modality).collect();
            match matching.as_slice() {
                [one] => Ok(one.series_instance_uid.clone()),
                [] => Err(AppError::unprocessable(format!(
                    "the study has no {} series on the PACS; its series: {}",
                    modality.as_str(),
                    describe(listed)
                ))),
                several => Err(AppError::unprocessable(format!(
                    "the study has {} {} series; name one as source.series_instance_uid: {}",
                    several.len(),
                    modality.as_str(),
                    describe(&several.iter().map(|s| (*s).clone()).collect::<Vec<_>>())
                ))),
            }
        }
    }
}

/// Handles the JSON form of `POST /v1/studies` (called by the upload route
/// after it looked at the content type).
pub(crate) async fn pull_study(
    state: AppState,
    tenant: &str,
    body: axum::body::Bytes,
) -> Result<Response, AppError> {
    let req: PullStudy = serde_json::from_slice(&body)
        .map_err(|e| AppError::unprocessable(format!("invalid pull request: {e}")))?;
    let client = state.pacs.get(&req.source.pacs).cloned().ok_or_else(|| {
        AppError::unprocessable(format!(
            "no PACS named `{}` is configured (configured: {})",
            req.source.pacs.chars().take(64).collect::<String>(),
            match state.pacs.names() {
                n if n.is_empty() => "none; start the server with --pacs NAME=URL".into(),
                n => n.join(", "),
            }
        ))
    })?;
    let study_uid = req.source.study_instance_uid.trim().to_owned();
    let wanted = req
        .source
        .series_instance_uid
        .as_deref()
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(str::to_owned);
    for uid in std::iter::once(&study_uid).chain(wanted.iter()) {
        if !super::dicomweb::valid_uid(uid) {
            return Err(AppError::unprocessable(format!(
                "`{}` is not a DICOM UID",
                uid.chars().take(80).collect::<String>()
            )));
        }
    }
    let retries = client.endpoint().retries;
    let (listed, _) = with_retries(&state, retries, |_| client.search_series(&study_uid)).await;
    let listed = listed.map_err(|e| {
        AppError::bad_gateway(format!(
            "QIDO-RS on PACS `{}` failed after {} attempts: {e}",
            client.endpoint().name,
            retries + 1
        ))
    })?;
    if listed.is_empty() {
        return Err(AppError::unprocessable(format!(
            "PACS `{}` holds no study {study_uid}",
            client.endpoint().name
        )));
    }
    let series_uid = pick_series(&listed, wanted.as_deref(), req.modality)?;

    let record = ImportRecord {
        id: Uuid::now_v7(),
        modality: req.modality,
        pacs: client.endpoint().name.clone(),
        study_instance_uid: study_uid,
        series_instance_uid: series_uid,
        state: ImportState::Importing,
        attempts: 0,
        error: None,
        created_at: now_ms(),
        tenant: tenant.to_owned(),
    };
    state.store.insert_import(&record).await?;
    tracing::info!(study = %record.id, pacs = %record.pacs, modality = record.modality.as_str(), "PACS import started");
    tokio::spawn(run_import(state.clone(), client, record.clone()));
    let location = format!("/v1/studies/{}", record.id);
    Ok((
        StatusCode::ACCEPTED,
        [(header::LOCATION, location)],
        Json(PendingStudy::from(record)),
    )
        .into_response())
}

/// Retrieves, ingests and records one import; every outcome ends in `ready` or `failed`.
async fn run_import(state: AppState, client: PacsClient, record: ImportRecord) {
    let id = record.id;
    let (outcome, attempts) = import_once_with_retries(&state, &client, &record).await;
    let result = match outcome {
        Ok(()) => Ok(()),
        Err(problem) => {
            tracing::warn!(study = %id, detail = problem.detail.as_deref().unwrap_or(""), "PACS import failed");
            let value = serde_json::to_value(&problem).unwrap_or_default();
            state
                .store
                .finish_import(id, ImportState::Failed, attempts, Some(&value))
                .await
        }
    };
    if let Err(e) = result {
        tracing::error!(study = %id, error = %e, "cannot record the import's outcome");
    }
}

async fn import_once_with_retries(
    state: &AppState,
    client: &PacsClient,
    record: &ImportRecord,
) -> (Result<(), Problem>, u32) {
    let retries = client.endpoint().retries;
    let layout = state.store.layout().clone();
    let (parts, attempts) = with_retries(state, retries, |attempt| {
        let staging = layout
            .tmp_dir()
            .join(format!("import-{}-{attempt}", record.id));
        async move {
            tokio::fs::create_dir_all(&staging)
                .await
                .map_err(|e| PacsError::Io(e.to_string()))?;
            let got = client
                .retrieve_series(
                    &record.study_instance_uid,
                    &record.series_instance_uid,
                    &staging,
                    state.config.max_upload_files,
                    state.config.max_upload_bytes,
                )
                .await;
            match got {
                Ok(parts) => Ok((staging, parts)),
                Err(e) => {
                    let _ = tokio::fs::remove_dir_all(&staging).await;
                    Err(e)
                }
            }
        }
    })
    .await;
    let (staging, parts) = match parts {
        Ok(p) => p,
        Err(e) => {
            let detail = format!(
                "WADO-RS retrieval from PACS `{}` failed after {attempts} attempt(s): {e}",
                client.endpoint().name
            );
            let err = if matches!(e, PacsError::TooLarge(_)) {
                AppError::client(
                    StatusCode::PAYLOAD_TOO_LARGE,
                    "too-large",
                    "Too large",
                    detail,
                )
            } else {
                AppError::bad_gateway(detail)
            };
            return (Err(err.problem()), attempts);
        }
    };
    let ingest = prepare(state, record, staging.clone(), parts).await;
    let outcome = match ingest {
        Ok(job) => ingest_staged(
            state,
            Ingest {
                import_attempts: Some(attempts),
                ..job
            },
        )
        .await
        .map(|study| {
            tracing::info!(study = %study.id, dims = ?study.dims, "PACS import ready");
        }),
        Err(e) => {
            let _ = tokio::fs::remove_dir_all(&staging).await;
            Err(e)
        }
    };
    (outcome.map_err(|e| e.problem()), attempts)
}

/// Names the staged parts `input-NNNN`, hashes them and identifies each
/// (for QIDO-RS); decoding is the ingest's.
async fn prepare(
    state: &AppState,
    record: &ImportRecord,
    staging: std::path::PathBuf,
    parts: Vec<super::dicomweb::StagedPart>,
) -> Result<Ingest, AppError> {
    let max_inflated = state.config.max_decompressed_bytes;
    let modality = record.modality;
    let id = record.id;
    let tenant = record.tenant.clone();
    let dir = staging.clone();
    tokio::task::spawn_blocking(move || -> Result<Ingest, AppError> {
        let mut inputs = Vec::with_capacity(parts.len());
        let mut instances = Vec::new();
        let mut all = Sha256::new();
        let mut bytes = 0u64;
        for (i, part) in parts.into_iter().enumerate() {
            let dest = dir.join(format!("input-{i:04}"));
            part.path
                .persist(&dest)
                .map_err(|e| AppError::internal(e.error))?;
            let data = std::fs::read(&dest).map_err(AppError::internal)?;
            all.update(&data);
            bytes += data.len() as u64;
            drop(data);
            if let Ok(ident) = identify_dicom_part(&dest, max_inflated) {
                instances.push(InstanceRecord {
                    sop_instance_uid: ident.sop_instance_uid,
                    study_id: id.to_string(),
                    study_instance_uid: ident.study_instance_uid,
                    series_instance_uid: ident.series_instance_uid,
                    sop_class_uid: ident.sop_class_uid,
                    modality: modality.as_str().to_owned(),
                    instance_number: ident.instance_number,
                    number_of_frames: i64::from(ident.number_of_frames),
                });
            }
            inputs.push(dest);
        }
        Ok(Ingest {
            id,
            staging: dir,
            inputs,
            modality,
            series_uid: None,
            bytes,
            sha256: hex::encode(all.finalize()),
            instances,
            import_attempts: None,
            tenant,
        })
    })
    .await
    .map_err(AppError::internal)?
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(uid: &str, m: Option<&str>) -> RemoteSeries {
        RemoteSeries {
            series_instance_uid: uid.into(),
            modality: m.map(str::to_owned),
            instances: Some(3),
            description: None,
        }
    }

    #[test]
    fn the_one_series_of_the_modality_is_picked_and_ambiguity_lists_them() {
        let listed = [
            s("1.1", Some("CT")),
            s("1.2", Some("NM")),
            s("1.3", Some("SR")),
        ];
        assert_eq!(pick_series(&listed, None, Modality::Nm).unwrap(), "1.2");
        let two = [s("1.1", Some("CT")), s("1.4", Some("CT"))];
        let e = pick_series(&two, None, Modality::Ct).unwrap_err();
        assert_eq!(e.status(), StatusCode::UNPROCESSABLE_ENTITY);
        let d = e.problem().detail.unwrap();
        assert!(
            d.contains("1.1") && d.contains("1.4") && d.contains("2 CT"),
            "{d}"
        );
        let none = pick_series(&listed[2..], None, Modality::Ct).unwrap_err();
        assert!(none.problem().detail.unwrap().contains("1.3"));
    }

    #[test]
    fn a_named_series_must_exist_and_have_the_modality() {
        let listed = [s("1.1", Some("CT")), s("1.2", Some("NM"))];
        assert_eq!(
            pick_series(&listed, Some("1.1"), Modality::Ct).unwrap(),
            "1.1"
        );
        assert!(pick_series(&listed, Some("1.2"), Modality::Ct).is_err());
        assert!(pick_series(&listed, Some("1.9"), Modality::Ct).is_err());
    }
}
