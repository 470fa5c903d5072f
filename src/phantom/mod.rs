//! Synthetic paired CTA / SPECT studies with full ground truth.
//!
//! [`generate`] draws a patient from the seed ([`params`]), builds the analytic
//! anatomy in CTA world ([`anatomy`]), renders the CTA ([`cta`]) and, through
//! the SPECT→CTA truth transform, the short-axis SPECT ([`spect`]), and
//! records landmarks, surfaces and every parameter ([`truth`]). The same seed
//! gives bit-identical output regardless of thread count.
//!
//! Spaces: CTA world and SPECT world are both LPS mm but different frames;
//! `Phantom::spect_to_cta` maps SPECT world to CTA world (see [`truth`]).

pub mod anatomy;
pub(crate) mod blur;
pub mod clinical;
pub mod config;
pub mod coronary;
pub mod cta;
pub mod deformation;
pub mod dicom;
pub mod output;
pub mod params;
pub mod preview;
pub(crate) mod rng;
pub(crate) mod shapes;
pub mod spect;
pub mod surface;
pub mod truth;
mod truth_grid;

pub use anatomy::{Anatomy, Tissue};
pub use config::{ConfigError, Family, GridSpec, PhantomConfig, Preset};
pub use deformation::GaussianRbfField;
pub use rng::cohort_case_seed;
pub use surface::{SurfaceCloud, SurfacePart};
pub use truth::{Truth, TruthError};

use crate::imaging::{Geometry, GeometryError, Volume};
use crate::registration::transform::InverseError;
use crate::registration::{Similarity, Transform};
use nalgebra::{Point3, Rotation3, Unit, Vector3};
use std::sync::Arc;
use truth::{
    triple, DefectRecord, HeartFrame, LandmarkSet, Landmarks, SimilarityRecord, TruthTransform,
};

/// CTA grid centre in CTA world (a typical table position, mm).
pub const CTA_CENTRE_MM: [f64; 3] = [12.0, -35.0, -160.0];
/// SPECT grid centre in SPECT world (mm).
pub const SPECT_CENTRE_MM: [f64; 3] = [0.0, 0.0, 0.0];

