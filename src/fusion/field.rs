//! The whole CTA→SPECT map sampled as a dense displacement field on a coarse grid.
//!
//! Registration yields `T: SPECT → CTA` (linear stages and displacement stages
//! with their own smooth interpolants: GP kernels, B-spline lattices). Pulling
//! SPECT onto CTA needs `T⁻¹` at every CTA voxel, and a fixed-point inversion of
//! the method's interpolant per CTA voxel (tens of millions) is far too slow.
//! So `T⁻¹` is evaluated exactly (through [`Transform::apply_inverse`]) on a grid
//! of spacing ≤ 2 mm covering the CTA volume, stored as `d(x) = T⁻¹(x) − x`, and
//! read back trilinearly. A smooth field loses next to nothing at that spacing;
//! [`InverseConsistency`] measures how little.
//!
//! The same grid is what `displacement.nii.gz` holds (ITK/ANTs convention: CTA
//! point `x` maps to SPECT point `x + d(x)`).

use super::FusionError;
use crate::cancel::CancelFlag;
use crate::imaging::Geometry;
use crate::registration::{DisplacementField, Transform};
use nalgebra::{Point3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Non-linear maps are inverted exactly on every `LATTICE_STRIDE`-th node
/// (6 mm at the default 2 mm spacing) and interpolated in between with
/// Catmull-Rom cubics: an exact inverse per node costs a fixed-point/Newton
/// solve of the method's interpolant (a kernel sum over thousands of centres
/// for BCPD++), and the inverse of a smooth map is smooth. The interpolation
/// error is measured, not assumed: [`InverseConsistency`] is evaluated
/// against the exact forward map between the lattice nodes.
pub const LATTICE_STRIDE: usize = 3;

/// Largest node spacing the field may have (mm): finer than any SPECT voxel,
/// coarse enough that the field of a whole CTA stays a few megabytes.
pub const MAX_FIELD_SPACING_MM: f64 = 2.0;

/// A CTA→SPECT displacement field on a grid aligned with the CTA grid.
///
/// The grid has the CTA's direction cosines and origin, and its outermost
/// nodes sit on the outermost CTA voxel centres, so every CTA voxel is inside.
#[derive(Debug, Clone, PartialEq)]
pub struct DisplacementGrid {
    /// Node positions (LPS mm), CTA orientation.
    pub geometry: Geometry,
    /// `d(x)` in LPS mm per node, `i` fastest: CTA point `x` ↦ SPECT point `x + d(x)`.
    pub cta_to_spect_mm: Vec<[f32; 3]>,
}

/// How well the sampled field inverts the registration: `|T(x + d(x)) − x|` (mm).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct InverseConsistency {
    /// Largest error at the grid nodes (where `d` was solved for).
    pub nodes_max_mm: f64,
    /// Mean error at the grid nodes.
    pub nodes_mean_mm: f64,
    /// Largest error at the cell centres, where `d` is trilinearly interpolated:
    /// the error the resampling itself carries.
    pub cell_centres_max_mm: f64,
    /// Mean error at the cell centres.
    pub cell_centres_mean_mm: f64,
    /// Nodes evaluated.
    pub nodes: usize,
    /// Cell centres evaluated.
    pub cell_centres: usize,
    /// Inversion-lattice nodes where `T⁻¹` has no solution (the displacement
    /// folds there); their `d` was filled in from the neighbouring nodes, so
    /// the errors above include them. 0 for a map that does not fold.
    #[serde(default)]
    pub folded_nodes: usize,
    /// Largest remaining residual of those failed inversions (mm; 0 when none).
    #[serde(default)]
    pub folded_residual_max_mm: f64,
}

/// CTA point → SPECT point, or why not.
type InverseFn<'a> = dyn Fn(&Point3<f64>) -> Result<Point3<f64>, crate::registration::transform::InverseError>
    + Sync
    + 'a;

