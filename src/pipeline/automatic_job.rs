//! The transform source of the automatic methods for one job: the stages of
//! [`super::automatic`] (segment → surfaces → landmarks → coarse → register →
//! compare) with the stage clock, notes and metrics.

use super::automatic::{self, CoarseStage, FineResult, Segmented};
use super::clock::StageClock;
use super::job_report::{Comparison, MethodSummary, TransformDifference};
use super::source::{AutomaticParts, Registered};
use super::spec::{AutomaticSpec, MethodName};
use super::{qa, stage, Metric, PipelineError};
use crate::cancel::CancelFlag;
use crate::imaging::Volume;
use crate::phantom::Truth;
use crate::registration::{Method, Similarity, Transform};
use crate::segmentation::ModelPool;
use nalgebra::Point3;

/// The inputs every registration of the job shares.
struct Shared<'a> {
    initial: Similarity,
    segmented: &'a Segmented,
    target: &'a [Point3<f64>],
    landmarks: Option<&'a CoarseStage>,
    truth: Option<&'a Truth>,
    cta_grid: &'a crate::imaging::Geometry,
    cancel: &'a CancelFlag,
}

/// Registers with `method` and scores the result.
fn register_and_score(
    method: &Method,
    shared: &Shared<'_>,
) -> Result<(FineResult, MethodSummary), PipelineError> {
    let source = automatic::fine_source(shared.segmented, shared.landmarks);
    let result = automatic::register_fine(
        method,
        &shared.initial,
        source,
        shared.target,
        shared.cancel,
    )?;
    let fit = automatic::fit_quality(
        &result.spect_to_cta,
        source,
        shared.target,
        shared.landmarks,
    )?;
    let truth = match shared.truth {
        Some(t) => Some(automatic::truth_metrics(t, source, &result.spect_to_cta)?),
        None => None,
    };
    let truth_myocardium = match shared.truth {
        Some(t) => Some(automatic::truth_myocardium_metrics(
            t,
            shared.cta_grid,
            &result.spect_to_cta,
        )?),
        None => None,
    };
    let summary = MethodSummary {
        method: MethodName::of_registration(method),
        parameters: method.params_json(),
        diagnostics: Some(result.fine.diagnostics.clone()),
        fit: Some(fit),
        truth,
        truth_myocardium,
        error: None,
    };
    Ok((result, summary))
}

/// A registration's metrics named `<prefix>.<figure>`.
fn summary_metrics(summary: &MethodSummary, prefix: &str, out: &mut Vec<Metric>) {
    let mut push = |name: &str, value: f64, unit: &str| {
        if value.is_finite() {
            out.push(Metric::new(format!("{prefix}.{name}"), value, unit));
        }
    };
    if let Some(d) = &summary.diagnostics {
        push("registration_time", d.elapsed_s, "s");
        push("iterations", d.iterations as f64, "1");
    }
    if let Some(f) = &summary.fit {
        push("surface_residual_mean", f.surface_residual.mean_mm, "mm");
        push("surface_residual_p95", f.surface_residual.p95_mm, "mm");
        if let Some(l) = f.landmark_residual_mm {
            push("landmark_residual_mean", l, "mm");
        }
    }
    if let Some(t) = &summary.truth {
        push("truth_mpe", t.mpe_mm, "mm");
        push("truth_mpe_surface", t.mpe_surface_mm, "mm");
        push("truth_ae", t.ae_deg, "deg");
        push("truth_mge", t.mge_mm, "mm");
        push("truth_gce", t.gce_mm, "mm");
        if let Some(c) = t.mpe_correspondence_mm {
            push("truth_mpe_correspondence", c, "mm");
        }
    }
    if let Some(a) = &summary.truth_myocardium {
        push("truth_voxel_error", a.displacement_mean_mm, "mm");
        push("truth_voxel_error_p90", a.displacement_p90_mm, "mm");
        push("truth_segment_agreement", a.segment_agreement, "1");
        push("truth_territory_agreement", a.territory_agreement, "1");
    }
}

