//! The tiled sweep: the exact E-step's vectorised rows, over only the
//! component tiles near each target tile.
//!
//! While σ is a few millimetres the truncation radius (≈ 7σ for ε = 1e-10)
//! still holds a fifth to a half of all pairs: too many for per-pair lists
//! (a rebuild costs more than an exact sweep), yet most pairs are far. Both
//! clouds are cut once into tiles of a few nearby points; each sweep skips
//! every (target tile, component tile) pair whose bounding boxes lie farther
//! apart than the truncation radius, and runs the exact sweep's dense,
//! four-wide rows over the rest, gathered into one contiguous run per target
//! tile. Every pair within the radius is summed (and some beyond it), so the
//! result is at least as exact as [`EStepMode::Truncated`]'s; a target with
//! no component within √2·σ (whose radius is relative to its nearest
//! component) gets the full exact row.

use super::{
    check_epsilon, denominator_terms, exp_nonpositive_fused, lane_max, lane_sum, merge_partials,
    wide_vector_dispatch, GaussianMixture, Partial, RegistrationError, Responsibilities,
};
use crate::cancel::CancelFlag;
use nalgebra::{Point3, Vector3};
use rayon::prelude::*;

/// Points per tile. Smaller tiles skip more far pairs but gather more often;
/// 16 skips ≈ 50–75 % of the pairs at σ ≈ 3.6–5.2 mm on a 10k/3k heart
/// surface (32: 45–69 %).
pub(crate) const TILE_POINTS: usize = 16;

/// Target tiles per parallel task: fixed by the input size only, so sums are
/// combined in the same order for any thread count.
const TILES_PER_TASK: usize = 32;

/// A point set cut into spatially compact tiles of at most [`TILE_POINTS`]
/// points (median splits along the longest axis). Built once per EM run
/// for each cloud; the component tiles keep their grouping as the
/// components move (a linear map keeps near points near), only their boxes
/// are recomputed.
#[derive(Debug, Clone)]
pub struct Tiles {
    /// Point indices, tile by tile.
    order: Vec<u32>,
    /// Start of each tile in `order` (one more than tiles).
    starts: Vec<usize>,
}

impl Tiles {
    /// Tiles of `points`.
    pub fn new(points: &[Point3<f64>]) -> Self {
        // u32 indices: far more points than any cloud here
        let mut order: Vec<u32> = (0..points.len() as u32).collect();
        let mut starts = vec![0];
        split(points, &mut order, 0, &mut starts);
        Tiles { order, starts }
    }

    /// Number of tiles.
    fn len(&self) -> usize {
        self.starts.len() - 1
    }

    /// The point indices of tile `t`.
    fn tile(&self, t: usize) -> &[u32] {
        &self.order[self.starts[t]..self.starts[t + 1]]
    }

    /// Bounding box (low, high corners) of every tile of `points`.
    fn boxes(&self, points: &[Point3<f64>]) -> Vec<[Vector3<f64>; 2]> {
        (0..self.len())
            .map(|t| {
                let mut lo = Vector3::repeat(f64::INFINITY);
                let mut hi = Vector3::repeat(f64::NEG_INFINITY);
                for &i in self.tile(t) {
                    lo = lo.inf(&points[i as usize].coords);
                    hi = hi.sup(&points[i as usize].coords);
                }
                [lo, hi]
            })
            .collect()
    }
}

/// Recursive median split of `order[..]` (whose first entry is at `base`
/// of the whole order), appending each finished tile's end to `starts`.
fn split(points: &[Point3<f64>], order: &mut [u32], base: usize, starts: &mut Vec<usize>) {
    if order.len() <= TILE_POINTS {
        if !order.is_empty() {
            starts.push(base + order.len());
        }
        return;
    }
    let mut lo = Vector3::repeat(f64::INFINITY);
    let mut hi = Vector3::repeat(f64::NEG_INFINITY);
    for &i in order.iter() {
        lo = lo.inf(&points[i as usize].coords);
        hi = hi.sup(&points[i as usize].coords);
    }
    let axis = (hi - lo).imax();
    let half = order.len() / 2;
    order.select_nth_unstable_by(half, |&a, &b| {
        points[a as usize][axis].total_cmp(&points[b as usize][axis])
    });
    let (left, right) = order.split_at_mut(half);
    split(points, left, base, starts);
    split(points, right, base + half, starts);
}

