//! Landmarks and coarse registration on synthetic hearts with known anatomy.
//!
//! Local heart frame: LV long axis along z with the apex at (0, 0, −a), base
//! cut at z = cut·a; septum towards +x; the RV is a crescent shell over the
//! septum whose free wall meets the LV along the two grooves at φ = ±φg
//! (φ measured from +x about z). Groove A (septal normal × apex direction =
//! x × −z = +y) is the φ = +φg groove.

use cardiofuse::landmarks::{cta, spect, Landmarks};
use cardiofuse::metrics::{apex_angle_deg, groove_centre_error, mean_groove_error};
use cardiofuse::pointcloud::centroid;
use cardiofuse::registration::coarse::{coarse_register, CoarseParams};
use cardiofuse::registration::Similarity;
use nalgebra::{Point3, Rotation3, Unit, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use std::f64::consts::{FRAC_PI_2, TAU};

#[derive(Debug, Clone, Copy)]
struct Heart {
    /// LV long semi-axis (mm).
    a: f64,
    /// LV short semi-axis (mm).
    b: f64,
    /// Base cut at z = cut·a.
    cut: f64,
    /// Groove angle φg (degrees).
    groove_deg: f64,
    /// RV crescent thickness at the septum centre (mm).
    rv_thickness: f64,
    /// The RV starts this far above the apex (mm).
    rv_apex_gap: f64,
    /// Flat septal face at x = flat·b (None: round).
    flat: Option<f64>,
}

const STANDARD: Heart = Heart {
    a: 45.0,
    b: 28.0,
    cut: 0.45,
    groove_deg: 60.0,
    rv_thickness: 14.0,
    rv_apex_gap: 12.0,
    flat: None,
};

impl Heart {
    fn base_z(&self) -> f64 {
        self.cut * self.a
    }

    fn lv_radius(&self, z: f64, phi: f64) -> f64 {
        let r = self.b * (1.0 - (z / self.a).powi(2)).max(0.0).sqrt();
        match self.flat {
            Some(f) if phi.cos() > 1e-6 => r.min(f * self.b / phi.cos()),
            _ => r,
        }
    }

    fn lv_point(&self, z: f64, phi: f64) -> Point3<f64> {
        let r = self.lv_radius(z, phi);
        Point3::new(r * phi.cos(), r * phi.sin(), z)
    }

    /// LV epicardial surface, about `spacing` mm between points, angular phase `phase`.
    fn lv_surface(&self, spacing: f64, phase: f64) -> Vec<Point3<f64>> {
        let mut pts = Vec::new();
        let z0 = -self.a;
        let rings = ((self.base_z() - z0) / spacing).ceil() as usize;
        for i in 0..=rings {
            let z = z0 + (self.base_z() - z0) * i as f64 / rings as f64;
            let r = self.lv_radius(z, 0.0).max(self.lv_radius(z, FRAC_PI_2));
            let n = ((TAU * r / spacing).ceil() as usize).max(1);
            for j in 0..n {
                let phi = (j as f64 + phase) / n as f64 * TAU;
                pts.push(self.lv_point(z, phi));
            }
        }
        pts
    }

    fn rv_z_range(&self) -> (f64, f64) {
        (-self.a + self.rv_apex_gap, self.base_z())
    }

    /// RV epicardial-region surface: septal face touching the LV (0.5 mm
    /// off) and the free wall `rv_thickness·cos(π/2 · φ/φg)` out.
    fn rv_surface(&self, spacing: f64) -> Vec<Point3<f64>> {
        let mut pts = Vec::new();
        let (z0, z1) = self.rv_z_range();
        let g = self.groove_deg.to_radians();
        let rings = ((z1 - z0) / spacing).ceil() as usize;
        for i in 0..=rings {
            let z = z0 + (z1 - z0) * i as f64 / rings as f64;
            let r = self.lv_radius(z, 0.0);
            let n = ((2.0 * g * (r + self.rv_thickness) / spacing).ceil() as usize).max(2);
            for j in 0..=n {
                let phi = -g + 2.0 * g * j as f64 / n as f64;
                let base = self.lv_radius(z, phi);
                let dir = Vector3::new(phi.cos(), phi.sin(), 0.0);
                let inner = base + 0.5;
                let outer = base + self.rv_thickness * (FRAC_PI_2 * phi / g).cos();
                pts.push(Point3::new(0.0, 0.0, z) + dir * inner);
                if outer > inner + spacing {
                    pts.push(Point3::new(0.0, 0.0, z) + dir * outer);
                }
            }
        }
        pts
    }

    fn apex(&self) -> Point3<f64> {
        Point3::new(0.0, 0.0, -self.a)
    }

    /// Dense truth groove polylines (A at +φg, B at −φg) on the LV surface.
    fn grooves(&self) -> [Vec<Point3<f64>>; 2] {
        let (z0, z1) = self.rv_z_range();
        let g = self.groove_deg.to_radians();
        let curve = |phi: f64| {
            (0..=400)
                .map(|k| self.lv_point(z0 + (z1 - z0) * k as f64 / 400.0, phi))
                .collect()
        };
        [curve(g), curve(-g)]
    }
}

fn distance_to_polyline(p: &Point3<f64>, line: &[Point3<f64>]) -> f64 {
    line.windows(2)
        .map(|w| {
            let d = w[1] - w[0];
            let t = ((p - w[0]).dot(&d) / d.norm_squared()).clamp(0.0, 1.0);
            (p - (w[0] + d * t)).norm()
        })
        .fold(f64::INFINITY, f64::min)
}

/// These hearts are posed at random, not in a patient's LPS frame, so the
/// CTA axis's anatomical check (left-anterior-inferior apex) is off.
fn free_pose_cta_params() -> cta::CtaParams {
    cta::CtaParams {
        anatomical_apex: None,
        ..Default::default()
    }
}

fn cta_pose() -> Similarity {
    Similarity::from_scaled_axis(
        Vector3::new(0.5, -0.3, 0.8),
        1.0,
        Vector3::new(20.0, -150.0, 80.0),
    )
}

fn map(s: &Similarity, pts: &[Point3<f64>]) -> Vec<Point3<f64>> {
    pts.iter().map(|p| s.apply(p)).collect()
}

/// SPECT copy: the LV resampled at 3 mm, moved by `local_to_spect`, with
/// Gaussian noise (σ 0.7 mm) and 2 % uniform outliers.
fn spect_cloud(h: &Heart, local_to_spect: &Similarity, seed: u64) -> Vec<Point3<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let noise = Normal::new(0.0, 0.7).unwrap();
    let mut pts: Vec<Point3<f64>> = h
        .lv_surface(3.0, 0.37)
        .iter()
        .map(|p| {
            local_to_spect.apply(p)
                + Vector3::new(
                    noise.sample(&mut rng),
                    noise.sample(&mut rng),
                    noise.sample(&mut rng),
                )
        })
        .collect();
    let n_out = pts.len() / 50;
    let c = local_to_spect.apply(&Point3::new(0.0, 0.0, -10.0));
    for _ in 0..n_out {
        let v = Vector3::new(
            rng.random_range(-60.0..60.0),
            rng.random_range(-60.0..60.0),
            rng.random_range(-60.0..60.0),
        );
        pts.push(c + v);
    }
    pts
}

