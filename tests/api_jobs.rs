//! `/v1/jobs` and artifacts with the real pipeline: submit, idempotency,
//! validation, progress events, results checked against the analytic field.

mod common;

use cardiofuse::imaging::{read_nifti, LoadOptions};
use common::*;
use futures_util::StreamExt;
use nalgebra::Point3;
use serde_json::{json, Value};
use std::time::Duration;

async fn artifact_bytes(app: &TestApp, job: &str, name: &str) -> Vec<u8> {
    let r = app
        .client
        .get(app.url(&format!("/v1/jobs/{job}/artifacts/{name}")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    r.bytes().await.unwrap().to_vec()
}

/// Reads the fused volume and checks every voxel against `field(cta_to_spect(x))`.
fn check_fused(bytes: &[u8], cta_to_spect: impl Fn(&Point3<f64>) -> Point3<f64>) {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("f.nii.gz");
    std::fs::write(&p, bytes).unwrap();
    let fused = read_nifti(&p, &LoadOptions::default()).unwrap();
    let cta = cta_volume();
    assert_eq!(fused.geometry.dims, cta.geometry.dims);
    assert!((fused.geometry.index_to_world() - cta.geometry.index_to_world()).amax() < 1e-4);
    let g = &fused.geometry;
    let mut checked = 0;
    for k in 0..g.dims[2] {
        for j in 0..g.dims[1] {
            for i in 0..g.dims[0] {
                let x = g.index_to_point(&Point3::new(i as f64, j as f64, k as f64));
                let expected = field(&cta_to_spect(&x));
                let got = *fused.at(i, j, k) as f64;
                assert!(
                    (got - expected).abs() < 1e-2,
                    "voxel {i},{j},{k}: {got} vs {expected}"
                );
                checked += 1;
            }
        }
    }
    assert_eq!(checked, g.voxel_count());
}

#[tokio::test]
async fn scanner_job_runs_to_success_with_artifacts_matching_the_oracle() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let (cta, spect) = app.upload_pair().await;
    let r = app.submit(&scanner_job(&cta, &spect), None).await;
    assert_eq!(r.status().as_u16(), 202);
    assert_eq!(r.headers()["retry-after"], "1");
    let location = r.headers()["location"].to_str().unwrap().to_owned();
    let queued: Value = r.json().await.unwrap();
    assert_eq!(
        location,
        format!("/v1/jobs/{}", queued["id"].as_str().unwrap())
    );
    let id = queued["id"].as_str().unwrap().to_owned();

    let job = app.wait_for_state(&id, "succeeded").await;
    assert_eq!(job["progress"], 1.0);
    assert_eq!(job["attempts"], 1);
    assert!(job["error"].is_null());
    assert!(job["finished_at"].is_string());
    let stages: Vec<&str> = job["stage_timings"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["stage"].as_str().unwrap())
        .collect();
    assert_eq!(stages, ["load", "transform", "resample", "write"]);
    let overlap = job["metrics"]
        .as_array()
        .unwrap()
        .iter()
        .find(|m| m["name"] == "fusion.overlap_fraction")
        .unwrap();
    assert_eq!(overlap["value"], 1.0);

    let (s, list) = app.get_json(&format!("/v1/jobs/{id}/artifacts")).await;
    assert_eq!(s, 200);
    let names: Vec<&str> = list["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        [
            "deformable_registration.dcm",
            "displacement.nii.gz",
            "fused_preview.dcm",
            "fused_preview.png",
            "registration.dcm",
            "report.html",
            "report.json",
            "spect_on_cta.dcm",
            "spect_on_cta.nii.gz",
            "transform.json",
            "transform.tfm"
        ]
    );
    for a in list["items"].as_array().unwrap() {
        let bytes = artifact_bytes(&app, &id, a["name"].as_str().unwrap()).await;
        assert_eq!(a["bytes"], bytes.len());
        assert_eq!(a["sha256"], sha256_hex(&bytes));
        if a["name"].as_str().unwrap().ends_with(".dcm") {
            assert_eq!(a["media_type"], "application/dicom");
            assert_eq!(&bytes[128..132], b"DICM");
        }
    }
    check_fused(
        &artifact_bytes(&app, &id, "spect_on_cta.nii.gz").await,
        |x| *x,
    );
    let t: Value =
        serde_json::from_slice(&artifact_bytes(&app, &id, "transform.json").await).unwrap();
    assert_eq!(
        t["linear_part_spect_to_cta"],
        json!([
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0]
        ])
    );
    let report: Value =
        serde_json::from_slice(&artifact_bytes(&app, &id, "report.json").await).unwrap();
    common::assert_report_matches_schema(&report);
    assert_eq!(report["method"], "scanner");
    assert_eq!(report["overlap"]["fraction"], 1.0);
    app.stop().await;
}

