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

mod tiled;
pub use tiled::Tiles;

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
            let pt1 = self.accumulate_hits(&mut partial, x, &mut hits, copies, g, &soa.a);
            partial.pt1.push(pt1);
        }
        partial
    }

    /// Adds one target's truncated kernel row (`hits`: component index and
    /// squared distance, overwritten with the kernel values); returns the
    /// target's `Pᵀ1` entry for the caller to place.
    fn accumulate_hits(
        &self,
        partial: &mut Partial,
        x: &Point3<f64>,
        hits: &mut [(usize, f64)],
        copies: f64,
        g: f64,
        weights: &[f64],
    ) -> f64 {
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
        partial.sum_log += copies * log;
        partial.pairs += hits.len() as u64;
        sum * inv
    }

    /// The truncated E-step ([`EStepMode::Truncated`]) with candidate pairs
    /// kept in `cache` between calls (a Verlet list): each target's list holds
    /// the components within the truncation radius plus a skin, so while the
    /// components have moved less than the skin and σ has not grown, the
    /// pairs within the current radius are all in it and no tree is queried;
    /// as σ shrinks the lists are narrowed during the sweep itself, which
    /// computes every listed distance anyway. The pairs summed are exactly
    /// those of the uncached mode; only their order (hence the last bits of
    /// the sums) differs. Pass the same cache for the same targets across an
    /// EM run.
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
        check_epsilon(epsilon)?;
        let m = self.centres.len();
        let weights = match self.weights {
            Some(w) => w.to_vec(),
            None => vec![1.0; m],
        };
        let cutoff2 = 2.0 * self.sigma2 * (1.0 / epsilon).ln();
        let optimistic = (cutoff2 + 2.0 * self.sigma2).sqrt();
        let (moved, narrow_to) =
            cache.prepare(self.centres, targets, epsilon, optimistic, cancel)?;
        let fallback_tree: std::sync::OnceLock<Result<KdTree, RegistrationError>> =
            std::sync::OnceLock::new();
        let g = self.inv_two_sigma2();
        let rule = ListedRule {
            sigma2: self.sigma2,
            cutoff2,
            optimistic2: optimistic * optimistic,
            moved,
            reach: cache.lists.reach,
            narrow_to2: narrow_to.map_or(f64::INFINITY, |r| r * r),
            inv_two_sigma2: g,
            outlier: self.outlier,
        };
        let partials: Vec<Result<Partial, RegistrationError>> = cache
            .lists
            .blocks_mut(targets)
            .into_par_iter()
            .map(|mut slots| {
                if cancel.is_cancelled() {
                    return Err(RegistrationError::Cancelled);
                }
                let block = slots.targets;
                let mut partial = Partial::new(m, block.len());
                let mut scratch = HitScratch::default();
                let mut isolated = Vec::new();
                listed_block(
                    &mut slots,
                    self.centres,
                    self.weights,
                    &rule,
                    &mut partial,
                    &mut scratch,
                    &mut isolated,
                );
                // isolated targets: the uncached rule, on a tree of the
                // current centres (built once, only if needed)
                let mut hits: Vec<(usize, f64)> = Vec::new();
                for i in isolated {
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
                    let x = &block[i];
                    let d2 = tree.nearest(x).distance_squared;
                    hits.clear();
                    tree.for_each_within_radius(x, (d2 + cutoff2).sqrt(), |n| {
                        hits.push((n.index, n.distance_squared));
                    });
                    partial.pt1[i] =
                        self.accumulate_hits(&mut partial, x, &mut hits, 1.0, g, &weights);
                }
                Ok(partial)
            })
            .collect();
        if let Some(reach) = narrow_to {
            cache.lists.anchor.clear();
            cache.lists.anchor.extend_from_slice(self.centres);
            cache.lists.reach = reach;
            cache.lists.pack();
        }
        merge_partials(m, targets.len(), partials)
    }
}

/// The truncation rule of one cached E-step (see
/// [`GaussianMixture::e_step_truncated_cached`]).
struct ListedRule {
    sigma2: f64,
    /// Squared distance beyond the nearest component past which kernels drop.
    cutoff2: f64,
    /// Squared radius used when a component lies within √2·σ.
    optimistic2: f64,
    /// Largest component move since the lists' anchor.
    moved: f64,
    /// The lists' reach around their anchor.
    reach: f64,
    /// Squared reach the lists are narrowed to around the current components
    /// (+∞: kept as they are).
    narrow_to2: f64,
    inv_two_sigma2: f64,
    outlier: f64,
}

