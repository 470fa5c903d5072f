//! `cardiofuse landmarks` on phantom point files: JSON report and debug PNG.

use cardiofuse::cli::landmarks::{run, LandmarksArgs};
use cardiofuse::imaging::write_nifti_gz;
use cardiofuse::phantom::{generate, GridSpec, PhantomConfig, Preset, SurfacePart};
use cardiofuse::pointcloud::write_points;
use nalgebra::Matrix4;

#[test]
fn landmarks_command_writes_json_with_a_coarse_transform_close_to_the_truth_and_a_png() {
    let mut cfg = PhantomConfig::preset(Preset::Small, 4);
    cfg.cta_grid = GridSpec {
        dims: [64, 64, 48],
        spacing: [3.2, 3.2, 4.0],
    };
    cfg.spect_grid = GridSpec {
        dims: [32, 32, 32],
        spacing: [6.4, 6.4, 6.4],
    };
    let ph = generate(&cfg).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = |name: &str| dir.path().join(name);
    write_points(
        &path("cta_lv.ply"),
        &ph.lv_surface
            .cta_points_of(&[SurfacePart::LvEpicardium, SurfacePart::LvBase]),
    )
    .unwrap();
    write_points(&path("cta_rv.xyz"), &ph.rv_surface.cta).unwrap();
    let spect_lv = ph.lv_surface.spect_points_of(&[SurfacePart::LvEpicardium]);
    write_points(&path("spect_lv.ply"), &spect_lv).unwrap();
    write_nifti_gz(&path("spect.nii.gz"), &ph.spect).unwrap();

    run(LandmarksArgs {
        cta_lv: path("cta_lv.ply"),
        cta_rv: path("cta_rv.xyz"),
        spect_lv: path("spect_lv.ply"),
        spect_image: Some(path("spect.nii.gz")),
        out: Some(path("out.json")),
        debug_png: Some(path("debug.png")),
        params: None,
    })
    .unwrap();

    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(path("out.json")).unwrap()).unwrap();
    assert_eq!(report["spect"]["septum"]["cue"], "rv_uptake");
    assert_eq!(
        report["cta"]["landmarks"]["groove_a"]
            .as_array()
            .unwrap()
            .len(),
        9
    );
    assert_eq!(
        report["registered_spect_landmarks"]
            .as_array()
            .unwrap()
            .len(),
        19
    );
    let rows: Vec<Vec<f64>> =
        serde_json::from_value(report["spect_to_cta_matrix"].clone()).unwrap();
    let m = Matrix4::from_fn(|r, c| rows[r][c]);
    // the coarse map moves SPECT epicardial points to within a few mm of their true partners
    let mean: f64 = ph
        .lv_surface
        .spect
        .iter()
        .zip(&ph.lv_surface.cta)
        .map(|(s, c)| (m.transform_point(s) - c).norm())
        .sum::<f64>()
        / ph.lv_surface.cta.len() as f64;
    println!("coarse mean correspondence error {mean:.2} mm");
    assert!(mean < 10.0, "{mean}");
    let png = std::fs::read(path("debug.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");

    // an unknown parameter is rejected with a message, not ignored
    let err = run(LandmarksArgs {
        cta_lv: path("cta_lv.ply"),
        cta_rv: path("cta_rv.xyz"),
        spect_lv: path("spect_lv.ply"),
        spect_image: None,
        out: Some(path("out2.json")),
        debug_png: None,
        params: Some(r#"{"cta": {"contact_mm": 3}}"#.into()),
    })
    .unwrap_err();
    assert!(format!("{err:#}").contains("contact_mm"), "{err:#}");
}
