//! The fusion pipeline: named stages from two stored volumes to artifacts.
//!
//! Pure library code (no HTTP, no SQL, no async): the service calls [`run`]
//! on a compute thread and only translates. Every job is the same chain —
//! `load` → its transform source → `resample` → `write` — and only the
//! transform source differs ([`spec::TransformSource`]):
//!
//! - `scanner` (the studies share a frame of reference, as on a hybrid
//!   SPECT/CT: the world geometry is the registration) and `manual` (a
//!   user-supplied SPECT→CTA matrix): one `transform` stage (`fixed`);
//! - the automatic methods (`icp`, `sicp`, `cpd-rigid`, `cpd-affine`,
//!   `clureg`, `ffd`, `bcpd++`): `segment` → `surfaces` → `landmarks` →
//!   `coarse` → `register` → `compare` ([`automatic`] holds the stages,
//!   `automatic_job` runs them for a job).
//!
//! Both hand a `source::Registered` to the one resampling
//! ([`crate::fusion::fuse`]) and the one artifacts writer (`outputs`),
//! which writes the same `transform.json` ([`crate::fusion::transform_record`])
//! and `report.json` ([`job_report`]) for every method. Stages report
//! progress through [`Progress`] and poll a [`CancelFlag`]; every artifact is
//! written into the caller's output directory, which the caller moves into
//! place atomically. The job's options were checked once, when the
//! [`JobSpec`] was parsed; no stage re-validates them.

pub mod automatic;
mod automatic_job;
mod clock;
mod fixed;
pub mod job_report;
mod outputs;
pub mod qa;
mod source;
pub mod spec;

use crate::cancel::CancelFlag;
use crate::imaging::{self, ImagingError, LoadOptions, Volume};
use crate::segmentation::ModelPool;
use clock::{StageClock, AUTOMATIC_WEIGHTS, FIXED_WEIGHTS};
use spec::TransformSource;
use std::path::{Path, PathBuf};
use std::sync::Arc;

pub use automatic::{COARSE_BCPD_GAMMA, COARSE_BCPD_LAMBDA};
pub use job_report::{JobReport, REPORT_SCHEMA_VERSION};
pub use spec::{
    available_methods, InvalidSpec, JobOptions, JobSpec, LandmarkStageParams, MethodInfo,
    MethodName, METHODS,
};

/// Stage names, in execution order, as reported in progress and metrics.
pub mod stage {
    /// Read the stored CTA and SPECT volumes.
    pub const LOAD: &str = "load";
    /// `scanner`/`manual`: build the SPECT→CTA transform.
    pub const TRANSFORM: &str = "transform";
    /// U-Net segmentation of both studies and the label clean-up.
    pub const SEGMENT: &str = "segment";
    /// Epicardial surface point clouds from the segmentations.
    pub const SURFACES: &str = "surfaces";
    /// Landmarks of both studies.
    pub const LANDMARKS: &str = "landmarks";
    /// Scale normalisation + Umeyama on the landmarks.
    pub const COARSE: &str = "coarse";
    /// Fine registration with the job's method.
    pub const REGISTER: &str = "register";
    /// The `compare_methods` registrations.
    pub const COMPARE: &str = "compare";
    /// Resample the SPECT onto the CTA grid (`fusion::fuse`).
    pub const RESAMPLE: &str = "resample";
    /// Write the artifacts.
    pub const WRITE: &str = "write";
}

