//! [`find_lv_frame`] on the basic phantom's SPECT made to look like clinical
//! studies (issue 15: 64³ at 6.4 mm, reoriented by a workstation): an oblique
//! short-axis grid, a transaxial grid, a hot focus and a liver touching the
//! inferior wall, an apex cut by the field of view; and studies without an LV.
//! Each compares the frame with the phantom's truth apex and base centre.

use super::*;
use crate::imaging::resample::resample;
use crate::imaging::{Geometry, Interpolation};
use crate::phantom::{generate, GridSpec, PhantomConfig, Preset};
use crate::segmentation::lv_locate::gaussian_smooth;
use crate::segmentation::SPECT_LV_LABEL;
use nalgebra::{Matrix3, Rotation3};

/// A SPECT study with its truth (SPECT world).
#[derive(Clone)]
struct Study {
    spect: Volume<f32>,
    labels: Volume<u8>,
    apex: Point3<f64>,
    base: Point3<f64>,
    /// Unit vector ⟂ the long axis towards the inferior wall.
    inferior: Vector3<f64>,
    fwhm_mm: f64,
    /// 99th percentile of the counts in the truth myocardium, as generated.
    peak: f32,
}

impl Study {
    fn truth_axis(&self) -> Vector3<f64> {
        (self.base - self.apex).normalize()
    }

    /// Where the inferior wall's epicardium is at mid-length: walking from the
    /// axis towards `inferior` until the truth myocardium is left behind.
    fn inferior_epicardium(&self) -> Point3<f64> {
        let centre = self.apex + (self.base - self.apex) * 0.5;
        let g = &self.labels.geometry;
        let mut seen = false;
        for step in 0..400 {
            let p = centre + self.inferior * (0.5 * step as f64);
            let q = g.point_to_index(&p);
            let r: [i64; 3] = std::array::from_fn(|a| q[a].round() as i64);
            if (0..3).any(|a| r[a] < 0 || r[a] as usize >= g.dims[a]) {
                break;
            }
            let myo =
                *self.labels.at(r[0] as usize, r[1] as usize, r[2] as usize) == SPECT_LV_LABEL;
            if myo {
                seen = true;
            } else if seen {
                return p;
            }
        }
        panic!("no inferior wall found along the truth's inferior direction");
    }
}

/// A basic-family study: SPECT 64³ at `spacing` mm (the CTA as small as the
/// generator allows: only the SPECT is used).
fn basic_study(seed: u64, spacing: f64) -> Study {
    let mut config = PhantomConfig::preset(Preset::Small, seed);
    config.cta_grid = GridSpec {
        dims: [80, 80, 80],
        spacing: [1.6; 3],
    };
    config.spect_grid = GridSpec {
        dims: [64; 3],
        spacing: [spacing; 3],
    };
    let p = generate(&config).unwrap();
    let l = &p.truth.landmarks.spect;
    let (apex, base) = (Point3::from(l.apex_mm), Point3::from(l.base_centre_mm));
    let axis = (base - apex).normalize();
    let mean = |pts: &[[f64; 3]]| {
        pts.iter()
            .fold(Vector3::zeros(), |s, p| s + Vector3::from(*p))
            / pts.len() as f64
    };
    // the two grooves lie on the septal side; anterior minus inferior points up
    let down = mean(&l.inferior_groove_mm) - mean(&l.anterior_groove_mm);
    let inferior = (down - axis * down.dot(&axis)).normalize();
    let mut myo: Vec<f32> = p
        .spect
        .data
        .iter()
        .zip(&p.spect_labels.data)
        .filter(|(_, &l)| l == SPECT_LV_LABEL)
        .map(|(&c, _)| c)
        .collect();
    let peak = quantile_f32(&mut myo, 0.99);
    Study {
        peak,
        spect: p.spect,
        labels: p.spect_labels,
        apex,
        base,
        inferior,
        fwhm_mm: p.anatomy.spect().fwhm_mm,
    }
}

