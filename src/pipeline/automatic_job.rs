//! One job of an automatic method: the stages of [`super::automatic`] with
//! progress, cancellation, metrics and every artifact of the job.

use super::automatic::{self, CoarseStage, FineResult, FitQuality, Segmented};
use super::{
    artifact, geometry_summary, load_volume, rows, stage, ArtifactFile, Metric, OverlapSummary,
    PipelineError, PipelineOutput, PipelineRequest, Progress, StageClock,
};
use crate::cancel::CancelFlag;
use crate::fusion::displacement_nifti::write_displacement_nifti_gz;
use crate::fusion::itk_tfm::{itk_affine_tfm, linear_part_cta_to_spect};
use crate::fusion::polar_map::{polar_map, LvFrame, PolarMap, PolarMapOptions};
use crate::fusion::preview::{fused_preview_png, PreviewOptions};
use crate::fusion::report::{self, Figure, Report, StageTiming};
use crate::fusion::transform_record::TransformRecord;
use crate::fusion::{fuse, FusionError};
use crate::imaging::ImagingError;
use crate::landmarks::cta::CtaLandmarks;
use crate::metrics::PaperMetrics;
use crate::registration::{Method, Similarity};
use crate::segmentation::ModelPool;
use nalgebra::Point3;
use serde::Serialize;
use std::path::Path;

/// Relative cost of each stage, for the overall progress fraction.
const WEIGHTS: &[(&str, f64)] = &[
    (stage::LOAD, 0.05),
    (stage::SEGMENT, 0.24),
    (stage::SURFACES, 0.06),
    (stage::LANDMARKS, 0.04),
    (stage::COARSE, 0.01),
    (stage::REGISTER, 0.25),
    (stage::COMPARE, 0.1),
    (stage::RESAMPLE, 0.15),
    (stage::WRITE, 0.1),
];

/// Artifact names of the automatic methods (besides `spect_on_cta.nii.gz`,
/// `transform.json` and `report.json`).
pub mod names {
    /// CTA → SPECT displacement field (ITK/ANTs vector NIfTI).
    pub const DISPLACEMENT: &str = super::super::artifact::DISPLACEMENT;
    /// ITK affine text transform (whole linear part, CTA → SPECT).
    pub const TRANSFORM_TFM: &str = super::super::artifact::TRANSFORM_TFM;
    /// CTA labels (1 LV epicardial region, 2 RV region) on the CTA grid.
    pub const CTA_LABELS: &str = "cta_labels.nii.gz";
    /// SPECT labels (1 LV myocardium) on the SPECT grid.
    pub const SPECT_LABELS: &str = "spect_labels.nii.gz";
    /// CTA LV epicardial surface (CTA world).
    pub const CTA_LV_PLY: &str = "cta_lv_epi.ply";
    /// CTA RV epicardial surface (CTA world).
    pub const CTA_RV_PLY: &str = "cta_rv_epi.ply";
    /// SPECT LV epicardial surface (SPECT world, before registration).
    pub const SPECT_LV_PLY: &str = "spect_lv_epi.ply";
    /// SPECT LV epicardial surface moved onto the CTA (CTA world).
    pub const SPECT_LV_REGISTERED_PLY: &str = "spect_lv_epi_registered.ply";
    /// CTA landmarks then the registered SPECT landmarks (CTA world).
    pub const LANDMARKS_PLY: &str = "landmarks.ply";
    /// Landmarks of both studies with what the algorithm chose.
    pub const LANDMARKS_JSON: &str = "landmarks.json";
    /// Clouds, planes and landmarks as the landmark stage saw them.
    pub const LANDMARKS_PNG: &str = "landmarks_debug.png";
    /// Axial, coronal and sagittal planes through the LV, CTA grey + SPECT colour.
    pub const PREVIEW_PNG: &str = "fused_preview.png";
    /// 17-segment AHA bullseye.
    pub const POLAR_PNG: &str = "polar_map.png";
    /// 17-segment uptake and territories.
    pub const POLAR_JSON: &str = "polar_map.json";
    /// Self-contained HTML report.
    pub const REPORT_HTML: &str = "report.html";
}

