//! Coherent Point Drift (Myronenko & Song, TPAMI 2010): rigid (with
//! optional scale) and affine.
//!
//! The target (CTA) points are the data, the moved source (SPECT) points the
//! centres of a Gaussian mixture with one variance σ² plus a uniform outlier
//! component of weight `w`. EM alternates the shared E-step
//! ([`crate::registration::gmm`]) and a closed-form M-step (weighted
//! Procrustes or affine least squares on the soft correspondences,
//! [`crate::registration::procrustes`]), with σ² updated from the residual.
//!
//! Both clouds are centred on their own centroids and divided by one common
//! length (the target's RMS radius) before EM, as the reference
//! implementation normalises; one common scale keeps a rigid map rigid, and
//! makes `w` and the σ thresholds independent of the patient's size.

pub mod affine;
pub mod rigid;

pub use affine::CpdAffine;
pub use rigid::CpdRigid;

use super::checks::{invalid, rms_residual, validate_inputs};
use super::gmm::{EStepMode, GaussianMixture, PairCache, Tiles};
use super::normalise::{Normalisation, Spread};
use super::procrustes::WeightedMoments;
use super::{affine_matrix, Diagnostics, Registration, RegistrationError, Transform};
use crate::cancel::CancelFlag;
use crate::pointcloud::{centroid, voxel_clusters, KdTree, VoxelClusters};
use nalgebra::{Matrix3, Point3, Vector3};
use std::time::Instant;

/// Settings both CPD variants share (each params struct maps onto this).
#[derive(Debug, Clone, Copy)]
pub(crate) struct EmSettings {
    pub w: f64,
    pub max_iterations: usize,
    pub tolerance: f64,
    pub sigma2: Option<f64>,
    pub kdtree_sigma_fraction: f64,
    pub kdtree_epsilon: f64,
    pub cluster_cell_fraction: f64,
}

/// The [`Registrar`](crate::registration::Registrar) of a CPD variant, and
/// its `settings()`: the variant's parameter struct carries the
/// [`EmSettings`] fields under the same names, the variant needs `needed`
/// points in each cloud, and `|params, moments| m_step` is its M-step (the
/// new normalised map from the soft correspondences). One definition, so the
/// variants differ only in what differs: the M-step and their extra fields.
macro_rules! cpd_registrar {
    ($params:ty, $name:literal, $needed:expr, |$this:ident, $m:ident| $m_step:expr) => {
        impl $params {
            fn settings(&self) -> $crate::registration::cpd::EmSettings {
                $crate::registration::cpd::EmSettings {
                    w: self.w,
                    max_iterations: self.max_iterations,
                    tolerance: self.tolerance,
                    sigma2: self.sigma2,
                    kdtree_sigma_fraction: self.kdtree_sigma_fraction,
                    kdtree_epsilon: self.kdtree_epsilon,
                    cluster_cell_fraction: self.cluster_cell_fraction,
                }
            }
        }

        impl $crate::registration::Registrar for $params {
            fn name(&self) -> &'static str {
                $name
            }

            fn check_params(&self) -> Result<(), $crate::registration::RegistrationError> {
                self.settings().check()
            }

            fn register(
                &self,
                source: &[nalgebra::Point3<f64>],
                target: &[nalgebra::Point3<f64>],
                cancel: &$crate::cancel::CancelFlag,
            ) -> Result<$crate::registration::Registration, $crate::registration::RegistrationError>
            {
                let $this = self;
                $crate::registration::cpd::register_em(
                    $name,
                    &self.settings(),
                    source,
                    target,
                    cancel,
                    $needed,
                    |$m| $m_step,
                )
            }
        }
    };
}
pub(crate) use cpd_registrar;

/// Clustering is used only while it cuts the E-step's pairs by at least this
/// factor; below it the bookkeeping is not worth the approximation.
const CLUSTER_MIN_GAIN: f64 = 2.0;

/// Below this normalised σ² the fit is exact to far under a micrometre;
/// going on would only underflow the kernels.
const SIGMA2_FLOOR: f64 = 1e-14;

impl EmSettings {
    pub(crate) fn check(&self) -> Result<(), RegistrationError> {
        if !(0.0..1.0).contains(&self.w) {
            return Err(invalid("w", "outlier weight must lie in [0, 1)"));
        }
        if self.max_iterations == 0 {
            return Err(invalid("max_iterations", "must be at least 1"));
        }
        if !(self.tolerance >= 0.0 && self.tolerance.is_finite()) {
            return Err(invalid("tolerance", "must be finite and ≥ 0"));
        }
        if let Some(s) = self.sigma2 {
            if !(s > 0.0 && s.is_finite()) {
                return Err(invalid("sigma2", "initial variance must be > 0 mm²"));
            }
        }
        if !(self.kdtree_sigma_fraction >= 0.0 && self.kdtree_sigma_fraction.is_finite()) {
            return Err(invalid("kdtree_sigma_fraction", "must be finite and ≥ 0"));
        }
        if !(self.kdtree_epsilon > 0.0 && self.kdtree_epsilon < 1.0) {
            return Err(invalid("kdtree_epsilon", "must lie in (0, 1)"));
        }
        if !(0.0..=1.0).contains(&self.cluster_cell_fraction) {
            return Err(invalid(
                "cluster_cell_fraction",
                "cell edge as a fraction of σ must lie in [0, 1] (0 = never cluster)",
            ));
        }
        Ok(())
    }
}

