//! BCPD's Gaussian-process prior on the displacement and the update of `v`.
//!
//! The prior is `v ~ N(0, G/λ)` with `G_mm' = exp(−|y_m − y_m'|²/(2β²))`.
//! Given matches `ν_m`, targets `r_m = T⁻¹(x̂_m) − y_m` and `cc = λσ²/s²`, the
//! posterior mean is `v = G W` with `W = (G + cc·diag(1/ν))⁻¹ r`, and the
//! posterior covariance is `Σ = (λG⁻¹ + (s²/σ²)diag(ν))⁻¹` (its diagonal is
//! `σ_m²`). `W` is also the GP-regression weight vector that interpolates `v`
//! to any point: `v(z) = Σ_m g(z, y_m) W_m`.
//!
//! Two representations: the full M×M matrix (exact, O(M³) per update) and the
//! Nyström low-rank form `G ≈ Q Qᵀ` built from `J` landmarks of the source and
//! truncated to the top `K` eigenpairs, updated through the Woodbury identity in
//! O(MK²). The low-rank form extends to a new point `z` by Nyström's formula
//! `q(z) = g(z, Z) U_K Λ_K^{-1/2}`, which reproduces `Q`'s rows at the source
//! points, so the field evaluated there equals the displacement applied.

use crate::registration::gmm::{exp_nonpositive, lane_dot, wide_vector_dispatch};
use crate::registration::RegistrationError;
use nalgebra::{DMatrix, DVector, Point3, Vector3};
use rand::seq::index::sample;
use rand::Rng;
use rayon::prelude::*;

/// The prior's Gram matrix in one of two representations.
pub(crate) enum Prior {
    /// `G` itself.
    Full {
        /// M×M Gram matrix.
        g: DMatrix<f64>,
    },
    /// `G ≈ Q Qᵀ`, `Q = G_MJ E` with `E = U_K Λ_K^{-1/2}` (J×K).
    LowRank {
        /// M×K factor.
        q: DMatrix<f64>,
        /// Its transpose, kept so products go through the blocked GEMM
        /// (`tr_mul` is an unblocked dot-product loop).
        qt: DMatrix<f64>,
        /// The J landmarks (normalised source points).
        landmarks: Vec<Point3<f64>>,
        /// J×K extension matrix `E`.
        extension: DMatrix<f64>,
    },
}

/// The result of one `v` update.
pub(crate) struct Update {
    /// Posterior mean displacement per source point.
    pub(crate) v: Vec<Vector3<f64>>,
    /// Interpolation weights; `field_coefficients` turns them into the field.
    w: DMatrix<f64>,
    /// `σ_m²` when asked for.
    pub(crate) variance: Option<Vec<f64>>,
}

fn gaussian(a: &Point3<f64>, b: &Point3<f64>, beta: f64) -> f64 {
    exp_nonpositive(-(a - b).norm_squared() / (2.0 * beta * beta))
}

fn rows_to_matrix(r: &[Vector3<f64>]) -> DMatrix<f64> {
    DMatrix::from_fn(r.len(), 3, |i, d| r[i][d])
}

fn matrix_to_rows(m: &DMatrix<f64>) -> Vec<Vector3<f64>> {
    (0..m.nrows())
        .map(|i| Vector3::new(m[(i, 0)], m[(i, 1)], m[(i, 2)]))
        .collect()
}

fn numerical(what: &str) -> RegistrationError {
    RegistrationError::Numerical(format!(
        "{what} is not positive definite; raise lambda or beta"
    ))
}

/// `aᵀ b` for a tall `a` (M×K) and a skinny `b` (M×C, C ≤ 3 here): K·C
/// contiguous column dot products (nalgebra's general product is far slower
/// at these shapes than the vectorised dot).
fn transpose_times(a: &DMatrix<f64>, b: &DMatrix<f64>) -> DMatrix<f64> {
    let m = a.nrows();
    let (sa, sb) = (a.as_slice(), b.as_slice());
    DMatrix::from_fn(a.ncols(), b.ncols(), |k, d| {
        dot_wide(&sa[k * m..(k + 1) * m], &sb[d * m..(d + 1) * m])
    })
}

/// `a c` for a tall `a` (M×K) and a small `c` (K×C): each output column a
/// sum of `a`'s columns.
fn times_skinny(a: &DMatrix<f64>, c: &DMatrix<f64>) -> DMatrix<f64> {
    let m = a.nrows();
    let mut out = DMatrix::zeros(m, c.ncols());
    for d in 0..c.ncols() {
        let column = &mut out.as_mut_slice()[d * m..(d + 1) * m];
        for k in 0..a.ncols() {
            axpy_wide(c[(k, d)], &a.as_slice()[k * m..(k + 1) * m], column);
        }
    }
    out
}

