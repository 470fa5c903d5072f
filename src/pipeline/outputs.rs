//! The `write` stage of every job: one writer for every method.
//!
//! Every job writes `spect_on_cta.nii.gz`, `displacement.nii.gz`,
//! `transform.json`, `transform.tfm`, `fused_preview.png` (when the preview
//! can be drawn), `report.html` and `report.json`, and the same results as
//! DICOM (`registration.dcm`, `deformable_registration.dcm`,
//! `spect_on_cta.dcm`, `fused_preview.dcm`: `docs/dicom-results.md`); the
//! automatic methods add what their stages found (labels, surfaces,
//! landmarks, polar map and `polar_map.dcm`). Nothing
//! is written that the job did not compute: a `scanner` job has no labels,
//! so no polar map and no landmark files.

use super::automatic::CoarseStage;
use super::clock::StageClock;
use super::job_report::{FusionSummary, GeometrySummary, JobReport, StageSeconds};
use super::source::{AutomaticParts, FusedResult, Registered};
use super::spec::TransformSource;
use super::{
    artifact, ArtifactFile, Metric, PipelineError, PipelineOutput, PipelineRequest,
    REPORT_SCHEMA_VERSION,
};
use crate::fusion::displacement_nifti::write_displacement_nifti_gz;
use crate::fusion::itk_tfm::{itk_affine_tfm, linear_part_cta_to_spect};
use crate::fusion::polar_map::{polar_map, BullseyeFrame, PolarMap, PolarMapOptions};
use crate::fusion::preview::{fused_preview_png, PreviewOptions};
use crate::fusion::report::{self, Figure, ModelVersion, Report};
use crate::fusion::transform_record::TransformRecord;
use crate::fusion::FusionError;
use crate::imaging::{Geometry, ImagingError, Volume};
use crate::landmarks::cta::CtaLandmarks;
use nalgebra::Point3;
use serde::Serialize;
use std::path::Path;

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

    fn names(&self) -> Vec<String> {
        self.files.iter().map(|a| a.name.clone()).collect()
    }
}

/// The fused volume, its field and the transform in its three forms.
fn write_transform(
    out: &mut Artifacts<'_>,
    registered: &Registered,
    fused: &FusedResult,
) -> Result<(), PipelineError> {
    let f = &fused.fused;
    out.imaging(artifact::SPECT_ON_CTA, |p| {
        crate::imaging::write_nifti_gz(p, &f.spect_on_cta)
    })?;
    out.imaging(artifact::DISPLACEMENT, |p| {
        write_displacement_nifti_gz(p, &f.field).map_err(|e| match e {
            FusionError::Io(io) => ImagingError::Io(io),
            other => ImagingError::Io(std::io::Error::other(other.to_string())),
        })
    })?;
    let record = TransformRecord::new(
        registered.method.name(),
        registered.initial.as_ref(),
        &registered.own,
        registered.parameters.clone(),
        registered.diagnostics.clone(),
        Some((artifact::DISPLACEMENT, &f.field, &f.inverse_consistency)),
    )
    .map_err(PipelineError::from_fusion)?;
    out.json(artifact::TRANSFORM, &record)?;
    let tfm = itk_affine_tfm(
        &linear_part_cta_to_spect(&registered.spect_to_cta).map_err(PipelineError::from_fusion)?,
    );
    out.bytes(
        artifact::TRANSFORM_TFM,
        "text/plain; charset=utf-8",
        tfm.as_bytes(),
    )
}

/// Labels, surfaces and landmarks of the automatic stages.
fn write_automatic(
    out: &mut Artifacts<'_>,
    parts: &AutomaticParts,
    registered: &Registered,
    figures: &mut Vec<Figure>,
) -> Result<(), PipelineError> {
    let segmented = &parts.segmented;
    out.imaging(artifact::CTA_LABELS, |p| {
        crate::imaging::write_nifti_labels_gz(p, &segmented.cta.labels)
    })?;
    out.imaging(artifact::SPECT_LABELS, |p| {
        crate::imaging::write_nifti_labels_gz(p, &segmented.spect.labels)
    })?;
    out.points(artifact::CTA_LV_PLY, &segmented.cta.lv_surface)?;
    out.points(artifact::CTA_RV_PLY, &segmented.cta.rv_surface)?;
    out.points(artifact::SPECT_LV_PLY, &segmented.spect.lv_surface)?;
    let moved = registered
        .spect_to_cta
        .apply_all(&segmented.spect.lv_surface);
    out.points(artifact::SPECT_LV_REGISTERED_PLY, &moved)?;
    if let Some(stage) = &parts.stage {
        write_landmarks(out, parts, stage, registered, figures)?;
    }
    Ok(())
}

