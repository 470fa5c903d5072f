//! The clinical variability family (`phantom --family clinical`).
//!
//! Everything a real MPI SPECT / coronary CTA pair varies in and the basic
//! family holds fixed, drawn per case from the seed (its own stream, so the
//! basic family is untouched):
//!
//! - **SPECT**: reoriented short-axis grids whose direction cosines carry the
//!   reorientation (any in-plane rotation about the long axis, a tilt ≤ 8° of
//!   the slice normal off it), or plain transaxial grids (identity direction);
//!   SPECT world is the patient's LPS frame on the SPECT table (a repositioning
//!   rotation ≤ 10° from CTA world); sometimes the apex or the base is cut by
//!   the slab; hot liver, stomach and bowel foci at 0.3–2× the myocardial peak,
//!   one of them often touching the inferior wall.
//! - **CTA**: field of view 180–400 mm with the heart anywhere in it that holds
//!   both ventricles, slice spacing 0.5–3 mm (coarser for the small preset's
//!   slice ceiling), either slice order, head-first or feet-first.
//! - **Anatomy**: LV long axis 60–110 mm, wall 6–14 mm, myocardium 60–200 ml,
//!   LV axis 20–70° from the body axis.
//!
//! All of it is recorded in truth.json under `generator.clinical`, with the
//! family name and [`GENERATOR_VERSION`], so a case can be regenerated and
//! audited from its truth file.

use super::params::{
    territory_range, uniform, unit_vector, CtaContrast, Defect, HeartShape, PatientParams,
    Placement, RbfBump, SpectParams,
};
use super::rng::{stream, Stream};
use super::shapes::ellipsoid;
use super::PhantomConfig;
use crate::imaging::{Geometry, GeometryError};
use crate::registration::Similarity;
use nalgebra::{Matrix3, Point3, Rotation3, Unit, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Family name recorded in truth.json and cohort.json.
pub const FAMILY_NAME: &str = "clinical";
/// Version of this generator; bumped whenever the same seed would draw or
/// render differently.
pub const GENERATOR_VERSION: u32 = 2;

/// How the SPECT volume is oriented.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SpectOrientation {
    /// Reoriented short axis: the grid's k axis is the LV long axis (apex at
    /// low k) up to the drawn tilt, in-plane rotation arbitrary; the
    /// reorientation is in the direction cosines.
    ShortAxis,
    /// Transaxial reconstruction: identity direction cosines in SPECT world.
    Transaxial,
}

/// Which end of the LV a slab cut removes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LvEnd {
    /// The apex (low k).
    Apex,
    /// The base plane (high k).
    Base,
}

/// The SPECT field of view cutting off one end of the LV.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FovCut {
    /// Which end is cut.
    pub end: LvEnd,
    /// How far inside the LV the slab's outer voxel face lies from the truth
    /// apex / base-centre landmark, as a fraction of that landmark's distance
    /// from the LV centre along the grid's k axis (so the LV centre stays in).
    pub depth_fraction: f64,
}

/// Kind of a tracer-avid extracardiac structure.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FocusKind {
    /// Liver (also the CTA liver of the case).
    Liver,
    /// Stomach wall / gastric activity (SPECT only; soft tissue in the CTA).
    Stomach,
    /// A bowel loop (SPECT only; soft tissue in the CTA).
    Bowel,
}

/// An ellipsoidal hot focus in CTA world.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Focus {
    /// What it is.
    pub kind: FocusKind,
    /// Centre (CTA world, LPS mm).
    pub centre_cta_mm: [f64; 3],
    /// Semi-axes (mm) along the three `axes`.
    pub semi_axes_mm: [f64; 3],
    /// Row-major rotation whose columns are the ellipsoid axes in LPS.
    pub axes: [[f64; 3]; 3],
    /// Peak of this focus's blurred activity over the peak of the blurred LV
    /// myocardium (heart alone), as rendered in the SPECT grid.
    pub peak_ratio: f64,
    /// Placed tangent to the LV epicardium of the inferior wall.
    pub touches_inferior_wall: bool,
    /// Gap (mm) between focus and LV epicardium at the touch point (0 when
    /// not touching).
    pub gap_mm: f64,
}

impl Focus {
    fn rotation(&self) -> Matrix3<f64> {
        Matrix3::from_fn(|r, c| self.axes[r][c])
    }

    /// Approximate signed distance (mm, negative inside) at CTA-world `x`;
    /// exact in sign.
    pub fn signed_distance(&self, x: &Point3<f64>) -> f64 {
        let local = self.rotation().transpose() * (x.coords - Vector3::from(self.centre_cta_mm));
        ellipsoid(&local, self.semi_axes_mm)
    }
}

/// LV size as drawn and as built.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LvSize {
    /// Epicardial apex to base plane (mm).
    pub long_axis_mm: f64,
    /// Myocardial volume the radius was solved for (ml).
    pub target_myocardium_ml: f64,
    /// Analytic myocardial volume of the built LV (ml): epicardial minus
    /// endocardial truncated spheroid.
    pub myocardium_ml: f64,
    /// Draws rejected before one fitted the ranges.
    pub rejected_draws: u32,
}

/// Orientation of the LV axis in the chest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeartAxis {
    /// Angle between the LV long axis and the body (superior–inferior) axis (degrees).
    pub tilt_from_body_axis_deg: f64,
    /// Azimuth of the apex in the axial plane, from patient left (+x) towards
    /// anterior (−y) (degrees).
    pub apex_azimuth_deg: f64,
    /// Rotation about the long axis from the reference RV direction (degrees).
    pub roll_deg: f64,
}

/// How the CTA was acquired.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CtaAcquisition {
    /// Drawn in-plane field of view (mm).
    pub field_of_view_mm: f64,
    /// In-plane pixel spacing (mm) = field of view / matrix.
    pub pixel_spacing_mm: f64,
    /// Slice spacing (mm).
    pub slice_spacing_mm: f64,
    /// Number of slices.
    pub slices: usize,
    /// Feet-first patient position (`FFS`): the image's i axis runs to patient right.
    pub feet_first: bool,
    /// Slices ordered from superior to inferior (k axis along −z).
    pub negative_z_step: bool,
    /// Grid centre minus LV centre (CTA world, mm): where the heart sits in the field.
    pub grid_offset_mm: [f64; 3],
}

