//! Reducing a point set: voxel-grid centroids and seeded random subsets.

use nalgebra::{Matrix3, Point3, Vector3};
use rand::seq::index;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::HashMap;

/// One point per occupied cubic voxel of edge `voxel_size` (mm): the centroid
/// of the points that fall into it, in order of each voxel's first point.
///
/// Voxels are anchored at the origin, so the result does not depend on the
/// input order beyond that ordering. A non-positive or non-finite
/// `voxel_size` returns the points unchanged.
pub fn voxel_grid(points: &[Point3<f64>], voxel_size: f64) -> Vec<Point3<f64>> {
    if !(voxel_size > 0.0 && voxel_size.is_finite()) {
        return points.to_vec();
    }
    voxel_clusters(points, voxel_size).centroids
}

/// The points of each occupied voxel summarised by their centroid, count and
/// scatter (what a Gaussian sum over the members needs to second order).
#[derive(Debug, Clone, PartialEq)]
pub struct VoxelClusters {
    /// Centroid of each occupied voxel's points, in order of its first point.
    pub centroids: Vec<Point3<f64>>,
    /// Number of points in each voxel (as `f64`: it is used as a weight).
    pub counts: Vec<f64>,
    /// `Σ (p − c)(p − c)ᵀ` over each voxel's points `p` about its centroid `c`.
    pub scatter: Vec<Matrix3<f64>>,
}

/// [`voxel_grid`] with the member counts and scatters kept. A non-positive or
/// non-finite `voxel_size` makes every point its own cluster.
pub fn voxel_clusters(points: &[Point3<f64>], voxel_size: f64) -> VoxelClusters {
    let valid = voxel_size > 0.0 && voxel_size.is_finite();
    let mut slot_of: HashMap<[i64; 3], usize> = HashMap::new();
    let mut sums: Vec<(Vector3<f64>, usize)> = Vec::new();
    let mut member_slot = Vec::with_capacity(points.len());
    for (i, p) in points.iter().enumerate() {
        let key = if valid {
            [
                (p.x / voxel_size).floor() as i64,
                (p.y / voxel_size).floor() as i64,
                (p.z / voxel_size).floor() as i64,
            ]
        } else {
            [i as i64, 0, 0]
        };
        let slot = *slot_of.entry(key).or_insert_with(|| {
            sums.push((Vector3::zeros(), 0));
            sums.len() - 1
        });
        sums[slot].0 += p.coords;
        sums[slot].1 += 1;
        member_slot.push(slot);
    }
    let centroids: Vec<Point3<f64>> = sums
        .iter()
        .map(|(sum, n)| Point3::from(sum / *n as f64))
        .collect();
    // second pass about the centroid: no cancellation far from the origin
    let mut scatter = vec![Matrix3::zeros(); centroids.len()];
    for (p, &slot) in points.iter().zip(&member_slot) {
        let d = p - centroids[slot];
        scatter[slot] += d * d.transpose();
    }
    VoxelClusters {
        counts: sums.iter().map(|(_, n)| *n as f64).collect(),
        centroids,
        scatter,
    }
}

/// `count` distinct indices into `0..len`, drawn uniformly without
/// replacement with a ChaCha8 generator seeded by `seed`, returned in
/// increasing order. All indices when `count ≥ len`.
pub fn random_subset_indices(len: usize, count: usize, seed: u64) -> Vec<usize> {
    if count >= len {
        return (0..len).collect();
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut picked = index::sample(&mut rng, len, count).into_vec();
    picked.sort_unstable();
    picked
}

/// The points at [`random_subset_indices`]`(points.len(), count, seed)`.
pub fn random_subset(points: &[Point3<f64>], count: usize, seed: u64) -> Vec<Point3<f64>> {
    random_subset_indices(points.len(), count, seed)
        .into_iter()
        .map(|i| points[i])
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn voxel_grid_averages_points_sharing_a_voxel() {
        let pts = [
            Point3::new(0.1, 0.1, 0.1),
            Point3::new(0.9, 0.3, 0.5),
            Point3::new(1.5, 0.2, 0.2),
            Point3::new(-0.5, 0.0, 0.0),
        ];
        let out = voxel_grid(&pts, 1.0);
        assert_eq!(out.len(), 3);
        assert!((out[0] - Point3::new(0.5, 0.2, 0.3)).norm() < 1e-12);
        assert_eq!(out[1], pts[2]);
        assert_eq!(out[2], pts[3]);
        assert_eq!(voxel_grid(&pts, 0.0).len(), 4);
    }

    #[test]
    fn voxel_clusters_keep_counts_and_scatter_about_the_centroid() {
        let pts = [
            Point3::new(0.1, 0.1, 0.1),
            Point3::new(0.9, 0.3, 0.5),
            Point3::new(1.5, 0.2, 0.2),
        ];
        let c = voxel_clusters(&pts, 1.0);
        assert_eq!(c.counts, vec![2.0, 1.0]);
        assert_eq!(c.centroids, voxel_grid(&pts, 1.0));
        // members ±(0.4, 0.1, 0.2) about the centroid: scatter 2·d·dᵀ
        let d = Vector3::new(0.4, 0.1, 0.2);
        let want: Matrix3<f64> = 2.0 * d * d.transpose();
        assert!((c.scatter[0] - want).norm() < 1e-12);
        assert_eq!(c.scatter[1], Matrix3::zeros());
        assert_eq!(voxel_clusters(&pts, f64::NAN).counts, vec![1.0; 3]);
    }

    #[test]
    fn random_subset_is_seeded_distinct_and_sorted() {
        let a = random_subset_indices(1000, 100, 7);
        let b = random_subset_indices(1000, 100, 7);
        let c = random_subset_indices(1000, 100, 8);
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_eq!(a.len(), 100);
        assert!(a.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(random_subset_indices(5, 10, 1), vec![0, 1, 2, 3, 4]);
    }
}