/// Writes files into the job's output directory and lists them.
struct Artifacts<'a> {
    dir: &'a Path,
    files: Vec<ArtifactFile>,
}

impl<'a> Artifacts<'a> {
    fn new(dir: &'a Path) -> Self {
        Artifacts {
            dir,
            files: Vec::new(),
        }
    }

    fn io_error(name: &str, source: std::io::Error) -> PipelineError {
        PipelineError::Output {
            name: name.into(),
            source,
        }
    }

    fn listed(&mut self, name: &str, media_type: &str) {
        self.files.push(ArtifactFile {
            name: name.into(),
            media_type: media_type.into(),
        });
    }

    fn bytes(&mut self, name: &str, media_type: &str, data: &[u8]) -> Result<(), PipelineError> {
        std::fs::write(self.dir.join(name), data).map_err(|e| Self::io_error(name, e))?;
        self.listed(name, media_type);
        Ok(())
    }

    fn json(&mut self, name: &str, value: &impl Serialize) -> Result<(), PipelineError> {
        let text = serde_json::to_vec_pretty(value)
            .map_err(|e| Self::io_error(name, std::io::Error::other(e)))?;
        self.bytes(name, "application/json", &text)
    }

    fn imaging(
        &mut self,
        name: &str,
        write: impl FnOnce(&Path) -> Result<(), ImagingError>,
    ) -> Result<(), PipelineError> {
        write(&self.dir.join(name)).map_err(|e| match e {
            ImagingError::Io(source) => Self::io_error(name, source),
            other => Self::io_error(name, std::io::Error::other(other.to_string())),
        })?;
        self.listed(name, "application/gzip");
        Ok(())
    }

    fn points(&mut self, name: &str, points: &[Point3<f64>]) -> Result<(), PipelineError> {
        crate::pointcloud::write_points(&self.dir.join(name), points)
            .map_err(|e| Self::io_error(name, std::io::Error::other(e.to_string())))?;
        self.listed(name, "text/plain; charset=utf-8");
        Ok(())
    }
}

/// One registration's record in `report.json` and the metrics.
#[derive(Debug, Clone, Serialize)]
struct MethodSummary {
    method: String,
    parameters: serde_json::Value,
    diagnostics: Option<crate::registration::Diagnostics>,
    fit: Option<FitQuality>,
    truth: Option<PaperMetrics>,
    error: Option<String>,
}

impl MethodSummary {
    fn of(result: &FineResult, fit: FitQuality, truth: Option<PaperMetrics>) -> Self {
        MethodSummary {
            method: result.method.name().into(),
            parameters: result.method.params_json(),
            diagnostics: Some(result.fine.diagnostics.clone()),
            fit: Some(fit),
            truth,
            error: None,
        }
    }

    /// Metrics named `<prefix>.<figure>`.
    fn metrics(&self, prefix: &str, out: &mut Vec<Metric>) {
        let mut push = |name: &str, value: f64, unit: &str| {
            if value.is_finite() {
                out.push(Metric {
                    name: format!("{prefix}.{name}"),
                    value,
                    unit: unit.into(),
                });
            }
        };
        if let Some(d) = &self.diagnostics {
            push("registration_time", d.elapsed_s, "s");
            push("iterations", d.iterations as f64, "1");
        }
        if let Some(f) = &self.fit {
            push("surface_residual_mean", f.surface_residual.mean_mm, "mm");
            push("surface_residual_p95", f.surface_residual.p95_mm, "mm");
            if let Some(l) = f.landmark_residual_mm {
                push("landmark_residual_mean", l, "mm");
            }
        }
        if let Some(t) = &self.truth {
            push("truth_mpe", t.mpe_mm, "mm");
            push("truth_mpe_surface", t.mpe_surface_mm, "mm");
            push("truth_ae", t.ae_deg, "deg");
            push("truth_mge", t.mge_mm, "mm");
            push("truth_gce", t.gce_mm, "mm");
            if let Some(c) = t.mpe_correspondence_mm {
                push("truth_mpe_correspondence", c, "mm");
            }
        }
    }
}

