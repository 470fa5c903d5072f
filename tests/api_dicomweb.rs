//! STOW-RS and QIDO-RS on cardiofuse, driven directly (no archive needed):
//! a hostile or malformed part fails that instance only; the good ones form
//! one study per series; the response is the STOW-RS dicom+json data set.

mod common;

use common::*;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;

fn phantom_ct(seed: u64) -> (tempfile::TempDir, Vec<PathBuf>, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_cardiofuse"))
        .args(["phantom", "--out"])
        .arg(dir.path())
        .args([
            "--seed",
            &seed.to_string(),
            "--preset",
            "small",
            "--format",
            "dicom",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut ct: Vec<PathBuf> = std::fs::read_dir(dir.path().join("dicom/cta"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    ct.sort();
    let nm = dir.path().join("dicom/spect.dcm");
    (dir, ct, nm)
}

/// A multipart/related body of (content type, bytes) parts.
fn related(parts: &[(&str, Vec<u8>)]) -> (String, Vec<u8>) {
    let boundary = "test-boundary-7f3a";
    let mut body = Vec::new();
    for (ct, bytes) in parts {
        body.extend_from_slice(format!("--{boundary}\r\nContent-Type: {ct}\r\n\r\n").as_bytes());
        body.extend_from_slice(bytes);
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
    (
        format!(r#"multipart/related; type="application/dicom"; boundary={boundary}"#),
        body,
    )
}

async fn stow(app: &TestApp, content_type: &str, body: Vec<u8>) -> reqwest::Response {
    app.client
        .post(app.url("/dicom-web/studies"))
        .header("content-type", content_type)
        .header("accept", "application/dicom+json")
        .body(body)
        .send()
        .await
        .unwrap()
}

fn seq<'a>(v: &'a Value, tag: &str) -> Vec<&'a Value> {
    v[tag]["Value"]
        .as_array()
        .map(|a| a.iter().collect())
        .unwrap_or_default()
}

fn read(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stow_with_hostile_parts_fails_those_instances_only() {
    let (_keep, ct, nm) = phantom_ct(4111);
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let mut parts: Vec<(&str, Vec<u8>)> =
        ct.iter().map(|p| ("application/dicom", read(p))).collect();
    // garbage, a DICOM file cut short, a part that is not DICOM
    parts.push(("application/dicom", b"not a dicom file at all".to_vec()));
    let whole = read(&ct[0]);
    parts.push(("application/dicom", whole[..whole.len() / 3].to_vec()));
    parts.push(("text/plain", b"hello".to_vec()));
    parts.push(("application/dicom", read(&nm)));
    let (ct_header, body) = related(&parts);
    let r = stow(&app, &ct_header, body).await;
    assert_eq!(r.status().as_u16(), 202, "some failed, some stored");
    assert_eq!(r.headers()["content-type"], "application/dicom+json");
    let warnings = r.headers().get_all("warning").iter().count();
    let v: Value = r.json().await.unwrap();
    let referenced = seq(&v, "00081199");
    let failed = seq(&v, "00081198");
    // the CT series and the NM object are stored, the three bad parts fail
    assert_eq!(referenced.len(), ct.len() + 1, "{v:#}");
    assert_eq!(failed.len(), 3, "{v:#}");
    assert_eq!(warnings, 3);
    for f in &failed {
        assert_eq!(f["00081197"]["Value"][0], 0xC000, "cannot understand: {f}");
    }
    for r in &referenced {
        assert!(r["00081190"]["Value"][0]
            .as_str()
            .unwrap()
            .contains("/v1/studies/"));
    }
    let (_, list) = app.get_json("/v1/studies").await;
    let items = list["items"].as_array().unwrap();
    assert_eq!(items.len(), 2, "one study per series: {list:#}");
    assert!(items.iter().all(|s| s["state"] == "ready"));

    // QIDO-RS sees them
    let (s, studies) = app.get_json("/dicom-web/studies").await;
    assert_eq!(s, 200);
    assert_eq!(studies.as_array().unwrap().len(), 1);
    let modalities: Vec<&str> = studies[0]["00080061"]["Value"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m.as_str().unwrap())
        .collect();
    assert!(modalities.contains(&"CT") && modalities.contains(&"NM"));
    let uid = studies[0]["0020000D"]["Value"][0].as_str().unwrap();
    let (_, series) = app
        .get_json(&format!("/dicom-web/studies/{uid}/series"))
        .await;
    assert_eq!(series.as_array().unwrap().len(), 2);
    let (s, bad) = app.get_json("/dicom-web/studies/not-a-uid/series").await;
    assert_eq!(s, 400, "{bad}");
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stow_of_only_bad_parts_is_409_and_stores_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let (ct_header, body) = related(&[
        ("application/dicom", vec![0u8; 200]),
        ("application/dicom", b"DICM".to_vec()),
    ]);
    let r = stow(&app, &ct_header, body).await;
    assert_eq!(r.status().as_u16(), 409);
    let v: Value = r.json().await.unwrap();
    assert_eq!(seq(&v, "00081198").len(), 2);
    assert!(v.get("00081199").is_none());
    let (_, list) = app.get_json("/v1/studies").await;
    assert_eq!(list["items"], serde_json::json!([]));
    let left: Vec<_> = files_under(&app.data_dir)
        .into_iter()
        .filter(|p| {
            !p.to_string_lossy().contains("cardiofuse.db") && p.as_os_str() != "cardiofuse.lock"
        })
        .collect();
    assert!(left.is_empty(), "{left:?}");
    app.stop().await;
}

#[tokio::test]
async fn stow_refuses_other_media_types_and_truncated_bodies_with_problems() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let r = stow(&app, "application/dicom", b"x".to_vec()).await;
    assert_eq!(r.status().as_u16(), 415);
    assert_eq!(r.headers()["content-type"], "application/problem+json");
    let r = stow(
        &app,
        r#"multipart/related; type="application/dicom+json"; boundary=b"#,
        b"--b--\r\n".to_vec(),
    )
    .await;
    assert_eq!(r.status().as_u16(), 415);
    let r = stow(
        &app,
        r#"multipart/related; type="application/dicom"; boundary=b"#,
        b"--b\r\nContent-Type: application/dicom\r\n\r\nDICM".to_vec(),
    )
    .await;
    assert_eq!(r.status().as_u16(), 400);
    let p: Value = r.json().await.unwrap();
    assert!(p["detail"].as_str().unwrap().contains("ended early"), "{p}");
    app.stop().await;
}

#[tokio::test]
async fn stow_beyond_the_part_limit_is_413() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |c| c.max_upload_files = 2).await;
    let (ct_header, body) = related(&[
        ("application/dicom", vec![1u8; 10]),
        ("application/dicom", vec![2u8; 10]),
        ("application/dicom", vec![3u8; 10]),
    ]);
    let r = stow(&app, &ct_header, body).await;
    assert_eq!(r.status().as_u16(), 413);
    app.stop().await;
}

#[tokio::test]
async fn pull_without_a_configured_pacs_is_422_naming_the_flag() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let r = app
        .client
        .post(app.url("/v1/studies"))
        .json(&serde_json::json!({"source": {"pacs": "main", "study_instance_uid": "1.2.3"}, "modality": "CT"}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 422);
    let p: Value = r.json().await.unwrap();
    assert!(p["detail"].as_str().unwrap().contains("--pacs"), "{p}");
    // unknown keys and bad UIDs are refused too
    for body in [
        serde_json::json!({"source": {"pacs": "main", "study_instance_uid": "1.2.3"}, "modality": "CT", "extra": 1}),
        serde_json::json!({"source": {"pacs": "main", "study_instance_uid": "1.2.3"}, "modality": "MR"}),
    ] {
        let r = app
            .client
            .post(app.url("/v1/studies"))
            .json(&body)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), 422, "{body}");
    }
    app.stop().await;
}

/// Regression (schemathesis, session 8): QIDO clamped `limit=0` to 1 and took
/// offsets above the int32 range its schema declares; both are now 400s, and
/// the bounds themselves are accepted.
#[tokio::test]
async fn qido_paging_outside_the_declared_bounds_is_400() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let status = |query: &'static str| {
        let url = app.url(&format!("/dicom-web/studies?{query}"));
        let client = app.client.clone();
        async move { client.get(url).send().await.unwrap().status().as_u16() }
    };
    assert_eq!(status("limit=0").await, 400);
    assert_eq!(status("limit=1001").await, 400);
    assert_eq!(status("offset=2147483648").await, 400);
    assert_eq!(status("limit=1").await, 200);
    assert_eq!(status("limit=1000&offset=2147483647").await, 200);
    app.stop().await;
}
