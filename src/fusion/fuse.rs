//! One call from a registration result to the fused volume and its field.

use super::field::{DisplacementGrid, InverseConsistency, MAX_FIELD_SPACING_MM};
use super::warp::{spect_on_cta, ResamplePath};
use super::FusionError;
use crate::cancel::CancelFlag;
use crate::imaging::resample::Interpolant;
use crate::imaging::{Geometry, Interpolation, Volume};
use crate::registration::Transform;
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// How SPECT is fused onto CTA.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FusionOptions {
    /// SPECT interpolation (default cubic B-spline).
    pub interpolation: Interpolation,
    /// Node spacing of the CTA→SPECT field (mm, at most [`MAX_FIELD_SPACING_MM`]).
    pub field_spacing_mm: f64,
    /// Value of CTA voxels whose source lies outside the SPECT field of view.
    pub fill: f32,
}

impl Default for FusionOptions {
    fn default() -> Self {
        FusionOptions {
            interpolation: Interpolation::CubicBSpline,
            field_spacing_mm: MAX_FIELD_SPACING_MM,
            fill: 0.0,
        }
    }
}

/// Wall times of the fusion steps (s).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct FusionTimings {
    /// Sampling and inverting the transform on the field grid.
    pub field_s: f64,
    /// Prefiltering SPECT (cubic B-spline only).
    pub prefilter_s: f64,
    /// Resampling SPECT onto the CTA grid.
    pub resample_s: f64,
}

/// The fused volume and everything written next to it.
#[derive(Debug, Clone)]
pub struct Fused {
    /// SPECT on the CTA grid (`spect_on_cta.nii.gz`).
    pub spect_on_cta: Volume<f32>,
    /// The CTA→SPECT field (`displacement.nii.gz`).
    pub field: DisplacementGrid,
    /// How well the field inverts the registration.
    pub inverse_consistency: InverseConsistency,
    /// Which resampling path ran.
    pub path: ResamplePath,
    /// Step timings.
    pub timings: FusionTimings,
}

/// Builds the CTA→SPECT field of `spect_to_cta` and resamples SPECT onto `cta`.
///
/// # Errors
/// [`FusionError::NotInvertible`] when the transform folds or is singular,
/// [`FusionError::InvalidParameter`] for a bad field spacing,
/// [`FusionError::Cancelled`].
pub fn fuse(
    spect: &Volume<f32>,
    cta: &Geometry,
    spect_to_cta: &Transform,
    options: &FusionOptions,
    cancel: &CancelFlag,
) -> Result<Fused, FusionError> {
    let t0 = Instant::now();
    let (field, inverse_consistency) =
        DisplacementGrid::from_transform(spect_to_cta, cta, options.field_spacing_mm, cancel)?;
    let t1 = Instant::now();
    let prepared = Interpolant::new(spect, options.interpolation);
    let t2 = Instant::now();
    let (volume, path) = spect_on_cta(&prepared, cta, spect_to_cta, &field, options.fill, cancel)?;
    let t3 = Instant::now();
    Ok(Fused {
        spect_on_cta: volume,
        field,
        inverse_consistency,
        path,
        timings: FusionTimings {
            field_s: (t1 - t0).as_secs_f64(),
            prefilter_s: (t2 - t1).as_secs_f64(),
            resample_s: (t3 - t2).as_secs_f64(),
        },
    })
}
