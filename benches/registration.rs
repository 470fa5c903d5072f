//! Fine-registration benchmark: prints figures, asserts nothing.
//!
//! Cases: a coarse-aligned pair of surface-like clouds (an LV-sized
//! ellipsoidal shell; the target sampled at N points, mapped by a known
//! similarity after a smooth non-rigid warp, with 0.3 mm noise; the source an
//! independent M-point sampling of the unwarped shell). Every method runs
//! with its defaults on 1 and 2 threads (10k/3k), then once on 2 threads at
//! 50k/15k to show memory stays bounded.
//!
//! `cargo bench --bench registration [-- [--quick] [--repeats N] [--sweep]]`:
//! `--quick` skips 50k/15k, `--repeats` sets the runs per figure (median;
//! default 3), `--sweep` adds CPD timings over `kdtree_sigma_fraction`,
//! `--only NAME` (repeatable) runs only those methods, `--threads N` only that
//! thread count.
//!
//! Columns: wall time (median of 3), iterations, true-correspondence error
//! (mean |T(s) − T_true(s)| over source points, mm; rigid models cannot undo
//! the warp, so their floor is the warp's non-affine part) and the RMS
//! nearest-target residual (mm).

use cardiofuse::cancel::CancelFlag;
use cardiofuse::pointcloud::synthetic::{ellipsoid_shell, noisy_with_outliers, smooth_warp};
use cardiofuse::registration::{Method, Similarity};
use nalgebra::{Point3, Vector3};
use std::time::Instant;

struct Case {
    source: Vec<Point3<f64>>,
    target: Vec<Point3<f64>>,
    truth: Similarity,
}

fn case(target_points: usize, source_points: usize) -> Case {
    let truth = Similarity::from_scaled_axis(
        Vector3::new(0.04, -0.05, 0.06),
        1.04,
        Vector3::new(2.0, -1.5, 2.5),
    );
    let surface = ellipsoid_shell(target_points, 101);
    let target = noisy_with_outliers(&surface, |p| truth.apply(&smooth_warp(p)), 0.3, 0.0, 102);
    let source = ellipsoid_shell(source_points, 103);
    Case {
        source,
        target,
        truth,
    }
}

fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

fn run(case: &Case, method: &Method, threads: usize, repeats: usize) {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("thread pool");
    let registrar = method.registrar();
    let mut times = Vec::new();
    let mut last = None;
    for _ in 0..repeats {
        let start = Instant::now();
        let reg = pool
            .install(|| registrar.register(&case.source, &case.target, &CancelFlag::new()))
            .expect("registration");
        times.push(start.elapsed().as_secs_f64());
        last = Some(reg);
    }
    times.sort_by(f64::total_cmp);
    let reg = last.expect("at least one repeat");
    let error = case
        .source
        .iter()
        .map(|p| (reg.transform.apply(p) - case.truth.apply(&smooth_warp(p))).norm())
        .sum::<f64>()
        / case.source.len() as f64;
    println!(
        "{:<11} {:>7} {:>6} {:>2} {:>9.4} {:>5} {:>9.3} {:>9.3}",
        method.name(),
        case.target.len(),
        case.source.len(),
        threads,
        times[times.len() / 2],
        reg.diagnostics.iterations,
        error,
        reg.diagnostics.final_rmse_mm.unwrap_or(f64::NAN),
    );
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    // `cargo test --all-targets` runs this binary without `--bench`: keep that
    // a seconds-long smoke run on small clouds instead of the full benchmark.
    let smoke = !args.iter().any(|a| a == "--bench");
    let quick = smoke || args.iter().any(|a| a == "--quick");
    let sweep = args.iter().any(|a| a == "--sweep");
    let repeats = args
        .iter()
        .position(|a| a == "--repeats")
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(if smoke { 1 } else { 3 });
    println!(
        "{:<11} {:>7} {:>6} {:>2} {:>9} {:>5} {:>9} {:>9}",
        "method", "target", "source", "th", "time_s", "iter", "true_mm", "rmse_mm"
    );
    let values_of = |flag: &str| -> Vec<&String> {
        args.windows(2)
            .filter(|w| w[0] == flag)
            .map(|w| &w[1])
            .collect()
    };
    let only = values_of("--only");
    let methods: Vec<Method> = Method::NAMES
        .iter()
        .filter(|n| only.is_empty() || only.iter().any(|o| o.as_str() == **n))
        .map(|n| Method::from_name(n, None).expect("registered method"))
        .collect();
    let thread_counts: Vec<usize> = match values_of("--threads").first() {
        Some(t) => vec![t.parse().expect("--threads takes a number")],
        None => vec![1, 2],
    };
    let small = if smoke {
        case(1_000, 300)
    } else {
        case(10_000, 3_000)
    };
    for &threads in &thread_counts {
        for m in &methods {
            run(&small, m, threads, repeats);
        }
    }
    // where the truncated k-d tree E-step takes over (0 = always exact)
    let fractions: &[f64] = if sweep {
        &[0.0, 0.05, 0.1, 0.2, 0.5, 10.0]
    } else {
        &[]
    };
    for &fraction in fractions {
        for name in ["cpd-rigid", "cpd-affine"] {
            let params = serde_json::json!({ "kdtree_sigma_fraction": fraction });
            let m = Method::from_name(name, Some(params)).expect("valid params");
            print!("f={fraction:<5} ");
            run(&small, &m, 1, 1);
        }
    }
    if quick {
        return;
    }
    let large = case(50_000, 15_000);
    for m in &methods {
        run(&large, m, 2, 1);
    }
    if let Some(mib) = peak_rss_mib() {
        println!("peak resident memory: {mib:.0} MiB");
    }
}
