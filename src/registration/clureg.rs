//! CluReg: correspondence-free non-rigid registration by fuzzy clustering
//! (Zhao, Jiang, Ma, Xin, Meng, Yan, CVPR 2024), after the authors' reference
//! implementation (`fuzzy_cluster_reg.m`, `INys.m`).
//!
//! The moved source points `t_j` are the centroids of a fuzzy clustering of
//! the target points `x_i`. Each round:
//!
//! - memberships `U_ij ∝ α_j exp(−|x_i − t_j|² / (σ²β))`, normalised over the
//!   centroids (β is the weight of the KL/entropy regulariser);
//!   cluster proportions `α_j = Σ_i U_ij / N`;
//! - displacement `T = Y + K W` with Tikhonov regularisation `λ/2·tr(WᵀKW)`,
//!   closed form `(λσ² I + diag(Uᵀ1) K) W = UᵀX − diag(Uᵀ1) Y`, solved through
//!   the low-rank `K ≈ QQᵀ` by Woodbury;
//! - `σ² = Σ_ij U_ij |x_i − t_j|² / (N·D)`;
//!
//! until the loss changes by less than `tolerance` (relative). `K` is the
//! ℓ1-induced Laplacian kernel `exp(−|y − y'|₁/θ)`; `Q` comes from the
//! clustering-improved Nyström method (Zhang & Kwok 2008): landmarks are
//! k-means centres of the source (5 Lloyd rounds), `Q = K_YC V Λ^{-1/2}`.
//! Both clouds are normalised separately (zero mean, unit RMS point norm) and
//! the source's centroid is moved onto the target's first, as the reference does.
//!
//! Where this differs from the reference, and why:
//! - The memberships go through the shared GMM E-step (streaming, never an
//!   N×M matrix; exact, or k-d-tree truncated once the kernel is narrow with a
//!   bounded relative error), instead of a dense N×M matrix.
//! - The reference adds 1e-10 to every `U_ij` before the updates; here only
//!   `α` is floored at 1e-10 (what keeps an empty cluster alive), which changes
//!   `Uᵀ1` by at most N·1e-10.
//! - The reference uses `ceil(0.3·M)` landmarks; the count here is also capped
//!   (`max_landmarks`, default 200), because the update costs O(M·c²) per
//!   round and 0.3·M = 900 landmarks for a 3k-point source is 2.4 GFLOP a
//!   round. Raise the cap for the reference's setting.
//! - The displacement is returned as a field evaluable anywhere: the Nyström
//!   extension `v(z) = K_zC V Λ^{-1/2} QᵀW`, which equals `QQᵀW` at the source
//!   points (the reference only returns the moved source points).
//! - Downsampling (default to 5000 points, voxel grid) stands in for the
//!   reference demo's `pcdownsample(..., 'gridAverage', 0.03)`.

use crate::cancel::CancelFlag;
use crate::pointcloud::KdTree;
use crate::registration::bcpd::downsample::{self, DownsampleMethod};
use crate::registration::bcpd::kernel_field::{Kernel, KernelExpansionField};
use crate::registration::checks::{invalid, rms_residual, validate_inputs};
use crate::registration::gmm::{EStepMode, GaussianMixture};
use crate::registration::normalise::{Normalisation, Spread};
use crate::registration::transform::affine_matrix;
use crate::registration::{Diagnostics, Registrar, Registration, RegistrationError, Transform};
use nalgebra::{DMatrix, Matrix3, Point3, Vector3};
use rand::seq::index::sample;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use std::time::Instant;

/// CluReg with its parameters (defaults are the reference implementation's).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CluReg {
    /// Displacement regularisation λ (> 0; default 0.1).
    pub lambda: f64,
    /// Entropy (KL) regularisation β of the memberships (> 0; default 0.5).
    pub beta: f64,
    /// Laplacian kernel width θ in normalised units (> 0; default 0.5).
    pub theta: f64,
    /// Nyström landmarks as a fraction of the source points (default 0.3).
    pub landmark_fraction: f64,
    /// Cap on the landmark count (default 200; see the module docs).
    pub max_landmarks: usize,
    /// Lloyd rounds of the landmark k-means (default 5).
    pub kmeans_iterations: usize,
    /// Stop when the loss changes by less than this fraction (default 1e-5).
    pub tolerance: f64,
    /// Iteration cap (default 50).
    pub max_iterations: usize,
    /// Points kept from each cloud; 0 = all (default 5000).
    pub downsample: usize,
    /// How the kept points are chosen (default voxel grid).
    pub downsample_method: DownsampleMethod,
    /// Truncate the membership sums with a k-d tree once the kernel's
    /// standard deviation `sqrt(σ²β/2)` is below this (normalised units;
    /// default 0.1; 0 = always exact).
    pub kdtree_sigma: f64,
    /// Seed of the landmark k-means initialisation and random downsampling (default 0).
    pub seed: u64,
}

