//! One DICOM Part 10 file in memory → a dicom-rs object, defensively.

use std::panic::{catch_unwind, AssertUnwindSafe};

use dicom_encoding::transfer_syntax::TransferSyntaxIndex;
use dicom_object::file::ReadPreamble;
use dicom_object::{DefaultDicomObject, OpenFileOptions};
use dicom_transfer_syntax_registry::TransferSyntaxRegistry;

use super::scan;
use crate::imaging::budget::ByteBudget;
use crate::imaging::error::ImagingError;
use crate::imaging::study::panic_text;

/// The registered name of a transfer syntax, for messages.
pub(crate) fn transfer_syntax_name(uid: &str) -> String {
    TransferSyntaxRegistry
        .get(uid)
        .map(|ts| ts.name().to_owned())
        .unwrap_or_else(|| "not a registered transfer syntax".to_owned())
}

/// Parses a whole file (preamble included) after the structural pre-check.
///
/// # Errors
/// [`ImagingError::Invalid`] for malformed files, [`ImagingError::TooLarge`]
/// for deflated data sets past `max_inflated`,
/// [`ImagingError::UnsupportedTransferSyntax`] for syntaxes whose data set
/// cannot be read, [`ImagingError::ParserPanic`] when dicom-rs panics.
pub(crate) fn parse_file(
    bytes: &[u8],
    input: usize,
    max_inflated: u64,
) -> Result<DefaultDicomObject, ImagingError> {
    parse_file_within(bytes, input, &mut ByteBudget::new(max_inflated))
}

/// As [`parse_file`], charging a deflated data set's inflated bytes to
/// `budget` (a study's running budget) and inflating no further than it has left.
///
/// # Errors
/// As [`parse_file`]; [`ImagingError::TooLarge`] when the inflated data set
/// does not fit what remains of `budget`.
pub(crate) fn parse_file_within(
    bytes: &[u8],
    input: usize,
    budget: &mut ByteBudget,
) -> Result<DefaultDicomObject, ImagingError> {
    let layout = scan::check_file(bytes, budget.remaining()).map_err(|e| match e {
        ImagingError::Invalid { detail } => {
            ImagingError::invalid(format!("DICOM input #{input}: {detail}"))
        }
        ImagingError::TooLarge { .. } => ImagingError::too_large(format!(
            "the inflated data set of DICOM input #{input} takes the study past the limit of {} bytes read",
            budget.limit()
        )),
        other => other,
    })?;
    if layout.transfer_syntax == scan::DEFLATED_EXPLICIT_VR_LE {
        budget.charge(
            layout.dataset_bytes,
            &format!("the inflated data set of DICOM input #{input}"),
        )?;
    }
    match TransferSyntaxRegistry.get(&layout.transfer_syntax) {
        Some(ts) if ts.can_decode_dataset() => {}
        _ => {
            return Err(ImagingError::UnsupportedTransferSyntax {
                name: transfer_syntax_name(&layout.transfer_syntax),
                uid: layout.transfer_syntax,
            })
        }
    }
    let parsed = catch_unwind(AssertUnwindSafe(|| {
        OpenFileOptions::new()
            .read_preamble(ReadPreamble::Always)
            .from_reader(bytes)
    }))
    .map_err(|p| ImagingError::ParserPanic {
        parser: "DICOM",
        input,
        detail: panic_text(&p),
    })?;
    parsed.map_err(|e| ImagingError::invalid(format!("DICOM input #{input} cannot be parsed: {e}")))
}
