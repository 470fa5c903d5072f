//! Hostile and broken DICOM input: every case is a precise client error
//! (never a panic, never an I/O/500 class), with closed-form checks of the
//! geometry that valid input must produce.

mod imaging_support;

use cardiofuse::imaging::{
    load_dicom_bytes, load_dicom_zip_bytes, load_study, ErrorClass, GeometryError, ImagingError,
    LoadOptions,
};
use dicom_core::{DataElement, PrimitiveValue, VR};
use dicom_dictionary_std::tags;
use imaging_support::fixture::{series, zip_of, CtSlice};

fn load(files: &[Vec<u8>]) -> Result<cardiofuse::imaging::LoadedStudy, ImagingError> {
    let refs: Vec<&[u8]> = files.iter().map(Vec::as_slice).collect();
    load_dicom_bytes(&refs, &LoadOptions::default())
}

fn client_error(files: &[Vec<u8>], needle: &str) -> ImagingError {
    let err = load(files).expect_err("hostile input must be rejected");
    assert!(err.to_string().contains(needle), "{err:?} lacks {needle:?}");
    assert!(
        matches!(
            err.status_class(),
            ErrorClass::Invalid | ErrorClass::Unsupported | ErrorClass::TooLarge
        ),
        "{err}"
    );
    err
}

#[test]
fn fixture_series_is_placed_and_rescaled_exactly() {
    let mut files = series(4, "2.25.77");
    files.reverse();
    let study = load(&files).unwrap();
    let g = &study.volume.geometry;
    assert_eq!(g.dims, [4, 3, 4]);
    assert_eq!(g.spacing, [0.75, 0.5, 2.0]);
    assert_eq!(g.origin, [-10.0, 20.0, 0.0]);
    // voxel (i = col, j = row, k) holds k·2·100 + row·10 + col − 1024
    for (i, j, k) in [(0, 0, 0), (3, 2, 3), (1, 2, 1)] {
        let stored = (2 * k * 100 + j * 10 + i) as f32;
        assert_eq!(*study.volume.at(i, j, k), stored - 1024.0);
    }
    let zipped = load_dicom_zip_bytes(&zip_of(&files), &LoadOptions::default()).unwrap();
    assert_eq!(zipped.volume, study.volume);
}

#[test]
fn native_transfer_syntaxes_decode_to_the_same_volume() {
    let reference = load(&[CtSlice::at(0.0, "2.25.1").bytes()]).unwrap().volume;
    for ts in [
        "1.2.840.10008.1.2",      // implicit VR little endian
        "1.2.840.10008.1.2.2",    // explicit VR big endian
        "1.2.840.10008.1.2.1.99", // deflated explicit VR little endian
    ] {
        let study = load(&[CtSlice::at(0.0, "2.25.1").bytes_in(ts)])
            .unwrap_or_else(|e| panic!("{ts}: {e}"));
        assert_eq!(study.volume, reference, "{ts}");
    }
}

#[test]
fn oblique_series_follows_the_slice_normal_not_instance_numbers() {
    // rows along (0, 1, 0), columns along (0, 0, −1): normal = row × col = (−1, 0, 0)
    let files: Vec<Vec<u8>> = (0..3)
        .map(|k| {
            let mut s = CtSlice::at(0.0, "2.25.9");
            s.iop = "0\\1\\0\\0\\0\\-1".into();
            // positions step along −x; instance numbers deliberately reversed
            s.ipp = format!("{}\\5\\7", -3.0 * k as f64);
            s.instance = 10 - k as u32;
            s.bytes()
        })
        .collect();
    let study = load(&files).unwrap();
    let g = &study.volume.geometry;
    assert_eq!(g.origin, [0.0, 5.0, 7.0]);
    assert_eq!(g.spacing[2], 3.0);
    let p = g.index_to_point(&nalgebra::Point3::new(1.0, 2.0, 2.0));
    // col 1 → +0.75 along y, row 2 → +1.0 along −z, slice 2 → 6 mm along −x
    assert!(
        (p.coords - nalgebra::Vector3::new(-6.0, 5.75, 6.0)).norm() < 1e-12,
        "{p}"
    );
}

#[test]
fn nan_and_infinite_geometry_is_rejected_naming_the_attribute() {
    let mut s = CtSlice::at(0.0, "2.25.1");
    s.pixel_spacing = "NaN\\0.5".into();
    client_error(&[s.bytes()], "PixelSpacing");
    let mut s = CtSlice::at(0.0, "2.25.1");
    s.ipp = "0\\inf\\0".into();
    client_error(&[s.bytes()], "ImagePositionPatient");
    let mut s = CtSlice::at(0.0, "2.25.1");
    s.pixel_spacing = "0\\0.5".into();
    let err = client_error(&[s.bytes()], "spacing");
    assert!(
        matches!(
            err,
            ImagingError::Geometry(GeometryError::BadSpacing { .. })
        ),
        "{err}"
    );
    let mut s = CtSlice::at(0.0, "2.25.1");
    s.slope = "abc".into();
    client_error(&[s.bytes()], "RescaleSlope");
}

