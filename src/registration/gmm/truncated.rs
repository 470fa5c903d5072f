//! [`EStepMode::Truncated`](super::EStepMode::Truncated) without a cache: a
//! k-d tree over the components per call, each target visiting only the
//! components whose kernel is within ε of its nearest one.

use super::exp::exp_nonpositive;
use super::{denominator_terms, GaussianMixture, Partial, Soa};
use crate::pointcloud::KdTree;
use crate::registration::RegistrationError;
use nalgebra::Point3;

impl GaussianMixture<'_> {
    pub(super) fn truncated_block(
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
    pub(super) fn accumulate_hits(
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
}

/// The truncation's relative kernel threshold ε must lie in (0, 1).
pub(super) fn check_epsilon(epsilon: f64) -> Result<(), RegistrationError> {
    if epsilon > 0.0 && epsilon < 1.0 {
        Ok(())
    } else {
        Err(RegistrationError::InvalidParameter {
            name: "kdtree_epsilon",
            reason: "must lie in (0, 1)".into(),
        })
    }
}
