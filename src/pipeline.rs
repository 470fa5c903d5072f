//! The fusion pipeline: named stages from two stored volumes to artifacts.
//!
//! Pure library code (no HTTP, no SQL, no async): the service calls [`run`]
//! on a compute thread and only translates. Stages report progress through
//! [`Progress`] and poll a [`CancelFlag`] between stages and inside the
//! resampling loop. Every artifact is written into the caller's output
//! directory; the caller moves the directory into place atomically.
//!
//! Methods: `scanner` (the two studies share a frame of reference, as on a
//! hybrid SPECT/CT: the world geometry is the registration), `manual` (a
//! user-supplied SPECT→CTA matrix), and the automatic ones (`icp`, `sicp`,
//! `cpd-rigid`, `cpd-affine`, `clureg`, `ffd`, `bcpd++`): segmentation →
//! surfaces → landmarks → coarse similarity → fine registration → fusion
//! ([`automatic`] holds the stages, `automatic_job` the job around them).

pub mod automatic;
mod automatic_job;

use crate::cancel::CancelFlag;
use crate::imaging::{self, Geometry, ImagingError, Interpolation, LoadOptions, Volume};
use crate::registration::Transform;
use crate::segmentation::{ModelPool, SurfaceOptions};
use nalgebra::{Matrix4, Point3};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// Stage names, in execution order, as reported in progress and metrics.
pub mod stage {
    /// Read the stored CTA and SPECT volumes.
    pub const LOAD: &str = "load";
    /// Build the SPECT→CTA transform for the chosen method.
    pub const TRANSFORM: &str = "transform";
    /// Resample the SPECT onto the CTA grid.
    pub const RESAMPLE: &str = "resample";
    /// Write the artifacts.
    pub const WRITE: &str = "write";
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
}

/// Artifact names (stable: clients address them by name).
pub mod artifact {
    /// The SPECT resampled on the CTA grid, with the CTA affine.
    pub const SPECT_ON_CTA: &str = "spect_on_cta.nii.gz";
    /// The transform, its direction written in the field names.
    pub const TRANSFORM: &str = "transform.json";
    /// What ran, how long each stage took, overlap and warnings.
    pub const REPORT: &str = "report.json";
    /// ITK affine text transform, CTA → SPECT (the whole linear part).
    pub const TRANSFORM_TFM: &str = "transform.tfm";
    /// The whole CTA → SPECT map as an ITK/ANTs displacement field (spacing ≤ 2 mm).
    pub const DISPLACEMENT: &str = "displacement.nii.gz";
}

/// A registration method's API name and whether this build can run it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct MethodInfo {
    /// Name accepted in `method` and `compare_methods`.
    pub name: &'static str,
    /// Whether this build implements it.
    pub available: bool,
    /// One line on what it does.
    pub summary: &'static str,
}

/// Every method the API knows.
pub const METHODS: &[MethodInfo] = &[
    MethodInfo {
        name: "scanner",
        available: true,
        summary: "world (LPS) geometry of both studies: a shared frame of reference, as on hybrid SPECT/CT",
    },
    MethodInfo {
        name: "manual",
        available: true,
        summary: "a user-supplied row-major 4x4 SPECT->CTA matrix in LPS mm (spect_to_cta_matrix)",
    },
    MethodInfo { name: "icp", available: true, summary: "segmentation, landmarks, coarse similarity, then iterative closest point" },
    MethodInfo { name: "sicp", available: true, summary: "segmentation, landmarks, coarse similarity, then scaled ICP" },
    MethodInfo { name: "cpd-rigid", available: true, summary: "segmentation, landmarks, coarse similarity, then coherent point drift (rigid + scale)" },
    MethodInfo { name: "cpd-affine", available: true, summary: "segmentation, landmarks, coarse similarity, then coherent point drift (affine)" },
    MethodInfo { name: "clureg", available: true, summary: "segmentation, landmarks, coarse similarity, then fuzzy-cluster non-rigid registration" },
    MethodInfo { name: "ffd", available: true, summary: "segmentation, landmarks, coarse similarity, then multi-level B-spline free-form deformation" },
    MethodInfo { name: "bcpd++", available: true, summary: "segmentation, landmarks, coarse similarity, then accelerated Bayesian coherent point drift (default)" },
];

/// Names of the methods this build runs, comma-separated (for error messages).
pub fn available_methods() -> String {
    METHODS
        .iter()
        .filter(|m| m.available)
        .map(|m| m.name)
        .collect::<Vec<_>>()
        .join(", ")
}