impl CtaAcquisition {
    /// DICOM Patient Position (0018,5100).
    pub fn patient_position(&self) -> &'static str {
        if self.feet_first {
            "FFS"
        } else {
            "HFS"
        }
    }
}

/// How the SPECT was acquired and reformatted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SpectAcquisition {
    /// Short axis or transaxial.
    pub orientation: SpectOrientation,
    /// Repositioning between the scans: angle (degrees) of the SPECT-world →
    /// CTA-world rotation of the truth similarity.
    pub patient_rotation_deg: f64,
    /// Its axis (unit, CTA world).
    pub patient_rotation_axis: [f64; 3],
    /// Grid centre minus LV centre, in the grid's own axes (mm).
    pub grid_offset_mm: [f64; 3],
    /// The slab cuts the apex or base off (rare).
    pub cut: Option<FovCut>,
}

/// A calcified plaque: a sphere on a coronary artery's wall (CTA only).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Calcification {
    /// Vessel name (`LAD`, `LCX`, `RCA`).
    pub vessel: String,
    /// Position along the centre line (0 proximal … 1 distal, by point index).
    pub position: f64,
    /// Angle about the vessel axis of the plaque's offset (degrees).
    pub angle_deg: f64,
    /// Sphere radius (mm); its centre sits on the lumen wall.
    pub radius_mm: f64,
    /// CT number (HU).
    pub hu: f64,
}

/// One beam-hardening streak through the superior vena cava, in the axial plane.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Streak {
    /// Direction of the streak line in the axial plane (degrees from +x towards +y).
    pub angle_deg: f64,
    /// Peak change (HU): bright (positive) or dark (negative).
    pub amplitude_hu: f64,
    /// Gaussian half-width across the line (σ, mm).
    pub width_mm: f64,
    /// Exponential fall-off along the line from the vein (mm).
    pub decay_mm: f64,
}

/// Undiluted contrast in the superior vena cava and the streaks it throws (CTA only).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SvcContrast {
    /// Axis (vertical) position in the axial plane (CTA world x, y, mm).
    pub axis_xy_mm: [f64; 2],
    /// Lowest point of the vein (CTA world z, mm); it runs up from there.
    pub bottom_z_mm: f64,
    /// Lumen radius (mm).
    pub radius_mm: f64,
    /// CT number of the contrast (HU).
    pub hu: f64,
    /// Streaks on every axial slice the vein crosses.
    pub streaks: Vec<Streak>,
}

/// Everything the clinical family draws beyond [`PatientParams`]'s shared fields.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClinicalParams {
    /// Always [`FAMILY_NAME`].
    pub family: String,
    /// [`GENERATOR_VERSION`] of the code that drew it.
    pub generator_version: u32,
    /// LV size.
    pub lv: LvSize,
    /// LV axis in the chest.
    pub heart_axis: HeartAxis,
    /// CTA acquisition.
    pub cta: CtaAcquisition,
    /// SPECT acquisition.
    pub spect: SpectAcquisition,
    /// Hot extracardiac foci (the liver first).
    pub foci: Vec<Focus>,
    /// [`defect_wall_fraction`] of each of `spect.defects`, in order.
    pub defect_wall_fraction: Vec<f64>,
    /// Coronary calcifications (0–6).
    pub calcifications: Vec<Calcification>,
    /// Dense contrast in the superior vena cava, with streaks (most cases).
    pub svc: Option<SvcContrast>,
}

/// Nominal fraction of the LV wall a defect covers: its azimuthal span over
/// 360° times its height span (clipped to apex … base).
pub fn defect_wall_fraction(d: &Defect) -> f64 {
    let heights =
        (d.centre_height + d.half_height).min(1.0) - (d.centre_height - d.half_height).max(0.0);
    (2.0 * d.half_width_deg / 360.0) * heights.max(0.0)
}

/// Largest total [`defect_wall_fraction`] of a case.
pub const MAX_DEFECT_WALL_FRACTION: f64 = 0.4;

/// 0–2 transmural defects in distinct territories, 70–100 % severity, together
/// at most [`MAX_DEFECT_WALL_FRACTION`] of the wall; with their fractions.
fn draw_defects(rng: &mut ChaCha8Rng, shape: &HeartShape) -> (Vec<Defect>, Vec<f64>) {
    let count = (rng.random::<f64>() * 3.0) as usize; // 0..=2
    let mut territories = vec!["LAD", "LCX", "RCA"];
    for i in (1..territories.len()).rev() {
        let j = ((rng.random::<f64>() * (i + 1) as f64) as usize).min(i);
        territories.swap(i, j);
    }
    let mut budget = MAX_DEFECT_WALL_FRACTION;
    let mut defects = Vec::new();
    let mut fractions = Vec::new();
    for t in territories.into_iter().take(count) {
        let (lo, hi) = territory_range(t, shape);
        let mut half_width = uniform(rng, 15.0, 75.0).min(0.5 * (hi - lo));
        let half_height = uniform(rng, 0.1, 0.4);
        let centre_height = if t == "LAD" {
            uniform(rng, 0.2, 0.6)
        } else {
            uniform(rng, 0.35, 0.75)
        };
        let centre_unit = rng.random::<f64>();
        let severity = uniform(rng, 0.7, 1.0);
        let mut d = Defect {
            territory: t.to_string(),
            centre_azimuth_deg: 0.0,
            centre_height,
            half_width_deg: half_width,
            half_height,
            severity,
        };
        let f = defect_wall_fraction(&d);
        if f > budget {
            // narrow it to what the budget leaves
            half_width *= budget / f;
            d.half_width_deg = half_width;
        }
        if half_width < 5.0 {
            break;
        }
        d.centre_azimuth_deg = lo + half_width + centre_unit * (hi - lo - 2.0 * half_width);
        let f = defect_wall_fraction(&d);
        budget -= f;
        fractions.push(f);
        defects.push(d);
    }
    (defects, fractions)
}

/// Volume (mm³) of the ellipsoid with semi-axes (a, b, c) below the plane `z = zb`.
fn truncated_ellipsoid_volume(a: f64, b: f64, c: f64, zb: f64) -> f64 {
    let z1 = zb.min(c);
    PI * a * b * ((z1 + c) - (z1.powi(3) + c.powi(3)) / (3.0 * c * c))
}

