//! Results as DICOM, end to end: a phantom's DICOM CT series and NM object
//! ingested as the service does (volume + `dicom_source.json`), a job run,
//! and every written object checked by `dciodvfy` (dicom3tools; any error
//! fails the test), read back by dicom-rs against the oracles (phantom
//! truth points, `displacement.nii.gz`, `spect_on_cta.nii.gz`) and, with
//! `CARDIOFUSE_TEST_PYTHON`, by pydicom + nibabel
//! (`tests/python/dicom_results_check.py`).

mod common;

use cardiofuse::cancel::CancelFlag;
use cardiofuse::imaging::{
    load_dicom_bytes, load_study, read_nifti, write_nifti_gz, DicomSource, LoadOptions, Volume,
};
use cardiofuse::phantom::{self, output::OutputFormat, PhantomConfig, Preset};
use cardiofuse::pipeline::{
    artifact, run, JobOptions, JobSpec, MethodName, NoProgress, PipelineOutput, PipelineRequest,
    DICOM_MEDIA_TYPE,
};
use cardiofuse::registration::DisplacementField;
use dicom_dictionary_std::tags;
use dicom_object::{DefaultDicomObject, InMemDicomObject, OpenFileOptions};
use nalgebra::{Matrix4, Point3, Vector3};
use nifti::{IntoNdArray, NiftiObject, ReaderOptions};
use std::path::{Path, PathBuf};
use std::process::Command;

const DICOM_ARTIFACTS: [&str; 4] = [
    artifact::REGISTRATION_DCM,
    artifact::DEFORMABLE_REGISTRATION_DCM,
    artifact::SPECT_ON_CTA_DCM,
    artifact::PREVIEW_DCM,
];

/// Runs `dciodvfy` on `path`; panics on any error line. Returns the warnings,
/// or `None` (with the reason printed) when dicom3tools is not installed.
fn dciodvfy(path: &Path) -> Option<Vec<String>> {
    let out = match Command::new("dciodvfy").arg(path).output() {
        Ok(out) => out,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            eprintln!("skipped dciodvfy: not installed (Debian package dicom3tools; scripts/setup.sh installs it)");
            return None;
        }
        Err(e) => panic!("dciodvfy cannot run: {e}"),
    };
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let errors: Vec<&str> = text.lines().filter(|l| l.starts_with("Error")).collect();
    assert!(
        errors.is_empty(),
        "dciodvfy finds errors in {}:\n{text}",
        path.display()
    );
    Some(
        text.lines()
            .filter(|l| l.starts_with("Warning"))
            .map(str::to_owned)
            .collect(),
    )
}

fn read(path: &Path) -> DefaultDicomObject {
    OpenFileOptions::new().open_file(path).unwrap()
}

fn text(o: &InMemDicomObject, tag: dicom_core::Tag) -> String {
    o.element(tag).unwrap().to_str().unwrap().trim().to_string()
}

fn items(o: &InMemDicomObject, tag: dicom_core::Tag) -> &[InMemDicomObject] {
    o.element(tag).unwrap().items().unwrap()
}

fn matrix(o: &InMemDicomObject) -> Matrix4<f64> {
    let v = o
        .element(tags::FRAME_OF_REFERENCE_TRANSFORMATION_MATRIX)
        .unwrap()
        .to_multi_float64()
        .unwrap();
    Matrix4::from_row_slice(&v)
}

/// A study directory as the service leaves it: `volume.nii.gz` and, for a
/// DICOM upload, `dicom_source.json`.
fn ingest(inputs: &[PathBuf], dir: &Path) -> (PathBuf, DicomSource) {
    std::fs::create_dir_all(dir).unwrap();
    let loaded = load_study(inputs, &LoadOptions::default()).unwrap();
    let volume = dir.join("volume.nii.gz");
    write_nifti_gz(&volume, &loaded.volume).unwrap();
    let source = loaded
        .dicom_source
        .expect("a DICOM upload keeps its source");
    source.write_into(dir).unwrap();
    (volume, source)
}

