//! The DICOMweb client towards one configured PACS: QIDO-RS series search,
//! WADO-RS series retrieval streamed to disk, STOW-RS store.
//!
//! Every request carries the endpoint's authentication; the connect and
//! read timeouts come from its configuration, so a stalled archive fails the
//! attempt instead of holding it. Retries are the caller's ([`PacsError::transient`]).

use super::{
    json_int, json_str, read_related, related_boundary, MultipartError, StagedPart, DICOM_JSON,
};
use crate::config::pacs::{PacsAuth, PacsEndpoint};
use serde_json::Value;
use std::path::Path;
use std::time::Duration;

/// Why a PACS request failed.
#[derive(Debug, thiserror::Error)]
pub enum PacsError {
    /// No connection (refused, DNS, TLS).
    #[error("cannot reach the PACS: {0}")]
    Unreachable(String),
    /// The PACS stopped sending for longer than the configured timeout.
    #[error("the PACS did not answer within {0:?}")]
    Timeout(Duration),
    /// A non-success status.
    #[error("the PACS answered HTTP {status}{}", .detail.as_deref().map(|d| format!(": {d}")).unwrap_or_default())]
    Status {
        /// The status code.
        status: u16,
        /// The start of the body, when text.
        detail: Option<String>,
    },
    /// The response ended early or could not be read.
    #[error("the PACS response was cut off: {0}")]
    Truncated(String),
    /// The response is not what DICOMweb prescribes.
    #[error("the PACS response is not valid DICOMweb: {0}")]
    Protocol(String),
    /// The retrieval exceeds a configured limit.
    #[error("the retrieval is too large: {0}")]
    TooLarge(String),
    /// The staging directory failed.
    #[error("staging failed: {0}")]
    Io(String),
}

impl PacsError {
    /// Whether another attempt may succeed (network faults, 5xx, 429, stalls,
    /// truncation); 4xx, limits and protocol errors are permanent.
    pub fn transient(&self) -> bool {
        match self {
            PacsError::Unreachable(_) | PacsError::Timeout(_) | PacsError::Truncated(_) => true,
            PacsError::Status { status, .. } => *status >= 500 || *status == 429 || *status == 408,
            PacsError::Protocol(_) | PacsError::TooLarge(_) | PacsError::Io(_) => false,
        }
    }
}

/// One series as the PACS's QIDO-RS describes it.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, utoipa::ToSchema)]
pub struct RemoteSeries {
    /// SeriesInstanceUID.
    pub series_instance_uid: String,
    /// Modality, when the PACS gave it.
    pub modality: Option<String>,
    /// NumberOfSeriesRelatedInstances, when given.
    pub instances: Option<i64>,
    /// SeriesDescription, when given.
    pub description: Option<String>,
}

/// A client for one PACS.
#[derive(Debug, Clone)]
pub struct PacsClient {
    endpoint: PacsEndpoint,
    http: reqwest::Client,
}

impl PacsClient {
    /// Builds the HTTP client with the endpoint's timeouts.
    ///
    /// # Errors
    /// When the TLS backend cannot start.
    pub fn new(endpoint: PacsEndpoint) -> Result<Self, reqwest::Error> {
        let http = reqwest::Client::builder()
            .connect_timeout(endpoint.connect_timeout)
            .read_timeout(endpoint.read_timeout)
            .user_agent(concat!("cardiofuse/", env!("CARGO_PKG_VERSION")))
            .build()?;
        Ok(PacsClient { endpoint, http })
    }

    /// The endpoint.
    pub fn endpoint(&self) -> &PacsEndpoint {
        &self.endpoint
    }

    fn authed(&self, rb: reqwest::RequestBuilder) -> reqwest::RequestBuilder {
        match &self.endpoint.auth {
            PacsAuth::None => rb,
            PacsAuth::Basic { user, password } => rb.basic_auth(user, Some(password.expose())),
            PacsAuth::Bearer { token } => rb.bearer_auth(token.expose()),
        }
    }

