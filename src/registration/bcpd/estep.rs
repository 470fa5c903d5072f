//! BCPD's matching step: the posterior matching probabilities `p_mn` reduced to
//! the sums the M-step needs, without ever holding the M×N matrix.
//!
//! With `k_mn = exp(−|x_n − ŷ_m|²/(2σ²))`, per-source weights `b_m` and the
//! outlier constant `c`:
//! `q_n = 1 / (Σ_m b_m k_mn + c)`, `p_mn = b_m k_mn q_n`, and the step returns
//! `ν_m = Σ_n p_mn`, `(PX)_m = Σ_n p_mn x_n` and `f_n = Σ_m p_mn`.
//! Both kernel products (`Kᵀb` then `K[q, q∘x]`) are computed one of three ways:
//! exactly (O(MN), the shared [`crate::registration::gmm`] E-step), by Nyström
//! with `J` landmarks drawn from X ∪ Y (while σ is large, the kernel is smooth
//! and low-rank), or truncated to a k-d-tree ball of fixed radius `min(dσ, e)`
//! (once σ is small, the kernel is local). These are the three modes of
//! Hirose's `gaussprod`; the last two are BCPD-specific (the shared E-step's
//! truncation is relative to each target's nearest component and has no radius
//! cap, which is what makes BCPD++'s local phase cheap).

use crate::cancel::CancelFlag;
use crate::registration::gmm::{
    exp_nonpositive, gaussian_kernel_matrix, gaussian_kernel_matrix_into, kernel_rows_portable,
    lane_dot, wide_vector_dispatch, CandidateLists, EStepMode, GaussianMixture,
};
use crate::registration::RegistrationError;
use nalgebra::{DMatrix, DVector, Point3, Vector3};
use rand::seq::index::sample;
use rand::Rng;
use rayon::prelude::*;

/// The reduced matching statistics.
#[derive(Debug, Clone)]
pub(crate) struct Matching {
    /// `ν_m = Σ_n p_mn` (expected matches of source point m).
    pub(crate) nu: Vec<f64>,
    /// `Σ_n p_mn x_n`.
    pub(crate) px: Vec<Vector3<f64>>,
    /// `f_n = Σ_m p_mn` (probability that target point n is an inlier).
    pub(crate) inlier: Vec<f64>,
}

/// The Nyström source kernel block `K_YZ` (row-major), kept between
/// iterations so its megabytes are allocated once.
#[derive(Debug, Default)]
pub(crate) struct NystromBuffers {
    kyz: Vec<f64>,
}

/// How the kernel products are evaluated this iteration.
pub(crate) enum Products<'a, R: Rng> {
    /// Every pair.
    Exact,
    /// Nyström with this many landmarks, drawn with `rng`; `buffers` hold
    /// the kernel blocks from one iteration to the next.
    Nystrom {
        samples: usize,
        rng: &'a mut R,
        buffers: &'a mut NystromBuffers,
    },
    /// Pairs within `radius`, taken from the candidate lists in `pairs`
    /// (rebuilt from a k-d tree over ŷ only when ŷ has moved too far).
    Local {
        radius: f64,
        pairs: &'a mut LocalPairs,
    },
}

#[inline]
fn gauss(d2: f64, inv_two_sigma2: f64) -> f64 {
    exp_nonpositive(-d2 * inv_two_sigma2)
}

/// `q_n` and `f_n` from one target's kernel sum.
#[inline(always)]
fn normaliser(sum: f64, c: f64) -> (f64, f64) {
    // a target point with no source mass nearby (possible with the truncated
    // kernel, or a negative Nyström estimate) is unexplained
    let s = sum.max(0.0);
    let denom = s + c;
    if denom > 0.0 && denom.is_finite() {
        (1.0 / denom, s / denom)
    } else {
        (0.0, 0.0)
    }
}

