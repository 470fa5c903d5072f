//! The randomised patient: every number the generator draws from the seed.
//!
//! Drawn once, in a fixed order, from the seed's parameter stream, then
//! recorded verbatim in truth.json (`generator`), so a study can be
//! regenerated or audited from its truth file alone.

use super::rng::{stream, Stream};
use nalgebra::{Matrix3, Rotation3, Unit, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Shape of the heart in its own frame (mm, degrees).
///
/// Heart frame: origin at the centre of the LV prolate spheroids, +z from apex
/// to base (apex at `z = -lv_epi_half_length_mm`), +x from the LV axis towards
/// the septum / RV, +y towards the anterior interventricular groove.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeartShape {
    /// Epicardial short semi-axis `a` (mm).
    pub lv_epi_radius_mm: f64,
    /// Epicardial long semi-axis `c` (mm).
    pub lv_epi_half_length_mm: f64,
    /// Epicardial short semi-axis along heart y (towards the anterior groove)
    /// when the cross-section is elliptic (clinical family); absent: `a`.
    /// The septum (at +x) then has curvature radius `b² / a` in short axis.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lv_epi_radius_y_mm: Option<f64>,
    /// Myocardial wall thickness at the equator (mm).
    pub lv_wall_mm: f64,
    /// Wall thickness at the apex (mm).
    pub lv_apex_wall_mm: f64,
    /// Base plane height as a fraction of `c` (`z_base = base_fraction · c`).
    pub base_fraction: f64,
    /// Largest outward extent of the RV crescent from the LV epicardium (mm).
    pub rv_max_thickness_mm: f64,
    /// RV free-wall thickness (mm).
    pub rv_wall_mm: f64,
    /// Azimuth of the anterior groove at the apex end (degrees, about +z from +x).
    pub anterior_groove_deg: f64,
    /// Azimuth of the inferior groove at the apex end (degrees, negative).
    pub inferior_groove_deg: f64,
    /// Change of the anterior groove azimuth from apex to base (degrees).
    pub anterior_twist_deg: f64,
    /// Change of the inferior groove azimuth from apex to base (degrees).
    pub inferior_twist_deg: f64,
    /// Normalised height (0 apex, 1 base) where the RV reaches full thickness.
    pub rv_taper_height: f64,
    /// Epicardial fat thickness away from the grooves (mm).
    pub fat_mm: f64,
    /// Extra fat in the interventricular and atrioventricular grooves (mm).
    pub groove_fat_mm: f64,
    /// Ascending aorta radius (mm).
    pub aorta_radius_mm: f64,
    /// Length of the aortic stub above the base (mm).
    pub aorta_length_mm: f64,
    /// Left atrium semi-axes (mm).
    pub la_semi_axes_mm: [f64; 3],
    /// Proximal coronary radius (mm); distal vessels taper to about half.
    pub coronary_radius_mm: f64,
    /// LCX length as an arc around the base (degrees).
    pub lcx_arc_deg: f64,
    /// How far the posterior descending branch of the RCA runs towards the apex
    /// (normalised height where it ends).
    pub pda_end_height: f64,
}

/// CT numbers (HU) and noise of the CTA.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CtaContrast {
    /// Contrast-enhanced LV blood, LA, aorta, coronaries.
    pub lv_blood_hu: f64,
    /// RV blood (usually less enhanced).
    pub rv_blood_hu: f64,
    /// Myocardium.
    pub myocardium_hu: f64,
    /// Epicardial and subcutaneous fat.
    pub fat_hu: f64,
    /// Aerated lung.
    pub lung_hu: f64,
    /// Muscle and mediastinal soft tissue.
    pub soft_tissue_hu: f64,
    /// Liver.
    pub liver_hu: f64,
    /// Vertebra and sternum (mixed cortical/cancellous).
    pub bone_hu: f64,
    /// Standard deviation of the additive Gaussian noise (HU).
    pub noise_sd_hu: f64,
    /// FWHM of the scanner point-spread function (mm).
    pub psf_fwhm_mm: f64,
}

/// Where the heart and chest sit in CTA world (LPS mm).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Placement {
    /// Heart frame → CTA world rotation (columns: heart x, y, z in LPS).
    pub heart_rotation: Matrix3<f64>,
    /// CTA-world position of the heart-frame origin.
    pub heart_origin: Vector3<f64>,
    /// Centre of the chest cross-section (x, y) and a reference height (z).
    pub chest_centre: Vector3<f64>,
    /// Body outline semi-axes (left-right, anterior-posterior) (mm).
    pub body_semi_axes_mm: [f64; 2],
    /// Subcutaneous fat thickness (mm).
    pub subcutaneous_fat_mm: f64,
    /// Tilt of the heart from the reference orientation (degrees).
    pub heart_tilt_deg: f64,
}