    fn map_send(&self, e: reqwest::Error) -> PacsError {
        if e.is_timeout() {
            PacsError::Timeout(self.endpoint.read_timeout)
        } else if e.is_connect() {
            PacsError::Unreachable(super::source_chain(&e))
        } else if e.is_body() || e.is_decode() {
            PacsError::Truncated(super::source_chain(&e))
        } else {
            PacsError::Unreachable(super::source_chain(&e))
        }
    }

    async fn check(&self, resp: reqwest::Response) -> Result<reqwest::Response, PacsError> {
        let status = resp.status();
        if status.is_success() {
            return Ok(resp);
        }
        // a short excerpt helps the operator; the PACS's body is not patient data by itself
        let detail = resp
            .text()
            .await
            .ok()
            .map(|t| t.chars().take(200).collect::<String>())
            .filter(|t| !t.trim().is_empty());
        Err(PacsError::Status {
            status: status.as_u16(),
            detail,
        })
    }

    /// QIDO-RS: the series of a study (`GET {root}/studies/{uid}/series`).
    ///
    /// # Errors
    /// [`PacsError`]; a study the PACS does not know is an empty list.
    pub async fn search_series(&self, study_uid: &str) -> Result<Vec<RemoteSeries>, PacsError> {
        let url = format!(
            "{}/studies/{study_uid}/series?includefield=00080060&includefield=0008103E&includefield=00201209",
            self.endpoint.root
        );
        let resp = self
            .authed(self.http.get(&url))
            .header(reqwest::header::ACCEPT, DICOM_JSON)
            .timeout(self.endpoint.read_timeout)
            .send()
            .await
            .map_err(|e| self.map_send(e))?;
        if resp.status() == reqwest::StatusCode::NO_CONTENT
            || resp.status() == reqwest::StatusCode::NOT_FOUND
        {
            return Ok(Vec::new());
        }
        let resp = self.check(resp).await?;
        let body = resp.bytes().await.map_err(|e| self.map_send(e))?;
        if body.iter().all(u8::is_ascii_whitespace) {
            return Ok(Vec::new());
        }
        let items: Vec<Value> = serde_json::from_slice(&body).map_err(|e| {
            PacsError::Protocol(format!("QIDO-RS body is not a DICOM JSON array: {e}"))
        })?;
        Ok(items
            .iter()
            .filter_map(|o| {
                Some(RemoteSeries {
                    series_instance_uid: json_str(o, "0020000E")?,
                    modality: json_str(o, "00080060"),
                    instances: json_int(o, "00201209"),
                    description: json_str(o, "0008103E"),
                })
            })
            .collect())
    }