/// What to compute: the method and its parameters (the job body minus the study ids).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct FusionOptions {
    /// Registration method (see `GET /v1/methods`); default `bcpd++`.
    #[serde(default = "default_method")]
    pub method: String,
    /// Row-major 4×4 SPECT-world → CTA-world matrix (LPS mm); required by
    /// `manual`, refused otherwise. Last row must be `0 0 0 1`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub spect_to_cta_matrix: Option<[[f64; 4]; 4]>,
    /// Parameters of the fine method (object; see docs/registration.md), every
    /// one optional with its documented default; `scanner` and `manual` take none.
    #[serde(default)]
    #[schema(value_type = Object)]
    pub params: serde_json::Map<String, serde_json::Value>,
    /// Further methods whose transforms are computed on the same inputs and
    /// compared with the main one in `report.json` and the job metrics
    /// (automatic methods run with their default parameters on the same
    /// surfaces and coarse result).
    #[serde(default)]
    pub compare_methods: Vec<String>,
    /// How SPECT values are read between voxel centres: `cubic_bspline`
    /// (default, prefiltered), `trilinear` or `nearest`.
    #[serde(default)]
    #[schema(value_type = String, example = "cubic_bspline")]
    pub interpolation: Interpolation,
    /// Automatic methods: run landmarks + coarse registration before the fine
    /// method (default true; false starts from the world positions, the
    /// paper's ablation).
    #[serde(default = "default_true")]
    pub coarse_registration: bool,
    /// Automatic methods: surface extraction (`target_points`, default 4000;
    /// `smoothing_voxels`, default 1).
    #[serde(default)]
    #[schema(value_type = Object)]
    pub surface: SurfaceOptions,
    /// Automatic methods: landmark and coarse settings
    /// `{"cta": {...}, "spect": {...}, "coarse": {...}}` (docs/landmarks.md).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Object)]
    pub landmarks: Option<serde_json::Value>,
    /// Automatic methods: a phantom's `truth.json`; the job then also reports
    /// the paper's MPE, AE, MGE and GCE against it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Object)]
    pub truth: Option<Box<crate::phantom::Truth>>,
}

fn default_method() -> String {
    "bcpd++".into()
}

fn default_true() -> bool {
    true
}

impl Default for FusionOptions {
    fn default() -> Self {
        FusionOptions {
            method: default_method(),
            spect_to_cta_matrix: None,
            params: serde_json::Map::new(),
            compare_methods: Vec::new(),
            interpolation: Interpolation::default(),
            coarse_registration: true,
            surface: SurfaceOptions::default(),
            landmarks: None,
            truth: None,
        }
    }
}

/// A method this build runs, with what it needs bound.
#[derive(Debug, Clone, PartialEq)]
enum Method {
    Scanner,
    Manual(Matrix4<f64>),
    Automatic(crate::registration::Method),
}

impl Method {
    fn name(&self) -> &'static str {
        match self {
            Method::Scanner => "scanner",
            Method::Manual(_) => "manual",
            Method::Automatic(m) => m.name(),
        }
    }

    /// SPECT-world → CTA-world for a method that needs no registration.
    fn fixed_transform(&self) -> Option<Transform> {
        match self {
            Method::Scanner => Some(Transform::identity()),
            Method::Manual(m) => Some(Transform::linear(*m)),
            Method::Automatic(_) => None,
        }
    }
}

pub use automatic::{COARSE_BCPD_GAMMA, COARSE_BCPD_LAMBDA};

/// Builds the method `name`; `params` are the fine method's parameters (the
/// main method gets the job's `params`, compared methods their defaults).
fn resolve_method(
    name: &str,
    options: &FusionOptions,
    params: Option<&serde_json::Map<String, serde_json::Value>>,
) -> Result<Method, PipelineError> {
    let invalid = |msg: String| Err(PipelineError::InvalidRequest(msg));
    match METHODS.iter().find(|m| m.name == name) {
        None => {
            return invalid(format!(
                "unknown method `{name}`; available methods: {}",
                available_methods()
            ))
        }
        Some(m) if !m.available => {
            return invalid(format!(
                "method `{name}` is not available in this build yet; available methods: {}",
                available_methods()
            ))
        }
        Some(_) => {}
    }
    match name {
        "scanner" => Ok(Method::Scanner),
        "manual" => {
            let Some(rows) = options.spect_to_cta_matrix else {
                return invalid(
                    "method `manual` needs spect_to_cta_matrix (row-major 4x4, LPS mm)".into(),
                );
            };
            Ok(Method::Manual(validate_matrix(&rows)?))
        }
        automatic => {
            let params = params.cloned().unwrap_or_default();
            let given = |name: &str| params.contains_key(name);
            crate::registration::Method::from_name(
                automatic,
                Some(serde_json::Value::Object(params.clone())),
            )
            .map(|m| {
                if options.coarse_registration {
                    automatic::method_after_coarse(m, &given)
                } else {
                    m
                }
            })
            .map(Method::Automatic)
            .map_err(|e| PipelineError::InvalidRequest(format!("method `{automatic}`: {e}")))
        }
    }
}

