//! A septum cue from the SPECT image: the RV free wall takes up tracer (less
//! than the LV, ~30–50 %), and it lies outside the septal sector of the LV.
//!
//! The LV epicardial cloud alone cannot tell the septum from the lateral wall
//! when the LV is close to a body of revolution and the short-axis frame's
//! roll is unknown (the phantom draws it uniformly; clinical reorientation
//! fixes it only by convention). The image can: around the long axis, at
//! several mid-ventricular levels, the mean intensity of an annulus just
//! outside the LV epicardium (`inner_gap_mm` … `outer_reach_mm`) is divided
//! by the intensity of the LV wall at the same angle — the blur spills wall
//! activity outwards in proportion to the wall's own uptake (perfusion
//! defects included), and the ratio removes that — and the angular profile is
//! smoothed over ±`window_deg` (the RV spans ~120°). Its maximum is the septal
//! direction; `contrast` (max / mean − 1 of the smoothed profile) says how
//! clear it was.

use super::{any_orthogonal, LandmarkError, LongAxis};
use crate::imaging::{Interpolation, Volume};
use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

/// Settings of the RV-uptake cue. Distances in mm.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct UptakeCueParams {
    /// Annulus start, outside the LV epicardium (mm).
    pub inner_gap_mm: f64,
    /// Annulus end, outside the LV epicardium (mm).
    pub outer_reach_mm: f64,
    /// LV wall sample depth inside the epicardium (mm).
    pub wall_depth_mm: f64,
    /// Levels sampled, as fractions of the way from the apex to the base.
    pub levels: Vec<f64>,
    /// Angular step of the profile (degrees).
    pub step_deg: f64,
    /// Half-width of the circular smoothing window (degrees).
    pub window_deg: f64,
    /// Radial sampling step (mm).
    pub radial_step_mm: f64,
}

impl UptakeCueParams {
    /// Checks the settings' bounds without an image.
    ///
    /// # Errors
    /// [`LandmarkError::InvalidParameter`] naming the field.
    pub fn check(&self) -> Result<(), LandmarkError> {
        super::check_positive("step_deg", self.step_deg)?;
        super::check_positive("radial_step_mm", self.radial_step_mm)?;
        if self.outer_reach_mm.is_nan()
            || self.outer_reach_mm <= self.inner_gap_mm
            || self.window_deg.is_nan()
            || self.window_deg < 0.0
        {
            return Err(LandmarkError::InvalidParameter {
                name: "outer_reach_mm",
                reason: "must exceed inner_gap_mm (and window_deg must be ≥ 0)".into(),
            });
        }
        Ok(())
    }
}

impl Default for UptakeCueParams {
    fn default() -> Self {
        UptakeCueParams {
            inner_gap_mm: 6.0,
            outer_reach_mm: 26.0,
            wall_depth_mm: 5.0,
            levels: vec![0.35, 0.45, 0.55, 0.65, 0.75],
            step_deg: 5.0,
            window_deg: 60.0,
            radial_step_mm: 2.0,
        }
    }
}

/// What the image said.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UptakeCue {
    /// Unit septal direction (⟂ long axis), SPECT world.
    pub septum: Vector3<f64>,
    /// `max / mean − 1` of the smoothed annulus/wall profile.
    pub contrast: f64,
}

/// Median distance from the axis of the cloud points within ±4 mm of `level`
/// (the LV epicardial radius there); `None` when too few points.
fn radius_at(
    points: &[Point3<f64>],
    origin: &Point3<f64>,
    d: &Vector3<f64>,
    level: f64,
) -> Option<f64> {
    let mut r: Vec<f64> = points
        .iter()
        .map(|p| p - origin)
        .filter(|v| (v.dot(d) - level).abs() <= 4.0)
        .map(|v| (v - d * v.dot(d)).norm())
        .collect();
    if r.len() < 8 {
        return None;
    }
    r.sort_by(f64::total_cmp);
    Some(r[r.len() / 2])
}

