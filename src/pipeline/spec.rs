//! The job spec: what a job computes, parsed and checked once at the edge.
//!
//! Two forms of the same thing:
//! - [`JobOptions`] is the JSON a client sends (`POST /v1/jobs` minus the
//!   study ids) and what the job row stores: serde types only, unknown keys
//!   refused, every field optional.
//! - [`JobSpec`] is what the pipeline runs: the method an enum bound to its
//!   parameters, landmark and surface settings typed, every bound checked.
//!   [`JobSpec::parse`] is the only way to build one from options, and a
//!   `JobSpec` deserializes through it, so the service (at submission) and the
//!   worker (reading the row back) run the same checks; the stages never
//!   re-validate. A spec serializes as the canonical [`JobOptions`] with every
//!   default filled in, which parses back to the same spec.
//!
//! [`METHODS`] is the one method table: `/v1/methods`, parsing, names and
//! availability all read it.

use super::automatic::method_after_coarse;
use crate::imaging::Interpolation;
use crate::landmarks::cta::CtaParams;
use crate::landmarks::spect::{SeptumCue, SpectParams};
use crate::phantom::Truth;
use crate::registration;
use crate::registration::coarse::CoarseParams;
use crate::segmentation::SurfaceOptions;
use nalgebra::Matrix4;
use serde::{Deserialize, Serialize};
use std::str::FromStr;

/// A 4×4 matrix as rows (the JSON form of every matrix in a job).
pub type RowMajor4 = [[f64; 4]; 4];

/// The OpenAPI schema of a [`RowMajor4`]: 4 rows of 4 numbers, so that a
/// client (or a schema-driven tester) knows the shape the parser demands.
fn row_major4_schema() -> utoipa::openapi::schema::Array {
    use utoipa::openapi::schema::{ArrayBuilder, KnownFormat, ObjectBuilder, SchemaFormat, Type};
    let number = ObjectBuilder::new()
        .schema_type(Type::Number)
        .format(Some(SchemaFormat::KnownFormat(KnownFormat::Double)));
    let row = ArrayBuilder::new()
        .items(number)
        .min_items(Some(4))
        .max_items(Some(4));
    ArrayBuilder::new()
        .items(row)
        .min_items(Some(4))
        .max_items(Some(4))
        .build()
}

/// Every method the API knows, in `/v1/methods` order (the order of [`METHODS`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MethodName {
    /// World geometry of both studies (a shared frame of reference).
    Scanner,
    /// A user-supplied SPECT → CTA matrix.
    Manual,
    /// Iterative closest point.
    Icp,
    /// Scaled ICP.
    Sicp,
    /// Coherent point drift, rigid + scale.
    CpdRigid,
    /// Coherent point drift, affine.
    CpdAffine,
    /// Fuzzy-cluster non-rigid registration.
    CluReg,
    /// Multi-level B-spline free-form deformation.
    Ffd,
    /// Accelerated Bayesian coherent point drift (the default).
    BcpdPlusPlus,
}

/// A registration method's API name and whether this build can run it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MethodInfo {
    /// The method.
    pub method: MethodName,
    /// Name accepted in `method` and `compare_methods`.
    pub name: &'static str,
    /// Whether this build implements it.
    pub available: bool,
    /// One line on what it does.
    pub summary: &'static str,
}

