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

use super::procrustes::WeightedMoments;
use super::RegistrationError;
use crate::cancel::CancelFlag;
use crate::pointcloud::KdTree;
use nalgebra::{Matrix3, Point3, Vector3};
use rayon::prelude::*;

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
                if !(epsilon > 0.0 && epsilon < 1.0) {
                    return Err(RegistrationError::InvalidParameter {
                        name: "kdtree_epsilon",
                        reason: "must lie in (0, 1)".into(),
                    });
                }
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

    /// The exact sweep of one block of targets. On x86-64 CPUs with AVX2 and
    /// FMA (checked at run time) the same code is compiled for them: the
    /// kernel loop is 4 lanes wide instead of 2.
    fn exact_block(
        &self,
        block: &[Point3<f64>],
        multiplicity: Option<&[f64]>,
        soa: &Soa,
    ) -> Partial {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                // SAFETY: the CPU supports the features the function is compiled for.
                return unsafe { self.exact_block_avx2(block, multiplicity, soa) };
            }
        }
        self.exact_block_portable(block, multiplicity, soa)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn exact_block_avx2(
        &self,
        block: &[Point3<f64>],
        multiplicity: Option<&[f64]>,
        soa: &Soa,
    ) -> Partial {
        self.exact_block_portable(block, multiplicity, soa)
    }

    /// Loops written without a floating-point reduction in their bodies
    /// (a strict-order sum cannot be vectorised): the kernel row is stored,
    /// then summed in eight lanes.
    #[inline(always)]
    fn exact_block_portable(
        &self,
        block: &[Point3<f64>],
        multiplicity: Option<&[f64]>,
        soa: &Soa,
    ) -> Partial {
        let m = soa.x.len();
        let g = self.inv_two_sigma2();
        let mut partial = Partial::new(m, block.len());
        let mut row = vec![0.0; m];
        for (i, x) in block.iter().enumerate() {
            for ((((k, &cx), &cy), &cz), &a) in row
                .iter_mut()
                .zip(&soa.x)
                .zip(&soa.y)
                .zip(&soa.z)
                .zip(&soa.a)
            {
                let (dx, dy, dz) = (x.x - cx, x.y - cy, x.z - cz);
                *k = a * exp_nonpositive_fused(-(dx * dx + dy * dy + dz * dz) * g);
            }
            let kernel_sum = lane_sum(&row);
            let copies = multiplicity.map_or(1.0, |c| c[i]);
            let (inv, log) = denominator_terms(kernel_sum + self.outlier);
            let inv = inv * copies;
            let [px_all, py_all, pz_all] = &mut partial.px;
            for ((((p1, px), py), pz), &k) in partial
                .p1
                .iter_mut()
                .zip(px_all.iter_mut())
                .zip(py_all.iter_mut())
                .zip(pz_all.iter_mut())
                .zip(&row)
            {
                let p = k * inv;
                *p1 += p;
                *px += p * x.x;
                *py += p * x.y;
                *pz += p * x.z;
            }
            partial.pt1.push(kernel_sum * inv);
            partial.sum_log += copies * log;
        }
        partial.pairs = (block.len() * m) as u64;
        partial
    }

    fn truncated_block(
        &self,
        block: &[Point3<f64>],
        multiplicity: Option<&[f64]>,
        soa: &Soa,
        tree: &KdTree,
        cutoff2: f64,
    ) -> Partial {
        let m = soa.x.len();
        let g = self.inv_two_sigma2();
        let mut partial = Partial::new(m, block.len());
        let mut hits: Vec<(usize, f64)> = Vec::new();
        // First try a radius whose dropped kernels are below ε/e; that is
        // below ε times the nearest kernel whenever the nearest lies within
        // √2·σ (kernel ≥ 1/e), the usual case, and saves a nearest query.
        let optimistic = (cutoff2 + 2.0 * self.sigma2).sqrt();
        for (i, x) in block.iter().enumerate() {
            let copies = multiplicity.map_or(1.0, |c| c[i]);
            hits.clear();
            let mut nearest2 = f64::INFINITY;
            tree.for_each_within_radius(x, optimistic, |n| {
                nearest2 = nearest2.min(n.distance_squared);
                hits.push((n.index, n.distance_squared));
            });
            if nearest2 > 2.0 * self.sigma2 {
                // Far from every component: radius relative to the nearest one,
                // so each dropped kernel stays below ε times the nearest kernel.
                hits.clear();
                let d2 = tree.nearest(x).distance_squared;
                tree.for_each_within_radius(x, (d2 + cutoff2).sqrt(), |n| {
                    hits.push((n.index, n.distance_squared));
                });
            }
            self.accumulate_hits(&mut partial, x, &mut hits, copies, g, &soa.a);
        }
        partial
    }

    /// Adds one target's truncated kernel row (`hits`: component index and
    /// squared distance, overwritten with the kernel values).
    fn accumulate_hits(
        &self,
        partial: &mut Partial,
        x: &Point3<f64>,
        hits: &mut [(usize, f64)],
        copies: f64,
        g: f64,
        weights: &[f64],
    ) {
        let mut sum = 0.0;
        for h in hits.iter_mut() {
            h.1 = weights[h.0] * exp_nonpositive(-h.1 * g);
            sum += h.1;
        }
        let (inv, log) = denominator_terms(sum + self.outlier);
        let inv = inv * copies;
        for &(j, k) in hits.iter() {
            let p = k * inv;
            partial.p1[j] += p;
            partial.px[0][j] += p * x.x;
            partial.px[1][j] += p * x.y;
            partial.px[2][j] += p * x.z;
        }
        partial.pt1.push(sum * inv);
        partial.sum_log += copies * log;
        partial.pairs += hits.len() as u64;
    }

    /// The truncated E-step ([`EStepMode::Truncated`]) with candidate pairs
    /// kept in `cache` between calls (a Verlet list): each target's list holds
    /// the components within the truncation radius plus a skin, so while the
    /// components have moved less than the skin and σ has not grown, the
    /// pairs within the current radius are all in it and no tree is queried.
    /// The pairs summed are exactly those of the uncached mode; only their
    /// order (hence the last bits of the sums) differs. Pass the same cache
    /// for the same targets across an EM run.
    ///
    /// # Errors
    /// As [`Self::e_step`].
    pub fn e_step_truncated_cached(
        &self,
        targets: &[Point3<f64>],
        epsilon: f64,
        cache: &mut PairCache,
        cancel: &CancelFlag,
    ) -> Result<Responsibilities, RegistrationError> {
        self.check(targets)?;
        if !(epsilon > 0.0 && epsilon < 1.0) {
            return Err(RegistrationError::InvalidParameter {
                name: "kdtree_epsilon",
                reason: "must lie in (0, 1)".into(),
            });
        }
        let m = self.centres.len();
        let weights = match self.weights {
            Some(w) => w.to_vec(),
            None => vec![1.0; m],
        };
        let cutoff2 = 2.0 * self.sigma2 * (1.0 / epsilon).ln();
        let optimistic = (cutoff2 + 2.0 * self.sigma2).sqrt();
        let moved = match cache.covers(self.centres, targets.len(), epsilon, optimistic) {
            Some(moved) => moved,
            None => {
                cache.rebuild(self.centres, targets, epsilon, optimistic, cancel)?;
                0.0
            }
        };
        let fallback_tree: std::sync::OnceLock<Result<KdTree, RegistrationError>> =
            std::sync::OnceLock::new();
        let g = self.inv_two_sigma2();
        let optimistic2 = optimistic * optimistic;
        let cache = &*cache;
        let partials: Vec<Result<Partial, RegistrationError>> = target_blocks(targets)
            .par_iter()
            .map(|&(offset, block)| {
                if cancel.is_cancelled() {
                    return Err(RegistrationError::Cancelled);
                }
                let mut partial = Partial::new(m, block.len());
                let mut hits: Vec<(usize, f64)> = Vec::new();
                for (i, x) in block.iter().enumerate() {
                    hits.clear();
                    let candidates = cache.lists.candidates(offset + i);
                    // two cheap passes (nearest, then those within the radius)
                    // beat collecting every candidate: most lie outside
                    let nearest2 = candidates
                        .iter()
                        .map(|&j| (x - self.centres[j as usize]).norm_squared())
                        .fold(f64::INFINITY, f64::min);
                    // the uncached rule's radius: relative to the nearest
                    // component when none lies within √2·σ
                    let radius2 = if nearest2 > 2.0 * self.sigma2 {
                        nearest2 + cutoff2
                    } else {
                        optimistic2
                    };
                    // every component within the radius now was within
                    // radius + moved of its anchor, so it is in the list
                    // (and so is the nearest one) while that is ≤ reach
                    let complete = radius2.sqrt() + moved <= cache.lists.reach;
                    if complete {
                        for &j in candidates {
                            let d2 = (x - self.centres[j as usize]).norm_squared();
                            if d2 <= radius2 {
                                hits.push((j as usize, d2));
                            }
                        }
                    } else {
                        // isolated target: the uncached rule, on a tree of
                        // the current centres (built once, only if needed)
                        let tree = fallback_tree
                            .get_or_init(|| {
                                KdTree::new(self.centres).map_err(|e| {
                                    RegistrationError::Numerical(format!(
                                        "k-d tree over components: {e}"
                                    ))
                                })
                            })
                            .as_ref()
                            .map_err(Clone::clone)?;
                        let d2 = tree.nearest(x).distance_squared;
                        tree.for_each_within_radius(x, (d2 + cutoff2).sqrt(), |n| {
                            hits.push((n.index, n.distance_squared));
                        });
                    }
                    self.accumulate_hits(&mut partial, x, &mut hits, 1.0, g, &weights);
                }
                Ok(partial)
            })
            .collect();
        merge_partials(m, targets.len(), partials)
    }
}