#[tokio::test]
async fn manual_matrix_moves_the_spect_by_the_given_translation() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let (cta, spect) = app.upload_pair().await;
    let body = json!({
        "cta_study_id": cta, "spect_study_id": spect, "method": "manual",
        "spect_to_cta_matrix": [[1, 0, 0, 5], [0, 1, 0, -3], [0, 0, 1, 0], [0, 0, 0, 1]],
        "compare_methods": ["scanner"], "interpolation": "trilinear",
    });
    let id = app.submit_ok(&body).await;
    app.wait_for_state(&id, "succeeded").await;
    // SPECT→CTA adds (5, −3, 0), so CTA voxel x pulls SPECT at x − (5, −3, 0)
    check_fused(
        &artifact_bytes(&app, &id, "spect_on_cta.nii.gz").await,
        |x| Point3::new(x.x - 5.0, x.y + 3.0, x.z),
    );
    let t: Value =
        serde_json::from_slice(&artifact_bytes(&app, &id, "transform.json").await).unwrap();
    assert_eq!(t["linear_part_spect_to_cta"][0][3], 5.0);
    assert_eq!(t["linear_part_cta_to_spect"][0][3], -5.0);
    assert_eq!(t["linear_part_cta_to_spect"][1][3], 3.0);
    let report: Value =
        serde_json::from_slice(&artifact_bytes(&app, &id, "report.json").await).unwrap();
    common::assert_report_matches_schema(&report);
    let cmp = &report["comparisons"][0];
    assert_eq!(cmp["method"], "scanner");
    assert!((cmp["max_difference_mm"].as_f64().unwrap() - 34f64.sqrt()).abs() < 1e-9);
    app.stop().await;
}

#[tokio::test]
async fn same_idempotency_key_and_body_return_the_same_job_and_another_body_is_422() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |c| c.max_concurrent_jobs = 0).await;
    let (cta, spect) = app.upload_pair().await;
    let body = scanner_job(&cta, &spect);
    let a = app.submit(&body, Some("key-1")).await;
    assert_eq!(a.status().as_u16(), 202);
    let a: Value = a.json().await.unwrap();
    // same content, different key order and explicit defaults
    let reordered = json!({"spect_study_id": spect, "interpolation": "trilinear", "cta_study_id": cta, "method": "scanner"});
    let b = app.submit(&reordered, Some("key-1")).await;
    assert_eq!(b.status().as_u16(), 202);
    assert_eq!(b.headers()["idempotent-replayed"], "true");
    let b: Value = b.json().await.unwrap();
    assert_eq!(a["id"], b["id"]);
    let other = json!({"cta_study_id": cta, "spect_study_id": spect, "interpolation": "nearest"});
    let c = app.submit(&other, Some("key-1")).await;
    assert_eq!(c.status().as_u16(), 422);
    let p: Value = c.json().await.unwrap();
    assert_eq!(p["type"], "urn:cardiofuse:problem:idempotency-key-reused");
    // without a key every submission is a new job
    let d = app.submit_ok(&body).await;
    assert_ne!(Value::from(d), a["id"]);
    let (_, list) = app.get_json("/v1/jobs").await;
    assert_eq!(list["items"].as_array().unwrap().len(), 2);
    app.stop().await;
}

