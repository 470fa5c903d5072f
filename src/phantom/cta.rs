//! CTA simulation: analytic partial volume, scanner blur, Gaussian noise, and
//! the CTA label volume.

use super::anatomy::{Anatomy, Tissue};
use super::blur::gaussian_blur;
use super::clinical::Calcification;
use super::rng::{stream, Stream};
use crate::imaging::{Geometry, Volume};
use nalgebra::{Point3, Vector3};
use rand::Rng;
use rand_distr::StandardNormal;
use rayon::prelude::*;

/// CTA label values (`cta_labels.nii.gz`).
pub mod label {
    /// Background.
    pub const BACKGROUND: u8 = 0;
    /// LV epicardial region: myocardium + cavity, below the base plane.
    pub const LV: u8 = 1;
    /// RV epicardial region: free wall + cavity.
    pub const RV: u8 = 2;
}

/// Lowest and highest CT number written (12-bit CT range).
pub const HU_RANGE: (f32, f32) = (-1024.0, 3071.0);

/// Largest block (voxels per side) tested for uniformity in one go.
const BLOCK: usize = 8;

/// Noise-free CTA values (HU, with partial volume) and labels.
///
/// With `blocks`, cubes of up to [`BLOCK`]³ voxels whose every boundary is
/// provably far ([`Anatomy::uniform_distances`]) are filled from one
/// evaluation, and the rest subdivided down to single voxels; without, every
/// voxel is evaluated (the oracle the block path is tested against).
pub(crate) fn render_clean(
    anatomy: &Anatomy,
    geometry: &Geometry,
    blocks: bool,
) -> (Vec<f32>, Vec<u8>) {
    let [nx, ny, nz] = geometry.dims;
    let plane = nx * ny;
    let width = (geometry.spacing[0] * geometry.spacing[1] * geometry.spacing[2]).cbrt();
    let hu = anatomy.layer_hu();
    let mut data = vec![0.0f32; geometry.voxel_count()];
    let mut labels = vec![label::BACKGROUND; geometry.voxel_count()];
    let slab = if blocks { BLOCK } else { 1 };
    data.par_chunks_mut(plane * slab)
        .zip(labels.par_chunks_mut(plane * slab))
        .enumerate()
        .for_each(|(s, (values, labs))| {
            let k0 = s * slab;
            let k1 = (k0 + slab).min(nz);
            let mut out = Slab {
                anatomy,
                geometry,
                hu: &hu,
                width,
                k0,
                values,
                labels: labs,
            };
            if blocks {
                for j0 in (0..ny).step_by(BLOCK) {
                    for i0 in (0..nx).step_by(BLOCK) {
                        out.fill_box(
                            [i0, j0, k0],
                            [(i0 + BLOCK).min(nx), (j0 + BLOCK).min(ny), k1],
                        );
                    }
                }
            } else {
                for j in 0..ny {
                    for i in 0..nx {
                        out.voxel(i, j, k0);
                    }
                }
            }
        });
    (data, labels)
}

/// One z-slab of the output being filled.
struct Slab<'a> {
    anatomy: &'a Anatomy,
    geometry: &'a Geometry,
    hu: &'a [f64; super::anatomy::TISSUE_COUNT],
    width: f64,
    k0: usize,
    values: &'a mut [f32],
    labels: &'a mut [u8],
}

fn label_of(d: &super::anatomy::Distances) -> u8 {
    if d.lv_region() <= 0.0 {
        label::LV
    } else if d.rv_region() <= 0.0 {
        label::RV
    } else {
        label::BACKGROUND
    }
}