/// Candidate component lists per target, kept between truncated E-steps.
///
/// Built with radius `reach = (1 + skin) · r` for truncation radius `r`;
/// reused while `r + (largest component move since the build) ≤ reach` and
/// `r` has not shrunk below half of `reach` (stale lists cost time).
#[derive(Debug, Clone, Default)]
pub struct PairCache {
    lists: CandidateLists,
    epsilon: f64,
    /// How many times the lists were (re)built.
    pub rebuilds: usize,
}

/// Extra radius of the cached lists, as a fraction of the truncation radius.
const PAIR_CACHE_SKIN: f64 = 0.3;

impl PairCache {
    /// The largest component move since the build when the lists still hold
    /// every pair within `radius`; `None` when they must be rebuilt.
    fn covers(
        &self,
        centres: &[Point3<f64>],
        targets: usize,
        epsilon: f64,
        radius: f64,
    ) -> Option<f64> {
        if self.epsilon != epsilon || radius < 0.5 * self.lists.reach {
            return None;
        }
        self.lists.covers(centres, targets, radius)
    }

    fn rebuild(
        &mut self,
        centres: &[Point3<f64>],
        targets: &[Point3<f64>],
        epsilon: f64,
        radius: f64,
        cancel: &CancelFlag,
    ) -> Result<(), RegistrationError> {
        self.lists
            .rebuild(centres, targets, radius * (1.0 + PAIR_CACHE_SKIN), cancel)?;
        self.epsilon = epsilon;
        self.rebuilds += 1;
        Ok(())
    }
}

