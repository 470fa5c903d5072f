//! Truth epicardial surface clouds of the LV and RV, sampled on the analytic
//! anatomy in CTA world and carried to SPECT world by the inverse truth, so
//! point `i` of the CTA cloud corresponds to point `i` of the SPECT cloud.

use super::anatomy::Anatomy;
use crate::registration::transform::InverseError;
use crate::registration::Transform;
use nalgebra::Point3;
use serde::{Deserialize, Serialize};
use std::io::Write;

/// Which part of a label boundary a surface point lies on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[repr(u8)]
pub enum SurfacePart {
    /// LV epicardium (apex to base).
    LvEpicardium = 0,
    /// LV basal cap (the base plane, where the label region is cut).
    LvBase = 1,
    /// RV side of the septal contact with the LV epicardium.
    RvSeptalContact = 2,
    /// Outer surface of the RV free wall.
    RvFreeWall = 3,
    /// RV basal cap.
    RvBase = 4,
}

/// Corresponding points in both spaces.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SurfaceCloud {
    /// Points in CTA world (LPS mm).
    pub cta: Vec<Point3<f64>>,
    /// The same anatomical points in SPECT world (LPS mm): `T⁻¹(cta[i])`.
    pub spect: Vec<Point3<f64>>,
    /// Part of the surface each point lies on.
    pub part: Vec<SurfacePart>,
}

impl SurfaceCloud {
    /// Points of the given parts only, CTA world.
    pub fn cta_points_of(&self, parts: &[SurfacePart]) -> Vec<Point3<f64>> {
        self.filter(&self.cta, parts)
    }

    /// Points of the given parts only, SPECT world.
    pub fn spect_points_of(&self, parts: &[SurfacePart]) -> Vec<Point3<f64>> {
        self.filter(&self.spect, parts)
    }

    fn filter(&self, pts: &[Point3<f64>], parts: &[SurfacePart]) -> Vec<Point3<f64>> {
        pts.iter()
            .zip(&self.part)
            .filter(|(_, p)| parts.contains(p))
            .map(|(x, _)| *x)
            .collect()
    }
}

/// A point with the surface part it lies on.
pub(crate) type TaggedPoint = (Point3<f64>, SurfacePart);

fn push_ring(
    out: &mut Vec<TaggedPoint>,
    spacing: f64,
    rho: f64,
    part: SurfacePart,
    mut at: impl FnMut(f64) -> Option<Point3<f64>>,
) {
    let n = ((std::f64::consts::TAU * rho / spacing).round() as usize).max(1);
    for m in 0..n {
        let phi = std::f64::consts::TAU * m as f64 / n as f64 - std::f64::consts::PI;
        if let Some(p) = at(phi) {
            out.push((p, part));
        }
    }
}

/// How much longer than the x radius suggests an elliptic ring is (1 for
/// circular cross-sections), so rings keep their point spacing.
fn widening(anatomy: &Anatomy) -> f64 {
    let [a, b, _] = anatomy.epi_semi_axes();
    (b / a).max(1.0)
}

/// Heights (normalised) of rings spaced about `spacing` mm along a meridian.
fn ring_heights(anatomy: &Anatomy, spacing: f64) -> Vec<f64> {
    let dense = 2000;
    let pts: Vec<Point3<f64>> = (0..=dense)
        .map(|i| anatomy.lv_epicardium(i as f64 / dense as f64, 0.0).position)
        .collect();
    let mut length = 0.0;
    let mut next = 0.0;
    let mut out = Vec::new();
    for i in 0..=dense {
        if i > 0 {
            length += (pts[i] - pts[i - 1]).norm();
        }
        if length >= next {
            out.push(i as f64 / dense as f64);
            next += spacing;
        }
    }
    out
}

