//! Writes a generated study to a directory under the fixed file names.

use super::clinical::SpectOrientation;
use super::dicom::{self, DicomWriteError};
use super::surface::write_ply;
use super::{preview, Phantom};
use crate::imaging::nifti::{write_nifti_gz, write_nifti_labels_gz};
use crate::imaging::ImagingError;
use serde::{Deserialize, Serialize};
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// Fixed file names of a study directory.
pub mod files {
    /// CTA, HU, float32 NIfTI.
    pub const CTA_NIFTI: &str = "cta.nii.gz";
    /// SPECT counts, float32 NIfTI.
    pub const SPECT_NIFTI: &str = "spect.nii.gz";
    /// CTA labels (0 background, 1 LV epicardial region, 2 RV epicardial region).
    pub const CTA_LABELS: &str = "cta_labels.nii.gz";
    /// SPECT labels (0 background, 1 LV myocardium).
    pub const SPECT_LABELS: &str = "spect_labels.nii.gz";
    /// Ground truth.
    pub const TRUTH: &str = "truth.json";
    /// CT series directory (one file per slice).
    pub const CTA_DICOM_DIR: &str = "dicom/cta";
    /// NM multi-frame SPECT.
    pub const SPECT_DICOM: &str = "dicom/spect.dcm";
    /// LV epicardial surface, CTA world.
    pub const LV_SURFACE_CTA: &str = "lv_epicardium_cta.ply";
    /// The same points, SPECT world.
    pub const LV_SURFACE_SPECT: &str = "lv_epicardium_spect.ply";
    /// RV epicardial surface, CTA world.
    pub const RV_SURFACE_CTA: &str = "rv_epicardium_cta.ply";
    /// The same points, SPECT world.
    pub const RV_SURFACE_SPECT: &str = "rv_epicardium_spect.ply";
    /// Optional montage.
    pub const PREVIEW: &str = "preview.png";
}

/// Which image formats to write (labels, truth and surfaces are always written).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OutputFormat {
    /// `cta.nii.gz`, `spect.nii.gz`.
    Nifti,
    /// `dicom/cta/*.dcm`, `dicom/spect.dcm`.
    Dicom,
    /// Both.
    #[default]
    Both,
}

/// Why a study could not be written.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    /// A file could not be created; check the directory and free space.
    #[error("cannot write {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// NIfTI writing failed.
    #[error("cannot write NIfTI: {0}")]
    Nifti(#[from] ImagingError),
    /// DICOM writing failed.
    #[error(transparent)]
    Dicom(#[from] DicomWriteError),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> OutputError + '_ {
    move |source| OutputError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn create(path: &Path) -> Result<BufWriter<std::fs::File>, OutputError> {
    Ok(BufWriter::new(
        std::fs::File::create(path).map_err(io(path))?,
    ))
}

/// How the DICOM objects describe the study: the basic family keeps what it
/// always wrote; the clinical family its drawn patient position and SPECT
/// orientation.
fn dicom_acquisition(phantom: &Phantom) -> dicom::Acquisition<'static> {
    match phantom.anatomy.clinical() {
        None => dicom::Acquisition::default(),
        Some(cl) => dicom::Acquisition {
            patient_position: cl.cta.patient_position(),
            spect_description: match cl.spect.orientation {
                SpectOrientation::ShortAxis => "MPI SPECT short axis (synthetic)",
                SpectOrientation::Transaxial => "MPI SPECT transaxial (synthetic)",
            },
        },
    }
}

/// Writes `phantom` into `dir` (created if missing); `preview` adds `preview.png`.
///
/// # Errors
/// [`OutputError`] naming the file that failed.
pub fn write_study(
    phantom: &Phantom,
    dir: &Path,
    format: OutputFormat,
    preview: bool,
) -> Result<(), OutputError> {
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let nifti = matches!(format, OutputFormat::Nifti | OutputFormat::Both);
    let dicom = matches!(format, OutputFormat::Dicom | OutputFormat::Both);
    // the CTA's gzip is single-threaded: run it beside everything else
    let (cta_result, rest) = rayon::join(
        || -> Result<(), OutputError> {
            if nifti {
                write_nifti_gz(&dir.join(files::CTA_NIFTI), &phantom.cta)?;
            }
            Ok(())
        },
        || -> Result<(), OutputError> {
            if nifti {
                write_nifti_gz(&dir.join(files::SPECT_NIFTI), &phantom.spect)?;
            }
            write_nifti_labels_gz(&dir.join(files::CTA_LABELS), &phantom.cta_labels)?;
            write_nifti_labels_gz(&dir.join(files::SPECT_LABELS), &phantom.spect_labels)?;
            if dicom {
                let acquisition = dicom_acquisition(phantom);
                dicom::write_ct_series_as(
                    &dir.join(files::CTA_DICOM_DIR),
                    &phantom.cta,
                    phantom.config.seed,
                    &acquisition,
                )?;
                dicom::write_nm_multiframe_as(
                    &dir.join(files::SPECT_DICOM),
                    &phantom.spect,
                    phantom.config.seed,
                    &acquisition,
                )?;
            }
            let truth_path = dir.join(files::TRUTH);
            std::fs::write(&truth_path, phantom.truth.to_json()).map_err(io(&truth_path))?;
            for (name, cloud, cta) in [
                (files::LV_SURFACE_CTA, &phantom.lv_surface, true),
                (files::LV_SURFACE_SPECT, &phantom.lv_surface, false),
                (files::RV_SURFACE_CTA, &phantom.rv_surface, true),
                (files::RV_SURFACE_SPECT, &phantom.rv_surface, false),
            ] {
                let path = dir.join(name);
                let (points, space) = if cta {
                    (&cloud.cta, "CTA world LPS mm")
                } else {
                    (&cloud.spect, "SPECT world LPS mm")
                };
                write_ply(create(&path)?, points, &cloud.part, space).map_err(io(&path))?;
            }
            if preview {
                let path = dir.join(files::PREVIEW);
                preview::write_png(phantom, create(&path)?).map_err(io(&path))?;
            }
            Ok(())
        },
    );
    cta_result?;
    rest
}
