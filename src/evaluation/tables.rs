//! Mean ± sd per method × coarse setting, and `tables.md` laid out like the
//! paper's Table 1 (coarse, then fine) and Table 2 (fine only): one column per
//! method, one row per metric, the best mean of each row in bold.

use super::results::{ResultRow, Score};
use super::stats::MeanSd;
use std::fmt::Write as _;

/// The paper's column order; methods not listed follow in their API-name order.
pub const PAPER_ORDER: [&str; 8] = [
    "coarse",
    "icp",
    "sicp",
    "cpd-rigid",
    "cpd-affine",
    "clureg",
    "ffd",
    "bcpd++",
];

/// The paper's column heading of a method (`cpd-rigid` → `CPD_Rigid`).
pub fn display_name(method: &str) -> String {
    match method {
        "icp" => "ICP".into(),
        "sicp" => "SICP".into(),
        "cpd-rigid" => "CPD_Rigid".into(),
        "cpd-affine" => "CPD_Affine".into(),
        "clureg" => "CluReg".into(),
        "ffd" => "FFD".into(),
        "bcpd++" => "BCPD++".into(),
        "coarse" => "coarse only".into(),
        other => other.to_string(),
    }
}

/// The methods present in `rows`, in the paper's order.
pub fn methods_in(rows: &[ResultRow]) -> Vec<String> {
    let mut methods: Vec<String> = Vec::new();
    for r in rows {
        if !methods.contains(&r.method) {
            methods.push(r.method.clone());
        }
    }
    let rank = |m: &String| {
        PAPER_ORDER
            .iter()
            .position(|p| p == m)
            .unwrap_or(PAPER_ORDER.len())
    };
    methods.sort_by(|a, b| rank(a).cmp(&rank(b)).then_with(|| a.cmp(b)));
    methods
}

/// The values of `metric` over the rows of one method and setting.
pub fn values(rows: &[ResultRow], method: &str, coarse: bool, metric: Score) -> Vec<f64> {
    rows.iter()
        .filter(|r| r.method == method && r.coarse == coarse)
        .filter_map(|r| metric.of(r))
        .collect()
}

/// Mean ± sd of `metric` for one method and setting.
pub fn summary(rows: &[ResultRow], method: &str, coarse: bool, metric: Score) -> Option<MeanSd> {
    MeanSd::of(&values(rows, method, coarse, metric))
}

fn digits(metric: Score) -> usize {
    match metric {
        Score::Dice | Score::SegmentAgreement | Score::TerritoryAgreement => 3,
        Score::Time => 2,
        _ => 1,
    }
}

/// `mean ± sd` with the metric's digits; `—` when nothing was measured.
fn cell(s: Option<MeanSd>, metric: Score, bold: bool) -> String {
    match s {
        None => "—".into(),
        Some(s) => {
            let d = digits(metric);
            let text = format!("{:.d$} ± {:.d$}", s.mean, s.sd);
            if bold {
                format!("**{text}**")
            } else {
                text
            }
        }
    }
}

/// One table (one coarse setting) in Markdown.
pub fn table(rows: &[ResultRow], coarse: bool, title: &str) -> String {
    let methods = methods_in(rows);
    let mut out = format!("{title}\n\n|         |");
    for m in &methods {
        let _ = write!(out, " {} |", display_name(m));
    }
    out.push_str("\n|---------|");
    for _ in &methods {
        out.push_str("------|");
    }
    out.push('\n');
    for metric in Score::ALL {
        let stats: Vec<Option<MeanSd>> = methods
            .iter()
            .map(|m| summary(rows, m, coarse, metric))
            .collect();
        let best = stats.iter().flatten().map(|s| s.mean).reduce(|a, b| {
            if metric.higher_is_better() {
                a.max(b)
            } else {
                a.min(b)
            }
        });
        let _ = write!(out, "| {} |", metric.label());
        for s in &stats {
            // bold only where there is a choice to make
            let bold = metric != Score::Time
                && stats.iter().flatten().count() > 1
                && matches!((s, best), (Some(s), Some(b)) if s.mean == b);
            let _ = write!(out, " {} |", cell(*s, metric, bold));
        }
        out.push('\n');
    }
    let _ = write!(out, "| cases measured / failed |");
    for m in &methods {
        let of_method: Vec<&ResultRow> = rows
            .iter()
            .filter(|r| &r.method == m && r.coarse == coarse)
            .collect();
        // a row counts as failed when the paper's figures are missing (a
        // stage failed); a Dice that could not be computed is listed below
        let failed = of_method.iter().filter(|r| r.ae_deg.is_none()).count();
        let _ = write!(out, " {} / {} |", of_method.len() - failed, failed);
    }
    out.push('\n');
    out
}