/// Every method the API knows; entry `i` describes the `i`-th [`MethodName`]
/// variant (a test holds the two in step).
pub const METHODS: &[MethodInfo] = &[
    MethodInfo {
        method: MethodName::Scanner,
        name: "scanner",
        available: true,
        summary: "world (LPS) geometry of both studies: a shared frame of reference, as on hybrid SPECT/CT",
    },
    MethodInfo {
        method: MethodName::Manual,
        name: "manual",
        available: true,
        summary: "a user-supplied row-major 4x4 SPECT->CTA matrix in LPS mm (spect_to_cta_matrix)",
    },
    MethodInfo { method: MethodName::Icp, name: "icp", available: true, summary: "segmentation, landmarks, coarse similarity, then iterative closest point" },
    MethodInfo { method: MethodName::Sicp, name: "sicp", available: true, summary: "segmentation, landmarks, coarse similarity, then scaled ICP" },
    MethodInfo { method: MethodName::CpdRigid, name: "cpd-rigid", available: true, summary: "segmentation, landmarks, coarse similarity, then coherent point drift (rigid + scale)" },
    MethodInfo { method: MethodName::CpdAffine, name: "cpd-affine", available: true, summary: "segmentation, landmarks, coarse similarity, then coherent point drift (affine)" },
    MethodInfo { method: MethodName::CluReg, name: "clureg", available: true, summary: "segmentation, landmarks, coarse similarity, then fuzzy-cluster non-rigid registration" },
    MethodInfo { method: MethodName::Ffd, name: "ffd", available: true, summary: "segmentation, landmarks, coarse similarity, then multi-level B-spline free-form deformation" },
    MethodInfo { method: MethodName::BcpdPlusPlus, name: "bcpd++", available: true, summary: "segmentation, landmarks, coarse similarity, then accelerated Bayesian coherent point drift (default)" },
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

impl MethodName {
    /// The method's row of [`METHODS`].
    pub fn info(self) -> &'static MethodInfo {
        &METHODS[self as usize]
    }

    /// The API name.
    pub fn name(self) -> &'static str {
        self.info().name
    }

    /// Whether the method registers segmented surfaces (and so needs the
    /// segmentation models), as opposed to taking a given transform.
    pub fn is_automatic(self) -> bool {
        !matches!(self, MethodName::Scanner | MethodName::Manual)
    }

    /// The name of an automatic registration method.
    pub fn of_registration(method: &registration::Method) -> MethodName {
        match method {
            registration::Method::Icp(_) => MethodName::Icp,
            registration::Method::Sicp(_) => MethodName::Sicp,
            registration::Method::CpdRigid(_) => MethodName::CpdRigid,
            registration::Method::CpdAffine(_) => MethodName::CpdAffine,
            registration::Method::BcpdPlusPlus(_) => MethodName::BcpdPlusPlus,
            registration::Method::Ffd(_) => MethodName::Ffd,
            registration::Method::CluReg(_) => MethodName::CluReg,
        }
    }
}

impl std::fmt::Display for MethodName {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for MethodName {
    type Err = InvalidSpec;

    fn from_str(name: &str) -> Result<Self, InvalidSpec> {
        METHODS
            .iter()
            .find(|m| m.name == name)
            .map(|m| m.method)
            .ok_or_else(|| {
                InvalidSpec(format!(
                    "unknown method `{name}`; available methods: {}",
                    available_methods()
                ))
            })
    }
}

impl Serialize for MethodName {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

impl<'de> Deserialize<'de> for MethodName {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let name = <std::borrow::Cow<'de, str>>::deserialize(d)?;
        name.parse().map_err(serde::de::Error::custom)
    }
}

impl utoipa::PartialSchema for MethodName {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        utoipa::openapi::ObjectBuilder::new()
            .schema_type(utoipa::openapi::schema::Type::String)
            .description(Some("A method name of `GET /v1/methods`"))
            .enum_values(Some(METHODS.iter().map(|m| m.name)))
            .into()
    }
}

impl utoipa::ToSchema for MethodName {}

/// Why a job spec is refused; the text says what to change (HTTP 422).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct InvalidSpec(pub String);

/// Largest accepted `surface.smoothing_voxels`: the Gaussian is truncated at
/// 3σ and the mask padded by as much, so an unbounded σ is an unbounded
/// allocation; 10 voxels is ten times the default and already erases a
/// ventricle of typical size on a 1 mm grid.
pub const MAX_SMOOTHING_VOXELS: f64 = 10.0;

/// The job body as sent and stored: the method and its parameters (the
/// `POST /v1/jobs` body minus the study ids). Every field is optional; what
/// is left out takes its documented default. [`JobSpec::parse`] checks it.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct JobOptions {
    /// Registration method (`GET /v1/methods`); default `bcpd++`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub method: Option<MethodName>,
    /// Row-major 4×4 SPECT-world → CTA-world matrix (LPS mm); required by
    /// `manual` (also as a compared method), refused otherwise. Last row
    /// must be `0 0 0 1`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(schema_with = row_major4_schema)]
    pub spect_to_cta_matrix: Option<RowMajor4>,
    /// Parameters of the fine method (docs/registration.md), every one
    /// optional with its documented default; `scanner` and `manual` take none.
    #[serde(default)]
    #[schema(value_type = Object)]
    pub params: serde_json::Map<String, serde_json::Value>,
    /// Further methods whose transforms are computed on the same inputs and
    /// compared with the main one in `report.json` and the job metrics
    /// (automatic methods run with their default parameters on the same
    /// surfaces and coarse result; scanner/manual compare with each other).
    #[serde(default)]
    pub compare_methods: Vec<MethodName>,
    /// How SPECT values are read between voxel centres: `cubic_bspline`
    /// (default, prefiltered), `trilinear` or `nearest`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<String>, example = "cubic_bspline")]
    pub interpolation: Option<Interpolation>,
    /// Automatic methods: run landmarks + coarse registration before the fine
    /// method (default true; false starts from the world positions, the
    /// paper's ablation).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub coarse_registration: Option<bool>,
    /// Automatic methods: surface extraction (`target_points`, default 4000;
    /// `smoothing_voxels`, default 1, at most 10).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Object>)]
    pub surface: Option<SurfaceOptions>,
    /// Automatic methods: landmark and coarse settings
    /// `{"cta": {...}, "spect": {...}, "coarse": {...}}` (docs/landmarks.md).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Object>)]
    pub landmarks: Option<serde_json::Value>,
    /// Automatic methods: a phantom's `truth.json`; the job then also reports
    /// the paper's MPE, AE, MGE and GCE against it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Object>)]
    pub truth: Option<Box<Truth>>,
}