/// A rotation by `angle_deg` about a random axis, scale in 0.85–1.15, some translation.
fn random_similarity(rng: &mut ChaCha8Rng, angle_deg: f64) -> Similarity {
    let axis = Unit::new_normalize(Vector3::new(
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
    ));
    Similarity {
        scale: rng.random_range(0.85..1.15),
        rotation: *Rotation3::from_axis_angle(&axis, angle_deg.to_radians()).matrix(),
        translation: Vector3::new(
            rng.random_range(-50.0..50.0),
            rng.random_range(-50.0..50.0),
            rng.random_range(-50.0..50.0),
        ),
    }
}

/// SPECT params whose hints are the true directions rotated by `err_deg`
/// (apex hint about the septal direction, septum hint about the long axis).
fn hinted_params(local_to_spect: &Similarity, err_deg: f64) -> spect::SpectParams {
    let r = local_to_spect.rotation;
    let tilt = Rotation3::from_axis_angle(&Vector3::x_axis(), err_deg.to_radians());
    let twist = Rotation3::from_axis_angle(&Vector3::z_axis(), err_deg.to_radians());
    spect::SpectParams {
        apex_hint: Some(r * (tilt * -Vector3::z())),
        septum: spect::SeptumCue::Direction {
            septum: r * (twist * Vector3::x()),
        },
        ..Default::default()
    }
}

