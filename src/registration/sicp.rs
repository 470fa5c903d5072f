//! Scaled ICP with a bounded scale (Ying et al., IEEE T-ASE 2009, "A scale
//! stretch method based on ICP for 3D data registration"; Du et al. 2010).
//!
//! Each round pairs every moved source point with its nearest target, then
//! solves `min Σ |c R p + t − q|²` over rotations R, translations t and scales
//! `c ∈ [a, b]` in closed form: R from the SVD of the cross-covariance (it
//! does not depend on c), c the unconstrained optimum clamped to `[a, b]`
//! (the objective is a convex quadratic in c), t from the means. Bounding
//! the scale is what keeps the scaled loop from shrinking the source into a
//! dense patch of the target.
//!
//! When no bounds are given they are taken from the clouds' principal
//! spreads, as the scale-stretch method does: `a` and `b` are the smallest
//! and largest ratio `√(λᵢ(target)/λᵢ(source))` of matching PCA variances,
//! widened by `scale_margin` (both clouds cover the same organ, so the true
//! scale lies near these ratios).

use super::checks::invalid;
use super::icp::{register_with_fit, LoopSettings};
use super::{Registrar, Registration, RegistrationError};
use crate::cancel::CancelFlag;
use crate::pointcloud::{self, Pca};
use nalgebra::Point3;
use serde::{Deserialize, Serialize};

/// Scaled ICP with its parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Sicp {
    /// Most correspondence/fit rounds (default 50).
    pub max_iterations: usize,
    /// Stop when the kept-pair RMS changes by less than this fraction (default 1e-6).
    pub tolerance: f64,
    /// Lower scale bound `a` (default: from the PCA spreads, see the module docs).
    pub scale_min: Option<f64>,
    /// Upper scale bound `b` (default: from the PCA spreads).
    pub scale_max: Option<f64>,
    /// Relative widening of PCA-derived bounds: `[a/(1+m), b·(1+m)]` (default 0.05).
    pub scale_margin: f64,
    /// Fraction of closest pairs kept each round (default 1.0 = all).
    pub trim_fraction: f64,
    /// Pairs farther apart than this (mm) are ignored (default: none).
    pub max_correspondence_distance: Option<f64>,
}

impl Default for Sicp {
    fn default() -> Self {
        Sicp {
            max_iterations: 50,
            tolerance: 1e-6,
            scale_min: None,
            scale_max: None,
            scale_margin: 0.05,
            trim_fraction: 1.0,
            max_correspondence_distance: None,
        }
    }
}

impl Sicp {
    fn loop_settings(&self) -> LoopSettings {
        LoopSettings {
            max_iterations: self.max_iterations,
            tolerance: self.tolerance,
            trim_fraction: self.trim_fraction,
            max_correspondence_distance: self.max_correspondence_distance,
        }
    }

    /// The scale settings' bounds that hold whatever the clouds.
    fn check_scale_settings(&self) -> Result<(), RegistrationError> {
        if !(self.scale_margin >= 0.0 && self.scale_margin.is_finite()) {
            return Err(invalid("scale_margin", "must be finite and ≥ 0"));
        }
        let bad = |b: Option<f64>| b.is_some_and(|v| !(v > 0.0 && v.is_finite()));
        let crossed = matches!((self.scale_min, self.scale_max), (Some(a), Some(b)) if a > b);
        if bad(self.scale_min) || bad(self.scale_max) || crossed {
            return Err(invalid(
                "scale_min/scale_max",
                "need 0 < scale_min ≤ scale_max",
            ));
        }
        Ok(())
    }

    /// The scale interval used for `source` → `target`.
    ///
    /// # Errors
    /// [`RegistrationError::InvalidParameter`] for bounds that are not
    /// `0 < a ≤ b` or a negative margin; [`RegistrationError::Degenerate`]
    /// when a cloud has no spread along some principal axis and no explicit
    /// bound replaces the PCA ratio.
    pub fn scale_bounds(
        &self,
        source: &[Point3<f64>],
        target: &[Point3<f64>],
    ) -> Result<(f64, f64), RegistrationError> {
        self.check_scale_settings()?;
        let (lo, hi) = match (self.scale_min, self.scale_max) {
            (Some(a), Some(b)) => (a, b),
            (a, b) => {
                let (ps, pt) = (Pca::of(source), Pca::of(target));
                let (Some(ps), Some(pt)) = (ps, pt) else {
                    return Err(RegistrationError::Degenerate("empty cloud".into()));
                };
                let ratios: Vec<f64> = (0..3)
                    .map(|i| (pt.eigenvalues[i] / ps.eigenvalues[i]).sqrt())
                    .collect();
                if ratios.iter().any(|r| !(r.is_finite() && *r > 0.0)) {
                    return Err(RegistrationError::Degenerate(
                        "a cloud is flat along a principal axis; give scale_min and scale_max"
                            .into(),
                    ));
                }
                let min = ratios.iter().copied().fold(f64::INFINITY, f64::min);
                let max = ratios.iter().copied().fold(0.0, f64::max);
                (
                    a.unwrap_or(min / (1.0 + self.scale_margin)),
                    b.unwrap_or(max * (1.0 + self.scale_margin)),
                )
            }
        };
        if !(lo > 0.0 && lo <= hi && hi.is_finite()) {
            return Err(invalid(
                "scale_min/scale_max",
                "need 0 < scale_min ≤ scale_max",
            ));
        }
        Ok((lo, hi))
    }
}

