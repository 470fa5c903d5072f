//! Registration accuracy in millimetres and degrees (paper §3.2), plus
//! figures that need no ground truth.
//!
//! * **MPE** (formula 15): mean distance from each CTA LV epicardial point to
//!   its nearest neighbour in the registered SPECT LV cloud. With known
//!   point-to-point correspondence, [`mean_paired_distance`] gives the
//!   stricter figure (a cloud sliding along itself scores 0 by nearest
//!   neighbour but not by correspondence).
//! * **AE** (formula 16): angle between `apex_CTA − centre_CTA` and
//!   `apex_SPECT,registered − centre_CTA`, the centre being the CTA LV cloud centroid.
//! * **MGE**: mean distance between corresponding groove landmarks (paired by
//!   index when both sets have the same count; otherwise each CTA groove
//!   point's nearest registered SPECT groove point, as formula 15).
//! * **GCE**: distance between the centres of the two groove point sets (the
//!   centre of the plane fitted to each set is the set's centroid).
//! * Truth-free: [`surface_residual`] (nearest-neighbour distances of the
//!   registered SPECT cloud to the CTA cloud) and the coarse stage's landmark
//!   residual.

pub mod territory;

pub use territory::{myocardium_agreement, AhaFrame, MyocardiumAgreement};

use crate::pointcloud::{centroid, KdTree, Pca};
use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

/// Why a metric cannot be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MetricsError {
    /// A point set is empty; there is nothing to compare.
    #[error("the {what} set is empty")]
    Empty {
        /// Which set.
        what: &'static str,
    },
    /// Paired sets differ in length; pass index-corresponding sets.
    #[error("paired sets differ in length ({left} vs {right})")]
    LengthMismatch {
        /// First set's length.
        left: usize,
        /// Second set's length.
        right: usize,
    },
    /// A coordinate is NaN/infinite, or an apex coincides with the centre (no direction).
    #[error("non-finite or degenerate input: {0}")]
    Degenerate(String),
}

fn check_finite(points: &[Point3<f64>], what: &'static str) -> Result<(), MetricsError> {
    if points.is_empty() {
        return Err(MetricsError::Empty { what });
    }
    if points
        .iter()
        .any(|p| !p.coords.iter().all(|c| c.is_finite()))
    {
        return Err(MetricsError::Degenerate(format!(
            "{what} has a non-finite coordinate"
        )));
    }
    Ok(())
}

/// Nearest-neighbour distances from each `from` point to the `to` set (mm).
fn nn_distances(from: &[Point3<f64>], to: &[Point3<f64>]) -> Result<Vec<f64>, MetricsError> {
    let tree = KdTree::new(to).map_err(|e| MetricsError::Degenerate(e.to_string()))?;
    Ok(from
        .iter()
        .map(|p| tree.nearest(p).distance_squared.sqrt())
        .collect())
}

/// MPE, formula 15: mean over CTA points of the distance to the nearest
/// registered SPECT point (mm).
///
/// # Errors
/// [`MetricsError`] for empty or non-finite sets.
pub fn mean_point_error(
    cta: &[Point3<f64>],
    registered_spect: &[Point3<f64>],
) -> Result<f64, MetricsError> {
    check_finite(cta, "CTA")?;
    check_finite(registered_spect, "registered SPECT")?;
    let d = nn_distances(cta, registered_spect)?;
    Ok(d.iter().sum::<f64>() / d.len() as f64)
}

/// Nearest registered points that place the local surface in
/// [`mean_surface_error`]: enough for a least-squares quadric patch (6
/// coefficients) with a little redundancy, about two sample spacings across.
const SURFACE_PATCH_POINTS: usize = 10;