/// Squared distance between two boxes (0 when they overlap).
fn box_gap2(a: &[Vector3<f64>; 2], b: &[Vector3<f64>; 2]) -> f64 {
    (0..3)
        .map(|k| {
            let gap = (a[0][k] - b[1][k]).max(b[0][k] - a[1][k]).max(0.0);
            gap * gap
        })
        .sum()
}

/// Components gathered for one target tile, by coordinate, with their
/// weights and original indices.
#[derive(Default)]
struct Gathered {
    x: Vec<f64>,
    y: Vec<f64>,
    z: Vec<f64>,
    a: Vec<f64>,
    index: Vec<u32>,
}

impl Gathered {
    fn clear(&mut self) {
        self.x.clear();
        self.y.clear();
        self.z.clear();
        self.a.clear();
        self.index.clear();
    }

    fn push(&mut self, c: &Point3<f64>, a: f64, j: u32) {
        self.x.push(c.x);
        self.y.push(c.y);
        self.z.push(c.z);
        self.a.push(a);
        self.index.push(j);
    }
}

/// What one row of kernels gives its target.
struct RowResult {
    /// `Σₘ kₘ`, weighted.
    sum: f64,
    /// Largest unweighted kernel: below e⁻¹ when no component is within √2·σ.
    peak: f64,
}

wide_vector_dispatch!(
    /// Unweighted kernels of `x` against the gathered components into
    /// `row`; their weighted sum and largest value.
    fn kernel_row(x: &Point3<f64>, c: &Gathered, g: f64, row: &mut [f64]) -> RowResult {
        for (((k, &cx), &cy), &cz) in row.iter_mut().zip(&c.x).zip(&c.y).zip(&c.z) {
            let (dx, dy, dz) = (x.x - cx, x.y - cy, x.z - cz);
            *k = exp_nonpositive_fused(-(dx * dx + dy * dy + dz * dz) * g);
        }
        let peak = lane_max(row);
        for (k, &a) in row.iter_mut().zip(&c.a) {
            *k *= a;
        }
        RowResult {
            sum: lane_sum(row),
            peak,
        }
    }
);

wide_vector_dispatch!(
    /// `acc += p · (1, x)` with `p = row · inv`, per component of the row
    /// (`acc` = `P1` and `PX` by coordinate).
    fn accumulate_row(row: &[f64], inv: f64, x: &Point3<f64>, acc: [&mut [f64]; 4]) {
        let [p1, px, py, pz] = acc;
        for ((((s, sx), sy), sz), &k) in p1
            .iter_mut()
            .zip(px.iter_mut())
            .zip(py.iter_mut())
            .zip(pz.iter_mut())
            .zip(row)
        {
            let p = k * inv;
            *s += p;
            *sx += p * x.x;
            *sy += p * x.y;
            *sz += p * x.z;
        }
    }
);

