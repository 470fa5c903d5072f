//! `cardiofuse eval segmentation` (Dice, surface distance and timings of the
//! segmentation models against phantom truth) and `cardiofuse segmentation
//! dataset` (network-ready training samples). `training/make_models.py` calls
//! both; their flags are part of that script's contract.

use super::phantom::FamilyArg;
use crate::evaluation::segmentation::cohort::{evaluate_cohort, export_training_data, CaseSource};
use crate::evaluation::segmentation::dataset::{check_training_spec, TrainingSpec};
use crate::phantom::Preset;
use crate::segmentation::{Models, ModelsConfig, OrtRuntime, SegmentOptions};
use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use std::path::PathBuf;

/// Phantom preset of generated cases.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PresetArg {
    /// CTA 512×512×256, SPECT 64³.
    Standard,
    /// CTA 128×128×96, SPECT 64³.
    Small,
}

impl From<PresetArg> for Preset {
    fn from(p: PresetArg) -> Preset {
        match p {
            PresetArg::Standard => Preset::Standard,
            PresetArg::Small => Preset::Small,
        }
    }
}

/// Cases from a cohort folder, or generated in memory from a seed.
#[derive(Debug, Clone, Args)]
pub struct CasesArgs {
    /// Cohort folder written by `cardiofuse phantom cohort`.
    #[arg(long, conflicts_with_all = ["preset", "seed"])]
    pub cohort: Option<PathBuf>,
    /// Generate cases in memory with this preset (instead of --cohort).
    #[arg(long, value_enum)]
    pub preset: Option<PresetArg>,
    /// Generator family of generated cases.
    #[arg(long, value_enum, default_value = "basic", conflicts_with = "cohort")]
    pub family: FamilyArg,
    /// Cohort base seed for generated cases.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// First generated case index.
    #[arg(long, default_value_t = 0)]
    pub first: u64,
    /// Number of generated cases.
    #[arg(long, default_value_t = 4)]
    pub count: u64,
}

impl CasesArgs {
    /// Where the cases come from.
    ///
    /// # Errors
    /// Neither `--cohort` nor `--preset` given.
    pub fn source(&self) -> Result<CaseSource> {
        Ok(match (&self.cohort, self.preset) {
            (Some(dir), _) => CaseSource::Folder(dir.clone()),
            (None, Some(p)) => CaseSource::Generated {
                family: self.family.family(),
                preset: p.into(),
                seed: self.seed,
                first: self.first,
                count: self.count,
            },
            (None, None) => bail!("give --cohort DIR or --preset standard|small"),
        })
    }
}

/// Arguments of `cardiofuse eval segmentation`.
#[derive(Debug, Clone, Args)]
pub struct EvalSegmentationArgs {
    /// Which cases.
    #[command(flatten)]
    pub cases: CasesArgs,
    /// libonnxruntime.so (default: $ORT_DYLIB_PATH).
    #[arg(long, env = "ORT_DYLIB_PATH")]
    pub ort_dylib_path: Option<PathBuf>,
    /// CTA model card.
    #[arg(long, default_value = "models/cta_unet.json")]
    pub cta_card: PathBuf,
    /// SPECT model card.
    #[arg(long, default_value = "models/spect_unet.json")]
    pub spect_card: PathBuf,
    /// ONNX Runtime intra-op threads.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Also write the full report (JSON) here.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// `cardiofuse segmentation …`: model tooling.
#[derive(Debug, Clone, Subcommand)]
pub enum SegmentationCommand {
    /// Write network-ready training samples (.npy) from phantom cases.
    Dataset(DatasetArgs),
}

/// Arguments of `cardiofuse segmentation dataset`.
#[derive(Debug, Clone, Args)]
pub struct DatasetArgs {
    /// Which cases.
    #[command(flatten)]
    pub cases: CasesArgs,
    /// Input specs of both networks.
    #[arg(long, default_value = "training/spec.json")]
    pub spec: PathBuf,
    /// Keep every n-th CTA slice without heart (0: none).
    #[arg(long, default_value_t = 4)]
    pub background_every: usize,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
}

/// Runs `cardiofuse eval segmentation`: one progress line per case on stderr,
/// the JSON report on stdout (and in `--out`).
///
/// # Errors
/// Runtime or model loading failures, unreadable cases, unwritable `--out`.
pub fn run_eval(args: &EvalSegmentationArgs) -> Result<()> {
    let source = args.cases.source()?;
    super::eval::check_segmentation_cases(&source, &[&args.cta_card, &args.spect_card])?;
    let config = ModelsConfig {
        ort_dylib_path: args.ort_dylib_path.clone(),
        cta_card: args.cta_card.clone(),
        spect_card: args.spect_card.clone(),
        intra_threads: args.threads,
        ..ModelsConfig::default()
    };
    let runtime = OrtRuntime::load(config.ort_dylib_path.as_deref())?;
    eprintln!(
        "ONNX Runtime {} from {}",
        runtime.version(),
        runtime.library().display()
    );
    let mut models = Models::load(&runtime, &config)?;
    let report = evaluate_cohort(&source, &mut models, &SegmentOptions::default(), |c| {
        let f = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.4}"));
        eprintln!(
                "{}: CTA {:?} LV dice {} RV dice {} LV surface {} mm ({:.2} s) | SPECT {:?} LV dice {} epicardium {} mm axis {}° apex {} mm ({:.2} s){}",
                c.case,
                c.cta_dims,
                f(c.cta_lv_dice),
                f(c.cta_rv_dice),
                f(c.cta_lv_surface.map(|s| s.mean_mm)),
                c.cta_seconds,
                c.spect_dims,
                f(c.spect_lv_dice),
                f(c.spect_lv_surface.map(|s| s.mean_mm)),
                f(c.spect_axis_error_deg),
                f(c.spect_apex_error_mm),
                c.spect_seconds,
                c.error.as_ref().map(|e| format!(" ERROR {e}")).unwrap_or_default()
            );
    })?;
    let json = serde_json::to_string_pretty(&report)?;
    if let Some(out) = &args.out {
        std::fs::write(out, &json).with_context(|| format!("writing {}", out.display()))?;
    }
    println!("{json}");
    Ok(())
}

/// Runs `cardiofuse segmentation …`.
///
/// # Errors
/// Unreadable or invalid spec, unreadable cases, unwritable output.
pub fn run(command: &SegmentationCommand) -> Result<()> {
    match command {
        SegmentationCommand::Dataset(args) => run_dataset(args),
    }
}

fn run_dataset(args: &DatasetArgs) -> Result<()> {
    let text = std::fs::read_to_string(&args.spec)
        .with_context(|| format!("reading {}", args.spec.display()))?;
    let spec: TrainingSpec =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", args.spec.display()))?;
    check_training_spec(&spec).map_err(anyhow::Error::msg)?;
    let summary = export_training_data(
        &args.cases.source()?,
        &spec,
        args.background_every,
        &args.out,
    )?;
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}
