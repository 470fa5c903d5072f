//! `/v1/studies`: upload, validation, listing, deletion, volume download.

mod common;

use common::*;
use serde_json::Value;

fn assert_problem(r: &reqwest::Response, status: u16) {
    assert_eq!(r.status().as_u16(), status);
    assert_eq!(
        r.headers()["content-type"].to_str().unwrap(),
        "application/problem+json"
    );
}

/// Files in the data directory other than the database.
fn stored_files(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    files_under(dir)
        .into_iter()
        .filter(|p| {
            !p.to_string_lossy().starts_with("cardiofuse.db") && p.as_os_str() != "cardiofuse.lock"
        })
        .collect()
}

#[tokio::test]
async fn nifti_upload_returns_201_with_geometry_digest_and_location() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let bytes = nifti_gz(&cta_volume());
    let r = app.upload(bytes.clone(), "CT", "cta.nii.gz").await;
    assert_eq!(r.status().as_u16(), 201);
    let location = r.headers()["location"].to_str().unwrap().to_owned();
    let s: Value = r.json().await.unwrap();
    assert_eq!(
        location,
        format!("/v1/studies/{}", s["id"].as_str().unwrap())
    );
    assert_eq!(s["modality"], "CT");
    assert_eq!(s["format"], "nifti");
    assert_eq!(s["dims"], serde_json::json!([24, 20, 16]));
    assert_eq!(s["spacing"], serde_json::json!([2.0, 2.0, 2.5]));
    assert_eq!(s["bytes"], bytes.len());
    assert_eq!(s["sha256"], sha256_hex(&bytes));
    assert_eq!(s["file_count"], 1);
    // index→LPS: diagonal spacing, origin in the last column
    let a = &s["index_to_lps"];
    assert_eq!(a[0][0], 2.0);
    assert_eq!(a[2][2], 2.5);
    assert_eq!(a[0][3], -24.0);
    assert_eq!(a[3], serde_json::json!([0.0, 0.0, 0.0, 1.0]));
    assert!(s["created_at"].as_str().unwrap().ends_with('Z'));

    let (status, got) = app.get_json(&location).await;
    assert_eq!(status, 200);
    assert_eq!(got, s);

    // the canonical volume downloads with its digest as ETag
    let r = app
        .client
        .get(app.url(&format!("{location}/volume")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let etag = r.headers()["etag"].to_str().unwrap().to_owned();
    let body = r.bytes().await.unwrap();
    assert_eq!(etag, format!("\"{}\"", sha256_hex(&body)));
    assert_eq!(s["volume"]["sha256"], sha256_hex(&body));
    app.stop().await;
}

#[tokio::test]
async fn uncompressed_nifti_is_accepted_too() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let r = app
        .upload(nifti_plain(&spect_volume()), "nm", "spect.nii")
        .await;
    assert_eq!(r.status().as_u16(), 201);
    let s: Value = r.json().await.unwrap();
    assert_eq!(s["modality"], "NM");
    app.stop().await;
}

#[tokio::test]
async fn unrecognised_bytes_are_415_and_leave_no_file_or_row() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let r = app
        .upload(b"this is not an image at all".repeat(40), "CT", "x.bin")
        .await;
    assert_problem(&r, 415);
    let p: Value = r.json().await.unwrap();
    assert_eq!(p["status"], 415);
    assert!(p["type"]
        .as_str()
        .unwrap()
        .starts_with("urn:cardiofuse:problem:"));
    let (_, list) = app.get_json("/v1/studies").await;
    assert_eq!(list["items"].as_array().unwrap().len(), 0);
    assert_eq!(stored_files(dir.path()), Vec::<std::path::PathBuf>::new());
    app.stop().await;
}

#[tokio::test]
async fn header_that_promises_more_data_than_the_file_holds_is_422() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let mut bytes = nifti_plain(&cta_volume());
    bytes.truncate(bytes.len() - 100);
    let r = app.upload(bytes, "CT", "short.nii").await;
    assert_problem(&r, 422);
    assert_eq!(stored_files(dir.path()), Vec::<std::path::PathBuf>::new());
    app.stop().await;
}

#[tokio::test]
async fn zero_spacing_in_the_header_is_422() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let mut bytes = nifti_plain(&cta_volume());
    // NIfTI-1: sform_code (int16 at 254) off, so pixdim (float32[8] at 76) defines spacing
    bytes[252..256].copy_from_slice(&[0, 0, 0, 0]);
    bytes[80..84].copy_from_slice(&0.0f32.to_le_bytes());
    let r = app.upload(bytes, "CT", "flat.nii").await;
    assert_problem(&r, 422);
    let p: Value = r.json().await.unwrap();
    assert!(p["detail"].as_str().unwrap().contains("spacing"), "{p}");
    app.stop().await;
}

