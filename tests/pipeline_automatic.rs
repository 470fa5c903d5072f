//! The automatic pipeline end to end on a phantom the models never saw:
//! NIfTI files in → U-Net segmentation through ONNX Runtime → landmarks →
//! coarse → fine registration → fusion → every artifact, scored against the
//! phantom's truth.

mod common;
mod segmentation_support;

use cardiofuse::cancel::CancelFlag;
use cardiofuse::imaging::{read_nifti, write_nifti_gz, LoadOptions};
use cardiofuse::phantom::{self, PhantomConfig, Preset};
use cardiofuse::pipeline::{
    run_with, JobOptions, JobSpec, MethodName, NoProgress, PipelineError, PipelineOutput,
    PipelineRequest, SegmentationModels,
};
use cardiofuse::segmentation::{ModelPool, ModelsConfig, OrtRuntime};
use segmentation_support::{model_dir, ort_library};
use std::path::Path;
use std::sync::Arc;

fn models(lib: std::path::PathBuf) -> SegmentationModels {
    let cfg = ModelsConfig {
        ort_dylib_path: Some(lib),
        cta_card: model_dir().join("cta_unet.json"),
        spect_card: model_dir().join("spect_unet.json"),
        intra_threads: 2,
        sessions: 1,
        batch_size: 16,
    };
    let runtime = OrtRuntime::load(cfg.ort_dylib_path.as_deref()).unwrap();
    SegmentationModels::Loaded(Arc::new(ModelPool::load(&runtime, &cfg).unwrap()))
}

/// Writes a small phantom (cohort seed 3: not in the training cohort) and
/// returns its truth.
fn write_phantom(dir: &Path, seed: u64) -> phantom::Truth {
    let p = phantom::generate(&PhantomConfig::preset(Preset::Small, seed)).unwrap();
    write_nifti_gz(&dir.join("cta.nii.gz"), &p.cta).unwrap();
    write_nifti_gz(&dir.join("spect.nii.gz"), &p.spect).unwrap();
    p.truth
}

fn request(dir: &Path, options: JobOptions, out: &str) -> PipelineRequest {
    let output_dir = dir.join(out);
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

fn metric(out: &PipelineOutput, name: &str) -> f64 {
    out.metrics
        .iter()
        .find(|m| m.name == name)
        .unwrap_or_else(|| {
            panic!(
                "no metric {name}; have {:?}",
                out.metrics.iter().map(|m| &m.name).collect::<Vec<_>>()
            )
        })
        .value
}

#[test]
fn bcpd_job_on_an_unseen_phantom_writes_every_artifact_and_meets_the_truth() {
    let Some(lib) = ort_library() else { return };
    let models = models(lib);
    let dir = tempfile::tempdir().unwrap();
    let truth = write_phantom(dir.path(), phantom::cohort_case_seed(3, 1));
    let options = JobOptions {
        method: Some(MethodName::BcpdPlusPlus),
        compare_methods: vec![MethodName::Icp],
        truth: Some(Box::new(truth.clone())),
        ..JobOptions::default()
    };
    let req = request(dir.path(), options, "out");
    let out = run_with(&req, &models, &NoProgress, &CancelFlag::new()).unwrap();

    let names: Vec<&str> = out.artifacts.iter().map(|a| a.name.as_str()).collect();
    for expected in [
        "spect_on_cta.nii.gz",
        "displacement.nii.gz",
        "transform.json",
        "transform.tfm",
        "cta_labels.nii.gz",
        "spect_labels.nii.gz",
        "cta_lv_epi.ply",
        "cta_rv_epi.ply",
        "spect_lv_epi.ply",
        "spect_lv_epi_registered.ply",
        "landmarks.ply",
        "landmarks.json",
        "landmarks_debug.png",
        "fused_preview.png",
        "polar_map.png",
        "polar_map.dcm",
        "registration.dcm",
        "deformable_registration.dcm",
        "spect_on_cta.dcm",
        "fused_preview.dcm",
        "polar_map.json",
        "report.html",
        "report.json",
    ] {
        assert!(
            names.contains(&expected),
            "{expected} missing from {names:?}"
        );
        let len = std::fs::metadata(req.output_dir.join(expected))
            .unwrap()
            .len();
        assert!(len > 0, "{expected} is empty");
    }
    let stages: Vec<&str> = out.stage_seconds.iter().map(|(s, _)| s.as_str()).collect();
    assert_eq!(
        stages,
        [
            "load",
            "segment",
            "surfaces",
            "landmarks",
            "coarse",
            "register",
            "compare",
            "resample",
            "write"
        ]
    );

    // the fused volume lies on the CTA grid
    let fused = read_nifti(
        &req.output_dir.join("spect_on_cta.nii.gz"),
        &LoadOptions::default(),
    )
    .unwrap();
    assert_eq!(fused.geometry.dims, truth.cta_geometry.dims);
    assert!((fused.geometry.index_to_world() - truth.cta_geometry.index_to_world()).amax() < 1e-3);
    let labels = read_nifti(
        &req.output_dir.join("cta_labels.nii.gz"),
        &LoadOptions::default(),
    )
    .unwrap();
    assert_eq!(labels.geometry.dims, truth.cta_geometry.dims);

    // against the truth: a whole-chain result, not a coarse one
    let ae = metric(&out, "registration.truth_ae");
    let gce = metric(&out, "registration.truth_gce");
    let tre = metric(&out, "registration.truth_mpe_correspondence");
    let mpe = metric(&out, "registration.truth_mpe");
    eprintln!("bcpd++: AE {ae:.2}° GCE {gce:.2} mm MPE {mpe:.2} mm correspondence {tre:.2} mm");
    for m in out
        .metrics
        .iter()
        .filter(|m| m.name.contains("truth") || m.name.starts_with("stage."))
    {
        eprintln!("  {} = {:.3} {}", m.name, m.value, m.unit);
    }
    // the whole chain against the truth (figures for this case in docs/evaluation.md)
    assert!(ae < 10.0, "apex angle {ae}°");
    assert!(gce < 8.0, "groove centre error {gce} mm");
    assert!(mpe < 2.5, "MPE {mpe} mm");
    // to the surface: never more than to its nearest sample
    let mpe_surface = metric(&out, "registration.truth_mpe_surface");
    assert!(
        mpe_surface <= mpe + 1e-12,
        "MPE to the surface {mpe_surface} mm"
    );
    assert!(
        mpe < metric(&out, "coarse.truth_mpe"),
        "fine registration did not improve on the coarse MPE"
    );
    assert!(tre < 20.0, "correspondence error {tre} mm");
    assert!(metric(&out, "compare.icp.truth_ae").is_finite());
    // the roll-sensitive figures, for the job and for the coarse stage alone
    for name in ["registration", "coarse"] {
        let seg = metric(&out, &format!("{name}.truth_segment_agreement"));
        let ter = metric(&out, &format!("{name}.truth_territory_agreement"));
        assert!(
            (0.0..=1.0).contains(&seg) && seg <= ter,
            "{name}: {seg} {ter}"
        );
        assert!(metric(&out, &format!("{name}.truth_voxel_error")) >= 0.0);
    }
    assert!(metric(&out, "fusion.overlap_fraction") > 0.0);

    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(req.output_dir.join("report.json")).unwrap())
            .unwrap();
    common::assert_report_matches_schema(&report);
    eprintln!("fusion: {}", report["fusion"]);
    eprintln!("registration: {}", report["registration"]["diagnostics"]);
    assert_eq!(report["method"], "bcpd++");
    assert_eq!(report["models"].as_array().unwrap().len(), 2);
    assert_eq!(report["comparisons"][0]["method"], "icp");
    // QA without ground truth: a verdict, its reasons and the signals
    let review = out
        .review
        .as_ref()
        .expect("automatic jobs carry a QA verdict");
    eprintln!("QA: {review:?}");
    assert_eq!(report["needs_review"], review.needs_review);
    assert_eq!(
        report["review_reasons"].as_array().unwrap().len(),
        review.review_reasons.len()
    );
    assert!(report["confidence"]["surface_residual_mean_mm"].is_f64());
    assert!(report["confidence"]["coarse_fine_difference_mm"].is_f64());
    assert!(report["confidence"]["methods_difference_mm"].is_f64());
    assert_eq!(
        report["confidence"]["roll"]["angles_deg"]
            .as_array()
            .unwrap()
            .len(),
        cardiofuse::pipeline::qa::ROLL_ANGLES_DEG.len()
    );
    let html = std::fs::read_to_string(req.output_dir.join("report.html")).unwrap();
    assert!(html.contains("data:image/png;base64,") && html.contains("cta-lv-rv-unet"));
    assert!(html.find("id=\"review\"") < html.find("<h2>Pictures</h2>"));
}

