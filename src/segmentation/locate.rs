//! Finding the heart in a CTA of any field of view before the fine U-Net pass.
//!
//! The CTA U-Net sees a fixed window (the card's `input_size` × `input_spacing`:
//! 128 × 1.6 mm = 204.8 mm); a 400 mm reconstruction field with the heart off centre
//! does not fit in it. The localiser uses the network's own probabilities on a coarse
//! pass over the whole volume, so it finds what the fine pass can segment and needs no
//! separate model or intensity rule (bone, the superior vena cava's contrast streaks and
//! calcifications are as bright as the blood pool; a threshold rule would have to be
//! taught each of them):
//!
//! 1. Coarse slices every `coarse_step_mm` along the slice axis (see
//!    [`AxialSlicing`]); each is covered by overlapping network windows (tiles) whose
//!    centres are spaced at most half a window apart, so every point of the field lies
//!    in the inner half of some tile.
//! 2. Each coarse cell (`cell_mm` in-plane) takes the arg-max class of the tile in
//!    which it lies deepest (the network is least reliable at its image border).
//! 3. Heart candidates: the 26-connected components of non-background cells. The
//!    heart is an LV beside an RV: candidates are ranked by `min(LV, 2 × RV)` volume
//!    (the LV volume that an RV of at least half its size supports), then by LV
//!    volume. LV alone is not enough: on a 400 mm field the U-Net also calls the
//!    soft tissue around a vertebral body (a bright disc in a grey ring, like a
//!    blood pool in its myocardium) "LV", at times more of it than the real LV, but
//!    next to almost no RV (regression test
//!    `lv_like_ring_without_an_rv_loses_to_a_smaller_lv_beside_its_rv`). The chosen
//!    candidate must hold at least `min_lv_ml` of LV, else the study has no heart the
//!    network can see ([`SegmentationError::NotFound`]).
//! 4. Result: the fine pass's window centre = the centre of the LV cells' in-plane
//!    bounding box (the RV lies within ≈ 70 mm of it, the window reaches ≈ 100 mm),
//!    and the slices to segment = the candidate's slice extent grown by one coarse
//!    step plus `margin_mm` on each side (the coarse pass may miss the apex or the
//!    base between two of its slices).
//!
//! Nothing here assumes where the heart is, how the grid is ordered or which way the
//! patient lay: positions are in-plane indices of the [`AxialSlicing`], which
//! follows the LPS geometry.

use super::morphology::label_components;
use super::slices::{AxialSlicing, SliceFrame};
use super::SegmentationError;
use crate::imaging::Geometry;
use nalgebra::Point3;
use serde::{Deserialize, Serialize};

/// Largest field of view (mm, along any grid axis) the localiser searches: a CT
/// study is at most about 500 mm wide; more means a wrong spacing, and the
/// windows covering such a field would run for hours.
pub const MAX_FIELD_OF_VIEW_MM: f64 = 1000.0;

/// Label of the LV class in the network's output (index = label value).
const LV: u8 = 1;

/// Settings of the coarse pass. Distances in mm.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LocatorParams {
    /// Distance between coarse slices (mm).
    pub coarse_step_mm: f64,
    /// In-plane size of a coarse cell (mm).
    pub cell_mm: f64,
    /// Least LV volume (myocardium + cavity) the heart candidate must hold (ml).
    pub min_lv_ml: f64,
    /// Slices beyond the candidate's extent (plus one coarse step) still segmented (mm).
    pub margin_mm: f64,
}

impl Default for LocatorParams {
    fn default() -> Self {
        LocatorParams {
            coarse_step_mm: 8.0,
            cell_mm: 3.2,
            min_lv_ml: 30.0,
            margin_mm: 12.0,
        }
    }
}

