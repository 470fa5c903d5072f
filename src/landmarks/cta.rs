//! CTA landmarks from the LV and RV epicardial clouds (paper §2.2.2).
//!
//! 1. Contact region: LV points whose nearest RV point is within
//!    `contact_distance_mm`, and RV points whose nearest LV point is (two k-d
//!    trees, queried both ways).
//! 2. Septal direction: normal = eigenvector of the smallest eigenvalue of
//!    the contact points' covariance (centre = their centroid), oriented from
//!    the LV centroid towards the RV centroid.
//!    *Fallback* (fewer than `min_contact_points` contact points, recorded in
//!    [`ContactSummary::fell_back`]): the LV → RV centroid direction. (The
//!    issue's "PCA of the whole cavity cloud" would give the plane of least
//!    spread of LV ∪ RV, which contains the LV → RV direction: perpendicular to
//!    the septum, not along it.)
//! 3. Junction plane used for the grooves, by [`GrooveRule`]:
//!    * `MatchedOffset` (default, and always on fallback): the plane SPECT
//!      builds ([`junction::offset_plane`]: normal = septal direction ⟂ axis,
//!      centre at `offset_fraction` of the LV's largest radius). SPECT cannot
//!      see the grooves and must place them by this rule; building the CTA
//!      landmarks by the *same* rule makes index-paired landmarks the same
//!      anatomical points, which is what the coarse fit needs.
//!    * `ContactBoundary`: the contact PCA plane, candidates at the ends of the
//!      contact region on the short-axis line (closest to the true grooves).
//!    * `JunctionPlaneCut`: the contact PCA plane, candidates where it cuts the
//!      LV wall (the paper). The PCA plane of a curved patch passes inside the
//!      LV, so this lands between the septum centre and the true grooves.
//! 4. Long axis and apex: [`lv_axis::find_long_axis`] on the LV cloud (the
//!    curvature test picks the rounded end); the short-axis plane uses the axis
//!    as seen in the junction plane, so it is perpendicular to that plane as in
//!    the paper. The paper's 2-D PCA inside the junction plane is not used:
//!    for a truncated LV about as wide as long its major in-plane axis is the
//!    groove-to-groove direction, not the long axis.
//! 5. Contraction search and Bézier grooves: [`junction::grooves`].

use super::junction::{self, GrooveGeometry, SearchParams};
use super::lv_axis::{self, AxisParams};
use super::{
    check_positive, median_spacing, validate_cloud, LandmarkError, Landmarks, LongAxis, Plane,
};
use crate::pointcloud::{centroid, KdTree, Pca};
use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

/// Fewest points accepted per CTA cloud.
pub const MIN_POINTS: usize = 50;

/// CTA landmark settings. Distances in mm.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CtaParams {
    /// LV and RV points closer than this to the other cloud form the contact region (mm).
    pub contact_distance_mm: f64,
    /// Fewer contact points than this triggers the fallback (or [`LandmarkError::NoContact`]).
    pub min_contact_points: usize,
    /// Whether the fallback plane may be used when contact is insufficient.
    pub allow_fallback: bool,
    /// Junction plane offset from the LV axis for `MatchedOffset` and the
    /// fallback, as a fraction of the LV's largest radius; keep it equal to
    /// the SPECT `plane_offset_fraction`.
    pub offset_fraction: f64,
    /// How the junction plane and groove candidates are chosen.
    pub groove_rule: GrooveRule,
    /// Long-axis search.
    pub axis: AxisParams,
    /// Groove search.
    pub search: SearchParams,
    /// Where the apex points in the patient's LPS frame (normal situs: left,
    /// anterior, inferior; CT scanners always write that frame). `None`
    /// trusts the cloud's shape alone.
    pub anatomical_apex: Option<Vector3<f64>>,
    /// An axis found further than this from `anatomical_apex` (degrees) is
    /// searched again from it, and the closer of the two kept: a segmented
    /// LV with a ragged base can make the shape test take the base for the
    /// apex (phantom LV axes lie within 35° of left-anterior-inferior).
    pub max_anatomical_deviation_deg: f64,
}

/// Left-anterior-inferior in LPS: the textbook LV long axis, about 55° from
/// each body axis.
pub fn left_anterior_inferior() -> Vector3<f64> {
    Vector3::new(1.0, -1.0, -1.0).normalize()
}

impl CtaParams {
    /// Checks every bound [`detect`] needs, without any cloud (a job is
    /// refused at submission rather than failing at its landmark stage).
    ///
    /// # Errors
    /// [`LandmarkError::InvalidParameter`] naming the field.
    pub fn check(&self) -> Result<(), LandmarkError> {
        check_positive("contact_distance_mm", self.contact_distance_mm)?;
        check_positive("offset_fraction", self.offset_fraction)?;
        if !(0.0..=180.0).contains(&self.max_anatomical_deviation_deg) {
            return Err(LandmarkError::InvalidParameter {
                name: "max_anatomical_deviation_deg",
                reason: "must lie in 0–180°".into(),
            });
        }
        if let Some(a) = self.anatomical_apex {
            if !(a.norm().is_finite() && a.norm() > 0.0) {
                return Err(LandmarkError::InvalidParameter {
                    name: "anatomical_apex",
                    reason: "must be a finite non-zero vector".into(),
                });
            }
        }
        self.search.check()
    }
}