/// Settings of the landmark and coarse stages together (a job's `landmarks`
/// object; also `cardiofuse landmarks --params`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LandmarkStageParams {
    /// CTA landmark settings.
    pub cta: CtaParams,
    /// SPECT landmark settings.
    pub spect: SpectParams,
    /// Coarse registration settings.
    pub coarse: CoarseParams,
}

impl LandmarkStageParams {
    /// The settings of a job's `landmarks` object (`None`: all defaults). The
    /// SPECT septum cue defaults to the patient frame (the CTA's septum when
    /// the LV axes agree, else the RV free-wall uptake in the SPECT image;
    /// docs/landmarks.md) unless `spect.septum` is given.
    ///
    /// # Errors
    /// [`InvalidSpec`] naming the unknown or mistyped field, or the bound
    /// a value breaks.
    pub fn from_job_json(raw: Option<&serde_json::Value>) -> Result<Self, InvalidSpec> {
        let empty = serde_json::json!({});
        let raw = raw.unwrap_or(&empty);
        let mut params: LandmarkStageParams = serde_json::from_value(raw.clone())
            .map_err(|e| InvalidSpec(format!("landmarks: {e}")))?;
        if raw.pointer("/spect/septum").is_none() {
            params.spect.septum = SeptumCue::patient_frame();
        }
        params.check()?;
        Ok(params)
    }

    /// Checks every bound of the three stages without any cloud or image.
    ///
    /// # Errors
    /// [`InvalidSpec`] naming the group and the field.
    pub fn check(&self) -> Result<(), InvalidSpec> {
        self.cta
            .check()
            .map_err(|e| InvalidSpec(format!("landmarks.cta: {e}")))?;
        self.spect
            .check()
            .map_err(|e| InvalidSpec(format!("landmarks.spect: {e}")))?;
        self.coarse
            .check()
            .map_err(|e| InvalidSpec(format!("landmarks.coarse: {e}")))
    }
}

/// A transform that needs no registration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FixedTransform {
    /// The identity: both studies' world geometry is the registration.
    Scanner,
    /// A checked, invertible SPECT-world → CTA-world affine matrix.
    Manual(Matrix4<f64>),
}

impl FixedTransform {
    /// The method's name.
    pub fn method(&self) -> MethodName {
        match self {
            FixedTransform::Scanner => MethodName::Scanner,
            FixedTransform::Manual(_) => MethodName::Manual,
        }
    }

    /// The SPECT-world → CTA-world matrix.
    pub fn spect_to_cta(&self) -> Matrix4<f64> {
        match self {
            FixedTransform::Scanner => Matrix4::identity(),
            FixedTransform::Manual(m) => *m,
        }
    }
}

/// The automatic chain's settings, every default resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct AutomaticSpec {
    /// The fine method as it runs (after-coarse BCPD++ defaults applied).
    pub method: registration::Method,
    /// Compared methods as they run (their defaults, the same after-coarse rule).
    pub compare: Vec<registration::Method>,
    /// Run landmarks + coarse registration first.
    pub coarse_registration: bool,
    /// Surface extraction.
    pub surface: SurfaceOptions,
    /// Landmark and coarse settings.
    pub landmarks: LandmarkStageParams,
    /// A phantom's ground truth to score against.
    pub truth: Option<Box<Truth>>,
}

/// Where the SPECT → CTA transform of a job comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum TransformSource {
    /// Given (scanner geometry or a matrix), compared with other given ones.
    Fixed {
        /// The transform fused.
        main: FixedTransform,
        /// Transforms compared with it.
        compare: Vec<FixedTransform>,
    },
    /// Registered from segmented surfaces.
    Automatic(Box<AutomaticSpec>),
}

/// A checked job: what the pipeline runs. See the module docs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "JobOptions", into = "JobOptions")]
pub struct JobSpec {
    /// How SPECT values are read between voxel centres.
    pub interpolation: Interpolation,
    /// The transform's source and its settings.
    pub source: TransformSource,
}

impl Default for JobSpec {
    /// `bcpd++` with every default (what an empty body asks for).
    fn default() -> Self {
        JobSpec::parse(JobOptions::default()).unwrap_or_else(|e| {
            unreachable!("the default options are valid: {e}");
        })
    }
}

