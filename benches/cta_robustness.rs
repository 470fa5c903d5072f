//! How the committed CTA U-Net, behind the heart localiser, holds up on studies
//! unlike its training data: basic-family anatomy re-rendered on other grids and with
//! other contrast, noise and heart tilt. Prints one line per case and variant (Dice,
//! surface distance, where the localiser put the heart); asserts nothing.
//!
//! ```sh
//! CARDIOFUSE_ROBUST_SEED=11 CARDIOFUSE_ROBUST_COUNT=4 cargo bench --bench cta_robustness
//! ```
//! Cases are `phantom cohort --seed SEED` cases `0..COUNT` (small preset anatomy).
//! Without `--bench` (as under `cargo test --all-targets`) one case, two variants.
//! Env: `ORT_DYLIB_PATH` (default `./.venv`), `CARDIOFUSE_ROBUST_VARIANTS`
//! (comma-separated names, default all), `CARDIOFUSE_ROBUST_DUMP=DIR` (write each
//! CTA and its labels), `CARDIOFUSE_ROBUST_COHORT=DIR`: instead, every case of a
//! cohort written by `cardiofuse phantom cohort` (e.g. `--family clinical`) as it is.
//!
//! "covered" is the localisation check: the share of truth LV voxels inside the
//! fine pass's window and slice range (1.000 = the localiser put the whole LV in).

use cardiofuse::evaluation::segmentation::dataset::{cohort_cases, LabelledCase};
use cardiofuse::evaluation::segmentation::evaluate::{dice, surface_distance};
use cardiofuse::imaging::{write_nifti_gz, Geometry, Volume};
use cardiofuse::phantom::{self, cohort_case_seed, Anatomy, PhantomConfig, Preset};
use cardiofuse::segmentation::slices::{AxialSlicing, SliceFrame};
use cardiofuse::segmentation::surface::surface_points;
use cardiofuse::segmentation::{
    segment_cta_labels, Models, ModelsConfig, OrtRuntime, SegmentOptions, CTA_LV_LABEL,
    CTA_RV_LABEL,
};
use nalgebra::{Matrix3, Point3, Rotation3, Unit, Vector3};

/// One way of re-rendering a case.
struct Variant {
    name: &'static str,
    /// Grid dims, spacing (mm), index directions (columns, LPS).
    grid: ([usize; 3], [f64; 3], Matrix3<f64>),
    /// LV centre relative to the grid centre (mm), before the per-case sign flip.
    offset: [f64; 3],
    /// LV blood HU (RV blood keeps its ratio), when changed.
    blood_hu: Option<f64>,
    /// Noise SD (HU), when changed.
    noise_hu: Option<f64>,
    /// LV long axis angle from the body axis (degrees), when changed.
    tilt_deg: Option<f64>,
}

fn variants() -> Vec<Variant> {
    let id = Matrix3::identity();
    let diag = |x: f64, y: f64, z: f64| Matrix3::from_diagonal(&Vector3::new(x, y, z));
    let small = ([128, 128, 96], [1.6, 1.6, 2.0], id);
    let v = |name, grid, offset| Variant {
        name,
        grid,
        offset,
        blood_hu: None,
        noise_hu: None,
        tilt_deg: None,
    };
    vec![
        v("baseline", small, [0.0; 3]),
        v(
            "fov400-offcentre",
            ([512, 512, 100], [0.78, 0.78, 2.0], id),
            [105.0, -90.0, 0.0],
        ),
        v(
            "fov180",
            ([256, 256, 96], [0.7, 0.7, 2.0], id),
            [20.0, 15.0, 0.0],
        ),
        v(
            "negative-z",
            ([128, 128, 96], [1.6, 1.6, 2.0], diag(1.0, 1.0, -1.0)),
            [0.0; 3],
        ),
        v(
            "feet-first",
            ([128, 128, 96], [1.6, 1.6, 2.0], diag(-1.0, 1.0, -1.0)),
            [0.0; 3],
        ),
        v(
            "slices-3mm",
            ([128, 128, 64], [1.6, 1.6, 3.0], id),
            [0.0; 3],
        ),
        v(
            "slices-0.5mm",
            ([160, 160, 320], [1.25, 1.25, 0.5], id),
            [0.0; 3],
        ),
        Variant {
            blood_hu: Some(200.0),
            ..v("blood-200", small, [0.0; 3])
        },
        Variant {
            blood_hu: Some(600.0),
            ..v("blood-600", small, [0.0; 3])
        },
        Variant {
            noise_hu: Some(60.0),
            ..v("noise-60", small, [0.0; 3])
        },
        Variant {
            noise_hu: Some(10.0),
            ..v("noise-10", small, [0.0; 3])
        },
        Variant {
            tilt_deg: Some(20.0),
            ..v("tilt-20", small, [0.0; 3])
        },
        Variant {
            tilt_deg: Some(70.0),
            ..v("tilt-70", small, [0.0; 3])
        },
    ]
}

