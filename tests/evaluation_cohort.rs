//! CI-sized `cardiofuse eval`: three small phantoms written by `cardiofuse
//! phantom cohort`, the whole automatic pipeline from their image files with
//! two cheap fine methods, with and without the coarse stage.
//!
//! The AE of each row is printed with and without the coarse stage but not
//! asserted, because on these small phantoms it does not hold for every
//! method. Measured (seed 5, sorted, main 7177234): ICP with coarse 2.8°, 3.1°,
//! 3.9° vs without 4.4°, 8.3°, 109.4° (coarse wins in every case); CPD rigid
//! 6.6°, 12.4°, 24.3° vs 6.8°, 12.3°, 17.7° (no better). The small preset's raw
//! world positions are close enough for CPD alone to find the long axis, and
//! the landmarks found on its 1.6–2 mm segmentation are a few degrees off.
//! Before main 7177234 the CTA landmark detector put the apex near the base on
//! the segmented surfaces of `case_000` (AE ≈ 125° with coarse). On 12 standard
//! phantoms coarse beats no-coarse on MGE for every method and on mean AE for
//! six of seven (not CPD rigid; docs/evaluation.md).

mod segmentation_support;

use cardiofuse::evaluation::{from_csv, ResultRow, Score};
use segmentation_support::{model_dir, ort_library};
use std::process::Command;

fn cardiofuse() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_cardiofuse"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"));
    c
}

/// `cardiofuse phantom cohort` of `count` small basic cases from base seed `seed`, NIfTI.
fn write_small_cohort(cohort: &std::path::Path, count: u32, seed: u64) {
    let gen = cardiofuse()
        .args([
            "phantom", "cohort", "--preset", "small", "--format", "nifti",
        ])
        .args([
            "--count",
            &count.to_string(),
            "--seed",
            &seed.to_string(),
            "--out",
        ])
        .arg(cohort)
        .output()
        .unwrap();
    assert!(
        gen.status.success(),
        "{}",
        String::from_utf8_lossy(&gen.stderr)
    );
}

fn of(rows: &[ResultRow], method: &str, coarse: bool, metric: Score) -> Vec<f64> {
    let mut v: Vec<f64> = rows
        .iter()
        .filter(|r| r.method == method && r.coarse == coarse)
        .filter_map(|r| metric.of(r))
        .collect();
    v.sort_by(f64::total_cmp);
    v
}

fn median(sorted: &[f64]) -> f64 {
    let n = sorted.len();
    if n % 2 == 1 {
        sorted[n / 2]
    } else {
        (sorted[n / 2 - 1] + sorted[n / 2]) / 2.0
    }
}