impl TryFrom<JobOptions> for JobSpec {
    type Error = InvalidSpec;

    fn try_from(options: JobOptions) -> Result<Self, InvalidSpec> {
        JobSpec::parse(options)
    }
}

impl From<JobSpec> for JobOptions {
    fn from(spec: JobSpec) -> Self {
        spec.to_options()
    }
}

fn invalid<T>(msg: impl Into<String>) -> Result<T, InvalidSpec> {
    Err(InvalidSpec(msg.into()))
}

fn rows(m: &Matrix4<f64>) -> RowMajor4 {
    std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
}

/// A `spect_to_cta_matrix` as an invertible affine map.
fn checked_matrix(rows: &RowMajor4) -> Result<Matrix4<f64>, InvalidSpec> {
    let m = Matrix4::from_fn(|r, c| rows[r][c]);
    let refuse = |msg: &str| invalid(format!("spect_to_cta_matrix {msg}"));
    if m.iter().any(|v| !v.is_finite()) {
        return refuse("has a non-finite entry");
    }
    if rows[3] != [0.0, 0.0, 0.0, 1.0] {
        return refuse("must have last row [0, 0, 0, 1] (an affine map)");
    }
    let det = m.fixed_view::<3, 3>(0, 0).determinant();
    if det.abs() < 1e-9 {
        return refuse("is singular (its 3x3 part has determinant ~0)");
    }
    Ok(m)
}

/// Most iterations a job may ask of any loop (parameters whose name holds
/// `iteration`): one request must not hold the only job slot for hours.
pub const MAX_ITERATIONS: u64 = 10_000;

/// Largest count a job may set for any other integer parameter (points,
/// samples, landmarks, ranks, downsampling targets).
pub const MAX_COUNT: u64 = 100_000;

/// Largest control-point lattice per FFD level (`levels` entries), and the most levels.
pub const MAX_LATTICE: u64 = 64;

/// Most FFD levels.
pub const MAX_LEVELS: usize = 8;

/// Most surface points a job may keep (`surface.target_points`; 0, "keep
/// all", is for the command line only).
pub const MAX_TARGET_POINTS: usize = 50_000;

/// Checks the upper bounds of every integer in a resolved parameter object
/// (`what` names it in the message): the methods check their own ranges,
/// this bounds the work a job may ask for.
fn check_work_bounds(what: &str, value: &serde_json::Value) -> Result<(), InvalidSpec> {
    fn walk(path: &str, key: &str, v: &serde_json::Value) -> Result<(), InvalidSpec> {
        match v {
            serde_json::Value::Object(map) => {
                for (k, v) in map {
                    walk(&format!("{path}.{k}"), k, v)?;
                }
                Ok(())
            }
            serde_json::Value::Array(items) => {
                if key == "levels" && items.len() > MAX_LEVELS {
                    return invalid(format!(
                        "{path} has {} levels; at most {MAX_LEVELS}",
                        items.len()
                    ));
                }
                items.iter().try_for_each(|v| walk(path, key, v))
            }
            serde_json::Value::Number(n) => {
                let Some(n) = n.as_u64() else { return Ok(()) };
                let bound = if key == "seed" {
                    return Ok(());
                } else if key.contains("iteration") {
                    MAX_ITERATIONS
                } else if key == "levels" {
                    MAX_LATTICE
                } else {
                    MAX_COUNT
                };
                if n > bound {
                    return invalid(format!("{path} is {n}; at most {bound}"));
                }
                Ok(())
            }
            _ => Ok(()),
        }
    }
    walk(what, "", value)
}

fn checked_surface(surface: Option<SurfaceOptions>) -> Result<SurfaceOptions, InvalidSpec> {
    let surface = surface.unwrap_or_default();
    let n = surface.target_points;
    if !(1..=MAX_TARGET_POINTS).contains(&n) {
        return invalid(format!(
            "surface.target_points must lie in [1, {MAX_TARGET_POINTS}] (got {n})"
        ));
    }
    let s = surface.smoothing_voxels;
    if !(s.is_finite() && (0.0..=MAX_SMOOTHING_VOXELS).contains(&s)) {
        return invalid(format!(
            "surface.smoothing_voxels must lie in [0, {MAX_SMOOTHING_VOXELS}] (got {s})"
        ));
    }
    Ok(surface)
}

fn available(method: MethodName) -> Result<MethodName, InvalidSpec> {
    if method.info().available {
        Ok(method)
    } else {
        invalid(format!(
            "method `{method}` is not available in this build yet; available methods: {}",
            available_methods()
        ))
    }
}

