//! DICOM export of a study: the CTA as a CT Image series (one file per axial
//! slice) and the SPECT as one NM Image multi-frame object (RECON TOMO).
//!
//! UIDs are derived from the seed (`2.25.<128-bit hash>`), so the same seed
//! writes the same files. CTA and SPECT get different Frame of Reference
//! UIDs: their world spaces differ by the (unknown to a reader) truth transform.

use crate::imaging::{Geometry, Volume};
use dicom_core::value::{DataSetSequence, PrimitiveValue};
use dicom_core::{DataElement, Tag, VR};
use dicom_dictionary_std::{tags, uids};
use dicom_object::{FileMetaTableBuilder, InMemDicomObject};
use rayon::prelude::*;
use sha2::{Digest, Sha256};
use std::path::Path;

/// Why DICOM files could not be written.
#[derive(Debug, thiserror::Error)]
pub enum DicomWriteError {
    /// The directory or a file could not be created; check permissions and space.
    #[error("cannot write DICOM: {0}")]
    Io(#[from] std::io::Error),
    /// The object could not be encoded (a bug: report the seed).
    #[error("cannot encode DICOM object: {0}")]
    Encode(String),
    /// A multi-frame grid whose slice axis is not row × column (left-handed)
    /// cannot be described by one Image Orientation (Patient); flip an axis.
    #[error("the NM grid is left-handed: its slice axis is not row x column")]
    LeftHanded,
    /// The volume cannot be stored as DICOM (more than 65535 rows/columns/frames).
    #[error("volume {dims:?} is too large for DICOM rows/columns/frames")]
    TooLarge {
        /// The dimensions.
        dims: [usize; 3],
    },
}

/// Offset between stored CT values and HU (`HU = stored + RESCALE_INTERCEPT`).
pub const CT_RESCALE_INTERCEPT: f64 = -1024.0;

/// Deterministic UID under the UUID-derived root 2.25.
pub fn phantom_uid(seed: u64, what: &str) -> String {
    let digest = Sha256::digest(format!("cardiofuse-phantom/{seed}/{what}").as_bytes());
    let mut bytes = [0u8; 16];
    bytes.copy_from_slice(&digest[..16]);
    format!("2.25.{}", u128::from_be_bytes(bytes))
}

/// Decimal String value (≤ 16 characters as DICOM requires).
fn ds(v: f64) -> String {
    for precision in (0..=8).rev() {
        let s = format!("{v:.precision$}");
        let s = if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.').to_string()
        } else {
            s
        };
        if s.len() <= 16 {
            return if s == "-0" { "0".into() } else { s };
        }
    }
    format!("{v:.3e}")
}

fn ds_multi(values: &[f64]) -> PrimitiveValue {
    PrimitiveValue::Strs(values.iter().map(|&v| ds(v)).collect())
}

fn put_str(obj: &mut InMemDicomObject, tag: Tag, vr: VR, value: &str) {
    obj.put(DataElement::new(tag, vr, PrimitiveValue::from(value)));
}

fn put_u16(obj: &mut InMemDicomObject, tag: Tag, value: u16) {
    obj.put(DataElement::new(tag, VR::US, PrimitiveValue::from(value)));
}

/// Row and column direction cosines (IOP) and the slice normal of a grid.
fn orientation(g: &Geometry) -> ([f64; 6], [f64; 3]) {
    let d = g.direction;
    ([d[0][0], d[0][1], d[0][2], d[1][0], d[1][1], d[1][2]], d[2])
}

/// What the DICOM objects say about how the study was acquired.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Acquisition<'a> {
    /// Patient Position (0018,5100) of both objects, e.g. `HFS`, `FFS`.
    pub patient_position: &'a str,
    /// Series Description of the NM object.
    pub spect_description: &'a str,
}

impl Default for Acquisition<'_> {
    /// What the basic family has always written.
    fn default() -> Self {
        Acquisition {
            patient_position: "FFS",
            spect_description: "MPI SPECT short axis (synthetic)",
        }
    }
}