/// The same voxels with the world turned by `rotation` about the grid centre: a
/// short-axis grid whose direction cosines are oblique, as a workstation writes it.
fn reoriented(s: &Study, rotation: &Rotation3<f64>) -> Study {
    let g = &s.spect.geometry;
    let c = g.centre();
    let turn = |p: &Point3<f64>| c + rotation * (p - c);
    let origin = turn(&g.origin_point());
    let geometry = Geometry::new(
        g.dims,
        g.spacing,
        [origin.x, origin.y, origin.z],
        rotation.matrix() * g.direction_matrix(),
    )
    .unwrap();
    Study {
        spect: Volume {
            geometry: geometry.clone(),
            data: s.spect.data.clone(),
        },
        labels: Volume {
            geometry,
            data: s.labels.data.clone(),
        },
        apex: turn(&s.apex),
        base: turn(&s.base),
        inferior: rotation * s.inferior,
        ..s.clone()
    }
}

/// The same world resampled on a grid turned by `rotation` (same centre, dims,
/// spacing): the LV's long axis runs obliquely through the grid, as in a
/// transaxial reconstruction.
fn resliced(s: &Study, rotation: &Rotation3<f64>) -> Study {
    let g = &s.spect.geometry;
    let c = g.centre();
    let direction: Matrix3<f64> = rotation.matrix() * g.direction_matrix();
    let half = Vector3::from_fn(|a, _| 0.5 * (g.dims[a] as f64 - 1.0) * g.spacing[a]);
    let origin = c - direction * half;
    let geometry =
        Geometry::new(g.dims, g.spacing, [origin.x, origin.y, origin.z], direction).unwrap();
    let identity = |p: &Point3<f64>| *p;
    let spect = resample(
        &s.spect,
        &geometry,
        &identity,
        Interpolation::Trilinear,
        0.0,
    );
    let labels = resample(
        &s.labels.map(|&l| l as f32),
        &geometry,
        &identity,
        Interpolation::Nearest,
        0.0,
    )
    .map(|&l| l.round() as u8);
    Study {
        spect,
        labels,
        ..s.clone()
    }
}

/// Adds a solid ellipsoid of uptake (semi-axes `radii` along `frame`'s columns),
/// blurred by the study's resolution, whose peak is `ratio` × the myocardial peak.
fn with_organ(
    s: &Study,
    centre: Point3<f64>,
    frame: &Matrix3<f64>,
    radii: [f64; 3],
    ratio: f32,
) -> Study {
    let g = &s.spect.geometry;
    let [nx, ny, _] = g.dims;
    let mut organ: Vec<f32> = (0..g.voxel_count())
        .map(|v| {
            let p = g.index_to_point(&Point3::new(
                (v % nx) as f64,
                ((v / nx) % ny) as f64,
                (v / (nx * ny)) as f64,
            ));
            let d = frame.transpose() * (p - centre);
            let q: f64 = (0..3).map(|a| (d[a] / radii[a]).powi(2)).sum();
            if q <= 1.0 {
                1.0
            } else {
                0.0
            }
        })
        .collect();
    let sigma_mm = s.fwhm_mm / (8.0f64.ln() * 2.0).sqrt();
    gaussian_smooth(
        &mut organ,
        g.dims,
        std::array::from_fn(|a| sigma_mm / g.spacing[a]),
    );
    let top = organ.iter().copied().fold(0.0f32, f32::max);
    let scale = ratio * s.peak / top;
    let mut out = s.clone();
    for (c, o) in out.spect.data.iter_mut().zip(&organ) {
        *c += (o * scale).round();
    }
    out
}

/// A frame ⟂ `inferior` for an organ below the LV: its first axis points inferior.
fn organ_frame(s: &Study) -> Matrix3<f64> {
    let a = s.truth_axis();
    let u = s.inferior;
    Matrix3::from_columns(&[u, a, u.cross(&a)])
}

