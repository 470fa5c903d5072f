//! Figures that see a roll about the LV long axis (issue 16): the
//! displacement error of the CTA → SPECT map inside the true myocardium, and
//! the agreement of AHA 17-segment and coronary-territory labels.
//!
//! The segment geometry is [`AhaFrame`]: apex, base centre and the two RV
//! insertion points (LPS mm), laid out exactly as the job's polar map
//! ([`crate::fusion::polar_map::segment_of`]): the anterior RV insertion is the
//! border of segments 1/2, the septum lies between it and the inferior one,
//! the apex → base length is split into the apical cap (segment 17) and three
//! equal rings. A voxel `x` of the true CTA myocardium shows the SPECT value
//! from `T̂⁻¹(x)` (estimate); that SPECT point truly belongs to the CTA point
//! `T(T̂⁻¹(x))` (truth). The voxel *agrees* when both points lie in the same
//! segment (territory).

use super::MetricsError;
use crate::fusion::polar_map::{segment_of, territory_of};
use nalgebra::{Point3, Unit, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Bullseye radius where the apical cap ends (the polar map's layout).
const CAP_RHO: f64 = 0.25;

/// An LV's AHA segment geometry in one world (LPS mm).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AhaFrame {
    apex: Point3<f64>,
    /// Apex → base, unit.
    u: Unit<Vector3<f64>>,
    length: f64,
    /// Towards the anterior RV insertion, ⊥ `u`.
    anterior: Vector3<f64>,
    /// ⊥ `u` and `anterior`, on the septal side.
    septal_turn: Vector3<f64>,
    cap_fraction: f64,
}

impl AhaFrame {
    /// The frame of an LV with epicardial `apex`, base-plane centre `base`,
    /// RV insertion points `anterior_insertion` and `inferior_insertion`
    /// (points on the interventricular grooves; each is projected onto the
    /// short-axis plane), and the apical cap ending `cap_fraction` of the
    /// apex → base length above the apex (AHA: where the cavity ends).
    ///
    /// # Errors
    /// [`MetricsError::Degenerate`] for an axis under 10 mm, an insertion on
    /// the axis, insertions on one line with the axis, or a cap fraction
    /// outside `[0, 1)`.
    pub fn new(
        apex: Point3<f64>,
        base: Point3<f64>,
        anterior_insertion: Point3<f64>,
        inferior_insertion: Point3<f64>,
        cap_fraction: f64,
    ) -> Result<Self, MetricsError> {
        let axis = base - apex;
        let length = axis.norm();
        if !(length.is_finite() && length >= 10.0) {
            return Err(MetricsError::Degenerate(format!(
                "apex and base are {length:.1} mm apart; an LV axis needs at least 10 mm"
            )));
        }
        if !(0.0..1.0).contains(&cap_fraction) {
            return Err(MetricsError::Degenerate(format!(
                "apical cap fraction {cap_fraction} is outside [0, 1)"
            )));
        }
        let u = Unit::new_normalize(axis);
        let perp = |p: &Point3<f64>| {
            let r = p - apex;
            r - u.into_inner() * r.dot(&u)
        };
        let a = perp(&anterior_insertion);
        let i = perp(&inferior_insertion);
        if !(a.norm() >= 1.0 && i.norm() >= 1.0) {
            return Err(MetricsError::Degenerate(
                "an RV insertion point lies on the LV long axis".into(),
            ));
        }
        let anterior = a.normalize();
        let w = u.cross(&anterior);
        let side = i.normalize().dot(&w);
        if side.abs() < 0.1 {
            return Err(MetricsError::Degenerate(
                "the RV insertion points are in line with the long axis; the septal side is undefined"
                    .into(),
            ));
        }
        Ok(AhaFrame {
            apex,
            u,
            length,
            anterior,
            septal_turn: w * side.signum(),
            cap_fraction,
        })
    }

    /// Bullseye radius (0 apex, 1 base; points past either end are clamped)
    /// and angle (degrees, anterior insertion at 120°, septum at 180°) of `x`.
    pub fn bullseye(&self, x: &Point3<f64>) -> (f64, f64) {
        let r = x - self.apex;
        let f = (r.dot(&self.u) / self.length).clamp(0.0, 1.0);
        let rho = if f < self.cap_fraction {
            CAP_RHO * f / self.cap_fraction.max(f64::MIN_POSITIVE)
        } else {
            CAP_RHO + (f - self.cap_fraction) / (1.0 - self.cap_fraction) * (1.0 - CAP_RHO)
        };
        let angle = r
            .dot(&self.septal_turn)
            .atan2(r.dot(&self.anterior))
            .to_degrees();
        (rho.min(1.0), 120.0 + angle)
    }

    /// AHA segment (1–17) of `x`.
    pub fn segment(&self, x: &Point3<f64>) -> u8 {
        let (rho, theta) = self.bullseye(x);
        // rho is clamped to [0, 1] and theta finite for finite x
        segment_of(rho, theta).unwrap_or(17)
    }
}

/// How the estimated map treats the true myocardium.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct MyocardiumAgreement {
    /// Myocardial voxels scored.
    pub voxels: usize,
    /// Voxels where the estimated map could not be inverted (counted as
    /// disagreeing, left out of the displacement figures).
    pub not_invertible: usize,
    /// Mean `|T̂⁻¹(x) − T⁻¹(x)|` over the voxels (SPECT mm).
    pub displacement_mean_mm: f64,
    /// Its median.
    pub displacement_median_mm: f64,
    /// Its 90th percentile.
    pub displacement_p90_mm: f64,
    /// Its largest value.
    pub displacement_max_mm: f64,
    /// Fraction of voxels whose AHA segment under the estimate is the truth's.
    pub segment_agreement: f64,
    /// The same for the LAD / RCA / LCX territory.
    pub territory_agreement: f64,
}

