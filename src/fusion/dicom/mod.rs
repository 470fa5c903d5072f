//! The job's results as DICOM objects, in the CTA's study and frame of reference.
//!
//! Four kinds, each a new series of the CTA's study (see `docs/dicom-results.md`):
//! - [`spatial_registration`]: Spatial Registration (REG), the whole linear
//!   part SPECT → CTA;
//! - [`deformable_registration`]: Deformable Spatial Registration, the linear
//!   part as pre-deformation matrix and the residual displacement on an axial
//!   grid, together the same map as `displacement.nii.gz`;
//! - [`resampled_spect`]: SPECT on the CTA grid as one NM multi-frame
//!   (RECON TOMO) image in the CTA's frame of reference, counts kept through
//!   Rescale Slope/Intercept;
//! - [`secondary_capture`]: RGB Secondary Capture of a rendered PNG.
//!
//! Pure code: the caller gives the source headers ([`DicomSource`], kept at
//! ingest) and gets bytes back. UIDs are `2.25.<UUID as integer>`
//! (ISO/IEC 9834-8, PS3.5 B.2): no registered root is needed.

mod capture;
mod encode;
mod nm;
mod registration;

pub use capture::secondary_capture;
pub use nm::{resampled_spect, NM_MAX_STORED};
pub use registration::{
    axial_grid, deformable_registration, spatial_registration, AxialGrid, MatrixType,
    RegistrationMethod,
};

use crate::imaging::DicomSource;
use dicom_core::VR;
use dicom_dictionary_std::{tags, uids};
use dicom_object::InMemDicomObject;
use encode::{put, put_seq};

/// Why a DICOM result object could not be written. None is the caller's
/// input being unusable in a way it can fix, except [`DicomError::TooLarge`].
#[derive(Debug, thiserror::Error)]
pub enum DicomError {
    /// The grid has more rows, columns or frames than DICOM can number
    /// (65535); the result stays available as NIfTI.
    #[error("grid {dims:?} is too large for a DICOM image (at most 65535 per axis)")]
    TooLarge {
        /// The grid's dimensions.
        dims: [usize; 3],
    },
    /// The linear part cannot be inverted (a singular matrix); the job's
    /// registration is unusable and should have failed earlier.
    #[error("the SPECT->CTA linear part is singular")]
    Singular,
    /// The input is inconsistent (e.g. a field whose length does not match
    /// its grid, a PNG that does not decode): a bug in the caller.
    #[error("unusable input: {0}")]
    Input(String),
    /// dicom-rs could not encode the object (a bug: report it).
    #[error("cannot encode the DICOM object: {0}")]
    Encode(String),
}

/// Software Versions (0018,1020) and the equipment module's model name.
pub const MANUFACTURER: &str = "cardiofuse";

/// A fresh UID under the UUID-derived root `2.25` (at most 44 characters).
pub fn new_uid() -> String {
    format!("2.25.{}", uuid::Uuid::new_v4().as_u128())
}

/// Everything every result object of one job shares: patient, study, frames
/// of reference and the source series they reference.
#[derive(Debug, Clone)]
pub struct ResultStudy {
    cta: DicomSource,
    spect: DicomSource,
    /// Study Instance UID of every result: the CTA's, or a new one when the
    /// CTA did not come in as DICOM.
    pub study_instance_uid: String,
    /// The CTA's Frame of Reference UID (a new one for a NIfTI CTA): the
    /// registered space of the registrations, the space of the resampled series.
    pub cta_frame_of_reference_uid: String,
    /// The SPECT's Frame of Reference UID (a new one for a NIfTI SPECT): the
    /// source space of the registrations.
    pub spect_frame_of_reference_uid: String,
    /// Whether the CTA came in as DICOM (patient and study modules copied).
    pub cta_is_dicom: bool,
    software_version: String,
    description_suffix: String,
    date: String,
    time: String,
}