/// The case's anatomy with the variant's contrast, noise and tilt; the tilt turns
/// the heart about its LV centre in the plane of the LV axis and the body axis.
fn anatomy_of(p: &phantom::Phantom, v: &Variant) -> Anatomy {
    let mut params = p.anatomy.params.clone();
    if let Some(hu) = v.blood_hu {
        let ratio = params.cta.rv_blood_hu / params.cta.lv_blood_hu;
        params.cta.lv_blood_hu = hu;
        params.cta.rv_blood_hu = hu * ratio;
    }
    if let Some(sd) = v.noise_hu {
        params.cta.noise_sd_hu = sd;
    }
    if let Some(tilt) = v.tilt_deg {
        let r = params.placement.heart_rotation;
        let axis: Vector3<f64> = r.column(2).into_owned();
        let now = axis.z.abs().acos().to_degrees();
        let turn = Unit::new_normalize(Vector3::z().cross(&axis) * axis.z.signum());
        let rot = Rotation3::from_axis_angle(&turn, (tilt - now).to_radians());
        let c = Vector3::from(p.truth.landmarks.cta.lv_centre_mm);
        params.placement.heart_rotation = rot.matrix() * r;
        params.placement.heart_origin = c + rot * (params.placement.heart_origin - c);
    }
    Anatomy::new(params)
}

fn grid(v: &Variant, lv_centre: Vector3<f64>, flip: f64) -> Geometry {
    let (dims, spacing, direction) = v.grid;
    let half = Vector3::from(std::array::from_fn::<f64, 3, _>(|a| {
        0.5 * (dims[a] as f64 - 1.0) * spacing[a]
    }));
    let offset = Vector3::new(flip * v.offset[0], v.offset[1], v.offset[2]);
    let origin = lv_centre - offset - direction * half;
    Geometry::new(dims, spacing, [origin.x, origin.y, origin.z], direction).expect("grid")
}

fn main() {
    let full = std::env::args().any(|a| a == "--bench");
    let env = |name: &str, default: u64| {
        std::env::var(name)
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(default)
    };
    let seed = env("CARDIOFUSE_ROBUST_SEED", 11);
    let count = if full {
        env("CARDIOFUSE_ROBUST_COUNT", 3)
    } else {
        1
    };
    let wanted: Option<Vec<String>> = std::env::var("CARDIOFUSE_ROBUST_VARIANTS")
        .ok()
        .map(|s| s.split(',').map(str::to_owned).collect());
    let config = ModelsConfig {
        intra_threads: 2,
        ..ModelsConfig::default()
    };
    let runtime = match OrtRuntime::load(config.ort_dylib_path.as_deref()) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("cta robustness bench: no ONNX Runtime ({e}); run scripts/setup.sh");
            if full {
                std::process::exit(1);
            }
            return;
        }
    };
    let mut models = Models::load(&runtime, &config).expect("committed models load");
    let options = SegmentOptions::default();
    if let Ok(dir) = std::env::var("CARDIOFUSE_ROBUST_COHORT") {
        println!("cohort {dir}");
        println!("{HEADER}");
        for case in cohort_cases(dir.as_ref()).expect("cohort") {
            let c = LabelledCase::read(&case).expect("case");
            report(
                &mut models,
                &options,
                &c.name,
                0,
                &c.cta,
                &c.cta_labels,
                None,
            );
        }
        return;
    }
    println!("cohort seed {seed}, cases 0..{count}");
    println!("{HEADER}");
    for index in 0..count {
        let case_seed = cohort_case_seed(seed, index);
        let p =
            phantom::generate(&PhantomConfig::preset(Preset::Small, case_seed)).expect("phantom");
        let lv_centre = Vector3::from(p.truth.landmarks.cta.lv_centre_mm);
        // alternate the side of the off-centre heart between cases
        let flip = if index % 2 == 0 { 1.0 } else { -1.0 };
        for v in variants()
            .iter()
            .filter(|v| {
                wanted
                    .as_ref()
                    .is_none_or(|w| w.iter().any(|n| n == v.name))
            })
            .take(if full { usize::MAX } else { 2 })
        {
            let anatomy = anatomy_of(&p, v);
            let g = grid(v, lv_centre, flip);
            let (cta, truth): (Volume<f32>, Volume<u8>) =
                phantom::cta::render(&anatomy, &g, case_seed);
            report(
                &mut models,
                &options,
                v.name,
                index,
                &cta,
                &truth,
                Some(lv_centre),
            );
        }
    }
}