/// Analytic LV myocardial volume (ml) of a shape: epicardial minus
/// endocardial ellipsoid, both cut at the base plane.
pub fn myocardium_ml(s: &HeartShape) -> f64 {
    let a = s.lv_epi_radius_mm;
    let b = s.lv_epi_radius_y_mm.unwrap_or(a);
    let c = s.lv_epi_half_length_mm;
    let w = s.lv_wall_mm;
    let zb = s.base_fraction * c;
    (truncated_ellipsoid_volume(a, b, c, zb)
        - truncated_ellipsoid_volume(a - w, b - w, c - s.lv_apex_wall_mm, zb))
        / 1000.0
}

/// The LV as drawn: long axis, wall, apex wall, base fraction, epicardial
/// x radius, y/x radius ratio, target volume, rejected draws.
struct LvDraw {
    long_axis: f64,
    wall: f64,
    apex_wall: f64,
    base_fraction: f64,
    radius: f64,
    ratio: f64,
    target_ml: f64,
    rejected: u32,
}

/// Draws the LV dimensions, the x radius solved for the drawn myocardial volume.
fn draw_lv(rng: &mut ChaCha8Rng) -> LvDraw {
    let mut rejected = 0;
    loop {
        let long_axis = uniform(rng, 60.0, 110.0);
        let wall = uniform(rng, 6.0, 14.0);
        let apex_wall = wall * uniform(rng, 0.65, 0.85);
        let base_fraction = uniform(rng, 0.35, 0.55);
        let target = uniform(rng, 60.0, 200.0);
        // elliptic cross-section: septum flatter (ratio > 1) or rounder
        let ratio = uniform(rng, 0.82, 1.22);
        let c = long_axis / (1.0 + base_fraction);
        // a cavity of at least 8 mm radius on both axes; prolate or nearly spherical
        let (lo, hi) = (
            (wall + 8.0).max((wall + 8.0) / ratio),
            c.min(45.0).min(c.min(45.0) / ratio),
        );
        let volume = |a: f64| {
            myocardium_ml(&HeartShape {
                lv_epi_radius_mm: a,
                lv_epi_radius_y_mm: Some(a * ratio),
                lv_epi_half_length_mm: c,
                lv_wall_mm: wall,
                lv_apex_wall_mm: apex_wall,
                base_fraction,
                ..placeholder_shape()
            })
        };
        if lo < hi && volume(lo) <= target && volume(hi) >= target {
            let (mut a0, mut a1) = (lo, hi);
            for _ in 0..60 {
                let m = 0.5 * (a0 + a1);
                if volume(m) < target {
                    a0 = m;
                } else {
                    a1 = m;
                }
            }
            return LvDraw {
                long_axis,
                wall,
                apex_wall,
                base_fraction,
                radius: 0.5 * (a0 + a1),
                ratio,
                target_ml: target,
                rejected,
            };
        }
        rejected += 1;
    }
}

/// Shape fields the volume does not depend on (overwritten by the draw).
fn placeholder_shape() -> HeartShape {
    HeartShape {
        lv_epi_radius_mm: 30.0,
        lv_epi_radius_y_mm: None,
        lv_epi_half_length_mm: 45.0,
        lv_wall_mm: 10.0,
        lv_apex_wall_mm: 8.0,
        base_fraction: 0.45,
        rv_max_thickness_mm: 18.0,
        rv_wall_mm: 4.0,
        anterior_groove_deg: 65.0,
        inferior_groove_deg: -65.0,
        anterior_twist_deg: 0.0,
        inferior_twist_deg: 0.0,
        rv_taper_height: 0.35,
        fat_mm: 2.0,
        groove_fat_mm: 4.0,
        aorta_radius_mm: 13.0,
        aorta_length_mm: 40.0,
        la_semi_axes_mm: [29.0, 23.0, 18.0],
        coronary_radius_mm: 1.8,
        lcx_arc_deg: 155.0,
        pda_end_height: 0.3,
    }
}

/// Heart frame → LPS rotation with the LV axis `tilt` from the body axis,
/// the apex at `azimuth` (from +x towards −y) and `roll` about the long axis.
fn heart_rotation(tilt_deg: f64, azimuth_deg: f64, roll_deg: f64) -> Matrix3<f64> {
    let (t, a) = (tilt_deg.to_radians(), azimuth_deg.to_radians());
    let apex_dir = Vector3::new(t.sin() * a.cos(), -t.sin() * a.sin(), -t.cos());
    let z = -apex_dir;
    let towards_rv = Vector3::new(-0.6, -0.8, 0.0);
    let x0 = (towards_rv - z * towards_rv.dot(&z)).normalize();
    let x = Rotation3::from_axis_angle(&Unit::new_normalize(z), roll_deg.to_radians()) * x0;
    let y = z.cross(&x);
    Matrix3::from_columns(&[x, y, z])
}

/// A random rotation (uniform axis, angle uniform in 0–360°).
fn random_rotation(rng: &mut ChaCha8Rng) -> Matrix3<f64> {
    let axis = unit_vector(rng);
    let angle = uniform(rng, 0.0, 2.0 * PI);
    *Rotation3::from_axis_angle(&Unit::new_normalize(axis), angle).matrix()
}

fn rows(m: &Matrix3<f64>) -> [[f64; 3]; 3] {
    std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
}

fn triple(v: &Vector3<f64>) -> [f64; 3] {
    [v.x, v.y, v.z]
}

/// The LV region (epicardial spheroid below the base) as a signed distance in
/// CTA world, from the parameters alone.
struct LvRegion {
    rotation: Matrix3<f64>,
    origin: Vector3<f64>,
    semi: [f64; 3],
    z_base: f64,
}

impl LvRegion {
    fn distance(&self, x: &Vector3<f64>) -> f64 {
        let h = self.rotation.transpose() * (x - self.origin);
        ellipsoid(&h, self.semi).max(h.z - self.z_base)
    }

    /// Epicardial point and outward normal (CTA world) at height `zeta`, azimuth `phi`.
    fn epicardium(&self, zeta: f64, phi: f64) -> (Vector3<f64>, Vector3<f64>) {
        let [a, b, c] = self.semi;
        let z = -c + zeta * (self.z_base + c);
        let theta = (-z / c).clamp(-1.0, 1.0).acos();
        let (st, ct) = (theta.sin(), theta.cos());
        let p = Vector3::new(a * st * phi.cos(), b * st * phi.sin(), -c * ct);
        let n = Vector3::new(st * phi.cos() / a, st * phi.sin() / b, -ct / c).normalize();
        (self.rotation * p + self.origin, self.rotation * n)
    }
}