/// Reused per-target buffers of [`listed_block`].
#[derive(Default)]
struct HitScratch {
    distance2: Vec<f64>,
    index: Vec<u32>,
    kernel: Vec<f64>,
}

wide_vector_dispatch!(
    /// One block of the cached truncated E-step: per target, the squared
    /// distances to its listed components (one gather each), the radius of
    /// the truncation rule, the pairs inside it kept without a branch (half
    /// the candidates are dropped, in no predictable pattern), their kernels
    /// and the sums; the list is narrowed in place to `narrow_to2`. Targets
    /// the lists cannot serve (no component near: the radius is relative to
    /// the nearest and may pass the lists' reach) are pushed, block-relative,
    /// onto `isolated`, with 0 in their `pt1` slot.
    fn listed_block(
        slots: &mut ListBlock<'_>,
        centres: &[Point3<f64>],
        weights: Option<&[f64]>,
        rule: &ListedRule,
        partial: &mut Partial,
        scratch: &mut HitScratch,
        isolated: &mut Vec<usize>,
    ) {
        let HitScratch {
            distance2,
            index,
            kernel,
        } = scratch;
        // plain slices: through the Vecs, every store would reload their
        // lengths (measured: the loops' hottest instructions)
        let p1 = partial.p1.as_mut_slice();
        let [px, py, pz] = &mut partial.px;
        let (px, py, pz) = (px.as_mut_slice(), py.as_mut_slice(), pz.as_mut_slice());
        for (i, x) in slots.targets.iter().enumerate() {
            let slot = slots.slot_mut(i);
            // gathered from the points themselves (one cache line each, not
            // three from coordinate arrays), in a loop kept in this copy
            distance2.resize(slot.len(), 0.0);
            let distance2 = distance2.as_mut_slice();
            for (d2, &j) in distance2.iter_mut().zip(slot.iter()) {
                let d = x - centres[j as usize];
                *d2 = d.x * d.x + d.y * d.y + d.z * d.z;
            }
            let nearest2 = lane_min(distance2);
            // the uncached rule's radius: relative to the nearest component
            // when none lies within √2·σ
            let radius2 = if nearest2 > 2.0 * rule.sigma2 {
                nearest2 + rule.cutoff2
            } else {
                rule.optimistic2
            };
            index.resize(slot.len(), 0);
            kernel.resize(slot.len(), 0.0);
            let (index, kernel) = (index.as_mut_slice(), kernel.as_mut_slice());
            let mut hits = 0;
            for (&j, &d2) in slot.iter().zip(distance2.iter()) {
                index[hits] = j;
                kernel[hits] = d2;
                hits += usize::from(d2 <= radius2);
            }
            if rule.narrow_to2 < f64::INFINITY {
                let mut kept = 0;
                for k in 0..slot.len() {
                    // kept ≤ k: no entry is overwritten before it is read
                    slot[kept] = slot[k];
                    kept += usize::from(distance2[k] <= rule.narrow_to2);
                }
                slots.set_len(i, kept);
            }
            // every component within the radius now was within radius +
            // moved of its anchor, so it is listed while that is ≤ reach
            if radius2.sqrt() + rule.moved > rule.reach {
                isolated.push(i);
                partial.pt1.push(0.0);
                continue;
            }
            let (index, kernel) = (&index[..hits], &mut kernel[..hits]);
            for k in kernel.iter_mut() {
                *k = exp_nonpositive_fused(-*k * rule.inv_two_sigma2);
            }
            if let Some(w) = weights {
                for (k, &j) in kernel.iter_mut().zip(index) {
                    *k *= w[j as usize];
                }
            }
            let sum: f64 = kernel.iter().sum();
            let (inv, log) = denominator_terms(sum + rule.outlier);
            for (&j, &k) in index.iter().zip(kernel.iter()) {
                let (j, p) = (j as usize, k * inv);
                p1[j] += p;
                px[j] += p * x.x;
                py[j] += p * x.y;
                pz[j] += p * x.z;
            }
            partial.pt1.push(sum * inv);
            partial.sum_log += log;
            partial.pairs += hits as u64;
        }
    }
);