fn write_landmarks(
    out: &mut Artifacts<'_>,
    parts: &AutomaticParts,
    stage: &CoarseStage,
    registered: &Registered,
    figures: &mut Vec<Figure>,
) -> Result<(), PipelineError> {
    let mut both = stage.cta.landmarks.ordered();
    both.extend(
        registered
            .spect_to_cta
            .apply_all(&stage.spect.landmarks.ordered()),
    );
    out.points(artifact::LANDMARKS_PLY, &both)?;
    out.json(
        artifact::LANDMARKS_JSON,
        &serde_json::json!({
            "order": "landmarks.ply: the CTA landmarks [apex, groove_a..., groove_b...] then the registered SPECT landmarks in the same order",
            "cta": stage.cta,
            "spect": stage.spect,
            "coarse": stage.coarse,
        }),
    )?;
    let segmented = &parts.segmented;
    let png = crate::landmarks::debug_png(
        &segmented.cta.lv_surface,
        &segmented.cta.rv_surface,
        &segmented.spect.lv_surface,
        &stage.cta,
        &stage.spect,
        Some(&|p: &Point3<f64>| stage.coarse.spect_to_cta.apply(p)),
    );
    out.bytes(artifact::LANDMARKS_PNG, "image/png", &png)?;
    figures.push(Figure {
        title: "Landmarks".into(),
        caption: "epicardial clouds, junction planes, apex and groove landmarks of both studies, and the coarse result".into(),
        png,
    });
    Ok(())
}

fn lv_frame(cta: &CtaLandmarks) -> BullseyeFrame {
    let last = |g: &[Point3<f64>]| g.last().copied().unwrap_or(cta.long_axis.base);
    BullseyeFrame {
        apex: cta.long_axis.apex,
        base: cta.long_axis.base,
        anterior_rv_insertion: last(&cta.landmarks.groove_a),
        inferior_rv_insertion: last(&cta.landmarks.groove_b),
    }
}

/// The fused preview, through the LV centre when the LV was segmented and
/// through the CTA grid's centre otherwise.
fn write_preview(
    out: &mut Artifacts<'_>,
    cta: &Volume<f32>,
    registered: &Registered,
    fused: &FusedResult,
    figures: &mut Vec<Figure>,
    notes: &mut Vec<String>,
) -> Result<Option<Vec<u8>>, PipelineError> {
    let (centre, caption) = match registered
        .automatic
        .as_ref()
        .and_then(|p| crate::pointcloud::centroid(&p.segmented.cta.lv_surface))
    {
        Some(c) => (c, "axial, coronal and sagittal planes through the LV centre: CTA grey, registered SPECT in colour"),
        None => (cta.geometry.centre(), "axial, coronal and sagittal planes through the centre of the CTA grid: CTA grey, SPECT in colour"),
    };
    match fused_preview_png(
        cta,
        &fused.fused.spect_on_cta,
        &centre,
        &PreviewOptions::default(),
    ) {
        Ok(png) => {
            out.bytes(artifact::PREVIEW_PNG, "image/png", &png)?;
            figures.insert(
                0,
                Figure {
                    title: "Fused preview".into(),
                    caption: caption.into(),
                    png: png.clone(),
                },
            );
            Ok(Some(png))
        }
        Err(e) => {
            notes.push(format!("no fused preview: {e}"));
            Ok(None)
        }
    }
}

/// The polar map on the CTA LV frame (automatic methods that found the CTA landmarks).
fn write_polar_map(
    out: &mut Artifacts<'_>,
    parts: Option<&AutomaticParts>,
    fused: &FusedResult,
    figures: &mut Vec<Figure>,
    notes: &mut Vec<String>,
) -> Result<Option<(PolarMap, Vec<u8>)>, PipelineError> {
    let Some(cta_landmarks) = parts.and_then(|p| p.cta_landmarks.as_ref()) else {
        return Ok(None);
    };
    let map = match polar_map(
        &fused.fused.spect_on_cta,
        0.0,
        &lv_frame(cta_landmarks),
        &PolarMapOptions::default(),
    ) {
        Ok(map) => map,
        Err(e) => {
            notes.push(format!("no polar map: {e}"));
            return Ok(None);
        }
    };
    let png = map.to_png().map_err(PipelineError::from_fusion)?;
    out.bytes(artifact::POLAR_PNG, "image/png", &png)?;
    out.json(artifact::POLAR_JSON, &map)?;
    figures.push(Figure {
        title: "Polar map".into(),
        caption: "17-segment AHA bullseye of SPECT uptake on the CTA LV, LAD/LCX/RCA territories"
            .into(),
        png: png.clone(),
    });
    Ok(Some((map, png)))
}