/// Nodes where the inverse failed: their linear indices and the worst residual.
#[derive(Debug, Default)]
struct Folds {
    nodes: Vec<usize>,
    worst_residual_mm: f64,
}

/// Most inversion-lattice nodes, as a fraction, that may fold before the map
/// is refused: a few isolated folds (a non-rigid field's kernel tails far from
/// the heart) are filled from their neighbours; more means the registration
/// itself is broken.
pub const MAX_FOLDED_FRACTION: f64 = 0.01;

/// `d = T⁻¹(x) − x` at the nodes `offset + (i, j, k)` for `(i, j, k) < dims`,
/// `i` fastest; parallel over `k`. Nodes whose inverse fails hold zero and
/// are listed in the returned [`Folds`].
///
/// # Errors
/// [`FusionError::Cancelled`].
fn solve_nodes(
    node_to_world: &nalgebra::Matrix4<f64>,
    dims: [usize; 3],
    offset: [i64; 3],
    inverse: &InverseFn<'_>,
    cancel: &CancelFlag,
) -> Result<(Vec<[f32; 3]>, Folds), FusionError> {
    let [nx, ny, nz] = dims;
    let slices: Vec<Option<(Vec<[f32; 3]>, Folds)>> = (0..nz)
        .into_par_iter()
        .map(|k| {
            if cancel.is_cancelled() {
                return None;
            }
            let mut out = Vec::with_capacity(nx * ny);
            let mut folds = Folds::default();
            for j in 0..ny {
                for i in 0..nx {
                    let index = Point3::new(
                        (i as i64 + offset[0]) as f64,
                        (j as i64 + offset[1]) as f64,
                        (k as i64 + offset[2]) as f64,
                    );
                    let x = node_to_world.transform_point(&index);
                    match inverse(&x) {
                        Ok(p) => {
                            let d = p - x;
                            out.push([d.x as f32, d.y as f32, d.z as f32]);
                        }
                        Err(e) => {
                            let r = match e {
                                crate::registration::transform::InverseError::NotConverged {
                                    residual_mm,
                                } => residual_mm,
                                _ => f64::INFINITY,
                            };
                            folds.worst_residual_mm = folds.worst_residual_mm.max(r);
                            folds.nodes.push(i + nx * (j + ny * k));
                            out.push([0.0; 3]);
                        }
                    }
                }
            }
            Some((out, folds))
        })
        .collect();
    let mut vectors = Vec::with_capacity(nx * ny * nz);
    let mut folds = Folds::default();
    for s in slices {
        let (v, f) = s.ok_or(FusionError::Cancelled)?;
        vectors.extend(v);
        folds.nodes.extend(f.nodes);
        folds.worst_residual_mm = folds.worst_residual_mm.max(f.worst_residual_mm);
    }
    Ok((vectors, folds))
}

/// Fills the folded nodes with the mean of their already-known face
/// neighbours, sweeping until every one is known (a fold cluster fills from
/// its rim inwards). Deterministic: each sweep reads only the previous one.
fn fill_folded(vectors: &mut [[f32; 3]], dims: [usize; 3], folded: &[usize]) {
    let [nx, ny, nz] = dims;
    let mut known = vec![true; vectors.len()];
    for &n in folded {
        known[n] = false;
    }
    let mut pending: Vec<usize> = folded.to_vec();
    while !pending.is_empty() {
        let mut filled = Vec::new();
        for &n in &pending {
            let (i, j, k) = (n % nx, (n / nx) % ny, n / (nx * ny));
            let mut sum = [0.0f64; 3];
            let mut count = 0;
            let mut visit = |m: usize| {
                if known[m] {
                    for (s, v) in sum.iter_mut().zip(vectors[m]) {
                        *s += v as f64;
                    }
                    count += 1;
                }
            };
            if i > 0 {
                visit(n - 1);
            }
            if i + 1 < nx {
                visit(n + 1);
            }
            if j > 0 {
                visit(n - nx);
            }
            if j + 1 < ny {
                visit(n + nx);
            }
            if k > 0 {
                visit(n - nx * ny);
            }
            if k + 1 < nz {
                visit(n + nx * ny);
            }
            if count > 0 {
                filled.push((n, sum.map(|s| (s / count as f64) as f32)));
            }
        }
        if filled.is_empty() {
            // no known node at all (cannot happen below MAX_FOLDED_FRACTION)
            return;
        }
        for &(n, v) in &filled {
            vectors[n] = v;
            known[n] = true;
        }
        pending.retain(|&n| !known[n]);
    }
}

