//! The analytic anatomy: every tissue as a signed distance, evaluable anywhere
//! in CTA world (LPS mm).
//!
//! The heart is built in its own frame (see [`HeartShape`]): the LV is the
//! shell between two truncated prolate spheroids (open at the base plane
//! `z = z_base`), the RV a crescent outside the septal sector of the LV
//! epicardium whose thickness falls to zero at the anterior and inferior
//! grooves (so the LV–RV junction curves are exactly the groove azimuths on
//! the LV epicardium). The chest (body outline, chest wall, lungs, liver,
//! spine, descending aorta, sternum) is built in world space around it.
//! Images, labels and truth are all derived from this one model.

use super::coronary::{CoronaryTree, Vessel};
use super::params::{CtaContrast, HeartShape, PatientParams, Placement, SpectParams};
use super::shapes::{ellipsoid, elliptic_cylinder, segment_distance, smoothstep, wrap_angle};
use nalgebra::{Matrix3, Point3, Vector3};

/// Tissue classes, in painting order (later ones cover earlier ones).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u8)]
pub enum Tissue {
    /// Outside the body.
    Air = 0,
    /// Subcutaneous fat.
    BodyFat = 1,
    /// Chest wall muscle and mediastinal soft tissue.
    SoftTissue = 2,
    /// Aerated lung.
    Lung = 3,
    /// Liver.
    Liver = 4,
    /// Vertebra, sternum.
    Bone = 5,
    /// Descending aorta lumen.
    DescendingAorta = 6,
    /// Epicardial fat.
    EpicardialFat = 7,
    /// Left atrium and ascending aorta lumen.
    AtriumAorta = 8,
    /// RV myocardium (free wall).
    RvMyocardium = 9,
    /// RV blood pool.
    RvCavity = 10,
    /// LV myocardium (septum included).
    LvMyocardium = 11,
    /// LV blood pool.
    LvCavity = 12,
    /// Coronary artery lumen.
    Coronary = 13,
}

/// Number of [`Tissue`] classes.
pub const TISSUE_COUNT: usize = 14;

/// Upper bound of how fast each distance estimate can change per mm (used to
/// prove a neighbourhood uniform).
const GRADIENT_BOUND: [f64; TISSUE_COUNT] = [
    1.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 4.0, 2.0, 4.0, 4.0, 2.0, 2.0, 2.0,
];

/// Signed distances (mm, negative inside) of every structure at one point.
/// Heart entries are `+∞` far from the heart.
#[derive(Debug, Clone, Copy)]
pub struct Distances {
    /// Per tissue, in painting order.
    pub d: [f64; TISSUE_COUNT],
    /// Heart-frame position of the point (for region-dependent values).
    pub heart: Vector3<f64>,
    /// The RV boundary is too steep here (near a groove) for the distances
    /// to bound a neighbourhood: block rendering must subdivide.
    pub steep: bool,
}

impl Distances {
    /// Signed distance of the LV epicardial region (myocardium + cavity).
    pub fn lv_region(&self) -> f64 {
        self.d[Tissue::LvMyocardium as usize]
    }

    /// Signed distance of the RV epicardial region.
    pub fn rv_region(&self) -> f64 {
        self.d[Tissue::RvMyocardium as usize]
    }

    /// The tissue at the point (the last painted layer containing it).
    pub fn tissue(&self) -> Tissue {
        let mut t = Tissue::Air;
        for (i, d) in self.d.iter().enumerate() {
            if *d <= 0.0 {
                t = TISSUES[i];
            }
        }
        t
    }
}

const TISSUES: [Tissue; TISSUE_COUNT] = [
    Tissue::Air,
    Tissue::BodyFat,
    Tissue::SoftTissue,
    Tissue::Lung,
    Tissue::Liver,
    Tissue::Bone,
    Tissue::DescendingAorta,
    Tissue::EpicardialFat,
    Tissue::AtriumAorta,
    Tissue::RvMyocardium,
    Tissue::RvCavity,
    Tissue::LvMyocardium,
    Tissue::LvCavity,
    Tissue::Coronary,
];

/// A point of the LV epicardium with its outward unit normal (heart frame).
#[derive(Debug, Clone, Copy)]
pub struct SurfacePoint {
    /// Position (heart frame, mm).
    pub position: Point3<f64>,
    /// Outward unit normal.
    pub normal: Vector3<f64>,
}

