//! CPD affine registration (Myronenko & Song 2010, Fig. 3): M-step =
//! weighted affine least squares on the soft correspondences.

use super::cpd_registrar;
use serde::{Deserialize, Serialize};

/// CPD affine with its parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CpdAffine {
    /// Outlier weight `w ∈ [0, 1)` (default 0, as the reference implementation).
    pub w: f64,
    /// Most EM iterations (default 150).
    pub max_iterations: usize,
    /// Stop when the negative log-likelihood changes by less than this
    /// fraction (default 1e-5).
    pub tolerance: f64,
    /// Initial σ² (mm²); default `Σₘₙ |xₙ − yₘ|² / (3NM)`.
    pub sigma2: Option<f64>,
    /// Use the truncated E-step on per-target candidate lists once σ is
    /// below this fraction of the target's RMS radius (default 0.1; 0 =
    /// never); above it, the tiled sweep (exact rows over the tile pairs
    /// within the truncation radius).
    pub kdtree_sigma_fraction: f64,
    /// Relative kernel value dropped by the truncated E-step and the tiled
    /// sweep (default 1e-10).
    pub kdtree_epsilon: f64,
    /// While σ is wide, bin both clouds into voxels of edge
    /// `cluster_cell_fraction · σ` and run the E-step on the cells
    /// (centroid, count, scatter) as long as that cuts the kernel pairs at
    /// least in half; the last iterations always use every point (default
    /// 0.25; 0 = every iteration on the full clouds).
    pub cluster_cell_fraction: f64,
}

impl Default for CpdAffine {
    fn default() -> Self {
        CpdAffine {
            w: 0.0,
            max_iterations: 150,
            tolerance: 1e-5,
            sigma2: None,
            kdtree_sigma_fraction: 0.1,
            kdtree_epsilon: 1e-10,
            cluster_cell_fraction: 0.25,
        }
    }
}

cpd_registrar!(CpdAffine, "cpd-affine", 4, |_params, m| m.fit_affine());

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cancel::CancelFlag;
    use crate::pointcloud::synthetic::noisy_with_outliers;
    use crate::registration::testing::ellipsoid_shell;
    use crate::registration::{Registrar, Registration, RegistrationError};
    use nalgebra::Point3;
    use nalgebra::{Matrix3, Vector3};

    fn truth(p: &Point3<f64>) -> Point3<f64> {
        let b = Matrix3::new(1.06, 0.04, -0.03, -0.02, 0.95, 0.05, 0.03, -0.04, 1.1);
        Point3::from(b * p.coords + Vector3::new(2.0, -3.0, 1.5))
    }

    fn max_error(reg: &Registration, points: &[Point3<f64>]) -> f64 {
        points
            .iter()
            .map(|p| (reg.transform.apply(p) - truth(p)).norm())
            .fold(0.0, f64::max)
    }

    #[test]
    fn cpd_affine_recovers_known_affine_map() {
        let source = ellipsoid_shell(1200, 31);
        let target: Vec<_> = source.iter().map(truth).collect();
        let reg = CpdAffine::default()
            .register(&source, &target, &CancelFlag::new())
            .unwrap();
        let err = max_error(&reg, &source);
        assert!(err < 1e-6, "max point error {err} mm");
        assert!(reg.diagnostics.converged);
    }

    /// Stated tolerance: 0.3 mm noise and 10 % uniform outliers in both
    /// clouds, w = 0.1: every clean source point within 0.4 mm of its image.
    #[test]
    fn cpd_affine_tolerates_noise_and_outliers() {
        let clean = ellipsoid_shell(1500, 32);
        let target = noisy_with_outliers(&clean, truth, 0.3, 0.1, 33);
        let source = noisy_with_outliers(&clean, |p| *p, 0.0, 0.1, 34);
        let cpd = CpdAffine {
            w: 0.1,
            ..CpdAffine::default()
        };
        let reg = cpd.register(&source, &target, &CancelFlag::new()).unwrap();
        let err = max_error(&reg, &clean);
        assert!(err < 0.4, "max point error {err} mm");
    }

    /// Stated tolerance: as for CPD rigid, the clustered wide-σ iterations
    /// move the optimum by < 0.01 mm.
    #[test]
    fn cpd_affine_clustered_and_full_e_steps_reach_the_same_optimum() {
        let clean = ellipsoid_shell(4000, 35);
        let target = noisy_with_outliers(&clean, truth, 0.5, 0.0, 36);
        let source = crate::pointcloud::random_subset(&clean, 1500, 37);
        let full = CpdAffine {
            cluster_cell_fraction: 0.0,
            ..CpdAffine::default()
        };
        let cancel = CancelFlag::new();
        let a = full.register(&source, &target, &cancel).unwrap();
        let b = CpdAffine::default()
            .register(&source, &target, &cancel)
            .unwrap();
        let worst = crate::registration::testing::max_gap(&a.transform, &b.transform, &clean);
        assert!(worst < 0.01, "full vs clustered differ by {worst} mm");
    }

    #[test]
    fn cpd_affine_reports_coplanar_source() {
        let plane: Vec<_> = (0..100)
            .map(|i| Point3::new((i % 10) as f64, (i / 10) as f64, 0.0))
            .collect();
        let target: Vec<_> = plane.iter().map(truth).collect();
        assert!(matches!(
            CpdAffine::default().register(&plane, &target, &CancelFlag::new()),
            Err(RegistrationError::Degenerate(_))
        ));
    }
}
