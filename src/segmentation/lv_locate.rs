//! Finding the LV myocardium in a SPECT study of any orientation (issue 15).
//!
//! Nothing here assumes how the study's grid is oriented (short-axis or
//! transaxial, any direction cosines), where the heart lies in the field of view,
//! or that the hottest voxels are myocardium:
//!
//! 1. The counts are smoothed (σ = [`SMOOTHING_SIGMA_MM`]) and resampled onto an
//!    isotropic [`WORK_SPACING_MM`] grid with the study's own direction cosines
//!    (a rotation only: every measure below is in LPS mm, so it does not matter
//!    which way the grid points).
//! 2. At each of [`LEVELS`] (fractions of the smoothed maximum, from 8 %, so that a
//!    focus twice as hot as the myocardium still leaves levels that cut the wall),
//!    the region above the level loses its thick parts: the morphological opening
//!    with a ball of each of [`THIN_RADII_MM`] (every place such a ball fits) is
//!    removed. A blurred myocardial wall survives; the liver, the stomach or a
//!    bowel loop does not, and a wall they touch is cut free of them.
//! 3. Each remaining face-connected region is a candidate. Its cavity is the set of
//!    voxels outside it that it encloses along most of 13 lines through them; solid
//!    regions (hot foci) have none. Its long axis is the line about which the wall
//!    is most nearly whole rings of a surface of revolution ([`RevolutionFit`]:
//!    concentric circles along the line, fitted by pattern search from the
//!    principal axes and 40 directions over the sphere): a missing sector (a
//!    perfusion defect, the wall cut free from the liver) moves a circle fit far
//!    less than it moves a centroid.
//! 4. A shape prior scores every candidate ([`ShellMeasures::score`]): wall volume,
//!    length, radius, apparent wall thickness, hollowness, a cavity well below the
//!    wall's counts, a closed apex, and a level near half the region's own peak.
//!    Around the best few, a local pass repeats 2–4 at [`LOCAL_LEVELS`] of the
//!    candidate's own peak (a blurred LV at 6.4 mm is hollow only within a narrow
//!    band of levels, which the coarse levels can straddle).
//! 5. The LV is the place (cavity centre) where the accepted candidates weigh most
//!    (Σ e^score), its axis the weighted mean of the agreeing candidates' axes, its
//!    apex the end where the counts along the axis meet a wall ([`apex_side`]).
//!    No candidate scoring at least [`MIN_SCORE`] means no visible LV, with the
//!    reason.

use super::morphology::label_face_components;
use crate::imaging::resample::{resample_affine, Interpolant};
use crate::imaging::{Geometry, Interpolation, Volume};
use nalgebra::{Matrix3, Matrix4, Point3, SymmetricEigen, Unit, Vector3};

/// Spacing (mm) of the isotropic grid the LV is looked for on: fine enough for a
/// wall blurred to ≥ 12 mm to be 3 voxels across, coarse enough that a 400 mm
/// field of view is 10⁶ voxels.
pub const WORK_SPACING_MM: f64 = 4.0;

/// Gaussian smoothing (σ, mm) of the counts before resampling: Poisson noise at
/// 30 counts per voxel would otherwise break walls at every level.
pub const SMOOTHING_SIGMA_MM: f64 = 3.0;

/// Levels tried, as fractions of the smoothed maximum (which may be a hot focus).
pub const LEVELS: [f32; 13] = [
    0.08, 0.11, 0.14, 0.18, 0.22, 0.27, 0.33, 0.4, 0.48, 0.57, 0.67, 0.78, 0.88,
];

/// Radii (mm) of the balls whose openings remove thick (non-wall) uptake; each
/// level is opened with both. The larger keeps a wall blurred to 36 mm at low
/// levels; the smaller also cuts off a bowel focus of 25–35 mm stuck to the wall
/// (which the larger leaves, making the LV look long and open).
pub const THIN_RADII_MM: [f64; 2] = [12.0, 18.0];

/// Lowest shape-prior score ([`ShellMeasures::score`]) accepted as an LV.
pub const MIN_SCORE: f64 = -4.0;

/// Smallest share of the study's (smoothed) maximum an LV's own peak may have: the
/// myocardium is among the hottest structures, extracardiac foci reach 2–3× it.
pub const MIN_PEAK_FRACTION: f64 = 0.25;

/// Largest field of view (mm, along any grid axis) searched: SPECT detectors
/// are at most about 600 mm wide; more means a wrong spacing, and the 4 mm work
/// grid of such a study would not fit in memory.
pub const MAX_FIELD_OF_VIEW_MM: f64 = 1000.0;

/// Smallest region (ml) measured at all: below it, count-noise speckle.
const MIN_REGION_ML: f64 = 8.0;

/// Largest extent (mm) of a region measured: bigger is body outline or bowel.
const MAX_REGION_EXTENT_MM: f64 = 180.0;

/// A line in LPS mm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisLine {
    /// A point on the line.
    pub point: Point3<f64>,
    /// Its direction.
    pub direction: Unit<Vector3<f64>>,
}