#[tokio::test]
async fn unknown_method_is_refused_with_the_available_methods() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let (cta, spect) = app.upload_pair().await;
    let r = app
        .submit(
            &json!({"cta_study_id": cta, "spect_study_id": spect, "method": "bcpd"}),
            None,
        )
        .await;
    assert_eq!(r.status().as_u16(), 422);
    let p: Value = r.json().await.unwrap();
    let detail = p["detail"].as_str().unwrap();
    assert!(
        detail.contains("unknown method `bcpd`") && detail.contains("bcpd++"),
        "{detail}"
    );
    let (_, methods) = app.get_json("/v1/methods").await;
    let available: Vec<&str> = methods
        .as_array()
        .unwrap()
        .iter()
        .filter(|m| m["available"] == true)
        .map(|m| m["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        available,
        [
            "scanner",
            "manual",
            "icp",
            "sicp",
            "cpd-rigid",
            "cpd-affine",
            "clureg",
            "ffd",
            "bcpd++"
        ]
    );
    app.stop().await;
}

#[tokio::test]
async fn bad_job_bodies_are_rejected_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let (cta, spect) = app.upload_pair().await;
    let cases = [
        // studies swapped: the CTA slot holds an NM study
        (
            json!({"cta_study_id": spect, "spect_study_id": cta}),
            422,
            "must name a CT study",
        ),
        (
            json!({"cta_study_id": cta, "spect_study_id": "0192f3c1-0000-7000-8000-000000000000"}),
            404,
            "spect_study_id",
        ),
        (
            json!({"cta_study_id": cta, "spect_study_id": spect, "method": "manual"}),
            422,
            "spect_to_cta_matrix",
        ),
        (
            json!({"cta_study_id": cta, "spect_study_id": spect, "method": "manual", "spect_to_cta_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[1,0,0,1]]}),
            422,
            "last row",
        ),
        (
            json!({"cta_study_id": cta, "spect_study_id": spect, "method": "scanner", "params": {"iterations": 5}}),
            422,
            "no params",
        ),
        (
            json!({"cta_study_id": cta, "spect_study_id": spect, "colour": "red"}),
            422,
            "colour",
        ),
        (json!({"cta_study_id": cta}), 422, "spect_study_id"),
    ];
    for (body, status, needle) in cases {
        let r = app.submit(&body, None).await;
        assert_eq!(r.status().as_u16(), status, "{body}");
        assert_eq!(r.headers()["content-type"], "application/problem+json");
        let p: Value = r.json().await.unwrap();
        assert!(
            p["detail"].as_str().unwrap_or_default().contains(needle),
            "{body} -> {p}"
        );
    }
    let r = app
        .client
        .post(app.url("/v1/jobs"))
        .body("not json")
        .header("content-type", "application/json")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 422);
    let r = app
        .client
        .post(app.url("/v1/jobs"))
        .body("{}")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 415);
    let (_, list) = app.get_json("/v1/jobs").await;
    assert_eq!(list["items"].as_array().unwrap().len(), 0);
    app.stop().await;
}

