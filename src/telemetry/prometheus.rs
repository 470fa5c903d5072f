//! A small Prometheus text-format registry: labelled counters and histograms.
//!
//! Kept in-process (no exporter crate) because the service needs only two
//! families of its own; gauges such as jobs by state are read from the
//! database at scrape time and appended by the `/metrics` handler.

use crate::pipeline::qa::ReviewReason;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::sync::Mutex;

/// Upper bounds (s) of the stage duration histogram buckets.
pub const STAGE_SECONDS_BUCKETS: [f64; 12] = [
    0.01, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 300.0,
];

#[derive(Debug, Default, Clone)]
struct Histogram {
    counts: Vec<u64>,
    sum: f64,
    count: u64,
}

/// Process-wide metrics shared by the HTTP layer and the job workers.
#[derive(Debug, Default)]
pub struct Registry {
    http_requests: Mutex<BTreeMap<(String, String, u16), u64>>,
    stage_seconds: Mutex<BTreeMap<String, Histogram>>,
    job_outcomes: Mutex<BTreeMap<String, u64>>,
    /// Succeeded automatic jobs by verdict, and flagged ones by reason
    /// (indexed by [`ReviewReason::ALL`]: a closed label set).
    reviews: Mutex<ReviewCounts>,
}

#[derive(Debug, Default)]
struct ReviewCounts {
    assessed: u64,
    flagged: u64,
    by_reason: [u64; ReviewReason::ALL.len()],
}

