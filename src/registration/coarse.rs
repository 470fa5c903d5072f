//! Coarse registration SPECT → CTA (paper §2.3): scale normalisation, then a
//! rigid Umeyama fit on corresponding landmarks, composed into one
//! [`Similarity`].
//!
//! * Scale: `s = (Π σ_cta,i / σ_spect,i)^(1/3)`, the geometric mean of the
//!   ratios of principal-axis standard deviations (axes sorted by variance),
//!   i.e. the cube root of the ratio of the clouds' ellipsoid volumes. It is
//!   applied **about the SPECT centroid** `c`: `x ↦ c + s (x − c)`. (The
//!   public reference code scales about the origin, which also translates
//!   the cloud by `(s − 1)·c` and biases the landmark fit.)
//! * Rigid: Umeyama/Kabsch (`registration::procrustes`) on the scaled SPECT
//!   landmarks → CTA landmarks, paired by index ([`Landmarks::ordered`]).
//! * Result: `x ↦ R (c + s (x − c)) + t = s R x + (R c (1 − s) + t)`.
//!
//! Both clouds must describe the same surface (LV epicardium, base cut alike)
//! for the scale to be unbiased; the landmark-implied scale (Umeyama with
//! scale on the same pairs) is reported as a cross-check.

use super::procrustes::WeightedMoments;
use super::{RegistrationError, Similarity};
use crate::landmarks::Landmarks;
use crate::pointcloud::{Pca, PointCloudError};
use nalgebra::Point3;
use serde::{Deserialize, Serialize};

/// Coarse registration settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CoarseParams {
    /// Apply the principal-axis scale normalisation (otherwise scale 1).
    pub normalise_scale: bool,
    /// Scales outside `[1/limit, limit]` are rejected as a sign of mismatched
    /// clouds (e.g. CTA whole heart vs SPECT LV).
    pub scale_limit: f64,
}

impl CoarseParams {
    /// Checks the settings' bounds: a `scale_limit` below 1 (or not finite)
    /// would refuse every scale, which is a setting error, not a finding.
    ///
    /// # Errors
    /// [`RegistrationError::InvalidParameter`] naming the field.
    pub fn check(&self) -> Result<(), RegistrationError> {
        if self.scale_limit.is_finite() && self.scale_limit >= 1.0 {
            Ok(())
        } else {
            Err(RegistrationError::InvalidParameter {
                name: "scale_limit",
                reason: format!("must be finite and ≥ 1 (got {})", self.scale_limit),
            })
        }
    }
}

impl Default for CoarseParams {
    fn default() -> Self {
        CoarseParams {
            normalise_scale: true,
            scale_limit: 2.0,
        }
    }
}

/// The coarse transform and what it used.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CoarseRegistration {
    /// SPECT-world → CTA-world (mm).
    pub spect_to_cta: Similarity,
    /// Isotropic scale applied to SPECT.
    pub scale: f64,
    /// Per-axis ratios `σ_cta,i / σ_spect,i`, largest variance first.
    pub axis_scale_ratios: [f64; 3],
    /// Centre of the scaling (SPECT LV centroid, mm).
    pub scale_centre: Point3<f64>,
    /// The rigid part fitted after scaling.
    pub rigid: Similarity,
    /// Distance of each registered SPECT landmark from its CTA partner (mm), in landmark order.
    pub landmark_residuals_mm: Vec<f64>,
    /// RMS of `landmark_residuals_mm`.
    pub landmark_rms_mm: f64,
    /// Scale a similarity fit on the scaled landmarks would add (1 = the
    /// cloud scale and the landmark layout agree).
    pub landmark_implied_scale: f64,
    /// Fallbacks taken, in words (empty when none).
    pub fallbacks: Vec<String>,
}