impl Default for CluReg {
    fn default() -> Self {
        CluReg {
            lambda: 0.1,
            beta: 0.5,
            theta: 0.5,
            landmark_fraction: 0.3,
            max_landmarks: 200,
            kmeans_iterations: 5,
            tolerance: 1e-5,
            max_iterations: 50,
            downsample: 5000,
            downsample_method: DownsampleMethod::VoxelGrid,
            kdtree_sigma: 0.1,
            seed: 0,
        }
    }
}

/// Smallest σ² (normalised) the loop continues at, as the reference.
const MIN_SIGMA2: f64 = 1e-8;
/// Floor of the cluster proportions (the reference's `NEAR_0`).
const NEAR_ZERO: f64 = 1e-10;
/// Relative kernel value the truncated membership sums drop.
const TRUNCATION_EPSILON: f64 = 1e-12;
/// Eigenvalues of the landmark Gram matrix kept (as `INys.m`).
const EIGEN_FLOOR: f64 = 1e-6;

impl CluReg {
    fn validate(&self) -> Result<(), RegistrationError> {
        let positive = |x: f64| x.is_finite() && x > 0.0;
        if !positive(self.lambda) {
            return Err(invalid("lambda", "must be > 0"));
        }
        if !positive(self.beta) {
            return Err(invalid("beta", "must be > 0"));
        }
        if !positive(self.theta) {
            return Err(invalid("theta", "must be > 0"));
        }
        if !(self.landmark_fraction > 0.0 && self.landmark_fraction <= 1.0) {
            return Err(invalid("landmark_fraction", "must lie in (0, 1]"));
        }
        if self.max_landmarks == 0 {
            return Err(invalid("max_landmarks", "must be ≥ 1"));
        }
        if !positive(self.tolerance) {
            return Err(invalid("tolerance", "must be > 0"));
        }
        if self.max_iterations == 0 {
            return Err(invalid("max_iterations", "must be ≥ 1"));
        }
        if !(self.kdtree_sigma >= 0.0 && self.kdtree_sigma.is_finite()) {
            return Err(invalid("kdtree_sigma", "must be finite and ≥ 0"));
        }
        Ok(())
    }
}

/// `count` k-means centres of `points`: seeded random initialisation, then
/// `rounds` Lloyd iterations (an emptied cluster keeps its centre).
fn kmeans(points: &[Point3<f64>], count: usize, rounds: usize, seed: u64) -> Vec<Point3<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut idx = sample(&mut rng, points.len(), count.min(points.len())).into_vec();
    idx.sort_unstable();
    let mut centres: Vec<Point3<f64>> = idx.iter().map(|&i| points[i]).collect();
    for _ in 0..rounds {
        let Ok(tree) = KdTree::new(&centres) else {
            break;
        };
        let owner: Vec<usize> = points.par_iter().map(|p| tree.nearest(p).index).collect();
        let mut sums = vec![(Vector3::zeros(), 0usize); centres.len()];
        for (p, &o) in points.iter().zip(&owner) {
            sums[o].0 += p.coords;
            sums[o].1 += 1;
        }
        for (c, (s, n)) in centres.iter_mut().zip(sums) {
            if n > 0 {
                *c = Point3::from(s / n as f64);
            }
        }
    }
    centres
}

/// The clustering-improved Nyström factor `K ≈ QQᵀ` and its extension.
struct Nystrom {
    /// M×c factor.
    q: DMatrix<f64>,
    /// Landmarks.
    landmarks: Vec<Point3<f64>>,
    /// m×c matrix `V Λ^{-1/2}` mapping landmark kernels to factor rows.
    extension: DMatrix<f64>,
}

