//! The clinical family checked feature by feature against its own truth, and
//! its oblique / flipped grids read back through NIfTI and DICOM (here and,
//! with `CARDIOFUSE_TEST_PYTHON`, with nibabel and pydicom).

use cardiofuse::imaging::{load_study, read_nifti, LoadOptions, Volume};
use cardiofuse::phantom::anatomy::Tissue;
use cardiofuse::phantom::clinical::{FocusKind, LvEnd, SpectOrientation};
use cardiofuse::phantom::output::{files, write_study, OutputFormat};
use cardiofuse::phantom::params::PatientParams;
use cardiofuse::phantom::{self, Family, Phantom, PhantomConfig, Preset, Truth};
use nalgebra::{Matrix3, Point3, Vector3};
use std::path::{Path, PathBuf};
use std::process::Command;

fn config(seed: u64) -> PhantomConfig {
    PhantomConfig::family_preset(Family::Clinical, Preset::Small, seed)
}

/// The first seed from `from` whose drawn parameters satisfy `pred`.
fn seed_where(from: u64, pred: impl Fn(&PatientParams) -> bool) -> u64 {
    (from..from + 2000)
        .find(|&s| pred(&phantom::draw_params(&config(s))))
        .expect("some seed has the property")
}

fn generate(seed: u64) -> Phantom {
    phantom::generate(&config(seed)).unwrap()
}

fn angle_deg(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    (a.dot(b) / (a.norm() * b.norm()))
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees()
}

fn orientation(p: &PatientParams) -> SpectOrientation {
    p.clinical.as_ref().unwrap().spect.orientation
}

/// LV long axis (apex → base) in SPECT world from the truth alone: Rᵀ·H·ẑ.
fn truth_lv_axis_spect(t: &Truth) -> Vector3<f64> {
    let r = t
        .spect_to_cta
        .similarity_spect_to_cta
        .to_similarity()
        .rotation;
    let h = Matrix3::from_fn(|i, j| t.heart_frame.rotation[i][j]);
    r.transpose() * h.column(2)
}

fn python() -> Option<PathBuf> {
    match std::env::var_os("CARDIOFUSE_TEST_PYTHON") {
        None => {
            eprintln!("skipping the pydicom/nibabel check: CARDIOFUSE_TEST_PYTHON is unset");
            None
        }
        Some(p) => Some(PathBuf::from(p)),
    }
}

