//! The Gaussian-mixture E-step shared by CPD (rigid, affine) and BCPD.
//!
//! Targets `xₙ` (N points) are explained by isotropic Gaussians centred on the
//! moved source points `yₘ` (M components) with common variance σ², optional
//! per-component weights `aₘ`, and a uniform outlier term. The posterior of
//! component m for target n is
//!
//! ```text
//! pₘₙ = kₘₙ / (Σₖ kₖₙ + c),   kₘₙ = aₘ · exp(−|xₙ − yₘ|² / 2σ²)
//! ```
//!
//! where the caller supplies the outlier constant `c` in kernel units
//! (CPD: `c = (2πσ²)^{D/2} · w/(1−w) · M/N`). Only the sums the M-steps need
//! are returned — `P1 = P·1`, `Pt1 = Pᵀ·1`, `PX = P·X` and `Σ ln(den)` —
//! computed by streaming over targets, so no N×M matrix is ever held.
//!
//! Two evaluation modes: [`EStepMode::Exact`] (every pair, blocked over
//! targets with rayon) and [`EStepMode::Truncated`] (a k-d tree over the
//! components visits only pairs whose kernel is within a factor ε of the
//! target's nearest component, cheap once σ is small).
//!
//! Files, by E-step kind: [`exact`] (every pair, SIMD dispatched),
//! [`truncated`] (k-d tree per call), [`cached`] (the truncated pairs kept in
//! Verlet lists across calls, [`PairCache`]), [`tiled`] ([`Tiles`]); the
//! numerics they share: [`exp`] (branch-free `eˣ`), [`lanes`] (vectorisable
//! sums and the AVX2 dispatch) and [`kernel`] (Gaussian kernel matrices).

use super::procrustes::WeightedMoments;
use super::RegistrationError;
use crate::cancel::CancelFlag;
use crate::pointcloud::KdTree;
use nalgebra::{Matrix3, Point3, Vector3};
use rayon::prelude::*;

mod cached;
mod exact;
mod exp;
mod kernel;
mod lanes;
#[cfg(test)]
mod tests;
mod tiled;
mod truncated;

pub(crate) use cached::CandidateLists;
pub use cached::PairCache;
pub use exp::exp_nonpositive;
pub(crate) use exp::exp_nonpositive_fused;
pub(crate) use kernel::{
    gaussian_kernel_matrix, gaussian_kernel_matrix_into, kernel_rows_portable,
};
pub(crate) use lanes::{lane_dot, lane_max, lane_sum, wide_vector_dispatch};
pub use tiled::Tiles;
use truncated::check_epsilon;

/// A mixture of isotropic Gaussians with a shared variance plus an outlier term.
#[derive(Debug, Clone, Copy)]
pub struct GaussianMixture<'a> {
    /// Component centres `yₘ` (the moved source).
    pub centres: &'a [Point3<f64>],
    /// Shared variance σ² (> 0).
    pub sigma2: f64,
    /// Per-component weights `aₘ ≥ 0` (all 1 when `None`); BCPD folds its
    /// mixing proportions and variance correction in here.
    pub weights: Option<&'a [f64]>,
    /// Outlier constant `c ≥ 0` added to every denominator (kernel units).
    pub outlier: f64,
}

/// How the E-step visits pairs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum EStepMode {
    /// Every (target, component) pair.
    Exact,
    /// Only pairs whose unweighted kernel is at least `epsilon` times that of
    /// the target's nearest component: radius `r² = d²ₙₑₐᵣ + 2σ² ln(1/ε)`.
    /// Each target therefore loses at most `M·ε·(max aₘ / a_nearest)` of its
    /// denominator, isolated targets included.
    Truncated {
        /// Relative kernel value below which a pair is dropped (0 < ε < 1).
        epsilon: f64,
    },
}

/// The E-step's sufficient statistics.
#[derive(Debug, Clone, PartialEq)]
pub struct Responsibilities {
    /// `P1ₘ = Σₙ pₘₙ` (length M).
    pub p1: Vec<f64>,
    /// `Pt1ₙ = Σₘ pₘₙ` (length N).
    pub pt1: Vec<f64>,
    /// `PXₘ = Σₙ pₘₙ xₙ` (length M).
    pub px: Vec<Vector3<f64>>,
    /// `Np = Σₘₙ pₘₙ`.
    pub total: f64,
    /// `Σₙ ln(Σₘ kₘₙ + c)`; CPD's negative log-likelihood is
    /// `−this + (N·D/2)·ln σ²` up to a constant.
    pub sum_log_denominator: f64,
    /// Pairs evaluated (N·M for the exact mode), for diagnostics.
    pub pairs_evaluated: u64,
}

