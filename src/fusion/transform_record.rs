//! `transform.json`: every part of the fused transform, direction in every name.
//!
//! The job's whole map is `spect_to_cta = fine ∘ coarse`: the coarse
//! similarity is applied to SPECT first, then the method's own transform
//! (the fine registration, estimated on the coarse-aligned SPECT cloud).
//! `scanner` and `manual` have no coarse stage (`coarse_similarity_spect_to_cta`
//! is `null`) and their own transform is one linear stage (the identity, the
//! given matrix); they have no `diagnostics` (`null`). Every method writes this
//! one shape. Matrices are 4×4 homogeneous, row-major nested arrays, LPS mm.

use super::field::{DisplacementGrid, InverseConsistency};
use super::FusionError;
use crate::registration::{Diagnostics, Similarity, Stage, Transform};
use nalgebra::Matrix4;
use serde::{Deserialize, Serialize};

/// A 4×4 matrix as rows.
pub type RowMajor4 = [[f64; 4]; 4];

fn rows(m: &Matrix4<f64>) -> RowMajor4 {
    std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
}

/// The coarse landmark similarity, SPECT → CTA.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimilarityRecord {
    /// Isotropic scale.
    pub scale: f64,
    /// Rotation matrix rows.
    pub rotation: [[f64; 3]; 3],
    /// Translation (mm).
    pub translation_mm: [f64; 3],
    /// The same map as a homogeneous matrix.
    pub matrix: RowMajor4,
}

/// One stage of the fine SPECT→CTA chain, in application order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum StageRecord {
    /// `p ↦ M p`.
    Linear {
        /// Homogeneous matrix.
        matrix: RowMajor4,
    },
    /// `p ↦ p + u(p)`, described by the method's own model.
    Displacement {
        /// The model's self-description (kind, parameters, size).
        model: serde_json::Value,
    },
}

/// Where the dense CTA→SPECT field went and how well it inverts the map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FieldRecord {
    /// Artifact name of the field.
    pub file: String,
    /// Node counts along i, j, k.
    pub dims: [usize; 3],
    /// Node spacing (mm).
    pub spacing_mm: [f64; 3],
    /// `|T(x + d(x)) − x|` statistics.
    pub inverse_consistency: InverseConsistency,
}

/// The content of `transform.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TransformRecord {
    /// How to read the rest.
    pub convention: String,
    /// Method whose result was fused (`icp`, …, `bcpd++`, `scanner`, `manual`).
    pub method: String,
    /// Coarse landmark similarity, SPECT → CTA (applied first); the identity
    /// when an automatic job ran without the coarse stage, `null` for
    /// `scanner` and `manual`.
    pub coarse_similarity_spect_to_cta: Option<SimilarityRecord>,
    /// The method's own chain, SPECT(coarse-aligned) → CTA, stages in
    /// application order (`scanner`: the identity; `manual`: the matrix).
    pub fine_stages_spect_to_cta: Vec<StageRecord>,
    /// Product of the fine chain's linear stages.
    pub fine_linear_spect_to_cta: RowMajor4,
    /// The fine chain's displacement models (empty for rigid/affine methods).
    pub displacement_models_spect_to_cta: Vec<serde_json::Value>,
    /// Product of every linear stage (coarse included), SPECT → CTA.
    pub linear_part_spect_to_cta: RowMajor4,
    /// Its inverse, CTA → SPECT: what `transform.tfm` holds.
    pub linear_part_cta_to_spect: RowMajor4,
    /// Whether the whole map is linear (then `linear_part_*` is exact).
    pub is_linear: bool,
    /// The dense field written for this map, if any.
    pub displacement_field_cta_to_spect: Option<FieldRecord>,
    /// Method parameters, every default filled in (`{}` for `scanner` and `manual`).
    pub parameters: serde_json::Value,
    /// The fine registration's diagnostics; `null` for `scanner` and `manual`.
    pub diagnostics: Option<Diagnostics>,
}

/// The whole SPECT→CTA map: coarse first, then fine.
pub fn full_spect_to_cta(coarse: &Similarity, fine: &Transform) -> Transform {
    Transform::linear(coarse.to_matrix()).then(fine.clone())
}