/// The coarse stage's own figures: its fit, and (with a phantom's truth)
/// the coarse result alone against the truth (the paper's Table 2 rows).
fn coarse_metrics(
    stage: &CoarseStage,
    segmented: &Segmented,
    truth: Option<&Truth>,
    cta_grid: &crate::imaging::Geometry,
) -> Result<Vec<Metric>, PipelineError> {
    let mut metrics = Vec::new();
    if let Some(truth) = truth {
        let coarse_only = Transform::linear(stage.coarse.spect_to_cta.to_matrix());
        let source = automatic::fine_source(segmented, Some(stage));
        let m = automatic::truth_metrics(truth, source, &coarse_only)?;
        for (name, value, unit) in [
            ("coarse.truth_mpe", m.mpe_mm, "mm"),
            ("coarse.truth_mpe_surface", m.mpe_surface_mm, "mm"),
            ("coarse.truth_ae", m.ae_deg, "deg"),
            ("coarse.truth_mge", m.mge_mm, "mm"),
            ("coarse.truth_gce", m.gce_mm, "mm"),
        ] {
            metrics.push(Metric::new(name, value, unit));
        }
        if let Some(c) = m.mpe_correspondence_mm {
            metrics.push(Metric::new("coarse.truth_mpe_correspondence", c, "mm"));
        }
        let a = automatic::truth_myocardium_metrics(truth, cta_grid, &coarse_only)?;
        for (name, value, unit) in [
            ("coarse.truth_voxel_error", a.displacement_mean_mm, "mm"),
            ("coarse.truth_segment_agreement", a.segment_agreement, "1"),
            (
                "coarse.truth_territory_agreement",
                a.territory_agreement,
                "1",
            ),
        ] {
            if value.is_finite() {
                metrics.push(Metric::new(name, value, unit));
            }
        }
    }
    metrics.push(Metric::new(
        "coarse.landmark_rms",
        stage.coarse.landmark_rms_mm,
        "mm",
    ));
    metrics.push(Metric::new("coarse.scale", stage.coarse.scale, "1"));
    Ok(metrics)
}

/// The QA signals as job metrics (`qa.*`), so that they are stored and
/// listed with the others.
fn review_metrics(review: &qa::Review, out: &mut Vec<Metric>) {
    let c = &review.confidence;
    let mut push = |name: &str, value: Option<f64>, unit: &str| {
        if let Some(v) = value.filter(|v| v.is_finite()) {
            out.push(Metric::new(format!("qa.{name}"), v, unit));
        }
    };
    push(
        "needs_review",
        Some(f64::from(u8::from(review.needs_review))),
        "1",
    );
    push("coarse_fine_difference", c.coarse_fine_difference_mm, "mm");
    push("methods_difference", c.methods_difference_mm, "mm");
    if let Some(r) = &c.roll {
        push("roll_best_offset", Some(r.best_offset_deg), "deg");
        push("roll_gain_at_best", Some(r.gain_at_best), "1");
        push("roll_peak_margin", Some(r.peak_margin), "1");
    }
}