/// Artifact names (stable: clients address them by name).
pub mod artifact {
    /// The SPECT resampled on the CTA grid, with the CTA affine.
    pub const SPECT_ON_CTA: &str = "spect_on_cta.nii.gz";
    /// CTA → SPECT displacement field (ITK/ANTs vector NIfTI, spacing ≤ 2 mm).
    pub const DISPLACEMENT: &str = "displacement.nii.gz";
    /// The transform, its direction written in the field names.
    pub const TRANSFORM: &str = "transform.json";
    /// ITK affine text transform, CTA → SPECT (the whole linear part).
    pub const TRANSFORM_TFM: &str = "transform.tfm";
    /// Axial, coronal and sagittal planes, CTA grey + SPECT colour.
    pub const PREVIEW_PNG: &str = "fused_preview.png";
    /// Self-contained HTML report.
    pub const REPORT_HTML: &str = "report.html";
    /// What ran, how long each stage took, overlap and notes (`openapi/report.schema.json`).
    pub const REPORT: &str = "report.json";
    /// Automatic methods: CTA labels (1 LV epicardial region, 2 RV region) on the CTA grid.
    pub const CTA_LABELS: &str = "cta_labels.nii.gz";
    /// Automatic methods: SPECT labels (1 LV myocardium) on the SPECT grid.
    pub const SPECT_LABELS: &str = "spect_labels.nii.gz";
    /// Automatic methods: CTA LV epicardial surface (CTA world).
    pub const CTA_LV_PLY: &str = "cta_lv_epi.ply";
    /// Automatic methods: CTA RV epicardial surface (CTA world).
    pub const CTA_RV_PLY: &str = "cta_rv_epi.ply";
    /// Automatic methods: SPECT LV epicardial surface (SPECT world, before registration).
    pub const SPECT_LV_PLY: &str = "spect_lv_epi.ply";
    /// Automatic methods: SPECT LV epicardial surface moved onto the CTA (CTA world).
    pub const SPECT_LV_REGISTERED_PLY: &str = "spect_lv_epi_registered.ply";
    /// Automatic methods: CTA landmarks then the registered SPECT landmarks (CTA world).
    pub const LANDMARKS_PLY: &str = "landmarks.ply";
    /// Automatic methods: landmarks of both studies with what the algorithm chose.
    pub const LANDMARKS_JSON: &str = "landmarks.json";
    /// Automatic methods: clouds, planes and landmarks as the landmark stage saw them.
    pub const LANDMARKS_PNG: &str = "landmarks_debug.png";
    /// Automatic methods: 17-segment AHA bullseye.
    pub const POLAR_PNG: &str = "polar_map.png";
    /// Automatic methods: 17-segment uptake and territories.
    pub const POLAR_JSON: &str = "polar_map.json";
    /// DICOM Spatial Registration: the linear part, SPECT frame → CTA frame.
    pub const REGISTRATION_DCM: &str = "registration.dcm";
    /// DICOM Deformable Spatial Registration: the whole map (the same as `displacement.nii.gz`).
    pub const DEFORMABLE_REGISTRATION_DCM: &str = "deformable_registration.dcm";
    /// DICOM NM multi-frame: the SPECT on the CTA grid, in the CTA frame of reference.
    pub const SPECT_ON_CTA_DCM: &str = "spect_on_cta.dcm";
    /// DICOM Secondary Capture (RGB) of `fused_preview.png`.
    pub const PREVIEW_DCM: &str = "fused_preview.dcm";
    /// Automatic methods: DICOM Secondary Capture (RGB) of `polar_map.png`.
    pub const POLAR_DCM: &str = "polar_map.dcm";
}

/// Media type of the DICOM artifacts (Part 10 files).
pub const DICOM_MEDIA_TYPE: &str = "application/dicom";

/// The segmentation models the automatic methods use, or why there are none.
#[derive(Debug, Clone)]
pub enum SegmentationModels {
    /// Loaded and verified (sha256) at start-up.
    Loaded(Arc<ModelPool>),
    /// Not loaded; the text says why and what to fix.
    Unavailable(String),
}

impl SegmentationModels {
    /// The model versions, when loaded.
    pub fn versions(&self) -> Vec<crate::segmentation::ModelVersion> {
        match self {
            SegmentationModels::Loaded(pool) => pool.versions().to_vec(),
            SegmentationModels::Unavailable(_) => Vec::new(),
        }
    }
}

/// Reports where a run is. Called from compute threads; must not block for long.
pub trait Progress: Sync {
    /// `stage` is running and the whole run is `fraction` (0–1) done.
    fn update(&self, stage: &str, fraction: f64);
}

/// A [`Progress`] that ignores every report (CLI batch runs, tests).
#[derive(Debug, Clone, Copy, Default)]
pub struct NoProgress;

impl Progress for NoProgress {
    fn update(&self, _stage: &str, _fraction: f64) {}
}

