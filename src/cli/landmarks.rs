//! `cardiofuse landmarks`: landmarks of both modalities and the coarse
//! SPECT → CTA similarity from point files, as JSON (for debugging and
//! external evaluation), optionally with the debug picture.

use crate::landmarks::cta::{self, CtaLandmarks};
use crate::landmarks::spect::{self, SpectLandmarks};
use crate::metrics::{surface_residual, SurfaceResidual};
use crate::pipeline::LandmarkStageParams;
use crate::pointcloud::read_points;
use crate::registration::coarse::{coarse_register, CoarseRegistration};
use anyhow::Context;
use nalgebra::Point3;
use serde::Serialize;
use std::path::PathBuf;

/// Arguments of `cardiofuse landmarks`.
#[derive(Debug, Clone, clap::Args)]
pub struct LandmarksArgs {
    /// CTA LV epicardial points (PLY, or `x y z` text), LPS mm.
    #[arg(long)]
    pub cta_lv: PathBuf,
    /// CTA RV epicardial points (PLY or text), LPS mm.
    #[arg(long)]
    pub cta_rv: PathBuf,
    /// SPECT LV epicardial points (PLY or text), SPECT world mm.
    #[arg(long)]
    pub spect_lv: PathBuf,
    /// SPECT image (NIfTI) in the same world as `--spect-lv`: enables the
    /// job's default septum cue (patient frame, RV uptake as its fallback),
    /// used unless `--params` sets `spect.septum`.
    #[arg(long)]
    pub spect_image: Option<PathBuf>,
    /// Output JSON file (stdout when absent).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Also write the debug picture (PNG) here.
    #[arg(long)]
    pub debug_png: Option<PathBuf>,
    /// Settings as JSON: `{"cta": {...}, "spect": {...}, "coarse": {...}}`,
    /// any field omitted takes its default.
    #[arg(long)]
    pub params: Option<String>,
}

/// What the command writes.
#[derive(Debug, Serialize)]
struct Report<'a> {
    landmark_order: &'static str,
    params: &'a LandmarkStageParams,
    cta: &'a CtaLandmarks,
    spect: &'a SpectLandmarks,
    coarse: &'a CoarseRegistration,
    /// Row-major 4×4 homogeneous matrix of the SPECT → CTA map.
    spect_to_cta_matrix: [[f64; 4]; 4],
    registered_spect_landmarks: Vec<Point3<f64>>,
    registered_surface_residual: SurfaceResidual,
}

const ORDER: &str = "[apex, groove_a[0..n], groove_b[0..n]]; groove A lies on the side of \
septal_normal × apex_direction (anterior groove in normal situs); each groove runs from next to \
the apex to its mid-ventricular candidate, uniform in arc length";

/// Runs the command.
///
/// # Errors
/// Unreadable files, bad params JSON, or any landmark/coarse failure (with its message).
pub fn run(args: LandmarksArgs) -> anyhow::Result<()> {
    let raw: serde_json::Value = match &args.params {
        Some(json) => serde_json::from_str(json).context("--params is not JSON")?,
        None => serde_json::json!({}),
    };
    let mut params: LandmarkStageParams =
        serde_json::from_value(raw.clone()).context("--params is not valid landmark settings")?;
    let image = match &args.spect_image {
        Some(path) => Some(
            crate::imaging::read_nifti(path, &crate::imaging::LoadOptions::default())
                .with_context(|| format!("reading {}", path.display()))?,
        ),
        None => None,
    };
    if image.is_some() && raw.pointer("/spect/septum").is_none() {
        params.spect.septum = spect::SeptumCue::patient_frame();
    }
    let cta_lv = read_points(&args.cta_lv)?;
    let cta_rv = read_points(&args.cta_rv)?;
    let spect_lv = read_points(&args.spect_lv)?;
    let cta = cta::detect(&cta_lv, &cta_rv, &params.cta).context("CTA landmarks")?;
    let context = spect::SpectContext {
        image: image.as_ref(),
        cta: Some(spect::CtaFrame::from(&cta)),
        lv_axis: None,
    };
    let spect =
        spect::detect_in_context(&spect_lv, &context, &params.spect).context("SPECT landmarks")?;
    let coarse = coarse_register(
        &spect.kept_points,
        &cta_lv,
        &spect.landmarks,
        &cta.landmarks,
        &params.coarse,
    )
    .context("coarse registration")?;
    let m = coarse.spect_to_cta.to_matrix();
    let matrix = std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]));
    let registered: Vec<Point3<f64>> = spect_lv
        .iter()
        .map(|p| coarse.spect_to_cta.apply(p))
        .collect();
    let report = Report {
        landmark_order: ORDER,
        params: &params,
        cta: &cta,
        spect: &spect,
        coarse: &coarse,
        spect_to_cta_matrix: matrix,
        registered_spect_landmarks: spect
            .landmarks
            .ordered()
            .iter()
            .map(|p| coarse.spect_to_cta.apply(p))
            .collect(),
        registered_surface_residual: surface_residual(&registered, &cta_lv)?,
    };
    let json = serde_json::to_string_pretty(&report)?;
    match &args.out {
        Some(path) => {
            std::fs::write(path, json).with_context(|| format!("writing {}", path.display()))?
        }
        None => println!("{json}"),
    }
    if let Some(path) = &args.debug_png {
        let png = crate::landmarks::debug_png(
            &cta_lv,
            &cta_rv,
            &spect_lv,
            &cta,
            &spect,
            Some(&|p: &Point3<f64>| coarse.spect_to_cta.apply(p)),
        );
        std::fs::write(path, png).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