/// MPE to the registered SPECT *surface* rather than to its nearest sample:
/// for each CTA point, the distance to the quadric patch fitted (least
/// squares, heights over the patch's own tangent plane) to its
/// [`SURFACE_PATCH_POINTS`] nearest registered points when the point lies
/// over that patch, never more than the distance to the nearest registered
/// point (which lies on the surface). With
/// samples a spacing `h` apart, the nearest-sample distance of
/// [`mean_point_error`] adds up to ≈ 0.4·h for a map that slides the surface
/// along itself (≈ 1 mm for the phantom's 2.5 mm truth sampling), which this
/// figure does not.
///
/// # Errors
/// [`MetricsError`] for empty or non-finite sets.
pub fn mean_surface_error(
    cta: &[Point3<f64>],
    registered_spect: &[Point3<f64>],
) -> Result<f64, MetricsError> {
    check_finite(cta, "CTA")?;
    check_finite(registered_spect, "registered SPECT")?;
    let tree =
        KdTree::new(registered_spect).map_err(|e| MetricsError::Degenerate(e.to_string()))?;
    let k = SURFACE_PATCH_POINTS.min(registered_spect.len());
    let total: f64 = cta
        .iter()
        .map(|x| {
            let patch: Vec<Point3<f64>> = tree
                .nearest_k(x, k)
                .iter()
                .map(|n| registered_spect[n.index])
                .collect();
            let nearest = (x - patch[0]).norm();
            distance_to_patch(x, &patch).map_or(nearest, |d| d.min(nearest))
        })
        .sum();
    Ok(total / cta.len() as f64)
}

/// Distance from `x` to the least-squares quadric through `patch` (heights
/// `h = c₀ + c₁u + c₂v + c₃u² + c₄uv + c₅v²` over the patch's tangent plane:
/// a plane alone would sit ≈ 0.1 mm inside a surface curved at 30 mm radius
/// across such a patch), to first order in the patch's slope; `None` for a
/// patch too small or degenerate to fit, or `x` not over it (past the rim of
/// a cut surface the patch says nothing).
fn distance_to_patch(x: &Point3<f64>, patch: &[Point3<f64>]) -> Option<f64> {
    if patch.len() < 6 {
        return None;
    }
    // principal axes: the two largest span the tangent plane
    let pca = Pca::of(patch)?;
    let centre = pca.mean;
    let axis = |k: usize| -> Vector3<f64> { pca.axes.column(k).into() };
    let (u, v, normal) = (axis(0), axis(1), axis(2));
    let local = |p: &Point3<f64>| {
        let d = p - centre;
        (u.dot(&d), v.dot(&d), normal.dot(&d))
    };
    let terms = |a: f64, b: f64| [1.0, a, b, a * a, a * b, b * b];
    let mut design = nalgebra::DMatrix::zeros(patch.len(), 6);
    let mut heights = nalgebra::DVector::zeros(patch.len());
    let mut radius: f64 = 0.0;
    for (row, p) in patch.iter().enumerate() {
        let (a, b, h) = local(p);
        for (col, t) in terms(a, b).into_iter().enumerate() {
            design[(row, col)] = t;
        }
        heights[row] = h;
        radius = radius.max(a.hypot(b));
    }
    let (a, b, h) = local(x);
    if a.hypot(b) > radius {
        return None;
    }
    let c = design.svd(true, true).solve(&heights, 1e-12).ok()?;
    if c.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let fitted: f64 = terms(a, b).iter().zip(c.iter()).map(|(t, k)| t * k).sum();
    let slope = Vector3::new(
        c[1] + 2.0 * c[3] * a + c[4] * b,
        c[2] + c[4] * a + 2.0 * c[5] * b,
        0.0,
    );
    Some((h - fitted).abs() / (1.0 + slope.norm_squared()).sqrt())
}

/// Mean distance between index-corresponding points (mm).
///
/// # Errors
/// [`MetricsError`] for empty, non-finite or unequal-length sets.
pub fn mean_paired_distance(a: &[Point3<f64>], b: &[Point3<f64>]) -> Result<f64, MetricsError> {
    check_finite(a, "first")?;
    check_finite(b, "second")?;
    if a.len() != b.len() {
        return Err(MetricsError::LengthMismatch {
            left: a.len(),
            right: b.len(),
        });
    }
    Ok(a.iter().zip(b).map(|(p, q)| (p - q).norm()).sum::<f64>() / a.len() as f64)
}

