//! DICOMweb (PS3.18): the client cardiofuse uses towards a PACS (QIDO-RS,
//! WADO-RS, STOW-RS) and the STOW-RS / QIDO-RS endpoints it serves.
//!
//! Multipart/related bodies are read with `multer` (the parser axum's own
//! multipart uses; it does not require form-data headers), streamed part by
//! part to staged files with the upload limits, and written by
//! [`multipart_related_body`]. docs/pacs.md says why not the `dicom-web` crate.

pub mod client;
pub mod server;

use crate::store::blobs::StagedFile;
use bytes::Bytes;
use futures_util::Stream;
use serde_json::{json, Value};
use std::path::Path;

/// `application/dicom`.
pub const APPLICATION_DICOM: &str = "application/dicom";
/// `application/dicom+json`.
pub const DICOM_JSON: &str = "application/dicom+json";

/// Whether `uid` is a syntactically valid DICOM UID (PS3.5 §9.1): at most 64
/// characters, dot-separated numeric components, no leading zero.
pub fn valid_uid(uid: &str) -> bool {
    !uid.is_empty()
        && uid.len() <= 64
        && uid.split('.').all(|c| {
            !c.is_empty()
                && c.bytes().all(|b| b.is_ascii_digit())
                && (c == "0" || !c.starts_with('0'))
        })
}

/// The `boundary` parameter of a `multipart/related` content type, and its
/// `type` parameter when given. `None` when the media type is not
/// multipart/related or has no boundary.
pub fn related_boundary(content_type: &str) -> Option<(String, Option<String>)> {
    let mut parts = content_type.split(';');
    let essence = parts.next()?.trim();
    if !essence.eq_ignore_ascii_case("multipart/related") {
        return None;
    }
    let mut boundary = None;
    let mut kind = None;
    for p in parts {
        let Some((k, v)) = p.split_once('=') else {
            continue;
        };
        let v = v.trim().trim_matches('"').to_owned();
        match k.trim().to_ascii_lowercase().as_str() {
            // RFC 2046 allows 70 characters; Orthanc sends 73: be liberal, but bounded
            "boundary" if !v.is_empty() && v.len() <= 200 => boundary = Some(v),
            "type" => kind = Some(v),
            _ => {}
        }
    }
    boundary.map(|b| (b, kind))
}

/// Whether a part's content type carries a DICOM Part 10 file.
pub fn is_dicom_part(content_type: Option<&str>) -> bool {
    content_type.is_some_and(|ct| {
        let essence = ct.split(';').next().unwrap_or_default().trim();
        essence.eq_ignore_ascii_case(APPLICATION_DICOM)
            || essence.eq_ignore_ascii_case("application/octet-stream")
    })
}

/// Identifies one staged DICOM file ([`crate::imaging::identify_dicom`]);
/// the error is a message for the STOW-RS Warning header and the log.
pub fn identify_dicom_part(
    path: &Path,
    max_inflated: u64,
) -> Result<crate::imaging::DicomIdentity, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("cannot read the staged part: {e}"))?;
    crate::imaging::identify_dicom(&bytes, max_inflated).map_err(|e| e.to_string())
}

/// One part of a multipart/related body, staged to disk.
pub struct StagedPart {
    /// The staged file (deleted when dropped unless persisted).
    pub path: tempfile::TempPath,
    /// Its size.
    pub bytes: u64,
    /// Its content type header.
    pub content_type: Option<String>,
}