/// The registration method `name` with `params`; after the coarse stage the
/// BCPD++ defaults the caller did not set move to the coarse ones.
fn registration_method(
    name: MethodName,
    params: &serde_json::Map<String, serde_json::Value>,
    coarse: bool,
) -> Result<registration::Method, InvalidSpec> {
    let method = registration::Method::from_name(
        name.name(),
        Some(serde_json::Value::Object(params.clone())),
    )
    .map_err(|e| InvalidSpec(format!("method `{name}`: {e}")))?;
    let method = if coarse {
        method_after_coarse(method, &|key| params.contains_key(key))
    } else {
        method
    };
    method
        .check_params()
        .map_err(|e| InvalidSpec(format!("method `{name}`: {e}")))?;
    check_work_bounds(&format!("method `{name}`: params"), &method.params_json())?;
    Ok(method)
}

impl JobSpec {
    /// Checks `options` and resolves every default: the one place a job's
    /// bounds are checked.
    ///
    /// # Errors
    /// [`InvalidSpec`] saying what to change: an unavailable method, a
    /// parameter of the wrong method, a bad value, a comparison that does not
    /// fit the main method.
    pub fn parse(options: JobOptions) -> Result<JobSpec, InvalidSpec> {
        let method = available(options.method.unwrap_or(MethodName::BcpdPlusPlus))?;
        let interpolation = options.interpolation.unwrap_or_default();
        for (i, &other) in options.compare_methods.iter().enumerate() {
            available(other)?;
            if other == method {
                return invalid(format!(
                    "compare_methods[{i}] repeats the main method `{other}`"
                ));
            }
            if options.compare_methods[..i].contains(&other) {
                return invalid(format!("compare_methods[{i}] lists `{other}` twice"));
            }
            if other.is_automatic() != method.is_automatic() {
                return invalid(format!(
                    "compare_methods[{i}] `{other}` cannot be compared with `{method}`: automatic methods are compared with automatic ones, scanner/manual with each other"
                ));
            }
        }
        let source = if method.is_automatic() {
            Self::automatic(method, options)?
        } else {
            Self::fixed(method, options)?
        };
        Ok(JobSpec {
            interpolation,
            source,
        })
    }

    fn fixed(method: MethodName, o: JobOptions) -> Result<TransformSource, InvalidSpec> {
        let uses_matrix =
            method == MethodName::Manual || o.compare_methods.contains(&MethodName::Manual);
        let matrix = match (&o.spect_to_cta_matrix, uses_matrix) {
            (Some(rows), true) => Some(checked_matrix(rows)?),
            (None, false) => None,
            (None, true) => {
                return invalid("method `manual` needs spect_to_cta_matrix (row-major 4x4, LPS mm)")
            }
            (Some(_), false) => {
                return invalid(format!(
                    "spect_to_cta_matrix is only used by method `manual`, not `{method}`"
                ))
            }
        };
        if let Some(key) = o.params.keys().next() {
            return invalid(format!("method `{method}` takes no params (got `{key}`)"));
        }
        let automatic_only = [
            ("landmarks", o.landmarks.is_some()),
            ("truth", o.truth.is_some()),
            ("coarse_registration", o.coarse_registration == Some(false)),
            (
                "surface",
                o.surface.is_some_and(|s| s != SurfaceOptions::default()),
            ),
        ];
        if let Some((field, _)) = automatic_only.iter().find(|(_, set)| *set) {
            return invalid(format!(
                "{field} is only used by the automatic methods, not `{method}`"
            ));
        }
        let fixed = |m: MethodName| match (m, matrix) {
            (MethodName::Manual, Some(matrix)) => FixedTransform::Manual(matrix),
            _ => FixedTransform::Scanner,
        };
        Ok(TransformSource::Fixed {
            main: fixed(method),
            compare: o.compare_methods.iter().map(|&m| fixed(m)).collect(),
        })
    }

    fn automatic(method: MethodName, o: JobOptions) -> Result<TransformSource, InvalidSpec> {
        if o.spect_to_cta_matrix.is_some() {
            return invalid(format!(
                "spect_to_cta_matrix is only used by method `manual`, not `{method}`"
            ));
        }
        let coarse_registration = o.coarse_registration.unwrap_or(true);
        let main = registration_method(method, &o.params, coarse_registration)?;
        let compare = o
            .compare_methods
            .iter()
            .map(|&m| registration_method(m, &serde_json::Map::new(), coarse_registration))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(TransformSource::Automatic(Box::new(AutomaticSpec {
            method: main,
            compare,
            coarse_registration,
            surface: checked_surface(o.surface)?,
            landmarks: {
                let l = LandmarkStageParams::from_job_json(o.landmarks.as_ref())?;
                check_work_bounds(
                    "landmarks",
                    &serde_json::to_value(&l).map_err(|e| InvalidSpec(e.to_string()))?,
                )?;
                l
            },
            truth: o.truth,
        })))
    }

