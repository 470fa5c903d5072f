//! Point-to-point ICP (Besl & McKay 1992) with optional trimming (Chetverikov
//! et al. 2002) and distance rejection; the correspondence loop is shared
//! with scaled ICP ([`super::sicp`]).

use super::checks::{invalid, rms_residual, validate_inputs};
use super::procrustes::WeightedMoments;
use super::{Diagnostics, Registrar, Registration, RegistrationError, Similarity, Transform};
use crate::cancel::CancelFlag;
use crate::pointcloud::KdTree;
use nalgebra::Point3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// Rigid point-to-point ICP with its parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Icp {
    /// Most correspondence/fit rounds (default 50).
    pub max_iterations: usize,
    /// Stop when the RMS residual of the kept pairs changes by less than this
    /// fraction between rounds (default 1e-6, as open3d's `relative_rmse`).
    pub tolerance: f64,
    /// Fraction of source points kept each round, the closest pairs first
    /// (Trimmed ICP; default 1.0 = all). Lower it when the source has parts
    /// the target lacks.
    pub trim_fraction: f64,
    /// Pairs farther apart than this (mm) are ignored (default: none).
    pub max_correspondence_distance: Option<f64>,
}

impl Default for Icp {
    fn default() -> Self {
        Icp {
            max_iterations: 50,
            tolerance: 1e-6,
            trim_fraction: 1.0,
            max_correspondence_distance: None,
        }
    }
}

/// What both ICP variants share: the correspondence loop's settings.
#[derive(Debug, Clone, Copy)]
pub(crate) struct LoopSettings {
    pub max_iterations: usize,
    pub tolerance: f64,
    pub trim_fraction: f64,
    pub max_correspondence_distance: Option<f64>,
}

impl LoopSettings {
    pub(crate) fn check(&self) -> Result<(), RegistrationError> {
        if self.max_iterations == 0 {
            return Err(invalid("max_iterations", "must be at least 1"));
        }
        if !(self.tolerance >= 0.0 && self.tolerance.is_finite()) {
            return Err(invalid("tolerance", "must be finite and ≥ 0"));
        }
        if !(self.trim_fraction > 0.0 && self.trim_fraction <= 1.0) {
            return Err(invalid("trim_fraction", "must lie in (0, 1]"));
        }
        if let Some(d) = self.max_correspondence_distance {
            if !(d > 0.0 && d.is_finite()) {
                return Err(invalid("max_correspondence_distance", "must be > 0 mm"));
            }
        }
        Ok(())
    }
}

/// The result of the shared loop, before it is wrapped as a [`Registration`].
pub(crate) struct LoopOutcome {
    pub similarity: Similarity,
    pub iterations: usize,
    pub converged: bool,
}

/// Nearest target of every moved source point: (target index, squared distance).
fn correspondences(
    tree: &KdTree,
    source: &[Point3<f64>],
    current: &Similarity,
) -> Vec<(usize, f64)> {
    source
        .par_iter()
        .with_min_len(256)
        .map(|p| {
            let n = tree.nearest(&current.apply(p));
            (n.index, n.distance_squared)
        })
        .collect()
}

/// 0/1 weights: rejected beyond the distance cap, then all but the closest
/// `trim_fraction` dropped. Returns the weights and the kept pairs' RMS (mm).
fn select_pairs(pairs: &[(usize, f64)], settings: &LoopSettings) -> (Vec<f64>, f64) {
    let cap2 = settings
        .max_correspondence_distance
        .map_or(f64::INFINITY, |d| d * d);
    let mut weights: Vec<f64> = pairs
        .iter()
        .map(|&(_, d2)| if d2 <= cap2 { 1.0 } else { 0.0 })
        .collect();
    if settings.trim_fraction < 1.0 {
        let keep = ((pairs.len() as f64 * settings.trim_fraction).ceil() as usize).max(1);
        let mut order: Vec<usize> = (0..pairs.len()).collect();
        // ties broken by index so the kept set is deterministic
        order.sort_by(|&a, &b| pairs[a].1.total_cmp(&pairs[b].1).then(a.cmp(&b)));
        for &i in &order[keep.min(order.len())..] {
            weights[i] = 0.0;
        }
    }
    let (mut sum, mut count) = (0.0, 0.0);
    for (w, &(_, d2)) in weights.iter().zip(pairs) {
        sum += w * d2;
        count += w;
    }
    let rmse = if count > 0.0 {
        (sum / count).sqrt()
    } else {
        f64::INFINITY
    };
    (weights, rmse)
}