#[tokio::test]
async fn events_stream_replays_history_and_ends_with_the_terminal_state() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let (cta, spect) = app.upload_pair().await;
    let id = app.submit_ok(&scanner_job(&cta, &spect)).await;
    let r = app
        .client
        .get(app.url(&format!("/v1/jobs/{id}/events")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    assert!(r.headers()["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/event-stream"));
    let mut text = String::new();
    let mut stream = r.bytes_stream();
    let read = tokio::time::timeout(Duration::from_secs(30), async {
        while let Some(chunk) = stream.next().await {
            text.push_str(&String::from_utf8_lossy(&chunk.unwrap()));
        }
    })
    .await;
    assert!(read.is_ok(), "stream did not end: {text}");
    let datas: Vec<Value> = text
        .lines()
        .filter_map(|l| l.strip_prefix("data:"))
        .map(|d| serde_json::from_str(d.trim()).unwrap())
        .collect();
    assert_eq!(datas.first().unwrap()["message"], "submitted");
    assert_eq!(datas.last().unwrap()["state"], "succeeded");
    assert!(datas.iter().any(|d| d["stage"] == "resample"), "{text}");
    let seqs: Vec<i64> = datas.iter().map(|d| d["seq"].as_i64().unwrap()).collect();
    assert!(seqs.windows(2).all(|w| w[0] < w[1]));
    assert!(text.contains("event: end"));

    // resuming after the last event yields only the end again? no: nothing after it, stream ends
    let last = seqs[seqs.len() - 2];
    let r = app
        .client
        .get(app.url(&format!("/v1/jobs/{id}/events")))
        .header("Last-Event-ID", last.to_string())
        .send()
        .await
        .unwrap();
    let body = tokio::time::timeout(Duration::from_secs(10), r.text())
        .await
        .unwrap()
        .unwrap();
    let resumed: Vec<&str> = body.lines().filter(|l| l.starts_with("data:")).collect();
    assert_eq!(resumed.len(), 1, "{body}");
    app.stop().await;
}

#[tokio::test]
async fn artifact_downloads_support_range_etag_and_not_modified() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let (cta, spect) = app.upload_pair().await;
    let id = app.submit_ok(&scanner_job(&cta, &spect)).await;
    app.wait_for_state(&id, "succeeded").await;
    let url = app.url(&format!("/v1/jobs/{id}/artifacts/report.json"));
    let full = app.client.get(&url).send().await.unwrap();
    assert_eq!(full.headers()["content-type"], "application/json");
    assert_eq!(full.headers()["accept-ranges"], "bytes");
    let etag = full.headers()["etag"].to_str().unwrap().to_owned();
    let whole = full.bytes().await.unwrap();
    let len = whole.len();

    let r = app
        .client
        .get(&url)
        .header("Range", "bytes=10-19")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 206);
    assert_eq!(
        r.headers()["content-range"].to_str().unwrap(),
        format!("bytes 10-19/{len}")
    );
    assert_eq!(r.headers()["content-length"], "10");
    assert_eq!(r.bytes().await.unwrap(), whole.slice(10..20));

    let r = app
        .client
        .get(&url)
        .header("Range", "bytes=-5")
        .send()
        .await
        .unwrap();
    assert_eq!(r.bytes().await.unwrap(), whole.slice(len - 5..));

    let r = app
        .client
        .get(&url)
        .header("Range", format!("bytes={len}-"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 416);
    assert_eq!(
        r.headers()["content-range"].to_str().unwrap(),
        format!("bytes */{len}")
    );

    let r = app
        .client
        .get(&url)
        .header("If-None-Match", &etag)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 304);

    let r = app
        .client
        .get(app.url(&format!("/v1/jobs/{id}/artifacts/nope.bin")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 404);
    app.stop().await;
}