/// What the shape prior is scored on, for one candidate region.
#[derive(Debug, Clone, PartialEq)]
pub struct ShellMeasures {
    /// Level (fraction of the smoothed maximum).
    pub level: f32,
    /// The level relative to the region's own 99th-percentile smoothed counts.
    pub relative_level: f64,
    /// The region's own 99th-percentile smoothed counts over the study's maximum.
    pub peak_fraction: f64,
    /// Wall volume (ml).
    pub wall_ml: f64,
    /// Enclosed cavity volume (ml).
    pub cavity_ml: f64,
    /// Mean smoothed counts of the cavity over those of the wall: a blurred LV
    /// cavity stays well below its wall, the pores of a noisy organ only just.
    pub cavity_contrast: f64,
    /// Centroid of the cavity, LPS mm.
    pub cavity_centre: Point3<f64>,
    /// Length along the fitted axis (1st–99th percentile of the wall), mm.
    pub length_mm: f64,
    /// Median distance of the mid-length wall from the axis, mm.
    pub radius_mm: f64,
    /// Apparent wall thickness, √12 × the RMS deviation of the wall's distance from
    /// the axis about its mean at each height (a uniform slab of width w gives w).
    pub thickness_mm: f64,
    /// Whether exactly one end is closed (wall near the axis at that end only).
    pub closed_apex: bool,
    /// Whether the apex is at the low end of `axis` (parameter t decreasing).
    pub apex_at_low_t: bool,
    /// The fitted long axis.
    pub axis: AxisLine,
}

/// Band penalty: 0 inside `[lo, hi]`, −((distance outside) / soft)² beyond.
fn band(x: f64, lo: f64, hi: f64, soft: f64) -> f64 {
    let d = if x < lo {
        lo - x
    } else if x > hi {
        x - hi
    } else {
        0.0
    };
    -(d / soft).powi(2)
}

impl ShellMeasures {
    /// Log-plausibility under the LV shape prior (0 = every measure in its normal
    /// range). Ranges are those of the thresholded, blurred wall, not the anatomy:
    /// 60–200 ml of myocardium, 6–14 mm walls and 60–110 mm long axes seen at
    /// 8–15 mm FWHM and cut at 40–65 % of their peak.
    pub fn score(&self) -> f64 {
        let hollowness = self.cavity_ml / (self.cavity_ml + self.wall_ml);
        band(self.wall_ml, 25.0, 350.0, 15.0)
            + band(self.length_mm, 40.0, 140.0, 10.0)
            + band(self.radius_mm, 14.0, 45.0, 4.0)
            + band(self.thickness_mm, 5.0, 30.0, 5.0)
            + band(hollowness, 0.1, 0.9, 0.05)
            + band(self.cavity_contrast, 0.0, 0.8, 0.05)
            + band(self.relative_level, 0.4, 0.7, 0.08)
            // a gentle pull towards the usual half-peak wall breaks ties between levels
            - 0.3 * ((self.relative_level - 0.55) / 0.15).powi(2)
            + if self.closed_apex { 0.0 } else { -1.5 }
    }

    /// The measures outside their normal range, in words (for the error of a study
    /// without a visible LV).
    pub fn complaints(&self) -> Vec<String> {
        let hollowness = self.cavity_ml / (self.cavity_ml + self.wall_ml);
        let mut out = Vec::new();
        let mut check = |ok: bool, what: String| {
            if !ok {
                out.push(what);
            }
        };
        check(
            (25.0..=350.0).contains(&self.wall_ml),
            format!("wall {:.0} ml (25–350)", self.wall_ml),
        );
        check(
            (40.0..=140.0).contains(&self.length_mm),
            format!("length {:.0} mm (40–140)", self.length_mm),
        );
        check(
            (14.0..=45.0).contains(&self.radius_mm),
            format!("radius {:.0} mm (14–45)", self.radius_mm),
        );
        check(
            (5.0..=30.0).contains(&self.thickness_mm),
            format!("wall thickness {:.0} mm (5–30)", self.thickness_mm),
        );
        check(
            (0.1..=0.9).contains(&hollowness),
            format!("cavity {:.0} % of its volume (10–90 %)", 100.0 * hollowness),
        );
        check(
            self.cavity_contrast <= 0.8,
            format!(
                "cavity at {:.0} % of the wall's counts (≤ 80 %)",
                100.0 * self.cavity_contrast
            ),
        );
        check(self.closed_apex, "no closed apex".into());
        out
    }
}

/// The LV the locator found, on its work grid.
#[derive(Debug, Clone)]
pub struct LocatedLv {
    /// The smoothed, resampled counts.
    pub work: Volume<f32>,
    /// Work-grid offsets of the LV wall: the chosen region above half its own
    /// 99th-percentile smoothed counts.
    pub wall: Vec<usize>,
    /// Work-grid offsets of the whole chosen region (at its level).
    pub region: Vec<usize>,
    /// The chosen candidate's measures.
    pub measures: ShellMeasures,
}

/// Why no LV was located (the text of the error).
#[derive(Debug, Clone, PartialEq)]
pub struct NotLocated {
    /// What was seen instead.
    pub reason: String,
}

/// Separable Gaussian smoothing of `data` (`dims`, i fastest), σ per axis in
/// voxels, edges clamped.
pub fn gaussian_smooth(data: &mut [f32], dims: [usize; 3], sigma_voxels: [f64; 3]) {
    let strides = [1, dims[0], dims[0] * dims[1]];
    let mut line = Vec::new();
    for axis in 0..3 {
        let sigma = sigma_voxels[axis];
        if sigma < 0.2 || dims[axis] < 2 {
            continue;
        }
        let radius = (3.0 * sigma).ceil() as i64;
        let kernel: Vec<f32> = (-radius..=radius)
            .map(|x| (-(x as f64).powi(2) / (2.0 * sigma * sigma)).exp() as f32)
            .collect();
        let total: f32 = kernel.iter().sum();
        let kernel: Vec<f32> = kernel.iter().map(|w| w / total).collect();
        let n = dims[axis];
        let stride = strides[axis];
        let others: Vec<usize> = (0..data.len())
            .filter(|&v| (v / stride).is_multiple_of(n))
            .collect();
        for start in others {
            line.clear();
            line.extend((0..n).map(|x| data[start + x * stride]));
            for x in 0..n {
                let mut acc = 0.0;
                for (w, dx) in kernel.iter().zip(-radius..=radius) {
                    let at = (x as i64 + dx).clamp(0, n as i64 - 1) as usize;
                    acc += w * line[at];
                }
                data[start + x * stride] = acc;
            }
        }
    }
}