/// AE, formula 16: angle (degrees) between the CTA apex vector and the
/// registered SPECT apex vector, both from `cta_centre`.
///
/// # Errors
/// [`MetricsError::Degenerate`] when an apex coincides with the centre or a
/// coordinate is non-finite.
pub fn apex_angle_deg(
    cta_apex: &Point3<f64>,
    registered_spect_apex: &Point3<f64>,
    cta_centre: &Point3<f64>,
) -> Result<f64, MetricsError> {
    check_finite(
        &[*cta_apex, *registered_spect_apex, *cta_centre],
        "apex/centre",
    )?;
    let v_cta: Vector3<f64> = cta_apex - cta_centre;
    let v_spect: Vector3<f64> = registered_spect_apex - cta_centre;
    if v_cta.norm() < 1e-12 || v_spect.norm() < 1e-12 {
        return Err(MetricsError::Degenerate(
            "an apex coincides with the CTA centre".into(),
        ));
    }
    // atan2 keeps small angles accurate where acos loses them
    Ok(v_cta
        .cross(&v_spect)
        .norm()
        .atan2(v_cta.dot(&v_spect))
        .to_degrees())
}

/// MGE: mean groove landmark distance (mm); paired by index for equal
/// counts, else nearest neighbour from each CTA point.
///
/// # Errors
/// [`MetricsError`] for empty or non-finite sets.
pub fn mean_groove_error(
    cta_grooves: &[Point3<f64>],
    registered_spect_grooves: &[Point3<f64>],
) -> Result<f64, MetricsError> {
    if cta_grooves.len() == registered_spect_grooves.len() {
        mean_paired_distance(cta_grooves, registered_spect_grooves)
    } else {
        mean_point_error(cta_grooves, registered_spect_grooves)
    }
}

/// GCE: distance between the centroids of the two groove sets (mm).
///
/// # Errors
/// [`MetricsError`] for empty or non-finite sets.
pub fn groove_centre_error(
    cta_grooves: &[Point3<f64>],
    registered_spect_grooves: &[Point3<f64>],
) -> Result<f64, MetricsError> {
    check_finite(cta_grooves, "CTA grooves")?;
    check_finite(registered_spect_grooves, "registered SPECT grooves")?;
    let a = centroid(cta_grooves).ok_or(MetricsError::Empty {
        what: "CTA grooves",
    })?;
    let b = centroid(registered_spect_grooves).ok_or(MetricsError::Empty {
        what: "registered SPECT grooves",
    })?;
    Ok((a - b).norm())
}

/// Dice overlap `2|A ∩ B| / (|A| + |B|)` from the counts of both sets and of
/// their intersection; `None` when both sets are empty (nothing to compare).
/// Every Dice in the crate (segmentation, resampled myocardium) is this one.
pub fn dice(common: usize, size_a: usize, size_b: usize) -> Option<f64> {
    let total = size_a + size_b;
    (total > 0).then(|| 2.0 * common as f64 / total as f64)
}

/// The `q`-quantile (`0 ≤ q ≤ 1`) of sorted values by linear interpolation
/// between order statistics (Hyndman & Fan type 7, numpy's default).
/// `None` for an empty slice.
pub fn quantile_sorted(sorted: &[f64], q: f64) -> Option<f64> {
    if sorted.is_empty() {
        return None;
    }
    let h = (sorted.len() - 1) as f64 * q.clamp(0.0, 1.0);
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    Some(sorted[lo] + (h - lo as f64) * (sorted[hi] - sorted[lo]))
}

/// The nearest-rank percentile of sorted values: the smallest value with at
/// least a fraction `q` of them at or below it (`ceil(q·n)`-th, 1-based). The
/// one rule of the crate's p95 figures. `None` for an empty slice.
pub fn nearest_rank(sorted: &[f64], q: f64) -> Option<f64> {
    let n = sorted.len();
    (n > 0).then(|| sorted[((q * n as f64).ceil() as usize).clamp(1, n) - 1])
}

/// Distribution of nearest-neighbour distances (mm).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct SurfaceResidual {
    /// Mean.
    pub mean_mm: f64,
    /// Root mean square.
    pub rms_mm: f64,
    /// 95th percentile.
    pub p95_mm: f64,
    /// Largest.
    pub max_mm: f64,
}

