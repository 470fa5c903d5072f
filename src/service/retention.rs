//! `--retention-days`: deletes studies (with the jobs made from them),
//! finished jobs and failed imports older than the limit, files included.
//! The first pass runs before the server accepts requests
//! ([`crate::service::Application::build`]), then hourly until it stops; a
//! study a live job still uses is skipped and retried on the next pass.

use super::studies::remove_dirs;
use super::AppState;
use crate::auth::audit::{self, AuditEntry};
use crate::store::clock::now_ms;
use crate::store::retention::DeleteJob;
use crate::store::studies::DeleteStudy;
use std::time::Duration;

const PASS_INTERVAL: Duration = Duration::from_secs(3600);
const DAY_MS: i64 = 86_400_000;

/// What one pass removed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Purged {
    /// Studies deleted.
    pub studies: usize,
    /// Jobs deleted (with their studies or on their own).
    pub jobs: usize,
    /// Failed imports deleted.
    pub imports: u64,
}

fn purge_audit(action: &str, resource: String, tenant: &str) -> AuditEntry {
    AuditEntry {
        at: now_ms(),
        actor: "retention".into(),
        tenant: tenant.into(),
        role: "-".into(),
        action: action.into(),
        resource,
        outcome: "allowed".into(),
        status: 0,
        request_id: "-".into(),
        client: "-".into(),
    }
}

/// One pass with `days` of retention at time `now` (Unix ms).
///
/// # Errors
/// When the database or the data directory fails (the next pass retries).
pub async fn purge_once(
    state: &AppState,
    days: u32,
    now: i64,
) -> Result<Purged, super::error::AppError> {
    let cutoff = now - i64::from(days) * DAY_MS;
    let layout = state.store.layout().clone();
    let mut purged = Purged::default();
    for id in state.store.studies_created_before(cutoff).await? {
        let tenant = state.store.get_study(id).await?.map(|s| s.tenant);
        if let DeleteStudy::Deleted(jobs) = state.store.delete_study(id).await? {
            let mut dirs = vec![layout.study_dir(id)];
            dirs.extend(jobs.iter().map(|j| layout.job_dir(*j)));
            remove_dirs(dirs).await?;
            let tenant = tenant.unwrap_or_default();
            audit::record(
                &state.store,
                &purge_audit("PURGE study", format!("/v1/studies/{id}"), &tenant),
            )
            .await?;
            purged.studies += 1;
            purged.jobs += jobs.len();
        }
    }
    for id in state.store.jobs_finished_before(cutoff).await? {
        let tenant = state.store.get_job(id).await?.map(|j| j.tenant);
        if state.store.delete_job(id).await? == DeleteJob::Deleted {
            remove_dirs(vec![layout.job_dir(id)]).await?;
            audit::record(
                &state.store,
                &purge_audit(
                    "PURGE job",
                    format!("/v1/jobs/{id}"),
                    &tenant.unwrap_or_default(),
                ),
            )
            .await?;
            purged.jobs += 1;
        }
    }
    purged.imports = state.store.delete_failed_imports_before(cutoff).await?;
    Ok(purged)
}

/// One logged pass (nothing when `--retention-days` is 0).
pub async fn pass(state: &AppState) {
    let days = state.config.auth.retention_days;
    if days == 0 {
        return;
    }
    match purge_once(state, days, now_ms()).await {
        Ok(p) if p != Purged::default() => {
            tracing::info!(
                studies = p.studies,
                jobs = p.jobs,
                imports = p.imports,
                days,
                "retention purge"
            )
        }
        Ok(_) => {}
        Err(e) => tracing::error!(
            status = e.status().as_u16(),
            "retention purge failed; retrying next pass"
        ),
    }
}

/// The hourly passes after the first (nothing when `--retention-days` is 0).
pub async fn run_retention(state: AppState) {
    if state.config.auth.retention_days == 0 {
        return;
    }
    loop {
        tokio::select! {
            _ = tokio::time::sleep(PASS_INTERVAL) => {}
            _ = state.shutdown.cancelled() => return,
        }
        pass(&state).await;
    }
}
