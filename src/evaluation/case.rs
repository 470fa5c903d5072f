//! One case of a cohort written by `cardiofuse phantom cohort`: the two image
//! files the pipeline starts from, and the truth it is scored against
//! (`truth.json`, the index-corresponding truth epicardial surfaces, the SPECT
//! truth myocardium).

use super::EvaluationError;
use crate::imaging::{read_nifti, LoadOptions, Volume};
use crate::metrics::{AhaFrame, Truth as MetricTruth};
use crate::phantom::output::files;
use crate::phantom::truth::LandmarkSet;
use crate::phantom::{SurfacePart, Truth};
use crate::pointcloud::io::MAX_POINTS;
use crate::registration::Transform;
use nalgebra::Point3;
use serde::Deserialize;
use std::io::BufRead;
use std::path::{Path, PathBuf};

/// Largest distance (mm) allowed between `T(spect[i])` and `cta[i]` for the
/// two truth surface files to count as index-corresponding (the files hold 4
/// decimals; the inverse truth is solved by a fixed point iteration).
pub const CORRESPONDENCE_TOLERANCE_MM: f64 = 0.05;

/// A case folder of a cohort.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CohortCase {
    /// Folder name (`case_000`).
    pub name: String,
    /// The folder.
    pub dir: PathBuf,
}

#[derive(Deserialize)]
struct Manifest {
    cases: Vec<ManifestCase>,
}

#[derive(Deserialize)]
struct ManifestCase {
    case: String,
}

/// The cases of `cohort`: those listed in `cohort.json` when present (in its
/// order), else every sub-folder holding `truth.json`, sorted by name.
///
/// # Errors
/// [`EvaluationError::Cohort`] when the folder cannot be read, `cohort.json` is
/// malformed or names a missing folder, or there are no cases.
pub fn list_cases(cohort: &Path) -> Result<Vec<CohortCase>, EvaluationError> {
    let bad = |reason: String| EvaluationError::Cohort {
        dir: cohort.to_path_buf(),
        reason,
    };
    let manifest = cohort.join("cohort.json");
    let cases: Vec<CohortCase> = if manifest.is_file() {
        let text =
            std::fs::read_to_string(&manifest).map_err(|e| bad(format!("cohort.json: {e}")))?;
        let m: Manifest =
            serde_json::from_str(&text).map_err(|e| bad(format!("cohort.json: {e}")))?;
        m.cases
            .into_iter()
            .map(|c| {
                // a manifest entry is a folder name, never a path
                if c.case.is_empty() || c.case.contains(['/', '\\']) || c.case == ".." {
                    return Err(bad(format!(
                        "cohort.json names an invalid case {:?}",
                        c.case
                    )));
                }
                let dir = cohort.join(&c.case);
                if !dir.join(files::TRUTH).is_file() {
                    return Err(bad(format!("case {} has no {}", c.case, files::TRUTH)));
                }
                Ok(CohortCase { name: c.case, dir })
            })
            .collect::<Result<_, _>>()?
    } else {
        let mut dirs: Vec<PathBuf> = std::fs::read_dir(cohort)
            .map_err(|e| bad(e.to_string()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.join(files::TRUTH).is_file())
            .collect();
        dirs.sort();
        dirs.into_iter()
            .map(|dir| CohortCase {
                name: dir
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default(),
                dir,
            })
            .collect()
    };
    if cases.is_empty() {
        return Err(bad(format!(
            "no case folders with {} (write one with `cardiofuse phantom cohort --out DIR`)",
            files::TRUTH
        )));
    }
    Ok(cases)
}

/// Reads the phantom's ASCII PLY (`x y z part` per vertex).
///
/// # Errors
/// [`EvaluationError::Surface`] naming the file for anything else.
pub fn read_tagged_ply(path: &Path) -> Result<(Vec<Point3<f64>>, Vec<u8>), EvaluationError> {
    let bad = |reason: String| EvaluationError::Surface {
        path: path.to_path_buf(),
        reason,
    };
    let file = std::fs::File::open(path).map_err(|e| bad(e.to_string()))?;
    let mut reader = std::io::BufReader::new(file);
    let mut line = String::new();
    let mut count = None;
    let mut properties = Vec::new();
    let mut in_vertex = false;
    let mut header_lines = 0;
    loop {
        line.clear();
        if reader
            .read_line(&mut line)
            .map_err(|e| bad(e.to_string()))?
            == 0
        {
            return Err(bad("header ends without end_header".into()));
        }
        header_lines += 1;
        if header_lines > 64 {
            return Err(bad("header longer than 64 lines".into()));
        }
        let words: Vec<&str> = line.split_whitespace().collect();
        match words.as_slice() {
            ["end_header"] => break,
            ["format", f, ..] if *f != "ascii" => {
                return Err(bad(format!(
                    "format {f}: only the phantom's ascii PLY is read"
                )))
            }
            ["element", "vertex", n] => {
                let n: usize = n.parse().map_err(|_| bad(format!("vertex count {n:?}")))?;
                if n > MAX_POINTS {
                    return Err(bad(format!("{n} vertices, more than {MAX_POINTS}")));
                }
                count = Some(n);
                in_vertex = true;
            }
            ["element", ..] => in_vertex = false,
            ["property", _, name] if in_vertex => properties.push(name.to_string()),
            _ => {}
        }
    }
    let slot = |name: &str| properties.iter().position(|p| p == name);
    let (Some(ix), Some(iy), Some(iz), Some(ip), Some(count)) =
        (slot("x"), slot("y"), slot("z"), slot("part"), count)
    else {
        return Err(bad("expected a vertex element with x, y, z and part".into()));
    };
    let mut points = Vec::with_capacity(count);
    let mut parts = Vec::with_capacity(count);
    for v in 0..count {
        line.clear();
        if reader
            .read_line(&mut line)
            .map_err(|e| bad(e.to_string()))?
            == 0
        {
            return Err(bad(format!("{v} of {count} vertices")));
        }
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.len() < properties.len() {
            return Err(bad(format!("vertex {v}: too few values")));
        }
        let num = |i: usize| {
            f[i].parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| bad(format!("vertex {v}: {:?} is not a finite number", f[i])))
        };
        points.push(Point3::new(num(ix)?, num(iy)?, num(iz)?));
        parts.push(
            f[ip]
                .parse::<u8>()
                .map_err(|_| bad(format!("vertex {v}: part {:?}", f[ip])))?,
        );
    }
    Ok((points, parts))
}