impl ResultStudy {
    /// The shared part of one job's results. `cta`/`spect` are the sources'
    /// sidecars (`None` for a NIfTI upload); `method` names what registered
    /// them (shown in series descriptions); `created` is the content date.
    pub fn new(
        cta: Option<&DicomSource>,
        spect: Option<&DicomSource>,
        method: &str,
        software_version: &str,
        created: time::OffsetDateTime,
    ) -> Self {
        let cta_is_dicom = cta.is_some();
        let cta = cta.cloned().unwrap_or_default();
        let spect = spect.cloned().unwrap_or_default();
        let or_new = |v: &Option<String>| v.clone().unwrap_or_else(new_uid);
        let study_instance_uid = or_new(&cta.study_instance_uid);
        let cta_frame_of_reference_uid = or_new(&cta.frame_of_reference_uid);
        let spect_frame_of_reference_uid = or_new(&spect.frame_of_reference_uid);
        let two = |n: u8| format!("{n:02}");
        ResultStudy {
            study_instance_uid,
            cta_frame_of_reference_uid,
            spect_frame_of_reference_uid,
            cta_is_dicom,
            software_version: software_version.into(),
            description_suffix: format!("(cardiofuse {method})"),
            date: format!(
                "{:04}{}{}",
                created.year(),
                two(created.month() as u8),
                two(created.day())
            ),
            time: format!(
                "{}{}{}",
                two(created.hour()),
                two(created.minute()),
                two(created.second())
            ),
            cta,
            spect,
        }
    }

    /// The CTA's source attributes (all empty for a NIfTI CTA).
    pub fn cta(&self) -> &DicomSource {
        &self.cta
    }

    /// The SPECT's source attributes (all empty for a NIfTI SPECT).
    pub fn spect(&self) -> &DicomSource {
        &self.spect
    }

    fn any_non_ascii(&self) -> bool {
        let c = &self.cta;
        [
            &c.patient_name,
            &c.patient_id,
            &c.issuer_of_patient_id,
            &c.referring_physician_name,
            &c.study_description,
            &c.study_id,
            &c.accession_number,
        ]
        .iter()
        .any(|v| v.as_deref().is_some_and(|s| !s.is_ascii()))
    }

    /// SOP Common, Patient, General Study, General Series (+ BodyPartExamined),
    /// General Equipment and, when `frame` is set, Frame of Reference.
    fn header(
        &self,
        sop_class: &str,
        series: &SeriesInfo<'_>,
        frame: Option<&str>,
    ) -> InMemDicomObject {
        let mut o = InMemDicomObject::new_empty();
        let sop_instance = new_uid();
        if self.any_non_ascii() {
            put(&mut o, tags::SPECIFIC_CHARACTER_SET, VR::CS, "ISO_IR 192");
        }
        put(&mut o, tags::SOP_CLASS_UID, VR::UI, sop_class);
        put(&mut o, tags::SOP_INSTANCE_UID, VR::UI, &sop_instance);
        put(&mut o, tags::INSTANCE_CREATION_DATE, VR::DA, &self.date);
        put(&mut o, tags::INSTANCE_CREATION_TIME, VR::TM, &self.time);
        // Patient (copied from the CTA; type 2 attributes empty without one)
        let c = &self.cta;
        let text = |v: &Option<String>| v.clone().unwrap_or_default();
        put(&mut o, tags::PATIENT_NAME, VR::PN, &text(&c.patient_name));
        put(&mut o, tags::PATIENT_ID, VR::LO, &text(&c.patient_id));
        if let Some(issuer) = &c.issuer_of_patient_id {
            put(&mut o, tags::ISSUER_OF_PATIENT_ID, VR::LO, issuer);
        }
        put(
            &mut o,
            tags::PATIENT_BIRTH_DATE,
            VR::DA,
            &text(&c.patient_birth_date),
        );
        put(&mut o, tags::PATIENT_SEX, VR::CS, &text(&c.patient_sex));
        // General Study
        put(
            &mut o,
            tags::STUDY_INSTANCE_UID,
            VR::UI,
            &self.study_instance_uid,
        );
        let (study_date, study_time) = if self.cta_is_dicom {
            (text(&c.study_date), text(&c.study_time))
        } else {
            (self.date.clone(), self.time.clone())
        };
        put(&mut o, tags::STUDY_DATE, VR::DA, &study_date);
        put(&mut o, tags::STUDY_TIME, VR::TM, &study_time);
        put(
            &mut o,
            tags::REFERRING_PHYSICIAN_NAME,
            VR::PN,
            &text(&c.referring_physician_name),
        );
        put(&mut o, tags::STUDY_ID, VR::SH, &text(&c.study_id));
        put(
            &mut o,
            tags::ACCESSION_NUMBER,
            VR::SH,
            &text(&c.accession_number),
        );
        match &c.study_description {
            Some(d) => put(&mut o, tags::STUDY_DESCRIPTION, VR::LO, d),
            None if !self.cta_is_dicom => put(
                &mut o,
                tags::STUDY_DESCRIPTION,
                VR::LO,
                "cardiofuse SPECT/CTA fusion",
            ),
            None => {}
        }
        // General Series
        let series_uid = new_uid();
        put(&mut o, tags::MODALITY, VR::CS, series.modality);
        put(&mut o, tags::SERIES_INSTANCE_UID, VR::UI, &series_uid);
        put(
            &mut o,
            tags::SERIES_NUMBER,
            VR::IS,
            &series.number.to_string(),
        );
        put(&mut o, tags::SERIES_DATE, VR::DA, &self.date);
        put(&mut o, tags::SERIES_TIME, VR::TM, &self.time);
        put(
            &mut o,
            tags::SERIES_DESCRIPTION,
            VR::LO,
            &format!("{} {}", series.description, self.description_suffix),
        );
        put(&mut o, tags::BODY_PART_EXAMINED, VR::CS, "HEART");
        put(&mut o, tags::INSTANCE_NUMBER, VR::IS, "1");
        // General Equipment
        put(&mut o, tags::MANUFACTURER, VR::LO, MANUFACTURER);
        put(&mut o, tags::MANUFACTURER_MODEL_NAME, VR::LO, MANUFACTURER);
        put(
            &mut o,
            tags::SOFTWARE_VERSIONS,
            VR::LO,
            &self.software_version,
        );
        if let Some(frame) = frame {
            put(&mut o, tags::FRAME_OF_REFERENCE_UID, VR::UI, frame);
            put(&mut o, tags::POSITION_REFERENCE_INDICATOR, VR::LO, "");
        }
        o
    }