wide_vector_dispatch!(fn dot_wide => lane_dot(a: &[f64], b: &[f64]) -> f64);
wide_vector_dispatch!(fn axpy_wide => axpy(alpha: f64, x: &[f64], y: &mut [f64]));

/// `y += α x`.
#[inline(always)]
fn axpy(alpha: f64, x: &[f64], y: &mut [f64]) {
    for (yi, xi) in y.iter_mut().zip(x) {
        *yi += alpha * xi;
    }
}

impl Prior {
    /// The exact prior over the (normalised) source points `y`.
    pub(crate) fn full(y: &[Point3<f64>], beta: f64) -> Self {
        let m = y.len();
        let cols: Vec<Vec<f64>> = (0..m)
            .into_par_iter()
            .map(|j| y.iter().map(|yi| gaussian(yi, &y[j], beta)).collect())
            .collect();
        Prior::Full {
            g: DMatrix::from_fn(m, m, |i, j| cols[j][i]),
        }
    }

    /// The Nyström prior: `samples` landmarks drawn from `y`, top `rank` eigenpairs.
    pub(crate) fn low_rank<R: Rng>(
        y: &[Point3<f64>],
        beta: f64,
        samples: usize,
        rank: usize,
        rng: &mut R,
    ) -> Self {
        let j = samples.max(rank).min(y.len());
        let mut idx = sample(rng, y.len(), j).into_vec();
        idx.sort_unstable();
        let landmarks: Vec<Point3<f64>> = idx.iter().map(|&i| y[i]).collect();
        let gjj = DMatrix::from_fn(j, j, |a, b| gaussian(&landmarks[a], &landmarks[b], beta));
        let eig = gjj.symmetric_eigen();
        let mut order: Vec<usize> = (0..j).collect();
        order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
        let top = eig.eigenvalues[order[0]].max(0.0);
        // eigenpairs below round-off carry no information and would blow up Λ^{-1/2}
        let kept: Vec<usize> = order
            .into_iter()
            .take(rank)
            .filter(|&k| eig.eigenvalues[k] > 1e-10 * top)
            .collect();
        let extension = DMatrix::from_fn(j, kept.len(), |a, k| {
            eig.eigenvectors[(a, kept[k])] / eig.eigenvalues[kept[k]].sqrt()
        });
        let gmj_rows: Vec<Vec<f64>> = y
            .par_iter()
            .map(|yi| landmarks.iter().map(|l| gaussian(yi, l, beta)).collect())
            .collect();
        let gmj = DMatrix::from_fn(y.len(), j, |i, a| gmj_rows[i][a]);
        let q = gmj * &extension;
        Prior::LowRank {
            qt: q.transpose(),
            q,
            landmarks,
            extension,
        }
    }

    /// Posterior mean (and optionally variance) of `v`; `sigma2_over_s2 = σ²/s²`.
    ///
    /// # Errors
    /// [`RegistrationError::Numerical`] when the system is not positive definite.
    pub(crate) fn update(
        &self,
        nu: &[f64],
        r: &[Vector3<f64>],
        lambda: f64,
        sigma2_over_s2: f64,
        want_variance: bool,
    ) -> Result<Update, RegistrationError> {
        let cc = lambda * sigma2_over_s2;
        let rm = rows_to_matrix(r);
        match self {
            Prior::Full { g } => {
                let mut a = g.clone();
                for (i, n) in nu.iter().enumerate() {
                    a[(i, i)] += cc / n;
                }
                let chol = a.cholesky().ok_or_else(|| numerical("G + cc·diag(1/ν)"))?;
                let w = chol.solve(&rm);
                let v = matrix_to_rows(&(g * &w));
                let variance = want_variance.then(|| {
                    let ag = chol.solve(g);
                    (0..nu.len())
                        .map(|i| ag[(i, i)] * sigma2_over_s2 / nu[i])
                        .collect()
                });
                Ok(Update { v, w, variance })
            }
            Prior::LowRank { q, qt, .. } => {
                let k = q.ncols();
                // diag(ν)·A column by column (contiguous in nalgebra's layout)
                let nu_column = DVector::from_column_slice(nu);
                let scale_rows = |mut a: DMatrix<f64>| {
                    for mut col in a.column_iter_mut() {
                        col.component_mul_assign(&nu_column);
                    }
                    a
                };
                let nuq = scale_rows(q.clone());
                let mut b = qt * &nuq;
                for d in 0..k {
                    b[(d, d)] += cc;
                }
                let chol = b.cholesky().ok_or_else(|| numerical("QᵀdiagνQ + cc·I"))?;
                let nur = scale_rows(rm);
                let t = chol.solve(&transpose_times(q, &nur));
                let w = (nur - times_skinny(&nuq, &t)) / cc;
                let qtw = transpose_times(q, &w);
                let v = matrix_to_rows(&times_skinny(q, &qtw));
                let variance = want_variance.then(|| {
                    let binv_qt = chol.solve(qt);
                    (0..nu.len())
                        .map(|i| sigma2_over_s2 * q.row(i).transpose().dot(&binv_qt.column(i)))
                        .collect()
                });
                Ok(Update { v, w, variance })
            }
        }
    }