/// Catmull-Rom weights of the samples at −1, 0, 1, 2 for a position `t ∈ [0, 1)`.
fn catmull_rom(t: f64) -> [f64; 4] {
    let t2 = t * t;
    let t3 = t2 * t;
    [
        0.5 * (-t3 + 2.0 * t2 - t),
        0.5 * (3.0 * t3 - 5.0 * t2 + 2.0),
        0.5 * (-3.0 * t3 + 4.0 * t2 + t),
        0.5 * (t3 - t2),
    ]
}

/// The exact inverse on a lattice of every [`LATTICE_STRIDE`]-th node (one
/// lattice node beyond each end, for the cubic), Catmull-Rom in between.
/// Folded lattice nodes (at most [`MAX_FOLDED_FRACTION`]) are filled from
/// their neighbours and returned.
///
/// # Errors
/// [`FusionError::NotInvertible`] when more nodes fold; [`FusionError::Cancelled`].
fn lattice_inverse(
    spect_to_cta: &Transform,
    node_to_world: &nalgebra::Matrix4<f64>,
    dims: [usize; 3],
    cancel: &CancelFlag,
) -> Result<(Vec<[f32; 3]>, Folds), FusionError> {
    let s = LATTICE_STRIDE;
    // lattice m = −1 ..= ⌊(n − 1)/s⌋ + 2 at node index m·s: every node's four
    // Catmull-Rom samples exist
    let lattice_dims: [usize; 3] = std::array::from_fn(|a| dims[a].saturating_sub(1) / s + 4);
    let lattice_to_world = node_to_world
        * nalgebra::Matrix4::new_nonuniform_scaling(&Vector3::new(s as f64, s as f64, s as f64));
    let inverse = |x: &Point3<f64>| spect_to_cta.apply_inverse(x);
    let (mut lattice, folds) = solve_nodes(
        &lattice_to_world,
        lattice_dims,
        [-1, -1, -1],
        &inverse,
        cancel,
    )?;
    if folds.nodes.len() as f64 > MAX_FOLDED_FRACTION * lattice.len() as f64 {
        return Err(FusionError::NotInvertible {
            failed_nodes: folds.nodes.len(),
            worst_residual_mm: folds.worst_residual_mm,
        });
    }
    fill_folded(&mut lattice, lattice_dims, &folds.nodes);
    let [lx, ly, _] = lattice_dims;
    let at = |m: [usize; 3]| {
        let v = lattice[m[0] + lx * (m[1] + ly * m[2])];
        Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64)
    };
    // per axis and node index: first lattice sample (m − 1, shifted by +1 for the −1 start) and weights
    let taps: Vec<Vec<(usize, [f64; 4])>> = (0..3)
        .map(|a| {
            (0..dims[a])
                .map(|i| {
                    let m0 = i / s;
                    (m0, catmull_rom((i % s) as f64 / s as f64))
                })
                .collect()
        })
        .collect();
    let [nx, ny, nz] = dims;
    let slices: Vec<Option<Vec<[f32; 3]>>> = (0..nz)
        .into_par_iter()
        .map(|k| {
            if cancel.is_cancelled() {
                return None;
            }
            let (mk, wk) = taps[2][k];
            let mut out = Vec::with_capacity(nx * ny);
            for j in 0..ny {
                let (mj, wj) = taps[1][j];
                for &(mi, wi) in &taps[0] {
                    let mut d = Vector3::zeros();
                    for (c, w3) in wk.iter().enumerate() {
                        for (b, w2) in wj.iter().enumerate() {
                            for (a, w1) in wi.iter().enumerate() {
                                // lattice index m0 − 1 + a, stored at +1
                                d += at([mi + a, mj + b, mk + c]) * (w1 * w2 * w3);
                            }
                        }
                    }
                    out.push([d.x as f32, d.y as f32, d.z as f32]);
                }
            }
            Some(out)
        })
        .collect();
    let mut vectors = Vec::with_capacity(nx * ny * nz);
    for s in slices {
        vectors.extend(s.ok_or(FusionError::Cancelled)?);
    }
    Ok((vectors, folds))
}

