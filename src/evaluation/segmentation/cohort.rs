//! Whole-cohort tools: export training samples, and evaluate the models against
//! the phantom's truth (Dice per class, epicardial surface distance, timings).

use super::dataset::{
    cohort_cases, cta_samples, spect_samples, write_samples, DatasetError, LabelledCase, LvTruth,
    Samples, TrainingSpec,
};
use super::evaluate::{dice, surface_distance, SurfaceDistance};
use crate::phantom::{Family, Preset};
use crate::segmentation::cta::{segment_cta, CTA_LV_LABEL, CTA_RV_LABEL};
use crate::segmentation::polar::{epicardial_boundary, sample_polar_stack, PolarGrid};
use crate::segmentation::runtime::{ModelVersion, Models};
use crate::segmentation::spect::spect_polar_grid;
use crate::segmentation::spect::{segment_spect, SPECT_LV_LABEL};
use crate::segmentation::surface::surface_points;
use crate::segmentation::SegmentOptions;
use nalgebra::Point3;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Which cases to use.
#[derive(Debug, Clone, PartialEq)]
pub enum CaseSource {
    /// Case folders of a cohort written by `cardiofuse phantom cohort`.
    Folder(PathBuf),
    /// Cases generated in memory: indices `first..first + count` of the cohort with
    /// base seed `seed` (the same per-case seeds `phantom cohort` uses).
    Generated {
        /// Generator family.
        family: Family,
        /// Phantom preset.
        preset: Preset,
        /// Cohort base seed.
        seed: u64,
        /// First case index.
        first: u64,
        /// Number of cases.
        count: u64,
    },
}

impl CaseSource {
    /// Visits every case in order.
    ///
    /// # Errors
    /// The first [`DatasetError`] of reading/generating a case, or of `visit`.
    pub fn for_each(
        &self,
        mut visit: impl FnMut(LabelledCase) -> Result<(), DatasetError>,
    ) -> Result<(), DatasetError> {
        match self {
            CaseSource::Folder(dir) => {
                for case in cohort_cases(dir)? {
                    visit(LabelledCase::read(&case)?)?;
                }
            }
            CaseSource::Generated {
                family,
                preset,
                seed,
                first,
                count,
            } => {
                for index in *first..first + count {
                    visit(LabelledCase::generate(*family, *preset, *seed, index)?)?;
                }
            }
        }
        Ok(())
    }
}

/// What [`export_training_data`] wrote.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExportSummary {
    /// Case names, in order.
    pub cases: Vec<String>,
    /// CTA slices per case.
    pub cta_slices: Vec<usize>,
    /// SPECT polar images per case.
    pub spect_images: Vec<usize>,
    /// Generator family and version of generated cases (`None` for a folder).
    pub generator: Option<(String, u32)>,
}

/// Writes `cta_images.npy` / `cta_targets.npy` / `cta_case.npy` and the SPECT
/// equivalents into `out` (`*_case.npy` gives each sample's case index, for a
/// split by patient), plus `export.json`.
///
/// # Errors
/// Any [`DatasetError`].
pub fn export_training_data(
    source: &CaseSource,
    spec: &TrainingSpec,
    background_every: usize,
    out: &Path,
) -> Result<ExportSummary, DatasetError> {
    let write_err = |source| DatasetError::Write {
        path: out.to_path_buf(),
        source,
    };
    std::fs::create_dir_all(out).map_err(write_err)?;
    let empty = |s: &crate::segmentation::card::InputSpec| Samples {
        count: 0,
        height: s.input_size[0],
        width: s.input_size[1],
        images: Vec::new(),
        targets: Vec::new(),
    };
    let (mut cta, mut spect) = (empty(&spec.cta), empty(&spec.spect));
    let (mut cta_case, mut spect_case) = (Vec::<u8>::new(), Vec::<u8>::new());
    let mut summary = ExportSummary {
        cases: Vec::new(),
        cta_slices: Vec::new(),
        spect_images: Vec::new(),
        generator: match source {
            CaseSource::Generated { family, .. } => {
                Some((family.name().to_string(), family.generator_version()))
            }
            CaseSource::Folder(_) => None,
        },
    };
    source.for_each(|case| {
        let index = summary.cases.len().min(255) as u8;
        let c = cta_samples(&case, &spec.cta, background_every);
        let s = spect_samples(&case, &spec.spect)?;
        cta_case.extend(std::iter::repeat_n(index, c.count));
        spect_case.extend(std::iter::repeat_n(index, s.count));
        summary.cases.push(case.name.clone());
        summary.cta_slices.push(c.count);
        summary.spect_images.push(s.count);
        cta.extend(c);
        spect.extend(s);
        Ok(())
    })?;
    write_samples(out, "cta", &cta)?;
    write_samples(out, "spect", &spect)?;
    super::dataset::write_npy(&out.join("cta_case.npy"), &[cta_case.len()], &cta_case)?;
    super::dataset::write_npy(
        &out.join("spect_case.npy"),
        &[spect_case.len()],
        &spect_case,
    )?;
    let json = serde_json::to_string_pretty(&summary).expect("summary serialises");
    std::fs::write(out.join("export.json"), json).map_err(write_err)?;
    Ok(summary)
}