#[tokio::test]
async fn study_over_the_voxel_limit_is_rejected_before_decoding() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |c| c.max_voxels = 1000).await;
    let r = app
        .upload(nifti_gz(&cta_volume()), "CT", "big.nii.gz")
        .await;
    // imaging classes a voxel-limit breach as too large
    assert_problem(&r, 413);
    assert_eq!(stored_files(dir.path()), Vec::<std::path::PathBuf>::new());
    app.stop().await;
}

#[tokio::test]
async fn upload_larger_than_the_body_limit_is_rejected_with_413() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |c| c.max_upload_bytes = 4096).await;
    let r = app
        .upload(nifti_plain(&cta_volume()), "CT", "big.nii")
        .await;
    assert_problem(&r, 413);
    assert_eq!(stored_files(dir.path()), Vec::<std::path::PathBuf>::new());
    app.stop().await;
}

#[tokio::test]
async fn missing_or_unknown_modality_is_422() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let r = app.upload(nifti_gz(&cta_volume()), "MR", "a.nii.gz").await;
    assert_problem(&r, 422);
    let form = reqwest::multipart::Form::new().part(
        "file",
        reqwest::multipart::Part::bytes(nifti_gz(&cta_volume())),
    );
    let r = app
        .client
        .post(app.url("/v1/studies"))
        .multipart(form)
        .send()
        .await
        .unwrap();
    assert_problem(&r, 422);
    let form = reqwest::multipart::Form::new().text("modality", "CT");
    let r = app
        .client
        .post(app.url("/v1/studies"))
        .multipart(form)
        .send()
        .await
        .unwrap();
    assert_problem(&r, 422);
    assert_eq!(stored_files(dir.path()), Vec::<std::path::PathBuf>::new());
    app.stop().await;
}

#[tokio::test]
async fn listing_pages_newest_first_with_a_cursor() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let mut ids = Vec::new();
    for _ in 0..5 {
        ids.push(app.upload_ok(nifti_gz(&spect_volume()), "NM").await);
    }
    ids.reverse();
    let (s, p1) = app.get_json("/v1/studies?limit=2").await;
    assert_eq!(s, 200);
    let got: Vec<&str> = p1["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| i["id"].as_str().unwrap())
        .collect();
    assert_eq!(got, &ids[..2]);
    let c = p1["next_cursor"].as_str().unwrap();
    let (_, p2) = app
        .get_json(&format!("/v1/studies?limit=2&cursor={c}"))
        .await;
    let c = p2["next_cursor"].as_str().unwrap();
    let (_, p3) = app
        .get_json(&format!("/v1/studies?limit=2&cursor={c}"))
        .await;
    let all: Vec<String> = [p1, p2, p3.clone()]
        .iter()
        .flat_map(|p| {
            p["items"]
                .as_array()
                .unwrap()
                .iter()
                .map(|i| i["id"].as_str().unwrap().to_owned())
                .collect::<Vec<_>>()
        })
        .collect();
    assert_eq!(all, ids);
    assert!(p3["next_cursor"].is_null());
    let (s, _) = app.get_json("/v1/studies?limit=0").await;
    assert_eq!(s, 400);
    let (s, _) = app.get_json("/v1/studies?cursor=nonsense").await;
    assert_eq!(s, 400);
    app.stop().await;
}

#[tokio::test]
async fn unknown_study_is_404_problem() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    for path in [
        "/v1/studies/0192f3c1-0000-7000-8000-000000000000",
        "/v1/studies/not-a-uuid",
        "/v1/studies/not-a-uuid/volume",
    ] {
        let r = app.client.get(app.url(path)).send().await.unwrap();
        assert_problem(&r, 404);
    }
    let r = app
        .client
        .delete(app.url("/v1/studies/0192f3c1-0000-7000-8000-000000000000"))
        .send()
        .await
        .unwrap();
    assert_problem(&r, 404);
    app.stop().await;
}

#[tokio::test]
async fn delete_removes_the_row_and_the_files() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let id = app.upload_ok(nifti_gz(&cta_volume()), "CT").await;
    assert!(dir
        .path()
        .join("studies")
        .join(&id)
        .join("volume.nii.gz")
        .exists());
    let r = app
        .client
        .delete(app.url(&format!("/v1/studies/{id}")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 204);
    assert!(!dir.path().join("studies").join(&id).exists());
    let (s, _) = app.get_json(&format!("/v1/studies/{id}")).await;
    assert_eq!(s, 404);
    app.stop().await;
}