/// The smoothed counts on the isotropic work grid (same centre, same directions).
pub fn work_volume(spect: &Volume<f32>) -> Volume<f32> {
    let g = &spect.geometry;
    let mut smoothed: Vec<f32> = spect
        .data
        .iter()
        .map(|&v| if v.is_finite() { v.max(0.0) } else { 0.0 })
        .collect();
    gaussian_smooth(
        &mut smoothed,
        g.dims,
        std::array::from_fn(|a| SMOOTHING_SIGMA_MM / g.spacing[a]),
    );
    let source = Volume {
        geometry: g.clone(),
        data: smoothed,
    };
    let s = WORK_SPACING_MM;
    let dims: [usize; 3] =
        std::array::from_fn(|a| ((g.dims[a] as f64 * g.spacing[a]) / s).round().max(2.0) as usize);
    let direction = g.direction_matrix();
    let half = Vector3::from_fn(|a, _| 0.5 * (dims[a] as f64 - 1.0) * s);
    let origin = g.centre() - direction * half;
    let work = Geometry {
        dims,
        spacing: [s; 3],
        origin: [origin.x, origin.y, origin.z],
        direction: g.direction,
    };
    resample_affine(
        &Interpolant::new(&source, Interpolation::Trilinear),
        &work,
        &Matrix4::identity(),
        0.0,
    )
}

/// Neighbour offsets with their chamfer weights.
type Weighted = Vec<([i64; 3], f32)>;

/// Offsets of the 26 neighbours with their chamfer weights, split into the 13
/// that precede a voxel in storage order and the 13 that follow it.
fn chamfer_neighbours() -> (Weighted, Weighted) {
    let (mut before, mut after) = (Vec::new(), Vec::new());
    for dk in -1i64..=1 {
        for dj in -1i64..=1 {
            for di in -1i64..=1 {
                let nonzero = [di, dj, dk].iter().filter(|&&d| d != 0).count();
                if nonzero == 0 {
                    continue;
                }
                let w = (nonzero as f32).sqrt();
                let linear = di + 3 * (dj + 3 * dk);
                if linear < 0 {
                    before.push(([di, dj, dk], w));
                } else {
                    after.push(([di, dj, dk], w));
                }
            }
        }
    }
    (before, after)
}

/// Chamfer distance (voxels; weights 1, √2, √3) of every voxel to the nearest
/// `seed` voxel (`f32::INFINITY` when there is none).
fn chamfer_distance(seed: &[bool], dims: [usize; 3]) -> Vec<f32> {
    let [nx, ny, nz] = dims;
    let mut d: Vec<f32> = seed
        .iter()
        .map(|&s| if s { 0.0 } else { f32::INFINITY })
        .collect();
    let (before, after) = chamfer_neighbours();
    let pass = |d: &mut Vec<f32>,
                offsets: &[([i64; 3], f32)],
                order: &mut dyn Iterator<Item = usize>| {
        for v in order {
            let (i, j, k) = (
                (v % nx) as i64,
                ((v / nx) % ny) as i64,
                (v / (nx * ny)) as i64,
            );
            let mut best = d[v];
            for (o, w) in offsets {
                let (a, b, c) = (i + o[0], j + o[1], k + o[2]);
                if a < 0 || b < 0 || c < 0 || a >= nx as i64 || b >= ny as i64 || c >= nz as i64 {
                    continue;
                }
                let n = a as usize + nx * (b as usize + ny * c as usize);
                best = best.min(d[n] + w);
            }
            d[v] = best;
        }
    };
    let n = d.len();
    pass(&mut d, &before, &mut (0..n));
    pass(&mut d, &after, &mut (0..n).rev());
    d
}

/// `inside` without its thick parts: minus the opening with a ball of
/// `radius_voxels` (the union of all such balls that fit inside).
pub fn thin_part(inside: &[bool], dims: [usize; 3], radius_voxels: f32) -> Vec<bool> {
    let outside: Vec<bool> = inside.iter().map(|&x| !x).collect();
    let depth = chamfer_distance(&outside, dims);
    let core: Vec<bool> = depth.iter().map(|&d| d > radius_voxels).collect();
    if !core.iter().any(|&c| c) {
        return inside.to_vec();
    }
    let reach = chamfer_distance(&core, dims);
    inside
        .iter()
        .zip(&reach)
        // one voxel more than the ball: chamfer distances leave a voxel-thin rim on
        // oblique faces, which would enclose the organ like a wall
        .map(|(&x, &r)| x && r > radius_voxels + 1.0)
        .collect()
}

/// The 13 line directions through a voxel (one of each ± pair of neighbours).
fn line_directions() -> Vec<[i64; 3]> {
    let mut out = Vec::new();
    for dk in -1i64..=1 {
        for dj in -1i64..=1 {
            for di in -1i64..=1 {
                if di + 3 * (dj + 3 * dk) > 0 {
                    out.push([di, dj, dk]);
                }
            }
        }
    }
    out
}

/// Lines (of 13) that must meet the wall on both sides of a voxel for it to count
/// as cavity: most lines through a cavity voxel of a cup do, none through a voxel
/// outside a convex body.
const ENCLOSING_LINES: usize = 6;

