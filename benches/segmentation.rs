//! Segmentation and whole-pipeline timing on a generated study: phantom
//! generation, CTA U-Net (slice-wise) and SPECT U-Net (polar) through ONNX
//! Runtime, then one automatic job (BCPD++) with its per-stage wall times.
//! Prints figures; asserts nothing about time.
//!
//! ```sh
//! bash scripts/setup.sh   # the ONNX Runtime library
//! cargo bench --bench segmentation            # standard preset: CTA 512×512×256
//! ```
//! Without `--bench` (as under `cargo test --all-targets`) it smoke-runs the
//! small preset once. Env: `ORT_DYLIB_PATH` (default: `./.venv`),
//! `CARDIOFUSE_BENCH_REPEATS` (default 3), `CARDIOFUSE_BENCH_THREADS` (default 2).

use cardiofuse::cancel::CancelFlag;
use cardiofuse::imaging::{write_nifti_gz, LoadOptions};
use cardiofuse::phantom::{self, PhantomConfig, Preset};
use cardiofuse::pipeline::{
    run_with, JobOptions, JobSpec, NoProgress, PipelineRequest, SegmentationModels,
};
use cardiofuse::segmentation::{
    segment_cta, segment_spect, ModelPool, Models, ModelsConfig, OrtRuntime, SegmentOptions,
};
use std::sync::Arc;
use std::time::Instant;

fn env(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn main() {
    let full = std::env::args().any(|a| a == "--bench");
    let repeats = if full {
        env("CARDIOFUSE_BENCH_REPEATS", 3)
    } else {
        1
    };
    let threads = env("CARDIOFUSE_BENCH_THREADS", 2);
    let preset = if full {
        Preset::Standard
    } else {
        Preset::Small
    };
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global()
        .expect("thread pool");
    let config = ModelsConfig {
        intra_threads: threads,
        ..ModelsConfig::default()
    };
    let runtime = match OrtRuntime::load(config.ort_dylib_path.as_deref()) {
        Ok(r) => r,
        Err(e) => {
            // the figures need the runtime; say so instead of printing nothing
            eprintln!("segmentation bench: no ONNX Runtime ({e}); run scripts/setup.sh");
            if full {
                std::process::exit(1);
            }
            return;
        }
    };
    let mut models = Models::load(&runtime, &config).expect("committed models load");

    let t = Instant::now();
    let p = phantom::generate(&PhantomConfig::preset(
        preset,
        phantom::cohort_case_seed(3, 0),
    ))
    .expect("phantom");
    let generate_s = t.elapsed().as_secs_f64();
    println!(
        "preset {preset:?}: CTA {:?} at {:?} mm, SPECT {:?} at {:?} mm; {threads} threads; phantom generated in {generate_s:.2} s",
        p.cta.geometry.dims, p.cta.geometry.spacing, p.spect.geometry.dims, p.spect.geometry.spacing
    );
    let options = SegmentOptions::default();
    let (mut cta_s, mut spect_s) = (Vec::new(), Vec::new());
    for _ in 0..repeats {
        let t = Instant::now();
        let c = segment_cta(&p.cta, &mut models, &options).expect("CTA segmentation");
        cta_s.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        let s = segment_spect(&p.spect, &mut models, &options).expect("SPECT segmentation");
        spect_s.push(t.elapsed().as_secs_f64());
        assert!(!c.lv_surface.is_empty() && !s.lv_surface.is_empty());
    }
    let min = |v: &[f64]| v.iter().cloned().fold(f64::INFINITY, f64::min);
    println!(
        "segment_cta   min {:.3} s over {repeats} (all {:?})",
        min(&cta_s),
        cta_s.iter().map(|s| format!("{s:.3}")).collect::<Vec<_>>()
    );
    println!(
        "segment_spect min {:.3} s over {repeats} (all {:?})",
        min(&spect_s),
        spect_s
            .iter()
            .map(|s| format!("{s:.3}"))
            .collect::<Vec<_>>()
    );
    drop(models);

    // one whole automatic job on the same study
    let dir = tempfile::tempdir().expect("temp dir");
    write_nifti_gz(&dir.path().join("cta.nii.gz"), &p.cta).expect("write CTA");
    write_nifti_gz(&dir.path().join("spect.nii.gz"), &p.spect).expect("write SPECT");
    let out = dir.path().join("out");
    std::fs::create_dir_all(&out).expect("output dir");
    let pool = ModelPool::load(&runtime, &config).expect("model pool");
    let request = PipelineRequest {
        cta_volume: dir.path().join("cta.nii.gz"),
        spect_volume: dir.path().join("spect.nii.gz"),
        options: JobSpec::parse(JobOptions {
            truth: Some(Box::new(p.truth.clone())),
            ..JobOptions::default()
        })
        .expect("default options with a truth"),
        output_dir: out,
        load_options: LoadOptions::default(),
        job_id: "bench".into(),
    };
    let t = Instant::now();
    let result = run_with(
        &request,
        &SegmentationModels::Loaded(Arc::new(pool)),
        &NoProgress,
        &CancelFlag::new(),
    )
    .expect("automatic job");
    println!(
        "automatic job (bcpd++) {:.2} s: {}",
        t.elapsed().as_secs_f64(),
        result
            .stage_seconds
            .iter()
            .map(|(s, t)| format!("{s} {t:.2}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    for m in result.metrics.iter().filter(|m| m.name.contains("truth")) {
        println!("  {} = {:.2} {}", m.name, m.value, m.unit);
    }
}