/// Elements shared by both objects: patient, study, equipment.
fn common(obj: &mut InMemDicomObject, seed: u64, acquisition: &Acquisition<'_>) {
    put_str(
        obj,
        tags::PATIENT_NAME,
        VR::PN,
        &format!("Phantom^Seed{seed}"),
    );
    put_str(obj, tags::PATIENT_ID, VR::LO, &format!("PHANTOM-{seed}"));
    put_str(obj, tags::PATIENT_BIRTH_DATE, VR::DA, "");
    put_str(obj, tags::PATIENT_SEX, VR::CS, "O");
    put_str(
        obj,
        tags::STUDY_INSTANCE_UID,
        VR::UI,
        &phantom_uid(seed, "study"),
    );
    put_str(obj, tags::STUDY_DATE, VR::DA, "20260101");
    put_str(obj, tags::STUDY_TIME, VR::TM, "090000");
    put_str(
        obj,
        tags::STUDY_ID,
        VR::SH,
        &format!("{}", seed % 1_000_000),
    );
    put_str(obj, tags::ACCESSION_NUMBER, VR::SH, "");
    put_str(obj, tags::REFERRING_PHYSICIAN_NAME, VR::PN, "");
    put_str(
        obj,
        tags::STUDY_DESCRIPTION,
        VR::LO,
        "cardiofuse synthetic SPECT/CTA phantom",
    );
    put_str(obj, tags::MANUFACTURER, VR::LO, "cardiofuse phantom");
    put_str(obj, tags::BODY_PART_EXAMINED, VR::CS, "HEART");
    put_str(obj, tags::POSITION_REFERENCE_INDICATOR, VR::LO, "");
    put_str(
        obj,
        tags::PATIENT_POSITION,
        VR::CS,
        acquisition.patient_position,
    );
    put_u16(obj, tags::SAMPLES_PER_PIXEL, 1);
    put_str(obj, tags::PHOTOMETRIC_INTERPRETATION, VR::CS, "MONOCHROME2");
}

fn write_file(obj: InMemDicomObject, path: &Path) -> Result<(), DicomWriteError> {
    let file = obj
        .with_meta(FileMetaTableBuilder::new().transfer_syntax(uids::EXPLICIT_VR_LITTLE_ENDIAN))
        .map_err(|e| DicomWriteError::Encode(e.to_string()))?;
    file.write_to_file(path).map_err(|e| match e {
        dicom_object::WriteError::WriteFile { source, .. } => DicomWriteError::Io(source),
        other => DicomWriteError::Encode(other.to_string()),
    })
}

/// Writes `cta` (HU) as `dir/slice_NNNN.dcm`, one CT Image per k slice,
/// stored as `HU − CT_RESCALE_INTERCEPT` in 12 bits.
///
/// # Errors
/// [`DicomWriteError`] when a file cannot be written.
pub fn write_ct_series(dir: &Path, cta: &Volume<f32>, seed: u64) -> Result<(), DicomWriteError> {
    write_ct_series_as(dir, cta, seed, &Acquisition::default())
}