/// Escapes a label value for the text format.
fn label(value: &str) -> String {
    value
        .replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

impl Registry {
    /// Counts one HTTP response; `route` is the matched path template, never the raw URI.
    pub fn observe_http(&self, method: &str, route: &str, status: u16) {
        let mut m = self.http_requests.lock().unwrap_or_else(|e| e.into_inner());
        *m.entry((method.to_owned(), route.to_owned(), status))
            .or_insert(0) += 1;
    }

    /// Records one pipeline stage's wall time.
    pub fn observe_stage(&self, stage: &str, seconds: f64) {
        let mut m = self.stage_seconds.lock().unwrap_or_else(|e| e.into_inner());
        let h = m.entry(stage.to_owned()).or_insert_with(|| Histogram {
            counts: vec![0; STAGE_SECONDS_BUCKETS.len()],
            ..Histogram::default()
        });
        for (bound, c) in STAGE_SECONDS_BUCKETS.iter().zip(h.counts.iter_mut()) {
            if seconds <= *bound {
                *c += 1;
            }
        }
        h.sum += seconds;
        h.count += 1;
    }

    /// Counts a job attempt's outcome (`succeeded`, `failed`, `retried`, `cancelled`, `released`).
    pub fn observe_job_outcome(&self, outcome: &str) {
        let mut m = self.job_outcomes.lock().unwrap_or_else(|e| e.into_inner());
        *m.entry(outcome.to_owned()).or_insert(0) += 1;
    }

    /// Counts one succeeded automatic job's QA verdict: flagged when
    /// `reasons` is not empty, once under each reason.
    pub fn observe_review(&self, reasons: &[ReviewReason]) {
        let mut r = self.reviews.lock().unwrap_or_else(|e| e.into_inner());
        r.assessed += 1;
        if !reasons.is_empty() {
            r.flagged += 1;
        }
        for reason in reasons {
            if let Some(i) = ReviewReason::ALL.iter().position(|x| x == reason) {
                r.by_reason[i] += 1;
            }
        }
    }

    /// The registry's families in Prometheus text exposition format 0.0.4.
    pub fn render(&self) -> String {
        let mut out = String::new();
        out.push_str("# HELP cardiofuse_http_requests_total HTTP responses by method, route template and status.\n");
        out.push_str("# TYPE cardiofuse_http_requests_total counter\n");
        for ((method, route, status), n) in self
            .http_requests
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .iter()
        {
            let _ = writeln!(
                out,
                "cardiofuse_http_requests_total{{method=\"{}\",route=\"{}\",status=\"{status}\"}} {n}",
                label(method),
                label(route)
            );
        }
        out.push_str("# HELP cardiofuse_stage_duration_seconds Wall time of pipeline stages.\n");
        out.push_str("# TYPE cardiofuse_stage_duration_seconds histogram\n");
        for (stage, h) in self
            .stage_seconds
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .iter()
        {
            let stage = label(stage);
            for (bound, c) in STAGE_SECONDS_BUCKETS.iter().zip(&h.counts) {
                let _ = writeln!(
                    out,
                    "cardiofuse_stage_duration_seconds_bucket{{stage=\"{stage}\",le=\"{bound}\"}} {c}"
                );
            }
            let _ = writeln!(
                out,
                "cardiofuse_stage_duration_seconds_bucket{{stage=\"{stage}\",le=\"+Inf\"}} {}",
                h.count
            );
            let _ = writeln!(
                out,
                "cardiofuse_stage_duration_seconds_sum{{stage=\"{stage}\"}} {}",
                h.sum
            );
            let _ = writeln!(
                out,
                "cardiofuse_stage_duration_seconds_count{{stage=\"{stage}\"}} {}",
                h.count
            );
        }
        out.push_str("# HELP cardiofuse_job_attempts_total Job attempts by outcome.\n");
        out.push_str("# TYPE cardiofuse_job_attempts_total counter\n");
        for (outcome, n) in self
            .job_outcomes
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .iter()
        {
            let _ = writeln!(
                out,
                "cardiofuse_job_attempts_total{{outcome=\"{}\"}} {n}",
                label(outcome)
            );
        }
        let r = self.reviews.lock().unwrap_or_else(|e| e.into_inner());
        out.push_str(
            "# HELP cardiofuse_jobs_assessed_total Succeeded automatic jobs by QA verdict.\n",
        );
        out.push_str("# TYPE cardiofuse_jobs_assessed_total counter\n");
        let _ = writeln!(
            out,
            "cardiofuse_jobs_assessed_total{{needs_review=\"true\"}} {}",
            r.flagged
        );
        let _ = writeln!(
            out,
            "cardiofuse_jobs_assessed_total{{needs_review=\"false\"}} {}",
            r.assessed - r.flagged
        );
        out.push_str("# HELP cardiofuse_jobs_flagged_total Jobs flagged for review, by reason (a job can have several).\n");
        out.push_str("# TYPE cardiofuse_jobs_flagged_total counter\n");
        for (reason, n) in ReviewReason::ALL.iter().zip(r.by_reason) {
            let _ = writeln!(
                out,
                "cardiofuse_jobs_flagged_total{{reason=\"{}\"}} {n}",
                reason.name()
            );
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_buckets_are_cumulative_and_count_every_observation() {
        let r = Registry::default();
        r.observe_stage("resample", 0.07);
        r.observe_stage("resample", 3.0);
        r.observe_stage("resample", 1000.0);
        let text = r.render();
        assert!(text.contains("stage=\"resample\",le=\"0.05\"} 0"));
        assert!(text.contains("stage=\"resample\",le=\"0.1\"} 1"));
        assert!(text.contains("stage=\"resample\",le=\"5\"} 2"));
        assert!(text.contains("stage=\"resample\",le=\"+Inf\"} 3"));
        assert!(text.contains("cardiofuse_stage_duration_seconds_count{stage=\"resample\"} 3"));
    }

    /// Every reason is always exposed (a closed label set, zero until seen).
    #[test]
    fn flagged_jobs_are_counted_by_reason_over_a_closed_label_set() {
        let r = Registry::default();
        let text = r.render();
        for reason in ReviewReason::ALL {
            assert!(text.contains(&format!(
                "cardiofuse_jobs_flagged_total{{reason=\"{}\"}} 0",
                reason.name()
            )));
        }
        r.observe_review(&[ReviewReason::RollOffPeak, ReviewReason::RollAmbiguous]);
        r.observe_review(&[ReviewReason::RollOffPeak]);
        r.observe_review(&[]);
        let text = r.render();
        assert!(text.contains("cardiofuse_jobs_flagged_total{reason=\"roll_off_peak\"} 2"));
        assert!(text.contains("cardiofuse_jobs_flagged_total{reason=\"roll_ambiguous\"} 1"));
        assert!(text.contains("cardiofuse_jobs_assessed_total{needs_review=\"true\"} 2"));
        assert!(text.contains("cardiofuse_jobs_assessed_total{needs_review=\"false\"} 1"));
    }

    #[test]
    fn http_counter_labels_are_escaped() {
        let r = Registry::default();
        r.observe_http("GET", "/a\"b", 200);
        r.observe_http("GET", "/a\"b", 200);
        assert!(r.render().contains("route=\"/a\\\"b\",status=\"200\"} 2"));
    }
}