#[test]
fn zero_sized_images_are_rejected() {
    let mut s = CtSlice::at(0.0, "2.25.1");
    s.rows = 0;
    s.pixels.clear();
    let err = client_error(&[s.bytes()], "zero");
    assert!(
        matches!(
            err,
            ImagingError::Geometry(GeometryError::ZeroDimension { axis: 1 })
        ),
        "{err}"
    );
}

#[test]
fn non_orthogonal_direction_cosines_are_rejected() {
    let mut s = CtSlice::at(0.0, "2.25.1");
    s.iop = "1\\0\\0\\0.3\\0.9539392\\0".into();
    let err = client_error(&[s.bytes()], "not orthonormal");
    assert!(matches!(
        err,
        ImagingError::Geometry(GeometryError::NonOrthonormalDirection { .. })
    ));
    let mut s = CtSlice::at(0.0, "2.25.1");
    s.iop = "1\\0\\0\\1\\0\\0".into();
    client_error(&[s.bytes()], "parallel");
}

#[test]
fn mixed_series_are_listed() {
    let mut files = series(2, "2.25.100");
    files.extend(series(3, "2.25.200"));
    let err = client_error(&files, "choose one with series_uid");
    let ImagingError::MultipleSeries { series } = err else {
        panic!()
    };
    let listed: Vec<(&str, usize)> = series
        .iter()
        .map(|s| (s.series_instance_uid.as_str(), s.instances))
        .collect();
    assert_eq!(listed, vec![("2.25.100", 2), ("2.25.200", 3)]);
}

#[test]
fn duplicate_and_sheared_slices_are_rejected() {
    let a = CtSlice::at(4.0, "2.25.1").bytes();
    let mut b = CtSlice::at(4.0, "2.25.1");
    b.instance = 2;
    client_error(&[a.clone(), b.bytes()], "same position");

    // gantry tilt: each slice shifted 0.4 mm along y
    let tilted: Vec<Vec<u8>> = (0..3)
        .map(|k| {
            let mut s = CtSlice::at(2.0 * k as f64, "2.25.1");
            s.ipp = format!("-10\\{}\\{}", 20.0 + 0.4 * k as f64, 2.0 * k as f64);
            s.bytes()
        })
        .collect();
    client_error(&tilted, "gantry tilt");

    let mut uneven = series(3, "2.25.1");
    let mut far = CtSlice::at(9.0, "2.25.1");
    far.instance = 4;
    uneven.push(far.bytes());
    client_error(&uneven, "not uniform");
}

#[test]
fn short_pixel_data_is_truncated_and_huge_declared_images_are_too_large() {
    let mut s = CtSlice::at(0.0, "2.25.1");
    s.pixels.truncate(5);
    let err = client_error(&[s.bytes()], "holds 10 bytes");
    assert!(matches!(err, ImagingError::Truncated { .. }), "{err}");

    let mut s = CtSlice::at(0.0, "2.25.1");
    s.rows = 65535;
    s.cols = 65535;
    let err = client_error(&[s.bytes()], "voxels");
    assert_eq!(err.status_class(), ErrorClass::TooLarge);
}

#[test]
fn every_truncation_of_a_valid_file_is_a_client_error() {
    let full = CtSlice::at(0.0, "2.25.1").bytes();
    for cut in (0..full.len()).step_by(7) {
        match load(&[full[..cut].to_vec()]) {
            Ok(_) => panic!("a file cut at {cut} of {} bytes loaded", full.len()),
            Err(e) => assert_ne!(e.status_class(), ErrorClass::Io, "cut at {cut}: {e}"),
        }
    }
}

#[test]
fn wrong_magic_is_unrecognised_by_load_study() {
    let mut bytes = CtSlice::at(0.0, "2.25.1").bytes();
    bytes[128..132].copy_from_slice(b"DICN");
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("x.dcm");
    std::fs::write(&path, &bytes).unwrap();
    let err = load_study(&[path], &LoadOptions::default()).unwrap_err();
    assert!(
        matches!(err, ImagingError::UnrecognisedFormat { input: 0 }),
        "{err}"
    );
    let err = load(&[bytes]).unwrap_err();
    assert!(err.to_string().contains("DICM"), "{err}");
}

