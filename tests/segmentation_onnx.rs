//! The committed U-Nets run through the real ONNX Runtime on phantoms the models
//! never saw (cohort seed 3; training used seed 1), and their labels agree with the
//! phantom's truth.

mod segmentation_support;

use cardiofuse::evaluation::segmentation::dataset::LabelledCase;
use cardiofuse::evaluation::segmentation::evaluate::dice;
use cardiofuse::imaging::{Geometry, Volume};
use cardiofuse::phantom::{self, cohort_case_seed, Family, PhantomConfig, Preset};
use cardiofuse::segmentation::card::{sha256_hex, CardError};
use cardiofuse::segmentation::{
    segment_cta, segment_spect, ModelPool, Models, ModelsConfig, OrtRuntime, RuntimeError,
    SegmentOptions, SegmentationError, CTA_LV_LABEL, CTA_RV_LABEL, SPECT_LV_LABEL,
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
    let case = LabelledCase::generate(Family::Basic, Preset::Small, 3, 0).unwrap();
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
    let case = LabelledCase::generate(Family::Basic, Preset::Small, 3, 1).unwrap();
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

/// The anatomy of small-preset cohort-3 case `index` (never used in training),
/// rendered on a grid of `dims` × `spacing` mm whose index axes point along
/// `direction` (columns, LPS), placed so that the LV centre sits at `offset` mm from
/// the grid centre. Returns the CTA and its truth labels.
fn study_on(
    index: u64,
    dims: [usize; 3],
    spacing: [f64; 3],
    direction: nalgebra::Matrix3<f64>,
    offset: [f64; 3],
) -> (Volume<f32>, Volume<u8>) {
    let seed = cohort_case_seed(3, index);
    let p = phantom::generate(&PhantomConfig::preset(Preset::Small, seed)).unwrap();
    let lv_centre = nalgebra::Vector3::from(p.truth.landmarks.cta.lv_centre_mm);
    // grid centre = origin + D · diag(spacing) · (dims − 1)/2
    let half = nalgebra::Vector3::from(std::array::from_fn::<f64, 3, _>(|a| {
        0.5 * (dims[a] as f64 - 1.0) * spacing[a]
    }));
    let centre = lv_centre - nalgebra::Vector3::from(offset);
    let origin = centre - direction * half;
    let g = Geometry::new(dims, spacing, [origin.x, origin.y, origin.z], direction).unwrap();
    phantom::cta::render(&p.anatomy, &g, seed)
}

fn cta_dice(models: &mut Models, cta: &Volume<f32>, truth: &Volume<u8>) -> (f64, f64) {
    let seg = segment_cta(cta, models, &SegmentOptions::default()).unwrap();
    assert_eq!(seg.labels.geometry, cta.geometry);
    let lv = dice(&seg.labels.data, &truth.data, CTA_LV_LABEL).unwrap();
    let rv = dice(&seg.labels.data, &truth.data, CTA_RV_LABEL).unwrap();
    (lv, rv)
}

fn models() -> Option<Models> {
    let lib = ort_library()?;
    let cfg = config(lib);
    let runtime = OrtRuntime::load(cfg.ort_dylib_path.as_deref()).unwrap();
    Some(Models::load(&runtime, &cfg).unwrap())
}

/// The slice-centred window (204.8 mm) missed a heart 110 mm off centre in a 400 mm
/// field; the localiser finds it.
#[test]
fn off_centre_heart_in_a_400_mm_field_is_segmented() {
    let Some(mut models) = models() else { return };
    let (cta, truth) = study_on(
        4,
        [250, 250, 96],
        [1.6, 1.6, 2.0],
        nalgebra::Matrix3::identity(),
        [110.0, -95.0, 0.0],
    );
    let (lv, rv) = cta_dice(&mut models, &cta, &truth);
    assert!(lv > 0.90 && rv > 0.75, "LV {lv}, RV {rv}");
}

/// Slices stored from head to feet (negative z step) and a feet-first study (x and
/// z flipped) give the labels of the same anatomy in the ordinary grid.
#[test]
fn negative_z_step_and_feet_first_studies_are_segmented_like_head_first() {
    let Some(mut models) = models() else { return };
    let head_first = nalgebra::Matrix3::identity();
    let negative_z = nalgebra::Matrix3::from_diagonal(&nalgebra::Vector3::new(1.0, 1.0, -1.0));
    let feet_first = nalgebra::Matrix3::from_diagonal(&nalgebra::Vector3::new(-1.0, 1.0, -1.0));
    let mut lv_voxels = Vec::new();
    for (name, direction) in [
        ("head-first", head_first),
        ("negative z step", negative_z),
        ("feet-first", feet_first),
    ] {
        let (cta, truth) = study_on(5, [128, 128, 96], [1.6, 1.6, 2.0], direction, [0.0; 3]);
        let seg = segment_cta(&cta, &mut models, &SegmentOptions::default()).unwrap();
        let lv = dice(&seg.labels.data, &truth.data, CTA_LV_LABEL).unwrap();
        let rv = dice(&seg.labels.data, &truth.data, CTA_RV_LABEL).unwrap();
        assert!(lv > 0.90 && rv > 0.75, "{name}: LV {lv}, RV {rv}");
        lv_voxels.push(
            seg.labels
                .data
                .iter()
                .filter(|&&l| l == CTA_LV_LABEL)
                .count() as f64,
        );
    }
    // the same anatomy on the same voxel centres: the volumes agree closely
    for v in &lv_voxels[1..] {
        assert!((v / lv_voxels[0] - 1.0).abs() < 0.03, "{lv_voxels:?}");
    }
}

/// A CTA of the abdomen (the field 250 mm below the heart) has no heart: the
/// localiser says so instead of returning labels of something else.
#[test]
fn cta_without_a_heart_is_a_clear_not_found_error() {
    let Some(mut models) = models() else { return };
    let (cta, _) = study_on(
        6,
        [128, 128, 60],
        [1.6, 1.6, 2.0],
        nalgebra::Matrix3::identity(),
        [0.0, 0.0, 250.0],
    );
    match segment_cta(&cta, &mut models, &SegmentOptions::default()) {
        Err(SegmentationError::NotFound { structure }) => {
            assert!(structure.starts_with("heart"), "{structure}")
        }
        other => panic!(
            "expected no heart, got {:?}",
            other.map(|s| s.lv_surface.len())
        ),
    }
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
