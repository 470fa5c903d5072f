//! Volumes, their geometry in LPS millimetres, file I/O and resampling.
//!
//! Uploads enter through [`load_study`], which detects the format from content
//! and applies the limits in [`LoadOptions`]; every failure is an
//! [`ImagingError`] whose [`ImagingError::status_class`] tells the caller how
//! to report it.

mod archive;
mod budget;
pub mod dicom;
pub mod error;
pub mod geometry;
pub mod nifti;
pub mod options;
pub mod resample;
pub mod study;

pub use dicom::{
    decode_dicom_frames, identify_dicom, load_dicom_bytes, load_dicom_zip_bytes, DicomFrames,
    DicomIdentity, DicomSource, SourceInstance, DICOM_SOURCE_FILE,
};
pub use error::{ErrorClass, ImagingError, SeriesSummary};
pub use geometry::{Geometry, GeometryError, Volume};
pub use nifti::{read_nifti, read_nifti_bytes, write_nifti_gz, write_nifti_labels_gz};
pub use options::LoadOptions;
pub use resample::{resample, Interpolation};
pub use study::{load_study, LoadedStudy, StudyFormat, StudyMetadata};
