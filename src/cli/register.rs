//! `cardiofuse register`: runs one fine registration on point files and
//! writes the result as JSON, optionally mapping extra point files through it.

use super::json_argument;
use crate::cancel::CancelFlag;
use crate::pointcloud::{read_points, write_points};
use crate::registration::{Method, Registration, Stage, Transform};
use anyhow::{bail, Context};
use nalgebra::{Matrix3, Matrix4};
use serde_json::{json, Value};
use std::path::PathBuf;
use std::time::Instant;

/// Arguments of `cardiofuse register`.
#[derive(Debug, Clone, clap::Args)]
pub struct RegisterArgs {
    /// Source (moving, SPECT) points: `.ply` (ascii or binary little-endian) or `x y z` text.
    #[arg(long)]
    pub source: PathBuf,
    /// Target (fixed, CTA) points, same formats.
    #[arg(long)]
    pub target: PathBuf,
    /// Method: icp, sicp, cpd-rigid, cpd-affine, clureg, ffd, bcpd++.
    #[arg(long)]
    pub method: String,
    /// Method parameters as a JSON object (unknown keys are rejected), or
    /// `@FILE` to read them from a file. Omitted: documented defaults.
    #[arg(long)]
    pub params: Option<String>,
    /// Where to write the result JSON (method, params, transform, diagnostics, time).
    #[arg(long)]
    pub out: PathBuf,
    /// Extra point file to map through the result (repeatable; pairs with --apply-out).
    #[arg(long)]
    pub apply: Vec<PathBuf>,
    /// Output for the matching --apply file: mapped points, same order, `x y z` (or `.ply`).
    #[arg(long = "apply-out")]
    pub apply_out: Vec<PathBuf>,
    /// Worker threads for the registration (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
}

/// Runs `cardiofuse register`.
///
/// # Errors
/// Unreadable or malformed inputs, unknown method or parameters, a failed
/// registration, or unwritable outputs; the message names the file or field.
pub fn run(args: RegisterArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    if args.apply.len() != args.apply_out.len() {
        bail!(
            "--apply was given {} times but --apply-out {} times; pair them",
            args.apply.len(),
            args.apply_out.len()
        );
    }
    let params: Option<Value> = match &args.params {
        None => None,
        Some(text) => Some(json_argument(text, "--params")?),
    };
    let method = Method::from_name(&args.method, params)?;
    let source = read_points(&args.source)?;
    let target = read_points(&args.target)?;
    let extra: Vec<_> = args
        .apply
        .iter()
        .map(|p| read_points(p))
        .collect::<Result<_, _>>()?;
    let registrar = method.registrar();
    let cancel = CancelFlag::new();
    let registration = match args.threads {
        None => registrar.register(&source, &target, &cancel)?,
        Some(n) => rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .context("building the worker pool")?
            .install(|| registrar.register(&source, &target, &cancel))?,
    };
    for (points, out) in extra.iter().zip(&args.apply_out) {
        write_points(out, &registration.transform.apply_all(points))?;
    }
    let report = report_json(&method, &registration, started.elapsed().as_secs_f64());
    let text = serde_json::to_string_pretty(&report)?;
    std::fs::write(&args.out, text + "\n")
        .with_context(|| format!("writing {}", args.out.display()))?;
    Ok(())
}

/// The result document written by `register`.
pub fn report_json(method: &Method, registration: &Registration, total_s: f64) -> Value {
    json!({
        "method": method.name(),
        "params": method.params_json(),
        "transform": transform_json(&registration.transform),
        "diagnostics": registration.diagnostics,
        "registration_time_s": registration.diagnostics.elapsed_s,
        "total_time_s": total_s,
    })
}

/// A transform as JSON: its stages (linear ones as 4×4 row-major matrices
/// with their 3×3 part, translation and isotropic scale `det^(1/3)`, plus
/// the rotation when the 3×3 part is a scaled rotation; displacement
/// stages through [`super::DisplacementField::describe`]), and the product
/// when every stage is linear. Direction: source (SPECT) → target (CTA), mm.
pub fn transform_json(transform: &Transform) -> Value {
    let stages: Vec<Value> = transform
        .stages()
        .iter()
        .map(|stage| match stage {
            Stage::Linear(m) => linear_json(m),
            Stage::Displacement(field) => json!({
                "kind": "displacement",
                "field": field.describe(),
            }),
        })
        .collect();
    json!({
        "direction": "source_to_target",
        "units": "mm",
        "stages": stages,
        "matrix": transform.as_linear().map(|m| rows4(&m)),
    })
}

