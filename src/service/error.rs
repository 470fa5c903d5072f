//! The one error type at the HTTP edge: every failure becomes an RFC 9457
//! `application/problem+json` response. 5xx bodies are opaque; the cause is
//! logged inside the request's span (which carries the request id).

use crate::imaging::{ErrorClass, ImagingError};
use crate::store::StoreError;
use axum::extract::multipart::MultipartError;
use axum::extract::rejection::{JsonRejection, PathRejection, QueryRejection};
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::Serialize;

/// The media type of every error body.
pub const PROBLEM_JSON: &str = "application/problem+json";

/// An RFC 9457 problem object.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize, utoipa::ToSchema)]
pub struct Problem {
    /// `urn:cardiofuse:problem:<slug>`; stable, for programs.
    #[serde(rename = "type")]
    pub kind: String,
    /// Short summary of the problem type.
    pub title: String,
    /// HTTP status code.
    pub status: u16,
    /// What went wrong with this request, and what to change.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub detail: Option<String>,
}

/// A failed request.
#[derive(Debug)]
pub struct AppError {
    status: StatusCode,
    slug: &'static str,
    title: &'static str,
    detail: Option<String>,
    /// Server-side cause, logged, never sent.
    cause: Option<String>,
    /// Seconds for a `Retry-After` header (a full gate).
    retry_after: Option<u32>,
}

impl AppError {
    /// A client error with a message saying what to change.
    pub fn client(
        status: StatusCode,
        slug: &'static str,
        title: &'static str,
        detail: impl Into<String>,
    ) -> Self {
        AppError {
            status,
            slug,
            title,
            detail: Some(detail.into()),
            cause: None,
            retry_after: None,
        }
    }

    /// Adds `Retry-After: secs` (a capacity limit the client should wait out).
    pub fn with_retry_after(mut self, secs: u32) -> Self {
        self.retry_after = Some(secs);
        self
    }

    /// 507 for a write the data directory's file system has no room for.
    pub fn insufficient_storage(detail: impl Into<String>) -> Self {
        Self::client(
            StatusCode::INSUFFICIENT_STORAGE,
            "insufficient-storage",
            "Insufficient storage",
            detail,
        )
    }

    /// A failed file operation: 507 when the file system is full (or over
    /// quota), else an opaque 500 with `e` logged.
    pub fn io(e: std::io::Error) -> Self {
        if is_storage_full(&e) {
            tracing::warn!(error = %e, "data directory full");
            Self::insufficient_storage(
                "the server's storage is full; nothing was stored; retry when space has been freed",
            )
            .with_retry_after(60)
        } else {
            Self::internal(e)
        }
    }

    /// 404 for an id that names nothing.
    pub fn not_found(what: &str, id: &str) -> Self {
        Self::client(
            StatusCode::NOT_FOUND,
            "not-found",
            "Not found",
            format!("no {what} with id {id}"),
        )
    }

    /// 422 for a request that parses but cannot be honoured.
    pub fn unprocessable(detail: impl Into<String>) -> Self {
        Self::client(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-request",
            "Invalid request",
            detail,
        )
    }

    /// 409 for a request that conflicts with current state.
    pub fn conflict(detail: impl Into<String>) -> Self {
        Self::client(StatusCode::CONFLICT, "conflict", "Conflict", detail)
    }

    /// 400 for a malformed request line or header.
    pub fn bad_request(detail: impl Into<String>) -> Self {
        Self::client(
            StatusCode::BAD_REQUEST,
            "bad-request",
            "Bad request",
            detail,
        )
    }

    /// 503 for a capability the server lacks right now; `detail` says what
    /// the operator must fix (no secrets, no patient data).
    pub fn unavailable(detail: impl Into<String>) -> Self {
        Self::client(
            StatusCode::SERVICE_UNAVAILABLE,
            "unavailable",
            "Service unavailable",
            detail,
        )
    }

    /// 502 for an upstream server (a PACS) that failed; `detail` names the
    /// server and what it did (no secrets, no patient data).
    pub fn bad_gateway(detail: impl Into<String>) -> Self {
        Self::client(
            StatusCode::BAD_GATEWAY,
            "pacs-unavailable",
            "PACS unavailable",
            detail,
        )
    }

    /// 500 with an opaque body; `cause` goes to the log.
    pub fn internal(cause: impl std::fmt::Display) -> Self {
        AppError {
            status: StatusCode::INTERNAL_SERVER_ERROR,
            slug: "internal",
            title: "Internal server error",
            detail: None,
            cause: Some(cause.to_string()),
            retry_after: None,
        }
    }

