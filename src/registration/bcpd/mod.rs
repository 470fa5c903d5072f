//! BCPD and BCPD++: Bayesian coherent point drift (Hirose, TPAMI 2021) and its
//! acceleration by downsampling and Gaussian-process regression (Hirose, "Acceleration
//! of non-rigid point set registration with downsampling and Gaussian process
//! regression", TPAMI 2021).
//!
//! Model: the source point `y_m` moves to `T(y_m) = s R (y_m + v_m) + t`, where
//! `v` is a Gaussian-process displacement with kernel `exp(−|y−y'|²/(2β²))` and
//! strength `λ`; each target point is a mixture of the moved source points
//! (isotropic σ²) and a uniform outlier term of weight `ω`. Variational Bayes
//! alternates the matching posterior ([`estep`]), the displacement posterior
//! ([`prior`]), the mixing coefficients, the similarity `(s, R, t)` and σ².
//!
//! BCPD++ runs that loop on ~`downsample` points of each cloud and carries the
//! displacement to every other point by GP regression; the same regression is
//! the returned [`DisplacementField`](crate::registration::DisplacementField), so
//! landmarks and voxel grids go through exactly the map the points went through.
//!
//! Units: both clouds are first normalised separately to zero mean and unit RMS
//! coordinate spread (as Hirose's `bcpd -u e`; or both with the target's, see
//! [`BcpdNormalization`]), so `β`, `f`, `d·σ`, `e` and the tolerance are in
//! those normalised units; the returned transform is mm → mm:
//! a displacement stage (the field, in mm on the SPECT side) then one linear
//! stage `p ↦ σ_x·(s R (p − μ_y)/σ_y + t) + μ_x`.

pub mod downsample;
mod estep;
pub mod kernel_field;
mod prior;

pub use downsample::DownsampleMethod;
pub use kernel_field::{Kernel, KernelExpansionField};

use crate::cancel::CancelFlag;
use crate::pointcloud::KdTree;
use crate::registration::checks::{rms_residual, validate_inputs};
use crate::registration::normalise::{Normalisation, Spread};
use crate::registration::transform::affine_matrix;
use crate::registration::{Diagnostics, Registrar, Registration, RegistrationError, Transform};
use estep::{match_points, LocalPairs, NystromBuffers, Products};
use nalgebra::{Matrix3, Point3, Vector3};
use prior::Prior;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use std::time::Instant;

/// The BCPD / BCPD++ registrar with its parameters. Defaults are the run of the SPECT/CTA paper:
/// `w=0, β=2, λ=50, γ=10, J=300, K=70, f=0.3, downsample 5000, tol 1e-6, max 500`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Bcpd {
    /// Outlier weight ω ∈ [0, 1). Default 0.
    pub omega: f64,
    /// GP kernel width β (> 0) in normalised units (unit RMS spread). Default 2.
    pub beta: f64,
    /// Displacement stiffness λ (> 0); larger is smoother. Default 50.
    pub lambda: f64,
    /// Initial σ² is γ times the mean squared source–target distance (> 0). Default 10.
    pub gamma: f64,
    /// Dirichlet concentration κ of the mixing coefficients; `None` keeps them
    /// uniform (κ = ∞, Hirose's default). Default `None`.
    pub kappa: Option<f64>,
    /// J: Nyström landmarks for the matching step while σ ≥ `kdtree_sigma`, and
    /// landmarks for the Gram approximation; 0 = exact matching. Default 300.
    pub nystrom_samples: usize,
    /// K: rank of the Gram approximation `G ≈ QQᵀ`; 0 = full M×M Gram matrix. Default 70.
    pub rank: usize,
    /// f: normalised σ below which matching is truncated to k-d-tree balls; 0 = never. Default 0.3.
    pub kdtree_sigma: f64,
    /// d: ball radius in units of σ. Default 7 (Hirose's `-d`).
    pub kdtree_radius_scale: f64,
    /// e: ball radius cap in normalised units. Default 0.15 (Hirose's `-e`).
    pub kdtree_max_radius: f64,
    /// Points kept from each cloud (BCPD++ downsampling); 0 = all. Default 5000.
    pub downsample: usize,
    /// How the kept points are chosen. Default voxel grid.
    pub downsample_method: DownsampleMethod,
    /// Stop when the normalised σ changes by less than this. Default 1e-6.
    pub tolerance: f64,
    /// Iteration cap. Default 500.
    pub max_iterations: usize,
    /// Iterations run before the tolerance is checked. Default 30 (Hirose's `-N`).
    pub min_iterations: usize,
    /// Include the posterior covariance of `v` in the matching and σ² updates
    /// (Hirose's `-a`; off in his default, which the paper used). Default false.
    pub posterior_variance: bool,
    /// Seed of every random choice (downsampling, Nyström landmarks). Default 0.
    pub seed: u64,
    /// How the clouds are brought to unit scale before the loop. Default
    /// `separate` (Hirose's `-ue`).
    pub normalization: BcpdNormalization,
}

