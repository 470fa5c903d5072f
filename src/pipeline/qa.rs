//! Registration QA without ground truth (issue 16): a `confidence` object
//! and `needs_review` with its reasons, for every automatic job.
//!
//! The signals, each cheap next to the registration:
//!
//! - the surface residual of the registered SPECT epicardium (mean, mm) and
//!   the landmark residual after registration (mm): a fit that did not close;
//! - the coarse/fine disagreement: mean distance between the SPECT
//!   epicardium moved by the coarse similarity alone and by the whole map
//!   (the fine stage walked far from where the landmarks put it);
//! - the compared methods' largest departure from the main transform, when
//!   the job compares methods;
//! - the **roll profile**: how well the SPECT uptake matches the CTA
//!   myocardium when the registered SPECT is turned about the CTA LV long
//!   axis by a few angles around the estimate. The agreement at each angle
//!   is the R² of the SPECT counts regressed on two CTA indicators, LV
//!   myocardium (LV epicardial region minus its contrast blood pool) and RV
//!   wall (RV region minus its blood pool), over the labelled CTA voxels.
//!   A roll error that no surface figure sees shows as a profile peaking
//!   away from 0° (`roll_off_peak`) or not peaking at all (`roll_ambiguous`).
//!
//! Thresholds ([`Thresholds::DEFAULT`]) were chosen on the tuning cohorts
//! named in docs/registration.md and measured on fresh ones
//! (docs/evaluation.md).

use super::automatic::{CoarseStage, FitQuality, Segmented};
use crate::imaging::resample::Interpolant;
use crate::imaging::{Interpolation, Volume};
use crate::landmarks::LongAxis;
use crate::registration::Transform;
use crate::segmentation::{CTA_LV_LABEL, CTA_RV_LABEL};
use nalgebra::{Matrix3, Point3, Rotation3, Unit, Vector3};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// Why a job needs review. A closed set: the `/metrics` counter of flagged
/// jobs takes these names as its label values.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize, ToSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum ReviewReason {
    /// The registered SPECT epicardium stays far from the CTA one.
    SurfaceResidualHigh,
    /// Paired landmarks stay far apart after registration.
    LandmarkResidualHigh,
    /// The fine stage moved the SPECT far from the coarse stage's placement.
    CoarseFineDisagree,
    /// A compared method's transform departs far from the main one.
    MethodsDisagree,
    /// The uptake/myocardium agreement peaks at another roll about the long axis.
    RollOffPeak,
    /// The agreement does not single out the estimated roll: a far roll fits
    /// clearly better, or there is too little RV uptake to tell.
    RollAmbiguous,
    /// The SPECT uptake hardly follows the CTA LV myocardium at all: the
    /// registration is far off (a shift, a flip), whatever the roll.
    UptakeMismatch,
    /// The coarse (landmark) stage was off: nothing fixed the roll.
    CoarseStageOff,
    /// A QA signal could not be computed (too few labelled voxels, no LV axis).
    QaIncomplete,
}

impl ReviewReason {
    /// Every reason, in label order.
    pub const ALL: [ReviewReason; 9] = [
        ReviewReason::SurfaceResidualHigh,
        ReviewReason::LandmarkResidualHigh,
        ReviewReason::CoarseFineDisagree,
        ReviewReason::MethodsDisagree,
        ReviewReason::RollOffPeak,
        ReviewReason::RollAmbiguous,
        ReviewReason::UptakeMismatch,
        ReviewReason::CoarseStageOff,
        ReviewReason::QaIncomplete,
    ];

    /// The snake_case name (JSON value and `/metrics` label).
    pub fn name(self) -> &'static str {
        match self {
            ReviewReason::SurfaceResidualHigh => "surface_residual_high",
            ReviewReason::LandmarkResidualHigh => "landmark_residual_high",
            ReviewReason::CoarseFineDisagree => "coarse_fine_disagree",
            ReviewReason::MethodsDisagree => "methods_disagree",
            ReviewReason::RollOffPeak => "roll_off_peak",
            ReviewReason::RollAmbiguous => "roll_ambiguous",
            ReviewReason::UptakeMismatch => "uptake_mismatch",
            ReviewReason::CoarseStageOff => "coarse_stage_off",
            ReviewReason::QaIncomplete => "qa_incomplete",
        }
    }

    /// The reason named `name` ([`ReviewReason::name`]).
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|r| r.name() == name)
    }
}

