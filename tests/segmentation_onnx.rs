//! The committed U-Nets run through the real ONNX Runtime on phantoms the models
//! never saw (cohort seed 3; training used seed 1), and their labels agree with the
//! phantom's truth.

mod segmentation_support;

use cardiofuse::phantom::Preset;
use cardiofuse::segmentation::card::{sha256_hex, CardError};
use cardiofuse::segmentation::dataset::LabelledCase;
use cardiofuse::segmentation::evaluate::dice;
use cardiofuse::segmentation::{
    segment_cta, segment_spect, ModelPool, Models, ModelsConfig, OrtRuntime, RuntimeError,
    SegmentOptions, CTA_LV_LABEL, CTA_RV_LABEL, SPECT_LV_LABEL,
};
use segmentation_support::{model_dir, ort_library};

fn config(library: std::path::PathBuf) -> ModelsConfig {
    ModelsConfig {
        ort_dylib_path: Some(library),
        cta_card: model_dir().join("cta_unet.json"),
        spect_card: model_dir().join("spect_unet.json"),
        intra_threads: 1,
        sessions: 2,
        batch_size: 16,
    }
}

#[test]
fn committed_models_segment_an_unseen_small_phantom_through_onnx_runtime() {
    let Some(lib) = ort_library() else { return };
    let cfg = config(lib);
    let runtime = OrtRuntime::load(cfg.ort_dylib_path.as_deref()).unwrap();
    let mut models = Models::load(&runtime, &cfg).unwrap();
    let case = LabelledCase::generate(Preset::Small, 3, 0).unwrap();
    let options = SegmentOptions::default();

    let cta = segment_cta(&case.cta, &mut models, &options).unwrap();
    let lv = dice(&cta.labels.data, &case.cta_labels.data, CTA_LV_LABEL).unwrap();
    let rv = dice(&cta.labels.data, &case.cta_labels.data, CTA_RV_LABEL).unwrap();
    assert!(lv > 0.90, "CTA LV Dice {lv}");
    assert!(rv > 0.75, "CTA RV Dice {rv}");
    assert!(!cta.lv_surface.is_empty() && cta.lv_surface.len() <= options.surface.target_points);
    assert_eq!(
        cta.labels.geometry, case.cta.geometry,
        "labels on the CTA's own grid"
    );

    let spect = segment_spect(&case.spect, &mut models, &options).unwrap();
    let myo = dice(&spect.labels.data, &case.spect_labels.data, SPECT_LV_LABEL).unwrap();
    assert!(myo > 0.70, "SPECT LV myocardium Dice {myo}");
    assert_eq!(spect.labels.geometry, case.spect.geometry);
    assert!(spect.lv_surface.len() > 200);
}

#[test]
fn tampered_model_file_is_refused_at_load() {
    let Some(lib) = ort_library() else { return };
    let runtime = OrtRuntime::load(Some(&lib)).unwrap();
    let dir = tempfile::tempdir().unwrap();
    for f in ["spect_unet.json", "spect_unet.onnx"] {
        std::fs::copy(model_dir().join(f), dir.path().join(f)).unwrap();
    }
    let model = dir.path().join("spect_unet.onnx");
    let mut bytes = std::fs::read(&model).unwrap();
    let n = bytes.len();
    bytes[n / 2] ^= 0xff;
    std::fs::write(&model, &bytes).unwrap();
    match runtime.load_model(&dir.path().join("spect_unet.json"), 1) {
        Err(RuntimeError::Card(CardError::ChecksumMismatch { actual, .. })) => {
            assert_eq!(actual, sha256_hex(&bytes))
        }
        other => panic!("expected a checksum mismatch, got {other:?}"),
    }
}

#[test]
fn pool_lends_independent_sessions_to_concurrent_workers() {
    let Some(lib) = ort_library() else { return };
    let cfg = config(lib);
    let runtime = OrtRuntime::load(cfg.ort_dylib_path.as_deref()).unwrap();
    let pool = ModelPool::load(&runtime, &cfg).unwrap();
    let names: Vec<String> = pool.versions().iter().map(|v| v.name.clone()).collect();
    assert_eq!(names, ["cta-lv-rv-unet", "spect-polar-lv-unet"]);
    let case = LabelledCase::generate(Preset::Small, 3, 1).unwrap();
    let results: Vec<usize> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..2)
            .map(|_| {
                s.spawn(|| {
                    let mut models = pool.checkout();
                    let seg = segment_spect(&case.spect, &mut models, &SegmentOptions::default())
                        .unwrap();
                    seg.labels
                        .data
                        .iter()
                        .filter(|&&l| l == SPECT_LV_LABEL)
                        .count()
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    // same input, same model: both workers agree exactly
    assert_eq!(results[0], results[1]);
    assert!(results[0] > 0);
}

/// Issue 15: clinical-family SPECT (oblique short-axis and transaxial grids, hot
/// foci, liver) through the real finder and the committed U-Net. Cases 5 and 2
/// of clinical cohort seed 731 (small preset), a short-axis and a transaxial study.
#[test]
fn clinical_family_spect_is_found_and_segmented_through_onnx_runtime() {
    use cardiofuse::phantom::{cohort_case_seed, generate, Family, PhantomConfig};
    let Some(lib) = ort_library() else { return };
    let cfg = config(lib);
    let runtime = OrtRuntime::load(cfg.ort_dylib_path.as_deref()).unwrap();
    let mut models = Models::load(&runtime, &cfg).unwrap();
    for index in [5, 2] {
        let seed = cohort_case_seed(731, index);
        let p = generate(&PhantomConfig::family_preset(
            Family::Clinical,
            Preset::Small,
            seed,
        ))
        .unwrap();
        let spect = segment_spect(&p.spect, &mut models, &SegmentOptions::default())
            .unwrap_or_else(|e| panic!("case {index}: {e}"));
        let myo = dice(&spect.labels.data, &p.spect_labels.data, SPECT_LV_LABEL).unwrap();
        assert!(myo > 0.75, "case {index}: SPECT LV myocardium Dice {myo}");
        let l = &p.truth.landmarks.spect;
        let truth = (nalgebra::Point3::from(l.base_centre_mm) - nalgebra::Point3::from(l.apex_mm))
            .normalize();
        let angle = spect
            .frame
            .axis
            .dot(&truth)
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees();
        assert!(angle < 10.0, "case {index}: axis off by {angle}°");
    }
}