/// Alternates nearest-neighbour correspondences and a weighted fit from the
/// original source points until the kept-pair RMS stops changing.
pub(crate) fn run_loop<F>(
    source: &[Point3<f64>],
    tree: &KdTree,
    target: &[Point3<f64>],
    settings: &LoopSettings,
    cancel: &CancelFlag,
    fit: F,
) -> Result<LoopOutcome, RegistrationError>
where
    F: Fn(&WeightedMoments) -> Result<Similarity, RegistrationError>,
{
    settings.check()?;
    let mut current = Similarity::identity();
    let mut previous_rmse = f64::INFINITY;
    let mut matched = vec![Point3::origin(); source.len()];
    for iteration in 0..settings.max_iterations {
        if cancel.is_cancelled() {
            return Err(RegistrationError::Cancelled);
        }
        let pairs = correspondences(tree, source, &current);
        let (weights, rmse) = select_pairs(&pairs, settings);
        if !rmse.is_finite() {
            return Err(RegistrationError::Degenerate(
                "no source point has a target within max_correspondence_distance".into(),
            ));
        }
        let settled = previous_rmse.is_finite()
            && (previous_rmse - rmse).abs() <= settings.tolerance * previous_rmse;
        if rmse <= 1e-12 || settled {
            return Ok(LoopOutcome {
                similarity: current,
                iterations: iteration,
                converged: true,
            });
        }
        previous_rmse = rmse;
        for (slot, &(j, _)) in matched.iter_mut().zip(&pairs) {
            *slot = target[j];
        }
        let moments = WeightedMoments::from_pairs(source, &matched, Some(&weights))?;
        current = fit(&moments)?;
    }
    Ok(LoopOutcome {
        similarity: current,
        iterations: settings.max_iterations,
        converged: false,
    })
}

/// Runs the shared loop with `fit` and wraps the outcome with diagnostics.
pub(crate) fn register_with_fit<F>(
    method: &'static str,
    settings: LoopSettings,
    source: &[Point3<f64>],
    target: &[Point3<f64>],
    cancel: &CancelFlag,
    fit: F,
) -> Result<Registration, RegistrationError>
where
    F: Fn(&WeightedMoments) -> Result<Similarity, RegistrationError>,
{
    let start = Instant::now();
    validate_inputs(source, target, 3)?;
    let tree = KdTree::new(target)?;
    let outcome = run_loop(source, &tree, target, &settings, cancel, fit)?;
    let transform = Transform::linear(outcome.similarity.to_matrix());
    let final_rmse_mm = rms_residual(&tree, source, &transform);
    Ok(Registration {
        transform,
        diagnostics: Diagnostics {
            method: method.to_string(),
            iterations: outcome.iterations,
            converged: outcome.converged,
            final_sigma2: None,
            final_rmse_mm: Some(final_rmse_mm),
            elapsed_s: start.elapsed().as_secs_f64(),
            source_points: source.len(),
            target_points: target.len(),
        },
    })
}

impl Icp {
    pub(crate) fn settings(&self) -> LoopSettings {
        LoopSettings {
            max_iterations: self.max_iterations,
            tolerance: self.tolerance,
            trim_fraction: self.trim_fraction,
            max_correspondence_distance: self.max_correspondence_distance,
        }
    }
}