/// The roll objective sampled around the estimate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RollProfile {
    /// Roll angles about the CTA LV long axis (degrees; 0 = the estimate).
    pub angles_deg: Vec<f64>,
    /// Uptake/myocardium agreement at each angle: the share of the SPECT
    /// counts' variance that the CTA RV wall explains beyond the LV
    /// myocardium (R² with both indicators minus R² with the LV one).
    pub agreement: Vec<f64>,
    /// The angle of the largest agreement.
    pub best_offset_deg: f64,
    /// Agreement at the best angle minus at 0°, relative to the best (0–1).
    pub gain_at_best: f64,
    /// Agreement at 0° minus the largest at |angle| ≥ the far roll,
    /// relative to the best (≤ 1; negative when a far roll fits better).
    pub peak_margin: f64,
    /// The largest agreement (R² added by the RV wall): how much RV uptake
    /// there is to fix the roll with.
    pub peak_value: f64,
    /// R² of the SPECT counts on the CTA LV myocardium alone at 0° (0–1).
    pub lv_agreement: f64,
    /// CTA voxels sampled.
    pub samples: usize,
}

/// The truth-free signals of one registration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Confidence {
    /// Mean distance of the registered SPECT epicardium to the CTA one (mm).
    pub surface_residual_mean_mm: f64,
    /// Mean paired landmark distance after registration (mm); `null` without the coarse stage.
    pub landmark_residual_mm: Option<f64>,
    /// Mean distance between the SPECT epicardium moved by the coarse
    /// similarity and by the whole map (mm); `null` without the coarse stage.
    pub coarse_fine_difference_mm: Option<f64>,
    /// Largest departure of a compared method's transform (mm); `null` without comparisons.
    pub methods_difference_mm: Option<f64>,
    /// The roll profile; `null` when it could not be computed.
    pub roll: Option<RollProfile>,
}

/// The QA verdict of one job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Review {
    /// Whether a person should check the registration before use.
    pub needs_review: bool,
    /// Why (empty when `needs_review` is false), in [`ReviewReason::ALL`] order.
    pub review_reasons: Vec<ReviewReason>,
    /// The signals the verdict was drawn from.
    pub confidence: Confidence,
}

impl ReviewReason {
    /// What the reason means, for a reader of `report.html`.
    pub fn explanation(self) -> &'static str {
        match self {
            ReviewReason::SurfaceResidualHigh => "surface residual high: the registered SPECT epicardium stays far from the CTA one",
            ReviewReason::LandmarkResidualHigh => "landmark residual high: apex and grooves stay far apart after registration",
            ReviewReason::CoarseFineDisagree => "coarse and fine transforms disagree: the fine stage moved far from the landmark placement",
            ReviewReason::MethodsDisagree => "the compared methods disagree with the main one",
            ReviewReason::RollOffPeak => "roll off peak: the SPECT uptake matches the CTA myocardium better at another rotation about the LV long axis",
            ReviewReason::RollAmbiguous => "roll ambiguous: the uptake/myocardium agreement does not single out the estimated rotation about the LV long axis (a roll 20° or more away fits clearly better, or the RV shows too little uptake to tell)",
            ReviewReason::UptakeMismatch => "uptake mismatch: the SPECT uptake hardly follows the CTA LV myocardium",
            ReviewReason::CoarseStageOff => "the coarse (landmark) stage was off: nothing fixed the rotation about the LV long axis",
            ReviewReason::QaIncomplete => "a QA signal could not be computed",
        }
    }
}