/// Voxels of the box `dims` (mask `wall`) enclosed by the wall (see
/// [`ENCLOSING_LINES`]).
fn enclosed(wall: &[bool], dims: [usize; 3]) -> Vec<bool> {
    let [nx, ny, nz] = dims;
    let lines = line_directions();
    let inside = |a: i64, b: i64, c: i64| {
        a >= 0 && b >= 0 && c >= 0 && a < nx as i64 && b < ny as i64 && c < nz as i64
    };
    let hits = |i: i64, j: i64, k: i64, d: [i64; 3]| -> bool {
        let (mut a, mut b, mut c) = (i + d[0], j + d[1], k + d[2]);
        while inside(a, b, c) {
            if wall[a as usize + nx * (b as usize + ny * c as usize)] {
                return true;
            }
            a += d[0];
            b += d[1];
            c += d[2];
        }
        false
    };
    (0..wall.len())
        .map(|v| {
            if wall[v] {
                return false;
            }
            let (i, j, k) = (
                (v % nx) as i64,
                ((v / nx) % ny) as i64,
                (v / (nx * ny)) as i64,
            );
            let mut count = 0;
            for (n, d) in lines.iter().enumerate() {
                if hits(i, j, k, *d) && hits(i, j, k, [-d[0], -d[1], -d[2]]) {
                    count += 1;
                }
                // cannot reach the quota any more
                if count + (lines.len() - n - 1) < ENCLOSING_LINES {
                    return false;
                }
            }
            count >= ENCLOSING_LINES
        })
        .collect()
}

/// Heights and radii of `points` about `axis`.
fn cylindrical(points: &[Point3<f64>], axis: &AxisLine) -> (Vec<f64>, Vec<f64>) {
    points
        .iter()
        .map(|p| {
            let d = p - axis.point;
            let t = d.dot(&axis.direction);
            (t, (d - axis.direction.as_ref() * t).norm())
        })
        .unzip()
}

/// Height bins (mm) in which the wall's radii are compared.
const BIN_MM: f64 = 4.0;

/// How far `points` are from a surface of revolution about an axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RevolutionFit {
    /// Mean squared deviation (mm²) of each point's distance from the axis about
    /// the mean of its height bin: 0 for concentric circles along the axis.
    pub residual: f64,
    /// Mean over height bins (point-weighted) of the length of the mean azimuth
    /// unit vector: 0 for full rings, ~0.64 for half rings (the rings a wrong
    /// axis cuts through a cup near its rim), 1 for a single point.
    pub imbalance: f64,
}

/// Weight (mm) of [`RevolutionFit::imbalance`] against the RMS residual in the
/// axis cost. Near-spherical cups are nearly surfaces of revolution about every
/// diameter; only about the true axis are the rings whole. Small, because a
/// perfusion defect unbalances the true rings too (and a circle fit, unlike a
/// centroid, is not pulled by it).
pub const IMBALANCE_WEIGHT_MM: f64 = 6.0;

impl RevolutionFit {
    /// The cost the axis search minimises (mm).
    pub fn cost(&self) -> f64 {
        self.residual.sqrt() + IMBALANCE_WEIGHT_MM * self.imbalance
    }
}

/// [`RevolutionFit`] of `points` about `axis`.
pub fn revolution_fit(points: &[Point3<f64>], axis: &AxisLine) -> RevolutionFit {
    let (u, v) = perpendiculars(&axis.direction);
    let mut t = Vec::with_capacity(points.len());
    let mut radial = Vec::with_capacity(points.len());
    for p in points {
        let d = p - axis.point;
        let h = d.dot(&axis.direction);
        t.push(h);
        radial.push(d - axis.direction.as_ref() * h);
    }
    let lo = t.iter().copied().fold(f64::INFINITY, f64::min);
    let bins = t
        .iter()
        .map(|&x| ((x - lo) / BIN_MM) as usize)
        .max()
        .map_or(0, |b| b + 1);
    let mut sum = vec![0.0; bins];
    let mut sum2 = vec![0.0; bins];
    let mut heading = vec![(0.0, 0.0); bins];
    let mut count = vec![0usize; bins];
    for (&x, w) in t.iter().zip(&radial) {
        let b = ((x - lo) / BIN_MM) as usize;
        let r = w.norm();
        sum[b] += r;
        sum2[b] += r * r;
        if r > 1e-9 {
            heading[b].0 += w.dot(&u) / r;
            heading[b].1 += w.dot(&v) / r;
        }
        count[b] += 1;
    }
    let (mut sse, mut imbalance, mut n) = (0.0, 0.0, 0usize);
    for b in 0..bins {
        // a bin of one or two points is a circle through them: no evidence
        if count[b] >= 3 {
            let c = count[b] as f64;
            sse += sum2[b] - sum[b] * sum[b] / c;
            imbalance += (heading[b].0 * heading[b].0 + heading[b].1 * heading[b].1).sqrt();
            n += count[b];
        }
    }
    if n == 0 {
        RevolutionFit {
            residual: f64::INFINITY,
            imbalance: 1.0,
        }
    } else {
        RevolutionFit {
            residual: sse / n as f64,
            imbalance: imbalance / n as f64,
        }
    }
}

/// Two unit vectors completing `a` to an orthonormal frame.
fn perpendiculars(a: &Unit<Vector3<f64>>) -> (Vector3<f64>, Vector3<f64>) {
    let helper = if a.x.abs() < 0.8 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let u = a.cross(&helper).normalize();
    let v = a.cross(&u);
    (u, v)
}