fn python_check(dir: &Path) {
    let Some(py) = python() else { return };
    let script =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/phantom_clinical_check.py");
    let out = Command::new(&py)
        .arg(script)
        .arg(dir)
        .output()
        .unwrap_or_else(|e| panic!("{} cannot run: {e}", py.display()));
    assert!(
        out.status.success(),
        "phantom_clinical_check.py failed:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    println!("{}", String::from_utf8_lossy(&out.stdout));
}

/// Every `step`-th voxel of `read` lies, in world terms, on a voxel of
/// `original` with the same value (the grids may differ in index order).
fn same_voxels_in_world(read: &Volume<f32>, original: &Volume<f32>, step: usize) {
    let g = &read.geometry;
    assert_eq!(read.data.len(), original.data.len());
    for n in (0..read.data.len()).step_by(step) {
        let (i, j, k) = (
            n % g.dims[0],
            (n / g.dims[0]) % g.dims[1],
            n / (g.dims[0] * g.dims[1]),
        );
        let world = g.index_to_point(&Point3::new(i as f64, j as f64, k as f64));
        let ijk = original.geometry.point_to_index(&world);
        let r = [ijk.x.round(), ijk.y.round(), ijk.z.round()];
        assert!(
            (ijk - Point3::from(r)).amax() < 1e-3,
            "voxel {i},{j},{k} of the file falls between generator voxels: {ijk}"
        );
        let v = original.at(r[0] as usize, r[1] as usize, r[2] as usize);
        assert_eq!(read.data[n], *v, "voxel {i},{j},{k}");
    }
}

#[test]
fn oblique_short_axis_spect_has_the_truth_lv_axis_along_k_and_survives_nifti_and_dicom() {
    let seed = seed_where(0, |p| {
        let cl = p.clinical.as_ref().unwrap();
        orientation(p) == SpectOrientation::ShortAxis
            && cl.spect.cut.is_none()
            && p.spect.sax_tilt_deg > 2.0
    });
    let p = generate(seed);
    let t = &p.truth;
    let g = &p.spect.geometry;
    assert_eq!(g, &t.spect_geometry);
    let d = g.direction_matrix();
    // oblique: no index axis along a patient axis
    assert!(d.amax() < 0.99, "seed {seed}: {d}");
    assert!((d.determinant() - 1.0).abs() < 1e-9);
    let k = d.column(2).into_owned();
    let tilt = angle_deg(&k, &truth_lv_axis_spect(t));
    assert!(
        (tilt - t.generator.spect.sax_tilt_deg).abs() < 1e-6,
        "{tilt} vs {}",
        t.generator.spect.sax_tilt_deg
    );
    // the landmarks (through the non-rigid truth) agree to a few degrees
    let lm = &t.landmarks.spect;
    let landmark_axis = Point3::from(lm.base_centre_mm) - Point3::from(lm.apex_mm);
    assert!(angle_deg(&k, &landmark_axis) < t.generator.spect.sax_tilt_deg + 5.0);
    // apex at low k, base at high k
    let apex_k = g.point_to_index(&Point3::from(lm.apex_mm)).z;
    let base_k = g.point_to_index(&Point3::from(lm.base_centre_mm)).z;
    assert!(apex_k < base_k);
    // the rendered myocardium sits where the truth says
    let mut centroid = Vector3::zeros();
    let mut n = 0.0;
    for (idx, &l) in p.spect_labels.data.iter().enumerate() {
        if l == 1 {
            let (i, j, kk) = (idx % 64, (idx / 64) % 64, idx / 4096);
            centroid += g
                .index_to_point(&Point3::new(i as f64, j as f64, kk as f64))
                .coords;
            n += 1.0;
        }
    }
    assert!(n > 100.0);
    let lv_axis_mid = 0.5 * (Vector3::from(lm.apex_mm) + Vector3::from(lm.base_centre_mm));
    let off = centroid / n - lv_axis_mid;
    assert!(
        off.norm() < 12.0,
        "myocardium centroid {off} mm from the axis mid-point"
    );

    let dir = tempfile::tempdir().unwrap();
    write_study(&p, dir.path(), OutputFormat::Both, false).unwrap();
    let opts = LoadOptions::default();
    let nifti = read_nifti(&dir.path().join(files::SPECT_NIFTI), &opts).unwrap();
    assert!((nifti.geometry.index_to_world() - g.index_to_world()).amax() < 1e-3);
    assert_eq!(nifti.data, p.spect.data);
    let nm = load_study(&[dir.path().join(files::SPECT_DICOM)], &opts).unwrap();
    assert!(
        (nm.volume.geometry.index_to_world() - g.index_to_world()).amax() < 1e-3,
        "{:?} vs {:?}",
        nm.volume.geometry,
        g
    );
    same_voxels_in_world(&nm.volume, &p.spect, 7);
    // the landmark's voxel is the same voxel through the read-back grid
    let lc = Point3::from(lm.lv_centre_mm);
    let a = g.point_to_index(&lc);
    let b = nm.volume.geometry.point_to_index(&lc);
    assert!((a - b).amax() < 1e-4);
    python_check(dir.path());
}

#[test]
fn transaxial_spect_has_identity_direction_and_the_heart_in_its_body_orientation() {
    let seed = seed_where(0, |p| {
        orientation(p) == SpectOrientation::Transaxial
            && p.clinical.as_ref().unwrap().spect.cut.is_none()
    });
    let p = generate(seed);
    let g = &p.spect.geometry;
    assert_eq!(g.direction_matrix(), Matrix3::identity());
    let t = &p.truth;
    let cl = t.generator.clinical.as_ref().unwrap();
    // the LV axis keeps its tilt from the body axis up to the repositioning
    let tilt = angle_deg(&truth_lv_axis_spect(t), &Vector3::z());
    assert!(
        (tilt - cl.heart_axis.tilt_from_body_axis_deg).abs()
            <= cl.spect.patient_rotation_deg + 1e-6
    );
    // the myocardium label and the truth apex agree
    let apex = g.point_to_index(&Point3::from(t.landmarks.spect.apex_mm));
    let (i, j, k) = (
        apex.x.round() as usize,
        apex.y.round() as usize,
        apex.z.round() as usize,
    );
    let mut near = false;
    for dk in 0..3 {
        for dj in 0..3 {
            for di in 0..3 {
                near |= *p.spect_labels.at(i + di - 1, j + dj - 1, k + dk - 1) == 1;
            }
        }
    }
    assert!(near, "no myocardium next to the truth apex");
}

#[test]
fn hot_focus_touching_the_inferior_wall_stays_outside_the_myocardium_at_its_drawn_peak_ratio() {
    let seed = seed_where(0, |p| {
        let cl = p.clinical.as_ref().unwrap();
        cl.spect.cut.is_none() && cl.foci.iter().any(|f| f.touches_inferior_wall)
    });
    let p = generate(seed);
    let cl = p.anatomy.clinical().unwrap().clone();
    let focus = cl.foci.iter().find(|f| f.touches_inferior_wall).unwrap();
    // disjoint from the truth LV region (myocardium + cavity) in CTA world,
    // and touching it within the drawn gap
    let mut closest = f64::INFINITY;
    for a in 0..=200 {
        for b in 0..360 {
            let sp = p
                .anatomy
                .lv_epicardium(a as f64 / 200.0, (b as f64).to_radians());
            let x = p.anatomy.heart_to_world(&sp.position);
            closest = closest.min(focus.signed_distance(&x));
        }
    }
    assert!(
        closest >= -1e-6,
        "focus reaches into the LV by {closest} mm"
    );
    assert!(
        closest <= focus.gap_mm + 0.5,
        "focus {closest} mm from the wall, drawn gap {}",
        focus.gap_mm
    );
    for (n, &l) in p.cta_labels.data.iter().enumerate() {
        if l == 1 {
            let g = &p.cta.geometry;
            let ijk = Point3::new(
                (n % g.dims[0]) as f64,
                ((n / g.dims[0]) % g.dims[1]) as f64,
                (n / (g.dims[0] * g.dims[1])) as f64,
            );
            let x = g.index_to_point(&ijk);
            for f in &cl.foci {
                assert!(
                    f.signed_distance(&x) > 0.0,
                    "{:?} inside the LV label",
                    f.kind
                );
            }
        }
    }
    // SPECT: no voxel whose centre is myocardium lies in a focus
    let g = &p.spect.geometry;
    let at = |n: usize| {
        let ijk = Point3::new(
            (n % g.dims[0]) as f64,
            ((n / g.dims[0]) % g.dims[1]) as f64,
            (n / (g.dims[0] * g.dims[1])) as f64,
        );
        p.spect_to_cta.apply(&g.index_to_point(&ijk))
    };
    let (expected, labels) =
        phantom::spect::expected_counts(&p.anatomy, &p.spect.geometry, &p.spect_to_cta);
    assert_eq!(labels.data, p.spect_labels.data);
    let peak_counts = p.anatomy.spect().peak_counts as f32;
    let mut myocardial_peak = 0.0f32;
    for n in 0..expected.data.len() {
        let x = at(n);
        if p.anatomy.distances(&x).tissue() == Tissue::LvMyocardium {
            for f in &cl.foci {
                assert!(f.signed_distance(&x) > 0.0);
            }
        }
        if labels.data[n] == 1 {
            myocardial_peak = myocardial_peak.max(expected.data[n]);
        }
    }
    assert!(myocardial_peak >= 0.999 * peak_counts);
    // inside the focus the image peaks at no less than the drawn ratio, and
    // (heart spill and other foci aside) not much above it
    let mut focus_peak = 0.0f32;
    for n in 0..expected.data.len() {
        if focus.signed_distance(&at(n)) < 0.0 {
            focus_peak = focus_peak.max(expected.data[n]);
        }
    }
    let ratio = focus_peak / peak_counts;
    let others: f64 = cl
        .foci
        .iter()
        .filter(|f| !f.touches_inferior_wall)
        .map(|f| f.peak_ratio)
        .sum();
    println!(
        "seed {seed}: {:?} focus peak ratio {ratio:.3}, drawn {:.3}",
        focus.kind, focus.peak_ratio
    );
    assert!(ratio >= 0.97 * focus.peak_ratio as f32);
    assert!((ratio as f64) <= focus.peak_ratio + 1.05 + others);
}

#[test]
fn isolated_focus_peaks_at_its_drawn_ratio() {
    // a focus 2 FWHM clear of the heart and of every other focus, inside a
    // 410 mm SPECT field: the image there is the focus alone plus background
    let reach = |semi: &[f64; 3]| semi.iter().cloned().fold(0.0, f64::max);
    let isolated = |p: &PatientParams, k: usize| {
        let cl = p.clinical.as_ref().unwrap();
        let f = &cl.foci[k];
        let c = Vector3::from(f.centre_cta_mm);
        let from_heart = (c - p.placement.heart_origin).norm();
        let margin = 2.0 * p.spect.fwhm_mm;
        let heart = p.shape.lv_epi_half_length_mm + p.shape.rv_max_thickness_mm;
        f.kind != FocusKind::Liver
            && from_heart - reach(&f.semi_axes_mm) > heart + margin
            && from_heart + reach(&f.semi_axes_mm) < 160.0
            && cl.foci.iter().enumerate().all(|(j, o)| {
                j == k
                    || (Vector3::from(o.centre_cta_mm) - c).norm()
                        > reach(&o.semi_axes_mm) + reach(&f.semi_axes_mm) + margin
            })
    };
    let wide = |seed: u64| {
        let mut c = config(seed);
        c.spect_grid = PhantomConfig::preset(Preset::Standard, seed).spect_grid;
        c
    };
    let seed = (0..5000u64)
        .find(|&s| {
            let p = phantom::draw_params(&wide(s));
            let cl = p.clinical.as_ref().unwrap();
            cl.spect.cut.is_none() && (0..cl.foci.len()).any(|k| isolated(&p, k))
        })
        .expect("some seed has an isolated focus");
    let p = phantom::generate(&wide(seed)).unwrap();
    let params = &p.truth.generator;
    let cl = params.clinical.as_ref().unwrap();
    let k = (0..cl.foci.len()).find(|&k| isolated(params, k)).unwrap();
    let focus = &cl.foci[k];
    let (expected, _) =
        phantom::spect::expected_counts(&p.anatomy, &p.spect.geometry, &p.spect_to_cta);
    let g = &p.spect.geometry;
    let mut peak = 0.0f32;
    for (n, v) in expected.data.iter().enumerate() {
        let ijk = Point3::new(
            (n % g.dims[0]) as f64,
            ((n / g.dims[0]) % g.dims[1]) as f64,
            (n / (g.dims[0] * g.dims[1])) as f64,
        );
        if focus.signed_distance(&p.spect_to_cta.apply(&g.index_to_point(&ijk))) < 0.0 {
            peak = peak.max(*v);
        }
    }
    let ratio = (peak / p.anatomy.spect().peak_counts as f32) as f64;
    println!(
        "seed {seed}: {:?} ratio {ratio:.3} drawn {:.3}",
        focus.kind, focus.peak_ratio
    );
    // background: soft tissue and blood at most 0.15 of the myocardium
    assert!(ratio >= 0.97 * focus.peak_ratio && ratio <= focus.peak_ratio + 0.16);
}

#[test]
fn feet_first_negative_z_cta_round_trips_through_nifti_and_dicom() {
    cta_round_trip(true, true);
}

#[test]
fn head_first_negative_z_cta_round_trips_through_nifti_and_dicom() {
    // the DICOM reader orders these slices the other way round from the file
    cta_round_trip(false, true);
}

fn cta_round_trip(feet_first: bool, negative_z: bool) {
    let seed = seed_where(0, |p| {
        let acq = &p.clinical.as_ref().unwrap().cta;
        acq.feet_first == feet_first && acq.negative_z_step == negative_z
    });
    let p = generate(seed);
    let g = &p.cta.geometry;
    let sign = |b: bool| if b { -1.0 } else { 1.0 };
    assert_eq!(
        g.direction_matrix(),
        Matrix3::from_diagonal(&Vector3::new(sign(feet_first), 1.0, sign(negative_z)))
    );
    let cl = p.anatomy.clinical().unwrap();
    assert_eq!(g.dims[2], cl.cta.slices);
    assert!((g.spacing[0] * g.dims[0] as f64 - cl.cta.field_of_view_mm).abs() < 1e-9);
    // both ventricles inside the field of view
    for (n, &l) in p.cta_labels.data.iter().enumerate() {
        if l != 0 {
            let (i, j, k) = (
                n % g.dims[0],
                (n / g.dims[0]) % g.dims[1],
                n / (g.dims[0] * g.dims[1]),
            );
            assert!(
                i > 0
                    && j > 0
                    && k > 0
                    && i + 1 < g.dims[0]
                    && j + 1 < g.dims[1]
                    && k + 1 < g.dims[2],
                "label {l} on the border at {i},{j},{k}"
            );
        }
    }
    let dir = tempfile::tempdir().unwrap();
    write_study(&p, dir.path(), OutputFormat::Both, false).unwrap();
    let opts = LoadOptions::default();
    let nifti = read_nifti(&dir.path().join(files::CTA_NIFTI), &opts).unwrap();
    assert!((nifti.geometry.index_to_world() - g.index_to_world()).amax() < 1e-3);
    assert_eq!(nifti.data, p.cta.data);
    let slices: Vec<PathBuf> = std::fs::read_dir(dir.path().join(files::CTA_DICOM_DIR))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    let ct = load_study(&slices, &opts).unwrap();
    same_voxels_in_world(&ct.volume, &p.cta, 5);
    let apex = Point3::from(p.truth.landmarks.cta.apex_mm);
    let a = ct.volume.geometry.point_to_index(&apex);
    let (i, j, k) = (
        a.x.round() as usize,
        a.y.round() as usize,
        a.z.round() as usize,
    );
    let world = ct
        .volume
        .geometry
        .index_to_point(&Point3::new(i as f64, j as f64, k as f64));
    assert!((world - apex).amax() <= 0.5 * g.spacing[2] + 1e-6);
    let first = dicom_object::open_file(&slices[0]).unwrap();
    let position = first
        .element(dicom_dictionary_std::tags::PATIENT_POSITION)
        .unwrap()
        .to_str()
        .unwrap();
    assert_eq!(position.trim(), if feet_first { "FFS" } else { "HFS" });
    python_check(dir.path());
}

#[test]
fn cut_apex_or_base_lies_outside_the_spect_slab_and_the_rest_of_the_lv_inside() {
    for end in [LvEnd::Apex, LvEnd::Base] {
        let seed = seed_where(0, |p| {
            p.clinical
                .as_ref()
                .unwrap()
                .spect
                .cut
                .as_ref()
                .map(|c| c.end)
                == Some(end)
        });
        let p = generate(seed);
        let g = &p.spect.geometry;
        let lm = &p.truth.landmarks.spect;
        let cut = p.anatomy.clinical().unwrap().spect.cut.clone().unwrap();
        let k_of = |q: [f64; 3]| g.point_to_index(&Point3::from(q)).z;
        let nz = g.dims[2] as f64;
        let (apex, base, centre) = (
            k_of(lm.apex_mm),
            k_of(lm.base_centre_mm),
            k_of(lm.lv_centre_mm),
        );
        match end {
            LvEnd::Apex => {
                let depth = cut.depth_fraction * (centre - apex);
                assert!(
                    (apex - (-0.5 - depth)).abs() < 1e-6,
                    "seed {seed}: apex k {apex}"
                );
                assert!(base > -0.5);
            }
            LvEnd::Base => {
                let depth = cut.depth_fraction * (base - centre);
                assert!(
                    (base - (nz - 0.5 + depth)).abs() < 1e-6,
                    "seed {seed}: base k {base}"
                );
                assert!(apex < nz - 0.5);
            }
        }
        assert!(centre > -0.5 && centre < nz - 0.5);
        assert!(p.spect_labels.data.contains(&1));
    }
}

#[test]
fn lv_size_is_what_truth_json_records() {
    let seed = 5;
    let params = phantom::draw_params(&config(seed));
    let anatomy = phantom::Anatomy::new(params.clone());
    let cl = params.clinical.as_ref().unwrap();
    // voxel count of the analytic myocardium on a 0.5 mm grid in the heart frame
    let s = &params.shape;
    let h = 0.5;
    let r = s.lv_epi_radius_mm + 1.0;
    let (z0, z1) = (
        -s.lv_epi_half_length_mm - 1.0,
        s.base_fraction * s.lv_epi_half_length_mm + 1.0,
    );
    let mut count = 0u64;
    let n = (r / h).ceil() as i64;
    let nz = ((z1 - z0) / h).ceil() as i64;
    for k in 0..=nz {
        for j in -n..=n {
            for i in -n..=n {
                let hp = Point3::new(i as f64 * h, j as f64 * h, z0 + k as f64 * h);
                let d = anatomy.distances(&anatomy.heart_to_world(&hp));
                if d.d[Tissue::LvMyocardium as usize] <= 0.0 && d.d[Tissue::LvCavity as usize] > 0.0
                {
                    count += 1;
                }
            }
        }
    }
    let ml = count as f64 * h * h * h / 1000.0;
    assert!(
        (ml - cl.lv.myocardium_ml).abs() < 0.02 * cl.lv.myocardium_ml,
        "{ml} ml counted, {} recorded",
        cl.lv.myocardium_ml
    );
}

#[test]
fn clinical_truth_round_trips_and_regenerates_its_parameters() {
    let p = generate(3);
    let text = p.truth.to_json();
    let back = Truth::from_json(&text).unwrap();
    // JSON numbers come back to within an ulp or so
    same_json(
        &serde_json::to_value(&back).unwrap(),
        &serde_json::to_value(&p.truth).unwrap(),
        "truth",
    );
    assert_eq!(back.config, p.truth.config);
    assert_eq!(back.config.family, Family::Clinical);
    assert!(text.contains("\"family\": \"clinical\""));
    let cl = back.generator.clinical.as_ref().unwrap();
    assert_eq!(cl.generator_version, phantom::clinical::GENERATOR_VERSION);
    // the recorded configuration redraws exactly the recorded parameters
    assert_eq!(phantom::draw_params(&back.config), p.truth.generator);
    // the truth transform maps the SPECT landmarks onto the CTA ones
    let t = back.spect_to_cta();
    let q = Point3::from(back.landmarks.spect.apex_mm);
    let x = Point3::from(back.landmarks.cta.apex_mm);
    assert!((t.apply(&q) - x).norm() < 1e-6);
    // same seed, same images
    let again = generate(3);
    assert_eq!(again.spect.data, p.spect.data);
    assert_eq!(again.cta.data, p.cta.data);
}

fn same_json(a: &serde_json::Value, b: &serde_json::Value, path: &str) {
    use serde_json::Value;
    match (a, b) {
        (Value::Number(x), Value::Number(y)) => {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            assert!(
                (x - y).abs() <= 1e-12 * x.abs().max(y.abs()).max(1.0),
                "{path}: {x} vs {y}"
            );
        }
        (Value::Array(x), Value::Array(y)) => {
            assert_eq!(x.len(), y.len(), "{path}");
            for (n, (u, v)) in x.iter().zip(y).enumerate() {
                same_json(u, v, &format!("{path}[{n}]"));
            }
        }
        (Value::Object(x), Value::Object(y)) => {
            assert_eq!(x.len(), y.len(), "{path}");
            for (k, u) in x {
                same_json(u, &y[k], &format!("{path}.{k}"));
            }
        }
        _ => assert_eq!(a, b, "{path}"),
    }
}

/// A `n`³ grid of `h` mm voxels centred on `centre` (axis-aligned).
fn fine_grid(centre: &Point3<f64>, n: usize, h: f64) -> cardiofuse::imaging::Geometry {
    let half = 0.5 * (n as f64 - 1.0) * h;
    cardiofuse::imaging::Geometry::axis_aligned(
        [n; 3],
        [h; 3],
        [centre.x - half, centre.y - half, centre.z - half],
    )
    .unwrap()
}

#[test]
fn calcified_plaques_sit_on_the_coronary_wall_at_their_drawn_ct_number() {
    let seed = seed_where(0, |p| {
        p.clinical
            .as_ref()
            .unwrap()
            .calcifications
            .iter()
            .any(|c| c.radius_mm > 1.0)
    });
    let mut params = phantom::draw_params(&config(seed));
    // streaks from the vein would add to the plaque's value
    params.clinical.as_mut().unwrap().svc = None;
    let anatomy = phantom::Anatomy::new(params.clone());
    let cl = params.clinical.as_ref().unwrap();
    let mut checked = 0;
    for c in cl.calcifications.iter().filter(|c| c.radius_mm > 1.0) {
        let centre = phantom::cta::calcification_centre(&anatomy, c).unwrap();
        // on the lumen wall: the coronary tube's signed distance is about zero there
        let wall = anatomy.distances(&centre).d[Tissue::Coronary as usize];
        // (to within the centre line's discretisation and taper)
        assert!(
            wall.abs() < 1.0,
            "plaque centre {wall} mm from the lumen wall"
        );
        // a 0.5 mm grid: the voxel at the plaque centre is all plaque
        let g = fine_grid(&centre, 9, 0.5);
        let img = phantom::cta::clean_image(&anatomy, &g);
        let v = *img.at(4, 4, 4) as f64;
        // a later plaque may overlap this one
        let overlapped = cl.calcifications.iter().any(|o| {
            o != c
                && phantom::cta::calcification_centre(&anatomy, o)
                    .is_some_and(|oc| (oc - centre).norm() < o.radius_mm + c.radius_mm + 1.0)
        });
        if !overlapped {
            assert!((v - c.hu).abs() < 1e-3, "{v} HU at a {} HU plaque", c.hu);
            checked += 1;
        }
    }
    assert!(checked > 0);
}

#[test]
fn svc_contrast_and_streaks_are_added_as_drawn() {
    let seed = seed_where(0, |p| {
        p.clinical
            .as_ref()
            .unwrap()
            .svc
            .as_ref()
            .is_some_and(|s| s.streaks.len() >= 3)
    });
    let params = phantom::draw_params(&config(seed));
    let svc = params.clinical.as_ref().unwrap().svc.clone().unwrap();
    let with = phantom::Anatomy::new(params.clone());
    let mut quiet = params.clone();
    quiet
        .clinical
        .as_mut()
        .unwrap()
        .svc
        .as_mut()
        .unwrap()
        .streaks
        .clear();
    let without = phantom::Anatomy::new(quiet);
    let [ax, ay] = svc.axis_xy_mm;
    let centre = Point3::new(ax, ay, svc.bottom_z_mm + 40.0);
    let g = fine_grid(&centre, 41, 1.0);
    let a = phantom::cta::clean_image(&with, &g);
    let b = phantom::cta::clean_image(&without, &g);
    // the vein's axis carries the contrast (unless the heart is there)
    let d = with.distances(&centre);
    if d.lv_region().min(d.rv_region()) > 1.0 {
        assert!((*a.at(20, 20, 20) as f64 - svc.hu).abs() < 1e-3);
    }
    // the difference is the streak sum, evaluated here from the record alone
    let mut worst = 0.0f64;
    let mut energy = 0.0f64;
    for n in 0..a.data.len() {
        let ijk = Point3::new((n % 41) as f64, ((n / 41) % 41) as f64, (n / 1681) as f64);
        let x = g.index_to_point(&ijk);
        let r = Vector3::new(x.x - ax, x.y - ay, 0.0);
        let outside = r.norm() - svc.radius_mm;
        let mut expected = 0.0;
        if outside > 0.0 && x.z >= svc.bottom_z_mm {
            for s in &svc.streaks {
                let e = s.angle_deg.to_radians();
                let across = r.x * e.sin() - r.y * e.cos();
                if across.abs() <= 4.0 * s.width_mm {
                    expected += s.amplitude_hu
                        * (-(across * across) / (2.0 * s.width_mm * s.width_mm)).exp()
                        * (-outside / s.decay_mm).exp();
                }
            }
        }
        let diff = (a.data[n] - b.data[n]) as f64;
        worst = worst.max((diff - expected).abs());
        energy += expected.abs();
    }
    assert!(energy > 1000.0, "no streak crosses the test grid");
    assert!(worst < 0.05, "streaks differ from the record by {worst} HU");
}

#[test]
fn clinical_lv_surface_lies_on_the_asymmetric_epicardium_and_defects_lower_the_counts() {
    let seed = seed_where(0, |p| {
        let cl = p.clinical.as_ref().unwrap();
        let s = &p.shape;
        let ratio = s.lv_epi_radius_y_mm.unwrap() / s.lv_epi_radius_mm;
        cl.spect.cut.is_none()
            && (ratio - 1.0).abs() > 0.12
            && p.spect
                .defects
                .iter()
                .any(|d| d.half_width_deg > 30.0 && d.half_height > 0.2)
    });
    let p = generate(seed);
    for (x, part) in p.lv_surface.cta.iter().zip(&p.lv_surface.part) {
        if *part == phantom::SurfacePart::LvEpicardium {
            let d = p.anatomy.distances(x).lv_region();
            assert!(d.abs() < 1e-6, "surface point {d} mm off the epicardium");
        }
    }
    // a defect's mid-wall centre is darker than the wall opposite it
    let (expected, _) =
        phantom::spect::expected_counts(&p.anatomy, &p.spect.geometry, &p.spect_to_cta);
    let g = &p.spect.geometry;
    let sample = |q: &Point3<f64>| {
        let ijk = g.point_to_index(q);
        *expected.at(
            ijk.x.round() as usize,
            ijk.y.round() as usize,
            ijk.z.round() as usize,
        )
    };
    let d = p
        .truth
        .defects
        .iter()
        .find(|d| d.defect.half_width_deg > 30.0 && d.defect.half_height > 0.2)
        .unwrap();
    let lm = &p.truth.landmarks.spect;
    let c = Point3::from(lm.lv_centre_mm);
    let axis = (c - Point3::from(lm.apex_mm)).normalize();
    let dc = Point3::from(d.centre_spect_mm);
    let radial = (dc - c) - axis * (dc - c).dot(&axis);
    let remote = dc - 2.0 * radial;
    let (in_defect, opposite) = (sample(&dc), sample(&remote));
    println!(
        "seed {seed}: defect {} severity {:.2}: {in_defect:.1} vs {opposite:.1} expected counts",
        d.defect.territory, d.defect.severity
    );
    assert!(
        in_defect < 0.8 * opposite,
        "{in_defect} !< 0.8 * {opposite}"
    );
}

#[derive(clap::Parser)]
struct TestCli {
    #[command(subcommand)]
    command: TestCommand,
}

#[derive(clap::Subcommand)]
enum TestCommand {
    Phantom(cardiofuse::cli::phantom::PhantomArgs),
}

fn run_cli(args: &[&str]) {
    use clap::Parser;
    let TestCommand::Phantom(a) = TestCli::parse_from(args).command;
    cardiofuse::cli::phantom::run(a).unwrap();
}

#[test]
fn cohort_command_records_the_family_in_cohort_json_and_every_truth() {
    for (family, expected) in [(Some("clinical"), Family::Clinical), (None, Family::Basic)] {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().to_str().unwrap();
        let mut args = vec![
            "cardiofuse",
            "phantom",
            "cohort",
            "--out",
            out,
            "--count",
            "2",
            "--seed",
            "9",
            "--preset",
            "small",
            "--format",
            "nifti",
        ];
        if let Some(f) = family {
            args.extend(["--family", f]);
        }
        run_cli(&args);
        let manifest: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.path().join("cohort.json")).unwrap())
                .unwrap();
        assert_eq!(manifest["family"].as_str(), Some(expected.name()));
        for case in ["case_000", "case_001"] {
            let t = Truth::load(&dir.path().join(case).join(files::TRUTH)).unwrap();
            assert_eq!(t.config.family, expected);
            assert_eq!(t.generator.clinical.is_some(), expected == Family::Clinical);
        }
    }
}