/// A regional perfusion defect of the LV myocardium.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Defect {
    /// Coronary territory: `LAD`, `LCX` or `RCA`.
    pub territory: String,
    /// Azimuth of the defect centre in the heart frame (degrees).
    pub centre_azimuth_deg: f64,
    /// Normalised height of the centre (0 apex, 1 base).
    pub centre_height: f64,
    /// Angular half-width (degrees) of the full-severity core plus taper.
    pub half_width_deg: f64,
    /// Half-extent in normalised height.
    pub half_height: f64,
    /// Fractional uptake reduction at the centre (0–1).
    pub severity: f64,
}

/// One Gaussian bump of the non-rigid displacement (SPECT world).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RbfBump {
    /// Centre (SPECT world, mm).
    pub centre_mm: [f64; 3],
    /// Width σ (mm).
    pub sigma_mm: f64,
    /// Displacement at the centre (mm).
    pub weight_mm: [f64; 3],
}

/// SPECT imaging and the SPECT→CTA truth.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SpectParams {
    /// Resolution (FWHM, mm) of the reconstructed image.
    pub fwhm_mm: f64,
    /// Expected counts at the brightest blurred LV-myocardium voxel.
    pub peak_counts: f64,
    /// Uptake of the RV myocardium relative to normal LV myocardium.
    pub rv_uptake: f64,
    /// Uptake of blood pools.
    pub blood_uptake: f64,
    /// Uptake of the liver (extra-cardiac activity next to the inferior wall).
    pub liver_uptake: f64,
    /// Uptake of other soft tissue.
    pub soft_tissue_uptake: f64,
    /// Uptake of lung.
    pub lung_uptake: f64,
    /// Roll of the short-axis frame about the LV long axis (degrees, any).
    pub sax_roll_deg: f64,
    /// Tilt of the SPECT z axis from the true long axis (degrees).
    pub sax_tilt_deg: f64,
    /// Axis (heart frame, unit) of that tilt.
    pub sax_tilt_axis: [f64; 3],
    /// Scale of the similarity SPECT→CTA (SPECT heart = CTA heart / scale).
    pub scale: f64,
    /// SPECT-world position of the LV centre (mm).
    pub lv_centre_spect_mm: [f64; 3],
    /// Non-rigid bumps (SPECT world).
    pub bumps: Vec<RbfBump>,
    /// Perfusion defects (0–3, distinct territories).
    pub defects: Vec<Defect>,
}

/// The whole random patient.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PatientParams {
    /// Heart shape in the heart frame.
    pub shape: HeartShape,
    /// CT numbers.
    pub cta: CtaContrast,
    /// Pose in the chest.
    pub placement: Placement,
    /// SPECT imaging and truth transform parameters.
    pub spect: SpectParams,
    /// What only the clinical family draws (absent for the basic family).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clinical: Option<super::clinical::ClinicalParams>,
}

/// Reference heart orientation in LPS: apex left, anterior, inferior.
/// Returns the heart frame → LPS rotation (columns: x towards the RV, y towards the
/// anterior groove, z from apex to base).
pub(crate) fn reference_heart_rotation() -> Matrix3<f64> {
    let apex_dir = Vector3::new(0.58, -0.58, -0.57).normalize();
    let z = -apex_dir;
    // the RV lies to the right of and anterior to the LV
    let towards_rv = Vector3::new(-0.6, -0.8, 0.0);
    let x = (towards_rv - z * towards_rv.dot(&z)).normalize();
    let y = z.cross(&x);
    Matrix3::from_columns(&[x, y, z])
}

pub(crate) fn uniform(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.random::<f64>()
}

pub(crate) fn unit_vector(rng: &mut ChaCha8Rng) -> Vector3<f64> {
    // uniform on the sphere: z uniform, azimuth uniform
    let z = uniform(rng, -1.0, 1.0);
    let phi = uniform(rng, 0.0, 2.0 * PI);
    let r = (1.0 - z * z).sqrt();
    Vector3::new(r * phi.cos(), r * phi.sin(), z)
}