impl Default for CtaParams {
    fn default() -> Self {
        CtaParams {
            contact_distance_mm: 3.0,
            min_contact_points: 30,
            allow_fallback: true,
            offset_fraction: 0.6,
            groove_rule: GrooveRule::MatchedOffset,
            axis: AxisParams::default(),
            search: SearchParams::default(),
            anatomical_apex: Some(left_anterior_inferior()),
            max_anatomical_deviation_deg: 60.0,
        }
    }
}

/// How the CTA junction plane and groove candidates are chosen (module docs, step 3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GrooveRule {
    /// The SPECT construction from the contact normal (default).
    MatchedOffset,
    /// Ends of the contact region on the short-axis line.
    ContactBoundary,
    /// Where the contact PCA plane cuts the LV wall (the paper).
    JunctionPlaneCut,
}

/// How the junction plane was obtained.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ContactSummary {
    /// LV points within the threshold of the RV.
    pub lv_contact_points: usize,
    /// RV points within the threshold of the LV.
    pub rv_contact_points: usize,
    /// Threshold used (mm).
    pub threshold_mm: f64,
    /// True when the plane came from the fallback, not from the contact region.
    pub fell_back: bool,
    /// Contact covariance eigenvalues (mm², largest first); zeros on fallback.
    pub plane_eigenvalues_mm2: [f64; 3],
    /// The contact PCA plane (centroid, normal towards the RV); `None` on fallback.
    pub contact_plane: Option<Plane>,
}

/// CTA landmarks with everything the algorithm chose.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CtaLandmarks {
    /// Apex and grooves in the documented order.
    pub landmarks: Landmarks,
    /// LV long axis.
    pub long_axis: LongAxis,
    /// Junction plane the grooves were searched on, normal from the LV towards the RV.
    pub junction_plane: Plane,
    /// The rule that chose it (`matched_offset` is forced on fallback).
    pub groove_rule: GrooveRule,
    /// Short-axis plane, intersection line and candidates.
    pub grooves: GrooveGeometry,
    /// Contact region summary.
    pub contact: ContactSummary,
    /// Angle between the long axis and `anatomical_apex` (degrees).
    #[serde(default)]
    pub anatomical_deviation_deg: Option<f64>,
    /// True when the shape-only axis was too far from the anatomical
    /// direction and the search from that direction was kept.
    #[serde(default)]
    pub axis_searched_from_anatomy: bool,
    /// The contact points (LV then RV side), for the debug picture.
    #[serde(skip)]
    pub contact_points: Vec<Point3<f64>>,
}

