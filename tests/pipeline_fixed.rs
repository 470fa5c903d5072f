//! `scanner` and `manual` jobs through the same stages as the automatic ones:
//! the one resampling (`fusion::fuse`), the one `transform.json` record, the
//! one writer and the one `report.json` schema; and the schema file itself.

mod common;

use cardiofuse::cancel::CancelFlag;
use cardiofuse::fusion::transform_record::TransformRecord;
use cardiofuse::imaging::{read_nifti, write_nifti_gz, Geometry, Interpolation, LoadOptions};
use cardiofuse::pipeline::job_report::{report_schema_json, REPORT_SCHEMA_PATH};
use cardiofuse::pipeline::{
    run, JobOptions, JobSpec, MethodName, NoProgress, PipelineError, PipelineOutput,
    PipelineRequest, REPORT_SCHEMA_VERSION,
};
use common::{assert_report_matches_schema, cta_volume, field, linear_volume, spect_volume};
use nalgebra::{Matrix4, Point3, Rotation3, Vector3};
use serde_json::Value;
use std::path::Path;

fn request(dir: &Path, options: JobOptions) -> PipelineRequest {
    let output_dir = dir.join("out");
    std::fs::create_dir_all(&output_dir).unwrap();
    PipelineRequest {
        cta_volume: dir.join("cta.nii.gz"),
        spect_volume: dir.join("spect.nii.gz"),
        options: JobSpec::parse(options).unwrap(),
        output_dir,
        load_options: LoadOptions::default(),
        job_id: "test-job".into(),
    }
}

fn json(dir: &Path, name: &str) -> Value {
    serde_json::from_slice(&std::fs::read(dir.join(name)).unwrap()).unwrap()
}

fn rows(m: &Matrix4<f64>) -> [[f64; 4]; 4] {
    std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
}

fn run_fixed(dir: &Path, options: JobOptions) -> (PipelineRequest, PipelineOutput) {
    write_nifti_gz(&dir.join("cta.nii.gz"), &cta_volume()).unwrap();
    write_nifti_gz(&dir.join("spect.nii.gz"), &spect_volume()).unwrap();
    let req = request(dir, options);
    let out = run(&req, &NoProgress, &CancelFlag::new()).unwrap();
    (req, out)
}

#[test]
fn report_schema_is_committed_and_current() {
    let committed =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join(REPORT_SCHEMA_PATH))
            .expect("openapi/report.schema.json is committed; run `cargo run -- openapi`");
    assert!(
        committed == report_schema_json().unwrap(),
        "openapi/report.schema.json is stale: run `cargo run -- openapi` and commit it"
    );
}