#[tokio::test]
async fn study_used_by_a_queued_job_cannot_be_deleted() {
    let dir = tempfile::tempdir().unwrap();
    // no workers: the job stays queued
    let app = TestApp::start_in(dir.path(), |c| c.max_concurrent_jobs = 0).await;
    let (cta, spect) = app.upload_pair().await;
    let job = app.submit_ok(&scanner_job(&cta, &spect)).await;
    let r = app
        .client
        .delete(app.url(&format!("/v1/studies/{spect}")))
        .send()
        .await
        .unwrap();
    assert_problem(&r, 409);
    // once the job is cancelled the study can go
    let r = app
        .client
        .post(app.url(&format!("/v1/jobs/{job}/cancel")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let r = app
        .client
        .delete(app.url(&format!("/v1/studies/{spect}")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 204);
    app.stop().await;
}

#[tokio::test]
async fn orphaned_study_directory_is_swept_at_start() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let id = app.upload_ok(nifti_gz(&cta_volume()), "CT").await;
    app.stop().await;
    // a crash between rename and insert leaves a directory without a row
    let orphan = dir
        .path()
        .join("studies")
        .join("0192f3c1-0000-7000-8000-000000000000");
    std::fs::create_dir_all(&orphan).unwrap();
    std::fs::write(orphan.join("volume.nii.gz"), b"x").unwrap();
    std::fs::write(dir.path().join("tmp").join("part-leftover"), b"x").unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    assert!(!orphan.exists());
    assert!(!dir.path().join("tmp").join("part-leftover").exists());
    assert!(dir.path().join("studies").join(&id).exists());
    app.stop().await;
}

#[path = "imaging_support/fixture.rs"]
mod fixture;

fn dicom_form(files: &[Vec<u8>], modality: &str) -> reqwest::multipart::Form {
    let mut form = reqwest::multipart::Form::new().text("modality", modality.to_owned());
    for (i, f) in files.iter().enumerate() {
        form = form.part(
            "file",
            reqwest::multipart::Part::bytes(f.clone()).file_name(format!("IM{i:04}.dcm")),
        );
    }
    form
}

#[tokio::test]
async fn dicom_series_uploads_as_many_parts_or_one_zip_without_echoing_patient_data() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let slices = fixture::series(3, "2.25.77");
    let r = app
        .client
        .post(app.url("/v1/studies"))
        .multipart(dicom_form(&slices, "CT"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 201);
    let text = r.text().await.unwrap();
    assert!(
        !text.contains("Fixture") && !text.contains("FIX-1"),
        "{text}"
    );
    let s: Value = serde_json::from_str(&text).unwrap();
    assert_eq!(s["format"], "dicom_series");
    assert_eq!(s["file_count"], 3);
    assert_eq!(s["dims"], serde_json::json!([4, 3, 3]));
    let concatenated: Vec<u8> = slices.concat();
    assert_eq!(s["sha256"], sha256_hex(&concatenated));
    // the source headers stay beside the volume for the DICOM results
    let id = s["id"].as_str().unwrap();
    let sidecar = files_under(dir.path())
        .into_iter()
        .find(|p| p.ends_with(format!("{id}/dicom_source.json")))
        .expect("a DICOM upload keeps dicom_source.json");
    let source: cardiofuse::imaging::DicomSource =
        serde_json::from_slice(&std::fs::read(dir.path().join(sidecar)).unwrap()).unwrap();
    assert_eq!(source.patient_id.as_deref(), Some("FIX-1"));
    assert_eq!(source.instances.len(), 3);
    assert!(
        !format!("{source:?}").contains("FIX-1"),
        "Debug names no patient"
    );

    let zip = fixture::zip_of(&slices);
    let r = app
        .client
        .post(app.url("/v1/studies"))
        .multipart(dicom_form(&[zip], "CT"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 201);
    app.stop().await;
}

#[tokio::test]
async fn nm_upload_whose_dicom_says_ct_is_422_and_leaves_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |_| {}).await;
    let r = app
        .client
        .post(app.url("/v1/studies"))
        .multipart(dicom_form(&fixture::series(3, "2.25.78"), "NM"))
        .send()
        .await
        .unwrap();
    assert_problem(&r, 422);
    let p: Value = r.json().await.unwrap();
    assert!(p["detail"].as_str().unwrap().contains("says CT"), "{p}");
    assert_eq!(stored_files(dir.path()), Vec::<std::path::PathBuf>::new());
    app.stop().await;
}
