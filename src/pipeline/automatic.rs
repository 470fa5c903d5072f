//! The automatic methods, stage by stage: segment both studies (U-Nets through
//! ONNX Runtime) → epicardial surfaces → landmarks → coarse similarity → fine
//! registration → fusion on the CTA grid.
//!
//! Each stage is a plain function so that the job runner (`automatic_job`)
//! and the cohort evaluation call the same code. All points are LPS mm: CTA
//! points in CTA world, SPECT points in SPECT world; every transform maps
//! SPECT world → CTA world.

use super::spec::LandmarkStageParams;
use super::PipelineError;
use crate::cancel::CancelFlag;
use crate::imaging::Volume;
use crate::landmarks::cta::CtaLandmarks;
use crate::landmarks::spect::SpectLandmarks;
use crate::landmarks::{cta as cta_landmarks, spect as spect_landmarks};
use crate::metrics::{surface_residual, PaperMetrics, SurfaceResidual};
use crate::phantom::Truth;
use crate::registration::coarse::{coarse_register, CoarseRegistration};
use crate::registration::{Method, Registration, Similarity, Transform};
use crate::segmentation::{
    cta_surfaces, segment_cta_labels, segment_spect, CtaLabels, CtaSegmentation, Models,
    SegmentOptions, SegmentationError, SpectSegmentation, SurfaceOptions,
};
use nalgebra::Point3;
use serde::{Deserialize, Serialize};

/// Both segmentations.
#[derive(Debug, Clone)]
pub struct Segmented {
    /// CTA labels and LV/RV epicardial surfaces (CTA world).
    pub cta: CtaSegmentation,
    /// SPECT labels and LV epicardial surface (SPECT world).
    pub spect: SpectSegmentation,
}

/// Both studies segmented, the CTA surfaces not yet extracted.
#[derive(Debug, Clone)]
pub struct Labelled {
    /// CTA labels after clean-up.
    pub cta: CtaLabels,
    /// SPECT labels and LV epicardium: the polar segmentation yields the
    /// epicardium itself (the outermost boundary of each polar row), so the
    /// SPECT has no separate surface step.
    pub spect: SpectSegmentation,
}

/// Segments the CTA (LV + RV) and the SPECT (LV) and extracts their surfaces:
/// [`segment_labels`] then [`surfaces`].
///
/// # Errors
/// [`PipelineError::Segmentation`] naming the study, or [`PipelineError::Cancelled`].
pub fn segment(
    cta: &Volume<f32>,
    spect: &Volume<f32>,
    models: &mut Models,
    surface: &SurfaceOptions,
    cancel: &CancelFlag,
) -> Result<Segmented, PipelineError> {
    let labelled = segment_labels(cta, spect, models, surface, cancel)?;
    surfaces(labelled, surface, cancel)
}

fn segment_options(surface: &SurfaceOptions, cancel: &CancelFlag) -> SegmentOptions {
    SegmentOptions {
        surface: *surface,
        cancel: cancel.clone(),
    }
}

fn segmentation_error(which: &'static str) -> impl Fn(SegmentationError) -> PipelineError {
    move |source| match source {
        SegmentationError::Cancelled => PipelineError::Cancelled,
        source => PipelineError::Segmentation { which, source },
    }
}

/// The `segment` stage: U-Net inference and label clean-up of both studies
/// (and the SPECT's polar epicardium).
///
/// # Errors
/// [`PipelineError::Segmentation`] naming the study, or [`PipelineError::Cancelled`].
pub fn segment_labels(
    cta: &Volume<f32>,
    spect: &Volume<f32>,
    models: &mut Models,
    surface: &SurfaceOptions,
    cancel: &CancelFlag,
) -> Result<Labelled, PipelineError> {
    let options = segment_options(surface, cancel);
    let cta = segment_cta_labels(cta, models, &options).map_err(segmentation_error("cta"))?;
    let spect = segment_spect(spect, models, &options).map_err(segmentation_error("spect"))?;
    Ok(Labelled { cta, spect })
}

/// The `surfaces` stage: the CTA LV and RV epicardial surfaces from the labels.
///
/// # Errors
/// [`PipelineError::Segmentation`] (`cta`) when a structure has no surface, or
/// [`PipelineError::Cancelled`].
pub fn surfaces(
    labelled: Labelled,
    surface: &SurfaceOptions,
    cancel: &CancelFlag,
) -> Result<Segmented, PipelineError> {
    let options = segment_options(surface, cancel);
    let cta = cta_surfaces(labelled.cta, &options).map_err(segmentation_error("cta"))?;
    Ok(Segmented {
        cta,
        spect: labelled.spect,
    })
}