/// The study with its field of view cut `mm` into the LV beyond the apex (the
/// slices past a plane ⟂ the grid axis closest to the long axis dropped).
fn apex_cut(s: &Study, mm: f64) -> Study {
    let g = &s.spect.geometry;
    let axis = s.truth_axis();
    let dir = g.direction_matrix();
    let along = (0..3)
        .max_by(|&a, &b| {
            dir.column(a)
                .dot(&axis)
                .abs()
                .total_cmp(&dir.column(b).dot(&axis).abs())
        })
        .unwrap();
    let apex_index = g.point_to_index(&s.apex)[along];
    let step_into_lv = dir.column(along).dot(&axis).signum();
    // keep the index range from the cut plane towards the base
    let cut = apex_index + step_into_lv * mm / g.spacing[along];
    let (lo, hi) = if step_into_lv > 0.0 {
        (cut.ceil() as usize, g.dims[along] - 1)
    } else {
        (0, cut.floor() as usize)
    };
    let mut dims = g.dims;
    dims[along] = hi - lo + 1;
    let mut first = [0.0; 3];
    first[along] = lo as f64;
    let origin = g.index_to_point(&Point3::from(first));
    let geometry = Geometry::new(dims, g.spacing, [origin.x, origin.y, origin.z], dir).unwrap();
    let crop = |data: &dyn Fn(usize) -> f32| -> Vec<f32> {
        let mut out = Vec::with_capacity(dims.iter().product());
        for k in 0..dims[2] {
            for j in 0..dims[1] {
                for i in 0..dims[0] {
                    let mut ijk = [i, j, k];
                    ijk[along] += lo;
                    out.push(data(g.offset(ijk[0], ijk[1], ijk[2])));
                }
            }
        }
        out
    };
    let spect = crop(&|o| s.spect.data[o]);
    let labels = crop(&|o| s.labels.data[o] as f32);
    Study {
        spect: Volume {
            geometry: geometry.clone(),
            data: spect,
        },
        labels: Volume {
            geometry,
            data: labels.iter().map(|&l| l as u8).collect(),
        },
        ..s.clone()
    }
}

/// Axis angle (degrees) and apex distance (mm) of the frame from the truth.
fn errors(f: &LvFrame, s: &Study) -> (f64, f64) {
    let angle = f
        .axis
        .dot(&s.truth_axis())
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees();
    (angle, (f.apex - s.apex).norm())
}

fn assert_found(s: &Study, max_deg: f64, max_apex_mm: f64, what: &str) -> LvFrame {
    let f = find_lv_frame(&s.spect).unwrap_or_else(|e| panic!("{what}: {e}"));
    let (angle, apex) = errors(&f, s);
    assert!(angle < max_deg, "{what}: axis off by {angle:.1}°");
    assert!(apex < max_apex_mm, "{what}: apex off by {apex:.1} mm");
    // the normalisation reference is the myocardium's, not a brighter organ's
    let truth_peak = s.peak;
    assert!(
        f.peak_counts <= 1.25 * truth_peak && f.peak_counts >= 0.75 * truth_peak,
        "{what}: peak {} against the myocardium's {truth_peak}",
        f.peak_counts
    );
    f
}

/// Seeds of the basic family these tests were developed on.
const SEEDS: [u64; 2] = [11, 12];

/// Regression test for issue 15 ("no LV myocardium found" on every realistic
/// study): a short-axis study whose direction cosines are oblique.
#[test]
fn oblique_short_axis_grid_at_clinical_resolution_is_found() {
    for seed in SEEDS {
        let s = basic_study(seed, 6.4);
        let r = Rotation3::from_euler_angles(0.5, -0.7, 1.1);
        assert_found(&reoriented(&s, &r), 8.0, 10.0, &format!("seed {seed}"));
    }
}

#[test]
fn transaxial_grid_with_the_long_axis_oblique_is_found() {
    for seed in SEEDS {
        let s = basic_study(seed, 6.4);
        // the long axis ~50° from every grid axis, as in an unreoriented study
        let r = Rotation3::from_axis_angle(
            &Unit::new_normalize(Vector3::new(1.0, -1.0, 0.3)),
            55f64.to_radians(),
        );
        assert_found(&resliced(&s, &r), 8.0, 10.0, &format!("seed {seed}"));
    }
}

/// Issue 15: a bowel focus hotter than the myocardium touching the inferior wall.
#[test]
fn hot_focus_touching_the_inferior_wall_is_not_taken_for_the_lv() {
    for seed in SEEDS {
        let s = basic_study(seed, 6.4);
        let radius = 12.0;
        let centre = s.inferior_epicardium() + s.inferior * radius;
        let hot = with_organ(&s, centre, &organ_frame(&s), [radius; 3], 1.5);
        assert_found(&hot, 8.0, 10.0, &format!("seed {seed}"));
    }
}

/// Issue 15: liver activity at half the myocardial peak against the inferior wall.
#[test]
fn liver_at_half_maximum_touching_the_inferior_wall_is_cut_free() {
    for seed in SEEDS {
        let s = basic_study(seed, 6.4);
        let radii = [45.0, 70.0, 60.0];
        let centre = s.inferior_epicardium() + s.inferior * radii[0];
        let liver = with_organ(&s, centre, &organ_frame(&s), radii, 0.5);
        assert_found(&liver, 8.0, 10.0, &format!("seed {seed}"));
    }
}

