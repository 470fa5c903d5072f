//! The job queue under failure: panics, cancellation of running work,
//! expired leases (a worker killed mid-job), graceful shutdown, restarts.

mod common;

use cardiofuse::cancel::CancelFlag;
use cardiofuse::jobs::{JobRunner, PipelineRunner};
use cardiofuse::pipeline::SegmentationModels;
use cardiofuse::pipeline::{PipelineError, PipelineOutput, PipelineRequest, Progress};
use common::*;
use serde_json::Value;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// Panics in the `resample` stage on every attempt.
struct PanickingRunner(AtomicUsize);

impl JobRunner for PanickingRunner {
    fn run(
        &self,
        _: &PipelineRequest,
        progress: &dyn Progress,
        _: &CancelFlag,
    ) -> Result<PipelineOutput, PipelineError> {
        self.0.fetch_add(1, Ordering::SeqCst);
        progress.update("resample", 0.3);
        std::thread::sleep(Duration::from_millis(30));
        panic!("resampler exploded");
    }
}

/// Works until cancelled (polling like a registration loop), reporting progress.
struct UntilCancelled;

impl JobRunner for UntilCancelled {
    fn run(
        &self,
        _: &PipelineRequest,
        progress: &dyn Progress,
        cancel: &CancelFlag,
    ) -> Result<PipelineOutput, PipelineError> {
        for i in 0..6000 {
            if cancel.is_cancelled() {
                return Err(PipelineError::Cancelled);
            }
            progress.update("register", (i as f64 / 6000.0).min(0.99));
            std::thread::sleep(Duration::from_millis(5));
        }
        panic!("test runner was never cancelled");
    }
}

/// Panics on the first attempt only, then runs the real pipeline.
struct PanicsOnce(AtomicUsize);

impl JobRunner for PanicsOnce {
    fn run(
        &self,
        r: &PipelineRequest,
        p: &dyn Progress,
        c: &CancelFlag,
    ) -> Result<PipelineOutput, PipelineError> {
        if self.0.fetch_add(1, Ordering::SeqCst) == 0 {
            panic!("transient crash");
        }
        PipelineRunner::new(SegmentationModels::Unavailable("not needed".into())).run(r, p, c)
    }
}

async fn open_db(dir: &std::path::Path) -> sqlx::SqlitePool {
    sqlx::SqlitePool::connect(&format!("sqlite://{}", dir.join("cardiofuse.db").display()))
        .await
        .unwrap()
}

#[tokio::test]
async fn panicking_job_is_retried_then_failed() {
    let dir = tempfile::tempdir().unwrap();
    let runner = Arc::new(PanickingRunner(AtomicUsize::new(0)));
    let app = TestApp::start_with(dir.path(), |c| c.max_attempts = 3, Some(runner.clone())).await;
    let (cta, spect) = app.upload_pair().await;
    let id = app.submit_ok(&scanner_job(&cta, &spect)).await;
    let job = app.wait_for_state(&id, "failed").await;
    assert_eq!(job["attempts"], 3);
    assert_eq!(runner.0.load(Ordering::SeqCst), 3);
    assert_eq!(job["error"]["status"], 500);
    let detail = job["error"]["detail"].as_str().unwrap();
    assert!(detail.contains("resample"), "{detail}");
    // the panic message stays in the log
    assert!(!detail.contains("exploded"), "{detail}");
    // no half-written work directory is left behind
    assert!(files_under(&dir.path().join("jobs")).is_empty());
    let metrics = app
        .client
        .get(app.url("/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(
        metrics.contains("cardiofuse_job_attempts_total{outcome=\"retried\"} 2"),
        "{metrics}"
    );
    assert!(
        metrics.contains("cardiofuse_job_attempts_total{outcome=\"failed\"} 1"),
        "{metrics}"
    );
    app.stop().await;
}

#[tokio::test]
async fn transient_panic_is_retried_and_the_job_succeeds() {
    let dir = tempfile::tempdir().unwrap();
    let runner = Arc::new(PanicsOnce(AtomicUsize::new(0)));
    let app = TestApp::start_with(dir.path(), |_| {}, Some(runner)).await;
    let (cta, spect) = app.upload_pair().await;
    let id = app.submit_ok(&scanner_job(&cta, &spect)).await;
    let job = app.wait_for_state(&id, "succeeded").await;
    assert_eq!(job["attempts"], 2);
    let (s, _) = app.get_json(&format!("/v1/jobs/{id}/artifacts")).await;
    assert_eq!(s, 200);
    app.stop().await;
}

#[tokio::test]
async fn running_job_stops_when_cancelled() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_with(dir.path(), |_| {}, Some(Arc::new(UntilCancelled))).await;
    let (cta, spect) = app.upload_pair().await;
    let id = app.submit_ok(&scanner_job(&cta, &spect)).await;
    app.wait_for(&id, Duration::from_secs(10), |j| {
        j["state"] == "running" && j["stage"] == "register"
    })
    .await;
    let r = app
        .client
        .post(app.url(&format!("/v1/jobs/{id}/cancel")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 202);
    let j: Value = r.json().await.unwrap();
    assert_eq!(j["cancel_requested"], true);
    let job = app.wait_for_state(&id, "cancelled").await;
    assert_eq!(job["attempts"], 1);
    app.stop().await;
}

#[tokio::test]
async fn jobs_are_locked_when_claimed_and_run_at_most_the_configured_number_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_with(
        dir.path(),
        |c| c.max_concurrent_jobs = 1,
        Some(Arc::new(UntilCancelled)),
    )
    .await;
    let (cta, spect) = app.upload_pair().await;
    let a = app.submit_ok(&scanner_job(&cta, &spect)).await;
    let b = app.submit_ok(&scanner_job(&cta, &spect)).await;
    let running = app
        .wait_for(&a, Duration::from_secs(10), |j| j["state"] == "running")
        .await;
    assert_eq!(running["attempts"], 1);
    tokio::time::sleep(Duration::from_millis(300)).await;
    let (_, jb) = app.get_json(&format!("/v1/jobs/{b}")).await;
    assert_eq!(jb["state"], "queued");
    // the lease is held by this process and renewed
    let db = open_db(dir.path()).await;
    let (owner, expires): (Option<String>, Option<i64>) =
        sqlx::query_as("SELECT lease_owner, lease_expires_at FROM jobs WHERE id = ?1")
            .bind(&a)
            .fetch_one(&db)
            .await
            .unwrap();
    assert!(owner.unwrap().starts_with("worker-"));
    assert!(expires.unwrap() > cardiofuse::store::clock::now_ms());
    db.close().await;
    for id in [&a, &b] {
        app.client
            .post(app.url(&format!("/v1/jobs/{id}/cancel")))
            .send()
            .await
            .unwrap();
    }
    app.wait_for_state(&a, "cancelled").await;
    app.wait_for_state(&b, "cancelled").await;
    app.stop().await;
}

