//! Helpers shared by the registration tests.

use super::{Similarity, Transform};
use nalgebra::Point3;

pub(crate) use crate::pointcloud::synthetic::ellipsoid_shell;

/// Largest distance (mm) between `found` and `truth` over `points`.
pub(crate) fn max_error(found: &Transform, truth: &Similarity, points: &[Point3<f64>]) -> f64 {
    points
        .iter()
        .map(|p| (found.apply(p) - truth.apply(p)).norm())
        .fold(0.0, f64::max)
}

/// The truth-mapped source with noise and uniform outliers.
pub(crate) fn noisy_with_outliers(
    source: &[Point3<f64>],
    truth: &Similarity,
    noise_sd: f64,
    outlier_fraction: f64,
    seed: u64,
) -> Vec<Point3<f64>> {
    crate::pointcloud::synthetic::noisy_with_outliers(
        source,
        |p| truth.apply(p),
        noise_sd,
        outlier_fraction,
        seed,
    )
}

/// Largest distance (mm) between the images of `points` under two transforms.
pub(crate) fn max_gap(a: &Transform, b: &Transform, points: &[Point3<f64>]) -> f64 {
    points
        .iter()
        .map(|p| (a.apply(p) - b.apply(p)).norm())
        .fold(0.0, f64::max)
}