/// Whether the focus keeps `clearance` mm from the LV region (tested both ways
/// on surface samples of each body).
fn clear_of_lv(f: &Focus, lv: &LvRegion, clearance: f64) -> bool {
    let rot = f.rotation();
    let c = Vector3::from(f.centre_cta_mm);
    let n = 24;
    for i in 0..=n {
        let polar = PI * i as f64 / n as f64;
        for j in 0..(2 * n) {
            let az = PI * j as f64 / n as f64;
            let u = Vector3::new(polar.sin() * az.cos(), polar.sin() * az.sin(), polar.cos());
            let s = f.semi_axes_mm;
            let on_focus = c + rot * Vector3::new(s[0] * u.x, s[1] * u.y, s[2] * u.z);
            if lv.distance(&on_focus) < clearance {
                return false;
            }
            let zeta = i as f64 / n as f64;
            let (on_lv, _) = lv.epicardium(zeta, az);
            if f.signed_distance(&Point3::from(on_lv)) < clearance {
                return false;
            }
        }
    }
    f.signed_distance(&Point3::from(lv.origin)) > 0.0
}

/// Moves a focus along `direction` in 5 mm steps until it clears the LV.
fn push_clear(mut f: Focus, lv: &LvRegion, direction: Vector3<f64>) -> Focus {
    let step = direction.normalize() * 5.0;
    for _ in 0..80 {
        if clear_of_lv(&f, lv, 2.0) {
            break;
        }
        let c = Vector3::from(f.centre_cta_mm) + step;
        f.centre_cta_mm = triple(&c);
    }
    f
}

fn focus_semi_axes(rng: &mut ChaCha8Rng, kind: FocusKind) -> [f64; 3] {
    // first axis: the one along the touch normal when touching
    match kind {
        FocusKind::Liver => [
            uniform(rng, 45.0, 70.0),
            uniform(rng, 80.0, 110.0),
            uniform(rng, 70.0, 95.0),
        ],
        FocusKind::Stomach => [
            uniform(rng, 25.0, 40.0),
            uniform(rng, 40.0, 60.0),
            uniform(rng, 30.0, 45.0),
        ],
        FocusKind::Bowel => [
            uniform(rng, 10.0, 18.0),
            uniform(rng, 15.0, 30.0),
            uniform(rng, 12.0, 25.0),
        ],
    }
}