impl Nystrom {
    fn new(y: &[Point3<f64>], kernel: Kernel, landmarks: Vec<Point3<f64>>) -> Self {
        let m = landmarks.len();
        let w = DMatrix::from_fn(m, m, |a, b| kernel.eval(&landmarks[a], &landmarks[b]));
        let eig = w.symmetric_eigen();
        let kept: Vec<usize> = (0..m)
            .filter(|&k| eig.eigenvalues[k] > EIGEN_FLOOR)
            .collect();
        let extension = DMatrix::from_fn(m, kept.len(), |a, k| {
            eig.eigenvectors[(a, kept[k])] / eig.eigenvalues[kept[k]].sqrt()
        });
        let rows: Vec<Vec<f64>> = y
            .par_iter()
            .map(|p| landmarks.iter().map(|c| kernel.eval(p, c)).collect())
            .collect();
        let e = DMatrix::from_fn(y.len(), m, |i, a| rows[i][a]);
        Nystrom {
            q: e * &extension,
            landmarks,
            extension,
        }
    }
}

fn rows_to_matrix(r: &[Vector3<f64>]) -> DMatrix<f64> {
    DMatrix::from_fn(r.len(), 3, |i, d| r[i][d])
}

/// What the loop ends with, normalised frames.
struct Outcome {
    /// Coefficients `QᵀW` (c×3).
    qtw: DMatrix<f64>,
    sigma2: f64,
    iterations: usize,
    converged: bool,
}

impl CluReg {
    fn solve(
        &self,
        x: &[Point3<f64>],
        y: &[Point3<f64>],
        nys: &Nystrom,
        cancel: &CancelFlag,
    ) -> Result<Outcome, RegistrationError> {
        let (n, m) = (x.len(), y.len());
        let (nf, mf, dim) = (n as f64, m as f64, 3.0);
        let q = &nys.q;
        // products through the blocked GEMM (`tr_mul` is an unblocked loop)
        let qt = q.transpose();
        let c = q.ncols();
        let sum = |p: &[Point3<f64>]| p.iter().fold(Vector3::zeros(), |a, v| a + v.coords);
        let ss = |p: &[Point3<f64>]| p.iter().map(|v| v.coords.norm_squared()).sum::<f64>();
        let mut sigma2 = (nf * ss(y) + mf * ss(x) - 2.0 * sum(y).dot(&sum(x))) / (dim * mf * nf);
        let mut alpha = vec![1.0; m];
        let mut moved = y.to_vec();
        let mut qtw = DMatrix::zeros(c, 3);
        let mut loss = 1.0;
        let mut iterations = 0;
        let mut converged = false;
        while iterations < self.max_iterations && sigma2 > MIN_SIGMA2 {
            if cancel.is_cancelled() {
                return Err(RegistrationError::Cancelled);
            }
            iterations += 1;
            // memberships: a GMM over the centroids with 2σ_gmm² = σ²β
            let gmm_sigma2 = sigma2 * self.beta / 2.0;
            let mode = if gmm_sigma2.sqrt() < self.kdtree_sigma {
                EStepMode::Truncated {
                    epsilon: TRUNCATION_EPSILON,
                }
            } else {
                EStepMode::Exact
            };
            let r = GaussianMixture {
                centres: &moved,
                sigma2: gmm_sigma2,
                weights: Some(&alpha),
                outlier: 0.0,
            }
            .e_step(x, mode, cancel)?;
            let ut1: Vec<f64> = r.p1.iter().map(|v| v.max(NEAR_ZERO)).collect();
            // weighted squared distances with the centroids of this round
            let cross: f64 =
                r.px.iter()
                    .zip(&moved)
                    .map(|(px, t)| px.dot(&t.coords))
                    .sum();
            let st: f64 = ut1
                .iter()
                .zip(&moved)
                .map(|(w, t)| w * t.coords.norm_squared())
                .sum();
            let sx: f64 = r
                .pt1
                .iter()
                .zip(x)
                .map(|(w, p)| w * p.coords.norm_squared())
                .sum();
            let wdist = (sx + st - 2.0 * cross).abs();
            // KL(U‖α) = Σ U log U − N Σ α log α, with Σ U log U in closed form:
            // log U_ij = log α_j − d²_ij/(σ²β) − log den_i
            let h_u = ut1.iter().zip(&alpha).map(|(u, a)| u * a.ln()).sum::<f64>()
                - wdist / (sigma2 * self.beta)
                - r.sum_log_denominator;
            alpha = r.p1.iter().map(|u| u / nf + NEAR_ZERO).collect();
            let h_alpha = nf * alpha.iter().map(|a| a * a.ln()).sum::<f64>();
            let old_loss = loss;
            loss = wdist / sigma2
                + nf * dim * sigma2.ln()
                + self.lambda / 2.0 * qtw.norm_squared()
                + self.beta * (h_u - h_alpha);

            // displacement: W = (P − D Q A⁻¹ Qᵀ P)/(λσ²), A = λσ² I + Qᵀ D Q
            let ls = self.lambda * sigma2;
            let p_mat = rows_to_matrix(
                &r.px
                    .iter()
                    .zip(&ut1)
                    .zip(y)
                    .map(|((px, w), yj)| px - yj.coords * *w)
                    .collect::<Vec<_>>(),
            );
            let mut dq = q.clone();
            for (j, w) in ut1.iter().enumerate() {
                dq.row_mut(j).scale_mut(*w);
            }
            let mut a = &qt * &dq;
            for d in 0..c {
                a[(d, d)] += ls;
            }
            let chol = a.cholesky().ok_or_else(|| {
                RegistrationError::Numerical(
                    "the CluReg system is not positive definite; raise lambda".into(),
                )
            })?;
            let w = (&p_mat - dq * chol.solve(&(&qt * &p_mat))) / ls;
            qtw = &qt * &w;
            let disp = q * &qtw;
            for (j, t) in moved.iter_mut().enumerate() {
                *t = y[j] + Vector3::new(disp[(j, 0)], disp[(j, 1)], disp[(j, 2)]);
            }
            sigma2 = wdist / (nf * dim);
            if !sigma2.is_finite() {
                return Err(RegistrationError::Numerical(
                    "σ² became non-finite; check the input clouds".into(),
                ));
            }
            if ((loss - old_loss) / loss).abs() < self.tolerance {
                converged = true;
                break;
            }
        }
        Ok(Outcome {
            qtw,
            sigma2,
            iterations,
            converged,
        })
    }
}