/// Estimates the septal direction from RV uptake in `image` (SPECT world),
/// around the LV `axis` of the SPECT LV cloud `lv`.
///
/// # Errors
/// [`LandmarkError::InvalidParameter`] for bad settings;
/// [`LandmarkError::Degenerate`] when no level has enough LV points or the
/// annulus falls outside the image everywhere.
pub fn septum_from_rv_uptake(
    image: &Volume<f32>,
    lv: &[Point3<f64>],
    axis: &LongAxis,
    params: &UptakeCueParams,
) -> Result<UptakeCue, LandmarkError> {
    params.check()?;
    let d = -axis.apex_direction; // apex → base
    let e1 = any_orthogonal(&d);
    let e2 = d.cross(&e1);
    let length = axis.length();
    let turns = (360.0 / params.step_deg).round().max(1.0) as usize;
    let mut annulus = vec![0.0f64; turns];
    let mut wall = vec![0.0f64; turns];
    let to_index = image.geometry.world_to_index();
    let sample =
        |p: &Point3<f64>| image.sample(&to_index.transform_point(p), Interpolation::Trilinear);
    let mut used_levels = 0;
    for &f in &params.levels {
        let level = f * length;
        let Some(r) = radius_at(lv, &axis.apex, &d, level) else {
            continue;
        };
        used_levels += 1;
        let centre = axis.apex + d * level;
        for k in 0..turns {
            let t = (k as f64 * params.step_deg).to_radians();
            let u = e1 * t.cos() + e2 * t.sin();
            let mut rr = r + params.inner_gap_mm;
            while rr <= r + params.outer_reach_mm {
                annulus[k] += sample(&(centre + u * rr)).unwrap_or(0.0) as f64;
                rr += params.radial_step_mm;
            }
            wall[k] += sample(&(centre + u * (r - params.wall_depth_mm))).unwrap_or(0.0) as f64;
        }
    }
    if used_levels == 0 {
        return Err(LandmarkError::Degenerate(
            "RV-uptake cue: no mid-ventricular level has enough LV points".into(),
        ));
    }
    let ratio: Vec<f64> = annulus
        .iter()
        .zip(&wall)
        .map(|(a, w)| if *w > 0.0 { a / w } else { 0.0 })
        .collect();
    let half = (params.window_deg / params.step_deg).round() as i64;
    let smooth: Vec<f64> = (0..turns as i64)
        .map(|k| {
            (-half..=half)
                .map(|j| ratio[(k + j).rem_euclid(turns as i64) as usize])
                .sum::<f64>()
                / (2 * half + 1) as f64
        })
        .collect();
    let mean = smooth.iter().sum::<f64>() / turns as f64;
    let (best, peak) = smooth
        .iter()
        .copied()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap_or((0, 0.0));
    if mean.is_nan() || mean <= 0.0 {
        return Err(LandmarkError::Degenerate(
            "RV-uptake cue: the annulus around the LV lies outside the image or has no counts"
                .into(),
        ));
    }
    let t = (best as f64 * params.step_deg).to_radians();
    Ok(UptakeCue {
        septum: e1 * t.cos() + e2 * t.sin(),
        contrast: peak / mean - 1.0,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::imaging::Geometry;

    /// A cylinder-wall LV of radius 25 around z (uptake 1) with a crescent of
    /// uptake 0.4 outside it towards +y (the RV), blurred-free; plus uniform
    /// background 0.05 and a lateral-wall defect (uptake 0.5 on −x).
    #[test]
    fn uptake_cue_points_at_the_rv_crescent_despite_a_defect() {
        let geometry =
            Geometry::axis_aligned([64, 64, 40], [2.0, 2.0, 2.0], [-63.0, -63.0, -39.0]).unwrap();
        let mut data = vec![0.05f32; geometry.voxel_count()];
        let [nx, ny, nz] = geometry.dims;
        for k in 0..nz {
            for j in 0..ny {
                for i in 0..nx {
                    let p = geometry.index_to_point(&Point3::new(i as f64, j as f64, k as f64));
                    let r = (p.x * p.x + p.y * p.y).sqrt();
                    let phi = p.y.atan2(p.x);
                    let v = if (17.0..=25.0).contains(&r) {
                        if p.x < -10.0 {
                            0.5
                        } else {
                            1.0
                        }
                    } else if (38.0..=43.0).contains(&r)
                        && (phi - std::f64::consts::FRAC_PI_2).abs() < 1.0
                    {
                        0.4
                    } else {
                        0.05
                    };
                    data[geometry.offset(i, j, k)] = v;
                }
            }
        }
        let image = Volume::new(geometry, data).unwrap();
        let lv: Vec<Point3<f64>> = (0..60)
            .flat_map(|k| {
                (0..72).map(move |j| {
                    let t = (j as f64 * 5.0).to_radians();
                    Point3::new(25.0 * t.cos(), 25.0 * t.sin(), -30.0 + k as f64)
                })
            })
            .collect();
        let axis = LongAxis {
            apex: Point3::new(0.0, 0.0, -30.0),
            base: Point3::new(0.0, 0.0, 30.0),
            apex_direction: -Vector3::z(),
        };
        let cue = septum_from_rv_uptake(&image, &lv, &axis, &UptakeCueParams::default()).unwrap();
        assert!(
            cue.septum.dot(&Vector3::y()) > 10f64.to_radians().cos(),
            "{}",
            cue.septum
        );
        assert!(cue.contrast > 0.1);
    }
}