/// Per target, the components within `reach` of it at the last build (a
/// Verlet list, grouped by target). Pairs within a radius `r` of the current
/// components are all listed while `r + (largest component move since the
/// build) ≤ reach`; CPD's and BCPD's truncated E-steps reuse one build over
/// the many final iterations in which the components barely move.
#[derive(Debug, Clone, Default)]
pub(crate) struct CandidateLists {
    anchor: Vec<Point3<f64>>,
    /// The radius the lists were built with.
    pub(crate) reach: f64,
    starts: Vec<usize>,
    neighbours: Vec<u32>,
}

impl CandidateLists {
    /// The largest component move since the build when the lists (built for
    /// `targets` targets and these components) still hold every pair within
    /// `radius`; `None` when they must be rebuilt.
    pub(crate) fn covers(
        &self,
        centres: &[Point3<f64>],
        targets: usize,
        radius: f64,
    ) -> Option<f64> {
        if self.anchor.len() != centres.len() || self.starts.len() != targets + 1 {
            return None;
        }
        let moved = self
            .anchor
            .iter()
            .zip(centres)
            .map(|(a, c)| (a - c).norm_squared())
            .fold(0.0, f64::max)
            .sqrt();
        (radius + moved <= self.reach).then_some(moved)
    }

    /// Lists every component within `reach` of each target.
    ///
    /// # Errors
    /// [`RegistrationError::Cancelled`] when `cancel` is raised;
    /// [`RegistrationError::Numerical`] when no k-d tree can be built.
    pub(crate) fn rebuild(
        &mut self,
        centres: &[Point3<f64>],
        targets: &[Point3<f64>],
        reach: f64,
        cancel: &CancelFlag,
    ) -> Result<(), RegistrationError> {
        let tree = KdTree::new(centres)
            .map_err(|e| RegistrationError::Numerical(format!("k-d tree over components: {e}")))?;
        let lists: Vec<Result<Vec<Vec<u32>>, RegistrationError>> = targets
            .par_chunks(TARGETS_PER_BLOCK)
            .map(|block| {
                if cancel.is_cancelled() {
                    return Err(RegistrationError::Cancelled);
                }
                Ok(block
                    .iter()
                    .map(|x| {
                        let mut list = Vec::new();
                        // u32 indices: far more components than any cloud here
                        tree.for_each_within_radius(x, reach, |n| list.push(n.index as u32));
                        list
                    })
                    .collect())
            })
            .collect();
        self.starts.clear();
        self.neighbours.clear();
        self.starts.push(0);
        for block in lists {
            for list in block? {
                self.neighbours.extend_from_slice(&list);
                self.starts.push(self.neighbours.len());
            }
        }
        self.anchor = centres.to_vec();
        self.reach = reach;
        Ok(())
    }

