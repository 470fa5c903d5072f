//! One result row per case × method × coarse setting, the metrics it holds,
//! and `results.csv` (written and read back).

use super::EvaluationError;
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;

/// Everything measured for one fine method on one case with or without the
/// coarse stage. Missing figures (a stage failed) are `None`. Method
/// `coarse` (with `coarse` true) is the coarse similarity alone.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ResultRow {
    /// Case folder name.
    pub case: String,
    /// Phantom seed of the case (from `truth.json`).
    pub seed: u64,
    /// Fine method's API name (`icp`, `bcpd++`, …).
    pub method: String,
    /// Whether the coarse stage (landmarks + similarity) ran before the fine one.
    pub coarse: bool,
    /// MPE (mm): mean over truth CTA epicardium points of the distance to the
    /// nearest truth SPECT epicardium point moved by the estimate.
    pub mpe_mm: Option<f64>,
    /// MPE to the moved truth SPECT surface instead of its nearest sample
    /// (mm; [`crate::metrics::mean_surface_error`]).
    pub mpe_surface_mm: Option<f64>,
    /// AE (degrees).
    pub ae_deg: Option<f64>,
    /// MGE (mm).
    pub mge_mm: Option<f64>,
    /// GCE (mm).
    pub gce_mm: Option<f64>,
    /// Mean distance of truth SPECT epicardium points moved by the estimate to
    /// their true CTA partners (mm).
    pub mpe_correspondence_mm: Option<f64>,
    /// Dice of the SPECT truth myocardium pulled onto the CTA grid through the
    /// estimate vs through the true transform (nearest neighbour).
    pub dice: Option<f64>,
    /// Mean `|T̂⁻¹(x) − T⁻¹(x)|` over the true CTA LV myocardium voxels
    /// (SPECT mm; [`crate::metrics::myocardium_agreement`]).
    pub voxel_error_mm: Option<f64>,
    /// Its 90th percentile over the voxels of the case (mm).
    pub voxel_error_p90_mm: Option<f64>,
    /// Fraction of true myocardium voxels whose AHA segment under the
    /// estimate is the truth's.
    pub segment_agreement: Option<f64>,
    /// The same for the LAD / RCA / LCX territory.
    pub territory_agreement: Option<f64>,
    /// QA verdict (truth-free; coarse rows only).
    pub needs_review: Option<bool>,
    /// QA reasons, `;`-separated ([`crate::pipeline::qa::ReviewReason::name`]).
    pub review_reasons: Option<String>,
    /// QA signal: mean surface residual (mm).
    pub qa_surface_mm: Option<f64>,
    /// QA signal: landmark residual after registration (mm).
    pub qa_landmark_mm: Option<f64>,
    /// QA signal: coarse vs whole map, mean over the SPECT epicardium (mm).
    pub qa_coarse_fine_mm: Option<f64>,
    /// QA signal: roll of best uptake/myocardium agreement (degrees).
    pub qa_roll_best_deg: Option<f64>,
    /// QA signal: agreement gained at the best roll, relative to the best.
    pub qa_roll_gain: Option<f64>,
    /// QA signal: agreement at 0° minus the best far roll, relative.
    pub qa_roll_margin: Option<f64>,
    /// QA signal: R² of the SPECT counts on the CTA LV myocardium at 0°.
    pub qa_lv_agreement: Option<f64>,
    /// QA signal: what the CTA RV wall adds to the explanation of the SPECT
    /// counts (R²) at the best roll: how much roll information the study has.
    pub qa_roll_signal: Option<f64>,
    /// Wall time of the fine registration (s).
    pub fine_s: Option<f64>,
    /// Wall time of landmarks + coarse registration of this case (s); the same
    /// on every coarse row of a case, `None` on no-coarse rows.
    pub coarse_s: Option<f64>,
    /// Wall time of segmenting both studies of this case (s).
    pub segmentation_s: Option<f64>,
    /// What failed, when something did.
    pub error: Option<String>,
}

