//! Shared harness of the service integration tests: a real server on port 0
//! with its own temporary data directory, a reqwest client, and small NIfTI
//! studies written by the imaging writer.
#![allow(dead_code)]

use cardiofuse::config::Config;
use cardiofuse::imaging::{write_nifti_gz, Geometry, Volume};
use cardiofuse::jobs::JobRunner;
use cardiofuse::service::{Application, ShutdownHandle};
use nalgebra::Point3;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// A running server.
pub struct TestApp {
    /// `http://127.0.0.1:PORT`.
    pub base: String,
    /// Client without TLS.
    pub client: reqwest::Client,
    /// The data directory (kept alive by `_dir` when owned).
    pub data_dir: PathBuf,
    handle: ShutdownHandle,
    join: tokio::task::JoinHandle<std::io::Result<()>>,
}

/// Test defaults: fast leases, fast polling, short grace.
pub fn test_config(data_dir: &Path) -> Config {
    let mut c = Config::with_data_dir(data_dir, "127.0.0.1:0".parse().unwrap());
    c.compute_threads = 2;
    c.lease_ms = 2_000;
    c.heartbeat_ms = 200;
    c.poll_ms = 50;
    c.retry_backoff_ms = 20;
    c.retry_backoff_max_ms = 100;
    c.shutdown_grace_ms = 2_000;
    c.min_free_disk_bytes = 0;
    c
}

impl TestApp {
    /// Starts a server on `data_dir` with `edit` applied to the test config.
    pub async fn start_in(data_dir: &Path, edit: impl FnOnce(&mut Config)) -> Self {
        Self::start_with(data_dir, edit, None).await
    }

    /// As [`TestApp::start_in`] with another job runner.
    pub async fn start_with(
        data_dir: &Path,
        edit: impl FnOnce(&mut Config),
        runner: Option<Arc<dyn JobRunner>>,
    ) -> Self {
        let mut cfg = test_config(data_dir);
        edit(&mut cfg);
        let app = match runner {
            Some(r) => Application::build_with_runner(cfg, r).await,
            None => Application::build(cfg).await,
        }
        .expect("app builds");
        let base = format!("http://127.0.0.1:{}", app.port());
        let handle = app.shutdown_handle();
        let join = tokio::spawn(app.run_until_stopped());
        TestApp {
            base,
            client: reqwest::Client::new(),
            data_dir: data_dir.to_path_buf(),
            handle,
            join,
        }
    }

    /// Graceful shutdown, awaited.
    pub async fn stop(self) {
        self.handle.shutdown();
        tokio::time::timeout(Duration::from_secs(30), self.join)
            .await
            .expect("shutdown within 30 s")
            .expect("server task")
            .expect("server ran");
    }

    /// `base + path`.
    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// GET returning status and JSON body (Null when not JSON).
    pub async fn get_json(&self, path: &str) -> (u16, Value) {
        let r = self.client.get(self.url(path)).send().await.unwrap();
        let status = r.status().as_u16();
        (status, r.json().await.unwrap_or(Value::Null))
    }

    /// Uploads one file part as a study.
    pub async fn upload(
        &self,
        bytes: Vec<u8>,
        modality: &str,
        file_name: &str,
    ) -> reqwest::Response {
        let form = reqwest::multipart::Form::new()
            .text("modality", modality.to_owned())
            .part(
                "file",
                reqwest::multipart::Part::bytes(bytes).file_name(file_name.to_owned()),
            );
        self.client
            .post(self.url("/v1/studies"))
            .multipart(form)
            .send()
            .await
            .unwrap()
    }

    /// Uploads and returns the study id.
    pub async fn upload_ok(&self, bytes: Vec<u8>, modality: &str) -> String {
        let r = self.upload(bytes, modality, "study.nii.gz").await;
        assert_eq!(r.status().as_u16(), 201);
        let v: Value = r.json().await.unwrap();
        v["id"].as_str().unwrap().to_owned()
    }

    /// A CTA and a SPECT study sharing world space; returns (cta id, spect id).
    pub async fn upload_pair(&self) -> (String, String) {
        let cta = self.upload_ok(nifti_gz(&cta_volume()), "CT").await;
        let spect = self.upload_ok(nifti_gz(&spect_volume()), "NM").await;
        (cta, spect)
    }

    /// POSTs a job body; returns the response.
    pub async fn submit(&self, body: &Value, key: Option<&str>) -> reqwest::Response {
        let mut req = self.client.post(self.url("/v1/jobs")).json(body);
        if let Some(k) = key {
            req = req.header("Idempotency-Key", k);
        }
        req.send().await.unwrap()
    }

