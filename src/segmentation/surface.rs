//! Surface point clouds (LPS mm) from label masks, and uniform spatial downsampling.
//!
//! Points are placed with sub-voxel precision the way marching cubes places its
//! vertices: the mask's indicator is smoothed with a small Gaussian (σ in voxels),
//! and on every grid edge where the smoothed value crosses ½ a point is put at the
//! linearly interpolated crossing. Without smoothing the crossings are the voxel
//! face centres (a staircase); with σ ≈ 1 voxel they lie within a small fraction of
//! a voxel of a smooth underlying surface.

use crate::imaging::Volume;
use nalgebra::Point3;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// How surface point clouds are extracted.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SurfaceOptions {
    /// Points kept after uniform downsampling (at most this many; 0 keeps all).
    pub target_points: usize,
    /// Gaussian smoothing of the mask before the iso-surface, in voxels (0 = none).
    pub smoothing_voxels: f64,
}

impl Default for SurfaceOptions {
    fn default() -> Self {
        SurfaceOptions {
            target_points: 4000,
            smoothing_voxels: 1.0,
        }
    }
}

/// 1D Gaussian kernel of standard deviation `sigma` (samples), truncated at 3σ, unit sum.
fn gaussian_kernel(sigma: f64) -> Vec<f32> {
    let half = (3.0 * sigma).ceil() as i64;
    let mut k: Vec<f64> = (-half..=half)
        .map(|x| (-(x * x) as f64 / (2.0 * sigma * sigma)).exp())
        .collect();
    let s: f64 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= s);
    k.into_iter().map(|v| v as f32).collect()
}

/// Separable convolution along `axis` of a `dims` field (i fastest), zero outside.
fn convolve_axis(field: &[f32], dims: [usize; 3], axis: usize, kernel: &[f32]) -> Vec<f32> {
    let half = (kernel.len() / 2) as i64;
    let stride = [1, dims[0], dims[0] * dims[1]][axis];
    let n = dims[axis] as i64;
    let mut out = vec![0.0f32; field.len()];
    for (v, o) in out.iter_mut().enumerate() {
        let pos = ((v / stride) % dims[axis]) as i64;
        let mut acc = 0.0;
        for (t, &w) in kernel.iter().enumerate() {
            let q = pos + t as i64 - half;
            if q >= 0 && q < n {
                acc += w * field[(v as i64 + (q - pos) * stride as i64) as usize];
            }
        }
        *o = acc;
    }
    out
}

/// Surface points of the region `labels == label`, in LPS mm. Empty when the label
/// is absent.
pub fn surface_points(labels: &Volume<u8>, label: u8, smoothing_voxels: f64) -> Vec<Point3<f64>> {
    let dims = labels.geometry.dims;
    // bounding box of the label, padded so the smoothed field reaches zero inside it
    let mut lo = [usize::MAX; 3];
    let mut hi = [0usize; 3];
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                if *labels.at(i, j, k) == label {
                    for (a, &x) in [i, j, k].iter().enumerate() {
                        lo[a] = lo[a].min(x);
                        hi[a] = hi[a].max(x);
                    }
                }
            }
        }
    }
    if lo[0] == usize::MAX {
        return Vec::new();
    }
    let pad = if smoothing_voxels > 0.0 {
        (3.0 * smoothing_voxels).ceil() as i64 + 1
    } else {
        1
    };
    // box origin may be negative: voxels beyond the grid count as outside
    let origin: [i64; 3] = std::array::from_fn(|a| lo[a] as i64 - pad);
    let bdims: [usize; 3] = std::array::from_fn(|a| (hi[a] - lo[a]) + 1 + 2 * pad as usize);
    let mut field = vec![0.0f32; bdims[0] * bdims[1] * bdims[2]];
    for k in 0..bdims[2] {
        for j in 0..bdims[1] {
            for i in 0..bdims[0] {
                let g = [
                    origin[0] + i as i64,
                    origin[1] + j as i64,
                    origin[2] + k as i64,
                ];
                if (0..3).all(|a| g[a] >= 0 && (g[a] as usize) < dims[a])
                    && *labels.at(g[0] as usize, g[1] as usize, g[2] as usize) == label
                {
                    field[i + bdims[0] * (j + bdims[1] * k)] = 1.0;
                }
            }
        }
    }
    if smoothing_voxels > 0.0 {
        let kernel = gaussian_kernel(smoothing_voxels);
        for axis in 0..3 {
            field = convolve_axis(&field, bdims, axis, &kernel);
        }
    }
    let to_world = labels.geometry.index_to_world();
    let mut points = Vec::new();
    let at = |i: usize, j: usize, k: usize| field[i + bdims[0] * (j + bdims[1] * k)] - 0.5;
    for k in 0..bdims[2] {
        for j in 0..bdims[1] {
            for i in 0..bdims[0] {
                let f0 = at(i, j, k);
                for axis in 0..3 {
                    let mut n = [i, j, k];
                    n[axis] += 1;
                    if n[axis] >= bdims[axis] {
                        continue;
                    }
                    let f1 = at(n[0], n[1], n[2]);
                    if (f0 >= 0.0) == (f1 >= 0.0) {
                        continue;
                    }
                    let t = (f0 / (f0 - f1)) as f64;
                    let mut idx = [
                        (origin[0] + i as i64) as f64,
                        (origin[1] + j as i64) as f64,
                        (origin[2] + k as i64) as f64,
                    ];
                    idx[axis] += t;
                    points.push(to_world.transform_point(&Point3::from(idx)));
                }
            }
        }
    }
    points
}

