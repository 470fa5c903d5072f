//! The LV's own frame in a SPECT volume: centre, long axis, apex and base (paper
//! section 2.2.1, first step), in LPS mm whatever the study's grid orientation.
//!
//! [`lv_locate`](super::lv_locate) finds the myocardial wall (a hollow cup chosen by
//! a shape prior among uptake regions at many levels) and its long axis (the line
//! about which the wall is most nearly a surface of revolution). Here the axis is
//! refitted on the wall cut at half its own peak, the apex is its closed end, and
//! apex, base and centre are placed as the polar U-Net was trained on: epicardial
//! apex and base are the wall's extremes along the axis, the centre midway.

use super::lv_locate::{fit_axis, locate_lv, AxisLine, WORK_SPACING_MM};
use super::SegmentationError;
use crate::imaging::Volume;
use nalgebra::{Point3, Unit, Vector3};
use serde::{Deserialize, Serialize};

/// The LV frame in LPS mm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LvFrame {
    /// LV centre: on the long axis, midway between apex and base.
    pub centre: Point3<f64>,
    /// Unit long axis, pointing from apex to base.
    pub axis: Unit<Vector3<f64>>,
    /// A unit vector ⟂ `axis`: azimuth 0 of the long-axis planes.
    pub e1: Unit<Vector3<f64>>,
    /// `axis × e1`: azimuth 90°.
    pub e2: Unit<Vector3<f64>>,
    /// Epicardial apex (outermost myocardium along the axis), LPS mm.
    pub apex: Point3<f64>,
    /// Centre of the base (basal end of the myocardium on the axis), LPS mm.
    pub base: Point3<f64>,
    /// 99th percentile of the counts in the detected myocardium (the reference of
    /// [`Normalisation::LvPeak`](super::card::Normalisation::LvPeak)).
    pub peak_counts: f32,
}

impl LvFrame {
    /// A frame from a centre and an apex→base axis; `e1` is the projection of the
    /// volume's first index axis `i_axis` onto the plane ⟂ axis (any ⟂ vector when
    /// they are parallel), so the azimuth origin is reproducible.
    pub fn from_axis(
        centre: Point3<f64>,
        axis: Unit<Vector3<f64>>,
        i_axis: Vector3<f64>,
        apex: Point3<f64>,
        base: Point3<f64>,
        peak_counts: f32,
    ) -> Self {
        let mut e1 = i_axis - axis.as_ref() * i_axis.dot(&axis);
        if e1.norm() < 1e-6 {
            e1 = axis.cross(&Vector3::x());
            if e1.norm() < 1e-6 {
                e1 = axis.cross(&Vector3::y());
            }
        }
        let e1 = Unit::new_normalize(e1);
        let e2 = Unit::new_normalize(axis.cross(&e1));
        LvFrame {
            centre,
            axis,
            e1,
            e2,
            apex,
            base,
            peak_counts,
        }
    }
}

/// The p-quantile (0–1) of the finite values (0 when there are none).
fn quantile_f32(values: &mut [f32], p: f64) -> f32 {
    if values.is_empty() {
        return 0.0;
    }
    let at = ((values.len() - 1) as f64 * p).round() as usize;
    let (_, x, _) = values.select_nth_unstable_by(at, f32::total_cmp);
    *x
}

/// Finds the LV frame of a SPECT volume of any orientation (short-axis with any
/// direction cosines, or transaxial).
///
/// # Errors
/// [`SegmentationError::LvNotFound`] with the reason when no region of the study
/// looks like an LV myocardium.
pub fn find_lv_frame(spect: &Volume<f32>) -> Result<LvFrame, SegmentationError> {
    let located =
        locate_lv(spect).map_err(|e| SegmentationError::LvNotFound { reason: e.reason })?;
    let work = &located.work.geometry;
    let [wx, wy, _] = work.dims;
    let to_point = |v: usize| {
        work.index_to_point(&Point3::new(
            (v % wx) as f64,
            ((v / wx) % wy) as f64,
            (v / (wx * wy)) as f64,
        ))
    };
    let wall: Vec<Point3<f64>> = located.wall.iter().map(|&v| to_point(v)).collect();
    let chosen = located.measures.axis;
    let (axis_line, _) = fit_axis(&wall, &chosen);
    // keep the chosen apex end (the refit moves the line by a few degrees at most)
    let direction = if axis_line.direction.dot(&chosen.direction) < 0.0 {
        -axis_line.direction
    } else {
        axis_line.direction
    };
    let line = AxisLine {
        point: axis_line.point,
        direction,
    };
    let ts: Vec<f64> = wall
        .iter()
        .map(|p| (p - line.point).dot(&line.direction))
        .collect();
    // the wall voxels' centres are up to half a work voxel inside its extremes
    let half = 0.5 * WORK_SPACING_MM;
    let t_min = ts.iter().copied().fold(f64::INFINITY, f64::min) - half;
    let t_max = ts.iter().copied().fold(f64::NEG_INFINITY, f64::max) + half;
    let at = |t: f64| line.point + line.direction.as_ref() * t;
    let (apex, base) = if located.measures.apex_at_low_t {
        (at(t_min), at(t_max))
    } else {
        (at(t_max), at(t_min))
    };
    let mid = at(0.5 * (t_min + t_max));
    // the counts of the study's own voxels that fall in the chosen region
    let g = &spect.geometry;
    let mut in_region = vec![false; work.voxel_count()];
    for &v in &located.region {
        in_region[v] = true;
    }
    let to_work = work.world_to_index() * g.index_to_world();
    let [nx, ny, _] = g.dims;
    let mut counts: Vec<f32> = (0..g.voxel_count())
        .filter(|&v| {
            let q = to_work.transform_point(&Point3::new(
                (v % nx) as f64,
                ((v / nx) % ny) as f64,
                (v / (nx * ny)) as f64,
            ));
            let r: [i64; 3] = std::array::from_fn(|a| q[a].round() as i64);
            (0..3).all(|a| r[a] >= 0 && (r[a] as usize) < work.dims[a])
                && in_region[work.offset(r[0] as usize, r[1] as usize, r[2] as usize)]
        })
        .map(|v| spect.data[v])
        .filter(|x| x.is_finite())
        .collect();
    let peak_counts = quantile_f32(&mut counts, 0.99);
    // NaN-safe: a NaN peak is no peak
    if peak_counts.is_nan() || peak_counts <= 0.0 {
        return Err(SegmentationError::LvNotFound {
            reason: "the LV-shaped region holds no counts on the study's own grid".into(),
        });
    }
    let axis = Unit::new_normalize(base - apex);
    let i_axis = g.direction_matrix().column(0).into_owned();
    Ok(LvFrame::from_axis(
        mid,
        axis,
        i_axis,
        apex,
        base,
        peak_counts,
    ))
}