/// Why the coarse registration failed; each says what to fix.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CoarseError {
    /// A cloud is unusable (too small, non-finite).
    #[error("unusable {cloud} cloud: {source}")]
    InvalidCloud {
        /// `cta-lv` or `spect-lv`.
        cloud: &'static str,
        /// Validation failure.
        source: PointCloudError,
    },
    /// The two landmark sets differ in length: they were detected with
    /// different `groove_samples`; use equal counts.
    #[error("landmark counts differ: CTA {cta}, SPECT {spect}")]
    LandmarkCountMismatch {
        /// CTA count.
        cta: usize,
        /// SPECT count.
        spect: usize,
    },
    /// The scale ratio is implausible; the clouds do not show the same structure.
    #[error("scale ratio {scale:.3} outside [1/{limit}, {limit}]: the clouds do not show the same surface")]
    ImplausibleScale {
        /// Ratio found.
        scale: f64,
        /// Limit in force.
        limit: f64,
    },
    /// The landmark fit failed (collinear landmarks, numerical breakdown).
    #[error("landmark fit failed: {0}")]
    Fit(#[from] RegistrationError),
}

/// Principal-axis standard-deviation scale (see the module docs). Returns the
/// scale, per-axis ratios and the fallback taken, if any.
fn principal_scale(spect: &Pca, cta: &Pca) -> (f64, [f64; 3], Option<String>) {
    let mut ratios = [1.0; 3];
    let mut ok = true;
    for (i, r) in ratios.iter_mut().enumerate() {
        let (a, b) = (cta.eigenvalues[i], spect.eigenvalues[i]);
        if a > 1e-9 && b > 1e-9 {
            *r = (a / b).sqrt();
        } else {
            ok = false;
        }
    }
    if ok {
        ((ratios[0] * ratios[1] * ratios[2]).cbrt(), ratios, None)
    } else {
        let trace_ratio = (cta.eigenvalues.sum() / spect.eigenvalues.sum().max(1e-12)).sqrt();
        (
            trace_ratio,
            ratios,
            Some(
                "a cloud is flat along one principal axis; scale from the total variance ratio"
                    .into(),
            ),
        )
    }
}