/// Finds the RV free-wall surface along the epicardial normal at `(zeta, phi)`
/// by bisection on the RV label function (so the point lies on the label boundary).
fn rv_outer_point(anatomy: &Anatomy, zeta: f64, phi: f64) -> Option<Point3<f64>> {
    let sp = anatomy.lv_epicardium(zeta, phi);
    let inside = |l: f64| {
        let h = sp.position + sp.normal * l;
        anatomy.distances(&anatomy.heart_to_world(&h)).rv_region() <= 0.0
    };
    if !inside(0.3) {
        return None;
    }
    let (mut lo, mut hi) = (0.3, anatomy.shape().rv_max_thickness_mm * 2.0 + 5.0);
    if inside(hi) {
        return None;
    }
    for _ in 0..40 {
        let mid = 0.5 * (lo + hi);
        if inside(mid) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    let h = sp.position + sp.normal * (0.5 * (lo + hi));
    (h.z <= anatomy.z_base()).then(|| anatomy.heart_to_world(&h))
}

fn cap(
    anatomy: &Anatomy,
    spacing: f64,
    part: SurfacePart,
    keep: impl Fn(f64, f64) -> bool,
) -> Vec<TaggedPoint> {
    let [a, b, _] = anatomy.epi_semi_axes();
    let reach = a.max(b) + anatomy.shape().rv_max_thickness_mm + 5.0;
    let n = (2.0 * reach / spacing).ceil() as i64;
    let z = anatomy.z_base() - 1e-6;
    let mut out = Vec::new();
    for a in 0..=n {
        for b in 0..=n {
            let h = Point3::new(-reach + a as f64 * spacing, -reach + b as f64 * spacing, z);
            let d = anatomy.distances(&anatomy.heart_to_world(&h));
            if keep(d.lv_region(), d.rv_region()) {
                out.push((anatomy.heart_to_world(&h), part));
            }
        }
    }
    out
}

/// Samples the LV and RV epicardial clouds (CTA world) at about `spacing` mm.
pub(crate) fn sample_cta(anatomy: &Anatomy, spacing: f64) -> (Vec<TaggedPoint>, Vec<TaggedPoint>) {
    let mut lv = Vec::new();
    let mut rv = Vec::new();
    for &zeta in &ring_heights(anatomy, spacing) {
        let sp = anatomy.lv_epicardium(zeta, 0.0);
        let rho = (sp.position.x.powi(2) + sp.position.y.powi(2)).sqrt() * widening(anatomy);
        push_ring(&mut lv, spacing, rho, SurfacePart::LvEpicardium, |phi| {
            Some(anatomy.heart_to_world(&anatomy.lv_epicardium(zeta, phi).position))
        });
        push_ring(&mut rv, spacing, rho, SurfacePart::RvSeptalContact, |phi| {
            let u = anatomy.sector_position(zeta, phi);
            (anatomy.rv_thickness(u, zeta) > 0.3 && zeta < 1.0)
                .then(|| anatomy.heart_to_world(&anatomy.lv_epicardium(zeta, phi).position))
        });
    }
    // the free wall is farther out than the epicardium: sample its parameter grid finer
    for &zeta in &ring_heights(anatomy, spacing * 0.7) {
        let sp = anatomy.lv_epicardium(zeta, 0.0);
        let rho = (sp.position.x.powi(2) + sp.position.y.powi(2)).sqrt() * widening(anatomy);
        push_ring(
            &mut rv,
            spacing * 0.7,
            rho,
            SurfacePart::RvFreeWall,
            |phi| {
                let u = anatomy.sector_position(zeta, phi);
                if anatomy.rv_thickness(u, zeta) <= 0.3 {
                    return None;
                }
                rv_outer_point(anatomy, zeta, phi)
            },
        );
    }
    lv.extend(cap(anatomy, spacing, SurfacePart::LvBase, |l, _| l <= 0.0));
    rv.extend(cap(anatomy, spacing, SurfacePart::RvBase, |_, r| r <= 0.0));
    (lv, rv)
}

/// Carries CTA points into SPECT world through the inverse truth.
pub(crate) fn with_spect(
    points: Vec<TaggedPoint>,
    spect_to_cta: &Transform,
) -> Result<SurfaceCloud, InverseError> {
    let mut cloud = SurfaceCloud::default();
    for (p, part) in points {
        cloud.spect.push(spect_to_cta.apply_inverse(&p)?);
        cloud.cta.push(p);
        cloud.part.push(part);
    }
    Ok(cloud)
}

/// Writes an ASCII PLY with `x y z part` per vertex.
///
/// # Errors
/// I/O errors of the writer.
pub fn write_ply(
    mut w: impl Write,
    points: &[Point3<f64>],
    parts: &[SurfacePart],
    comment: &str,
) -> std::io::Result<()> {
    writeln!(w, "ply\nformat ascii 1.0\ncomment {comment}")?;
    writeln!(w, "element vertex {}", points.len())?;
    writeln!(
        w,
        "property double x\nproperty double y\nproperty double z\nproperty uchar part\nend_header"
    )?;
    for (p, part) in points.iter().zip(parts) {
        writeln!(w, "{:.4} {:.4} {:.4} {}", p.x, p.y, p.z, *part as u8)?;
    }
    Ok(())
}
