//! `polar_map.png` + `polar_map.json`: the AHA 17-segment bullseye of SPECT uptake.
//!
//! Sampling follows nuclear-cardiology practice (maximum-count circumferential
//! profiles) on the SPECT volume registered to CTA: rays leave the LV long
//! axis perpendicular to it in short-axis planes (cylindrical part, basal to
//! apical rings) and leave a point on the axis over a hemisphere towards the
//! apex (spherical part, the apical cap, segment 17); each ray's value is the
//! largest uptake within `max_radius_mm`, i.e. the myocardium's count.
//!
//! Bullseye layout, viewed from the apex: apex at the centre, base at the rim,
//! anterior up, septum left, inferior down, lateral right. The anterior RV
//! insertion is the border of segments 1/2 (120°), the inferior one the border
//! of 3/4 (240°); the septum lies between them. Territories: LAD 1, 2, 7, 8,
//! 13, 14, 17; RCA 3, 4, 9, 10, 15; LCX 5, 6, 11, 12, 16.

use super::canvas::{jet, Canvas, BLACK, WHITE};
use super::FusionError;
use crate::imaging::resample::Interpolant;
use crate::imaging::{Interpolation, Volume};
use nalgebra::{Point3, Unit, Vector3};
use serde::{Deserialize, Serialize};

/// Bullseye radius where the apical cap (segment 17) ends.
const CAP_RHO: f64 = 0.25;

/// The LV's orientation in CTA space (LPS mm).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BullseyeFrame {
    /// Epicardial apex.
    pub apex: Point3<f64>,
    /// Centre of the basal (mitral) plane.
    pub base: Point3<f64>,
    /// Anterior RV insertion (anterior interventricular groove).
    pub anterior_rv_insertion: Point3<f64>,
    /// Inferior RV insertion (posterior interventricular groove): fixes which
    /// side of the anterior insertion the septum is on.
    pub inferior_rv_insertion: Point3<f64>,
}

/// Sampling parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PolarMapOptions {
    /// Rays end this far from their origin (mm): beyond the LV wall, short of other organs.
    pub max_radius_mm: f64,
    /// Step along each ray (mm).
    pub radial_step_mm: f64,
    /// Depth of the apical cap as a fraction of the apex–base length.
    pub apical_cap_fraction: f64,
    /// Side of the bullseye raster (pixels).
    pub image_px: usize,
}

impl Default for PolarMapOptions {
    fn default() -> Self {
        PolarMapOptions {
            max_radius_mm: 40.0,
            radial_step_mm: 0.5,
            apical_cap_fraction: 0.15,
            image_px: 257,
        }
    }
}

/// Coronary territory of a segment (standard AHA assignment).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Territory {
    /// Left anterior descending artery.
    #[serde(rename = "LAD")]
    Lad,
    /// Right coronary artery.
    #[serde(rename = "RCA")]
    Rca,
    /// Left circumflex artery.
    #[serde(rename = "LCX")]
    Lcx,
}

/// AHA names, index = segment − 1.
const SEGMENT_NAMES: [&str; 17] = [
    "basal anterior",
    "basal anteroseptal",
    "basal inferoseptal",
    "basal inferior",
    "basal inferolateral",
    "basal anterolateral",
    "mid anterior",
    "mid anteroseptal",
    "mid inferoseptal",
    "mid inferior",
    "mid inferolateral",
    "mid anterolateral",
    "apical anterior",
    "apical septal",
    "apical inferior",
    "apical lateral",
    "apex",
];

/// The territory of AHA segment `id` (1–17).
pub fn territory_of(id: u8) -> Territory {
    match id {
        1 | 2 | 7 | 8 | 13 | 14 | 17 => Territory::Lad,
        3 | 4 | 9 | 10 | 15 => Territory::Rca,
        _ => Territory::Lcx,
    }
}

