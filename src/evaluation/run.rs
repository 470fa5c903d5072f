//! The whole automatic chain on each case, for every method × coarse setting,
//! and the parallel loop over the cases of a cohort.

use super::case::{CaseData, CohortCase};
use super::dice::{dice_of_sorted, pulled_label_voxels};
use super::results::ResultRow;
use crate::cancel::CancelFlag;
use crate::metrics::{myocardium_agreement, PaperMetrics};
use crate::pipeline::automatic::{
    fine_source, fine_target, fit_quality, landmarks_and_coarse, method_after_coarse,
    register_fine, segment, CoarseStage, Segmented,
};
use crate::pipeline::qa;
use crate::pipeline::LandmarkStageParams;
use crate::pointcloud::write_points;
use crate::registration::{Method, Similarity, Transform};
use crate::segmentation::{ModelPool, Models, SurfaceOptions, SPECT_LV_LABEL};
use nalgebra::Point3;
use rayon::prelude::*;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

/// Per method name, the names of the parameters the user gave it.
pub type GivenParams = std::collections::HashMap<String, Vec<String>>;

/// What to run on each case.
#[derive(Debug, Clone)]
pub struct EvaluationSettings {
    /// Fine methods, each with its parameters.
    pub methods: Vec<Method>,
    /// Run each method after the coarse stage (the paper's Table 1).
    pub with_coarse: bool,
    /// Run each method from the identity, the studies' raw world positions (Table 2).
    pub without_coarse: bool,
    /// Surface extraction from the segmented masks.
    pub surface: SurfaceOptions,
    /// Landmark and coarse settings (default: the service's, patient-frame septum cue).
    pub landmarks: LandmarkStageParams,
    /// Compute the Dice of the resampled SPECT myocardium (the slowest figure).
    pub dice: bool,
    /// Per method name, the parameters the user set (`--method-params`):
    /// the coarse-stage defaults of [`method_after_coarse`] leave those alone.
    pub given_params: GivenParams,
    /// Where to keep each case's segmented surfaces and landmarks (for
    /// looking into a failure); `None`: nothing is written.
    pub debug_dir: Option<std::path::PathBuf>,
}

impl Default for EvaluationSettings {
    fn default() -> Self {
        EvaluationSettings {
            methods: Method::NAMES
                .iter()
                .filter_map(|n| Method::from_name(n, None).ok())
                .collect(),
            with_coarse: true,
            without_coarse: true,
            surface: SurfaceOptions::default(),
            landmarks: LandmarkStageParams::from_job_json(None).unwrap_or_default(),
            dice: true,
            given_params: Default::default(),
            debug_dir: None,
        }
    }
}

impl EvaluationSettings {
    /// The coarse settings to run, coarse first.
    pub fn coarse_settings(&self) -> Vec<bool> {
        [(true, self.with_coarse), (false, self.without_coarse)]
            .into_iter()
            .filter_map(|(c, on)| on.then_some(c))
            .collect()
    }
}

/// The rows of one case and how long it took, for the progress line.
#[derive(Debug, Clone)]
pub struct CaseOutcome {
    /// Case name.
    pub case: String,
    /// One row per method × setting.
    pub rows: Vec<ResultRow>,
    /// Wall time of the whole case (s).
    pub seconds: f64,
}

fn empty_row(name: &str, seed: u64, method: &Method, coarse: bool) -> ResultRow {
    ResultRow {
        case: name.to_string(),
        seed,
        method: method.name().to_string(),
        coarse,
        mpe_mm: None,
        mpe_surface_mm: None,
        ae_deg: None,
        mge_mm: None,
        gce_mm: None,
        ..Default::default()
    }
}

/// Method name of the rows that score the coarse similarity alone.
pub const COARSE_ONLY: &str = "coarse";