/// Where the localiser put the heart.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeartLocation {
    /// Fractional in-plane index `(u, v)` of the fine pass's window centre.
    pub centre_uv: [f64; 2],
    /// The same centre in LPS mm, on the middle slice of `slices`.
    pub centre_mm: [f64; 3],
    /// Slices the fine pass segments (`start..end` along the slice axis).
    pub slices: std::ops::Range<usize>,
    /// LV volume of the heart candidate on the coarse grid (ml).
    pub coarse_lv_ml: f64,
    /// Coarse slices and network windows per coarse slice.
    pub coarse_slices: usize,
    /// Network windows per coarse slice.
    pub tiles_per_slice: usize,
    /// The best-ranked candidates, the chosen one first (at most 5).
    pub candidates: Vec<Candidate>,
    /// True when the fine pass found the heart running into its window or slice
    /// range and was run once more on the refitted ones (`segment_cta_labels`).
    pub refitted: bool,
}

/// One connected non-background region of the coarse pass.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Candidate {
    /// Its LV cells' volume (ml).
    pub lv_ml: f64,
    /// Its RV cells' volume (ml).
    pub rv_ml: f64,
    /// Centroid of its cells, LPS mm.
    pub centroid_mm: [f64; 3],
}

/// Centres (fractional index) of the tiles covering `n` voxels of `spacing` mm
/// with windows of `window_mm`: one in the middle when the window covers the
/// field, else evenly spaced at most half a window apart, the outer windows flush
/// with the field's edges.
fn tile_centres(n: usize, spacing: f64, window_mm: f64) -> Vec<f64> {
    let extent = n as f64 * spacing;
    if extent <= window_mm {
        return vec![(n as f64 - 1.0) / 2.0];
    }
    let count = ((extent - window_mm) / (0.5 * window_mm)).ceil() as usize + 1;
    // window edge on the field edge (half a voxel before voxel 0's centre)
    let first = (0.5 * window_mm - 0.5 * spacing) / spacing;
    let last = (extent - 0.5 * window_mm - 0.5 * spacing) / spacing;
    (0..count)
        .map(|t| first + (last - first) * t as f64 / (count - 1) as f64)
        .collect()
}

/// Coarse cells along one in-plane axis: `(step in voxels, cell centres)`.
fn cells(n: usize, spacing: f64, cell_mm: f64) -> (usize, Vec<f64>) {
    let step = ((cell_mm / spacing).round() as usize).max(1);
    let centres = (0..n.div_ceil(step))
        .map(|c| (((c as f64 + 0.5) * step as f64) - 0.5).min(n as f64 - 1.0))
        .collect();
    (step, centres)
}

/// The per-class probabilities of a batch of network images:
/// `(count, images [count, H, W]) → [count, C, H, W]`.
pub type Network<'a> = dyn FnMut(usize, &[f32]) -> Result<Vec<f32>, SegmentationError> + 'a;

/// The network images of `(slice, frame)` items: `[items.len(), H, W]`.
pub type Inputs<'a> = dyn Fn(&[(usize, SliceFrame)]) -> Vec<f32> + 'a;

