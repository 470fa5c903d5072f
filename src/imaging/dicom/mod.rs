//! DICOM input: CT series of single-frame images and NM multi-frame volumes.
//!
//! Layers, each in its own file: [`scan`] checks a file's structure before
//! dicom-rs sees it; [`parse`] runs dicom-rs under `catch_unwind`;
//! [`pixels`] decodes pixel data (native, deflate, RLE, JPEG, JPEG 2000) into
//! stored values; [`series`] and [`multiframe`] place them in LPS space.

mod attributes;
mod multiframe;
mod parse;
mod pixels;
mod scan;
mod series;
mod source;

use std::collections::BTreeMap;

use dicom_dictionary_std::tags;
use dicom_object::DefaultDicomObject;

use super::archive::read_dicom_members;
use super::budget::ByteBudget;
use super::error::{ImagingError, SeriesSummary};
use super::options::LoadOptions;
use super::study::{LoadedStudy, StudyFormat, StudyMetadata};
use attributes::{float, text, uint};

pub use scan::MAX_SEQUENCE_DEPTH;
pub use source::{DicomSource, SourceInstance, DICOM_SOURCE_FILE};

/// One parsed DICOM file.
pub(crate) struct Instance {
    /// Zero-based position among the inputs (or zip entries), for messages.
    pub input: usize,
    /// The parsed object, pixel data included.
    pub object: DefaultDicomObject,
}

/// RescaleSlope / RescaleIntercept (identity when absent).
///
/// # Errors
/// When present but not finite numbers, or the slope is zero.
pub(crate) fn modality_rescale(
    obj: &attributes::DataSet,
    input: usize,
) -> Result<(f64, f64), ImagingError> {
    let slope = float(obj, tags::RESCALE_SLOPE, input)?.unwrap_or(1.0);
    let intercept = float(obj, tags::RESCALE_INTERCEPT, input)?.unwrap_or(0.0);
    if slope == 0.0 {
        return Err(ImagingError::invalid(format!(
            "RescaleSlope of DICOM input #{input} is 0"
        )));
    }
    Ok((slope, intercept))
}

fn metadata(obj: &DefaultDicomObject, keep_identity: bool) -> StudyMetadata {
    StudyMetadata {
        modality: text(obj, tags::MODALITY),
        study_instance_uid: text(obj, tags::STUDY_INSTANCE_UID),
        series_instance_uid: text(obj, tags::SERIES_INSTANCE_UID),
        frame_of_reference_uid: text(obj, tags::FRAME_OF_REFERENCE_UID),
        manufacturer: text(obj, tags::MANUFACTURER),
        patient_name: keep_identity
            .then(|| text(obj, tags::PATIENT_NAME))
            .flatten(),
        patient_id: keep_identity.then(|| text(obj, tags::PATIENT_ID)).flatten(),
    }
}