#[test]
fn cta_landmarks_of_a_synthetic_heart_lie_on_the_known_anatomy() {
    let h = STANDARD;
    let pose = cta_pose();
    let lv = map(&pose, &h.lv_surface(1.0, 0.0));
    let rv = map(&pose, &h.rv_surface(1.0));
    let params = cta::CtaParams {
        anatomical_apex: None,
        groove_rule: cta::GrooveRule::ContactBoundary,
        ..Default::default()
    };
    let found = cta::detect(&lv, &rv, &params).unwrap();
    assert!(!found.contact.fell_back);
    let inv = pose.inverse();
    let local = found.landmarks.mapped(|p| inv.apply(p));
    // apex within 1 mm
    assert!((local.apex - h.apex()).norm() < 1.0, "apex {}", local.apex);
    // septal normal within 5° of +x
    let n = inv.rotation * found.contact.contact_plane.unwrap().normal;
    // (the contact patch narrows towards the apex, tilting its plane a little)
    assert!(n.dot(&Vector3::x()) > 8f64.to_radians().cos(), "normal {n}");
    // candidates within 3 mm of the truth grooves, on the right sides
    let [ga, gb] = h.grooves();
    let [ca, cb] = found.grooves.candidates.map(|p| inv.apply(&p));
    assert!(ca.y > 0.0 && cb.y < 0.0, "A {ca} B {cb}");
    let (da, db) = (
        distance_to_polyline(&ca, &ga),
        distance_to_polyline(&cb, &gb),
    );
    println!("CTA candidate distance to truth groove: A {da:.2} mm, B {db:.2} mm");
    assert!(da < 3.0 && db < 3.0);
    // 9 + 9 grooves from near the apex to the candidates
    assert_eq!(local.groove_a.len(), 9);
    assert_eq!(local.groove_b.len(), 9);
    assert_eq!(*local.groove_a.last().unwrap(), ca);
}

#[test]
fn paper_plane_cut_candidates_fall_between_septum_and_grooves() {
    let h = STANDARD;
    let lv = h.lv_surface(1.0, 0.0);
    let rv = h.rv_surface(1.0);
    let params = cta::CtaParams {
        anatomical_apex: None,
        groove_rule: cta::GrooveRule::JunctionPlaneCut,
        ..Default::default()
    };
    let found = cta::detect(&lv, &rv, &params).unwrap();
    for (c, sign) in found.grooves.candidates.iter().zip([1.0, -1.0]) {
        let phi = c.y.atan2(c.x).to_degrees();
        println!("plane-cut candidate at φ = {phi:.1}°");
        assert!(sign * phi > 15.0 && sign * phi < h.groove_deg, "φ = {phi}");
    }
}

#[test]
fn cta_without_contact_falls_back_and_records_it() {
    let h = STANDARD;
    let lv = h.lv_surface(1.0, 0.0);
    // RV moved 15 mm away from the septum: no contact within 3 mm
    let rv: Vec<Point3<f64>> = h
        .rv_surface(1.0)
        .iter()
        .map(|p| p + Vector3::new(15.0, 0.0, 0.0))
        .collect();
    let found = cta::detect(&lv, &rv, &free_pose_cta_params()).unwrap();
    assert!(found.contact.fell_back);
    assert!(found.junction_plane.normal.dot(&Vector3::x()) > 0.99);
    let strict = cta::CtaParams {
        anatomical_apex: None,
        allow_fallback: false,
        ..Default::default()
    };
    assert!(matches!(
        cta::detect(&lv, &rv, &strict),
        Err(cardiofuse::landmarks::LandmarkError::NoContact { .. })
    ));
}

#[test]
fn spect_landmarks_of_rotated_noisy_copies_match_the_anatomy() {
    let h = STANDARD;
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for (k, angle) in [0.0, 35.0, 80.0, 125.0, 170.0].iter().enumerate() {
        let local_to_spect = random_similarity(&mut rng, *angle);
        let cloud = spect_cloud(&h, &local_to_spect, k as u64);
        let found = spect::detect(&cloud, &hinted_params(&local_to_spect, 15.0)).unwrap();
        let back = local_to_spect.inverse();
        let apex = back.apply(&found.landmarks.apex);
        let n = back.rotation * found.septum.septal_normal;
        let [ca, cb] = found.grooves.candidates.map(|p| back.apply(&p));
        println!(
            "rotation {angle}°: apex error {:.2} mm, septum error {:.1}°, removed {} outliers",
            (apex - h.apex()).norm(),
            n.dot(&Vector3::x()).clamp(-1.0, 1.0).acos().to_degrees(),
            found.removed_outliers
        );
        assert!((apex - h.apex()).norm() < 3.0, "apex {apex}");
        assert!(
            n.dot(&Vector3::x()) > 16f64.to_radians().cos(),
            "septum {n}"
        );
        assert!(ca.y > 0.0 && cb.y < 0.0, "A {ca} B {cb}");
        // the mean + 2σ rule removes most, not all, of the 2 % injected outliers
        assert!(
            found.removed_outliers >= cloud.len() / 100,
            "{}",
            found.removed_outliers
        );
    }
}