#[tokio::test]
async fn artifacts_of_an_unfinished_job_are_409_and_queued_jobs_cancel_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |c| c.max_concurrent_jobs = 0).await;
    let (cta, spect) = app.upload_pair().await;
    let id = app.submit_ok(&scanner_job(&cta, &spect)).await;
    let (s, p) = app.get_json(&format!("/v1/jobs/{id}/artifacts")).await;
    assert_eq!(s, 409, "{p}");
    let r = app
        .client
        .post(app.url(&format!("/v1/jobs/{id}/cancel")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let j: Value = r.json().await.unwrap();
    assert_eq!(j["state"], "cancelled");
    let r = app
        .client
        .post(app.url(&format!("/v1/jobs/{id}/cancel")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 409);
    let r = app
        .client
        .post(app.url("/v1/jobs/0192f3c1-0000-7000-8000-000000000000/cancel"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 404);
    app.stop().await;
}

#[tokio::test]
async fn job_listing_filters_by_state_and_pages() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |c| c.max_concurrent_jobs = 0).await;
    let (cta, spect) = app.upload_pair().await;
    let mut ids = Vec::new();
    for _ in 0..3 {
        ids.push(app.submit_ok(&scanner_job(&cta, &spect)).await);
    }
    let r = app
        .client
        .post(app.url(&format!("/v1/jobs/{}/cancel", ids[1])))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let (_, queued) = app.get_json("/v1/jobs?state=queued").await;
    let q: Vec<&str> = queued["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|j| j["id"].as_str().unwrap())
        .collect();
    assert_eq!(q, [ids[2].as_str(), ids[0].as_str()]);
    let (_, cancelled) = app.get_json("/v1/jobs?state=cancelled").await;
    assert_eq!(cancelled["items"][0]["id"], ids[1].as_str());
    let (_, p1) = app.get_json("/v1/jobs?limit=2").await;
    assert_eq!(p1["items"].as_array().unwrap().len(), 2);
    let c = p1["next_cursor"].as_str().unwrap();
    let (_, p2) = app.get_json(&format!("/v1/jobs?limit=2&cursor={c}")).await;
    assert_eq!(p2["items"][0]["id"], ids[0].as_str());
    assert!(p2["next_cursor"].is_null());
    let (s, _) = app.get_json("/v1/jobs?state=done").await;
    assert_eq!(s, 400);
    app.stop().await;
}

/// Regression: registration, landmark and surface values out of range were
/// accepted at submission and failed the job at its stage; the typed spec
/// refuses them with a 422 and no job is created.
#[tokio::test]
async fn out_of_range_settings_are_refused_at_submission_not_at_run_time() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |c| c.max_concurrent_jobs = 0).await;
    let (cta, spect) = app.upload_pair().await;
    let cases = [
        (
            json!({"method": "bcpd", "compare_methods": ["icp"]}),
            "unknown method `bcpd`",
        ),
        (
            json!({"method": "icp", "compare_methods": ["nope"]}),
            "unknown method `nope`",
        ),
        (
            json!({"method": "icp", "params": {"max_iterations": 0}}),
            "max_iterations",
        ),
        (
            json!({"method": "bcpd++", "params": {"omega": 1.5}}),
            "omega",
        ),
        (
            json!({"method": "icp", "landmarks": {"spect": {"denoise_neighbours": 0}}}),
            "landmarks.spect: invalid parameter denoise_neighbours",
        ),
        (
            json!({"method": "icp", "landmarks": {"coarse": {"scale_limit": 0.5}}}),
            "scale_limit",
        ),
        (
            json!({"method": "icp", "landmarks": {"cta": {"contact_distance": 3}}}),
            "contact_distance",
        ),
        (
            json!({"method": "icp", "surface": {"target_pionts": 100}}),
            "target_pionts",
        ),
        (
            json!({"method": "icp", "surface": {"smoothing_voxels": 1e9}}),
            "smoothing_voxels",
        ),
    ];
    for (options, needle) in cases {
        let mut body = options.clone();
        body["cta_study_id"] = json!(cta);
        body["spect_study_id"] = json!(spect);
        let r = app.submit(&body, None).await;
        assert_eq!(r.status().as_u16(), 422, "{body}");
        assert_eq!(r.headers()["content-type"], "application/problem+json");
        let p: Value = r.json().await.unwrap();
        let detail = p["detail"].as_str().unwrap_or_default();
        assert!(detail.contains(needle), "{body} -> {p}");
    }
    let (_, list) = app.get_json("/v1/jobs").await;
    assert_eq!(list["items"].as_array().unwrap().len(), 0, "{list}");
    app.stop().await;
}

/// The stored spec is the canonical form: `GET /v1/jobs/{id}` shows every
/// parameter with its default, and the same body with explicit defaults
/// replays the same job.
#[tokio::test]
async fn a_job_shows_the_spec_it_runs_with_every_default_filled_in() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |c| c.max_concurrent_jobs = 0).await;
    let (cta, spect) = app.upload_pair().await;
    let body = json!({"cta_study_id": cta, "spect_study_id": spect, "method": "icp", "params": {"max_iterations": 7}});
    let r = app.submit(&body, Some("spec-1")).await;
    assert_eq!(r.status().as_u16(), 202);
    let job: Value = r.json().await.unwrap();
    let options = &job["options"];
    assert_eq!(options["method"], "icp");
    assert_eq!(options["params"]["max_iterations"], 7);
    assert!(options["params"]["tolerance"].is_number(), "{options}");
    assert_eq!(options["coarse_registration"], true);
    assert_eq!(
        options["landmarks"]["spect"]["septum"]["cue"],
        "patient_frame"
    );
    // the canonical form, sent back as a body, is the same job
    let mut again = options.clone();
    again["cta_study_id"] = json!(cta);
    again["spect_study_id"] = json!(spect);
    let r = app.submit(&again, Some("spec-1")).await;
    assert_eq!(r.status().as_u16(), 202);
    assert_eq!(r.headers()["idempotent-replayed"], "true");
    app.stop().await;
}