/// Keeps at most `target` points spread uniformly in space: the cloud is binned on
/// a cubic grid whose cell size is the smallest (found by bisection) giving at most
/// `target` occupied cells, and each cell keeps its point nearest the cell's mean.
/// Deterministic; returns the input when it already has `target` points or fewer
/// (or `target` is 0).
pub fn downsample_uniform(points: &[Point3<f64>], target: usize) -> Vec<Point3<f64>> {
    if target == 0 || points.len() <= target {
        return points.to_vec();
    }
    let mut lo = points[0];
    let mut hi = points[0];
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let diagonal = (hi - lo).norm().max(1e-9);
    let cells = |size: f64| -> HashMap<[i64; 3], Vec<usize>> {
        let mut map: HashMap<[i64; 3], Vec<usize>> = HashMap::new();
        for (n, p) in points.iter().enumerate() {
            let key = std::array::from_fn(|a| ((p[a] - lo[a]) / size).floor() as i64);
            map.entry(key).or_default().push(n);
        }
        map
    };
    let count = |size: f64| -> usize {
        let mut set = std::collections::HashSet::new();
        for p in points {
            let key: [i64; 3] = std::array::from_fn(|a| ((p[a] - lo[a]) / size).floor() as i64);
            set.insert(key);
        }
        set.len()
    };
    // count(size) falls as size grows; keep `hi_size` feasible (≤ target)
    let (mut lo_size, mut hi_size) = (diagonal * 1e-6, diagonal);
    for _ in 0..40 {
        let mid = (lo_size * hi_size).sqrt();
        if count(mid) <= target {
            hi_size = mid;
        } else {
            lo_size = mid;
        }
        if hi_size / lo_size < 1.001 {
            break;
        }
    }
    let map = cells(hi_size);
    let mut keys: Vec<&[i64; 3]> = map.keys().collect();
    keys.sort();
    keys.into_iter()
        .map(|key| {
            let members = &map[key];
            let mean = members
                .iter()
                .fold(nalgebra::Vector3::zeros(), |s, &n| s + points[n].coords)
                / members.len() as f64;
            let best = members
                .iter()
                .copied()
                .min_by(|&a, &b| {
                    (points[a].coords - mean)
                        .norm_squared()
                        .total_cmp(&(points[b].coords - mean).norm_squared())
                })
                .expect("cells are never empty");
            points[best]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::imaging::Geometry;
    use nalgebra::{Rotation3, Vector3};

    /// An ellipsoid mask on an oblique, anisotropic grid; returns it and a function
    /// giving the (approximate, first-order) distance of a point to the true surface.
    fn ellipsoid() -> (Volume<u8>, impl Fn(&Point3<f64>) -> f64) {
        let r = Rotation3::from_euler_angles(0.4, -0.3, 0.9);
        let g = Geometry::new(
            [48, 44, 40],
            [1.0, 1.1, 1.3],
            [-20.0, 10.0, 5.0],
            *r.matrix(),
        )
        .unwrap();
        let centre = g.centre();
        let axes = Vector3::new(16.0, 13.0, 10.0);
        let implicit = move |p: &Point3<f64>| {
            let d = p - centre;
            let q = Vector3::new(d.x / axes.x, d.y / axes.y, d.z / axes.z);
            // f = |q| - 1; distance ≈ f / |∇f|
            let norm = q.norm();
            let grad = Vector3::new(q.x / axes.x, q.y / axes.y, q.z / axes.z) / norm;
            (norm - 1.0) / grad.norm()
        };
        let mut v = Volume::filled(g.clone(), 0u8);
        for k in 0..g.dims[2] {
            for j in 0..g.dims[1] {
                for i in 0..g.dims[0] {
                    let p = g.index_to_point(&Point3::new(i as f64, j as f64, k as f64));
                    if implicit(&p) < 0.0 {
                        let o = g.offset(i, j, k);
                        v.data[o] = 1;
                    }
                }
            }
        }
        (v, implicit)
    }

    #[test]
    fn smoothed_surface_of_an_ellipsoid_lies_within_a_fraction_of_a_voxel() {
        let (mask, distance) = ellipsoid();
        let pts = surface_points(&mask, 1, 1.0);
        assert!(pts.len() > 1000);
        let mean = pts.iter().map(|p| distance(p).abs()).sum::<f64>() / pts.len() as f64;
        // voxels are 1.0–1.3 mm; the criterion is half the smallest voxel
        assert!(mean < 0.5, "mean distance {mean} mm");
        assert!(
            mean < 0.25,
            "sub-voxel placement should do far better: {mean} mm"
        );
    }

    #[test]
    fn unsmoothed_surface_points_are_voxel_face_centres() {
        let (mask, distance) = ellipsoid();
        let pts = surface_points(&mask, 1, 0.0);
        let mean = pts.iter().map(|p| distance(p).abs()).sum::<f64>() / pts.len() as f64;
        assert!(mean < 0.5, "mean distance {mean} mm");
        assert!(surface_points(&mask, 7, 1.0).is_empty());
    }

    #[test]
    fn downsampling_keeps_at_most_the_target_and_spreads_points() {
        let (mask, _) = ellipsoid();
        let pts = surface_points(&mask, 1, 1.0);
        let kept = downsample_uniform(&pts, 500);
        assert!(kept.len() <= 500 && kept.len() > 350, "{}", kept.len());
        // every kept point is an input point
        assert!(kept.iter().all(|k| pts.contains(k)));
        // uniform: every input point has a kept point nearby (a few cell sizes)
        let worst = pts
            .iter()
            .map(|p| {
                kept.iter()
                    .map(|k| (k - p).norm())
                    .fold(f64::INFINITY, f64::min)
            })
            .fold(0.0, f64::max);
        assert!(worst < 5.0, "largest gap {worst} mm");
        assert_eq!(downsample_uniform(&pts[..10], 500).len(), 10);
        assert_eq!(downsample_uniform(&pts, 500), kept, "deterministic");
    }
}
