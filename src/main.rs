//! `cardiofuse` command line: each subcommand is one enum variant and one
//! match arm calling into the library.

use anyhow::Context;
use cardiofuse::config::Config;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Debug, Parser)]
#[command(
    name = "cardiofuse",
    version,
    about = "SPECT MPI / coronary CTA fusion service"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the HTTP service.
    Serve(Box<Config>),
    /// Write the OpenAPI document (default openapi/openapi.json) and the
    /// JSON Schema of report.json (default openapi/report.schema.json).
    Openapi {
        /// Output file; `-` writes to stdout.
        #[arg(long, default_value = cardiofuse::service::openapi::OPENAPI_PATH)]
        out: PathBuf,
        /// Output file of the report.json schema; `-` writes to stdout.
        #[arg(long, default_value = cardiofuse::pipeline::job_report::REPORT_SCHEMA_PATH)]
        report_schema: PathBuf,
    },
    /// Registers a source point file onto a target point file (fine registration).
    Register(cardiofuse::cli::register::RegisterArgs),
    /// Generate synthetic paired CTA/SPECT studies with ground truth.
    Phantom(cardiofuse::cli::phantom::PhantomArgs),
    /// Landmarks of both modalities and the coarse SPECT → CTA similarity, as JSON.
    Landmarks(cardiofuse::cli::landmarks::LandmarksArgs),
    /// Measure against phantom ground truth: `eval --cohort DIR` runs the whole
    /// pipeline on a cohort (the paper's Tables 1 and 2); `eval segmentation` the U-Nets.
    Eval(Box<cardiofuse::cli::eval::EvalArgs>),
    /// Segmentation model tooling (training data export).
    Segmentation {
        /// What to do.
        #[command(subcommand)]
        what: cardiofuse::cli::segmentation::SegmentationCommand,
    },
    /// Static API tokens for `serve --auth static`: create, list, revoke.
    Tokens {
        /// What to do.
        #[command(subcommand)]
        what: cardiofuse::auth::cli::TokensCommand,
    },
    /// The audit trail: `audit verify` checks its hash chain.
    Audit {
        /// What to do.
        #[command(subcommand)]
        what: cardiofuse::auth::cli::AuditCommand,
    },
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Serve(config) => serve(*config),
        Command::Openapi { out, report_schema } => {
            write_text(&out, &cardiofuse::service::openapi::document_json()?)?;
            write_text(
                &report_schema,
                &cardiofuse::pipeline::job_report::report_schema_json()?,
            )
        }
        Command::Register(args) => cardiofuse::cli::register::run(args),
        Command::Phantom(args) => cardiofuse::cli::phantom::run(args),
        Command::Landmarks(args) => cardiofuse::cli::landmarks::run(args),
        Command::Eval(args) => cardiofuse::cli::eval::run(*args),
        Command::Segmentation { what } => cardiofuse::cli::segmentation::run(&what),
        Command::Tokens { what } => cardiofuse::auth::cli::run_tokens(what),
        Command::Audit { what } => cardiofuse::auth::cli::run_audit(what),
    }
}

fn serve(config: Config) -> anyhow::Result<()> {
    cardiofuse::telemetry::init(config.log_format);
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("cardiofuse-io")
        .build()
        .context("starting the async runtime")?;
    runtime.block_on(async {
        let app = cardiofuse::service::Application::build(config).await?;
        tracing::info!(port = app.port(), "listening");
        app.run_until_stopped().await?;
        Ok(())
    })
}

fn write_text(out: &std::path::Path, text: &str) -> anyhow::Result<()> {
    if out.as_os_str() == "-" {
        print!("{text}");
        return Ok(());
    }
    if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    std::fs::write(out, text).with_context(|| format!("writing {}", out.display()))?;
    eprintln!("wrote {}", out.display());
    Ok(())
}