impl TransformRecord {
    /// Builds the record of `fine ∘ coarse` (`fine` alone without a coarse
    /// stage); `field` is the dense field written as `field_file` (usually
    /// `displacement.nii.gz`).
    ///
    /// # Errors
    /// [`FusionError::NotInvertible`] when the linear part is singular.
    pub fn new(
        method: &str,
        coarse: Option<&Similarity>,
        fine: &Transform,
        parameters: serde_json::Value,
        diagnostics: Option<Diagnostics>,
        field: Option<(&str, &DisplacementGrid, &InverseConsistency)>,
    ) -> Result<Self, FusionError> {
        let full = match coarse {
            Some(coarse) => full_spect_to_cta(coarse, fine),
            None => fine.clone(),
        };
        let linear = full.linear_part();
        let inverse = super::itk_tfm::linear_part_cta_to_spect(&full)?;
        let stages = fine
            .stages()
            .iter()
            .map(|s| match s {
                Stage::Linear(m) => StageRecord::Linear { matrix: rows(m) },
                Stage::Displacement(u) => StageRecord::Displacement {
                    model: u.describe(),
                },
            })
            .collect::<Vec<_>>();
        let models = fine
            .stages()
            .iter()
            .filter_map(|s| match s {
                Stage::Displacement(u) => Some(u.describe()),
                Stage::Linear(_) => None,
            })
            .collect();
        Ok(TransformRecord {
            convention: "LPS millimetres; *_spect_to_cta maps SPECT points to CTA points; \
                         *_cta_to_spect maps CTA points to SPECT points (ITK fixed->moving); \
                         whole map = fine o coarse (coarse applied first)"
                .to_string(),
            method: method.to_string(),
            coarse_similarity_spect_to_cta: coarse.map(|coarse| SimilarityRecord {
                scale: coarse.scale,
                rotation: std::array::from_fn(|r| std::array::from_fn(|c| coarse.rotation[(r, c)])),
                translation_mm: [
                    coarse.translation.x,
                    coarse.translation.y,
                    coarse.translation.z,
                ],
                matrix: rows(&coarse.to_matrix()),
            }),
            fine_stages_spect_to_cta: stages,
            fine_linear_spect_to_cta: rows(&fine.linear_part()),
            displacement_models_spect_to_cta: models,
            linear_part_spect_to_cta: rows(&linear),
            linear_part_cta_to_spect: rows(&inverse),
            is_linear: full.as_linear().is_some(),
            displacement_field_cta_to_spect: field.map(|(file, grid, ic)| FieldRecord {
                file: file.to_string(),
                dims: grid.geometry.dims,
                spacing_mm: grid.geometry.spacing,
                inverse_consistency: *ic,
            }),
            parameters,
            diagnostics,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::DisplacementField;
    use nalgebra::{Point3, Vector3};
    use std::sync::Arc;

    #[derive(Debug)]
    struct Shift;
    impl DisplacementField for Shift {
        fn displacement(&self, _: &Point3<f64>) -> Vector3<f64> {
            Vector3::new(0.5, 0.0, 0.0)
        }
        fn describe(&self) -> serde_json::Value {
            serde_json::json!({"kind": "constant", "mm": [0.5, 0.0, 0.0]})
        }
    }

    fn diagnostics() -> Diagnostics {
        Diagnostics {
            method: "bcpd++".into(),
            iterations: 10,
            converged: true,
            final_sigma2: Some(0.5),
            final_rmse_mm: Some(1.2),
            elapsed_s: 0.3,
            source_points: 100,
            target_points: 120,
        }
    }

    #[test]
    fn record_composes_coarse_first_and_names_every_direction() {
        let coarse = Similarity::from_scaled_axis(
            Vector3::new(0.0, 0.0, 0.3),
            1.2,
            Vector3::new(1.0, 2.0, 3.0),
        );
        let fine_rigid = Similarity::from_scaled_axis(
            Vector3::new(0.1, 0.0, 0.0),
            1.0,
            Vector3::new(-2.0, 0.0, 0.5),
        );
        let fine = Transform::linear(fine_rigid.to_matrix())
            .then(Transform::displacement(Arc::new(Shift)));
        let rec = TransformRecord::new(
            "bcpd++",
            Some(&coarse),
            &fine,
            serde_json::json!({"beta": 2.0}),
            Some(diagnostics()),
            None,
        )
        .unwrap();
        assert!(!rec.is_linear);
        // linear part = fine rigid after coarse, checked on a point by hand
        let p = Point3::new(3.0, -1.0, 2.0);
        let want = fine_rigid.apply(&coarse.apply(&p));
        let m = rec.linear_part_spect_to_cta;
        let got = Vector3::from_fn(|r, _| m[r][0] * p.x + m[r][1] * p.y + m[r][2] * p.z + m[r][3]);
        assert!((got - want.coords).norm() < 1e-12);
        let json = serde_json::to_value(&rec).unwrap();
        for key in json.as_object().unwrap().keys() {
            let directional = key.ends_with("_spect_to_cta") || key.ends_with("_cta_to_spect");
            let neutral = [
                "convention",
                "method",
                "is_linear",
                "parameters",
                "diagnostics",
            ]
            .contains(&key.as_str());
            assert!(directional || neutral, "{key} lacks a direction");
        }
        assert_eq!(json["fine_stages_spect_to_cta"][1]["kind"], "displacement");
        assert_eq!(
            json["displacement_models_spect_to_cta"][0]["kind"],
            "constant"
        );
    }

    #[test]
    fn a_given_matrix_is_its_own_stage_without_coarse_or_diagnostics() {
        let mut m = Matrix4::identity();
        m[(0, 3)] = 5.0;
        let rec = TransformRecord::new(
            "manual",
            None,
            &Transform::linear(m),
            serde_json::json!({}),
            None,
            None,
        )
        .unwrap();
        assert!(rec.is_linear && rec.coarse_similarity_spect_to_cta.is_none());
        assert_eq!(rec.linear_part_spect_to_cta[0][3], 5.0);
        assert_eq!(rec.linear_part_cta_to_spect[0][3], -5.0);
        assert_eq!(
            rec.fine_stages_spect_to_cta,
            vec![StageRecord::Linear { matrix: rows(&m) }]
        );
        let json = serde_json::to_value(&rec).unwrap();
        assert!(json["diagnostics"].is_null() && json["coarse_similarity_spect_to_cta"].is_null());
    }
}