/// The smallest value (+∞ for none), in four lanes so it vectorises.
#[inline(always)]
fn lane_min(values: &[f64]) -> f64 {
    lane_extreme(values, f64::INFINITY, |v, best| v < best)
}

/// The largest value (−∞ for none), as [`lane_min`].
#[inline(always)]
pub(crate) fn lane_max(values: &[f64]) -> f64 {
    lane_extreme(values, f64::NEG_INFINITY, |v, best| v > best)
}

/// The value `better` than every other (`start` for none), kept in four
/// lanes: a select per lane vectorises where a running `min`/`max` does not.
#[inline(always)]
fn lane_extreme(values: &[f64], start: f64, better: impl Fn(f64, f64) -> bool) -> f64 {
    let pick = |best: f64, v: f64| if better(v, best) { v } else { best };
    let mut lanes = [start; 4];
    let chunks = values.chunks_exact(4);
    let tail = chunks.remainder().iter().copied().fold(start, pick);
    for chunk in chunks {
        for (lane, &v) in lanes.iter_mut().zip(chunk) {
            *lane = pick(*lane, v);
        }
    }
    lanes.iter().copied().fold(tail, pick)
}

/// Candidate component lists per target, kept between truncated E-steps.
///
/// Built with radius `reach = (1 + skin) · r` for truncation radius `r`;
/// reused while `r + (largest component move since the build) ≤ reach` and
/// `r` has not shrunk below [`PAIR_CACHE_NARROW_AT`] of `reach` (stale lists
/// cost time); narrowed by filtering when the new reach fits in the old one,
/// rebuilt from a tree otherwise.
#[derive(Debug, Clone, Default)]
pub struct PairCache {
    lists: CandidateLists,
    epsilon: f64,
    /// How many times the lists were built from a tree.
    pub rebuilds: usize,
    /// How many times they were narrowed by filtering instead.
    pub narrowings: usize,
}

/// Extra radius of the cached lists, as a fraction of the truncation radius.
const PAIR_CACHE_SKIN: f64 = 0.3;

/// Lists are narrowed once the truncation radius falls below this fraction
/// of their reach (just built, it is `1 / (1 + skin)` ≈ 0.77). On a surface
/// the candidates per pair go as `(reach / r)²`, so this bounds them by
/// (1/0.7)² ≈ 2 where EM's σ creeps down over its last tens of iterations; cheap
/// narrowing is what lets the bound be this tight.
const PAIR_CACHE_NARROW_AT: f64 = 0.7;