/// The results as DICOM (`docs/dicom-results.md`): both registrations, the
/// resampled SPECT and the pictures, in the CTA's study.
fn write_dicom(
    out: &mut Artifacts<'_>,
    request: &PipelineRequest,
    registered: &Registered,
    fused: &FusedResult,
    pictures: [Option<&[u8]>; 2],
) -> Result<(), PipelineError> {
    use crate::fusion::dicom::{self as dcm, RegistrationMethod, ResultStudy};
    let source = |volume: &Path| {
        crate::imaging::DicomSource::read_beside(volume)
            .map_err(|e| Artifacts::io_error(crate::imaging::DICOM_SOURCE_FILE, e))
    };
    let cta = source(&request.cta_volume)?;
    let spect = source(&request.spect_volume)?;
    let name = registered.method.name();
    let method = match name {
        "scanner" => RegistrationMethod::AcquisitionEquipment,
        "manual" => RegistrationMethod::Unspecified,
        _ => RegistrationMethod::ImageContent,
    };
    let study = ResultStudy::new(
        cta.as_ref(),
        spect.as_ref(),
        name,
        env!("CARGO_PKG_VERSION"),
        time::OffsetDateTime::now_utc(),
    );
    let linear = registered.spect_to_cta.linear_part();
    let f = &fused.fused;
    let encode = |name: &str, r: Result<Vec<u8>, dcm::DicomError>| {
        r.map_err(|e| Artifacts::io_error(name, std::io::Error::other(e.to_string())))
    };
    let objects = [
        (
            artifact::REGISTRATION_DCM,
            encode(
                artifact::REGISTRATION_DCM,
                dcm::spatial_registration(&study, &linear, method),
            )?,
        ),
        (
            artifact::DEFORMABLE_REGISTRATION_DCM,
            encode(
                artifact::DEFORMABLE_REGISTRATION_DCM,
                dcm::deformable_registration(&study, &linear, &f.field, method),
            )?,
        ),
        (
            artifact::SPECT_ON_CTA_DCM,
            encode(
                artifact::SPECT_ON_CTA_DCM,
                dcm::resampled_spect(&study, &f.spect_on_cta),
            )?,
        ),
    ];
    for (name, bytes) in objects {
        out.bytes(name, super::DICOM_MEDIA_TYPE, &bytes)?;
    }
    let [preview, polar] = pictures;
    for (name, png, number, description) in [
        (
            artifact::PREVIEW_DCM,
            preview,
            9004,
            "Fused SPECT/CTA planes",
        ),
        (
            artifact::POLAR_DCM,
            polar,
            9005,
            "SPECT polar map on the CTA LV",
        ),
    ] {
        if let Some(png) = png {
            let bytes = encode(
                name,
                dcm::secondary_capture(&study, png, number, description),
            )?;
            out.bytes(name, super::DICOM_MEDIA_TYPE, &bytes)?;
        }
    }
    Ok(())
}

/// Every figure of the job, stage times first.
fn job_metrics(
    clock: &StageClock<'_>,
    registered: &Registered,
    fused: &FusedResult,
) -> Vec<Metric> {
    let mut metrics = clock.stage_metrics();
    metrics.extend(registered.metrics.iter().cloned());
    metrics.push(Metric::new(
        "fusion.overlap_fraction",
        fused.overlap.fraction,
        "1",
    ));
    metrics.push(Metric::new(
        "fusion.inverse_consistency_max",
        fused.fused.inverse_consistency.cell_centres_max_mm,
        "mm",
    ));
    if let Some(parts) = &registered.automatic {
        let s = &parts.segmented;
        for (name, value) in [
            ("segmentation.cta_lv_points", s.cta.lv_surface.len()),
            (
                "segmentation.cta_lv_base_cap_points",
                parts.cap_points_removed,
            ),
            ("segmentation.spect_lv_points", s.spect.lv_surface.len()),
        ] {
            metrics.push(Metric::new(name, value as f64, "1"));
        }
    }
    metrics
}

fn models(registered: &Registered) -> Vec<ModelVersion> {
    registered.automatic.as_ref().map_or_else(Vec::new, |p| {
        [&p.segmented.cta.model, &p.segmented.spect.model]
            .iter()
            .map(|m| ModelVersion {
                name: m.name.clone(),
                version: m.version.clone(),
                sha256: Some(m.sha256.clone()),
            })
            .collect()
    })
}

