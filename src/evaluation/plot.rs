//! Box plots (PNG) of one metric: methods on x, one panel with the coarse
//! stage and one without, each with its own value axis. Drawn on
//! [`Canvas`](crate::fusion::canvas::Canvas) with a 5×7 upper-case font.

use super::results::{ResultRow, Score};
use super::stats::BoxStats;
use super::tables::{display_name, methods_in, values};
use super::EvaluationError;
use crate::fusion::canvas::{Canvas, Rgb, BLACK, WHITE};

/// 5×7 glyphs, one `u8` per row, bit 4 = left column. Lower case draws as upper case.
fn glyph(ch: char) -> Option<[u8; 7]> {
    let rows = |s: [&str; 7]| {
        let mut g = [0u8; 7];
        for (r, bits) in s.iter().enumerate() {
            g[r] = u8::from_str_radix(bits, 2).unwrap_or(0);
        }
        g
    };
    Some(rows(match ch.to_ascii_uppercase() {
        'A' => [
            "01110", "10001", "10001", "11111", "10001", "10001", "10001",
        ],
        'B' => [
            "11110", "10001", "10001", "11110", "10001", "10001", "11110",
        ],
        'C' => [
            "01110", "10001", "10000", "10000", "10000", "10001", "01110",
        ],
        'D' => [
            "11100", "10010", "10001", "10001", "10001", "10010", "11100",
        ],
        'E' => [
            "11111", "10000", "10000", "11110", "10000", "10000", "11111",
        ],
        'F' => [
            "11111", "10000", "10000", "11110", "10000", "10000", "10000",
        ],
        'G' => [
            "01110", "10001", "10000", "10111", "10001", "10001", "01111",
        ],
        'H' => [
            "10001", "10001", "10001", "11111", "10001", "10001", "10001",
        ],
        'I' => [
            "01110", "00100", "00100", "00100", "00100", "00100", "01110",
        ],
        'J' => [
            "00111", "00010", "00010", "00010", "00010", "10010", "01100",
        ],
        'K' => [
            "10001", "10010", "10100", "11000", "10100", "10010", "10001",
        ],
        'L' => [
            "10000", "10000", "10000", "10000", "10000", "10000", "11111",
        ],
        'M' => [
            "10001", "11011", "10101", "10101", "10001", "10001", "10001",
        ],
        'N' => [
            "10001", "10001", "11001", "10101", "10011", "10001", "10001",
        ],
        'O' => [
            "01110", "10001", "10001", "10001", "10001", "10001", "01110",
        ],
        'P' => [
            "11110", "10001", "10001", "11110", "10000", "10000", "10000",
        ],
        'Q' => [
            "01110", "10001", "10001", "10001", "10101", "10010", "01101",
        ],
        'R' => [
            "11110", "10001", "10001", "11110", "10100", "10010", "10001",
        ],
        'S' => [
            "01111", "10000", "10000", "01110", "00001", "00001", "11110",
        ],
        'T' => [
            "11111", "00100", "00100", "00100", "00100", "00100", "00100",
        ],
        'U' => [
            "10001", "10001", "10001", "10001", "10001", "10001", "01110",
        ],
        'V' => [
            "10001", "10001", "10001", "10001", "10001", "01010", "00100",
        ],
        'W' => [
            "10001", "10001", "10001", "10101", "10101", "10101", "01010",
        ],
        'X' => [
            "10001", "10001", "01010", "00100", "01010", "10001", "10001",
        ],
        'Y' => [
            "10001", "10001", "10001", "01010", "00100", "00100", "00100",
        ],
        'Z' => [
            "11111", "00001", "00010", "00100", "01000", "10000", "11111",
        ],
        '0' => [
            "01110", "10001", "10011", "10101", "11001", "10001", "01110",
        ],
        '1' => [
            "00100", "01100", "00100", "00100", "00100", "00100", "01110",
        ],
        '2' => [
            "01110", "10001", "00001", "00010", "00100", "01000", "11111",
        ],
        '3' => [
            "11111", "00010", "00100", "00010", "00001", "10001", "01110",
        ],
        '4' => [
            "00010", "00110", "01010", "10010", "11111", "00010", "00010",
        ],
        '5' => [
            "11111", "10000", "11110", "00001", "00001", "10001", "01110",
        ],
        '6' => [
            "00110", "01000", "10000", "11110", "10001", "10001", "01110",
        ],
        '7' => [
            "11111", "00001", "00010", "00100", "01000", "01000", "01000",
        ],
        '8' => [
            "01110", "10001", "10001", "01110", "10001", "10001", "01110",
        ],
        '9' => [
            "01110", "10001", "10001", "01111", "00001", "00010", "01100",
        ],
        '.' => [
            "00000", "00000", "00000", "00000", "00000", "01100", "01100",
        ],
        '-' => [
            "00000", "00000", "00000", "11111", "00000", "00000", "00000",
        ],
        '+' => [
            "00000", "00100", "00100", "11111", "00100", "00100", "00000",
        ],
        '(' => [
            "00010", "00100", "01000", "01000", "01000", "00100", "00010",
        ],
        ')' => [
            "01000", "00100", "00010", "00010", "00010", "00100", "01000",
        ],
        '/' => [
            "00000", "00001", "00010", "00100", "01000", "10000", "00000",
        ],
        '_' => [
            "00000", "00000", "00000", "00000", "00000", "00000", "11111",
        ],
        ':' => [
            "00000", "01100", "01100", "00000", "01100", "01100", "00000",
        ],
        '%' => [
            "11000", "11001", "00010", "00100", "01000", "10011", "00011",
        ],
        _ => return None,
    }))
}

