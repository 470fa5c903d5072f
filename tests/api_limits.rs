//! Hostile clients and exhausted resources against the real server (port 0,
//! fresh data directory): slowloris heads, slow bodies, connection floods,
//! oversized part headers and part floods, a second process on the same data
//! directory, uploads the disk has no room for, runaway jobs, invented HTTP
//! methods and event-stream floods. Every refusal is a problem+json (or a
//! closed connection), never a hang.

mod common;

use cardiofuse::cancel::CancelFlag;
use cardiofuse::jobs::JobRunner;
use cardiofuse::pipeline::{PipelineError, PipelineOutput, PipelineRequest, Progress};
use cardiofuse::service::{Application, BuildError};
use common::*;
use serde_json::{json, Value};
use std::sync::Arc;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

/// A guard against a hang, not a timing assertion: what the test waits for
/// happens in well under a second when the server is right.
const HANG: Duration = Duration::from_secs(20);

fn port(app: &TestApp) -> u16 {
    app.base.rsplit(':').next().unwrap().parse().unwrap()
}

/// Reads until the server closes the connection (EOF or reset); what it sent.
async fn read_until_closed(stream: &mut TcpStream) -> Vec<u8> {
    let mut out = Vec::new();
    let mut buf = [0u8; 4096];
    loop {
        match tokio::time::timeout(HANG, stream.read(&mut buf))
            .await
            .expect("the server never closed the connection")
        {
            Ok(0) | Err(_) => return out,
            Ok(n) => out.extend_from_slice(&buf[..n]),
        }
    }
}

/// Runs until cancelled (a job that would hold its slot forever).
struct UntilCancelled;

impl JobRunner for UntilCancelled {
    fn run(
        &self,
        _: &PipelineRequest,
        progress: &dyn Progress,
        cancel: &CancelFlag,
    ) -> Result<PipelineOutput, PipelineError> {
        loop {
            if cancel.is_cancelled() {
                return Err(PipelineError::Cancelled);
            }
            progress.update("register", 0.5);
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

#[tokio::test]
async fn slowloris_heads_are_closed_after_the_header_timeout_while_health_stays_up() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |c| c.header_read_timeout_ms = 300).await;
    let mut slow = Vec::new();
    for _ in 0..8 {
        let mut s = TcpStream::connect(("127.0.0.1", port(&app))).await.unwrap();
        s.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: ")
            .await
            .unwrap();
        slow.push(s);
    }
    let (status, _) = app.get_json("/healthz").await;
    assert_eq!(status, 200);
    for mut s in slow {
        let reply = read_until_closed(&mut s).await;
        assert!(
            !String::from_utf8_lossy(&reply).contains("200 OK"),
            "a half-sent head was answered"
        );
    }
    // a kept-alive connection that sends nothing more is closed the same way
    let mut idle = TcpStream::connect(("127.0.0.1", port(&app))).await.unwrap();
    idle.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .await
        .unwrap();
    let reply = read_until_closed(&mut idle).await;
    assert!(String::from_utf8_lossy(&reply).starts_with("HTTP/1.1 200"));
    app.stop().await;
}

/// Regression: `axum::serve`'s graceful shutdown waited for every open
/// connection, so one client that never finished its request head held the
/// process forever.
#[tokio::test]
async fn shutdown_is_not_held_by_a_client_that_never_finishes_its_request() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |c| {
        c.header_read_timeout_ms = 3_600_000;
        c.shutdown_drain_ms = 200;
    })
    .await;
    let mut s = TcpStream::connect(("127.0.0.1", port(&app))).await.unwrap();
    s.write_all(b"GET /healthz HTTP/1.1\r\nHost").await.unwrap();
    // a request is under way on a second connection: it must still be answered
    let (status, _) = app.get_json("/healthz").await;
    assert_eq!(status, 200);
    app.stop().await; // asserts shutdown completes
    read_until_closed(&mut s).await;
}

#[tokio::test]
async fn a_body_slower_than_the_minimum_rate_is_answered_408_and_closed() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |c| {
        c.min_body_rate = 10_000;
        c.body_rate_window_ms = 200;
    })
    .await;
    let mut s = TcpStream::connect(("127.0.0.1", port(&app))).await.unwrap();
    s.write_all(
        b"POST /v1/studies HTTP/1.1\r\nHost: x\r\n\
          Content-Type: multipart/form-data; boundary=XYZ\r\nContent-Length: 1000000\r\n\r\n\
          --XYZ\r\nContent-Disposition: form-data; name=\"file\"\r\n\r\nab",
    )
    .await
    .unwrap();
    let reply = String::from_utf8_lossy(&read_until_closed(&mut s).await).into_owned();
    assert!(reply.starts_with("HTTP/1.1 408"), "{reply}");
    assert!(reply.contains("application/problem+json"), "{reply}");
    assert!(reply.contains("request-timeout"), "{reply}");
    let (status, _) = app.get_json("/healthz").await;
    assert_eq!(status, 200);
    // nothing was staged
    assert!(files_under(&dir.path().join("tmp")).is_empty());
    app.stop().await;
}