/// The `write` stage (the clock is in it): every artifact, then the output.
pub(super) fn write(
    request: &PipelineRequest,
    mut clock: StageClock<'_>,
    cta: &Volume<f32>,
    spect: &Geometry,
    registered: Registered,
    fused: FusedResult,
) -> Result<PipelineOutput, PipelineError> {
    let spec = &request.options;
    let mut notes = registered.notes.clone();
    notes.extend(fused.notes.iter().cloned());
    let mut out = Artifacts::new(&request.output_dir);
    let mut figures = Vec::new();

    write_transform(&mut out, &registered, &fused)?;
    clock.advance(0.3);
    if let Some(parts) = &registered.automatic {
        write_automatic(&mut out, parts, &registered, &mut figures)?;
    }
    clock.advance(0.6);
    let preview = write_preview(&mut out, cta, &registered, &fused, &mut figures, &mut notes)?;
    let polar = write_polar_map(
        &mut out,
        registered.automatic.as_deref(),
        &fused,
        &mut figures,
        &mut notes,
    )?;
    write_dicom(
        &mut out,
        request,
        &registered,
        &fused,
        [
            preview.as_deref(),
            polar.as_ref().map(|(_, png)| png.as_slice()),
        ],
    )?;
    let polar = polar.map(|(map, _)| map);
    clock.end();

    let metrics = job_metrics(&clock, &registered, &fused);
    let models = models(&registered);
    let seconds = clock.seconds().to_vec();
    let html = Report {
        title: "cardiofuse SPECT/CTA fusion".into(),
        job_id: request.job_id.clone(),
        generated_at: time::OffsetDateTime::now_utc()
            .format(&time::format_description::well_known::Rfc3339)
            .unwrap_or_default(),
        method: registered.method.name().into(),
        figures,
        metrics: metrics
            .iter()
            .filter(|m| !m.name.starts_with("stage."))
            .map(|m| report::Measurement {
                name: m.name.clone(),
                value: m.value,
                unit: m.unit.clone(),
                note: if m.name.contains(".truth_") {
                    "phantom truth".into()
                } else {
                    "no ground truth".into()
                },
            })
            .collect(),
        stage_timings: seconds
            .iter()
            .map(|(stage, seconds)| report::StageTiming {
                stage: stage.clone(),
                seconds: *seconds,
            })
            .collect(),
        models: models.clone(),
        segments: polar
            .as_ref()
            .map(|m| m.segments.clone())
            .unwrap_or_default(),
        parameters: serde_json::to_value(spec)
            .map(|mut v| {
                // the truth file is long and says nothing about what ran
                if let Some(o) = v.as_object_mut() {
                    o.remove("truth");
                }
                v
            })
            .unwrap_or(serde_json::Value::Null),
        notes: notes.clone(),
        review: registered.review.as_ref().map(super::qa::Review::banner),
    }
    .to_html();
    out.bytes(
        artifact::REPORT_HTML,
        "text/html; charset=utf-8",
        html.as_bytes(),
    )?;

    let f = &fused.fused;
    let coarse_registration = match &spec.source {
        TransformSource::Automatic(a) => Some(a.coarse_registration),
        TransformSource::Fixed { .. } => None,
    };
    let mut artifacts = out.names();
    artifacts.push(artifact::REPORT.into());
    let report = JobReport {
        schema_version: REPORT_SCHEMA_VERSION,
        cardiofuse_version: env!("CARGO_PKG_VERSION").into(),
        method: registered.method,
        interpolation: spec.interpolation,
        coarse_registration,
        stages: seconds
            .iter()
            .map(|(name, s)| StageSeconds {
                name: name.clone(),
                wall_time_s: *s,
            })
            .collect(),
        models,
        cta: GeometrySummary::of(&cta.geometry),
        spect: GeometrySummary::of(spect),
        coarse: registered
            .automatic
            .as_ref()
            .and_then(|p| p.stage.as_ref())
            .map(|s| s.coarse.clone()),
        spect_to_cta_linear_part: rows(&registered.spect_to_cta.linear_part()),
        registration: registered.registration.clone(),
        comparisons: registered.comparisons.clone(),
        overlap: fused.overlap,
        fusion: FusionSummary {
            path: format!("{:?}", f.path),
            timings: f.timings,
            inverse_consistency: f.inverse_consistency,
        },
        polar_map: polar.map(|m| m.territories),
        needs_review: registered.review.as_ref().map(|r| r.needs_review),
        review_reasons: registered
            .review
            .as_ref()
            .map(|r| r.review_reasons.clone())
            .unwrap_or_default(),
        confidence: registered.review.as_ref().map(|r| r.confidence.clone()),
        notes,
        artifacts,
    };
    out.json(artifact::REPORT, &report)?;
    clock.finished();
    Ok(PipelineOutput {
        artifacts: out.files,
        stage_seconds: seconds,
        metrics,
        review: registered.review,
    })
}

fn rows(m: &nalgebra::Matrix4<f64>) -> super::spec::RowMajor4 {
    std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
}
