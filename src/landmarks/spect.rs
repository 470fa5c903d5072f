//! SPECT landmarks from the LV epicardial cloud alone (paper §2.2.3).
//!
//! 1. Denoise: drop points whose mean distance to their `denoise_neighbours`
//!    nearest neighbours exceeds mean + `denoise_sigma`·σ over the cloud.
//!    (The issue says ±2σ; removing the *densest* points as well would delete
//!    the apex, where polar-sampled SPECT surfaces are densest, so only the
//!    upper bound is applied.)
//! 2. Long axis: [`lv_axis::find_long_axis`], seeded by `apex_hint` (SPECT
//!    short-axis frames put the LV long axis along volume z with the apex at
//!    low z).
//! 3. Project to the short-axis plane, de-duplicate on a `dedup_grid_mm` grid,
//!    RANSAC circle ([`circle::ransac_circle`]) → the axis passes through its
//!    centre; apex and base are the extreme levels on that axis.
//! 4. Junction plane: a unit vector `u(θ)` ⟂ axis rotated in
//!    `rotation_step_deg` steps over 360°; the plane with normal `u(θ)` and
//!    centre at `plane_offset_fraction` (0.6) of the largest radius (98th
//!    percentile of the points' distances from the axis) from the
//!    axis midpoint; its *coverage* is the number of points within
//!    `plane_tolerance_mm` of it. Which side is the septum ([`SeptumCue`]):
//!    * `Anatomy`: the angle of maximum coverage (the paper). It only carries
//!      information when the LV cross-section is not round (a flattened
//!      septum); for a body of revolution every angle covers the same.
//!    * `Direction` (default): the septum lies towards a known direction in
//!      SPECT world (from the short-axis display convention: septum at the
//!      image's left, anterior at the top, i.e. −x of the SAX volume axes;
//!      map it through the volume's direction cosines with
//!      [`SeptumCue::from_sax_direction`]). The coverage search still runs
//!      within ±`prior_window_deg` and moves off the prior only when it covers
//!      at least `min_coverage_gain` (50 %) more points: on a round LV the
//!      coverage varies by ~20 % from sampling noise alone, which must not
//!      rotate a good prior.
//!    * `RvUptake`: the RV free wall's tracer uptake in the SPECT image
//!      ([`rv_uptake`], via [`detect_with_image`]). Use it when the
//!      short-axis roll is not known to follow the display convention (the
//!      phantom draws it uniformly in 0–360°, and its LV is a body of
//!      revolution, so neither `Anatomy` nor `Direction` can find the septum
//!      there; see docs/landmarks.md).
//!    * `PatientFrame` (the job default): both scanners write the patient's
//!      LPS frame, and a patient lies supine on both tables, so once the
//!      SPECT study's LV long axis agrees with the CTA's (within
//!      `max_axis_disagreement_deg`) the SPECT header is that patient frame
//!      and the CTA's septal normal is the septum prior (refined by coverage
//!      as `Direction`). When the axes disagree — a short-axis volume written
//!      without its reorientation, as the basic phantom does — the header
//!      says nothing about the roll and the RV-uptake cue decides. Hot liver
//!      or bowel next to the LV fools the RV-uptake cue (it takes the hottest
//!      annulus for the RV); the patient frame does not look at counts. If
//!      the configured apex hint gives an axis that disagrees, the search is
//!      rerun once from the CTA's apex direction (the slice-centre refinement
//!      converges to the cloud's own axis, so a header that is not a patient
//!      frame still disagrees afterwards).
//! 5. Short-axis plane, contraction search and Bézier grooves as for CTA
//!    ([`junction::grooves`]).

use super::circle::{ransac_circle, Circle, CircleParams};
use super::junction::{self, GrooveGeometry, SearchParams};
use super::lv_axis::{self, AxisParams};
use super::rv_uptake::{self, UptakeCueParams};
use super::{
    any_orthogonal, check_positive, median_spacing, validate_cloud, LandmarkError, Landmarks,
    LongAxis, Plane,
};
use crate::imaging::Volume;
use crate::pointcloud::KdTree;
use nalgebra::{Matrix3, Point2, Point3, Vector3};
use serde::{Deserialize, Serialize};
use std::collections::HashSet;

/// Fewest points accepted for the SPECT cloud.
pub const MIN_POINTS: usize = 50;

