//! A running cap on the bytes one study load may read into memory.

use std::io::Read;

use super::error::ImagingError;

/// Counts the bytes read (after decompression) over all inputs of one study,
/// so that no sequence of inputs (a zip bomb, thousands of files) can exceed
/// [`LoadOptions::max_decompressed_bytes`](super::LoadOptions::max_decompressed_bytes).
#[derive(Debug)]
pub(crate) struct ByteBudget {
    limit: u64,
    used: u64,
}

impl ByteBudget {
    pub(crate) fn new(limit: u64) -> Self {
        ByteBudget { limit, used: 0 }
    }

    pub(crate) fn limit(&self) -> u64 {
        self.limit
    }

    pub(crate) fn remaining(&self) -> u64 {
        self.limit - self.used
    }

    /// Charges `bytes` held in memory by other means (an inflated data set).
    ///
    /// # Errors
    /// [`ImagingError::TooLarge`] when they do not fit what remains.
    pub(crate) fn charge(&mut self, bytes: u64, what: &str) -> Result<(), ImagingError> {
        if bytes > self.remaining() {
            return Err(ImagingError::too_large(format!(
                "{what} takes the study past the limit of {} bytes read",
                self.limit
            )));
        }
        self.used += bytes;
        Ok(())
    }

    /// Reads `source` to its end, failing as soon as the budget is exceeded
    /// (reading stops one byte past the remaining budget, whatever the source
    /// declares). `size_hint` (untrusted) only sizes the first allocation.
    /// `decoded`: the source is a decompressing stream, so its read errors are
    /// the client's (corrupt data), not the server's.
    pub(crate) fn read_all<R: Read>(
        &mut self,
        source: R,
        what: &str,
        size_hint: u64,
        decoded: bool,
    ) -> Result<Vec<u8>, ImagingError> {
        let remaining = self.remaining();
        let mut buf = Vec::new();
        buf.try_reserve_exact(size_hint.min(remaining) as usize)
            .map_err(|_| ImagingError::too_large(format!("cannot reserve memory for {what}")))?;
        source
            .take(remaining.saturating_add(1))
            .read_to_end(&mut buf)
            .map_err(|e| {
                if decoded {
                    ImagingError::from_stream(e, &format!("corrupt compressed data in {what}"))
                } else {
                    ImagingError::Io(e)
                }
            })?;
        if buf.len() as u64 > remaining {
            return Err(ImagingError::too_large(format!(
                "{what} takes the study past the limit of {} bytes read",
                self.limit
            )));
        }
        self.used += buf.len() as u64;
        Ok(buf)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_within_the_budget_and_stops_past_it() {
        let mut b = ByteBudget::new(10);
        assert_eq!(b.read_all(&[1u8; 6][..], "a", 6, false).unwrap().len(), 6);
        assert_eq!(b.remaining(), 4);
        let err = b.read_all(&[1u8; 5][..], "b", 0, false).unwrap_err();
        assert!(err.to_string().contains("limit of 10 bytes"), "{err}");
        assert_eq!(
            b.read_all(&[1u8; 4][..], "c", u64::MAX, false)
                .unwrap()
                .len(),
            4
        );
    }

    #[test]
    fn charges_count_against_the_same_budget_as_reads() {
        let mut b = ByteBudget::new(10);
        b.charge(6, "inflated").unwrap();
        assert!(b.charge(5, "more").is_err());
        assert!(b.read_all(&[1u8; 5][..], "c", 5, false).is_err());
        b.charge(4, "rest").unwrap();
        assert_eq!(b.remaining(), 0);
    }

    #[test]
    fn an_endless_stream_stops_one_byte_past_the_budget() {
        let mut b = ByteBudget::new(1 << 20);
        let err = b
            .read_all(std::io::repeat(0), "endless", 0, true)
            .unwrap_err();
        assert_eq!(err.status_class(), crate::imaging::ErrorClass::TooLarge);
    }
}
