//! Loading an uploaded study: format detection from content, then the reader.

use std::fs::File;
use std::io::Read;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use super::budget::ByteBudget;
use super::dicom::{load_files, load_zip};
use super::error::ImagingError;
use super::geometry::Volume;
use super::nifti::{looks_like_nifti, read_nifti, GZIP_MAGIC};
use super::options::LoadOptions;

/// What kind of upload a study was decoded from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StudyFormat {
    /// A NIfTI-1 file, plain or gzip-compressed.
    Nifti,
    /// A DICOM series of single-frame images (CT), as files or one zip.
    DicomSeries,
    /// One multi-frame DICOM object (NM tomographic reconstruction).
    DicomMultiFrame,
}

/// Identifying metadata kept with a study. Patient fields are filled only when
/// [`LoadOptions::keep_patient_identity`] is set; they must never be logged.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct StudyMetadata {
    /// Modality (0008,0060), e.g. `CT`, `NM`.
    pub modality: Option<String>,
    /// StudyInstanceUID (0020,000D).
    pub study_instance_uid: Option<String>,
    /// SeriesInstanceUID (0020,000E).
    pub series_instance_uid: Option<String>,
    /// FrameOfReferenceUID (0020,0052): studies sharing it share patient space.
    pub frame_of_reference_uid: Option<String>,
    /// Manufacturer (0008,0070).
    pub manufacturer: Option<String>,
    /// PatientName (0010,0010), only when identity is kept.
    pub patient_name: Option<String>,
    /// PatientID (0010,0020), only when identity is kept.
    pub patient_id: Option<String>,
}

/// A decoded study: the volume the pipeline uses, where it came from, and its
/// identifying metadata.
#[derive(Debug, Clone)]
pub struct LoadedStudy {
    /// Voxel values (HU for CT, counts or real-world values for NM) on an LPS grid.
    pub volume: Volume<f32>,
    /// The upload's format.
    pub format: StudyFormat,
    /// Identifying metadata (empty for NIfTI).
    pub metadata: StudyMetadata,
    /// The source's patient, study and series attributes (`None` for NIfTI),
    /// for writing results back as DICOM; never logged.
    pub dicom_source: Option<super::dicom::DicomSource>,
}

/// The format of one input, from its first bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Sniffed {
    /// gzip stream (NIfTI inside is the only gzip payload accepted).
    Gzip,
    /// Uncompressed NIfTI.
    Nifti,
    /// DICOM Part 10 file (128-byte preamble then "DICM").
    Dicom,
    /// zip archive.
    Zip,
}

/// Bytes needed to tell every accepted format apart.
pub(crate) const SNIFF_BYTES: usize = 348;

/// Identifies a format from the first [`SNIFF_BYTES`] bytes of an input.
pub(crate) fn sniff(head: &[u8]) -> Option<Sniffed> {
    if head.starts_with(&GZIP_MAGIC) {
        Some(Sniffed::Gzip)
    } else if head.len() >= 132 && &head[128..132] == b"DICM" {
        Some(Sniffed::Dicom)
    } else if head.starts_with(b"PK\x03\x04") || head.starts_with(b"PK\x05\x06") {
        Some(Sniffed::Zip)
    } else if looks_like_nifti(head) {
        Some(Sniffed::Nifti)
    } else {
        None
    }
}

fn sniff_file(path: &PathBuf, input: usize) -> Result<Sniffed, ImagingError> {
    let mut head = Vec::with_capacity(SNIFF_BYTES);
    File::open(path)?
        .take(SNIFF_BYTES as u64)
        .read_to_end(&mut head)?;
    sniff(&head).ok_or(ImagingError::UnrecognisedFormat { input })
}