/// Landmarks of both studies and the coarse similarity.
#[derive(Debug, Clone)]
pub struct CoarseStage {
    /// CTA landmarks (CTA world).
    pub cta: CtaLandmarks,
    /// SPECT landmarks (SPECT world).
    pub spect: SpectLandmarks,
    /// Scale normalisation + Umeyama on the paired landmarks.
    pub coarse: CoarseRegistration,
}

/// Finds the landmarks on the segmented surfaces, the CTA's first: its LV
/// frame is the SPECT septum prior (patient-frame cue). `spect_image` is the
/// SPECT volume (read by the RV-uptake cue).
///
/// # Errors
/// [`PipelineError::Landmarks`] naming the study and what failed.
pub fn find_landmarks(
    segmented: &Segmented,
    spect_image: &Volume<f32>,
    params: &LandmarkStageParams,
) -> Result<(CtaLandmarks, SpectLandmarks), PipelineError> {
    let cta = find_cta_landmarks(segmented, params)?;
    let context = spect_landmarks::SpectContext {
        image: Some(spect_image),
        cta: Some(spect_landmarks::CtaFrame::from(&cta)),
        lv_axis: Some(-segmented.spect.frame.axis.into_inner()),
    };
    let spect =
        spect_landmarks::detect_in_context(&segmented.spect.lv_surface, &context, &params.spect)
            .map_err(|source| PipelineError::Landmarks {
                which: "spect",
                source,
            })?;
    Ok((cta, spect))
}

/// The CTA landmarks alone (the polar map's LV frame needs them even when the
/// coarse stage is switched off).
///
/// # Errors
/// [`PipelineError::Landmarks`].
pub fn find_cta_landmarks(
    segmented: &Segmented,
    params: &LandmarkStageParams,
) -> Result<CtaLandmarks, PipelineError> {
    cta_landmarks::detect(
        &segmented.cta.lv_surface,
        &segmented.cta.rv_surface,
        &params.cta,
    )
    .map_err(|source| PipelineError::Landmarks {
        which: "cta",
        source,
    })
}

/// Fits the coarse SPECT → CTA similarity on found landmarks.
///
/// # Errors
/// [`PipelineError::Coarse`] saying what failed.
pub fn coarse(
    segmented: &Segmented,
    cta: CtaLandmarks,
    spect: SpectLandmarks,
    params: &LandmarkStageParams,
) -> Result<CoarseStage, PipelineError> {
    let coarse = coarse_register(
        &spect.kept_points,
        &segmented.cta.lv_surface,
        &spect.landmarks,
        &cta.landmarks,
        &params.coarse,
    )
    .map_err(PipelineError::Coarse)?;
    Ok(CoarseStage { cta, spect, coarse })
}

/// [`find_landmarks`] then [`coarse`].
///
/// # Errors
/// [`PipelineError::Landmarks`] or [`PipelineError::Coarse`] saying what failed.
pub fn landmarks_and_coarse(
    segmented: &Segmented,
    spect_image: &Volume<f32>,
    params: &LandmarkStageParams,
) -> Result<CoarseStage, PipelineError> {
    let (cta, spect) = find_landmarks(segmented, spect_image, params)?;
    coarse(segmented, cta, spect, params)
}

/// BCPD++'s γ (initial σ² scale) when it follows the coarse stage and the
/// job does not set one.
pub const COARSE_BCPD_GAMMA: f64 = 1.0;

/// BCPD++'s λ (stiffness of the displacement field) when it follows the
/// coarse stage and the job does not set one. The paper's λ = 50 lets the
/// field slide the SPECT surface along the CTA one, away from the coarse
/// stage's landmark alignment; λ = 2·10⁴ was chosen on a separate 16-phantom
/// tuning cohort (seed 3: AE 6.05 / 4.49 / 3.94 / 3.40° for λ = 50 / 1000 /
/// 5000 / 20000, docs/evaluation.md) and, on the 60-case evaluation cohort,
/// brings AE from 6.1° to 4.0° and MGE from 4.7 to 3.8 mm.
pub const COARSE_BCPD_LAMBDA: f64 = 20_000.0;

