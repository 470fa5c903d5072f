//! Voxel-level fusion and the job's output files.
//!
//! Registration gives `T: SPECT → CTA`. This module turns it into what people
//! and other tools consume: SPECT resampled on the CTA grid ([`warp`]), the
//! dense CTA→SPECT field ([`field`]) and its `displacement.nii.gz`
//! ([`displacement_nifti`]), the ITK `transform.tfm` ([`itk_tfm`]), the
//! `transform.json` record ([`transform_record`]), pictures ([`preview`],
//! [`polar_map`]) and the self-contained `report.html` ([`report`]).
//! [`fuse`] runs field construction and resampling in one call.
//! Every export states its direction in its name.

pub mod canvas;
pub mod dicom;
pub mod displacement_nifti;
pub mod field;
pub mod fuse;
pub mod itk_tfm;
pub mod polar_map;
pub mod preview;
pub mod report;
pub mod transform_record;
pub mod warp;

pub use field::{DisplacementGrid, InverseConsistency, MAX_FIELD_SPACING_MM};
pub use fuse::{fuse, Fused, FusionOptions, FusionTimings};
pub use warp::{spect_on_cta, ResamplePath};

use crate::imaging::GeometryError;

/// Why a fusion output could not be produced. Each variant says what to change.
#[derive(Debug, thiserror::Error)]
pub enum FusionError {
    /// A parameter is outside its documented range; pass a valid one.
    #[error("invalid parameter {name}: {reason}")]
    InvalidParameter {
        /// Parameter name as in the job options.
        name: &'static str,
        /// What is allowed.
        reason: String,
    },
    /// The registration cannot be inverted at some CTA positions (a singular
    /// matrix or a folding displacement); choose a more regularised method or
    /// stronger smoothing parameters.
    #[error("the transform cannot be inverted at {failed_nodes} field nodes (worst residual {worst_residual_mm:.3} mm)")]
    NotInvertible {
        /// Field nodes where the inverse failed (0 when a matrix is singular).
        failed_nodes: usize,
        /// Largest remaining fixed-point residual (mm); infinite for a singular matrix.
        worst_residual_mm: f64,
    },
    /// A derived grid is invalid (the CTA geometry itself is unusable).
    #[error("invalid grid: {0}")]
    Geometry(#[from] GeometryError),
    /// The input lacks what the output needs (e.g. LV landmarks off the volume).
    #[error("unusable input: {0}")]
    Input(String),
    /// Writing a file failed; check the output directory and free space.
    #[error("writing the output failed: {0}")]
    Io(#[from] std::io::Error),
    /// The caller raised the cancel flag.
    #[error("fusion cancelled")]
    Cancelled,
}