/// One run's inputs.
#[derive(Debug, Clone)]
pub struct PipelineRequest {
    /// The CTA (fixed) volume file, NIfTI.
    pub cta_volume: PathBuf,
    /// The SPECT (moving) volume file, NIfTI.
    pub spect_volume: PathBuf,
    /// Method and parameters, checked ([`JobSpec::parse`]).
    pub options: JobSpec,
    /// Existing, empty directory receiving the artifacts.
    pub output_dir: PathBuf,
    /// Limits for reading the volumes.
    pub load_options: LoadOptions,
    /// The job's id, shown in the report (never a patient identifier).
    pub job_id: String,
}

/// A file the run produced.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ArtifactFile {
    /// Stable name (also the file name in the output directory).
    pub name: String,
    /// IANA media type.
    pub media_type: String,
}

/// A named figure of the run.
#[derive(Debug, Clone, PartialEq)]
pub struct Metric {
    /// Dotted name (`stage.resample.wall_time`, `fusion.overlap_fraction`).
    pub name: String,
    /// Value.
    pub value: f64,
    /// Unit (`s`, `mm`, `1`).
    pub unit: String,
}

impl Metric {
    /// A figure named `name`.
    pub fn new(name: impl Into<String>, value: f64, unit: &str) -> Self {
        Metric {
            name: name.into(),
            value,
            unit: unit.into(),
        }
    }
}

/// What a finished run produced.
#[derive(Debug, Clone, PartialEq)]
pub struct PipelineOutput {
    /// Files written to the output directory, in order.
    pub artifacts: Vec<ArtifactFile>,
    /// Wall time (s) of each stage, in order.
    pub stage_seconds: Vec<(String, f64)>,
    /// Figures to record (stage timings included).
    pub metrics: Vec<Metric>,
    /// QA without ground truth (automatic methods; `None` for `scanner` and `manual`).
    pub review: Option<qa::Review>,
}

/// Why a run stopped. [`PipelineError::is_retryable`] tells whether another
/// attempt can succeed. A bad request never reaches the pipeline: it is
/// refused when the [`JobSpec`] is parsed ([`InvalidSpec`]).
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// A stored volume could not be read.
    #[error("reading the {which} volume failed: {source}")]
    Input {
        /// `cta` or `spect`.
        which: &'static str,
        /// Why.
        source: ImagingError,
    },
    /// The transform cannot be inverted to pull SPECT values onto the CTA grid.
    #[error("the {method} transform is not invertible; supply a non-singular matrix")]
    SingularTransform {
        /// Method name.
        method: String,
    },
    /// Writing an artifact failed (disk full, permissions); retry later.
    #[error("writing artifact {name} failed: {source}")]
    Output {
        /// Artifact name.
        name: String,
        /// Why.
        source: std::io::Error,
    },
    /// The caller raised the cancel flag.
    #[error("cancelled")]
    Cancelled,
    /// The segmentation models are not loaded (ONNX Runtime missing, model
    /// file refused); the text says what to fix on the server.
    #[error("the automatic methods need the segmentation models, which are not available: {0}")]
    ModelsUnavailable(String),
    /// Segmentation found no usable structure, or inference failed.
    #[error("segmenting the {which} study failed: {source}")]
    Segmentation {
        /// `cta` or `spect`.
        which: &'static str,
        /// Why.
        source: crate::segmentation::SegmentationError,
    },
    /// Landmarks could not be found on the segmented surfaces.
    #[error("finding the {which} landmarks failed: {source}")]
    Landmarks {
        /// `cta` or `spect`.
        which: &'static str,
        /// Why.
        source: crate::landmarks::LandmarkError,
    },
    /// The coarse similarity could not be fitted.
    #[error("coarse registration failed: {0}")]
    Coarse(crate::registration::coarse::CoarseError),
    /// The fine registration failed.
    #[error("{method} registration failed: {source}")]
    Registration {
        /// Method name.
        method: &'static str,
        /// Why.
        source: crate::registration::RegistrationError,
    },
    /// Fusion (field, resampling, pictures) failed.
    #[error("fusion failed: {0}")]
    Fusion(crate::fusion::FusionError),
    /// A quality figure could not be computed.
    #[error("computing the metrics failed: {0}")]
    Metrics(crate::metrics::MetricsError),
}

