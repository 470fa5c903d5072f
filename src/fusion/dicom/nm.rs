//! SPECT resampled on the CTA grid as one NM Image multi-frame object.
//!
//! NM (RECON TOMO) rather than per-slice CT-like objects: the modality stays
//! what the data is (viewers apply their NM colour maps and hanging
//! protocols, a PACS query by modality finds it), Rescale Slope/Intercept
//! keep the counts quantitative, one object holds the volume, and it is the
//! form cardiofuse's own ingest, GDCM (3D Slicer) and cornerstone (OHIF)
//! place in space from the Detector Information Sequence. The frames are
//! the CTA's k slices, in the CTA's frame of reference.

use super::encode::{ds, put, put_ds, put_seq, put_strs, put_us};
use super::{to_part10, DicomError, ResultStudy, SeriesInfo};
use crate::imaging::Volume;
use dicom_core::value::PrimitiveValue;
use dicom_core::{DataElement, VR};
use dicom_dictionary_std::{tags, uids};
use dicom_object::InMemDicomObject;
use nalgebra::{Point3, Vector3};

/// Largest stored value (16-bit unsigned, as NM requires).
pub const NM_MAX_STORED: f64 = 65535.0;

/// Series number of the resampled SPECT.
pub(super) const NM_SERIES: u32 = 9003;

/// `(slope, intercept)` so that every value is `stored · slope + intercept`
/// within `slope / 2`, stored in `0..=65535`; both as a reader parses their
/// Decimal String text.
fn rescale(values: &[f32]) -> (f64, f64) {
    let (lo, hi) = values
        .iter()
        .filter(|v| v.is_finite())
        .fold((0.0f64, f64::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v as f64), hi.max(v as f64))
        });
    let parse = |v: f64| ds(v).parse::<f64>().unwrap_or(v);
    let intercept = parse(lo);
    if hi <= intercept {
        return (1.0, intercept);
    }
    // the DS text may round the slope down: widen it until the top fits
    let mut slope = parse((hi - intercept) / NM_MAX_STORED);
    while ((hi - intercept) / slope).round() > NM_MAX_STORED {
        slope = parse(slope * (1.0 + 1e-9));
    }
    (slope, intercept)
}