/// The patient's anatomy, ready to be sampled.
#[derive(Debug, Clone)]
pub struct Anatomy {
    /// The parameters it was built from.
    pub params: PatientParams,
    rotation_t: Matrix3<f64>,
    epi: [f64; 3],
    endo: [f64; 3],
    z_base: f64,
    bound_radius: f64,
    coronaries: CoronaryTree,
    aorta_root: Point3<f64>,
    aorta_tip: Point3<f64>,
    la_centre: Vector3<f64>,
    /// The clinical family's liver (also its SPECT liver focus).
    liver: Option<super::clinical::Focus>,
}

impl Anatomy {
    /// Builds the model (coronary paths are traced here).
    pub fn new(params: PatientParams) -> Self {
        let s = &params.shape;
        let a = s.lv_epi_radius_mm;
        let b = s.lv_epi_radius_y_mm.unwrap_or(a);
        let c = s.lv_epi_half_length_mm;
        let epi = [a, b, c];
        let endo = [a - s.lv_wall_mm, b - s.lv_wall_mm, c - s.lv_apex_wall_mm];
        let z_base = s.base_fraction * c;
        let aorta_root = Point3::new(0.2 * a, 0.35 * a, z_base);
        let aorta_dir = Vector3::new(0.25, 0.15, 1.0).normalize();
        let aorta_tip = aorta_root + aorta_dir * s.aorta_length_mm;
        let la_centre = Vector3::new(-0.35 * a, -0.2 * a, z_base + 0.6 * s.la_semi_axes_mm[2]);
        let bound_radius = c.max(a.max(b) + s.rv_max_thickness_mm) + s.aorta_length_mm + 25.0;
        let liver = params.clinical.as_ref().and_then(|cl| {
            cl.foci
                .iter()
                .find(|f| f.kind == super::clinical::FocusKind::Liver)
                .cloned()
        });
        let mut anatomy = Anatomy {
            liver,
            rotation_t: params.placement.heart_rotation.transpose(),
            params,
            epi,
            endo,
            z_base,
            bound_radius,
            coronaries: CoronaryTree::default(),
            aorta_root,
            aorta_tip,
            la_centre,
        };
        anatomy.coronaries = CoronaryTree::new(super::coronary::trace(&anatomy));
        anatomy
    }

    /// Heart shape parameters.
    pub fn shape(&self) -> &HeartShape {
        &self.params.shape
    }

    /// CT numbers.
    pub fn contrast(&self) -> &CtaContrast {
        &self.params.cta
    }

    /// Clinical-family parameters (`None` for the basic family).
    pub fn clinical(&self) -> Option<&super::clinical::ClinicalParams> {
        self.params.clinical.as_ref()
    }

    /// SPECT parameters.
    pub fn spect(&self) -> &SpectParams {
        &self.params.spect
    }

    /// Pose in the chest.
    pub fn placement(&self) -> &Placement {
        &self.params.placement
    }

    /// Base plane height in the heart frame (mm).
    pub fn z_base(&self) -> f64 {
        self.z_base
    }

    /// Epicardial spheroid semi-axes (a, b, c); `b = a` but in the clinical family.
    pub fn epi_semi_axes(&self) -> [f64; 3] {
        self.epi
    }

    /// The coronary centre lines.
    pub fn vessels(&self) -> &[Vessel] {
        &self.coronaries.vessels
    }

    /// Ascending aorta axis end points (heart frame).
    pub fn aorta_axis(&self) -> (Point3<f64>, Point3<f64>) {
        (self.aorta_root, self.aorta_tip)
    }

    /// Heart frame → CTA world.
    pub fn heart_to_world(&self, h: &Point3<f64>) -> Point3<f64> {
        Point3::from(
            self.params.placement.heart_rotation * h.coords + self.params.placement.heart_origin,
        )
    }

    /// CTA world → heart frame.
    pub fn world_to_heart(&self, x: &Point3<f64>) -> Point3<f64> {
        Point3::from(self.rotation_t * (x.coords - self.params.placement.heart_origin))
    }

    /// Heart-frame vector → CTA-world vector.
    pub fn heart_vector_to_world(&self, v: &Vector3<f64>) -> Vector3<f64> {
        self.params.placement.heart_rotation * v
    }

    /// Normalised height along the LV: 0 at the epicardial apex, 1 at the base plane.
    pub fn height(&self, z: f64) -> f64 {
        (z + self.epi[2]) / (self.z_base + self.epi[2])
    }

    /// Heart-frame z of normalised height `zeta`.
    pub fn z_of_height(&self, zeta: f64) -> f64 {
        -self.epi[2] + zeta * (self.z_base + self.epi[2])
    }