    /// The main method.
    pub fn method(&self) -> MethodName {
        match &self.source {
            TransformSource::Fixed { main, .. } => main.method(),
            TransformSource::Automatic(a) => MethodName::of_registration(&a.method),
        }
    }

    /// Whether the job needs the segmentation models.
    pub fn needs_models(&self) -> bool {
        matches!(self.source, TransformSource::Automatic(_))
    }

    /// The canonical options: every default written out, so that
    /// `JobSpec::parse(spec.to_options()) == spec`. Fields a method does not
    /// use are left out.
    pub fn to_options(&self) -> JobOptions {
        let mut o = JobOptions {
            method: Some(self.method()),
            interpolation: Some(self.interpolation),
            ..JobOptions::default()
        };
        match &self.source {
            TransformSource::Fixed { main, compare } => {
                o.compare_methods = compare.iter().map(FixedTransform::method).collect();
                o.spect_to_cta_matrix =
                    std::iter::once(main).chain(compare).find_map(|t| match t {
                        FixedTransform::Manual(m) => Some(rows(m)),
                        FixedTransform::Scanner => None,
                    });
            }
            TransformSource::Automatic(a) => {
                if let serde_json::Value::Object(params) = a.method.params_json() {
                    o.params = params;
                }
                o.compare_methods = a.compare.iter().map(MethodName::of_registration).collect();
                o.coarse_registration = Some(a.coarse_registration);
                o.surface = Some(a.surface);
                o.landmarks = serde_json::to_value(&a.landmarks).ok();
                o.truth = a.truth.clone();
            }
        }
        o
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::{COARSE_BCPD_GAMMA, COARSE_BCPD_LAMBDA};

    fn options(method: &str) -> JobOptions {
        JobOptions {
            method: Some(method.parse().unwrap()),
            ..JobOptions::default()
        }
    }

    fn refused(o: JobOptions) -> String {
        JobSpec::parse(o).unwrap_err().0
    }

    #[test]
    fn the_method_table_follows_the_enum_order() {
        for (i, info) in METHODS.iter().enumerate() {
            assert_eq!(info.method as usize, i, "{}", info.name);
            assert_eq!(info.name.parse::<MethodName>().unwrap(), info.method);
            assert_eq!(info.method.name(), info.name);
        }
        // every automatic name is a registration method and back
        for info in METHODS.iter().filter(|m| m.method.is_automatic()) {
            let m = registration::Method::from_name(info.name, None).unwrap();
            assert_eq!(MethodName::of_registration(&m), info.method);
        }
        let automatic = METHODS.iter().filter(|m| m.method.is_automatic()).count();
        assert_eq!(automatic, registration::Method::NAMES.len());
    }

    #[test]
    fn unknown_method_names_are_refused_with_the_available_ones() {
        let err = "magic".parse::<MethodName>().unwrap_err().0;
        assert!(
            err.contains("unknown method `magic`") && err.contains("bcpd++"),
            "{err}"
        );
        let err = serde_json::from_value::<JobOptions>(serde_json::json!({"method": "bcpd"}))
            .unwrap_err()
            .to_string();
        assert!(err.contains("unknown method `bcpd`"), "{err}");
        let err = serde_json::from_value::<JobOptions>(serde_json::json!({"colour": 1}))
            .unwrap_err()
            .to_string();
        assert!(err.contains("colour"), "{err}");
    }

    #[test]
    fn automatic_methods_parse_with_their_params_and_unknown_ones_are_refused() {
        assert_eq!(JobSpec::default().method(), MethodName::BcpdPlusPlus);
        let mut o = options("icp");
        o.params.insert("max_iterations".into(), 5.into());
        let spec = JobSpec::parse(o.clone()).unwrap();
        match &spec.source {
            TransformSource::Automatic(a) => {
                assert_eq!(a.method.params_json()["max_iterations"], 5)
            }
            other => panic!("{other:?}"),
        }
        o.params.insert("max_iteratoins".into(), 5.into());
        assert!(refused(o).contains("max_iteratoins"));
        let mut o = options("bcpd++");
        o.compare_methods = vec![MethodName::Icp, MethodName::Scanner];
        assert!(refused(o).contains("compare_methods[1]"));
        let mut o = options("scanner");
        o.coarse_registration = Some(false);
        assert!(refused(o).contains("coarse_registration"));
        assert!(JobSpec::parse(options("ffd")).unwrap().needs_models());
        let mut manual = options("manual");
        manual.spect_to_cta_matrix = Some(rows(&Matrix4::identity()));
        assert!(!JobSpec::parse(manual).unwrap().needs_models());
    }

    /// Regression: a registration parameter out of its range passed the
    /// submission and failed the job at its register stage.
    #[test]
    fn out_of_range_method_params_are_refused_at_parse() {
        let mut o = options("icp");
        o.params.insert("max_iterations".into(), 0.into());
        assert!(refused(o).contains("max_iterations"));
        let mut o = options("bcpd++");
        o.params.insert("omega".into(), 1.5.into());
        assert!(refused(o).contains("omega"));
        let mut o = options("ffd");
        o.params.insert("levels".into(), serde_json::json!([]));
        assert!(refused(o).contains("levels"));
    }

    /// Regression: a landmark setting out of its range (or the coarse scale
    /// limit) passed the submission and failed the job at its landmark stage.
    #[test]
    fn runaway_work_parameters_are_refused_at_parse() {
        use serde_json::json;
        for (key, value) in [
            ("max_iterations", json!(MAX_ITERATIONS + 1)),
            ("downsample", json!(MAX_COUNT + 1)),
        ] {
            let mut o = options("bcpd++");
            o.params.insert(key.into(), value);
            let msg = refused(o);
            assert!(msg.contains(key), "{key}: {msg}");
        }
        let mut o = options("ffd");
        o.params
            .insert("levels".into(), json!([4, MAX_LATTICE + 1]));
        assert!(refused(o).contains("levels"));
        let mut o = options("ffd");
        o.params
            .insert("levels".into(), json!(vec![4; MAX_LEVELS + 1]));
        assert!(refused(o).contains("levels"));
        for n in [0, MAX_TARGET_POINTS + 1] {
            let mut o = options("bcpd++");
            o.surface = Some(SurfaceOptions {
                target_points: n,
                smoothing_voxels: 1.0,
            });
            assert!(refused(o).contains("target_points"), "{n}");
        }
        let mut o = options("bcpd++");
        o.landmarks = Some(json!({"cta": {"axis": {"iterations": MAX_ITERATIONS + 1}}}));
        assert!(refused(o).contains("iterations"));
        // the bounds admit every default and the documented maxima
        let mut o = options("bcpd++");
        o.params
            .insert("max_iterations".into(), json!(MAX_ITERATIONS));
        JobSpec::parse(o).unwrap();
    }

    #[test]
    fn out_of_range_landmark_settings_are_refused_at_parse() {
        let cases = [
            (
                serde_json::json!({"cta": {"contact_distance_mm": -1.0}}),
                "contact_distance_mm",
            ),
            (
                serde_json::json!({"spect": {"denoise_neighbours": 0}}),
                "denoise_neighbours",
            ),
            (
                serde_json::json!({"coarse": {"scale_limit": 0.5}}),
                "scale_limit",
            ),
            (
                serde_json::json!({"spect": {"septum": {"cue": "rv_uptake", "params": {"step_deg": 0.0}}}}),
                "step_deg",
            ),
            (serde_json::json!({"spect": {"septumm": 1}}), "septumm"),
        ];
        for (landmarks, needle) in cases {
            let mut o = options("icp");
            o.landmarks = Some(landmarks.clone());
            let err = refused(o);
            assert!(
                err.contains(needle) && err.starts_with("landmarks"),
                "{landmarks}: {err}"
            );
        }
        let mut o = options("icp");
        o.surface = Some(SurfaceOptions {
            smoothing_voxels: 1e6,
            ..SurfaceOptions::default()
        });
        assert!(refused(o).contains("smoothing_voxels"));
    }

    #[test]
    fn landmark_settings_default_to_the_patient_frame_cue_unless_given() {
        let p = LandmarkStageParams::from_job_json(None).unwrap();
        assert!(matches!(p.spect.septum, SeptumCue::PatientFrame { .. }));
        let given = serde_json::json!({"spect": {"septum": {"cue": "anatomy"}}});
        let p = LandmarkStageParams::from_job_json(Some(&given)).unwrap();
        assert_eq!(p.spect.septum, SeptumCue::Anatomy);
    }

    /// After the coarse stage BCPD++ takes γ = 1 and λ = 2·10⁴ unless the job
    /// sets them; without the coarse stage it keeps the paper's γ = 10, λ = 50.
    #[test]
    fn bcpd_after_coarse_takes_the_coarse_defaults_the_job_does_not_set() {
        let bcpd = |o: &JobOptions| match JobSpec::parse(o.clone()).unwrap().source {
            TransformSource::Automatic(a) => match a.method {
                registration::Method::BcpdPlusPlus(p) => (p.gamma, p.lambda),
                other => panic!("{other:?}"),
            },
            other => panic!("{other:?}"),
        };
        let mut o = options("bcpd++");
        assert_eq!(bcpd(&o), (COARSE_BCPD_GAMMA, COARSE_BCPD_LAMBDA));
        o.params.insert("lambda".into(), 50.into());
        assert_eq!(bcpd(&o), (COARSE_BCPD_GAMMA, 50.0));
        o.params.insert("gamma".into(), 3.into());
        assert_eq!(bcpd(&o), (3.0, 50.0));
        let mut o = options("bcpd++");
        o.coarse_registration = Some(false);
        assert_eq!(bcpd(&o), (10.0, 50.0));
    }

    #[test]
    fn manual_needs_an_invertible_affine_matrix_and_scanner_refuses_one() {
        assert!(refused(options("manual")).contains("spect_to_cta_matrix"));
        let mut o = options("manual");
        o.spect_to_cta_matrix = Some([
            [1.0, 0.0, 0.0, 5.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ]);
        JobSpec::parse(o.clone()).unwrap();
        o.spect_to_cta_matrix.as_mut().unwrap()[3] = [0.0, 0.0, 1.0, 1.0];
        assert!(refused(o.clone()).contains("last row"));
        o.spect_to_cta_matrix = Some([[0.0; 4], [0.0; 4], [0.0; 4], [0.0, 0.0, 0.0, 1.0]]);
        assert!(refused(o).contains("singular"));
        let mut o = options("scanner");
        o.spect_to_cta_matrix = Some(rows(&Matrix4::identity()));
        assert!(refused(o).contains("only used by method `manual`"));
        let mut o = options("scanner");
        o.params.insert("iterations".into(), 3.into());
        assert!(refused(o).contains("no params"));
        let mut o = options("scanner");
        o.compare_methods = vec![MethodName::Scanner];
        assert!(refused(o).contains("repeats"));
        // scanner compared with manual uses the matrix
        let mut o = options("scanner");
        o.compare_methods = vec![MethodName::Manual];
        o.spect_to_cta_matrix = Some(rows(&Matrix4::identity()));
        JobSpec::parse(o).unwrap();
    }

    #[test]
    fn a_spec_serializes_as_options_that_parse_back_to_it() {
        let mut bodies: Vec<JobOptions> = METHODS
            .iter()
            .filter(|m| m.method.is_automatic())
            .map(|m| options(m.name))
            .collect();
        let mut manual = options("manual");
        manual.spect_to_cta_matrix = Some([
            [0.0, -1.0, 0.0, 5.0],
            [1.0, 0.0, 0.0, -2.5],
            [0.0, 0.0, 1.0, 0.125],
            [0.0, 0.0, 0.0, 1.0],
        ]);
        manual.compare_methods = vec![MethodName::Scanner];
        bodies.push(manual);
        let mut given = options("bcpd++");
        given.params.insert("beta".into(), 3.0.into());
        given.coarse_registration = Some(false);
        given.compare_methods = vec![MethodName::Icp, MethodName::Ffd];
        given.landmarks = Some(serde_json::json!({"spect": {"septum": {"cue": "anatomy"}}}));
        bodies.push(given);
        for body in bodies {
            let spec = JobSpec::parse(body.clone()).unwrap();
            let stored = serde_json::to_value(&spec).unwrap();
            let back: JobSpec = serde_json::from_value(stored.clone()).unwrap();
            assert_eq!(back, spec, "{stored}");
            assert_eq!(serde_json::to_value(&back).unwrap(), stored);
        }
    }

    /// Rows written before the typed spec held the old `FusionOptions` form
    /// (every field written, defaults included); they parse to the spec a new
    /// submission of the same body gets.
    #[test]
    fn stored_rows_of_the_untyped_options_still_parse() {
        let old_scanner = serde_json::json!({
            "method": "scanner", "params": {}, "compare_methods": [],
            "interpolation": "trilinear", "coarse_registration": true,
            "surface": {"target_points": 4000, "smoothing_voxels": 1.0}
        });
        let spec: JobSpec = serde_json::from_value(old_scanner).unwrap();
        assert_eq!(spec.method(), MethodName::Scanner);
        assert_eq!(spec.interpolation, Interpolation::Trilinear);
        let old_bcpd = serde_json::json!({
            "method": "bcpd++", "params": {"lambda": 50.0}, "compare_methods": ["icp"],
            "interpolation": "cubic_bspline", "coarse_registration": true,
            "surface": {"target_points": 4000, "smoothing_voxels": 1.0},
            "landmarks": {"cta": {"contact_distance_mm": 4.0}}
        });
        let spec: JobSpec = serde_json::from_value(old_bcpd).unwrap();
        let mut fresh = options("bcpd++");
        fresh.params.insert("lambda".into(), 50.0.into());
        fresh.compare_methods = vec![MethodName::Icp];
        fresh.landmarks = Some(serde_json::json!({"cta": {"contact_distance_mm": 4.0}}));
        assert_eq!(spec, JobSpec::parse(fresh).unwrap());
    }
}