    /// The components listed for `target`.
    pub(crate) fn candidates(&self, target: usize) -> &[u32] {
        &self.neighbours[self.starts[target]..self.starts[target + 1]]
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

/// `Σ v` in eight interleaved partial sums (a vectorisable reduction; the
/// order is fixed by the length only, so results stay deterministic).
#[inline(always)]
fn lane_sum(values: &[f64]) -> f64 {
    let mut lanes = [0.0f64; 8];
    let chunks = values.chunks_exact(8);
    let tail: f64 = chunks.remainder().iter().sum();
    for chunk in chunks {
        for (lane, v) in lanes.iter_mut().zip(chunk) {
            *lane += v;
        }
    }
    lanes.iter().sum::<f64>() + tail
}

/// `eˣ` for `x ≤ 0`, written branch-free so the exact E-step's inner loop
/// vectorises (the libm call does not). Cody–Waite reduction by ln 2 and a
/// degree-12 Taylor polynomial on |r| ≤ ln2/2: relative error < 1e-15 on
/// [−708, 0]; exactly 0 below −708 (where eˣ < 3e-308).
#[inline(always)]
pub fn exp_nonpositive(x: f64) -> f64 {
    exp_nonpositive_taylor::<12, false>(x)
}

/// [`exp_nonpositive`] with the polynomial in fused multiply-adds, for loops
/// inside [`wide_vector_dispatch`] copies (one `vfmadd` per term there;
/// elsewhere each term is a correctly rounded libm `fma` call, slow but
/// giving the same bits, so results do not depend on the CPU).
#[inline(always)]
pub(crate) fn exp_nonpositive_fused(x: f64) -> f64 {
    exp_nonpositive_taylor::<12, true>(x)
}

/// `eˣ` for `x ≤ 0` to a relative error < 3e-10 (degree-8 polynomial, four
/// fewer multiply-adds than [`exp_nonpositive`], fused as in
/// [`exp_nonpositive_fused`]): for the Nyström kernel blocks, whose
/// approximation error is orders of magnitude larger.
#[inline(always)]
pub(crate) fn exp_nonpositive_kernel(x: f64) -> f64 {
    exp_nonpositive_taylor::<8, true>(x)
}

/// `1/k!` for k = 0..=12.
const INV_FACTORIAL: [f64; 13] = [
    1.0,
    1.0,
    0.5,
    1.0 / 6.0,
    1.0 / 24.0,
    1.0 / 120.0,
    1.0 / 720.0,
    1.0 / 5_040.0,
    1.0 / 40_320.0,
    1.0 / 362_880.0,
    1.0 / 3_628_800.0,
    1.0 / 39_916_800.0,
    1.0 / 479_001_600.0,
];

/// Cody–Waite reduction by ln 2, then the degree-`DEGREE` Taylor polynomial
/// of eʳ on |r| ≤ ln2/2 (relative error ≈ (ln2/2)^(DEGREE+1)/(DEGREE+1)!).
#[inline(always)]
fn exp_nonpositive_taylor<const DEGREE: usize, const FUSED: bool>(x: f64) -> f64 {
    const LOG2E: f64 = std::f64::consts::LOG2_E;
    const LN2_HI: f64 = 6.931_471_803_691_238e-1;
    const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;
    // 1.5·2⁵²: adding it rounds to an integer held in the low mantissa bits
    const SHIFTER: f64 = 6_755_399_441_055_744.0;
    let clamped = x.max(-708.0);
    let shifted = clamped * LOG2E + SHIFTER;
    let n = shifted - SHIFTER;
    let r = (clamped - n * LN2_HI) - n * LN2_LO;
    let mut p = INV_FACTORIAL[DEGREE];
    let mut k = DEGREE;
    while k > 0 {
        k -= 1;
        p = if FUSED {
            p.mul_add(r, INV_FACTORIAL[k])
        } else {
            p * r + INV_FACTORIAL[k]
        };
    }
    // 2ⁿ from the integer in `shifted`'s low bits (the shifter's bits fall off)
    let two_n = f64::from_bits(shifted.to_bits().wrapping_add(1023) << 52);
    let value = p * two_n;
    if x < -708.0 {
        0.0
    } else {
        value
    }
}

/// `Σ aᵢ bᵢ` in eight interleaved partial sums (vectorisable, deterministic).
#[inline(always)]
pub(crate) fn lane_dot(a: &[f64], b: &[f64]) -> f64 {
    let mut lanes = [0.0f64; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f64 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (xa, xb) in ca.zip(cb) {
        for ((lane, x), y) in lanes.iter_mut().zip(xa).zip(xb) {
            *lane += x * y;
        }
    }
    lanes.iter().sum::<f64>() + tail
}

/// Rows per parallel task of [`gaussian_kernel_matrix`].
const KERNEL_ROWS_PER_TASK: usize = 64;

/// The Gaussian kernel matrix `k_ij = exp(−|p_i − c_j|² · inv_two_sigma2)`,
/// row-major (`points.len()` rows of `centres.len()` values), rows computed
/// in parallel with a vectorised inner loop (AVX2+FMA when the CPU has them).
/// Nyström products are GEMV-sized, so filling this matrix is their cost.
pub(crate) fn gaussian_kernel_matrix(
    points: &[Point3<f64>],
    centres: &[Point3<f64>],
    inv_two_sigma2: f64,
) -> Vec<f64> {
    let mut out = Vec::new();
    gaussian_kernel_matrix_into(&mut out, points, centres, inv_two_sigma2);
    out
}

/// [`gaussian_kernel_matrix`] written into `out` (resized), so a loop can
/// reuse one allocation instead of faulting in fresh pages every iteration.
pub(crate) fn gaussian_kernel_matrix_into(
    out: &mut Vec<f64>,
    points: &[Point3<f64>],
    centres: &[Point3<f64>],
    inv_two_sigma2: f64,
) {
    let j = centres.len();
    let cx: Vec<f64> = centres.iter().map(|c| c.x).collect();
    let cy: Vec<f64> = centres.iter().map(|c| c.y).collect();
    let cz: Vec<f64> = centres.iter().map(|c| c.z).collect();
    // every entry is overwritten below
    out.resize(points.len() * j, 0.0);
    if j == 0 {
        return;
    }
    out.par_chunks_mut(KERNEL_ROWS_PER_TASK * j)
        .zip(points.par_chunks(KERNEL_ROWS_PER_TASK))
        .for_each(|(rows, pts)| kernel_rows(rows, pts, [&cx, &cy, &cz], inv_two_sigma2));
}

/// Defines `fn NAME(args)` that calls the `#[inline(always)]` function
/// `PORTABLE(args)` (or the body given, in the second form) from a copy
/// compiled for AVX2+FMA when the CPU has them,
/// so its loops are vectorised four doubles wide (the crate itself targets
/// baseline x86-64, SSE2 only); elsewhere it calls `PORTABLE` directly.
macro_rules! wide_vector_dispatch {
    ($(#[$meta:meta])* $vis:vis fn $name:ident => $portable:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)?) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                unsafe fn wide($($arg: $ty),*) $(-> $ret)? {
                    $portable($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    // SAFETY: the CPU supports the features `wide` is compiled for.
                    return unsafe { wide($($arg),*) };
                }
            }
            $portable($($arg),*)
        }
    };
    // the body given here: compiled once per copy, nothing else calls it
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            fn portable($($arg: $ty),*) $(-> $ret)? $body
            $crate::registration::gmm::wide_vector_dispatch!(
                fn dispatch => portable($($arg: $ty),*) $(-> $ret)?
            );
            dispatch($($arg),*)
        }
    };
}
pub(crate) use wide_vector_dispatch;