/// Draws `text` with its top-left corner at `(x, y)`, each font pixel `scale` wide.
pub fn draw_text(canvas: &mut Canvas, x: i64, y: i64, text: &str, scale: i64, colour: Rgb) {
    for (n, ch) in text.chars().enumerate() {
        let Some(rows) = glyph(ch) else { continue };
        let ox = x + n as i64 * 6 * scale;
        for (r, bits) in rows.iter().enumerate() {
            for c in 0..5 {
                if bits & (16 >> c) != 0 {
                    canvas.fill_rect(ox + c * scale, y + r as i64 * scale, scale, scale, colour);
                }
            }
        }
    }
}

/// Width in pixels of `text` drawn by [`draw_text`] at `scale`.
pub fn text_width(text: &str, scale: i64) -> i64 {
    (text.chars().count() as i64 * 6 - 1).max(0) * scale
}

/// A value axis: `[low, high]` onto pixel rows `[bottom, top]`, with round ticks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ValueAxis {
    /// Value at the bottom.
    pub low: f64,
    /// Value at the top.
    pub high: f64,
    /// Tick step (1, 2 or 5 × 10ᵏ).
    pub step: f64,
}

impl ValueAxis {
    /// An axis from 0 (or the lowest value, if negative) to just above the
    /// highest value, with about five ticks.
    pub fn covering(lowest: f64, highest: f64) -> ValueAxis {
        let low = lowest.min(0.0);
        let span = (highest - low).max(1e-9);
        let raw = span / 5.0;
        let mag = 10f64.powf(raw.log10().floor());
        let step = [1.0, 2.0, 5.0, 10.0]
            .into_iter()
            .map(|m| m * mag)
            .find(|s| *s >= raw)
            .unwrap_or(10.0 * mag);
        let low = (low / step).floor() * step;
        let high = (highest / step).ceil() * step;
        ValueAxis {
            low,
            high: if high > low { high } else { low + step },
            step,
        }
    }

    /// Pixel row of `v` for a plot spanning rows `top..=bottom`.
    pub fn row(&self, v: f64, top: i64, bottom: i64) -> i64 {
        let t = ((v - self.low) / (self.high - self.low)).clamp(0.0, 1.0);
        bottom - (t * (bottom - top) as f64).round() as i64
    }

    /// Tick values from `low` to `high`.
    pub fn ticks(&self) -> Vec<f64> {
        let n = ((self.high - self.low) / self.step).round() as usize;
        (0..=n).map(|i| self.low + i as f64 * self.step).collect()
    }
}

fn tick_label(v: f64, step: f64) -> String {
    let decimals = if step >= 1.0 {
        0
    } else {
        (-step.log10().floor()) as usize
    };
    format!("{v:.decimals$}")
}

const COARSE_FILL: Rgb = [158, 202, 225];
const COARSE_EDGE: Rgb = [33, 102, 172];
const NO_COARSE_FILL: Rgb = [253, 208, 162];
const NO_COARSE_EDGE: Rgb = [217, 72, 1];
const GRID: Rgb = [225, 225, 225];

const MARGIN_LEFT: i64 = 90;
const MARGIN_RIGHT: i64 = 30;
const SLOT: i64 = 140;
const PANEL_HEIGHT: i64 = 280;
const PANEL_TOP_GAP: i64 = 40;
const LABEL_BAND: i64 = 40;
const TITLE_BAND: i64 = 50;

