//! `cardiofuse eval`: `eval --cohort DIR …` (or `eval cohort --cohort DIR …`)
//! runs the cohort evaluation; `eval segmentation …` measures the U-Nets;
//! `eval tables --results FILE` redraws the tables and plots from a CSV.

use super::json_argument;
use super::segmentation::EvalSegmentationArgs;
use crate::evaluation::case::{list_cases, CohortCase};
use crate::evaluation::leakage::{
    check_cohort, default_registry_path, read_case_patient, CasePatient, CohortRegistry, Patient,
    Purpose, TrainingSet,
};
use crate::evaluation::results::{from_csv, ResultRow};
use crate::evaluation::run::{evaluate_cohort, CaseOutcome, EvaluationSettings, GivenParams};
use crate::evaluation::segmentation::cohort::CaseSource;
use crate::evaluation::tables::display_name;
use crate::evaluation::write_outputs;
use crate::phantom::cohort_case_seed;
use crate::phantom::output::files;
use crate::pipeline::LandmarkStageParams;
use crate::registration::Method;
use crate::segmentation::card::ModelCard;
use crate::segmentation::{ModelPool, ModelsConfig, OrtRuntime};
use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use std::collections::BTreeSet;
use std::path::Path;
use std::path::PathBuf;
use std::time::Instant;

/// `cardiofuse eval`: the cohort evaluation's flags directly, or a subcommand.
#[derive(Debug, Clone, Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct EvalArgs {
    /// What to measure (without one: the cohort evaluation).
    #[command(subcommand)]
    pub command: Option<EvalCommand>,
    /// Cohort evaluation options (`cardiofuse eval --cohort DIR …`).
    #[command(flatten)]
    pub cohort: Option<CohortEvalArgs>,
}

/// Subcommands of `eval`.
#[derive(Debug, Clone, Subcommand)]
pub enum EvalCommand {
    /// The whole pipeline on a phantom cohort: the paper's Tables 1 and 2 (same as `eval --cohort`).
    Cohort(CohortEvalArgs),
    /// Dice per class, surface distance and timings of the segmentation models.
    Segmentation(EvalSegmentationArgs),
    /// Rewrite tables.md and the box plots from a results.csv.
    Tables(TablesArgs),
}

/// Arguments of the cohort evaluation.
#[derive(Debug, Clone, Args)]
pub struct CohortEvalArgs {
    /// Cohort folder written by `cardiofuse phantom cohort --out DIR` (NIfTI images).
    #[arg(long, required = true)]
    pub cohort: Option<PathBuf>,
    /// Fine methods: `all` or a comma-separated list of icp, sicp, cpd-rigid,
    /// cpd-affine, bcpd++, ffd, clureg (default parameters).
    #[arg(long, default_value = "all")]
    pub methods: String,
    /// Method parameters: a JSON object from method name to its parameters
    /// (as `register --params`), or `@FILE` to read it from a file; methods
    /// not named keep their defaults.
    #[arg(long)]
    pub method_params: Option<String>,
    /// Landmark and coarse settings as a job's `landmarks` object (JSON, or
    /// `@FILE`); fields not given keep the job defaults.
    #[arg(long)]
    pub landmark_params: Option<String>,
    /// Only the rows without the coarse stage (Table 2). Default: both settings.
    #[arg(long, conflicts_with = "coarse_only")]
    pub no_coarse: bool,
    /// Only the rows with the coarse stage (Table 1).
    #[arg(long)]
    pub coarse_only: bool,
    /// Skip the Dice of the resampled SPECT myocardium (saves resampling time).
    #[arg(long)]
    pub no_dice: bool,
    /// Keep each case's segmented surfaces (PLY) and landmark stage (JSON)
    /// under this folder, to look into a failure.
    #[arg(long)]
    pub debug_dir: Option<PathBuf>,
    /// Use only the first N cases of the cohort.
    #[arg(long)]
    pub limit: Option<usize>,
    /// Output folder for results.csv, tables.md and box_*.png.
    #[arg(long, default_value = "eval-out")]
    pub out: PathBuf,
    /// Cases evaluated at the same time (each with its own ONNX Runtime session).
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// libonnxruntime.so (default: $ORT_DYLIB_PATH).
    #[arg(long, env = "ORT_DYLIB_PATH")]
    pub ort_dylib_path: Option<PathBuf>,
    /// CTA model card.
    #[arg(long, default_value = "models/cta_unet.json")]
    pub cta_card: PathBuf,
    /// SPECT model card.
    #[arg(long, default_value = "models/spect_unet.json")]
    pub spect_card: PathBuf,
    /// Why this run uses the cohort: `evaluation` (figures to report; refused
    /// on training or registered tuning patients) or `tuning` (choosing
    /// parameters; refused on training or registered evaluation patients).
    #[arg(long, value_enum, default_value_t = Purpose::Evaluation)]
    pub purpose: Purpose,
    /// The cohort registry (default: `docs/evaluation/cohorts.json` when it exists).
    #[arg(long)]
    pub cohort_registry: Option<PathBuf>,
}