/// How the septal side is decided (see the module docs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "cue", rename_all = "snake_case", deny_unknown_fields)]
pub enum SeptumCue {
    /// Maximum coverage of the rotating plane (the paper), from LV shape alone.
    Anatomy,
    /// The septum lies towards this direction (SPECT world); refined by coverage.
    Direction {
        /// Approximate direction from the LV axis towards the septum.
        septum: Vector3<f64>,
    },
    /// The RV free wall's uptake in the SPECT image ([`rv_uptake`]); needs
    /// [`detect_with_image`]. Not refined by coverage.
    RvUptake {
        /// Annulus and smoothing settings.
        #[serde(default)]
        params: UptakeCueParams,
    },
    /// The CTA's septal normal when the two LV axes say the SPECT header is
    /// the patient frame, else the RV uptake; needs [`detect_in_context`]
    /// with the CTA frame (and the image for the fallback).
    PatientFrame {
        /// Largest angle between the SPECT and CTA LV long axes (degrees) at
        /// which the SPECT world is taken for the CTA's patient frame.
        #[serde(default = "default_max_axis_disagreement_deg")]
        max_axis_disagreement_deg: f64,
        /// Settings of the RV-uptake fallback.
        #[serde(default)]
        rv_uptake: UptakeCueParams,
    },
}

/// Default of `PatientFrame::max_axis_disagreement_deg`: a patient's
/// repositioning between the two scanners is ≲ 10°, and each axis estimate
/// adds a few degrees; a short-axis volume without its reorientation has its
/// LV axis along volume z, ≥ 20° off any heart's axis in the body.
pub const DEFAULT_MAX_AXIS_DISAGREEMENT_DEG: f64 = 20.0;

fn default_max_axis_disagreement_deg() -> f64 {
    DEFAULT_MAX_AXIS_DISAGREEMENT_DEG
}

/// The CTA's LV frame (CTA world), read by [`SeptumCue::PatientFrame`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CtaFrame {
    /// Unit base → apex direction of the CTA LV.
    pub apex_direction: Vector3<f64>,
    /// Unit normal from the LV towards the septum / RV (⟂ the axis).
    pub septal_normal: Vector3<f64>,
}

impl From<&super::cta::CtaLandmarks> for CtaFrame {
    fn from(cta: &super::cta::CtaLandmarks) -> Self {
        CtaFrame {
            apex_direction: cta.long_axis.apex_direction,
            septal_normal: cta.junction_plane.normal,
        }
    }
}

/// What the SPECT landmark search may read besides the LV cloud.
#[derive(Debug, Clone, Copy, Default)]
pub struct SpectContext<'a> {
    /// The SPECT image (SPECT world), read by the RV-uptake cue.
    pub image: Option<&'a Volume<f32>>,
    /// The CTA's LV frame, read by the patient-frame cue.
    pub cta: Option<CtaFrame>,
    /// An independent base → apex direction (the SPECT segmentation's LV
    /// frame, found in the image): used as the long axis's direction when the
    /// cloud's own axis (searched from `apex_hint`, which assumes a
    /// short-axis volume) disagrees with it.
    pub lv_axis: Option<Vector3<f64>>,
}

impl SeptumCue {
    /// The job default: [`SeptumCue::PatientFrame`] with default settings.
    pub fn patient_frame() -> Self {
        SeptumCue::PatientFrame {
            max_axis_disagreement_deg: DEFAULT_MAX_AXIS_DISAGREEMENT_DEG,
            rv_uptake: UptakeCueParams::default(),
        }
    }
}

impl SeptumCue {
    /// The short-axis display convention for a SAX volume whose direction
    /// cosines (columns: volume i, j, k axes in world) are `direction`:
    /// septum towards −i.
    pub fn from_sax_direction(direction: &Matrix3<f64>) -> Self {
        SeptumCue::Direction {
            septum: -direction.column(0).into_owned(),
        }
    }
}

impl Default for SeptumCue {
    fn default() -> Self {
        SeptumCue::from_sax_direction(&Matrix3::identity())
    }
}