/// Truth-free fit quality: distances from each registered SPECT point to the
/// nearest CTA point (the direction the registration minimises).
///
/// # Errors
/// [`MetricsError`] for empty or non-finite sets.
pub fn surface_residual(
    registered_spect: &[Point3<f64>],
    cta: &[Point3<f64>],
) -> Result<SurfaceResidual, MetricsError> {
    check_finite(cta, "CTA")?;
    check_finite(registered_spect, "registered SPECT")?;
    let mut d = nn_distances(registered_spect, cta)?;
    d.sort_by(f64::total_cmp);
    let n = d.len() as f64;
    Ok(SurfaceResidual {
        mean_mm: d.iter().sum::<f64>() / n,
        rms_mm: (d.iter().map(|x| x * x).sum::<f64>() / n).sqrt(),
        p95_mm: nearest_rank(&d, 0.95).unwrap_or(f64::NAN),
        max_mm: *d.last().unwrap_or(&0.0),
    })
}

/// Index-corresponding pairs: (SPECT-world points, their CTA-world partners).
pub type Correspondence<'a> = (&'a [Point3<f64>], &'a [Point3<f64>]);

/// Ground truth for one study, all in CTA world (mm) except the SPECT items.
#[derive(Debug, Clone, Copy)]
pub struct Truth<'a> {
    /// CTA LV epicardial cloud.
    pub cta_lv: &'a [Point3<f64>],
    /// CTA apex.
    pub cta_apex: Point3<f64>,
    /// CTA groove points.
    pub cta_grooves: &'a [Point3<f64>],
    /// SPECT LV cloud (SPECT world).
    pub spect_lv: &'a [Point3<f64>],
    /// SPECT apex (SPECT world).
    pub spect_apex: Point3<f64>,
    /// SPECT groove points (SPECT world), in the CTA grooves' order.
    pub spect_grooves: &'a [Point3<f64>],
    /// Index-corresponding pairs (SPECT world point, CTA world point), when known.
    pub correspondence: Option<Correspondence<'a>>,
}

/// The paper's four figures for one registration, plus correspondence MPE.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct PaperMetrics {
    /// MPE (mm), formula 15.
    pub mpe_mm: f64,
    /// MPE to the registered surface instead of its nearest sample (mm),
    /// [`mean_surface_error`].
    pub mpe_surface_mm: f64,
    /// AE (degrees), formula 16.
    pub ae_deg: f64,
    /// MGE (mm).
    pub mge_mm: f64,
    /// GCE (mm).
    pub gce_mm: f64,
    /// Mean distance between registered SPECT points and their true CTA partners (mm).
    pub mpe_correspondence_mm: Option<f64>,
}

