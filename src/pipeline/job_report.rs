//! `report.json`: what ran, how long each stage took, what it found.
//!
//! One typed schema for every method: fields a method does not produce are
//! `null` (single values) or empty (lists) — see [`JobReport`]. The schema is
//! versioned ([`REPORT_SCHEMA_VERSION`], written into every report) and
//! published as JSON Schema (draft 2020-12) in `openapi/report.schema.json`,
//! generated from these types by [`report_schema_json`] (`cardiofuse openapi`
//! writes it next to `openapi/openapi.json`; a test fails when the committed
//! file differs).

use super::spec::{MethodName, RowMajor4};
use crate::fusion::report::ModelVersion;
use crate::fusion::{FusionTimings, InverseConsistency};
use crate::imaging::{Geometry, Interpolation, Volume};
use crate::metrics::PaperMetrics;
use crate::registration::coarse::CoarseRegistration;
use crate::registration::{Diagnostics, Transform};
use nalgebra::{Matrix4, Point3};
use serde::Serialize;
use utoipa::ToSchema;

use super::automatic::FitQuality;

/// Version of the `report.json` schema; raised on every change that can
/// break a reader (a field removed, renamed or retyped).
pub const REPORT_SCHEMA_VERSION: u32 = 2;

/// Where `cardiofuse openapi` writes the schema, relative to the repository root.
pub const REPORT_SCHEMA_PATH: &str = "openapi/report.schema.json";

/// The content of `report.json`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct JobReport {
    /// Version of this schema (`openapi/report.schema.json`).
    pub schema_version: u32,
    /// The cardiofuse release that wrote the report.
    pub cardiofuse_version: String,
    /// The method whose transform was fused.
    pub method: MethodName,
    /// SPECT interpolation: `cubic_bspline`, `trilinear` or `nearest`.
    #[schema(value_type = String)]
    pub interpolation: Interpolation,
    /// Automatic methods: whether landmarks + coarse registration ran;
    /// `null` for `scanner` and `manual`.
    pub coarse_registration: Option<bool>,
    /// Wall time of each stage, in execution order.
    pub stages: Vec<StageSeconds>,
    /// Segmentation models used (empty for `scanner` and `manual`).
    pub models: Vec<ModelVersion>,
    /// The CTA (fixed) grid.
    pub cta: GeometrySummary,
    /// The SPECT (moving) grid.
    pub spect: GeometrySummary,
    /// The coarse landmark similarity and what it used; `null` when the
    /// coarse stage did not run (and for `scanner` and `manual`).
    #[schema(value_type = Option<Object>)]
    pub coarse: Option<CoarseRegistration>,
    /// Product of every linear stage of the fused SPECT → CTA map (row-major, LPS mm).
    #[schema(value_type = Vec<Vec<f64>>)]
    pub spect_to_cta_linear_part: RowMajor4,
    /// The main registration; `null` for `scanner` and `manual`, which register nothing.
    pub registration: Option<MethodSummary>,
    /// The `compare_methods`, each with how far its transform departs from the main one.
    pub comparisons: Vec<Comparison>,
    /// How much of the CTA grid received SPECT values.
    pub overlap: Overlap,
    /// How the fused volume was made.
    pub fusion: FusionSummary,
    /// Automatic methods: LAD/RCA/LCX territory uptake of the polar map;
    /// `null` without one.
    #[schema(value_type = Option<Vec<Object>>)]
    pub polar_map: Option<Vec<crate::fusion::polar_map::TerritoryUptake>>,
    /// Automatic methods: whether a person should check the registration
    /// before use (QA without ground truth, docs/registration.md); `null`
    /// for `scanner` and `manual`.
    pub needs_review: Option<bool>,
    /// Why it needs review (empty when it does not, and for `scanner` and `manual`).
    pub review_reasons: Vec<super::qa::ReviewReason>,
    /// The truth-free signals `needs_review` was drawn from; `null` for
    /// `scanner` and `manual`.
    pub confidence: Option<super::qa::Confidence>,
    /// Remarks: fallbacks taken, missing pictures, warnings.
    pub notes: Vec<String>,
    /// The artifacts of the job, this file last.
    pub artifacts: Vec<String>,
}

/// One stage's wall time.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct StageSeconds {
    /// Stage name (`load`, `transform`, `segment`, …, `resample`, `write`).
    pub name: String,
    /// Seconds.
    pub wall_time_s: f64,
}

/// A volume's grid.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct GeometrySummary {
    /// Voxels along i, j, k.
    pub dims: [usize; 3],
    /// Voxel size along i, j, k (mm).
    pub spacing_mm: [f64; 3],
    /// Row-major 4×4 map from voxel index (i, j, k, 1) to LPS mm.
    #[schema(value_type = Vec<Vec<f64>>)]
    pub index_to_lps: RowMajor4,
}

impl GeometrySummary {
    /// The summary of `g`.
    pub fn of(g: &Geometry) -> Self {
        GeometrySummary {
            dims: g.dims,
            spacing_mm: g.spacing,
            index_to_lps: rows(&g.index_to_world()),
        }
    }
}