/// SPECT landmark settings. Distances in mm, angles in degrees.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SpectParams {
    /// Neighbours for the denoising mean distance.
    pub denoise_neighbours: usize,
    /// Points beyond mean + this many σ of the neighbour distance are dropped.
    pub denoise_sigma: f64,
    /// Grid for de-duplicating the short-axis projection (mm).
    pub dedup_grid_mm: f64,
    /// RANSAC circle settings.
    pub circle: CircleParams,
    /// Approximate base → apex direction in SPECT world; `None`: from shape alone.
    /// Default −z (SAX convention: apex at low z).
    pub apex_hint: Option<Vector3<f64>>,
    /// How the septal side is decided.
    pub septum: SeptumCue,
    /// Rotation step of the junction-plane search (degrees).
    pub rotation_step_deg: f64,
    /// Plane centre offset from the axis, as a fraction of the largest radius.
    pub plane_offset_fraction: f64,
    /// Points within this distance of a candidate plane count as covered (mm);
    /// widened to the median point spacing like the search tolerances.
    pub plane_tolerance_mm: f64,
    /// Half-width of the coverage search around a septum direction (degrees).
    pub prior_window_deg: f64,
    /// Take the long axis's direction from [`SpectContext::lv_axis`] (a job:
    /// the SPECT segmentation's LV frame) when the cloud's own axis is more
    /// than `max_axis_conflict_deg` away from it; `false` keeps the cloud's.
    pub axis_from_image: bool,
    /// See `axis_from_image` (degrees).
    pub max_axis_conflict_deg: f64,
    /// Relative coverage gain needed to move off the septum direction.
    pub min_coverage_gain: f64,
    /// Long-axis search.
    pub axis: AxisParams,
    /// Groove search.
    pub search: SearchParams,
}

impl SpectParams {
    /// Checks every bound [`detect`] needs, without any cloud or image (a job
    /// is refused at submission rather than failing at its landmark stage).
    ///
    /// # Errors
    /// [`LandmarkError::InvalidParameter`] naming the field.
    pub fn check(&self) -> Result<(), LandmarkError> {
        check_positive("denoise_sigma", self.denoise_sigma)?;
        check_positive("dedup_grid_mm", self.dedup_grid_mm)?;
        check_positive("rotation_step_deg", self.rotation_step_deg)?;
        check_positive("plane_offset_fraction", self.plane_offset_fraction)?;
        check_positive("plane_tolerance_mm", self.plane_tolerance_mm)?;
        if self.denoise_neighbours == 0 {
            return Err(LandmarkError::InvalidParameter {
                name: "denoise_neighbours",
                reason: "must be ≥ 1".into(),
            });
        }
        match &self.septum {
            SeptumCue::RvUptake { params } => params.check(),
            SeptumCue::PatientFrame {
                max_axis_disagreement_deg,
                rv_uptake,
            } => {
                if !(0.0..=90.0).contains(max_axis_disagreement_deg) {
                    return Err(LandmarkError::InvalidParameter {
                        name: "max_axis_disagreement_deg",
                        reason: "must lie in 0–90°".into(),
                    });
                }
                rv_uptake.check()
            }
            SeptumCue::Anatomy | SeptumCue::Direction { .. } => Ok(()),
        }
    }
}

impl Default for SpectParams {
    fn default() -> Self {
        SpectParams {
            denoise_neighbours: 8,
            denoise_sigma: 2.0,
            dedup_grid_mm: 0.5,
            circle: CircleParams::default(),
            apex_hint: Some(-Vector3::z()),
            septum: SeptumCue::default(),
            rotation_step_deg: 5.0,
            plane_offset_fraction: 0.6,
            plane_tolerance_mm: 1.5,
            prior_window_deg: 30.0,
            axis_from_image: true,
            max_axis_conflict_deg: 15.0,
            min_coverage_gain: 0.5,
            axis: AxisParams::default(),
            search: SearchParams::default(),
        }
    }
}

/// What the septum search decided.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SeptumDecision {
    /// `anatomy`, `direction`, `rv_uptake` or `patient_frame` (the cue that
    /// decided: a patient-frame request that fell back reports `rv_uptake`).
    pub cue: String,
    /// Unit septal normal chosen (⟂ long axis).
    pub septal_normal: Vector3<f64>,
    /// Points covered by the chosen plane.
    pub coverage: usize,
    /// Least and most coverage over the full turn (their ratio shows how much
    /// the LV shape says about the septum: close to 1 means nothing).
    pub coverage_range: [usize; 2],
    /// Angle between the chosen normal and the prior direction (degrees; 0 for `anatomy`).
    pub moved_from_prior_deg: f64,
    /// Contrast of the RV-uptake profile (`rv_uptake` only).
    pub uptake_contrast: Option<f64>,
    /// Angle between the SPECT and CTA LV long axes (degrees), when the
    /// patient-frame cue compared them.
    #[serde(default)]
    pub axis_disagreement_deg: Option<f64>,
    /// Why the patient-frame cue fell back to the RV uptake, if it did.
    #[serde(default)]
    pub fallback_reason: Option<String>,
}