/// A compared automatic method with its defaults (and the coarse-stage γ and λ of BCPD++).
fn compared_method(
    name: &str,
    options: &FusionOptions,
) -> Result<crate::registration::Method, PipelineError> {
    match resolve_method(name, options, None)? {
        Method::Automatic(m) => Ok(m),
        other => Err(PipelineError::InvalidRequest(format!(
            "compare_methods: `{}` is not an automatic method",
            other.name()
        ))),
    }
}

fn validate_matrix(rows: &[[f64; 4]; 4]) -> Result<Matrix4<f64>, PipelineError> {
    let m = Matrix4::from_fn(|r, c| rows[r][c]);
    let invalid = |msg: &str| {
        Err(PipelineError::InvalidRequest(format!(
            "spect_to_cta_matrix {msg}"
        )))
    };
    if m.iter().any(|v| !v.is_finite()) {
        return invalid("has a non-finite entry");
    }
    if rows[3] != [0.0, 0.0, 0.0, 1.0] {
        return invalid("must have last row [0, 0, 0, 1] (an affine map)");
    }
    let det = m.fixed_view::<3, 3>(0, 0).determinant();
    if det.abs() < 1e-9 {
        return invalid("is singular (its 3x3 part has determinant ~0)");
    }
    Ok(m)
}

/// Checks a request without reading any volume (the service calls this at
/// submission so a bad body is a 422, not a failed job).
///
/// # Errors
/// [`PipelineError::InvalidRequest`] saying what to change.
pub fn validate(options: &FusionOptions) -> Result<(), PipelineError> {
    let method = resolve_method(&options.method, options, Some(&options.params))?;
    let automatic = matches!(method, Method::Automatic(_));
    let uses_matrix = matches!(method, Method::Manual(_))
        || options.compare_methods.iter().any(|m| m == "manual");
    if options.spect_to_cta_matrix.is_some() && !uses_matrix {
        return Err(PipelineError::InvalidRequest(format!(
            "spect_to_cta_matrix is only used by method `manual`, not `{}`",
            options.method
        )));
    }
    if !automatic {
        if let Some(key) = options.params.keys().next() {
            return Err(PipelineError::InvalidRequest(format!(
                "method `{}` takes no params (got `{key}`)",
                options.method
            )));
        }
        let automatic_only = [
            ("landmarks", options.landmarks.is_some()),
            ("truth", options.truth.is_some()),
            ("coarse_registration", !options.coarse_registration),
            ("surface", options.surface != SurfaceOptions::default()),
        ];
        if let Some((field, _)) = automatic_only.iter().find(|(_, set)| *set) {
            return Err(PipelineError::InvalidRequest(format!(
                "{field} is only used by the automatic methods, not `{}`",
                options.method
            )));
        }
    } else {
        automatic::landmark_params(options.landmarks.as_ref())?;
    }
    for (i, name) in options.compare_methods.iter().enumerate() {
        if *name == options.method {
            return Err(PipelineError::InvalidRequest(format!(
                "compare_methods[{i}] repeats the main method `{name}`"
            )));
        }
        if options.compare_methods[..i].contains(name) {
            return Err(PipelineError::InvalidRequest(format!(
                "compare_methods[{i}] lists `{name}` twice"
            )));
        }
        let other = resolve_method(name, options, None)?;
        if matches!(other, Method::Automatic(_)) != automatic {
            return Err(PipelineError::InvalidRequest(format!(
                "compare_methods[{i}] `{name}` cannot be compared with `{}`: automatic methods are compared with automatic ones, scanner/manual with each other",
                options.method
            )));
        }
    }
    Ok(())
}

/// Whether `options` names an automatic method (which needs the segmentation models).
pub fn needs_models(options: &FusionOptions) -> bool {
    !matches!(options.method.as_str(), "scanner" | "manual")
}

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
    /// Method and parameters.
    pub options: FusionOptions,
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