wide_vector_dispatch!(
    fn kernel_rows => kernel_rows_portable(rows: &mut [f64], points: &[Point3<f64>], c: [&[f64]; 3], g: f64)
);

/// The rows of [`gaussian_kernel_matrix`] for `points`, against centres given
/// by coordinate (`c = [x, y, z]`), into `rows`.
#[inline(always)]
pub(crate) fn kernel_rows_portable(
    rows: &mut [f64],
    points: &[Point3<f64>],
    c: [&[f64]; 3],
    g: f64,
) {
    let [cx, cy, cz] = c;
    for (row, p) in rows.chunks_exact_mut(cx.len()).zip(points) {
        for (((k, &x), &y), &z) in row.iter_mut().zip(cx).zip(cy).zip(cz) {
            let (dx, dy, dz) = (p.x - x, p.y - y, p.z - z);
            *k = exp_nonpositive_kernel(-(dx * dx + dy * dy + dz * dz) * g);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_cloud(n: usize, seed: u64, spread: f64) -> Vec<Point3<f64>> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                Point3::new(
                    rng.random_range(-spread..spread),
                    rng.random_range(-spread..spread),
                    rng.random_range(-spread..spread),
                )
            })
            .collect()
    }

    /// The textbook dense computation, as the oracle.
    fn dense(targets: &[Point3<f64>], g: &GaussianMixture) -> Responsibilities {
        let m = g.centres.len();
        let mut p1 = vec![0.0; m];
        let mut px = vec![Vector3::zeros(); m];
        let mut pt1 = Vec::new();
        let mut sum_log = 0.0;
        for x in targets {
            let k: Vec<f64> = g
                .centres
                .iter()
                .enumerate()
                .map(|(j, y)| {
                    g.weights.map_or(1.0, |w| w[j])
                        * (-(x - y).norm_squared() / (2.0 * g.sigma2)).exp()
                })
                .collect();
            let den: f64 = k.iter().sum::<f64>() + g.outlier;
            sum_log += den.ln();
            pt1.push(k.iter().sum::<f64>() / den);
            for j in 0..m {
                p1[j] += k[j] / den;
                px[j] += x.coords * (k[j] / den);
            }
        }
        Responsibilities {
            total: pt1.iter().sum(),
            p1,
            pt1,
            px,
            sum_log_denominator: sum_log,
            pairs_evaluated: (targets.len() * m) as u64,
        }
    }

    fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max)
    }

    #[test]
    fn fast_exp_matches_libm_on_its_domain() {
        let mut worst = 0.0f64;
        for i in 0..=200_000 {
            let x = -708.0 * i as f64 / 200_000.0;
            for value in [exp_nonpositive(x), exp_nonpositive_fused(x)] {
                worst = worst.max((value - x.exp()).abs() / x.exp());
            }
        }
        assert!(worst < 1e-15, "worst relative error {worst}");
        assert_eq!(exp_nonpositive_fused(-800.0), 0.0);
        assert_eq!(exp_nonpositive(-800.0), 0.0);
        assert_eq!(exp_nonpositive(0.0), 1.0);
    }

    #[test]
    fn kernel_exp_matches_libm_to_its_stated_error() {
        let mut worst = 0.0f64;
        for i in 0..=200_000 {
            let x = -708.0 * i as f64 / 200_000.0;
            let rel = (exp_nonpositive_kernel(x) - x.exp()).abs() / x.exp();
            worst = worst.max(rel);
        }
        assert!(worst < 3e-10, "worst relative error {worst}");
        assert_eq!(exp_nonpositive_kernel(-800.0), 0.0);
        assert_eq!(exp_nonpositive_kernel(0.0), 1.0);
    }

    #[test]
    fn kernel_matrix_equals_the_pairwise_formula() {
        let points = random_cloud(150, 8, 2.0);
        let centres = random_cloud(37, 9, 2.0);
        let g = 0.3;
        let k = gaussian_kernel_matrix(&points, &centres, g);
        assert_eq!(k.len(), 150 * 37);
        for (i, p) in points.iter().enumerate() {
            for (j, c) in centres.iter().enumerate() {
                let want = (-(p - c).norm_squared() * g).exp();
                assert!((k[i * 37 + j] - want).abs() <= 3e-10 * want, "{i} {j}");
            }
        }
        let a: Vec<f64> = (0..37).map(|i| i as f64 * 0.1 - 1.0).collect();
        let dot: f64 = a.iter().zip(&k[..37]).map(|(x, y)| x * y).sum();
        assert!((lane_dot(&a, &k[..37]) - dot).abs() < 1e-12);
    }

    #[test]
    fn exact_e_step_matches_dense_oracle() {
        let targets = random_cloud(1300, 1, 10.0);
        let centres = random_cloud(300, 2, 10.0);
        let weights: Vec<f64> = (0..300).map(|j| 0.5 + (j % 7) as f64 * 0.1).collect();
        let g = GaussianMixture {
            centres: &centres,
            sigma2: 4.0,
            weights: Some(&weights),
            outlier: 0.01,
        };
        let got = g
            .e_step(&targets, EStepMode::Exact, &CancelFlag::new())
            .unwrap();
        let want = dense(&targets, &g);
        assert!(max_abs_diff(&got.p1, &want.p1) < 1e-11);
        assert!(max_abs_diff(&got.pt1, &want.pt1) < 1e-12);
        let pxd = got
            .px
            .iter()
            .zip(&want.px)
            .map(|(a, b)| (a - b).norm())
            .fold(0.0, f64::max);
        assert!(pxd < 1e-10);
        assert!((got.sum_log_denominator - want.sum_log_denominator).abs() < 1e-9);
        assert!((got.total - want.total).abs() < 1e-9);
    }

    /// Stated tolerance: with ε = 1e-12 each target loses at most M·ε ≈ 1e-9
    /// of its denominator, so the sums agree to 1e-8 absolute.
    #[test]
    fn truncated_e_step_agrees_with_exact_within_tolerance() {
        let targets = random_cloud(2000, 3, 20.0);
        let mut centres = random_cloud(800, 4, 20.0);
        centres.push(Point3::new(500.0, 0.0, 0.0)); // a component far from everything
        let mut targets = targets;
        targets.push(Point3::new(-400.0, 0.0, 0.0)); // a target with no component near
        for outlier in [0.0, 1e-3] {
            let g = GaussianMixture {
                centres: &centres,
                sigma2: 1.5,
                weights: None,
                outlier,
            };
            let cancel = CancelFlag::new();
            let exact = g.e_step(&targets, EStepMode::Exact, &cancel).unwrap();
            let cut = g
                .e_step(&targets, EStepMode::Truncated { epsilon: 1e-12 }, &cancel)
                .unwrap();
            assert!(cut.pairs_evaluated < exact.pairs_evaluated / 10);
            assert!(max_abs_diff(&cut.p1, &exact.p1) < 1e-8);
            assert!(max_abs_diff(&cut.pt1, &exact.pt1) < 1e-8);
            assert!((cut.sum_log_denominator - exact.sum_log_denominator).abs() < 1e-6);
        }
    }

    /// The cached lists give the uncached truncated result while the
    /// components drift, σ shrinks, grows and shrinks again, with targets
    /// far from every component (the nearest-relative radius) included.
    #[test]
    fn cached_truncated_e_step_equals_uncached_as_components_move() {
        let mut targets = random_cloud(1500, 13, 20.0);
        targets.push(Point3::new(300.0, 0.0, 0.0));
        let base = random_cloud(500, 14, 20.0);
        let mut cache = PairCache::default();
        let cancel = CancelFlag::new();
        for (step, sigma2) in [2.0, 1.8, 1.5, 1.5, 1.4, 4.0, 3.9, 0.9].iter().enumerate() {
            let shift = Vector3::new(0.05, -0.03, 0.02) * step as f64;
            let centres: Vec<Point3<f64>> = base.iter().map(|p| p + shift).collect();
            let g = GaussianMixture {
                centres: &centres,
                sigma2: *sigma2,
                weights: None,
                outlier: 1e-4,
            };
            let want = g
                .e_step(&targets, EStepMode::Truncated { epsilon: 1e-8 }, &cancel)
                .unwrap();
            let got = g
                .e_step_truncated_cached(&targets, 1e-8, &mut cache, &cancel)
                .unwrap();
            assert_eq!(got.pairs_evaluated, want.pairs_evaluated, "step {step}");
            assert!(max_abs_diff(&got.p1, &want.p1) < 1e-12);
            assert!(max_abs_diff(&got.pt1, &want.pt1) < 1e-12);
            assert!((got.sum_log_denominator - want.sum_log_denominator).abs() < 1e-9);
        }
        assert!(
            cache.rebuilds >= 2 && cache.rebuilds < 7,
            "{}",
            cache.rebuilds
        );
    }

    /// A target of multiplicity c is c coincident targets, in both modes.
    #[test]
    fn weighted_targets_equal_repeated_targets() {
        let targets = random_cloud(700, 11, 10.0);
        let centres = random_cloud(200, 12, 10.0);
        let copies: Vec<f64> = (0..targets.len()).map(|i| (i % 3) as f64).collect();
        let repeated: Vec<Point3<f64>> = targets
            .iter()
            .zip(&copies)
            .flat_map(|(p, c)| std::iter::repeat_n(*p, *c as usize))
            .collect();
        let g = GaussianMixture {
            centres: &centres,
            sigma2: 3.0,
            weights: None,
            outlier: 1e-3,
        };
        let cancel = CancelFlag::new();
        for mode in [EStepMode::Exact, EStepMode::Truncated { epsilon: 1e-12 }] {
            let weighted = g
                .e_step_weighted(&targets, Some(&copies), mode, &cancel)
                .unwrap();
            let plain = g.e_step(&repeated, mode, &cancel).unwrap();
            assert!(max_abs_diff(&weighted.p1, &plain.p1) < 1e-9);
            assert!((weighted.total - plain.total).abs() < 1e-8);
            assert!((weighted.sum_log_denominator - plain.sum_log_denominator).abs() < 1e-7);
            let a = weighted.moments(&centres, &targets).unwrap();
            let b = plain.moments(&centres, &repeated).unwrap();
            assert!((a.cross - b.cross).norm() < 1e-7);
            assert!((a.target_scatter - b.target_scatter).abs() < 1e-7);
        }
        assert!(g
            .e_step_weighted(&targets, Some(&copies[1..]), EStepMode::Exact, &cancel)
            .is_err());
    }

    #[test]
    fn soft_moments_match_explicit_pair_weights() {
        let targets = random_cloud(60, 8, 5.0);
        let centres = random_cloud(25, 9, 5.0);
        let g = GaussianMixture {
            centres: &centres,
            sigma2: 3.0,
            weights: None,
            outlier: 0.05,
        };
        let r = g
            .e_step(&targets, EStepMode::Exact, &CancelFlag::new())
            .unwrap();
        // the same statistics from all N·M pairs with explicit weights pₘₙ
        let (mut src, mut dst, mut w) = (Vec::new(), Vec::new(), Vec::new());
        for x in &targets {
            let k: Vec<f64> = centres
                .iter()
                .map(|y| (-(x - y).norm_squared() / 6.0).exp())
                .collect();
            let den = k.iter().sum::<f64>() + 0.05;
            for (y, kv) in centres.iter().zip(&k) {
                src.push(*y);
                dst.push(*x);
                w.push(kv / den);
            }
        }
        let want = WeightedMoments::from_pairs(&src, &dst, Some(&w)).unwrap();
        let got = r.moments(&centres, &targets).unwrap();
        assert!((got.weight - want.weight).abs() < 1e-10);
        assert!((got.cross - want.cross).norm() < 1e-9);
        assert!((got.source_scatter - want.source_scatter).norm() < 1e-9);
        assert!((got.target_scatter - want.target_scatter).abs() < 1e-9);
        assert!((got.source_mean - want.source_mean).norm() < 1e-10);
        assert!((got.target_mean - want.target_mean).norm() < 1e-10);
    }

    #[test]
    fn e_step_is_identical_across_thread_counts() {
        let targets = random_cloud(3000, 5, 10.0);
        let centres = random_cloud(500, 6, 10.0);
        let g = GaussianMixture {
            centres: &centres,
            sigma2: 2.0,
            weights: None,
            outlier: 0.1,
        };
        let run = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| {
                    g.e_step(&targets, EStepMode::Exact, &CancelFlag::new())
                        .unwrap()
                })
        };
        assert_eq!(run(1), run(2));
    }

    #[test]
    fn e_step_rejects_bad_variance_and_honours_cancellation() {
        let pts = random_cloud(10, 7, 1.0);
        let mut g = GaussianMixture {
            centres: &pts,
            sigma2: 0.0,
            weights: None,
            outlier: 0.0,
        };
        let cancel = CancelFlag::new();
        assert!(matches!(
            g.e_step(&pts, EStepMode::Exact, &cancel),
            Err(RegistrationError::Numerical(_))
        ));
        g.sigma2 = 1.0;
        cancel.cancel();
        assert_eq!(
            g.e_step(&pts, EStepMode::Exact, &cancel),
            Err(RegistrationError::Cancelled)
        );
    }
}