/// Computes the matching statistics for the moved source `y` (ŷ) against `x`.
///
/// # Errors
/// [`RegistrationError::Cancelled`] when `cancel` is raised inside the exact
/// step; [`RegistrationError::Numerical`] when a k-d tree cannot be built.
pub(crate) fn match_points<R: Rng>(
    x: &[Point3<f64>],
    y: &[Point3<f64>],
    b: &[f64],
    sigma2: f64,
    c: f64,
    products: Products<'_, R>,
    cancel: &CancelFlag,
) -> Result<Matching, RegistrationError> {
    let inv = 1.0 / (2.0 * sigma2);
    match products {
        Products::Exact => {
            let mixture = GaussianMixture {
                centres: y,
                sigma2,
                weights: Some(b),
                outlier: c,
            };
            let r = mixture.e_step(x, EStepMode::Exact, cancel)?;
            Ok(Matching {
                nu: r.p1,
                px: r.px,
                inlier: r.pt1,
            })
        }
        Products::Local { radius, pairs } => {
            pairs.refresh(x, y, radius, cancel)?;
            Ok(local(x, y, b, inv, c, radius, pairs))
        }
        Products::Nystrom {
            samples,
            rng,
            buffers,
        } => {
            let z = nystrom_landmarks(x, y, samples, rng);
            Ok(nystrom(x, y, &z, b, inv, c, buffers))
        }
    }
}

/// Extra reach of the candidate lists, as a fraction of the ball radius.
const LOCAL_SKIN: f64 = 0.3;

/// Candidate pairs of the truncated products (the shared Verlet list): in
/// BCPD's final iterations ŷ hardly moves and the radius is capped, so one
/// search serves them all.
#[derive(Debug, Default)]
pub(crate) struct LocalPairs {
    lists: CandidateLists,
    /// How many times the lists were built (diagnostics and tests).
    pub(crate) builds: usize,
}

impl LocalPairs {
    fn refresh(
        &mut self,
        x: &[Point3<f64>],
        y: &[Point3<f64>],
        radius: f64,
        cancel: &CancelFlag,
    ) -> Result<(), RegistrationError> {
        if self.lists.covers(y, x.len(), radius).is_none() {
            self.lists
                .rebuild(y, x, radius * (1.0 + LOCAL_SKIN), cancel)?;
            self.builds += 1;
        }
        Ok(())
    }
}

/// The truncated products: per target, its pairs within `radius` give `q_n`
/// and are then scattered into per-task source sums (no pair is searched for
/// twice, nor stored beyond one target's row).
fn local(
    x: &[Point3<f64>],
    y: &[Point3<f64>],
    b: &[f64],
    inv: f64,
    c: f64,
    radius: f64,
    pairs: &LocalPairs,
) -> Matching {
    let m = y.len();
    let r2 = radius * radius;
    // at most LOCAL_TASKS tasks, each holding 4·M partial sums; the split
    // depends on N only, so the order of the sums does not depend on threads
    let per_task = x.len().div_ceil(LOCAL_TASKS).max(ROWS_PER_TASK);
    // per task: its targets' f_n, then its share of ν and PX
    type TaskSums = (Vec<f64>, Vec<f64>, Vec<Vector3<f64>>);
    let parts: Vec<TaskSums> = x
        .par_chunks(per_task)
        .enumerate()
        .map(|(task, block)| {
            let first = task * per_task;
            let mut inlier = Vec::with_capacity(block.len());
            let mut nu = vec![0.0; m];
            let mut px = vec![Vector3::zeros(); m];
            let mut hits: Vec<(usize, f64)> = Vec::new();
            for (offset, xn) in block.iter().enumerate() {
                let n = first + offset;
                hits.clear();
                for &source in pairs.lists.candidates(n) {
                    let index = source as usize;
                    let d2 = (xn - y[index]).norm_squared();
                    if d2 <= r2 {
                        hits.push((index, b[index] * gauss(d2, inv)));
                    }
                }
                let (q, fraction) = normaliser(hits.iter().map(|h| h.1).sum(), c);
                inlier.push(fraction);
                for &(index, k) in &hits {
                    let p = k * q;
                    nu[index] += p;
                    px[index] += xn.coords * p;
                }
            }
            (inlier, nu, px)
        })
        .collect();
    let mut matching = Matching {
        nu: vec![0.0; m],
        px: vec![Vector3::zeros(); m],
        inlier: Vec::with_capacity(x.len()),
    };
    for (inlier, nu, px) in parts {
        matching.inlier.extend(inlier);
        for (total, part) in matching.nu.iter_mut().zip(nu) {
            *total += part;
        }
        for (total, part) in matching.px.iter_mut().zip(px) {
            *total += part;
        }
    }
    matching
}

/// Most parallel tasks of the truncated products (each holds 4·M sums).
const LOCAL_TASKS: usize = 16;

