//! Segmentation quality against ground truth: Dice per label and surface distance.

use crate::imaging::Volume;
use crate::segmentation::surface::surface_points;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::Point3;
use serde::{Deserialize, Serialize};

/// Dice overlap `2|A∩B| / (|A|+|B|)` of `label` in two label volumes on the same grid;
/// `None` when the label is absent from both.
pub fn dice(predicted: &[u8], truth: &[u8], label: u8) -> Option<f64> {
    let (mut both, mut a, mut b) = (0usize, 0usize, 0usize);
    for (&p, &t) in predicted.iter().zip(truth) {
        let (p, t) = (p == label, t == label);
        both += usize::from(p && t);
        a += usize::from(p);
        b += usize::from(t);
    }
    crate::metrics::dice(both, a, b)
}

/// Mean and 95th-percentile distance (mm) from each point of `from` to its nearest
/// point of `to`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SurfaceDistance {
    /// Mean distance, mm.
    pub mean_mm: f64,
    /// 95th percentile, mm.
    pub p95_mm: f64,
}

/// Distances from `from` to the nearest point of `to`; `None` when either is empty.
pub fn surface_distance(from: &[Point3<f64>], to: &[Point3<f64>]) -> Option<SurfaceDistance> {
    if from.is_empty() || to.is_empty() {
        return None;
    }
    let entries: Vec<[f64; 3]> = to.iter().map(|p| [p.x, p.y, p.z]).collect();
    let tree = ImmutableKdTree::new_from_slice(&entries).ok()?;
    let queries: Vec<[f64; 3]> = from.iter().map(|p| [p.x, p.y, p.z]).collect();
    let mut d: Vec<f64> = tree
        .query_batch(&queries)
        .nearest_one::<SquaredEuclidean<f64>>()
        .execute()
        .iter()
        .map(|r| r.distance.sqrt())
        .collect();
    let mean_mm = d.iter().sum::<f64>() / d.len() as f64;
    d.sort_by(f64::total_cmp);
    // the crate's one p95 rule (nearest rank), as the job's surface residual
    let p95_mm = crate::metrics::nearest_rank(&d, 0.95)?;
    Some(SurfaceDistance { mean_mm, p95_mm })
}

/// Surface distance (mm) from the predicted region's surface to the truth region's
/// surface, both extracted the same way (σ = 1 voxel sub-voxel iso-surface).
pub fn label_surface_distance(
    predicted: &Volume<u8>,
    truth: &Volume<u8>,
    label: u8,
) -> Option<SurfaceDistance> {
    let p = surface_points(predicted, label, 1.0);
    let t = surface_points(truth, label, 1.0);
    surface_distance(&p, &t)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dice_counts_overlap_by_hand() {
        let p = [1, 1, 0, 2, 0];
        let t = [1, 0, 0, 2, 1];
        assert_eq!(dice(&p, &t, 1), Some(0.5));
        assert_eq!(dice(&p, &t, 2), Some(1.0));
        assert_eq!(dice(&p, &t, 3), None);
    }

    #[test]
    fn surface_distance_matches_a_linear_scan() {
        let from: Vec<Point3<f64>> = (0..50)
            .map(|i| Point3::new(i as f64 * 0.37, (i * i % 7) as f64, 1.0))
            .collect();
        let to: Vec<Point3<f64>> = (0..40)
            .map(|i| Point3::new((i % 9) as f64, i as f64 * 0.2, (i % 3) as f64))
            .collect();
        let brute: Vec<f64> = from
            .iter()
            .map(|p| {
                to.iter()
                    .map(|q| (p - q).norm())
                    .fold(f64::INFINITY, f64::min)
            })
            .collect();
        let mean = brute.iter().sum::<f64>() / brute.len() as f64;
        let got = surface_distance(&from, &to).unwrap();
        assert!((got.mean_mm - mean).abs() < 1e-9);
        assert!(surface_distance(&[], &to).is_none());
    }
}