/// Draws the patient of `seed`. `cta_centre` is the CTA grid centre (LPS mm),
/// `spect_centre` the SPECT grid centre (SPECT world mm); `max_deformation_mm`
/// bounds each bump's displacement.
pub(crate) fn draw(
    seed: u64,
    cta_centre: Vector3<f64>,
    spect_centre: Vector3<f64>,
    max_deformation_mm: f64,
) -> PatientParams {
    let rng = &mut stream(seed, Stream::Parameters, 0);
    let a = uniform(rng, 25.0, 35.0);
    let c = uniform(rng, 40.0, 50.0);
    let wall = uniform(rng, 8.0, 12.0);
    let shape = HeartShape {
        lv_epi_radius_mm: a,
        lv_epi_half_length_mm: c,
        lv_epi_radius_y_mm: None,
        lv_wall_mm: wall,
        lv_apex_wall_mm: wall * uniform(rng, 0.65, 0.85),
        base_fraction: uniform(rng, 0.35, 0.55),
        rv_max_thickness_mm: uniform(rng, 14.0, 22.0),
        rv_wall_mm: uniform(rng, 3.0, 5.0),
        anterior_groove_deg: uniform(rng, 55.0, 75.0),
        inferior_groove_deg: -uniform(rng, 55.0, 75.0),
        anterior_twist_deg: uniform(rng, -12.0, 12.0),
        inferior_twist_deg: uniform(rng, -12.0, 12.0),
        rv_taper_height: uniform(rng, 0.25, 0.45),
        fat_mm: uniform(rng, 1.0, 3.0),
        groove_fat_mm: uniform(rng, 3.0, 6.0),
        aorta_radius_mm: uniform(rng, 12.0, 15.0),
        aorta_length_mm: uniform(rng, 35.0, 45.0),
        la_semi_axes_mm: [
            uniform(rng, 26.0, 32.0),
            uniform(rng, 20.0, 26.0),
            uniform(rng, 16.0, 20.0),
        ],
        coronary_radius_mm: uniform(rng, 1.6, 2.0),
        lcx_arc_deg: uniform(rng, 140.0, 170.0),
        pda_end_height: uniform(rng, 0.2, 0.4),
    };
    let lv_blood = uniform(rng, 300.0, 450.0);
    let cta = CtaContrast {
        lv_blood_hu: lv_blood,
        rv_blood_hu: lv_blood * uniform(rng, 0.6, 1.0),
        myocardium_hu: uniform(rng, 80.0, 120.0),
        fat_hu: uniform(rng, -110.0, -90.0),
        lung_hu: uniform(rng, -850.0, -750.0),
        soft_tissue_hu: uniform(rng, 35.0, 55.0),
        liver_hu: uniform(rng, 55.0, 70.0),
        bone_hu: uniform(rng, 500.0, 800.0),
        noise_sd_hu: uniform(rng, 15.0, 30.0),
        psf_fwhm_mm: uniform(rng, 0.5, 0.8),
    };

    // tilt the reference orientation by up to 20° about a random axis
    let tilt_axis = unit_vector(rng);
    let tilt = uniform(rng, 0.0, 20.0);
    let heart_rotation =
        Rotation3::from_axis_angle(&Unit::new_normalize(tilt_axis), tilt.to_radians()).matrix()
            * reference_heart_rotation();
    // place the LV centre (mid long axis) near the CTA grid centre
    let lv_centre_h = Vector3::new(
        shape.rv_max_thickness_mm / 4.0,
        0.0,
        0.5 * (shape.base_fraction * c - c) + 8.0,
    );
    let jitter = Vector3::new(
        uniform(rng, -5.0, 5.0),
        uniform(rng, -5.0, 5.0),
        uniform(rng, -5.0, 5.0),
    );
    let heart_origin = cta_centre + jitter - heart_rotation * lv_centre_h;
    let chest_centre =
        heart_origin + Vector3::new(-uniform(rng, 20.0, 30.0), uniform(rng, 40.0, 50.0), 0.0);
    let placement = Placement {
        heart_rotation,
        heart_origin,
        chest_centre,
        body_semi_axes_mm: [uniform(rng, 150.0, 180.0), uniform(rng, 105.0, 125.0)],
        subcutaneous_fat_mm: uniform(rng, 8.0, 20.0),
        heart_tilt_deg: tilt,
    };

    let tilt_axis_h = unit_vector(rng);
    let lv_centre_spect = spect_centre
        + Vector3::new(
            uniform(rng, -8.0, 8.0),
            uniform(rng, -8.0, 8.0),
            uniform(rng, -8.0, 8.0),
        );
    let n_bumps = 3 + (rng.random::<f64>() * 2.0) as usize; // 3 or 4
    let bumps = (0..n_bumps)
        .map(|_| {
            let offset = unit_vector(rng) * uniform(rng, 0.0, 35.0);
            let magnitude = uniform(rng, 0.4, 1.0) * max_deformation_mm;
            let w = unit_vector(rng) * magnitude;
            let centre = lv_centre_spect + offset;
            RbfBump {
                centre_mm: [centre.x, centre.y, centre.z],
                sigma_mm: uniform(rng, 25.0, 40.0),
                weight_mm: [w.x, w.y, w.z],
            }
        })
        .collect();
    let defects = draw_defects(rng, &shape);
    let spect = SpectParams {
        fwhm_mm: uniform(rng, 12.0, 15.0),
        peak_counts: uniform(rng, 120.0, 250.0),
        rv_uptake: uniform(rng, 0.3, 0.5),
        blood_uptake: uniform(rng, 0.08, 0.15),
        liver_uptake: uniform(rng, 0.3, 0.7),
        soft_tissue_uptake: uniform(rng, 0.05, 0.1),
        lung_uptake: uniform(rng, 0.02, 0.04),
        sax_roll_deg: uniform(rng, 0.0, 360.0),
        sax_tilt_deg: uniform(rng, 0.0, 8.0),
        sax_tilt_axis: [tilt_axis_h.x, tilt_axis_h.y, tilt_axis_h.z],
        scale: uniform(rng, 0.85, 1.15),
        lv_centre_spect_mm: [lv_centre_spect.x, lv_centre_spect.y, lv_centre_spect.z],
        bumps,
        defects,
    };
    PatientParams {
        shape,
        cta,
        placement,
        spect,
        clinical: None,
    }
}