/// Draws the clinical patient of `config.seed`. `cta_centre` is the table
/// position the LV is placed near (CTA world), `spect_centre` the SPECT-world
/// point the LV is placed near.
pub(crate) fn draw(
    config: &PhantomConfig,
    cta_centre: Vector3<f64>,
    spect_centre: Vector3<f64>,
) -> PatientParams {
    let rng = &mut stream(config.seed, Stream::Clinical, 0);
    let LvDraw {
        long_axis,
        wall,
        apex_wall,
        base_fraction,
        radius: a,
        ratio,
        target_ml,
        rejected,
    } = draw_lv(rng);
    let b = a * ratio;
    let c = long_axis / (1.0 + base_fraction);
    let shape = HeartShape {
        lv_epi_radius_mm: a,
        lv_epi_radius_y_mm: Some(b),
        lv_epi_half_length_mm: c,
        lv_wall_mm: wall,
        lv_apex_wall_mm: apex_wall,
        base_fraction,
        rv_max_thickness_mm: uniform(rng, 10.0, 26.0),
        rv_wall_mm: uniform(rng, 3.0, 5.0),
        anterior_groove_deg: uniform(rng, 50.0, 80.0),
        inferior_groove_deg: -uniform(rng, 50.0, 80.0),
        anterior_twist_deg: uniform(rng, -15.0, 15.0),
        inferior_twist_deg: uniform(rng, -15.0, 15.0),
        rv_taper_height: uniform(rng, 0.2, 0.5),
        fat_mm: uniform(rng, 0.5, 4.0),
        groove_fat_mm: uniform(rng, 3.0, 8.0),
        aorta_radius_mm: uniform(rng, 11.0, 17.0),
        aorta_length_mm: uniform(rng, 35.0, 45.0),
        la_semi_axes_mm: [
            uniform(rng, 24.0, 34.0),
            uniform(rng, 18.0, 28.0),
            uniform(rng, 15.0, 22.0),
        ],
        coronary_radius_mm: uniform(rng, 1.4, 2.2),
        lcx_arc_deg: uniform(rng, 130.0, 170.0),
        pda_end_height: uniform(rng, 0.15, 0.45),
    };
    let myocardium = myocardium_ml(&shape);
    let lv_blood = uniform(rng, 200.0, 600.0);
    let cta = CtaContrast {
        lv_blood_hu: lv_blood,
        rv_blood_hu: lv_blood * uniform(rng, 0.6, 1.0),
        myocardium_hu: uniform(rng, 70.0, 130.0),
        fat_hu: uniform(rng, -120.0, -80.0),
        lung_hu: uniform(rng, -880.0, -720.0),
        soft_tissue_hu: uniform(rng, 30.0, 60.0),
        liver_hu: uniform(rng, 50.0, 80.0),
        bone_hu: uniform(rng, 400.0, 900.0),
        noise_sd_hu: uniform(rng, 10.0, 60.0),
        psf_fwhm_mm: uniform(rng, 0.5, 1.0),
    };

    let heart_axis = HeartAxis {
        tilt_from_body_axis_deg: uniform(rng, 20.0, 70.0),
        apex_azimuth_deg: uniform(rng, 20.0, 70.0),
        roll_deg: uniform(rng, -20.0, 20.0),
    };
    let rotation = heart_rotation(
        heart_axis.tilt_from_body_axis_deg,
        heart_axis.apex_azimuth_deg,
        heart_axis.roll_deg,
    );
    let z_base = base_fraction * c;
    let lv_centre_h = Vector3::new(0.0, 0.0, 0.5 * (z_base - c));
    let lv_centre = cta_centre
        + Vector3::new(
            uniform(rng, -5.0, 5.0),
            uniform(rng, -5.0, 5.0),
            uniform(rng, -5.0, 5.0),
        );
    let heart_origin = lv_centre - rotation * lv_centre_h;
    let chest_centre =
        heart_origin + Vector3::new(-uniform(rng, 15.0, 35.0), uniform(rng, 35.0, 55.0), 0.0);
    let body_semi_axes_mm = [uniform(rng, 140.0, 190.0), uniform(rng, 95.0, 135.0)];
    let placement = Placement {
        heart_rotation: rotation,
        heart_origin,
        chest_centre,
        body_semi_axes_mm,
        subcutaneous_fat_mm: uniform(rng, 5.0, 30.0),
        heart_tilt_deg: heart_axis.tilt_from_body_axis_deg,
    };

    // CTA acquisition: the field must hold both ventricles (a sphere about the
    // LV centre bounds them in-plane, their projection on z bounds them axially)
    let matrix = config.cta_grid.dims[0].min(config.cta_grid.dims[1]) as f64;
    let max_slices = config.cta_grid.dims[2];
    let fov = uniform(rng, 180.0, 400.0);
    let reach = a.max(b) + shape.rv_max_thickness_mm;
    let radius = ((0.5 * long_axis).powi(2) + reach * reach).sqrt() + 5.0;
    let tilt = heart_axis.tilt_from_body_axis_deg.to_radians();
    let z_half = 0.5 * long_axis * tilt.cos() + reach * tilt.sin();
    let coverage = uniform(rng, 120.0, 160.0).max(2.0 * z_half + 10.0);
    let min_spacing = (coverage / max_slices as f64).max(0.5);
    let slice_spacing = if min_spacing < 3.0 {
        uniform(rng, min_spacing, 3.0)
    } else {
        let _ = rng.random::<f64>();
        min_spacing
    };
    let slices = ((coverage / slice_spacing).ceil() as usize).clamp(16, max_slices);
    let slack_xy = (0.5 * fov - radius).max(0.0);
    let slack_z = (0.5 * slices as f64 * slice_spacing - z_half - 5.0).max(0.0);
    let cta_acq = CtaAcquisition {
        field_of_view_mm: fov,
        pixel_spacing_mm: fov / matrix,
        slice_spacing_mm: slice_spacing,
        slices,
        feet_first: rng.random::<f64>() < 0.5,
        negative_z_step: rng.random::<f64>() < 0.5,
        grid_offset_mm: [
            uniform(rng, -slack_xy, slack_xy),
            uniform(rng, -slack_xy, slack_xy),
            uniform(rng, -slack_z, slack_z),
        ],
    };

    // SPECT: orientation, repositioning, slab
    let orientation = if rng.random::<f64>() < 0.3 {
        SpectOrientation::Transaxial
    } else {
        SpectOrientation::ShortAxis
    };
    let patient_axis = unit_vector(rng);
    let patient_angle = uniform(rng, 0.0, 10.0);
    let in_plane = uniform(rng, 0.0, 360.0);
    let reorient_tilt = uniform(rng, 0.0, 8.0);
    let tilt_dir = uniform(rng, 0.0, 2.0 * PI);
    let grid_offset = [
        uniform(rng, -8.0, 8.0),
        uniform(rng, -8.0, 8.0),
        uniform(rng, -8.0, 8.0),
    ];
    let cut = (rng.random::<f64>() < 0.15).then(|| FovCut {
        end: if rng.random::<f64>() < 0.5 {
            LvEnd::Apex
        } else {
            LvEnd::Base
        },
        depth_fraction: uniform(rng, 0.1, 0.4),
    });
    let lv_centre_spect = spect_centre
        + Vector3::new(
            uniform(rng, -8.0, 8.0),
            uniform(rng, -8.0, 8.0),
            uniform(rng, -8.0, 8.0),
        );
    let max_deformation = config.max_deformation_mm;
    let n_bumps = 3 + (rng.random::<f64>() * 2.0) as usize;
    let bumps = (0..n_bumps)
        .map(|_| {
            let offset = unit_vector(rng) * uniform(rng, 0.0, 35.0);
            let magnitude = uniform(rng, 0.4, 1.0) * max_deformation;
            let w = unit_vector(rng) * magnitude;
            let centre = lv_centre_spect + offset;
            RbfBump {
                centre_mm: triple(&centre),
                sigma_mm: uniform(rng, 25.0, 40.0),
                weight_mm: triple(&w),
            }
        })
        .collect();
    let (defects, defect_wall_fraction) = draw_defects(rng, &shape);
    let soft = uniform(rng, 0.03, 0.1);
    let (sax_roll, sax_tilt) = match orientation {
        SpectOrientation::ShortAxis => (in_plane, reorient_tilt),
        SpectOrientation::Transaxial => (0.0, 0.0),
    };
    let spect = SpectParams {
        fwhm_mm: uniform(rng, 8.0, 15.0),
        // log-uniform: low-count and high-count studies equally often
        peak_counts: (uniform(rng, 30f64.ln(), 2000f64.ln())).exp(),
        rv_uptake: uniform(rng, 0.0, 0.3),
        blood_uptake: uniform(rng, 0.05, 0.15),
        // the liver's activity is its focus channel; its tissue layer is background
        liver_uptake: soft,
        soft_tissue_uptake: soft,
        lung_uptake: uniform(rng, 0.01, 0.04),
        sax_roll_deg: sax_roll,
        sax_tilt_deg: sax_tilt,
        sax_tilt_axis: [tilt_dir.cos(), tilt_dir.sin(), 0.0],
        scale: uniform(rng, 0.85, 1.15),
        lv_centre_spect_mm: triple(&lv_centre_spect),
        bumps,
        defects,
    };

    // foci, CTA world
    let lv = LvRegion {
        rotation,
        origin: heart_origin,
        semi: [a, b, c],
        z_base,
    };
    let touching = (rng.random::<f64>() < 0.45).then(|| {
        let u = rng.random::<f64>();
        if u < 0.4 {
            FocusKind::Liver
        } else if u < 0.7 {
            FocusKind::Stomach
        } else {
            FocusKind::Bowel
        }
    });
    let mut foci = Vec::new();
    let touch_focus = |kind: FocusKind, rng: &mut ChaCha8Rng| -> Focus {
        let zeta = uniform(rng, 0.3, 0.7);
        let phi = uniform(rng, -140.0, -95.0).to_radians();
        let (p, n) = lv.epicardium(zeta, phi);
        let semi = focus_semi_axes(rng, kind);
        let gap = uniform(rng, 0.0, 3.0);
        let any = unit_vector(rng);
        let e1 = (any - n * any.dot(&n)).normalize();
        let e2 = n.cross(&e1);
        let centre = p + n * (semi[0] + gap);
        Focus {
            kind,
            centre_cta_mm: triple(&centre),
            semi_axes_mm: semi,
            axes: rows(&Matrix3::from_columns(&[n, e1, e2])),
            peak_ratio: uniform(rng, 0.3, 2.0),
            touches_inferior_wall: true,
            gap_mm: gap,
        }
    };
    // a focus away from the wall: drawn at an offset from the LV centre (x and
    // y ranges, then a depth below it), turned at random, pushed clear of the LV
    let free_focus = |kind: FocusKind, rng: &mut ChaCha8Rng, ranges: [(f64, f64); 3]| -> Focus {
        let semi = focus_semi_axes(rng, kind);
        let [x, y, below] = ranges;
        let centre = lv_centre
            + Vector3::new(
                uniform(rng, x.0, x.1),
                uniform(rng, y.0, y.1),
                -uniform(rng, below.0, below.1),
            );
        let focus = Focus {
            kind,
            centre_cta_mm: triple(&centre),
            semi_axes_mm: semi,
            axes: rows(&random_rotation(rng)),
            peak_ratio: uniform(rng, 0.3, 2.0),
            touches_inferior_wall: false,
            gap_mm: 0.0,
        };
        push_clear(focus, &lv, centre - lv_centre)
    };
    let [ba, bb] = body_semi_axes_mm;
    if touching == Some(FocusKind::Liver) {
        foci.push(touch_focus(FocusKind::Liver, rng));
    } else {
        // the basic family's liver dome, moved down until it clears the LV
        let semi = [0.6 * ba, 0.75 * bb, 70.0];
        let centre = chest_centre + Vector3::new(-0.3 * ba, 0.1 * bb, -115.0);
        let liver = Focus {
            kind: FocusKind::Liver,
            centre_cta_mm: triple(&centre),
            semi_axes_mm: semi,
            axes: rows(&Matrix3::identity()),
            peak_ratio: uniform(rng, 0.3, 2.0),
            touches_inferior_wall: false,
            gap_mm: 0.0,
        };
        foci.push(push_clear(liver, &lv, -Vector3::z()));
    }
    if touching == Some(FocusKind::Stomach) {
        foci.push(touch_focus(FocusKind::Stomach, rng));
    } else if rng.random::<f64>() < 0.8 {
        foci.push(free_focus(
            FocusKind::Stomach,
            rng,
            [(40.0, 80.0), (-10.0, 40.0), (70.0, 110.0)],
        ));
    }
    if touching == Some(FocusKind::Bowel) {
        foci.push(touch_focus(FocusKind::Bowel, rng));
    }
    let loops = (rng.random::<f64>() * 4.0) as usize; // 0..=3
    for _ in 0..loops {
        foci.push(free_focus(
            FocusKind::Bowel,
            rng,
            [(-80.0, 80.0), (-50.0, 50.0), (100.0, 170.0)],
        ));
    }

    // CTA extras from their own stream (so they can be varied alone)
    let extra = &mut stream(config.seed, Stream::Clinical, 1);
    let n_calc = (extra.random::<f64>() * 7.0) as usize; // 0..=6
    let calcifications = (0..n_calc)
        .map(|_| Calcification {
            vessel: ["LAD", "LCX", "RCA"][((extra.random::<f64>() * 3.0) as usize).min(2)].into(),
            // proximal segments calcify most
            position: uniform(extra, 0.0, 1.0).powi(2) * 0.8,
            angle_deg: uniform(extra, 0.0, 360.0),
            radius_mm: uniform(extra, 0.8, 2.5),
            hu: uniform(extra, 400.0, 1200.0),
        })
        .collect();
    let svc = (extra.random::<f64>() < 0.7).then(|| {
        // right of and behind the ascending aorta, above the base
        let root = rotation * Vector3::new(0.2 * a, 0.35 * a, z_base) + heart_origin;
        let radius = uniform(extra, 7.0, 11.0);
        let away = shape.aorta_radius_mm + radius + uniform(extra, 8.0, 15.0);
        let angle = uniform(extra, 160.0, 220.0).to_radians(); // towards patient right (−x)
        let n_streaks = 2 + (extra.random::<f64>() * 6.0) as usize;
        SvcContrast {
            axis_xy_mm: [root.x + away * angle.cos(), root.y + away * angle.sin()],
            bottom_z_mm: root.z + uniform(extra, 5.0, 20.0),
            radius_mm: radius,
            hu: uniform(extra, 800.0, 2500.0),
            streaks: (0..n_streaks)
                .map(|_| Streak {
                    angle_deg: uniform(extra, 0.0, 180.0),
                    amplitude_hu: uniform(extra, 60.0, 300.0)
                        * if extra.random::<f64>() < 0.5 {
                            -1.0
                        } else {
                            1.0
                        },
                    width_mm: uniform(extra, 0.8, 3.0),
                    decay_mm: uniform(extra, 30.0, 100.0),
                })
                .collect(),
        }
    });

    let clinical = ClinicalParams {
        family: FAMILY_NAME.into(),
        generator_version: GENERATOR_VERSION,
        lv: LvSize {
            long_axis_mm: long_axis,
            target_myocardium_ml: target_ml,
            myocardium_ml: myocardium,
            rejected_draws: rejected,
        },
        heart_axis,
        cta: cta_acq,
        spect: SpectAcquisition {
            orientation,
            patient_rotation_deg: patient_angle,
            patient_rotation_axis: triple(&patient_axis),
            grid_offset_mm: grid_offset,
            cut,
        },
        foci,
        defect_wall_fraction,
        calcifications,
        svc,
    };
    PatientParams {
        shape,
        cta,
        placement,
        spect,
        clinical: Some(clinical),
    }
}