impl Slab<'_> {
    fn offset(&self, i: usize, j: usize, k: usize) -> usize {
        let [nx, ny, _] = self.geometry.dims;
        i + nx * (j + ny * (k - self.k0))
    }

    fn voxel(&mut self, i: usize, j: usize, k: usize) {
        let x = self
            .geometry
            .index_to_point(&Point3::new(i as f64, j as f64, k as f64));
        let d = self.anatomy.distances(&x);
        let o = self.offset(i, j, k);
        self.values[o] = self.anatomy.composite(&d, self.hu, self.width) as f32;
        self.labels[o] = label_of(&d);
    }

    /// Fills voxels `lo..hi` (exclusive) from one evaluation when uniform,
    /// else splits into octants.
    fn fill_box(&mut self, lo: [usize; 3], hi: [usize; 3]) {
        let n = [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]];
        if n == [1, 1, 1] {
            self.voxel(lo[0], lo[1], lo[2]);
            return;
        }
        let centre = Point3::new(
            0.5 * (lo[0] + hi[0] - 1) as f64,
            0.5 * (lo[1] + hi[1] - 1) as f64,
            0.5 * (lo[2] + hi[2] - 1) as f64,
        );
        let sp = self.geometry.spacing;
        let radius = 0.5
            * (0..3)
                .map(|a| ((n[a] - 1) as f64 * sp[a]).powi(2))
                .sum::<f64>()
                .sqrt();
        let x = self.geometry.index_to_point(&centre);
        if let Some(d) = self.anatomy.uniform_distances(&x, radius, self.width) {
            let v = self.anatomy.composite(&d, self.hu, self.width) as f32;
            let l = label_of(&d);
            for k in lo[2]..hi[2] {
                for j in lo[1]..hi[1] {
                    let o = self.offset(lo[0], j, k);
                    self.values[o..o + n[0]].fill(v);
                    self.labels[o..o + n[0]].fill(l);
                }
            }
            return;
        }
        let mid = [0, 1, 2].map(|a| lo[a] + n[a].div_ceil(2));
        for c in 0..8 {
            let mut a = lo;
            let mut b = hi;
            let mut empty = false;
            for axis in 0..3 {
                if c >> axis & 1 == 0 {
                    b[axis] = mid[axis];
                } else {
                    a[axis] = mid[axis];
                }
                empty |= a[axis] >= b[axis];
            }
            if !empty {
                self.fill_box(a, b);
            }
        }
    }
}

/// Index box (inclusive lower, exclusive upper) of `geometry` covering the
/// world box `lo..hi`, clipped to the grid; `None` when they do not meet.
fn index_box(geometry: &Geometry, lo: [f64; 3], hi: [f64; 3]) -> Option<([usize; 3], [usize; 3])> {
    let mut a = [f64::INFINITY; 3];
    let mut b = [f64::NEG_INFINITY; 3];
    for corner in 0..8 {
        let w = Point3::new(
            if corner & 1 == 0 { lo[0] } else { hi[0] },
            if corner & 2 == 0 { lo[1] } else { hi[1] },
            if corner & 4 == 0 { lo[2] } else { hi[2] },
        );
        let ijk = geometry.point_to_index(&w);
        for axis in 0..3 {
            a[axis] = a[axis].min(ijk[axis]);
            b[axis] = b[axis].max(ijk[axis]);
        }
    }
    let mut from = [0usize; 3];
    let mut to = [0usize; 3];
    for axis in 0..3 {
        let n = geometry.dims[axis] as f64;
        let (s, e) = (a[axis].floor().max(0.0), (b[axis].ceil() + 1.0).min(n));
        if s >= e {
            return None;
        }
        (from[axis], to[axis]) = (s as usize, e as usize);
    }
    Some((from, to))
}

/// World centre of a calcification: on the lumen wall at its position and angle.
pub fn calcification_centre(anatomy: &Anatomy, c: &Calcification) -> Option<Point3<f64>> {
    let vessel = anatomy.vessels().iter().find(|v| v.name == c.vessel)?;
    let n = vessel.centreline.len();
    if n < 3 {
        return None;
    }
    let i = ((c.position * (n - 1) as f64).round() as usize).clamp(1, n - 2);
    let t = (vessel.centreline[i + 1] - vessel.centreline[i - 1]).normalize();
    let helper = if t.z.abs() < 0.9 {
        Vector3::z()
    } else {
        Vector3::x()
    };
    let u = helper.cross(&t).normalize();
    let v = t.cross(&u);
    let psi = c.angle_deg.to_radians();
    let h = vessel.centreline[i] + (u * psi.cos() + v * psi.sin()) * vessel.radius_mm[i];
    Some(anatomy.heart_to_world(&h))
}