/// Loads one study from uploaded files, detecting the format from content
/// (never from file names).
///
/// Accepted: one NIfTI-1 file (`.nii` / `.nii.gz`); one or more DICOM files of
/// a series; one zip of DICOM files; one multi-frame NM DICOM object.
///
/// # Errors
/// [`ImagingError`]; see [`ImagingError::status_class`] for how to report it.
pub fn load_study(inputs: &[PathBuf], options: &LoadOptions) -> Result<LoadedStudy, ImagingError> {
    if inputs.is_empty() {
        return Err(ImagingError::NoInput);
    }
    let kinds = inputs
        .iter()
        .enumerate()
        .map(|(i, p)| sniff_file(p, i))
        .collect::<Result<Vec<_>, _>>()?;
    let single = |what: &str| {
        if inputs.len() > 1 {
            Err(ImagingError::invalid(format!(
                "a {what} must be uploaded alone, but {} files were given",
                inputs.len()
            )))
        } else {
            Ok(())
        }
    };
    match kinds[0] {
        Sniffed::Gzip | Sniffed::Nifti => {
            single("NIfTI image")?;
            Ok(LoadedStudy {
                volume: read_nifti(&inputs[0], options)?,
                format: StudyFormat::Nifti,
                metadata: StudyMetadata::default(),
                dicom_source: None,
            })
        }
        Sniffed::Zip => {
            single("zip archive")?;
            let mut budget = ByteBudget::new(options.max_decompressed_bytes);
            load_zip(File::open(&inputs[0])?, options, &mut budget)
        }
        Sniffed::Dicom => {
            if let Some(other) = kinds.iter().position(|k| *k != Sniffed::Dicom) {
                return Err(ImagingError::invalid(format!(
                    "input #{other} is not DICOM but input #0 is: a DICOM upload holds only DICOM files"
                )));
            }
            let mut budget = ByteBudget::new(options.max_decompressed_bytes);
            let files = inputs
                .iter()
                .enumerate()
                .map(|(i, p)| {
                    let file = File::open(p)?;
                    let hint = file.metadata()?.len();
                    Ok((
                        i,
                        budget.read_all(file, &format!("DICOM input #{i}"), hint, false)?,
                    ))
                })
                .collect::<Result<Vec<_>, ImagingError>>()?;
            load_files(files, options, &mut budget)
        }
    }
}

/// The message of a caught panic payload.
pub(crate) fn panic_text(payload: &Box<dyn std::any::Any + Send>) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        (*s).to_owned()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "panic without a message".to_owned()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::imaging::{write_nifti_gz, ErrorClass, Geometry};

    #[test]
    fn formats_are_told_apart_by_content() {
        let mut dicom = vec![0u8; 132];
        dicom[128..132].copy_from_slice(b"DICM");
        assert_eq!(sniff(&dicom), Some(Sniffed::Dicom));
        assert_eq!(sniff(b"PK\x03\x04rest"), Some(Sniffed::Zip));
        assert_eq!(sniff(&[0x1f, 0x8b, 8, 0]), Some(Sniffed::Gzip));
        let mut nii = vec![0u8; 348];
        nii[344..348].copy_from_slice(b"n+1\0");
        assert_eq!(sniff(&nii), Some(Sniffed::Nifti));
        assert_eq!(sniff(b"hello"), None);
        assert_eq!(sniff(&[]), None);
    }

    #[test]
    fn nifti_study_loads_whatever_its_file_name() {
        let g = Geometry::axis_aligned([2, 3, 4], [1.0, 1.5, 2.0], [5.0, 6.0, 7.0]).unwrap();
        let v = Volume::new(g, (0..24).map(|x| x as f32).collect()).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("upload.bin");
        write_nifti_gz(&path, &v).unwrap();
        let study = load_study(&[path], &LoadOptions::default()).unwrap();
        assert_eq!(study.format, StudyFormat::Nifti);
        assert_eq!(study.volume.data, v.data);
        assert_eq!(study.metadata, StudyMetadata::default());
    }

    #[test]
    fn unknown_bytes_and_empty_uploads_are_rejected() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x");
        std::fs::write(&path, b"just some text").unwrap();
        let err = load_study(&[path], &LoadOptions::default()).unwrap_err();
        assert!(matches!(err, ImagingError::UnrecognisedFormat { input: 0 }));
        assert_eq!(err.status_class(), ErrorClass::Unsupported);
        let none = load_study(&[], &LoadOptions::default()).unwrap_err();
        assert_eq!(none.status_class(), ErrorClass::Invalid);
    }

    #[test]
    fn nifti_with_other_files_is_rejected() {
        let g = Geometry::axis_aligned([1, 1, 1], [1.0; 3], [0.0; 3]).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.nii.gz");
        write_nifti_gz(&path, &Volume::new(g, vec![1.0]).unwrap()).unwrap();
        let err = load_study(&[path.clone(), path], &LoadOptions::default()).unwrap_err();
        assert!(err.to_string().contains("alone"), "{err}");
    }
}
