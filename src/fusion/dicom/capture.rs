//! RGB Secondary Capture images of the job's rendered PNGs.

use super::encode::{put, put_strs, put_us};
use super::{to_part10, DicomError, ResultStudy, SeriesInfo};
use dicom_core::value::PrimitiveValue;
use dicom_core::{DataElement, VR};
use dicom_dictionary_std::{tags, uids};

/// 8-bit RGB pixels of a PNG (grey expanded, alpha dropped: the pictures
/// are opaque).
fn rgb_pixels(png_bytes: &[u8]) -> Result<(usize, usize, Vec<u8>), DicomError> {
    let bad = |e: png::DecodingError| DicomError::Input(format!("PNG: {e}"));
    let mut decoder = png::Decoder::new(std::io::Cursor::new(png_bytes));
    decoder.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = decoder.read_info().map_err(bad)?;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| DicomError::Input("PNG too large".into()))?;
    let mut buf = vec![0u8; size];
    let info = reader.next_frame(&mut buf).map_err(bad)?;
    let (w, h) = (info.width as usize, info.height as usize);
    let channels = info.color_type.samples();
    let mut rgb = Vec::with_capacity(w * h * 3);
    for px in buf[..info.buffer_size()].chunks_exact(channels) {
        match channels {
            1 | 2 => rgb.extend([px[0]; 3]),
            _ => rgb.extend(&px[..3]),
        }
    }
    Ok((w, h, rgb))
}

/// One Secondary Capture (RGB) image of `png_bytes`, a new series numbered
/// `series_number` in the results' study; references both source series.
///
/// # Errors
/// [`DicomError::Input`] when the PNG does not decode, [`DicomError::TooLarge`]
/// over 65535 pixels a side, [`DicomError::Encode`].
pub fn secondary_capture(
    study: &ResultStudy,
    png_bytes: &[u8],
    series_number: u32,
    description: &str,
) -> Result<Vec<u8>, DicomError> {
    let (w, h, rgb) = rgb_pixels(png_bytes)?;
    if w > 65535 || h > 65535 {
        return Err(DicomError::TooLarge { dims: [w, h, 1] });
    }
    let mut o = study.header(
        uids::SECONDARY_CAPTURE_IMAGE_STORAGE,
        &SeriesInfo {
            modality: "OT",
            number: series_number,
            description,
        },
        None,
    );
    // SC Equipment: a workstation rendering
    put(&mut o, tags::CONVERSION_TYPE, VR::CS, "WSD");
    // General Image
    put_strs(&mut o, tags::IMAGE_TYPE, VR::CS, &["DERIVED", "SECONDARY"]);
    put(&mut o, tags::PATIENT_ORIENTATION, VR::CS, "");
    put(&mut o, tags::CONTENT_DATE, VR::DA, &study.date);
    put(&mut o, tags::CONTENT_TIME, VR::TM, &study.time);
    put(
        &mut o,
        tags::DERIVATION_DESCRIPTION,
        VR::ST,
        "rendered by cardiofuse from the CTA and the registered SPECT",
    );
    put(&mut o, tags::BURNED_IN_ANNOTATION, VR::CS, "NO");
    put(&mut o, tags::LOSSY_IMAGE_COMPRESSION, VR::CS, "00");
    study.source_images(&mut o, &[study.cta(), study.spect()]);
    // SC Image
    put(&mut o, tags::DATE_OF_SECONDARY_CAPTURE, VR::DA, &study.date);
    put(&mut o, tags::TIME_OF_SECONDARY_CAPTURE, VR::TM, &study.time);
    // Image Pixel
    put_us(&mut o, tags::SAMPLES_PER_PIXEL, 3);
    put(&mut o, tags::PHOTOMETRIC_INTERPRETATION, VR::CS, "RGB");
    put_us(&mut o, tags::PLANAR_CONFIGURATION, 0);
    put_us(&mut o, tags::ROWS, h as u16);
    put_us(&mut o, tags::COLUMNS, w as u16);
    put_us(&mut o, tags::BITS_ALLOCATED, 8);
    put_us(&mut o, tags::BITS_STORED, 8);
    put_us(&mut o, tags::HIGH_BIT, 7);
    put_us(&mut o, tags::PIXEL_REPRESENTATION, 0);
    o.put(DataElement::new(
        tags::PIXEL_DATA,
        VR::OB,
        PrimitiveValue::U8(rgb.into()),
    ));
    to_part10(o)
}

#[cfg(test)]
mod tests {
    use super::super::test_support::{read, text};
    use super::*;

    fn png(color: png::ColorType, w: u32, h: u32, data: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        let mut encoder = png::Encoder::new(&mut out, w, h);
        encoder.set_color(color);
        encoder.set_depth(png::BitDepth::Eight);
        encoder
            .write_header()
            .unwrap()
            .write_image_data(data)
            .unwrap();
        out
    }

    #[test]
    fn secondary_capture_holds_the_png_pixels_as_rgb() {
        let study = ResultStudy::new(None, None, "t", "0", time::OffsetDateTime::UNIX_EPOCH);
        let (w, h) = (5u32, 3u32);
        let rgb: Vec<u8> = (0..w * h * 3).map(|n| (n * 17 % 256) as u8).collect();
        let grey: Vec<u8> = (0..w * h).map(|n| (n * 29 % 256) as u8).collect();
        for (color, data, expected) in [
            (png::ColorType::Rgb, rgb.clone(), rgb.clone()),
            (
                png::ColorType::Grayscale,
                grey.clone(),
                grey.iter().flat_map(|&g| [g; 3]).collect(),
            ),
        ] {
            let bytes = secondary_capture(&study, &png(color, w, h, &data), 9004, "x").unwrap();
            let o = read(&bytes);
            assert_eq!(
                text(&o, tags::SOP_CLASS_UID),
                uids::SECONDARY_CAPTURE_IMAGE_STORAGE
            );
            assert_eq!(text(&o, tags::PHOTOMETRIC_INTERPRETATION), "RGB");
            assert_eq!(text(&o, tags::ROWS), h.to_string());
            assert_eq!(text(&o, tags::COLUMNS), w.to_string());
            let pixels = o.element(tags::PIXEL_DATA).unwrap().to_bytes().unwrap();
            assert_eq!(&pixels[..expected.len()], &expected[..]);
            // even length: at most one padding byte
            assert!(pixels.len() - expected.len() <= 1);
        }
        assert!(matches!(
            secondary_capture(&study, b"not a png", 1, "x"),
            Err(DicomError::Input(_))
        ));
    }
}