#[tokio::test]
async fn job_survives_server_restart() {
    let dir = tempfile::tempdir().unwrap();
    // first process: accepts the job, then "dies" holding its lease
    let app = TestApp::start_in(dir.path(), |c| c.max_concurrent_jobs = 0).await;
    let (cta, spect) = app.upload_pair().await;
    let id = app.submit_ok(&scanner_job(&cta, &spect)).await;
    app.stop().await;
    let db = open_db(dir.path()).await;
    // what kill -9 in the middle of an attempt leaves: running, leased by a dead worker, lease expired
    sqlx::query("UPDATE jobs SET state = 'running', attempts = 1, lease_owner = 'worker-dead', lease_expires_at = 1, stage = 'resample', progress = 0.4 WHERE id = ?1")
        .bind(&id).execute(&db).await.unwrap();
    db.close().await;
    std::fs::create_dir_all(dir.path().join("jobs").join(&id).join("work-1")).unwrap();
    std::fs::write(
        dir.path()
            .join("jobs")
            .join(&id)
            .join("work-1")
            .join("spect_on_cta.nii.gz"),
        b"half",
    )
    .unwrap();

    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let job = app.wait_for_state(&id, "succeeded").await;
    assert_eq!(job["attempts"], 2);
    let (s, list) = app.get_json(&format!("/v1/jobs/{id}/artifacts")).await;
    assert_eq!(s, 200);
    // a scanner job's 11 artifacts, 4 of them DICOM (docs/jobs.md, "One job path")
    assert_eq!(list["items"].as_array().unwrap().len(), 11);
    let events = app
        .client
        .get(app.url(&format!("/v1/jobs/{id}/events")))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(
        events.contains("lease expired; requeued with backoff"),
        "{events}"
    );
    assert!(!dir.path().join("jobs").join(&id).join("work-1").exists());
    app.stop().await;
}

#[tokio::test]
async fn expired_lease_with_no_attempts_left_is_recorded_as_failed() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |c| c.max_concurrent_jobs = 0).await;
    let (cta, spect) = app.upload_pair().await;
    let id = app.submit_ok(&scanner_job(&cta, &spect)).await;
    app.stop().await;
    let db = open_db(dir.path()).await;
    sqlx::query("UPDATE jobs SET state = 'running', attempts = max_attempts, lease_owner = 'worker-dead', lease_expires_at = 1 WHERE id = ?1")
        .bind(&id).execute(&db).await.unwrap();
    db.close().await;
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let job = app.wait_for_state(&id, "failed").await;
    assert_eq!(job["error"]["type"], "urn:cardiofuse:problem:worker-lost");
    app.stop().await;
}

#[tokio::test]
async fn graceful_shutdown_releases_a_running_job_which_the_next_process_finishes() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_with(
        dir.path(),
        |c| c.shutdown_grace_ms = 100,
        Some(Arc::new(UntilCancelled)),
    )
    .await;
    let (cta, spect) = app.upload_pair().await;
    let id = app.submit_ok(&scanner_job(&cta, &spect)).await;
    app.wait_for(&id, Duration::from_secs(10), |j| j["state"] == "running")
        .await;
    app.stop().await;
    let db = open_db(dir.path()).await;
    let (state, attempts, owner): (String, i64, Option<String>) =
        sqlx::query_as("SELECT state, attempts, lease_owner FROM jobs WHERE id = ?1")
            .bind(&id)
            .fetch_one(&db)
            .await
            .unwrap();
    db.close().await;
    assert_eq!((state.as_str(), attempts, owner), ("queued", 0, None));
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let job = app.wait_for_state(&id, "succeeded").await;
    assert_eq!(job["attempts"], 1);
    app.stop().await;
}