impl Review {
    /// The banner `report.html` shows first.
    pub fn banner(&self) -> crate::fusion::report::ReviewBanner {
        let c = &self.confidence;
        let mm = |v: Option<f64>| v.map_or("—".to_string(), |v| format!("{v:.2} mm"));
        let mut signals = vec![
            (
                "surface residual (mean)".to_string(),
                mm(Some(c.surface_residual_mean_mm)),
            ),
            ("landmark residual".into(), mm(c.landmark_residual_mm)),
            (
                "coarse vs fine transform".into(),
                mm(c.coarse_fine_difference_mm),
            ),
            (
                "compared methods (largest)".into(),
                mm(c.methods_difference_mm),
            ),
        ];
        if let Some(r) = &c.roll {
            signals.push((
                "roll of best agreement".into(),
                format!("{:+.0}°", r.best_offset_deg),
            ));
            signals.push((
                "roll peak margin (R²)".into(),
                format!("{:.4}", r.peak_margin),
            ));
            let profile: Vec<String> = r
                .angles_deg
                .iter()
                .zip(&r.agreement)
                .map(|(a, v)| format!("{a:+.0}°: {v:.3}"))
                .collect();
            signals.push(("roll profile (R²)".into(), profile.join(", ")));
        }
        crate::fusion::report::ReviewBanner {
            needs_review: self.needs_review,
            reasons: self
                .review_reasons
                .iter()
                .map(|r| r.explanation().to_string())
                .collect(),
            signals,
        }
    }
}

/// Flagging thresholds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Thresholds {
    /// [`ReviewReason::SurfaceResidualHigh`] above this mean residual (mm).
    pub surface_residual_mm: f64,
    /// [`ReviewReason::LandmarkResidualHigh`] above this (mm).
    pub landmark_residual_mm: f64,
    /// [`ReviewReason::CoarseFineDisagree`] above this (mm).
    pub coarse_fine_mm: f64,
    /// [`ReviewReason::MethodsDisagree`] above this (mm).
    pub methods_mm: f64,
    /// [`ReviewReason::RollOffPeak`] when the best roll is at least this far
    /// from 0° (degrees) …
    pub off_peak_deg: f64,
    /// … and gains more than this agreement (R²).
    pub off_peak_gain: f64,
    /// Rolls at least this far (degrees) count as "far" for the peak margin.
    pub far_roll_deg: f64,
    /// [`ReviewReason::RollAmbiguous`] when the relative peak margin is below this …
    pub ambiguous_margin: f64,
    /// … or the RV wall explains less than this share of the variance at its best.
    pub min_roll_signal: f64,
    /// [`ReviewReason::UptakeMismatch`] when the LV myocardium explains less than this (R²).
    pub min_lv_agreement: f64,
}

impl Thresholds {
    /// The service's thresholds (chosen on the tuning cohorts of docs/registration.md).
    pub const DEFAULT: Thresholds = Thresholds {
        surface_residual_mm: 3.0,
        landmark_residual_mm: 12.0,
        coarse_fine_mm: 6.0,
        methods_mm: 10.0,
        off_peak_deg: 20.0,
        off_peak_gain: 0.5,
        far_roll_deg: 20.0,
        ambiguous_margin: -0.2,
        min_roll_signal: 0.001,
        min_lv_agreement: 0.2,
    };
}

/// Roll angles sampled (degrees).
pub const ROLL_ANGLES_DEG: [f64; 9] = [-45.0, -30.0, -20.0, -10.0, 0.0, 10.0, 20.0, 30.0, 45.0];

/// Most CTA voxels the roll profile samples (every k-th along each axis).
const MAX_ROLL_SAMPLES: usize = 30_000;

/// Voxels of padding around the labelled ventricles in the roll samples.
const ROLL_BOX_PAD: usize = 4;

/// Fewest labelled voxels (of each kind) for a roll profile worth drawing.
const MIN_ROLL_SAMPLES: usize = 200;

/// Everything QA reads from one registration.
pub struct QaInputs<'a> {
    /// Both segmentations (CTA labels on the CTA grid, the SPECT epicardium).
    pub segmented: &'a Segmented,
    /// CTA (HU): separates the contrast blood pools from the walls.
    pub cta: &'a Volume<f32>,
    /// SPECT (counts).
    pub spect: &'a Volume<f32>,
    /// The SPECT points the fine stage registered.
    pub source: &'a [Point3<f64>],
    /// Landmarks and coarse similarity, when the coarse stage ran.
    pub stage: Option<&'a CoarseStage>,
    /// The CTA LV long axis (the roll axis), when found.
    pub axis: Option<&'a LongAxis>,
    /// The whole SPECT → CTA map.
    pub spect_to_cta: &'a Transform,
    /// Its truth-free fit.
    pub fit: &'a FitQuality,
    /// Largest departure of the compared methods (mm), when any.
    pub methods_difference_mm: Option<f64>,
}