/// Correspondence or voxel error (mm) above which a case counts as wrong.
pub const WRONG_MM: f64 = 5.0;

/// Segment or territory agreement below which a case counts as wrong.
pub const WRONG_AGREEMENT: f64 = 0.9;

/// `mean / median / p90 / max / n > 5 mm` of a millimetre figure over the
/// rows, a failed row (figure missing) counting as infinitely wrong: in the
/// count, the median, p90 and max (the mean is over the measured rows).
pub fn error_cell(rows: &[&ResultRow], metric: Score) -> String {
    let mut v: Vec<f64> = rows
        .iter()
        .map(|r| metric.of(r).unwrap_or(f64::INFINITY))
        .collect();
    if v.is_empty() {
        return "—".into();
    }
    v.sort_by(f64::total_cmp);
    let measured: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    let q = |p: f64| {
        let x = super::stats::quantile_sorted(&v, p).unwrap_or(f64::NAN);
        if x.is_finite() {
            format!("{x:.2}")
        } else {
            "∞".into()
        }
    };
    let mean = MeanSd::of(&measured).map_or("—".into(), |m| format!("{:.2}", m.mean));
    // NaN counts as wrong
    let wrong = v.iter().filter(|x| x.is_nan() || **x > WRONG_MM).count();
    format!("{mean} / {} / {} / {} / {wrong}", q(0.5), q(0.9), q(1.0))
}

/// `mean / min / n < 90 %` of an agreement fraction (percent), a failed row
/// counting as 0 % in the min and the count.
pub fn agreement_cell(rows: &[&ResultRow], metric: Score) -> String {
    let v: Vec<f64> = rows.iter().map(|r| metric.of(r).unwrap_or(0.0)).collect();
    if v.is_empty() {
        return "—".into();
    }
    let measured: Vec<f64> = rows.iter().filter_map(|r| metric.of(r)).collect();
    let mean = MeanSd::of(&measured).map_or("—".into(), |m| format!("{:.1}", 100.0 * m.mean));
    let min = v.iter().copied().fold(f64::INFINITY, f64::min);
    let wrong = v.iter().filter(|x| **x < WRONG_AGREEMENT).count();
    format!("{mean} / {:.1} / {wrong}", 100.0 * min)
}

/// The headline table: per setting and method, the figures a roll about the
/// long axis shows in (correspondence error, myocardium voxel error,
/// segment and territory agreement), every case counted, failures as wrong.
pub fn headline_table(rows: &[ResultRow]) -> String {
    let mut out = String::from("## Headline: errors a roll about the LV long axis shows in\n\n");
    out.push_str(
        "Per case: correspondence error = mean distance of the truth SPECT epicardium \
         moved by the estimate to its true CTA partners; voxel error = mean \
         |T̂⁻¹(x) − T⁻¹(x)| over the true CTA LV myocardium voxels; agreement = share of \
         those voxels whose AHA segment (coronary territory) under the estimate is the \
         truth's. Over the cases: mean (measured cases) / median / p90 / max / count \
         > 5 mm, and mean / min / count < 90 %; a failed case counts as ∞ mm and 0 %.\n\n",
    );
    out.push_str(
        "| setting | method | correspondence error (mm) | myocardium voxel error (mm) | \
         AHA segment agreement (%) | coronary territory agreement (%) | cases / failed |\n\
         |---|---|---|---|---|---|---|\n",
    );
    let methods = methods_in(rows);
    for coarse in [true, false] {
        for m in &methods {
            let of: Vec<&ResultRow> = rows
                .iter()
                .filter(|r| &r.method == m && r.coarse == coarse)
                .collect();
            if of.is_empty() {
                continue;
            }
            let failed = of.iter().filter(|r| r.ae_deg.is_none()).count();
            let setting = match (m.as_str(), coarse) {
                (super::run::COARSE_ONLY, _) => "coarse only",
                (_, true) => "coarse + fine",
                (_, false) => "fine only",
            };
            let _ = writeln!(
                out,
                "| {setting} | {} | {} | {} | {} | {} | {} / {failed} |",
                display_name(m),
                error_cell(&of, Score::MpeCorrespondence),
                error_cell(&of, Score::VoxelError),
                agreement_cell(&of, Score::SegmentAgreement),
                agreement_cell(&of, Score::TerritoryAgreement),
                of.len()
            );
        }
    }
    out
}