    /// Submits and returns the job id (asserting 202).
    pub async fn submit_ok(&self, body: &Value) -> String {
        let r = self.submit(body, None).await;
        assert_eq!(r.status().as_u16(), 202);
        let v: Value = r.json().await.unwrap();
        v["id"].as_str().unwrap().to_owned()
    }

    /// Polls a job until `done(job)` or the timeout; returns the last job body.
    pub async fn wait_for(
        &self,
        job: &str,
        timeout: Duration,
        done: impl Fn(&Value) -> bool,
    ) -> Value {
        let start = Instant::now();
        loop {
            let (status, v) = self.get_json(&format!("/v1/jobs/{job}")).await;
            assert_eq!(status, 200, "{v}");
            if done(&v) {
                return v;
            }
            assert!(start.elapsed() < timeout, "timed out waiting; last: {v:#}");
            tokio::time::sleep(Duration::from_millis(25)).await;
        }
    }

    /// Waits until the job is in `state`.
    pub async fn wait_for_state(&self, job: &str, state: &str) -> Value {
        self.wait_for(job, Duration::from_secs(30), |v| v["state"] == state)
            .await
    }
}

/// Job body for the scanner method.
pub fn scanner_job(cta: &str, spect: &str) -> Value {
    // trilinear: exact on the linear test field (the default cubic B-spline is
    // exact only away from the volume's edges)
    serde_json::json!({"cta_study_id": cta, "spect_study_id": spect, "method": "scanner", "interpolation": "trilinear"})
}

/// Value of the test studies at an LPS point: linear, so trilinear resampling is exact.
pub fn field(p: &Point3<f64>) -> f64 {
    100.0 + 0.5 * p.x - 0.25 * p.y + 0.75 * p.z
}

/// A volume whose voxels hold [`field`] at their centres.
pub fn linear_volume(g: Geometry) -> Volume<f32> {
    let mut data = Vec::with_capacity(g.voxel_count());
    for k in 0..g.dims[2] {
        for j in 0..g.dims[1] {
            for i in 0..g.dims[0] {
                data.push(
                    field(&g.index_to_point(&Point3::new(i as f64, j as f64, k as f64))) as f32,
                );
            }
        }
    }
    Volume::new(g, data).unwrap()
}

/// A small CTA-like grid (fine spacing). Its values (HU-like, unlike [`field`])
/// make a result that copied the CTA instead of resampling the SPECT fail.
pub fn cta_volume() -> Volume<f32> {
    let g = Geometry::axis_aligned([24, 20, 16], [2.0, 2.0, 2.5], [-24.0, -20.0, -20.0]).unwrap();
    let data = (0..g.voxel_count())
        .map(|n| -1000.0 + (n % 97) as f32)
        .collect();
    Volume::new(g, data).unwrap()
}

/// A small SPECT-like grid (coarse, larger field of view).
pub fn spect_volume() -> Volume<f32> {
    linear_volume(
        Geometry::axis_aligned([16, 16, 14], [4.5, 4.5, 4.5], [-36.0, -36.0, -30.0]).unwrap(),
    )
}

/// A volume encoded by the imaging writer as `.nii.gz` bytes.
pub fn nifti_gz(v: &Volume<f32>) -> Vec<u8> {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("v.nii.gz");
    write_nifti_gz(&p, v).unwrap();
    std::fs::read(p).unwrap()
}

/// The same volume as uncompressed `.nii` bytes.
pub fn nifti_plain(v: &Volume<f32>) -> Vec<u8> {
    use std::io::Read;
    let gz = nifti_gz(v);
    let mut out = Vec::new();
    flate2::read::GzDecoder::new(&gz[..])
        .read_to_end(&mut out)
        .unwrap();
    out
}

/// Lower-case hex SHA-256.
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    hex::encode(sha2::Sha256::digest(bytes))
}

/// Files under a directory, recursively (relative paths).
pub fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(rd) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in rd.flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push(p.strip_prefix(dir).unwrap().to_path_buf());
            }
        }
    }
    out.sort();
    out
}

/// Checks a job's `report.json` against the committed `openapi/report.schema.json`
/// (a drift test holds that file equal to the one the code generates).
pub fn assert_report_matches_schema(report: &Value) {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/openapi/report.schema.json");
    let schema: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let validator = jsonschema::validator_for(&schema).unwrap();
    let errors: Vec<String> = validator
        .iter_errors(report)
        .map(|e| format!("{e} (at {})", e.instance_path()))
        .collect();
    assert!(
        errors.is_empty(),
        "report.json does not match openapi/report.schema.json:\n{}",
        errors.join("\n")
    );
}