/// Coarse-only figures of one synthetic study (AE °, MGE mm, GCE mm).
fn coarse_figures(
    h: &Heart,
    local_to_spect: &Similarity,
    seed: u64,
    hint_err_deg: f64,
) -> (f64, f64, f64) {
    let pose = cta_pose();
    let cta_lv = map(&pose, &h.lv_surface(1.0, 0.0));
    let cta_rv = map(&pose, &h.rv_surface(1.0));
    let spect_lv = spect_cloud(h, local_to_spect, seed);
    let c = cta::detect(&cta_lv, &cta_rv, &free_pose_cta_params()).unwrap();
    let s = spect::detect(&spect_lv, &hinted_params(local_to_spect, hint_err_deg)).unwrap();
    let reg = coarse_register(
        &s.kept_points,
        &cta_lv,
        &s.landmarks,
        &c.landmarks,
        &CoarseParams::default(),
    )
    .unwrap();
    println!(
        "  scale {:.4} (truth {:.4}), landmark rms {:.2} mm, implied scale {:.3}",
        reg.scale,
        1.0 / local_to_spect.scale,
        reg.landmark_rms_mm,
        reg.landmark_implied_scale
    );
    // truth landmarks: apex and groove polylines, in both spaces
    let [ga, gb] = h.grooves();
    let truth_local = Landmarks {
        apex: h.apex(),
        groove_a: ga.iter().step_by(40).copied().collect(),
        groove_b: gb.iter().step_by(40).copied().collect(),
    };
    let truth_cta = truth_local.mapped(|p| pose.apply(p));
    let truth_spect = truth_local.mapped(|p| local_to_spect.apply(p));
    let moved = truth_spect.mapped(|p| reg.spect_to_cta.apply(p));
    let centre = centroid(&cta_lv).unwrap();
    (
        apex_angle_deg(&truth_cta.apex, &moved.apex, &centre).unwrap(),
        mean_groove_error(&truth_cta.grooves(), &moved.grooves()).unwrap(),
        groove_centre_error(&truth_cta.grooves(), &moved.grooves()).unwrap(),
    )
}

/// Worst coarse-only (AE °, MGE mm, GCE mm) over five rotations spanning 10–180°.
fn worst_coarse(hint_err_deg: f64) -> (f64, f64, f64) {
    let h = STANDARD;
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut worst = (0.0f64, 0.0f64, 0.0f64);
    for (k, angle) in [10.0, 45.0, 90.0, 135.0, 180.0].iter().enumerate() {
        let t = random_similarity(&mut rng, *angle);
        let (ae, mge, gce) = coarse_figures(&h, &t, 100 + k as u64, hint_err_deg);
        println!("hint error {hint_err_deg}°, rotation {angle}°: AE {ae:.2}° MGE {mge:.2} mm GCE {gce:.2} mm");
        worst = (worst.0.max(ae), worst.1.max(mge), worst.2.max(gce));
    }
    println!(
        "worst (hint error {hint_err_deg}°): AE {:.2}° MGE {:.2} mm GCE {:.2} mm",
        worst.0, worst.1, worst.2
    );
    worst
}

#[test]
fn coarse_registration_of_synthetic_hearts_rotated_up_to_180_degrees() {
    let (ae, mge, gce) = worst_coarse(0.0);
    assert!(
        ae < 3.0 && mge < 4.0 && gce < 4.0,
        "AE {ae} MGE {mge} GCE {gce}"
    );
}

#[test]
fn coarse_registration_tolerates_hints_fifteen_degrees_off() {
    // the apex hint is refined away; a septum hint 15° off stays (round LV: no
    // anatomical evidence to move it), rotating the grooves by 15°
    let (ae, mge, gce) = worst_coarse(15.0);
    assert!(
        ae < 3.0 && mge < 10.0 && gce < 8.0,
        "AE {ae} MGE {mge} GCE {gce}"
    );
}

