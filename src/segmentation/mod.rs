//! Segmentation through ONNX Runtime: CTA LV + RV and SPECT LV U-Nets, and the
//! epicardial surfaces in LPS mm (paper section 2.2.1).
//!
//! - [`runtime`]: the ONNX Runtime library (loaded at run time), sessions, pools.
//! - [`card`]: model cards (sha256-pinned model files, input contract).
//! - [`cta`]: slice-wise CTA inference ([`slices`] maps slices ↔ network pixels,
//!   [`locate`] finds the heart in the field of view first).
//! - [`spect`]: SPECT LV frame ([`lv_frame`], found by [`lv_locate`] in any grid
//!   orientation), long-axis polar images ([`polar`]).
//! - [`morphology`]: largest component, hole filling; [`surface`]: point clouds.
//! - Training export and the models' evaluation against the phantom are
//!   [`crate::evaluation::segmentation`].
//! - `cardiofuse eval segmentation` and `cardiofuse segmentation dataset` are [`crate::cli::segmentation`].

pub mod card;
pub mod cta;
pub mod locate;
pub mod lv_frame;
pub mod lv_locate;
pub mod morphology;
pub mod polar;
pub mod runtime;
pub mod slices;
pub mod spect;
pub mod surface;

pub use card::{CardError, ModelCard, Normalisation};
pub use cta::{
    cta_surfaces, segment_cta, segment_cta_labels, segment_cta_labels_with, CtaLabels,
    CtaSegmentation, CTA_LV_LABEL, CTA_RV_LABEL,
};
pub use locate::{HeartLocation, LocatorParams};
pub use lv_frame::LvFrame;
pub use runtime::{ModelPool, ModelVersion, Models, ModelsConfig, OrtRuntime, RuntimeError};
pub use spect::{segment_spect, SpectSegmentation, SPECT_LV_LABEL};
pub use surface::SurfaceOptions;

use crate::cancel::CancelFlag;

/// Why segmentation did not produce a result. Each variant says what the caller can do.
#[derive(Debug, thiserror::Error)]
pub enum SegmentationError {
    /// ONNX Runtime or a model failed; see the inner error (fix the installation or
    /// the model files — retrying the job will not help).
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    /// The loaded model's card does not match what this stage feeds it (wrong
    /// classes, input layout). Configure the right model.
    #[error("model {model} cannot be used here: {reason}")]
    IncompatibleModel {
        /// The card's name.
        model: String,
        /// What does not match.
        reason: String,
    },
    /// The structure is not in the image (wrong study, empty field of view, or a
    /// failed acquisition). Check the upload.
    #[error("no {structure} found in the image")]
    NotFound {
        /// What is missing.
        structure: String,
    },
    /// No region of the SPECT study looks like an LV myocardium (a hollow, closed-apex
    /// cup of LV size) at any uptake level: the study shows no LV (wrong study, an
    /// empty field of view, a failed acquisition). Check the upload.
    #[error("LV finding: no LV myocardium in the SPECT study: {reason}")]
    LvNotFound {
        /// What the finder saw instead.
        reason: String,
    },
    /// The job was cancelled.
    #[error("segmentation was cancelled")]
    Cancelled,
}

/// Per-call settings of [`segment_cta`] and [`segment_spect`].
#[derive(Debug, Clone, Default)]
pub struct SegmentOptions {
    /// Surface extraction (point count, smoothing).
    pub surface: SurfaceOptions,
    /// Polled between inference batches.
    pub cancel: CancelFlag,
}
