//! Point sets in LPS mm (`&[Point3<f64>]`): validation, statistics (centroid,
//! covariance, PCA), k-d tree queries, downsampling and file I/O.
//!
//! Shared by registration, landmarks and the pipeline so that every stage
//! validates, queries and reads points the same way.

pub mod downsample;
pub mod io;
pub mod kdtree;
pub mod stats;
pub mod synthetic;

pub use downsample::{
    random_subset, random_subset_indices, voxel_clusters, voxel_grid, VoxelClusters,
};
pub use io::{read_points, write_points, PointIoError};
pub use kdtree::{KdTree, Neighbour};
pub use stats::{centroid, covariance, Pca};

use nalgebra::Point3;

/// Why a point set cannot be used. Each says what the caller can do.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PointCloudError {
    /// The cloud is too small for the operation; supply more points.
    #[error("the {cloud} cloud has {got} points; at least {needed} are needed")]
    TooFewPoints {
        /// Which cloud (`source`, `target`, …), for the message.
        cloud: &'static str,
        /// Points supplied.
        got: usize,
        /// Minimum needed.
        needed: usize,
    },
    /// A coordinate is NaN or infinite; clean the input.
    #[error("the {cloud} cloud has a non-finite coordinate at index {index}")]
    NonFinite {
        /// Which cloud, for the message.
        cloud: &'static str,
        /// First offending point.
        index: usize,
    },
}

/// Checks that `points` has at least `needed` points, all finite.
///
/// `cloud` names the cloud in the error (`source`, `target`, …).
///
/// # Errors
/// [`PointCloudError::TooFewPoints`] or [`PointCloudError::NonFinite`].
pub fn validate(
    points: &[Point3<f64>],
    cloud: &'static str,
    needed: usize,
) -> Result<(), PointCloudError> {
    if points.len() < needed {
        return Err(PointCloudError::TooFewPoints {
            cloud,
            got: points.len(),
            needed,
        });
    }
    if let Some(index) = points
        .iter()
        .position(|p| !(p.x.is_finite() && p.y.is_finite() && p.z.is_finite()))
    {
        return Err(PointCloudError::NonFinite { cloud, index });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validate_reports_size_and_first_non_finite_point() {
        let pts = vec![Point3::new(0.0, 0.0, 0.0), Point3::new(1.0, f64::NAN, 0.0)];
        assert_eq!(
            validate(&pts, "source", 3),
            Err(PointCloudError::TooFewPoints {
                cloud: "source",
                got: 2,
                needed: 3
            })
        );
        assert_eq!(
            validate(&pts, "target", 1),
            Err(PointCloudError::NonFinite {
                cloud: "target",
                index: 1
            })
        );
        assert_eq!(validate(&pts[..1], "target", 1), Ok(()));
    }
}