/// Why a multipart/related body could not be read.
#[derive(Debug, thiserror::Error)]
pub enum MultipartError {
    /// More parts than allowed.
    #[error("more than {0} parts")]
    TooManyParts(usize),
    /// More bytes than allowed.
    #[error("larger than {0} bytes")]
    TooLarge(u64),
    /// The body ended before its closing boundary (a dropped connection).
    #[error("the multipart body ended early: {0}")]
    Truncated(String),
    /// The body stream failed (timeout, reset).
    #[error("reading the body failed: {0}")]
    Read(String),
    /// Not multipart/related as written.
    #[error("malformed multipart body: {0}")]
    Malformed(String),
    /// The staging directory could not be written.
    #[error("staging failed: {0}")]
    Io(#[from] std::io::Error),
}

fn map_multer(e: multer::Error) -> MultipartError {
    match e {
        multer::Error::StreamSizeExceeded { limit }
        | multer::Error::FieldSizeExceeded { limit, .. } => MultipartError::TooLarge(limit),
        multer::Error::IncompleteStream
        | multer::Error::IncompleteFieldData { .. }
        | multer::Error::IncompleteHeaders => MultipartError::Truncated(e.to_string()),
        multer::Error::StreamReadFailed(inner) => MultipartError::Read(source_chain(&*inner)),
        other => MultipartError::Malformed(other.to_string()),
    }
}

/// An error with its sources, for messages (`a: b: c`).
pub fn source_chain(e: &(dyn std::error::Error + 'static)) -> String {
    let mut text = e.to_string();
    let mut cur = e.source();
    while let Some(s) = cur {
        let t = s.to_string();
        if !text.contains(&t) {
            text.push_str(": ");
            text.push_str(&t);
        }
        cur = s.source();
    }
    text
}

/// Streams every part of a multipart/related body into `staging`, at most
/// `max_parts` parts and `max_bytes` bytes in all. Parts are kept whatever
/// their content type (the caller judges each one).
///
/// # Errors
/// [`MultipartError`]; staged parts are deleted when the error is returned.
pub async fn read_related<S, E>(
    body: S,
    boundary: &str,
    staging: &Path,
    max_parts: usize,
    max_bytes: u64,
) -> Result<Vec<StagedPart>, MultipartError>
where
    S: Stream<Item = Result<Bytes, E>> + Send + 'static,
    E: Into<Box<dyn std::error::Error + Send + Sync>> + 'static,
{
    let constraints = multer::Constraints::new().size_limit(
        multer::SizeLimit::new()
            .whole_stream(max_bytes)
            .per_field(max_bytes),
    );
    let mut reader = multer::Multipart::with_constraints(body, boundary.to_owned(), constraints);
    let mut parts = Vec::new();
    while let Some(mut field) = reader.next_field().await.map_err(map_multer)? {
        if parts.len() == max_parts {
            return Err(MultipartError::TooManyParts(max_parts));
        }
        let content_type = field
            .headers()
            .get(axum::http::header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .map(str::to_owned);
        let mut staged = StagedFile::create(staging)?;
        while let Some(chunk) = field.chunk().await.map_err(map_multer)? {
            staged.write(&chunk).await?;
        }
        let (path, digest) = staged.finish().await?;
        parts.push(StagedPart {
            path,
            bytes: digest.bytes,
            content_type,
        });
    }
    Ok(parts)
}

/// A fresh boundary (UUID-based, so it cannot occur in a part by chance).
pub fn new_boundary() -> String {
    format!("cardiofuse-{}", uuid::Uuid::new_v4().simple())
}

/// A `multipart/related; type="application/dicom"` body of these files, as a
/// stream (files are read chunk by chunk, not held whole).
pub fn multipart_related_body(
    boundary: String,
    files: Vec<std::path::PathBuf>,
) -> impl Stream<Item = std::io::Result<Bytes>> + Send + 'static {
    use futures_util::StreamExt;
    let closing = Bytes::from(format!("--{boundary}--\r\n"));
    let b2 = boundary.clone();
    futures_util::stream::iter(files)
        .then(move |path| {
            let head = Bytes::from(format!(
                "--{b2}\r\nContent-Type: {APPLICATION_DICOM}\r\n\r\n"
            ));
            async move {
                let file = tokio::fs::File::open(&path).await?;
                let body = tokio_util::io::ReaderStream::new(file);
                Ok::<_, std::io::Error>(
                    futures_util::stream::once(async move { Ok(head) })
                        .chain(body)
                        .chain(futures_util::stream::once(async {
                            Ok(Bytes::from_static(b"\r\n"))
                        })),
                )
            }
        })
        .flat_map(|r| match r {
            Ok(s) => s.boxed(),
            Err(e) => futures_util::stream::once(async move { Err(e) }).boxed(),
        })
        .chain(futures_util::stream::once(async move { Ok(closing) }))
}

/// A DICOM JSON attribute (PS3.18 §F.2): `{"vr": VR, "Value": [...]}`, or
/// without `Value` when `values` is empty.
pub fn attr(vr: &str, values: Vec<Value>) -> Value {
    if values.is_empty() {
        json!({ "vr": vr })
    } else {
        json!({ "vr": vr, "Value": values })
    }
}

/// A one-valued string attribute.
pub fn attr_str(vr: &str, value: &str) -> Value {
    attr(vr, vec![Value::String(value.to_owned())])
}

/// The first string value of attribute `tag` (8 hex digits) in a DICOM JSON object.
pub fn json_str(obj: &Value, tag: &str) -> Option<String> {
    obj.get(tag)?
        .get("Value")?
        .get(0)?
        .as_str()
        .map(|s| s.trim().to_owned())
        .filter(|s| !s.is_empty())
}

/// The first integer value of attribute `tag` in a DICOM JSON object (IS as number or text).
pub fn json_int(obj: &Value, tag: &str) -> Option<i64> {
    let v = obj.get(tag)?.get("Value")?.get(0)?;
    v.as_i64()
        .or_else(|| v.as_str().and_then(|s| s.trim().parse().ok()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use futures_util::StreamExt;

    #[test]
    fn uids_follow_ps3_5() {
        assert!(valid_uid("1.2.840.10008.5.1.4.1.1.2"));
        assert!(valid_uid("2.25.0"));
        for bad in ["", "1..2", "1.02", "1.2.a", "1.2.", &"1.".repeat(40)] {
            assert!(!valid_uid(bad), "{bad}");
        }
    }

    #[test]
    fn boundary_and_type_are_read_quoted_or_not() {
        assert_eq!(
            related_boundary(r#"multipart/related; type="application/dicom"; boundary="ab c""#),
            Some(("ab c".into(), Some("application/dicom".into())))
        );
        assert_eq!(
            related_boundary("Multipart/Related;boundary=xyz"),
            Some(("xyz".into(), None))
        );
        // Orthanc 1.10's DICOMweb plugin sends a 73-character boundary (RFC 2046 says 70)
        let orthanc = format!(
            "multipart/related; type=\"application/dicom\"; boundary={}",
            "a".repeat(73)
        );
        assert_eq!(related_boundary(&orthanc).unwrap().0.len(), 73);
        assert_eq!(related_boundary("multipart/form-data; boundary=x"), None);
        assert_eq!(related_boundary("multipart/related; type=x"), None);
    }

    #[tokio::test]
    async fn written_bodies_read_back_part_for_part() {
        let dir = tempfile::tempdir().unwrap();
        let mut files = Vec::new();
        // the second holds the boundary's prefix and CRLFs: only the full delimiter splits
        for (i, content) in [
            b"first".to_vec(),
            b"--cardio\r\n\r\n--x".to_vec(),
            vec![7u8; 70_000],
        ]
        .into_iter()
        .enumerate()
        {
            let p = dir.path().join(format!("f{i}"));
            std::fs::write(&p, &content).unwrap();
            files.push((p, content));
        }
        let boundary = new_boundary();
        let body: Vec<u8> = multipart_related_body(
            boundary.clone(),
            files.iter().map(|(p, _)| p.clone()).collect(),
        )
        .map(|c| c.unwrap())
        .collect::<Vec<_>>()
        .await
        .concat();
        let stream = futures_util::stream::iter(
            body.chunks(1000)
                .map(|c| Ok::<_, std::io::Error>(Bytes::copy_from_slice(c)))
                .collect::<Vec<_>>(),
        );
        let parts = read_related(stream, &boundary, dir.path(), 10, 1 << 20)
            .await
            .unwrap();
        assert_eq!(parts.len(), 3);
        for (part, (_, content)) in parts.iter().zip(&files) {
            assert_eq!(&std::fs::read(&part.path).unwrap(), content);
            assert!(is_dicom_part(part.content_type.as_deref()));
        }
        // limits
        let again = |max_parts, max_bytes| {
            let stream = futures_util::stream::iter(vec![Ok::<_, std::io::Error>(Bytes::from(
                body.clone(),
            ))]);
            let (b, d) = (boundary.clone(), dir.path().to_path_buf());
            async move { read_related(stream, &b, &d, max_parts, max_bytes).await }
        };
        assert!(matches!(
            again(2, 1 << 20).await,
            Err(MultipartError::TooManyParts(2))
        ));
        assert!(matches!(
            again(10, 1000).await,
            Err(MultipartError::TooLarge(_))
        ));
    }

    #[tokio::test]
    async fn a_truncated_body_is_reported_as_truncated() {
        let dir = tempfile::tempdir().unwrap();
        let body = b"--b\r\nContent-Type: application/dicom\r\n\r\nDICM-partial".to_vec();
        let stream = futures_util::stream::iter(vec![Ok::<_, std::io::Error>(Bytes::from(body))]);
        let r = read_related(stream, "b", dir.path(), 10, 1 << 20).await;
        assert!(
            matches!(r, Err(MultipartError::Truncated(_))),
            "{:?}",
            r.err()
        );
    }
}