/// Truth points of one case, owned; [`CaseTruth::metric_truth`] lends them
/// to [`crate::metrics::PaperMetrics::evaluate`].
#[derive(Debug, Clone)]
pub struct CaseTruth {
    /// Truth LV epicardium (part 0, base cap left out), CTA world.
    pub cta_epicardium: Vec<Point3<f64>>,
    /// The same anatomical points, SPECT world (`spect[i]` ↔ `cta[i]`).
    pub spect_epicardium: Vec<Point3<f64>>,
    /// CTA apex.
    pub cta_apex: Point3<f64>,
    /// SPECT apex.
    pub spect_apex: Point3<f64>,
    /// Anterior then inferior groove points, CTA world.
    pub cta_grooves: Vec<Point3<f64>>,
    /// The same landmarks, SPECT world.
    pub spect_grooves: Vec<Point3<f64>>,
}

impl CaseTruth {
    /// The borrowed form the metrics take; the true correspondence is the
    /// index pairing of the two epicardium files.
    pub fn metric_truth(&self) -> MetricTruth<'_> {
        MetricTruth {
            cta_lv: &self.cta_epicardium,
            cta_apex: self.cta_apex,
            cta_grooves: &self.cta_grooves,
            spect_lv: &self.spect_epicardium,
            spect_apex: self.spect_apex,
            spect_grooves: &self.spect_grooves,
            correspondence: Some((&self.spect_epicardium, &self.cta_epicardium)),
        }
    }
}

