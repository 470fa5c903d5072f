//! Per-tenant quotas: queued jobs and stored bytes (checked against the
//! database), uploads per minute (a token bucket in memory), and running jobs
//! (the dispatcher skips a tenant at its limit, so one tenant cannot occupy
//! every worker). A refused request is 429 problem+json with `Retry-After`.

use crate::service::error::AppError;
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use clap::Args;
use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// The `serve` settings of quotas (0 = no limit), flattened into [`crate::config::Config`].
#[derive(Debug, Clone, Default, Args, serde::Serialize, utoipa::ToSchema)]
pub struct QuotaSettings {
    /// Most jobs one tenant may have queued; more submissions are 429.
    #[arg(long, env = "CARDIOFUSE_QUOTA_QUEUED_JOBS", default_value_t = 0)]
    pub quota_queued_jobs: u32,
    /// Most jobs of one tenant running at once; the rest wait in the queue.
    #[arg(long, env = "CARDIOFUSE_QUOTA_RUNNING_JOBS", default_value_t = 0)]
    pub quota_running_jobs: u32,
    /// Bytes one tenant's studies and artifacts may hold; uploads while at or above are 429.
    #[arg(long, env = "CARDIOFUSE_QUOTA_STORED_BYTES", default_value_t = 0)]
    pub quota_stored_bytes: u64,
    /// Uploads (`POST /v1/studies`, STOW-RS) one tenant may start per minute; more are 429.
    #[arg(long, env = "CARDIOFUSE_QUOTA_UPLOADS_PER_MINUTE", default_value_t = 0)]
    pub quota_uploads_per_minute: u32,
}

/// Token buckets of uploads, one per tenant (capacity = the per-minute limit).
#[derive(Debug, Default)]
pub struct UploadRate {
    buckets: Mutex<HashMap<String, (f64, Instant)>>,
}

impl UploadRate {
    /// Takes one upload from `tenant`'s bucket at `now`; the wait until one is
    /// free when empty. `per_minute` 0 never refuses.
    pub fn take(&self, tenant: &str, per_minute: u32, now: Instant) -> Result<(), Duration> {
        if per_minute == 0 {
            return Ok(());
        }
        let cap = f64::from(per_minute);
        let rate = cap / 60.0; // tokens per second
        let mut buckets = self.buckets.lock().unwrap_or_else(|e| e.into_inner());
        let (tokens, at) = buckets.entry(tenant.to_owned()).or_insert((cap, now));
        *tokens = (*tokens + now.saturating_duration_since(*at).as_secs_f64() * rate).min(cap);
        *at = now;
        if *tokens >= 1.0 {
            *tokens -= 1.0;
            Ok(())
        } else {
            Err(Duration::from_secs_f64((1.0 - *tokens) / rate))
        }
    }
}

/// 429 problem+json with `Retry-After` (whole seconds, at least 1).
pub fn too_many(detail: String, retry_after: Duration) -> Response {
    let mut r = AppError::client(
        StatusCode::TOO_MANY_REQUESTS,
        "quota-exceeded",
        "Quota exceeded",
        detail,
    )
    .into_response();
    let secs = retry_after.as_secs_f64().ceil().max(1.0) as u64;
    if let Ok(v) = HeaderValue::from_str(&secs.to_string()) {
        r.headers_mut().insert(header::RETRY_AFTER, v);
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_bucket_allows_the_limit_per_minute_then_says_when_to_retry() {
        let rate = UploadRate::default();
        let t0 = Instant::now();
        for _ in 0..3 {
            rate.take("a", 3, t0).unwrap();
        }
        let wait = rate.take("a", 3, t0).unwrap_err();
        // one token comes back every 20 s at 3 a minute
        assert!((wait.as_secs_f64() - 20.0).abs() < 1e-6, "{wait:?}");
        // another tenant has its own bucket
        rate.take("b", 3, t0).unwrap();
        rate.take("a", 3, t0 + Duration::from_secs(20)).unwrap();
        assert!(rate.take("a", 3, t0 + Duration::from_secs(20)).is_err());
        assert!(rate.take("a", 0, t0).is_ok(), "0 = no limit");
    }

    #[tokio::test]
    async fn a_tenant_at_its_running_limit_is_skipped_by_the_dispatcher() {
        use crate::store::jobs::{NewJob, Submission};
        use crate::store::studies::{Modality, StudyRecord};
        use crate::store::Store;
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path(), &dir.path().join("db"))
            .await
            .unwrap();
        let mut submit = Vec::new();
        for tenant in ["a", "b"] {
            let mut ids = Vec::new();
            for modality in [Modality::Ct, Modality::Nm] {
                let s = StudyRecord {
                    id: uuid::Uuid::now_v7(),
                    modality,
                    format: "nifti".into(),
                    dims: [2, 2, 2],
                    spacing: [1.0; 3],
                    index_to_lps: [[0.0; 4]; 4],
                    file_count: 1,
                    bytes: 1,
                    sha256: String::new(),
                    volume_bytes: 1,
                    volume_sha256: String::new(),
                    created_at: 0,
                    tenant: tenant.into(),
                };
                store.insert_study(&s).await.unwrap();
                ids.push(s.id);
            }
            submit.push((tenant, ids));
        }
        let mut job_tenant = std::collections::HashMap::new();
        // a submits twice, then b once: oldest first would run a, a
        for (tenant, ids) in [&submit[0], &submit[0], &submit[1]] {
            let job = NewJob {
                cta_study_id: ids[0],
                spect_study_id: ids[1],
                request: serde_json::json!({}),
                request_sha256: String::new(),
                idempotency_key: None,
                max_attempts: 1,
                tenant: (*tenant).into(),
                max_queued: 0,
            };
            let Submission::Created(j) = store.submit_job(job, 1).await.unwrap() else {
                panic!("not created")
            };
            job_tenant.insert(j.id, *tenant);
        }
        let claim = |n| {
            let store = store.clone();
            async move {
                store
                    .claim_next(&format!("w{n}"), 10, 60_000, 1)
                    .await
                    .unwrap()
            }
        };
        let first = claim(1).await.unwrap().0;
        assert_eq!(job_tenant[&first.id], "a");
        let second = claim(2).await.unwrap().0;
        assert_eq!(
            job_tenant[&second.id], "b",
            "a is at its limit of one running job"
        );
        assert!(claim(3).await.is_none(), "a's second job waits");
        // without the limit it would have run
        assert!(store
            .claim_next("w4", 10, 60_000, 0)
            .await
            .unwrap()
            .is_some());
    }
}