/// The AHA segment at bullseye radius `rho ∈ [0, 1]` (0 = apex) and angle
/// `theta_deg` (counter-clockwise from the right, anterior at 90°); `None`
/// outside the bullseye.
pub fn segment_of(rho: f64, theta_deg: f64) -> Option<u8> {
    if !(0.0..=1.0).contains(&rho) || !theta_deg.is_finite() {
        return None;
    }
    let theta = theta_deg.rem_euclid(360.0);
    if rho < CAP_RHO {
        return Some(17);
    }
    if rho < 0.5 {
        let k = (((theta + 45.0) % 360.0) / 90.0) as u8;
        return Some(12 + if k == 0 { 4 } else { k });
    }
    let k = (theta / 60.0) as u8;
    let sector = if k == 0 { 6 } else { k };
    Some(if rho < 0.75 { 6 + sector } else { sector })
}

/// Uptake of one segment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegmentUptake {
    /// AHA number, 1–17.
    pub id: u8,
    /// AHA name.
    pub name: String,
    /// Coronary territory.
    pub territory: Territory,
    /// Mean of the ray maxima over the segment's bullseye pixels; `None` when
    /// no ray hit SPECT data.
    pub mean_uptake: Option<f64>,
    /// `mean_uptake` relative to the best segment (%).
    pub percent_of_max: Option<f64>,
    /// Bullseye pixels with data.
    pub pixels: usize,
}

/// Uptake of one coronary territory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TerritoryUptake {
    /// The territory.
    pub territory: Territory,
    /// Its AHA segments.
    pub segments: Vec<u8>,
    /// Mean over the territory's bullseye pixels.
    pub mean_uptake: Option<f64>,
    /// Relative to the best segment (%).
    pub percent_of_max: Option<f64>,
}

/// A computed bullseye: the content of `polar_map.json` plus its raster.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolarMap {
    /// The 17 segments in AHA order.
    pub segments: Vec<SegmentUptake>,
    /// LAD, RCA, LCX.
    pub territories: Vec<TerritoryUptake>,
    /// The frame sampled in (CTA LPS mm).
    pub frame: BullseyeFrame,
    /// How it was sampled.
    pub options: PolarMapOptions,
    /// Bullseye raster, `image_px²`, row-major top to bottom; NaN = no data or outside.
    #[serde(skip)]
    pub raster: Vec<f32>,
}

/// The orthonormal sampling frame derived from an [`BullseyeFrame`].
struct Axes {
    apex: Point3<f64>,
    length: f64,
    /// Base → apex.
    u: Unit<Vector3<f64>>,
    /// Towards the anterior RV insertion, ⊥ u.
    anterior: Vector3<f64>,
    /// ⊥ u and `anterior`, oriented so that rotating from `anterior` towards it reaches the septum.
    septal_turn: Vector3<f64>,
}

impl Axes {
    fn new(f: &BullseyeFrame) -> Result<Self, FusionError> {
        let axis = f.apex - f.base;
        let length = axis.norm();
        if !(length.is_finite() && length >= 10.0) {
            return Err(FusionError::Input(format!(
                "apex and base are {length:.1} mm apart; the LV long axis needs at least 10 mm"
            )));
        }
        let u = Unit::new_normalize(axis);
        let perp = |p: &Point3<f64>| {
            let r = p - f.base;
            r - u.into_inner() * r.dot(&u)
        };
        let a = perp(&f.anterior_rv_insertion);
        let i = perp(&f.inferior_rv_insertion);
        if a.norm() < 1.0 || i.norm() < 1.0 {
            return Err(FusionError::Input(
                "an RV insertion point lies on the LV long axis".into(),
            ));
        }
        let anterior = a.normalize();
        let w = u.cross(&anterior);
        // the inferior insertion sits at +120° from the anterior one
        let side = i.normalize().dot(&w);
        if side.abs() < 0.1 {
            return Err(FusionError::Input(
                "the RV insertion points are collinear with the long axis; the septal side is undefined".into(),
            ));
        }
        Ok(Axes {
            apex: f.apex,
            length,
            u,
            anterior,
            septal_turn: w * side.signum(),
        })
    }

    /// Unit direction ⊥ u at bullseye angle `theta_deg`.
    fn radial(&self, theta_deg: f64) -> Vector3<f64> {
        let t = (theta_deg - 120.0).to_radians();
        self.anterior * t.cos() + self.septal_turn * t.sin()
    }