/// Registers with `method` and scores the result.
fn register_and_score(
    method: &Method,
    initial: &Similarity,
    segmented: &Segmented,
    target: &[Point3<f64>],
    landmarks: Option<&CoarseStage>,
    request: &PipelineRequest,
    cancel: &CancelFlag,
) -> Result<(FineResult, MethodSummary), PipelineError> {
    let source = automatic::fine_source(segmented, landmarks);
    let cta_lv = target;
    let result = automatic::register_fine(method, initial, source, cta_lv, cancel)?;
    let fit = automatic::fit_quality(&result.spect_to_cta, source, cta_lv, landmarks)?;
    let truth = match request.options.truth.as_deref() {
        Some(t) => Some(automatic::truth_metrics(t, source, &result.spect_to_cta)?),
        None => None,
    };
    let summary = MethodSummary::of(&result, fit, truth);
    Ok((result, summary))
}

fn lv_frame(cta: &CtaLandmarks) -> LvFrame {
    let last = |g: &[Point3<f64>]| g.last().copied().unwrap_or(cta.long_axis.base);
    LvFrame {
        apex: cta.long_axis.apex,
        base: cta.long_axis.base,
        anterior_rv_insertion: last(&cta.landmarks.groove_a),
        inferior_rv_insertion: last(&cta.landmarks.groove_b),
    }
}

