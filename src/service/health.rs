//! `/healthz`, `/readyz`, `/metrics` and `/v1/methods`.

use super::dto::{Health, HealthCheck, MethodDto};
use super::AppState;
use crate::pipeline::METHODS;
use crate::store::clock::now_ms;
use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use std::fmt::Write as _;
use std::io::Write as _;

/// Liveness: the process serves HTTP.
#[utoipa::path(get, path = "/healthz", tag = "operations", responses((status = 200, body = Health)))]
pub async fn healthz() -> Json<Health> {
    Json(Health {
        status: "ok".into(),
        checks: Vec::new(),
    })
}

fn check(name: &str, result: Result<String, String>) -> HealthCheck {
    match result {
        Ok(detail) => HealthCheck {
            name: name.into(),
            ok: true,
            detail,
        },
        Err(detail) => HealthCheck {
            name: name.into(),
            ok: false,
            // the body is public: what failed, not where the files are
            detail: super::error::redact_paths(&detail),
        },
    }
}

/// Writes, fsyncs and removes a probe file in the staging directory.
fn probe_data_dir(dir: &std::path::Path) -> Result<String, String> {
    let path = dir.join(format!(".readyz-{}", uuid::Uuid::now_v7()));
    let result = (|| {
        let mut f = std::fs::File::create(&path)?;
        f.write_all(b"ok")?;
        f.sync_all()
    })();
    let _ = std::fs::remove_file(&path);
    result
        .map(|_| "writable".to_string())
        .map_err(|e| format!("not writable: {e}"))
}

fn free_disk(dir: &std::path::Path, min_free: u64) -> Result<String, String> {
    let s = rustix::fs::statvfs(dir).map_err(|e| format!("statvfs failed: {e}"))?;
    let free = s.f_bavail.saturating_mul(s.f_frsize);
    if free >= min_free {
        Ok(format!("{free} bytes free (minimum {min_free})"))
    } else {
        Err(format!(
            "{free} bytes free, below the minimum of {min_free}"
        ))
    }
}

/// Readiness: database writable, data directory writable, segmentation
/// models loaded (ONNX Runtime found, sha256 verified). Free disk is
/// reported but does not fail readiness: a full disk is an admission matter
/// (uploads answer 507), and a replica taken out of its Service could not
/// serve the DELETEs that free the space.
#[utoipa::path(
    get,
    path = "/readyz",
    tag = "operations",
    responses((status = 200, body = Health), (status = 503, description = "Not ready", body = Health))
)]
pub async fn readyz(State(state): State<AppState>) -> Response {
    let db = state
        .store
        .check_writable()
        .await
        .map(|_| "write lock acquired".to_string())
        .map_err(|e| {
            tracing::warn!(error = %e, "readiness: database not writable");
            "write lock not available".to_string()
        });
    let tmp = state.store.layout().tmp_dir();
    let root = state.store.layout().root().to_path_buf();
    let min_free = state.config.min_free_disk_bytes;
    let fs_checks =
        tokio::task::spawn_blocking(move || (probe_data_dir(&tmp), free_disk(&root, min_free)))
            .await;
    let (dir, disk) = fs_checks.unwrap_or_else(|e| (Err(e.to_string()), Err("not checked".into())));
    let checks = vec![
        check("database", db),
        check("data_dir", dir),
        check("disk", disk),
        check("models", models_check(state.models.as_deref())),
    ];
    let ready = checks.iter().all(|c| c.ok || c.name == "disk");
    let status = if ready {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    (
        status,
        Json(Health {
            status: if ready { "ok" } else { "unavailable" }.into(),
            checks,
        }),
    )
        .into_response()
}

fn models_check(models: Option<&crate::pipeline::SegmentationModels>) -> Result<String, String> {
    use crate::pipeline::SegmentationModels;
    match models {
        Some(SegmentationModels::Loaded(pool)) => Ok(pool
            .versions()
            .iter()
            .map(|v| format!("{} {} (sha256 {})", v.name, v.version, v.sha256))
            .collect::<Vec<_>>()
            .join("; ")),
        Some(SegmentationModels::Unavailable(why)) => Err(why.clone()),
        None => Ok("custom job runner: no models loaded by the service".into()),
    }
}

/// Prometheus metrics (text format 0.0.4).
#[utoipa::path(
    get,
    path = "/metrics",
    tag = "operations",
    responses((status = 200, description = "Prometheus text exposition", content_type = "text/plain"))
)]
pub async fn metrics(State(state): State<AppState>) -> Response {
    let mut text = state.metrics.render();
    match (
        state.store.job_counts().await,
        state.store.queue_depth(now_ms()).await,
    ) {
        (Ok(counts), Ok(depth)) => {
            text.push_str("# HELP cardiofuse_jobs Jobs by state.\n# TYPE cardiofuse_jobs gauge\n");
            for (s, n) in counts {
                let _ = writeln!(text, "cardiofuse_jobs{{state=\"{}\"}} {n}", s.as_str());
            }
            text.push_str("# HELP cardiofuse_queue_depth Queued jobs due to run now.\n# TYPE cardiofuse_queue_depth gauge\n");
            let _ = writeln!(text, "cardiofuse_queue_depth {depth}");
        }
        (Err(e), _) | (_, Err(e)) => tracing::error!(error = %e, "metrics: job counts unavailable"),
    }
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        text,
    )
        .into_response()
}

/// Registration methods the API knows, and which this build runs.
#[utoipa::path(get, path = "/v1/methods", tag = "jobs", responses((status = 200, body = Vec<MethodDto>)))]
pub async fn methods() -> Json<Vec<MethodDto>> {
    Json(
        METHODS
            .iter()
            .map(|m| MethodDto {
                name: m.name.into(),
                available: m.available,
                summary: m.summary.into(),
            })
            .collect(),
    )
}