const HEADER: &str =
    "variant            case  LV dice  RV dice  LV surf mm  covered  window-LV mm  slices  seconds";

/// Segments one study, prints its line (and the localiser's candidates when it
/// went wrong), dumps it when asked.
fn report(
    models: &mut Models,
    options: &SegmentOptions,
    name: &str,
    index: u64,
    cta: &Volume<f32>,
    truth: &Volume<u8>,
    lv_centre: Option<Vector3<f64>>,
) {
    let g = &cta.geometry;
    if let Ok(dir) = std::env::var("CARDIOFUSE_ROBUST_DUMP") {
        let stem = format!("{dir}/{name}-{index}");
        write_nifti_gz(format!("{stem}-cta.nii.gz").as_ref(), cta).expect("dump");
        write_nifti_gz(
            format!("{stem}-truth.nii.gz").as_ref(),
            &truth.map(|&l| l as f32),
        )
        .expect("dump");
    }
    let t = std::time::Instant::now();
    let result = segment_cta_labels(cta, models, options);
    let seconds = t.elapsed().as_secs_f64();
    let seg = match result {
        Ok(seg) => seg,
        Err(e) => {
            println!("{name:<18} {index:>4}  FAILED: {e}");
            return;
        }
    };
    if let Ok(dir) = std::env::var("CARDIOFUSE_ROBUST_DUMP") {
        let stem = format!("{dir}/{name}-{index}");
        write_nifti_gz(
            format!("{stem}-labels.nii.gz").as_ref(),
            &seg.labels.map(|&l| l as f32),
        )
        .expect("dump");
    }
    let lv = dice(&seg.labels.data, &truth.data, CTA_LV_LABEL).unwrap_or(0.0);
    let rv = dice(&seg.labels.data, &truth.data, CTA_RV_LABEL).unwrap_or(0.0);
    let s = options.surface.smoothing_voxels;
    let surf = surface_distance(
        &surface_points(&seg.labels, CTA_LV_LABEL, s),
        &surface_points(truth, CTA_LV_LABEL, s),
    )
    .map_or(f64::NAN, |d| d.mean_mm);
    // share of the truth LV inside the fine pass's window and slices
    let slicing = AxialSlicing::of(g);
    let spec = &models.cta.card().input;
    let frame = SliceFrame::new(
        g,
        &slicing,
        spec.input_size,
        spec.input_spacing,
        seg.location.centre_uv,
    );
    let (us, vs) = frame.covered();
    let [nx, ny, _] = g.dims;
    let (mut inside, mut all) = (0usize, 0usize);
    for (o, _) in truth
        .data
        .iter()
        .enumerate()
        .filter(|(_, &l)| l == CTA_LV_LABEL)
    {
        let ijk = [o % nx, o / nx % ny, o / (nx * ny)];
        all += 1;
        if seg.location.slices.contains(&ijk[slicing.slice_axis])
            && us.contains(&ijk[slicing.column_axis])
            && vs.contains(&ijk[slicing.row_axis])
        {
            inside += 1;
        }
    }
    let covered = inside as f64 / all.max(1) as f64;
    // in-plane distance of the window centre from the LV centre (truth LV voxels'
    // centroid when the case gives no centre)
    let lv_centre = lv_centre.unwrap_or_else(|| {
        let mut sum = Vector3::zeros();
        for (o, _) in truth
            .data
            .iter()
            .enumerate()
            .filter(|(_, &l)| l == CTA_LV_LABEL)
        {
            let ijk = Point3::new(
                (o % nx) as f64,
                (o / nx % ny) as f64,
                (o / (nx * ny)) as f64,
            );
            sum += g.index_to_point(&ijk).coords;
        }
        sum / all.max(1) as f64
    });
    let c = Point3::from(seg.location.centre_mm);
    let axis: Vector3<f64> = g.direction_matrix().column(slicing.slice_axis).into_owned();
    let d = c.coords - lv_centre;
    let err = (d - axis * d.dot(&axis)).norm();
    println!(
        "{name:<18} {index:>4}  {lv:>7.3}  {rv:>7.3}  {surf:>10.2}  {covered:>7.3}  {err:>12.1}  {:>6}  {seconds:>7.2}{}",
        seg.location.slices.len(),
        if seg.location.refitted { "  refitted" } else { "" }
    );
    if err > 40.0 || lv < 0.9 {
        for c in &seg.location.candidates {
            let d = (Point3::from(c.centroid_mm) - Point3::from(lv_centre)).norm();
            println!(
                "    candidate LV {:.0} ml, RV {:.0} ml, {d:.0} mm from the LV centre",
                c.lv_ml, c.rv_ml
            );
        }
    }
}