fn point(a: &[f64; 3]) -> Point3<f64> {
    Point3::new(a[0], a[1], a[2])
}

fn grooves(set: &LandmarkSet) -> Vec<Point3<f64>> {
    set.anterior_groove_mm
        .iter()
        .chain(&set.inferior_groove_mm)
        .map(point)
        .collect()
}

/// Everything read from one case folder.
#[derive(Debug, Clone)]
pub struct CaseData {
    /// Folder name.
    pub name: String,
    /// `truth.json`.
    pub truth: Truth,
    /// The true SPECT → CTA map (displacement, then similarity).
    pub true_spect_to_cta: Transform,
    /// Truth points for the metrics.
    pub points: CaseTruth,
    /// CTA image (HU), the pipeline's input.
    pub cta: Volume<f32>,
    /// SPECT image (counts), the pipeline's input.
    pub spect: Volume<f32>,
    /// SPECT truth labels (1 = LV myocardium), for the Dice.
    pub spect_labels: Volume<u8>,
    /// The truth's AHA segment geometry (CTA world).
    pub aha: AhaFrame,
    /// Centres of the CTA voxels inside the true LV myocardium (CTA world;
    /// every `stride`-th along each axis on fine grids, see [`Truth::myocardium_voxels`]).
    pub myocardium: Vec<Point3<f64>>,
}