/// SPECT world → CTA world similarity: the repositioning rotation, the drawn
/// scale, the LV centre where drawn in both worlds.
pub(crate) fn similarity(params: &PatientParams, lv_centre_cta: &Point3<f64>) -> Similarity {
    let cl = params.clinical.as_ref().expect("clinical parameters");
    let axis = Vector3::from(cl.spect.patient_rotation_axis);
    let rotation = *Rotation3::from_axis_angle(
        &Unit::new_normalize(axis),
        cl.spect.patient_rotation_deg.to_radians(),
    )
    .matrix();
    let sp = &params.spect;
    let q_c = Vector3::from(sp.lv_centre_spect_mm);
    Similarity {
        scale: sp.scale,
        rotation,
        translation: lv_centre_cta.coords - sp.scale * (rotation * q_c),
    }
}

/// Direction cosines of the SPECT grid in SPECT world: for a short-axis grid
/// `Rᵀ · H · tilt · roll` (so grid → CTA is `H · tilt · roll`, as the basic
/// family's similarity), identity for transaxial.
pub(crate) fn spect_direction(params: &PatientParams, similarity: &Similarity) -> Matrix3<f64> {
    let cl = params.clinical.as_ref().expect("clinical parameters");
    match cl.spect.orientation {
        SpectOrientation::Transaxial => Matrix3::identity(),
        SpectOrientation::ShortAxis => {
            let sp = &params.spect;
            let tilt = Rotation3::from_axis_angle(
                &Unit::new_normalize(Vector3::from(sp.sax_tilt_axis)),
                sp.sax_tilt_deg.to_radians(),
            );
            let roll = Rotation3::from_axis_angle(&Vector3::z_axis(), sp.sax_roll_deg.to_radians());
            similarity.rotation.transpose()
                * params.placement.heart_rotation
                * tilt.matrix()
                * roll.matrix()
        }
    }
}