/// The line about which `points` are most nearly whole rings of a surface of
/// revolution ([`RevolutionFit::cost`]), by pattern search from `start` over the
/// line's tilt (two angles) and offset (two shifts).
pub fn fit_axis(points: &[Point3<f64>], start: &AxisLine) -> (AxisLine, RevolutionFit) {
    let (u, v) = perpendiculars(&start.direction);
    let line = |x: &[f64; 4]| AxisLine {
        point: start.point + u * x[0] + v * x[1],
        direction: Unit::new_normalize(start.direction.as_ref() + u * x[2] + v * x[3]),
    };
    let fit = |x: &[f64; 4]| revolution_fit(points, &line(x));
    let mut x = [0.0; 4];
    let mut best = fit(&x);
    // shifts in mm, tilts as tangents
    let mut step = [4.0, 4.0, 0.12, 0.12];
    for _ in 0..200 {
        let mut improved = false;
        for p in 0..4 {
            for sign in [1.0, -1.0] {
                let mut y = x;
                y[p] += sign * step[p];
                let f = fit(&y);
                if f.cost() < best.cost() {
                    best = f;
                    x = y;
                    improved = true;
                }
            }
        }
        if !improved {
            step.iter_mut().for_each(|s| *s *= 0.5);
            if step[0] < 0.1 && step[2] < 0.002 {
                break;
            }
        }
    }
    (line(&x), best)
}

/// The p-quantile (0–1) of `values` (sorted copy).
fn quantile(values: &[f64], p: f64) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return f64::NAN;
    }
    v[((v.len() - 1) as f64 * p).round() as usize]
}

/// Shape of `points` about `axis`: (length, mid radius, apparent thickness, apex
/// end decided by the closed cap, apex at low t).
fn shape_about(points: &[Point3<f64>], axis: &AxisLine, residual: f64) -> Shape {
    let (t, r) = cylindrical(points, axis);
    let (t_lo, t_hi) = (quantile(&t, 0.01), quantile(&t, 0.99));
    let length = t_hi - t_lo;
    let mid: Vec<f64> = t
        .iter()
        .zip(&r)
        .filter(|(&x, _)| (x - t_lo) >= 0.3 * length && (t_hi - x) >= 0.3 * length)
        .map(|(_, &ri)| ri)
        .collect();
    let radius = if mid.is_empty() {
        quantile(&r, 0.5)
    } else {
        quantile(&mid, 0.5)
    };
    // wall near the axis in the end thirds: a cap
    let cap = |low: bool| {
        t.iter()
            .zip(&r)
            .filter(|(&x, &ri)| {
                let near_end = if low {
                    x - t_lo < 0.3 * length
                } else {
                    t_hi - x < 0.3 * length
                };
                near_end && ri < 0.4 * radius
            })
            .count()
    };
    let (low, high) = (cap(true), cap(false));
    let decisive = |a: usize, b: usize| a >= 3 * b + 3;
    let closed = decisive(low, high) || decisive(high, low);
    let apex_low = if closed {
        low > high
    } else {
        // no clear cap (an apex cut by the field of view, an apical defect): the
        // LV narrows towards its apex
        let band_radius = |from: f64, to: f64| {
            let v: Vec<f64> = t
                .iter()
                .zip(&r)
                .filter(|(&x, _)| x >= t_lo + from * length && x <= t_lo + to * length)
                .map(|(_, &ri)| ri)
                .collect();
            if v.is_empty() {
                f64::NAN
            } else {
                quantile(&v, 0.5)
            }
        };
        band_radius(0.1, 0.35) <= band_radius(0.65, 0.9)
    };
    let thickness = (12.0 * residual).sqrt();
    (length, radius, thickness, closed, apex_low)
}

/// Principal axes of `points` (unit columns), largest variance first.
fn principal_axes(points: &[Point3<f64>]) -> (Point3<f64>, [Unit<Vector3<f64>>; 3]) {
    let n = points.len().max(1) as f64;
    let mean = Point3::from(points.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / n);
    let mut cov = Matrix3::zeros();
    for p in points {
        let d = p - mean;
        cov += d * d.transpose() / n;
    }
    let eig = SymmetricEigen::new(cov);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let axes = order.map(|c| Unit::new_normalize(eig.eigenvectors.column(c).into_owned()));
    (mean, axes)
}

/// Directions tried as starts of the axis search, besides the principal axes: a
/// near-spherical cup's principal axes are arbitrary.
const START_DIRECTIONS: usize = 40;

/// Starts refined by pattern search (the cheapest by [`RevolutionFit::cost`]).
const REFINED_STARTS: usize = 4;

/// Shape measures of a wall about its axis: (length, mid radius, apparent
/// thickness, closed apex, apex at low t).
type Shape = (f64, f64, f64, bool, bool);

/// The long axis of a wall with cavity: principal axes of the filled body and
/// directions spread over the sphere are scored as axes through its centroid, the
/// best few refined by [`fit_axis`], the least cost wins.
fn best_axis(wall: &[Point3<f64>], filled: &[Point3<f64>]) -> (AxisLine, RevolutionFit, Shape) {
    let (mean, axes) = principal_axes(filled);
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    let mut starts: Vec<Unit<Vector3<f64>>> = axes.to_vec();
    // a Fibonacci half-sphere: each line once
    starts.extend((0..START_DIRECTIONS).map(|n| {
        let z = (n as f64 + 0.5) / START_DIRECTIONS as f64;
        let rho = (1.0 - z * z).sqrt();
        let phi = golden * n as f64;
        Unit::new_normalize(Vector3::new(rho * phi.cos(), rho * phi.sin(), z))
    }));
    let mut scored: Vec<(f64, AxisLine)> = starts
        .into_iter()
        .map(|direction| {
            let line = AxisLine {
                point: mean,
                direction,
            };
            (revolution_fit(wall, &line).cost(), line)
        })
        .collect();
    scored.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (line, fit) = scored
        .iter()
        .take(REFINED_STARTS)
        .map(|(_, start)| fit_axis(wall, start))
        .min_by(|a, b| a.1.cost().total_cmp(&b.1.cost()))
        .expect("at least one start");
    let shape = shape_about(wall, &line, fit.residual);
    (line, fit, shape)
}