/// What a finished run produced.
#[derive(Debug, Clone, PartialEq)]
pub struct PipelineOutput {
    /// Files written to the output directory, in order.
    pub artifacts: Vec<ArtifactFile>,
    /// Wall time (s) of each stage, in order.
    pub stage_seconds: Vec<(String, f64)>,
    /// Figures to record (stage timings included).
    pub metrics: Vec<Metric>,
}

/// Why a run stopped. [`PipelineError::is_retryable`] tells whether another
/// attempt can succeed.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// The request is unusable as given; change it (HTTP 422).
    #[error("invalid request: {0}")]
    InvalidRequest(String),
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
    fn from_fusion(e: crate::fusion::FusionError) -> Self {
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

/// Relative cost of each stage of `scanner` and `manual`, for the overall progress fraction.
const STAGE_WEIGHTS: &[(&str, f64)] = &[
    (stage::LOAD, 0.25),
    (stage::TRANSFORM, 0.05),
    (stage::RESAMPLE, 0.5),
    (stage::WRITE, 0.2),
];

/// Records stage times and turns within-stage fractions into overall progress.
struct StageClock<'a> {
    progress: &'a dyn Progress,
    cancel: &'a CancelFlag,
    weights: &'static [(&'static str, f64)],
    done_weight: f64,
    current: Option<(&'static str, f64, Instant)>,
    seconds: Vec<(String, f64)>,
}

impl<'a> StageClock<'a> {
    fn new(progress: &'a dyn Progress, cancel: &'a CancelFlag) -> Self {
        Self::with_weights(progress, cancel, STAGE_WEIGHTS)
    }

    fn with_weights(
        progress: &'a dyn Progress,
        cancel: &'a CancelFlag,
        weights: &'static [(&'static str, f64)],
    ) -> Self {
        StageClock {
            progress,
            cancel,
            weights,
            done_weight: 0.0,
            current: None,
            seconds: Vec::new(),
        }
    }

    fn begin(&mut self, name: &'static str) -> Result<(), PipelineError> {
        self.end();
        if self.cancel.is_cancelled() {
            return Err(PipelineError::Cancelled);
        }
        let weight = self
            .weights
            .iter()
            .find(|(n, _)| *n == name)
            .map_or(0.0, |(_, w)| *w);
        self.current = Some((name, weight, Instant::now()));
        self.progress.update(name, self.done_weight);
        Ok(())
    }

    /// Within-stage progress (0–1).
    fn advance(&self, within: f64) {
        if let Some((name, weight, _)) = self.current {
            self.progress
                .update(name, self.done_weight + weight * within.clamp(0.0, 1.0));
        }
    }

    /// `stage.<name>.wall_time` of every finished stage, in order.
    fn stage_metrics(&self) -> Vec<Metric> {
        self.seconds
            .iter()
            .map(|(name, s)| Metric {
                name: format!("stage.{name}.wall_time"),
                value: *s,
                unit: "s".into(),
            })
            .collect()
    }

    fn end(&mut self) {
        if let Some((name, weight, started)) = self.current.take() {
            self.seconds
                .push((name.to_owned(), started.elapsed().as_secs_f64()));
            self.done_weight += weight;
        }
    }
}

/// CTA slices resampled per cancellation check / progress report.
const RESAMPLE_SLAB: usize = 8;