/// The normalised frames BCPD runs in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BcpdNormalization {
    /// Each cloud centred on its own centroid and scaled to unit RMS spread
    /// (Hirose's `-ue`): undoes a gross offset or size mismatch, but also
    /// discards an alignment the clouds already have.
    #[default]
    Separate,
    /// Both clouds with the target's centroid and scale: keeps the relative
    /// position and size they arrive with (after a coarse registration,
    /// which the separate frames would partly undo when the two surfaces
    /// cover different parts of the heart).
    Target,
}

impl Default for Bcpd {
    fn default() -> Self {
        Bcpd {
            omega: 0.0,
            beta: 2.0,
            lambda: 50.0,
            gamma: 10.0,
            kappa: None,
            nystrom_samples: 300,
            rank: 70,
            kdtree_sigma: 0.3,
            kdtree_radius_scale: 7.0,
            kdtree_max_radius: 0.15,
            downsample: 5000,
            downsample_method: DownsampleMethod::VoxelGrid,
            tolerance: 1e-6,
            max_iterations: 500,
            min_iterations: 30,
            posterior_variance: false,
            seed: 0,
            normalization: BcpdNormalization::Separate,
        }
    }
}

impl Bcpd {
    /// Plain BCPD: every acceleration off (exact matching, full Gram matrix, no
    /// downsampling). O(M³ + MN) per iteration: small clouds only.
    pub fn exact() -> Self {
        Bcpd {
            nystrom_samples: 0,
            rank: 0,
            kdtree_sigma: 0.0,
            downsample: 0,
            ..Bcpd::default()
        }
    }

    fn validate(&self) -> Result<(), RegistrationError> {
        let bad = |name: &'static str, reason: &str| {
            Err(RegistrationError::InvalidParameter {
                name,
                reason: reason.to_string(),
            })
        };
        let positive = |x: f64| x.is_finite() && x > 0.0;
        if !(0.0..1.0).contains(&self.omega) {
            return bad("omega", "must be in [0, 1)");
        }
        if !positive(self.beta) {
            return bad("beta", "must be a positive number");
        }
        if !positive(self.lambda) {
            return bad("lambda", "must be a positive number");
        }
        if !positive(self.gamma) {
            return bad("gamma", "must be a positive number");
        }
        if self.kappa.is_some_and(|k| !positive(k)) {
            return bad("kappa", "must be a positive number or null");
        }
        if !(self.kdtree_sigma.is_finite() && self.kdtree_sigma >= 0.0) {
            return bad("kdtree_sigma", "must be ≥ 0");
        }
        if !positive(self.kdtree_radius_scale) {
            return bad("kdtree_radius_scale", "must be a positive number");
        }
        if !positive(self.kdtree_max_radius) {
            return bad("kdtree_max_radius", "must be a positive number");
        }
        if !positive(self.tolerance) {
            return bad("tolerance", "must be a positive number");
        }
        if self.max_iterations == 0 {
            return bad("max_iterations", "must be ≥ 1");
        }
        Ok(())
    }
}

/// Smallest source/target cloud the model accepts.
const MIN_POINTS: usize = 4;
/// Floor of ν_m: a source point nobody matches keeps a finite GP weight.
const MIN_MATCHES: f64 = 1e-20;

