//! Mean ± sd per method × coarse setting, and `tables.md` laid out like the
//! paper's Table 1 (coarse, then fine) and Table 2 (fine only): one column per
//! method, one row per metric, the best mean of each row in bold.

use super::results::{Metric, ResultRow};
use super::stats::MeanSd;
use std::fmt::Write as _;

/// The paper's column order; methods not listed follow in their API-name order.
pub const PAPER_ORDER: [&str; 7] = [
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
pub fn values(rows: &[ResultRow], method: &str, coarse: bool, metric: Metric) -> Vec<f64> {
    rows.iter()
        .filter(|r| r.method == method && r.coarse == coarse)
        .filter_map(|r| metric.of(r))
        .collect()
}

/// Mean ± sd of `metric` for one method and setting.
pub fn summary(rows: &[ResultRow], method: &str, coarse: bool, metric: Metric) -> Option<MeanSd> {
    MeanSd::of(&values(rows, method, coarse, metric))
}

fn digits(metric: Metric) -> usize {
    match metric {
        Metric::Dice => 3,
        Metric::Time => 2,
        _ => 1,
    }
}

/// `mean ± sd` with the metric's digits; `—` when nothing was measured.
fn cell(s: Option<MeanSd>, metric: Metric, bold: bool) -> String {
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
    for metric in Metric::ALL {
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
            let bold = metric != Metric::Time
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
            cell(MeanSd::of(&v), Metric::Time, false)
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
