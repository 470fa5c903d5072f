//! An automatic job through the real server: phantom NIfTI uploads, the
//! committed U-Nets through ONNX Runtime, BCPD++ with an ICP comparison, the
//! truth metrics in the job, every artifact downloadable.

mod common;
mod segmentation_support;

use cardiofuse::imaging::write_nifti_gz;
use cardiofuse::phantom::{self, PhantomConfig, Preset};
use common::*;
use serde_json::{json, Value};
use std::time::Duration;

fn nifti_bytes(v: &cardiofuse::imaging::Volume<f32>) -> Vec<u8> {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("v.nii.gz");
    write_nifti_gz(&p, v).unwrap();
    std::fs::read(p).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bcpd_job_on_phantom_uploads_reports_truth_metrics_and_every_artifact() {
    let Some(lib) = segmentation_support::ort_library() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |c| {
        c.ort_dylib_path = Some(lib);
        c.cta_model_card = segmentation_support::model_dir().join("cta_unet.json");
        c.spect_model_card = segmentation_support::model_dir().join("spect_unet.json");
    })
    .await;
    let (status, ready) = app.get_json("/readyz").await;
    assert_eq!(status, 200, "{ready:#}");
    let models = ready["checks"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["name"] == "models")
        .unwrap();
    assert!(
        models["detail"]
            .as_str()
            .unwrap()
            .contains("cta-lv-rv-unet"),
        "{models}"
    );

    let p = phantom::generate(&PhantomConfig::preset(
        Preset::Small,
        phantom::cohort_case_seed(3, 2),
    ))
    .unwrap();
    let cta = app.upload_ok(nifti_bytes(&p.cta), "CT").await;
    let spect = app.upload_ok(nifti_bytes(&p.spect), "NM").await;
    let truth: Value = serde_json::to_value(&p.truth).unwrap();
    let body = json!({
        "cta_study_id": cta, "spect_study_id": spect,
        "compare_methods": ["icp"],
        "truth": truth,
    });
    let job = app.submit_ok(&body).await;
    let done = app
        .wait_for(&job, Duration::from_secs(600), |v| {
            v["state"] == "succeeded" || v["state"] == "failed"
        })
        .await;
    assert_eq!(done["state"], "succeeded", "{done:#}");
    let metrics = done["metrics"].as_array().unwrap();
    let value = |name: &str| {
        metrics
            .iter()
            .find(|m| m["name"] == name)
            .unwrap_or_else(|| panic!("no {name} in {metrics:?}"))["value"]
            .as_f64()
            .unwrap()
    };
    assert!(value("registration.truth_ae") < 15.0);
    assert!(value("compare.icp.truth_gce").is_finite());
    assert!(value("stage.segment.wall_time") > 0.0);
    // the job resource carries the QA verdict (stored in the jobs.review column)
    assert!(done["needs_review"].is_boolean(), "{done:#}");
    assert!(done["review_reasons"].is_array(), "{done:#}");
    assert!(
        done["confidence"]["roll"]["agreement"].is_array(),
        "{done:#}"
    );
    assert_eq!(
        done["needs_review"].as_bool().unwrap(),
        !done["review_reasons"].as_array().unwrap().is_empty()
    );
    let r = app.client.get(app.url("/metrics")).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let prom = r.text().await.unwrap();
    assert!(
        prom.contains("cardiofuse_jobs_flagged_total{reason=\"roll_off_peak\"}"),
        "{prom}"
    );
    assert!(
        prom.contains("cardiofuse_jobs_assessed_total{needs_review="),
        "{prom}"
    );

    let (status, list) = app.get_json(&format!("/v1/jobs/{job}/artifacts")).await;
    assert_eq!(status, 200);
    let names: Vec<String> = list["items"]
        .as_array()
        .or(list.as_array())
        .unwrap()
        .iter()
        .map(|a| a["name"].as_str().unwrap().to_owned())
        .collect();
    for n in [
        "spect_on_cta.nii.gz",
        "displacement.nii.gz",
        "transform.tfm",
        "polar_map.png",
        "report.html",
    ] {
        assert!(names.iter().any(|x| x == n), "{n} not in {names:?}");
    }
    let tfm = app
        .client
        .get(app.url(&format!("/v1/jobs/{job}/artifacts/transform.tfm")))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(tfm.contains("AffineTransform_double_3_3"), "{tfm}");
    app.stop().await;
}

#[tokio::test]
async fn automatic_job_is_refused_with_503_when_the_models_cannot_load() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_in(dir.path(), |c| {
        c.ort_dylib_path = Some("/nonexistent/libonnxruntime.so".into());
    })
    .await;
    let (status, ready) = app.get_json("/readyz").await;
    assert_eq!(status, 503, "{ready:#}");
    let (cta, spect) = app.upload_pair().await;
    let r = app
        .submit(
            &json!({"cta_study_id": cta, "spect_study_id": spect, "method": "bcpd++"}),
            None,
        )
        .await;
    assert_eq!(r.status().as_u16(), 503);
    let problem: Value = r.json().await.unwrap();
    let detail = problem["detail"].as_str().unwrap();
    assert!(detail.contains("not loaded"), "{problem}");
    // the body is public: it says what is missing, not where the server's files are
    assert!(!detail.contains("/nonexistent"), "{problem}");
    // the methods that need no models still run
    let job = app.submit_ok(&scanner_job(&cta, &spect)).await;
    app.wait_for_state(&job, "succeeded").await;
    app.stop().await;
}