/// Quality and timing of one case.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CaseEvaluation {
    /// Case name.
    pub case: String,
    /// CTA grid dimensions.
    pub cta_dims: [usize; 3],
    /// SPECT grid dimensions.
    pub spect_dims: [usize; 3],
    /// Dice of the CTA LV epicardial region.
    pub cta_lv_dice: Option<f64>,
    /// Dice of the CTA RV epicardial region.
    pub cta_rv_dice: Option<f64>,
    /// Dice of the SPECT LV myocardium.
    pub spect_lv_dice: Option<f64>,
    /// Distance of the extracted CTA LV surface to the truth label's surface.
    pub cta_lv_surface: Option<SurfaceDistance>,
    /// Distance of the extracted CTA RV surface to the truth label's surface.
    pub cta_rv_surface: Option<SurfaceDistance>,
    /// Distance of the SPECT polar epicardium to the truth myocardium's outer surface.
    pub spect_lv_surface: Option<SurfaceDistance>,
    /// Angle (degrees) between the found SPECT LV long axis and the truth's
    /// (apex → base centre).
    pub spect_axis_error_deg: Option<f64>,
    /// Distance (mm) of the found SPECT LV apex from the truth epicardial apex.
    pub spect_apex_error_mm: Option<f64>,
    /// Wall time of CTA segmentation (inference + post-processing + surfaces), s.
    pub cta_seconds: f64,
    /// Wall time of SPECT segmentation, s.
    pub spect_seconds: f64,
    /// Error text when a stage failed on this case.
    pub error: Option<String>,
}

/// Summary over a cohort.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CohortEvaluation {
    /// Models evaluated.
    pub models: Vec<ModelVersion>,
    /// One entry per case.
    pub cases: Vec<CaseEvaluation>,
    /// Mean CTA LV Dice.
    pub mean_cta_lv_dice: Option<f64>,
    /// Mean CTA RV Dice.
    pub mean_cta_rv_dice: Option<f64>,
    /// Mean SPECT LV myocardium Dice.
    pub mean_spect_lv_dice: Option<f64>,
    /// Mean of the per-case mean CTA LV surface distances, mm.
    pub mean_cta_lv_surface_mm: Option<f64>,
    /// Mean of the per-case mean SPECT LV epicardial surface distances, mm.
    pub mean_spect_lv_surface_mm: Option<f64>,
    /// Mean SPECT LV axis error, degrees.
    pub mean_spect_axis_error_deg: Option<f64>,
    /// Mean SPECT LV apex error, mm.
    pub mean_spect_apex_error_mm: Option<f64>,
    /// Cases where a stage failed (each also carries its `error`).
    pub failures: usize,
    /// Mean CTA segmentation time, s.
    pub mean_cta_seconds: f64,
    /// Mean SPECT segmentation time, s.
    pub mean_spect_seconds: f64,
}