impl CaseData {
    /// Reads `truth.json`, both truth LV surfaces (checking that they are
    /// index-corresponding under the true map), `cta.nii.gz`, `spect.nii.gz`
    /// and `spect_labels.nii.gz`.
    ///
    /// # Errors
    /// [`EvaluationError`] naming the file that is missing or wrong.
    pub fn load(case: &CohortCase) -> Result<Self, EvaluationError> {
        let dir = &case.dir;
        let truth =
            Truth::load(&dir.join(files::TRUTH)).map_err(|source| EvaluationError::Truth {
                case: case.name.clone(),
                source,
            })?;
        let true_spect_to_cta = truth.spect_to_cta();
        let (cta_lv, cta_parts) = read_tagged_ply(&dir.join(files::LV_SURFACE_CTA))?;
        let (spect_lv, spect_parts) = read_tagged_ply(&dir.join(files::LV_SURFACE_SPECT))?;
        let mismatch = |reason: String| EvaluationError::Mismatch {
            case: case.name.clone(),
            reason,
        };
        if cta_lv.len() != spect_lv.len() || cta_parts != spect_parts {
            return Err(mismatch(format!(
                "{} ({} points) and {} ({} points) are not index-corresponding",
                files::LV_SURFACE_CTA,
                cta_lv.len(),
                files::LV_SURFACE_SPECT,
                spect_lv.len()
            )));
        }
        if let Some((i, d)) = spect_lv
            .iter()
            .zip(&cta_lv)
            .map(|(s, c)| (true_spect_to_cta.apply(s) - c).norm())
            .enumerate()
            .find(|(_, d)| d.is_nan() || *d > CORRESPONDENCE_TOLERANCE_MM)
        {
            return Err(mismatch(format!(
                "the true map moves SPECT surface point {i} {d:.3} mm from its CTA partner \
                 (tolerance {CORRESPONDENCE_TOLERANCE_MM} mm): the surfaces do not match truth.json"
            )));
        }
        let epicardium = SurfacePart::LvEpicardium as u8;
        let keep = |pts: &[Point3<f64>]| -> Vec<Point3<f64>> {
            pts.iter()
                .zip(&cta_parts)
                .filter(|(_, p)| **p == epicardium)
                .map(|(x, _)| *x)
                .collect()
        };
        let l = &truth.landmarks;
        let points = CaseTruth {
            cta_epicardium: keep(&cta_lv),
            spect_epicardium: keep(&spect_lv),
            cta_apex: point(&l.cta.apex_mm),
            spect_apex: point(&l.spect.apex_mm),
            cta_grooves: grooves(&l.cta),
            spect_grooves: grooves(&l.spect),
        };
        if points.cta_epicardium.is_empty()
            || points.cta_grooves.len() != points.spect_grooves.len()
        {
            return Err(mismatch(
                "no LV epicardium points, or groove sets of different lengths".into(),
            ));
        }
        let options = LoadOptions::default();
        let read = |file: &str| {
            let path = dir.join(file);
            read_nifti(&path, &options).map_err(|source| EvaluationError::Image { path, source })
        };
        let cta = read(files::CTA_NIFTI)?;
        let spect = read(files::SPECT_NIFTI)?;
        let labels = read(files::SPECT_LABELS)?;
        if labels.geometry.dims != spect.geometry.dims {
            return Err(mismatch(format!(
                "{} and {} have different grids",
                files::SPECT_LABELS,
                files::SPECT_NIFTI
            )));
        }
        let spect_labels = labels.map(|&v| if (v - 1.0).abs() < 0.5 { 1u8 } else { 0 });
        let aha = truth.aha_frame().map_err(|e| EvaluationError::Mismatch {
            case: case.name.clone(),
            reason: format!("truth AHA frame: {e}"),
        })?;
        let myocardium = truth.myocardium_voxels(&cta.geometry);
        if myocardium.is_empty() {
            return Err(mismatch(
                "no CTA voxel lies in the true LV myocardium".into(),
            ));
        }
        Ok(CaseData {
            aha,
            myocardium,
            name: case.name.clone(),
            truth,
            true_spect_to_cta,
            points,
            cta,
            spect,
            spect_labels,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tagged_ply_round_trips_the_phantom_writer() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.ply");
        let pts = vec![Point3::new(1.0, -2.5, 3.25), Point3::new(0.0, 4.0, -1.0)];
        let parts = vec![SurfacePart::LvEpicardium, SurfacePart::LvBase];
        let file = std::fs::File::create(&path).unwrap();
        crate::phantom::surface::write_ply(file, &pts, &parts, "CTA world LPS mm").unwrap();
        let (p, t) = read_tagged_ply(&path).unwrap();
        assert_eq!(p, pts);
        assert_eq!(t, vec![0, 1]);
    }

    #[test]
    fn malformed_ply_names_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.ply");
        std::fs::write(
            &path,
            "ply\nformat ascii 1.0\nelement vertex 2\nproperty double x\nend_header\n1\n2\n",
        )
        .unwrap();
        let err = read_tagged_ply(&path).unwrap_err();
        assert!(err.to_string().contains("bad.ply"), "{err}");
        std::fs::write(
            &path,
            "ply\nformat ascii 1.0\nelement vertex 2\nproperty double x\nproperty double y\nproperty double z\nproperty uchar part\nend_header\n1 2 3 0\n",
        )
        .unwrap();
        assert!(read_tagged_ply(&path)
            .unwrap_err()
            .to_string()
            .contains("1 of 2"));
    }

    #[test]
    fn cohort_listing_uses_the_manifest_and_rejects_paths() {
        let dir = tempfile::tempdir().unwrap();
        assert!(list_cases(dir.path()).is_err());
        for name in ["case_001", "case_000"] {
            std::fs::create_dir(dir.path().join(name)).unwrap();
            std::fs::write(dir.path().join(name).join(files::TRUTH), "{}").unwrap();
        }
        let found = list_cases(dir.path()).unwrap();
        assert_eq!(
            found.iter().map(|c| c.name.as_str()).collect::<Vec<_>>(),
            ["case_000", "case_001"]
        );
        std::fs::write(
            dir.path().join("cohort.json"),
            r#"{"base_seed": 1, "count": 1, "cases": [{"case": "case_001", "seed": 5}]}"#,
        )
        .unwrap();
        let listed = list_cases(dir.path()).unwrap();
        assert_eq!(listed.len(), 1);
        assert_eq!(listed[0].name, "case_001");
        std::fs::write(
            dir.path().join("cohort.json"),
            r#"{"cases": [{"case": "../etc", "seed": 5}]}"#,
        )
        .unwrap();
        assert!(list_cases(dir.path()).is_err());
    }
}