    /// Enhanced General Equipment (registration IODs): device serial number
    /// and software version are type 1 there.
    fn enhanced_equipment(&self, o: &mut InMemDicomObject) {
        put(
            o,
            tags::DEVICE_SERIAL_NUMBER,
            VR::LO,
            &format!("{MANUFACTURER}-{}", self.software_version),
        );
    }

    /// Content Date/Time and the Content Identification Macro.
    fn content(&self, o: &mut InMemDicomObject, label: &str, description: &str) {
        put(o, tags::CONTENT_DATE, VR::DA, &self.date);
        put(o, tags::CONTENT_TIME, VR::TM, &self.time);
        put(o, tags::CONTENT_LABEL, VR::CS, label);
        put(o, tags::CONTENT_DESCRIPTION, VR::LO, description);
        put(o, tags::CONTENT_CREATOR_NAME, VR::PN, "");
    }

    /// One Referenced Series Sequence item per source series (with its
    /// instances), split by whether the series is in the results' study.
    fn referenced_series(&self) -> (Vec<InMemDicomObject>, Vec<InMemDicomObject>) {
        let mut same = Vec::new();
        let mut other: Vec<(String, Vec<InMemDicomObject>)> = Vec::new();
        for source in [&self.cta, &self.spect] {
            let Some(series_uid) = &source.series_instance_uid else {
                continue;
            };
            if source.instances.is_empty() {
                continue;
            }
            let mut item = InMemDicomObject::new_empty();
            put(&mut item, tags::SERIES_INSTANCE_UID, VR::UI, series_uid);
            put_seq(
                &mut item,
                tags::REFERENCED_INSTANCE_SEQUENCE,
                source
                    .instances
                    .iter()
                    .map(|i| sop_reference(&i.sop_class_uid, &i.sop_instance_uid))
                    .collect(),
            );
            match &source.study_instance_uid {
                Some(study) if *study != self.study_instance_uid => {
                    match other.iter_mut().find(|(s, _)| s == study) {
                        Some((_, items)) => items.push(item),
                        None => other.push((study.clone(), vec![item])),
                    }
                }
                _ => same.push(item),
            }
        }
        let other = other
            .into_iter()
            .map(|(study, series)| {
                let mut s = InMemDicomObject::new_empty();
                put(&mut s, tags::STUDY_INSTANCE_UID, VR::UI, &study);
                put_seq(&mut s, tags::REFERENCED_SERIES_SEQUENCE, series);
                s
            })
            .collect();
        (same, other)
    }