    /// Origin and direction of the ray for bullseye `(rho, theta)`.
    fn ray(&self, rho: f64, theta_deg: f64, cap_fraction: f64) -> (Point3<f64>, Vector3<f64>) {
        let radial = self.radial(theta_deg);
        if rho < CAP_RHO {
            let phi = std::f64::consts::FRAC_PI_2 * rho / CAP_RHO;
            let origin = self.apex - self.u.into_inner() * (cap_fraction * self.length);
            (origin, self.u.into_inner() * phi.cos() + radial * phi.sin())
        } else {
            let f = cap_fraction + (rho - CAP_RHO) / (1.0 - CAP_RHO) * (1.0 - cap_fraction);
            (self.apex - self.u.into_inner() * (f * self.length), radial)
        }
    }
}

/// Samples the bullseye of `spect_on_cta` (SPECT registered to the CTA grid;
/// voxels equal to `fill` are outside the SPECT field of view and ignored).
///
/// # Errors
/// [`FusionError::Input`] for a degenerate frame;
/// [`FusionError::InvalidParameter`] for options out of range.
pub fn polar_map(
    spect_on_cta: &Volume<f32>,
    fill: f32,
    frame: &BullseyeFrame,
    options: &PolarMapOptions,
) -> Result<PolarMap, FusionError> {
    if !(options.max_radius_mm > 0.0
        && options.radial_step_mm > 0.0
        && options.max_radius_mm / options.radial_step_mm <= 10_000.0
        && (0.0..0.5).contains(&options.apical_cap_fraction)
        && (16..=2048).contains(&options.image_px))
    {
        return Err(FusionError::InvalidParameter {
            name: "polar_map",
            reason: "need max_radius_mm > 0, radial_step_mm > 0 (≤ 10000 steps), apical_cap_fraction in [0, 0.5), image_px in 16..=2048".into(),
        });
    }
    let axes = Axes::new(frame)?;
    let g = &spect_on_cta.geometry;
    let nm = Interpolant::new(spect_on_cta, Interpolation::Trilinear);
    let steps = (options.max_radius_mm / options.radial_step_mm).floor() as usize;
    let ray_max = |rho: f64, theta: f64| -> f32 {
        let (origin, dir) = axes.ray(rho, theta, options.apical_cap_fraction);
        let mut best = f32::NAN;
        for s in 0..=steps {
            let p = origin + dir * (s as f64 * options.radial_step_mm);
            if let Some(v) = nm.sample(&g.point_to_index(&p)) {
                if v != fill && v.is_finite() && (best.is_nan() || v > best) {
                    best = v;
                }
            }
        }
        best
    };
    let n = options.image_px;
    let half = n as f64 / 2.0;
    let centre = (n as f64 - 1.0) / 2.0;
    let mut raster = vec![f32::NAN; n * n];
    let mut sums = [0.0f64; 17];
    let mut counts = [0usize; 17];
    for py in 0..n {
        for px in 0..n {
            let dx = px as f64 - centre;
            let dy = centre - py as f64;
            let rho = (dx * dx + dy * dy).sqrt() / half;
            let theta = dy.atan2(dx).to_degrees();
            let Some(seg) = segment_of(rho, theta) else {
                continue;
            };
            let v = ray_max(rho, theta);
            raster[px + n * py] = v;
            if v.is_finite() {
                sums[seg as usize - 1] += v as f64;
                counts[seg as usize - 1] += 1;
            }
        }
    }
    let means: Vec<Option<f64>> = (0..17)
        .map(|s| (counts[s] > 0).then(|| sums[s] / counts[s] as f64))
        .collect();
    let best = means.iter().flatten().copied().fold(f64::NAN, f64::max);
    let percent = |m: Option<f64>| m.filter(|_| best > 0.0).map(|m| 100.0 * m / best);
    let segments = (0..17)
        .map(|s| SegmentUptake {
            id: s as u8 + 1,
            name: SEGMENT_NAMES[s].to_string(),
            territory: territory_of(s as u8 + 1),
            mean_uptake: means[s],
            percent_of_max: percent(means[s]),
            pixels: counts[s],
        })
        .collect();
    let territories = [Territory::Lad, Territory::Rca, Territory::Lcx]
        .into_iter()
        .map(|t| {
            let ids: Vec<u8> = (1..=17).filter(|&id| territory_of(id) == t).collect();
            let (sum, count) = ids.iter().fold((0.0, 0usize), |(s, c), &id| {
                (s + sums[id as usize - 1], c + counts[id as usize - 1])
            });
            let mean = (count > 0).then(|| sum / count as f64);
            TerritoryUptake {
                territory: t,
                segments: ids,
                mean_uptake: mean,
                percent_of_max: percent(mean),
            }
        })
        .collect();
    Ok(PolarMap {
        segments,
        territories,
        frame: *frame,
        options: *options,
        raster,
    })
}