/// Computes the signals and the verdict under `thresholds`.
pub fn assess(inputs: &QaInputs<'_>, thresholds: &Thresholds) -> Review {
    let coarse_fine_difference_mm = inputs.stage.map(|s| {
        let n = inputs.source.len().max(1) as f64;
        inputs
            .source
            .iter()
            .map(|p| (s.coarse.spect_to_cta.apply(p) - inputs.spect_to_cta.apply(p)).norm())
            .sum::<f64>()
            / n
    });
    let roll = inputs.axis.and_then(|axis| {
        roll_profile(
            &inputs.segmented.cta.labels,
            inputs.cta,
            inputs.spect,
            inputs.spect_to_cta,
            axis,
            thresholds.far_roll_deg,
        )
    });
    let confidence = Confidence {
        surface_residual_mean_mm: inputs.fit.surface_residual.mean_mm,
        landmark_residual_mm: inputs.fit.landmark_residual_mm,
        coarse_fine_difference_mm,
        methods_difference_mm: inputs.methods_difference_mm,
        roll,
    };
    verdict(confidence, inputs.stage.is_some(), thresholds)
}

/// The verdict on computed signals.
pub fn verdict(confidence: Confidence, coarse_ran: bool, t: &Thresholds) -> Review {
    // a NaN signal is not a pass
    let above = |v: Option<f64>, limit: f64| v.is_some_and(|v| v.is_nan() || v > limit);
    let mut reasons = Vec::new();
    if above(
        Some(confidence.surface_residual_mean_mm),
        t.surface_residual_mm,
    ) {
        reasons.push(ReviewReason::SurfaceResidualHigh);
    }
    if above(confidence.landmark_residual_mm, t.landmark_residual_mm) {
        reasons.push(ReviewReason::LandmarkResidualHigh);
    }
    if above(confidence.coarse_fine_difference_mm, t.coarse_fine_mm) {
        reasons.push(ReviewReason::CoarseFineDisagree);
    }
    if above(confidence.methods_difference_mm, t.methods_mm) {
        reasons.push(ReviewReason::MethodsDisagree);
    }
    match &confidence.roll {
        Some(r) => {
            if r.best_offset_deg.abs() >= t.off_peak_deg && r.gain_at_best > t.off_peak_gain {
                reasons.push(ReviewReason::RollOffPeak);
            }
            if r.peak_margin < t.ambiguous_margin || r.peak_value < t.min_roll_signal {
                reasons.push(ReviewReason::RollAmbiguous);
            }
            if r.lv_agreement.is_nan() || r.lv_agreement < t.min_lv_agreement {
                reasons.push(ReviewReason::UptakeMismatch);
            }
        }
        None => reasons.push(ReviewReason::QaIncomplete),
    }
    if !coarse_ran {
        reasons.push(ReviewReason::CoarseStageOff);
    }
    reasons.sort();
    Review {
        needs_review: !reasons.is_empty(),
        review_reasons: reasons,
        confidence,
    }
}