/// The fine method as run after the coarse stage: BCPD++ starts with
/// γ = [`COARSE_BCPD_GAMMA`], because it starts near the answer and the
/// paper's γ = 10 inflates σ² so far that the similarity can leave the coarse
/// basin (a 148° apex flip measured on phantom case 3/0), and keeps its field
/// stiff with λ = [`COARSE_BCPD_LAMBDA`]. Each applies only where `given`
/// (the names of the parameters the caller set) does not name it. Other
/// methods are unchanged.
pub fn method_after_coarse(method: Method, given: &dyn Fn(&str) -> bool) -> Method {
    match method {
        Method::BcpdPlusPlus(mut p) => {
            if !given("gamma") {
                p.gamma = COARSE_BCPD_GAMMA;
            }
            if !given("lambda") {
                p.lambda = COARSE_BCPD_LAMBDA;
            }
            Method::BcpdPlusPlus(p)
        }
        other => other,
    }
}

/// One fine registration and the whole map it gives.
#[derive(Debug, Clone)]
pub struct FineResult {
    /// The method with its parameters.
    pub method: Method,
    /// The fine stage alone: coarse-registered SPECT → CTA.
    pub fine: Registration,
    /// The starting similarity (coarse result, or identity without coarse).
    pub initial: Similarity,
    /// The whole SPECT → CTA map: `initial` first, then the fine transform.
    pub spect_to_cta: Transform,
}

/// Registers the SPECT LV cloud, moved by `initial`, onto the CTA LV cloud.
///
/// # Errors
/// [`PipelineError::Registration`] naming the method, or [`PipelineError::Cancelled`].
pub fn register_fine(
    method: &Method,
    initial: &Similarity,
    spect_lv: &[Point3<f64>],
    cta_lv: &[Point3<f64>],
    cancel: &CancelFlag,
) -> Result<FineResult, PipelineError> {
    let moved: Vec<Point3<f64>> = spect_lv.iter().map(|p| initial.apply(p)).collect();
    let fine = method
        .registrar()
        .register(&moved, cta_lv, cancel)
        .map_err(|source| match source {
            crate::registration::RegistrationError::Cancelled => PipelineError::Cancelled,
            source => PipelineError::Registration {
                method: method.name(),
                source,
            },
        })?;
    let spect_to_cta = crate::fusion::transform_record::full_spect_to_cta(initial, &fine.transform);
    Ok(FineResult {
        method: method.clone(),
        fine,
        initial: *initial,
        spect_to_cta,
    })
}

/// Truth-free quality of a registration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct FitQuality {
    /// Registered SPECT surface → nearest CTA surface point (mm).
    pub surface_residual: SurfaceResidual,
    /// Mean distance between paired landmarks after registration (mm);
    /// `None` without the landmark stage.
    pub landmark_residual_mm: Option<f64>,
}

/// Distances that need no ground truth: how well the registered SPECT surface
/// and landmarks meet the CTA ones.
///
/// # Errors
/// [`PipelineError::Metrics`] for empty clouds.
pub fn fit_quality(
    spect_to_cta: &Transform,
    spect_lv: &[Point3<f64>],
    cta_lv: &[Point3<f64>],
    landmarks: Option<&CoarseStage>,
) -> Result<FitQuality, PipelineError> {
    let moved = spect_to_cta.apply_all(spect_lv);
    let surface_residual = surface_residual(&moved, cta_lv).map_err(PipelineError::Metrics)?;
    let landmark_residual_mm = landmarks.map(|stage| {
        let spect = spect_to_cta.apply_all(&stage.spect.landmarks.ordered());
        let cta = stage.cta.landmarks.ordered();
        spect
            .iter()
            .zip(&cta)
            .map(|(a, b)| (a - b).norm())
            .sum::<f64>()
            / cta.len().max(1) as f64
    });
    Ok(FitQuality {
        surface_residual,
        landmark_residual_mm,
    })
}

/// The paper's figures against a phantom's `truth.json`.
///
/// The CTA cloud of MPE is the segmented SPECT epicardium moved by the true
/// map (the same surface, sampled at the true partners), so MPE needs nothing
/// beyond `truth.json`; `mpe_correspondence_mm` is the mean distance between
/// each SPECT point moved by the estimate and by the truth. AE, MGE and GCE use
/// the truth landmarks of both studies.
///
/// # Errors
/// [`PipelineError::Metrics`] for empty or degenerate truth.
pub fn truth_metrics(
    truth: &Truth,
    spect_lv: &[Point3<f64>],
    spect_to_cta: &Transform,
) -> Result<PaperMetrics, PipelineError> {
    let true_map = truth.spect_to_cta();
    let cta_lv = true_map.apply_all(spect_lv);
    let p = |a: &[f64; 3]| Point3::new(a[0], a[1], a[2]);
    let grooves = |set: &crate::phantom::truth::LandmarkSet| -> Vec<Point3<f64>> {
        set.anterior_groove_mm
            .iter()
            .chain(&set.inferior_groove_mm)
            .map(p)
            .collect()
    };
    let cta_grooves = grooves(&truth.landmarks.cta);
    let spect_grooves = grooves(&truth.landmarks.spect);
    let metric_truth = crate::metrics::Truth {
        cta_lv: &cta_lv,
        cta_apex: p(&truth.landmarks.cta.apex_mm),
        cta_grooves: &cta_grooves,
        spect_lv,
        spect_apex: p(&truth.landmarks.spect.apex_mm),
        spect_grooves: &spect_grooves,
        correspondence: Some((spect_lv, &cta_lv)),
    };
    PaperMetrics::evaluate(&metric_truth, |q| spect_to_cta.apply(q)).map_err(PipelineError::Metrics)
}