/// Measures one candidate region (work-grid offsets).
fn measure(
    work: &Volume<f32>,
    region: &[usize],
    level: f32,
    threshold: f32,
) -> Option<ShellMeasures> {
    let peak = threshold / level;
    let g = &work.geometry;
    let [nx, ny, _] = g.dims;
    let voxel_ml = WORK_SPACING_MM.powi(3) / 1000.0;
    let wall_ml = region.len() as f64 * voxel_ml;
    if wall_ml < MIN_REGION_ML {
        return None;
    }
    let ijk = |v: usize| [v % nx, (v / nx) % ny, v / (nx * ny)];
    let mut lo = [usize::MAX; 3];
    let mut hi = [0usize; 3];
    for &v in region {
        let c = ijk(v);
        for a in 0..3 {
            lo[a] = lo[a].min(c[a]);
            hi[a] = hi[a].max(c[a]);
        }
    }
    if (0..3).any(|a| (hi[a] - lo[a]) as f64 * WORK_SPACING_MM > MAX_REGION_EXTENT_MM) {
        return None;
    }
    let dims: [usize; 3] = std::array::from_fn(|a| hi[a] - lo[a] + 1);
    let local =
        |c: [usize; 3]| (c[0] - lo[0]) + dims[0] * ((c[1] - lo[1]) + dims[1] * (c[2] - lo[2]));
    let mut mask = vec![false; dims.iter().product()];
    for &v in region {
        mask[local(ijk(v))] = true;
    }
    let cavity = enclosed(&mask, dims);
    let point = |l: usize| {
        let c = [
            l % dims[0],
            (l / dims[0]) % dims[1],
            l / (dims[0] * dims[1]),
        ];
        g.index_to_point(&Point3::new(
            (c[0] + lo[0]) as f64,
            (c[1] + lo[1]) as f64,
            (c[2] + lo[2]) as f64,
        ))
    };
    let wall: Vec<Point3<f64>> = (0..mask.len()).filter(|&l| mask[l]).map(point).collect();
    let hollow: Vec<Point3<f64>> = (0..mask.len()).filter(|&l| cavity[l]).map(point).collect();
    let cavity_ml = hollow.len() as f64 * voxel_ml;
    let to_vol = |l: usize| {
        let c = [
            l % dims[0],
            (l / dims[0]) % dims[1],
            l / (dims[0] * dims[1]),
        ];
        g.offset(c[0] + lo[0], c[1] + lo[1], c[2] + lo[2])
    };
    let mean_of = |pick: &dyn Fn(usize) -> bool| {
        let (sum, n) = (0..mask.len())
            .filter(|&l| pick(l))
            .fold((0.0, 0usize), |(s, n), l| {
                (s + work.data[to_vol(l)] as f64, n + 1)
            });
        sum / n.max(1) as f64
    };
    let cavity_contrast = mean_of(&|l| cavity[l]) / mean_of(&|l| mask[l]).max(f64::MIN_POSITIVE);
    let cavity_centre = Point3::from(
        hollow.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / hollow.len().max(1) as f64,
    );
    // solid regions (hot foci, organ rims) have no cavity to measure a cup around
    if cavity_ml < 0.02 * wall_ml || hollow.len() < 4 {
        return None;
    }
    let filled: Vec<Point3<f64>> = wall.iter().chain(&hollow).copied().collect();
    let (axis, _, (length_mm, radius_mm, thickness_mm, closed_apex, apex_at_low_t)) =
        best_axis(&wall, &filled);
    let mut values: Vec<f64> = region.iter().map(|&v| work.data[v] as f64).collect();
    let own_peak = quantile(&values, 0.99);
    values.clear();
    Some(ShellMeasures {
        level,
        relative_level: threshold as f64 / own_peak.max(f64::MIN_POSITIVE),
        peak_fraction: own_peak / peak as f64,
        wall_ml,
        cavity_ml,
        cavity_contrast,
        cavity_centre,
        length_mm,
        radius_mm,
        thickness_mm,
        closed_apex,
        apex_at_low_t,
        axis,
    })
}

/// Regions of `vol` above `threshold` after [`thin_part`], measured; region
/// offsets are `vol`'s.
/// Measured candidates, and the unmeasured heart-sized regions (solid at this
/// level: a small, blurred LV may be hollow only between the coarse levels).
type Found = (Vec<(ShellMeasures, Vec<usize>)>, Vec<Vec<usize>>);

fn candidates(vol: &Volume<f32>, threshold: f32, peak: f32) -> Found {
    let dims = vol.geometry.dims;
    let above: Vec<bool> = vol.data.iter().map(|&v| v >= threshold).collect();
    let mut regions = Vec::new();
    for radius_mm in THIN_RADII_MM {
        let thin = thin_part(&above, dims, (radius_mm / WORK_SPACING_MM) as f32);
        let (id, sizes) = label_face_components(&thin, dims);
        let mut members: Vec<Vec<usize>> = vec![Vec::new(); sizes.len()];
        for (v, &c) in id.iter().enumerate() {
            if c != 0 {
                members[c as usize].push(v);
            }
        }
        regions.extend(members.into_iter().skip(1));
    }
    let voxel_ml = WORK_SPACING_MM.powi(3) / 1000.0;
    let mut measured = Vec::new();
    let mut solid = Vec::new();
    for region in regions {
        match measure(vol, &region, threshold / peak, threshold) {
            Some(m) => measured.push((m, region)),
            None => {
                let ml = region.len() as f64 * voxel_ml;
                if (SOLID_SEED_ML.0..=SOLID_SEED_ML.1).contains(&ml) {
                    solid.push(region);
                }
            }
        }
    }
    (measured, solid)
}

