//! CPD rigid registration, with optional isotropic scale (Myronenko & Song
//! 2010, Fig. 2): M-step = weighted Umeyama on the soft correspondences.

use super::cpd_registrar;
use serde::{Deserialize, Serialize};

/// CPD rigid with its parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CpdRigid {
    /// Outlier weight `w ∈ [0, 1)` of the uniform component (default 0, as
    /// the reference implementation; raise to 0.1–0.3 when either surface
    /// has parts the other lacks).
    pub w: f64,
    /// Estimate an isotropic scale as well (default true; false = proper rigid).
    pub with_scale: bool,
    /// Most EM iterations (default 150).
    pub max_iterations: usize,
    /// Stop when the negative log-likelihood changes by less than this
    /// fraction (default 1e-5, the reference's `tol`).
    pub tolerance: f64,
    /// Initial σ² (mm²); default `Σₘₙ |xₙ − yₘ|² / (3NM)` as in the paper.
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

impl Default for CpdRigid {
    fn default() -> Self {
        CpdRigid {
            w: 0.0,
            with_scale: true,
            max_iterations: 150,
            tolerance: 1e-5,
            sigma2: None,
            kdtree_sigma_fraction: 0.1,
            kdtree_epsilon: 1e-10,
            cluster_cell_fraction: 0.25,
        }
    }
}

cpd_registrar!(CpdRigid, "cpd-rigid", 3, |params, m| {
    let s = if params.with_scale {
        m.fit_similarity()?
    } else {
        m.fit_rigid()?
    };
    Ok((s.rotation * s.scale, s.translation))
});

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cancel::CancelFlag;
    use crate::registration::testing::{ellipsoid_shell, max_error, noisy_with_outliers};
    use crate::registration::Similarity;
    use crate::registration::{Registrar, RegistrationError};
    use nalgebra::Vector3;

    fn truth() -> Similarity {
        Similarity::from_scaled_axis(
            Vector3::new(0.15, -0.1, 0.2),
            1.08,
            Vector3::new(3.0, -2.0, 4.0),
        )
    }

    #[test]
    fn cpd_rigid_recovers_known_similarity() {
        let source = ellipsoid_shell(1200, 21);
        let target: Vec<_> = source.iter().map(|p| truth().apply(p)).collect();
        let reg = CpdRigid::default()
            .register(&source, &target, &CancelFlag::new())
            .unwrap();
        let err = max_error(&reg.transform, &truth(), &source);
        assert!(err < 1e-6, "max point error {err} mm");
        assert!(reg.diagnostics.converged);
    }

    #[test]
    fn cpd_rigid_without_scale_recovers_known_rigid_motion() {
        let rigid = Similarity {
            scale: 1.0,
            ..truth()
        };
        let source = ellipsoid_shell(1200, 22);
        let target: Vec<_> = source.iter().map(|p| rigid.apply(p)).collect();
        let cpd = CpdRigid {
            with_scale: false,
            ..CpdRigid::default()
        };
        let reg = cpd.register(&source, &target, &CancelFlag::new()).unwrap();
        let err = max_error(&reg.transform, &rigid, &source);
        assert!(err < 1e-6, "max point error {err} mm");
    }

    /// Stated tolerance: 0.3 mm noise and 10 % uniform outliers in both
    /// clouds, w = 0.1: every clean source point within 0.3 mm of its image.
    #[test]
    fn cpd_rigid_tolerates_noise_and_outliers() {
        let clean = ellipsoid_shell(1500, 23);
        let target = noisy_with_outliers(&clean, &truth(), 0.3, 0.1, 24);
        let source = noisy_with_outliers(&clean, &Similarity::identity(), 0.0, 0.1, 25);
        let cpd = CpdRigid {
            w: 0.1,
            ..CpdRigid::default()
        };
        let reg = cpd.register(&source, &target, &CancelFlag::new()).unwrap();
        let err = max_error(&reg.transform, &truth(), &clean);
        assert!(err < 0.3, "max point error {err} mm");
    }

    /// Stated tolerance: the truncated E-step changes the result by < 1e-4 mm.
    #[test]
    fn cpd_rigid_truncated_and_exact_e_steps_agree() {
        let clean = ellipsoid_shell(1000, 26);
        let target = noisy_with_outliers(&clean, &truth(), 0.5, 0.0, 27);
        let exact = CpdRigid {
            kdtree_sigma_fraction: 0.0,
            ..CpdRigid::default()
        };
        let fast = CpdRigid {
            kdtree_sigma_fraction: 1.0,
            ..CpdRigid::default()
        };
        let cancel = CancelFlag::new();
        let a = exact.register(&clean, &target, &cancel).unwrap();
        let b = fast.register(&clean, &target, &cancel).unwrap();
        let worst = clean
            .iter()
            .map(|p| (a.transform.apply(p) - b.transform.apply(p)).norm())
            .fold(0.0, f64::max);
        assert!(worst < 1e-4, "exact vs truncated differ by {worst} mm");
        assert_eq!(a.diagnostics.iterations, b.diagnostics.iterations);
    }

    /// Stated tolerance: the clustered wide-σ E-step moves the optimum by
    /// < 0.01 mm (the final iterations run on every point), and only the
    /// early iterations are clustered.
    #[test]
    fn cpd_rigid_clustered_and_full_e_steps_reach_the_same_optimum() {
        let clean = ellipsoid_shell(4000, 31);
        let target = noisy_with_outliers(&clean, &truth(), 0.5, 0.05, 32);
        let source = crate::pointcloud::random_subset(&clean, 1500, 33);
        let full = CpdRigid {
            cluster_cell_fraction: 0.0,
            ..CpdRigid::default()
        };
        let cancel = CancelFlag::new();
        let a = full.register(&source, &target, &cancel).unwrap();
        let b = CpdRigid::default()
            .register(&source, &target, &cancel)
            .unwrap();
        let worst = crate::registration::testing::max_gap(&a.transform, &b.transform, &clean);
        assert!(worst < 0.01, "full vs clustered differ by {worst} mm");
        assert!(b.diagnostics.converged);
        let bad = CpdRigid {
            cluster_cell_fraction: 2.0,
            ..CpdRigid::default()
        };
        assert!(matches!(
            bad.register(&source, &target, &cancel),
            Err(RegistrationError::InvalidParameter {
                name: "cluster_cell_fraction",
                ..
            })
        ));
    }

    #[test]
    fn cpd_rigid_is_deterministic_and_honours_cancellation() {
        let source = ellipsoid_shell(600, 28);
        let target: Vec<_> = source.iter().map(|p| truth().apply(p)).collect();
        let cpd = CpdRigid::default();
        let cancel = CancelFlag::new();
        let a = cpd.register(&source, &target, &cancel).unwrap();
        let b = cpd.register(&source, &target, &cancel).unwrap();
        assert_eq!(a.transform.as_linear(), b.transform.as_linear());
        cancel.cancel();
        assert_eq!(
            cpd.register(&source, &target, &cancel).unwrap_err(),
            RegistrationError::Cancelled
        );
        let bad = CpdRigid {
            w: 1.0,
            ..CpdRigid::default()
        };
        assert!(matches!(
            bad.register(&source, &target, &CancelFlag::new()),
            Err(RegistrationError::InvalidParameter { name: "w", .. })
        ));
    }
}
