//! The command line's subcommands (everything but `serve` and `openapi`, which
//! `main.rs` wires to the service): each file parses its arguments with clap
//! and calls library functions of the domain modules. Nothing in the domain
//! imports this module, so clap and `anyhow` stay out of the core's types.
//!
//! - [`register`]: `cardiofuse register` (fine registration of point files).
//! - [`phantom`]: `cardiofuse phantom` (synthetic studies, cohorts).
//! - [`landmarks`]: `cardiofuse landmarks` (landmarks + coarse map as JSON).
//! - [`segmentation`]: `cardiofuse segmentation dataset`, `cardiofuse eval segmentation`.
//! - [`eval`]: `cardiofuse eval` (cohort evaluation, tables).

pub mod eval;
pub mod landmarks;
pub mod phantom;
pub mod register;
pub mod segmentation;

use anyhow::Context;
use serde_json::Value;

/// A JSON command-line value, given inline or as `@FILE` (read from that
/// file); `flag` names the option in the errors.
///
/// # Errors
/// An unreadable file or text that is not JSON.
pub fn json_argument(text: &str, flag: &str) -> anyhow::Result<Value> {
    let body = match text.strip_prefix('@') {
        Some(path) => {
            std::fs::read_to_string(path).with_context(|| format!("reading {flag} file {path}"))?
        }
        None => text.to_string(),
    };
    serde_json::from_str(&body).with_context(|| format!("{flag} is not valid JSON"))
}