/// Runs the pipeline.
///
/// # Errors
/// [`PipelineError`]: invalid request, unreadable input, singular transform,
/// write failure, or cancellation.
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
    validate(&request.options)?;
    let options = &request.options;
    let method = resolve_method(&options.method, options, Some(&options.params))?;
    if let Method::Automatic(fine) = method {
        let pool = match models {
            SegmentationModels::Loaded(pool) => pool,
            SegmentationModels::Unavailable(why) => {
                return Err(PipelineError::ModelsUnavailable(why.clone()))
            }
        };
        return automatic_job::run(request, &fine, pool, progress, cancel);
    }
    let mut clock = StageClock::new(progress, cancel);

    clock.begin(stage::LOAD)?;
    let cta = load_volume(&request.cta_volume, &request.load_options, "cta")?;
    clock.advance(0.5);
    if cancel.is_cancelled() {
        return Err(PipelineError::Cancelled);
    }
    let spect = load_volume(&request.spect_volume, &request.load_options, "spect")?;

    clock.begin(stage::TRANSFORM)?;
    let spect_to_cta = method.fixed_transform().ok_or_else(|| {
        PipelineError::InvalidRequest("an automatic method reached the fixed-transform path".into())
    })?;
    let spect_to_cta_matrix = spect_to_cta.as_linear().ok_or_else(|| {
        PipelineError::InvalidRequest("non-linear transforms need a later stage".into())
    })?;
    let cta_to_spect_matrix =
        spect_to_cta_matrix
            .try_inverse()
            .ok_or_else(|| PipelineError::SingularTransform {
                method: method.name().into(),
            })?;
    let mut comparisons = Vec::new();
    for name in &options.compare_methods {
        let other = resolve_method(name, options, None)?;
        let Some(other_transform) = other.fixed_transform() else {
            continue; // validate() refuses automatic comparisons here
        };
        comparisons.push(compare_transforms(
            &cta.geometry,
            &spect_to_cta,
            &other_transform,
            other.name(),
        ));
    }

    clock.begin(stage::RESAMPLE)?;
    let fused = resample_in_slabs(
        &spect,
        &cta.geometry,
        &cta_to_spect_matrix,
        options.interpolation,
        &clock,
        cancel,
    )?;
    let overlap = OverlapSummary::of(&fused);
    let fused = fused.map(|v| if v.is_nan() { 0.0 } else { *v });

    clock.begin(stage::WRITE)?;
    let dir = &request.output_dir;
    imaging::write_nifti_gz(&dir.join(artifact::SPECT_ON_CTA), &fused).map_err(|e| match e {
        ImagingError::Io(source) => PipelineError::Output {
            name: artifact::SPECT_ON_CTA.into(),
            source,
        },
        other => PipelineError::Output {
            name: artifact::SPECT_ON_CTA.into(),
            source: std::io::Error::other(other.to_string()),
        },
    })?;
    clock.advance(0.8);
    let transform_json = serde_json::json!({
        "method": method.name(),
        "space": "LPS mm",
        "convention": "row-major 4x4 homogeneous matrices acting on column vectors [x, y, z, 1]",
        "spect_to_cta_matrix": rows(&spect_to_cta_matrix),
        "cta_to_spect_matrix": rows(&cta_to_spect_matrix),
        "resampling": "for every CTA voxel centre x, SPECT is sampled at cta_to_spect_matrix * x",
    });
    write_json(dir, artifact::TRANSFORM, &transform_json)?;
    // the same map for ITK / 3D Slicer: the affine, and the dense field every job writes
    let tfm = crate::fusion::itk_tfm::itk_affine_tfm(&cta_to_spect_matrix);
    write_bytes(dir, artifact::TRANSFORM_TFM, tfm.as_bytes())?;
    let (field, _) = crate::fusion::DisplacementGrid::from_transform(
        &spect_to_cta,
        &cta.geometry,
        crate::fusion::MAX_FIELD_SPACING_MM,
        cancel,
    )
    .map_err(PipelineError::from_fusion)?;
    crate::fusion::displacement_nifti::write_displacement_nifti_gz(
        &dir.join(artifact::DISPLACEMENT),
        &field,
    )
    .map_err(|e| PipelineError::Output {
        name: artifact::DISPLACEMENT.into(),
        source: std::io::Error::other(e.to_string()),
    })?;
    clock.end();

    let mut metrics = clock.stage_metrics();
    metrics.push(Metric {
        name: "fusion.overlap_fraction".into(),
        value: overlap.fraction(),
        unit: "1".into(),
    });
    let mut warnings = Vec::new();
    if overlap.voxels_with_spect == 0 {
        warnings.push(
            "the SPECT field of view does not overlap the CTA grid in world space: the studies do not share a frame of reference; use method `manual` with a spect_to_cta_matrix"
                .to_string(),
        );
    }
    let report = serde_json::json!({
        "cardiofuse_version": env!("CARGO_PKG_VERSION"),
        "method": method.name(),
        "interpolation": options.interpolation,
        "stages": clock.seconds.iter().map(|(n, s)| serde_json::json!({"name": n, "wall_time_s": s})).collect::<Vec<_>>(),
        "cta": geometry_summary(&cta.geometry),
        "spect": geometry_summary(&spect.geometry),
        "overlap": {
            "cta_voxels": overlap.voxels,
            "voxels_with_spect": overlap.voxels_with_spect,
            "fraction": overlap.fraction(),
            "spect_min": overlap.min,
            "spect_max": overlap.max,
            "spect_mean": overlap.mean(),
        },
        "comparisons": comparisons,
        "warnings": warnings,
        "artifacts": [artifact::SPECT_ON_CTA, artifact::TRANSFORM, artifact::TRANSFORM_TFM, artifact::DISPLACEMENT, artifact::REPORT],
    });
    write_json(dir, artifact::REPORT, &report)?;
    progress.update(stage::WRITE, 1.0);

    Ok(PipelineOutput {
        artifacts: vec![
            ArtifactFile {
                name: artifact::SPECT_ON_CTA.into(),
                media_type: "application/gzip".into(),
            },
            ArtifactFile {
                name: artifact::TRANSFORM.into(),
                media_type: "application/json".into(),
            },
            ArtifactFile {
                name: artifact::TRANSFORM_TFM.into(),
                media_type: "text/plain; charset=utf-8".into(),
            },
            ArtifactFile {
                name: artifact::DISPLACEMENT.into(),
                media_type: "application/gzip".into(),
            },
            ArtifactFile {
                name: artifact::REPORT.into(),
                media_type: "application/json".into(),
            },
        ],
        stage_seconds: clock.seconds,
        metrics,
    })
}