/// One registration: what ran and how well it fits.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct MethodSummary {
    /// Method name.
    pub method: MethodName,
    /// Its parameters, every default filled in (`{}` for `scanner`, `manual`).
    #[schema(value_type = Object)]
    pub parameters: serde_json::Value,
    /// The registration's own report; `null` when it did not run or failed.
    pub diagnostics: Option<Diagnostics>,
    /// Truth-free fit of the registered surfaces; `null` when not registered.
    pub fit: Option<FitQuality>,
    /// The paper's figures against a phantom's truth; `null` without `truth`.
    pub truth: Option<PaperMetrics>,
    /// Voxel displacement error and AHA segment / territory agreement on the
    /// true CTA LV myocardium; `null` without `truth`.
    pub truth_myocardium: Option<crate::metrics::MyocardiumAgreement>,
    /// Why a compared method failed (a finding, not a failed job); `null` otherwise.
    pub error: Option<String>,
}

impl MethodSummary {
    /// A method that took its transform as given.
    pub fn given(method: MethodName) -> Self {
        MethodSummary {
            method,
            parameters: serde_json::json!({}),
            diagnostics: None,
            fit: None,
            truth: None,
            truth_myocardium: None,
            error: None,
        }
    }
}

/// How far a compared transform departs from the main one over the CTA
/// field of view: both are inverted at the CTA grid's 8 corners and its
/// centre and the SPECT positions compared.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct TransformDifference {
    /// The compared SPECT → CTA map when it is linear (row-major, LPS mm); `null` otherwise.
    #[schema(value_type = Option<Vec<Vec<f64>>>)]
    pub spect_to_cta_matrix: Option<RowMajor4>,
    /// Probes where both maps could be inverted (0 when the method failed).
    pub probes: usize,
    /// Largest SPECT-position difference (mm); `null` without probes.
    pub max_difference_mm: Option<f64>,
    /// Mean SPECT-position difference (mm); `null` without probes.
    pub mean_difference_mm: Option<f64>,
}

impl TransformDifference {
    /// Nothing to compare (the compared method failed).
    pub fn none() -> Self {
        TransformDifference {
            spect_to_cta_matrix: None,
            probes: 0,
            max_difference_mm: None,
            mean_difference_mm: None,
        }
    }

    /// `other` against `main` over the grid `cta`.
    pub fn between(cta: &Geometry, main: &Transform, other: &Transform) -> Self {
        let [nx, ny, nz] = cta.dims.map(|d| d.saturating_sub(1) as f64);
        let mut probes: Vec<Point3<f64>> = Vec::with_capacity(9);
        for &i in &[0.0, nx] {
            for &j in &[0.0, ny] {
                for &k in &[0.0, nz] {
                    probes.push(cta.index_to_point(&Point3::new(i, j, k)));
                }
            }
        }
        probes.push(cta.centre());
        let (mut max, mut sum, mut n) = (0.0f64, 0.0f64, 0usize);
        for q in &probes {
            if let (Ok(a), Ok(b)) = (main.apply_inverse(q), other.apply_inverse(q)) {
                let d = (a - b).norm();
                max = max.max(d);
                sum += d;
                n += 1;
            }
        }
        TransformDifference {
            spect_to_cta_matrix: other.as_linear().map(|m| rows(&m)),
            probes: n,
            max_difference_mm: (n > 0).then_some(max),
            mean_difference_mm: (n > 0).then(|| sum / n as f64),
        }
    }
}

/// A compared method: its summary and its departure from the main transform.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct Comparison {
    /// What ran.
    #[serde(flatten)]
    pub summary: MethodSummary,
    /// How far it lands from the main transform.
    #[serde(flatten)]
    pub difference: TransformDifference,
}

/// How much of the CTA grid received SPECT values, and their range.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, ToSchema)]
pub struct Overlap {
    /// CTA voxels.
    pub cta_voxels: usize,
    /// CTA voxels whose source lies in the SPECT field of view.
    pub voxels_with_spect: usize,
    /// `voxels_with_spect / cta_voxels`.
    pub fraction: f64,
    /// Smallest fused SPECT value; `null` without overlap.
    pub spect_min: Option<f32>,
    /// Largest fused SPECT value; `null` without overlap.
    pub spect_max: Option<f32>,
    /// Mean fused SPECT value; `null` without overlap.
    pub spect_mean: Option<f64>,
}

impl Overlap {
    /// The overlap of a fused volume whose voxels outside the SPECT field of
    /// view are NaN.
    pub fn of(fused: &Volume<f32>) -> Self {
        let (mut n, mut sum) = (0usize, 0.0f64);
        let (mut min, mut max): (Option<f32>, Option<f32>) = (None, None);
        for &v in fused.data.iter().filter(|v| !v.is_nan()) {
            n += 1;
            sum += v as f64;
            min = Some(min.map_or(v, |m| m.min(v)));
            max = Some(max.map_or(v, |m| m.max(v)));
        }
        let voxels = fused.data.len();
        Overlap {
            cta_voxels: voxels,
            voxels_with_spect: n,
            fraction: if voxels == 0 {
                0.0
            } else {
                n as f64 / voxels as f64
            },
            spect_min: min,
            spect_max: max,
            spect_mean: (n > 0).then(|| sum / n as f64),
        }
    }
}

