//! Ground truth of a study and its `truth.json` form.
//!
//! Directions are in the names. The SPECT→CTA truth is
//! `x_cta = S(q + u(q))`: first the displacement `u` (SPECT world), then the
//! similarity `S(p) = scale · R · p + t`. Its inverse (CTA→SPECT) is
//! `S⁻¹` followed by solving `q + u(q) = S⁻¹(x)` for `q` (fixed point
//! `q ← S⁻¹(x) − u(q)`, a contraction because the field's Lipschitz bound is < 0.5).

use super::config::PhantomConfig;
use super::deformation::GaussianRbfField;
use super::params::{Defect, PatientParams};
use crate::imaging::Geometry;
use crate::registration::{Similarity, Transform};
use nalgebra::{Matrix3, Point3, Vector3};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

/// Identifies the file format.
pub const TRUTH_FORMAT: &str = "cardiofuse-phantom-truth";
/// Version of the layout below; bumped on incompatible changes.
pub const TRUTH_VERSION: u32 = 1;

/// A similarity written out for other programs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimilarityRecord {
    /// Isotropic scale.
    pub scale: f64,
    /// Rotation, row-major (`rotation[r][c]`).
    pub rotation: [[f64; 3]; 3],
    /// Translation (mm).
    pub translation_mm: [f64; 3],
    /// The homogeneous 4×4 matrix `[[s·R, t], [0, 1]]`, row-major.
    pub matrix: [[f64; 4]; 4],
}

impl SimilarityRecord {
    /// Records a similarity.
    pub fn from_similarity(s: &Similarity) -> Self {
        let m = s.to_matrix();
        SimilarityRecord {
            scale: s.scale,
            rotation: std::array::from_fn(|r| std::array::from_fn(|c| s.rotation[(r, c)])),
            translation_mm: [s.translation.x, s.translation.y, s.translation.z],
            matrix: std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)])),
        }
    }

    /// The similarity again.
    pub fn to_similarity(&self) -> Similarity {
        Similarity {
            scale: self.scale,
            rotation: Matrix3::from_fn(|r, c| self.rotation[r][c]),
            translation: Vector3::from(self.translation_mm),
        }
    }
}

/// The SPECT→CTA truth as stored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TruthTransform {
    /// How to evaluate it, in words.
    pub description: String,
    /// Stage 1: `q ↦ q + u(q)`, `u` evaluated in SPECT world.
    pub displacement_in_spect_world: GaussianRbfField,
    /// Stage 2: `p ↦ scale · R · p + t`, into CTA world.
    pub similarity_spect_to_cta: SimilarityRecord,
    /// Inverse of stage 2 (CTA world → displaced SPECT world), for convenience.
    pub similarity_cta_to_spect: SimilarityRecord,
    /// Lipschitz bound of `u` (< 0.5: invertible).
    pub displacement_lipschitz_bound: f64,
}

/// Landmarks in one space (LPS mm of that space).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LandmarkSet {
    /// LV epicardial apex.
    pub apex_mm: [f64; 3],
    /// Centre of the LV base plane (on the long axis).
    pub base_centre_mm: [f64; 3],
    /// Mid-point of the long axis between apex and base planes.
    pub lv_centre_mm: [f64; 3],
    /// Anterior LV–RV junction on the LV epicardium, apex first, equal arc steps.
    pub anterior_groove_mm: Vec<[f64; 3]>,
    /// Inferior LV–RV junction on the LV epicardium, apex first, equal arc steps.
    pub inferior_groove_mm: Vec<[f64; 3]>,
}

/// Landmarks in both spaces (`spect[i] = T⁻¹(cta[i])`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Landmarks {
    /// CTA world.
    pub cta: LandmarkSet,
    /// SPECT world.
    pub spect: LandmarkSet,
}

/// A perfusion defect with its centre in both spaces.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DefectRecord {
    /// Territory, extent and severity (heart-frame coordinates).
    #[serde(flatten)]
    pub defect: Defect,
    /// Centre on the mid-wall, CTA world.
    pub centre_cta_mm: [f64; 3],
    /// Centre on the mid-wall, SPECT world.
    pub centre_spect_mm: [f64; 3],
}

/// Heart frame → CTA world (`x = rotation · h + origin`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeartFrame {
    /// Row-major rotation; columns are the heart x (to septum), y (to anterior
    /// groove), z (apex → base) axes in LPS.
    pub rotation: [[f64; 3]; 3],
    /// CTA-world position of the heart-frame origin (LV spheroid centre).
    pub origin_mm: [f64; 3],
}

/// Everything known about a generated study.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Truth {
    /// Always [`TRUTH_FORMAT`].
    pub format: String,
    /// [`TRUTH_VERSION`].
    pub version: u32,
    /// Study seed.
    pub seed: u64,
    /// Generator configuration.
    pub config: PhantomConfig,
    /// Conventions, in words (spaces, directions, label values, file names).
    pub conventions: BTreeMap<String, String>,
    /// The SPECT→CTA transform.
    pub spect_to_cta: TruthTransform,
    /// Apex and groove landmarks.
    pub landmarks: Landmarks,
    /// Perfusion defects.
    pub defects: Vec<DefectRecord>,
    /// CTA grid (index → CTA world).
    pub cta_geometry: Geometry,
    /// SPECT grid (index → SPECT world).
    pub spect_geometry: Geometry,
    /// Heart frame in CTA world.
    pub heart_frame: HeartFrame,
    /// Every drawn generator parameter.
    pub generator: PatientParams,
}