/// Scores the SPECT → CTA map `map` against the case's truth into `row`:
/// the paper's figures, the correspondence error over the whole truth
/// epicardium, and the displacement / segment / territory figures on the
/// true myocardium. A failure is recorded in `row.error`.
fn score(row: &mut ResultRow, case: &CaseData, map: &Transform) {
    let truth = case.points.metric_truth();
    match PaperMetrics::evaluate(&truth, |q| map.apply(q)) {
        Ok(m) => {
            row.mpe_mm = Some(m.mpe_mm);
            row.mpe_surface_mm = Some(m.mpe_surface_mm);
            row.ae_deg = Some(m.ae_deg);
            row.mge_mm = Some(m.mge_mm);
            row.gce_mm = Some(m.gce_mm);
            row.mpe_correspondence_mm = m.mpe_correspondence_mm;
        }
        Err(e) => row.error = Some(format!("metrics: {e}")),
    }
    let true_map = &case.true_spect_to_cta;
    let estimated = |x: &Point3<f64>| map.apply_inverse(x).ok();
    let true_inverse = |x: &Point3<f64>| true_map.apply_inverse(x).ok();
    match myocardium_agreement(
        &case.aha,
        &case.myocardium,
        &estimated,
        &true_inverse,
        &|y| true_map.apply(y),
    ) {
        Ok(a) => {
            row.voxel_error_mm = Some(a.displacement_mean_mm).filter(|v| v.is_finite());
            row.voxel_error_p90_mm = Some(a.displacement_p90_mm).filter(|v| v.is_finite());
            row.segment_agreement = Some(a.segment_agreement);
            row.territory_agreement = Some(a.territory_agreement);
        }
        Err(e) => row.error = Some(format!("myocardium metrics: {e}")),
    }
}

/// Fills the QA columns of a coarse row from the truth-free verdict.
#[allow(clippy::too_many_arguments)]
fn review(
    row: &mut ResultRow,
    case: &CaseData,
    segmented: &Segmented,
    stage: &CoarseStage,
    source: &[Point3<f64>],
    target: &[Point3<f64>],
    map: &Transform,
) -> Option<qa::Review> {
    let fit = match fit_quality(map, source, target, Some(stage)) {
        Ok(f) => f,
        Err(e) => {
            row.error = Some(format!("QA: {e}"));
            return None;
        }
    };
    let r = qa::assess(
        &qa::QaInputs {
            segmented,
            cta: &case.cta,
            spect: &case.spect,
            source,
            stage: Some(stage),
            axis: Some(&stage.cta.long_axis),
            spect_to_cta: map,
            fit: &fit,
            methods_difference_mm: None,
        },
        &qa::Thresholds::DEFAULT,
    );
    row.needs_review = Some(r.needs_review);
    row.review_reasons = Some(
        r.review_reasons
            .iter()
            .map(|x| x.name())
            .collect::<Vec<_>>()
            .join(";"),
    )
    .filter(|s| !s.is_empty());
    let c = &r.confidence;
    row.qa_surface_mm = Some(c.surface_residual_mean_mm);
    row.qa_landmark_mm = c.landmark_residual_mm;
    row.qa_coarse_fine_mm = c.coarse_fine_difference_mm;
    if let Some(p) = &c.roll {
        row.qa_roll_best_deg = Some(p.best_offset_deg);
        row.qa_roll_gain = Some(p.gain_at_best);
        row.qa_roll_margin = Some(p.peak_margin);
        row.qa_lv_agreement = Some(p.lv_agreement);
        row.qa_roll_signal = Some(p.peak_value);
    }
    Some(r)
}

/// Rows that all carry the same failure (a case that could not be read or segmented).
fn failed_rows(
    name: &str,
    seed: u64,
    settings: &EvaluationSettings,
    error: &str,
) -> Vec<ResultRow> {
    let mut rows = Vec::new();
    if settings.with_coarse {
        rows.push(ResultRow {
            case: name.to_string(),
            seed,
            method: COARSE_ONLY.into(),
            coarse: true,
            error: Some(error.to_string()),
            ..Default::default()
        });
    }
    for method in &settings.methods {
        for coarse in settings.coarse_settings() {
            let mut r = empty_row(name, seed, method, coarse);
            r.error = Some(error.to_string());
            rows.push(r);
        }
    }
    rows
}

/// The method as the service runs it in this setting: after the coarse stage
/// BCPD++ takes γ = [`crate::pipeline::COARSE_BCPD_GAMMA`] (the paper's γ = 10 can
/// leave the coarse basin) and λ = [`crate::pipeline::COARSE_BCPD_LAMBDA`] unless
/// the user set them, as `pipeline` does for a job.
fn for_setting(method: &Method, coarse: bool, settings: &EvaluationSettings) -> Method {
    if coarse {
        let given = settings.given_params.get(method.name());
        method_after_coarse(method.clone(), &|name| {
            given.is_some_and(|g| g.iter().any(|n| n == name))
        })
    } else {
        method.clone()
    }
}