/// SPECT landmarks with everything the algorithm chose.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SpectLandmarks {
    /// Apex and grooves in the documented order.
    pub landmarks: Landmarks,
    /// LV long axis (through the RANSAC centre).
    pub long_axis: LongAxis,
    /// Junction plane (normal towards the septum).
    pub junction_plane: Plane,
    /// Short-axis plane, intersection line and candidates.
    pub grooves: GrooveGeometry,
    /// Septum decision.
    pub septum: SeptumDecision,
    /// RANSAC circle in the short-axis projection (plane coordinates about `circle_origin`).
    pub circle: Circle,
    /// Origin and in-plane axes of the projection the circle lives in.
    pub circle_frame: [Vector3<f64>; 3],
    /// Points removed by denoising.
    pub removed_outliers: usize,
    /// The denoised cloud used, for the debug picture.
    #[serde(skip)]
    pub kept_points: Vec<Point3<f64>>,
}

/// Finds the SPECT landmarks.
///
/// # Errors
/// [`LandmarkError::InvalidCloud`] for unusable clouds,
/// [`LandmarkError::NoCircle`] when RANSAC finds no LV outline,
/// [`LandmarkError::Degenerate`] for a line-like cloud or a septum direction
/// along the long axis, [`LandmarkError::GrooveNotFound`],
/// [`LandmarkError::InvalidParameter`].
pub fn detect(lv: &[Point3<f64>], params: &SpectParams) -> Result<SpectLandmarks, LandmarkError> {
    detect_in_context(lv, &SpectContext::default(), params)
}

/// [`detect`] with the SPECT image (SPECT world), which the
/// [`SeptumCue::RvUptake`] cue reads; other cues ignore it.
///
/// # Errors
/// As [`detect`].
pub fn detect_with_image(
    lv: &[Point3<f64>],
    image: &Volume<f32>,
    params: &SpectParams,
) -> Result<SpectLandmarks, LandmarkError> {
    let context = SpectContext {
        image: Some(image),
        ..SpectContext::default()
    };
    detect_in_context(lv, &context, params)
}