    /// Centres and coefficients of the field `v(z) = Σ_k g(z, c_k) a_k` that
    /// reproduces `update.v` at the source points `y`.
    pub(crate) fn field_coefficients(
        &self,
        y: &[Point3<f64>],
        update: &Update,
    ) -> (Vec<Point3<f64>>, Vec<Vector3<f64>>) {
        match self {
            Prior::Full { .. } => (y.to_vec(), matrix_to_rows(&update.w)),
            Prior::LowRank {
                qt,
                landmarks,
                extension,
                ..
            } => {
                let a = extension * (qt * &update.w);
                (landmarks.clone(), matrix_to_rows(&a))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn cloud(n: usize, seed: u64) -> Vec<Point3<f64>> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                Point3::new(
                    rng.random_range(-1.5..1.5),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-0.5..0.5),
                )
            })
            .collect()
    }

    fn inputs(m: usize) -> (Vec<f64>, Vec<Vector3<f64>>) {
        let nu = (0..m).map(|i| 0.5 + (i % 5) as f64 * 0.2).collect();
        let r = (0..m)
            .map(|i| {
                let t = i as f64 * 0.1;
                Vector3::new(t.sin(), 0.3 * t.cos(), 0.1)
            })
            .collect();
        (nu, r)
    }

    #[test]
    fn full_update_matches_the_posterior_written_with_inverses() {
        let y = cloud(40, 1);
        let (nu, r) = inputs(40);
        let (lambda, s2s2) = (2.0, 0.05);
        let prior = Prior::full(&y, 1.0);
        let up = prior.update(&nu, &r, lambda, s2s2, true).unwrap();
        let Prior::Full { g } = &prior else {
            unreachable!()
        };
        // Σ = (λG⁻¹ + diag(ν)/s2s2)⁻¹, v = Σ diag(ν)/s2s2 r
        let mut g_reg = g.clone();
        for i in 0..40 {
            g_reg[(i, i)] += 1e-9;
        }
        let ginv = g_reg.try_inverse().unwrap();
        let mut prec = ginv * lambda;
        for i in 0..40 {
            prec[(i, i)] += nu[i] / s2s2;
        }
        let sigma = prec.try_inverse().unwrap();
        let rhs = DMatrix::from_fn(40, 3, |i, d| nu[i] / s2s2 * r[i][d]);
        let v = &sigma * rhs;
        let var = up.variance.as_ref().unwrap();
        for i in 0..40 {
            for d in 0..3 {
                assert!((up.v[i][d] - v[(i, d)]).abs() < 1e-5, "v {i} {d}");
            }
            assert!((var[i] - sigma[(i, i)]).abs() < 1e-5, "var {i}");
        }
    }

    #[test]
    fn low_rank_update_approaches_the_full_one_for_a_wide_kernel() {
        let y = cloud(300, 2);
        let (nu, r) = inputs(300);
        let full = Prior::full(&y, 2.0)
            .update(&nu, &r, 2.0, 0.05, true)
            .unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let low = Prior::low_rank(&y, 2.0, 150, 70, &mut rng)
            .update(&nu, &r, 2.0, 0.05, true)
            .unwrap();
        let scale = full.v.iter().map(|v| v.norm()).fold(0.0, f64::max);
        let err = full
            .v
            .iter()
            .zip(&low.v)
            .map(|(a, b)| (a - b).norm())
            .fold(0.0, f64::max);
        assert!(err < 1e-3 * scale, "err {err} scale {scale}");
    }

    #[test]
    fn field_coefficients_reproduce_the_update_at_the_source_points() {
        let y = cloud(120, 4);
        let (nu, r) = inputs(120);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for prior in [
            Prior::full(&y, 0.7),
            Prior::low_rank(&y, 0.7, 60, 30, &mut rng),
        ] {
            let up = prior.update(&nu, &r, 2.0, 0.05, false).unwrap();
            let (c, a) = prior.field_coefficients(&y, &up);
            for (yi, vi) in y.iter().zip(&up.v) {
                let f = c.iter().zip(&a).fold(Vector3::zeros(), |acc, (ck, ak)| {
                    acc + ak * gaussian(yi, ck, 0.7)
                });
                assert!((f - vi).norm() < 1e-8, "{f} vs {vi}");
            }
        }
    }
}