#[test]
fn apex_cut_by_the_field_of_view_still_gives_the_axis() {
    for seed in SEEDS {
        let s = basic_study(seed, 6.4);
        let cut = apex_cut(&s, 10.0);
        // the apex cannot be nearer than the cut plane; the axis must hold
        assert_found(&cut, 10.0, 25.0, &format!("seed {seed}"));
    }
}

#[test]
fn basic_short_axis_study_at_the_small_preset_spacing_is_found() {
    for seed in SEEDS {
        let s = basic_study(seed, 3.2);
        assert_found(&s, 8.0, 8.0, &format!("seed {seed}"));
    }
}

/// A body with a liver, a stomach and a hot bowel focus, blurred, with Poisson-like
/// noise, and no heart: 64³ at 6.4 mm.
fn study_without_heart(seed: u64) -> Volume<f32> {
    let g = Geometry::new(
        [64; 3],
        [6.4; 3],
        [-201.6; 3],
        *Rotation3::from_euler_angles(0.3, 0.2, -0.4).matrix(),
    )
    .unwrap();
    let [nx, ny, _] = g.dims;
    let organs = [
        // (centre, semi-axes, counts): body, liver, stomach, bowel focus
        (Point3::new(0.0, 0.0, 0.0), [160.0, 110.0, 190.0], 8.0),
        (Point3::new(-60.0, 20.0, -40.0), [70.0, 50.0, 60.0], 60.0),
        (Point3::new(60.0, 10.0, -30.0), [35.0, 25.0, 30.0], 45.0),
        (Point3::new(20.0, -30.0, -90.0), [12.0, 12.0, 12.0], 150.0),
    ];
    let mut data: Vec<f32> = (0..g.voxel_count())
        .map(|v| {
            let p = g.index_to_point(&Point3::new(
                (v % nx) as f64,
                ((v / nx) % ny) as f64,
                (v / (nx * ny)) as f64,
            ));
            organs
                .iter()
                .filter(|(c, r, _)| {
                    (0..3).map(|a| ((p[a] - c[a]) / r[a]).powi(2)).sum::<f64>() <= 1.0
                })
                .map(|o| o.2)
                .fold(0.0, f32::max)
        })
        .collect();
    gaussian_smooth(&mut data, g.dims, [12.0 / 2.355 / 6.4; 3]);
    // deterministic noise of Poisson size (σ = √mean)
    let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    for x in data.iter_mut() {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        let uniform = (state >> 11) as f64 / (1u64 << 53) as f64;
        *x = (*x + (x.sqrt() * (uniform as f32 - 0.5) * 3.46))
            .max(0.0)
            .round();
    }
    Volume { geometry: g, data }
}

/// A study without a visible LV (solid organs and noise only) is an error that
/// names the stage and the reason, not a frame on the liver or the hot focus.
#[test]
fn study_without_an_lv_is_a_clear_error() {
    for seed in [1, 2] {
        match find_lv_frame(&study_without_heart(seed)) {
            Err(e @ SegmentationError::LvNotFound { .. }) => {
                let text = e.to_string();
                assert!(text.starts_with("LV finding:"), "{text}");
            }
            other => panic!("expected LvNotFound, got {other:?}"),
        }
    }
}

/// Hostile input (issue 15 review): a 64³ study declaring 50 mm voxels (3.2 m
/// field of view) would have made the 4 mm work grid 5·10⁸ voxels; it is now a
/// clear error before anything is allocated.
#[test]
fn study_whose_spacing_makes_a_metres_wide_field_is_refused_before_allocating() {
    let geometry = Geometry {
        dims: [64, 64, 64],
        spacing: [50.0, 50.0, 50.0],
        origin: [0.0; 3],
        direction: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
    };
    let spect = Volume {
        data: vec![1.0f32; 64 * 64 * 64],
        geometry,
    };
    match find_lv_frame(&spect) {
        Err(e @ SegmentationError::LvNotFound { .. }) => {
            let text = e.to_string();
            assert!(text.contains("field of view is 3200 mm"), "{text}");
        }
        other => panic!("expected LvNotFound, got {other:?}"),
    }
}
