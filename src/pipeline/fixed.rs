//! The `transform` stage of `scanner` and `manual`: the map is given, not
//! registered; compared methods are compared over the CTA field of view.

use super::job_report::{Comparison, MethodSummary, TransformDifference};
use super::source::Registered;
use super::spec::FixedTransform;
use crate::imaging::Geometry;
use crate::registration::Transform;

/// The given transform `main` and its comparison with each of `compare`.
pub(super) fn transform(
    cta: &Geometry,
    main: &FixedTransform,
    compare: &[FixedTransform],
) -> Registered {
    let own = Transform::linear(main.spect_to_cta());
    let comparisons = compare
        .iter()
        .map(|other| Comparison {
            summary: MethodSummary::given(other.method()),
            difference: TransformDifference::between(
                cta,
                &own,
                &Transform::linear(other.spect_to_cta()),
            ),
        })
        .collect();
    Registered {
        method: main.method(),
        initial: None,
        spect_to_cta: own.clone(),
        own,
        parameters: serde_json::json!({}),
        diagnostics: None,
        registration: None,
        comparisons,
        notes: Vec::new(),
        metrics: Vec::new(),
        automatic: None,
        review: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix4;

    #[test]
    fn manual_compared_with_scanner_differs_by_the_matrix_shift() {
        let g = Geometry::axis_aligned([10, 10, 10], [1.0; 3], [0.0; 3]).unwrap();
        let mut m = Matrix4::identity();
        m[(0, 3)] = 3.0;
        m[(2, 3)] = -4.0;
        let r = transform(&g, &FixedTransform::Manual(m), &[FixedTransform::Scanner]);
        assert_eq!(r.spect_to_cta.as_linear(), Some(m));
        assert!(r.initial.is_none() && r.registration.is_none());
        let d = &r.comparisons[0].difference;
        assert!((d.max_difference_mm.unwrap() - 5.0).abs() < 1e-12);
        assert_eq!(
            d.spect_to_cta_matrix,
            Some([
                [1.0, 0.0, 0.0, 0.0],
                [0.0, 1.0, 0.0, 0.0],
                [0.0, 0.0, 1.0, 0.0],
                [0.0, 0.0, 0.0, 1.0]
            ])
        );
    }
}