/// Parses every file, keeps the images, picks the series and builds its volume.
///
/// `budget` is the study's running byte budget (the files' own bytes are
/// already charged to it); a deflated data set's inflated bytes are charged
/// too, so many small deflated parts cannot each inflate to the whole limit.
pub(crate) fn load_files(
    files: Vec<(usize, Vec<u8>)>,
    options: &LoadOptions,
    budget: &mut ByteBudget,
) -> Result<LoadedStudy, ImagingError> {
    let mut images: BTreeMap<String, Vec<Instance>> = BTreeMap::new();
    let mut non_images = 0usize;
    for (input, bytes) in files {
        let object = parse::parse_file_within(&bytes, input, budget)?;
        drop(bytes);
        if object.get(tags::PIXEL_DATA).is_none() {
            // DICOMDIR, structured reports, presentation states …
            non_images += 1;
            continue;
        }
        let uid = text(&object, tags::SERIES_INSTANCE_UID)
            .ok_or_else(|| attributes::missing(tags::SERIES_INSTANCE_UID, input, ""))?;
        images
            .entry(uid)
            .or_default()
            .push(Instance { input, object });
    }
    if images.is_empty() {
        return Err(ImagingError::invalid(format!(
            "none of the DICOM inputs holds an image ({non_images} without PixelData)"
        )));
    }
    let summaries: Vec<SeriesSummary> = images
        .iter()
        .map(|(uid, inst)| SeriesSummary {
            series_instance_uid: uid.clone(),
            modality: text(&inst[0].object, tags::MODALITY),
            instances: inst.len(),
        })
        .collect();
    let instances = match &options.series_uid {
        Some(wanted) => images
            .remove(wanted)
            .ok_or_else(|| ImagingError::SeriesNotFound {
                requested: wanted.clone(),
                available: summaries.clone(),
            })?,
        None if images.len() == 1 => images.into_values().next().expect("one series"),
        None => return Err(ImagingError::MultipleSeries { series: summaries }),
    };

    let multi_frame = instances
        .iter()
        .map(|i| uint(&i.object, tags::NUMBER_OF_FRAMES, i.input).map(|f| f.unwrap_or(1) > 1))
        .collect::<Result<Vec<bool>, _>>()?;
    let (volume, format) = if multi_frame.iter().any(|&m| m) {
        if instances.len() > 1 {
            return Err(ImagingError::unsupported(format!(
                "the series holds {} objects, some multi-frame; upload one multi-frame object or single-frame images",
                instances.len()
            )));
        }
        (
            multiframe::assemble(&instances[0], options.max_voxels)?,
            StudyFormat::DicomMultiFrame,
        )
    } else {
        (
            series::assemble(&instances, options.max_voxels)?,
            StudyFormat::DicomSeries,
        )
    };
    Ok(LoadedStudy {
        volume,
        format,
        metadata: metadata(&instances[0].object, options.keep_patient_identity),
        dicom_source: Some(DicomSource::capture(&instances)),
    })
}

/// The identifying attributes of one DICOM object: what a STOW-RS response
/// references and QIDO-RS lists.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DicomIdentity {
    /// SOPClassUID (0008,0016).
    pub sop_class_uid: String,
    /// SOPInstanceUID (0008,0018).
    pub sop_instance_uid: String,
    /// StudyInstanceUID (0020,000D).
    pub study_instance_uid: String,
    /// SeriesInstanceUID (0020,000E).
    pub series_instance_uid: String,
    /// Modality (0008,0060), when present.
    pub modality: Option<String>,
    /// InstanceNumber (0020,0013), when present and numeric.
    pub instance_number: Option<i64>,
    /// NumberOfFrames (1 when absent).
    pub number_of_frames: u32,
    /// Whether the object holds PixelData.
    pub has_pixels: bool,
}

/// Reads the identifying attributes of one DICOM Part 10 file held in
/// memory, with the same structural checks as the ingest (hostile files fail
/// here with [`ImagingError::Invalid`] or [`ImagingError::ParserPanic`], never
/// a panic). The SOP class and instance UIDs are taken from the data set,
/// falling back to the file meta group.
///
/// # Errors
/// As [`crate::imaging::load_study`] for one file; a missing study, series or
/// SOP instance UID is [`ImagingError::Invalid`].
pub fn identify_dicom(bytes: &[u8], max_inflated: u64) -> Result<DicomIdentity, ImagingError> {
    let object = parse::parse_file(bytes, 0, max_inflated)?;
    let need = |tag: dicom_core::Tag, what: &str| {
        text(&object, tag).ok_or_else(|| attributes::missing(tag, 0, what))
    };
    let sop_instance_uid = match text(&object, tags::SOP_INSTANCE_UID) {
        Some(u) => u,
        None => non_empty(object.meta().media_storage_sop_instance_uid())
            .ok_or_else(|| attributes::missing(tags::SOP_INSTANCE_UID, 0, ""))?,
    };
    let sop_class_uid = match text(&object, tags::SOP_CLASS_UID) {
        Some(u) => u,
        None => non_empty(object.meta().media_storage_sop_class_uid())
            .ok_or_else(|| attributes::missing(tags::SOP_CLASS_UID, 0, ""))?,
    };
    Ok(DicomIdentity {
        sop_class_uid,
        sop_instance_uid,
        study_instance_uid: need(tags::STUDY_INSTANCE_UID, "")?,
        series_instance_uid: need(tags::SERIES_INSTANCE_UID, "")?,
        modality: text(&object, tags::MODALITY),
        instance_number: text(&object, tags::INSTANCE_NUMBER)
            .and_then(|t| t.trim().parse::<i64>().ok()),
        number_of_frames: uint(&object, tags::NUMBER_OF_FRAMES, 0)
            .ok()
            .flatten()
            .map_or(1, |f| f.max(1)),
        has_pixels: object.get(tags::PIXEL_DATA).is_some(),
    })
}