/// A CTA → SPECT map that may fail to invert at a point.
pub type PointMap<'a> = &'a (dyn Fn(&Point3<f64>) -> Option<Point3<f64>> + Sync);

/// Scores the estimated CTA → SPECT map `estimated` on the true CTA
/// myocardium voxel centres `myocardium` against the true maps
/// (`true_cta_to_spect` and its inverse `true_spect_to_cta`), with the
/// segments of `frame` (the truth's, CTA world).
///
/// # Errors
/// [`MetricsError::Empty`] without voxels; [`MetricsError::Degenerate`] when
/// the true map does not invert at a voxel (the truth is broken).
pub fn myocardium_agreement(
    frame: &AhaFrame,
    myocardium: &[Point3<f64>],
    estimated: PointMap<'_>,
    true_cta_to_spect: PointMap<'_>,
    true_spect_to_cta: &(dyn Fn(&Point3<f64>) -> Point3<f64> + Sync),
) -> Result<MyocardiumAgreement, MetricsError> {
    super::check_finite(myocardium, "myocardium")?;
    // per voxel: displacement error (None: estimate not invertible), segment and territory agreement
    let per_voxel: Vec<(Option<f64>, bool, bool)> = myocardium
        .par_iter()
        .map(|x| {
            let truth = true_cta_to_spect(x).ok_or_else(|| {
                MetricsError::Degenerate(format!("the true map does not invert at {x:?}"))
            })?;
            Ok(match estimated(x) {
                Some(y) => {
                    let true_segment = frame.segment(x);
                    let shown = frame.segment(&true_spect_to_cta(&y));
                    (
                        Some((y - truth).norm()),
                        shown == true_segment,
                        territory_of(shown) == territory_of(true_segment),
                    )
                }
                None => (None, false, false),
            })
        })
        .collect::<Result<_, MetricsError>>()?;
    let mut d: Vec<f64> = per_voxel.iter().filter_map(|v| v.0).collect();
    d.sort_by(f64::total_cmp);
    let n = myocardium.len() as f64;
    let quantile = |q: f64| super::quantile_sorted(&d, q).unwrap_or(f64::NAN);
    Ok(MyocardiumAgreement {
        voxels: myocardium.len(),
        not_invertible: per_voxel.len() - d.len(),
        displacement_mean_mm: if d.is_empty() {
            f64::NAN
        } else {
            d.iter().sum::<f64>() / d.len() as f64
        },
        displacement_median_mm: quantile(0.5),
        displacement_p90_mm: quantile(0.9),
        displacement_max_mm: d.last().copied().unwrap_or(f64::NAN),
        segment_agreement: per_voxel.iter().filter(|v| v.1).count() as f64 / n,
        territory_agreement: per_voxel.iter().filter(|v| v.2).count() as f64 / n,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    /// An LV along +z (apex at the origin, base 80 mm up), anterior
    /// insertion at azimuth 0 (+x), inferior at azimuth −120° (so the septum,
    /// between them, is at −60°), cap `cap` of the length.
    fn frame(cap: f64) -> AhaFrame {
        let at = |deg: f64, z: f64| {
            let t = deg.to_radians();
            Point3::new(30.0 * t.cos(), 30.0 * t.sin(), z)
        };
        AhaFrame::new(
            Point3::origin(),
            Point3::new(0.0, 0.0, 80.0),
            at(0.0, 40.0),
            at(-120.0, 30.0),
            cap,
        )
        .unwrap()
    }

    #[test]
    fn segments_of_points_around_the_frame_follow_the_aha_layout() {
        let f = frame(0.1);
        let at = |deg: f64, z: f64| {
            let t = deg.to_radians();
            Point3::new(25.0 * t.cos(), 25.0 * t.sin(), z)
        };
        // basal ring (z > 8 + 2·24 = 56): just past the anterior insertion on the
        // septal side is anteroseptal, just before it anterior
        assert_eq!(f.segment(&at(-10.0, 70.0)), 2);
        assert_eq!(f.segment(&at(10.0, 70.0)), 1);
        assert_eq!(f.segment(&at(-70.0, 70.0)), 3);
        assert_eq!(f.segment(&at(-130.0, 70.0)), 4);
        assert_eq!(f.segment(&at(170.0, 70.0)), 5);
        assert_eq!(f.segment(&at(80.0, 70.0)), 6);
        // mid ring (32 ≤ z < 56), apical ring (8 ≤ z < 32), cap (z < 8)
        assert_eq!(f.segment(&at(-10.0, 40.0)), 8);
        assert_eq!(f.segment(&at(-60.0, 20.0)), 14);
        assert_eq!(f.segment(&at(30.0, 20.0)), 13);
        assert_eq!(f.segment(&at(-150.0, 20.0)), 15);
        assert_eq!(f.segment(&at(120.0, 20.0)), 16);
        assert_eq!(f.segment(&at(50.0, 5.0)), 17);
        // past the base and below the apex: clamped to the end rings
        assert_eq!(f.segment(&at(-10.0, 95.0)), 2);
        assert_eq!(f.segment(&at(-10.0, -5.0)), 17);
    }

    #[test]
    fn degenerate_frames_say_why() {
        let o = Point3::origin();
        let base = Point3::new(0.0, 0.0, 80.0);
        let a = Point3::new(30.0, 0.0, 40.0);
        assert!(AhaFrame::new(o, Point3::new(0.0, 0.0, 5.0), a, a, 0.1).is_err());
        assert!(AhaFrame::new(o, base, Point3::new(0.0, 0.0, 30.0), a, 0.1).is_err());
        // both insertions on one side line: no septal side
        assert!(AhaFrame::new(o, base, a, Point3::new(-30.0, 0.0, 40.0), 0.1).is_err());
        assert!(AhaFrame::new(o, base, a, Point3::new(0.0, -30.0, 40.0), 1.0).is_err());
    }

    /// Points of an axisymmetric shell on an exact azimuth lattice
    /// (half-degree offsets: none on a segment border), at heights in every
    /// ring, with the number per ring returned (cap, apical, mid+basal).
    fn shell(f: &AhaFrame) -> (Vec<Point3<f64>>, [usize; 3]) {
        let mut pts = Vec::new();
        let mut counts = [0usize; 3];
        for zi in 0..40 {
            let z = 1.0 + 2.0 * zi as f64; // 1..79 mm, apex at 0, base at 80
            for r in [20.0, 24.0] {
                for k in 0..360 {
                    let t = (k as f64 + 0.5).to_radians();
                    let p = Point3::new(r * t.cos(), r * t.sin(), z);
                    let ring = match f.segment(&p) {
                        17 => 0,
                        13..=16 => 1,
                        _ => 2,
                    };
                    counts[ring] += 1;
                    pts.push(p);
                }
            }
        }
        (pts, counts)
    }

    /// Closed-form oracle: an estimate rolled by α about the true long axis
    /// (truth: the identity) moves α/60 of every basal and mid segment into
    /// its neighbour, α/90 of every apical one and nothing of the cap; every
    /// ring keeps 1 − α/120 of its coronary territory (three borders per
    /// ring). The displacement error is the chord 2·r·sin(α/2).
    #[test]
    fn a_roll_about_the_long_axis_disagrees_by_the_closed_form_fraction() {
        let f = frame(0.1);
        let (pts, [cap, apical, rest]) = shell(&f);
        assert!(cap > 0 && apical > 0 && rest > 0);
        for alpha_deg in [0.0f64, 12.0, 25.0, -40.0] {
            let roll = Rotation3::from_axis_angle(&Vector3::z_axis(), alpha_deg.to_radians());
            let estimated = move |x: &Point3<f64>| Some(roll * x);
            let identity = |x: &Point3<f64>| Some(*x);
            let a = myocardium_agreement(&f, &pts, &estimated, &identity, &|x| *x).unwrap();
            let alpha = alpha_deg.abs();
            let n = pts.len() as f64;
            let segment = (cap as f64
                + apical as f64 * (1.0 - alpha / 90.0)
                + rest as f64 * (1.0 - alpha / 60.0))
                / n;
            let territory = (cap as f64 + (apical + rest) as f64 * (1.0 - alpha / 120.0)) / n;
            assert!(
                (a.segment_agreement - segment).abs() < 1e-12,
                "{alpha}: {a:?} vs {segment}"
            );
            assert!(
                (a.territory_agreement - territory).abs() < 1e-12,
                "{alpha}: {a:?}"
            );
            let chord = |r: f64| 2.0 * r * (alpha.to_radians() / 2.0).sin();
            assert!((a.displacement_mean_mm - (chord(20.0) + chord(24.0)) / 2.0).abs() < 1e-9);
            assert!((a.displacement_max_mm - chord(24.0)).abs() < 1e-9);
            assert_eq!((a.voxels, a.not_invertible), (pts.len(), 0));
        }
    }

    /// A rolled truth and an estimate rolled the same way agree everywhere;
    /// a translation along the axis changes rings, not territories of the
    /// cylindrical part, and a map that does not invert counts as disagreeing.
    #[test]
    fn agreement_follows_the_truth_map_and_counts_non_invertible_voxels() {
        let f = frame(0.1);
        let (pts, _) = shell(&f);
        let roll = Rotation3::from_axis_angle(&Vector3::z_axis(), 0.3);
        let inv = roll.inverse();
        let same = move |x: &Point3<f64>| Some(inv * x);
        let a = myocardium_agreement(&f, &pts, &same, &same, &move |y| roll * y).unwrap();
        assert_eq!((a.segment_agreement, a.territory_agreement), (1.0, 1.0));
        assert!(a.displacement_max_mm < 1e-12);
        let half = |x: &Point3<f64>| (x.x > 0.0).then_some(*x);
        let identity = |x: &Point3<f64>| Some(*x);
        let b = myocardium_agreement(&f, &pts, &half, &identity, &|x| *x).unwrap();
        assert_eq!(b.not_invertible, pts.len() / 2);
        assert!((b.segment_agreement - 0.5).abs() < 1e-12);
        assert_eq!(b.displacement_max_mm, 0.0);
        assert!(myocardium_agreement(&f, &[], &identity, &identity, &|x| *x).is_err());
    }
}