/// Finds the CTA landmarks.
///
/// # Errors
/// [`LandmarkError::InvalidCloud`] for empty/small/non-finite clouds,
/// [`LandmarkError::NoContact`] when the clouds do not touch and the fallback
/// is off, [`LandmarkError::Degenerate`] for a flat/linear contact region or
/// LV, [`LandmarkError::GrooveNotFound`] when the plane misses the LV wall,
/// [`LandmarkError::InvalidParameter`] for out-of-range settings.
pub fn detect(
    lv: &[Point3<f64>],
    rv: &[Point3<f64>],
    params: &CtaParams,
) -> Result<CtaLandmarks, LandmarkError> {
    validate_cloud(lv, "cta-lv", MIN_POINTS)?;
    validate_cloud(rv, "cta-rv", MIN_POINTS)?;
    params.check()?;
    let lv_tree = KdTree::new(lv).map_err(|source| LandmarkError::InvalidCloud {
        cloud: "cta-lv",
        source,
    })?;
    let rv_tree = KdTree::new(rv).map_err(|source| LandmarkError::InvalidCloud {
        cloud: "cta-rv",
        source,
    })?;

    let t2 = params.contact_distance_mm.powi(2);
    let lv_contact: Vec<Point3<f64>> = lv
        .iter()
        .filter(|p| rv_tree.nearest(p).distance_squared <= t2)
        .copied()
        .collect();
    let rv_contact: Vec<Point3<f64>> = rv
        .iter()
        .filter(|p| lv_tree.nearest(p).distance_squared <= t2)
        .copied()
        .collect();
    let mut contact_points = lv_contact.clone();
    contact_points.extend_from_slice(&rv_contact);

    let mut axis = lv_axis::find_long_axis(lv, None, &params.axis)?;
    let mut axis_searched_from_anatomy = false;
    let anatomical_deviation_deg = match params.anatomical_apex {
        Some(expected) => {
            let off = |a: &LongAxis| a.apex_direction.angle(&expected).to_degrees();
            if off(&axis) > params.max_anatomical_deviation_deg {
                let retry = lv_axis::find_long_axis(lv, Some(&expected), &params.axis)?;
                if off(&retry) < off(&axis) {
                    axis = retry;
                    axis_searched_from_anatomy = true;
                }
            }
            Some(off(&axis))
        }
        None => None,
    };
    let lv_centre = centroid(lv).unwrap_or(axis.base);
    let rv_centre = centroid(rv).unwrap_or(axis.base);
    let towards_rv = rv_centre - lv_centre;

    let fell_back = contact_points.len() < params.min_contact_points;
    let (contact_plane, eigenvalues) = if !fell_back {
        let pca = Pca::of(&contact_points)
            .ok_or_else(|| LandmarkError::Degenerate("empty contact region".into()))?;
        if pca.eigenvalues[1].is_nan() || pca.eigenvalues[1] <= 0.25 {
            return Err(LandmarkError::Degenerate(format!(
                "the LV–RV contact region is a line (variances {:.3}, {:.3}, {:.3} mm²)",
                pca.eigenvalues[0], pca.eigenvalues[1], pca.eigenvalues[2]
            )));
        }
        let mut normal: Vector3<f64> = pca.axes.column(2).into_owned();
        if normal.dot(&towards_rv) < 0.0 {
            normal = -normal;
        }
        (
            Some(Plane {
                centre: pca.mean,
                normal,
            }),
            [pca.eigenvalues[0], pca.eigenvalues[1], pca.eigenvalues[2]],
        )
    } else if params.allow_fallback {
        (None, [0.0; 3])
    } else {
        return Err(LandmarkError::NoContact {
            found: contact_points.len(),
            needed: params.min_contact_points,
            threshold_mm: params.contact_distance_mm,
        });
    };
    let (groove_rule, junction_plane) = match (contact_plane, params.groove_rule) {
        (Some(plane), GrooveRule::ContactBoundary | GrooveRule::JunctionPlaneCut) => {
            (params.groove_rule, plane)
        }
        (Some(plane), GrooveRule::MatchedOffset) => (
            GrooveRule::MatchedOffset,
            junction::offset_plane(lv, &axis, &plane.normal, params.offset_fraction)?,
        ),
        (None, _) => {
            if (towards_rv - axis.apex_direction * towards_rv.dot(&axis.apex_direction)).norm()
                < 1.0
            {
                return Err(LandmarkError::Degenerate(
                    "no LV–RV contact and the RV centroid lies on the LV long axis: no septal direction"
                        .into(),
                ));
            }
            (
                GrooveRule::MatchedOffset,
                junction::offset_plane(lv, &axis, &towards_rv, params.offset_fraction)?,
            )
        }
    };

    let spacing = median_spacing(lv, &lv_tree);
    let (landmarks, grooves) = junction::grooves(
        lv,
        &lv_tree,
        spacing,
        &junction_plane,
        &axis,
        match groove_rule {
            GrooveRule::ContactBoundary => junction::Candidates::ContactBoundary(&lv_contact),
            _ => junction::Candidates::JunctionPlaneCut,
        },
        &params.search,
    )?;
    Ok(CtaLandmarks {
        landmarks,
        long_axis: axis,
        junction_plane,
        groove_rule,
        grooves,
        contact: ContactSummary {
            lv_contact_points: lv_contact.len(),
            rv_contact_points: rv_contact.len(),
            threshold_mm: params.contact_distance_mm,
            fell_back,
            plane_eigenvalues_mm2: eigenvalues,
            contact_plane,
        },
        anatomical_deviation_deg,
        axis_searched_from_anatomy,
        contact_points,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Points of the plane z = 0.3x − 0.2y + 5 with small thickness: the
    /// junction-plane PCA must return its normal.
    #[test]
    fn pca_of_points_on_a_known_plane_returns_its_normal() {
        let normal = Vector3::new(-0.3, 0.2, 1.0).normalize();
        let mut pts = Vec::new();
        for i in 0..30 {
            for j in 0..20 {
                let (x, y) = (i as f64 * 1.3 - 20.0, j as f64 * 0.9 - 9.0);
                pts.push(Point3::new(x, y, 0.3 * x - 0.2 * y + 5.0));
            }
        }
        let pca = Pca::of(&pts).unwrap();
        let n: Vector3<f64> = pca.axes.column(2).into_owned();
        assert!(n.dot(&normal).abs() > 1.0 - 1e-12, "{n}");
        assert!(pca.eigenvalues[2].abs() < 1e-9);
        let centre = centroid(&pts).unwrap();
        assert!((centre.z - (0.3 * centre.x - 0.2 * centre.y + 5.0)).abs() < 1e-9);
    }

    #[test]
    fn tiny_clouds_are_rejected_with_the_cloud_name() {
        let pts = vec![Point3::origin(); 10];
        match detect(&pts, &pts, &CtaParams::default()) {
            Err(LandmarkError::InvalidCloud { cloud, .. }) => assert_eq!(cloud, "cta-lv"),
            other => panic!("{other:?}"),
        }
    }
}
