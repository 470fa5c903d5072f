//! Checks and figures every registration method shares: parameter errors,
//! input-cloud validation and the final RMS nearest-target residual.

use super::{RegistrationError, Transform};
use crate::pointcloud::{self, KdTree};
use nalgebra::Point3;
use rayon::prelude::*;

/// The [`RegistrationError::InvalidParameter`] of parameter `name`.
pub(crate) fn invalid(name: &'static str, reason: &str) -> RegistrationError {
    RegistrationError::InvalidParameter {
        name,
        reason: reason.into(),
    }
}

/// RMS nearest-target distance (mm) of every source point moved by `map`.
pub(crate) fn rms_residual(tree: &KdTree, source: &[Point3<f64>], map: &Transform) -> f64 {
    let sum: f64 = source
        .par_iter()
        .with_min_len(256)
        .map(|p| tree.nearest(&map.apply(p)).distance_squared)
        .sum();
    (sum / source.len() as f64).sqrt()
}

/// Validates both clouds for a method needing `needed` source points.
pub(crate) fn validate_inputs(
    source: &[Point3<f64>],
    target: &[Point3<f64>],
    needed: usize,
) -> Result<(), RegistrationError> {
    pointcloud::validate(source, "source", needed)?;
    pointcloud::validate(target, "target", needed)?;
    Ok(())
}
