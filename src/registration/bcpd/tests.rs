use super::synthetic::{best_affine, correspondence_rmse, deformed_pair};
use super::*;

fn fast_params() -> Bcpd {
    Bcpd {
        // the paper's defaults, with fewer iterations for a debug build
        max_iterations: 150,
        ..Bcpd::default()
    }
}

#[test]
fn bcpd_reduces_true_correspondence_error_below_the_best_affine_fit() {
    let (source, target) = deformed_pair(1500, 500, 11);
    let reg = fast_params()
        .register(&source, &target, &CancelFlag::new())
        .unwrap();
    let affine = best_affine(&source);
    let affine_err = correspondence_rmse(&source, |p| affine.transform_point(p));
    let before = correspondence_rmse(&source, |p| *p);
    let err = correspondence_rmse(&source, |p| reg.transform.apply(p));
    eprintln!(
        "identity {before:.3} mm, best affine {affine_err:.3} mm, bcpd++ {err:.3} mm, {:?}",
        reg.diagnostics
    );
    assert!(
        err < affine_err,
        "bcpd++ {err} vs affine oracle {affine_err}"
    );
    assert!(reg.diagnostics.final_rmse_mm.unwrap() < 1.0);
}

#[test]
fn bcpd_field_at_the_source_points_equals_the_displacement_applied_to_them() {
    let (source, target) = deformed_pair(800, 400, 12);
    let params = Bcpd {
        downsample: 400,
        max_iterations: 60,
        ..Bcpd::default()
    };
    let d = params.run(&source, &target, &CancelFlag::new()).unwrap();
    assert!((300..=400).contains(&d.used_source.len()));
    for (y, moved) in d.used_source.iter().zip(&d.moved) {
        let via_transform = d.registration.transform.apply(y);
        assert!(
            (via_transform - moved).norm() < 1e-6,
            "{via_transform} vs {moved}"
        );
    }
}

#[test]
fn bcpd_accelerated_matches_exact_bcpd_on_small_sets() {
    let (source, target) = deformed_pair(250, 0, 13);
    let exact = (Bcpd {
        max_iterations: 300,
        ..Bcpd::exact()
    })
    .register(&source, &target, &CancelFlag::new())
    .unwrap();
    // Nyström matching (J=300) while σ ≥ 0.3, k-d-tree balls of 7σ after, and
    // the rank-70 Gram matrix; the ball cap is lifted because 250 points are
    // ~6 mm apart, wider than the default 0.15 (≈2.5 mm) cap, which is tuned
    // for clouds of thousands of points
    let accelerated = Bcpd {
        max_iterations: 300,
        downsample: 0,
        kdtree_max_radius: 10.0,
        ..Bcpd::default()
    };
    let fast = (accelerated)
        .register(&source, &target, &CancelFlag::new())
        .unwrap();
    let rms: f64 = (source
        .iter()
        .map(|p| (fast.transform.apply(p) - exact.transform.apply(p)).norm_squared())
        .sum::<f64>()
        / source.len() as f64)
        .sqrt();
    let e_exact = correspondence_rmse(&source, |p| exact.transform.apply(p));
    let e_fast = correspondence_rmse(&source, |p| fast.transform.apply(p));
    eprintln!("rms(fast − exact) {rms:.4} mm; truth error exact {e_exact:.3}, fast {e_fast:.3}");
    // stated tolerance: within 0.01 mm RMS of exact BCPD on a ~70 mm surface
    // (measured 0.0002 mm)
    assert!(rms < 0.01, "accelerated differs from exact by {rms} mm RMS");
}

#[test]
fn bcpd_is_deterministic_for_a_seed() {
    let (source, target) = deformed_pair(500, 200, 14);
    let params = Bcpd {
        max_iterations: 40,
        downsample: 300,
        downsample_method: DownsampleMethod::Random,
        seed: 7,
        ..Bcpd::default()
    };
    let a = (params.clone())
        .register(&source, &target, &CancelFlag::new())
        .unwrap();
    let b = params
        .register(&source, &target, &CancelFlag::new())
        .unwrap();
    for p in &source {
        assert_eq!(a.transform.apply(p), b.transform.apply(p));
    }
}

