//! `report.html`: one self-contained page (pictures inline as base64 PNG, no
//! external resources) with the job's pictures, metrics, stage timings,
//! model versions and parameters. Built from a typed [`Report`]; every text is
//! HTML-escaped. The report carries no patient identifiers: it has no field
//! for them.

use super::polar_map::SegmentUptake;
use base64::Engine as _;
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;

/// A picture shown in the report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Figure {
    /// Heading.
    pub title: String,
    /// One-line explanation under the picture.
    pub caption: String,
    /// PNG bytes.
    #[serde(skip)]
    pub png: Vec<u8>,
}

/// One quality or accuracy figure.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Measurement {
    /// Name (e.g. `MPE`, `residual surface distance`).
    pub name: String,
    /// Value.
    pub value: f64,
    /// Unit (`mm`, `°`, `%`, or empty).
    pub unit: String,
    /// What it is measured against (e.g. `phantom truth`, `no ground truth`).
    pub note: String,
}

/// Wall time of one pipeline stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageTiming {
    /// Stage name.
    pub stage: String,
    /// Seconds.
    pub seconds: f64,
}

/// A model or component version used by the job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct ModelVersion {
    /// Model name (e.g. `cta-lv-rv-unet`).
    pub name: String,
    /// Version string.
    pub version: String,
    /// SHA-256 of the model file, when it is a file.
    pub sha256: Option<String>,
}

/// Everything `report.html` shows.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Report {
    /// Page title.
    pub title: String,
    /// Job id.
    pub job_id: String,
    /// When the report was generated (RFC 3339).
    pub generated_at: String,
    /// Fine method whose result is shown.
    pub method: String,
    /// Pictures, in order.
    pub figures: Vec<Figure>,
    /// Metrics, in order.
    pub metrics: Vec<Measurement>,
    /// Stage timings, in pipeline order.
    pub stage_timings: Vec<StageTiming>,
    /// Models and their versions.
    pub models: Vec<ModelVersion>,
    /// The AHA segments, when a polar map was computed.
    pub segments: Vec<SegmentUptake>,
    /// The job's parameters as submitted.
    pub parameters: serde_json::Value,
    /// Free-text remarks (fallbacks taken, warnings).
    pub notes: Vec<String>,
    /// The QA verdict, shown first; `None` where there is none (`scanner`, `manual`).
    pub review: Option<ReviewBanner>,
}

/// The QA verdict as `report.html` shows it, above everything else.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ReviewBanner {
    /// Whether a person should check the registration before use.
    pub needs_review: bool,
    /// Why, in words.
    pub reasons: Vec<String>,
    /// The signals, as (name, value) rows.
    pub signals: Vec<(String, String)>,
}