/// A figure reported per method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Score {
    /// Nearest-neighbour point-cloud distance (paper formula 15).
    Mpe,
    /// The same to the surface instead of its nearest sample.
    MpeSurface,
    /// Apex angle (formula 16).
    Ae,
    /// Mean groove landmark distance.
    Mge,
    /// Groove centre distance.
    Gce,
    /// Point distance to the true partners.
    MpeCorrespondence,
    /// Displacement error inside the true myocardium.
    VoxelError,
    /// AHA segment agreement.
    SegmentAgreement,
    /// Coronary territory agreement.
    TerritoryAgreement,
    /// Dice of the resampled SPECT myocardium.
    Dice,
    /// Fine registration time.
    Time,
}

impl Score {
    /// All, in table order (the paper's four first).
    pub const ALL: [Score; 11] = [
        Score::MpeCorrespondence,
        Score::VoxelError,
        Score::SegmentAgreement,
        Score::TerritoryAgreement,
        Score::Mpe,
        Score::MpeSurface,
        Score::Ae,
        Score::Mge,
        Score::Gce,
        Score::Dice,
        Score::Time,
    ];

    /// Row label of the Markdown tables.
    pub fn label(self) -> &'static str {
        match self {
            Score::Mpe => "MPE(mm)",
            Score::MpeSurface => "MPE to the surface(mm)",
            Score::Ae => "AE(°)",
            Score::Mge => "MGE(mm)",
            Score::Gce => "GCE(mm)",
            Score::MpeCorrespondence => "correspondence error(mm)",
            Score::VoxelError => "myocardium voxel error(mm)",
            Score::SegmentAgreement => "AHA segment agreement",
            Score::TerritoryAgreement => "coronary territory agreement",
            Score::Dice => "Dice SPECT myocardium on CTA",
            Score::Time => "fine registration time(s)",
        }
    }

    /// Title of the box plot (upper-case ASCII: the plot font's characters).
    pub fn plot_title(self) -> &'static str {
        match self {
            Score::Mpe => "MPE (MM)",
            Score::MpeSurface => "MPE TO THE SURFACE (MM)",
            Score::Ae => "AE (DEG)",
            Score::Mge => "MGE (MM)",
            Score::Gce => "GCE (MM)",
            Score::MpeCorrespondence => "CORRESPONDENCE ERROR (MM)",
            Score::VoxelError => "MYOCARDIUM VOXEL ERROR (MM)",
            Score::SegmentAgreement => "AHA SEGMENT AGREEMENT",
            Score::TerritoryAgreement => "CORONARY TERRITORY AGREEMENT",
            Score::Dice => "DICE OF SPECT MYOCARDIUM ON CTA",
            Score::Time => "FINE REGISTRATION TIME (S)",
        }
    }

    /// File stem of the box plot (`box_<stem>.png`).
    pub fn file_stem(self) -> &'static str {
        match self {
            Score::Mpe => "mpe",
            Score::MpeSurface => "mpe_surface",
            Score::Ae => "ae",
            Score::Mge => "mge",
            Score::Gce => "gce",
            Score::MpeCorrespondence => "mpe_correspondence",
            Score::VoxelError => "voxel_error",
            Score::SegmentAgreement => "segment_agreement",
            Score::TerritoryAgreement => "territory_agreement",
            Score::Dice => "dice",
            Score::Time => "time",
        }
    }

    /// Whether a larger value is better (Dice) rather than smaller.
    pub fn higher_is_better(self) -> bool {
        matches!(
            self,
            Score::Dice | Score::SegmentAgreement | Score::TerritoryAgreement
        )
    }

    /// The figure in `row`.
    pub fn of(self, row: &ResultRow) -> Option<f64> {
        match self {
            Score::Mpe => row.mpe_mm,
            Score::MpeSurface => row.mpe_surface_mm,
            Score::Ae => row.ae_deg,
            Score::Mge => row.mge_mm,
            Score::Gce => row.gce_mm,
            Score::MpeCorrespondence => row.mpe_correspondence_mm,
            Score::VoxelError => row.voxel_error_mm,
            Score::SegmentAgreement => row.segment_agreement,
            Score::TerritoryAgreement => row.territory_agreement,
            Score::Dice => row.dice,
            Score::Time => row.fine_s,
        }
    }
}