#[cfg(test)]
mod realistic_tests;

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::imaging::Geometry;
    use nalgebra::Rotation3;

    /// A half prolate-spheroid LV shell (open base) with uptake 100 in the wall, on a
    /// SAX-like grid whose long axis is tilted from k by `tilt` radians. Returns the
    /// volume, the true apex (epicardial) and the true apex→base axis.
    #[allow(clippy::type_complexity)] // a test fixture's tuple, read at each use
    pub(crate) fn lv_shell(
        tilt: f64,
        spacing: f64,
    ) -> (
        Volume<f32>,
        Point3<f64>,
        Unit<Vector3<f64>>,
        impl Fn(&Point3<f64>) -> Option<f64>,
    ) {
        let dims = [(128.0 / spacing) as usize; 3];
        let g = Geometry::axis_aligned(dims, [spacing; 3], [-64.0, -64.0, -64.0]).unwrap();
        let rot = Rotation3::from_axis_angle(&Vector3::x_axis(), tilt);
        // apex → base
        let axis = Unit::new_normalize(rot * Vector3::z());
        // the base 22 mm from the grid centre along the axis: apex and base both in view
        let base_centre = Point3::new(2.0, -3.0, 0.0) + axis.as_ref() * 22.0;
        let (long, short, wall) = (45.0, 28.0, 10.0);
        let inside = move |p: &Point3<f64>| -> bool {
            let d = rot.inverse() * (p - base_centre);
            // apex at d.z = -long; open base at d.z = 0
            if d.z > 0.0 {
                return false;
            }
            let outer = (d.x / short).powi(2) + (d.y / short).powi(2) + (d.z / long).powi(2);
            let inner = (d.x / (short - wall)).powi(2)
                + (d.y / (short - wall)).powi(2)
                + (d.z / (long - wall)).powi(2);
            outer <= 1.0 && inner > 1.0
        };
        let mut v = Volume::filled(g.clone(), 2.0f32);
        for k in 0..dims[2] {
            for j in 0..dims[1] {
                for i in 0..dims[0] {
                    let p = g.index_to_point(&Point3::new(i as f64, j as f64, k as f64));
                    if inside(&p) {
                        let o = g.offset(i, j, k);
                        v.data[o] = 100.0;
                    }
                }
            }
        }
        let apex = base_centre - axis.as_ref() * long;
        // first-order distance to the outer (epicardial) spheroid; None near the
        // open base, where the nearest surface is the cut, not the spheroid
        let outer_distance = move |p: &Point3<f64>| -> Option<f64> {
            let d = rot.inverse() * (p - base_centre);
            if d.z > -wall {
                return None;
            }
            let q = Vector3::new(d.x / short, d.y / short, d.z / long);
            let grad = Vector3::new(q.x / short, q.y / short, q.z / long) / q.norm();
            Some((q.norm() - 1.0) / grad.norm())
        };
        (v, apex, axis, outer_distance)
    }

    #[test]
    fn lv_frame_of_a_tilted_shell_finds_axis_and_apex() {
        let (v, apex, axis, _) = lv_shell(0.2, 3.2);
        let f = find_lv_frame(&v).unwrap();
        let angle = f.axis.dot(&axis).clamp(-1.0, 1.0).acos().to_degrees();
        assert!(angle < 5.0, "axis off by {angle}°");
        assert!(
            (f.apex - apex).norm() < 6.0,
            "apex off by {} mm",
            (f.apex - apex).norm()
        );
        assert!(f.e1.dot(&f.axis).abs() < 1e-12 && f.e2.dot(&f.axis).abs() < 1e-12);
        assert!((f.e1.cross(&f.e2) - f.axis.into_inner()).norm() < 1e-12);
    }

    #[test]
    fn apex_at_high_k_is_recognised_by_the_closed_end() {
        let (v, apex, axis, _) = lv_shell(std::f64::consts::PI - 0.1, 3.2);
        let f = find_lv_frame(&v).unwrap();
        assert!(f.axis.dot(&axis) > 0.99, "axis must point apex → base");
        let off = (f.apex - apex).norm();
        assert!(off < 6.0, "apex off by {off} mm");
    }

    #[test]
    fn brighter_solid_organ_beside_the_lv_is_not_taken_for_it() {
        let (mut v, apex, axis, _) = lv_shell(0.2, 3.2);
        // a "liver": a solid ball three times brighter than the myocardium
        let g = v.geometry.clone();
        let liver = Point3::new(-40.0, 35.0, 20.0);
        for k in 0..g.dims[2] {
            for j in 0..g.dims[1] {
                for i in 0..g.dims[0] {
                    let p = g.index_to_point(&Point3::new(i as f64, j as f64, k as f64));
                    if (p - liver).norm() < 22.0 {
                        let o = g.offset(i, j, k);
                        v.data[o] = 300.0;
                    }
                }
            }
        }
        let f = find_lv_frame(&v).unwrap();
        assert!(f.axis.dot(&axis) > 0.99);
        let off = (f.apex - apex).norm();
        assert!(off < 6.0, "apex off by {off} mm");
    }

    /// Sets the cavity of [`lv_shell`]'s LV to `value` (as blur fills it in).
    fn fill_cavity(v: &mut Volume<f32>, apex: &Point3<f64>, axis: &Unit<Vector3<f64>>, value: f32) {
        let (long, short, wall) = (45.0, 28.0, 10.0);
        let base_centre = apex + axis.as_ref() * long;
        let g = v.geometry.clone();
        for k in 0..g.dims[2] {
            for j in 0..g.dims[1] {
                for i in 0..g.dims[0] {
                    let p = g.index_to_point(&Point3::new(i as f64, j as f64, k as f64));
                    let d = p - base_centre;
                    let along = d.dot(axis);
                    let radial = (d - axis.as_ref() * along).norm();
                    let cavity = along <= 0.0
                        && (radial / (short - wall)).powi(2) + (along / (long - wall)).powi(2)
                            <= 1.0;
                    let o = g.offset(i, j, k);
                    if cavity && v.data[o] < 100.0 {
                        v.data[o] = value;
                    }
                }
            }
        }
    }

    /// Regression test for case_019 of the 60-case evaluation ("no LV
    /// myocardium found"): a cavity blurred to 70 % of the wall is part of the
    /// uptake region at every candidate threshold, so only a fallback
    /// threshold sees the LV as hollow.
    #[test]
    fn lv_with_a_cavity_nearly_as_bright_as_its_wall_is_found() {
        let (mut v, apex, axis, _) = lv_shell(0.2, 3.2);
        fill_cavity(&mut v, &apex, &axis, 70.0);
        let f = find_lv_frame(&v).unwrap();
        let angle = f.axis.dot(&axis).clamp(-1.0, 1.0).acos().to_degrees();
        assert!(angle < 10.0, "axis off by {angle}°");
        let off = (f.apex - apex).norm();
        assert!(off < 8.0, "apex off by {off} mm");
    }

    /// Regression test for case_054: with the LV cavity blurred in, a bright
    /// speckle ring far from the centre was the only hollow region at the
    /// candidate thresholds, and was taken for the LV.
    #[test]
    fn small_off_centre_speckle_ring_is_not_taken_for_the_lv() {
        let (mut v, apex, axis, _) = lv_shell(0.2, 3.2);
        fill_cavity(&mut v, &apex, &axis, 70.0);
        let g = v.geometry.clone();
        // a hollow 3×3×3-voxel ring ~80 mm from the grid centre
        let corner = g.point_to_index(&Point3::new(-50.0, 45.0, -45.0));
        let c: [usize; 3] = std::array::from_fn(|a| corner[a].round() as usize);
        for dk in 0..3 {
            for dj in 0..3 {
                for di in 0..3 {
                    if (di, dj, dk) != (1, 1, 1) {
                        let o = g.offset(c[0] + di, c[1] + dj, c[2] + dk);
                        v.data[o] = 100.0;
                    }
                }
            }
        }
        let f = find_lv_frame(&v).unwrap();
        let off = (f.apex - apex).norm();
        assert!(off < 8.0, "apex off by {off} mm");
        assert!(f.axis.dot(&axis) > 0.98);
    }

    #[test]
    fn empty_volume_has_no_lv() {
        let g = Geometry::axis_aligned([8; 3], [4.0; 3], [0.0; 3]).unwrap();
        assert!(matches!(
            find_lv_frame(&Volume::filled(g, 0.0)),
            Err(SegmentationError::LvNotFound { .. })
        ));
    }
}
