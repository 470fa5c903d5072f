//! Fusion of a generated phantom with its true SPECT→CTA transform: every
//! output is produced, and the polar map finds the phantom's perfusion defect
//! in its coronary territory.

use cardiofuse::cancel::CancelFlag;
use cardiofuse::fusion::displacement_nifti::write_displacement_nifti_gz;
use cardiofuse::fusion::itk_tfm::{itk_affine_tfm, linear_part_cta_to_spect};
use cardiofuse::fusion::polar_map::{polar_map, BullseyeFrame, PolarMapOptions, Territory};
use cardiofuse::fusion::preview::{fused_preview_png, PreviewOptions};
use cardiofuse::fusion::report::{Figure, Report, StageTiming};
use cardiofuse::fusion::transform_record::TransformRecord;
use cardiofuse::fusion::{fuse, FusionOptions, ResamplePath};
use cardiofuse::imaging::write_nifti_gz;
use cardiofuse::phantom::{self, Phantom, PhantomConfig, Preset};
use cardiofuse::registration::{Diagnostics, Similarity};
use nalgebra::Point3;

/// The first small phantom with exactly one clear defect.
fn phantom_with_one_defect() -> Phantom {
    for seed in 1..=40 {
        let p = phantom::generate(&PhantomConfig::preset(Preset::Small, seed))
            .expect("small preset generates");
        if p.truth.defects.len() == 1 && p.truth.defects[0].defect.severity >= 0.5 {
            return p;
        }
    }
    panic!(
        "no seed in 1..=40 gives a single defect of severity ≥ 0.5: the phantom generator changed"
    );
}

fn mid(points: &[[f64; 3]]) -> Point3<f64> {
    Point3::from(points[points.len() / 2])
}

#[test]
fn phantom_fusion_writes_every_output_and_finds_the_defect_territory() {
    let p = phantom_with_one_defect();
    let defect = &p.truth.defects[0].defect;
    let cancel = CancelFlag::new();
    let fused = fuse(
        &p.spect,
        &p.cta.geometry,
        &p.spect_to_cta,
        &FusionOptions::default(),
        &cancel,
    )
    .unwrap();
    assert_eq!(fused.path, ResamplePath::DisplacementField);
    assert!(
        fused.inverse_consistency.cell_centres_max_mm < 0.05,
        "{:?}",
        fused.inverse_consistency
    );

    let lm = &p.truth.landmarks.cta;
    let frame = BullseyeFrame {
        apex: Point3::from(lm.apex_mm),
        base: Point3::from(lm.base_centre_mm),
        anterior_rv_insertion: mid(&lm.anterior_groove_mm),
        inferior_rv_insertion: mid(&lm.inferior_groove_mm),
    };
    let map = polar_map(
        &fused.spect_on_cta,
        0.0,
        &frame,
        &PolarMapOptions::default(),
    )
    .unwrap();
    assert!(
        map.segments.iter().all(|s| s.mean_uptake.is_some()),
        "every segment sampled"
    );
    let expected = match defect.territory.as_str() {
        "LAD" => Territory::Lad,
        "RCA" => Territory::Rca,
        _ => Territory::Lcx,
    };
    let lowest = map
        .territories
        .iter()
        .min_by(|a, b| {
            a.percent_of_max
                .unwrap()
                .total_cmp(&b.percent_of_max.unwrap())
        })
        .unwrap();
    let summary: Vec<String> = map
        .territories
        .iter()
        .map(|t| format!("{:?} {:.0}%", t.territory, t.percent_of_max.unwrap()))
        .collect();
    assert_eq!(
        lowest.territory, expected,
        "defect {defect:?}; territories {summary:?}"
    );

    // every output of the fusion stage, written and readable
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    write_nifti_gz(&d.join("spect_on_cta.nii.gz"), &fused.spect_on_cta).unwrap();
    write_displacement_nifti_gz(&d.join("displacement.nii.gz"), &fused.field).unwrap();
    std::fs::write(
        d.join("transform.tfm"),
        itk_affine_tfm(&linear_part_cta_to_spect(&p.spect_to_cta).unwrap()),
    )
    .unwrap();
    let diagnostics = Diagnostics {
        method: "truth".into(),
        iterations: 0,
        converged: true,
        final_sigma2: None,
        final_rmse_mm: None,
        elapsed_s: 0.0,
        source_points: 0,
        target_points: 0,
    };
    let record = TransformRecord::new(
        "truth",
        Some(&Similarity::identity()),
        &p.spect_to_cta,
        serde_json::json!({}),
        Some(diagnostics),
        Some((
            "displacement.nii.gz",
            &fused.field,
            &fused.inverse_consistency,
        )),
    )
    .unwrap();
    std::fs::write(
        d.join("transform.json"),
        serde_json::to_vec_pretty(&record).unwrap(),
    )
    .unwrap();
    let preview = fused_preview_png(
        &p.cta,
        &fused.spect_on_cta,
        &Point3::from(lm.lv_centre_mm),
        &PreviewOptions::default(),
    )
    .unwrap();
    let polar_png = map.to_png().unwrap();
    std::fs::write(d.join("fused_preview.png"), &preview).unwrap();
    std::fs::write(d.join("polar_map.png"), &polar_png).unwrap();
    std::fs::write(
        d.join("polar_map.json"),
        serde_json::to_vec_pretty(&map).unwrap(),
    )
    .unwrap();
    let report = Report {
        title: "cardiofuse fusion".into(),
        job_id: format!("phantom-{}", p.truth.seed),
        method: "truth".into(),
        figures: vec![
            Figure {
                title: "Fused preview".into(),
                caption: "CTA grey, SPECT hot".into(),
                png: preview,
            },
            Figure {
                title: "Polar map".into(),
                caption: "AHA 17 segments".into(),
                png: polar_png,
            },
        ],
        stage_timings: vec![
            StageTiming {
                stage: "field".into(),
                seconds: fused.timings.field_s,
            },
            StageTiming {
                stage: "resample".into(),
                seconds: fused.timings.resample_s,
            },
        ],
        segments: map.segments.clone(),
        ..Report::default()
    };
    std::fs::write(d.join("report.html"), report.to_html()).unwrap();
    for name in [
        "spect_on_cta.nii.gz",
        "displacement.nii.gz",
        "transform.tfm",
        "transform.json",
        "fused_preview.png",
        "polar_map.png",
        "polar_map.json",
        "report.html",
    ] {
        let len = std::fs::metadata(d.join(name))
            .map(|m| m.len())
            .unwrap_or(0);
        assert!(len > 100, "{name} missing or empty");
    }
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("transform.json")).unwrap()).unwrap();
    assert_eq!(json["is_linear"], false);
    assert!(
        json["displacement_field_cta_to_spect"]["inverse_consistency"]["cell_centres_max_mm"]
            .as_f64()
            .unwrap()
            < 0.05
    );
    if let Some(out) = std::env::var_os("CARDIOFUSE_FUSION_TEST_OUT") {
        // keep the pictures for a person to look at
        for name in ["fused_preview.png", "polar_map.png", "report.html"] {
            std::fs::copy(d.join(name), std::path::Path::new(&out).join(name)).unwrap();
        }
    }
}