/// Places a grid of `dims` × `spacing` with `direction` so that its centre is
/// `centre` (world).
fn centred_grid(
    dims: [usize; 3],
    spacing: [f64; 3],
    direction: Matrix3<f64>,
    centre: Vector3<f64>,
) -> Result<Geometry, GeometryError> {
    let half = Vector3::from_fn(|a, _| 0.5 * (dims[a] as f64 - 1.0) * spacing[a]);
    let origin = centre - direction * half;
    Geometry::new(dims, spacing, triple(&origin), direction)
}

/// The SPECT grid: oriented as drawn, centred near the LV, or slid along k so
/// the slab cuts the apex (`apex_spect`) or base (`base_spect`) by the drawn depth.
pub(crate) fn spect_geometry(
    params: &PatientParams,
    config: &PhantomConfig,
    direction: Matrix3<f64>,
    lv_centre_spect: &Point3<f64>,
    apex_spect: &Point3<f64>,
    base_spect: &Point3<f64>,
) -> Result<Geometry, GeometryError> {
    let cl = params.clinical.as_ref().expect("clinical parameters");
    let spec = &config.spect_grid;
    let mut offset = Vector3::from(cl.spect.grid_offset_mm);
    if let Some(cut) = &cl.spect.cut {
        // k of the landmarks relative to the LV centre, grid axes
        let k_axis = direction.column(2).into_owned();
        let half = 0.5 * spec.dims[2] as f64 * spec.spacing[2];
        offset.z = match cut.end {
            LvEnd::Apex => {
                let k = (apex_spect - lv_centre_spect).dot(&k_axis);
                k + cut.depth_fraction * k.abs() + half
            }
            LvEnd::Base => {
                let k = (base_spect - lv_centre_spect).dot(&k_axis);
                k - cut.depth_fraction * k.abs() - half
            }
        };
    }
    let centre = lv_centre_spect.coords + direction * offset;
    centred_grid(spec.dims, spec.spacing, direction, centre)
}