/// Writes one row's QA verdict with its whole confidence object (the roll
/// profile included) as `qa-<method>.json` into the case's debug folder,
/// when there is one. Debug output: a write failure is logged, not raised.
fn keep_review(
    settings: &EvaluationSettings,
    case: &CaseData,
    method: &str,
    review: Option<&qa::Review>,
) {
    let (Some(dir), Some(review)) = (&settings.debug_dir, review) else {
        return;
    };
    let path = dir.join(&case.name).join(format!("qa-{method}.json"));
    let written = serde_json::to_string_pretty(review)
        .map_err(std::io::Error::other)
        .and_then(|text| {
            std::fs::create_dir_all(dir.join(&case.name))?;
            std::fs::write(&path, text)
        });
    if let Err(e) = written {
        tracing::warn!(path = %path.display(), error = %e, "could not keep the QA verdict");
    }
}

/// Writes the segmented surfaces (PLY) and the landmark stage (JSON) of one
/// case into `dir`. Debug output: a write failure is logged, not raised.
fn keep_debug(
    dir: &std::path::Path,
    segmented: &crate::pipeline::automatic::Segmented,
    stage: Option<&Result<CoarseStage, String>>,
) {
    let write = || -> Result<(), Box<dyn std::error::Error>> {
        std::fs::create_dir_all(dir)?;
        write_points(&dir.join("cta_lv.ply"), &segmented.cta.lv_surface)?;
        write_points(&dir.join("cta_rv.ply"), &segmented.cta.rv_surface)?;
        write_points(&dir.join("spect_lv.ply"), &segmented.spect.lv_surface)?;
        let json = match stage {
            Some(Ok(s)) => serde_json::json!({
                "cta": s.cta, "spect": s.spect, "coarse": s.coarse,
                "spect_segmentation_frame": segmented.spect.frame,
            }),
            Some(Err(e)) => serde_json::json!({
                "error": e, "spect_segmentation_frame": segmented.spect.frame,
            }),
            None => serde_json::json!({"coarse": "off"}),
        };
        std::fs::write(
            dir.join("landmarks.json"),
            serde_json::to_string_pretty(&json)?,
        )?;
        Ok(())
    };
    if let Err(e) = write() {
        tracing::warn!(dir = %dir.display(), error = %e, "could not keep the debug output");
    }
}

