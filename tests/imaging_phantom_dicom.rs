//! The phantom's DICOM export read back by the DICOM reader: an oblique CT
//! series and an NM multi-frame object must reload as the volumes written
//! (values exactly, geometry to the precision of DICOM decimal strings).

use cardiofuse::imaging::{load_study, Geometry, LoadOptions, StudyFormat, Volume};
use cardiofuse::phantom::dicom::{write_ct_series, write_nm_multiframe};
use nalgebra::Rotation3;

fn oblique(dims: [usize; 3], spacing: [f64; 3]) -> Geometry {
    let r = Rotation3::from_euler_angles(0.2, -0.35, 0.7);
    Geometry::new(dims, spacing, [-80.25, 41.5, -300.0], *r.matrix()).unwrap()
}

fn assert_same_grid(a: &Geometry, b: &Geometry) {
    assert_eq!(a.dims, b.dims);
    let d = (a.index_to_world() - b.index_to_world()).amax();
    assert!(d < 1e-3, "affines differ by {d} mm");
}

#[test]
fn phantom_ct_series_reloads_as_written() {
    let g = oblique([9, 7, 6], [0.45, 0.45, 0.8]);
    let data = (0..g.voxel_count())
        .map(|n| ((n * 37) % 4000) as f32 - 1024.0)
        .collect();
    let cta = Volume::new(g, data).unwrap();
    let dir = tempfile::tempdir().unwrap();
    write_ct_series(dir.path(), &cta, 7).unwrap();
    let mut files: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    files.reverse();
    let study = load_study(&files, &LoadOptions::default()).unwrap();
    assert_eq!(study.format, StudyFormat::DicomSeries);
    assert_eq!(study.metadata.modality.as_deref(), Some("CT"));
    assert_same_grid(&study.volume.geometry, &cta.geometry);
    assert_eq!(study.volume.data, cta.data);
}

#[test]
fn phantom_nm_multiframe_reloads_as_written() {
    let g = oblique([8, 8, 5], [6.4, 6.4, 6.4]);
    let data = (0..g.voxel_count())
        .map(|n| ((n * 101) % 60000) as f32)
        .collect();
    let spect = Volume::new(g, data).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("spect.dcm");
    write_nm_multiframe(&path, &spect, 7).unwrap();
    let study = load_study(&[path], &LoadOptions::default()).unwrap();
    assert_eq!(study.format, StudyFormat::DicomMultiFrame);
    assert_eq!(study.metadata.modality.as_deref(), Some("NM"));
    assert_same_grid(&study.volume.geometry, &spect.geometry);
    assert_eq!(study.volume.data, spect.data);
}

/// The ingest keeps what the DICOM results are written from: the patient,
/// study and series attributes and every instance's UIDs; NIfTI keeps none.
#[test]
fn dicom_ingest_keeps_the_source_headers_for_the_results() {
    use cardiofuse::phantom::dicom::phantom_uid;
    let g = oblique([5, 4, 3], [1.0, 1.0, 2.0]);
    let cta = Volume::new(g.clone(), vec![0.0; g.voxel_count()]).unwrap();
    let dir = tempfile::tempdir().unwrap();
    write_ct_series(dir.path(), &cta, 11).unwrap();
    let files: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    let study = load_study(&files, &LoadOptions::default()).unwrap();
    let source = study.dicom_source.expect("DICOM keeps its source");
    assert_eq!(source.patient_name.as_deref(), Some("Phantom^Seed11"));
    assert_eq!(source.patient_id.as_deref(), Some("PHANTOM-11"));
    assert_eq!(source.study_instance_uid, Some(phantom_uid(11, "study")));
    assert_eq!(
        source.series_instance_uid,
        Some(phantom_uid(11, "cta-series"))
    );
    assert_eq!(
        source.frame_of_reference_uid,
        Some(phantom_uid(11, "cta-frame-of-reference"))
    );
    assert_eq!(source.modality.as_deref(), Some("CT"));
    let mut uids: Vec<String> = source
        .instances
        .iter()
        .map(|i| i.sop_instance_uid.clone())
        .collect();
    uids.sort();
    let mut expected: Vec<String> = (0..3)
        .map(|k| phantom_uid(11, &format!("cta-slice-{k}")))
        .collect();
    expected.sort();
    assert_eq!(uids, expected);
    // `{:?}` of a study is safe to log
    let debug = format!("{source:?}");
    assert!(
        !debug.contains("Phantom^Seed11") && !debug.contains("PHANTOM-11"),
        "{debug}"
    );
    // the sidecar round-trips beside a volume
    let volume = dir.path().join("volume.nii.gz");
    source.write_into(dir.path()).unwrap();
    assert_eq!(
        cardiofuse::imaging::DicomSource::read_beside(&volume).unwrap(),
        Some(source)
    );
    let empty = tempfile::tempdir().unwrap();
    assert_eq!(
        cardiofuse::imaging::DicomSource::read_beside(&empty.path().join("volume.nii.gz")).unwrap(),
        None
    );
}