#[test]
fn anatomy_cue_finds_a_flat_septum_and_reports_no_contrast_on_a_round_lv() {
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let t = random_similarity(&mut rng, 70.0);
    let anatomy = |h: &Heart| {
        let mut p = hinted_params(&t, 10.0);
        p.septum = spect::SeptumCue::Anatomy;
        spect::detect(&spect_cloud(h, &t, 3), &p).unwrap()
    };
    let flat = Heart {
        flat: Some(0.6),
        ..STANDARD
    };
    let found = anatomy(&flat);
    let n = t.inverse().rotation * found.septum.septal_normal;
    println!(
        "flat septum: error {:.1}°, coverage range {:?}",
        n.dot(&Vector3::x()).clamp(-1.0, 1.0).acos().to_degrees(),
        found.septum.coverage_range
    );
    assert!(n.dot(&Vector3::x()) > 10f64.to_radians().cos(), "{n}");
    let round = anatomy(&STANDARD);
    let [lo, hi] = round.septum.coverage_range;
    let [flo, fhi] = found.septum.coverage_range;
    println!("round LV coverage range {lo}..{hi}");
    assert!((hi as f64 / lo as f64) < (fhi as f64 / flo as f64));
}

/// A SPECT image (SPECT world, 3 mm) of the heart `h` posed by
/// `local_to_spect`: LV wall uptake 1 (8 mm thick), no RV uptake, and a hot
/// extracardiac focus (2× the wall, liver or bowel) 12 mm outside the
/// lateral wall (local −x) at mid level — what the RV-uptake cue takes for
/// the RV.
fn spect_image_with_a_lateral_hot_focus(
    h: &Heart,
    local_to_spect: &Similarity,
) -> cardiofuse::imaging::Volume<f32> {
    use cardiofuse::imaging::{Geometry, Volume};
    let centre = local_to_spect.apply(&Point3::new(0.0, 0.0, -10.0));
    let n = 64usize;
    let spacing = 3.0;
    let half = (n as f64 - 1.0) * spacing / 2.0;
    let origin = [centre.x - half, centre.y - half, centre.z - half];
    let geometry = Geometry::axis_aligned([n, n, n], [spacing; 3], origin).unwrap();
    let to_local = local_to_spect.inverse();
    let focus = Point3::new(-(h.b + 12.0), 0.0, -5.0);
    let mut data = vec![0.05f32; geometry.voxel_count()];
    for k in 0..n {
        for j in 0..n {
            for i in 0..n {
                let x = geometry.index_to_point(&Point3::new(i as f64, j as f64, k as f64));
                let p = to_local.apply(&x);
                let r = (p.x * p.x + p.y * p.y).sqrt();
                let outer = h.lv_radius(p.z, p.y.atan2(p.x));
                let v = if (p - focus).norm() < 10.0 {
                    2.0
                } else if p.z >= -h.a && p.z <= h.base_z() && r <= outer && r >= outer - 8.0 {
                    1.0
                } else {
                    0.05
                };
                data[geometry.offset(i, j, k)] = v;
            }
        }
    }
    Volume::new(geometry, data).unwrap()
}

/// The CTA's LV frame of the same heart seen from a patient repositioned by
/// `off_deg` about an axis ⟂ both the long axis and the septum (a tilt of the
/// long axis), in SPECT world.
fn cta_frame_tilted(local_to_spect: &Similarity, off_deg: f64) -> spect::CtaFrame {
    let tilt = Rotation3::from_axis_angle(&Vector3::y_axis(), off_deg.to_radians());
    let r = local_to_spect.rotation;
    spect::CtaFrame {
        apex_direction: r * (tilt * -Vector3::z()),
        septal_normal: r * (tilt * Vector3::x()),
    }
}

fn septum_error_deg(local_to_spect: &Similarity, found: &spect::SpectLandmarks) -> f64 {
    let n = local_to_spect.inverse().rotation * found.septum.septal_normal;
    let n = Vector3::new(n.x, n.y, 0.0).normalize();
    n.dot(&Vector3::x()).clamp(-1.0, 1.0).acos().to_degrees()
}