#[test]
fn element_length_beyond_the_file_is_rejected_before_allocation() {
    let mut bytes = CtSlice::at(0.0, "2.25.1").bytes();
    // PixelData is last: its 32-bit length sits 4 bytes before the 24 pixel bytes
    let n = bytes.len();
    bytes[n - 28..n - 24].copy_from_slice(&0xFFFF_FFF0u32.to_le_bytes());
    client_error(&[bytes], "declares 4294967280 bytes but only 24 remain");
}

#[test]
fn nm_frames_from_several_energy_windows_are_not_one_volume() {
    let mut s = CtSlice::at(0.0, "2.25.5");
    s.sop_class = "1.2.840.10008.5.1.4.1.1.20".into();
    s.rows = 2;
    s.cols = 2;
    s.pixels = vec![1, 2, 3, 4, 5, 6, 7, 8];
    let e = |tag, vr, v: PrimitiveValue| DataElement::new(tag, vr, v);
    s.extra = vec![
        e(tags::MODALITY, VR::CS, "NM".into()),
        e(tags::NUMBER_OF_FRAMES, VR::IS, "2".into()),
        e(
            tags::FRAME_INCREMENT_POINTER,
            VR::AT,
            PrimitiveValue::from(tags::ENERGY_WINDOW_VECTOR),
        ),
        e(
            tags::ENERGY_WINDOW_VECTOR,
            VR::US,
            PrimitiveValue::from([1u16, 2]),
        ),
        e(tags::SPACING_BETWEEN_SLICES, VR::DS, "2".into()),
    ];
    let err = client_error(&[s.bytes()], "EnergyWindowVector");
    assert_eq!(err.status_class(), ErrorClass::Unsupported);

    // the same object stepping through slices loads, frames stacked along the normal
    s.extra[2] = e(
        tags::FRAME_INCREMENT_POINTER,
        VR::AT,
        PrimitiveValue::from(tags::SLICE_VECTOR),
    );
    s.extra[3] = e(tags::SLICE_VECTOR, VR::US, PrimitiveValue::from([2u16, 1]));
    let study = load(&[s.bytes()]).unwrap();
    assert_eq!(study.volume.geometry.dims, [2, 2, 2]);
    assert_eq!(study.volume.geometry.spacing[2], 2.0);
    // frame 0 is slice 2
    assert_eq!(*study.volume.at(0, 0, 1), 1.0 - 1024.0);
    assert_eq!(*study.volume.at(0, 0, 0), 5.0 - 1024.0);
}

#[test]
fn zip_with_no_dicom_or_too_many_entries_is_rejected() {
    let readme = zip_of(&[b"hello".to_vec()]);
    let err = load_dicom_zip_bytes(&readme, &LoadOptions::default()).unwrap_err();
    assert!(err.to_string().contains("no DICOM"), "{err}");
    let many = zip_of(&series(5, "2.25.3"));
    let strict = LoadOptions {
        max_zip_entries: 4,
        ..LoadOptions::default()
    };
    let err = load_dicom_zip_bytes(&many, &strict).unwrap_err();
    assert_eq!(err.status_class(), ErrorClass::TooLarge, "{err}");
    let tight = LoadOptions {
        max_decompressed_bytes: 1000,
        ..LoadOptions::default()
    };
    let err = load_dicom_zip_bytes(&many, &tight).unwrap_err();
    assert_eq!(err.status_class(), ErrorClass::TooLarge, "{err}");
}

/// Regression: each deflated part was checked against the whole limit on its
/// own, so many small deflated parts could together inflate to many times it.
#[test]
fn deflated_parts_are_charged_to_the_study_budget_together() {
    let deflated = "1.2.840.10008.1.2.1.99";
    let files: Vec<Vec<u8>> = (0..3)
        .map(|k| CtSlice::at(2.0 * k as f64, "2.25.5").bytes_in(deflated))
        .collect();
    let compressed: u64 = files.iter().map(|f| f.len() as u64).sum();
    // one native file bounds one inflated data set from above
    let native = CtSlice::at(0.0, "2.25.5").bytes().len() as u64;
    let refs: Vec<&[u8]> = files.iter().map(Vec::as_slice).collect();
    let with_limit = |limit: u64| {
        let options = LoadOptions {
            max_decompressed_bytes: limit,
            ..LoadOptions::default()
        };
        load_dicom_bytes(&refs, &options)
    };
    // room for every part's inflated data set: loads
    with_limit(compressed + 3 * native).unwrap();
    // room for about one: each part alone fits, all three do not
    let err = with_limit(compressed + native).expect_err("three inflated parts past the limit");
    assert_eq!(err.status_class(), ErrorClass::TooLarge, "{err}");
    assert!(err.to_string().contains("inflated data set"), "{err}");
}
