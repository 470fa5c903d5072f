//! A cap on the header block of each multipart part. multer buffers a part's
//! headers until it sees CRLFCRLF, so without this a client could make it
//! buffer the whole (2 GiB) body as one "header"; the guard watches the raw
//! body for delimiters and fails the body as soon as a header block passes
//! the cap.

use super::error::AppError;
use axum::body::Body;
use axum::extract::Request;
use axum::http::header;
use bytes::Bytes;
use futures_util::StreamExt;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// Where the scanner is in the multipart grammar.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    /// Inside a part's content (or the preamble), looking for a delimiter.
    Content,
    /// Just past a delimiter: `--` (the close delimiter) or a header block follows.
    AfterDelimiter,
    /// Inside a header block of `len` bytes so far, looking for CRLFCRLF.
    Headers { len: usize },
    /// After the close delimiter: the epilogue is ignored.
    Epilogue,
}

/// Scans a multipart body chunk by chunk.
#[derive(Debug)]
pub(crate) struct PartHeaderScanner {
    delimiter: Vec<u8>,
    max_header: usize,
    state: State,
    carry: Vec<u8>,
}

/// A part's header block passed the cap.
#[derive(Debug, thiserror::Error)]
#[error("a multipart part's headers exceed {0} bytes")]
pub(crate) struct HeaderTooLarge(pub usize);

fn find(haystack: &[u8], needle: &[u8]) -> Option<usize> {
    if needle.is_empty() || haystack.len() < needle.len() {
        return None;
    }
    let first = needle[0];
    let mut at = 0;
    while let Some(p) = haystack[at..=haystack.len() - needle.len()]
        .iter()
        .position(|&b| b == first)
    {
        let i = at + p;
        if &haystack[i..i + needle.len()] == needle {
            return Some(i);
        }
        at = i + 1;
    }
    None
}

impl PartHeaderScanner {
    /// A scanner for `boundary`; header blocks longer than `max_header` fail.
    pub(crate) fn new(boundary: &str, max_header: usize) -> Self {
        let mut delimiter = b"\r\n--".to_vec();
        delimiter.extend_from_slice(boundary.as_bytes());
        PartHeaderScanner {
            delimiter,
            max_header,
            state: State::Content,
            // the first delimiter opens the body without a preceding CRLF
            carry: b"\r\n".to_vec(),
        }
    }

    /// Feeds the next chunk.
    ///
    /// # Errors
    /// [`HeaderTooLarge`] once a header block passes the cap.
    pub(crate) fn feed(&mut self, chunk: &[u8]) -> Result<(), HeaderTooLarge> {
        let mut data = std::mem::take(&mut self.carry);
        data.extend_from_slice(chunk);
        let mut at = 0;
        loop {
            match self.state {
                State::Epilogue => return Ok(()),
                State::Content => match find(&data[at..], &self.delimiter) {
                    Some(p) => {
                        at += p + self.delimiter.len();
                        self.state = State::AfterDelimiter;
                    }
                    None => {
                        let keep = (self.delimiter.len() - 1).min(data.len() - at);
                        self.carry = data[data.len() - keep..].to_vec();
                        return Ok(());
                    }
                },
                State::AfterDelimiter => {
                    if data.len() - at < 2 {
                        self.carry = data[at..].to_vec();
                        return Ok(());
                    }
                    self.state = if &data[at..at + 2] == b"--" {
                        State::Epilogue
                    } else {
                        State::Headers { len: 0 }
                    };
                }
                State::Headers { len } => match find(&data[at..], b"\r\n\r\n") {
                    Some(p) => {
                        if len + p > self.max_header {
                            return Err(HeaderTooLarge(self.max_header));
                        }
                        at += p + 4;
                        self.state = State::Content;
                    }
                    None => {
                        let keep = 3.min(data.len() - at);
                        let consumed = data.len() - at - keep;
                        let len = len + consumed;
                        if len > self.max_header {
                            return Err(HeaderTooLarge(self.max_header));
                        }
                        self.state = State::Headers { len };
                        self.carry = data[data.len() - keep..].to_vec();
                        return Ok(());
                    }
                },
            }
        }
    }
}

/// `request` with its body watched by a [`PartHeaderScanner`], and the flag
/// the scanner sets when it fails the body; a request that is not multipart
/// (or names no boundary) passes unchanged, for the extractor to refuse.
pub(crate) fn guard(request: Request, max_header: usize) -> (Request, Arc<AtomicBool>) {
    let tripped = Arc::new(AtomicBool::new(false));
    let boundary = request
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .and_then(|ct| multer::parse_boundary(ct).ok());
    let Some(boundary) = boundary else {
        return (request, tripped);
    };
    let mut scanner = PartHeaderScanner::new(&boundary, max_header);
    let flag = Arc::clone(&tripped);
    let request = request.map(|body| {
        let stream = body.into_data_stream().map(move |chunk| {
            let chunk: Bytes = chunk?;
            if let Err(e) = scanner.feed(&chunk) {
                flag.store(true, Ordering::Relaxed);
                return Err(axum::Error::new(e));
            }
            Ok::<_, axum::Error>(chunk)
        });
        Body::from_stream(stream)
    });
    (request, tripped)
}

/// The 400 for a body the guard failed.
pub(crate) fn header_too_large(max_header: usize) -> AppError {
    AppError::client(
        axum::http::StatusCode::BAD_REQUEST,
        "part-header-too-large",
        "Part header too large",
        format!("a multipart part's header block is longer than {max_header} bytes"),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn body(header_len: usize) -> Vec<u8> {
        let mut b = b"--XYZ\r\nContent-Disposition: form-data; name=\"file\"".to_vec();
        b.extend(std::iter::repeat_n(b'a', header_len));
        b.extend_from_slice(b"\r\n\r\npayload with --XY in it\r\n--XYZ\r\n");
        b.extend_from_slice(
            b"Content-Disposition: form-data; name=\"modality\"\r\n\r\nCT\r\n--XYZ--\r\nepilogue",
        );
        b
    }

    /// Feeds `b` in chunks of `size`; the first error, if any.
    fn scan(b: &[u8], size: usize, max: usize) -> Result<(), HeaderTooLarge> {
        let mut s = PartHeaderScanner::new("XYZ", max);
        for c in b.chunks(size) {
            s.feed(c)?;
        }
        Ok(())
    }

    #[test]
    fn ordinary_bodies_pass_in_any_chunking() {
        let b = body(0);
        for size in [1, 2, 3, 5, 7, 64, b.len()] {
            scan(&b, size, 100).unwrap_or_else(|e| panic!("chunk {size}: {e}"));
        }
    }

    #[test]
    fn a_header_block_past_the_cap_fails_in_any_chunking() {
        // the first part's header block is 45 + n bytes
        let b = body(100);
        for size in [1, 3, 64, b.len()] {
            assert!(scan(&b, size, 100).is_err(), "chunk {size}");
            scan(&b, size, 200).unwrap();
        }
    }

    #[test]
    fn an_endless_header_without_crlfcrlf_fails_without_buffering_it() {
        let mut s = PartHeaderScanner::new("XYZ", 1000);
        s.feed(b"--XYZ\r\nX-A: ").unwrap();
        let junk = vec![b'x'; 600];
        s.feed(&junk).unwrap();
        assert!(s.feed(&junk).is_err());
        assert!(s.carry.len() <= 3);
    }
}