impl DisplacementGrid {
    /// The node grid for a CTA grid: same direction and origin, corner nodes
    /// on the corner voxel centres, spacing at most `max_spacing_mm` per axis.
    ///
    /// # Errors
    /// [`FusionError::InvalidParameter`] when `max_spacing_mm` is not a positive
    /// number ≤ [`MAX_FIELD_SPACING_MM`].
    pub fn grid_for(cta: &Geometry, max_spacing_mm: f64) -> Result<Geometry, FusionError> {
        if !(max_spacing_mm > 0.0 && max_spacing_mm <= MAX_FIELD_SPACING_MM) {
            return Err(FusionError::InvalidParameter {
                name: "field_spacing_mm",
                reason: format!("must be in (0, {MAX_FIELD_SPACING_MM}] mm, got {max_spacing_mm}"),
            });
        }
        let mut dims = [1usize; 3];
        let mut spacing = [max_spacing_mm; 3];
        for a in 0..3 {
            let extent = (cta.dims[a] - 1) as f64 * cta.spacing[a];
            if extent > 0.0 {
                let cells = (extent / max_spacing_mm - 1e-9).ceil().max(1.0) as usize;
                dims[a] = cells + 1;
                spacing[a] = extent / cells as f64;
            } else {
                spacing[a] = cta.spacing[a].min(max_spacing_mm);
            }
        }
        Ok(Geometry::new(
            dims,
            spacing,
            cta.origin,
            cta.direction_matrix(),
        )?)
    }

    /// Samples `spect_to_cta⁻¹` on the grid of [`DisplacementGrid::grid_for`]:
    /// exactly (one matrix) for linear transforms; otherwise exactly on the
    /// lattice of every [`LATTICE_STRIDE`]-th node (inverting each
    /// displacement stage) and by Catmull-Rom interpolation in between.
    /// Parallel over node slices; polls `cancel` once per slice.
    ///
    /// # Errors
    /// [`FusionError::NotInvertible`] when the matrix is singular or the
    /// inverse fails at more than [`MAX_FOLDED_FRACTION`] of the lattice nodes
    /// (the field folds there: use a more regularised method or parameters);
    /// fewer folds are filled in and counted in [`InverseConsistency`],
    /// [`FusionError::Cancelled`], or the spacing error of `grid_for`.
    pub fn from_transform(
        spect_to_cta: &Transform,
        cta: &Geometry,
        max_spacing_mm: f64,
        cancel: &CancelFlag,
    ) -> Result<(Self, InverseConsistency), FusionError> {
        let geometry = Self::grid_for(cta, max_spacing_mm)?;
        let [nx, ny, nz] = geometry.dims;
        let node_to_world = geometry.index_to_world();
        let linear_inverse = match spect_to_cta.as_linear() {
            Some(m) => Some(m.try_inverse().ok_or(FusionError::NotInvertible {
                failed_nodes: geometry.voxel_count(),
                worst_residual_mm: f64::INFINITY,
            })?),
            None => None,
        };
        let (vectors, folds) = match &linear_inverse {
            // a matrix inverse cannot fail: no folds
            Some(m) => {
                let inverse = |x: &Point3<f64>| Ok(m.transform_point(x));
                solve_nodes(&node_to_world, [nx, ny, nz], [0, 0, 0], &inverse, cancel)?
            }
            None => lattice_inverse(spect_to_cta, &node_to_world, [nx, ny, nz], cancel)?,
        };
        let grid = DisplacementGrid {
            geometry,
            cta_to_spect_mm: vectors,
        };
        let stride = if linear_inverse.is_some() {
            1
        } else {
            LATTICE_STRIDE
        };
        let mut consistency = grid.inverse_consistency_strided(spect_to_cta, stride, cancel)?;
        consistency.folded_nodes = folds.nodes.len();
        consistency.folded_residual_max_mm = folds.worst_residual_mm;
        Ok((grid, consistency))
    }