/// Digamma ψ(x) for x > 0 (recurrence up to 10, then the asymptotic series).
fn digamma(mut x: f64) -> f64 {
    let mut acc = 0.0;
    while x < 10.0 {
        acc -= 1.0 / x;
        x += 1.0;
    }
    let f = 1.0 / (x * x);
    acc + x.ln()
        - 0.5 / x
        - f * (1.0 / 12.0 - f * (1.0 / 120.0 - f * (1.0 / 252.0 - f * (1.0 / 240.0 - f / 132.0))))
}

/// Volume of the axis-aligned bounding box (the outlier density's support).
fn bounding_volume(points: &[Point3<f64>]) -> f64 {
    let (lo, hi) = points.iter().fold(
        (
            Point3::new(f64::INFINITY, f64::INFINITY, f64::INFINITY),
            Point3::new(f64::NEG_INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY),
        ),
        |(lo, hi), p| (lo.inf(p), hi.sup(p)),
    );
    let e = hi - lo;
    (e.x * e.y * e.z).max(1e-12)
}

/// Rotation maximising `tr(Rᵀ S)` with det R = +1 (Umeyama's reflection fix).
fn best_rotation(s: &Matrix3<f64>) -> Matrix3<f64> {
    let svd = s.svd(true, true);
    let (u, vt) = (svd.u.expect("requested"), svd.v_t.expect("requested"));
    let mut d = Matrix3::identity();
    if (u * vt).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    u * d * vt
}

/// The state BCPD's loop ends with, in the normalised frames.
struct Solution {
    scale: f64,
    rotation: Matrix3<f64>,
    translation: Vector3<f64>,
    centres: Vec<Point3<f64>>,
    coefficients: Vec<Vector3<f64>>,
    /// Final moved (downsampled) source points ŷ.
    moved: Vec<Point3<f64>>,
    sigma2: f64,
    iterations: usize,
    converged: bool,
}