/// [`write_ct_series`] with the given acquisition description. Image
/// Position (Patient) follows the grid slice by slice, so a negative slice
/// step or a flipped row direction (feet-first) is written as it is.
///
/// # Errors
/// [`DicomWriteError`] when a file cannot be written.
pub fn write_ct_series_as(
    dir: &Path,
    cta: &Volume<f32>,
    seed: u64,
    acquisition: &Acquisition<'_>,
) -> Result<(), DicomWriteError> {
    let g = &cta.geometry;
    let [nx, ny, nz] = g.dims;
    if nx > 65535 || ny > 65535 {
        return Err(DicomWriteError::TooLarge { dims: g.dims });
    }
    std::fs::create_dir_all(dir)?;
    let (iop, _) = orientation(g);
    let series = phantom_uid(seed, "cta-series");
    let frame = phantom_uid(seed, "cta-frame-of-reference");
    (0..nz).into_par_iter().try_for_each(|k| {
        let mut obj = InMemDicomObject::new_empty();
        common(&mut obj, seed, acquisition);
        put_str(
            &mut obj,
            tags::SOP_CLASS_UID,
            VR::UI,
            uids::CT_IMAGE_STORAGE,
        );
        put_str(
            &mut obj,
            tags::SOP_INSTANCE_UID,
            VR::UI,
            &phantom_uid(seed, &format!("cta-slice-{k}")),
        );
        put_str(&mut obj, tags::SERIES_INSTANCE_UID, VR::UI, &series);
        put_str(&mut obj, tags::FRAME_OF_REFERENCE_UID, VR::UI, &frame);
        put_str(&mut obj, tags::MODALITY, VR::CS, "CT");
        put_str(&mut obj, tags::SERIES_NUMBER, VR::IS, "1");
        put_str(
            &mut obj,
            tags::SERIES_DESCRIPTION,
            VR::LO,
            "Coronary CTA (synthetic)",
        );
        put_str(
            &mut obj,
            tags::INSTANCE_NUMBER,
            VR::IS,
            &(k + 1).to_string(),
        );
        obj.put(DataElement::new(
            tags::IMAGE_TYPE,
            VR::CS,
            PrimitiveValue::Strs(
                ["ORIGINAL", "PRIMARY", "AXIAL"]
                    .iter()
                    .map(|s| s.to_string())
                    .collect(),
            ),
        ));
        let ipp = g.index_to_point(&nalgebra::Point3::new(0.0, 0.0, k as f64));
        obj.put(DataElement::new(
            tags::IMAGE_POSITION_PATIENT,
            VR::DS,
            ds_multi(&[ipp.x, ipp.y, ipp.z]),
        ));
        obj.put(DataElement::new(
            tags::IMAGE_ORIENTATION_PATIENT,
            VR::DS,
            ds_multi(&iop),
        ));
        // PixelSpacing is (between rows, between columns) = (j spacing, i spacing)
        obj.put(DataElement::new(
            tags::PIXEL_SPACING,
            VR::DS,
            ds_multi(&[g.spacing[1], g.spacing[0]]),
        ));
        put_str(&mut obj, tags::SLICE_THICKNESS, VR::DS, &ds(g.spacing[2]));
        put_str(
            &mut obj,
            tags::SPACING_BETWEEN_SLICES,
            VR::DS,
            &ds(g.spacing[2]),
        );
        put_str(&mut obj, tags::SLICE_LOCATION, VR::DS, &ds(ipp.z));
        put_str(&mut obj, tags::KVP, VR::DS, "120");
        put_u16(&mut obj, tags::ROWS, ny as u16);
        put_u16(&mut obj, tags::COLUMNS, nx as u16);
        put_u16(&mut obj, tags::BITS_ALLOCATED, 16);
        put_u16(&mut obj, tags::BITS_STORED, 12);
        put_u16(&mut obj, tags::HIGH_BIT, 11);
        put_u16(&mut obj, tags::PIXEL_REPRESENTATION, 0);
        put_str(
            &mut obj,
            tags::RESCALE_INTERCEPT,
            VR::DS,
            &ds(CT_RESCALE_INTERCEPT),
        );
        put_str(&mut obj, tags::RESCALE_SLOPE, VR::DS, "1");
        put_str(&mut obj, tags::RESCALE_TYPE, VR::LO, "HU");
        put_str(&mut obj, tags::WINDOW_CENTER, VR::DS, "300");
        put_str(&mut obj, tags::WINDOW_WIDTH, VR::DS, "800");
        let plane = &cta.data[k * nx * ny..(k + 1) * nx * ny];
        let stored: Vec<u16> = plane
            .iter()
            .map(|&hu| {
                (hu as f64 - CT_RESCALE_INTERCEPT)
                    .round()
                    .clamp(0.0, 4095.0) as u16
            })
            .collect();
        obj.put(DataElement::new(
            tags::PIXEL_DATA,
            VR::OW,
            PrimitiveValue::U16(stored.into()),
        ));
        write_file(obj, &dir.join(format!("slice_{:04}.dcm", k + 1)))
    })
}

