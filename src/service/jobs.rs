//! `/v1/jobs`: submit (idempotent), read, list, cancel, progress events, artifacts.

use super::dto::{
    page_limit, parse_cursor, Artifact, ArtifactList, Job, JobEventBody, JobListQuery, Page,
    SubmitJob,
};
use super::error::{AppError, Problem};
use super::files::serve_file;
use super::studies::parse_id;
use super::AppState;
use crate::auth::Principal;
use crate::jobs::JobState;
use crate::pipeline;
use crate::store::clock::{now_ms, rfc3339};
use crate::store::jobs::{CancelRequest, JobEvent, NewJob, StudyRole, Submission};
use axum::extract::rejection::{JsonRejection, QueryRejection};
use axum::extract::{Path, Query, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::{Extension, Json};
use futures_util::stream::{self, Stream};
use sha2::{Digest, Sha256};
use std::collections::VecDeque;
use std::convert::Infallible;
use std::time::Duration;
use uuid::Uuid;

/// Seconds a client should wait before polling a submitted job.
const RETRY_AFTER_SECONDS: &str = "1";
/// Longest accepted `Idempotency-Key`.
const MAX_IDEMPOTENCY_KEY: usize = 255;
/// How often an SSE stream re-reads events when no change notification came
/// (covers changes made by another process; this process's changes wake it
/// at once).
const SSE_POLL: Duration = Duration::from_secs(5);

/// JSON with object keys sorted at every level: equal bodies hash equally
/// whatever the client's key order.
fn canonical(value: &serde_json::Value) -> serde_json::Value {
    match value {
        serde_json::Value::Object(m) => {
            let mut keys: Vec<&String> = m.keys().collect();
            keys.sort();
            let mut out = serde_json::Map::new();
            for k in keys {
                out.insert(k.clone(), canonical(&m[k]));
            }
            serde_json::Value::Object(out)
        }
        serde_json::Value::Array(a) => serde_json::Value::Array(a.iter().map(canonical).collect()),
        v => v.clone(),
    }
}

fn canonical_text(value: &serde_json::Value) -> String {
    // serde_json may preserve insertion order; write sorted keys by hand
    fn write(v: &serde_json::Value, out: &mut String) {
        match v {
            serde_json::Value::Object(m) => {
                let mut keys: Vec<&String> = m.keys().collect();
                keys.sort();
                out.push('{');
                for (i, k) in keys.into_iter().enumerate() {
                    if i > 0 {
                        out.push(',');
                    }
                    out.push_str(&serde_json::Value::String(k.clone()).to_string());
                    out.push(':');
                    write(&m[k], out);
                }
                out.push('}');
            }
            serde_json::Value::Array(a) => {
                out.push('[');
                for (i, x) in a.iter().enumerate() {
                    if i > 0 {
                        out.push(',');
                    }
                    write(x, out);
                }
                out.push(']');
            }
            other => out.push_str(&other.to_string()),
        }
    }
    let mut s = String::new();
    write(value, &mut s);
    s
}

fn idempotency_key(headers: &HeaderMap) -> Result<Option<String>, AppError> {
    let Some(v) = headers.get("idempotency-key") else {
        return Ok(None);
    };
    let key = v
        .to_str()
        .map_err(|_| AppError::bad_request("Idempotency-Key must be visible ASCII"))?
        .trim()
        .trim_matches('"');
    if key.is_empty() || key.len() > MAX_IDEMPOTENCY_KEY {
        return Err(AppError::bad_request(format!(
            "Idempotency-Key must be 1–{MAX_IDEMPOTENCY_KEY} characters"
        )));
    }
    Ok(Some(key.to_owned()))
}

async fn job_view(state: &AppState, job: crate::store::jobs::JobRecord) -> Result<Job, AppError> {
    let metrics = state.store.job_metrics(job.id).await?;
    Ok(Job::new(job, metrics))
}

fn accepted(job: Job, replayed: bool) -> Response {
    let mut r = (StatusCode::ACCEPTED, Json(&job)).into_response();
    let h = r.headers_mut();
    if let Ok(v) = HeaderValue::from_str(&job.links.self_) {
        h.insert(header::LOCATION, v);
    }
    h.insert(
        header::RETRY_AFTER,
        HeaderValue::from_static(RETRY_AFTER_SECONDS),
    );
    if replayed {
        h.insert("idempotent-replayed", HeaderValue::from_static("true"));
    }
    r
}

/// Submit a fusion job.
///
/// Returns at once with the queued job; follow `Location` (poll) or
/// `links.events` (SSE). With an `Idempotency-Key`, resubmitting the same body
/// returns the same job; the same key with another body is a 422.
#[utoipa::path(
    post,
    path = "/v1/jobs",
    tag = "jobs",
    request_body = SubmitJob,
    params(("Idempotency-Key" = Option<String>, Header, description = "Client-chosen key making the submission safe to retry")),
    responses(
        (status = 202, description = "Queued (or the job already submitted with this key)", body = Job,
         headers(("Location" = String, description = "The job's URL"), ("Retry-After" = String, description = "Seconds before the first poll"))),
        (status = 400, description = "A malformed JSON body or Idempotency-Key header", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "A study does not exist", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid options, unavailable method, wrong modality, or a reused idempotency key", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "An automatic method while the segmentation models are not loaded", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn submit_job(
    State(state): State<AppState>,
    Extension(principal): Extension<Principal>,
    headers: HeaderMap,
    body: Result<Json<SubmitJob>, JsonRejection>,
) -> Result<Response, AppError> {
    let key = idempotency_key(&headers)?;
    let Json(body) = body?;
    // the one check of the options: the stored spec is run as it is read back
    let spec = pipeline::JobSpec::parse(body.options).map_err(|e| AppError::unprocessable(e.0))?;
    let method = spec.method();
    if spec.needs_models() {
        if let Some(pipeline::SegmentationModels::Unavailable(why)) = state.models.as_deref() {
            return Err(AppError::unavailable(format!(
                "method `{method}` needs the segmentation models, which are not loaded: {why}"
            )));
        }
    }
    let mut request = serde_json::json!({
        "cta_study_id": body.cta_study_id,
        "spect_study_id": body.spect_study_id,
        "options": spec,
    });
    if let Some(d) = &body.deliver {
        if state.pacs.get(&d.pacs).is_none() {
            return Err(AppError::unprocessable(format!(
                "deliver: no PACS named `{}` is configured (configured: {})",
                d.pacs.chars().take(64).collect::<String>(),
                state.pacs.names().join(", ")
            )));
        }
        // beside the options (the pipeline never sees it); absent keeps old request hashes
        request["deliver"] = serde_json::json!({ "pacs": d.pacs });
    }
    let request = canonical(&request);
    let request_sha256 = hex::encode(Sha256::digest(canonical_text(&request).as_bytes()));
    let new = NewJob {
        cta_study_id: body.cta_study_id,
        spect_study_id: body.spect_study_id,
        request,
        request_sha256,
        idempotency_key: key,
        max_attempts: state.config.max_attempts,
        tenant: principal.tenant.clone(),
        max_queued: state.config.quotas.quota_queued_jobs,
    };
    match state.store.submit_job(new, now_ms()).await? {
        Submission::Created(job) => {
            tracing::info!(job = %job.id, method = %method, "job queued");
            state.jobs.job_submitted(job.id);
            Ok(accepted(job_view(&state, job).await?, false))
        }
        Submission::Replayed(job) => Ok(accepted(job_view(&state, job).await?, true)),
        Submission::QueueFull(n) => Ok(crate::auth::quota::too_many(
            format!("the tenant already has {n} jobs queued (--quota-queued-jobs); retry when some have started"),
            Duration::from_secs(30),
        )),
        Submission::KeyReused => Err(AppError::client(
            StatusCode::UNPROCESSABLE_ENTITY,
            "idempotency-key-reused",
            "Idempotency key reused",
            "this Idempotency-Key was used with a different request body; use a new key",
        )),
        Submission::MissingStudy(role) => {
            let (field, id) = match role {
                StudyRole::Cta => ("cta_study_id", body.cta_study_id),
                StudyRole::Spect => ("spect_study_id", body.spect_study_id),
            };
            Err(AppError::client(
                StatusCode::NOT_FOUND,
                "not-found",
                "Not found",
                format!("{field}: no study with id {id}"),
            ))
        }
        Submission::WrongModality(role, found) => {
            let (field, want) = match role {
                StudyRole::Cta => ("cta_study_id", "CT"),
                StudyRole::Spect => ("spect_study_id", "NM"),
            };
            Err(AppError::unprocessable(format!(
                "{field} must name a {want} study; it names a {} study",
                found.as_str()
            )))
        }
    }
}

/// Get a job: state, stage, progress, attempts, timings, metrics, error.
#[utoipa::path(
    get,
    path = "/v1/jobs/{id}",
    tag = "jobs",
    params(("id" = String, Path, description = "Job id")),
    responses(
        (status = 200, body = Job),
        (status = 404, body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn get_job(
    State(state): State<AppState>,
    Path(raw): Path<String>,
) -> Result<Json<Job>, AppError> {
    let id = parse_id("job", &raw)?;
    let job = state
        .store
        .get_job(id)
        .await?
        .ok_or_else(|| AppError::not_found("job", &raw))?;
    Ok(Json(job_view(&state, job).await?))
}

/// List jobs, newest first, optionally by state.
#[utoipa::path(
    get,
    path = "/v1/jobs",
    tag = "jobs",
    params(JobListQuery),
    responses(
        (status = 200, body = Page<Job>),
        (status = 400, body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn list_jobs(
    State(state): State<AppState>,
    Extension(principal): Extension<Principal>,
    query: Result<Query<JobListQuery>, QueryRejection>,
) -> Result<Json<Page<Job>>, AppError> {
    let Query(q) = query?;
    let limit = page_limit(q.limit)?;
    let before = parse_cursor(q.cursor.as_deref())?;
    let mut rows = state
        .store
        .list_jobs(&principal.tenant, q.state, before, limit + 1)
        .await?;
    let next_cursor = (rows.len() > limit as usize).then(|| {
        rows.truncate(limit as usize);
        rows.last().map(|j| j.id.to_string()).unwrap_or_default()
    });
    let mut items = Vec::with_capacity(rows.len());
    for j in rows {
        items.push(job_view(&state, j).await?);
    }
    Ok(Json(Page { items, next_cursor }))
}

/// Cancel a job. A queued job is cancelled at once (200); a running one stops
/// at its next check (202); a finished one is a 409.
#[utoipa::path(
    post,
    path = "/v1/jobs/{id}/cancel",
    tag = "jobs",
    params(("id" = String, Path, description = "Job id")),
    responses(
        (status = 200, description = "Cancelled", body = Job),
        (status = 202, description = "Cancellation requested; the worker stops at its next check", body = Job),
        (status = 404, body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "Already finished", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn cancel_job(
    State(state): State<AppState>,
    Path(raw): Path<String>,
) -> Result<Response, AppError> {
    let id = parse_id("job", &raw)?;
    match state.store.request_cancel(id, now_ms()).await? {
        CancelRequest::NotFound => Err(AppError::not_found("job", &raw)),
        CancelRequest::AlreadyFinished(job) => Err(AppError::conflict(format!(
            "the job already finished ({})",
            job.state.as_str()
        ))),
        CancelRequest::Cancelled(job) => {
            state.jobs.cancel_requested(id);
            Ok((StatusCode::OK, Json(job_view(&state, job).await?)).into_response())
        }
        CancelRequest::Requested(job) => {
            state.jobs.cancel_requested(id);
            Ok((StatusCode::ACCEPTED, Json(job_view(&state, job).await?)).into_response())
        }
    }
}

fn sse_event(e: &JobEvent) -> Event {
    let body = JobEventBody {
        seq: e.seq,
        state: e.state,
        stage: e.stage.clone(),
        progress: e.progress,
        attempt: e.attempt,
        message: e.message.clone(),
        at: rfc3339(e.at),
    };
    let kind = if e.state.is_terminal() {
        "end"
    } else {
        "progress"
    };
    Event::default()
        .id(e.seq.to_string())
        .event(kind)
        .json_data(body)
        .unwrap_or_else(|_| Event::default().comment("unserialisable event"))
}

struct EventCursor {
    state: AppState,
    id: Uuid,
    after: i64,
    queue: VecDeque<JobEvent>,
    changes: tokio::sync::broadcast::Receiver<Uuid>,
    done: bool,
    /// The stream's slot in the event-stream gate, freed when it ends.
    _permit: super::admission::StreamPermit,
    /// When the stream ends regardless (`--event-stream-max-ms`); the
    /// client resumes with `Last-Event-ID`.
    ends_at: tokio::time::Instant,
}

/// Stream a job's history and then its changes as Server-Sent Events, ending
/// after the event that reaches a terminal state. `Last-Event-ID` resumes.
///
/// Events are `progress` (state, stage, progress) and a final `end`. Streams
/// are capped in number (503 + Retry-After past the cap) and in duration
/// (the stream closes; reconnect with `Last-Event-ID`).
#[utoipa::path(
    get,
    path = "/v1/jobs/{id}/events",
    tag = "jobs",
    params(
        ("id" = String, Path, description = "Job id"),
        ("Last-Event-ID" = Option<String>, Header, description = "Resume after this event"),
    ),
    responses(
        (status = 200, description = "text/event-stream of JobEventBody payloads", content_type = "text/event-stream", body = JobEventBody),
        (status = 404, body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "Too many event streams open; retry after Retry-After", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn job_events(
    State(state): State<AppState>,
    Path(raw): Path<String>,
    headers: HeaderMap,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, AppError> {
    let id = parse_id("job", &raw)?;
    if state.store.get_job(id).await?.is_none() {
        return Err(AppError::not_found("job", &raw));
    }
    let after = headers
        .get("last-event-id")
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<i64>().ok())
        .unwrap_or(0);
    let permit = state.admission.try_stream()?;
    let ends_at =
        tokio::time::Instant::now() + Duration::from_millis(state.config.event_stream_max_ms);
    let changes = state.jobs.subscribe();
    let cursor = EventCursor {
        _permit: permit,
        ends_at,
        state,
        id,
        after,
        queue: VecDeque::new(),
        changes,
        done: false,
    };
    let stream = stream::unfold(cursor, |mut c| async move {
        loop {
            if let Some(e) = c.queue.pop_front() {
                c.after = e.seq;
                if e.state.is_terminal() {
                    c.done = true;
                    c.queue.clear();
                }
                return Some((Ok(sse_event(&e)), c));
            }
            if c.done || tokio::time::Instant::now() >= c.ends_at {
                return None;
            }
            match c.state.store.job_events(c.id, c.after).await {
                Ok(events) if !events.is_empty() => {
                    c.queue.extend(events);
                    continue;
                }
                Ok(_) => {}
                Err(e) => {
                    tracing::error!(job = %c.id, error = %e, "reading job events failed; closing the stream");
                    return None;
                }
            }
            let wait_for_change = async {
                loop {
                    match c.changes.recv().await {
                        Ok(changed) if changed == c.id => break,
                        Ok(_) => continue,
                        // lagged: something may have changed for us too
                        Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => break,
                        Err(tokio::sync::broadcast::error::RecvError::Closed) => {
                            std::future::pending::<()>().await
                        }
                    }
                }
            };
            tokio::select! {
                _ = wait_for_change => {}
                _ = tokio::time::sleep(SSE_POLL) => {}
                _ = tokio::time::sleep_until(c.ends_at) => return None,
                _ = c.state.shutdown.cancelled() => return None,
            }
        }
    });
    Ok(Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(15))))
}

async fn succeeded_job(state: &AppState, raw: &str) -> Result<Uuid, AppError> {
    let id = parse_id("job", raw)?;
    let job = state
        .store
        .get_job(id)
        .await?
        .ok_or_else(|| AppError::not_found("job", raw))?;
    if job.state != JobState::Succeeded {
        return Err(AppError::conflict(format!(
            "the job has no artifacts while {}; artifacts appear when it succeeds",
            job.state.as_str()
        )));
    }
    Ok(id)
}

/// List a succeeded job's artifacts (name, media type, size, sha256).
#[utoipa::path(
    get,
    path = "/v1/jobs/{id}/artifacts",
    tag = "artifacts",
    params(("id" = String, Path, description = "Job id")),
    responses(
        (status = 200, body = ArtifactList),
        (status = 404, body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The job has not succeeded", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn list_artifacts(
    State(state): State<AppState>,
    Path(raw): Path<String>,
) -> Result<Json<ArtifactList>, AppError> {
    let id = succeeded_job(&state, &raw).await?;
    let rows = state.store.list_artifacts(id).await?;
    Ok(Json(ArtifactList {
        items: rows.into_iter().map(|a| Artifact::new(id, a)).collect(),
    }))
}

/// Download an artifact: streamed, `Range` and `If-None-Match` supported, `ETag` = sha256.
#[utoipa::path(
    get,
    path = "/v1/jobs/{id}/artifacts/{name}",
    tag = "artifacts",
    params(
        ("id" = String, Path, description = "Job id"),
        ("name" = String, Path, description = "Artifact name, e.g. spect_on_cta.nii.gz"),
    ),
    responses(
        (status = 200, description = "The file"),
        (status = 206, description = "Partial content (Range)"),
        (status = 304, description = "Not modified (If-None-Match)"),
        (status = 404, body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The job has not succeeded", body = Problem, content_type = "application/problem+json"),
        (status = 416, body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn get_artifact(
    State(state): State<AppState>,
    Path((raw, name)): Path<(String, String)>,
    headers: HeaderMap,
) -> Result<Response, AppError> {
    let id = succeeded_job(&state, &raw).await?;
    let a = state
        .store
        .get_artifact(id, &name)
        .await?
        .ok_or_else(|| AppError::not_found("artifact", &name))?;
    // the name comes from our own table, so it cannot climb out of the directory
    let path = state.store.layout().job_artifacts_dir(id).join(&a.name);
    serve_file(&path, &a.media_type, a.bytes, &a.sha256, &a.name, &headers).await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn canonical_text_ignores_key_order() {
        let a: serde_json::Value =
            serde_json::from_str(r#"{"b":1,"a":{"y":[1,{"q":2,"p":3}],"x":null}}"#).unwrap();
        let b: serde_json::Value =
            serde_json::from_str(r#"{"a":{"x":null,"y":[1,{"p":3,"q":2}]},"b":1}"#).unwrap();
        assert_eq!(canonical_text(&a), canonical_text(&b));
        assert_eq!(
            canonical_text(&a),
            r#"{"a":{"x":null,"y":[1,{"p":3,"q":2}]},"b":1}"#
        );
    }
}
