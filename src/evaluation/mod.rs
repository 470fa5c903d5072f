//! Cohort evaluation (issue 9): the whole automatic pipeline, from the image
//! files, on every case of a phantom cohort, for each fine method with and
//! without the coarse stage, scored against the phantom's truth, and reported
//! like the paper's Tables 1 and 2.
//!
//! - [`case`]: reading a cohort case (images, `truth.json`, truth surfaces).
//! - [`run`]: the pipeline per case and the parallel loop over cases.
//! - [`dice`]: the SPECT myocardium pulled onto the CTA grid, and Dice.
//! - [`results`]: one row per case × method × setting; `results.csv`.
//! - [`segmentation`]: the U-Nets' training export and evaluation.
//! - [`stats`], [`tables`], [`plot`]: mean ± sd, `tables.md`, box plots.
//! - `cardiofuse eval` is [`crate::cli::eval`].
//!
//! The figures, per row (all in CTA world, mm and degrees):
//!
//! - **MPE**: for each truth CTA LV epicardium point (`lv_epicardium_cta.ply`,
//!   part 0), the distance to the nearest truth SPECT epicardium point
//!   (`lv_epicardium_spect.ply`) moved by the estimated map; mean (formula 15).
//! - **MPE vs true partners**: mean distance of each moved SPECT truth point to
//!   its own CTA partner (the files are index-corresponding).
//! - **AE**, **MGE**, **GCE**: [`crate::metrics`] on the truth apex and groove
//!   landmarks of `truth.json`, the SPECT ones moved by the estimate.
//! - **Dice**: see [`dice`].
//! - **time**: wall time of the fine registration alone.

pub mod case;
pub mod dice;
pub mod leakage;
pub mod plot;
pub mod results;
pub mod run;
pub mod segmentation;
pub mod stats;
pub mod tables;

pub use case::{list_cases, CaseData, CohortCase};
pub use results::{from_csv, to_csv, ResultRow, Score};
pub use run::{evaluate_cohort, EvaluationSettings, GivenParams};

use std::path::{Path, PathBuf};

/// Why an evaluation step failed. Each says which file or case to look at.
#[derive(Debug, thiserror::Error)]
pub enum EvaluationError {
    /// The cohort folder is unusable; regenerate it with `cardiofuse phantom cohort`.
    #[error("cohort {dir}: {reason}")]
    Cohort {
        /// The cohort folder.
        dir: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A truth surface file is missing or malformed.
    #[error("{path}: {reason}")]
    Surface {
        /// The PLY file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// `truth.json` is missing, malformed or of another version.
    #[error("case {case}: {source}")]
    Truth {
        /// The case.
        case: String,
        /// The reader's error.
        source: crate::phantom::TruthError,
    },
    /// The case's files do not agree with each other.
    #[error("case {case}: {reason}")]
    Mismatch {
        /// The case.
        case: String,
        /// What disagrees.
        reason: String,
    },
    /// An image could not be read (the cohort must hold NIfTI: `--format nifti` or `both`).
    #[error("{path}: {source}")]
    Image {
        /// The image file.
        path: PathBuf,
        /// The reader's error.
        source: crate::imaging::ImagingError,
    },
    /// `results.csv` could not be parsed.
    #[error("results.csv line {line}: {reason}")]
    Csv {
        /// 1-based line.
        line: usize,
        /// What is wrong.
        reason: String,
    },
    /// The cohort shares patients with a model's training set or with a
    /// registered cohort of the opposite purpose; evaluate on a cohort with a
    /// fresh seed (`cardiofuse phantom cohort --seed S`, then register it in
    /// `docs/evaluation/cohorts.json`).
    #[error("cohort {dir} cannot be used for {purpose}: {reason}")]
    Leak {
        /// The cohort folder.
        dir: PathBuf,
        /// `evaluation` or `tuning`.
        purpose: &'static str,
        /// Which cases are spoken for, and by what.
        reason: String,
    },
    /// A box plot could not be drawn.
    #[error("box plot: {0}")]
    Plot(String),
    /// The myocardium could not be resampled (the map does not invert on the CTA grid).
    #[error("Dice: {0}")]
    Dice(String),
    /// ONNX Runtime or a model could not be loaded.
    #[error(transparent)]
    Runtime(#[from] crate::segmentation::RuntimeError),
    /// An output file could not be written.
    #[error("writing {path}: {source}")]
    Write {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
}

/// Writes `results.csv`, `tables.md` and one `box_<metric>.png` per metric
/// into `out` (created if missing); returns the files written.
///
/// # Errors
/// [`EvaluationError::Write`] or [`EvaluationError::Plot`].
pub fn write_outputs(
    rows: &[ResultRow],
    out: &Path,
    heading: &str,
) -> Result<Vec<PathBuf>, EvaluationError> {
    std::fs::create_dir_all(out).map_err(|source| EvaluationError::Write {
        path: out.to_path_buf(),
        source,
    })?;
    let write = |name: &str, bytes: &[u8]| -> Result<PathBuf, EvaluationError> {
        let path = out.join(name);
        std::fs::write(&path, bytes).map_err(|source| EvaluationError::Write {
            path: path.clone(),
            source,
        })?;
        Ok(path)
    };
    let mut written = vec![
        write("results.csv", to_csv(rows).as_bytes())?,
        write(
            "tables.md",
            tables::tables_markdown(rows, heading).as_bytes(),
        )?,
    ];
    if !rows.is_empty() {
        for metric in Score::ALL {
            let png = plot::box_plot_png(rows, metric)?;
            written.push(write(&format!("box_{}.png", metric.file_stem()), &png)?);
        }
    }
    Ok(written)
}
