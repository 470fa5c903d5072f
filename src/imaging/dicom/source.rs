//! What a study's DICOM headers say about where it came from, kept beside the
//! study's volume (`dicom_source.json`) so that results can be written back
//! as DICOM into the same patient and study, referencing the source series.
//!
//! The patient attributes are kept here whatever
//! [`LoadOptions::keep_patient_identity`](crate::imaging::LoadOptions) says:
//! that option governs what the API returns; this file sits in the study's
//! directory next to the uploaded DICOM files, which hold the same
//! identifiers. It is never logged.

use std::path::{Path, PathBuf};

use dicom_dictionary_std::tags;
use serde::{Deserialize, Serialize};

use super::attributes::{text, DataSet};
use super::Instance;

/// File name of the sidecar, beside the study's volume.
pub const DICOM_SOURCE_FILE: &str = "dicom_source.json";

/// One source image instance.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SourceInstance {
    /// SOP Class UID (0008,0016).
    pub sop_class_uid: String,
    /// SOP Instance UID (0008,0018).
    pub sop_instance_uid: String,
}

/// The patient, study and series attributes of a DICOM study, as uploaded.
/// Every text field is `None` when the source left it absent or empty.
#[derive(Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct DicomSource {
    /// Patient's Name (0010,0010).
    pub patient_name: Option<String>,
    /// Patient ID (0010,0020).
    pub patient_id: Option<String>,
    /// Issuer of Patient ID (0010,0021).
    pub issuer_of_patient_id: Option<String>,
    /// Patient's Birth Date (0010,0030).
    pub patient_birth_date: Option<String>,
    /// Patient's Sex (0010,0040).
    pub patient_sex: Option<String>,
    /// Study Instance UID (0020,000D).
    pub study_instance_uid: Option<String>,
    /// Study Date (0008,0020).
    pub study_date: Option<String>,
    /// Study Time (0008,0030).
    pub study_time: Option<String>,
    /// Referring Physician's Name (0008,0090).
    pub referring_physician_name: Option<String>,
    /// Study ID (0020,0010).
    pub study_id: Option<String>,
    /// Accession Number (0008,0050).
    pub accession_number: Option<String>,
    /// Study Description (0008,1030).
    pub study_description: Option<String>,
    /// Series Instance UID (0020,000E).
    pub series_instance_uid: Option<String>,
    /// Series Number (0020,0011).
    pub series_number: Option<String>,
    /// Modality (0008,0060).
    pub modality: Option<String>,
    /// Frame of Reference UID (0020,0052).
    pub frame_of_reference_uid: Option<String>,
    /// Units (0054,1001) of NM/PET values, e.g. `CNTS`, `BQML`.
    pub units: Option<String>,
    /// The series' image instances, in upload order.
    pub instances: Vec<SourceInstance>,
}

/// Names no patient: `{:?}` of a study must be safe to log.
impl std::fmt::Debug for DicomSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DicomSource")
            .field("modality", &self.modality)
            .field("study_instance_uid", &self.study_instance_uid)
            .field("series_instance_uid", &self.series_instance_uid)
            .field("frame_of_reference_uid", &self.frame_of_reference_uid)
            .field("instances", &self.instances.len())
            .finish_non_exhaustive()
    }
}

impl DicomSource {
    /// The attributes of the first instance and the UIDs of every instance.
    pub(crate) fn capture(instances: &[Instance]) -> Self {
        let Some(first) = instances.first() else {
            return DicomSource::default();
        };
        let o: &DataSet = &first.object;
        DicomSource {
            patient_name: text(o, tags::PATIENT_NAME),
            patient_id: text(o, tags::PATIENT_ID),
            issuer_of_patient_id: text(o, tags::ISSUER_OF_PATIENT_ID),
            patient_birth_date: text(o, tags::PATIENT_BIRTH_DATE),
            patient_sex: text(o, tags::PATIENT_SEX),
            study_instance_uid: text(o, tags::STUDY_INSTANCE_UID),
            study_date: text(o, tags::STUDY_DATE),
            study_time: text(o, tags::STUDY_TIME),
            referring_physician_name: text(o, tags::REFERRING_PHYSICIAN_NAME),
            study_id: text(o, tags::STUDY_ID),
            accession_number: text(o, tags::ACCESSION_NUMBER),
            study_description: text(o, tags::STUDY_DESCRIPTION),
            series_instance_uid: text(o, tags::SERIES_INSTANCE_UID),
            series_number: text(o, tags::SERIES_NUMBER),
            modality: text(o, tags::MODALITY),
            frame_of_reference_uid: text(o, tags::FRAME_OF_REFERENCE_UID),
            units: text(o, tags::UNITS),
            instances: instances
                .iter()
                .filter_map(|i| {
                    Some(SourceInstance {
                        sop_class_uid: text(&i.object, tags::SOP_CLASS_UID)?,
                        sop_instance_uid: text(&i.object, tags::SOP_INSTANCE_UID)?,
                    })
                })
                .collect(),
        }
    }

    /// The sidecar path of the volume at `volume` (same directory).
    pub fn path_beside(volume: &Path) -> PathBuf {
        volume.with_file_name(DICOM_SOURCE_FILE)
    }

    /// Writes the sidecar into `dir`.
    ///
    /// # Errors
    /// When the file cannot be written (check the directory and free space).
    pub fn write_into(&self, dir: &Path) -> std::io::Result<()> {
        let text = serde_json::to_vec_pretty(self).map_err(std::io::Error::other)?;
        std::fs::write(dir.join(DICOM_SOURCE_FILE), text)
    }

    /// Reads the sidecar beside `volume`; `None` when the study did not come
    /// in as DICOM (no sidecar).
    ///
    /// # Errors
    /// When the sidecar exists but cannot be read or parsed (a damaged store).
    pub fn read_beside(volume: &Path) -> std::io::Result<Option<Self>> {
        match std::fs::read(Self::path_beside(volume)) {
            Ok(bytes) => serde_json::from_slice(&bytes)
                .map(Some)
                .map_err(std::io::Error::other),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(e),
        }
    }
}
