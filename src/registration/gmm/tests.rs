//! Tests of the E-steps against the dense textbook computation.

use super::exp::exp_nonpositive_kernel;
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
                g.weights.map_or(1.0, |w| w[j]) * (-(x - y).norm_squared() / (2.0 * g.sigma2)).exp()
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
