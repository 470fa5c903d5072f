//! A 2×2 PNG montage of a study, for people: CTA axial and long-axis planes
//! with the label outlines (LV red, RV green), SPECT short-axis and long-axis
//! planes in a hot colour map.

use super::Phantom;
use crate::imaging::{Interpolation, Volume};
use nalgebra::{Point3, Vector3};
use std::io::Write;

/// Pixels per panel side.
const PANEL: usize = 192;
/// Field of view of each panel (mm in CTA world).
const FOV_MM: f64 = 150.0;

/// A plane through `centre` spanned by unit vectors `right` and `down`.
struct Plane {
    centre: Point3<f64>,
    right: Vector3<f64>,
    down: Vector3<f64>,
    fov_mm: f64,
}

impl Plane {
    fn point(&self, px: usize, py: usize) -> Point3<f64> {
        let s = self.fov_mm / PANEL as f64;
        let u = (px as f64 + 0.5 - PANEL as f64 / 2.0) * s;
        let v = (py as f64 + 0.5 - PANEL as f64 / 2.0) * s;
        self.centre + self.right * u + self.down * v
    }
}

fn sample(volume: &Volume<f32>, p: &Point3<f64>) -> Option<f32> {
    volume.sample(&volume.geometry.point_to_index(p), Interpolation::Trilinear)
}

fn label_at(labels: &Volume<u8>, p: &Point3<f64>) -> u8 {
    let g = &labels.geometry;
    let ijk = g.point_to_index(p);
    let idx = [ijk.x.round(), ijk.y.round(), ijk.z.round()];
    if idx
        .iter()
        .zip(g.dims)
        .all(|(&v, d)| v >= 0.0 && v < d as f64)
    {
        *labels.at(idx[0] as usize, idx[1] as usize, idx[2] as usize)
    } else {
        0
    }
}

fn grey(v: f32, lo: f32, hi: f32) -> [u8; 3] {
    let t = ((v - lo) / (hi - lo)).clamp(0.0, 1.0);
    let g = (t * 255.0).round() as u8;
    [g, g, g]
}

fn hot(v: f32, hi: f32) -> [u8; 3] {
    let t = (v / hi).clamp(0.0, 1.0);
    let r = (3.0 * t).min(1.0);
    let g = (3.0 * t - 1.0).clamp(0.0, 1.0);
    let b = (3.0 * t - 2.0).clamp(0.0, 1.0);
    [(r * 255.0) as u8, (g * 255.0) as u8, (b * 255.0) as u8]
}

fn cta_panel(p: &Phantom, plane: &Plane) -> Vec<[u8; 3]> {
    let mut out = vec![[0u8; 3]; PANEL * PANEL];
    let labels: Vec<u8> = (0..PANEL * PANEL)
        .map(|n| label_at(&p.cta_labels, &plane.point(n % PANEL, n / PANEL)))
        .collect();
    for py in 0..PANEL {
        for px in 0..PANEL {
            let v = sample(&p.cta, &plane.point(px, py)).unwrap_or(-1024.0);
            let mut c = grey(v, -250.0, 650.0);
            let l = labels[py * PANEL + px];
            let edge = l != 0
                && [(1i64, 0i64), (-1, 0), (0, 1), (0, -1)]
                    .iter()
                    .any(|(dx, dy)| {
                        let (x, y) = (px as i64 + dx, py as i64 + dy);
                        x >= 0
                            && y >= 0
                            && (x as usize) < PANEL
                            && (y as usize) < PANEL
                            && labels[y as usize * PANEL + x as usize] != l
                    });
            if edge {
                c = if l == 1 { [230, 40, 40] } else { [40, 210, 60] };
            }
            out[py * PANEL + px] = c;
        }
    }
    out
}

fn spect_panel(p: &Phantom, plane: &Plane, hi: f32) -> Vec<[u8; 3]> {
    (0..PANEL * PANEL)
        .map(|n| {
            hot(
                sample(&p.spect, &plane.point(n % PANEL, n / PANEL)).unwrap_or(0.0),
                hi,
            )
        })
        .collect()
}

/// Renders the montage as RGB rows (width = height = 2 × 192).
pub fn render(p: &Phantom) -> (usize, Vec<u8>) {
    let lm = &p.truth.landmarks;
    let centre_cta = Point3::from(lm.cta.lv_centre_mm);
    let heart_x = p.anatomy.heart_vector_to_world(&Vector3::x());
    let heart_z = p.anatomy.heart_vector_to_world(&Vector3::z());
    let axial = Plane {
        centre: centre_cta,
        right: Vector3::x(),
        down: Vector3::y(),
        fov_mm: FOV_MM,
    };
    // long-axis plane through septum and RV, base at the top
    let long_axis = Plane {
        centre: centre_cta,
        right: heart_x,
        down: -heart_z,
        fov_mm: FOV_MM,
    };
    let centre_spect = Point3::from(lm.spect.lv_centre_mm);
    let spect_fov = FOV_MM / p.truth.spect_to_cta.similarity_spect_to_cta.scale;
    // basic: the SPECT grid is near short axis already; clinical: cut the
    // planes in the heart frame seen from SPECT world (R^T H), whatever the grid
    let (sx, sy, sz, hi) = match p.anatomy.clinical() {
        None => (
            Vector3::x(),
            Vector3::y(),
            Vector3::z(),
            p.spect.data.iter().cloned().fold(1.0f32, f32::max) * 0.9,
        ),
        Some(_) => {
            let r = p
                .truth
                .spect_to_cta
                .similarity_spect_to_cta
                .to_similarity()
                .rotation;
            let to_spect = |v: Vector3<f64>| r.transpose() * v;
            (
                to_spect(heart_x),
                to_spect(p.anatomy.heart_vector_to_world(&Vector3::y())),
                to_spect(heart_z),
                // foci may be brighter than the heart: scale to the myocardium
                p.anatomy.spect().peak_counts as f32 * 1.2,
            )
        }
    };
    let sax = Plane {
        centre: centre_spect,
        right: sx,
        down: sy,
        fov_mm: spect_fov,
    };
    let vla = Plane {
        centre: centre_spect,
        right: sy,
        down: -sz,
        fov_mm: spect_fov,
    };
    let panels = [
        cta_panel(p, &axial),
        cta_panel(p, &long_axis),
        spect_panel(p, &sax, hi),
        spect_panel(p, &vla, hi),
    ];
    let side = 2 * PANEL;
    let mut rgb = vec![0u8; side * side * 3];
    for (n, panel) in panels.iter().enumerate() {
        let (ox, oy) = ((n % 2) * PANEL, (n / 2) * PANEL);
        for y in 0..PANEL {
            for x in 0..PANEL {
                let o = ((oy + y) * side + ox + x) * 3;
                rgb[o..o + 3].copy_from_slice(&panel[y * PANEL + x]);
            }
        }
    }
    (side, rgb)
}

/// Writes the montage as a PNG.
///
/// # Errors
/// I/O or encoder errors.
pub fn write_png(p: &Phantom, w: impl Write) -> std::io::Result<()> {
    let (side, rgb) = render(p);
    let mut enc = png::Encoder::new(w, side as u32, side as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut writer = enc.write_header().map_err(std::io::Error::other)?;
    writer
        .write_image_data(&rgb)
        .map_err(std::io::Error::other)?;
    writer.finish().map_err(std::io::Error::other)
}