/// Regression: scanner and manual jobs wrote their own transform.json and
/// report.json shapes (a hand-built `spect_to_cta_matrix`/`warnings` form)
/// and resampled through a copy of the resampling; they now go through the
/// automatic jobs' record, schema and writer.
#[test]
fn scanner_and_manual_write_the_shapes_every_method_writes() {
    let dir = tempfile::tempdir().unwrap();
    let (req, out) = run_fixed(
        dir.path(),
        JobOptions {
            method: Some(MethodName::Scanner),
            interpolation: Some(Interpolation::Trilinear),
            ..JobOptions::default()
        },
    );
    let mut names: Vec<&str> = out.artifacts.iter().map(|a| a.name.as_str()).collect();
    names.sort();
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
    let stages: Vec<&str> = out.stage_seconds.iter().map(|(s, _)| s.as_str()).collect();
    assert_eq!(stages, ["load", "transform", "resample", "write"]);
    let png = std::fs::read(req.output_dir.join("fused_preview.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");

    // transform.json is the automatic jobs' record
    let text = std::fs::read(req.output_dir.join("transform.json")).unwrap();
    let record: TransformRecord = serde_json::from_slice(&text).unwrap();
    assert_eq!(record.method, "scanner");
    assert!(record.is_linear && record.coarse_similarity_spect_to_cta.is_none());
    assert!(record.diagnostics.is_none());
    assert_eq!(record.linear_part_spect_to_cta, rows(&Matrix4::identity()));
    let field_record = record.displacement_field_cta_to_spect.unwrap();
    assert_eq!(field_record.file, "displacement.nii.gz");

    let report = json(&req.output_dir, "report.json");
    assert_report_matches_schema(&report);
    assert_eq!(report["schema_version"], REPORT_SCHEMA_VERSION);
    assert_eq!(report["method"], "scanner");
    assert_eq!(report["overlap"]["fraction"], 1.0);
    assert_eq!(report["fusion"]["path"], "Affine");
    for absent in ["coarse_registration", "coarse", "registration", "polar_map"] {
        assert!(report[absent].is_null(), "{absent}: {}", report[absent]);
    }
    assert_eq!(report["models"], serde_json::json!([]));
    assert_eq!(
        report["artifacts"].as_array().unwrap().len(),
        out.artifacts.len()
    );
    let metric = |name: &str| out.metrics.iter().find(|m| m.name == name).map(|m| m.value);
    assert_eq!(metric("fusion.overlap_fraction"), Some(1.0));
    // the identity's field inverts exactly (to the f32 of the field file)
    assert!(metric("fusion.inverse_consistency_max").unwrap() < 1e-3);
    let html = std::fs::read_to_string(req.output_dir.join("report.html")).unwrap();
    assert!(html.contains("data:image/png;base64,") && html.contains("scanner"));
}

/// The manual matrix path against the oracle: values are a linear function
/// of LPS position, so trilinear resampling through any affine map is exact.
#[test]
fn manual_matrix_resampling_matches_the_moved_linear_field_and_compares_with_scanner() {
    let dir = tempfile::tempdir().unwrap();
    let spect_g = Geometry::new(
        [24, 22, 20],
        [4.0, 4.0, 4.0],
        [-40.0, -45.0, -35.0],
        *Rotation3::from_euler_angles(0.1, 0.05, -0.2).matrix(),
    )
    .unwrap();
    let cta_g =
        Geometry::axis_aligned([20, 18, 17], [2.5, 2.5, 3.0], [-20.0, -20.0, -15.0]).unwrap();
    write_nifti_gz(&dir.path().join("spect.nii.gz"), &linear_volume(spect_g)).unwrap();
    write_nifti_gz(
        &dir.path().join("cta.nii.gz"),
        &linear_volume(cta_g.clone()),
    )
    .unwrap();
    // SPECT→CTA: rotate a little, shift 3 mm
    let r = Rotation3::from_scaled_axis(Vector3::new(0.0, 0.0, 0.1));
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
    m[(0, 3)] = 3.0;
    let req = request(
        dir.path(),
        JobOptions {
            method: Some(MethodName::Manual),
            spect_to_cta_matrix: Some(rows(&m)),
            compare_methods: vec![MethodName::Scanner],
            interpolation: Some(Interpolation::Trilinear),
            ..JobOptions::default()
        },
    );
    run(&req, &NoProgress, &CancelFlag::new()).unwrap();
    let fused = read_nifti(
        &req.output_dir.join("spect_on_cta.nii.gz"),
        &LoadOptions::default(),
    )
    .unwrap();
    let inv = m.try_inverse().unwrap();
    let mut checked = 0;
    for k in 0..cta_g.dims[2] {
        for j in 0..cta_g.dims[1] {
            for i in 0..cta_g.dims[0] {
                let v = *fused.at(i, j, k) as f64;
                let x = cta_g.index_to_point(&Point3::new(i as f64, j as f64, k as f64));
                let p = inv.transform_point(&x);
                // voxels outside the SPECT field of view are 0; the field is ≥ 50 inside
                if v == 0.0 {
                    continue;
                }
                assert!(
                    (v - field(&p)).abs() < 1e-3,
                    "{v} vs {} at {i},{j},{k}",
                    field(&p)
                );
                checked += 1;
            }
        }
    }
    assert!(checked > cta_g.voxel_count() / 2, "{checked}");

    let record: TransformRecord =
        serde_json::from_value(json(&req.output_dir, "transform.json")).unwrap();
    assert_eq!(record.method, "manual");
    assert_eq!(record.linear_part_spect_to_cta, rows(&m));
    let back = record.linear_part_cta_to_spect;
    assert!((0..4).all(|r| (0..4).all(|c| (back[r][c] - inv[(r, c)]).abs() < 1e-12)));
    let report = json(&req.output_dir, "report.json");
    assert_report_matches_schema(&report);
    let cmp = &report["comparisons"][0];
    assert_eq!(cmp["method"], "scanner");
    assert_eq!(cmp["probes"], 9);
    assert_eq!(
        cmp["spect_to_cta_matrix"],
        serde_json::json!(rows(&Matrix4::identity()))
    );
    assert!(cmp["max_difference_mm"].as_f64().unwrap() >= 3.0);
}

#[test]
fn a_raised_cancel_flag_stops_a_fixed_job() {
    let dir = tempfile::tempdir().unwrap();
    write_nifti_gz(&dir.path().join("cta.nii.gz"), &cta_volume()).unwrap();
    write_nifti_gz(&dir.path().join("spect.nii.gz"), &spect_volume()).unwrap();
    let req = request(
        dir.path(),
        JobOptions {
            method: Some(MethodName::Scanner),
            ..JobOptions::default()
        },
    );
    let cancel = CancelFlag::new();
    cancel.cancel();
    let r = run(&req, &NoProgress, &cancel);
    assert!(matches!(r, Err(PipelineError::Cancelled)), "{r:?}");
}