/// Why a truth file could not be used. Each says what to fix.
#[derive(Debug, thiserror::Error)]
pub enum TruthError {
    /// The file could not be read.
    #[error("cannot read truth file: {0}")]
    Io(#[from] std::io::Error),
    /// The JSON does not match the layout; regenerate the study.
    #[error("truth file is not valid: {0}")]
    Parse(#[from] serde_json::Error),
    /// The file is not a phantom truth file or has another version.
    #[error("unsupported truth file: format {format:?} version {version}")]
    Unsupported {
        /// Format found.
        format: String,
        /// Version found.
        version: u32,
    },
}

impl Truth {
    /// The SPECT→CTA truth as a transform chain (displacement, then similarity).
    pub fn spect_to_cta(&self) -> Transform {
        let r = &self.spect_to_cta;
        Transform::displacement(Arc::new(r.displacement_in_spect_world.clone())).then(
            Transform::linear(r.similarity_spect_to_cta.to_similarity().to_matrix()),
        )
    }

    /// Reads and checks a `truth.json`.
    ///
    /// # Errors
    /// [`TruthError`] when unreadable, malformed or of another format/version.
    pub fn load(path: &Path) -> Result<Self, TruthError> {
        let text = std::fs::read_to_string(path)?;
        Self::from_json(&text)
    }

    /// Parses a `truth.json` text.
    ///
    /// # Errors
    /// As [`Truth::load`].
    pub fn from_json(text: &str) -> Result<Self, TruthError> {
        let truth: Truth = serde_json::from_str(text)?;
        if truth.format != TRUTH_FORMAT || truth.version != TRUTH_VERSION {
            return Err(TruthError::Unsupported {
                format: truth.format,
                version: truth.version,
            });
        }
        Ok(truth)
    }

    /// Pretty JSON text.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("truth holds only finite numbers and strings")
    }
}

/// Point as a JSON triple.
pub(crate) fn triple(p: &Point3<f64>) -> [f64; 3] {
    [p.x, p.y, p.z]
}

/// The conventions block of truth.json.
pub(crate) fn conventions(family: super::Family) -> BTreeMap<String, String> {
    let mut map: BTreeMap<String, String> = [
        ("world", "DICOM patient LPS, millimetres; CTA world and SPECT world are different spaces"),
        ("spect_to_cta", "x_cta = S(q + u(q)) for q in SPECT world: displacement u first (Gaussian RBF, evaluated in SPECT world), then similarity S(p) = scale*R*p + t"),
        ("cta_to_spect", "q = inverse: p = S^-1(x), then solve q + u(q) = p by q <- p - u(q) (contraction, Lipschitz bound < 0.5)"),
        ("spect_frame", "SPECT volume axes are short-axis: LV long axis ~ +k (z) from apex (low z) to base, roll about it arbitrary"),
        ("landmarks", "apex = LV epicardial apex; grooves = LV-RV junction curves on the LV epicardium from apex (first point) to base plane (last point), equal arc-length steps; spect[i] = cta_to_spect(cta[i])"),
        ("cta_labels", "cta_labels.nii.gz u8: 0 background, 1 LV epicardial region (myocardium + cavity, below the base plane), 2 RV epicardial region"),
        ("spect_labels", "spect_labels.nii.gz u8: 0 background, 1 LV myocardium"),
        ("surfaces", "lv_epicardium_{cta,spect}.ply, rv_epicardium_{cta,spect}.ply: vertex i of the cta file and of the spect file are the same anatomical point; property part: 0 LV epicardium, 1 LV base cap, 2 RV septal contact, 3 RV free wall, 4 RV base cap"),
        ("images", "cta.nii.gz (HU), spect.nii.gz (counts); dicom/cta/*.dcm CT series (stored = HU + 1024, RescaleIntercept -1024), dicom/spect.dcm NM multi-frame"),
        ("heart_frame", "x towards septum/RV, y towards anterior groove, z apex -> base; azimuths in degrees about +z from +x; heights normalised 0 apex .. 1 base"),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v.to_string()))
    .collect();
    if family == super::Family::Clinical {
        for (k, v) in [
            ("spect_frame", "clinical family: SPECT world is the patient's LPS frame on the SPECT table; a short-axis grid carries the reorientation in spect_geometry.direction (column 2 = LV long axis from apex to base, up to generator.spect.sax_tilt_deg; any in-plane rotation), a transaxial grid has identity direction"),
            ("cta_frame", "clinical family: cta_geometry.direction is diag(+-1, 1, +-1): i runs to patient right for feet-first (FFS) studies, k runs inferior for a negative z step"),
            ("foci", "clinical family: generator.clinical.foci are ellipsoids in CTA world (liver, stomach, bowel), rendered in SPECT with their blurred peak at peak_ratio times the heart's myocardial peak; only the liver is also a CTA tissue"),
            ("family", "config.family = clinical; generator.clinical.family and generator_version identify the generator that drew every value under generator"),
        ] {
            map.insert(k.to_string(), v.to_string());
        }
    }
    map
}
