//! A written study: fixed file names, read back by this project's readers and,
//! when `CARDIOFUSE_TEST_PYTHON` is set, by nibabel and pydicom.

use cardiofuse::imaging::read_nifti;
use cardiofuse::imaging::LoadOptions;
use cardiofuse::phantom::output::{files, write_study, OutputFormat};
use cardiofuse::phantom::{self, PhantomConfig, Preset, Truth};
use clap::Parser;
use std::path::{Path, PathBuf};
use std::process::Command;

fn python() -> Option<PathBuf> {
    match std::env::var_os("CARDIOFUSE_TEST_PYTHON") {
        None => {
            eprintln!("skipping the pydicom/nibabel check: CARDIOFUSE_TEST_PYTHON is unset (bash scripts/test.sh sets it)");
            None
        }
        Some(p) => Some(PathBuf::from(p)),
    }
}

fn written(dir: &Path, seed: u64) -> phantom::Phantom {
    let p = phantom::generate(&PhantomConfig::preset(Preset::Small, seed)).unwrap();
    write_study(&p, dir, OutputFormat::Both, true).unwrap();
    p
}

#[test]
fn study_directory_holds_the_fixed_file_names_and_reads_back_here() {
    let dir = tempfile::tempdir().unwrap();
    let p = written(dir.path(), 21);
    for name in [
        files::CTA_NIFTI,
        files::SPECT_NIFTI,
        files::CTA_LABELS,
        files::SPECT_LABELS,
        files::TRUTH,
        files::SPECT_DICOM,
        files::LV_SURFACE_CTA,
        files::LV_SURFACE_SPECT,
        files::RV_SURFACE_CTA,
        files::RV_SURFACE_SPECT,
        files::PREVIEW,
    ] {
        assert!(dir.path().join(name).is_file(), "{name} missing");
    }
    let slices = std::fs::read_dir(dir.path().join(files::CTA_DICOM_DIR))
        .unwrap()
        .count();
    assert_eq!(slices, p.cta.geometry.dims[2]);

    let opts = LoadOptions::default();
    let cta = read_nifti(&dir.path().join(files::CTA_NIFTI), &opts).unwrap();
    assert_eq!(cta.data, p.cta.data);
    assert!((cta.geometry.index_to_world() - p.cta.geometry.index_to_world()).amax() < 1e-3);
    let labels = read_nifti(&dir.path().join(files::CTA_LABELS), &opts).unwrap();
    assert!(labels
        .data
        .iter()
        .zip(&p.cta_labels.data)
        .all(|(a, b)| *a == *b as f32));
    let spect = read_nifti(&dir.path().join(files::SPECT_NIFTI), &opts).unwrap();
    assert_eq!(spect.data, p.spect.data);
    assert!((spect.geometry.index_to_world() - p.spect.geometry.index_to_world()).amax() < 1e-3);

    let truth = Truth::load(&dir.path().join(files::TRUTH)).unwrap();
    assert_eq!(truth.seed, 21);
    let text = std::fs::read_to_string(dir.path().join(files::LV_SURFACE_SPECT)).unwrap();
    let body: Vec<&str> = text
        .lines()
        .skip_while(|l| *l != "end_header")
        .skip(1)
        .collect();
    assert_eq!(body.len(), p.lv_surface.spect.len());
    let first: Vec<f64> = body[0]
        .split(' ')
        .take(3)
        .map(|v| v.parse().unwrap())
        .collect();
    assert!((first[0] - p.lv_surface.spect[0].x).abs() < 1e-3);
}

#[test]
fn nifti_and_dicom_agree_voxel_for_voxel_in_nibabel_and_pydicom() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    written(dir.path(), 22);
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/phantom_check.py");
    let out = Command::new(&py)
        .arg(script)
        .arg(dir.path())
        .output()
        .unwrap_or_else(|e| panic!("CARDIOFUSE_TEST_PYTHON={} cannot run: {e}", py.display()));
    assert!(
        out.status.success(),
        "phantom_check.py failed:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    println!("{}", String::from_utf8_lossy(&out.stdout));
}

