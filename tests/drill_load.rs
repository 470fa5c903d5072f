//! Load drill: 100 concurrent uploads of distinct studies, none lost or
//! corrupted (each stored volume's sha256 is recomputed from its download and
//! compared with the one recorded, and every upload's own digest with the
//! bytes sent); then GET /v1/jobs/{id} from 32 concurrent clients for two
//! seconds while a job runs, printing the rate and latency percentiles. The
//! figures are printed, not asserted (they depend on the machine).

mod common;

use cardiofuse::cancel::CancelFlag;
use cardiofuse::imaging::{Geometry, Volume};
use cardiofuse::jobs::JobRunner;
use cardiofuse::pipeline::{PipelineError, PipelineOutput, PipelineRequest, Progress};
use common::*;
use serde_json::Value;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Runs until cancelled, reporting progress (a job that is "running").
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

fn distinct_volume(seed: usize) -> Vec<u8> {
    let g = Geometry::axis_aligned([16, 16, 12], [2.0, 2.0, 2.0], [0.0, 0.0, 0.0]).unwrap();
    let data = (0..g.voxel_count())
        .map(|n| (n * 31 + seed * 7919) as f32 % 1000.0)
        .collect();
    nifti_gz(&Volume::new(g, data).unwrap())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn concurrent_uploads_are_all_stored_intact_and_job_reads_keep_up() {
    let dir = tempfile::tempdir().unwrap();
    let app = TestApp::start_with(
        dir.path(),
        |c| {
            c.decode_slots = 8;
            c.max_decompressed_bytes = 64 << 20;
            c.max_voxels = 1 << 20;
        },
        Some(Arc::new(UntilCancelled)),
    )
    .await;
    let server = &app;
    let bodies: Vec<Vec<u8>> = (0..100).map(distinct_volume).collect();
    let started = Instant::now();
    let results = futures_util::future::join_all(bodies.iter().map(|b| async move {
        loop {
            let r = server.upload(b.clone(), "CT", "v.nii.gz").await;
            match r.status().as_u16() {
                201 => return r.json::<Value>().await.unwrap(),
                // a full decode gate asks the client to retry
                503 => tokio::time::sleep(Duration::from_millis(20)).await,
                s => panic!("upload answered {s}"),
            }
        }
    }))
    .await;
    let upload_s = started.elapsed().as_secs_f64();
    for (sent, study) in bodies.iter().zip(&results) {
        assert_eq!(study["sha256"], sha256_hex(sent), "the upload digest");
        let id = study["id"].as_str().unwrap();
        let r = app
            .client
            .get(app.url(&format!("/v1/studies/{id}/volume")))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        assert_eq!(
            sha256_hex(&r.bytes().await.unwrap()),
            study["volume"]["sha256"].as_str().unwrap()
        );
    }
    let (_, list) = app.get_json("/v1/studies?limit=200").await;
    assert_eq!(list["items"].as_array().unwrap().len(), 100);
    let upload_count = results.len();
    assert_eq!(upload_count, 100);

    let (cta, spect) = app.upload_pair().await;
    let id = app.submit_ok(&scanner_job(&cta, &spect)).await;
    app.wait_for_state(&id, "running").await;
    let url = app.url(&format!("/v1/jobs/{id}"));
    let until = Instant::now() + Duration::from_secs(2);
    let per_client = futures_util::future::join_all((0..32).map(|_| {
        let url = url.clone();
        async move {
            let mut lat = Vec::new();
            while Instant::now() < until {
                let t = Instant::now();
                let r = server.client.get(&url).send().await.unwrap();
                assert_eq!(r.status(), 200);
                r.bytes().await.unwrap();
                lat.push(t.elapsed().as_secs_f64() * 1e3);
            }
            lat
        }
    }))
    .await;
    let mut lat: Vec<f64> = per_client.into_iter().flatten().collect();
    lat.sort_by(f64::total_cmp);
    let pct = |p: f64| lat[((lat.len() as f64 - 1.0) * p).round() as usize];
    eprintln!(
        "load drill: 100 concurrent uploads stored intact in {upload_s:.2} s; \
         GET /v1/jobs/{{id}} while a job runs: {} requests in 2 s = {:.0}/s, \
         p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms (32 clients)",
        lat.len(),
        lat.len() as f64 / 2.0,
        pct(0.5),
        pct(0.99),
        lat[lat.len() - 1]
    );
    app.stop().await;
}