/// Why a study could not be generated.
#[derive(Debug, thiserror::Error)]
pub enum PhantomError {
    /// The configuration is out of range; fix the named field.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// A grid could not be built from the configuration.
    #[error(transparent)]
    Geometry(#[from] GeometryError),
    /// The truth could not be inverted at a landmark (a generator bug: report the seed).
    #[error("truth transform inversion failed: {0}")]
    Inverse(#[from] InverseError),
}

/// A generated study: images, labels, truth.
#[derive(Debug, Clone)]
pub struct Phantom {
    /// What was asked for.
    pub config: PhantomConfig,
    /// The analytic model the images were rendered from.
    pub anatomy: Anatomy,
    /// CTA in HU (integer-valued), CTA world.
    pub cta: Volume<f32>,
    /// CTA labels ([`cta::label`]).
    pub cta_labels: Volume<u8>,
    /// SPECT counts (integer-valued), SPECT world.
    pub spect: Volume<f32>,
    /// SPECT labels ([`spect::label`]).
    pub spect_labels: Volume<u8>,
    /// SPECT world → CTA world truth.
    pub spect_to_cta: Transform,
    /// LV epicardial surface (lateral wall + base cap), both spaces.
    pub lv_surface: SurfaceCloud,
    /// RV epicardial surface (septal contact, free wall, base cap), both spaces.
    pub rv_surface: SurfaceCloud,
    /// Everything written to truth.json.
    pub truth: Truth,
    /// Wall time of each generation stage (name, seconds), for benchmarks.
    pub timings: Vec<(&'static str, f64)>,
}

fn grid(spec: &GridSpec, centre: [f64; 3]) -> Result<Geometry, GeometryError> {
    let origin =
        std::array::from_fn(|a| centre[a] - 0.5 * (spec.dims[a] as f64 - 1.0) * spec.spacing[a]);
    Geometry::axis_aligned(spec.dims, spec.spacing, origin)
}

/// The SPECT→CTA similarity: SPECT axes follow the heart axes up to the
/// short-axis roll and a small tilt; scale and LV centre as drawn.
fn truth_similarity(anatomy: &Anatomy) -> Similarity {
    let sp = anatomy.spect();
    let axis = Vector3::from(sp.sax_tilt_axis);
    let tilt = Rotation3::from_axis_angle(&Unit::new_normalize(axis), sp.sax_tilt_deg.to_radians());
    let roll = Rotation3::from_axis_angle(&Vector3::z_axis(), sp.sax_roll_deg.to_radians());
    let rotation = anatomy.placement().heart_rotation * tilt.matrix() * roll.matrix();
    let lv_centre_cta = anatomy.heart_to_world(&Point3::new(
        0.0,
        0.0,
        0.5 * (anatomy.z_base() - anatomy.epi_semi_axes()[2]),
    ));
    let q_c = Vector3::from(sp.lv_centre_spect_mm);
    Similarity {
        scale: sp.scale,
        rotation,
        translation: lv_centre_cta.coords - sp.scale * (rotation * q_c),
    }
}

/// `count` points at equal arc-length steps along the groove at azimuth
/// `groove(zeta)`, apex first (heart frame).
fn groove_points(anatomy: &Anatomy, count: usize, groove: impl Fn(f64) -> f64) -> Vec<Point3<f64>> {
    let dense = 2000;
    let pts: Vec<Point3<f64>> = (0..=dense)
        .map(|i| {
            let zeta = i as f64 / dense as f64;
            anatomy.lv_epicardium(zeta, groove(zeta)).position
        })
        .collect();
    let mut cumulative = vec![0.0];
    for w in 1..pts.len() {
        let l = cumulative[w - 1] + (pts[w] - pts[w - 1]).norm();
        cumulative.push(l);
    }
    let total = *cumulative.last().unwrap_or(&0.0);
    (0..count)
        .map(|n| {
            let target = total * n as f64 / (count - 1) as f64;
            let w = cumulative.partition_point(|&l| l < target).clamp(1, dense);
            let (l0, l1) = (cumulative[w - 1], cumulative[w]);
            let t = if l1 > l0 {
                (target - l0) / (l1 - l0)
            } else {
                0.0
            };
            // re-project the interpolated point on the surface via its height
            let zeta = ((w - 1) as f64 + t) / dense as f64;
            anatomy.lv_epicardium(zeta, groove(zeta)).position
        })
        .collect()
}

/// CTA world → landmark space (identity, or the inverse truth).
type PointMap<'a> = dyn Fn(&Point3<f64>) -> Result<Point3<f64>, InverseError> + 'a;

fn landmark_set(
    anatomy: &Anatomy,
    count: usize,
    map: &PointMap<'_>,
) -> Result<LandmarkSet, InverseError> {
    let c = anatomy.epi_semi_axes()[2];
    let zb = anatomy.z_base();
    let w = |h: Point3<f64>| map(&anatomy.heart_to_world(&h)).map(|p| triple(&p));
    let groove = |g: &dyn Fn(f64) -> f64| -> Result<Vec<[f64; 3]>, InverseError> {
        groove_points(anatomy, count, g)
            .into_iter()
            .map(w)
            .collect()
    };
    Ok(LandmarkSet {
        apex_mm: w(Point3::new(0.0, 0.0, -c))?,
        base_centre_mm: w(Point3::new(0.0, 0.0, zb))?,
        lv_centre_mm: w(Point3::new(0.0, 0.0, 0.5 * (zb - c)))?,
        anterior_groove_mm: groove(&|z| anatomy.anterior_groove(z))?,
        inferior_groove_mm: groove(&|z| anatomy.inferior_groove(z))?,
    })
}

/// The parameters [`generate`] draws for `config` (nothing is rendered):
/// cheap, for choosing cases by their properties or auditing a truth file
/// (`draw_params(&truth.config) == truth.generator`).
pub fn draw_params(config: &PhantomConfig) -> params::PatientParams {
    match config.family {
        Family::Basic => params::draw(
            config.seed,
            Vector3::from(CTA_CENTRE_MM),
            Vector3::from(SPECT_CENTRE_MM),
            config.max_deformation_mm,
        ),
        Family::Clinical => clinical::draw(
            config,
            Vector3::from(CTA_CENTRE_MM),
            Vector3::from(SPECT_CENTRE_MM),
        ),
    }
}

/// What a family decides before rendering: the patient, the truth map and
/// both grids.
struct Setup {
    anatomy: Anatomy,
    /// The SPECT-world displacement of the truth map.
    field: GaussianRbfField,
    /// The similarity part of the truth map (SPECT → CTA).
    similarity: Similarity,
    /// The whole truth map, SPECT world → CTA world.
    spect_to_cta: Transform,
    cta_geometry: Geometry,
    spect_geometry: Geometry,
}

/// Anatomy, truth transform and both grids of a clinical-family case: the
/// grids are placed from the anatomy and (for the SPECT slab) from the exact
/// inverse truth at the apex and base.
fn clinical_setup(config: &PhantomConfig) -> Result<Setup, PhantomError> {
    let anatomy = Anatomy::new(draw_params(config));
    let c = anatomy.epi_semi_axes()[2];
    let zb = anatomy.z_base();
    let lv_centre = anatomy.heart_to_world(&Point3::new(0.0, 0.0, 0.5 * (zb - c)));
    let field = GaussianRbfField::new(anatomy.spect().bumps.clone());
    let similarity = clinical::similarity(&anatomy.params, &lv_centre);
    let spect_to_cta = Transform::displacement(Arc::new(field.clone()))
        .then(Transform::linear(similarity.to_matrix()));
    let cta_geometry = clinical::cta_geometry(&anatomy.params, config, &lv_centre)?;
    let direction = clinical::spect_direction(&anatomy.params, &similarity);
    let inverse = |h: Point3<f64>| spect_to_cta.apply_inverse(&anatomy.heart_to_world(&h));
    let spect_geometry = clinical::spect_geometry(
        &anatomy.params,
        config,
        direction,
        &spect_to_cta.apply_inverse(&lv_centre)?,
        &inverse(Point3::new(0.0, 0.0, -c))?,
        &inverse(Point3::new(0.0, 0.0, zb))?,
    )?;
    Ok(Setup {
        anatomy,
        field,
        similarity,
        spect_to_cta,
        cta_geometry,
        spect_geometry,
    })
}

/// Anatomy, truth transform and both grids of a basic-family case: fixed grid
/// centres, the axis-aligned short-axis SPECT grid.
fn basic_setup(config: &PhantomConfig) -> Result<Setup, PhantomError> {
    let cta_geometry = grid(&config.cta_grid, CTA_CENTRE_MM)?;
    let spect_geometry = grid(&config.spect_grid, SPECT_CENTRE_MM)?;
    let params = params::draw(
        config.seed,
        Vector3::from(CTA_CENTRE_MM),
        Vector3::from(SPECT_CENTRE_MM),
        config.max_deformation_mm,
    );
    let anatomy = Anatomy::new(params);
    let field = GaussianRbfField::new(anatomy.spect().bumps.clone());
    let similarity = truth_similarity(&anatomy);
    let spect_to_cta = Transform::displacement(Arc::new(field.clone()))
        .then(Transform::linear(similarity.to_matrix()));
    Ok(Setup {
        anatomy,
        field,
        similarity,
        spect_to_cta,
        cta_geometry,
        spect_geometry,
    })
}

/// Generates the study of `config`.
///
/// # Errors
/// [`PhantomError::Config`] for out-of-range settings; the others indicate
/// a generator defect.
pub fn generate(config: &PhantomConfig) -> Result<Phantom, PhantomError> {
    config.validate()?;
    let Setup {
        anatomy,
        field,
        similarity,
        spect_to_cta,
        cta_geometry,
        spect_geometry,
    } = match config.family {
        Family::Basic => basic_setup(config)?,
        Family::Clinical => clinical_setup(config)?,
    };

    let mut clock = std::time::Instant::now();
    let mut timings = Vec::new();
    let mut lap = |name: &'static str| {
        let now = std::time::Instant::now();
        timings.push((name, (now - clock).as_secs_f64()));
        clock = now;
    };
    let (cta, cta_labels) = cta::render(&anatomy, &cta_geometry, config.seed);
    lap("cta");
    let (spect, spect_labels) =
        spect::render(&anatomy, &spect_geometry, &spect_to_cta, config.seed);

    lap("spect");
    let identity = |p: &Point3<f64>| Ok(*p);
    let inverse = |p: &Point3<f64>| spect_to_cta.apply_inverse(p);
    let landmarks = Landmarks {
        cta: landmark_set(&anatomy, config.groove_points, &identity)?,
        spect: landmark_set(&anatomy, config.groove_points, &inverse)?,
    };
    let (lv_points, rv_points) = surface::sample_cta(&anatomy, config.surface_spacing_mm);
    let lv_surface = surface::with_spect(lv_points, &spect_to_cta)?;
    let rv_surface = surface::with_spect(rv_points, &spect_to_cta)?;

    lap("landmarks_surfaces");
    let mut defects = Vec::new();
    for d in &anatomy.spect().defects {
        let zeta = d.centre_height;
        let sp = anatomy.lv_epicardium(zeta, d.centre_azimuth_deg.to_radians());
        let mid_wall = sp.position - sp.normal * (0.5 * anatomy.shape().lv_wall_mm);
        let cta_pt = anatomy.heart_to_world(&mid_wall);
        defects.push(DefectRecord {
            defect: d.clone(),
            centre_cta_mm: triple(&cta_pt),
            centre_spect_mm: triple(&spect_to_cta.apply_inverse(&cta_pt)?),
        });
    }
    let rot = anatomy.placement().heart_rotation;
    let origin = anatomy.placement().heart_origin;
    let truth = Truth {
        format: truth::TRUTH_FORMAT.into(),
        version: truth::TRUTH_VERSION,
        seed: config.seed,
        config: config.clone(),
        conventions: truth::conventions(config.family),
        spect_to_cta: TruthTransform {
            description:
                "x_cta = similarity_spect_to_cta(q + u(q)), u = displacement_in_spect_world".into(),
            displacement_lipschitz_bound: field.lipschitz_bound(),
            displacement_in_spect_world: field,
            similarity_spect_to_cta: SimilarityRecord::from_similarity(&similarity),
            similarity_cta_to_spect: SimilarityRecord::from_similarity(&similarity.inverse()),
        },
        landmarks,
        defects,
        cta_geometry: cta_geometry.clone(),
        spect_geometry: spect_geometry.clone(),
        heart_frame: HeartFrame {
            rotation: std::array::from_fn(|r| std::array::from_fn(|c| rot[(r, c)])),
            origin_mm: [origin.x, origin.y, origin.z],
        },
        generator: anatomy.params.clone(),
    };
    Ok(Phantom {
        config: config.clone(),
        anatomy,
        cta,
        cta_labels,
        spect,
        spect_labels,
        spect_to_cta,
        lv_surface,
        rv_surface,
        truth,
        timings,
    })
}
