//! CTA landmarks make no "LV axis along k" or "heart in a fixed pose" assumption:
//! turning the heart from a vertical (20° from the body axis) to a horizontal (70°)
//! position turns the landmarks with it. Feet-first studies need no test here: the
//! landmarks see LPS point clouds, which do not depend on how the grid was written
//! (the segmentation tests cover that).

use cardiofuse::landmarks::cta;
use cardiofuse::phantom::{generate, GridSpec, PhantomConfig, Preset, SurfacePart};
use nalgebra::{Point3, Rotation3, Unit, Vector3};

#[test]
fn cta_landmarks_of_vertical_and_horizontal_hearts_turn_with_the_heart() {
    for seed in [21u64, 22] {
        let mut cfg = PhantomConfig::preset(Preset::Small, seed);
        cfg.cta_grid = GridSpec {
            dims: [64, 64, 48],
            spacing: [3.2, 3.2, 4.0],
        };
        cfg.spect_grid = GridSpec {
            dims: [32, 32, 32],
            spacing: [6.4, 6.4, 6.4],
        };
        let ph = generate(&cfg).unwrap();
        let lv = ph
            .lv_surface
            .cta_points_of(&[SurfacePart::LvEpicardium, SurfacePart::LvBase]);
        let rv = ph.rv_surface.cta.clone();
        let params = cta::CtaParams::default();
        let base = cta::detect(&lv, &rv, &params).unwrap();
        let centre = Point3::from(ph.truth.landmarks.cta.lv_centre_mm);
        let axis = base.long_axis.apex_direction;
        let now = axis.z.abs().acos().to_degrees();
        for tilt in [20.0f64, 70.0] {
            // turn about the LV centre in the plane of the LV axis and the body axis
            let turn = Unit::new_normalize(Vector3::z().cross(&axis) * axis.z.signum());
            let r = Rotation3::from_axis_angle(&turn, (tilt - now).to_radians());
            let moved = |p: &Point3<f64>| centre + r * (p - centre);
            let lv_t: Vec<Point3<f64>> = lv.iter().map(moved).collect();
            let rv_t: Vec<Point3<f64>> = rv.iter().map(moved).collect();
            let got = cta::detect(&lv_t, &rv_t, &params).unwrap();
            let a = got.long_axis.apex_direction;
            assert!(
                (a.z.abs().acos().to_degrees() - tilt).abs() < 3.0,
                "seed {seed}: axis {a} is not {tilt}° from the body axis"
            );
            let expect = base.landmarks.mapped(moved);
            for (p, q) in got.landmarks.ordered().iter().zip(expect.ordered()) {
                assert!(
                    (p - q).norm() < 1.0,
                    "seed {seed}, tilt {tilt}: landmark {p} vs {q}"
                );
            }
        }
    }
}