/// Runs the chain on one loaded case: segmentation of both images, landmarks
/// and coarse similarity (once), then every method from the coarse result and
/// from the identity; scores each against the truth. Failures are recorded in
/// the rows they affect, never raised.
pub fn evaluate_case(
    case: &CaseData,
    models: &mut Models,
    settings: &EvaluationSettings,
    cancel: &CancelFlag,
) -> Vec<ResultRow> {
    let seed = case.truth.seed;
    let t = Instant::now();
    let segmented = match segment(&case.cta, &case.spect, models, &settings.surface, cancel) {
        Ok(s) => s,
        Err(e) => return failed_rows(&case.name, seed, settings, &format!("segmentation: {e}")),
    };
    let segmentation_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let stage: Option<Result<CoarseStage, String>> = settings.with_coarse.then(|| {
        landmarks_and_coarse(&segmented, &case.spect, &settings.landmarks)
            .map_err(|e| format!("landmarks/coarse: {e}"))
    });
    let coarse_s = t.elapsed().as_secs_f64();
    if let Some(dir) = &settings.debug_dir {
        keep_debug(&dir.join(&case.name), &segmented, stage.as_ref());
    }
    let truth_mask = settings.dice.then(|| {
        pulled_label_voxels(
            &case.cta.geometry,
            &case.spect_labels,
            SPECT_LV_LABEL,
            &case.true_spect_to_cta,
            cancel,
        )
    });
    // the CTA LV epicardium without its valve-plane lid, as the service registers onto
    let target = fine_target(&segmented, &settings.landmarks);
    let mut rows = Vec::new();
    if let Some(stage) = &stage {
        let mut row = ResultRow {
            case: case.name.clone(),
            seed,
            method: COARSE_ONLY.into(),
            coarse: true,
            segmentation_s: Some(segmentation_s),
            coarse_s: Some(coarse_s),
            ..Default::default()
        };
        match stage {
            Ok(s) => {
                let map = Transform::linear(s.coarse.spect_to_cta.to_matrix());
                score(&mut row, case, &map);
                let source = fine_source(&segmented, Some(s));
                let r = review(&mut row, case, &segmented, s, source, &target, &map);
                keep_review(settings, case, &row.method, r.as_ref());
            }
            Err(e) => row.error = Some(e.clone()),
        }
        rows.push(row);
    }
    for method in &settings.methods {
        for coarse in settings.coarse_settings() {
            let mut row = empty_row(&case.name, seed, method, coarse);
            row.segmentation_s = Some(segmentation_s);
            let (initial, stage_ok) = if coarse {
                row.coarse_s = Some(coarse_s);
                match &stage {
                    Some(Ok(s)) => (s.coarse.spect_to_cta, Some(s)),
                    Some(Err(e)) => {
                        row.error = Some(e.clone());
                        rows.push(row);
                        continue;
                    }
                    None => unreachable!("coarse rows run only with the coarse stage"),
                }
            } else {
                (Similarity::identity(), None)
            };
            let source = fine_source(&segmented, stage_ok);
            let method = for_setting(method, coarse, settings);
            let t = Instant::now();
            let fine = register_fine(&method, &initial, source, &target, cancel);
            row.fine_s = Some(t.elapsed().as_secs_f64());
            let fine = match fine {
                Ok(f) => f,
                Err(e) => {
                    row.error = Some(format!("fine registration: {e}"));
                    rows.push(row);
                    continue;
                }
            };
            let map = &fine.spect_to_cta;
            score(&mut row, case, map);
            if let Some(s) = stage_ok {
                let r = review(&mut row, case, &segmented, s, source, &target, map);
                keep_review(settings, case, &row.method, r.as_ref());
            }
            match &truth_mask {
                Some(Ok(truth_voxels)) => {
                    match pulled_label_voxels(
                        &case.cta.geometry,
                        &case.spect_labels,
                        SPECT_LV_LABEL,
                        map,
                        cancel,
                    ) {
                        Ok(est) => row.dice = dice_of_sorted(&est, truth_voxels),
                        Err(e) => row.error = Some(e.to_string()),
                    }
                }
                Some(Err(e)) => row.error = Some(format!("truth myocardium: {e}")),
                None => {}
            }
            rows.push(row);
        }
    }
    rows
}

/// Loads and evaluates every case, `threads` cases at a time (a dedicated
/// rayon pool; each case borrows one model session set from `pool`), calling
/// `progress` as each case finishes. Returns the rows in case order.
pub fn evaluate_cohort(
    cases: &[CohortCase],
    pool: &ModelPool,
    settings: &EvaluationSettings,
    threads: usize,
    progress: &(dyn Fn(usize, usize, &CaseOutcome) + Sync),
) -> Vec<ResultRow> {
    let done = AtomicUsize::new(0);
    let cancel = CancelFlag::new();
    let run = || {
        cases
            .par_iter()
            .map(|case| {
                let t = Instant::now();
                let rows = match CaseData::load(case) {
                    Ok(data) => {
                        let mut models = pool.checkout();
                        evaluate_case(&data, &mut models, settings, &cancel)
                    }
                    Err(e) => failed_rows(&case.name, 0, settings, &format!("reading: {e}")),
                };
                let outcome = CaseOutcome {
                    case: case.name.clone(),
                    rows,
                    seconds: t.elapsed().as_secs_f64(),
                };
                let n = done.fetch_add(1, Ordering::SeqCst) + 1;
                progress(n, cases.len(), &outcome);
                outcome.rows
            })
            .collect::<Vec<_>>()
    };
    let per_case = match rayon::ThreadPoolBuilder::new()
        .num_threads(threads.max(1))
        .thread_name(|i| format!("cardiofuse-eval-{i}"))
        .build()
    {
        Ok(p) => p.install(run),
        Err(_) => run(),
    };
    per_case.into_iter().flatten().collect()
}