impl PairCache {
    /// Makes the lists hold every pair within `radius` of the current
    /// `centres`, rebuilding them if they cannot; returns the largest
    /// component move since their anchor, and the reach to narrow them to
    /// in the coming sweep when they have grown stale.
    fn prepare(
        &mut self,
        centres: &[Point3<f64>],
        targets: &[Point3<f64>],
        epsilon: f64,
        radius: f64,
        cancel: &CancelFlag,
    ) -> Result<(f64, Option<f64>), RegistrationError> {
        let reach = radius * (1.0 + PAIR_CACHE_SKIN);
        if self.epsilon == epsilon {
            if let Some(moved) = self.lists.covers(centres, targets.len(), radius) {
                if radius >= PAIR_CACHE_NARROW_AT * self.lists.reach {
                    return Ok((moved, None));
                }
                // complete: every component within `reach` now was within
                // `reach + moved` of its anchor, hence listed
                if reach + moved <= self.lists.reach {
                    self.narrowings += 1;
                    return Ok((moved, Some(reach)));
                }
            }
        }
        self.lists.rebuild(centres, targets, reach, cancel)?;
        self.epsilon = epsilon;
        self.rebuilds += 1;
        Ok((0.0, None))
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
    /// Where each target's slot begins in `neighbours` (one more than targets).
    starts: Vec<usize>,
    /// How much of each slot is live (narrowing shortens lists in place).
    lens: Vec<u32>,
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
    /// [`RegistrationError::Numerical`] when a coordinate is not finite.
    pub(crate) fn rebuild(
        &mut self,
        centres: &[Point3<f64>],
        targets: &[Point3<f64>],
        reach: f64,
        cancel: &CancelFlag,
    ) -> Result<(), RegistrationError> {
        let grid = ComponentGrid::new(centres, reach)?;
        // per block: the lists end to end, and each one's length
        type BlockLists = (Vec<u32>, Vec<u32>);
        let lists: Vec<Result<BlockLists, RegistrationError>> = targets
            .par_chunks(TARGETS_PER_BLOCK)
            .map(|block| {
                if cancel.is_cancelled() {
                    return Err(RegistrationError::Cancelled);
                }
                let (mut found, mut lens) = (Vec::new(), Vec::with_capacity(block.len()));
                let mut scratch = Vec::new();
                for x in block {
                    let before = found.len();
                    grid.within(x, &mut found, &mut scratch);
                    // u32: far more entries than any list here
                    lens.push((found.len() - before) as u32);
                }
                Ok((found, lens))
            })
            .collect();
        self.starts.clear();
        self.lens.clear();
        self.neighbours.clear();
        self.starts.push(0);
        for block in lists {
            let (found, lens) = block?;
            self.neighbours.extend_from_slice(&found);
            for len in lens {
                let end = self.starts[self.starts.len() - 1] + len as usize;
                self.starts.push(end);
                self.lens.push(len);
            }
        }
        self.anchor = centres.to_vec();
        self.reach = reach;
        Ok(())
    }

    /// The components listed for `target`.
    pub(crate) fn candidates(&self, target: usize) -> &[u32] {
        let start = self.starts[target];
        &self.neighbours[start..start + self.lens[target] as usize]
    }

    /// Moves the live lists together, so a sweep reads one dense run
    /// instead of short lists scattered over the slots of a wider build
    /// (measured: 40 % slower sweeps after narrowing 6 M to 0.5 M entries).
    fn pack(&mut self) {
        let mut packed = 0;
        for t in 0..self.lens.len() {
            let (start, len) = (self.starts[t], self.lens[t] as usize);
            self.neighbours.copy_within(start..start + len, packed);
            self.starts[t] = packed;
            packed += len;
        }
        self.starts[self.lens.len()] = packed;
        self.neighbours.truncate(packed);
    }

    /// The lists cut into the blocks of [`target_blocks`], each with its
    /// targets and mutable slots, for a parallel sweep that narrows them.
    fn blocks_mut<'a>(&'a mut self, targets: &'a [Point3<f64>]) -> Vec<ListBlock<'a>> {
        let mut blocks = Vec::new();
        let mut neighbours = self.neighbours.as_mut_slice();
        let mut lens = self.lens.as_mut_slice();
        for (offset, block) in target_blocks(targets) {
            let (base, end) = (self.starts[offset], self.starts[offset + block.len()]);
            let (slots, rest) = std::mem::take(&mut neighbours).split_at_mut(end - base);
            neighbours = rest;
            let (block_lens, rest) = std::mem::take(&mut lens).split_at_mut(block.len());
            lens = rest;
            blocks.push(ListBlock {
                targets: block,
                starts: &self.starts[offset..=offset + block.len()],
                base,
                lens: block_lens,
                neighbours: slots,
            });
        }
        blocks
    }
}

/// One block of targets with its part of the [`CandidateLists`].
pub(crate) struct ListBlock<'a> {
    targets: &'a [Point3<f64>],
    /// The block's slot starts (absolute), one more than targets.
    starts: &'a [usize],
    /// Absolute index of `neighbours[0]`.
    base: usize,
    lens: &'a mut [u32],
    neighbours: &'a mut [u32],
}

impl ListBlock<'_> {
    /// The live list of the block's target `i`.
    #[inline(always)]
    fn slot_mut(&mut self, i: usize) -> &mut [u32] {
        let start = self.starts[i] - self.base;
        &mut self.neighbours[start..start + self.lens[i] as usize]
    }

    /// Shortens the list of target `i` to its first `len` entries.
    #[inline(always)]
    fn set_len(&mut self, i: usize, len: usize) {
        // u32: lists are no longer than their slot, itself from a u32 count
        self.lens[i] = len as u32;
    }
}

/// The components binned in a uniform grid of cells at least `reach` wide,
/// for [`CandidateLists::rebuild`]: a target's candidates lie in the 3 × 3
/// × 3 cells around its own, nine runs contiguous in memory (x varies
/// fastest), scanned four wide and kept without a branch. On a surface that
/// visits ≈ 9/π times the pairs kept, but at a fraction of a k-d tree
/// query's cost per pair (≈ 22 ns per listed pair through the tree).
struct ComponentGrid {
    /// The radius lists are built for.
    reach: f64,
    origin: Vector3<f64>,
    inv_cell: f64,
    dims: [usize; 3],
    /// Start of each cell's run in the sorted arrays (one more than cells).
    cell_starts: Vec<usize>,
    /// Component index of each sorted entry.
    order: Vec<u32>,
    /// Sorted coordinates, by axis.
    sorted: [Vec<f64>; 3],
}

