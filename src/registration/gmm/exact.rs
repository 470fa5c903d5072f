//! [`EStepMode::Exact`](super::EStepMode::Exact): every component for every
//! target, the kernel row stored and summed in lanes so it vectorises.

use super::exp::exp_nonpositive_fused;
use super::lanes::lane_sum;
use super::{denominator_terms, GaussianMixture, Partial, Soa};
use nalgebra::Point3;

impl GaussianMixture<'_> {
    /// The exact sweep of one block of targets. On x86-64 CPUs with AVX2 and
    /// FMA (checked at run time) the same code is compiled for them: the
    /// kernel loop is 4 lanes wide instead of 2.
    pub(super) fn exact_block(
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
}