/// Runs the automatic stages up to the fused map (see the module docs).
pub(super) fn transform(
    clock: &mut StageClock<'_>,
    cta: &Volume<f32>,
    spect: &Volume<f32>,
    spec: &AutomaticSpec,
    pool: &ModelPool,
    cancel: &CancelFlag,
) -> Result<Registered, PipelineError> {
    let mut notes: Vec<String> = Vec::new();

    clock.begin(stage::SEGMENT)?;
    let labelled = {
        let mut models = pool.checkout();
        automatic::segment_labels(cta, spect, &mut models, &spec.surface, cancel)?
    };
    clock.begin(stage::SURFACES)?;
    let segmented = automatic::surfaces(labelled, &spec.surface, cancel)?;
    let landmark_params = &spec.landmarks;

    clock.begin(stage::LANDMARKS)?;
    let (cta_landmarks, landmarks_stage) = if spec.coarse_registration {
        let (c, s) = automatic::find_landmarks(&segmented, spect, landmark_params)?;
        clock.begin(stage::COARSE)?;
        let stage = automatic::coarse(&segmented, c, s, landmark_params)?;
        notes.extend(stage.coarse.fallbacks.iter().cloned());
        if stage.cta.contact.fell_back {
            notes.push(
                "CTA junction plane from the PCA fallback: the LV and RV surfaces barely touch"
                    .into(),
            );
        }
        (Some(stage.cta.clone()), Some(stage))
    } else {
        notes.push(
            "coarse registration off: the fine method started from the studies' world positions"
                .into(),
        );
        // the polar map still needs the CTA LV frame
        match automatic::find_cta_landmarks(&segmented, landmark_params) {
            Ok(c) => (Some(c), None),
            Err(e) => {
                notes.push(format!("no polar map: {e}"));
                (None, None)
            }
        }
    };
    let initial = landmarks_stage
        .as_ref()
        .map_or_else(Similarity::identity, |s| s.coarse.spect_to_cta);

    clock.begin(stage::REGISTER)?;
    let target = automatic::fine_target(&segmented, landmark_params);
    let cap_points_removed = segmented.cta.lv_surface.len() - target.len();
    let shared = Shared {
        initial,
        segmented: &segmented,
        target: &target,
        landmarks: landmarks_stage.as_ref(),
        truth: spec.truth.as_deref(),
        cta_grid: &cta.geometry,
        cancel,
    };
    let (main, main_summary) = register_and_score(&spec.method, &shared)?;
    if !main.fine.diagnostics.converged {
        notes.push(format!(
            "{} stopped at its iteration cap ({} iterations) before meeting its tolerance",
            main.method.name(),
            main.fine.diagnostics.iterations
        ));
    }
    let mut metrics = match &landmarks_stage {
        Some(stage) => coarse_metrics(stage, &segmented, spec.truth.as_deref(), &cta.geometry)?,
        None => Vec::new(),
    };
    summary_metrics(&main_summary, "registration", &mut metrics);

    let mut comparisons = Vec::new();
    if !spec.compare.is_empty() {
        clock.begin(stage::COMPARE)?;
        let n = spec.compare.len();
        for (i, method) in spec.compare.iter().enumerate() {
            let comparison = match register_and_score(method, &shared) {
                Ok((result, summary)) => Comparison {
                    summary,
                    difference: TransformDifference::between(
                        &cta.geometry,
                        &main.spect_to_cta,
                        &result.spect_to_cta,
                    ),
                },
                Err(PipelineError::Cancelled) => return Err(PipelineError::Cancelled),
                // a compared method that fails is a finding, not a failed job
                Err(e) => Comparison {
                    summary: MethodSummary {
                        error: Some(e.to_string()),
                        parameters: method.params_json(),
                        ..MethodSummary::given(MethodName::of_registration(method))
                    },
                    difference: TransformDifference::none(),
                },
            };
            let prefix = format!("compare.{}", method.name());
            summary_metrics(&comparison.summary, &prefix, &mut metrics);
            comparisons.push(comparison);
            clock.advance((i + 1) as f64 / n as f64);
        }
    }

    // QA without ground truth: every automatic job says whether to review it
    let review = main_summary.fit.as_ref().map(|fit| {
        let methods_difference_mm = comparisons
            .iter()
            .filter_map(|c| c.difference.max_difference_mm)
            .reduce(f64::max);
        qa::assess(
            &qa::QaInputs {
                segmented: &segmented,
                cta,
                spect,
                source: automatic::fine_source(&segmented, landmarks_stage.as_ref()),
                stage: landmarks_stage.as_ref(),
                axis: cta_landmarks.as_ref().map(|c| &c.long_axis),
                spect_to_cta: &main.spect_to_cta,
                fit,
                methods_difference_mm,
            },
            &qa::Thresholds::DEFAULT,
        )
    });
    if let Some(r) = &review {
        review_metrics(r, &mut metrics);
    }

    Ok(Registered {
        review,
        method: MethodName::of_registration(&main.method),
        initial: Some(main.initial),
        own: main.fine.transform.clone(),
        spect_to_cta: main.spect_to_cta.clone(),
        parameters: main.method.params_json(),
        diagnostics: Some(main.fine.diagnostics.clone()),
        registration: Some(main_summary),
        comparisons,
        notes,
        metrics,
        automatic: Some(Box::new(AutomaticParts {
            segmented,
            stage: landmarks_stage,
            cta_landmarks,
            cap_points_removed,
        })),
    })
}
