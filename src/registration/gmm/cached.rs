//! The truncated E-step with its candidate pairs kept between calls
//! ([`PairCache`], Verlet lists per target), built from a uniform grid of
//! the components ([`ComponentGrid`]) and narrowed in place as σ shrinks.

use super::exp::exp_nonpositive_fused;
use super::lanes::{lane_min, wide_vector_dispatch};
use super::truncated::check_epsilon;
use super::{
    denominator_terms, merge_partials, target_blocks, GaussianMixture, Partial, Responsibilities,
    TARGETS_PER_BLOCK,
};
use crate::cancel::CancelFlag;
use crate::pointcloud::KdTree;
use crate::registration::RegistrationError;
use nalgebra::{Point3, Vector3};
use rayon::prelude::*;

impl GaussianMixture<'_> {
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

/// Candidate component lists per target, kept between truncated E-steps.
///
/// Built with radius `reach = (1 + skin) · r` for truncation radius `r`;
/// reused while `r + (largest component move since the build) ≤ reach` and
/// `r` has not shrunk below [`PAIR_CACHE_NARROW_AT`] of `reach` (stale lists
/// cost time); narrowed by filtering when the new reach fits in the old one,
/// rebuilt from a tree otherwise.
#[derive(Debug, Clone, Default)]
pub struct PairCache {
    pub(super) lists: CandidateLists,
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
    pub(super) neighbours: Vec<u32>,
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