/// How the fused volume was made.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct FusionSummary {
    /// Resampling path: `Affine` (linear map, one matrix) or
    /// `DisplacementField` (through the dense CTA → SPECT field).
    pub path: String,
    /// Step wall times.
    pub timings: FusionTimings,
    /// How well the dense field inverts the map.
    pub inverse_consistency: InverseConsistency,
}

fn rows(m: &Matrix4<f64>) -> RowMajor4 {
    std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
}

/// Replaces OpenAPI component references with JSON Schema `$defs` ones.
fn to_defs_refs(value: &mut serde_json::Value) {
    match value {
        serde_json::Value::Object(map) => {
            for (key, v) in map.iter_mut() {
                match v {
                    serde_json::Value::String(s) if key == "$ref" => {
                        if let Some(name) = s.strip_prefix("#/components/schemas/") {
                            *s = format!("#/$defs/{name}");
                        }
                    }
                    other => to_defs_refs(other),
                }
            }
        }
        serde_json::Value::Array(items) => items.iter_mut().for_each(to_defs_refs),
        _ => {}
    }
}

/// The JSON Schema (draft 2020-12) of `report.json`, from the types above.
///
/// # Errors
/// When serialisation fails (it cannot for utoipa's types).
pub fn report_schema() -> Result<serde_json::Value, serde_json::Error> {
    let mut components = Vec::new();
    <JobReport as ToSchema>::schemas(&mut components);
    let mut defs = serde_json::Map::new();
    for (name, schema) in components {
        defs.insert(name, serde_json::to_value(schema)?);
    }
    let mut root = serde_json::to_value(<JobReport as utoipa::PartialSchema>::schema())?;
    if let Some(version) = root.pointer_mut("/properties/schema_version") {
        version["const"] = REPORT_SCHEMA_VERSION.into();
    }
    let mut doc = serde_json::json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": format!("urn:cardiofuse:report-schema:{REPORT_SCHEMA_VERSION}"),
        "title": "cardiofuse report.json",
    });
    if let (Some(doc), Some(root)) = (doc.as_object_mut(), root.as_object_mut()) {
        doc.append(root);
        doc.insert("$defs".into(), serde_json::Value::Object(defs));
    }
    to_defs_refs(&mut doc);
    Ok(doc)
}

/// [`report_schema`] as committed: pretty JSON with a trailing newline.
///
/// # Errors
/// As [`report_schema`].
pub fn report_schema_json() -> Result<String, serde_json::Error> {
    let mut text = serde_json::to_string_pretty(&report_schema()?)?;
    text.push('\n');
    Ok(text)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn comparing_a_transform_with_itself_shifted_reports_the_shift() {
        let g = Geometry::axis_aligned([10, 10, 10], [1.0; 3], [0.0; 3]).unwrap();
        let mut m = Matrix4::identity();
        m[(1, 3)] = 4.0;
        let c = TransformDifference::between(&g, &Transform::identity(), &Transform::linear(m));
        assert_eq!(c.probes, 9);
        assert!((c.max_difference_mm.unwrap() - 4.0).abs() < 1e-12);
        assert!((c.mean_difference_mm.unwrap() - 4.0).abs() < 1e-12);
        assert_eq!(c.spect_to_cta_matrix.unwrap()[1][3], 4.0);
    }

    #[test]
    fn overlap_counts_the_voxels_that_are_not_nan() {
        let g = Geometry::axis_aligned([2, 2, 1], [1.0; 3], [0.0; 3]).unwrap();
        let v = Volume::new(g, vec![1.0, f32::NAN, 3.0, f32::NAN]).unwrap();
        let o = Overlap::of(&v);
        assert_eq!((o.cta_voxels, o.voxels_with_spect), (4, 2));
        assert_eq!(
            (o.fraction, o.spect_min, o.spect_max),
            (0.5, Some(1.0), Some(3.0))
        );
        assert_eq!(o.spect_mean, Some(2.0));
    }

    #[test]
    fn the_schema_resolves_every_reference_and_pins_its_version() {
        let schema = report_schema().unwrap();
        assert_eq!(
            schema["properties"]["schema_version"]["const"],
            REPORT_SCHEMA_VERSION
        );
        let text = schema.to_string();
        assert!(!text.contains("#/components/"), "{text}");
        for name in [
            "MethodSummary",
            "Comparison",
            "Overlap",
            "Diagnostics",
            "FitQuality",
        ] {
            assert!(schema["$defs"].get(name).is_some(), "{name} missing");
        }
    }
}