/// Reads a stored study volume (`which`: `cta` or `spect`, for the error).
fn load_volume(
    path: &Path,
    options: &LoadOptions,
    which: &'static str,
) -> Result<Volume<f32>, PipelineError> {
    imaging::read_nifti(path, options).map_err(|source| PipelineError::Input { which, source })
}

/// Resamples slab by slab so cancellation and progress work inside the loop.
fn resample_in_slabs(
    spect: &Volume<f32>,
    cta: &Geometry,
    cta_to_spect: &Matrix4<f64>,
    interpolation: Interpolation,
    clock: &StageClock<'_>,
    cancel: &CancelFlag,
) -> Result<Volume<f32>, PipelineError> {
    let [nx, ny, nz] = cta.dims;
    let mut data = Vec::with_capacity(cta.voxel_count());
    let pull = |p: &Point3<f64>| cta_to_spect.transform_point(p);
    let mut k0 = 0;
    while k0 < nz {
        if cancel.is_cancelled() {
            return Err(PipelineError::Cancelled);
        }
        let k1 = (k0 + RESAMPLE_SLAB).min(nz);
        let origin = cta.index_to_point(&Point3::new(0.0, 0.0, k0 as f64));
        let slab = Geometry {
            dims: [nx, ny, k1 - k0],
            origin: [origin.x, origin.y, origin.z],
            ..cta.clone()
        };
        // NaN marks CTA voxels outside the SPECT field of view (counted, then zeroed)
        let part = imaging::resample(spect, &slab, &pull, interpolation, f32::NAN);
        data.extend_from_slice(&part.data);
        clock.advance(k1 as f64 / nz as f64);
        k0 = k1;
    }
    Ok(Volume {
        geometry: cta.clone(),
        data,
    })
}

/// How much of the CTA grid received SPECT values, and their range.
#[derive(Debug, Clone, Copy, PartialEq)]
struct OverlapSummary {
    voxels: usize,
    voxels_with_spect: usize,
    min: Option<f32>,
    max: Option<f32>,
    sum: f64,
}

impl OverlapSummary {
    fn of(fused: &Volume<f32>) -> Self {
        let mut s = OverlapSummary {
            voxels: fused.data.len(),
            voxels_with_spect: 0,
            min: None,
            max: None,
            sum: 0.0,
        };
        for &v in fused.data.iter().filter(|v| !v.is_nan()) {
            s.voxels_with_spect += 1;
            s.sum += v as f64;
            s.min = Some(s.min.map_or(v, |m| m.min(v)));
            s.max = Some(s.max.map_or(v, |m| m.max(v)));
        }
        s
    }

    fn fraction(&self) -> f64 {
        if self.voxels == 0 {
            0.0
        } else {
            self.voxels_with_spect as f64 / self.voxels as f64
        }
    }

    fn mean(&self) -> Option<f64> {
        (self.voxels_with_spect > 0).then(|| self.sum / self.voxels_with_spect as f64)
    }
}

/// How far two SPECT→CTA transforms disagree over the CTA field of view:
/// both are inverted at the CTA grid's corners and centre and the SPECT
/// positions compared.
fn compare_transforms(
    cta: &Geometry,
    main: &Transform,
    other: &Transform,
    other_name: &str,
) -> serde_json::Value {
    let [nx, ny, nz] = cta.dims.map(|d| (d - 1) as f64);
    let mut probes: Vec<Point3<f64>> = Vec::with_capacity(9);
    for &i in &[0.0, nx] {
        for &j in &[0.0, ny] {
            for &k in &[0.0, nz] {
                probes.push(cta.index_to_point(&Point3::new(i, j, k)));
            }
        }
    }
    probes.push(cta.centre());
    let mut max = 0.0f64;
    let mut sum = 0.0f64;
    let mut n = 0usize;
    for q in &probes {
        if let (Ok(a), Ok(b)) = (main.apply_inverse(q), other.apply_inverse(q)) {
            let d = (a - b).norm();
            max = max.max(d);
            sum += d;
            n += 1;
        }
    }
    serde_json::json!({
        "method": other_name,
        "spect_to_cta_matrix": other.as_linear().map(|m| rows(&m)),
        "probes": n,
        "max_difference_mm": if n > 0 { Some(max) } else { None },
        "mean_difference_mm": if n > 0 { Some(sum / n as f64) } else { None },
    })
}