impl Bcpd {
    /// The variational loop on normalised clouds `x` (target) and `y` (source).
    fn solve(
        &self,
        x: &[Point3<f64>],
        y: &[Point3<f64>],
        cancel: &CancelFlag,
    ) -> Result<Solution, RegistrationError> {
        let p = self;
        let (n, m) = (x.len(), y.len());
        let dim = 3.0;
        let mut rng = ChaCha8Rng::seed_from_u64(p.seed ^ 0x6263_7064); // "bcpd"
        let prior = if p.rank == 0 {
            Prior::full(y, p.beta)
        } else {
            Prior::low_rank(y, p.beta, p.nystrom_samples, p.rank, &mut rng)
        };
        let volume = bounding_volume(x);
        let mut nystrom_buffers = NystromBuffers::default();
        let mut local_pairs = LocalPairs::default();

        let mut scale = 1.0;
        let mut rotation = Matrix3::identity();
        let mut translation = Vector3::zeros();
        let mut moved = y.to_vec();
        let mut alpha = vec![1.0 / m as f64; m];
        let mut variance = vec![0.0; m];
        let mean_x = x.iter().fold(Vector3::zeros(), |a, q| a + q.coords) / n as f64;
        let mean_y = y.iter().fold(Vector3::zeros(), |a, q| a + q.coords) / m as f64;
        let ssx: f64 = x.iter().map(|q| q.coords.norm_squared()).sum();
        let ssy: f64 = y.iter().map(|q| q.coords.norm_squared()).sum();
        // mean of |x_n − y_m|² over all pairs, in closed form
        let mean_sq = ssx / n as f64 + ssy / m as f64 - 2.0 * mean_x.dot(&mean_y);
        let mut sigma2 = p.gamma * mean_sq / dim;
        let mut last = None;
        let mut converged = false;
        let mut iterations = 0;

        for it in 0..p.max_iterations {
            if cancel.is_cancelled() {
                return Err(RegistrationError::Cancelled);
            }
            iterations = it + 1;
            let sigma = sigma2.sqrt();
            let c = if p.omega > 0.0 {
                (2.0 * std::f64::consts::PI * sigma2).powf(dim / 2.0) * p.omega
                    / (volume * (1.0 - p.omega))
            } else {
                0.0
            };
            let b: Vec<f64> = alpha
                .iter()
                .zip(&variance)
                .map(|(a, v)| a * (-dim / 2.0 * v * scale * scale / sigma2).exp())
                .collect();
            let products = if sigma < p.kdtree_sigma {
                Products::Local {
                    radius: (p.kdtree_radius_scale * sigma).min(p.kdtree_max_radius),
                    pairs: &mut local_pairs,
                }
            } else if p.nystrom_samples > 0 {
                Products::Nystrom {
                    samples: p.nystrom_samples,
                    rng: &mut rng,
                    buffers: &mut nystrom_buffers,
                }
            } else {
                Products::Exact
            };
            let mut matching = match_points(x, &moved, &b, sigma2, c, products, cancel)?;
            for nu in &mut matching.nu {
                *nu = nu.max(MIN_MATCHES);
            }
            let nu = &matching.nu;
            let n_hat: f64 = nu.iter().sum();
            let x_hat: Vec<Point3<f64>> = matching
                .px
                .iter()
                .zip(nu)
                .map(|(px, w)| Point3::from(px / *w))
                .collect();

            // displacement posterior
            let rt = rotation.transpose();
            let residual: Vec<Vector3<f64>> = x_hat
                .iter()
                .zip(y)
                .map(|(xh, ym)| rt * (xh.coords - translation) / scale - ym.coords)
                .collect();
            let update = prior.update(
                nu,
                &residual,
                p.lambda,
                sigma2 / (scale * scale),
                p.posterior_variance,
            )?;
            let u: Vec<Vector3<f64>> = y
                .iter()
                .zip(&update.v)
                .map(|(ym, v)| ym.coords + v)
                .collect();
            if let Some(var) = &update.variance {
                variance.clone_from(var);
            }
            let trace_var: f64 = dim * nu.iter().zip(&variance).map(|(w, v)| w * v).sum::<f64>();

            if let Some(kappa) = p.kappa {
                let norm = digamma(kappa * m as f64 + n_hat);
                for (a, w) in alpha.iter_mut().zip(nu) {
                    *a = (digamma(kappa + w) - norm).exp();
                }
            }

            // similarity
            let x_bar = matching.px.iter().fold(Vector3::zeros(), |a, v| a + v) / n_hat;
            let u_bar = u
                .iter()
                .zip(nu)
                .fold(Vector3::zeros(), |a, (ui, w)| a + ui * *w)
                / n_hat;
            let mut s_xu = Matrix3::zeros();
            let mut ss_u = 0.0;
            for ((xh, ui), w) in x_hat.iter().zip(&u).zip(nu) {
                let du = ui - u_bar;
                s_xu += (xh.coords - x_bar) * du.transpose() * *w;
                ss_u += w * du.norm_squared();
            }
            rotation = best_rotation(&s_xu);
            let c1 = rotation.component_mul(&s_xu).sum();
            scale = c1 / (ss_u + trace_var);
            if !(scale.is_finite() && scale > 0.0) {
                return Err(RegistrationError::Numerical(format!(
                    "the scale collapsed to {scale}; raise lambda or check the overlap"
                )));
            }
            translation = x_bar - scale * rotation * u_bar;
            for (mv, ui) in moved.iter_mut().zip(&u) {
                *mv = Point3::from(scale * (rotation * ui) + translation);
            }

            // residual variance
            let sx: f64 = x
                .iter()
                .zip(&matching.inlier)
                .map(|(xn, f)| f * xn.coords.norm_squared())
                .sum();
            let cross: f64 = matching
                .px
                .iter()
                .zip(&moved)
                .map(|(px, ym)| px.dot(&ym.coords))
                .sum();
            let sy: f64 = moved
                .iter()
                .zip(nu)
                .map(|(ym, w)| w * ym.coords.norm_squared())
                .sum();
            let new_sigma2 =
                ((sx - 2.0 * cross + sy + scale * scale * trace_var) / (n_hat * dim)).max(0.0);
            let (old, new) = (sigma2.sqrt(), new_sigma2.sqrt());
            // a perfect fit drives σ to 0; keep it representable
            sigma2 = new_sigma2.max(1e-16);
            if !sigma2.is_finite() {
                return Err(RegistrationError::Numerical(
                    "σ² became non-finite; check the input clouds".into(),
                ));
            }
            last = Some(update);
            if it + 1 >= p.min_iterations && (new < p.tolerance || (old - new).abs() < p.tolerance)
            {
                converged = true;
                break;
            }
        }
        let update = last.expect("max_iterations ≥ 1 runs the loop once");
        let (centres, coefficients) = prior.field_coefficients(y, &update);
        Ok(Solution {
            scale,
            rotation,
            translation,
            centres,
            coefficients,
            moved,
            sigma2,
            iterations,
            converged,
        })
    }
}