fn rows4(m: &Matrix4<f64>) -> Vec<Vec<f64>> {
    (0..4)
        .map(|r| (0..4).map(|c| m[(r, c)]).collect())
        .collect()
}

fn rows3(m: &Matrix3<f64>) -> Vec<Vec<f64>> {
    (0..3)
        .map(|r| (0..3).map(|c| m[(r, c)]).collect())
        .collect()
}

fn linear_json(m: &Matrix4<f64>) -> Value {
    let a: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    let t = m.fixed_view::<3, 1>(0, 3);
    let det = a.determinant();
    let scale = det.signum() * det.abs().cbrt();
    let rotation = (scale > 0.0)
        .then(|| a / scale)
        .filter(|r| (r.transpose() * r - Matrix3::identity()).norm() < 1e-6);
    json!({
        "kind": "linear",
        "matrix": rows4(m),
        "linear": rows3(&a),
        "translation": [t[0], t[1], t[2]],
        "scale": scale,
        "rotation": rotation.map(|r| rows3(&r)),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pointcloud::synthetic::ellipsoid_shell;
    use crate::registration::Similarity;
    use nalgebra::{Point3, Vector3};

    #[test]
    fn register_cli_writes_report_and_maps_extra_points() {
        let dir = tempfile::tempdir().unwrap();
        let source = ellipsoid_shell(800, 41);
        let truth = Similarity::from_scaled_axis(
            Vector3::new(0.05, 0.02, -0.04),
            1.0,
            Vector3::new(1.0, 2.0, -1.0),
        );
        let target: Vec<_> = source.iter().map(|p| truth.apply(p)).collect();
        let landmarks = vec![Point3::new(0.0, 0.0, 0.0), Point3::new(10.0, -5.0, 2.0)];
        let path = |n: &str| dir.path().join(n);
        write_points(&path("s.ply"), &source).unwrap();
        write_points(&path("t.txt"), &target).unwrap();
        write_points(&path("l.txt"), &landmarks).unwrap();
        run(RegisterArgs {
            source: path("s.ply"),
            target: path("t.txt"),
            method: "icp".into(),
            params: Some(r#"{"max_iterations": 100, "tolerance": 0}"#.into()),
            out: path("out.json"),
            apply: vec![path("l.txt")],
            apply_out: vec![path("l_out.txt")],
            threads: Some(1),
        })
        .unwrap();
        let report: Value =
            serde_json::from_str(&std::fs::read_to_string(path("out.json")).unwrap()).unwrap();
        assert_eq!(report["method"], "icp");
        assert_eq!(report["params"]["max_iterations"], 100);
        assert_eq!(report["diagnostics"]["source_points"], 800);
        assert!((report["transform"]["stages"][0]["scale"].as_f64().unwrap() - 1.0).abs() < 1e-9);
        let mapped = read_points(&path("l_out.txt")).unwrap();
        for (m, l) in mapped.iter().zip(&landmarks) {
            assert!((m - truth.apply(l)).norm() < 1e-6);
        }
    }

    #[test]
    fn register_cli_rejects_unpaired_apply_and_bad_params() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("p.txt");
        write_points(&p, &ellipsoid_shell(50, 1)).unwrap();
        let base = RegisterArgs {
            source: p.clone(),
            target: p.clone(),
            method: "icp".into(),
            params: None,
            out: dir.path().join("o.json"),
            apply: vec![p.clone()],
            apply_out: vec![],
            threads: None,
        };
        assert!(run(base.clone()).is_err());
        let typo = RegisterArgs {
            apply: vec![],
            params: Some(r#"{"max_iter": 3}"#.into()),
            ..base
        };
        let err = run(typo).unwrap_err().to_string();
        assert!(err.contains("params"), "{err}");
    }
}