/// Rows per parallel task in the Nyström reductions; fixed so that the order
/// of the floating-point sums, hence the result, does not depend on threads.
const ROWS_PER_TASK: usize = 256;

/// `Σ_i w_i · row_i` over the row-major `rows` (each `len` long), reduced in
/// fixed-size chunks then added in order.
fn weighted_row_sum(rows: &[f64], len: usize, weights: &[f64]) -> Vec<f64> {
    let partials: Vec<Vec<f64>> = rows
        .par_chunks(ROWS_PER_TASK * len)
        .zip(weights.par_chunks(ROWS_PER_TASK))
        .map(|(block, w)| {
            let mut acc = vec![0.0; len];
            accumulate_rows(block, w, &mut acc);
            acc
        })
        .collect();
    let mut total = vec![0.0; len];
    for part in partials {
        for (s, v) in total.iter_mut().zip(part) {
            *s += v;
        }
    }
    total
}

wide_vector_dispatch!(
    /// Adds `w_i · row_i` of `block`'s rows into `acc`.
    fn accumulate_rows(block: &[f64], weights: &[f64], acc: &mut [f64]) {
        for (row, &w) in block.chunks_exact(acc.len()).zip(weights) {
            for (s, k) in acc.iter_mut().zip(row) {
                *s += k * w;
            }
        }
    }
);

/// `row · column` for every row of the row-major `rows` and each column.
fn row_dots<const COLUMNS: usize>(rows: &[f64], columns: [&[f64]; COLUMNS]) -> Vec<[f64; COLUMNS]> {
    let len = columns[0].len();
    let mut out = vec![[0.0; COLUMNS]; rows.len() / len];
    out.par_chunks_mut(ROWS_PER_TASK)
        .zip(rows.par_chunks(ROWS_PER_TASK * len))
        .for_each(|(dots, block)| {
            block_dots(block, &columns, dots.as_flattened_mut());
        });
    out
}

wide_vector_dispatch!(
    /// `out` = every row of `block` dotted with each column, row by row.
    fn block_dots(block: &[f64], columns: &[&[f64]], out: &mut [f64]) {
        let len = columns[0].len();
        for (row, dots) in block
            .chunks_exact(len)
            .zip(out.chunks_exact_mut(columns.len()))
        {
            for (d, col) in dots.iter_mut().zip(columns) {
                *d = lane_dot(row, col);
            }
        }
    }
);

/// The Nyström landmarks `Z`: `samples` points drawn from X ∪ Y.
fn nystrom_landmarks<R: Rng>(
    x: &[Point3<f64>],
    y: &[Point3<f64>],
    samples: usize,
    rng: &mut R,
) -> Vec<Point3<f64>> {
    let (n, m) = (x.len(), y.len());
    sample(rng, n + m, samples.min(n + m))
        .into_iter()
        .map(|k| if k < m { y[k] } else { x[k - m] })
        .collect()
}

/// `K_AB ≈ K_AZ K_ZZ⁻¹ K_ZB` with the landmarks `z`.
fn nystrom(
    x: &[Point3<f64>],
    y: &[Point3<f64>],
    z: &[Point3<f64>],
    b: &[f64],
    inv: f64,
    c: f64,
    buffers: &mut NystromBuffers,
) -> Matching {
    let n = x.len();
    let j = z.len();
    let kzz = DMatrix::from_row_slice(j, j, &gaussian_kernel_matrix(z, z, inv));
    let chol = regularised_cholesky(kzz);
    // K_YZ is used twice (Kᵀb, then the source sums), so it is stored
    gaussian_kernel_matrix_into(&mut buffers.kyz, y, z, inv);
    let kyz = &buffers.kyz;
    // Kᵀb: e = K_ZY b, a = K_ZZ⁻¹ e, sums_n = K_XZ a
    let e = weighted_row_sum(kyz, j, b);
    let a = chol.solve(&DVector::from_vec(e));
    // The target side in one pass, its kernel rows never stored (they would
    // be the largest block and make the step memory-bound): per target row,
    // its sum, q_n and f_n, then its share of g = K_ZX [q, q∘x].
    let zc: [Vec<f64>; 3] = std::array::from_fn(|d| z.iter().map(|p| p[d]).collect());
    let parts: Vec<(Vec<f64>, [Vec<f64>; 4])> = x
        .par_chunks(ROWS_PER_TASK)
        .map(|block| {
            let mut inlier = vec![0.0; block.len()];
            let mut g: [Vec<f64>; 4] = std::array::from_fn(|_| vec![0.0; j]);
            let zc = [zc[0].as_slice(), zc[1].as_slice(), zc[2].as_slice()];
            target_rows(block, zc, inv, a.as_slice(), c, &mut inlier, &mut g);
            (inlier, g)
        })
        .collect();
    let mut inlier = Vec::with_capacity(n);
    let mut g = DMatrix::zeros(j, 4);
    for (part_inlier, part_g) in parts {
        inlier.extend(part_inlier);
        for (col, values) in part_g.iter().enumerate() {
            for (p, v) in values.iter().enumerate() {
                g[(p, col)] += v;
            }
        }
    }
    // then K_YZ K_ZZ⁻¹ g
    let h = chol.solve(&g);
    let column = |col: usize| &h.as_slice()[col * j..(col + 1) * j];
    let (nu, px) = row_dots(kyz, [column(0), column(1), column(2), column(3)])
        .into_iter()
        .zip(b)
        .map(|([w, sx, sy, sz], bm)| (bm * w, Vector3::new(sx, sy, sz) * *bm))
        .unzip();
    Matching { nu, px, inlier }
}