impl Registrar for CluReg {
    fn name(&self) -> &'static str {
        "clureg"
    }

    fn check_params(&self) -> Result<(), RegistrationError> {
        self.validate()
    }

    fn register(
        &self,
        source: &[Point3<f64>],
        target: &[Point3<f64>],
        cancel: &CancelFlag,
    ) -> Result<Registration, RegistrationError> {
        let start = Instant::now();
        self.validate()?;
        validate_inputs(source, target, 4)?;
        // the reference scales by the RMS point norm
        let frame = |c: &[Point3<f64>], name: &str| {
            Normalisation::of(c, Spread::PointRms).ok_or_else(|| {
                RegistrationError::Degenerate(format!("the {name} cloud has no spatial spread"))
            })
        };
        let frame_y = frame(source, "source")?;
        let frame_x = frame(target, "target")?;
        let pick = |cloud: &[Point3<f64>], salt: u64| {
            downsample::downsample(
                cloud,
                self.downsample,
                self.downsample_method,
                self.seed ^ salt,
            )
        };
        let y0 = frame_y.forward_all(&pick(source, 1));
        let x = frame_x.forward_all(&pick(target, 2));
        // move the source centroid onto the target's (both ≈ 0 after
        // normalisation, not exactly after downsampling)
        let centroid = |c: &[Point3<f64>]| {
            c.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / c.len() as f64
        };
        let shift = centroid(&x) - centroid(&y0);
        let y: Vec<Point3<f64>> = y0.iter().map(|p| p + shift).collect();
        let kernel = Kernel::LaplacianL1 { theta: self.theta };
        let count = ((self.landmark_fraction * y.len() as f64).ceil() as usize)
            .clamp(1, self.max_landmarks.min(y.len()));
        let landmarks = kmeans(&y, count, self.kmeans_iterations, self.seed ^ 0x636c_7572);
        let nys = Nystrom::new(&y, kernel, landmarks);
        let out = self.solve(&x, &y, &nys, cancel)?;

        // field in the shifted normalised source frame: p̃ = (p − μ_y)/s_y + shift
        let field_frame = frame_y.centred_at(frame_y.centre - shift * frame_y.scale);
        let coefficients = &nys.extension * &out.qtw;
        let field = KernelExpansionField::new(
            "clureg",
            kernel,
            field_frame,
            nys.landmarks.clone(),
            (0..coefficients.nrows())
                .map(|k| {
                    Vector3::new(
                        coefficients[(k, 0)],
                        coefficients[(k, 1)],
                        coefficients[(k, 2)],
                    )
                })
                .collect(),
        );
        // p ↦ s_x·p̃ + μ_x after the displacement
        let ratio = frame_x.scale / frame_y.scale;
        let linear = Matrix3::identity() * ratio;
        let translation = frame_x.centre - linear * field_frame.centre;
        let transform = Transform::displacement(Arc::new(field))
            .then(Transform::linear(affine_matrix(&linear, &translation)));
        let target_tree =
            KdTree::new(target).map_err(|e| RegistrationError::Numerical(e.to_string()))?;
        Ok(Registration {
            diagnostics: Diagnostics {
                method: self.name().to_string(),
                iterations: out.iterations,
                converged: out.converged,
                final_sigma2: Some(out.sigma2 * frame_x.scale * frame_x.scale),
                final_rmse_mm: Some(rms_residual(&target_tree, source, &transform)),
                elapsed_s: start.elapsed().as_secs_f64(),
                source_points: y.len(),
                target_points: x.len(),
            },
            transform,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::bcpd::synthetic::{best_affine, correspondence_rmse, deformed_pair};

    #[test]
    fn clureg_reduces_true_correspondence_error_below_the_best_affine_fit() {
        let (source, target) = deformed_pair(1200, 400, 31);
        let reg = CluReg::default()
            .register(&source, &target, &CancelFlag::new())
            .unwrap();
        let affine = best_affine(&source);
        let affine_err = correspondence_rmse(&source, |p| affine.transform_point(p));
        let err = correspondence_rmse(&source, |p| reg.transform.apply(p));
        eprintln!(
            "clureg {err:.3} mm vs affine oracle {affine_err:.3} mm; {:?}",
            reg.diagnostics
        );
        assert!(err < affine_err, "clureg {err} vs affine {affine_err}");
    }

    #[test]
    fn clureg_field_reproduces_the_low_rank_displacement_at_the_source_points() {
        let (source, _) = deformed_pair(300, 0, 32);
        let kernel = Kernel::LaplacianL1 { theta: 0.5 };
        let frame = Normalisation::of(&source, Spread::CoordinateRms).unwrap();
        let y = frame.forward_all(&source);
        let nys = Nystrom::new(&y, kernel, kmeans(&y, 60, 5, 1));
        let w = DMatrix::from_fn(300, 3, |i, d| ((i * 7 + d * 3) % 11) as f64 * 0.01 - 0.05);
        let qtw = nys.q.tr_mul(&w);
        let disp = &nys.q * &qtw;
        let coefficients = &nys.extension * &qtw;
        let field = KernelExpansionField::new(
            "clureg",
            kernel,
            frame,
            nys.landmarks.clone(),
            (0..coefficients.nrows())
                .map(|k| {
                    Vector3::new(
                        coefficients[(k, 0)],
                        coefficients[(k, 1)],
                        coefficients[(k, 2)],
                    )
                })
                .collect(),
        );
        for (j, p) in y.iter().enumerate() {
            let v = field.displacement_normalised(p);
            let want = Vector3::new(disp[(j, 0)], disp[(j, 1)], disp[(j, 2)]);
            assert!((v - want).norm() < 1e-9, "{v} vs {want}");
        }
    }

    #[test]
    fn nystrom_factor_approximates_the_laplacian_gram_matrix() {
        let (source, _) = deformed_pair(200, 0, 33);
        let y = Normalisation::of(&source, Spread::CoordinateRms)
            .unwrap()
            .forward_all(&source);
        let kernel = Kernel::LaplacianL1 { theta: 0.5 };
        // every point a landmark: the factorisation is exact up to the eigenvalue floor
        let nys = Nystrom::new(&y, kernel, y.clone());
        let k = &nys.q * nys.q.transpose();
        let err = (0..200)
            .flat_map(|i| (0..200).map(move |j| (i, j)))
            .map(|(i, j)| (k[(i, j)] - kernel.eval(&y[i], &y[j])).abs())
            .fold(0.0, f64::max);
        assert!(err < 1e-4, "max error {err}");
    }

    #[test]
    fn clureg_is_deterministic_and_honours_cancellation() {
        let (source, target) = deformed_pair(300, 100, 34);
        let params = CluReg {
            max_iterations: 10,
            ..CluReg::default()
        };
        let a = params
            .register(&source, &target, &CancelFlag::new())
            .unwrap();
        let b = params
            .register(&source, &target, &CancelFlag::new())
            .unwrap();
        for p in &source {
            assert_eq!(a.transform.apply(p), b.transform.apply(p));
        }
        let cancel = CancelFlag::new();
        cancel.cancel();
        assert_eq!(
            params.register(&source, &target, &cancel).unwrap_err(),
            RegistrationError::Cancelled
        );
        assert!(matches!(
            CluReg {
                theta: 0.0,
                ..CluReg::default()
            }
            .register(&source, &target, &CancelFlag::new()),
            Err(RegistrationError::InvalidParameter { name: "theta", .. })
        ));
    }
}