    /// Image SOP Instance Reference items of every instance of `source`.
    fn image_references(&self, source: &DicomSource) -> Vec<InMemDicomObject> {
        source
            .instances
            .iter()
            .map(|i| sop_reference(&i.sop_class_uid, &i.sop_instance_uid))
            .collect()
    }

    /// Common Instance Reference Module: both source series.
    fn common_instance_reference(&self, o: &mut InMemDicomObject) {
        let (same, other) = self.referenced_series();
        if !same.is_empty() {
            put_seq(o, tags::REFERENCED_SERIES_SEQUENCE, same);
        }
        if !other.is_empty() {
            put_seq(
                o,
                tags::STUDIES_CONTAINING_OTHER_REFERENCED_INSTANCES_SEQUENCE,
                other,
            );
        }
    }

    /// Source Image Sequence (General Image) of a derived image: every
    /// source instance of `sources`, with the purpose "source image for
    /// image processing operation" (DCM 121320).
    fn source_images(&self, o: &mut InMemDicomObject, sources: &[&DicomSource]) {
        let items: Vec<InMemDicomObject> = sources
            .iter()
            .flat_map(|s| s.instances.iter())
            .map(|i| {
                let mut item = sop_reference(&i.sop_class_uid, &i.sop_instance_uid);
                put_seq(
                    &mut item,
                    tags::PURPOSE_OF_REFERENCE_CODE_SEQUENCE,
                    vec![code(
                        "121322",
                        "DCM",
                        "Source image for image processing operation",
                    )],
                );
                item
            })
            .collect();
        if !items.is_empty() {
            put_seq(o, tags::SOURCE_IMAGE_SEQUENCE, items);
        }
    }
}

/// What distinguishes one result series.
struct SeriesInfo<'a> {
    modality: &'a str,
    number: u32,
    description: &'a str,
}

fn sop_reference(class: &str, instance: &str) -> InMemDicomObject {
    let mut item = InMemDicomObject::new_empty();
    put(&mut item, tags::REFERENCED_SOP_CLASS_UID, VR::UI, class);
    put(
        &mut item,
        tags::REFERENCED_SOP_INSTANCE_UID,
        VR::UI,
        instance,
    );
    item
}

/// A Code Sequence Macro item.
fn code(value: &str, scheme: &str, meaning: &str) -> InMemDicomObject {
    let mut item = InMemDicomObject::new_empty();
    put(&mut item, tags::CODE_VALUE, VR::SH, value);
    put(&mut item, tags::CODING_SCHEME_DESIGNATOR, VR::SH, scheme);
    put(&mut item, tags::CODE_MEANING, VR::LO, meaning);
    item
}

/// Encodes `o` as a Part 10 file (explicit VR little endian).
fn to_part10(o: InMemDicomObject) -> Result<Vec<u8>, DicomError> {
    let file = o
        .with_meta(
            dicom_object::FileMetaTableBuilder::new()
                .transfer_syntax(uids::EXPLICIT_VR_LITTLE_ENDIAN),
        )
        .map_err(|e| DicomError::Encode(e.to_string()))?;
    let mut bytes = Vec::new();
    file.write_all(&mut bytes)
        .map_err(|e| DicomError::Encode(e.to_string()))?;
    Ok(bytes)
}

#[cfg(test)]
pub(crate) mod test_support {
    //! Reading written objects back for the oracles.
    use dicom_core::Tag;
    use dicom_object::mem::InMemElement;
    use dicom_object::{DefaultDicomObject, InMemDicomObject, OpenFileOptions};

    /// Parses a Part 10 file held in memory.
    pub fn read(bytes: &[u8]) -> DefaultDicomObject {
        OpenFileOptions::new()
            .read_preamble(dicom_object::file::ReadPreamble::Always)
            .from_reader(bytes)
            .unwrap()
    }

    fn element(o: &InMemDicomObject, tag: Tag) -> &InMemElement {
        o.element(tag).unwrap_or_else(|_| panic!("{tag} missing"))
    }

    /// A text attribute, trimmed.
    pub fn text(o: &InMemDicomObject, tag: Tag) -> String {
        element(o, tag).to_str().unwrap().trim().to_string()
    }

    /// Numeric values.
    pub fn floats(o: &InMemDicomObject, tag: Tag) -> Vec<f64> {
        element(o, tag).to_multi_float64().unwrap()
    }