wide_vector_dispatch!(
    /// Per target row of `block`: its kernel row against the landmarks `z`,
    /// `q_n` from the row's sum `row · a`, `f_n` into `inlier`, and its share
    /// of `K_ZX [q, q∘x]` added into `g`.
    fn target_rows(
        block: &[Point3<f64>],
        z: [&[f64]; 3],
        inv: f64,
        a: &[f64],
        c: f64,
        inlier: &mut [f64],
        g: &mut [Vec<f64>; 4],
    ) {
        let mut row = vec![0.0; a.len()];
        for (xn, f) in block.iter().zip(inlier) {
            kernel_rows_portable(&mut row, std::slice::from_ref(xn), z, inv);
            let (q, fraction) = normaliser(lane_dot(&row, a), c);
            *f = fraction;
            for (column, w) in g.iter_mut().zip([q, q * xn.x, q * xn.y, q * xn.z]) {
                for (acc, k) in column.iter_mut().zip(&row) {
                    *acc += k * w;
                }
            }
        }
    }
);

/// Cholesky of a Gram matrix with a jitter grown until it succeeds (landmarks
/// can coincide, and a wide kernel makes the matrix numerically singular).
pub(crate) fn regularised_cholesky(
    mut k: DMatrix<f64>,
) -> nalgebra::linalg::Cholesky<f64, nalgebra::Dyn> {
    let n = k.nrows();
    let mut jitter = 1e-8;
    loop {
        let mut kj = k.clone();
        for i in 0..n {
            kj[(i, i)] += jitter;
        }
        if let Some(ch) = kj.cholesky() {
            return ch;
        }
        jitter *= 10.0;
        if jitter > 1.0 {
            // the diagonal now dominates every off-diagonal kernel value (≤ 1)
            for i in 0..n {
                k[(i, i)] += 1.0;
            }
            return k
                .cholesky()
                .expect("a diagonally dominant matrix is positive definite");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn clouds() -> (Vec<Point3<f64>>, Vec<Point3<f64>>, Vec<f64>) {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut cloud = |n: usize| -> Vec<Point3<f64>> {
            (0..n)
                .map(|_| {
                    Point3::new(
                        rng.random_range(-1.0..1.0),
                        rng.random_range(-1.0..1.0),
                        rng.random_range(-1.0..1.0),
                    )
                })
                .collect()
        };
        let x = cloud(300);
        let y = cloud(200);
        let b = (0..200)
            .map(|m| 1.0 / 200.0 * (1.0 + 0.1 * (m % 3) as f64))
            .collect();
        (x, y, b)
    }

    /// The M×N matrix written out, as the oracle.
    fn brute_force(x: &[Point3<f64>], y: &[Point3<f64>], b: &[f64], s2: f64, c: f64) -> Matching {
        let k = |n: usize, m: usize| b[m] * (-(x[n] - y[m]).norm_squared() / (2.0 * s2)).exp();
        let mut nu = vec![0.0; y.len()];
        let mut px = vec![Vector3::zeros(); y.len()];
        let mut inlier = vec![0.0; x.len()];
        for n in 0..x.len() {
            let denom: f64 = (0..y.len()).map(|m| k(n, m)).sum::<f64>() + c;
            for m in 0..y.len() {
                let p = k(n, m) / denom;
                nu[m] += p;
                px[m] += x[n].coords * p;
                inlier[n] += p;
            }
        }
        Matching { nu, px, inlier }
    }

    fn max_rel(a: &Matching, b: &Matching) -> f64 {
        let nu =
            a.nu.iter()
                .zip(&b.nu)
                .map(|(p, q)| (p - q).abs())
                .fold(0.0, f64::max)
                / b.nu.iter().cloned().fold(0.0, f64::max);
        let px =
            a.px.iter()
                .zip(&b.px)
                .map(|(p, q)| (p - q).norm())
                .fold(0.0, f64::max)
                / b.px.iter().map(|p| p.norm()).fold(0.0, f64::max);
        nu.max(px)
    }

    #[test]
    fn exact_matching_equals_the_written_out_posterior() {
        let (x, y, b) = clouds();
        let got =
            match_points::<ChaCha8Rng>(&x, &y, &b, 0.05, 1e-3, Products::Exact, &CancelFlag::new())
                .unwrap();
        let want = brute_force(&x, &y, &b, 0.05, 1e-3);
        assert!(max_rel(&got, &want) < 1e-12);
        assert!(got
            .inlier
            .iter()
            .zip(&want.inlier)
            .all(|(p, q)| (p - q).abs() < 1e-12));
    }

    #[test]
    fn truncated_matching_converges_to_exact_for_a_wide_ball() {
        let (x, y, b) = clouds();
        let s2: f64 = 0.01;
        let got = match_points::<ChaCha8Rng>(
            &x,
            &y,
            &b,
            s2,
            1e-3,
            Products::Local {
                radius: 7.0 * s2.sqrt(),
                pairs: &mut LocalPairs::default(),
            },
            &CancelFlag::new(),
        )
        .unwrap();
        let want = brute_force(&x, &y, &b, s2, 1e-3);
        assert!(max_rel(&got, &want) < 1e-9, "{}", max_rel(&got, &want));
    }

    /// Regression guard for the Verlet lists: reused lists must give what
    /// fresh ones give while ŷ drifts and the radius changes, and be rebuilt
    /// exactly when the drift could hide a pair.
    #[test]
    fn reused_candidate_lists_equal_fresh_ones_over_a_drifting_source() {
        let (x, y0, b) = clouds();
        let mut cached = LocalPairs::default();
        let cancel = CancelFlag::new();
        // (shift of ŷ, radius): small drifts reuse, a large one or a wider ball rebuilds
        let steps = [
            (0.0, 0.3),
            (0.01, 0.3),
            (0.03, 0.28),
            (0.2, 0.3),
            (0.2, 0.45),
        ];
        let mut builds = Vec::new();
        for (shift, radius) in steps {
            let y: Vec<Point3<f64>> = y0
                .iter()
                .map(|p| p + Vector3::new(shift, -0.5 * shift, 0.0))
                .collect();
            let run = |pairs: &mut LocalPairs| {
                match_points::<ChaCha8Rng>(
                    &x,
                    &y,
                    &b,
                    0.01,
                    1e-3,
                    Products::Local { radius, pairs },
                    &cancel,
                )
                .unwrap()
            };
            let got = run(&mut cached);
            let want = run(&mut LocalPairs::default());
            assert!(max_rel(&got, &want) < 1e-12, "{}", max_rel(&got, &want));
            builds.push(cached.builds);
        }
        assert_eq!(builds, vec![1, 1, 1, 2, 3]);
    }

    #[test]
    fn nystrom_matching_approximates_exact_for_a_smooth_kernel() {
        let (x, y, b) = clouds();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let s2 = 1.0;
        let got = match_points(
            &x,
            &y,
            &b,
            s2,
            1e-3,
            Products::Nystrom {
                samples: 200,
                rng: &mut rng,
                buffers: &mut NystromBuffers::default(),
            },
            &CancelFlag::new(),
        )
        .unwrap();
        let want = brute_force(&x, &y, &b, s2, 1e-3);
        assert!(max_rel(&got, &want) < 1e-3, "{}", max_rel(&got, &want));
    }
}