fn draw_box(
    canvas: &mut Canvas,
    cx: i64,
    b: &BoxStats,
    axis: &ValueAxis,
    top: i64,
    bottom: i64,
    (fill, edge): (Rgb, Rgb),
) {
    let half = 22;
    let y = |v: f64| axis.row(v, top, bottom);
    // whiskers with caps
    canvas.line(cx, y(b.whisker_low), cx, y(b.q1), edge);
    canvas.line(cx, y(b.q3), cx, y(b.whisker_high), edge);
    canvas.line(cx - 10, y(b.whisker_low), cx + 10, y(b.whisker_low), edge);
    canvas.line(cx - 10, y(b.whisker_high), cx + 10, y(b.whisker_high), edge);
    let (y3, y1) = (y(b.q3), y(b.q1));
    canvas.fill_rect(cx - half, y3, 2 * half + 1, (y1 - y3).max(1) + 1, fill);
    canvas.stroke_rect(cx - half, y3, 2 * half + 1, (y1 - y3).max(1) + 1, edge);
    let ym = y(b.median);
    canvas.fill_rect(cx - half, ym - 1, 2 * half + 1, 3, edge);
    // mean: a small cross
    let yc = y(b.mean);
    canvas.line(cx - 4, yc - 4, cx + 4, yc + 4, BLACK);
    canvas.line(cx - 4, yc + 4, cx + 4, yc - 4, BLACK);
    for &o in &b.outliers {
        canvas.stroke_rect(cx - 3, y(o) - 3, 7, 7, edge);
    }
}

/// Draws one panel (one coarse setting) with its top edge at `top`.
fn draw_panel(
    canvas: &mut Canvas,
    rows: &[ResultRow],
    methods: &[String],
    metric: Score,
    coarse: bool,
    top: i64,
) {
    let (fill, edge, title) = if coarse {
        (COARSE_FILL, COARSE_EDGE, "WITH COARSE REGISTRATION")
    } else {
        (
            NO_COARSE_FILL,
            NO_COARSE_EDGE,
            "WITHOUT COARSE REGISTRATION",
        )
    };
    let right = MARGIN_LEFT + SLOT * methods.len() as i64;
    let bottom = top + PANEL_HEIGHT;
    draw_text(canvas, MARGIN_LEFT, top - 20, title, 2, edge);
    let stats: Vec<Option<BoxStats>> = methods
        .iter()
        .map(|m| BoxStats::of(&values(rows, m, coarse, metric)))
        .collect();
    let present: Vec<&BoxStats> = stats.iter().flatten().collect();
    if present.is_empty() {
        canvas.stroke_rect(MARGIN_LEFT, top, right - MARGIN_LEFT, PANEL_HEIGHT, BLACK);
        draw_text(
            canvas,
            MARGIN_LEFT + 20,
            top + PANEL_HEIGHT / 2,
            "NO DATA",
            2,
            BLACK,
        );
        return;
    }
    let lowest = present
        .iter()
        .map(|b| {
            b.outliers
                .first()
                .copied()
                .unwrap_or(b.whisker_low)
                .min(b.whisker_low)
        })
        .fold(f64::INFINITY, f64::min);
    let highest = present
        .iter()
        .map(|b| {
            b.outliers
                .last()
                .copied()
                .unwrap_or(b.whisker_high)
                .max(b.whisker_high)
        })
        .fold(f64::NEG_INFINITY, f64::max);
    let axis = ValueAxis::covering(lowest, highest);
    for t in axis.ticks() {
        let y = axis.row(t, top, bottom);
        canvas.line(MARGIN_LEFT, y, right - 1, y, GRID);
        canvas.line(MARGIN_LEFT - 6, y, MARGIN_LEFT - 1, y, BLACK);
        let label = tick_label(t, axis.step);
        draw_text(
            canvas,
            MARGIN_LEFT - 10 - text_width(&label, 1),
            y - 3,
            &label,
            1,
            BLACK,
        );
    }
    canvas.stroke_rect(
        MARGIN_LEFT,
        top,
        right - MARGIN_LEFT,
        PANEL_HEIGHT + 1,
        BLACK,
    );
    for (i, (method, b)) in methods.iter().zip(&stats).enumerate() {
        let cx = MARGIN_LEFT + SLOT * i as i64 + SLOT / 2;
        if let Some(b) = b {
            draw_box(canvas, cx, b, &axis, top, bottom, (fill, edge));
        }
        let name = display_name(method);
        let n = b.as_ref().map_or(0, |b| b.n);
        draw_text(
            canvas,
            cx - text_width(&name, 2) / 2,
            bottom + 8,
            &name,
            2,
            BLACK,
        );
        let count = format!("N {n}");
        draw_text(
            canvas,
            cx - text_width(&count, 1) / 2,
            bottom + 26,
            &count,
            1,
            BLACK,
        );
    }
}