/// Writes `spect` (counts) as one NM Image multi-frame object, one frame per
/// k slice, geometry in the Detector Information Sequence (and, for readers
/// that look there, at the top level too).
///
/// # Errors
/// [`DicomWriteError`] when the file cannot be written or counts exceed 16 bits.
pub fn write_nm_multiframe(
    path: &Path,
    spect: &Volume<f32>,
    seed: u64,
) -> Result<(), DicomWriteError> {
    write_nm_multiframe_as(path, spect, seed, &Acquisition::default())
}

/// [`write_nm_multiframe`] with the given acquisition description. The grid's
/// direction must be a proper rotation (DICOM's slice normal is row × column);
/// oblique (reoriented) grids are written through Image Orientation (Patient).
///
/// # Errors
/// [`DicomWriteError`] when the file cannot be written, the counts exceed 16
/// bits, or the grid is left-handed ([`DicomWriteError::LeftHanded`]).
pub fn write_nm_multiframe_as(
    path: &Path,
    spect: &Volume<f32>,
    seed: u64,
    acquisition: &Acquisition<'_>,
) -> Result<(), DicomWriteError> {
    let g = &spect.geometry;
    let [nx, ny, nz] = g.dims;
    if nx > 65535 || ny > 65535 || nz > 65535 {
        return Err(DicomWriteError::TooLarge { dims: g.dims });
    }
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent)?;
    }
    if g.direction_matrix().determinant() < 0.0 {
        return Err(DicomWriteError::LeftHanded);
    }
    let (iop, _) = orientation(g);
    let ipp = g.index_to_point(&nalgebra::Point3::origin());
    let mut obj = InMemDicomObject::new_empty();
    common(&mut obj, seed, acquisition);
    put_str(
        &mut obj,
        tags::SOP_CLASS_UID,
        VR::UI,
        uids::NUCLEAR_MEDICINE_IMAGE_STORAGE,
    );
    put_str(
        &mut obj,
        tags::SOP_INSTANCE_UID,
        VR::UI,
        &phantom_uid(seed, "spect-instance"),
    );
    put_str(
        &mut obj,
        tags::SERIES_INSTANCE_UID,
        VR::UI,
        &phantom_uid(seed, "spect-series"),
    );
    put_str(
        &mut obj,
        tags::FRAME_OF_REFERENCE_UID,
        VR::UI,
        &phantom_uid(seed, "spect-frame-of-reference"),
    );
    put_str(&mut obj, tags::MODALITY, VR::CS, "NM");
    put_str(&mut obj, tags::SERIES_NUMBER, VR::IS, "2");
    put_str(
        &mut obj,
        tags::SERIES_DESCRIPTION,
        VR::LO,
        acquisition.spect_description,
    );
    put_str(&mut obj, tags::INSTANCE_NUMBER, VR::IS, "1");
    obj.put(DataElement::new(
        tags::IMAGE_TYPE,
        VR::CS,
        PrimitiveValue::Strs(
            ["ORIGINAL", "PRIMARY", "RECON TOMO", "EMISSION"]
                .iter()
                .map(|s| s.to_string())
                .collect(),
        ),
    ));
    put_str(&mut obj, tags::NUMBER_OF_FRAMES, VR::IS, &nz.to_string());
    obj.put(DataElement::new(
        tags::FRAME_INCREMENT_POINTER,
        VR::AT,
        PrimitiveValue::Tags(
            [
                tags::ENERGY_WINDOW_VECTOR,
                tags::DETECTOR_VECTOR,
                tags::ROTATION_VECTOR,
                tags::SLICE_VECTOR,
            ]
            .into_iter()
            .collect(),
        ),
    ));
    let ones = vec![1u16; nz];
    for (vector, count) in [
        (tags::ENERGY_WINDOW_VECTOR, tags::NUMBER_OF_ENERGY_WINDOWS),
        (tags::DETECTOR_VECTOR, tags::NUMBER_OF_DETECTORS),
        (tags::ROTATION_VECTOR, tags::NUMBER_OF_ROTATIONS),
    ] {
        obj.put(DataElement::new(
            vector,
            VR::US,
            PrimitiveValue::U16(ones.clone().into()),
        ));
        put_u16(&mut obj, count, 1);
    }
    let slices: Vec<u16> = (1..=nz as u16).collect();
    obj.put(DataElement::new(
        tags::SLICE_VECTOR,
        VR::US,
        PrimitiveValue::U16(slices.into()),
    ));
    put_u16(&mut obj, tags::NUMBER_OF_SLICES, nz as u16);
    let mut detector = InMemDicomObject::new_empty();
    detector.put(DataElement::new(
        tags::IMAGE_POSITION_PATIENT,
        VR::DS,
        ds_multi(&[ipp.x, ipp.y, ipp.z]),
    ));
    detector.put(DataElement::new(
        tags::IMAGE_ORIENTATION_PATIENT,
        VR::DS,
        ds_multi(&iop),
    ));
    obj.put(DataElement::new(
        tags::DETECTOR_INFORMATION_SEQUENCE,
        VR::SQ,
        DataSetSequence::from(vec![detector]),
    ));
    obj.put(DataElement::new(
        tags::IMAGE_POSITION_PATIENT,
        VR::DS,
        ds_multi(&[ipp.x, ipp.y, ipp.z]),
    ));
    obj.put(DataElement::new(
        tags::IMAGE_ORIENTATION_PATIENT,
        VR::DS,
        ds_multi(&iop),
    ));
    obj.put(DataElement::new(
        tags::PIXEL_SPACING,
        VR::DS,
        ds_multi(&[g.spacing[1], g.spacing[0]]),
    ));
    put_str(&mut obj, tags::SLICE_THICKNESS, VR::DS, &ds(g.spacing[2]));
    put_str(
        &mut obj,
        tags::SPACING_BETWEEN_SLICES,
        VR::DS,
        &ds(g.spacing[2]),
    );
    put_u16(&mut obj, tags::ROWS, ny as u16);
    put_u16(&mut obj, tags::COLUMNS, nx as u16);
    put_u16(&mut obj, tags::BITS_ALLOCATED, 16);
    put_u16(&mut obj, tags::BITS_STORED, 16);
    put_u16(&mut obj, tags::HIGH_BIT, 15);
    put_u16(&mut obj, tags::PIXEL_REPRESENTATION, 0);
    put_str(&mut obj, tags::RESCALE_INTERCEPT, VR::DS, "0");
    put_str(&mut obj, tags::RESCALE_SLOPE, VR::DS, "1");
    put_str(&mut obj, tags::UNITS, VR::CS, "CNTS");
    let counts: Vec<u16> = spect
        .data
        .iter()
        .map(|&c| c.round().clamp(0.0, 65535.0) as u16)
        .collect();
    obj.put(DataElement::new(
        tags::PIXEL_DATA,
        VR::OW,
        PrimitiveValue::U16(counts.into()),
    ));
    write_file(obj, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decimal_strings_fit_sixteen_characters() {
        for v in [
            0.0,
            -0.0,
            1.0,
            -123.456789012345,
            1e-9,
            98765.4321987,
            -0.3999999999,
        ] {
            let s = ds(v);
            assert!(s.len() <= 16, "{s}");
            let back: f64 = s.parse().unwrap();
            assert!((back - v).abs() <= 1e-6 * v.abs().max(1.0), "{v} -> {s}");
        }
    }

    #[test]
    fn uids_are_deterministic_distinct_and_valid() {
        let a = phantom_uid(5, "study");
        assert_eq!(a, phantom_uid(5, "study"));
        assert_ne!(a, phantom_uid(6, "study"));
        assert_ne!(a, phantom_uid(5, "series"));
        assert!(a.len() <= 64 && a.starts_with("2.25."));
        assert!(a[5..].chars().all(|c| c.is_ascii_digit()));
    }
}