    /// Azimuth (radians) of the anterior groove at normalised height `zeta`.
    pub fn anterior_groove(&self, zeta: f64) -> f64 {
        let s = &self.params.shape;
        (s.anterior_groove_deg + s.anterior_twist_deg * zeta.clamp(0.0, 1.0)).to_radians()
    }

    /// Azimuth (radians, negative) of the inferior groove at normalised height `zeta`.
    pub fn inferior_groove(&self, zeta: f64) -> f64 {
        let s = &self.params.shape;
        (s.inferior_groove_deg + s.inferior_twist_deg * zeta.clamp(0.0, 1.0)).to_radians()
    }

    /// LV epicardial point at normalised height `zeta` (0..=1) and azimuth `phi`.
    pub fn lv_epicardium(&self, zeta: f64, phi: f64) -> SurfacePoint {
        let [a, b, c] = self.epi;
        let z = self.z_of_height(zeta);
        let theta = (-z / c).clamp(-1.0, 1.0).acos();
        let (st, ct) = (theta.sin(), theta.cos());
        let position = Point3::new(a * st * phi.cos(), b * st * phi.sin(), -c * ct);
        let normal = Vector3::new(st * phi.cos() / a, st * phi.sin() / b, -ct / c).normalize();
        SurfacePoint { position, normal }
    }

    /// Position along the septal sector: 0 at the inferior groove, 1 at the
    /// anterior groove; outside `[0, 1]` off the RV.
    pub fn sector_position(&self, zeta: f64, phi: f64) -> f64 {
        let inf = self.inferior_groove(zeta);
        let ant = self.anterior_groove(zeta);
        let rel = wrap_angle(phi - inf);
        let rel = if rel < -0.5 * (2.0 * std::f64::consts::PI - (ant - inf)) {
            rel + 2.0 * std::f64::consts::PI
        } else {
            rel
        };
        rel / (ant - inf)
    }

    /// RV crescent thickness (mm) outside the LV epicardium at sector position
    /// `u` and normalised height `zeta`: steep at the grooves, zero outside.
    pub fn rv_thickness(&self, u: f64, zeta: f64) -> f64 {
        if !(0.0..=1.0).contains(&u) || !(0.0..=1.0).contains(&zeta) {
            return 0.0;
        }
        let s = &self.params.shape;
        let across = (std::f64::consts::PI * u).sin().max(0.0).sqrt();
        s.rv_max_thickness_mm * across * smoothstep(0.0, s.rv_taper_height, zeta)
    }

    /// Signed distances of every structure at CTA-world point `x`.
    pub fn distances(&self, x: &Point3<f64>) -> Distances {
        let mut d = [f64::INFINITY; TISSUE_COUNT];
        d[Tissue::Air as usize] = f64::NEG_INFINITY;
        self.chest_distances(x, &mut d);
        let h = self.world_to_heart(x);
        let mut steep = false;
        if h.coords.norm() < self.bound_radius {
            steep = self.heart_distances(&h, &mut d);
        }
        Distances {
            d,
            heart: h.coords,
            steep,
        }
    }

    /// Distances at `x` when every structure's boundary is farther than
    /// `radius + margin` mm (so all points within `radius` of `x` have the
    /// same tissue and the same partial-volume value for voxel size `width`);
    /// `None` when some boundary may be nearer. The coronary lumens, clear of
    /// the neighbourhood, are reported at `+∞`.
    pub fn uniform_distances(&self, x: &Point3<f64>, radius: f64, width: f64) -> Option<Distances> {
        // the distance estimates are not exact: scale the radius by a bound on
        // each estimate's gradient (ellipsoids ≤ 2; fat and RV ≤ 4, their
        // thickness varying along the surface)
        let margin = 2.0 * radius + 0.5 * width + 0.5;
        let mut d = self.distances(x);
        if d.steep {
            return None;
        }
        d.d[Tissue::Coronary as usize] = f64::INFINITY;
        let far =
            d.d.iter()
                .zip(GRADIENT_BOUND)
                .skip(1)
                .all(|(v, g)| v.abs() > g * radius + 0.5 * width + 0.5);
        // the coronary index is the costlier test: only for otherwise uniform points
        let h = Point3::from(d.heart);
        (far && self.coronaries.clear_of(&h, margin + 1.0)).then_some(d)
    }