impl PolarMap {
    /// The bullseye picture: uptake in the jet scale relative to the best
    /// segment's mean (0–100 %), segment borders, segment numbers and a colour bar.
    ///
    /// # Errors
    /// [`FusionError::Input`] when the map holds no raster (deserialised JSON).
    pub fn to_png(&self) -> Result<Vec<u8>, FusionError> {
        let n = self.options.image_px;
        if self.raster.len() != n * n {
            return Err(FusionError::Input(
                "the polar map has no raster to draw".into(),
            ));
        }
        let best = self
            .segments
            .iter()
            .filter_map(|s| s.mean_uptake)
            .fold(f64::NAN, f64::max) as f32;
        let scale = if best > 0.0 { best } else { 1.0 };
        let margin = 8usize;
        let mut c = Canvas::new(n + 2 * margin + 70, n + 2 * margin, [24, 24, 24]);
        for py in 0..n {
            for px in 0..n {
                let v = self.raster[px + n * py];
                let centre = (n as f64 - 1.0) / 2.0;
                let (dx, dy) = (px as f64 - centre, centre - py as f64);
                if (dx * dx + dy * dy).sqrt() > n as f64 / 2.0 {
                    continue;
                }
                let colour = if v.is_finite() { jet(v / scale) } else { BLACK };
                c.put((px + margin) as i64, (py + margin) as i64, colour);
            }
        }
        // borders: ring circles, then sector spokes of each ring
        let (cx, cy) = ((n / 2 + margin) as f64, (n / 2 + margin) as f64);
        let r_px = n as f64 / 2.0;
        for ring in [CAP_RHO, 0.5, 0.75, 1.0] {
            let steps = (2.0 * std::f64::consts::PI * ring * r_px * 2.0) as usize;
            for s in 0..steps {
                let a = s as f64 / steps as f64 * std::f64::consts::TAU;
                c.put(
                    (cx + ring * r_px * a.cos()).round() as i64,
                    (cy - ring * r_px * a.sin()).round() as i64,
                    BLACK,
                );
            }
        }
        let spoke = |c: &mut Canvas, deg: f64, r0: f64, r1: f64| {
            let a = deg.to_radians();
            c.line(
                (cx + r0 * r_px * a.cos()).round() as i64,
                (cy - r0 * r_px * a.sin()).round() as i64,
                (cx + r1 * r_px * a.cos()).round() as i64,
                (cy - r1 * r_px * a.sin()).round() as i64,
                BLACK,
            );
        };
        for k in 0..6 {
            spoke(&mut c, 60.0 * k as f64, 0.5, 1.0);
        }
        for k in 0..4 {
            spoke(&mut c, 45.0 + 90.0 * k as f64, CAP_RHO, 0.5);
        }
        // segment numbers at segment centres
        let label = |c: &mut Canvas, id: u8, rho: f64, deg: f64| {
            let text = id.to_string();
            let a = deg.to_radians();
            let x = cx + rho * r_px * a.cos() - Canvas::text_width(&text, 2) as f64 / 2.0;
            let y = cy - rho * r_px * a.sin() - 5.0;
            c.text(x.round() as i64, y.round() as i64, &text, 2, WHITE);
        };
        for s in 0..6u8 {
            let deg = 90.0 + 60.0 * s as f64;
            label(&mut c, s + 1, 0.875, deg);
            label(&mut c, s + 7, 0.625, deg);
        }
        for s in 0..4u8 {
            label(&mut c, 13 + s, 0.375, 90.0 + 90.0 * s as f64);
        }
        label(&mut c, 17, 0.0, 0.0);
        c.colour_bar(
            (n + 2 * margin + 4) as i64,
            margin as i64 + 2,
            16,
            n as i64 - 4,
            jet,
            0.0,
            100.0,
            WHITE,
        );
        c.to_png()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::imaging::Geometry;
    use nalgebra::Rotation3;

    #[test]
    fn segments_follow_the_aha_layout() {
        // basal ring: anterior up, septum left, inferior down, lateral right
        assert_eq!(segment_of(0.9, 90.0), Some(1));
        assert_eq!(segment_of(0.9, 150.0), Some(2));
        assert_eq!(segment_of(0.9, 210.0), Some(3));
        assert_eq!(segment_of(0.9, 270.0), Some(4));
        assert_eq!(segment_of(0.9, 330.0), Some(5));
        assert_eq!(segment_of(0.9, 30.0), Some(6));
        assert_eq!(segment_of(0.6, 90.0), Some(7));
        assert_eq!(segment_of(0.6, -30.0), Some(11));
        assert_eq!(segment_of(0.4, 90.0), Some(13));
        assert_eq!(segment_of(0.4, 180.0), Some(14));
        assert_eq!(segment_of(0.4, 270.0), Some(15));
        assert_eq!(segment_of(0.4, 0.0), Some(16));
        assert_eq!(segment_of(0.1, 123.0), Some(17));
        assert_eq!(segment_of(1.01, 0.0), None);
        let lad: Vec<u8> = (1..=17)
            .filter(|&s| territory_of(s) == Territory::Lad)
            .collect();
        let rca: Vec<u8> = (1..=17)
            .filter(|&s| territory_of(s) == Territory::Rca)
            .collect();
        let lcx: Vec<u8> = (1..=17)
            .filter(|&s| territory_of(s) == Territory::Lcx)
            .collect();
        assert_eq!(lad, vec![1, 2, 7, 8, 13, 14, 17]);
        assert_eq!(rca, vec![3, 4, 9, 10, 15]);
        assert_eq!(lcx, vec![5, 6, 11, 12, 16]);
    }

    /// A half-ellipsoid LV shell (base plane through `base`, apex 60 mm down
    /// the axis) with uptake 100, and 40 inside a 60° wedge centred on `defect`.
    fn lv_phantom(rotation: &Rotation3<f64>, defect: Vector3<f64>) -> (Volume<f32>, Point3<f64>) {
        let g = Geometry::axis_aligned([90, 90, 90], [1.0; 3], [-45.0, -45.0, -75.0]).unwrap();
        let base = Point3::new(0.0, 0.0, 0.0);
        let mut data = vec![0.0f32; g.voxel_count()];
        let inv = rotation.inverse();
        for k in 0..90 {
            for j in 0..90 {
                for i in 0..90 {
                    let p = g.index_to_point(&Point3::new(i as f64, j as f64, k as f64));
                    let q = inv * (p - base); // LV frame: apex towards -z
                    let outer = (q.x * q.x + q.y * q.y) / 625.0 + q.z * q.z / 3600.0;
                    let inner = (q.x * q.x + q.y * q.y) / 289.0 + q.z * q.z / 2704.0;
                    if q.z <= 0.0 && outer <= 1.0 && inner >= 1.0 {
                        let radial = Vector3::new(q.x, q.y, 0.0);
                        let hit = radial.norm() > 1e-9
                            && radial.normalize().dot(&defect) > 30f64.to_radians().cos();
                        data[g.offset(i, j, k)] = if hit { 40.0 } else { 100.0 };
                    }
                }
            }
        }
        (Volume::new(g, data).unwrap(), base)
    }

    fn frame(rotation: &Rotation3<f64>, inferior_sign: f64) -> BullseyeFrame {
        // in the LV frame: anterior insertion along +x, inferior insertion 120°
        // further, turning towards +y·sign (the septum lies between them)
        let at = |deg: f64, s: f64| {
            let a = deg.to_radians();
            Point3::from(rotation * Vector3::new(25.0 * a.cos(), 25.0 * s * a.sin(), 0.0))
        };
        BullseyeFrame {
            apex: Point3::from(rotation * Vector3::new(0.0, 0.0, -60.0)),
            base: Point3::origin(),
            anterior_rv_insertion: at(0.0, 1.0),
            inferior_rv_insertion: at(120.0, inferior_sign),
        }
    }

    #[test]
    fn inferior_defect_lowers_the_inferior_segments_and_the_rca_territory() {
        let rotation = Rotation3::from_euler_angles(0.3, -0.2, 0.7);
        // segment 4's centre (270° on the bullseye) is 150° past the anterior
        // insertion (120°), turning the way the inferior insertion lies
        let a = 150f64.to_radians();
        let (volume, _) = lv_phantom(&rotation, Vector3::new(a.cos(), a.sin(), 0.0));
        let map = polar_map(
            &volume,
            0.0,
            &frame(&rotation, 1.0),
            &PolarMapOptions::default(),
        )
        .unwrap();
        let pct = |id: usize| map.segments[id - 1].percent_of_max.unwrap();
        for id in [4, 10] {
            assert!(pct(id) < 55.0, "segment {id}: {}", pct(id));
        }
        for id in [1, 2, 3, 5, 6, 7, 8, 9, 11, 12, 13, 14, 16, 17] {
            assert!(pct(id) > 85.0, "segment {id}: {}", pct(id));
        }
        let rca = map
            .territories
            .iter()
            .find(|t| t.territory == Territory::Rca)
            .unwrap();
        let lad = map
            .territories
            .iter()
            .find(|t| t.territory == Territory::Lad)
            .unwrap();
        assert!(rca.percent_of_max.unwrap() < lad.percent_of_max.unwrap() - 15.0);
        let png = map.to_png().unwrap();
        assert_eq!(&png[1..4], b"PNG");
        let json = serde_json::to_value(&map).unwrap();
        assert_eq!(json["segments"].as_array().unwrap().len(), 17);
        assert_eq!(json["territories"][1]["territory"], "RCA");
        assert!(json.get("raster").is_none());
    }

    #[test]
    fn mirrored_insertion_moves_the_defect_to_the_lateral_wall() {
        // same defect, septum declared on the other side: the wedge now sits at
        // 120° − 150° = −30°, the inferolateral sector
        let rotation = Rotation3::identity();
        let a = 150f64.to_radians();
        let (volume, _) = lv_phantom(&rotation, Vector3::new(a.cos(), a.sin(), 0.0));
        let map = polar_map(
            &volume,
            0.0,
            &frame(&rotation, -1.0),
            &PolarMapOptions::default(),
        )
        .unwrap();
        let pct = |id: usize| map.segments[id - 1].percent_of_max.unwrap();
        assert!(pct(5) < 55.0 && pct(11) < 55.0, "{} {}", pct(5), pct(11));
        assert!(pct(4) > 85.0 && pct(10) > 85.0);
    }

    #[test]
    fn degenerate_frames_are_rejected_with_the_reason() {
        let f = frame(&Rotation3::identity(), 1.0);
        let v = Volume::filled(
            Geometry::axis_aligned([4, 4, 4], [1.0; 3], [0.0; 3]).unwrap(),
            0.0f32,
        );
        let o = PolarMapOptions::default();
        let short = BullseyeFrame {
            apex: Point3::new(0.0, 0.0, -5.0),
            ..f
        };
        assert!(matches!(
            polar_map(&v, 0.0, &short, &o),
            Err(FusionError::Input(_))
        ));
        let on_axis = BullseyeFrame {
            anterior_rv_insertion: Point3::new(0.0, 0.0, -20.0),
            ..f
        };
        assert!(matches!(
            polar_map(&v, 0.0, &on_axis, &o),
            Err(FusionError::Input(_))
        ));
        let collinear = BullseyeFrame {
            inferior_rv_insertion: Point3::new(-25.0, 0.0, 0.0),
            ..f
        };
        assert!(matches!(
            polar_map(&v, 0.0, &collinear, &o),
            Err(FusionError::Input(_))
        ));
        let bad = PolarMapOptions {
            radial_step_mm: 0.0,
            ..o
        };
        assert!(matches!(
            polar_map(&v, 0.0, &f, &bad),
            Err(FusionError::InvalidParameter { .. })
        ));
    }
}