/// The NM object of `spect_on_cta` (SPECT values on the CTA grid), in the
/// CTA frame. A left-handed CTA grid (slice axis against row × column) is
/// written with its frames in reverse order, so that the frame positions
/// follow the NM slice normal.
///
/// # Errors
/// [`DicomError::TooLarge`] over 65535 rows, columns or frames;
/// [`DicomError::Encode`].
pub fn resampled_spect(
    study: &ResultStudy,
    spect_on_cta: &Volume<f32>,
) -> Result<Vec<u8>, DicomError> {
    let g = &spect_on_cta.geometry;
    let [nx, ny, nz] = g.dims;
    if g.dims.iter().any(|&d| d > 65535) {
        return Err(DicomError::TooLarge { dims: g.dims });
    }
    let row = Vector3::from(g.direction[0]);
    let col = Vector3::from(g.direction[1]);
    let reversed = row.cross(&col).dot(&Vector3::from(g.direction[2])) < 0.0;
    let frame_k = |f: usize| if reversed { nz - 1 - f } else { f };
    let first = g.index_to_point(&Point3::new(0.0, 0.0, frame_k(0) as f64));

    let mut o = study.header(
        uids::NUCLEAR_MEDICINE_IMAGE_STORAGE,
        &SeriesInfo {
            modality: "NM",
            number: NM_SERIES,
            description: "SPECT on the CTA grid",
        },
        Some(&study.cta_frame_of_reference_uid),
    );
    put_strs(
        &mut o,
        tags::IMAGE_TYPE,
        VR::CS,
        &["DERIVED", "PRIMARY", "RECON TOMO", "EMISSION"],
    );
    put(
        &mut o,
        tags::DERIVATION_DESCRIPTION,
        VR::ST,
        "SPECT resampled onto the CTA grid through the registration",
    );
    study.source_images(&mut o, &[study.spect(), study.cta()]);
    put(&mut o, tags::CONTENT_DATE, VR::DA, &study.date);
    put(&mut o, tags::CONTENT_TIME, VR::TM, &study.time);
    put(&mut o, tags::LOSSY_IMAGE_COMPRESSION, VR::CS, "00");
    // NM Image: a resampling accumulated no counts of its own, type 2
    put(&mut o, tags::COUNTS_ACCUMULATED, VR::IS, "");
    // NM/PET Patient Orientation: unknown, type 2
    put_seq(&mut o, tags::PATIENT_ORIENTATION_CODE_SEQUENCE, Vec::new());
    put_seq(
        &mut o,
        tags::PATIENT_GANTRY_RELATIONSHIP_CODE_SEQUENCE,
        Vec::new(),
    );
    // NM Isotope and TOMO Acquisition: not known here, type 2
    put_seq(&mut o, tags::ENERGY_WINDOW_INFORMATION_SEQUENCE, Vec::new());
    put_seq(
        &mut o,
        tags::RADIOPHARMACEUTICAL_INFORMATION_SEQUENCE,
        Vec::new(),
    );
    put_seq(&mut o, tags::ROTATION_INFORMATION_SEQUENCE, Vec::new());

    // NM Multi-frame: one frame per slice
    put(&mut o, tags::NUMBER_OF_FRAMES, VR::IS, &nz.to_string());
    // RECON TOMO: the frames step through the slices only (C.8.4.8.1.1)
    o.put(DataElement::new(
        tags::FRAME_INCREMENT_POINTER,
        VR::AT,
        PrimitiveValue::Tags([tags::SLICE_VECTOR].into_iter().collect()),
    ));
    for count in [
        tags::NUMBER_OF_ENERGY_WINDOWS,
        tags::NUMBER_OF_DETECTORS,
        tags::NUMBER_OF_ROTATIONS,
    ] {
        put_us(&mut o, count, 1);
    }
    let slices: Vec<u16> = (1..=nz as u16).collect();
    o.put(DataElement::new(
        tags::SLICE_VECTOR,
        VR::US,
        PrimitiveValue::U16(slices.into()),
    ));
    put_us(&mut o, tags::NUMBER_OF_SLICES, nz as u16);

    // NM Detector: the plane geometry of a reconstruction
    let iop = [row.x, row.y, row.z, col.x, col.y, col.z];
    let mut detector = InMemDicomObject::new_empty();
    put_ds(
        &mut detector,
        tags::IMAGE_POSITION_PATIENT,
        &[first.x, first.y, first.z],
    );
    put_ds(&mut detector, tags::IMAGE_ORIENTATION_PATIENT, &iop);
    put(&mut detector, tags::COLLIMATOR_TYPE, VR::CS, "");
    put_seq(&mut o, tags::DETECTOR_INFORMATION_SEQUENCE, vec![detector]);
    // PixelSpacing is (between rows, between columns) = (j spacing, i spacing)
    put_ds(&mut o, tags::PIXEL_SPACING, &[g.spacing[1], g.spacing[0]]);
    // NM Reconstruction
    put_ds(&mut o, tags::SLICE_THICKNESS, &[g.spacing[2]]);
    put_ds(&mut o, tags::SPACING_BETWEEN_SLICES, &[g.spacing[2]]);

    // NM Image Pixel
    let (slope, intercept) = rescale(&spect_on_cta.data);
    put_us(&mut o, tags::SAMPLES_PER_PIXEL, 1);
    put(
        &mut o,
        tags::PHOTOMETRIC_INTERPRETATION,
        VR::CS,
        "MONOCHROME2",
    );
    put_us(&mut o, tags::ROWS, ny as u16);
    put_us(&mut o, tags::COLUMNS, nx as u16);
    put_us(&mut o, tags::BITS_ALLOCATED, 16);
    put_us(&mut o, tags::BITS_STORED, 16);
    put_us(&mut o, tags::HIGH_BIT, 15);
    put_us(&mut o, tags::PIXEL_REPRESENTATION, 0);
    put_ds(&mut o, tags::RESCALE_INTERCEPT, &[intercept]);
    put_ds(&mut o, tags::RESCALE_SLOPE, &[slope]);
    let units = study.spect().units.clone().unwrap_or_else(|| "CNTS".into());
    put(&mut o, tags::UNITS, VR::CS, &units);
    let mut stored = Vec::with_capacity(spect_on_cta.data.len());
    for f in 0..nz {
        let k = frame_k(f);
        stored.extend(
            spect_on_cta.data[k * nx * ny..(k + 1) * nx * ny]
                .iter()
                .map(|&v| {
                    if v.is_finite() {
                        ((v as f64 - intercept) / slope)
                            .round()
                            .clamp(0.0, NM_MAX_STORED) as u16
                    } else {
                        0
                    }
                }),
        );
    }
    o.put(DataElement::new(
        tags::PIXEL_DATA,
        VR::OW,
        PrimitiveValue::U16(stored.into()),
    ));
    to_part10(o)
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{read, text};
    use super::*;
    use crate::imaging::{load_dicom_bytes, Geometry, LoadOptions};
    use nalgebra::{Matrix3, Rotation3};

    fn study() -> ResultStudy {
        ResultStudy::new(
            None,
            None,
            "test",
            "0.0.0",
            time::OffsetDateTime::UNIX_EPOCH,
        )
    }

    #[test]
    fn rescale_keeps_every_value_within_half_a_step() {
        let values: Vec<f32> = (0..5000)
            .map(|n| ((n * 7919) % 10007) as f32 * 0.37 - 55.5)
            .collect();
        let (slope, intercept) = rescale(&values);
        for &v in &values {
            let stored = ((v as f64 - intercept) / slope).round();
            assert!((0.0..=NM_MAX_STORED).contains(&stored), "{stored}");
            assert!((stored * slope + intercept - v as f64).abs() <= slope / 2.0 + 1e-9);
        }
        // a volume of one value at or below zero is stored as zeros over it
        assert_eq!(rescale(&[0.0, 0.0]), (1.0, 0.0));
        assert_eq!(rescale(&[-2.0, -2.0]), (1.0, -2.0));
    }

    /// The NM object read back by cardiofuse's own NM reader is the volume,
    /// voxel for voxel at the same LPS points, for a left-handed grid (frames
    /// reversed) and an oblique one.
    #[test]
    fn resampled_spect_reloads_at_the_same_points() {
        let left = Geometry::new(
            [7, 6, 5],
            [2.0, 2.5, 3.0],
            [10.0, -20.0, 30.0],
            Matrix3::from_diagonal(&nalgebra::Vector3::new(1.0, 1.0, -1.0)),
        )
        .unwrap();
        let oblique = Geometry::new(
            [6, 5, 4],
            [1.5, 1.5, 2.0],
            [-3.0, 4.0, -50.0],
            *Rotation3::from_euler_angles(0.3, -0.2, 0.5).matrix(),
        )
        .unwrap();
        for g in [left, oblique] {
            let data: Vec<f32> = (0..g.voxel_count())
                .map(|n| (n as f32 * 13.7) % 400.0 - 20.0)
                .collect();
            let v = Volume::new(g, data).unwrap();
            let bytes = resampled_spect(&study(), &v).unwrap();
            let obj = read(&bytes);
            assert_eq!(text(&obj, tags::MODALITY), "NM");
            let slope: f64 = text(&obj, tags::RESCALE_SLOPE).parse().unwrap();
            let back = load_dicom_bytes(&[&bytes], &LoadOptions::default())
                .unwrap()
                .volume;
            let to_v = v.geometry.world_to_index() * back.geometry.index_to_world();
            let [nx, ny, nz] = back.geometry.dims;
            for k in 0..nz {
                for j in 0..ny {
                    for i in 0..nx {
                        let q = to_v.transform_point(&Point3::new(i as f64, j as f64, k as f64));
                        let r = q.map(|c| c.round());
                        assert!((q - r).norm() < 1e-3, "{q}");
                        let a = *back.at(i, j, k) as f64;
                        let b = *v.at(r.x as usize, r.y as usize, r.z as usize) as f64;
                        assert!((a - b).abs() <= slope / 2.0 + 1e-4, "{a} vs {b}");
                    }
                }
            }
        }
    }
}