    /// `|T(x + d(x)) − x|` at every node and every cell centre.
    ///
    /// # Errors
    /// [`FusionError::Cancelled`].
    pub fn inverse_consistency(
        &self,
        spect_to_cta: &Transform,
        cancel: &CancelFlag,
    ) -> Result<InverseConsistency, FusionError> {
        self.inverse_consistency_strided(spect_to_cta, 1, cancel)
    }

    /// [`DisplacementGrid::inverse_consistency`] at every `stride`-th node and
    /// cell centre along each axis, starting half a lattice cell in (where
    /// the lattice interpolation of [`DisplacementGrid::from_transform`] is
    /// least exact); `stride = 1` checks everything.
    ///
    /// # Errors
    /// [`FusionError::Cancelled`].
    pub fn inverse_consistency_strided(
        &self,
        spect_to_cta: &Transform,
        stride: usize,
        cancel: &CancelFlag,
    ) -> Result<InverseConsistency, FusionError> {
        let stride = stride.max(1);
        let first = |n: usize| {
            if stride > 1 && n > stride / 2 {
                stride / 2
            } else {
                0
            }
        };
        let [nx, ny, nz] = self.geometry.dims;
        let to_world = self.geometry.index_to_world();
        let cells = [
            nx.saturating_sub(1).max(1),
            ny.saturating_sub(1).max(1),
            nz.saturating_sub(1).max(1),
        ];
        let half = |n: usize| if n > 1 { 0.5 } else { 0.0 };
        let offset = [half(nx), half(ny), half(nz)];
        // per slice: (node max, node sum, centre max, centre sum)
        let picked = |n: usize, k: usize| k >= first(n) && (k - first(n)).is_multiple_of(stride);
        let count = |n: usize| (0..n).filter(|&k| picked(n, k)).count();
        let per_slice: Vec<Option<[f64; 4]>> = (0..nz.max(cells[2]))
            .into_par_iter()
            .map(|k| {
                if cancel.is_cancelled() {
                    return None;
                }
                let mut acc = [0.0f64; 4];
                let error_at = |ijk: Point3<f64>| {
                    let x = to_world.transform_point(&ijk);
                    let back = spect_to_cta.apply(&(x + self.displacement_at_index(&ijk)));
                    (back - x).norm()
                };
                if k < nz && picked(nz, k) {
                    for j in (0..ny).filter(|&j| picked(ny, j)) {
                        for i in (0..nx).filter(|&i| picked(nx, i)) {
                            let e = error_at(Point3::new(i as f64, j as f64, k as f64));
                            acc[0] = acc[0].max(e);
                            acc[1] += e;
                        }
                    }
                }
                if k < cells[2] && picked(cells[2], k) {
                    for j in (0..cells[1]).filter(|&j| picked(cells[1], j)) {
                        for i in (0..cells[0]).filter(|&i| picked(cells[0], i)) {
                            let e = error_at(Point3::new(
                                i as f64 + offset[0],
                                j as f64 + offset[1],
                                k as f64 + offset[2],
                            ));
                            acc[2] = acc[2].max(e);
                            acc[3] += e;
                        }
                    }
                }
                Some(acc)
            })
            .collect();
        let mut total = [0.0f64; 4];
        for s in per_slice {
            let s = s.ok_or(FusionError::Cancelled)?;
            total[0] = total[0].max(s[0]);
            total[1] += s[1];
            total[2] = total[2].max(s[2]);
            total[3] += s[3];
        }
        let nodes = (count(nx) * count(ny) * count(nz)).max(1);
        let centres = (count(cells[0]) * count(cells[1]) * count(cells[2])).max(1);
        Ok(InverseConsistency {
            nodes_max_mm: total[0],
            nodes_mean_mm: total[1] / nodes as f64,
            cell_centres_max_mm: total[2],
            cell_centres_mean_mm: total[3] / centres as f64,
            nodes,
            cell_centres: centres,
            folded_nodes: 0,
            folded_residual_max_mm: 0.0,
        })
    }