/// Uptake/myocardium agreement as a function of roll (see the module docs)
/// of the SPECT `spect` registered by `spect_to_cta` to the CTA `cta` with
/// labels `labels` (its grid), about the CTA LV long axis `axis`; `None` with
/// too few labelled voxels or an axis that does not map back.
pub fn roll_profile(
    labels: &Volume<u8>,
    cta: &Volume<f32>,
    spect: &Volume<f32>,
    spect_to_cta: &Transform,
    axis: &LongAxis,
    far_roll_deg: f64,
) -> Option<RollProfile> {
    if labels.geometry.dims != cta.geometry.dims {
        return None;
    }
    // the labelled region's bounding box, padded: the voxels around the
    // ventricles (no label) are where a mis-rolled RV uptake lands
    let [nx, ny, nz] = cta.geometry.dims;
    let (mut lo, mut hi) = ([usize::MAX; 3], [0usize; 3]);
    let mut lv_hu: Vec<f32> = Vec::new();
    for (n, &l) in labels.data.iter().enumerate() {
        if l != CTA_LV_LABEL && l != CTA_RV_LABEL {
            continue;
        }
        let ijk = [n % nx, (n / nx) % ny, n / (nx * ny)];
        for a in 0..3 {
            lo[a] = lo[a].min(ijk[a]);
            hi[a] = hi[a].max(ijk[a]);
        }
        if l == CTA_LV_LABEL && cta.data[n].is_finite() {
            lv_hu.push(cta.data[n]);
        }
    }
    if lv_hu.len() < MIN_ROLL_SAMPLES {
        return None;
    }
    let dims = [nx, ny, nz];
    for a in 0..3 {
        lo[a] = lo[a].saturating_sub(ROLL_BOX_PAD);
        hi[a] = (hi[a] + ROLL_BOX_PAD).min(dims[a] - 1);
    }
    // the blood pools are the bright part of each region: split the LV
    // region's HU halfway between its 10th and 90th percentiles. (Splitting
    // the RV region at its own percentiles, as its often less enhanced blood
    // suggests, flagged more correct clinical tuning cases: 36 vs 29 of 50.)
    lv_hu.sort_by(f32::total_cmp);
    let pct = |q: f64| lv_hu[((lv_hu.len() - 1) as f64 * q) as usize];
    let blood = 0.5 * (pct(0.1) + pct(0.9));
    let in_box: usize = (0..3).map(|a| hi[a] + 1 - lo[a]).product();
    // the same stride on each axis keeps the samples spread evenly
    let stride = ((in_box as f64 / MAX_ROLL_SAMPLES as f64).cbrt().ceil() as usize).max(1);
    let mut rows: Vec<(Point3<f64>, f64, f64)> = Vec::new();
    for k in (lo[2]..=hi[2]).step_by(stride) {
        for j in (lo[1]..=hi[1]).step_by(stride) {
            for i in (lo[0]..=hi[0]).step_by(stride) {
                let n = i + nx * (j + ny * k);
                let x = cta
                    .geometry
                    .index_to_point(&Point3::new(i as f64, j as f64, k as f64));
                let wall = cta.data[n] < blood;
                let l = labels.data[n];
                if let Ok(y) = spect_to_cta.apply_inverse(&x) {
                    rows.push((
                        y,
                        f64::from(u8::from(wall && l == CTA_LV_LABEL)),
                        f64::from(u8::from(wall && l == CTA_RV_LABEL)),
                    ));
                }
            }
        }
    }
    let walls = rows.iter().filter(|r| r.1 > 0.0).count();
    if walls < MIN_ROLL_SAMPLES || rows.len() < 2 * MIN_ROLL_SAMPLES {
        return None;
    }
    // the CTA axis in SPECT world: the roll turns the SPECT samples about it
    let apex = spect_to_cta.apply_inverse(&axis.apex).ok()?;
    let base = spect_to_cta.apply_inverse(&axis.base).ok()?;
    let direction = Unit::try_new(apex - base, 1e-6)?;
    let interpolant = Interpolant::new(spect, Interpolation::Trilinear);
    let to_index = spect.geometry.world_to_index();
    let mut lv_agreement = 0.0;
    let agreement: Vec<f64> = ROLL_ANGLES_DEG
        .iter()
        .map(|deg| {
            let turn = Rotation3::from_axis_angle(&direction, deg.to_radians());
            let samples: Vec<(f64, f64, f64)> = rows
                .iter()
                .map(|(y, m, r)| {
                    let q = base + turn * (y - base);
                    let s = interpolant
                        .sample(&to_index.transform_point(&q))
                        .map_or(0.0, f64::from);
                    (s, *m, *r)
                })
                .collect();
            // what the RV wall adds to the LV myocardium's explanation, when
            // the fitted RV wall looks like RV uptake at all
            let lv_only: Vec<(f64, f64, f64)> =
                samples.iter().map(|(s, m, _)| (*s, *m, 0.0)).collect();
            let lv = r_squared(&lv_only);
            if *deg == 0.0 {
                lv_agreement = lv;
            }
            let both = fit_indicators(&samples);
            if both.rv_plausible() {
                (both.r_squared - lv).max(0.0)
            } else {
                0.0
            }
        })
        .collect();
    let zero = ROLL_ANGLES_DEG.iter().position(|a| *a == 0.0)?;
    let (best, best_value) = agreement
        .iter()
        .copied()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(&b.1))?;
    let far = ROLL_ANGLES_DEG
        .iter()
        .zip(&agreement)
        .filter(|(a, _)| a.abs() >= far_roll_deg)
        .map(|(_, v)| *v)
        .fold(f64::NEG_INFINITY, f64::max);
    // relative to the peak, so that the thresholds do not depend on how
    // much RV uptake a study shows
    let scale = best_value.max(f64::MIN_POSITIVE);
    Some(RollProfile {
        angles_deg: ROLL_ANGLES_DEG.to_vec(),
        best_offset_deg: ROLL_ANGLES_DEG[best],
        gain_at_best: (best_value - agreement[zero]) / scale,
        peak_margin: (agreement[zero] - far) / scale,
        peak_value: best_value,
        lv_agreement,
        agreement,
        samples: rows.len(),
    })
}

