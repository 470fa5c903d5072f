//! Access-control and governance routes: the audit trail and tenants' usage
//! (admins), and deleting a finished job with its files.

use super::error::{AppError, Problem};
use super::studies::{parse_id, remove_dirs};
use super::AppState;
use crate::auth::audit::{self, AuditFilter, AuditRow};
use crate::auth::quota::QuotaSettings;
use crate::store::retention::{DeleteJob, TenantUsage};
use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::http::StatusCode;
use axum::Json;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

/// Audit trail query: every filter is optional and they combine (AND).
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct AuditQuery {
    /// Rows per page, 1–500 (default 100).
    #[param(minimum = 1, maximum = 500)]
    pub limit: Option<u32>,
    /// The `next_cursor` of the previous page.
    #[param(minimum = 0)]
    pub cursor: Option<i64>,
    /// Only this tenant's rows.
    pub tenant: Option<String>,
    /// Only this actor's rows (`token:<id>`, `oidc:<sub>`, `anonymous`, `-`).
    pub actor: Option<String>,
    /// Only `allowed`, `denied` or `failed`.
    pub outcome: Option<String>,
    /// Only actions starting with this, e.g. `DELETE` or `GET /v1/studies`.
    pub action: Option<String>,
    /// Only rows whose resource contains this (a study or job id).
    pub resource: Option<String>,
    /// Only rows at or after this time (RFC 3339).
    pub since: Option<String>,
    /// Only rows before this time (RFC 3339).
    pub until: Option<String>,
}

/// A page of the audit trail, newest first.
#[derive(Debug, Serialize, ToSchema)]
pub struct AuditPage {
    /// Rows.
    pub items: Vec<AuditRow>,
    /// Pass as `cursor` for the next (older) page; absent on the last.
    pub next_cursor: Option<i64>,
}

fn parse_time(name: &str, v: Option<&str>) -> Result<Option<i64>, AppError> {
    v.map(|s| {
        time::OffsetDateTime::parse(s, &time::format_description::well_known::Rfc3339)
            .map(|t| (t.unix_timestamp_nanos() / 1_000_000) as i64)
            .map_err(|_| AppError::bad_request(format!("{name} is not an RFC 3339 time")))
    })
    .transpose()
}

/// Read the audit trail (every tenant's: admins operate the server).
#[utoipa::path(
    get,
    path = "/v1/audit",
    tag = "governance",
    params(AuditQuery),
    responses(
        (status = 200, body = AuditPage),
        (status = 400, body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn list_audit(
    State(state): State<AppState>,
    query: Result<Query<AuditQuery>, QueryRejection>,
) -> Result<Json<AuditPage>, AppError> {
    let Query(q) = query?;
    let limit = super::dto::bounded_limit(q.limit, 100, 500)?;
    let filter = AuditFilter {
        tenant: q.tenant,
        actor: q.actor,
        outcome: q.outcome,
        action_prefix: q.action,
        resource: q.resource,
        since: parse_time("since", q.since.as_deref())?,
        until: parse_time("until", q.until.as_deref())?,
        before_seq: q.cursor,
    };
    let mut items = audit::list(&state.store, &filter, limit + 1).await?;
    let next_cursor = (items.len() > limit as usize).then(|| {
        items.truncate(limit as usize);
        items.last().map_or(0, |r| r.seq)
    });
    Ok(Json(AuditPage { items, next_cursor }))
}

/// Every tenant's holdings and the quotas that apply to each.
#[derive(Debug, Serialize, ToSchema)]
pub struct UsageReport {
    /// The per-tenant quotas in force (0 = no limit).
    pub quotas: QuotaSettings,
    /// One row per tenant.
    pub tenants: Vec<TenantUsage>,
}

/// Every tenant's studies, jobs and stored bytes, with the quotas.
#[utoipa::path(
    get,
    path = "/v1/admin/usage",
    tag = "governance",
    responses((status = 200, body = UsageReport))
)]
pub async fn usage(State(state): State<AppState>) -> Result<Json<UsageReport>, AppError> {
    Ok(Json(UsageReport {
        quotas: state.config.quotas.clone(),
        tenants: state.store.tenant_usage().await?,
    }))
}

/// Delete a finished job with its artifacts and files (409 while queued or running: cancel first).
#[utoipa::path(
    delete,
    path = "/v1/jobs/{id}",
    tag = "jobs",
    params(("id" = String, Path, description = "Job id")),
    responses(
        (status = 204, description = "Deleted"),
        (status = 404, body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The job is queued or running", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn delete_job(
    State(state): State<AppState>,
    Path(raw): Path<String>,
) -> Result<StatusCode, AppError> {
    let id = parse_id("job", &raw)?;
    match state.store.delete_job(id).await? {
        DeleteJob::NotFound => Err(AppError::not_found("job", &raw)),
        DeleteJob::Live => Err(AppError::conflict(
            "the job is queued or running; cancel it and wait for it to stop",
        )),
        DeleteJob::Deleted => {
            remove_dirs(vec![state.store.layout().job_dir(id)]).await?;
            tracing::info!(job = %id, "job deleted");
            Ok(StatusCode::NO_CONTENT)
        }
    }
}