impl Registrar for Sicp {
    fn name(&self) -> &'static str {
        "sicp"
    }

    fn check_params(&self) -> Result<(), RegistrationError> {
        self.loop_settings().check()?;
        self.check_scale_settings()
    }

    fn register(
        &self,
        source: &[Point3<f64>],
        target: &[Point3<f64>],
        cancel: &CancelFlag,
    ) -> Result<Registration, RegistrationError> {
        pointcloud::validate(source, "source", 3)?;
        pointcloud::validate(target, "target", 3)?;
        let (lo, hi) = self.scale_bounds(source, target)?;
        register_with_fit(
            self.name(),
            self.loop_settings(),
            source,
            target,
            cancel,
            |m| m.fit_similarity_bounded(lo, hi),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::testing::{ellipsoid_shell, max_error, noisy_with_outliers};
    use crate::registration::Similarity;
    use nalgebra::Vector3;

    #[test]
    fn sicp_recovers_known_similarity() {
        let source = ellipsoid_shell(1500, 11);
        let truth = Similarity::from_scaled_axis(
            Vector3::new(0.06, 0.04, -0.08),
            1.12,
            Vector3::new(-2.0, 1.0, 2.5),
        );
        let target: Vec<_> = source.iter().map(|p| truth.apply(p)).collect();
        let sicp = Sicp {
            max_iterations: 300,
            tolerance: 0.0,
            ..Sicp::default()
        };
        let reg = sicp.register(&source, &target, &CancelFlag::new()).unwrap();
        let err = max_error(&reg.transform, &truth, &source);
        assert!(err < 1e-6, "max point error {err} mm");
    }

    #[test]
    fn sicp_pca_bounds_bracket_the_true_scale() {
        let source = ellipsoid_shell(3000, 12);
        let truth =
            Similarity::from_scaled_axis(Vector3::new(0.3, 0.2, 0.1), 0.9, Vector3::zeros());
        let target: Vec<_> = source.iter().map(|p| truth.apply(p)).collect();
        let (lo, hi) = Sicp::default().scale_bounds(&source, &target).unwrap();
        assert!(lo < 0.9 && 0.9 < hi, "[{lo}, {hi}]");
        let fixed = Sicp {
            scale_min: Some(1.0),
            scale_max: Some(1.0),
            ..Sicp::default()
        };
        assert_eq!(fixed.scale_bounds(&source, &target).unwrap(), (1.0, 1.0));
    }

    #[test]
    fn sicp_scale_stays_inside_explicit_bounds() {
        let source = ellipsoid_shell(1000, 13);
        let truth = Similarity::from_scaled_axis(Vector3::zeros(), 1.3, Vector3::zeros());
        let target: Vec<_> = source.iter().map(|p| truth.apply(p)).collect();
        let sicp = Sicp {
            scale_min: Some(0.95),
            scale_max: Some(1.05),
            ..Sicp::default()
        };
        let reg = sicp.register(&source, &target, &CancelFlag::new()).unwrap();
        let m = reg.transform.as_linear().unwrap();
        let scale = m.fixed_view::<3, 3>(0, 0).determinant().cbrt();
        assert!(
            (0.95 - 1e-12..=1.05 + 1e-12).contains(&scale),
            "scale {scale}"
        );
    }

    /// Stated tolerance: 0.3 mm noise, 10 % uniform outliers added to both
    /// clouds, trimmed to 85 %: every clean source point within 0.3 mm of
    /// its true image.
    #[test]
    fn sicp_tolerates_noise_and_outliers() {
        let clean = ellipsoid_shell(2000, 14);
        let truth = Similarity::from_scaled_axis(
            Vector3::new(0.03, -0.05, 0.04),
            1.06,
            Vector3::new(1.0, -1.0, 0.5),
        );
        let target = noisy_with_outliers(&clean, &truth, 0.3, 0.1, 15);
        let source = noisy_with_outliers(&clean, &Similarity::identity(), 0.0, 0.1, 16);
        let sicp = Sicp {
            trim_fraction: 0.85,
            ..Sicp::default()
        };
        let reg = sicp.register(&source, &target, &CancelFlag::new()).unwrap();
        let err = max_error(&reg.transform, &truth, &clean);
        assert!(err < 0.3, "max point error {err} mm");
    }
}