/// [`detect`] with everything the cues may read: the SPECT image
/// ([`SeptumCue::RvUptake`]) and the CTA's LV frame
/// ([`SeptumCue::PatientFrame`]).
///
/// # Errors
/// As [`detect`]; [`LandmarkError::InvalidParameter`] when the cue needs
/// what `context` lacks.
pub fn detect_in_context(
    lv: &[Point3<f64>],
    context: &SpectContext<'_>,
    params: &SpectParams,
) -> Result<SpectLandmarks, LandmarkError> {
    let image = context.image;
    validate_cloud(lv, "spect-lv", MIN_POINTS)?;
    params.check()?;

    let kept = denoise(lv, params.denoise_neighbours, params.denoise_sigma)?;
    validate_cloud(&kept, "spect-lv (denoised)", MIN_POINTS)?;
    let tree = KdTree::new(&kept).map_err(|source| LandmarkError::InvalidCloud {
        cloud: "spect-lv",
        source,
    })?;
    let spacing = median_spacing(&kept, &tree);

    // long axis, then the RANSAC centre in the short-axis projection
    // the cloud's own axis, searched from the short-axis hint; when an axis
    // found in the image disagrees with it, the image's is kept as it is (the
    // slice-centre refinement on a segmented cloud drifts towards whatever
    // extra blobs the segmentation kept, the image-based frame does not)
    let mut first = lv_axis::find_long_axis(&kept, params.apex_hint.as_ref(), &params.axis)?;
    if let Some(axis) = context.lv_axis.filter(|_| params.axis_from_image) {
        if first.apex_direction.angle(&axis).to_degrees() > params.max_axis_conflict_deg {
            let fixed = AxisParams {
                iterations: 0,
                ..params.axis.clone()
            };
            first = lv_axis::find_long_axis(&kept, Some(&axis), &fixed)?;
        }
    }
    let patient_frame = match (&params.septum, context.cta) {
        (SeptumCue::PatientFrame { .. }, None) => {
            return Err(LandmarkError::InvalidParameter {
                name: "septum",
                reason: "the patient_frame cue needs the CTA's LV frame (use detect_in_context)"
                    .into(),
            })
        }
        (
            SeptumCue::PatientFrame {
                max_axis_disagreement_deg,
                ..
            },
            Some(cta),
        ) => {
            let angle = |d: &Vector3<f64>| d.angle(&cta.apex_direction).to_degrees();
            if angle(&first.apex_direction) > *max_axis_disagreement_deg {
                // retry from the CTA's direction: converges to the cloud's own axis
                let retry =
                    lv_axis::find_long_axis(&kept, Some(&cta.apex_direction), &params.axis)?;
                if angle(&retry.apex_direction) <= *max_axis_disagreement_deg {
                    first = retry;
                }
            }
            Some((
                cta,
                angle(&first.apex_direction),
                *max_axis_disagreement_deg,
            ))
        }
        _ => None,
    };
    let d = first.apex_direction;
    let e1 = any_orthogonal(&d);
    let e2 = d.cross(&e1);
    let origin = first.base;
    let mut seen = HashSet::new();
    let projected: Vec<Point2<f64>> = kept
        .iter()
        .map(|p| {
            let v = p - origin;
            Point2::new(v.dot(&e1), v.dot(&e2))
        })
        .filter(|q| {
            let key = (
                (q.x / params.dedup_grid_mm).round() as i64,
                (q.y / params.dedup_grid_mm).round() as i64,
            );
            seen.insert(key)
        })
        .collect();
    let mut circle_params = params.circle.clone();
    circle_params.inlier_tolerance_mm = circle_params
        .inlier_tolerance_mm
        .max(params.search.spacing_factor * spacing);
    let circle =
        ransac_circle(&projected, &circle_params).map_err(|best| LandmarkError::NoCircle {
            best_inliers: best,
            points: projected.len(),
            needed: (params.circle.min_inlier_fraction * projected.len() as f64).ceil() as usize,
        })?;
    let axis_point = origin + e1 * circle.centre.x + e2 * circle.centre.y;
    let levels = kept.iter().map(|p| (p - axis_point).dot(&d));
    let (lo, hi) = levels.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), t| {
        (lo.min(t), hi.max(t))
    });
    let axis = LongAxis {
        apex: axis_point + d * hi,
        base: axis_point + d * lo,
        apex_direction: d,
    };

    // rotating junction plane
    let r_max = junction::robust_max_radius(&kept, &axis_point, &d);
    let mid = axis.midpoint();
    let tol = params
        .plane_tolerance_mm
        .max(params.search.spacing_factor * spacing);
    let normal_at = |theta: f64| e1 * theta.cos() + e2 * theta.sin();
    let coverage_at = |theta: f64| {
        let u = normal_at(theta);
        let centre = mid + u * (params.plane_offset_fraction * r_max);
        kept.iter()
            .filter(|p| (*p - centre).dot(&u).abs() <= tol)
            .count()
    };
    let step = params.rotation_step_deg.to_radians();
    let turns = (std::f64::consts::TAU / step).round().max(1.0) as usize;
    let full: Vec<usize> = (0..turns).map(|k| coverage_at(k as f64 * step)).collect();
    let coverage_range = [
        full.iter().copied().min().unwrap_or(0),
        full.iter().copied().max().unwrap_or(0),
    ];
    let mut uptake_contrast = None;
    let mut fallback_reason = None;
    // the septum prior, refined within ±prior_window_deg when the coverage
    // gains enough (see the module docs)
    let from_direction = |septum: &Vector3<f64>, cue: &'static str| {
        let s = septum - d * septum.dot(&d);
        if !s.norm().is_finite() || s.norm() <= 0.1 * septum.norm() {
            return Err(LandmarkError::Degenerate(
                "the septum direction is (nearly) along the LV long axis".into(),
            ));
        }
        let theta_p = s.dot(&e2).atan2(s.dot(&e1));
        let prior_cov = coverage_at(theta_p);
        let k_max = (params.prior_window_deg / params.rotation_step_deg).floor() as i64;
        let (best_theta, best_cov) = (-k_max..=k_max)
            .map(|k| theta_p + k as f64 * step)
            .map(|t| (t, coverage_at(t)))
            .fold(
                (theta_p, prior_cov),
                |acc, x| if x.1 > acc.1 { x } else { acc },
            );
        Ok(
            if best_cov as f64 >= (1.0 + params.min_coverage_gain) * prior_cov as f64 {
                (best_theta, cue, (best_theta - theta_p).abs().to_degrees())
            } else {
                (theta_p, cue, 0.0)
            },
        )
    };
    let mut from_uptake = |cue_params: &UptakeCueParams| {
        let image = image.ok_or(LandmarkError::InvalidParameter {
            name: "septum",
            reason: "the rv_uptake cue needs the SPECT image (use detect_with_image)".into(),
        })?;
        let found = rv_uptake::septum_from_rv_uptake(image, &kept, &axis, cue_params)?;
        uptake_contrast = Some(found.contrast);
        Ok::<_, LandmarkError>((
            found.septum.dot(&e2).atan2(found.septum.dot(&e1)),
            "rv_uptake",
            0.0,
        ))
    };
    let (theta, cue, moved) = match &params.septum {
        SeptumCue::RvUptake { params: cue_params } => from_uptake(cue_params)?,
        SeptumCue::PatientFrame { rv_uptake, .. } => match patient_frame {
            Some((cta, angle, max)) if angle <= max => {
                from_direction(&cta.septal_normal, "patient_frame")?
            }
            _ => {
                let angle = patient_frame.map_or(f64::NAN, |p| p.1);
                fallback_reason = Some(format!(
                    "the SPECT and CTA LV axes differ by {angle:.0}°: the SPECT header is not \
                     the CTA's patient frame"
                ));
                from_uptake(rv_uptake)?
            }
        },
        SeptumCue::Direction { septum } => from_direction(septum, "direction")?,
        SeptumCue::Anatomy => {
            // circular [1 2 1] smoothing so that one noisy angle does not win
            let smooth =
                |k: usize| full[(k + turns - 1) % turns] + 2 * full[k] + full[(k + 1) % turns];
            let best = (0..turns)
                .max_by_key(|&k| (smooth(k), std::cmp::Reverse(k)))
                .unwrap_or(0);
            (best as f64 * step, "anatomy", 0.0)
        }
    };
    let u = normal_at(theta);
    let junction_plane = Plane {
        centre: mid + u * (params.plane_offset_fraction * r_max),
        normal: u,
    };
    let (landmarks, grooves) = junction::grooves(
        &kept,
        &tree,
        spacing,
        &junction_plane,
        &axis,
        junction::Candidates::JunctionPlaneCut,
        &params.search,
    )?;
    Ok(SpectLandmarks {
        landmarks,
        long_axis: axis,
        junction_plane,
        grooves,
        septum: SeptumDecision {
            cue: cue.into(),
            septal_normal: u,
            coverage: coverage_at(theta),
            coverage_range,
            moved_from_prior_deg: moved,
            uptake_contrast,
            axis_disagreement_deg: patient_frame.map(|p| p.1),
            fallback_reason,
        },
        circle,
        circle_frame: [origin.coords, e1, e2],
        removed_outliers: lv.len() - kept.len(),
        kept_points: kept,
    })
}