/// The least-squares fit `s ≈ c₀ + c₁·m + c₂·r` of SPECT counts `s` on the
/// LV-myocardium and RV-wall indicators `m`, `r`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IndicatorFit {
    /// Share of the counts' variance the fit explains (0 when `s` is
    /// constant or the indicators are degenerate).
    pub r_squared: f64,
    /// `c₁`: counts of the LV myocardium above the rest.
    pub lv_weight: f64,
    /// `c₂`: counts of the RV wall above the rest (0 when it does not vary).
    pub rv_weight: f64,
}

impl IndicatorFit {
    /// Whether the fitted RV wall looks like RV uptake: warmer than its
    /// surroundings and not hotter than the LV myocardium. A colder RV wall,
    /// or one hotter than the LV, is what hot extracardiac activity (liver,
    /// bowel) turned onto the RV region produces, not evidence of the roll.
    pub fn rv_plausible(&self) -> bool {
        self.rv_weight > 0.0 && self.rv_weight <= self.lv_weight
    }
}

/// Fits `s ≈ c₀ + c₁·m + c₂·r` over `(s, m, r)` samples (see [`IndicatorFit`]).
pub fn fit_indicators(samples: &[(f64, f64, f64)]) -> IndicatorFit {
    let none = IndicatorFit {
        r_squared: 0.0,
        lv_weight: 0.0,
        rv_weight: 0.0,
    };
    let n = samples.len() as f64;
    if samples.len() < 3 {
        return none;
    }
    let mean = samples.iter().fold(Vector3::zeros(), |acc, (s, m, r)| {
        acc + Vector3::new(*s, *m, *r)
    }) / n;
    let mut cov = Matrix3::zeros();
    for (s, m, r) in samples {
        let d = Vector3::new(*s, *m, *r) - mean;
        cov += d * d.transpose();
    }
    let total = cov[(0, 0)];
    if total.is_nan() || total <= 0.0 {
        return none;
    }
    // regress on whichever indicators vary (an absent RV wall leaves one)
    let xx = nalgebra::Matrix2::new(cov[(1, 1)], cov[(1, 2)], cov[(2, 1)], cov[(2, 2)]);
    let xs = nalgebra::Vector2::new(cov[(1, 0)], cov[(2, 0)]);
    let weights = match xx.try_inverse() {
        Some(inv) => inv * xs,
        None if cov[(1, 1)] > 0.0 => nalgebra::Vector2::new(xs[0] / cov[(1, 1)], 0.0),
        None if cov[(2, 2)] > 0.0 => nalgebra::Vector2::new(0.0, xs[1] / cov[(2, 2)]),
        None => return none,
    };
    IndicatorFit {
        r_squared: (xs.dot(&weights) / total).clamp(0.0, 1.0),
        lv_weight: weights[0],
        rv_weight: weights[1],
    }
}