/// The roll-sensitive figures against a phantom's `truth.json`: the
/// displacement error and the AHA segment / coronary territory agreement on
/// the true CTA LV myocardium voxels of the CTA grid `cta`
/// ([`crate::metrics::myocardium_agreement`], truth frame as in `cardiofuse
/// eval`).
///
/// # Errors
/// [`PipelineError::Metrics`] when the truth gives no AHA frame or no myocardium voxel.
pub fn truth_myocardium_metrics(
    truth: &Truth,
    cta: &crate::imaging::Geometry,
    spect_to_cta: &Transform,
) -> Result<crate::metrics::MyocardiumAgreement, PipelineError> {
    let frame = truth.aha_frame().map_err(PipelineError::Metrics)?;
    let voxels = truth.myocardium_voxels(cta);
    let true_map = truth.spect_to_cta();
    crate::metrics::myocardium_agreement(
        &frame,
        &voxels,
        &|x| spect_to_cta.apply_inverse(x).ok(),
        &|x| true_map.apply_inverse(x).ok(),
        &|y| true_map.apply(y),
    )
    .map_err(PipelineError::Metrics)
}

/// The CTA cloud the fine stage registers onto: the LV epicardium without
/// the flat lid the label surface has at the valve plane (the SPECT
/// epicardium is an open cup; a lid would pull its base outwards).
pub fn fine_target(segmented: &Segmented, params: &LandmarkStageParams) -> Vec<Point3<f64>> {
    let (kept, _) =
        crate::landmarks::lv_axis::without_base_cap(&segmented.cta.lv_surface, &params.cta.axis);
    if kept.len() >= 16 {
        kept
    } else {
        segmented.cta.lv_surface.clone()
    }
}

/// The SPECT cloud the fine stage registers: the denoised one when the
/// landmark stage ran, else the whole segmented surface.
pub fn fine_source<'a>(
    segmented: &'a Segmented,
    stage: Option<&'a CoarseStage>,
) -> &'a [Point3<f64>] {
    match stage {
        Some(s) if s.spect.kept_points.len() >= 16 => &s.spect.kept_points,
        _ => &segmented.spect.lv_surface,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Vector3};

    fn sphere(n: usize, r: f64) -> Vec<Point3<f64>> {
        // Fibonacci sphere: evenly spread, deterministic
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        (0..n)
            .map(|i| {
                let y = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                let rad = (1.0 - y * y).sqrt();
                let t = golden * i as f64;
                Point3::new(r * rad * t.cos(), r * y, r * rad * t.sin())
            })
            .collect()
    }

    #[test]
    fn fine_registration_composes_after_the_initial_similarity() {
        // target = source moved by a known similarity; an initial guess that is
        // the exact answer leaves ICP nothing to do, so the whole map is the guess
        let source = sphere(400, 30.0);
        let truth = Similarity {
            scale: 1.0,
            rotation: *Rotation3::from_euler_angles(0.2, -0.1, 0.3).matrix(),
            translation: Vector3::new(10.0, -5.0, 3.0),
        };
        let target: Vec<Point3<f64>> = source.iter().map(|p| truth.apply(p)).collect();
        let method = Method::from_name("icp", None).unwrap();
        let r = register_fine(&method, &truth, &source, &target, &CancelFlag::new()).unwrap();
        for (s, t) in source.iter().zip(&target) {
            assert!((r.spect_to_cta.apply(s) - t).norm() < 1e-6);
        }
        let q = fit_quality(&r.spect_to_cta, &source, &target, None).unwrap();
        assert!(q.surface_residual.max_mm < 1e-6 && q.landmark_residual_mm.is_none());
    }
}