impl Responsibilities {
    /// The weighted moments of the soft correspondences `Σₘₙ pₘₙ (yₘ, xₙ)`
    /// with `yₘ = sources[m]` (the *unmoved* source, as the CPD M-steps
    /// need) and `xₙ = targets[n]`.
    ///
    /// # Errors
    /// [`RegistrationError::Degenerate`] when `Np` is zero (every target was
    /// explained by the outlier term); [`RegistrationError::InvalidParameter`]
    /// when the lengths do not match this E-step.
    pub fn moments(
        &self,
        sources: &[Point3<f64>],
        targets: &[Point3<f64>],
    ) -> Result<WeightedMoments, RegistrationError> {
        if sources.len() != self.p1.len() || targets.len() != self.pt1.len() {
            return Err(RegistrationError::InvalidParameter {
                name: "responsibilities",
                reason: "point counts differ from the E-step's".into(),
            });
        }
        let np = self.total;
        if np.is_nan() || np <= f64::MIN_POSITIVE {
            return Err(RegistrationError::Degenerate(
                "every target point was assigned to the outlier term; lower w".into(),
            ));
        }
        let mut source_mean = Vector3::zeros();
        for (p, y) in self.p1.iter().zip(sources) {
            source_mean += *p * y.coords;
        }
        source_mean /= np;
        let mut target_mean = Vector3::zeros();
        for (p, x) in self.pt1.iter().zip(targets) {
            target_mean += *p * x.coords;
        }
        target_mean /= np;
        let mut cross = Matrix3::zeros();
        let mut source_scatter = Matrix3::zeros();
        for ((p, px), y) in self.p1.iter().zip(&self.px).zip(sources) {
            let d = y.coords - source_mean;
            cross += (px - *p * target_mean) * d.transpose();
            source_scatter += (*p * d) * d.transpose();
        }
        let target_scatter = self
            .pt1
            .iter()
            .zip(targets)
            .map(|(p, x)| p * (x.coords - target_mean).norm_squared())
            .sum();
        Ok(WeightedMoments {
            weight: np,
            source_mean,
            target_mean,
            cross,
            source_scatter,
            target_scatter,
        })
    }
}

/// Targets per block of the exact/truncated sweeps. Blocks are fixed by the
/// input size only, and partial sums are combined in block order, so results
/// are bitwise identical for any thread count.
const TARGETS_PER_BLOCK: usize = 512;

/// Component data laid out for a vectorisable inner loop.
struct Soa {
    x: Vec<f64>,
    y: Vec<f64>,
    z: Vec<f64>,
    a: Vec<f64>,
}

/// Per-block partial sums.
struct Partial {
    p1: Vec<f64>,
    /// `PX` by coordinate (x, y, z), so the dense update vectorises.
    px: [Vec<f64>; 3],
    pt1: Vec<f64>,
    sum_log: f64,
    pairs: u64,
}