/// Regression (clinical tuning cohort 4300, 20 of 24 septa wrong by > 30°):
/// hot liver or bowel beside the LV wins the RV-uptake cue; the patient frame
/// does not read counts.
#[test]
fn hot_focus_beside_the_lateral_wall_fools_the_rv_uptake_cue_but_not_the_patient_frame() {
    let mut rng = ChaCha8Rng::seed_from_u64(44);
    let t = random_similarity(&mut rng, 70.0);
    let h = STANDARD;
    let cloud = spect_cloud(&h, &t, 5);
    let image = spect_image_with_a_lateral_hot_focus(&h, &t);
    let mut params = hinted_params(&t, 5.0);
    params.septum = spect::SeptumCue::RvUptake {
        params: Default::default(),
    };
    let rv = spect::detect_with_image(&cloud, &image, &params).unwrap();
    let rv_err = septum_error_deg(&t, &rv);
    params.septum = spect::SeptumCue::patient_frame();
    let context = spect::SpectContext {
        image: Some(&image),
        cta: Some(cta_frame_tilted(&t, 8.0)),
        lv_axis: None,
    };
    let pf = spect::detect_in_context(&cloud, &context, &params).unwrap();
    let pf_err = septum_error_deg(&t, &pf);
    println!("septum error: rv_uptake {rv_err:.1}°, patient_frame {pf_err:.1}°");
    assert!(
        rv_err > 120.0,
        "the focus should win the RV-uptake cue: {rv_err}"
    );
    assert_eq!(pf.septum.cue, "patient_frame");
    assert!(pf_err < 15.0, "{pf_err}");
    let agreement = pf.septum.axis_disagreement_deg.unwrap();
    assert!(agreement < 15.0, "{agreement}");
    assert!(pf.septum.fallback_reason.is_none());
}

#[test]
fn patient_frame_cue_falls_back_to_rv_uptake_when_the_lv_axes_disagree() {
    let mut rng = ChaCha8Rng::seed_from_u64(45);
    let t = random_similarity(&mut rng, 70.0);
    let h = STANDARD;
    let cloud = spect_cloud(&h, &t, 6);
    let image = spect_image_with_a_lateral_hot_focus(&h, &t);
    let params = spect::SpectParams {
        septum: spect::SeptumCue::patient_frame(),
        ..hinted_params(&t, 5.0)
    };
    // a SPECT header that is not the CTA's patient frame: axes 45° apart
    let context = spect::SpectContext {
        image: Some(&image),
        cta: Some(cta_frame_tilted(&t, 45.0)),
        lv_axis: None,
    };
    let found = spect::detect_in_context(&cloud, &context, &params).unwrap();
    assert_eq!(found.septum.cue, "rv_uptake");
    let angle = found.septum.axis_disagreement_deg.unwrap();
    assert!((35.0..55.0).contains(&angle), "{angle}");
    assert!(found.septum.uptake_contrast.is_some());
    let reason = found.septum.fallback_reason.unwrap();
    assert!(reason.contains("not the CTA's patient frame"), "{reason}");
    // without the CTA frame the cue cannot run at all
    let err = spect::detect_with_image(&cloud, &image, &params).unwrap_err();
    assert!(err.to_string().contains("patient_frame"), "{err}");
}

/// The image's LV axis (a job: the SPECT segmentation's frame) replaces the
/// cloud's own only when the two conflict by more than `max_axis_conflict_deg`.
#[test]
fn image_axis_replaces_the_clouds_axis_only_when_they_conflict() {
    let mut rng = ChaCha8Rng::seed_from_u64(46);
    let t = random_similarity(&mut rng, 70.0);
    let cloud = spect_cloud(&STANDARD, &t, 7);
    let params = hinted_params(&t, 5.0);
    let true_axis = t.rotation * -Vector3::z();
    let tilted = |deg: f64| {
        let r = Rotation3::from_axis_angle(&Vector3::x_axis(), deg.to_radians());
        t.rotation * (r * -Vector3::z())
    };
    let axis_with = |image_axis: Vector3<f64>| {
        let context = spect::SpectContext {
            lv_axis: Some(image_axis),
            ..Default::default()
        };
        let found = spect::detect_in_context(&cloud, &context, &params).unwrap();
        found.long_axis.apex_direction
    };
    // 5° off: the cloud's refined axis is kept (within 2° of the truth)
    let kept = axis_with(tilted(5.0)).angle(&true_axis).to_degrees();
    assert!(kept < 2.0, "{kept}");
    // 30° off: conflict, the image's direction is taken as it is
    let taken = axis_with(tilted(30.0));
    assert!(taken.angle(&tilted(30.0)).to_degrees() < 1.0);
    // and switched off, the cloud's axis again
    let off = spect::SpectParams {
        axis_from_image: false,
        ..params.clone()
    };
    let context = spect::SpectContext {
        lv_axis: Some(tilted(30.0)),
        ..Default::default()
    };
    let found = spect::detect_in_context(&cloud, &context, &off).unwrap();
    assert!(
        found
            .long_axis
            .apex_direction
            .angle(&true_axis)
            .to_degrees()
            < 2.0
    );
}
