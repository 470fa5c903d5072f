//! Operations endpoints, the OpenAPI document, Swagger UI and error shape.

mod common;

use common::*;
use serde_json::Value;

#[tokio::test]
async fn healthz_and_readyz_report_ok_with_every_check() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let (s, h) = app.get_json("/healthz").await;
    assert_eq!((s, h["status"].as_str()), (200, Some("ok")));
    let (s, r) = app.get_json("/readyz").await;
    assert_eq!(s, 200, "{r}");
    let names: Vec<&str> = r["checks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["database", "data_dir", "disk", "models"]);
    app.stop().await;
}

#[tokio::test]
async fn readyz_reports_low_free_disk_but_stays_ready_so_deletes_still_reach_it() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |c| c.min_free_disk_bytes = u64::MAX).await;
    let (s, r) = app.get_json("/readyz").await;
    assert_eq!(s, 200, "{r}");
    let disk = r["checks"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["name"] == "disk")
        .unwrap();
    assert_eq!(disk["ok"], false);
    app.stop().await;
}

#[tokio::test]
async fn metrics_expose_jobs_by_state_queue_depth_stage_histograms_and_http_counts() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let (cta, spect) = app.upload_pair().await;
    let id = app.submit_ok(&scanner_job(&cta, &spect)).await;
    app.wait_for_state(&id, "succeeded").await;
    let r = app.client.get(app.url("/metrics")).send().await.unwrap();
    assert!(r.headers()["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/plain"));
    let text = r.text().await.unwrap();
    for needle in [
        "cardiofuse_jobs{state=\"succeeded\"} 1",
        "cardiofuse_jobs{state=\"queued\"} 0",
        "cardiofuse_queue_depth 0",
        "cardiofuse_stage_duration_seconds_count{stage=\"resample\"} 1",
        "cardiofuse_http_requests_total{method=\"POST\",route=\"/v1/studies\",status=\"201\"} 2",
        "route=\"/v1/jobs/{id}\",status=\"200\"}",
        "cardiofuse_job_attempts_total{outcome=\"succeeded\"} 1",
    ] {
        assert!(text.contains(needle), "missing {needle} in\n{text}");
    }
    app.stop().await;
}

#[tokio::test]
async fn served_openapi_matches_the_committed_file() {
    let committed =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/openapi/openapi.json"))
            .expect("openapi/openapi.json is committed; run `cargo run -- openapi`");
    let generated = cardiofuse::service::openapi::document_json().unwrap();
    assert!(
        committed == generated,
        "openapi/openapi.json is stale: run `cargo run -- openapi` and commit it"
    );
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let (s, served) = app.get_json("/openapi.json").await;
    assert_eq!(s, 200);
    let committed: Value = serde_json::from_str(&committed).unwrap();
    assert_eq!(served, committed);
    let r = app.client.get(app.url("/docs/")).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 200);
    assert!(r.text().await.unwrap().contains("swagger"));
    app.stop().await;
}

#[tokio::test]
async fn unknown_routes_and_wrong_methods_are_problem_json_with_a_request_id() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let r = app.client.get(app.url("/v2/nothing")).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 404);
    assert_eq!(r.headers()["content-type"], "application/problem+json");
    assert!(r.headers().contains_key("x-request-id"));
    let r = app.client.put(app.url("/v1/jobs")).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 405);
    assert_eq!(r.headers()["content-type"], "application/problem+json");
    let p: Value = r.json().await.unwrap();
    assert_eq!(p["status"], 405);
    let r = app
        .client
        .get(app.url("/healthz"))
        .header("x-request-id", "abc-123")
        .send()
        .await
        .unwrap();
    assert_eq!(r.headers()["x-request-id"], "abc-123");
    app.stop().await;
}
