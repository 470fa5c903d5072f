//! `cardiofuse phantom …`: generate one study or a cohort.

use crate::phantom::output::{write_study, OutputFormat};
use crate::phantom::{cohort_case_seed, generate, Family, PhantomConfig, Preset};
use anyhow::Context;
use clap::{Args, Subcommand, ValueEnum};
use std::path::PathBuf;
use std::time::Instant;

/// Grid preset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PresetArg {
    /// CTA 512×512×256 @ 0.4×0.4×0.5 mm, SPECT 64³ @ 6.4 mm.
    Standard,
    /// CTA 128×128×96 @ 1.6×1.6×2 mm, SPECT 64³ @ 3.2 mm.
    Small,
}

/// Generator family.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum FamilyArg {
    /// The original generator (axis-aligned short-axis SPECT, centred heart).
    Basic,
    /// Clinical variety: oblique short-axis or transaxial SPECT, hot foci,
    /// adult LV sizes, CTA fields of view, slice orders, patient positions.
    Clinical,
}

impl FamilyArg {
    /// The library's family.
    pub fn family(self) -> Family {
        match self {
            FamilyArg::Basic => Family::Basic,
            FamilyArg::Clinical => Family::Clinical,
        }
    }
}

/// Image formats to write.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum FormatArg {
    /// NIfTI images.
    Nifti,
    /// DICOM images.
    Dicom,
    /// Both.
    Both,
}

/// Options shared by a single study and a cohort.
#[derive(Debug, Clone, Args)]
pub struct StudyOptions {
    /// Output directory (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// Seed: the same seed gives the same study.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Grid sizes.
    #[arg(long, value_enum, default_value_t = PresetArg::Standard)]
    pub preset: PresetArg,
    /// Generator family (same seed, different family: a different patient).
    #[arg(long, value_enum, default_value_t = FamilyArg::Basic)]
    pub family: FamilyArg,
    /// Image formats (labels, truth.json and surfaces are always written).
    #[arg(long, value_enum, default_value_t = FormatArg::Both)]
    pub format: FormatArg,
    /// Also write preview.png (CTA and SPECT planes).
    #[arg(long)]
    pub preview: bool,
}

/// `cardiofuse phantom`: one study, or `phantom cohort` for many.
#[derive(Debug, Clone, Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct PhantomArgs {
    /// `cohort` to generate several patients.
    #[command(subcommand)]
    pub command: Option<PhantomCommand>,
    /// Single-study options.
    #[command(flatten)]
    pub study: Option<StudyOptions>,
}

/// Subcommands of `phantom`.
#[derive(Debug, Clone, Subcommand)]
pub enum PhantomCommand {
    /// Generate `--count` studies in DIR/case_NNN with seeds derived from `--seed`.
    Cohort {
        /// Number of studies.
        #[arg(long, default_value_t = 60)]
        count: usize,
        /// Study options (the seed is the cohort's base seed).
        #[command(flatten)]
        study: StudyOptions,
    },
}

fn config_of(o: &StudyOptions, seed: u64) -> PhantomConfig {
    let preset = match o.preset {
        PresetArg::Standard => Preset::Standard,
        PresetArg::Small => Preset::Small,
    };
    PhantomConfig::family_preset(o.family.family(), preset, seed)
}

fn format_of(o: &StudyOptions) -> OutputFormat {
    match o.format {
        FormatArg::Nifti => OutputFormat::Nifti,
        FormatArg::Dicom => OutputFormat::Dicom,
        FormatArg::Both => OutputFormat::Both,
    }
}

fn one(o: &StudyOptions, seed: u64, dir: &std::path::Path) -> anyhow::Result<()> {
    let t0 = Instant::now();
    let phantom =
        generate(&config_of(o, seed)).with_context(|| format!("generating seed {seed}"))?;
    let t1 = Instant::now();
    write_study(&phantom, dir, format_of(o), o.preview)
        .with_context(|| format!("writing {}", dir.display()))?;
    let t2 = Instant::now();
    let stages: Vec<String> = phantom
        .timings
        .iter()
        .map(|(name, s)| format!("{name} {s:.2} s"))
        .collect();
    println!(
        "{} seed {seed} -> {}: generated in {:.2} s [{}], written in {:.2} s ({} defects, scale {:.3})",
        o.family.family().name(),
        dir.display(),
        (t1 - t0).as_secs_f64(),
        stages.join(", "),
        (t2 - t1).as_secs_f64(),
        phantom.truth.defects.len(),
        phantom.truth.spect_to_cta.similarity_spect_to_cta.scale
    );
    Ok(())
}

/// Runs `cardiofuse phantom …`.
///
/// # Errors
/// Generation or writing failures, with the seed and directory in the context.
pub fn run(args: PhantomArgs) -> anyhow::Result<()> {
    match (args.command, args.study) {
        (Some(PhantomCommand::Cohort { count, study }), _) => {
            std::fs::create_dir_all(&study.out)
                .with_context(|| format!("creating {}", study.out.display()))?;
            let mut manifest = Vec::new();
            for index in 0..count {
                let seed = cohort_case_seed(study.seed, index as u64);
                let name = format!("case_{index:03}");
                one(&study, seed, &study.out.join(&name))?;
                manifest.push(serde_json::json!({"case": name, "seed": seed}));
            }
            let path = study.out.join("cohort.json");
            let text = serde_json::to_string_pretty(&serde_json::json!({
                "base_seed": study.seed,
                "family": study.family.family().name(),
                "count": count,
                "cases": manifest,
            }))?;
            std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
            Ok(())
        }
        (None, Some(study)) => one(&study, study.seed, &study.out),
        (None, None) => anyhow::bail!("--out is required"),
    }
}