/// A registration with the points the loop itself moved (for checking the field).
#[cfg_attr(not(test), allow(dead_code))]
struct Detailed {
    registration: Registration,
    /// The downsampled source points (mm).
    used_source: Vec<Point3<f64>>,
    /// Where the loop moved them (mm).
    moved: Vec<Point3<f64>>,
}

impl Bcpd {
    fn run(
        &self,
        source: &[Point3<f64>],
        target: &[Point3<f64>],
        cancel: &CancelFlag,
    ) -> Result<Detailed, RegistrationError> {
        let start = Instant::now();
        let p = self;
        p.validate()?;
        validate_inputs(source, target, MIN_POINTS)?;
        let degenerate =
            |c: &str| RegistrationError::Degenerate(format!("the {c} cloud has no spatial spread"));
        let frame_x =
            Normalisation::of(target, Spread::CoordinateRms).ok_or_else(|| degenerate("target"))?;
        let frame_y = match p.normalization {
            BcpdNormalization::Separate => Normalisation::of(source, Spread::CoordinateRms)
                .ok_or_else(|| degenerate("source"))?,
            BcpdNormalization::Target => frame_x,
        };
        let pick = |cloud: &[Point3<f64>], salt: u64| {
            downsample::downsample(cloud, p.downsample, p.downsample_method, p.seed ^ salt)
        };
        let y = frame_y.forward_all(&pick(source, 1));
        let x = frame_x.forward_all(&pick(target, 2));
        let sol = self.solve(&x, &y, cancel)?;

        let field = KernelExpansionField::new(
            "bcpd++",
            Kernel::Gaussian { beta: p.beta },
            frame_y,
            sol.centres,
            sol.coefficients,
        );
        // p ↦ σ_x (s R (p − μ_y)/σ_y + t) + μ_x
        let a = sol.rotation * (frame_x.scale * sol.scale / frame_y.scale);
        let b = frame_x.scale * sol.translation + frame_x.centre - a * frame_y.centre;
        let transform =
            Transform::displacement(Arc::new(field)).then(Transform::linear(affine_matrix(&a, &b)));
        let target_tree =
            KdTree::new(target).map_err(|e| RegistrationError::Numerical(e.to_string()))?;
        let registration = Registration {
            diagnostics: Diagnostics {
                method: self.name().to_string(),
                iterations: sol.iterations,
                converged: sol.converged,
                final_sigma2: Some(sol.sigma2 * frame_x.scale * frame_x.scale),
                final_rmse_mm: Some(rms_residual(&target_tree, source, &transform)),
                elapsed_s: start.elapsed().as_secs_f64(),
                source_points: y.len(),
                target_points: x.len(),
            },
            transform,
        };
        Ok(Detailed {
            registration,
            used_source: y.iter().map(|q| frame_y.inverse(q)).collect(),
            moved: sol.moved.iter().map(|q| frame_x.inverse(q)).collect(),
        })
    }
}

impl Registrar for Bcpd {
    fn name(&self) -> &'static str {
        "bcpd++"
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
        self.run(source, target, cancel).map(|d| d.registration)
    }
}

#[cfg(test)]
pub(crate) mod synthetic;
#[cfg(test)]
mod tests;