    /// The items of a sequence.
    pub fn items(o: &InMemDicomObject, tag: Tag) -> &[InMemDicomObject] {
        element(o, tag).items().unwrap()
    }

    /// A row-major 4×4 matrix attribute.
    pub fn matrix(o: &InMemDicomObject, tag: Tag) -> nalgebra::Matrix4<f64> {
        let v = floats(o, tag);
        assert_eq!(v.len(), 16);
        nalgebra::Matrix4::from_row_slice(&v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn source(modality: &str, study: &str, instances: usize) -> DicomSource {
        DicomSource {
            patient_name: Some("Doe^Jane".into()),
            patient_id: Some("P-123".into()),
            patient_sex: Some("F".into()),
            study_instance_uid: Some(study.into()),
            study_date: Some("20250102".into()),
            study_time: Some("101500".into()),
            accession_number: Some("A77".into()),
            series_instance_uid: Some(new_uid()),
            modality: Some(modality.into()),
            frame_of_reference_uid: Some(new_uid()),
            instances: (0..instances)
                .map(|_| crate::imaging::SourceInstance {
                    sop_class_uid: "1.2.840.10008.5.1.4.1.1.2".into(),
                    sop_instance_uid: new_uid(),
                })
                .collect(),
            ..DicomSource::default()
        }
    }

    #[test]
    fn uids_are_distinct_valid_and_short() {
        let (a, b) = (new_uid(), new_uid());
        assert_ne!(a, b);
        assert!(a.len() <= 64 && a.starts_with("2.25."));
        assert!(a[5..].chars().all(|c| c.is_ascii_digit()));
    }

    #[test]
    fn dicom_cta_gives_its_study_patient_and_frame_nifti_gives_new_ones() {
        let cta = source("CT", "1.2.3", 2);
        let spect = source("NM", "1.2.4", 1);
        let t = time::macros::datetime!(2026-03-04 05:06:07 UTC);
        let s = ResultStudy::new(Some(&cta), Some(&spect), "icp", "9.9.9", t);
        assert_eq!(s.study_instance_uid, "1.2.3");
        assert_eq!(
            Some(&s.cta_frame_of_reference_uid),
            cta.frame_of_reference_uid.as_ref()
        );
        assert_eq!(
            Some(&s.spect_frame_of_reference_uid),
            spect.frame_of_reference_uid.as_ref()
        );
        let o = s.header(
            uids::SPATIAL_REGISTRATION_STORAGE,
            &SeriesInfo {
                modality: "REG",
                number: 1,
                description: "x",
            },
            None,
        );
        let text = |tag| test_support::text(&o, tag);
        assert_eq!(text(tags::PATIENT_NAME), "Doe^Jane");
        assert_eq!(text(tags::PATIENT_ID), "P-123");
        assert_eq!(text(tags::ACCESSION_NUMBER), "A77");
        assert_eq!(text(tags::STUDY_DATE), "20250102");
        assert_eq!(text(tags::BODY_PART_EXAMINED), "HEART");
        assert_eq!(text(tags::SOFTWARE_VERSIONS), "9.9.9");
        assert_eq!(text(tags::SERIES_DATE), "20260304");
        assert_eq!(text(tags::SERIES_TIME), "050607");
        // the SPECT is in another study: referenced from there
        let mut o = InMemDicomObject::new_empty();
        s.common_instance_reference(&mut o);
        let same = test_support::items(&o, tags::REFERENCED_SERIES_SEQUENCE);
        assert_eq!(same.len(), 1);
        assert_eq!(
            test_support::items(&same[0], tags::REFERENCED_INSTANCE_SEQUENCE).len(),
            2
        );
        let other = test_support::items(
            &o,
            tags::STUDIES_CONTAINING_OTHER_REFERENCED_INSTANCES_SEQUENCE,
        );
        assert_eq!(
            test_support::text(&other[0], tags::STUDY_INSTANCE_UID),
            "1.2.4"
        );

        let n = ResultStudy::new(None, None, "scanner", "9.9.9", t);
        assert!(n.study_instance_uid.starts_with("2.25."));
        assert_ne!(n.cta_frame_of_reference_uid, n.spect_frame_of_reference_uid);
        assert!(!n.cta_is_dicom);
        let mut o = InMemDicomObject::new_empty();
        n.common_instance_reference(&mut o);
        assert!(o.element(tags::REFERENCED_SERIES_SEQUENCE).is_err());
    }
}