#[tokio::test]
async fn connections_past_the_cap_get_a_503_problem_with_retry_after_and_are_closed() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |c| {
        c.max_connections = 2;
        c.header_read_timeout_ms = 3_600_000;
    })
    .await;
    let mut held = Vec::new();
    for _ in 0..2 {
        // answered, then kept alive: the connection surely holds its slot
        let mut s = TcpStream::connect(("127.0.0.1", port(&app))).await.unwrap();
        s.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
            .await
            .unwrap();
        let mut buf = [0u8; 1024];
        let n = tokio::time::timeout(HANG, s.read(&mut buf))
            .await
            .unwrap()
            .unwrap();
        assert!(buf[..n].starts_with(b"HTTP/1.1 200"));
        held.push(s);
    }
    let mut third = TcpStream::connect(("127.0.0.1", port(&app))).await.unwrap();
    let reply = String::from_utf8_lossy(&read_until_closed(&mut third).await).into_owned();
    assert!(reply.starts_with("HTTP/1.1 503"), "{reply}");
    assert!(reply.contains("retry-after: 1"), "{reply}");
    assert!(reply.contains("too-many-connections"), "{reply}");
    drop(held);
    // the slots free: requests are served again
    let mut served = false;
    for _ in 0..100 {
        if let Ok(r) = app.client.get(app.url("/healthz")).send().await {
            if r.status() == 200 {
                served = true;
                break;
            }
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(served, "connection slots were not released");
    app.stop().await;
}

fn multipart_body(parts: &[(&str, &str, &[u8])]) -> Vec<u8> {
    let mut b = Vec::new();
    for (name, extra_headers, content) in parts {
        b.extend_from_slice(b"--XYZ\r\n");
        b.extend_from_slice(
            format!("Content-Disposition: form-data; name=\"{name}\"\r\n{extra_headers}\r\n")
                .as_bytes(),
        );
        b.extend_from_slice(content);
        b.extend_from_slice(b"\r\n");
    }
    b.extend_from_slice(b"--XYZ--\r\n");
    b
}

async fn post_multipart(app: &TestApp, body: Vec<u8>) -> (u16, Value) {
    let r = app
        .client
        .post(app.url("/v1/studies"))
        .header("content-type", "multipart/form-data; boundary=XYZ")
        .body(body)
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    assert_eq!(
        r.headers()["content-type"],
        "application/problem+json",
        "{status}"
    );
    (status, r.json().await.unwrap())
}

#[tokio::test]
async fn a_part_header_block_past_the_cap_is_400_and_leaves_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |c| c.max_part_header_bytes = 1024).await;
    let pad = format!("X-Pad: {}\r\n", "a".repeat(4000));
    let body = multipart_body(&[("modality", "", b"CT"), ("file", &pad, b"data")]);
    let (status, p) = post_multipart(&app, body).await;
    assert_eq!(status, 400, "{p}");
    assert_eq!(p["type"], "urn:cardiofuse:problem:part-header-too-large");
    // the same body with a short header passes the guard (and fails later, as junk)
    let body = multipart_body(&[("modality", "", b"CT"), ("file", "X-Pad: a\r\n", b"data")]);
    let (status, p) = post_multipart(&app, body).await;
    assert_ne!(
        p["type"], "urn:cardiofuse:problem:part-header-too-large",
        "{status} {p}"
    );
    assert!(files_under(&dir.path().join("tmp")).is_empty());
    app.stop().await;
}

#[tokio::test]
async fn a_flood_of_parts_is_413() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |c| c.max_upload_files = 2).await;
    let parts: Vec<(&str, &str, &[u8])> = (0..50).map(|_| ("modality", "", &b"CT"[..])).collect();
    let (status, p) = post_multipart(&app, multipart_body(&parts)).await;
    assert_eq!(status, 413, "{p}");
    assert_eq!(p["type"], "urn:cardiofuse:problem:too-many-parts");
    app.stop().await;
}

/// Regression: a second process on a live data directory swept the first
/// one's staged uploads and fresh studies as orphans.
#[tokio::test]
async fn a_second_process_on_the_same_data_dir_refuses_to_start() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let id = app.upload_ok(nifti_gz(&spect_volume()), "NM").await;
    let err = Application::build_with_runner(test_config(dir.path()), Arc::new(UntilCancelled))
        .await
        .expect_err("a second process must not start");
    assert!(matches!(err, BuildError::DataDir(_)), "{err}");
    assert!(err.to_string().contains("--data-dir"), "{err}");
    let (status, _) = app.get_json(&format!("/v1/studies/{id}")).await;
    assert_eq!(status, 200, "the first process's study survived");
    app.stop().await;
    // once the first has stopped, the directory is free
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let (status, _) = app.get_json(&format!("/v1/studies/{id}")).await;
    assert_eq!(status, 200);
    app.stop().await;
}

