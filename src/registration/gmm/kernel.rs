//! Gaussian kernel matrices (the Nyström blocks of BCPD), rows in parallel,
//! each row one vectorised loop.

use super::exp::exp_nonpositive_kernel;
use super::lanes::wide_vector_dispatch;
use nalgebra::Point3;
use rayon::prelude::*;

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