/// At most this many grid cells per component: very small reaches give
/// wider cells (still correct, just more pairs visited) rather than a grid
/// mostly empty.
const GRID_CELLS_PER_COMPONENT: usize = 8;

impl ComponentGrid {
    fn new(centres: &[Point3<f64>], reach: f64) -> Result<Self, RegistrationError> {
        let (mut lo, mut hi) = (
            Vector3::repeat(f64::INFINITY),
            Vector3::repeat(f64::NEG_INFINITY),
        );
        for c in centres {
            lo = lo.inf(&c.coords);
            hi = hi.sup(&c.coords);
        }
        let extent = hi - lo;
        if !(extent.iter().all(|e| e.is_finite()) && reach.is_finite() && reach > 0.0) {
            return Err(RegistrationError::Numerical(
                "candidate lists need finite components and a positive reach".into(),
            ));
        }
        let max_cells = (GRID_CELLS_PER_COMPONENT * centres.len()).max(64) as f64;
        let mut cell = reach;
        // widen the cells until the grid fits (each step cuts the cells ≈ 3.4×)
        let cells_along = |cell: f64| extent.map(|e| (e / cell).floor() + 1.0);
        while cells_along(cell).product() > max_cells {
            cell *= 1.5;
        }
        let along = cells_along(cell);
        // each below max_cells, so the casts are exact
        let dims = [along.x as usize, along.y as usize, along.z as usize];
        let inv_cell = 1.0 / cell;
        let cell_of = |c: &Point3<f64>| {
            let i = |axis: usize| (((c[axis] - lo[axis]) * inv_cell) as usize).min(dims[axis] - 1);
            i(0) + dims[0] * (i(1) + dims[1] * i(2))
        };
        let total = dims[0] * dims[1] * dims[2];
        let mut cell_starts = vec![0usize; total + 1];
        let cells: Vec<usize> = centres.iter().map(cell_of).collect();
        for &c in &cells {
            cell_starts[c + 1] += 1;
        }
        for k in 0..total {
            cell_starts[k + 1] += cell_starts[k];
        }
        let mut next = cell_starts.clone();
        let mut order = vec![0u32; centres.len()];
        for (j, &c) in cells.iter().enumerate() {
            // u32: far more components than any cloud here
            order[next[c]] = j as u32;
            next[c] += 1;
        }
        let sorted =
            [0, 1, 2].map(|axis| order.iter().map(|&j| centres[j as usize][axis]).collect());
        Ok(ComponentGrid {
            reach,
            origin: lo,
            inv_cell,
            dims,
            cell_starts,
            order,
            sorted,
        })
    }

    /// Appends to `found` every component within the grid's reach of `x`;
    /// `distance2` is scratch.
    fn within(&self, x: &Point3<f64>, found: &mut Vec<u32>, distance2: &mut Vec<f64>) {
        let reach = self.reach;
        let reach2 = reach * reach;
        // the cells overlapping [x − reach, x + reach] on each axis
        let mut range = [(0usize, 0usize); 3];
        for (axis, r) in range.iter_mut().enumerate() {
            let lo = ((x[axis] - reach - self.origin[axis]) * self.inv_cell).floor();
            let hi = ((x[axis] + reach - self.origin[axis]) * self.inv_cell).floor();
            let top = (self.dims[axis] - 1) as f64;
            if hi < 0.0 || lo > top {
                return;
            }
            // clamped to the grid, so the casts are exact
            *r = (lo.max(0.0) as usize, hi.min(top) as usize);
        }
        let [xs, ys, zs] = &self.sorted;
        for iz in range[2].0..=range[2].1 {
            for iy in range[1].0..=range[1].1 {
                let row = self.dims[0] * (iy + self.dims[1] * iz);
                let start = self.cell_starts[row + range[0].0];
                let end = self.cell_starts[row + range[0].1 + 1];
                grid_run(
                    [x.x, x.y, x.z],
                    [&xs[start..end], &ys[start..end], &zs[start..end]],
                    &self.order[start..end],
                    reach2,
                    found,
                    distance2,
                );
            }
        }
    }
}