/// The CTA grid: drawn field of view, spacing, slice order and patient
/// position, the LV centre offset as drawn.
pub(crate) fn cta_geometry(
    params: &PatientParams,
    config: &PhantomConfig,
    lv_centre_cta: &Point3<f64>,
) -> Result<Geometry, GeometryError> {
    let cl = params.clinical.as_ref().expect("clinical parameters");
    let acq = &cl.cta;
    let fx = if acq.feet_first { -1.0 } else { 1.0 };
    let fz = if acq.negative_z_step { -1.0 } else { 1.0 };
    let direction = Matrix3::from_diagonal(&Vector3::new(fx, 1.0, fz));
    let dims = [config.cta_grid.dims[0], config.cta_grid.dims[1], acq.slices];
    let spacing = [
        acq.pixel_spacing_mm,
        acq.pixel_spacing_mm,
        acq.slice_spacing_mm,
    ];
    let centre = lv_centre_cta.coords + Vector3::from(acq.grid_offset_mm);
    centred_grid(dims, spacing, direction, centre)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::phantom::{Family, Preset};

    fn params(preset: Preset, seed: u64) -> PatientParams {
        draw(
            &PhantomConfig::family_preset(Family::Clinical, preset, seed),
            Vector3::new(12.0, -35.0, -160.0),
            Vector3::zeros(),
        )
    }

    fn angle_deg(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
        (a.dot(b) / (a.norm() * b.norm()))
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees()
    }

    #[test]
    fn myocardium_volume_formula_matches_a_voxel_count() {
        let s = HeartShape {
            lv_epi_radius_mm: 31.0,
            lv_epi_radius_y_mm: Some(34.0),
            lv_epi_half_length_mm: 52.0,
            lv_wall_mm: 9.0,
            lv_apex_wall_mm: 7.0,
            base_fraction: 0.4,
            ..placeholder_shape()
        };
        // brute force: 0.5 mm voxel centres inside the epicardial and outside
        // the endocardial truncated spheroid
        let h = 0.5;
        let zb = s.base_fraction * s.lv_epi_half_length_mm;
        let inside = |p: &Vector3<f64>, a: f64, b: f64, c: f64| {
            (p.x / a).powi(2) + (p.y / b).powi(2) + (p.z / c).powi(2) <= 1.0 && p.z <= zb
        };
        let mut count = 0u64;
        let n = (40.0 / h) as i64;
        let nz = (60.0 / h) as i64;
        for k in -nz..=nz {
            for j in -n..=n {
                for i in -n..=n {
                    let p = Vector3::new(i as f64 * h, j as f64 * h, k as f64 * h);
                    if inside(&p, 31.0, 34.0, 52.0) && !inside(&p, 22.0, 25.0, 45.0) {
                        count += 1;
                    }
                }
            }
        }
        let brute = count as f64 * h * h * h / 1000.0;
        let analytic = myocardium_ml(&s);
        assert!(
            (brute - analytic).abs() < 0.005 * analytic,
            "{brute} vs {analytic}"
        );
    }

    #[test]
    fn drawn_clinical_cases_respect_the_issue_ranges_and_cover_every_variant() {
        let (mut sax, mut trans, mut ffs, mut hfs, mut neg, mut pos) = (0, 0, 0, 0, 0, 0);
        let (mut touching, mut cuts, mut kinds) = (0, 0, std::collections::BTreeSet::new());
        let (mut svc_cases, mut calcified) = (0, 0);
        for seed in 0..300 {
            for preset in [Preset::Small, Preset::Standard] {
                let p = params(preset, seed);
                let cl = p.clinical.as_ref().unwrap();
                let s = &p.shape;
                let long_axis = s.lv_epi_half_length_mm * (1.0 + s.base_fraction);
                assert!(
                    (60.0..=110.0).contains(&long_axis),
                    "seed {seed}: {long_axis}"
                );
                assert!((long_axis - cl.lv.long_axis_mm).abs() < 1e-9);
                assert!((6.0..=14.0).contains(&s.lv_wall_mm));
                assert!(
                    (60.0..=200.0).contains(&cl.lv.myocardium_ml),
                    "seed {seed}: {} ml",
                    cl.lv.myocardium_ml
                );
                assert!((cl.lv.myocardium_ml - myocardium_ml(s)).abs() < 1e-9);
                assert!((cl.lv.myocardium_ml - cl.lv.target_myocardium_ml).abs() < 0.01);
                // the LV axis really makes the drawn angle with the body axis
                let axis = p.placement.heart_rotation.column(2).into_owned();
                let tilt = angle_deg(&axis, &Vector3::z());
                assert!((tilt - cl.heart_axis.tilt_from_body_axis_deg).abs() < 1e-9);
                assert!((20.0..=70.0).contains(&tilt));
                let r = p.placement.heart_rotation;
                assert!((r.transpose() * r - Matrix3::identity()).amax() < 1e-12);
                assert!((r.determinant() - 1.0).abs() < 1e-12);
                let acq = &cl.cta;
                assert!((180.0..=400.0).contains(&acq.field_of_view_mm));
                assert!((0.5..=3.0).contains(&acq.slice_spacing_mm));
                let config = PhantomConfig::family_preset(Family::Clinical, preset, seed);
                assert!(acq.slices <= config.cta_grid.dims[2]);
                // both ventricles fit the axial coverage
                assert!(acq.slices as f64 * acq.slice_spacing_mm >= 120.0 - 1e-9);
                for f in &cl.foci {
                    assert!((0.3..=2.0).contains(&f.peak_ratio));
                    let lv = LvRegion {
                        rotation: p.placement.heart_rotation,
                        origin: p.placement.heart_origin,
                        semi: [
                            s.lv_epi_radius_mm,
                            s.lv_epi_radius_y_mm.unwrap(),
                            s.lv_epi_half_length_mm,
                        ],
                        z_base: s.base_fraction * s.lv_epi_half_length_mm,
                    };
                    assert!(clear_of_lv(f, &lv, -1e-6), "seed {seed}: {f:?}");
                    kinds.insert(format!("{:?}{}", f.kind, f.touches_inferior_wall));
                    touching += f.touches_inferior_wall as usize;
                }
                assert_eq!(
                    cl.foci
                        .iter()
                        .filter(|f| f.kind == FocusKind::Liver)
                        .count(),
                    1
                );
                match cl.spect.orientation {
                    SpectOrientation::ShortAxis => sax += 1,
                    SpectOrientation::Transaxial => trans += 1,
                }
                if acq.feet_first {
                    ffs += 1
                } else {
                    hfs += 1
                }
                if acq.negative_z_step {
                    neg += 1
                } else {
                    pos += 1
                }
                cuts += cl.spect.cut.is_some() as usize;
                assert!((8.0..=15.0).contains(&p.spect.fwhm_mm));
                assert!((30.0..=2000.0).contains(&p.spect.peak_counts));
                let b = s.lv_epi_radius_y_mm.unwrap();
                assert!((0.82..=1.22).contains(&(b / s.lv_epi_radius_mm)));
                assert!(b.min(s.lv_epi_radius_mm) >= s.lv_wall_mm + 8.0 - 1e-9);
                assert!(cl.calcifications.len() <= 6);
                for c in &cl.calcifications {
                    assert!((400.0..=1200.0).contains(&c.hu) && (0.8..=2.5).contains(&c.radius_mm));
                }
                if let Some(svc) = &cl.svc {
                    svc_cases += 1;
                    assert!((800.0..=2500.0).contains(&svc.hu));
                    assert!((2..=7).contains(&svc.streaks.len()));
                }
                calcified += !cl.calcifications.is_empty() as usize;
                assert!((0.0..=0.3).contains(&p.spect.rv_uptake));
                let total: f64 = p.spect.defects.iter().map(defect_wall_fraction).sum();
                assert!(
                    total <= MAX_DEFECT_WALL_FRACTION + 1e-9,
                    "seed {seed}: {total}"
                );
                for d in &p.spect.defects {
                    assert!((0.7..=1.0).contains(&d.severity));
                    let (lo, hi) = territory_range(&d.territory, s);
                    assert!(d.centre_azimuth_deg - d.half_width_deg >= lo - 1e-9);
                    assert!(d.centre_azimuth_deg + d.half_width_deg <= hi + 1e-9);
                }
            }
        }
        for (name, n) in [
            ("short axis", sax),
            ("transaxial", trans),
            ("feet first", ffs),
            ("head first", hfs),
            ("negative z", neg),
            ("positive z", pos),
            ("touching focus", touching),
            ("cut slab", cuts),
            ("SVC contrast", svc_cases),
            ("calcified", calcified),
        ] {
            assert!(n >= 30, "{name}: only {n} of 600");
        }
        // every kind both touching and not (the liver always exists)
        assert!(kinds.len() >= 5, "{kinds:?}");
    }

    #[test]
    fn clinical_draw_is_reproducible_and_independent_of_the_preset_for_anatomy() {
        let a = params(Preset::Small, 17);
        assert_eq!(a, params(Preset::Small, 17));
        assert_ne!(a, params(Preset::Small, 18));
        let b = params(Preset::Standard, 17);
        assert_eq!(a.shape, b.shape);
        assert_eq!(a.placement, b.placement);
    }
}
