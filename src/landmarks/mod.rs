//! Automatic anatomical landmarks on epicardial point clouds (paper §2.2.2–2.2.3).
//!
//! * [`cta`]: CTA LV + RV epicardial clouds → apex and the two interventricular
//!   groove curves, from the LV–RV contact region.
//! * [`spect`]: SPECT LV epicardial cloud only → the same landmarks from LV
//!   anatomy (axis of revolution, RANSAC centre, rotating junction plane).
//!
//! Both return [`Landmarks`] in one documented order, so that index `i` of the
//! CTA set and index `i` of the SPECT set are the same anatomical point; the
//! coarse registration (`registration::coarse`) pairs them by index.
//!
//! # Landmark order
//! [`Landmarks::ordered`] is `[apex, groove_a[0..n], groove_b[0..n]]` where each
//! groove curve runs from next to the apex (index 0) to its mid-ventricular
//! groove candidate (index `n − 1`), sampled uniformly by arc length.
//! **Groove A** is the groove on the side of `septal_normal × apex_direction`
//! (septal normal: from the LV towards the RV; apex direction: from the LV
//! centroid to the apex). That rule uses only the handedness of the anatomy,
//! which every proper similarity (det R = +1) preserves, so it pairs the
//! grooves of both modalities without knowing the patient orientation. For a
//! heart in normal situs, groove A is the anterior interventricular groove
//! (LAD side) and groove B the inferior (posterior descending) groove.
//!
//! All distances are millimetres, in the world space of the input clouds
//! (LPS mm for CTA; the SPECT volume's world for SPECT).

pub mod bezier;
pub mod circle;
pub mod cta;
mod debug;
pub mod junction;
pub mod lv_axis;
pub mod rv_uptake;
pub mod spect;

pub use debug::debug_png;

use crate::pointcloud::PointCloudError;
use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

/// Number of samples on each groove curve (the paper: 9 per curve on CTA,
/// 18 in all on SPECT).
pub const DEFAULT_GROOVE_SAMPLES: usize = 9;

/// Apex and groove landmarks of one modality, in the documented order (see the
/// module docs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Landmarks {
    /// LV epicardial apex (mm).
    pub apex: Point3<f64>,
    /// Groove A (side `septal_normal × apex_direction`; anterior in normal
    /// situs), from next to the apex to the mid-ventricular candidate.
    pub groove_a: Vec<Point3<f64>>,
    /// Groove B (the other side; inferior in normal situs), same order.
    pub groove_b: Vec<Point3<f64>>,
}

impl Landmarks {
    /// `[apex, groove_a…, groove_b…]`: the order the coarse registration pairs by index.
    pub fn ordered(&self) -> Vec<Point3<f64>> {
        let mut all = Vec::with_capacity(1 + self.groove_a.len() + self.groove_b.len());
        all.push(self.apex);
        all.extend_from_slice(&self.groove_a);
        all.extend_from_slice(&self.groove_b);
        all
    }

    /// Groove landmarks only, A then B (what MGE/GCE compare).
    pub fn grooves(&self) -> Vec<Point3<f64>> {
        let mut all = self.groove_a.clone();
        all.extend_from_slice(&self.groove_b);
        all
    }

    /// The same landmarks moved by `f` (e.g. a registration).
    pub fn mapped(&self, f: impl Fn(&Point3<f64>) -> Point3<f64>) -> Landmarks {
        Landmarks {
            apex: f(&self.apex),
            groove_a: self.groove_a.iter().map(&f).collect(),
            groove_b: self.groove_b.iter().map(&f).collect(),
        }
    }
}

/// A plane through `centre` with unit `normal`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Plane {
    /// A point of the plane (mm); for fitted planes the centroid of the fitted points.
    pub centre: Point3<f64>,
    /// Unit normal.
    pub normal: Vector3<f64>,
}

impl Plane {
    /// Signed distance of `p` from the plane (mm), positive on the normal's side.
    pub fn signed_distance(&self, p: &Point3<f64>) -> f64 {
        (p - self.centre).dot(&self.normal)
    }
}

/// The LV long axis as found on one cloud.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LongAxis {
    /// Apex (mm), on the epicardial surface.
    pub apex: Point3<f64>,
    /// Base centre (mm): the axis point level with the most basal LV points.
    pub base: Point3<f64>,
    /// Unit direction from the base towards the apex.
    pub apex_direction: Vector3<f64>,
}

impl LongAxis {
    /// Midpoint of base and apex (where the short-axis plane passes).
    pub fn midpoint(&self) -> Point3<f64> {
        Point3::from((self.apex.coords + self.base.coords) * 0.5)
    }

    /// Base-to-apex length (mm).
    pub fn length(&self) -> f64 {
        (self.apex - self.base).norm()
    }
}