    fn chest_distances(&self, x: &Point3<f64>, d: &mut [f64; TISSUE_COUNT]) {
        let pl = &self.params.placement;
        let r = x.coords - pl.chest_centre;
        let [ba, bb] = pl.body_semi_axes_mm;
        let body = elliptic_cylinder(r.x, r.y, [ba, bb]);
        d[Tissue::BodyFat as usize] = body;
        let fat = pl.subcutaneous_fat_mm;
        d[Tissue::SoftTissue as usize] = elliptic_cylinder(r.x, r.y, [ba - fat, bb - fat]);
        // lungs: inside the rib cage (body minus chest wall), either side of the mediastinum
        let wall = fat + 15.0;
        let left = ellipsoid(
            &(r - Vector3::new(0.48 * ba, 0.1 * bb, 30.0)),
            [0.42 * ba, bb - wall - 5.0, 150.0],
        );
        let right = ellipsoid(
            &(r - Vector3::new(-0.5 * ba, 0.1 * bb, 30.0)),
            [0.42 * ba, bb - wall - 5.0, 150.0],
        );
        d[Tissue::Lung as usize] = left.min(right).max(body + wall);
        // liver dome below the heart, on the patient's right
        d[Tissue::Liver as usize] = match &self.liver {
            Some(liver) => liver.signed_distance(x),
            None => ellipsoid(
                &(r - Vector3::new(-0.3 * ba, 0.1 * bb, -115.0)),
                [0.6 * ba, 0.75 * bb, 70.0],
            ),
        };
        let spine = elliptic_cylinder(r.x, r.y - 0.62 * bb, [20.0, 17.0]);
        let sternum = elliptic_cylinder(r.x, r.y + bb - wall + 4.0, [14.0, 6.0]);
        d[Tissue::Bone as usize] = spine.min(sternum);
        d[Tissue::DescendingAorta as usize] =
            elliptic_cylinder(r.x - 22.0, r.y - 0.4 * bb, [12.0, 12.0]);
    }

    /// Fills the heart entries of `d`; returns whether the point is in the
    /// steep zone of the RV boundary (see [`Distances::steep`]).
    fn heart_distances(&self, h: &Point3<f64>, d: &mut [f64; TISSUE_COUNT]) -> bool {
        let s = &self.params.shape;
        let p = h.coords;
        let d_epi = ellipsoid(&p, self.epi);
        let d_endo = ellipsoid(&p, self.endo);
        let above_base = p.z - self.z_base;
        let lv = d_epi.max(above_base);
        let lv_cavity = d_endo.max(above_base);
        // LA and aortic stub, above the base plane only (the LV base stays open into them)
        let la = ellipsoid(&(p - self.la_centre), s.la_semi_axes_mm).max(-above_base);
        let (aorta_d, _) = segment_distance(h, &self.aorta_root, &self.aorta_tip);
        let aorta = (aorta_d - s.aorta_radius_mm).max(-above_base);
        let av_groove = (-(above_base * above_base) / 50.0).exp();
        d[Tissue::AtriumAorta as usize] = la.min(aorta);
        d[Tissue::LvMyocardium as usize] = lv;
        d[Tissue::LvCavity as usize] = lv_cavity;

        // far outside the ventricles: no RV, no coronaries, no interventricular groove fat
        let reach = s.rv_max_thickness_mm + 15.0;
        if d_epi > reach {
            // d_epi − T_max bounds the RV distance from below, as in the near field
            let heart = lv.min(la).min(aorta).min(d_epi - s.rv_max_thickness_mm);
            d[Tissue::EpicardialFat as usize] = heart - s.fat_mm - s.groove_fat_mm * av_groove;
            return false;
        }

        // RV crescent
        let zeta = self.height(p.z);
        let phi = p.y.atan2(p.x);
        let u = self.sector_position(zeta, phi);
        let thickness = self.rv_thickness(u, zeta);
        let rho = (p.x * p.x + p.y * p.y).sqrt();
        let span = self.anterior_groove(zeta) - self.inferior_groove(zeta);
        let off_sector = if u < 0.0 {
            -u * span * rho
        } else if u > 1.0 {
            (u - 1.0) * span * rho
        } else {
            0.0
        };
        let rv = if thickness > 0.0 {
            // beyond a few mm, d_epi − T(u) overstates the distance near the grooves
            // (T climbs steeply there); fall back to the bound d_epi − T_max
            let outward = d_epi - thickness;
            let outward = if outward < 3.0 {
                outward
            } else {
                outward.min((d_epi - s.rv_max_thickness_mm).max(3.0))
            };
            (-d_epi).max(outward).max(above_base).max(off_sector)
        } else if d_epi < 0.0 {
            // inside the LV: the RV lies beyond the epicardium and the sector edge
            off_sector.max(-d_epi).max(0.5).max(above_base)
        } else {
            off_sector
                .max(d_epi - s.rv_max_thickness_mm)
                .max(0.5)
                .max(above_base)
        };
        // the crescent rises like a square root from the grooves: no distance bound there
        let edge_band = 0.15;
        let steep =
            (u > -edge_band && u < edge_band) || (u > 1.0 - edge_band && u < 1.0 + edge_band);
        let cavity_thickness = thickness - s.rv_wall_mm;
        let rv_cavity = if cavity_thickness > 0.0 {
            (-d_epi)
                .max(d_epi - cavity_thickness)
                .max(above_base + s.rv_wall_mm * 0.5)
        } else {
            f64::INFINITY
        };

        // epicardial fat: a layer around the ventricles, thicker in the grooves
        // (interventricular groove fat fades out before the far-field cut-off above)
        let heart = lv.min(rv).min(la).min(aorta);
        let ant_gap = wrap_angle(phi - self.anterior_groove(zeta)).abs() * rho;
        let inf_gap = wrap_angle(phi - self.inferior_groove(zeta)).abs() * rho;
        let near_ventricles = 1.0 - smoothstep(reach - 10.0, reach, d_epi);
        let groove = ((-(ant_gap * ant_gap) / 72.0).exp() + (-(inf_gap * inf_gap) / 72.0).exp())
            * near_ventricles
            + av_groove;
        let fat = heart - s.fat_mm - s.groove_fat_mm * groove.min(1.0);

        let coronary = self.coronaries.distance(h);

        d[Tissue::EpicardialFat as usize] = fat;
        d[Tissue::RvMyocardium as usize] = rv;
        d[Tissue::RvCavity as usize] = rv_cavity;
        d[Tissue::Coronary as usize] = coronary;
        steep && d_epi > -2.0 && d_epi < s.rv_max_thickness_mm + 5.0
    }