fn non_empty(uid: &str) -> Option<String> {
    let t = uid.trim_end_matches(['\0', ' ']).trim();
    (!t.is_empty()).then(|| t.to_owned())
}

/// The pixel values of one DICOM object, not placed in space.
#[derive(Debug, Clone, PartialEq)]
pub struct DicomFrames {
    /// Rows (0028,0010).
    pub rows: usize,
    /// Columns (0028,0011).
    pub cols: usize,
    /// Number of frames.
    pub frames: usize,
    /// Modality values (RescaleSlope/Intercept applied), frame after frame,
    /// each row-major.
    pub values: Vec<f32>,
}

/// Decodes the pixel data of one DICOM file held in memory, with the same
/// structural checks, limits and codecs as [`load_dicom_bytes`], but without
/// requiring the attributes that place it in space (secondary captures,
/// planar NM). For inspecting files and checking codecs.
///
/// # Errors
/// As [`crate::imaging::load_study`].
pub fn decode_dicom_frames(
    bytes: &[u8],
    options: &LoadOptions,
) -> Result<DicomFrames, ImagingError> {
    let object = parse::parse_file(bytes, 0, options.max_decompressed_bytes)?;
    let frames = pixels::decode_frames(&object, 0, options.max_voxels)?;
    let (slope, intercept) = modality_rescale(&object, 0)?;
    Ok(DicomFrames {
        rows: frames.rows,
        cols: frames.cols,
        frames: frames.count,
        values: frames
            .values
            .iter()
            .map(|&v| (v as f64 * slope + intercept) as f32)
            .collect(),
    })
}

/// Loads a study from DICOM files held in memory (one series, or one NM
/// multi-frame object) — the entry point `load_study` uses after reading the
/// files, exposed for fuzzing and for callers that already hold the bytes.
///
/// # Errors
/// As [`crate::imaging::load_study`].
pub fn load_dicom_bytes(
    files: &[&[u8]],
    options: &LoadOptions,
) -> Result<LoadedStudy, ImagingError> {
    if files.is_empty() {
        return Err(ImagingError::NoInput);
    }
    let mut budget = ByteBudget::new(options.max_decompressed_bytes);
    let owned = files
        .iter()
        .enumerate()
        .map(|(i, f)| {
            Ok((
                i,
                budget.read_all(*f, &format!("DICOM input #{i}"), f.len() as u64, false)?,
            ))
        })
        .collect::<Result<Vec<_>, ImagingError>>()?;
    load_files(owned, options, &mut budget)
}

/// Loads a study from a zip of DICOM files held in memory.
///
/// # Errors
/// As [`crate::imaging::load_study`].
pub fn load_dicom_zip_bytes(
    zip: &[u8],
    options: &LoadOptions,
) -> Result<LoadedStudy, ImagingError> {
    let mut budget = ByteBudget::new(options.max_decompressed_bytes);
    load_zip(std::io::Cursor::new(zip), options, &mut budget)
}

pub(crate) fn load_zip<R: std::io::Read + std::io::Seek>(
    reader: R,
    options: &LoadOptions,
    budget: &mut ByteBudget,
) -> Result<LoadedStudy, ImagingError> {
    let members = read_dicom_members(reader, options.max_zip_entries, budget)?;
    if members.is_empty() {
        return Err(ImagingError::invalid("the zip holds no DICOM files"));
    }
    load_files(
        members.into_iter().map(|m| (m.entry, m.bytes)).collect(),
        options,
        budget,
    )
}