    /// Trilinear `d` at a fractional node index (clamped to the grid).
    #[inline]
    pub fn displacement_at_index(&self, p: &Point3<f64>) -> Vector3<f64> {
        let d = self.geometry.dims;
        let mut base = [0usize; 3];
        let mut next = [0usize; 3];
        let mut frac = [0.0f64; 3];
        for a in 0..3 {
            let v = p[a].clamp(0.0, (d[a] - 1) as f64);
            let b = (v.floor() as usize).min(d[a].saturating_sub(2));
            base[a] = b;
            next[a] = (b + 1).min(d[a] - 1);
            frac[a] = v - b as f64;
        }
        let at = |i: usize, j: usize, k: usize| {
            let v = self.cta_to_spect_mm[i + d[0] * (j + d[1] * k)];
            Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64)
        };
        let lerp = |a: Vector3<f64>, b: Vector3<f64>, t: f64| a + (b - a) * t;
        let (i0, i1, j0, j1, k0, k1) = (base[0], next[0], base[1], next[1], base[2], next[2]);
        let c00 = lerp(at(i0, j0, k0), at(i1, j0, k0), frac[0]);
        let c10 = lerp(at(i0, j1, k0), at(i1, j1, k0), frac[0]);
        let c01 = lerp(at(i0, j0, k1), at(i1, j0, k1), frac[0]);
        let c11 = lerp(at(i0, j1, k1), at(i1, j1, k1), frac[0]);
        lerp(lerp(c00, c10, frac[1]), lerp(c01, c11, frac[1]), frac[2])
    }

    /// Trilinear `d` at a CTA-world point (LPS mm), clamped to the grid.
    pub fn cta_to_spect_displacement(&self, x: &Point3<f64>) -> Vector3<f64> {
        self.displacement_at_index(&self.geometry.point_to_index(x))
    }

    /// The SPECT point a CTA point maps to: `x + d(x)`.
    pub fn cta_to_spect(&self, x: &Point3<f64>) -> Point3<f64> {
        x + self.cta_to_spect_displacement(x)
    }
}

impl DisplacementField for DisplacementGrid {
    /// CTA→SPECT displacement (so a displacement stage built from it maps CTA to SPECT).
    fn displacement(&self, p: &Point3<f64>) -> Vector3<f64> {
        self.cta_to_spect_displacement(p)
    }