/// Statistical outlier removal on the k-NN mean distance (upper bound only).
fn denoise(
    points: &[Point3<f64>],
    k: usize,
    sigmas: f64,
) -> Result<Vec<Point3<f64>>, LandmarkError> {
    let tree = KdTree::new(points).map_err(|source| LandmarkError::InvalidCloud {
        cloud: "spect-lv",
        source,
    })?;
    let mean_d: Vec<f64> = points
        .iter()
        .map(|p| {
            let nbs = tree.nearest_k(p, k + 1);
            let others = nbs.len().saturating_sub(1).max(1) as f64;
            nbs.iter()
                .skip(1)
                .map(|n| n.distance_squared.sqrt())
                .sum::<f64>()
                / others
        })
        .collect();
    let n = mean_d.len() as f64;
    let mu = mean_d.iter().sum::<f64>() / n;
    let sd = (mean_d.iter().map(|d| (d - mu).powi(2)).sum::<f64>() / n).sqrt();
    let limit = mu + sigmas * sd;
    Ok(points
        .iter()
        .zip(&mean_d)
        .filter(|(_, d)| **d <= limit)
        .map(|(p, _)| *p)
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn denoising_drops_isolated_points_and_keeps_the_surface() {
        let mut pts = Vec::new();
        for i in 0..40 {
            for j in 0..40 {
                pts.push(Point3::new(i as f64, j as f64, 0.0));
            }
        }
        pts.push(Point3::new(20.0, 20.0, 30.0));
        pts.push(Point3::new(-25.0, 5.0, 0.0));
        let kept = denoise(&pts, 8, 2.0).unwrap();
        assert_eq!(kept.len(), 1600);
        assert!(kept.iter().all(|p| p.z == 0.0 && p.x >= 0.0));
    }

    #[test]
    fn sax_convention_puts_the_septum_at_minus_i() {
        let dir = Matrix3::new(0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
        assert_eq!(
            SeptumCue::from_sax_direction(&dir),
            SeptumCue::Direction {
                septum: Vector3::new(0.0, 1.0, 0.0)
            }
        );
    }
}
