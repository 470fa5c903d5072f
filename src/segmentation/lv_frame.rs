//! The LV's own frame in a SPECT short-axis volume: centre, long axis, apex and base
//! (paper section 2.2.1, first step).
//!
//! High-uptake voxels (≥ half the robust maximum, largest component) are the
//! myocardium. In a short-axis (SAX) reconstruction each slice cuts the LV as a
//! ring or disc centred on the long axis, so a line through the per-slice uptake
//! centroids is the long axis — robust where a PCA of the whole shell is not (a
//! shell cut at its equator has nearly equal variances). The apex is the closed
//! end: walking along the axis from the centre, that direction meets myocardium,
//! the other leaves through the open base.

use super::morphology::{keep_largest_component, label_components};
use super::SegmentationError;
use crate::imaging::Volume;
use nalgebra::{Matrix3, Point3, SymmetricEigen, Unit, Vector3};
use serde::{Deserialize, Serialize};

/// Fraction of the robust maximum above which a voxel counts as myocardium.
pub const UPTAKE_THRESHOLD: f32 = 0.5;

/// Largest extent (mm, along any grid axis) of an uptake region taken for the LV
/// myocardium; an adult LV is at most about 100 mm long.
pub const MAX_LV_EXTENT_MM: f64 = 150.0;

/// Fewest myocardial voxels accepted; fewer means no LV is visible.
pub const MIN_MYOCARDIUM_VOXELS: usize = 20;

/// Smallest uptake region (ml) taken for the LV myocardium: a normal LV wall
/// holds 90–150 ml, and even a wall cut by severe defects keeps tens of ml;
/// smaller hollow regions are noise speckle (26-connected count noise forms
/// small rings).
pub const MIN_LV_REGION_ML: f64 = 20.0;

/// Farthest an LV candidate's centroid may lie from the grid centre (mm): SAX
/// reconstructions are centred on the LV.
pub const MAX_LV_OFFSET_MM: f64 = 60.0;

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

/// The 99.5th percentile of positive finite values (robust against hot voxels), 0
/// when there are none.
pub fn robust_max(values: &[f32]) -> f32 {
    let mut v: Vec<f32> = values
        .iter()
        .copied()
        .filter(|x| x.is_finite() && *x > 0.0)
        .collect();
    if v.is_empty() {
        return 0.0;
    }
    let at = ((v.len() - 1) as f64 * 0.995).round() as usize;
    let (_, x, _) = v.select_nth_unstable_by(at, f32::total_cmp);
    *x
}

/// Fractions of the robust maximum tried, in order, when looking for the LV: low
/// first, because other organs (liver, gut) can outshine the LV.
pub const CANDIDATE_THRESHOLDS: [f32; 6] = [0.25, 0.3, 0.35, 0.4, 0.5, 0.6];

/// Tried only when no [`CANDIDATE_THRESHOLDS`] region is hollow: with severe
/// defects in every territory the wall is barely brighter than the blurred
/// cavity, which fills in at every lower threshold (the 60-case evaluation's
/// case_019: LAD, LCX and RCA defects of severity ≈ 0.65, 14.6 mm FWHM; its LV
/// becomes hollow only at 0.8 of the volume's robust maximum).
pub const FALLBACK_THRESHOLDS: [f32; 3] = [0.7, 0.8, 0.9];

/// The LV myocardium in a SPECT volume as a 0/1 mask, or `None` when no uptake
/// region looks like an LV.
///
/// Uptake regions (≥ one of [`CANDIDATE_THRESHOLDS`] of the volume's robust maximum)
/// are candidates; the LV is the largest *hollow* one — its centroid lies in its cavity,
/// not in its wall — which tells the myocardial cup from solid organs such as the
/// liver. Its wall is then cut at [`UPTAKE_THRESHOLD`] of the LV's own peak, so a
/// brighter organ does not set the LV threshold.
pub fn myocardium_mask(spect: &Volume<f32>, volume_peak: f32) -> Option<(Volume<u8>, f32)> {
    // every threshold proposes its best region; the one nearest the grid centre
    // wins (to the voxel), the lower threshold on ties — a low threshold may merge
    // the LV with the body, a high one may break a defect wall apart
    let voxel = g_min_spacing(spect);
    let nearest_centre = |thresholds: &[f32]| {
        thresholds
            .iter()
            .filter_map(|&t| hollow_region(spect, t * volume_peak))
            .min_by(|a, b| (a.2 / voxel).round().total_cmp(&(b.2 / voxel).round()))
            .map(|(mask, peak, _)| (mask, peak))
    };
    nearest_centre(&CANDIDATE_THRESHOLDS).or_else(|| nearest_centre(&FALLBACK_THRESHOLDS))
}

fn g_min_spacing(v: &Volume<f32>) -> f64 {
    v.geometry
        .spacing
        .iter()
        .copied()
        .fold(f64::INFINITY, f64::min)
}