/// Runs an automatic method end to end (see the module docs).
pub(super) fn run(
    request: &PipelineRequest,
    fine_method: &Method,
    pool: &ModelPool,
    progress: &dyn Progress,
    cancel: &CancelFlag,
) -> Result<PipelineOutput, PipelineError> {
    let options = &request.options;
    let mut clock = StageClock::with_weights(progress, cancel, WEIGHTS);
    let mut notes: Vec<String> = Vec::new();

    clock.begin(stage::LOAD)?;
    let cta = load_volume(&request.cta_volume, &request.load_options, "cta")?;
    clock.advance(0.5);
    let spect = load_volume(&request.spect_volume, &request.load_options, "spect")?;

    clock.begin(stage::SEGMENT)?;
    let labelled = {
        let mut models = pool.checkout();
        automatic::segment_labels(&cta, &spect, &mut models, &options.surface, cancel)?
    };
    clock.begin(stage::SURFACES)?;
    let segmented = automatic::surfaces(labelled, &options.surface, cancel)?;
    let landmark_params = automatic::landmark_params(options.landmarks.as_ref())?;

    clock.begin(stage::LANDMARKS)?;
    let (cta_landmarks, landmarks_stage) = if options.coarse_registration {
        let (c, s) = automatic::find_landmarks(&segmented, &spect, &landmark_params)?;
        clock.begin(stage::COARSE)?;
        let stage = automatic::coarse(&segmented, c, s, &landmark_params)?;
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
        match automatic::find_cta_landmarks(&segmented, &landmark_params) {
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
    let target = automatic::fine_target(&segmented, &landmark_params);
    let cap_points_removed = segmented.cta.lv_surface.len() - target.len();
    let (main, main_summary) = register_and_score(
        fine_method,
        &initial,
        &segmented,
        &target,
        landmarks_stage.as_ref(),
        request,
        cancel,
    )?;
    if !main.fine.diagnostics.converged {
        notes.push(format!(
            "{} stopped at its iteration cap ({} iterations) before meeting its tolerance",
            main.method.name(),
            main.fine.diagnostics.iterations
        ));
    }

    let mut comparisons = Vec::new();
    if !options.compare_methods.is_empty() {
        clock.begin(stage::COMPARE)?;
        let n = options.compare_methods.len();
        for (i, name) in options.compare_methods.iter().enumerate() {
            let method = super::compared_method(name, options)?;
            let summary = match register_and_score(
                &method,
                &initial,
                &segmented,
                &target,
                landmarks_stage.as_ref(),
                request,
                cancel,
            ) {
                Ok((_, s)) => s,
                Err(PipelineError::Cancelled) => return Err(PipelineError::Cancelled),
                // a compared method that fails is a finding, not a failed job
                Err(e) => MethodSummary {
                    method: name.clone(),
                    parameters: method.params_json(),
                    diagnostics: None,
                    fit: None,
                    truth: None,
                    error: Some(e.to_string()),
                },
            };
            comparisons.push(summary);
            clock.advance((i + 1) as f64 / n as f64);
        }
    }

    clock.begin(stage::RESAMPLE)?;
    let fusion_options = crate::fusion::FusionOptions {
        interpolation: options.interpolation,
        fill: f32::NAN, // marks voxels outside the SPECT field of view; zeroed below
        ..crate::fusion::FusionOptions::default()
    };
    let mut fused = fuse(
        &spect,
        &cta.geometry,
        &main.spect_to_cta,
        &fusion_options,
        cancel,
    )
    .map_err(PipelineError::from_fusion)?;
    if fused.inverse_consistency.folded_nodes > 0 {
        notes.push(format!(
            "the {} displacement folds at {} of the inverse lattice nodes (worst residual {:.2} mm); \
             they were filled from their neighbours: inverse consistency there is {:.2} mm at worst",
            main.method.name(),
            fused.inverse_consistency.folded_nodes,
            fused.inverse_consistency.folded_residual_max_mm,
            fused.inverse_consistency.cell_centres_max_mm,
        ));
    }
    let overlap = OverlapSummary::of(&fused.spect_on_cta);
    fused
        .spect_on_cta
        .data
        .iter_mut()
        .filter(|v| v.is_nan())
        .for_each(|v| *v = 0.0);

    clock.begin(stage::WRITE)?;
    let mut out = Artifacts::new(&request.output_dir);
    out.imaging(artifact::SPECT_ON_CTA, |p| {
        crate::imaging::write_nifti_gz(p, &fused.spect_on_cta)
    })?;
    out.imaging(names::DISPLACEMENT, |p| {
        write_displacement_nifti_gz(p, &fused.field).map_err(|e| match e {
            FusionError::Io(io) => ImagingError::Io(io),
            other => ImagingError::Io(std::io::Error::other(other.to_string())),
        })
    })?;
    let record = TransformRecord::new(
        main.method.name(),
        &main.initial,
        &main.fine.transform,
        main.method.params_json(),
        main.fine.diagnostics.clone(),
        Some((
            names::DISPLACEMENT,
            &fused.field,
            &fused.inverse_consistency,
        )),
    )
    .map_err(PipelineError::from_fusion)?;
    out.json(artifact::TRANSFORM, &record)?;
    let tfm = itk_affine_tfm(
        &linear_part_cta_to_spect(&main.spect_to_cta).map_err(PipelineError::from_fusion)?,
    );
    out.bytes(
        names::TRANSFORM_TFM,
        "text/plain; charset=utf-8",
        tfm.as_bytes(),
    )?;
    clock.advance(0.3);
    out.imaging(names::CTA_LABELS, |p| {
        crate::imaging::write_nifti_labels_gz(p, &segmented.cta.labels)
    })?;
    out.imaging(names::SPECT_LABELS, |p| {
        crate::imaging::write_nifti_labels_gz(p, &segmented.spect.labels)
    })?;
    out.points(names::CTA_LV_PLY, &segmented.cta.lv_surface)?;
    out.points(names::CTA_RV_PLY, &segmented.cta.rv_surface)?;
    out.points(names::SPECT_LV_PLY, &segmented.spect.lv_surface)?;
    let registered = main.spect_to_cta.apply_all(&segmented.spect.lv_surface);
    out.points(names::SPECT_LV_REGISTERED_PLY, &registered)?;
    let mut figures = Vec::new();
    if let Some(stage) = &landmarks_stage {
        let mut both = stage.cta.landmarks.ordered();
        both.extend(
            main.spect_to_cta
                .apply_all(&stage.spect.landmarks.ordered()),
        );
        out.points(names::LANDMARKS_PLY, &both)?;
        out.json(
            names::LANDMARKS_JSON,
            &serde_json::json!({
                "order": "landmarks.ply: the CTA landmarks [apex, groove_a..., groove_b...] then the registered SPECT landmarks in the same order",
                "cta": stage.cta,
                "spect": stage.spect,
                "coarse": stage.coarse,
            }),
        )?;
        let png = crate::landmarks::debug_png(
            &segmented.cta.lv_surface,
            &segmented.cta.rv_surface,
            &segmented.spect.lv_surface,
            &stage.cta,
            &stage.spect,
            Some(&stage.coarse),
        );
        out.bytes(names::LANDMARKS_PNG, "image/png", &png)?;
        figures.push(Figure {
            title: "Landmarks".into(),
            caption: "epicardial clouds, junction planes, apex and groove landmarks of both studies, and the coarse result".into(),
            png,
        });
    }
    clock.advance(0.6);
    let lv_centre = crate::pointcloud::centroid(&segmented.cta.lv_surface)
        .unwrap_or_else(|| cta.geometry.centre());
    match fused_preview_png(
        &cta,
        &fused.spect_on_cta,
        &lv_centre,
        &PreviewOptions::default(),
    ) {
        Ok(png) => {
            out.bytes(names::PREVIEW_PNG, "image/png", &png)?;
            figures.insert(
                0,
                Figure {
                    title: "Fused preview".into(),
                    caption: "axial, coronal and sagittal planes through the LV centre: CTA grey, registered SPECT in colour".into(),
                    png,
                },
            );
        }
        Err(e) => notes.push(format!("no fused preview: {e}")),
    }
    let polar: Option<PolarMap> = match &cta_landmarks {
        Some(c) => match polar_map(
            &fused.spect_on_cta,
            0.0,
            &lv_frame(c),
            &PolarMapOptions::default(),
        ) {
            Ok(map) => Some(map),
            Err(e) => {
                notes.push(format!("no polar map: {e}"));
                None
            }
        },
        None => None,
    };
    if let Some(map) = &polar {
        let png = map.to_png().map_err(PipelineError::from_fusion)?;
        out.bytes(names::POLAR_PNG, "image/png", &png)?;
        out.json(names::POLAR_JSON, map)?;
        figures.push(Figure {
            title: "Polar map".into(),
            caption:
                "17-segment AHA bullseye of SPECT uptake on the CTA LV, LAD/LCX/RCA territories"
                    .into(),
            png,
        });
    }
    clock.end();

    // metrics: stage times, coarse, main method, comparisons, fusion
    let mut metrics = clock.stage_metrics();
    if let (Some(stage), Some(truth)) = (&landmarks_stage, options.truth.as_deref()) {
        // the coarse result alone, against the truth (the paper's Table 2 rows)
        let coarse_only =
            crate::registration::Transform::linear(stage.coarse.spect_to_cta.to_matrix());
        let source = automatic::fine_source(&segmented, Some(stage));
        let m = automatic::truth_metrics(truth, source, &coarse_only)?;
        for (name, value, unit) in [
            ("coarse.truth_mpe", m.mpe_mm, "mm"),
            ("coarse.truth_mpe_surface", m.mpe_surface_mm, "mm"),
            ("coarse.truth_ae", m.ae_deg, "deg"),
            ("coarse.truth_mge", m.mge_mm, "mm"),
            ("coarse.truth_gce", m.gce_mm, "mm"),
        ] {
            metrics.push(Metric {
                name: name.into(),
                value,
                unit: unit.into(),
            });
        }
    }
    if let Some(stage) = &landmarks_stage {
        metrics.push(Metric {
            name: "coarse.landmark_rms".into(),
            value: stage.coarse.landmark_rms_mm,
            unit: "mm".into(),
        });
        metrics.push(Metric {
            name: "coarse.scale".into(),
            value: stage.coarse.scale,
            unit: "1".into(),
        });
    }
    main_summary.metrics("registration", &mut metrics);
    for c in &comparisons {
        c.metrics(&format!("compare.{}", c.method), &mut metrics);
    }
    metrics.push(Metric {
        name: "fusion.overlap_fraction".into(),
        value: overlap.fraction(),
        unit: "1".into(),
    });
    metrics.push(Metric {
        name: "fusion.inverse_consistency_max".into(),
        value: fused.inverse_consistency.cell_centres_max_mm,
        unit: "mm".into(),
    });
    metrics.push(Metric {
        name: "segmentation.cta_lv_points".into(),
        value: segmented.cta.lv_surface.len() as f64,
        unit: "1".into(),
    });
    metrics.push(Metric {
        name: "segmentation.cta_lv_base_cap_points".into(),
        value: cap_points_removed as f64,
        unit: "1".into(),
    });
    metrics.push(Metric {
        name: "segmentation.spect_lv_points".into(),
        value: segmented.spect.lv_surface.len() as f64,
        unit: "1".into(),
    });

    let models = [&segmented.cta.model, &segmented.spect.model];
    let report_json = serde_json::json!({
        "cardiofuse_version": env!("CARGO_PKG_VERSION"),
        "method": main.method.name(),
        "interpolation": options.interpolation,
        "coarse_registration": options.coarse_registration,
        "stages": clock.seconds.iter().map(|(n, s)| serde_json::json!({"name": n, "wall_time_s": s})).collect::<Vec<_>>(),
        "models": models,
        "cta": geometry_summary(&cta.geometry),
        "spect": geometry_summary(&spect.geometry),
        "coarse": landmarks_stage.as_ref().map(|s| &s.coarse),
        "spect_to_cta_linear_part": rows(&main.spect_to_cta.linear_part()),
        "registration": main_summary,
        "comparisons": comparisons,
        "fusion": {
            "path": format!("{:?}", fused.path),
            "timings": fused.timings,
            "inverse_consistency": fused.inverse_consistency,
            "overlap_fraction": overlap.fraction(),
            "spect_mean": overlap.mean(),
        },
        "polar_map": polar.as_ref().map(|m| &m.territories),
        "notes": notes,
    });
    let report_metrics: Vec<report::Metric> = metrics
        .iter()
        .filter(|m| !m.name.starts_with("stage."))
        .map(|m| report::Metric {
            name: m.name.clone(),
            value: m.value,
            unit: m.unit.clone(),
            note: if m.name.contains(".truth_") {
                "phantom truth".into()
            } else {
                "no ground truth".into()
            },
        })
        .collect();
    let html = Report {
        title: "cardiofuse SPECT/CTA fusion".into(),
        job_id: request.job_id.clone(),
        generated_at: time::OffsetDateTime::now_utc()
            .format(&time::format_description::well_known::Rfc3339)
            .unwrap_or_default(),
        method: main.method.name().into(),
        figures,
        metrics: report_metrics,
        stage_timings: clock
            .seconds
            .iter()
            .map(|(stage, seconds)| StageTiming {
                stage: stage.clone(),
                seconds: *seconds,
            })
            .collect(),
        models: models
            .iter()
            .map(|m| report::ModelVersion {
                name: m.name.clone(),
                version: m.version.clone(),
                sha256: Some(m.sha256.clone()),
            })
            .collect(),
        segments: polar.map(|m| m.segments).unwrap_or_default(),
        parameters: serde_json::to_value(options)
            .map(|mut v| {
                // the truth file is long and says nothing about what ran
                if let Some(o) = v.as_object_mut() {
                    o.remove("truth");
                }
                v
            })
            .unwrap_or(serde_json::Value::Null),
        notes,
    }
    .to_html();
    out.bytes(
        names::REPORT_HTML,
        "text/html; charset=utf-8",
        html.as_bytes(),
    )?;
    let mut report_json = report_json;
    report_json["artifacts"] = serde_json::json!(out
        .files
        .iter()
        .map(|a| a.name.clone())
        .chain([artifact::REPORT.to_string()])
        .collect::<Vec<_>>());
    out.json(artifact::REPORT, &report_json)?;
    progress.update(stage::WRITE, 1.0);
    Ok(PipelineOutput {
        artifacts: out.files,
        stage_seconds: clock.seconds,
        metrics,
    })
}