/// CPD's frames: each cloud centred on its own centroid, both scaled by the
/// target's spread measured as [`Spread::PointRms`] (Myronenko & Song).
struct Frames {
    source: Normalisation,
    target: Normalisation,
}

impl Frames {
    fn of(source: &[Point3<f64>], target: &[Point3<f64>]) -> Result<Self, RegistrationError> {
        let Some(cs) = centroid(source).filter(|_| !target.is_empty()) else {
            return Err(RegistrationError::Degenerate("empty cloud".into()));
        };
        let target = Normalisation::of(target, Spread::PointRms)
            .ok_or_else(|| RegistrationError::Degenerate("all target points coincide".into()))?;
        Ok(Frames {
            source: target.centred_at(cs.coords),
            target,
        })
    }

    /// The common unit length (mm).
    fn length(&self) -> f64 {
        self.target.scale
    }

    /// World map of the normalised `ŷ ↦ B ŷ + τ`.
    fn world(
        &self,
        linear: &Matrix3<f64>,
        translation: &Vector3<f64>,
    ) -> (Matrix3<f64>, Vector3<f64>) {
        let t = self.target.centre + self.length() * translation - linear * self.source.centre;
        (*linear, t)
    }
}

/// What an M-step returns: the new normalised map `ŷ ↦ B ŷ + τ`.
pub(crate) type MStepResult = Result<(Matrix3<f64>, Vector3<f64>), RegistrationError>;

/// Runs CPD's EM with the given M-step and wraps the result.
pub(crate) fn register_em<F>(
    method: &'static str,
    settings: &EmSettings,
    source: &[Point3<f64>],
    target: &[Point3<f64>],
    cancel: &CancelFlag,
    needed: usize,
    m_step: F,
) -> Result<Registration, RegistrationError>
where
    F: Fn(&WeightedMoments) -> MStepResult,
{
    let start = Instant::now();
    settings.check()?;
    validate_inputs(source, target, needed)?;
    let norm = Frames::of(source, target)?;
    let y = norm.source.forward_all(source);
    let x = norm.target.forward_all(target);
    let (n, m) = (x.len() as f64, y.len() as f64);
    let mut sigma2 = match settings.sigma2 {
        Some(s) => s / (norm.length() * norm.length()),
        // Σₘₙ |xₙ − yₘ|² / (D N M) with both clouds centred
        None => {
            (x.iter().map(|p| p.coords.norm_squared()).sum::<f64>() / n
                + y.iter().map(|p| p.coords.norm_squared()).sum::<f64>() / m)
                / 3.0
        }
    };
    let mut linear = Matrix3::identity();
    let mut translation = Vector3::zeros();
    let mut moved = y.clone();
    let mut previous_nll: Option<f64> = None;
    let mut converged = false;
    let mut iterations = 0;
    let outlier_ratio = settings.w / (1.0 - settings.w) * m / n;
    // once clusters stop paying (σ has shrunk to the point spacing) they are
    // not tried again
    let mut clustering = settings.cluster_cell_fraction > 0.0;
    let mut clustered_iterations = 0;
    let mut pair_cache = PairCache::default();
    let (target_tiles, source_tiles) = (Tiles::new(&x), Tiles::new(&y));
    while iterations < settings.max_iterations {
        if cancel.is_cancelled() {
            return Err(RegistrationError::Cancelled);
        }
        let mode = if sigma2.sqrt() < settings.kdtree_sigma_fraction {
            EStepMode::Truncated {
                epsilon: settings.kdtree_epsilon,
            }
        } else {
            EStepMode::Exact
        };
        let outlier = (2.0 * std::f64::consts::PI * sigma2).powf(1.5) * outlier_ratio;
        let clusters = if clustering {
            let c = ClusteredClouds::new(&x, &y, &linear, sigma2, settings.cluster_cell_fraction);
            if c.gain(x.len(), y.len()) >= CLUSTER_MIN_GAIN {
                Some(c)
            } else {
                clustering = false;
                None
            }
        } else {
            None
        };
        let (moments, nll) = match &clusters {
            Some(c) => {
                clustered_iterations += 1;
                // an approximate likelihood: never compared for convergence
                (
                    c.moments(&linear, &translation, sigma2, outlier, cancel)?,
                    None,
                )
            }
            None => {
                let mixture = GaussianMixture {
                    centres: &moved,
                    sigma2,
                    weights: None,
                    outlier,
                };
                let resp = match mode {
                    EStepMode::Truncated { epsilon } => {
                        mixture.e_step_truncated_cached(&x, epsilon, &mut pair_cache, cancel)?
                    }
                    EStepMode::Exact => mixture.e_step_tiled(
                        &x,
                        settings.kdtree_epsilon,
                        &target_tiles,
                        &source_tiles,
                        cancel,
                    )?,
                };
                // negative log-likelihood up to a constant (the reference's L)
                let nll = -resp.sum_log_denominator + 1.5 * n * sigma2.ln();
                (resp.moments(&y, &x)?, Some(nll))
            }
        };
        let (b, tau) = m_step(&moments)?;
        linear = b;
        translation = tau;
        sigma2 = moments.residual(&linear) / (3.0 * moments.weight);
        iterations += 1;
        for (slot, p) in moved.iter_mut().zip(&y) {
            *slot = Point3::from(linear * p.coords + translation);
        }
        if sigma2 <= SIGMA2_FLOOR || !sigma2.is_finite() {
            if !sigma2.is_finite() {
                return Err(RegistrationError::Numerical("σ² became non-finite".into()));
            }
            sigma2 = SIGMA2_FLOOR;
            converged = true;
            break;
        }
        if let (Some(prev), Some(nll)) = (previous_nll, nll) {
            if ((nll - prev) / nll).abs() <= settings.tolerance {
                converged = true;
                break;
            }
        }
        previous_nll = nll;
    }
    tracing::debug!(method, iterations, clustered_iterations, "CPD finished");
    let (world_linear, world_translation) = norm.world(&linear, &translation);
    let transform = Transform::linear(affine_matrix(&world_linear, &world_translation));
    let tree = KdTree::new(target)?;
    let final_rmse_mm = rms_residual(&tree, source, &transform);
    Ok(Registration {
        transform,
        diagnostics: Diagnostics {
            method: method.to_string(),
            iterations,
            converged,
            final_sigma2: Some(sigma2 * norm.length() * norm.length()),
            final_rmse_mm: Some(final_rmse_mm),
            elapsed_s: start.elapsed().as_secs_f64(),
            source_points: source.len(),
            target_points: target.len(),
        },
    })
}