/// Why landmarks could not be found. Each variant says what failed and what
/// the caller can change.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LandmarkError {
    /// A cloud is empty, too small or has a non-finite coordinate; fix the
    /// segmentation or surface extraction that produced it.
    #[error("unusable {cloud} cloud: {source}")]
    InvalidCloud {
        /// Which cloud (`cta-lv`, `cta-rv`, `spect-lv`).
        cloud: &'static str,
        /// The validation failure.
        source: PointCloudError,
    },
    /// Fewer LV–RV contact points than needed and the PCA fallback is
    /// disabled: the LV and RV clouds do not touch within the threshold.
    /// Check that both clouds are in the same space, or raise
    /// `contact_distance_mm` / enable the fallback.
    #[error(
        "LV and RV clouds touch at only {found} points within {threshold_mm} mm \
         (need {needed}); the fallback is disabled"
    )]
    NoContact {
        /// Contact points found.
        found: usize,
        /// Minimum required.
        needed: usize,
        /// Contact threshold used (mm).
        threshold_mm: f64,
    },
    /// A plane or axis could not be fitted because the points are collinear,
    /// coincident or the planes are parallel; the input is not an LV-like surface.
    #[error("degenerate geometry: {0}")]
    Degenerate(String),
    /// RANSAC found no circle with enough inliers in the short-axis projection:
    /// the SPECT cloud is not ring-like around its long axis (wrong axis,
    /// heavy noise); check the segmentation or relax the RANSAC tolerances.
    #[error(
        "RANSAC found no circle: best model had {best_inliers} inliers of {points} (need {needed})"
    )]
    NoCircle {
        /// Inliers of the best admissible model (0 if none was admissible).
        best_inliers: usize,
        /// Points offered to RANSAC.
        points: usize,
        /// Inliers required.
        needed: usize,
    },
    /// The bidirectional contraction search reached the long axis without
    /// meeting the LV cloud on one side: the junction plane misses the LV wall.
    #[error("groove search found no LV point on the {side} side of the short-axis line")]
    GrooveNotFound {
        /// `A` or `B` (see the landmark order).
        side: &'static str,
    },
    /// A parameter is outside its documented range.
    #[error("invalid parameter {name}: {reason}")]
    InvalidParameter {
        /// Field name as in the params struct / JSON.
        name: &'static str,
        /// What is allowed.
        reason: String,
    },
}

/// Checks a cloud and names it in the error.
pub(crate) fn validate_cloud(
    points: &[Point3<f64>],
    cloud: &'static str,
    needed: usize,
) -> Result<(), LandmarkError> {
    crate::pointcloud::validate(points, cloud, needed)
        .map_err(|source| LandmarkError::InvalidCloud { cloud, source })
}

/// Checks that a tolerance is finite and positive.
pub(crate) fn check_positive(name: &'static str, value: f64) -> Result<(), LandmarkError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(LandmarkError::InvalidParameter {
            name,
            reason: format!("must be finite and > 0 (got {value})"),
        })
    }
}

/// A unit vector orthogonal to `v` (deterministic choice).
pub(crate) fn any_orthogonal(v: &Vector3<f64>) -> Vector3<f64> {
    let helper = if v.x.abs() <= v.y.abs() && v.x.abs() <= v.z.abs() {
        Vector3::x()
    } else if v.y.abs() <= v.z.abs() {
        Vector3::y()
    } else {
        Vector3::z()
    };
    v.cross(&helper).normalize()
}

/// Median nearest-neighbour spacing of a cloud (mm), from at most 2000
/// evenly strided points; tolerances are widened to a multiple of it so that
/// coarse SPECT surfaces (several mm between points) are handled like dense CTA ones.
pub(crate) fn median_spacing(points: &[Point3<f64>], tree: &crate::pointcloud::KdTree) -> f64 {
    let stride = (points.len() / 2000).max(1);
    let mut d: Vec<f64> = points
        .iter()
        .step_by(stride)
        .filter_map(|p| {
            tree.nearest_k(p, 2)
                .get(1)
                .map(|n| n.distance_squared.sqrt())
        })
        .collect();
    if d.is_empty() {
        return 0.0;
    }
    d.sort_by(f64::total_cmp);
    d[d.len() / 2]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ordered_landmarks_are_apex_then_groove_a_then_groove_b() {
        let p = |x: f64| Point3::new(x, 0.0, 0.0);
        let lm = Landmarks {
            apex: p(0.0),
            groove_a: vec![p(1.0), p(2.0)],
            groove_b: vec![p(3.0), p(4.0)],
        };
        let xs: Vec<f64> = lm.ordered().iter().map(|q| q.x).collect();
        assert_eq!(xs, vec![0.0, 1.0, 2.0, 3.0, 4.0]);
        assert_eq!(lm.grooves().len(), 4);
    }

    #[test]
    fn any_orthogonal_is_unit_and_orthogonal() {
        for v in [
            Vector3::x(),
            Vector3::new(0.3, -2.0, 0.1),
            Vector3::new(0.0, 0.0, -5.0),
        ] {
            let o = any_orthogonal(&v);
            assert!((o.norm() - 1.0).abs() < 1e-12);
            assert!(o.dot(&v).abs() < 1e-12);
        }
    }
}