/// The box plot of `metric` as PNG bytes: methods on x (the paper's order),
/// the coarse panel above the no-coarse one; boxes span the quartiles, the bar
/// is the median, the cross the mean, whiskers reach the last value within
/// 1.5 IQR, squares are the values beyond.
///
/// # Errors
/// [`EvaluationError::Plot`] when `rows` holds no method or encoding fails.
pub fn box_plot_png(rows: &[ResultRow], metric: Score) -> Result<Vec<u8>, EvaluationError> {
    let methods = methods_in(rows);
    if methods.is_empty() {
        return Err(EvaluationError::Plot("no result rows to plot".into()));
    }
    let panels: Vec<bool> = [true, false]
        .into_iter()
        .filter(|c| rows.iter().any(|r| r.coarse == *c))
        .collect();
    let width = (MARGIN_LEFT + SLOT * methods.len() as i64 + MARGIN_RIGHT)
        .max(text_width(metric.plot_title(), 3) + 2 * MARGIN_RIGHT);
    let height =
        TITLE_BAND + panels.len() as i64 * (PANEL_TOP_GAP + PANEL_HEIGHT + LABEL_BAND) + 10;
    let mut canvas = Canvas::new(width as usize, height as usize, WHITE);
    draw_text(&mut canvas, MARGIN_RIGHT, 14, metric.plot_title(), 3, BLACK);
    for (i, &coarse) in panels.iter().enumerate() {
        let top =
            TITLE_BAND + PANEL_TOP_GAP + i as i64 * (PANEL_TOP_GAP + PANEL_HEIGHT + LABEL_BAND);
        draw_panel(&mut canvas, rows, &methods, metric, coarse, top);
    }
    canvas
        .to_png()
        .map_err(|e| EvaluationError::Plot(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::evaluation::results::tests::row;

    #[test]
    fn axis_ticks_are_round_and_cover_the_values() {
        let a = ValueAxis::covering(0.3, 13.2);
        // span/5 = 2.64 rounds up to a step of 5
        assert_eq!((a.low, a.high, a.step), (0.0, 15.0, 5.0));
        assert_eq!(a.ticks(), vec![0.0, 5.0, 10.0, 15.0]);
        let b = ValueAxis::covering(0.71, 0.93);
        assert!(b.step <= 0.2 && b.high >= 0.93 && b.low == 0.0);
        // rows: low at the bottom, high at the top, clamped outside
        assert_eq!(a.row(0.0, 10, 110), 110);
        assert_eq!(a.row(15.0, 10, 110), 10);
        assert_eq!(a.row(7.5, 10, 110), 60);
        assert_eq!(a.row(99.0, 10, 110), 10);
        assert_eq!(tick_label(0.25, 0.05), "0.25");
        assert_eq!(tick_label(20.0, 5.0), "20");
    }

    #[test]
    fn every_character_of_the_titles_and_names_has_a_glyph() {
        for m in Score::ALL {
            for ch in m.plot_title().chars().filter(|c| *c != ' ') {
                assert!(glyph(ch).is_some(), "{ch:?} in {}", m.plot_title());
            }
        }
        for name in [
            "ICP",
            "SICP",
            "CPD_Rigid",
            "CPD_Affine",
            "CluReg",
            "FFD",
            "BCPD++",
            "N 60",
        ] {
            for ch in name.chars().filter(|c| *c != ' ') {
                assert!(glyph(ch).is_some(), "{ch:?} in {name}");
            }
        }
    }

    #[test]
    fn box_plot_is_a_png_with_a_panel_per_setting() {
        let mut rows = Vec::new();
        for (i, ae) in [3.0, 5.0, 7.0, 40.0].into_iter().enumerate() {
            rows.push(row(&format!("c{i}"), "icp", true, ae));
            rows.push(row(&format!("c{i}"), "bcpd++", true, ae / 2.0));
            rows.push(row(&format!("c{i}"), "icp", false, ae * 10.0));
        }
        let png = box_plot_png(&rows, Score::Ae).unwrap();
        let decoder = png::Decoder::new(std::io::Cursor::new(png));
        let reader = decoder.read_info().unwrap();
        let info = reader.info();
        assert_eq!(info.width as i64, MARGIN_LEFT + 2 * SLOT + MARGIN_RIGHT);
        assert_eq!(
            info.height as i64,
            TITLE_BAND + 2 * (PANEL_TOP_GAP + PANEL_HEIGHT + LABEL_BAND) + 10
        );
        assert!(box_plot_png(&[], Score::Ae).is_err());
    }
}
