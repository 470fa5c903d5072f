//! The problem objects (RFC 9457) stored in a failed job's `error`.

use crate::pipeline::PipelineError;
use serde_json::{json, Value};

/// Problem `type` URIs are `urn:cardiofuse:problem:<slug>`.
pub fn problem(slug: &str, title: &str, status: u16, detail: &str) -> Value {
    json!({
        "type": format!("urn:cardiofuse:problem:{slug}"),
        "title": title,
        "status": status,
        "detail": detail,
    })
}

/// The client-visible problem for a pipeline error. Server-side causes (I/O)
/// stay in the log; the problem only names the stage.
pub fn from_pipeline_error(e: &PipelineError, stage: Option<&str>) -> Value {
    let stage = stage.unwrap_or("start");
    if storage_full(e) {
        return problem(
            "insufficient-storage",
            "Insufficient storage",
            507,
            &format!(
                "the server's storage filled up in stage `{stage}`; nothing was published; \
                 submit the job again when space has been freed"
            ),
        );
    }
    match e {
        PipelineError::SingularTransform { .. } => problem(
            "singular-transform",
            "Transform not invertible",
            422,
            &e.to_string(),
        ),
        // imaging errors name inputs by role and position, never patient data
        PipelineError::Input { .. } if !e.is_retryable() => problem(
            "invalid-input",
            "Stored study unreadable",
            422,
            &e.to_string(),
        ),
        PipelineError::Cancelled => problem("cancelled", "Cancelled", 409, "the job was cancelled"),
        PipelineError::ModelsUnavailable(_) => problem(
            "models-unavailable",
            "Segmentation models unavailable",
            503,
            &crate::service::error::redact_paths(&e.to_string()),
        ),
        // what the studies do not show (no LV found, no LV-RV contact, a
        // registration that diverged): the message says which stage and why
        PipelineError::Segmentation { source, .. }
            if !matches!(source, crate::segmentation::SegmentationError::Runtime(_)) =>
        {
            problem(
                "unprocessable-study",
                "The studies could not be processed",
                422,
                &e.to_string(),
            )
        }
        PipelineError::Landmarks { .. }
        | PipelineError::Coarse(_)
        | PipelineError::Registration { .. }
        | PipelineError::Metrics(_) => problem(
            "unprocessable-study",
            "The studies could not be processed",
            422,
            &e.to_string(),
        ),
        PipelineError::Fusion(f) if !matches!(f, crate::fusion::FusionError::Io(_)) => {
            problem("fusion-failed", "Fusion failed", 422, &e.to_string())
        }
        _ => problem(
            "internal",
            "Internal error",
            500,
            &format!("the pipeline failed in stage `{stage}` because of a server-side error"),
        ),
    }
}

/// Whether an I/O error in `e`'s source chain says the file system is full.
fn storage_full(e: &PipelineError) -> bool {
    let mut source: Option<&(dyn std::error::Error + 'static)> = Some(e);
    while let Some(err) = source {
        if let Some(io) = err.downcast_ref::<std::io::Error>() {
            if crate::service::error::is_storage_full(io) {
                return true;
            }
        }
        source = err.source();
    }
    false
}

/// The problem recorded when an attempt ran past its deadline.
pub fn deadline_exceeded(deadline_ms: u64, stage: Option<&str>) -> Value {
    problem(
        "deadline-exceeded",
        "Job deadline exceeded",
        422,
        &format!(
            "the job was stopped in stage `{}` after running {deadline_ms} ms, its deadline; \
             submit it with fewer iterations or points, or ask the operator to raise --job-deadline-ms",
            stage.unwrap_or("start")
        ),
    )
}

/// The problem recorded when an attempt panicked.
pub fn panicked(stage: Option<&str>) -> Value {
    problem(
        "internal",
        "Internal error",
        500,
        &format!(
            "the pipeline crashed in stage `{}`",
            stage.unwrap_or("start")
        ),
    )
}