/// Column names of `results.csv`, in order.
pub const CSV_HEADER: [&str; 29] = [
    "case",
    "seed",
    "method",
    "coarse",
    "mpe_mm",
    "mpe_surface_mm",
    "ae_deg",
    "mge_mm",
    "gce_mm",
    "mpe_correspondence_mm",
    "dice",
    "voxel_error_mm",
    "voxel_error_p90_mm",
    "segment_agreement",
    "territory_agreement",
    "needs_review",
    "review_reasons",
    "qa_surface_mm",
    "qa_landmark_mm",
    "qa_coarse_fine_mm",
    "qa_roll_best_deg",
    "qa_roll_gain",
    "qa_roll_margin",
    "qa_lv_agreement",
    "qa_roll_signal",
    "fine_s",
    "coarse_s",
    "segmentation_s",
    "error",
];

fn quote(field: &str) -> String {
    if field.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", field.replace('"', "\"\""))
    } else {
        field.to_string()
    }
}

fn number(v: Option<f64>) -> String {
    // shortest round-trip form: reading the file back gives the same f64
    v.filter(|x| x.is_finite())
        .map(|x| format!("{x:?}"))
        .unwrap_or_default()
}

/// `results.csv` text: a header line, then one line per row (RFC 4180 quoting;
/// missing figures are empty fields).
pub fn to_csv(rows: &[ResultRow]) -> String {
    let mut out = CSV_HEADER.join(",");
    out.push('\n');
    for r in rows {
        let fields = [
            quote(&r.case),
            r.seed.to_string(),
            quote(&r.method),
            r.coarse.to_string(),
            number(r.mpe_mm),
            number(r.mpe_surface_mm),
            number(r.ae_deg),
            number(r.mge_mm),
            number(r.gce_mm),
            number(r.mpe_correspondence_mm),
            number(r.dice),
            number(r.voxel_error_mm),
            number(r.voxel_error_p90_mm),
            number(r.segment_agreement),
            number(r.territory_agreement),
            r.needs_review.map(|b| b.to_string()).unwrap_or_default(),
            quote(r.review_reasons.as_deref().unwrap_or("")),
            number(r.qa_surface_mm),
            number(r.qa_landmark_mm),
            number(r.qa_coarse_fine_mm),
            number(r.qa_roll_best_deg),
            number(r.qa_roll_gain),
            number(r.qa_roll_margin),
            number(r.qa_lv_agreement),
            number(r.qa_roll_signal),
            number(r.fine_s),
            number(r.coarse_s),
            number(r.segmentation_s),
            quote(r.error.as_deref().unwrap_or("")),
        ];
        let _ = writeln!(out, "{}", fields.join(","));
    }
    out
}

/// Splits CSV text into records of fields (RFC 4180: quoted fields may hold
/// commas, doubled quotes and line breaks).
fn records(text: &str) -> Result<Vec<Vec<String>>, EvaluationError> {
    let mut records = Vec::new();
    let mut record = Vec::new();
    let mut field = String::new();
    let mut quoted = false;
    let mut chars = text.chars().peekable();
    let mut line = 1usize;
    while let Some(c) = chars.next() {
        if quoted {
            match c {
                '"' if chars.peek() == Some(&'"') => {
                    chars.next();
                    field.push('"');
                }
                '"' => quoted = false,
                c => {
                    if c == '\n' {
                        line += 1;
                    }
                    field.push(c);
                }
            }
            continue;
        }
        match c {
            '"' if field.is_empty() => quoted = true,
            ',' => record.push(std::mem::take(&mut field)),
            '\r' => {}
            '\n' => {
                record.push(std::mem::take(&mut field));
                records.push(std::mem::take(&mut record));
                line += 1;
            }
            c => field.push(c),
        }
    }
    if quoted {
        return Err(EvaluationError::Csv {
            line,
            reason: "unterminated quoted field".into(),
        });
    }
    if !field.is_empty() || !record.is_empty() {
        record.push(field);
        records.push(record);
    }
    Ok(records)
}