    /// CT number (HU) of each tissue layer.
    pub fn layer_hu(&self) -> [f64; TISSUE_COUNT] {
        let c = &self.params.cta;
        [
            -1000.0,
            c.fat_hu,
            c.soft_tissue_hu,
            c.lung_hu,
            c.liver_hu,
            c.bone_hu,
            c.lv_blood_hu,
            c.fat_hu,
            c.lv_blood_hu,
            c.myocardium_hu,
            c.rv_blood_hu,
            c.myocardium_hu,
            c.lv_blood_hu,
            c.lv_blood_hu * 0.95,
        ]
    }

    /// Relative tracer uptake of each tissue layer (normal LV myocardium = 1).
    pub fn layer_uptake(&self) -> [f64; TISSUE_COUNT] {
        let s = &self.params.spect;
        [
            0.0,
            s.soft_tissue_uptake * 0.5,
            s.soft_tissue_uptake,
            s.lung_uptake,
            s.liver_uptake,
            s.soft_tissue_uptake * 0.6,
            s.blood_uptake,
            s.soft_tissue_uptake * 0.5,
            s.blood_uptake,
            s.rv_uptake,
            s.blood_uptake,
            1.0,
            s.blood_uptake,
            s.blood_uptake,
        ]
    }

    /// Uptake factor (0–1) of the LV myocardium at heart-frame `h` after the
    /// perfusion defects.
    pub fn perfusion(&self, h: &Vector3<f64>) -> f64 {
        let zeta = self.height(h.z);
        let phi = h.y.atan2(h.x);
        let mut f = 1.0;
        for defect in &self.params.spect.defects {
            let dphi = wrap_angle(phi - defect.centre_azimuth_deg.to_radians()).abs()
                / defect.half_width_deg.to_radians();
            let dz = (zeta - defect.centre_height).abs() / defect.half_height;
            // core at full severity, cosine taper over the outer third
            let w = (1.0 - smoothstep(0.66, 1.0, dphi)) * (1.0 - smoothstep(0.66, 1.0, dz));
            f *= 1.0 - defect.severity * w;
        }
        f
    }

    /// Value at `x` by painting layers with partial-volume occupancy over a
    /// voxel of size `width` (mm); `width = 0` gives the hard tissue value.
    pub fn composite(&self, dist: &Distances, values: &[f64; TISSUE_COUNT], width: f64) -> f64 {
        let mut v = values[0];
        for (&di, &value) in dist.d.iter().zip(values).skip(1) {
            let f = if width > 0.0 {
                super::shapes::occupancy(di, width)
            } else if di <= 0.0 {
                1.0
            } else {
                0.0
            };
            if f > 0.0 {
                v += f * (value - v);
            }
        }
        v
    }
}