fn run_job(cta: PathBuf, spect: PathBuf, out: &Path, options: JobOptions) -> PipelineOutput {
    std::fs::create_dir_all(out).unwrap();
    let request = PipelineRequest {
        cta_volume: cta,
        spect_volume: spect,
        options: JobSpec::parse(options).unwrap(),
        output_dir: out.to_path_buf(),
        load_options: LoadOptions::default(),
        job_id: "dicom-results-test".into(),
    };
    run(&request, &NoProgress, &CancelFlag::new()).unwrap()
}

fn check_listed_and_valid(out: &PipelineOutput, dir: &Path, names: &[&str]) {
    for name in names {
        let listed = out
            .artifacts
            .iter()
            .find(|a| a.name == *name)
            .unwrap_or_else(|| panic!("{name} not listed"));
        assert_eq!(listed.media_type, DICOM_MEDIA_TYPE);
        if let Some(warnings) = dciodvfy(&dir.join(name)) {
            eprintln!("dciodvfy {name}: {} warnings", warnings.len());
            for w in warnings {
                eprintln!("  {w}");
            }
        }
    }
}

/// The phantom, DICOM in, a `manual` job with the truth similarity: every
/// object valid, in the CTA's study, and each matching its oracle.
#[test]
fn phantom_dicom_job_writes_valid_dicom_results_that_match_their_oracles() {
    let dir = tempfile::tempdir().unwrap();
    let phantom = phantom::generate(&PhantomConfig::preset(Preset::Small, 417)).unwrap();
    let study_dir = dir.path().join("phantom");
    phantom::output::write_study(&phantom, &study_dir, OutputFormat::Dicom, false).unwrap();
    let mut slices: Vec<PathBuf> = std::fs::read_dir(study_dir.join("dicom/cta"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    slices.sort();
    let (cta_volume, cta_source) = ingest(&slices, &dir.path().join("cta"));
    let (spect_volume, spect_source) = ingest(
        &[study_dir.join("dicom/spect.dcm")],
        &dir.path().join("spect"),
    );
    assert_eq!(cta_source.instances.len(), slices.len());

    let truth = &phantom.truth.spect_to_cta.similarity_spect_to_cta;
    let out_dir = dir.path().join("out");
    let out = run_job(
        cta_volume,
        spect_volume,
        &out_dir,
        JobOptions {
            method: Some(MethodName::Manual),
            spect_to_cta_matrix: Some(truth.matrix),
            ..JobOptions::default()
        },
    );
    check_listed_and_valid(&out, &out_dir, &DICOM_ARTIFACTS);

    // every object: the CTA's study and patient, a new series, HEART
    let mut series = std::collections::BTreeSet::new();
    for name in DICOM_ARTIFACTS {
        let o = read(&out_dir.join(name));
        assert_eq!(
            Some(text(&o, tags::STUDY_INSTANCE_UID)),
            cta_source.study_instance_uid,
            "{name}"
        );
        assert_eq!(Some(text(&o, tags::PATIENT_ID)), cta_source.patient_id);
        assert_eq!(text(&o, tags::BODY_PART_EXAMINED), "HEART");
        assert_eq!(text(&o, tags::SOFTWARE_VERSIONS), env!("CARGO_PKG_VERSION"));
        let s = text(&o, tags::SERIES_INSTANCE_UID);
        assert_ne!(Some(&s), cta_source.series_instance_uid.as_ref());
        assert!(series.insert(s), "{name} shares a series");
    }

    // REG: truth SPECT points land where the truth similarity puts them
    let reg = read(&out_dir.join(artifact::REGISTRATION_DCM));
    assert_eq!(
        Some(text(&reg, tags::FRAME_OF_REFERENCE_UID)),
        cta_source.frame_of_reference_uid
    );
    let refs = items(&reg, tags::REFERENCED_SERIES_SEQUENCE);
    let referenced: Vec<String> = refs
        .iter()
        .map(|r| text(r, tags::SERIES_INSTANCE_UID))
        .collect();
    for s in [&cta_source, &spect_source] {
        assert!(referenced.contains(s.series_instance_uid.as_ref().unwrap()));
    }
    let spect_item = &items(&reg, tags::REGISTRATION_SEQUENCE)[1];
    assert_eq!(
        Some(text(spect_item, tags::FRAME_OF_REFERENCE_UID)),
        spect_source.frame_of_reference_uid
    );
    let ms = &items(
        &items(spect_item, tags::MATRIX_REGISTRATION_SEQUENCE)[0],
        tags::MATRIX_SEQUENCE,
    )[0];
    let m = matrix(ms);
    let s = truth.to_similarity();
    let expected_type = if (s.scale - 1.0).abs() < 1e-6 {
        "RIGID"
    } else {
        "RIGID_SCALE"
    };
    assert_eq!(
        text(ms, tags::FRAME_OF_REFERENCE_TRANSFORMATION_MATRIX_TYPE),
        expected_type
    );
    let l = &phantom.truth.landmarks;
    let mut pairs = vec![
        (l.spect.apex_mm, l.cta.apex_mm),
        (l.spect.base_centre_mm, l.cta.base_centre_mm),
        (l.spect.lv_centre_mm, l.cta.lv_centre_mm),
    ];
    pairs.extend(
        l.spect
            .anterior_groove_mm
            .iter()
            .copied()
            .zip(l.cta.anterior_groove_mm.iter().copied()),
    );
    // truth: x_cta = similarity(q + u(q)), u the displacement in SPECT world
    let u = &phantom.truth.spect_to_cta.displacement_in_spect_world;
    for (p_spect, p_cta) in pairs {
        let p = Point3::from(p_spect);
        assert!((m.transform_point(&p) - s.apply(&p)).norm() < 1e-4);
        let moved = p + u.displacement(&p);
        let left = (m.transform_point(&moved) - Point3::from(p_cta)).norm();
        assert!(left < 1e-3, "truth landmark off by {left} mm");
    }

    // DSR: the map read back is displacement.nii.gz's, node by node
    let dsr = read(&out_dir.join(artifact::DEFORMABLE_REGISTRATION_DCM));
    let item = &items(&dsr, tags::DEFORMABLE_REGISTRATION_SEQUENCE)[0];
    assert_eq!(
        Some(text(item, tags::SOURCE_FRAME_OF_REFERENCE_UID)),
        spect_source.frame_of_reference_uid
    );
    let pre = matrix(&items(item, tags::PRE_DEFORMATION_MATRIX_REGISTRATION_SEQUENCE)[0]);
    let grid = &items(item, tags::DEFORMABLE_REGISTRATION_GRID_SEQUENCE)[0];
    let f = |tag| grid.element(tag).unwrap().to_multi_float64().unwrap();
    let (ipp, res, dims) = (
        f(tags::IMAGE_POSITION_PATIENT),
        f(tags::GRID_RESOLUTION),
        f(tags::GRID_DIMENSIONS),
    );
    assert_eq!(
        f(tags::IMAGE_ORIENTATION_PATIENT),
        [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    );
    let vectors = grid
        .element(tags::VECTOR_GRID_DATA)
        .unwrap()
        .to_multi_float32()
        .unwrap();
    let nii = ReaderOptions::new()
        .read_file(out_dir.join(artifact::DISPLACEMENT))
        .unwrap();
    let h = nii.header().clone();
    let field = nii.into_volume().into_ndarray::<f32>().unwrap();
    // the NIfTI grid's LPS affine (sform is RAS)
    let ras_to_lps = Matrix4::from_diagonal(&nalgebra::Vector4::new(-1.0, -1.0, 1.0, 1.0));
    let sform = Matrix4::from_row_slice(
        &[h.srow_x, h.srow_y, h.srow_z, [0.0, 0.0, 0.0, 1.0]]
            .concat()
            .iter()
            .map(|&v| v as f64)
            .collect::<Vec<_>>(),
    );
    let lps_to_index = (ras_to_lps * sform).try_inverse().unwrap();
    let [nx, ny, nz] = [dims[0] as usize, dims[1] as usize, dims[2] as usize];
    assert_eq!(nx * ny * nz, field.len() / 3, "same node count");
    let mut worst = 0.0f64;
    for n in 0..nx * ny * nz {
        let (i, j, k) = (n % nx, (n / nx) % ny, n / (nx * ny));
        let x = Point3::new(
            ipp[0] + i as f64 * res[0],
            ipp[1] + j as f64 * res[1],
            ipp[2] + k as f64 * res[2],
        );
        let d = Vector3::new(
            vectors[3 * n] as f64,
            vectors[3 * n + 1] as f64,
            vectors[3 * n + 2] as f64,
        );
        let dicom_target = pre.transform_point(&x) + d;
        let ijk = lps_to_index.transform_point(&x);
        let idx: Vec<usize> = (0..3)
            .map(|a| {
                let r = ijk[a].round();
                assert!((ijk[a] - r).abs() < 1e-3, "node off the NIfTI grid: {ijk}");
                r as usize
            })
            .collect();
        let nifti_d = Vector3::from_fn(|c, _| field[[idx[0], idx[1], idx[2], 0, c]] as f64);
        worst = worst.max((dicom_target - (x + nifti_d)).norm());
    }
    assert!(
        worst < 1e-3,
        "DSR and displacement.nii.gz differ by {worst} mm"
    );
    eprintln!(
        "DSR vs displacement.nii.gz: worst {worst:.2e} mm over {} nodes",
        nx * ny * nz
    );

    // NM: the counts and the grid of spect_on_cta.nii.gz
    let fused = read_nifti(
        &out_dir.join(artifact::SPECT_ON_CTA),
        &LoadOptions::default(),
    )
    .unwrap();
    let nm_bytes = std::fs::read(out_dir.join(artifact::SPECT_ON_CTA_DCM)).unwrap();
    let nm = read(&out_dir.join(artifact::SPECT_ON_CTA_DCM));
    assert_eq!(
        Some(text(&nm, tags::FRAME_OF_REFERENCE_UID)),
        cta_source.frame_of_reference_uid
    );
    let slope: f64 = text(&nm, tags::RESCALE_SLOPE).parse().unwrap();
    let reloaded = load_dicom_bytes(&[&nm_bytes], &LoadOptions::default()).unwrap();
    assert_same_values(&reloaded.volume, &fused, slope);

    if let Some(py) = python_check(&out_dir) {
        eprintln!("pydicom: {py}");
        let read: Vec<&str> = py["read"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap())
            .collect();
        for name in DICOM_ARTIFACTS {
            assert!(read.contains(&name), "pydicom did not read {name}");
        }
        assert!(py["dsr"]["off_grid_max"].as_f64().unwrap() < 1e-3);
        assert!(py["dsr"]["max_error_mm"].as_f64().unwrap() < 1e-3);
        assert!(py["nm"]["off_grid_max"].as_f64().unwrap() < 1e-3);
        let nm_error = py["nm"]["max_error"].as_f64().unwrap();
        assert!(
            nm_error <= slope / 2.0 + 1e-4 * slope.max(1.0),
            "{nm_error}"
        );
        let v: Vec<f64> = py["reg_matrix"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        assert!((Matrix4::from_row_slice(&v) - m).amax() < 1e-12);
    }
}

/// Every voxel of `dicom` (placed by its own header) holds the value of
/// `nifti` at the same point, within half a rescale step.
fn assert_same_values(dicom: &Volume<f32>, nifti: &Volume<f32>, slope: f64) {
    assert_eq!(dicom.geometry.voxel_count(), nifti.geometry.voxel_count());
    let to_nifti = nifti.geometry.world_to_index() * dicom.geometry.index_to_world();
    let [nx, ny, nz] = dicom.geometry.dims;
    let mut worst = 0.0f64;
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let q = to_nifti.transform_point(&Point3::new(i as f64, j as f64, k as f64));
                let r = q.map(|v| v.round());
                assert!((q - r).norm() < 1e-3, "voxel off the CTA grid: {q}");
                let a = *dicom.at(i, j, k) as f64;
                let b = *nifti.at(r.x as usize, r.y as usize, r.z as usize) as f64;
                worst = worst.max((a - b).abs());
            }
        }
    }
    assert!(
        worst <= slope / 2.0 + 1e-4 * slope.max(1.0),
        "NM values differ by {worst} (slope {slope})"
    );
    eprintln!("NM vs spect_on_cta.nii.gz: worst {worst:.3e} (slope {slope:.3e})");
}

/// NIfTI in (no DICOM study): the objects are still valid, in a new study of
/// their own with an empty patient module.
#[test]
fn nifti_job_writes_valid_dicom_results_in_a_new_study() {
    let dir = tempfile::tempdir().unwrap();
    let cta = dir.path().join("cta/volume.nii.gz");
    let spect = dir.path().join("spect/volume.nii.gz");
    std::fs::create_dir_all(cta.parent().unwrap()).unwrap();
    std::fs::create_dir_all(spect.parent().unwrap()).unwrap();
    write_nifti_gz(&cta, &common::cta_volume()).unwrap();
    write_nifti_gz(&spect, &common::spect_volume()).unwrap();
    let out_dir = dir.path().join("out");
    let out = run_job(
        cta,
        spect,
        &out_dir,
        JobOptions {
            method: Some(MethodName::Scanner),
            ..JobOptions::default()
        },
    );
    check_listed_and_valid(&out, &out_dir, &DICOM_ARTIFACTS);
    let study: Vec<String> = DICOM_ARTIFACTS
        .iter()
        .map(|n| text(&read(&out_dir.join(n)), tags::STUDY_INSTANCE_UID))
        .collect();
    assert!(study[0].starts_with("2.25."));
    assert!(study.iter().all(|s| *s == study[0]), "one study: {study:?}");
    let reg = read(&out_dir.join(artifact::REGISTRATION_DCM));
    assert_eq!(text(&reg, tags::PATIENT_ID), "");
    assert!(reg.element(tags::REFERENCED_SERIES_SEQUENCE).is_err());
    // scanner: the identity, registered by the equipment
    let spect_item = &items(&reg, tags::REGISTRATION_SEQUENCE)[1];
    let mr = &items(spect_item, tags::MATRIX_REGISTRATION_SEQUENCE)[0];
    assert_eq!(
        matrix(&items(mr, tags::MATRIX_SEQUENCE)[0]),
        Matrix4::identity()
    );
    let code = &items(mr, tags::REGISTRATION_TYPE_CODE_SEQUENCE)[0];
    assert_eq!(text(code, tags::CODE_VALUE), "125023");
}

/// pydicom + nibabel read the same files and find the same maps.
fn python_check(out_dir: &Path) -> Option<serde_json::Value> {
    let Ok(python) = std::env::var("CARDIOFUSE_TEST_PYTHON") else {
        eprintln!(
            "skipped pydicom check: CARDIOFUSE_TEST_PYTHON is not set (scripts/test.sh sets it)"
        );
        return None;
    };
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/dicom_results_check.py");
    let out = Command::new(&python)
        .arg(&script)
        .arg(out_dir)
        .output()
        .unwrap_or_else(|e| panic!("CARDIOFUSE_TEST_PYTHON={python} cannot run: {e}"));
    assert!(
        out.status.success(),
        "{script:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    Some(serde_json::from_slice(&out.stdout).expect("checker prints one JSON object"))
}