/// Territory azimuth ranges (degrees) in the heart frame, given the grooves.
pub(crate) fn territory_range(territory: &str, shape: &HeartShape) -> (f64, f64) {
    let ant = shape.anterior_groove_deg;
    let inf = shape.inferior_groove_deg;
    match territory {
        // anterior wall and anterior septum
        "LAD" => (-5.0, ant + 60.0),
        // lateral wall
        "LCX" => (ant + 60.0, 360.0 + inf - 60.0),
        // inferior wall and inferior septum
        _ => (inf - 60.0, -5.0),
    }
}

fn draw_defects(rng: &mut ChaCha8Rng, shape: &HeartShape) -> Vec<Defect> {
    let count = (rng.random::<f64>() * 4.0) as usize; // 0..=3
    let mut territories = vec!["LAD", "LCX", "RCA"];
    // random order, then take `count`
    for i in (1..territories.len()).rev() {
        let j = (rng.random::<f64>() * (i + 1) as f64) as usize;
        territories.swap(i, j.min(i));
    }
    territories
        .into_iter()
        .take(count)
        .map(|t| {
            let (lo, hi) = territory_range(t, shape);
            let half_width = uniform(rng, 20.0, 45.0).min(0.5 * (hi - lo));
            let centre = uniform(rng, lo + half_width, hi - half_width);
            let half_height = uniform(rng, 0.15, 0.35);
            // LAD defects often reach the apex; others sit mid-ventricle
            let centre_height = if t == "LAD" {
                uniform(rng, 0.2, 0.6)
            } else {
                uniform(rng, 0.35, 0.75)
            };
            Defect {
                territory: t.to_string(),
                centre_azimuth_deg: centre,
                centre_height,
                half_width_deg: half_width,
                half_height,
                severity: uniform(rng, 0.3, 0.8),
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reference_orientation_points_apex_left_anterior_inferior() {
        let r = reference_heart_rotation();
        assert!((r.determinant() - 1.0).abs() < 1e-12);
        let apex = -r.column(2);
        assert!(apex.x > 0.0 && apex.y < 0.0 && apex.z < 0.0);
        // anterior groove side faces anterior-superior
        let y = r.column(1);
        assert!(y.y < 0.0 && y.z > 0.0);
        // septum faces the patient's right
        assert!(r.column(0).x < 0.0);
    }

    #[test]
    fn drawn_parameters_respect_issue_ranges() {
        for seed in 0..50 {
            let p = draw(seed, Vector3::zeros(), Vector3::zeros(), 4.0);
            assert!((25.0..=35.0).contains(&p.shape.lv_epi_radius_mm));
            assert!((40.0..=50.0).contains(&p.shape.lv_epi_half_length_mm));
            assert!((8.0..=12.0).contains(&p.shape.lv_wall_mm));
            assert!((0.85..=1.15).contains(&p.spect.scale));
            assert!((12.0..=15.0).contains(&p.spect.fwhm_mm));
            assert!(p.spect.defects.len() <= 3);
            assert!(p.placement.heart_tilt_deg <= 20.0);
            for d in &p.spect.defects {
                let (lo, hi) = territory_range(&d.territory, &p.shape);
                assert!(d.centre_azimuth_deg >= lo && d.centre_azimuth_deg <= hi);
            }
        }
    }
}