#[test]
fn bcpd_stops_when_cancelled() {
    let (source, target) = deformed_pair(100, 0, 15);
    let cancel = CancelFlag::new();
    cancel.cancel();
    let r = Bcpd::default().register(&source, &target, &cancel);
    assert_eq!(r.unwrap_err(), RegistrationError::Cancelled);
}

#[test]
fn bcpd_rejects_bad_input_with_a_reason() {
    let (mut source, target) = deformed_pair(50, 0, 16);
    let bad = Bcpd {
        lambda: -1.0,
        ..Bcpd::default()
    };
    assert!(matches!(
        bad.register(&source, &target, &CancelFlag::new()),
        Err(RegistrationError::InvalidParameter { name: "lambda", .. })
    ));
    source[3].y = f64::NAN;
    assert_eq!(
        Bcpd::default()
            .register(&source, &target, &CancelFlag::new())
            .unwrap_err(),
        RegistrationError::NonFinite {
            cloud: "source",
            index: 3
        }
    );
    assert!(matches!(
        Bcpd::default().register(&target[..2], &target, &CancelFlag::new()),
        Err(RegistrationError::TooFewPoints {
            cloud: "source",
            got: 2,
            ..
        })
    ));
}

#[test]
fn digamma_matches_known_values() {
    // ψ(1) = −γ_Euler, ψ(0.5) = −γ − 2 ln 2, ψ(x+1) = ψ(x) + 1/x
    let euler = 0.577_215_664_901_532_9;
    assert!((digamma(1.0) + euler).abs() < 1e-12);
    assert!((digamma(0.5) + euler + 2.0 * 2f64.ln()).abs() < 1e-12);
    assert!((digamma(7.3) - digamma(6.3) - 1.0 / 6.3).abs() < 1e-12);
}

#[test]
fn bcpd_with_outliers_dirichlet_mixing_and_posterior_variance_still_beats_the_affine_fit() {
    let (source, mut target) = deformed_pair(800, 200, 17);
    // 10 % uniform clutter in the target's bounding box
    target.extend(
        super::synthetic::surface(100, 99)
            .iter()
            .map(|p| Point3::new(p.x * 1.3 - 3.0, p.y * 0.6 + 8.0, p.z * 1.1)),
    );
    let params = Bcpd {
        omega: 0.1,
        kappa: Some(1.0),
        posterior_variance: true,
        max_iterations: 150,
        ..Bcpd::default()
    };
    let (err, affine_err, _) = error_and_affine_oracle(&params, &source, &target);
    eprintln!("bcpd++ (w, κ, Σ) {err:.3} mm vs affine {affine_err:.3} mm");
    assert!(err < affine_err, "{err} vs {affine_err}");
}

/// Registers, then returns the true-correspondence error, the best affine
/// fit's, and the registration.
fn error_and_affine_oracle(
    params: &Bcpd,
    source: &[Point3<f64>],
    target: &[Point3<f64>],
) -> (f64, f64, Registration) {
    let reg = params.register(source, target, &CancelFlag::new()).unwrap();
    let affine = best_affine(source);
    let affine_err = correspondence_rmse(source, |p| affine.transform_point(p));
    let err = correspondence_rmse(source, |p| reg.transform.apply(p));
    (err, affine_err, reg)
}

#[test]
fn target_frame_normalisation_also_beats_the_best_affine_fit_and_keeps_the_transform_mm_to_mm() {
    let (source, target) = deformed_pair(1500, 500, 11);
    let params = Bcpd {
        normalization: BcpdNormalization::Target,
        ..fast_params()
    };
    let (err, affine_err, reg) = error_and_affine_oracle(&params, &source, &target);
    assert!(
        err < affine_err,
        "bcpd++ {err} vs affine oracle {affine_err}"
    );
    let rmse = reg.diagnostics.final_rmse_mm.unwrap();
    eprintln!(
        "target-frame bcpd++: true error {err:.3} mm, affine {affine_err:.3} mm, rmse {rmse:.3} mm"
    );
    assert!(rmse < 1.5, "rmse {rmse}");
    // the parameter round-trips by name
    let json = serde_json::to_value(&params).unwrap();
    assert_eq!(json["normalization"], "target");
}