/// The clinical family's CTA-only structures painted over the rendered
/// values with box-filter partial volume: calcified plaques, contrast in the
/// superior vena cava (kept out of the heart's labelled regions) and the
/// streaks it throws across each axial slice it crosses. Labels are untouched.
fn paint_clinical(anatomy: &Anatomy, geometry: &Geometry, data: &mut [f32]) {
    let Some(cl) = anatomy.clinical() else {
        return;
    };
    let width = (geometry.spacing[0] * geometry.spacing[1] * geometry.spacing[2]).cbrt();
    let [nx, ny, _] = geometry.dims;
    let to_world = geometry.index_to_world();
    for c in &cl.calcifications {
        let Some(centre) = calcification_centre(anatomy, c) else {
            continue;
        };
        let r = c.radius_mm + width;
        let lo = [centre.x - r, centre.y - r, centre.z - r];
        let hi = [centre.x + r, centre.y + r, centre.z + r];
        let Some((from, to)) = index_box(geometry, lo, hi) else {
            continue;
        };
        for k in from[2]..to[2] {
            for j in from[1]..to[1] {
                for i in from[0]..to[0] {
                    let x = to_world.transform_point(&Point3::new(i as f64, j as f64, k as f64));
                    let f = super::shapes::occupancy((x - centre).norm() - c.radius_mm, width);
                    if f > 0.0 {
                        let v = &mut data[i + nx * (j + ny * k)];
                        *v += (f * (c.hu - *v as f64)) as f32;
                    }
                }
            }
        }
    }
    let Some(svc) = &cl.svc else {
        return;
    };
    let [ax, ay] = svc.axis_xy_mm;
    let vein = |x: &Point3<f64>| {
        let radial = ((x.x - ax).powi(2) + (x.y - ay).powi(2)).sqrt();
        (radial - svc.radius_mm).max(svc.bottom_z_mm - x.z)
    };
    let streaks: Vec<(f64, f64, Vector3<f64>, f64)> = svc
        .streaks
        .iter()
        .map(|s| {
            let a = s.angle_deg.to_radians();
            (
                s.amplitude_hu,
                s.width_mm,
                Vector3::new(a.cos(), a.sin(), 0.0),
                s.decay_mm,
            )
        })
        .collect();
    let plane = nx * ny;
    data.par_chunks_mut(plane)
        .enumerate()
        .for_each(|(k, slice)| {
            for j in 0..ny {
                for i in 0..nx {
                    let x = to_world.transform_point(&Point3::new(i as f64, j as f64, k as f64));
                    if x.z < svc.bottom_z_mm - width {
                        continue;
                    }
                    let v = &mut slice[i + nx * j];
                    let d = vein(&x);
                    let f = super::shapes::occupancy(d, width);
                    if f > 0.0 {
                        let dist = anatomy.distances(&x);
                        let heart = dist
                            .lv_region()
                            .min(dist.rv_region())
                            .min(dist.d[Tissue::AtriumAorta as usize]);
                        if heart > 0.5 {
                            *v += (f * (svc.hu - *v as f64)) as f32;
                        }
                    }
                    if x.z < svc.bottom_z_mm {
                        continue;
                    }
                    let r = Vector3::new(x.x - ax, x.y - ay, 0.0);
                    let outside = r.norm() - svc.radius_mm;
                    if outside <= 0.0 {
                        continue;
                    }
                    let mut delta = 0.0;
                    for &(amplitude, w, e, decay) in &streaks {
                        let across = r.x * e.y - r.y * e.x;
                        if across.abs() > 4.0 * w {
                            continue;
                        }
                        delta += amplitude
                            * (-(across * across) / (2.0 * w * w)).exp()
                            * (-outside / decay).exp();
                    }
                    *v += delta as f32;
                }
            }
        });
}