impl Registrar for Icp {
    fn name(&self) -> &'static str {
        "icp"
    }

    fn check_params(&self) -> Result<(), RegistrationError> {
        self.settings().check()
    }

    fn register(
        &self,
        source: &[Point3<f64>],
        target: &[Point3<f64>],
        cancel: &CancelFlag,
    ) -> Result<Registration, RegistrationError> {
        register_with_fit(self.name(), self.settings(), source, target, cancel, |m| {
            m.fit_rigid()
        })
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::registration::testing::{ellipsoid_shell, max_error, noisy_with_outliers};
    use nalgebra::Vector3;

    #[test]
    fn icp_recovers_known_rigid_motion() {
        let source = ellipsoid_shell(1500, 1);
        let truth = Similarity::from_scaled_axis(
            Vector3::new(0.05, -0.08, 0.1),
            1.0,
            Vector3::new(2.0, -1.5, 3.0),
        );
        let target: Vec<_> = source.iter().map(|p| truth.apply(p)).collect();
        let icp = Icp {
            max_iterations: 200,
            tolerance: 0.0,
            ..Icp::default()
        };
        let reg = icp.register(&source, &target, &CancelFlag::new()).unwrap();
        let err = max_error(&reg.transform, &truth, &source);
        assert!(err < 1e-6, "max point error {err} mm");
        assert!(reg.diagnostics.converged);
        assert!(reg.diagnostics.final_rmse_mm.unwrap() < 1e-6);
    }

    /// Stated tolerance: 0.3 mm noise, 10 % uniform outliers added to both
    /// clouds (inside their bounding boxes), trimmed to 85 %: every clean
    /// source point within 0.2 mm of its true image.
    #[test]
    fn trimmed_icp_tolerates_noise_and_outliers() {
        let clean = ellipsoid_shell(2000, 2);
        let truth = Similarity::from_scaled_axis(
            Vector3::new(-0.04, 0.06, 0.03),
            1.0,
            Vector3::new(-1.0, 2.0, 1.0),
        );
        let target = noisy_with_outliers(&clean, &truth, 0.3, 0.1, 3);
        let source = noisy_with_outliers(&clean, &Similarity::identity(), 0.0, 0.1, 4);
        let icp = Icp {
            trim_fraction: 0.85,
            ..Icp::default()
        };
        let reg = icp.register(&source, &target, &CancelFlag::new()).unwrap();
        let err = max_error(&reg.transform, &truth, &clean);
        assert!(err < 0.2, "max point error {err} mm");
    }

    #[test]
    fn icp_is_deterministic_and_stops_when_cancelled() {
        let source = ellipsoid_shell(800, 4);
        let truth =
            Similarity::from_scaled_axis(Vector3::new(0.0, 0.1, 0.0), 1.0, Vector3::zeros());
        let target: Vec<_> = source.iter().map(|p| truth.apply(p)).collect();
        let icp = Icp::default();
        let a = icp.register(&source, &target, &CancelFlag::new()).unwrap();
        let b = icp.register(&source, &target, &CancelFlag::new()).unwrap();
        assert_eq!(a.transform.as_linear(), b.transform.as_linear());
        let cancel = CancelFlag::new();
        cancel.cancel();
        assert_eq!(
            icp.register(&source, &target, &cancel).unwrap_err(),
            RegistrationError::Cancelled
        );
    }

    #[test]
    fn icp_rejects_bad_parameters_and_inputs() {
        let source = ellipsoid_shell(100, 5);
        let bad = Icp {
            trim_fraction: 0.0,
            ..Icp::default()
        };
        assert!(matches!(
            bad.register(&source, &source, &CancelFlag::new()),
            Err(RegistrationError::InvalidParameter {
                name: "trim_fraction",
                ..
            })
        ));
        let mut broken = source.clone();
        broken[7].y = f64::NAN;
        assert_eq!(
            Icp::default()
                .register(&broken, &source, &CancelFlag::new())
                .unwrap_err(),
            RegistrationError::NonFinite {
                cloud: "source",
                index: 7
            }
        );
    }
}