fn mean(values: impl Iterator<Item = Option<f64>>) -> Option<f64> {
    let v: Vec<f64> = values.flatten().collect();
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

/// The truth SPECT epicardium seen the way the network's is found: the truth
/// myocardium sampled on the same polar images, outer boundary of each row.
fn spect_truth_epicardium(
    case: &LabelledCase,
    frame: &crate::segmentation::LvFrame,
    grid: &PolarGrid,
) -> Vec<Point3<f64>> {
    let truth = case
        .spect_labels
        .map(|&l| if l == SPECT_LV_LABEL { 1.0f32 } else { 0.0 });
    let polar = sample_polar_stack(&truth, frame, grid, 0.0, &|v| v);
    epicardial_boundary(frame, grid, &polar)
}

/// Axis angle (degrees) and apex distance (mm) of a found LV frame from the truth.
pub fn frame_error(frame: &crate::segmentation::LvFrame, truth: &LvTruth) -> (f64, f64) {
    let true_axis = (truth.base_centre - truth.apex).normalize();
    let angle = frame
        .axis
        .dot(&true_axis)
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees();
    (angle, (frame.apex - truth.apex).norm())
}

/// Segments every case with `models` and compares with its truth.
///
/// # Errors
/// [`DatasetError`] when a case cannot be read; a failing segmentation is recorded
/// in that case's `error` instead.
pub fn evaluate_cohort(
    source: &CaseSource,
    models: &mut Models,
    options: &SegmentOptions,
    mut progress: impl FnMut(&CaseEvaluation),
) -> Result<CohortEvaluation, DatasetError> {
    let mut cases = Vec::new();
    source.for_each(|case| {
        let mut e = CaseEvaluation {
            case: case.name.clone(),
            cta_dims: case.cta.geometry.dims,
            spect_dims: case.spect.geometry.dims,
            cta_lv_dice: None,
            cta_rv_dice: None,
            spect_lv_dice: None,
            cta_lv_surface: None,
            cta_rv_surface: None,
            spect_lv_surface: None,
            spect_axis_error_deg: None,
            spect_apex_error_mm: None,
            cta_seconds: 0.0,
            spect_seconds: 0.0,
            error: None,
        };
        let mut errors = Vec::new();
        let t = Instant::now();
        match segment_cta(&case.cta, models, options) {
            Ok(seg) => {
                e.cta_seconds = t.elapsed().as_secs_f64();
                e.cta_lv_dice = dice(&seg.labels.data, &case.cta_labels.data, CTA_LV_LABEL);
                e.cta_rv_dice = dice(&seg.labels.data, &case.cta_labels.data, CTA_RV_LABEL);
                let smoothing = options.surface.smoothing_voxels;
                e.cta_lv_surface = surface_distance(
                    &seg.lv_surface,
                    &surface_points(&case.cta_labels, CTA_LV_LABEL, smoothing),
                );
                e.cta_rv_surface = surface_distance(
                    &seg.rv_surface,
                    &surface_points(&case.cta_labels, CTA_RV_LABEL, smoothing),
                );
            }
            Err(err) => errors.push(format!("cta: {err}")),
        }
        let t = Instant::now();
        match segment_spect(&case.spect, models, options) {
            Ok(seg) => {
                e.spect_seconds = t.elapsed().as_secs_f64();
                e.spect_lv_dice = dice(&seg.labels.data, &case.spect_labels.data, SPECT_LV_LABEL);
                if let Some(truth) = &case.spect_lv_truth {
                    let (angle, apex) = frame_error(&seg.frame, truth);
                    e.spect_axis_error_deg = Some(angle);
                    e.spect_apex_error_mm = Some(apex);
                }
                // segment_spect has accepted this card, so the grid exists
                if let Ok(grid) = spect_polar_grid(&models.spect.card().input, "spect") {
                    let truth = spect_truth_epicardium(&case, &seg.frame, &grid);
                    e.spect_lv_surface = surface_distance(&seg.lv_surface, &truth);
                }
            }
            Err(err) => errors.push(format!("spect: {err}")),
        }
        if !errors.is_empty() {
            e.error = Some(errors.join("; "));
        }
        progress(&e);
        cases.push(e);
        Ok(())
    })?;
    let n = cases.len().max(1) as f64;
    Ok(CohortEvaluation {
        models: models.versions(),
        mean_cta_lv_dice: mean(cases.iter().map(|c| c.cta_lv_dice)),
        mean_cta_rv_dice: mean(cases.iter().map(|c| c.cta_rv_dice)),
        mean_spect_lv_dice: mean(cases.iter().map(|c| c.spect_lv_dice)),
        mean_cta_lv_surface_mm: mean(cases.iter().map(|c| c.cta_lv_surface.map(|s| s.mean_mm))),
        mean_spect_lv_surface_mm: mean(cases.iter().map(|c| c.spect_lv_surface.map(|s| s.mean_mm))),
        mean_spect_axis_error_deg: mean(cases.iter().map(|c| c.spect_axis_error_deg)),
        mean_spect_apex_error_mm: mean(cases.iter().map(|c| c.spect_apex_error_mm)),
        failures: cases.iter().filter(|c| c.error.is_some()).count(),
        mean_cta_seconds: cases.iter().map(|c| c.cta_seconds).sum::<f64>() / n,
        mean_spect_seconds: cases.iter().map(|c| c.spect_seconds).sum::<f64>() / n,
        cases,
    })
}