/// Both clouds binned into voxels of edge ≈ `fraction · σ` for one E-step.
///
/// While σ is large the Gaussian kernel hardly changes across such a cell, so
/// a cell's points act as one point of weight = their count at the centroid
/// (the first-order error cancels there; the relative error of a kernel sum
/// is about `½·s²·(d²/σ² − 3)/σ²` for member spread `s`, ≈ 1 % at d = 3σ with
/// the default fraction 0.25). The member scatter is added back into the
/// M-step's moments, so σ² is not biased low. This is the E-step of the
/// early, wide-σ iterations, which otherwise visit every pair; the final
/// iterations always run on the full clouds, so the optimum reached is the
/// exact algorithm's.
struct ClusteredClouds {
    target: VoxelClusters,
    source: VoxelClusters,
}

impl ClusteredClouds {
    fn new(
        target: &[Point3<f64>],
        source: &[Point3<f64>],
        linear: &Matrix3<f64>,
        sigma2: f64,
        fraction: f64,
    ) -> Self {
        let cell = fraction * sigma2.sqrt();
        // source cells are cut in the unmoved frame: shrink them by the map's
        // largest stretch so they are no larger than `cell` once moved
        let stretch = linear.singular_values().max().max(f64::MIN_POSITIVE);
        ClusteredClouds {
            target: voxel_clusters(target, cell),
            source: voxel_clusters(source, cell / stretch),
        }
    }

    /// Factor by which clustering cuts the number of kernel pairs.
    fn gain(&self, n: usize, m: usize) -> f64 {
        (n as f64 * m as f64) / (self.target.counts.len() as f64 * self.source.counts.len() as f64)
    }

    /// The moments CPD's M-step needs, from the cluster-level E-step.
    fn moments(
        &self,
        linear: &Matrix3<f64>,
        translation: &Vector3<f64>,
        sigma2: f64,
        outlier: f64,
        cancel: &CancelFlag,
    ) -> Result<WeightedMoments, RegistrationError> {
        let moved: Vec<Point3<f64>> = self
            .source
            .centroids
            .iter()
            .map(|p| Point3::from(linear * p.coords + translation))
            .collect();
        let mixture = GaussianMixture {
            centres: &moved,
            sigma2,
            weights: Some(&self.source.counts),
            outlier,
        };
        let resp = mixture.e_step_weighted(
            &self.target.centroids,
            Some(&self.target.counts),
            EStepMode::Exact,
            cancel,
        )?;
        let mut moments = resp.moments(&self.source.centroids, &self.target.centroids)?;
        // each member gets its cluster's posterior share: add the within-cell
        // scatter the centroids leave out
        for ((pt1, count), scatter) in resp
            .pt1
            .iter()
            .zip(&self.target.counts)
            .zip(&self.target.scatter)
        {
            moments.target_scatter += pt1 / count * scatter.trace();
        }
        for ((p1, count), scatter) in resp
            .p1
            .iter()
            .zip(&self.source.counts)
            .zip(&self.source.scatter)
        {
            moments.source_scatter += *scatter * (p1 / count);
        }
        Ok(moments)
    }
}