/// Volumes (ml) of solid regions that seed the local pass too.
const SOLID_SEED_ML: (f64, f64) = (20.0, 400.0);

/// Solid seeds of the local pass, hottest first.
const SOLID_SEEDS: usize = 3;

/// The part of `work` in the index box `lo..=hi`, and the map from its offsets to
/// `work`'s.
fn crop(
    work: &Volume<f32>,
    lo: [usize; 3],
    hi: [usize; 3],
) -> (Volume<f32>, impl Fn(usize) -> usize) {
    let g = &work.geometry;
    let dims: [usize; 3] = std::array::from_fn(|a| hi[a] - lo[a] + 1);
    let origin = g.index_to_point(&Point3::new(lo[0] as f64, lo[1] as f64, lo[2] as f64));
    let geometry = Geometry {
        dims,
        spacing: g.spacing,
        origin: [origin.x, origin.y, origin.z],
        direction: g.direction,
    };
    let mut data = Vec::with_capacity(dims.iter().product());
    for k in lo[2]..=hi[2] {
        for j in lo[1]..=hi[1] {
            let row = g.offset(lo[0], j, k);
            data.extend_from_slice(&work.data[row..row + dims[0]]);
        }
    }
    let [gx, gy, _] = g.dims;
    let to_work = move |v: usize| {
        let (i, j, k) = (
            v % dims[0],
            (v / dims[0]) % dims[1],
            v / (dims[0] * dims[1]),
        );
        (lo[0] + i) + gx * ((lo[1] + j) + gy * (lo[2] + k))
    };
    (Volume { geometry, data }, to_work)
}

/// Cosine of the largest angle between axes averaged into the LV's (20°).
const AGREEING_AXES_COS: f64 = 0.94;

/// Candidates whose cavities lie within this distance (mm) are the same region.
const CLUSTER_MM: f64 = 20.0;

/// Steps (mm) of the axial profile [`apex_side`] reads, and their number.
const PROFILE_STEP_MM: f64 = 4.0;
const PROFILE_STEPS: usize = 15;

/// Which end of the axis through `cavity` the apex is at, from the counts along
/// it (`Some(true)`: towards −`axis`): beyond the cavity the line meets the apical
/// wall on one side, the valve plane and atrium (blood) on the other. Read on
/// five parallel lines 4 mm apart, so one noisy line does not decide. `None` when
/// the two sides differ by less than 10 % (an apical defect, a cut apex).
fn apex_side(work: &Volume<f32>, cavity: &Point3<f64>, axis: &Unit<Vector3<f64>>) -> Option<bool> {
    let (u, v) = perpendiculars(axis);
    let to_index = work.geometry.world_to_index();
    let offsets = [Vector3::zeros(), u * 4.0, -u * 4.0, v * 4.0, -v * 4.0];
    let side_max = |sign: f64| {
        (1..=PROFILE_STEPS)
            .map(|n| {
                let along = axis.as_ref() * (sign * PROFILE_STEP_MM * n as f64);
                let values: Vec<f32> = offsets
                    .iter()
                    .filter_map(|o| {
                        let q = to_index.transform_point(&(cavity + along + o));
                        work.sample(&q, Interpolation::Trilinear)
                    })
                    .collect();
                values.iter().sum::<f32>() / values.len().max(1) as f32
            })
            .fold(0.0f32, f32::max)
    };
    let (low, high) = (side_max(-1.0), side_max(1.0));
    if (low - high).abs() < 0.1 * low.max(high) {
        None
    } else {
        Some(low > high)
    }
}

/// Levels (fractions of a candidate's own peak) of the second, local pass: the
/// coarse levels may straddle the narrow band in which a blurred LV is hollow.
pub const LOCAL_LEVELS: [f32; 11] = [0.4, 0.45, 0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85, 0.9];

/// Coarse candidates refined by the local pass.
const LOCAL_CANDIDATES: usize = 3;

/// Margin (mm) of the local pass's box around a coarse candidate.
const LOCAL_MARGIN_MM: f64 = 40.0;