/// The CTA before scanner blur and noise (HU, partial volume, the clinical
/// family's plaques, vein contrast and streaks included): the oracle tests
/// compare with.
pub fn clean_image(anatomy: &Anatomy, geometry: &Geometry) -> Volume<f32> {
    let (mut data, _) = render_clean(anatomy, geometry, true);
    paint_clinical(anatomy, geometry, &mut data);
    Volume {
        geometry: geometry.clone(),
        data,
    }
}

/// Renders the CTA (HU, integer-valued f32) and its labels on `geometry`.
pub fn render(anatomy: &Anatomy, geometry: &Geometry, seed: u64) -> (Volume<f32>, Volume<u8>) {
    let plane = geometry.dims[0] * geometry.dims[1];
    let (mut data, labels) = render_clean(anatomy, geometry, true);
    paint_clinical(anatomy, geometry, &mut data);
    let fwhm_to_sigma = 1.0 / (8.0f64.ln() * 2.0).sqrt();
    let sigma_mm = anatomy.contrast().psf_fwhm_mm * fwhm_to_sigma;
    gaussian_blur(
        &mut data,
        geometry.dims,
        [
            sigma_mm / geometry.spacing[0],
            sigma_mm / geometry.spacing[1],
            sigma_mm / geometry.spacing[2],
        ],
    );
    let sd = anatomy.contrast().noise_sd_hu as f32;
    data.par_chunks_mut(plane)
        .enumerate()
        .for_each(|(k, values)| {
            let mut rng = stream(seed, Stream::CtaNoise, k as u64);
            for v in values.iter_mut() {
                let n: f32 = rng.sample(StandardNormal);
                *v = (*v + sd * n).round().clamp(HU_RANGE.0, HU_RANGE.1);
            }
        });
    (
        Volume {
            geometry: geometry.clone(),
            data,
        },
        Volume {
            geometry: geometry.clone(),
            data: labels,
        },
    )
}

/// Tissue class at the centre of every voxel of `geometry` (no partial volume):
/// the oracle the tests and training scripts compare segmentations with.
pub fn tissue_map(anatomy: &Anatomy, geometry: &Geometry) -> Volume<u8> {
    let [nx, ny, _] = geometry.dims;
    let to_world = geometry.index_to_world();
    let mut data = vec![Tissue::Air as u8; geometry.voxel_count()];
    data.par_chunks_mut(nx * ny)
        .enumerate()
        .for_each(|(k, out)| {
            for j in 0..ny {
                for i in 0..nx {
                    let x = to_world.transform_point(&Point3::new(i as f64, j as f64, k as f64));
                    out[i + nx * j] = anatomy.distances(&x).tissue() as u8;
                }
            }
        });
    Volume {
        geometry: geometry.clone(),
        data,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::phantom::{params, PhantomConfig, Preset};

    #[test]
    fn block_rendering_matches_voxel_by_voxel_rendering() {
        for seed in [4, 11] {
            let cfg = PhantomConfig::preset(Preset::Small, seed);
            let g = Geometry::axis_aligned(
                cfg.cta_grid.dims,
                cfg.cta_grid.spacing,
                [-101.6, -137.0, -255.0],
            )
            .unwrap();
            let anatomy = Anatomy::new(params::draw(
                seed,
                g.centre().coords,
                nalgebra::Vector3::zeros(),
                4.0,
            ));
            let (fast_v, fast_l) = render_clean(&anatomy, &g, true);
            let (slow_v, slow_l) = render_clean(&anatomy, &g, false);
            let label_mismatch = fast_l.iter().zip(&slow_l).filter(|(a, b)| a != b).count();
            assert_eq!(label_mismatch, 0);
            let worst = fast_v
                .iter()
                .zip(&slow_v)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(worst < 1e-3, "seed {seed}: largest HU difference {worst}");
        }
    }
}
