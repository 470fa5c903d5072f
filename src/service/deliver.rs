//! Delivery: a succeeded job with `"deliver": {"pacs": NAME}` pushes every
//! artifact of media type `application/dicom` to that PACS by STOW-RS.
//!
//! Delivery runs after the job, in its own record (`job_deliveries`): the
//! job stays `succeeded` and its artifacts stay downloadable whatever the
//! PACS does. Transient faults are retried with the endpoint's `retries` and
//! the job backoff; `POST /v1/jobs/{id}/deliver` runs a finished delivery again.

use super::dicomweb::client::PacsError;
use super::dicomweb::APPLICATION_DICOM;
use super::dto::Delivery;
use super::error::{AppError, Problem};
use super::studies::parse_id;
use super::AppState;
use crate::jobs::JobState;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;
use std::time::Duration;

/// Runs deliveries until the server stops.
pub(crate) async fn run_deliveries(state: AppState) {
    if let Err(e) = state.store.requeue_interrupted_deliveries().await {
        tracing::error!(error = %e, "cannot requeue interrupted deliveries");
    }
    let poll = Duration::from_millis(state.config.poll_ms);
    loop {
        if let Err(e) = deliver_pending(&state).await {
            tracing::error!(error = %e, "delivery bookkeeping failed");
        }
        tokio::select! {
            _ = tokio::time::sleep(poll) => {}
            _ = state.shutdown.cancelled() => return,
        }
    }
}

async fn deliver_pending(state: &AppState) -> Result<(), crate::store::StoreError> {
    state.store.schedule_deliveries().await?;
    while let Some(d) = state.store.claim_delivery().await? {
        let (result, attempts) = deliver_one(state, d.job_id, &d.pacs).await;
        match result {
            Ok(instances) => {
                tracing::info!(job = %d.job_id, pacs = %d.pacs, instances, "delivered");
                state
                    .store
                    .finish_delivery(d.job_id, true, attempts, instances, None)
                    .await?;
            }
            Err(problem) => {
                tracing::warn!(job = %d.job_id, pacs = %d.pacs, detail = problem.detail.as_deref().unwrap_or(""), "delivery failed");
                let value = serde_json::to_value(&problem).unwrap_or_default();
                state
                    .store
                    .finish_delivery(d.job_id, false, attempts, 0, Some(&value))
                    .await?;
            }
        }
    }
    Ok(())
}

/// Pushes the job's DICOM artifacts; the number stored, or why not.
async fn deliver_one(state: &AppState, job: uuid::Uuid, pacs: &str) -> (Result<u32, Problem>, u32) {
    let Some(client) = state.pacs.get(pacs).cloned() else {
        return (
            Err(AppError::unprocessable(format!(
                "PACS `{pacs}` is no longer configured; restart with --pacs {pacs}=URL and POST /v1/jobs/{job}/deliver"
            ))
            .problem()),
            0,
        );
    };
    let artifacts = match state.store.list_artifacts(job).await {
        Ok(a) => a,
        Err(e) => return (Err(AppError::internal(e).problem()), 0),
    };
    let dir = state.store.layout().job_artifacts_dir(job);
    let files: Vec<std::path::PathBuf> = artifacts
        .iter()
        .filter(|a| a.media_type == APPLICATION_DICOM)
        .map(|a| dir.join(&a.name))
        .collect();
    if files.is_empty() {
        return (Ok(0), 0);
    }
    let count = files.len() as u32;
    let retries = client.endpoint().retries;
    let mut attempt = 1;
    loop {
        let outcome = client.store(files.clone()).await;
        match outcome {
            Ok(response) => {
                let failed = response
                    .get("00081198")
                    .and_then(|f| f.get("Value"))
                    .and_then(|v| v.as_array())
                    .map_or(0, Vec::len);
                if failed > 0 {
                    return (
                        Err(AppError::bad_gateway(format!(
                            "PACS `{pacs}` refused {failed} of {count} DICOM artifacts (STOW-RS FailedSOPSequence)"
                        ))
                        .problem()),
                        attempt,
                    );
                }
                return (Ok(count), attempt);
            }
            Err(e) if e.transient() && attempt <= retries => {
                tracing::warn!(%job, attempt, error = %e, "STOW-RS delivery failed; retrying");
                tokio::time::sleep(state.config.retry_backoff(attempt)).await;
                attempt += 1;
            }
            Err(e) => {
                let detail = format!(
                    "STOW-RS delivery to PACS `{pacs}` failed after {attempt} attempt(s): {e}"
                );
                let err = match e {
                    PacsError::Protocol(_)
                    | PacsError::Status { .. }
                    | PacsError::Unreachable(_)
                    | PacsError::Timeout(_)
                    | PacsError::Truncated(_)
                    | PacsError::TooLarge(_) => AppError::bad_gateway(detail),
                    PacsError::Io(_) => AppError::internal(detail),
                };
                return (Err(err.problem()), attempt);
            }
        }
    }
}

/// A job's delivery to its PACS.
#[utoipa::path(
    get,
    path = "/v1/jobs/{id}/delivery",
    tag = "jobs",
    params(("id" = String, Path, description = "Job id")),
    responses(
        (status = 200, body = Delivery),
        (status = 404, description = "No such job, or no delivery (yet)", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn get_delivery(
    State(state): State<AppState>,
    Path(raw): Path<String>,
) -> Result<Json<Delivery>, AppError> {
    let id = parse_id("job", &raw)?;
    let d = state
        .store
        .get_delivery(id)
        .await?
        .ok_or_else(|| AppError::not_found("delivery of job", &raw))?;
    Ok(Json(d.into()))
}

/// Run a job's delivery again (after a failure, or to send once more).
#[utoipa::path(
    post,
    path = "/v1/jobs/{id}/deliver",
    tag = "jobs",
    params(("id" = String, Path, description = "Job id")),
    responses(
        (status = 202, description = "Delivery queued", body = Delivery),
        (status = 404, body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The job has not succeeded, or its delivery is under way", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "The job has no `deliver` option", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn retry_delivery(
    State(state): State<AppState>,
    Path(raw): Path<String>,
) -> Result<Response, AppError> {
    let id = parse_id("job", &raw)?;
    let job = state
        .store
        .get_job(id)
        .await?
        .ok_or_else(|| AppError::not_found("job", &raw))?;
    if job.request.get("deliver").is_none() {
        return Err(AppError::unprocessable(
            "the job was submitted without `deliver`; submit with \"deliver\": {\"pacs\": NAME}",
        ));
    }
    if job.state != JobState::Succeeded {
        return Err(AppError::conflict(format!(
            "the job is {}; only a succeeded job is delivered",
            job.state.as_str()
        )));
    }
    state.store.schedule_deliveries().await?;
    if !state.store.retry_delivery(id).await? {
        let current = state.store.get_delivery(id).await?;
        if current.as_ref().is_some_and(|d| d.state != "pending") {
            return Err(AppError::conflict("the delivery is under way"));
        }
    }
    let d = state
        .store
        .get_delivery(id)
        .await?
        .ok_or_else(|| AppError::internal("delivery row missing after scheduling"))?;
    Ok((StatusCode::ACCEPTED, Json(Delivery::from(d))).into_response())
}