impl GaussianMixture<'_> {
    /// The E-step over the pairs of nearby tiles (see the module doc):
    /// every pair within the truncation radius of [`EStepMode::Truncated`]
    /// with this `epsilon` is summed exactly, and targets with no component
    /// within √2·σ get their full row. `target_tiles` must be tiles of
    /// `targets` and `component_tiles` of `self.centres` (any positions of
    /// the same points: only the grouping is used). Results are identical
    /// for any thread count.
    ///
    /// # Errors
    /// As [`Self::e_step`]; [`RegistrationError::InvalidParameter`] when
    /// `epsilon` is not in (0, 1) or the tiles do not match the clouds.
    ///
    /// [`EStepMode::Truncated`]: super::EStepMode::Truncated
    pub fn e_step_tiled(
        &self,
        targets: &[Point3<f64>],
        epsilon: f64,
        target_tiles: &Tiles,
        component_tiles: &Tiles,
        cancel: &CancelFlag,
    ) -> Result<Responsibilities, RegistrationError> {
        self.check(targets)?;
        check_epsilon(epsilon)?;
        let m = self.centres.len();
        if target_tiles.order.len() != targets.len() || component_tiles.order.len() != m {
            return Err(RegistrationError::InvalidParameter {
                name: "tiles",
                reason: "tiles were cut for other clouds".into(),
            });
        }
        let g = self.inv_two_sigma2();
        let radius2 = 2.0 * self.sigma2 * (1.0 / epsilon).ln() + 2.0 * self.sigma2;
        let weight = |j: usize| self.weights.map_or(1.0, |w| w[j]);
        let target_boxes = target_tiles.boxes(targets);
        let component_boxes = component_tiles.boxes(self.centres);
        // every component, for the full rows of isolated targets
        let mut all = Gathered::default();
        for (j, c) in self.centres.iter().enumerate() {
            // u32: far more components than any cloud here
            all.push(c, weight(j), j as u32);
        }
        let tasks: Vec<usize> = (0..target_tiles.len()).step_by(TILES_PER_TASK).collect();
        // each task's Pt1 entries in tile order, which is `target_tiles.order`
        let sums: Vec<Result<Partial, RegistrationError>> = tasks
            .par_iter()
            .map(|&first| {
                if cancel.is_cancelled() {
                    return Err(RegistrationError::Cancelled);
                }
                let mut sums = Partial::new(m, TILES_PER_TASK * TILE_POINTS);
                let mut near = Gathered::default();
                let mut acc: [Vec<f64>; 4] = Default::default();
                let mut row = Vec::new();
                let last = (first + TILES_PER_TASK).min(target_tiles.len());
                for (t, target_box) in target_boxes.iter().enumerate().take(last).skip(first) {
                    near.clear();
                    for (c, b) in component_boxes.iter().enumerate() {
                        if box_gap2(target_box, b) <= radius2 {
                            for &j in component_tiles.tile(c) {
                                near.push(&self.centres[j as usize], weight(j as usize), j);
                            }
                        }
                    }
                    for a in acc.iter_mut() {
                        a.clear();
                        a.resize(near.index.len(), 0.0);
                    }
                    for &n in target_tiles.tile(t) {
                        let x = &targets[n as usize];
                        row.resize(near.index.len(), 0.0);
                        let mut result = kernel_row(x, &near, g, &mut row);
                        let mut pairs = near.index.len();
                        let isolated = result.peak < (-1.0f64).exp();
                        if isolated {
                            row.resize(m, 0.0);
                            result = kernel_row(x, &all, g, &mut row);
                            pairs = m;
                        }
                        let (inv, log) = denominator_terms(result.sum + self.outlier);
                        // a full row is over every component in index order:
                        // straight into the task's sums
                        let target = if isolated {
                            let [px, py, pz] = &mut sums.px;
                            [&mut sums.p1[..], px, py, pz]
                        } else {
                            let [p1, px, py, pz] = &mut acc;
                            [&mut p1[..], px, py, pz]
                        };
                        accumulate_row(&row, inv, x, target);
                        sums.pt1.push(result.sum * inv);
                        sums.sum_log += log;
                        sums.pairs += pairs as u64;
                    }
                    for (k, &j) in near.index.iter().enumerate() {
                        let j = j as usize;
                        sums.p1[j] += acc[0][k];
                        sums.px[0][j] += acc[1][k];
                        sums.px[1][j] += acc[2][k];
                        sums.px[2][j] += acc[3][k];
                    }
                }
                Ok(sums)
            })
            .collect();
        let mut out = merge_partials(m, targets.len(), sums)?;
        let mut pt1 = vec![0.0; targets.len()];
        for (&n, &v) in target_tiles.order.iter().zip(&out.pt1) {
            pt1[n as usize] = v;
        }
        out.pt1 = pt1;
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::{max_abs_diff, random_cloud};
    use super::super::EStepMode;
    use super::*;

    fn tiled(g: &GaussianMixture, targets: &[Point3<f64>], epsilon: f64) -> Responsibilities {
        let (t, c) = (Tiles::new(targets), Tiles::new(g.centres));
        g.e_step_tiled(targets, epsilon, &t, &c, &CancelFlag::new())
            .unwrap()
    }

    #[test]
    fn tiles_hold_every_point_once_in_compact_groups() {
        let points = random_cloud(1000, 31, 20.0);
        let tiles = Tiles::new(&points);
        let mut seen = tiles.order.clone();
        seen.sort_unstable();
        assert_eq!(seen, (0..1000).collect::<Vec<u32>>());
        assert!((0..tiles.len()).all(|t| (1..=TILE_POINTS).contains(&tiles.tile(t).len())));
        // median splits: 1000 points → 64 tiles of 15–16
        assert_eq!(tiles.len(), 64);
        // compact: a tile's box is far smaller than the cloud's
        let widest = tiles
            .boxes(&points)
            .iter()
            .map(|[lo, hi]| (hi - lo).max())
            .fold(0.0, f64::max);
        assert!(widest < 25.0, "{widest}");
    }

    /// Weighted components, a far component and a target far from every
    /// component (its full row) included; the dropped pairs are below ε.
    #[test]
    fn tiled_sweep_equals_the_exact_one_within_its_epsilon() {
        // on a sphere of radius 60 mm, as the surfaces CPD registers
        let on_sphere = |p: Point3<f64>| Point3::from(p.coords.normalize() * 60.0);
        let mut centres: Vec<Point3<f64>> = random_cloud(2000, 32, 1.0)
            .into_iter()
            .map(on_sphere)
            .collect();
        centres.push(Point3::new(500.0, 0.0, 0.0));
        let mut targets: Vec<Point3<f64>> = random_cloud(3000, 33, 1.0)
            .into_iter()
            .map(on_sphere)
            .collect();
        // a tile of its own 30 mm off the surface: no component within
        // √2·σ nor within the truncation radius, kernels still far from
        // underflow; only their full rows give the exact shares
        targets.extend(
            random_cloud(20, 38, 1.0)
                .iter()
                .map(|p| p + Vector3::new(-90.0, 0.0, 0.0)),
        );
        let weights: Vec<f64> = (0..centres.len()).map(|j| 0.5 + (j % 4) as f64).collect();
        for (outlier, w) in [(0.0, None), (1e-3, Some(weights.as_slice()))] {
            let g = GaussianMixture {
                centres: &centres,
                sigma2: 9.0,
                weights: w,
                outlier,
            };
            let exact = g
                .e_step(&targets, EStepMode::Exact, &CancelFlag::new())
                .unwrap();
            let got = tiled(&g, &targets, 1e-12);
            assert!(
                got.pairs_evaluated < exact.pairs_evaluated / 4,
                "{}",
                got.pairs_evaluated
            );
            assert!(max_abs_diff(&got.p1, &exact.p1) < 1e-9);
            assert!(max_abs_diff(&got.pt1, &exact.pt1) < 1e-9);
            let px = |r: &Responsibilities| {
                r.px.iter()
                    .flat_map(|v| [v.x, v.y, v.z])
                    .collect::<Vec<f64>>()
            };
            assert!(max_abs_diff(&px(&got), &px(&exact)) < 1e-7);
            assert!((got.sum_log_denominator - exact.sum_log_denominator).abs() < 1e-6);
            assert!((got.total - exact.total).abs() < 1e-8);
            // with no outlier term the isolated targets' posteriors sum to 1
            if outlier == 0.0 {
                assert!(got.pt1[targets.len() - 20..]
                    .iter()
                    .all(|p| (p - 1.0).abs() < 1e-12));
            }
        }
    }

    #[test]
    fn tiled_sweep_is_identical_for_any_thread_count() {
        let centres = random_cloud(700, 34, 20.0);
        let targets = random_cloud(2500, 35, 20.0);
        let g = GaussianMixture {
            centres: &centres,
            sigma2: 2.0,
            weights: None,
            outlier: 1e-4,
        };
        let run = |threads| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| tiled(&g, &targets, 1e-10))
        };
        let (one, two) = (run(1), run(2));
        assert_eq!(one.p1, two.p1);
        assert_eq!(one.pt1, two.pt1);
        assert_eq!(one.px, two.px);
        assert_eq!(one.sum_log_denominator, two.sum_log_denominator);
    }

    #[test]
    fn tiles_of_other_clouds_are_refused() {
        let centres = random_cloud(50, 36, 5.0);
        let targets = random_cloud(60, 37, 5.0);
        let g = GaussianMixture {
            centres: &centres,
            sigma2: 1.0,
            weights: None,
            outlier: 0.0,
        };
        let wrong = Tiles::new(&targets[..40]);
        let err = g
            .e_step_tiled(
                &targets,
                1e-10,
                &wrong,
                &Tiles::new(&centres),
                &CancelFlag::new(),
            )
            .unwrap_err();
        assert!(matches!(
            err,
            RegistrationError::InvalidParameter { name: "tiles", .. }
        ));
    }
}