#[test]
fn without_coarse_the_fine_method_starts_from_world_positions_and_says_so() {
    let Some(lib) = ort_library() else { return };
    let models = models(lib);
    let dir = tempfile::tempdir().unwrap();
    let truth = write_phantom(dir.path(), phantom::cohort_case_seed(3, 0));
    let with = JobOptions {
        method: Some(MethodName::Icp),
        truth: Some(Box::new(truth.clone())),
        interpolation: Some(cardiofuse::imaging::Interpolation::Trilinear),
        ..JobOptions::default()
    };
    let without = JobOptions {
        coarse_registration: Some(false),
        ..with.clone()
    };
    let a = run_with(
        &request(dir.path(), with, "a"),
        &models,
        &NoProgress,
        &CancelFlag::new(),
    )
    .unwrap();
    let b = run_with(
        &request(dir.path(), without, "b"),
        &models,
        &NoProgress,
        &CancelFlag::new(),
    )
    .unwrap();
    assert!(!b.stage_seconds.iter().any(|(s, _)| s == "coarse"));
    // nothing fixed the roll: the job says so
    let review = b.review.as_ref().unwrap();
    assert!(review.needs_review);
    assert!(review
        .review_reasons
        .contains(&cardiofuse::pipeline::qa::ReviewReason::CoarseStageOff));
    assert!(!b.artifacts.iter().any(|f| f.name == "landmarks.ply"));
    for out in ["a", "b"] {
        let text = std::fs::read(dir.path().join(out).join("report.json")).unwrap();
        common::assert_report_matches_schema(&serde_json::from_slice(&text).unwrap());
    }
    let ae_with = metric(&a, "registration.truth_ae");
    let ae_without = metric(&b, "registration.truth_ae");
    eprintln!("icp AE with coarse {ae_with:.1}°, without {ae_without:.1}°");
    assert!(ae_with < ae_without, "{ae_with} vs {ae_without}");
}

#[test]
fn automatic_methods_without_models_fail_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let req = request(dir.path(), JobOptions::default(), "out");
    let err = run_with(
        &req,
        &SegmentationModels::Unavailable("ORT_DYLIB_PATH points nowhere".into()),
        &NoProgress,
        &CancelFlag::new(),
    )
    .unwrap_err();
    assert!(matches!(err, PipelineError::ModelsUnavailable(_)), "{err}");
    assert!(err.to_string().contains("ORT_DYLIB_PATH points nowhere"));
}