impl PaperMetrics {
    /// Evaluates the SPECT → CTA map `spect_to_cta` against `truth`.
    ///
    /// # Errors
    /// [`MetricsError`] for empty, mismatched or degenerate truth.
    pub fn evaluate(
        truth: &Truth<'_>,
        spect_to_cta: impl Fn(&Point3<f64>) -> Point3<f64>,
    ) -> Result<Self, MetricsError> {
        let moved: Vec<Point3<f64>> = truth.spect_lv.iter().map(&spect_to_cta).collect();
        let centre = centroid(truth.cta_lv).ok_or(MetricsError::Empty { what: "CTA" })?;
        let grooves: Vec<Point3<f64>> = truth.spect_grooves.iter().map(&spect_to_cta).collect();
        let mpe_correspondence_mm = match truth.correspondence {
            Some((s, c)) => {
                let moved_pairs: Vec<Point3<f64>> = s.iter().map(&spect_to_cta).collect();
                Some(mean_paired_distance(&moved_pairs, c)?)
            }
            None => None,
        };
        Ok(PaperMetrics {
            mpe_mm: mean_point_error(truth.cta_lv, &moved)?,
            mpe_surface_mm: mean_surface_error(truth.cta_lv, &moved)?,
            ae_deg: apex_angle_deg(&truth.cta_apex, &spect_to_cta(&truth.spect_apex), &centre)?,
            mge_mm: mean_groove_error(truth.cta_grooves, &grooves)?,
            gce_mm: groove_centre_error(truth.cta_grooves, &grooves)?,
            mpe_correspondence_mm,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dice_from_counts_is_twice_the_overlap_over_both_sizes_and_none_when_both_are_empty() {
        // A = {0, 1, 2, 3}, B = {2, 3, 4}: |A ∩ B| = 2
        assert_eq!(dice(2, 4, 3), Some(4.0 / 7.0));
        assert_eq!(dice(3, 3, 3), Some(1.0));
        assert_eq!(dice(0, 0, 5), Some(0.0));
        assert_eq!(dice(0, 0, 0), None);
    }

    #[test]
    fn one_p95_rule_nearest_rank_counted_by_hand() {
        let v: Vec<f64> = (1..=20).map(f64::from).collect();
        // ceil(0.95 · 20) = 19th value
        assert_eq!(nearest_rank(&v, 0.95), Some(19.0));
        // ceil(12.35) = 13th of 13; the segmentation evaluation's former
        // rounded-index rule took the 12th here (round(12 · 0.95) = 11, 0-based)
        let v: Vec<f64> = (1..=13).map(f64::from).collect();
        assert_eq!(nearest_rank(&v, 0.95), Some(13.0));
        assert_eq!(nearest_rank(&[7.0], 0.95), Some(7.0));
        assert_eq!(nearest_rank(&[], 0.95), None);
        assert_eq!(nearest_rank(&v, 0.0), Some(1.0));
    }

    #[test]
    fn mpe_of_a_cloud_shifted_off_a_plane_is_the_shift() {
        let cta: Vec<Point3<f64>> = (0..10)
            .flat_map(|i| (0..10).map(move |j| Point3::new(i as f64, j as f64, 0.0)))
            .collect();
        let spect: Vec<Point3<f64>> = cta
            .iter()
            .map(|p| p + Vector3::new(0.0, 0.0, 2.5))
            .collect();
        assert!((mean_point_error(&cta, &spect).unwrap() - 2.5).abs() < 1e-12);
        assert!((mean_paired_distance(&cta, &spect).unwrap() - 2.5).abs() < 1e-12);
    }

    #[test]
    fn mpe_by_nearest_neighbour_is_blind_to_sliding_but_correspondence_is_not() {
        let cta: Vec<Point3<f64>> = (0..100).map(|i| Point3::new(i as f64, 0.0, 0.0)).collect();
        let slid: Vec<Point3<f64>> = cta
            .iter()
            .map(|p| p + Vector3::new(1.0, 0.0, 0.0))
            .collect();
        // every slid point but the last lands on a CTA point; CTA point 0 has its NN at distance 1
        assert!((mean_point_error(&cta, &slid).unwrap() - 0.01).abs() < 1e-12);
        assert!((mean_paired_distance(&slid, &cta).unwrap() - 1.0).abs() < 1e-12);
    }

    /// Points about `n` apart on a sphere of radius `r` (golden spiral).
    fn sphere(r: f64, spacing: f64) -> Vec<Point3<f64>> {
        let n = (4.0 * std::f64::consts::PI * r * r / (spacing * spacing)).round() as usize;
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        (0..n)
            .map(|i| {
                let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                let rho = (1.0 - z * z).sqrt();
                let phi = golden * i as f64;
                Point3::new(r * rho * phi.cos(), r * rho * phi.sin(), r * z)
            })
            .collect()
    }

    /// A sphere slid along itself (turned about its centre) is at distance 0
    /// from itself as a surface, though its samples moved off each other's;
    /// a concentric sphere 1 mm larger is 1 mm away by both figures.
    #[test]
    fn surface_mpe_is_blind_to_the_sampling_but_not_to_an_offset() {
        let cta = sphere(30.0, 2.5);
        let turn = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), 0.05);
        let slid: Vec<Point3<f64>> = cta.iter().map(|p| turn * p).collect();
        let nearest = mean_point_error(&cta, &slid).unwrap();
        let surface = mean_surface_error(&cta, &slid).unwrap();
        assert!(nearest > 0.6, "{nearest}");
        assert!(surface < 0.1, "{surface}");
        let larger = sphere(31.0, 2.5);
        let offset = mean_surface_error(&cta, &larger).unwrap();
        assert!((offset - 1.0).abs() < 0.05, "{offset}");
        assert!((mean_point_error(&cta, &larger).unwrap() - 1.0) > 0.1);
    }

    /// Past the rim of a cut surface the distance is to its nearest point.
    #[test]
    fn surface_mpe_past_the_rim_of_a_patch_is_the_nearest_point_distance() {
        let plane: Vec<Point3<f64>> = (0..10)
            .flat_map(|i| (0..10).map(move |j| Point3::new(i as f64, j as f64, 0.0)))
            .collect();
        let beyond = [Point3::new(15.0, 4.0, 0.0)];
        assert!((mean_surface_error(&beyond, &plane).unwrap() - 6.0).abs() < 1e-12);
        let above = [Point3::new(4.3, 4.6, 2.0)];
        assert!((mean_surface_error(&above, &plane).unwrap() - 2.0).abs() < 1e-6);
    }

    #[test]
    fn apex_angle_of_perpendicular_and_equal_vectors() {
        let c = Point3::new(1.0, 1.0, 1.0);
        let a = Point3::new(11.0, 1.0, 1.0);
        assert!(
            (apex_angle_deg(&a, &Point3::new(1.0, 6.0, 1.0), &c).unwrap() - 90.0).abs() < 1e-12
        );
        assert!(
            apex_angle_deg(&a, &Point3::new(31.0, 1.0, 1.0), &c)
                .unwrap()
                .abs()
                < 1e-12
        );
        let tilted = Point3::new(
            1.0 + 10.0 * 30f64.to_radians().cos(),
            1.0 + 10.0 * 30f64.to_radians().sin(),
            1.0,
        );
        assert!((apex_angle_deg(&a, &tilted, &c).unwrap() - 30.0).abs() < 1e-9);
        assert!(apex_angle_deg(&c, &a, &c).is_err());
    }

    #[test]
    fn groove_errors_of_hand_made_sets() {
        let cta = vec![Point3::new(0.0, 0.0, 0.0), Point3::new(10.0, 0.0, 0.0)];
        // pairs 3 and 4 mm away; centroids (5,0,0) vs (5,3.5,0)
        let spect = vec![Point3::new(0.0, 3.0, 0.0), Point3::new(10.0, 4.0, 0.0)];
        assert!((mean_groove_error(&cta, &spect).unwrap() - 3.5).abs() < 1e-12);
        assert!((groove_centre_error(&cta, &spect).unwrap() - 3.5).abs() < 1e-12);
        // swapped order: pairs are now far apart, the centre is not
        let swapped = vec![spect[1], spect[0]];
        assert!(mean_groove_error(&cta, &swapped).unwrap() > 10.0);
        assert!((groove_centre_error(&cta, &swapped).unwrap() - 3.5).abs() < 1e-12);
        // unequal counts fall back to nearest neighbour
        let three = vec![spect[0], spect[1], Point3::new(50.0, 0.0, 0.0)];
        assert!((mean_groove_error(&cta, &three).unwrap() - 3.5).abs() < 1e-12);
    }

    #[test]
    fn surface_residual_percentiles() {
        let cta = vec![Point3::origin()];
        let spect: Vec<Point3<f64>> = (1..=20).map(|i| Point3::new(i as f64, 0.0, 0.0)).collect();
        let r = surface_residual(&spect, &cta).unwrap();
        assert!((r.mean_mm - 10.5).abs() < 1e-12);
        assert_eq!(r.p95_mm, 19.0);
        assert_eq!(r.max_mm, 20.0);
        assert!(surface_residual(&[], &cta).is_err());
    }

    #[test]
    fn identity_registration_of_identical_truth_scores_zero() {
        let lv: Vec<Point3<f64>> = (0..50)
            .map(|i| Point3::new(i as f64, (i * i) as f64 * 0.1, 3.0))
            .collect();
        let grooves = vec![lv[3], lv[10], lv[20]];
        let truth = Truth {
            cta_lv: &lv,
            cta_apex: lv[0],
            cta_grooves: &grooves,
            spect_lv: &lv,
            spect_apex: lv[0],
            spect_grooves: &grooves,
            correspondence: Some((&lv, &lv)),
        };
        let m = PaperMetrics::evaluate(&truth, |p| *p).unwrap();
        assert_eq!(
            (m.mpe_mm, m.ae_deg, m.mge_mm, m.gce_mm),
            (0.0, 0.0, 0.0, 0.0)
        );
        assert_eq!(m.mpe_correspondence_mm, Some(0.0));
        let shifted = PaperMetrics::evaluate(&truth, |p| p + Vector3::new(0.0, 0.0, 1.0)).unwrap();
        assert!((shifted.gce_mm - 1.0).abs() < 1e-12 && (shifted.mge_mm - 1.0).abs() < 1e-12);
    }
}