    /// The response status.
    pub fn status(&self) -> StatusCode {
        self.status
    }

    /// The problem object sent.
    pub fn problem(&self) -> Problem {
        Problem {
            kind: format!("urn:cardiofuse:problem:{}", self.slug),
            title: self.title.into(),
            status: self.status.as_u16(),
            detail: if self.status.is_server_error()
                && self.status != StatusCode::SERVICE_UNAVAILABLE
                && self.status != StatusCode::BAD_GATEWAY
                && self.status != StatusCode::INSUFFICIENT_STORAGE
            {
                Some("an internal error occurred; it has been logged with this request's x-request-id".into())
            } else if self.status.is_server_error() {
                // 502/503 details say what to fix, never where the files are
                self.detail.as_deref().map(redact_paths)
            } else {
                self.detail.clone()
            },
        }
    }
}

impl IntoResponse for AppError {
    fn into_response(self) -> Response {
        if let Some(cause) = &self.cause {
            tracing::error!(status = self.status.as_u16(), cause = %cause, "request failed");
        }
        let mut r = problem_response(self.status, &self.problem());
        if let Some(secs) = self.retry_after {
            r.headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from(secs));
        }
        r
    }
}

/// Whether `e` says the file system is full or the quota is spent.
pub fn is_storage_full(e: &std::io::Error) -> bool {
    e.kind() == std::io::ErrorKind::StorageFull
        || e.raw_os_error() == Some(rustix::io::Errno::NOSPC.raw_os_error())
        || e.raw_os_error() == Some(rustix::io::Errno::DQUOT.raw_os_error())
}

/// `text` with every absolute or relative filesystem path replaced by
/// `<path>`: server-side detail that may reach a client must not reveal the
/// server's layout (URLs are kept).
pub fn redact_paths(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for (i, token) in text.split(' ').enumerate() {
        if i > 0 {
            out.push(' ');
        }
        let start = token
            .find(|c: char| !matches!(c, '"' | '\'' | '(' | '[' | '`' | '<'))
            .unwrap_or(token.len());
        let (lead, rest) = token.split_at(start);
        let is_path = (rest.starts_with('/')
            || rest.starts_with("./")
            || rest.starts_with("../")
            || rest.starts_with("~/"))
            && rest.len() > 1;
        if is_path {
            let end = rest
                .find(['"', '\'', ')', ']', '`', '>', ',', ';'])
                .unwrap_or(rest.len());
            let tail = rest[end..].trim_start_matches(':');
            out.push_str(lead);
            out.push_str("<path>");
            out.push_str(tail);
            if rest[..end].ends_with(':') {
                out.push(':');
            }
        } else {
            out.push_str(token);
        }
    }
    out
}

/// Serialises a problem with the right media type.
pub fn problem_response(status: StatusCode, problem: &Problem) -> Response {
    let body = serde_json::to_vec(problem).unwrap_or_default();
    let mut r = (status, body).into_response();
    r.headers_mut()
        .insert(header::CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON));
    r
}

impl From<StoreError> for AppError {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::Io(io) => AppError::io(io),
            // SQLITE_FULL: the transaction rolled back, nothing was recorded
            StoreError::Database(ref db) if db.to_string().contains("database or disk is full") => {
                AppError::io(std::io::Error::from_raw_os_error(
                    rustix::io::Errno::NOSPC.raw_os_error(),
                ))
            }
            other => AppError::internal(other),
        }
    }
}

impl From<ImagingError> for AppError {
    fn from(e: ImagingError) -> Self {
        // imaging messages name inputs by position, never patient data
        match e.status_class() {
            ErrorClass::Unsupported => AppError::client(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported-media",
                "Unsupported study format",
                e.to_string(),
            ),
            ErrorClass::Invalid => AppError::client(
                StatusCode::UNPROCESSABLE_ENTITY,
                "invalid-study",
                "Invalid study",
                e.to_string(),
            ),
            ErrorClass::TooLarge => AppError::client(
                StatusCode::PAYLOAD_TOO_LARGE,
                "too-large",
                "Study too large",
                e.to_string(),
            ),
            ErrorClass::Io => match e {
                ImagingError::Io(io) => AppError::io(io),
                other => AppError::internal(other),
            },
        }
    }
}