    fn describe(&self) -> serde_json::Value {
        serde_json::json!({
            "kind": "dense_grid_trilinear",
            "direction": "cta_to_spect",
            "dims": self.geometry.dims,
            "spacing_mm": self.geometry.spacing,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::Similarity;
    use std::sync::Arc;

    #[derive(Debug)]
    struct Bulge;
    impl DisplacementField for Bulge {
        fn displacement(&self, p: &Point3<f64>) -> Vector3<f64> {
            // smooth, small (≤ 3 mm), never folding
            let r2 = (p - Point3::new(20.0, 10.0, 15.0)).norm_squared();
            let g = (-r2 / (2.0 * 15.0f64.powi(2))).exp();
            Vector3::new(3.0 * g, -2.0 * g, 1.5 * g)
        }
        fn describe(&self) -> serde_json::Value {
            serde_json::json!({"kind": "bulge"})
        }
    }

    fn cta() -> Geometry {
        Geometry::axis_aligned([50, 40, 30], [0.8, 0.8, 1.0], [-5.0, -8.0, 0.0]).unwrap()
    }

    /// `T(p) = p + a·exp(−r²/(2w²))·(p − c)/r`: pushes every point outward
    /// and, with `a/w` below ~1.3, monotonically, so no point within `a` of
    /// `c` has a preimage: the inverse must fail exactly there.
    #[derive(Debug)]
    struct PushOut {
        centre: Point3<f64>,
        amplitude: f64,
        width: f64,
    }
    impl DisplacementField for PushOut {
        fn displacement(&self, p: &Point3<f64>) -> Vector3<f64> {
            let d = p - self.centre;
            let r = d.norm();
            let direction = if r > 1e-12 { d / r } else { Vector3::x() };
            direction * self.amplitude * (-r * r / (2.0 * self.width * self.width)).exp()
        }
        fn describe(&self) -> serde_json::Value {
            serde_json::json!({"kind": "push-out"})
        }
    }

    /// Regression test for CluReg fusions refused with 422 over a handful of
    /// folded nodes: isolated folds are filled and counted, not fatal.
    #[test]
    fn a_few_folded_nodes_are_filled_and_counted() {
        let grid = DisplacementGrid::grid_for(&cta(), 2.0).unwrap();
        // a node of the exact-inversion lattice (every 3rd node)
        let centre = grid.index_to_point(&Point3::new(6.0, 6.0, 6.0));
        let t = Transform::displacement(Arc::new(PushOut {
            centre,
            amplitude: 5.0,
            width: 4.0,
        }));
        let (field, ic) =
            DisplacementGrid::from_transform(&t, &cta(), 2.0, &CancelFlag::new()).unwrap();
        assert!((1..=4).contains(&ic.folded_nodes), "{ic:?}");
        assert!(ic.folded_residual_max_mm > 1.0, "{ic:?}");
        assert!(field
            .cta_to_spect_mm
            .iter()
            .all(|v| v.iter().all(|c| c.is_finite())));
        // far from the fold the map is inverted as well as ever
        let far = Point3::new(30.0, 20.0, 25.0);
        assert!((t.apply(&field.cta_to_spect(&far)) - far).norm() < 0.05);
    }

    #[test]
    fn a_map_that_folds_widely_is_refused() {
        let t = Transform::displacement(Arc::new(PushOut {
            centre: Point3::new(15.0, 8.0, 14.0),
            amplitude: 100.0,
            width: 80.0,
        }));
        match DisplacementGrid::from_transform(&t, &cta(), 2.0, &CancelFlag::new()) {
            Err(FusionError::NotInvertible { failed_nodes, .. }) => assert!(failed_nodes > 10),
            other => panic!("expected NotInvertible, got {other:?}"),
        }
    }

    #[test]
    fn filled_nodes_are_means_of_known_neighbours() {
        let dims = [5, 4, 3];
        let value = |n: usize| {
            let (i, j, k) = (n % 5, (n / 5) % 4, n / 20);
            [i as f32, 2.0 * j as f32, -(k as f32)]
        };
        let mut vectors: Vec<[f32; 3]> = (0..60).map(value).collect();
        // an interior node, then two neighbours on an edge
        let folded = [1 + 5 * (1 + 4), 0, 1];
        for &n in &folded {
            vectors[n] = [f32::NAN; 3];
        }
        fill_folded(&mut vectors, dims, &folded);
        // all six neighbours known: the mean of a linear field is exact
        assert_eq!(vectors[folded[0]], value(folded[0]));
        for (n, v) in vectors.iter().enumerate() {
            assert!(v.iter().all(|c| c.is_finite()), "node {n}");
            if !folded.contains(&n) {
                assert_eq!(*v, value(n));
            }
        }
    }

    #[test]
    fn grid_covers_the_cta_corners_with_spacing_at_most_the_limit() {
        let c = cta();
        let g = DisplacementGrid::grid_for(&c, 2.0).unwrap();
        for a in 0..3 {
            assert!(g.spacing[a] <= 2.0 + 1e-12);
        }
        let far = Point3::new(
            (g.dims[0] - 1) as f64,
            (g.dims[1] - 1) as f64,
            (g.dims[2] - 1) as f64,
        );
        let cta_far = Point3::new(49.0, 39.0, 29.0);
        assert!((g.index_to_point(&far) - c.index_to_point(&cta_far)).norm() < 1e-9);
        assert_eq!(g.origin, c.origin);
        assert!(DisplacementGrid::grid_for(&c, 2.5).is_err());
        assert!(DisplacementGrid::grid_for(&c, f64::NAN).is_err());
    }

    #[test]
    fn linear_transform_field_is_exact_everywhere() {
        // an affine d(x) is reproduced exactly by trilinear interpolation
        let s = Similarity::from_scaled_axis(
            Vector3::new(0.1, -0.2, 0.3),
            1.1,
            Vector3::new(3.0, -4.0, 5.0),
        );
        let t = Transform::linear(s.to_matrix());
        let (grid, ic) =
            DisplacementGrid::from_transform(&t, &cta(), 2.0, &CancelFlag::new()).unwrap();
        let x = Point3::new(7.3, 11.1, 13.7);
        let want = s.inverse().apply(&x);
        assert!((grid.cta_to_spect(&x) - want).norm() < 1e-4);
        assert!(
            ic.cell_centres_max_mm < 1e-4 && ic.nodes_max_mm < 1e-4,
            "{ic:?}"
        );
    }

    #[test]
    fn nonrigid_field_inverts_the_chain_with_small_consistency_error() {
        let s = Similarity::from_scaled_axis(
            Vector3::new(0.0, 0.1, 0.0),
            1.0,
            Vector3::new(2.0, 0.0, -1.0),
        );
        let t = Transform::linear(s.to_matrix()).then(Transform::displacement(Arc::new(Bulge)));
        assert!(t.as_linear().is_none());
        let (grid, ic) =
            DisplacementGrid::from_transform(&t, &cta(), 2.0, &CancelFlag::new()).unwrap();
        // nodes between the exact lattice (every 3rd node) carry the Catmull-Rom
        // error of a 15 mm-wide bulge: a few hundredths of a millimetre
        assert!(ic.nodes_max_mm < 0.05 && ic.nodes > 0, "{ic:?}");
        // between nodes trilinear interpolation of a 15 mm-wide bulge stays well under 0.1 mm
        assert!(
            ic.cell_centres_max_mm < 0.1 && ic.cell_centres_mean_mm > 0.0,
            "{ic:?}"
        );
        // a point moved by hand: CTA x ↦ SPECT p with T(p) = x
        let p = Point3::new(18.0, 9.0, 14.0);
        let x = t.apply(&p);
        assert!((grid.cta_to_spect(&x) - p).norm() < 0.1);
    }

    #[test]
    fn cancelled_field_construction_stops_with_cancelled() {
        let flag = CancelFlag::new();
        flag.cancel();
        let t = Transform::displacement(Arc::new(Bulge));
        assert!(matches!(
            DisplacementGrid::from_transform(&t, &cta(), 2.0, &flag),
            Err(FusionError::Cancelled)
        ));
    }
}