/// Locates the LV myocardium (see the module docs).
///
/// # Errors
/// [`NotLocated`] with the reason when no region is LV-like at any level.
pub fn locate_lv(spect: &Volume<f32>) -> Result<LocatedLv, NotLocated> {
    // the work grid spans the whole field of view at 4 mm: bound it before
    // allocating (a 64³ study declaring 50 mm voxels would ask for 5·10⁸)
    let g = &spect.geometry;
    if let Some(axis) = (0..3).find(|&a| g.dims[a] as f64 * g.spacing[a] > MAX_FIELD_OF_VIEW_MM) {
        return Err(NotLocated {
            reason: format!(
                "the field of view is {:.0} mm along grid axis {axis}, more than the {MAX_FIELD_OF_VIEW_MM:.0} mm a SPECT study covers (check the voxel spacing)",
                g.dims[axis] as f64 * g.spacing[axis]
            ),
        });
    }
    let work = work_volume(spect);
    let peak = work.data.iter().copied().fold(0.0f32, f32::max);
    if peak.is_nan() || peak <= 0.0 {
        return Err(NotLocated {
            reason: "the study has no counts".into(),
        });
    }
    let mut all: Vec<(ShellMeasures, Vec<usize>)> = Vec::new();
    let mut solids: Vec<(f32, Vec<usize>)> = Vec::new();
    for &level in &LEVELS {
        let (measured, solid) = candidates(&work, level * peak, peak);
        all.extend(measured);
        solids.extend(solid.into_iter().filter_map(|r| {
            let own = r.iter().map(|&v| work.data[v]).fold(0.0f32, f32::max);
            (own as f64 >= MIN_PEAK_FRACTION * peak as f64).then_some((own, r))
        }));
    }
    all.sort_by(|a, b| b.0.score().total_cmp(&a.0.score()));
    solids.sort_by(|a, b| b.0.total_cmp(&a.0));
    // the local pass around the best few distinct coarse candidates
    let g = &work.geometry;
    let [nx, ny, _] = g.dims;
    let centroid = |region: &[usize]| {
        let sum = region.iter().fold(Vector3::zeros(), |s, &v| {
            s + Vector3::new(
                (v % nx) as f64,
                ((v / nx) % ny) as f64,
                (v / (nx * ny)) as f64,
            )
        });
        sum / region.len() as f64 * WORK_SPACING_MM
    };
    let mut seeds: Vec<(Vector3<f64>, &[usize])> = Vec::new();
    for (_, region) in all.iter() {
        let c = centroid(region);
        if seeds.iter().all(|(d, _)| (d - c).norm() > 25.0) {
            seeds.push((c, region));
        }
        if seeds.len() == LOCAL_CANDIDATES {
            break;
        }
    }
    let mut taken = 0;
    for (_, region) in solids.iter() {
        let c = centroid(region);
        if seeds.iter().all(|(d, _)| (d - c).norm() > 25.0) {
            seeds.push((c, region));
            taken += 1;
        }
        if taken == SOLID_SEEDS {
            break;
        }
    }
    let margin = (LOCAL_MARGIN_MM / WORK_SPACING_MM).ceil() as usize;
    let mut local = Vec::new();
    for &(_, region) in &seeds {
        let mut lo = [usize::MAX; 3];
        let mut hi = [0usize; 3];
        for &v in region {
            let c = [v % nx, (v / nx) % ny, v / (nx * ny)];
            for a in 0..3 {
                lo[a] = lo[a].min(c[a].saturating_sub(margin));
                hi[a] = hi[a].max((c[a] + margin).min(g.dims[a] - 1));
            }
        }
        let own = region.iter().map(|&v| work.data[v]).fold(0.0f32, f32::max);
        let (sub, to_work) = crop(&work, lo, hi);
        for &fraction in &LOCAL_LEVELS {
            for (m, r) in candidates(&sub, fraction * own, peak).0 {
                local.push((m, r.into_iter().map(&to_work).collect::<Vec<usize>>()));
            }
        }
    }
    all.extend(local);
    let measured = all.len();
    let mut plausible: Vec<(ShellMeasures, Vec<usize>)> = all
        .into_iter()
        .filter(|(m, _)| m.peak_fraction >= MIN_PEAK_FRACTION)
        .collect();
    plausible.sort_by(|a, b| b.0.score().total_cmp(&a.0.score()));
    let Some(top) = plausible.first() else {
        return Err(NotLocated {
            reason: format!(
                "no region with at least {:.0} % of the study's peak uptake encloses a cavity at any of {} uptake levels (8–88 % of the maximum): only solid or speckle uptake",
                100.0 * MIN_PEAK_FRACTION,
                LEVELS.len()
            ),
        });
    };
    if top.0.score() < MIN_SCORE {
        return Err(NotLocated {
            reason: format!(
                "the most LV-like of {measured} hollow regions is not LV-shaped: {}",
                top.0.complaints().join(", ")
            ),
        });
    }
    // the same LV shows at many levels: the place where the accepted candidates
    // weigh most (Σ e^score) wins, not one level's chance best
    let accepted: Vec<&(ShellMeasures, Vec<usize>)> = plausible
        .iter()
        .filter(|(m, _)| m.score() >= MIN_SCORE)
        .collect();
    let mut clusters: Vec<(Point3<f64>, f64, Vec<usize>)> = Vec::new();
    for (n, (m, _)) in accepted.iter().enumerate() {
        let weight = m.score().exp();
        match clusters
            .iter_mut()
            .find(|(c, _, _)| (c - m.cavity_centre).norm() < CLUSTER_MM)
        {
            Some(cluster) => {
                cluster.1 += weight;
                cluster.2.push(n);
            }
            None => clusters.push((m.cavity_centre, weight, vec![n])),
        }
    }
    let (_, _, members) = clusters
        .into_iter()
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .expect("the top candidate is accepted");
    let (measures, region) = accepted[members[0]].clone();
    // the members' axes that agree with the best (within 20°), weighted by
    // e^score and turned to point the same way
    let reference = measures.axis.direction;
    let summed = members.iter().fold(Vector3::zeros(), |s, &n| {
        let m = &accepted[n].0;
        let d = m.axis.direction.into_inner();
        let cos = d.dot(&reference);
        if cos.abs() < AGREEING_AXES_COS {
            return s;
        }
        s + d * cos.signum() * m.score().exp()
    });
    let mut measures = measures;
    measures.axis.direction = Unit::new_normalize(summed);
    if let Some(low) = apex_side(&work, &measures.cavity_centre, &measures.axis.direction) {
        measures.apex_at_low_t = low;
    }
    let mut values: Vec<f64> = region.iter().map(|&v| work.data[v] as f64).collect();
    let own_peak = quantile(&values, 0.99);
    values.clear();
    let wall: Vec<usize> = region
        .iter()
        .copied()
        .filter(|&v| work.data[v] as f64 >= 0.5 * own_peak)
        .collect();
    let wall = if wall.len() >= 20 {
        wall
    } else {
        region.clone()
    };
    Ok(LocatedLv {
        work,
        wall,
        region,
        measures,
    })
}