impl From<JsonRejection> for AppError {
    fn from(r: JsonRejection) -> Self {
        let status = r.status();
        if status == StatusCode::UNSUPPORTED_MEDIA_TYPE {
            AppError::client(
                status,
                "unsupported-media",
                "Unsupported media type",
                "send the body as application/json",
            )
        } else if status == StatusCode::PAYLOAD_TOO_LARGE {
            AppError::client(status, "too-large", "Request body too large", r.body_text())
        } else {
            AppError::client(
                StatusCode::UNPROCESSABLE_ENTITY,
                "invalid-request",
                "Invalid request body",
                r.body_text(),
            )
        }
    }
}

impl From<axum::extract::multipart::MultipartRejection> for AppError {
    fn from(r: axum::extract::multipart::MultipartRejection) -> Self {
        if r.status() == StatusCode::UNSUPPORTED_MEDIA_TYPE {
            AppError::client(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported-media-type",
                "Unsupported media type",
                "POST /v1/studies takes multipart/form-data (an upload) or application/json (a PACS pull)",
            )
        } else {
            AppError::bad_request(r.body_text())
        }
    }
}

impl From<QueryRejection> for AppError {
    fn from(r: QueryRejection) -> Self {
        AppError::bad_request(r.body_text())
    }
}

impl From<PathRejection> for AppError {
    fn from(r: PathRejection) -> Self {
        AppError::bad_request(r.body_text())
    }
}

impl From<MultipartError> for AppError {
    fn from(e: MultipartError) -> Self {
        let status = e.status();
        if status == StatusCode::PAYLOAD_TOO_LARGE {
            AppError::client(
                status,
                "too-large",
                "Upload too large",
                "the upload exceeds the configured body limit",
            )
        } else if status.is_server_error() {
            AppError::internal(e)
        } else {
            AppError::client(
                StatusCode::BAD_REQUEST,
                "bad-multipart",
                "Malformed multipart body",
                e.body_text(),
            )
        }
    }
}

/// Turns bodies of errors produced outside handlers (unknown route, wrong
/// method, body limit) into problem objects, so every error has one shape.
pub async fn problem_for_bare_errors(response: Response) -> Response {
    let status = response.status();
    // handlers' own bodies (problems, readiness JSON) carry a media type; bare
    // framework errors have none or plain text
    let bare = response
        .headers()
        .get(header::CONTENT_TYPE)
        .is_none_or(|v| v.as_bytes().starts_with(b"text/plain"));
    if !(status.is_client_error() || status.is_server_error()) || !bare {
        return response;
    }
    let (slug, title) = match status {
        StatusCode::NOT_FOUND => ("not-found", "Not found"),
        StatusCode::METHOD_NOT_ALLOWED => ("method-not-allowed", "Method not allowed"),
        StatusCode::PAYLOAD_TOO_LARGE => ("too-large", "Request body too large"),
        StatusCode::UNSUPPORTED_MEDIA_TYPE => ("unsupported-media", "Unsupported media type"),
        s if s.is_server_error() => ("internal", "Internal server error"),
        _ => ("bad-request", "Bad request"),
    };
    let mut headers = response.headers().clone();
    headers.remove(header::CONTENT_LENGTH);
    let problem = Problem {
        kind: format!("urn:cardiofuse:problem:{slug}"),
        title: title.into(),
        status: status.as_u16(),
        detail: None,
    };
    let mut r = problem_response(status, &problem);
    for (name, value) in headers.iter() {
        if name != header::CONTENT_TYPE {
            r.headers_mut().insert(name.clone(), value.clone());
        }
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn redaction_removes_paths_and_keeps_urls_and_words() {
        assert_eq!(
            redact_paths("cannot load /opt/ort/libonnxruntime.so: no such file"),
            "cannot load <path>: no such file"
        );
        assert_eq!(
            redact_paths("card \"./models/cta_unet.json\" missing"),
            "card \"<path>\" missing"
        );
        assert_eq!(
            redact_paths("PACS http://pacs:8042/dicom-web answered 500"),
            "PACS http://pacs:8042/dicom-web answered 500"
        );
        assert_eq!(redact_paths("a / b"), "a / b");
    }

    #[test]
    fn a_full_disk_is_507_with_retry_after_and_other_io_errors_stay_opaque() {
        let full = std::io::Error::from_raw_os_error(rustix::io::Errno::NOSPC.raw_os_error());
        let r = AppError::io(full).into_response();
        assert_eq!(r.status(), StatusCode::INSUFFICIENT_STORAGE);
        assert_eq!(r.headers()[header::RETRY_AFTER], "60");
        let other = AppError::io(std::io::Error::other("/secret/path broke")).problem();
        assert_eq!(other.status, 500);
        assert!(!other.detail.unwrap().contains("/secret"));
    }
}