/// Escapes text for HTML element content and attribute values.
pub fn escape(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for ch in text.chars() {
        match ch {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

fn number(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.3}")
    } else {
        "—".into()
    }
}

const STYLE: &str = "body{font-family:system-ui,sans-serif;margin:2em;color:#222}\
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 8px;text-align:left}\
th{background:#f3f3f3}figure{display:inline-block;margin:1em 1em 1em 0}img{max-width:100%}\
figcaption{font-size:90%;color:#555}pre{background:#f7f7f7;padding:1em;overflow:auto}";

impl Report {
    /// Renders the page.
    pub fn to_html(&self) -> String {
        let mut h = String::new();
        let _ = write!(
            h,
            "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{}</title><style>{STYLE}</style></head><body>\n",
            escape(&self.title)
        );
        let _ = write!(
            h,
            "<h1>{}</h1>\n<p>Job <code>{}</code> · method <b>{}</b> · generated {}</p>\n",
            escape(&self.title),
            escape(&self.job_id),
            escape(&self.method),
            escape(&self.generated_at)
        );
        if let Some(r) = &self.review {
            let (colour, verdict) = if r.needs_review {
                ("#fde2e1;border:3px solid #c0392b", "NEEDS REVIEW: check the registration before reading territories off the fusion")
            } else {
                ("#e3f6e5;border:2px solid #2e7d32", "No QA flag raised")
            };
            let _ = writeln!(
                h,
                "<div id=\"review\" style=\"background:{colour};padding:1em;margin:1em 0\"><h2>Registration QA: {}</h2>",
                escape(verdict)
            );
            if !r.reasons.is_empty() {
                h.push_str("<ul>\n");
                for reason in &r.reasons {
                    let _ = writeln!(h, "<li><b>{}</b></li>", escape(reason));
                }
                h.push_str("</ul>\n");
            }
            if !r.signals.is_empty() {
                h.push_str("<table><tr><th>Signal</th><th>Value</th></tr>\n");
                for (name, value) in &r.signals {
                    let _ = writeln!(
                        h,
                        "<tr><td>{}</td><td>{}</td></tr>",
                        escape(name),
                        escape(value)
                    );
                }
                h.push_str("</table>\n");
            }
            h.push_str("</div>\n");
        }
        if !self.figures.is_empty() {
            h.push_str("<h2>Pictures</h2>\n");
            for f in &self.figures {
                let _ = writeln!(
                    h,
                    "<figure><h3>{}</h3><img alt=\"{}\" src=\"data:image/png;base64,{}\"><figcaption>{}</figcaption></figure>",
                    escape(&f.title),
                    escape(&f.title),
                    base64::engine::general_purpose::STANDARD.encode(&f.png),
                    escape(&f.caption)
                );
            }
        }
        if !self.metrics.is_empty() {
            h.push_str("<h2>Metrics</h2>\n<table><tr><th>Metric</th><th>Value</th><th>Unit</th><th>Reference</th></tr>\n");
            for m in &self.metrics {
                let _ = writeln!(
                    h,
                    "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
                    escape(&m.name),
                    number(m.value),
                    escape(&m.unit),
                    escape(&m.note)
                );
            }
            h.push_str("</table>\n");
        }
        if !self.segments.is_empty() {
            h.push_str("<h2>AHA segments</h2>\n<table><tr><th>#</th><th>Segment</th><th>Territory</th><th>Mean uptake</th><th>% of max</th></tr>\n");
            for s in &self.segments {
                let territory = serde_json::to_value(s.territory)
                    .ok()
                    .and_then(|v| v.as_str().map(str::to_string))
                    .unwrap_or_default();
                let _ = writeln!(
                    h,
                    "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
                    s.id,
                    escape(&s.name),
                    escape(&territory),
                    s.mean_uptake.map(number).unwrap_or_else(|| "—".into()),
                    s.percent_of_max
                        .map(|p| format!("{p:.0}"))
                        .unwrap_or_else(|| "—".into())
                );
            }
            h.push_str("</table>\n");
        }
        if !self.stage_timings.is_empty() {
            h.push_str("<h2>Stage timings</h2>\n<table><tr><th>Stage</th><th>Seconds</th></tr>\n");
            let mut total = 0.0;
            for t in &self.stage_timings {
                total += t.seconds;
                let _ = writeln!(
                    h,
                    "<tr><td>{}</td><td>{}</td></tr>",
                    escape(&t.stage),
                    number(t.seconds)
                );
            }
            let _ = writeln!(
                h,
                "<tr><th>total</th><th>{}</th></tr></table>",
                number(total)
            );
        }
        if !self.models.is_empty() {
            h.push_str(
                "<h2>Models</h2>\n<table><tr><th>Model</th><th>Version</th><th>SHA-256</th></tr>\n",
            );
            for m in &self.models {
                let _ = writeln!(
                    h,
                    "<tr><td>{}</td><td>{}</td><td><code>{}</code></td></tr>",
                    escape(&m.name),
                    escape(&m.version),
                    escape(m.sha256.as_deref().unwrap_or("—"))
                );
            }
            h.push_str("</table>\n");
        }
        if !self.notes.is_empty() {
            h.push_str("<h2>Notes</h2>\n<ul>\n");
            for n in &self.notes {
                let _ = writeln!(h, "<li>{}</li>", escape(n));
            }
            h.push_str("</ul>\n");
        }
        let params = serde_json::to_string_pretty(&self.parameters).unwrap_or_default();
        let _ = write!(
            h,
            "<h2>Parameters</h2>\n<pre>{}</pre>\n</body></html>\n",
            escape(&params)
        );
        h
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report() -> Report {
        Report {
            title: "cardiofuse fusion report".into(),
            job_id: "0193-abc".into(),
            generated_at: "2026-12-13T01:00:00Z".into(),
            method: "<script>alert(1)</script>".into(),
            figures: vec![Figure {
                title: "Fused preview".into(),
                caption: "CTA grey, SPECT hot".into(),
                png: vec![0x89, b'P', b'N', b'G', 1, 2, 3],
            }],
            metrics: vec![Measurement {
                name: "MPE".into(),
                value: 1.23456,
                unit: "mm".into(),
                note: "phantom truth".into(),
            }],
            stage_timings: vec![
                StageTiming {
                    stage: "segment".into(),
                    seconds: 1.5,
                },
                StageTiming {
                    stage: "fuse".into(),
                    seconds: 2.0,
                },
            ],
            models: vec![ModelVersion {
                name: "cta-unet".into(),
                version: "1".into(),
                sha256: Some("ab".repeat(32)),
            }],
            segments: vec![],
            parameters: serde_json::json!({"beta": 2.0, "note": "a<b"}),
            notes: vec!["coarse stage fell back to PCA".into()],
            review: None,
        }
    }

    /// The QA verdict comes before the pictures, with its reasons escaped.
    #[test]
    fn a_flagged_job_shows_its_review_banner_first() {
        let mut r = report();
        assert!(!r.to_html().contains("id=\"review\""));
        r.review = Some(ReviewBanner {
            needs_review: true,
            reasons: vec!["roll <off> peak".into()],
            signals: vec![("roll best offset".into(), "20°".into())],
        });
        let html = r.to_html();
        let banner = html.find("id=\"review\"").unwrap();
        assert!(banner < html.find("<h2>Pictures</h2>").unwrap());
        assert!(html.contains("NEEDS REVIEW") && html.contains("roll &lt;off&gt; peak"));
        r.review = Some(ReviewBanner::default());
        assert!(r.to_html().contains("No QA flag raised"));
    }

    #[test]
    fn report_inlines_pictures_and_escapes_every_text() {
        let html = report().to_html();
        assert!(html.starts_with("<!DOCTYPE html>"));
        let b64 =
            base64::engine::general_purpose::STANDARD.encode([0x89, b'P', b'N', b'G', 1, 2, 3]);
        assert!(html.contains(&format!("src=\"data:image/png;base64,{b64}\"")));
        assert!(!html.contains("<script>"));
        assert!(html.contains("&lt;script&gt;"));
        assert!(html.contains("a&lt;b"));
        assert!(html.contains("<td>1.235</td>"));
        assert!(
            html.contains("<th>3.500</th>"),
            "total of the stage timings"
        );
        // self-contained: nothing fetched from elsewhere
        assert!(!html.contains("http://") && !html.contains("https://"));
    }
}