/// Finds the heart (module docs). `inputs` cuts network images exactly as the fine
/// pass does; `network` runs them (`batch` at a time); `classes` is the card's
/// class count; `input_size`/`input_spacing` the card's grid.
///
/// # Errors
/// [`SegmentationError::NotFound`] when no candidate holds `min_lv_ml` of LV;
/// the network's errors; [`SegmentationError::Cancelled`] (polled per batch).
#[allow(clippy::too_many_arguments)]
pub fn locate_heart(
    geometry: &Geometry,
    slicing: &AxialSlicing,
    input_size: [usize; 2],
    input_spacing: [f64; 2],
    classes: usize,
    params: &LocatorParams,
    batch: usize,
    cancel: &crate::cancel::CancelFlag,
    inputs: &Inputs<'_>,
    network: &mut Network<'_>,
) -> Result<HeartLocation, SegmentationError> {
    // the coarse pass covers the whole field with windows: bound the field
    // first (a 512² grid declaring 50 mm pixels would ask for 16 M windows)
    if let Some(axis) =
        (0..3).find(|&a| geometry.dims[a] as f64 * geometry.spacing[a] > MAX_FIELD_OF_VIEW_MM)
    {
        return Err(SegmentationError::NotFound {
            structure: format!(
                "heart (the field of view is {:.0} mm along grid axis {axis}, more than the {MAX_FIELD_OF_VIEW_MM:.0} mm a CT study covers: check the voxel spacing)",
                geometry.dims[axis] as f64 * geometry.spacing[axis]
            ),
        });
    }
    let sp = geometry.spacing;
    let (sp_s, sp_u, sp_v) = (
        sp[slicing.slice_axis],
        sp[slicing.column_axis],
        sp[slicing.row_axis],
    );
    let [nu, nv] = slicing.plane_dims();
    let ns = slicing.slice_count();
    let step_s = ((params.coarse_step_mm / sp_s).round() as usize).max(1);
    let coarse: Vec<usize> = if ns <= step_s {
        vec![ns / 2]
    } else {
        (step_s / 2..ns).step_by(step_s).collect()
    };
    let tiles_u = tile_centres(nu, sp_u, input_size[1] as f64 * input_spacing[1]);
    let tiles_v = tile_centres(nv, sp_v, input_size[0] as f64 * input_spacing[0]);
    let tiles: Vec<SliceFrame> = tiles_v
        .iter()
        .flat_map(|&v| {
            tiles_u.iter().map(move |&u| {
                SliceFrame::new(geometry, slicing, input_size, input_spacing, [u, v])
            })
        })
        .collect();
    let (step_u, cells_u) = cells(nu, sp_u, params.cell_mm);
    let (step_v, cells_v) = cells(nv, sp_v, params.cell_mm);
    let (cu, cv) = (cells_u.len(), cells_v.len());
    let plane = cu * cv;
    // per coarse cell: arg-max class of the deepest tile, and that depth
    let mut label = vec![0u8; plane * coarse.len()];
    let mut depth = vec![f64::NEG_INFINITY; plane * coarse.len()];
    let items: Vec<(usize, usize)> = (0..coarse.len())
        .flat_map(|c| (0..tiles.len()).map(move |t| (c, t)))
        .collect();
    let pixels = input_size[0] * input_size[1];
    for chunk in items.chunks(batch.max(1)) {
        if cancel.is_cancelled() {
            return Err(SegmentationError::Cancelled);
        }
        let cut: Vec<(usize, SliceFrame)> =
            chunk.iter().map(|&(c, t)| (coarse[c], tiles[t])).collect();
        let probs = network(chunk.len(), &inputs(&cut))?;
        for (n, &(c, t)) in chunk.iter().enumerate() {
            let frame = &tiles[t];
            let p = &probs[n * classes * pixels..(n + 1) * classes * pixels];
            for (b, &v) in cells_v.iter().enumerate() {
                for (a, &u) in cells_u.iter().enumerate() {
                    let (row, column) = frame.index_to_pixel(u, v);
                    let d = row
                        .min(column)
                        .min(frame.height as f64 - 1.0 - row)
                        .min(frame.width as f64 - 1.0 - column);
                    let cell = c * plane + a + cu * b;
                    if d <= depth[cell] {
                        continue;
                    }
                    let Some(tap) = frame.network_tap(u, v) else {
                        continue;
                    };
                    depth[cell] = d;
                    let mut best = (0u8, f32::NEG_INFINITY);
                    for k in 0..classes {
                        let q = tap.sample(&p[k * pixels..(k + 1) * pixels]);
                        if q > best.1 {
                            best = (k as u8, q);
                        }
                    }
                    label[cell] = best.0;
                }
            }
        }
    }
    let inside: Vec<bool> = label.iter().map(|&l| l != 0).collect();
    let (id, sizes) = label_components(&inside, [cu, cv, coarse.len()]);
    let mut lv_cells = vec![0usize; sizes.len()];
    let mut sums = vec![[0.0f64; 3]; sizes.len()];
    for (cell, &c) in id.iter().enumerate() {
        if c == 0 {
            continue;
        }
        if label[cell] == LV {
            lv_cells[c as usize] += 1;
        }
        let (a, b) = (cell % plane % cu, cell % plane / cu);
        let sum = &mut sums[c as usize];
        sum[0] += coarse[cell / plane] as f64;
        sum[1] += cells_u[a];
        sum[2] += cells_v[b];
    }
    let cell_ml = (step_u as f64 * sp_u) * (step_v as f64 * sp_v) * (step_s as f64 * sp_s) / 1000.0;
    let to_mm = |s: f64, u: f64, v: f64| {
        let mut ijk = [0.0; 3];
        ijk[slicing.slice_axis] = s;
        ijk[slicing.column_axis] = u;
        ijk[slicing.row_axis] = v;
        let p = geometry.index_to_point(&Point3::from(ijk));
        [p.x, p.y, p.z]
    };
    // the heart is an LV beside an RV: rank by the LV volume an RV of at least
    // half its size supports, then by LV volume (module docs, step 3)
    let rv_cells = |c: usize| sizes[c] - lv_cells[c];
    let supported = |c: usize| lv_cells[c].min(2 * rv_cells(c));
    let mut order: Vec<usize> = (1..sizes.len()).collect();
    order.sort_by_key(|&c| {
        (
            std::cmp::Reverse(supported(c)),
            std::cmp::Reverse(lv_cells[c]),
            c,
        )
    });
    let candidates: Vec<Candidate> = order
        .iter()
        .take(5)
        .map(|&c| {
            let n = sizes[c] as f64;
            let [s, u, v] = sums[c].map(|x| x / n);
            Candidate {
                lv_ml: lv_cells[c] as f64 * cell_ml,
                rv_ml: rv_cells(c) as f64 * cell_ml,
                centroid_mm: to_mm(s, u, v),
            }
        })
        .collect();
    let best = order.first().copied();
    let lv_ml = best.map_or(0.0, |c| lv_cells[c] as f64 * cell_ml);
    let Some(best) = best.filter(|_| lv_ml >= params.min_lv_ml) else {
        return Err(SegmentationError::NotFound {
            structure: format!(
                "heart (the localiser's coarse pass over {} slices × {} windows found {lv_ml:.0} ml of LV, fewer than {:.0} ml)",
                coarse.len(),
                tiles.len(),
                params.min_lv_ml
            ),
        });
    };
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    let (mut s_lo, mut s_hi) = (usize::MAX, 0usize);
    for (cell, &c) in id.iter().enumerate() {
        if c as usize != best {
            continue;
        }
        let s = coarse[cell / plane];
        s_lo = s_lo.min(s);
        s_hi = s_hi.max(s);
        if label[cell] == LV {
            let (a, b) = (cell % plane % cu, cell % plane / cu);
            for (axis, x) in [cells_u[a], cells_v[b]].into_iter().enumerate() {
                lo[axis] = lo[axis].min(x);
                hi[axis] = hi[axis].max(x);
            }
        }
    }
    let centre_uv = [0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])];
    let margin = ((step_s as f64 * sp_s + params.margin_mm) / sp_s).ceil() as usize;
    let slices = s_lo.saturating_sub(margin)..(s_hi + margin + 1).min(ns);
    Ok(HeartLocation {
        centre_uv,
        centre_mm: to_mm(
            0.5 * (slices.start + slices.end - 1) as f64,
            centre_uv[0],
            centre_uv[1],
        ),
        slices,
        coarse_lv_ml: lv_ml,
        coarse_slices: coarse.len(),
        tiles_per_slice: tiles.len(),
        candidates,
        refitted: false,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cancel::CancelFlag;

    #[test]
    fn tiles_cover_the_field_with_every_point_in_the_inner_half_of_one() {
        for (n, sp) in [
            (512usize, 0.78f64),
            (300, 1.0),
            (128, 1.6),
            (100, 3.0),
            (777, 0.5),
        ] {
            let window = 204.8;
            let centres = tile_centres(n, sp, window);
            let extent = n as f64 * sp;
            if extent <= window {
                assert_eq!(centres.len(), 1);
                continue;
            }
            // flush with both edges
            assert!((centres[0] * sp + 0.5 * sp - 0.5 * window).abs() < 1e-9);
            let last = centres[centres.len() - 1];
            assert!((last * sp + 0.5 * sp + 0.5 * window - extent).abs() < 1e-9);
            // every voxel lies at least a quarter window inside one tile, except
            // within a quarter window of the field's edges
            for i in 0..n {
                let x = i as f64 * sp;
                let deepest = centres
                    .iter()
                    .map(|c| 0.5 * window - (x - c * sp).abs())
                    .fold(f64::NEG_INFINITY, f64::max);
                let edge = (x + 0.5 * sp).min(extent - x - 0.5 * sp);
                assert!(deepest >= (0.25 * window).min(edge) - 1e-9, "{n} {sp} {i}");
            }
        }
    }

    /// A stand-in network: class 1 (LV) where the input is above 0.9, class 2 where
    /// it is between 0.6 and 0.9, background elsewhere (one-hot probabilities).
    fn threshold_network(count: usize, images: &[f32]) -> Vec<f32> {
        let pixels = images.len() / count.max(1);
        let mut out = vec![0.0f32; count * 3 * pixels];
        for n in 0..count {
            for p in 0..pixels {
                let x = images[n * pixels + p];
                let class = if x > 0.9 {
                    1
                } else if x > 0.6 {
                    2
                } else {
                    0
                };
                out[n * 3 * pixels + class * pixels + p] = 1.0;
            }
        }
        out
    }

    /// A 400 mm field (1 mm voxels, 2 mm slices) holding `balls` (centre mm,
    /// radius mm, value); `axes` permutes/flips the grid.
    fn volume(axes: [(usize, f64); 3], balls: &[([f64; 3], f64, f32)]) -> (Geometry, Vec<f32>) {
        let mut d = nalgebra::Matrix3::zeros();
        let mut dims = [0; 3];
        let mut spacing = [0.0; 3];
        for (c, (a, sign)) in axes.iter().enumerate() {
            d[(*a, c)] = *sign;
            dims[c] = if *a == 2 { 60 } else { 400 };
            spacing[c] = if *a == 2 { 2.0 } else { 1.0 };
        }
        // the grid spans x, y ∈ [−200, 199] and z ∈ [0, 118] whatever its order
        let mut origin = [0.0; 3];
        for (c, (a, sign)) in axes.iter().enumerate() {
            let first = if *a == 2 { 0.0 } else { -200.0 };
            let last = first + (dims[c] - 1) as f64 * spacing[c];
            origin[*a] = if *sign > 0.0 { first } else { last };
        }
        let g = Geometry::new(dims, spacing, origin, d).unwrap();
        let mut data = vec![-1000.0f32; g.voxel_count()];
        for k in 0..dims[2] {
            for j in 0..dims[1] {
                for i in 0..dims[0] {
                    let p = g.index_to_point(&Point3::new(i as f64, j as f64, k as f64));
                    for (c, r, value) in balls {
                        if (p - Point3::from(*c)).norm() < *r {
                            data[g.offset(i, j, k)] = *value;
                        }
                    }
                }
            }
        }
        (g, data)
    }

    /// An LV ball (class 1, 25 mm) with an RV ball (class 2, 20 mm) overlapping it
    /// (centres 41 mm apart), as the ventricles touch at the septum.
    fn heart(centre: [f64; 3]) -> [([f64; 3], f64, f32); 2] {
        [
            (centre, 25.0, 1.0),
            ([centre[0] - 38.0, centre[1] - 15.0, centre[2]], 20.0, 0.7),
        ]
    }

    fn locate(g: &Geometry, data: &[f32]) -> Result<HeartLocation, SegmentationError> {
        let slicing = AxialSlicing::of(g);
        let inputs = |items: &[(usize, SliceFrame)]| {
            let mut out = Vec::new();
            let mut plane = vec![0.0f32; slicing.plane_len()];
            for (s, frame) in items {
                slicing.gather(data, *s, &mut plane);
                let mut img = vec![0.0f32; 32 * 32];
                frame.slice_to_network(&plane, -1000.0, &mut img);
                out.extend(img);
            }
            out
        };
        let mut net = |n: usize, x: &[f32]| Ok(threshold_network(n, x));
        locate_heart(
            g,
            &slicing,
            [32, 32],
            [4.0, 4.0],
            3,
            &LocatorParams::default(),
            7,
            &CancelFlag::default(),
            &inputs,
            &mut net,
        )
    }

    #[test]
    fn off_centre_heart_in_a_400_mm_field_is_found_whatever_the_grid_order() {
        // a window of 32 × 4 mm = 128 mm: the 400 mm field needs ⌈272 / 64⌉ + 1 = 6 tiles a side
        let centre = [120.0, -110.0, 60.0];
        for axes in [
            [(0, 1.0), (1, 1.0), (2, 1.0)],
            [(0, -1.0), (1, 1.0), (2, -1.0)],
            [(0, 1.0), (1, 1.0), (2, -1.0)],
            [(2, 1.0), (0, -1.0), (1, 1.0)],
        ] {
            let (g, data) = volume(axes, &heart(centre));
            let loc = locate(&g, &data).unwrap();
            assert_eq!(loc.tiles_per_slice, 36, "{axes:?}");
            // the in-plane centre is the LV ball's centre within a cell
            assert!(
                (loc.centre_mm[0] - centre[0]).abs() <= 3.2
                    && (loc.centre_mm[1] - centre[1]).abs() <= 3.2,
                "{axes:?}: {:?}",
                loc.centre_mm
            );
            // the slices cover the ball (z 35..85 mm) and not the whole field
            let slicing = AxialSlicing::of(&g);
            let z = |s: usize| {
                let mut ijk = [0.0; 3];
                ijk[slicing.slice_axis] = s as f64;
                g.index_to_point(&Point3::from(ijk)).z
            };
            let (z0, z1) = (z(loc.slices.start), z(loc.slices.end - 1));
            let (zl, zh) = (z0.min(z1), z0.max(z1));
            assert!(zl <= 35.0 && zh >= 85.0, "{axes:?}: {zl}..{zh}");
            assert!(loc.slices.len() < 60, "{axes:?}: {:?}", loc.slices);
            // 4/3 π 25³ = 65 ml, on the coarse grid within a third
            assert!(
                (loc.coarse_lv_ml - 65.4).abs() < 22.0,
                "{}",
                loc.coarse_lv_ml
            );
        }
    }

    /// Hostile input: 16 × 16 × 8 voxels declaring 100 mm pixels (a 1.6 m field)
    /// would have been covered by hundreds of windows per slice; refused first.
    #[test]
    fn a_field_wider_than_a_ct_can_be_is_refused_before_the_coarse_pass() {
        let g = Geometry::new(
            [16, 16, 8],
            [100.0, 100.0, 2.0],
            [0.0; 3],
            nalgebra::Matrix3::identity(),
        )
        .unwrap();
        let data = vec![-1000.0f32; g.voxel_count()];
        match locate(&g, &data) {
            Err(SegmentationError::NotFound { structure }) => {
                assert!(
                    structure.contains("field of view is 1600 mm"),
                    "{structure}"
                );
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn study_without_a_heart_is_a_not_found_error_naming_the_localiser() {
        let (g, data) = volume([(0, 1.0), (1, 1.0), (2, 1.0)], &[]);
        match locate(&g, &data) {
            Err(SegmentationError::NotFound { structure }) => {
                assert!(structure.starts_with("heart"), "{structure}");
                assert!(structure.contains("0 ml"), "{structure}");
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn lv_like_ring_without_an_rv_loses_to_a_smaller_lv_beside_its_rv() {
        // a 35 mm "LV" ball (180 ml) alone, and the 25 mm LV (65 ml) with its RV
        let lone = ([-120.0, 100.0, 60.0], 35.0, 1.0);
        let centre = [90.0, -60.0, 60.0];
        let [lv, rv] = heart(centre);
        let (g, data) = volume([(0, 1.0), (1, 1.0), (2, 1.0)], &[lone, lv, rv]);
        let loc = locate(&g, &data).unwrap();
        assert!(
            (loc.centre_mm[0] - centre[0]).abs() <= 3.2
                && (loc.centre_mm[1] - centre[1]).abs() <= 3.2,
            "{:?}",
            loc.centre_mm
        );
        // the lone ball is the other candidate, with more LV
        assert_eq!(loc.candidates.len(), 2);
        assert!(
            loc.candidates[1].lv_ml > 2.0 * loc.candidates[0].lv_ml,
            "{:?}",
            loc.candidates
        );
        assert_eq!(loc.candidates[1].rv_ml, 0.0);
    }
}