wide_vector_dispatch!(
    /// Appends the entries of one run of sorted components within
    /// `√reach2` of `x` to `found`.
    fn grid_run(
        x: [f64; 3],
        run: [&[f64]; 3],
        order: &[u32],
        reach2: f64,
        found: &mut Vec<u32>,
        distance2: &mut Vec<f64>,
    ) {
        let [rx, ry, rz] = run;
        distance2.clear();
        distance2.extend(rx.iter().zip(ry).zip(rz).map(|((&cx, &cy), &cz)| {
            let (dx, dy, dz) = (x[0] - cx, x[1] - cy, x[2] - cz);
            dx * dx + dy * dy + dz * dz
        }));
        let before = found.len();
        found.resize(before + order.len(), 0);
        let out = &mut found[before..];
        let mut kept = 0;
        for (&j, &d2) in order.iter().zip(distance2.iter()) {
            out[kept] = j;
            kept += usize::from(d2 <= reach2);
        }
        found.truncate(before + kept);
    }
);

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

/// The truncation's relative kernel threshold ε must lie in (0, 1).
fn check_epsilon(epsilon: f64) -> Result<(), RegistrationError> {
    if epsilon > 0.0 && epsilon < 1.0 {
        Ok(())
    } else {
        Err(RegistrationError::InvalidParameter {
            name: "kdtree_epsilon",
            reason: "must lie in (0, 1)".into(),
        })
    }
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

    pub(super) fn random_cloud(n: usize, seed: u64, spread: f64) -> Vec<Point3<f64>> {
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

    pub(super) fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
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
        assert!(cache.narrowings >= 1, "σ shrank, yet no list was narrowed");
    }

    /// The grid-built lists hold exactly the components within the reach,
    /// for reaches from a sliver of the spacing (the cell cap widens the
    /// cells) to the whole cloud, and for targets outside the grid's box.
    #[test]
    fn grid_built_lists_equal_brute_force_for_any_reach() {
        let centres = random_cloud(400, 21, 10.0);
        let mut targets = random_cloud(300, 22, 14.0);
        targets.push(Point3::new(100.0, 0.0, 0.0));
        let cancel = CancelFlag::new();
        for reach in [0.05, 0.7, 3.0, 40.0] {
            let mut lists = CandidateLists::default();
            lists.rebuild(&centres, &targets, reach, &cancel).unwrap();
            for (t, x) in targets.iter().enumerate() {
                let mut got: Vec<u32> = lists.candidates(t).to_vec();
                got.sort_unstable();
                let want: Vec<u32> = (0..centres.len() as u32)
                    .filter(|&j| (x - centres[j as usize]).norm() <= reach)
                    .collect();
                assert_eq!(got, want, "reach {reach}, target {t}");
            }
        }
    }

    /// Narrowing during a sweep keeps exactly the components within the new
    /// reach of where they are now, and packs the lists.
    #[test]
    fn narrowed_lists_equal_lists_built_afresh() {
        let targets = random_cloud(1200, 23, 15.0);
        let base = random_cloud(400, 24, 15.0);
        let cancel = CancelFlag::new();
        let mut cache = PairCache::default();
        let mut last = None;
        for (step, sigma2) in [1.0, 0.8, 0.6, 0.45, 0.34].iter().enumerate() {
            let shift = Vector3::new(0.02, 0.01, -0.02) * step as f64;
            let centres: Vec<Point3<f64>> = base.iter().map(|p| p + shift).collect();
            let g = GaussianMixture {
                centres: &centres,
                sigma2: *sigma2,
                weights: None,
                outlier: 1e-4,
            };
            g.e_step_truncated_cached(&targets, 1e-8, &mut cache, &cancel)
                .unwrap();
            last = Some(centres);
        }
        assert_eq!(cache.rebuilds, 1);
        assert!(cache.narrowings >= 2, "{}", cache.narrowings);
        let centres = last.unwrap();
        let mut fresh = CandidateLists::default();
        fresh
            .rebuild(&centres, &targets, cache.lists.reach, &cancel)
            .unwrap();
        for t in 0..targets.len() {
            let mut got = cache.lists.candidates(t).to_vec();
            let mut want = fresh.candidates(t).to_vec();
            got.sort_unstable();
            want.sort_unstable();
            assert_eq!(got, want, "target {t}");
        }
        assert_eq!(cache.lists.neighbours.len(), fresh.neighbours.len());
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