/// The QA table: per method (coarse rows), how the truth-free flag covers
/// the cases with correspondence error > 5 mm (recall) and how often it
/// flags the others (false flags). Failed runs are listed apart: a failed
/// job reports an error, not a verdict. Empty when no row has a verdict.
pub fn review_table(rows: &[ResultRow]) -> String {
    if !rows.iter().any(|r| r.needs_review.is_some()) {
        return String::new();
    }
    let mut out = String::from(
        "## Registration QA without ground truth\n\n\
         Wrong: correspondence error > 5 mm. Recall: flagged wrong cases / wrong cases; \
         false flags: flagged other cases / other cases.\n\n\
         | method | wrong cases flagged (recall) | other cases flagged (false-flag rate) | \
         failed runs |\n|---|---|---|---|\n",
    );
    for m in methods_in(rows) {
        let of: Vec<&ResultRow> = rows.iter().filter(|r| r.method == m && r.coarse).collect();
        let judged: Vec<(bool, bool)> = of
            .iter()
            .filter_map(|r| Some((r.mpe_correspondence_mm? > WRONG_MM, r.needs_review?)))
            .collect();
        if judged.is_empty() {
            continue;
        }
        let wrong = judged.iter().filter(|j| j.0).count();
        let caught = judged.iter().filter(|j| j.0 && j.1).count();
        let good = judged.len() - wrong;
        let false_flags = judged.iter().filter(|j| !j.0 && j.1).count();
        let pct = |a: usize, b: usize| {
            if b == 0 {
                "—".to_string()
            } else {
                format!("{:.0} %", 100.0 * a as f64 / b as f64)
            }
        };
        let _ = writeln!(
            out,
            "| {} | {caught} / {wrong} ({}) | {false_flags} / {good} ({}) | {} |",
            display_name(&m),
            pct(caught, wrong),
            pct(false_flags, good),
            of.len() - judged.len()
        );
    }
    out
}