/// Reads `results.csv` text written by [`to_csv`].
///
/// # Errors
/// [`EvaluationError::Csv`] naming the line for a wrong header, field count or value.
pub fn from_csv(text: &str) -> Result<Vec<ResultRow>, EvaluationError> {
    let recs = records(text)?;
    let bad = |line: usize, reason: String| EvaluationError::Csv { line, reason };
    let Some(header) = recs.first() else {
        return Err(bad(1, "empty file".into()));
    };
    // files written before a column existed read with it missing: every
    // name must be known, in the writer's order, and the first columns present
    let names: Vec<&str> = header.iter().map(String::as_str).collect();
    let positions: Option<Vec<usize>> = names
        .iter()
        .map(|n| CSV_HEADER.iter().position(|c| c == n))
        .collect();
    let in_order = positions
        .as_ref()
        .is_some_and(|p| p.windows(2).all(|w| w[0] < w[1]));
    let required = [
        "case", "seed", "method", "coarse", "mpe_mm", "ae_deg", "error",
    ];
    if !in_order || !required.iter().all(|r| names.contains(r)) {
        return Err(bad(1, format!("header is not {}", CSV_HEADER.join(","))));
    }
    let column = |name: &str| names.iter().position(|&c| c == name);
    let mut rows = Vec::new();
    for (n, rec) in recs.iter().enumerate().skip(1) {
        let line = n + 1;
        if rec.len() != names.len() {
            return Err(bad(
                line,
                format!("{} fields, expected {}", rec.len(), names.len()),
            ));
        }
        let text = |name: &str| column(name).map_or("", |i| rec[i].as_str());
        let num = |name: &str| -> Result<Option<f64>, EvaluationError> {
            let field = text(name);
            if field.is_empty() {
                return Ok(None);
            }
            field
                .parse::<f64>()
                .map(Some)
                .map_err(|_| bad(line, format!("{name} is not a number: {field:?}")))
        };
        rows.push(ResultRow {
            case: text("case").to_string(),
            seed: text("seed")
                .parse()
                .map_err(|_| bad(line, format!("seed is not an integer: {:?}", text("seed"))))?,
            method: text("method").to_string(),
            coarse: text("coarse").parse().map_err(|_| {
                bad(
                    line,
                    format!("coarse is not true/false: {:?}", text("coarse")),
                )
            })?,
            mpe_mm: num("mpe_mm")?,
            mpe_surface_mm: num("mpe_surface_mm")?,
            ae_deg: num("ae_deg")?,
            mge_mm: num("mge_mm")?,
            gce_mm: num("gce_mm")?,
            mpe_correspondence_mm: num("mpe_correspondence_mm")?,
            dice: num("dice")?,
            voxel_error_mm: num("voxel_error_mm")?,
            voxel_error_p90_mm: num("voxel_error_p90_mm")?,
            segment_agreement: num("segment_agreement")?,
            territory_agreement: num("territory_agreement")?,
            needs_review: match text("needs_review") {
                "" => None,
                t => Some(
                    t.parse()
                        .map_err(|_| bad(line, format!("needs_review is not true/false: {t:?}")))?,
                ),
            },
            review_reasons: Some(text("review_reasons"))
                .filter(|e| !e.is_empty())
                .map(str::to_string),
            qa_surface_mm: num("qa_surface_mm")?,
            qa_landmark_mm: num("qa_landmark_mm")?,
            qa_coarse_fine_mm: num("qa_coarse_fine_mm")?,
            qa_roll_best_deg: num("qa_roll_best_deg")?,
            qa_roll_gain: num("qa_roll_gain")?,
            qa_roll_margin: num("qa_roll_margin")?,
            qa_lv_agreement: num("qa_lv_agreement")?,
            qa_roll_signal: num("qa_roll_signal")?,
            fine_s: num("fine_s")?,
            coarse_s: num("coarse_s")?,
            segmentation_s: num("segmentation_s")?,
            error: Some(text("error"))
                .filter(|e| !e.is_empty())
                .map(str::to_string),
        });
    }
    Ok(rows)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn row(case: &str, method: &str, coarse: bool, ae: f64) -> ResultRow {
        ResultRow {
            case: case.into(),
            seed: 7,
            method: method.into(),
            coarse,
            mpe_mm: Some(1.25),
            mpe_surface_mm: Some(0.75),
            ae_deg: Some(ae),
            mge_mm: Some(3.0),
            gce_mm: Some(2.0),
            mpe_correspondence_mm: Some(2.5),
            dice: Some(0.8),
            fine_s: Some(0.1),
            coarse_s: coarse.then_some(0.5),
            segmentation_s: Some(4.0),
            error: None,
            voxel_error_mm: Some(1.5),
            voxel_error_p90_mm: Some(2.5),
            segment_agreement: Some(0.95),
            territory_agreement: Some(0.98),
            needs_review: Some(false),
            ..Default::default()
        }
    }

    #[test]
    fn csv_round_trips_rows_exactly() {
        let mut a = row("case_000", "bcpd++", true, 0.1 + 0.2);
        a.mpe_mm = Some(std::f64::consts::PI);
        let mut b = row("case,\"odd\"", "icp", false, 91.5);
        b.needs_review = Some(true);
        b.review_reasons = Some("roll_off_peak;roll_ambiguous".into());
        b.qa_roll_best_deg = Some(-20.0);
        b.mge_mm = None;
        b.dice = None;
        b.error = Some("landmarks: no LV/RV contact, \"cta\"\nsecond line".into());
        let rows = vec![a, b];
        let text = to_csv(&rows);
        assert!(text.starts_with("case,seed,method,coarse,mpe_mm,"));
        assert_eq!(from_csv(&text).unwrap(), rows);
    }

    /// CSVs committed before the surface MPE existed still read (`--replot`).
    #[test]
    fn csv_without_the_surface_mpe_column_reads_with_it_missing() {
        let mut r = row("case_001", "cpd-rigid", true, 3.5);
        let text = to_csv(std::slice::from_ref(&r))
            .replace("mpe_mm,mpe_surface_mm,", "mpe_mm,")
            .replace(",1.25,0.75,", ",1.25,");
        r.mpe_surface_mm = None;
        assert_eq!(from_csv(&text).unwrap(), vec![r]);
    }

    /// The committed CSVs of docs/evaluation (no voxel, territory or QA
    /// columns) still read, with those figures missing.
    #[test]
    fn csv_written_before_the_territory_and_qa_columns_reads_with_them_missing() {
        let old = "case,seed,method,coarse,mpe_mm,mpe_surface_mm,ae_deg,mge_mm,gce_mm,mpe_correspondence_mm,dice,fine_s,coarse_s,segmentation_s,error\n\
                   case_000,1,icp,true,1.5,0.5,2.0,3.0,1.0,4.0,0.8,0.1,0.2,3.0,\n";
        let rows = from_csv(old).unwrap();
        assert_eq!(rows[0].mpe_correspondence_mm, Some(4.0));
        assert_eq!((rows[0].voxel_error_mm, rows[0].needs_review), (None, None));
        // a column out of the writer's order is refused
        let swapped = old.replacen("mpe_mm,mpe_surface_mm", "mpe_surface_mm,mpe_mm", 1);
        assert!(from_csv(&swapped).is_err());
    }

    #[test]
    fn csv_with_a_wrong_header_or_value_names_the_line() {
        let err = from_csv("case,seed\n").unwrap_err();
        assert!(matches!(err, EvaluationError::Csv { line: 1, .. }), "{err}");
        let mut text = to_csv(&[row("c", "icp", true, 1.0)]);
        text = text.replace(",1.25,", ",abc,");
        let err = from_csv(&text).unwrap_err();
        assert!(matches!(err, EvaluationError::Csv { line: 2, .. }), "{err}");
        assert!(from_csv("").is_err());
        assert!(from_csv("\"open").is_err());
    }

    #[test]
    fn metric_accessors_read_their_field() {
        let r = row("c", "icp", true, 12.0);
        assert_eq!(Score::Ae.of(&r), Some(12.0));
        assert_eq!(Score::Time.of(&r), Some(0.1));
        assert!(Score::Dice.higher_is_better() && !Score::Mpe.higher_is_better());
        let stems: std::collections::HashSet<_> =
            Score::ALL.iter().map(|m| m.file_stem()).collect();
        assert_eq!(stems.len(), Score::ALL.len());
    }
}
