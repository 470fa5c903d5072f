//! Element helpers shared by the result writers.

use dicom_core::value::{DataSetSequence, PrimitiveValue};
use dicom_core::{DataElement, Tag, VR};
use dicom_object::InMemDicomObject;

/// A text element (dicom-rs pads it to even length on writing).
pub(super) fn put(o: &mut InMemDicomObject, tag: Tag, vr: VR, value: &str) {
    o.put(DataElement::new(tag, vr, PrimitiveValue::from(value)));
}

/// A multi-valued text element.
pub(super) fn put_strs(o: &mut InMemDicomObject, tag: Tag, vr: VR, values: &[&str]) {
    o.put(DataElement::new(
        tag,
        vr,
        PrimitiveValue::Strs(values.iter().map(|s| s.to_string()).collect()),
    ));
}

/// A Decimal String element with as many values as given.
pub(super) fn put_ds(o: &mut InMemDicomObject, tag: Tag, values: &[f64]) {
    o.put(DataElement::new(
        tag,
        VR::DS,
        PrimitiveValue::Strs(values.iter().map(|&v| ds(v)).collect()),
    ));
}

/// One US value.
pub(super) fn put_us(o: &mut InMemDicomObject, tag: Tag, value: u16) {
    o.put(DataElement::new(tag, VR::US, PrimitiveValue::from(value)));
}

/// A sequence of items.
pub(super) fn put_seq(o: &mut InMemDicomObject, tag: Tag, items: Vec<InMemDicomObject>) {
    o.put(DataElement::new(tag, VR::SQ, DataSetSequence::from(items)));
}

/// A Decimal String value: the shortest fixed-point text of at most 16
/// characters (DICOM's limit) that holds `v`, else scientific notation.
pub(super) fn ds(v: f64) -> String {
    for precision in (0..=14).rev() {
        let s = format!("{v:.precision$}");
        let s = if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.').to_string()
        } else {
            s
        };
        if s.len() <= 16 {
            return if s == "-0" { "0".into() } else { s };
        }
    }
    // |v| ≥ 1e15 or so: keep 9 significant digits
    format!("{v:.8e}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decimal_strings_fit_sixteen_characters_and_keep_precision() {
        for v in [
            0.0,
            -0.0,
            1.0,
            0.123_456_789_012_345_7,
            -123.456789012345,
            1e-9,
            98765.4321987,
            -0.999999999999,
            3.0e17,
        ] {
            let s = ds(v);
            assert!(s.len() <= 16, "{s}");
            let back: f64 = s.parse().unwrap();
            // 16 characters keep about 14 significant digits below 1000
            let tol = if v.abs() < 1e3 { 1e-11 } else { 1e-8 * v.abs() };
            assert!((back - v).abs() <= tol, "{v} -> {s}");
        }
    }
}