impl GaussianMixture<'_> {
    fn check(&self, targets: &[Point3<f64>]) -> Result<(), RegistrationError> {
        if self.centres.is_empty() || targets.is_empty() {
            return Err(RegistrationError::Degenerate(
                "the E-step needs at least one target and one component".into(),
            ));
        }
        if !(self.sigma2 > 0.0 && self.sigma2.is_finite()) {
            return Err(RegistrationError::Numerical(format!(
                "GMM variance σ² = {} is not positive and finite",
                self.sigma2
            )));
        }
        if !(self.outlier >= 0.0 && self.outlier.is_finite()) {
            return Err(RegistrationError::InvalidParameter {
                name: "w",
                reason: "the outlier term must be finite and non-negative".into(),
            });
        }
        if let Some(w) = self.weights {
            if w.len() != self.centres.len() || w.iter().any(|a| !(*a >= 0.0 && a.is_finite())) {
                return Err(RegistrationError::InvalidParameter {
                    name: "component weights",
                    reason: "one finite non-negative weight per component".into(),
                });
            }
        }
        Ok(())
    }

    /// Runs the E-step for `targets`.
    ///
    /// # Errors
    /// [`RegistrationError::Cancelled`] when `cancel` is raised (polled per
    /// block); [`RegistrationError::Numerical`] for a non-positive σ²;
    /// [`RegistrationError::InvalidParameter`] for bad weights or outlier term;
    /// [`RegistrationError::Degenerate`] for empty inputs.
    pub fn e_step(
        &self,
        targets: &[Point3<f64>],
        mode: EStepMode,
        cancel: &CancelFlag,
    ) -> Result<Responsibilities, RegistrationError> {
        self.e_step_weighted(targets, None, mode, cancel)
    }

    /// [`Self::e_step`] with a multiplicity `cₙ ≥ 0` per target: target n
    /// counts as `cₙ` coincident targets, so `P1`, `PX`, `Pt1`, `Np` and
    /// `Σ ln(den)` are those of the expanded set, with `Pt1ₙ` the summed
    /// posterior of all `cₙ` copies (CPD's clustered E-step feeds voxel
    /// cluster centroids with their member counts through here).
    ///
    /// # Errors
    /// As [`Self::e_step`]; [`RegistrationError::InvalidParameter`] when the
    /// multiplicities are not one finite non-negative value per target.
    pub fn e_step_weighted(
        &self,
        targets: &[Point3<f64>],
        target_weights: Option<&[f64]>,
        mode: EStepMode,
        cancel: &CancelFlag,
    ) -> Result<Responsibilities, RegistrationError> {
        self.check(targets)?;
        if let Some(c) = target_weights {
            if c.len() != targets.len() || c.iter().any(|v| !(*v >= 0.0 && v.is_finite())) {
                return Err(RegistrationError::InvalidParameter {
                    name: "target multiplicities",
                    reason: "one finite non-negative multiplicity per target".into(),
                });
            }
        }
        let m = self.centres.len();
        let soa = Soa {
            x: self.centres.iter().map(|p| p.x).collect(),
            y: self.centres.iter().map(|p| p.y).collect(),
            z: self.centres.iter().map(|p| p.z).collect(),
            a: match self.weights {
                Some(w) => w.to_vec(),
                None => vec![1.0; m],
            },
        };
        let tree = match mode {
            EStepMode::Exact => None,
            EStepMode::Truncated { epsilon } => {
                check_epsilon(epsilon)?;
                let tree = KdTree::new(self.centres).map_err(|e| {
                    RegistrationError::Numerical(format!("k-d tree over components: {e}"))
                })?;
                Some((tree, 2.0 * self.sigma2 * (1.0 / epsilon).ln()))
            }
        };
        let partials: Vec<Result<Partial, RegistrationError>> = target_blocks(targets)
            .par_iter()
            .map(|&(offset, block)| {
                if cancel.is_cancelled() {
                    return Err(RegistrationError::Cancelled);
                }
                let multiplicity = target_weights.map(|c| &c[offset..offset + block.len()]);
                Ok(match &tree {
                    None => self.exact_block(block, multiplicity, &soa),
                    Some((tree, cutoff2)) => {
                        self.truncated_block(block, multiplicity, &soa, tree, *cutoff2)
                    }
                })
            })
            .collect();
        merge_partials(m, targets.len(), partials)
    }

    fn inv_two_sigma2(&self) -> f64 {
        0.5 / self.sigma2
    }
}

/// The targets cut into fixed blocks, each with the index of its first target.
fn target_blocks(targets: &[Point3<f64>]) -> Vec<(usize, &[Point3<f64>])> {
    targets
        .chunks(TARGETS_PER_BLOCK)
        .enumerate()
        .map(|(i, b)| (i * TARGETS_PER_BLOCK, b))
        .collect()
}

/// Combines per-block partial sums in block order (deterministic for any
/// thread count).
fn merge_partials(
    m: usize,
    n: usize,
    partials: Vec<Result<Partial, RegistrationError>>,
) -> Result<Responsibilities, RegistrationError> {
    let mut out = Responsibilities {
        p1: vec![0.0; m],
        pt1: Vec::with_capacity(n),
        px: vec![Vector3::zeros(); m],
        total: 0.0,
        sum_log_denominator: 0.0,
        pairs_evaluated: 0,
    };
    for partial in partials {
        let partial = partial?;
        for (acc, v) in out.p1.iter_mut().zip(&partial.p1) {
            *acc += v;
        }
        for (j, acc) in out.px.iter_mut().enumerate() {
            *acc += Vector3::new(partial.px[0][j], partial.px[1][j], partial.px[2][j]);
        }
        out.pt1.extend_from_slice(&partial.pt1);
        out.sum_log_denominator += partial.sum_log;
        out.pairs_evaluated += partial.pairs;
    }
    out.total = out.pt1.iter().sum();
    Ok(out)
}

/// `1/den` and `ln den`, with a zero denominator (every kernel underflowed
/// and no outlier term) treated as a target explained by nothing.
fn denominator_terms(den: f64) -> (f64, f64) {
    if den > 0.0 {
        (1.0 / den, den.ln())
    } else {
        (0.0, f64::MIN_POSITIVE.ln())
    }
}

impl Partial {
    fn new(m: usize, n: usize) -> Self {
        Partial {
            p1: vec![0.0; m],
            px: [vec![0.0; m], vec![0.0; m], vec![0.0; m]],
            pt1: Vec::with_capacity(n),
            sum_log: 0.0,
            pairs: 0,
        }
    }
}