/// `tables.md`: both tables, the per-case stage times, and the failures.
pub fn tables_markdown(rows: &[ResultRow], heading: &str) -> String {
    let mut cases: Vec<&str> = rows.iter().map(|r| r.case.as_str()).collect();
    cases.sort_unstable();
    cases.dedup();
    let mut out = format!("# {heading}\n\n");
    let _ = writeln!(
        out,
        "{} cases; mean ± sample sd over the cases each method finished. \
         Bold: best mean of the row. MPE, AE, MGE, GCE as in the paper (section 3.2); \
         MPE to the surface: the same distance to the moved truth surface rather than \
         to its nearest sample; see docs/evaluation.md for the exact definitions \
         and the Dice.\n",
        cases.len()
    );
    out.push_str(&headline_table(rows));
    out.push('\n');
    let review = review_table(rows);
    if !review.is_empty() {
        out.push_str(&review);
        out.push('\n');
    }
    let has = |coarse: bool| rows.iter().any(|r| r.coarse == coarse);
    if has(true) {
        out.push_str(&table(
            rows,
            true,
            "## Table 1 Results of coarse registration followed by fine registration",
        ));
        out.push('\n');
    }
    if has(false) {
        out.push_str(&table(
            rows,
            false,
            "## Table 2 Results of fine registration without coarse registration",
        ));
        out.push('\n');
    }
    // stage times are per case: take each case's first row that has them
    let per_case = |f: fn(&ResultRow) -> Option<f64>| -> Vec<f64> {
        cases
            .iter()
            .filter_map(|c| rows.iter().filter(|r| r.case == *c).find_map(f))
            .collect()
    };
    out.push_str("## Stage times per case\n\n| stage | time (s) |\n|---|---|\n");
    for (name, v) in [
        ("segmentation (CTA + SPECT)", per_case(|r| r.segmentation_s)),
        ("landmarks + coarse registration", per_case(|r| r.coarse_s)),
    ] {
        let _ = writeln!(
            out,
            "| {name} | {} |",
            cell(MeanSd::of(&v), Score::Time, false)
        );
    }
    let failures: Vec<&ResultRow> = rows.iter().filter(|r| r.error.is_some()).collect();
    if !failures.is_empty() {
        out.push_str("\n## Failures and missing figures\n\n");
        for r in failures {
            let _ = writeln!(
                out,
                "- {} {} ({}): {}",
                r.case,
                display_name(&r.method),
                if r.coarse { "coarse" } else { "no coarse" },
                r.error.as_deref().unwrap_or("").replace('\n', " ")
            );
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::evaluation::results::tests::row;

    #[test]
    fn methods_follow_the_papers_column_order() {
        let rows = vec![
            row("a", "bcpd++", true, 1.0),
            row("a", "zeta", true, 1.0),
            row("a", "icp", true, 1.0),
            row("a", "cpd-rigid", false, 1.0),
        ];
        assert_eq!(methods_in(&rows), ["icp", "cpd-rigid", "bcpd++", "zeta"]);
        assert_eq!(display_name("cpd-affine"), "CPD_Affine");
    }

    #[test]
    fn tables_hold_mean_and_sd_per_setting_and_bold_the_best() {
        let rows = vec![
            row("a", "icp", true, 10.0),
            row("b", "icp", true, 14.0),
            row("a", "bcpd++", true, 4.0),
            row("b", "bcpd++", true, 6.0),
            row("a", "icp", false, 100.0),
            row("b", "icp", false, 120.0),
        ];
        let md = tables_markdown(&rows, "Test");
        assert!(md.contains("## Table 1"), "{md}");
        assert!(md.contains("## Table 2"), "{md}");
        // AE: icp 12 ± 2.8, bcpd++ 5 ± 1.4 (bold); Table 2 icp 110 ± 14.1
        assert!(
            md.contains("| AE(°) | 12.0 ± 2.8 | **5.0 ± 1.4** |"),
            "{md}"
        );
        assert!(md.contains("| AE(°) | 110.0 ± 14.1 | — |"), "{md}");
        assert!(md.contains("| ICP | BCPD++ |"), "{md}");
        assert!(
            md.contains("| cases measured / failed | 2 / 0 | 2 / 0 |"),
            "{md}"
        );
    }

    /// A failed case is never dropped: it is the max and counts as wrong.
    #[test]
    fn headline_counts_a_failed_case_as_wrong_in_every_column() {
        let mut rows: Vec<ResultRow> = [1.0, 2.0, 3.0, 6.0]
            .iter()
            .enumerate()
            .map(|(i, e)| {
                let mut r = row(&format!("c{i}"), "icp", true, 1.0);
                r.mpe_correspondence_mm = Some(*e);
                r.voxel_error_mm = Some(*e);
                r.segment_agreement = Some(1.0 - e / 20.0);
                r
            })
            .collect();
        let mut failed = row("c9", "icp", true, 0.0);
        failed.ae_deg = None;
        failed.mpe_correspondence_mm = None;
        failed.voxel_error_mm = None;
        failed.segment_agreement = None;
        failed.territory_agreement = None;
        failed.error = Some("landmarks".into());
        rows.push(failed);
        let md = headline_table(&rows);
        // mean of the 4 measured 3.00; median of 1,2,3,6,∞ is 3; p90 and max ∞; 2 wrong
        assert!(
            md.contains(
                "| coarse + fine | ICP | 3.00 / 3.00 / ∞ / ∞ / 2 | 3.00 / 3.00 / ∞ / ∞ / 2 |"
            ),
            "{md}"
        );
        // segment: 95, 90, 85, 70 and a failure (0 %): mean 85.0, min 0.0, 3 below 90 %
        assert!(md.contains("| 85.0 / 0.0 / 3 |"), "{md}");
        assert!(md.contains("| 5 / 1 |"), "{md}");
    }

    #[test]
    fn review_table_gives_recall_and_false_flags() {
        let rows: Vec<ResultRow> = [
            (8.0, true),
            (6.0, false),
            (2.0, true),
            (1.0, false),
            (1.5, false),
        ]
        .iter()
        .enumerate()
        .map(|(i, (e, flag))| {
            let mut r = row(&format!("c{i}"), "bcpd++", true, 1.0);
            r.mpe_correspondence_mm = Some(*e);
            r.needs_review = Some(*flag);
            r
        })
        .collect();
        let md = review_table(&rows);
        assert!(
            md.contains("| BCPD++ | 1 / 2 (50 %) | 1 / 3 (33 %) | 0 |"),
            "{md}"
        );
        assert!(review_table(&[row("a", "icp", true, 1.0)])
            .contains("| ICP | 0 / 0 (—) | 0 / 1 (0 %) | 0 |"));
    }

    #[test]
    fn failed_rows_are_counted_and_listed() {
        let mut bad = row("b", "icp", true, 0.0);
        bad.ae_deg = None;
        bad.error = Some("landmarks failed".into());
        let rows = vec![row("a", "icp", true, 3.0), bad];
        let md = tables_markdown(&rows, "T");
        assert!(md.contains("| 1 / 1 |"), "{md}");
        assert!(md.contains("- b ICP (coarse): landmarks failed"), "{md}");
        assert!(md.contains("| AE(°) | 3.0 ± 0.0 |"), "{md}");
    }
}