/// The sizeable hollow region of voxels ≥ `threshold` nearest the grid centre, with
/// its wall cut at [`UPTAKE_THRESHOLD`] of its own peak; also returns that peak and
/// the region's distance from the grid centre (mm).
fn hollow_region(spect: &Volume<f32>, threshold: f32) -> Option<(Volume<u8>, f32, f64)> {
    let g = &spect.geometry;
    let [nx, ny, _] = g.dims;
    let candidate: Vec<bool> = spect
        .data
        .iter()
        .map(|&v| v.is_finite() && v >= threshold)
        .collect();
    let (id, sizes) = label_components(&candidate, g.dims);
    let mut sums = vec![[0.0f64; 3]; sizes.len()];
    let mut lo = vec![[usize::MAX; 3]; sizes.len()];
    let mut hi = vec![[0usize; 3]; sizes.len()];
    for (v, &c) in id.iter().enumerate() {
        if c != 0 {
            let ijk = [v % nx, (v / nx) % ny, v / (nx * ny)];
            let c = c as usize;
            for a in 0..3 {
                sums[c][a] += ijk[a] as f64;
                lo[c][a] = lo[c][a].min(ijk[a]);
                hi[c][a] = hi[c][a].max(ijk[a]);
            }
        }
    }
    // a heart-sized region inside the field of view (the body outline reaches the
    // border and is hollow too)
    let heart_sized = |c: usize| -> bool {
        (0..3).all(|a| {
            lo[c][a] > 0
                && hi[c][a] + 1 < g.dims[a]
                && (hi[c][a] - lo[c][a]) as f64 * g.spacing[a] <= MAX_LV_EXTENT_MM
        })
    };
    let hollow = |c: usize| -> bool {
        let n = sizes[c] as f64;
        let at: [usize; 3] = std::array::from_fn(|a| (sums[c][a] / n).round() as usize);
        id[g.offset(at[0], at[1], at[2])] as usize != c
    };
    let centre: [f64; 3] = std::array::from_fn(|a| (g.dims[a] as f64 - 1.0) / 2.0);
    let off_centre = |c: usize| -> f64 {
        let n = sizes[c] as f64;
        let d = Vector3::from_fn(|a, _| (sums[c][a] / n - centre[a]) * g.spacing[a]);
        d.norm()
    };
    let voxel_ml = g.spacing.iter().product::<f64>() / 1000.0;
    // regression (case_054 of the 60-case evaluation): without the size and
    // position rules a small speckle ring far off centre was taken
    let plausible = |c: usize| -> bool {
        sizes[c] as f64 * voxel_ml >= MIN_LV_REGION_ML && off_centre(c) <= MAX_LV_OFFSET_MM
    };
    let hollows: Vec<usize> = (1..sizes.len())
        .filter(|&c| {
            sizes[c] >= MIN_MYOCARDIUM_VOXELS && heart_sized(c) && plausible(c) && hollow(c)
        })
        .collect();
    let largest = hollows.iter().map(|&c| sizes[c]).max()?;
    // SAX reconstructions are centred on the LV: of the sizeable hollow regions,
    // the one nearest the grid centre
    let lv = hollows
        .into_iter()
        .filter(|&c| sizes[c] * 10 >= largest)
        .min_by(|&a, &b| off_centre(a).total_cmp(&off_centre(b)))?;
    let distance = off_centre(lv);
    // the LV's own peak sets its wall threshold
    let mut values: Vec<f32> = (0..id.len())
        .filter(|&v| id[v] as usize == lv)
        .map(|v| spect.data[v])
        .collect();
    let at = ((values.len() - 1) as f64 * 0.99).round() as usize;
    let (_, lv_peak, _) = values.select_nth_unstable_by(at, f32::total_cmp);
    let lv_peak = *lv_peak;
    let threshold = UPTAKE_THRESHOLD * lv_peak;
    let mut mask = Volume::filled(g.clone(), 0u8);
    for ((m, &c), &value) in mask.data.iter_mut().zip(&id).zip(&spect.data) {
        if c as usize == lv && value >= threshold {
            *m = 1;
        }
    }
    keep_largest_component(&mut mask, 1);
    let kept = mask.data.iter().filter(|&&m| m == 1).count();
    (kept >= MIN_MYOCARDIUM_VOXELS).then_some((mask, lv_peak, distance))
}