impl PipelineError {
    /// A fusion failure, with its cancellation kept as [`PipelineError::Cancelled`].
    pub(crate) fn from_fusion(e: crate::fusion::FusionError) -> Self {
        match e {
            crate::fusion::FusionError::Cancelled => PipelineError::Cancelled,
            e => PipelineError::Fusion(e),
        }
    }

    /// Whether a later attempt on the same inputs may succeed (server-side I/O).
    pub fn is_retryable(&self) -> bool {
        match self {
            PipelineError::Input { source, .. } => source.status_class() == imaging::ErrorClass::Io,
            PipelineError::Output { .. } => true,
            PipelineError::Fusion(crate::fusion::FusionError::Io(_)) => true,
            _ => false,
        }
    }
}

/// Runs the pipeline without segmentation models (`scanner` and `manual`;
/// an automatic method fails with [`PipelineError::ModelsUnavailable`]).
///
/// # Errors
/// [`PipelineError`]: unreadable input, write failure, or cancellation.
pub fn run(
    request: &PipelineRequest,
    progress: &dyn Progress,
    cancel: &CancelFlag,
) -> Result<PipelineOutput, PipelineError> {
    let none = SegmentationModels::Unavailable("no segmentation models configured".into());
    run_with(request, &none, progress, cancel)
}

/// Runs the pipeline with the segmentation models the automatic methods use.
///
/// # Errors
/// As [`run`]; automatic methods also fail with the stage that failed
/// (segmentation, landmarks, coarse, registration, fusion), or with
/// [`PipelineError::ModelsUnavailable`].
pub fn run_with(
    request: &PipelineRequest,
    models: &SegmentationModels,
    progress: &dyn Progress,
    cancel: &CancelFlag,
) -> Result<PipelineOutput, PipelineError> {
    let spec = &request.options;
    let pool: Option<&ModelPool> = match (&spec.source, models) {
        (TransformSource::Fixed { .. }, _) => None,
        (TransformSource::Automatic(_), SegmentationModels::Loaded(pool)) => Some(pool),
        (TransformSource::Automatic(_), SegmentationModels::Unavailable(why)) => {
            return Err(PipelineError::ModelsUnavailable(why.clone()))
        }
    };
    let weights = match spec.source {
        TransformSource::Fixed { .. } => FIXED_WEIGHTS,
        TransformSource::Automatic(_) => AUTOMATIC_WEIGHTS,
    };
    let mut clock = StageClock::new(progress, cancel, weights);

    clock.begin(stage::LOAD)?;
    let cta = load_volume(&request.cta_volume, &request.load_options, "cta")?;
    clock.advance(0.5);
    if cancel.is_cancelled() {
        return Err(PipelineError::Cancelled);
    }
    let spect = load_volume(&request.spect_volume, &request.load_options, "spect")?;

    let registered = match (&spec.source, pool) {
        (TransformSource::Fixed { main, compare }, _) => {
            clock.begin(stage::TRANSFORM)?;
            fixed::transform(&cta.geometry, main, compare)
        }
        (TransformSource::Automatic(automatic), Some(pool)) => {
            automatic_job::transform(&mut clock, &cta, &spect, automatic, pool, cancel)?
        }
        (TransformSource::Automatic(_), None) => {
            return Err(PipelineError::ModelsUnavailable(
                "no segmentation models configured".into(),
            ))
        }
    };

    clock.begin(stage::RESAMPLE)?;
    let fused = source::fuse(
        &spect,
        &cta.geometry,
        &registered,
        spec.interpolation,
        cancel,
    )?;

    clock.begin(stage::WRITE)?;
    outputs::write(request, clock, &cta, &spect.geometry, registered, fused)
}

/// Reads a stored study volume (`which`: `cta` or `spect`, for the error).
fn load_volume(
    path: &Path,
    options: &LoadOptions,
    which: &'static str,
) -> Result<Volume<f32>, PipelineError> {
    imaging::read_nifti(path, options).map_err(|source| PipelineError::Input { which, source })
}