/// R² of the least-squares fit `s ≈ c₀ + c₁·m + c₂·r` over `(s, m, r)`
/// samples; 0 when `s` is constant or the indicators are degenerate.
pub fn r_squared(samples: &[(f64, f64, f64)]) -> f64 {
    fit_indicators(samples).r_squared
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::imaging::Geometry;

    /// A CTA/SPECT pair on one 2 mm grid: an LV tube along z (wall 12–20 mm
    /// from the axis around a contrast pool) and an RV crescent on the +x side
    /// (wall 20–24 mm, pool 24–30 mm, within ±60° of +x). The SPECT shows the
    /// LV wall at 100 and the RV wall at 40, its content turned by
    /// `spect_turn_deg` about the axis.
    fn studies(spect_turn_deg: f64) -> (Volume<u8>, Volume<f32>, Volume<f32>, LongAxis) {
        let n = 40usize;
        let geometry = Geometry {
            dims: [n, n, n],
            spacing: [2.0; 3],
            origin: [-39.0, -39.0, -39.0],
            direction: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        };
        let classify = |p: &Point3<f64>| -> (u8, f32, f32) {
            let r = p.x.hypot(p.y);
            let phi = p.y.atan2(p.x).to_degrees();
            if p.z.abs() > 30.0 {
                return (0, -50.0, 0.0);
            }
            if r < 12.0 {
                (CTA_LV_LABEL, 400.0, 5.0)
            } else if r < 20.0 {
                (CTA_LV_LABEL, 100.0, 100.0)
            } else if phi.abs() < 60.0 && r < 24.0 {
                (CTA_RV_LABEL, 100.0, 40.0)
            } else if phi.abs() < 60.0 && r < 30.0 {
                (CTA_RV_LABEL, 400.0, 5.0)
            } else {
                (0, -50.0, 0.0)
            }
        };
        let turn = Rotation3::from_axis_angle(&Vector3::z_axis(), -spect_turn_deg.to_radians());
        let mut labels = Vec::with_capacity(n * n * n);
        let mut hu = Vec::with_capacity(n * n * n);
        let mut counts = Vec::with_capacity(n * n * n);
        for k in 0..n {
            for j in 0..n {
                for i in 0..n {
                    let p = geometry.index_to_point(&Point3::new(i as f64, j as f64, k as f64));
                    let (l, h, _) = classify(&p);
                    labels.push(l);
                    hu.push(h);
                    counts.push(classify(&(turn * p)).2);
                }
            }
        }
        let axis = LongAxis {
            apex: Point3::new(0.0, 0.0, -30.0),
            base: Point3::new(0.0, 0.0, 30.0),
            apex_direction: -Vector3::z(),
        };
        (
            Volume::new(geometry.clone(), labels).unwrap(),
            Volume::new(geometry.clone(), hu).unwrap(),
            Volume::new(geometry, counts).unwrap(),
            axis,
        )
    }

    /// Oracle: with the SPECT in place the profile peaks at 0°, above every
    /// far roll; with its content turned by 30° about the axis the best roll
    /// is the 30° that undoes it, and the verdict flags the roll.
    #[test]
    fn roll_profile_peaks_where_the_rv_uptake_meets_the_rv_wall() {
        let (labels, cta, spect, axis) = studies(0.0);
        let id = Transform::identity();
        let p = roll_profile(&labels, &cta, &spect, &id, &axis, 20.0).unwrap();
        assert_eq!(p.best_offset_deg, 0.0, "{p:?}");
        assert!(p.peak_margin > 0.0 && p.gain_at_best == 0.0, "{p:?}");
        let (labels, cta, spect, axis) = studies(30.0);
        let q = roll_profile(&labels, &cta, &spect, &id, &axis, 20.0).unwrap();
        assert_eq!(q.best_offset_deg.abs(), 30.0, "{q:?}");
        assert!(q.gain_at_best > 0.1 && q.peak_margin < 0.0, "{q:?}");
        let c = Confidence {
            surface_residual_mean_mm: 1.0,
            landmark_residual_mm: None,
            coarse_fine_difference_mm: None,
            methods_difference_mm: None,
            roll: Some(q),
        };
        let v = verdict(c, true, &Thresholds::DEFAULT);
        assert!(
            v.needs_review
                && v.review_reasons
                    .iter()
                    .all(|r| matches!(r, ReviewReason::RollOffPeak | ReviewReason::RollAmbiguous)),
            "{v:?}"
        );
    }

    /// Counts built exactly as `c0 + lv·m + rv·r` on a fixed indicator layout.
    fn counts(lv: f64, rv: f64) -> Vec<(f64, f64, f64)> {
        (0..60)
            .map(|i| {
                let (m, r) = match i % 3 {
                    0 => (1.0, 0.0),
                    1 => (0.0, 1.0),
                    _ => (0.0, 0.0),
                };
                (7.0 + lv * m + rv * r + 0.01 * f64::from(i % 5), m, r)
            })
            .collect()
    }

    #[test]
    fn indicator_fit_recovers_the_weights_of_an_exact_linear_model() {
        let f = fit_indicators(&counts(30.0, 12.0));
        assert!((f.lv_weight - 30.0).abs() < 0.05, "{f:?}");
        assert!((f.rv_weight - 12.0).abs() < 0.05, "{f:?}");
        assert!(f.r_squared > 0.999, "{f:?}");
        assert!(f.rv_plausible());
    }

    /// Regression (clinical tuning cohorts, session 8): a roll that turned a
    /// hot liver onto the RV region, or left the RV wall colder than its
    /// surroundings, counted as RV agreement because only R² was looked at.
    #[test]
    fn cold_rv_wall_or_rv_hotter_than_the_lv_is_not_rv_uptake() {
        assert!(!fit_indicators(&counts(30.0, -12.0)).rv_plausible());
        assert!(!fit_indicators(&counts(30.0, 45.0)).rv_plausible());
        assert!(fit_indicators(&counts(30.0, 30.0)).rv_plausible());
    }

    #[test]
    fn r_squared_of_an_exact_fit_is_one_and_of_noise_free_constant_is_zero() {
        let exact: Vec<(f64, f64, f64)> = (0..30)
            .map(|i| {
                let m = f64::from(u8::from(i % 3 == 0));
                let r = f64::from(u8::from(i % 5 == 0));
                (2.0 + 5.0 * m + 1.5 * r, m, r)
            })
            .collect();
        assert!((r_squared(&exact) - 1.0).abs() < 1e-12);
        let flat: Vec<(f64, f64, f64)> = exact.iter().map(|(_, m, r)| (4.0, *m, *r)).collect();
        assert_eq!(r_squared(&flat), 0.0);
        // one indicator only (no RV wall): still the single-regressor R²
        let lv_only: Vec<(f64, f64, f64)> =
            exact.iter().map(|(_, m, _)| (3.0 * m, *m, 0.0)).collect();
        assert!((r_squared(&lv_only) - 1.0).abs() < 1e-12);
        // s independent of the indicators: half the samples 1, alternating with m
        let unrelated: Vec<(f64, f64, f64)> = (0..40)
            .map(|i| {
                (
                    f64::from(u8::from(i % 2 == 0)),
                    f64::from(u8::from(i % 4 < 2)),
                    0.0,
                )
            })
            .collect();
        assert!(r_squared(&unrelated) < 1e-12);
    }

    fn confidence(surface: f64, roll: Option<RollProfile>) -> Confidence {
        Confidence {
            surface_residual_mean_mm: surface,
            landmark_residual_mm: Some(2.0),
            coarse_fine_difference_mm: Some(1.0),
            methods_difference_mm: None,
            roll,
        }
    }

    fn profile(best: f64, gain: f64, margin: f64) -> RollProfile {
        RollProfile {
            angles_deg: ROLL_ANGLES_DEG.to_vec(),
            agreement: vec![0.5; ROLL_ANGLES_DEG.len()],
            best_offset_deg: best,
            gain_at_best: gain,
            peak_margin: margin,
            peak_value: 0.02,
            lv_agreement: 0.5,
            samples: 1000,
        }
    }

    #[test]
    fn verdict_names_each_signal_over_its_threshold() {
        let t = Thresholds::DEFAULT;
        let clean = verdict(confidence(1.0, Some(profile(0.0, 0.0, 0.5))), true, &t);
        assert!(!clean.needs_review && clean.review_reasons.is_empty());
        let off = verdict(confidence(1.0, Some(profile(20.0, 0.8, -0.3))), true, &t);
        assert_eq!(
            off.review_reasons,
            vec![ReviewReason::RollOffPeak, ReviewReason::RollAmbiguous]
        );
        let far = verdict(confidence(9.0, None), false, &t);
        assert_eq!(
            far.review_reasons,
            vec![
                ReviewReason::SurfaceResidualHigh,
                ReviewReason::CoarseStageOff,
                ReviewReason::QaIncomplete
            ]
        );
        // a NaN signal is not a pass
        let nan = verdict(confidence(f64::NAN, Some(profile(0.0, 0.0, 0.5))), true, &t);
        assert_eq!(nan.review_reasons, vec![ReviewReason::SurfaceResidualHigh]);
    }

    #[test]
    fn reason_names_round_trip_and_match_serde() {
        for r in ReviewReason::ALL {
            assert_eq!(ReviewReason::from_name(r.name()), Some(r));
            assert_eq!(serde_json::to_value(r).unwrap(), r.name());
        }
    }
}