/// Arguments of `eval tables`.
#[derive(Debug, Clone, Args)]
pub struct TablesArgs {
    /// A results.csv written by `cardiofuse eval`.
    #[arg(long)]
    pub results: PathBuf,
    /// Output folder (default: the CSV's folder).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Parses `--methods` with the parameters of `--method-params` (JSON text,
/// or `@FILE`): every key must be one of the methods asked for. Also returns,
/// per method, the names of the parameters given (the coarse-stage defaults
/// leave those alone).
///
/// # Errors
/// As [`parse_methods`]; unreadable or malformed parameters, or parameters
/// for a method not asked for.
pub fn parse_methods_with_params(
    spec: &str,
    params: Option<&str>,
) -> Result<(Vec<Method>, GivenParams)> {
    let methods = parse_methods(spec)?;
    let Some(params) = params else {
        return Ok((methods, GivenParams::new()));
    };
    let serde_json::Value::Object(map) = json_argument(params, "--method-params")? else {
        bail!("--method-params must be a JSON object from method name to parameters");
    };
    for key in map.keys() {
        if !methods.iter().any(|m| m.name() == key) {
            bail!("--method-params names {key:?}, which is not among --methods");
        }
    }
    let methods = methods
        .into_iter()
        .map(|m| match map.get(m.name()) {
            Some(p) => Method::from_name(m.name(), Some(p.clone()))
                .with_context(|| format!("--method-params for {}", m.name())),
            None => Ok(m),
        })
        .collect::<Result<Vec<Method>>>()?;
    // from_name has accepted each value, so each is an object
    let given = map
        .into_iter()
        .map(|(method, p)| {
            let names = p
                .as_object()
                .map(|o| o.keys().cloned().collect())
                .unwrap_or_default();
            (method, names)
        })
        .collect();
    Ok((methods, given))
}

/// Parses `--methods`.
///
/// # Errors
/// An unknown method name (the message lists the valid ones).
pub fn parse_methods(spec: &str) -> Result<Vec<Method>> {
    let names: Vec<&str> = if spec.trim() == "all" {
        Method::NAMES.to_vec()
    } else {
        spec.split(',')
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .collect()
    };
    if names.is_empty() {
        bail!(
            "--methods is empty; give `all` or names from {}",
            Method::NAMES.join(", ")
        );
    }
    names
        .iter()
        .map(|n| Method::from_name(n, None).map_err(anyhow::Error::from))
        .collect()
}

/// Runs `cardiofuse eval …`.
///
/// # Errors
/// Bad arguments, an unusable cohort, runtime/model loading failures, unwritable output.
pub fn run(args: EvalArgs) -> Result<()> {
    match (args.command, args.cohort) {
        (Some(EvalCommand::Segmentation(a)), _) => super::segmentation::run_eval(&a),
        (Some(EvalCommand::Cohort(a)), _) | (None, Some(a)) => run_cohort(&a),
        (Some(EvalCommand::Tables(a)), _) => run_tables(&a),
        (None, None) => bail!("give --cohort DIR, or a subcommand (see --help)"),
    }
}

/// One progress line per finished case, with elapsed time and the remaining
/// time extrapolated from the cases done so far.
fn progress_line(started: Instant, n: usize, total: usize, o: &CaseOutcome) {
    let elapsed = started.elapsed().as_secs_f64();
    let eta = elapsed / n.max(1) as f64 * total.saturating_sub(n) as f64;
    let failed = o.rows.iter().filter(|r| r.ae_deg.is_none()).count();
    let no_dice = o.rows.iter().filter(|r| r.dice.is_none()).count();
    let mean = |coarse: bool| {
        let v: Vec<f64> = o
            .rows
            .iter()
            .filter(|r| r.coarse == coarse)
            .filter_map(|r| r.ae_deg)
            .collect();
        (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
    };
    let best = o
        .rows
        .iter()
        .filter(|r| r.coarse)
        .filter_map(|r| r.mpe_mm.map(|m| (m, &r.method)))
        .min_by(|a, b| a.0.total_cmp(&b.0));
    let seg = o.rows.iter().find_map(|r| r.segmentation_s);
    let f = |v: Option<f64>, unit: &str| v.map_or("-".into(), |v| format!("{v:.1}{unit}"));
    eprintln!(
        "[{n}/{total}, {:.0} s elapsed, ~{:.0} s left] {}: {:.1} s (segmentation {}), mean AE coarse {} / no coarse {}, best MPE {}, {} of {} rows failed, {} without Dice{}",
        elapsed,
        eta,
        o.case,
        o.seconds,
        f(seg, " s"),
        f(mean(true), "°"),
        f(mean(false), "°"),
        best.map_or("-".into(), |(m, name)| format!("{m:.2} mm ({})", display_name(name))),
        failed,
        o.rows.len(),
        no_dice,
        o.rows
            .iter()
            .find_map(|r| r.error.as_ref())
            .map(|e| format!(": first problem: {e}"))
            .unwrap_or_default()
    );
}

fn run_cohort(args: &CohortEvalArgs) -> Result<()> {
    let Some(cohort) = &args.cohort else {
        bail!("--cohort DIR is required");
    };
    let (methods, given_params) =
        parse_methods_with_params(&args.methods, args.method_params.as_deref())?;
    let mut cases = list_cases(cohort)?;
    if let Some(limit) = args.limit {
        cases.truncate(limit.max(1));
    }
    let provenance = check_cohort_use(
        cohort,
        &cases,
        &[&args.cta_card, &args.spect_card],
        args.cohort_registry.as_deref(),
        args.purpose,
    )?;
    let settings = EvaluationSettings {
        methods,
        with_coarse: !args.no_coarse,
        without_coarse: !args.coarse_only,
        dice: !args.no_dice,
        given_params,
        debug_dir: args.debug_dir.clone(),
        landmarks: landmark_settings(args.landmark_params.as_deref())?,
        ..EvaluationSettings::default()
    };
    let threads = args.threads.max(1);
    let config = ModelsConfig {
        ort_dylib_path: args.ort_dylib_path.clone(),
        cta_card: args.cta_card.clone(),
        spect_card: args.spect_card.clone(),
        intra_threads: 1,
        sessions: threads,
        ..ModelsConfig::default()
    };
    let runtime = OrtRuntime::load(config.ort_dylib_path.as_deref())?;
    let pool = ModelPool::load(&runtime, &config)?;
    eprintln!(
        "evaluating {} cases of {} with {} × {:?} (coarse settings), {threads} at a time; ONNX Runtime {}",
        cases.len(),
        cohort.display(),
        settings
            .methods
            .iter()
            .map(|m| m.name())
            .collect::<Vec<_>>()
            .join(","),
        settings.coarse_settings(),
        runtime.version()
    );
    let t = Instant::now();
    let rows = evaluate_cohort(&cases, &pool, &settings, threads, &|n, total, o| {
        progress_line(t, n, total, o)
    });
    let heading = format!(
        "Cohort evaluation: {} ({} cases, {:.0} s wall on {threads} workers)\n\n{provenance}",
        cohort.display(),
        cases.len(),
        t.elapsed().as_secs_f64()
    );
    for path in write_outputs(&rows, &args.out, &heading)? {
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}

/// The training patients named by the model cards at `cards`.
///
/// # Errors
/// An unreadable card, or one whose `training.data` is malformed.
pub fn training_sets(cards: &[&PathBuf]) -> Result<Vec<TrainingSet>> {
    cards
        .iter()
        .map(|path| {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading model card {}", path.display()))?;
            let card = ModelCard::parse(&text, path)?;
            TrainingSet::from_card(&card).map_err(anyhow::Error::msg)
        })
        .collect()
}

/// The registry at `given`, else the default one when it exists (`None` when
/// there is none: only the training-set check can run).
///
/// # Errors
/// A registry that was given but is missing, or one that is malformed.
pub fn load_registry(given: Option<&Path>) -> Result<Option<(PathBuf, CohortRegistry)>> {
    let path = match given {
        Some(p) => p.to_path_buf(),
        None => match default_registry_path() {
            Some(p) => p,
            None => return Ok(None),
        },
    };
    Ok(Some((path.clone(), CohortRegistry::read(&path)?)))
}

/// Refuses a cohort whose cases are spoken for (see [`check_cohort`]) and
/// returns the provenance lines for the tables: purpose, family, base seed,
/// registry entry.
fn check_cohort_use(
    cohort: &Path,
    cases: &[CohortCase],
    cards: &[&PathBuf],
    registry: Option<&Path>,
    purpose: Purpose,
) -> Result<String> {
    let patients: Vec<CasePatient> = cases
        .iter()
        .map(|c| read_case_patient(&c.name, &c.dir.join(files::TRUTH)))
        .collect::<Result<_, _>>()?;
    let training = training_sets(cards)?;
    let registry = load_registry(registry)?;
    let empty = CohortRegistry::default();
    let (registry_path, registry_ref) = match &registry {
        Some((p, r)) => (Some(p), r),
        None => (None, &empty),
    };
    check_cohort(cohort, &patients, &training, registry_ref, purpose)?;
    let set: BTreeSet<Patient> = patients.iter().map(|c| c.patient.clone()).collect();
    let families: BTreeSet<&str> = set.iter().map(|p| p.family.as_str()).collect();
    let base_seed = std::fs::read_to_string(cohort.join("cohort.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| v.get("base_seed").and_then(|s| s.as_u64()));
    let registered = match (registry_path, registry_ref.find(&set)) {
        (None, _) => "no cohort registry found: only the training-set check ran".to_string(),
        (Some(p), Some(c)) => format!("registered in {} as {:?}", p.display(), c.name),
        (Some(p), None) => format!("not registered in {}", p.display()),
    };
    let line = format!(
        "Purpose: {}. Family: {}; cohort base seed: {}; {} cases; {registered}. \
         Checked disjoint from the training patients of {} and from every registered {} cohort.",
        purpose.name(),
        families.into_iter().collect::<Vec<_>>().join(", "),
        base_seed.map_or("unknown (no cohort.json)".into(), |s| s.to_string()),
        patients.len(),
        training
            .iter()
            .map(|t| t.model.as_str())
            .collect::<Vec<_>>()
            .join(" and "),
        match purpose {
            Purpose::Evaluation => "tuning",
            Purpose::Tuning => "evaluation",
        }
    );
    eprintln!("{line}");
    Ok(line)
}

/// Refuses `eval segmentation` on cases that are a model's training patients
/// (the held-out figures on the cards must be held out).
///
/// # Errors
/// [`EvaluationError::Leak`](super::EvaluationError::Leak) naming the cases;
/// unreadable cards or truth files.
pub fn check_segmentation_cases(source: &CaseSource, cards: &[&PathBuf]) -> Result<()> {
    let (dir, patients): (PathBuf, Vec<CasePatient>) = match source {
        CaseSource::Folder(dir) => {
            let patients = crate::evaluation::segmentation::dataset::cohort_cases(dir)?
                .iter()
                .map(|case| {
                    let name = case
                        .file_name()
                        .map(|n| n.to_string_lossy().into_owned())
                        .unwrap_or_default();
                    read_case_patient(&name, &case.join(files::TRUTH))
                })
                .collect::<Result<_, _>>()?;
            (dir.clone(), patients)
        }
        CaseSource::Generated {
            family,
            seed,
            first,
            count,
            ..
        } => (
            PathBuf::from(format!("(generated, base seed {seed})")),
            (*first..first.saturating_add(*count))
                .map(|i| CasePatient {
                    case: format!("case-{i:03}"),
                    patient: Patient {
                        family: family.name().to_string(),
                        seed: cohort_case_seed(*seed, i),
                    },
                })
                .collect(),
        ),
    };
    check_cohort(
        &dir,
        &patients,
        &training_sets(cards)?,
        &CohortRegistry::default(),
        Purpose::Evaluation,
    )?;
    Ok(())
}

fn run_tables(args: &TablesArgs) -> Result<()> {
    let text = std::fs::read_to_string(&args.results)
        .with_context(|| format!("reading {}", args.results.display()))?;
    let rows: Vec<ResultRow> = from_csv(&text)?;
    let out = args.out.clone().unwrap_or_else(|| {
        args.results
            .parent()
            .map(|p| p.to_path_buf())
            .unwrap_or_else(|| PathBuf::from("."))
    });
    let heading = format!("Cohort evaluation: {}", args.results.display());
    for path in write_outputs(&rows, &out, &heading)? {
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}

/// The `--landmark-params` settings, parsed as a job's `landmarks` object.
fn landmark_settings(given: Option<&str>) -> Result<LandmarkStageParams> {
    let raw = given
        .map(|text| json_argument(text, "--landmark-params"))
        .transpose()?;
    Ok(LandmarkStageParams::from_job_json(raw.as_ref())?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn landmark_params_reach_the_settings_and_unknown_fields_are_refused() {
        let p = landmark_settings(Some(r#"{"spect": {"axis_from_image": false}}"#)).unwrap();
        assert!(!p.spect.axis_from_image);
        // the job default septum cue stays when the cue is not given
        assert!(matches!(
            p.spect.septum,
            crate::landmarks::spect::SeptumCue::PatientFrame { .. }
        ));
        assert!(landmark_settings(None).unwrap().spect.axis_from_image);
        assert!(landmark_settings(Some(r#"{"spect": {"axis_from_imag": false}}"#)).is_err());
        assert!(landmark_settings(Some("not json")).is_err());
    }
    use clap::Parser;

    #[derive(Debug, Parser)]
    struct Cli {
        #[command(subcommand)]
        command: Top,
    }

    #[derive(Debug, Subcommand)]
    enum Top {
        Eval(EvalArgs),
    }

    fn parse(args: &[&str]) -> Result<EvalArgs, clap::Error> {
        let mut all = vec!["cardiofuse", "eval"];
        all.extend_from_slice(args);
        Cli::try_parse_from(all).map(|c| match c.command {
            Top::Eval(a) => a,
        })
    }

    #[test]
    fn eval_takes_the_cohort_flags_directly_or_a_subcommand() {
        let a = parse(&[
            "--cohort",
            "/c",
            "--methods",
            "icp,cpd-rigid",
            "--no-coarse",
        ])
        .unwrap();
        let c = a.cohort.expect("flattened args");
        assert!(a.command.is_none());
        assert_eq!(c.cohort, Some(PathBuf::from("/c")));
        assert!(c.no_coarse && !c.coarse_only);
        let a = parse(&["cohort", "--cohort", "/c"]).unwrap();
        assert!(matches!(a.command, Some(EvalCommand::Cohort(_))));
        let a = parse(&[
            "segmentation",
            "--preset",
            "small",
            "--seed",
            "3",
            "--count",
            "2",
        ])
        .unwrap();
        assert!(matches!(a.command, Some(EvalCommand::Segmentation(_))));
        let a = parse(&["segmentation", "--cohort", "/c"]).unwrap();
        assert!(matches!(a.command, Some(EvalCommand::Segmentation(_))));
        assert!(parse(&["--cohort", "/c", "--no-coarse", "--coarse-only"]).is_err());
    }

    #[test]
    fn method_params_apply_to_the_named_methods_only() {
        let (methods, given) =
            parse_methods_with_params("icp,bcpd++", Some(r#"{"bcpd++": {"lambda": 200.0}}"#))
                .unwrap();
        assert_eq!(methods[0], Method::from_name("icp", None).unwrap());
        assert_eq!(methods[1].params_json()["lambda"], 200.0);
        assert_eq!(given.len(), 1);
        assert_eq!(given["bcpd++"], ["lambda"]);
        // a method not asked for, an unknown parameter, not an object: refused
        assert!(parse_methods_with_params("icp", Some(r#"{"bcpd++": {}}"#)).is_err());
        assert!(parse_methods_with_params("icp", Some(r#"{"icp": {"nope": 1}}"#)).is_err());
        assert!(parse_methods_with_params("icp", Some("[1]")).is_err());
    }

    #[test]
    fn methods_parse_by_name_and_unknown_ones_are_refused() {
        assert_eq!(parse_methods("all").unwrap().len(), Method::NAMES.len());
        let two = parse_methods("icp, cpd-rigid").unwrap();
        assert_eq!(
            two.iter().map(|m| m.name()).collect::<Vec<_>>(),
            ["icp", "cpd-rigid"]
        );
        let err = parse_methods("icp,foo").unwrap_err().to_string();
        assert!(err.contains("foo"), "{err}");
        assert!(parse_methods(",").is_err());
    }
}