fn rows(m: &Matrix4<f64>) -> [[f64; 4]; 4] {
    std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
}

fn geometry_summary(g: &Geometry) -> serde_json::Value {
    serde_json::json!({
        "dims": g.dims,
        "spacing_mm": g.spacing,
        "index_to_lps": rows(&g.index_to_world()),
    })
}

/// Writes a file artifact.
fn write_bytes(dir: &Path, name: &str, data: &[u8]) -> Result<(), PipelineError> {
    std::fs::write(dir.join(name), data).map_err(|source| PipelineError::Output {
        name: name.into(),
        source,
    })
}

/// Writes a JSON artifact and fsyncs it.
fn write_json(dir: &Path, name: &str, value: &serde_json::Value) -> Result<(), PipelineError> {
    let err = |source| PipelineError::Output {
        name: name.into(),
        source,
    };
    let mut f = std::fs::File::create(dir.join(name)).map_err(err)?;
    let text = serde_json::to_vec_pretty(value).map_err(|e| err(std::io::Error::other(e)))?;
    f.write_all(&text).map_err(err)?;
    f.sync_all().map_err(err)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::imaging::Geometry;
    use nalgebra::{Rotation3, Vector3};

    fn options(method: &str) -> FusionOptions {
        FusionOptions {
            method: method.into(),
            ..FusionOptions::default()
        }
    }

    #[test]
    fn automatic_methods_validate_with_their_params_and_unknown_ones_are_refused() {
        validate(&options("bcpd++")).unwrap();
        validate(&FusionOptions::default()).unwrap();
        let mut o = options("icp");
        o.params.insert("max_iterations".into(), 5.into());
        validate(&o).unwrap();
        o.params.insert("max_iteratoins".into(), 5.into());
        let err = validate(&o).unwrap_err().to_string();
        assert!(err.contains("max_iteratoins"), "{err}");
        let err = validate(&options("magic")).unwrap_err().to_string();
        assert!(err.contains("unknown method `magic`"), "{err}");
        assert!(err.contains("bcpd++"), "{err}");
        let mut o = options("bcpd++");
        o.compare_methods = vec!["icp".into(), "scanner".into()];
        let err = validate(&o).unwrap_err().to_string();
        assert!(err.contains("compare_methods[1]"), "{err}");
        let mut o = options("scanner");
        o.coarse_registration = false;
        assert!(validate(&o)
            .unwrap_err()
            .to_string()
            .contains("coarse_registration"));
        assert!(needs_models(&options("ffd")) && !needs_models(&options("manual")));
    }

    /// After the coarse stage BCPD++ takes γ = 1 and λ = 2·10⁴ unless the job
    /// sets them; without the coarse stage it keeps the paper's γ = 10, λ = 50.
    #[test]
    fn bcpd_after_coarse_takes_the_coarse_defaults_the_job_does_not_set() {
        let bcpd = |o: &FusionOptions| match resolve_method("bcpd++", o, Some(&o.params)) {
            Ok(Method::Automatic(crate::registration::Method::BcpdPlusPlus(p))) => {
                (p.gamma, p.lambda)
            }
            other => panic!("{other:?}"),
        };
        let mut o = options("bcpd++");
        assert_eq!(bcpd(&o), (COARSE_BCPD_GAMMA, COARSE_BCPD_LAMBDA));
        o.params.insert("lambda".into(), 50.into());
        assert_eq!(bcpd(&o), (COARSE_BCPD_GAMMA, 50.0));
        o.params.insert("gamma".into(), 3.into());
        assert_eq!(bcpd(&o), (3.0, 50.0));
        let mut o = options("bcpd++");
        o.coarse_registration = false;
        assert_eq!(bcpd(&o), (10.0, 50.0));
    }

    #[test]
    fn manual_needs_an_invertible_affine_matrix() {
        assert!(validate(&options("manual")).is_err());
        let mut o = options("manual");
        o.spect_to_cta_matrix = Some([
            [1.0, 0.0, 0.0, 5.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ]);
        validate(&o).unwrap();
        o.spect_to_cta_matrix.as_mut().unwrap()[3] = [0.0, 0.0, 1.0, 1.0];
        assert!(validate(&o).is_err());
        o.spect_to_cta_matrix = Some([[0.0; 4], [0.0; 4], [0.0; 4], [0.0, 0.0, 0.0, 1.0]]);
        assert!(validate(&o).unwrap_err().to_string().contains("singular"));
    }

    #[test]
    fn scanner_refuses_a_matrix_and_params() {
        let mut o = options("scanner");
        o.spect_to_cta_matrix = Some([
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ]);
        assert!(validate(&o).is_err());
        let mut o = options("scanner");
        o.params.insert("iterations".into(), 3.into());
        assert!(validate(&o).is_err());
        let mut o = options("scanner");
        o.compare_methods = vec!["scanner".into()];
        assert!(validate(&o).is_err());
    }

    /// Value = linear function of LPS position, so trilinear resampling through
    /// any affine map is exact: the oracle is the function itself.
    fn linear_world_volume(g: Geometry) -> Volume<f32> {
        let mut data = Vec::with_capacity(g.voxel_count());
        for k in 0..g.dims[2] {
            for j in 0..g.dims[1] {
                for i in 0..g.dims[0] {
                    let p = g.index_to_point(&Point3::new(i as f64, j as f64, k as f64));
                    data.push((100.0 + 0.5 * p.x - 0.25 * p.y + 0.75 * p.z) as f32);
                }
            }
        }
        Volume::new(g, data).unwrap()
    }

    #[test]
    fn manual_matrix_resampling_matches_the_moved_linear_field() {
        let spect_g = Geometry::new(
            [24, 22, 20],
            [4.0, 4.0, 4.0],
            [-40.0, -45.0, -35.0],
            *Rotation3::from_euler_angles(0.1, 0.05, -0.2).matrix(),
        )
        .unwrap();
        let spect = linear_world_volume(spect_g);
        let cta_g =
            Geometry::axis_aligned([20, 18, 17], [2.5, 2.5, 3.0], [-20.0, -20.0, -15.0]).unwrap();
        // SPECT→CTA: rotate a little, shift 3 mm
        let r = Rotation3::from_scaled_axis(Vector3::new(0.0, 0.0, 0.1));
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
        m[(0, 3)] = 3.0;
        let inv = m.try_inverse().unwrap();
        let clock_progress = NoProgress;
        let cancel = CancelFlag::new();
        let clock = StageClock::new(&clock_progress, &cancel);
        let fused = resample_in_slabs(
            &spect,
            &cta_g,
            &inv,
            Interpolation::Trilinear,
            &clock,
            &cancel,
        )
        .unwrap();
        let mut checked = 0;
        for k in 0..cta_g.dims[2] {
            for j in 0..cta_g.dims[1] {
                for i in 0..cta_g.dims[0] {
                    let v = *fused.at(i, j, k);
                    if v.is_nan() {
                        continue;
                    }
                    let x = cta_g.index_to_point(&Point3::new(i as f64, j as f64, k as f64));
                    let p = inv.transform_point(&x);
                    let expected = 100.0 + 0.5 * p.x - 0.25 * p.y + 0.75 * p.z;
                    assert!(
                        (v as f64 - expected).abs() < 1e-3,
                        "{v} vs {expected} at {i},{j},{k}"
                    );
                    checked += 1;
                }
            }
        }
        assert!(checked > cta_g.voxel_count() / 2, "{checked}");
    }

    #[test]
    fn raised_cancel_flag_stops_resampling() {
        let g = Geometry::axis_aligned([4, 4, 40], [1.0; 3], [0.0; 3]).unwrap();
        let v = linear_world_volume(g.clone());
        let cancel = CancelFlag::new();
        cancel.cancel();
        let p = NoProgress;
        let clock = StageClock::new(&p, &cancel);
        let r = resample_in_slabs(
            &v,
            &g,
            &Matrix4::identity(),
            Interpolation::Nearest,
            &clock,
            &cancel,
        );
        assert!(matches!(r, Err(PipelineError::Cancelled)));
    }

    #[test]
    fn comparing_a_transform_with_itself_shifted_reports_the_shift() {
        let g = Geometry::axis_aligned([10, 10, 10], [1.0; 3], [0.0; 3]).unwrap();
        let mut m = Matrix4::identity();
        m[(1, 3)] = 4.0;
        let c = compare_transforms(&g, &Transform::identity(), &Transform::linear(m), "manual");
        assert_eq!(c["probes"], 9);
        assert!((c["max_difference_mm"].as_f64().unwrap() - 4.0).abs() < 1e-12);
    }
}
