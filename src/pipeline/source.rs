//! What a transform source hands on, and the one resampling of every job.

use super::automatic::{CoarseStage, Segmented};
use super::job_report::{Comparison, MethodSummary, Overlap};
use super::spec::MethodName;
use super::{Metric, PipelineError};
use crate::cancel::CancelFlag;
use crate::fusion::{fuse as fuse_volumes, Fused, FusionError, FusionOptions};
use crate::imaging::{Geometry, Interpolation, Volume};
use crate::landmarks::cta::CtaLandmarks;
use crate::registration::{Diagnostics, Similarity, Transform};

/// A transform source's result: the SPECT → CTA map, how it was found, and
/// what the writer needs to describe it.
pub(super) struct Registered {
    /// The main method.
    pub method: MethodName,
    /// The coarse similarity applied first: automatic methods (the identity
    /// when the coarse stage is off); `None` for `scanner` and `manual`.
    pub initial: Option<Similarity>,
    /// The method's own transform, applied after `initial` (the fine
    /// registration, the given matrix, or the identity).
    pub own: Transform,
    /// The whole map: `own ∘ initial`.
    pub spect_to_cta: Transform,
    /// The method's parameters, defaults filled in (`{}` when it takes none).
    pub parameters: serde_json::Value,
    /// The registration's own report (`None` when nothing was registered).
    pub diagnostics: Option<Diagnostics>,
    /// The main registration's summary (`None` for `scanner` and `manual`).
    pub registration: Option<MethodSummary>,
    /// The compared methods.
    pub comparisons: Vec<Comparison>,
    /// Remarks so far (fallbacks, iteration caps).
    pub notes: Vec<String>,
    /// The source's figures (`coarse.*`, `registration.*`, `compare.*`).
    pub metrics: Vec<Metric>,
    /// What the automatic stages found (`None` for `scanner` and `manual`).
    pub automatic: Option<Box<AutomaticParts>>,
    /// QA without ground truth (`None` for `scanner` and `manual`).
    pub review: Option<super::qa::Review>,
}

/// The automatic stages' findings the writer turns into artifacts.
pub(super) struct AutomaticParts {
    /// Both segmentations and their surfaces.
    pub segmented: Segmented,
    /// Landmarks and coarse similarity (`None` when the coarse stage is off).
    pub stage: Option<CoarseStage>,
    /// The CTA landmarks, for the polar map's LV frame (found even without
    /// the coarse stage, when they can be).
    pub cta_landmarks: Option<CtaLandmarks>,
    /// CTA LV points dropped as the flat base cap before the fine stage.
    pub cap_points_removed: usize,
}

/// The fused volume with its overlap, and the notes fusion adds.
pub(super) struct FusedResult {
    /// Field, fused volume (0 outside the SPECT field of view), timings.
    pub fused: Fused,
    /// Counted before the voxels outside the field of view were zeroed.
    pub overlap: Overlap,
    /// Remarks on folds and missing overlap.
    pub notes: Vec<String>,
}

/// The `resample` stage of every job: the CTA → SPECT field of the whole map
/// and SPECT resampled onto the CTA grid ([`crate::fusion::fuse`]).
///
/// # Errors
/// [`PipelineError::SingularTransform`] for a given matrix that cannot be
/// inverted, [`PipelineError::Fusion`] for a registered map that folds,
/// [`PipelineError::Cancelled`].
pub(super) fn fuse(
    spect: &Volume<f32>,
    cta: &Geometry,
    registered: &Registered,
    interpolation: Interpolation,
    cancel: &CancelFlag,
) -> Result<FusedResult, PipelineError> {
    let options = FusionOptions {
        interpolation,
        fill: f32::NAN, // marks voxels outside the SPECT field of view; zeroed below
        ..FusionOptions::default()
    };
    let method = registered.method;
    let mut fused = fuse_volumes(spect, cta, &registered.spect_to_cta, &options, cancel).map_err(
        |e| match e {
            FusionError::NotInvertible { .. } if !method.is_automatic() => {
                PipelineError::SingularTransform {
                    method: method.name().into(),
                }
            }
            e => PipelineError::from_fusion(e),
        },
    )?;
    let mut notes = Vec::new();
    let ic = &fused.inverse_consistency;
    if ic.folded_nodes > 0 {
        notes.push(format!(
            "the {method} displacement folds at {} of the inverse lattice nodes (worst residual {:.2} mm); \
             they were filled from their neighbours: inverse consistency there is {:.2} mm at worst",
            ic.folded_nodes, ic.folded_residual_max_mm, ic.cell_centres_max_mm,
        ));
    }
    let overlap = Overlap::of(&fused.spect_on_cta);
    if overlap.voxels_with_spect == 0 {
        notes.push(if method.is_automatic() {
            "the registered SPECT field of view does not overlap the CTA grid".to_string()
        } else {
            "the SPECT field of view does not overlap the CTA grid in world space: the studies do not share a frame of reference; use method `manual` with a spect_to_cta_matrix"
                .to_string()
        });
    }
    fused
        .spect_on_cta
        .data
        .iter_mut()
        .filter(|v| v.is_nan())
        .for_each(|v| *v = 0.0);
    Ok(FusedResult {
        fused,
        overlap,
        notes,
    })
}