/// Finds the LV frame of a SPECT SAX volume.
///
/// # Errors
/// [`SegmentationError::NotFound`] when there is no uptake or too little to fit an
/// axis.
pub fn find_lv_frame(spect: &Volume<f32>) -> Result<LvFrame, SegmentationError> {
    let not_found = || SegmentationError::NotFound {
        structure: "LV myocardium (SPECT uptake)".into(),
    };
    let g = &spect.geometry;
    let peak = robust_max(&spect.data);
    if peak <= 0.0 {
        return Err(not_found());
    }
    let (mask, peak_counts) = myocardium_mask(spect, peak).ok_or_else(not_found)?;
    let [nx, ny, _] = g.dims;
    let points: Vec<Point3<f64>> = (0..g.voxel_count())
        .filter(|&v| mask.data[v] == 1)
        .map(|v| {
            let (i, j, k) = (v % nx, (v / nx) % ny, v / (nx * ny));
            g.index_to_point(&Point3::new(i as f64, j as f64, k as f64))
        })
        .collect();
    let k_axis = Unit::new_normalize(g.direction_matrix().column(2).into_owned());
    let weighted: Vec<(Point3<f64>, f64)> = points.iter().map(|p| (*p, 1.0)).collect();
    // the shell is a body of revolution: its centroid is on the axis, and the axis is
    // the eigenvector of the second moments whose eigenvalue differs from the other two
    let through = weighted_mean(&weighted).ok_or_else(not_found)?;
    let axis_k = symmetry_axis_near(&weighted, &through, &k_axis).unwrap_or(k_axis);
    let (mut t_min, mut t_max) = (f64::INFINITY, f64::NEG_INFINITY);
    for p in &points {
        let t = (p - through).dot(&axis_k);
        t_min = t_min.min(t);
        t_max = t_max.max(t);
    }
    let at = |t: f64| through + axis_k.as_ref() * t;
    let mid = at(0.5 * (t_min + t_max));
    // the closed end (apex) is where the axis line itself meets myocardium
    let meets = |direction: f64| -> bool {
        let step = g.spacing.iter().copied().fold(f64::INFINITY, f64::min) * 0.5;
        let half = 0.5 * (t_max - t_min);
        let mut t = step;
        while t <= half + step {
            let idx = g.point_to_index(&(mid + axis_k.as_ref() * (direction * t)));
            let r: [i64; 3] = std::array::from_fn(|a| idx[a].round() as i64);
            if (0..3).all(|a| r[a] >= 0 && (r[a] as usize) < g.dims[a])
                && *mask.at(r[0] as usize, r[1] as usize, r[2] as usize) == 1
            {
                return true;
            }
            t += step;
        }
        false
    };
    // SAX convention puts the apex at low k; the line test overrides it when decisive
    let apex_at_high_k = meets(1.0) && !meets(-1.0);
    let (apex, base) = if apex_at_high_k {
        (at(t_max), at(t_min))
    } else {
        (at(t_min), at(t_max))
    };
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

fn weighted_mean(points: &[(Point3<f64>, f64)]) -> Option<Point3<f64>> {
    let w: f64 = points.iter().map(|p| p.1).sum();
    if w <= 0.0 {
        return None;
    }
    Some(Point3::from(
        points
            .iter()
            .fold(Vector3::zeros(), |s, (p, pw)| s + p.coords * *pw)
            / w,
    ))
}

/// Largest angle (degrees) between the SAX axis and an accepted symmetry axis.
pub const MAX_AXIS_TILT_DEG: f64 = 35.0;

/// Smallest relative gap between the axis eigenvalue and the other two for the
/// axis to count as distinct (below it the second moments are nearly isotropic and
/// their eigenvectors meaningless).
const MIN_EIGENVALUE_GAP: f64 = 0.08;

/// The eigenvector of the points' second moments nearest `k_axis`, oriented like it,
/// when it is a distinct symmetry axis within [`MAX_AXIS_TILT_DEG`] of `k_axis`.
fn symmetry_axis_near(
    points: &[(Point3<f64>, f64)],
    mean: &Point3<f64>,
    k_axis: &Unit<Vector3<f64>>,
) -> Option<Unit<Vector3<f64>>> {
    let w: f64 = points.iter().map(|p| p.1).sum();
    let mut cov = Matrix3::zeros();
    for (p, pw) in points {
        let d = p - mean;
        cov += d * d.transpose() * (*pw / w);
    }
    let eig = SymmetricEigen::new(cov);
    let best = (0..3).max_by(|&a, &b| {
        eig.eigenvectors
            .column(a)
            .dot(k_axis)
            .abs()
            .total_cmp(&eig.eigenvectors.column(b).dot(k_axis).abs())
    })?;
    let lambda = eig.eigenvalues;
    let scale = lambda.amax();
    let gap = (0..3)
        .filter(|&j| j != best)
        .map(|j| (lambda[best] - lambda[j]).abs())
        .fold(f64::INFINITY, f64::min)
        / scale.max(f64::MIN_POSITIVE);
    let d = Unit::new_normalize(eig.eigenvectors.column(best).into_owned());
    let cos = d.dot(k_axis);
    let tilt = cos.abs().clamp(-1.0, 1.0).acos().to_degrees();
    (gap > MIN_EIGENVALUE_GAP && tilt <= MAX_AXIS_TILT_DEG).then(|| if cos < 0.0 { -d } else { d })
}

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
            Err(SegmentationError::NotFound { .. })
        ));
    }
}