#[test]
fn eval_on_three_small_phantoms_writes_results_tables_and_plots_with_finite_metrics() {
    let Some(lib) = ort_library() else { return };
    let dir = tempfile::tempdir().unwrap();
    let cohort = dir.path().join("cohort");
    let out = dir.path().join("out");
    write_small_cohort(&cohort, 3, 5);

    let run = cardiofuse()
        .arg("eval")
        .arg("--cohort")
        .arg(&cohort)
        .args(["--methods", "icp,cpd-rigid", "--threads", "2", "--out"])
        .arg(&out)
        .arg("--cta-card")
        .arg(model_dir().join("cta_unet.json"))
        .arg("--spect-card")
        .arg(model_dir().join("spect_unet.json"))
        .env("ORT_DYLIB_PATH", &lib)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    println!("{stderr}");
    assert!(run.status.success(), "{stderr}");
    // a progress line per case
    assert_eq!(stderr.matches("] case_00").count(), 3, "{stderr}");

    let rows = from_csv(&std::fs::read_to_string(out.join("results.csv")).unwrap()).unwrap();
    // plus one coarse-only row per case (the coarse similarity alone)
    assert_eq!(
        rows.len(),
        3 + 3 * 2 * 2,
        "case × (coarse + method × coarse)"
    );
    for r in &rows {
        assert!(r.error.is_none(), "{r:?}");
        let coarse_only = r.method == "coarse";
        for m in Score::ALL {
            if coarse_only && matches!(m, Score::Time | Score::Dice) {
                continue; // no fine stage; the Dice is for the fine rows
            }
            let v = m.of(r).unwrap_or(f64::NAN);
            assert!(v.is_finite(), "{m:?} of {r:?}");
        }
        if !coarse_only {
            assert!((0.0..=1.0).contains(&r.dice.unwrap()));
        }
        assert_eq!(r.coarse_s.is_some(), r.coarse);
        // every coarse row carries the truth-free QA verdict
        assert_eq!(r.needs_review.is_some(), r.coarse, "{r:?}");
        for a in [r.segment_agreement, r.territory_agreement] {
            assert!((0.0..=1.0).contains(&a.unwrap()), "{r:?}");
        }
    }
    assert_eq!(rows.iter().filter(|r| r.method == "coarse").count(), 3);
    let tables = std::fs::read_to_string(out.join("tables.md")).unwrap();
    println!("{tables}");
    assert!(tables.contains("## Table 1") && tables.contains("## Table 2"));
    assert!(tables.contains("## Headline") && tables.contains("## Registration QA"));
    // the headline leads: before the paper's tables
    assert!(tables.find("## Headline") < tables.find("## Table 1"));
    // the tables say which cohort, family and seed they come from
    assert!(
        tables.contains("Purpose: evaluation. Family: basic; cohort base seed: 5;"),
        "{tables}"
    );
    assert!(tables.contains("| ICP | CPD_Rigid |"), "{tables}");
    for m in Score::ALL {
        let png = std::fs::read(out.join(format!("box_{}.png", m.file_stem()))).unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    }
    for method in ["icp", "cpd-rigid"] {
        let with = of(&rows, method, true, Score::Ae);
        let without = of(&rows, method, false, Score::Ae);
        println!(
            "{method}: AE with coarse {with:.1?} (median {:.1}), without {without:.1?} (median {:.1})",
            median(&with),
            median(&without)
        );
        assert_eq!((with.len(), without.len()), (3, 3));
    }
}

/// Regression (issue 15): `phantom cohort --seed 1` shares its per-case seeds
/// with the U-Nets' training cohort, and 20 of the 60 evaluation cases were
/// training patients. `eval` and `eval segmentation` now refuse such cohorts
/// before any work, naming the case.
#[test]
fn eval_refuses_a_cohort_holding_the_models_training_patients() {
    let dir = tempfile::tempdir().unwrap();
    let cohort = dir.path().join("cohort");
    write_small_cohort(&cohort, 1, 1);
    let run = cardiofuse()
        .arg("eval")
        .arg("--cohort")
        .arg(&cohort)
        .args(["--methods", "icp", "--out"])
        .arg(dir.path().join("out"))
        .arg("--cta-card")
        .arg(model_dir().join("cta_unet.json"))
        .arg("--spect-card")
        .arg(model_dir().join("spect_unet.json"))
        // no ONNX Runtime needed: the check comes first
        .env("ORT_DYLIB_PATH", dir.path().join("no-such-library.so"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success(), "{stderr}");
    assert!(
        stderr.contains("cannot be used for evaluation")
            && stderr.contains("case_000")
            && stderr.contains("training set of model cta-lv-rv-unet"),
        "{stderr}"
    );
    assert!(!dir.path().join("out").exists(), "nothing written");
    for args in [
        vec!["--cohort".to_string(), cohort.display().to_string()],
        [
            "--preset", "small", "--seed", "1", "--first", "19", "--count", "1",
        ]
        .map(String::from)
        .to_vec(),
    ] {
        let seg = cardiofuse()
            .args(["eval", "segmentation"])
            .args(&args)
            .env("ORT_DYLIB_PATH", dir.path().join("no-such-library.so"))
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&seg.stderr);
        assert!(!seg.status.success(), "{stderr}");
        assert!(
            stderr.contains("training set of model"),
            "{args:?}: {stderr}"
        );
    }
}