#[derive(Parser)]
struct TestCli {
    #[command(subcommand)]
    command: TestCommand,
}

#[derive(clap::Subcommand)]
enum TestCommand {
    Phantom(cardiofuse::cli::phantom::PhantomArgs),
}

fn run_cli(args: &[&str]) {
    let TestCommand::Phantom(a) = TestCli::parse_from(args).command;
    cardiofuse::cli::phantom::run(a).unwrap();
}

#[test]
fn cohort_command_writes_distinct_cases_and_a_manifest() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap();
    run_cli(&[
        "cardiofuse",
        "phantom",
        "cohort",
        "--out",
        out,
        "--count",
        "2",
        "--seed",
        "5",
        "--preset",
        "small",
        "--format",
        "nifti",
    ]);
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("cohort.json")).unwrap())
            .unwrap();
    let cases = manifest["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 2);
    let t0 = Truth::load(&dir.path().join("case_000").join(files::TRUTH)).unwrap();
    let t1 = Truth::load(&dir.path().join("case_001").join(files::TRUTH)).unwrap();
    assert_ne!(t0.seed, t1.seed);
    assert_eq!(cases[1]["seed"].as_u64(), Some(t1.seed));
    assert!(t0.generator.shape != t1.generator.shape);
    // nifti only: no DICOM directory
    assert!(!dir.path().join("case_000/dicom").exists());
}

#[test]
fn single_study_command_needs_an_output_directory() {
    let r = TestCli::try_parse_from(["cardiofuse", "phantom", "--seed", "3"]);
    assert!(r.is_err());
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("s");
    run_cli(&[
        "cardiofuse",
        "phantom",
        "--out",
        out.to_str().unwrap(),
        "--seed",
        "3",
        "--preset",
        "small",
        "--format",
        "dicom",
    ]);
    assert!(out.join(files::SPECT_DICOM).is_file());
    assert!(!out.join(files::CTA_NIFTI).exists());
    assert!(out.join(files::CTA_LABELS).is_file());
}

#[test]
fn dicom_outputs_load_back_through_load_study_with_the_generated_values_and_grids() {
    use cardiofuse::imaging::{load_study, StudyFormat};
    let dir = tempfile::tempdir().unwrap();
    let p = written(dir.path(), 23);
    let opts = LoadOptions::default();
    let mut slices: Vec<PathBuf> = std::fs::read_dir(dir.path().join(files::CTA_DICOM_DIR))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    slices.reverse(); // order must come from the positions, not the names
    let ct = load_study(&slices, &opts).unwrap();
    assert_eq!(ct.format, StudyFormat::DicomSeries);
    assert_eq!(ct.metadata.modality.as_deref(), Some("CT"));
    assert_eq!(ct.volume.geometry.dims, p.cta.geometry.dims);
    assert!((ct.volume.geometry.index_to_world() - p.cta.geometry.index_to_world()).amax() < 1e-3);
    assert_eq!(ct.volume.data, p.cta.data);

    let nm = load_study(&[dir.path().join(files::SPECT_DICOM)], &opts).unwrap();
    assert_eq!(nm.format, StudyFormat::DicomMultiFrame);
    assert_eq!(nm.metadata.modality.as_deref(), Some("NM"));
    assert!(
        (nm.volume.geometry.index_to_world() - p.spect.geometry.index_to_world()).amax() < 1e-3
    );
    assert_eq!(nm.volume.data, p.spect.data);
    assert_ne!(
        ct.metadata.frame_of_reference_uid,
        nm.metadata.frame_of_reference_uid
    );
    assert_eq!(
        ct.metadata.study_instance_uid,
        nm.metadata.study_instance_uid
    );
}