    /// WADO-RS: every instance of a series (`GET {root}/studies/{st}/series/{se}`),
    /// each part streamed to a file in `staging`; at most `max_parts` parts
    /// and `max_bytes` bytes.
    ///
    /// # Errors
    /// [`PacsError`]; staged parts are removed when an error is returned.
    pub async fn retrieve_series(
        &self,
        study_uid: &str,
        series_uid: &str,
        staging: &Path,
        max_parts: usize,
        max_bytes: u64,
    ) -> Result<Vec<StagedPart>, PacsError> {
        let url = format!(
            "{}/studies/{study_uid}/series/{series_uid}",
            self.endpoint.root
        );
        let resp = self
            .authed(self.http.get(&url))
            .header(
                reqwest::header::ACCEPT,
                r#"multipart/related; type="application/dicom"; transfer-syntax=*"#,
            )
            .send()
            .await
            .map_err(|e| self.map_send(e))?;
        let resp = self.check(resp).await?;
        if let Some(len) = resp.content_length() {
            if len > max_bytes {
                return Err(PacsError::TooLarge(format!(
                    "the series is {len} bytes; the limit (--max-upload-bytes) is {max_bytes}"
                )));
            }
        }
        let ct = resp
            .headers()
            .get(reqwest::header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .unwrap_or_default()
            .to_owned();
        let (boundary, _) = related_boundary(&ct).ok_or_else(|| {
            PacsError::Protocol(format!(
                "WADO-RS answered `{ct}`, not multipart/related with a boundary"
            ))
        })?;
        let timeout = self.endpoint.read_timeout;
        let parts = read_related(
            resp.bytes_stream(),
            &boundary,
            staging,
            max_parts,
            max_bytes,
        )
        .await
        .map_err(|e| match e {
            MultipartError::TooManyParts(n) => PacsError::TooLarge(format!(
                "the series has more than {n} instances (--max-upload-files)"
            )),
            MultipartError::TooLarge(n) => PacsError::TooLarge(format!(
                "the series is larger than {n} bytes (--max-upload-bytes)"
            )),
            MultipartError::Truncated(m) => PacsError::Truncated(m),
            MultipartError::Read(m) if m.contains("timed out") => PacsError::Timeout(timeout),
            MultipartError::Read(m) => PacsError::Truncated(m),
            MultipartError::Malformed(m) => PacsError::Protocol(m),
            MultipartError::Io(e) => PacsError::Io(e.to_string()),
        })?;
        if parts.is_empty() {
            return Err(PacsError::Protocol(
                "WADO-RS returned no instances for the series".into(),
            ));
        }
        Ok(parts)
    }

    /// STOW-RS: stores these DICOM files (`POST {root}/studies`) in one
    /// request and returns the PACS's dicom+json response.
    ///
    /// # Errors
    /// [`PacsError`]; a 409 or 202 with failures is returned as `Ok` with the
    /// response (the caller reads FailedSOPSequence).
    pub async fn store(&self, files: Vec<std::path::PathBuf>) -> Result<Value, PacsError> {
        let url = format!("{}/studies", self.endpoint.root);
        let boundary = super::new_boundary();
        let body =
            reqwest::Body::wrap_stream(super::multipart_related_body(boundary.clone(), files));
        let resp = self
            .authed(self.http.post(&url))
            .header(reqwest::header::ACCEPT, DICOM_JSON)
            .header(
                reqwest::header::CONTENT_TYPE,
                format!(r#"multipart/related; type="application/dicom"; boundary={boundary}"#),
            )
            .body(body)
            .send()
            .await
            .map_err(|e| self.map_send(e))?;
        let status = resp.status();
        if status == reqwest::StatusCode::CONFLICT || status.is_success() {
            let text = resp.bytes().await.map_err(|e| self.map_send(e))?;
            if text.iter().all(u8::is_ascii_whitespace) {
                return Ok(Value::Null);
            }
            return serde_json::from_slice(&text)
                .map_err(|e| PacsError::Protocol(format!("STOW-RS response is not JSON: {e}")));
        }
        Err(self.check(resp).await.err().unwrap_or(PacsError::Status {
            status: status.as_u16(),
            detail: None,
        }))
    }
}

/// The configured PACS clients by name.
#[derive(Debug, Clone, Default)]
pub struct PacsRegistry {
    clients: std::collections::BTreeMap<String, PacsClient>,
}

impl PacsRegistry {
    /// Builds one client per endpoint.
    ///
    /// # Errors
    /// When an HTTP client cannot be built.
    pub fn new(endpoints: Vec<PacsEndpoint>) -> Result<Self, reqwest::Error> {
        let mut clients = std::collections::BTreeMap::new();
        for e in endpoints {
            clients.insert(e.name.clone(), PacsClient::new(e)?);
        }
        Ok(PacsRegistry { clients })
    }

    /// The client of `name`.
    pub fn get(&self, name: &str) -> Option<&PacsClient> {
        self.clients.get(name)
    }

    /// Configured names, sorted.
    pub fn names(&self) -> Vec<String> {
        self.clients.keys().cloned().collect()
    }
}