#[tokio::test]
async fn an_upload_the_disk_has_no_room_for_is_507_before_it_is_read() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |c| c.disk_reserve_bytes = u64::MAX / 2).await;
    let r = app
        .upload(nifti_gz(&spect_volume()), "NM", "s.nii.gz")
        .await;
    assert_eq!(r.status().as_u16(), 507);
    assert!(r.headers().contains_key("retry-after"));
    let p: Value = r.json().await.unwrap();
    assert_eq!(p["type"], "urn:cardiofuse:problem:insufficient-storage");
    assert!(!p["detail"].as_str().unwrap().contains('/'), "{p}");
    let (_, list) = app.get_json("/v1/studies").await;
    assert_eq!(list["items"].as_array().map(Vec::len), Some(0), "{list}");
    assert!(files_under(&dir.path().join("tmp")).is_empty());
    // reads and /readyz are not blocked by admission
    let (status, ready) = app.get_json("/readyz").await;
    assert_eq!(status, 200, "{ready}");
    app.stop().await;
}

#[tokio::test]
async fn a_job_past_its_deadline_fails_with_a_clear_problem() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_with(
        dir.path(),
        |c| c.job_deadline_ms = 300,
        Some(Arc::new(UntilCancelled)),
    )
    .await;
    let (cta, spect) = app.upload_pair().await;
    let id = app.submit_ok(&scanner_job(&cta, &spect)).await;
    let job = app.wait_for_state(&id, "failed").await;
    assert_eq!(
        job["error"]["type"], "urn:cardiofuse:problem:deadline-exceeded",
        "{job:#}"
    );
    assert!(job["error"]["detail"]
        .as_str()
        .unwrap()
        .contains("--job-deadline-ms"));
    assert!(files_under(&dir.path().join("jobs").join(&id))
        .iter()
        .all(|p| !p.starts_with("work-1")));
    app.stop().await;
}

#[tokio::test]
async fn runaway_job_parameters_are_refused_at_submit() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |c| c.max_concurrent_jobs = 0).await;
    let (cta, spect) = app.upload_pair().await;
    for body in [
        json!({"cta_study_id": cta, "spect_study_id": spect, "method": "bcpd++", "params": {"max_iterations": 100_000_000u64}}),
        json!({"cta_study_id": cta, "spect_study_id": spect, "method": "icp", "surface": {"target_points": 0, "smoothing_voxels": 1.0}}),
    ] {
        let r = app.submit(&body, None).await;
        assert_eq!(r.status().as_u16(), 422);
        let p: Value = r.json().await.unwrap();
        assert_eq!(p["type"], "urn:cardiofuse:problem:invalid-request", "{p}");
    }
    app.stop().await;
}

/// Regression: every method name a client invented became a new metrics label.
#[tokio::test]
async fn invented_http_methods_share_one_metrics_label() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    for m in ["FROBNICATE", "XYZZY", "PLUGH"] {
        let method = reqwest::Method::from_bytes(m.as_bytes()).unwrap();
        let r = app
            .client
            .request(method, app.url("/healthz"))
            .send()
            .await
            .unwrap();
        assert!(r.status().is_client_error());
    }
    let text = app
        .client
        .get(app.url("/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(text.contains("method=\"other\""), "{text}");
    for m in ["FROBNICATE", "XYZZY", "PLUGH"] {
        assert!(!text.contains(m), "{m} became a label");
    }
    app.stop().await;
}

#[tokio::test]
async fn event_streams_are_capped_in_number_and_in_duration() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |c| {
        c.max_concurrent_jobs = 0;
        c.max_event_streams = 1;
        c.event_stream_max_ms = 500;
    })
    .await;
    let (cta, spect) = app.upload_pair().await;
    let id = app.submit_ok(&scanner_job(&cta, &spect)).await;
    let url = app.url(&format!("/v1/jobs/{id}/events"));
    let first = app.client.get(&url).send().await.unwrap();
    assert_eq!(first.status(), 200);
    let second = app.client.get(&url).send().await.unwrap();
    assert_eq!(second.status(), 503);
    assert!(second.headers().contains_key("retry-after"));
    // the queued job never ends, yet the stream does (the client resumes)
    let body = tokio::time::timeout(HANG, first.text())
        .await
        .expect("the stream outlived its maximum duration")
        .unwrap();
    assert!(body.contains("event: progress"), "{body}");
    // its slot is free again
    let again = app.client.get(&url).send().await.unwrap();
    assert_eq!(again.status(), 200);
    app.stop().await;
}