/// Computes the coarse SPECT → CTA similarity.
///
/// # Errors
/// [`CoarseError`] for unusable clouds, mismatched landmark counts, an
/// implausible scale or a degenerate landmark layout.
pub fn coarse_register(
    spect_lv: &[Point3<f64>],
    cta_lv: &[Point3<f64>],
    spect_landmarks: &Landmarks,
    cta_landmarks: &Landmarks,
    params: &CoarseParams,
) -> Result<CoarseRegistration, CoarseError> {
    crate::pointcloud::validate(spect_lv, "spect-lv", 4).map_err(|source| {
        CoarseError::InvalidCloud {
            cloud: "spect-lv",
            source,
        }
    })?;
    crate::pointcloud::validate(cta_lv, "cta-lv", 4).map_err(|source| {
        CoarseError::InvalidCloud {
            cloud: "cta-lv",
            source,
        }
    })?;
    let src = spect_landmarks.ordered();
    let dst = cta_landmarks.ordered();
    if src.len() != dst.len() {
        return Err(CoarseError::LandmarkCountMismatch {
            cta: dst.len(),
            spect: src.len(),
        });
    }
    let spect_pca = Pca::of(spect_lv).ok_or(CoarseError::Fit(RegistrationError::Degenerate(
        "empty SPECT cloud".into(),
    )))?;
    let cta_pca = Pca::of(cta_lv).ok_or(CoarseError::Fit(RegistrationError::Degenerate(
        "empty CTA cloud".into(),
    )))?;
    let mut fallbacks = Vec::new();
    let (scale, ratios) = if params.normalise_scale {
        let (s, r, fallback) = principal_scale(&spect_pca, &cta_pca);
        fallbacks.extend(fallback);
        (s, r)
    } else {
        (1.0, [1.0; 3])
    };
    if !(scale.is_finite() && scale * params.scale_limit >= 1.0 && scale <= params.scale_limit) {
        return Err(CoarseError::ImplausibleScale {
            scale,
            limit: params.scale_limit,
        });
    }
    let c = spect_pca.mean;
    let scaled: Vec<Point3<f64>> = src.iter().map(|p| c + (p - c) * scale).collect();
    let moments = WeightedMoments::from_pairs(&scaled, &dst, None)?;
    let rigid = moments.fit_rigid()?;
    let landmark_implied_scale = moments.fit_similarity()?.scale;
    let spect_to_cta = Similarity {
        scale,
        rotation: rigid.rotation,
        translation: rigid.rotation * (c.coords * (1.0 - scale)) + rigid.translation,
    };
    let residuals: Vec<f64> = src
        .iter()
        .zip(&dst)
        .map(|(s, t)| (spect_to_cta.apply(s) - t).norm())
        .collect();
    let rms = (residuals.iter().map(|r| r * r).sum::<f64>() / residuals.len() as f64).sqrt();
    Ok(CoarseRegistration {
        spect_to_cta,
        scale,
        axis_scale_ratios: ratios,
        scale_centre: c,
        rigid,
        landmark_residuals_mm: residuals,
        landmark_rms_mm: rms,
        landmark_implied_scale,
        fallbacks,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// An anisotropic blob and 19 landmarks on it.
    fn cloud_and_landmarks() -> (Vec<Point3<f64>>, Landmarks) {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let cloud: Vec<Point3<f64>> = (0..2000)
            .map(|_| {
                Point3::new(
                    rng.random_range(-30.0..30.0),
                    rng.random_range(-20.0..20.0),
                    rng.random_range(-10.0..10.0),
                ) + Vector3::new(100.0, -50.0, 20.0)
            })
            .collect();
        let pick = |k: usize| cloud[k * 97];
        let lm = Landmarks {
            apex: pick(0),
            groove_a: (1..10).map(pick).collect(),
            groove_b: (10..19).map(pick).collect(),
        };
        (cloud, lm)
    }

    #[test]
    fn coarse_recovers_a_known_similarity_and_scales_about_the_centroid() {
        let (spect, spect_lm) = cloud_and_landmarks();
        let truth = Similarity::from_scaled_axis(
            Vector3::new(0.9, -1.7, 0.4),
            1.12,
            Vector3::new(-7.0, 30.0, 4.0),
        );
        let cta: Vec<Point3<f64>> = spect.iter().map(|p| truth.apply(p)).collect();
        let cta_lm = spect_lm.mapped(|p| truth.apply(p));
        let reg =
            coarse_register(&spect, &cta, &spect_lm, &cta_lm, &CoarseParams::default()).unwrap();
        assert!((reg.scale - 1.12).abs() < 1e-9, "scale {}", reg.scale);
        assert!((reg.spect_to_cta.rotation - truth.rotation).norm() < 1e-9);
        assert!((reg.spect_to_cta.translation - truth.translation).norm() < 1e-7);
        assert!(reg.landmark_rms_mm < 1e-7);
        assert!((reg.landmark_implied_scale - 1.0).abs() < 1e-9);
        assert!(reg.fallbacks.is_empty());
        // scaling about the centroid keeps the SPECT centroid where the rigid part alone sends it
        let c = reg.scale_centre;
        assert!((reg.spect_to_cta.apply(&c) - reg.rigid.apply(&c)).norm() < 1e-9);
    }

    #[test]
    fn mismatched_landmark_counts_are_rejected() {
        let (spect, lm) = cloud_and_landmarks();
        let mut short = lm.clone();
        short.groove_b.pop();
        assert_eq!(
            coarse_register(&spect, &spect, &short, &lm, &CoarseParams::default()).unwrap_err(),
            CoarseError::LandmarkCountMismatch { cta: 19, spect: 18 }
        );
    }

    #[test]
    fn implausible_scale_is_rejected() {
        let (spect, lm) = cloud_and_landmarks();
        let big: Vec<Point3<f64>> = spect.iter().map(|p| Point3::from(p.coords * 3.0)).collect();
        assert!(matches!(
            coarse_register(&spect, &big, &lm, &lm, &CoarseParams::default()),
            Err(CoarseError::ImplausibleScale { .. })
        ));
    }
}
