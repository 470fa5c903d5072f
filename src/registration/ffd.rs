//! Free-form deformation: a multi-level cubic B-spline displacement on control
//! lattices (Rueckert et al., IEEE TMI 1999; the SPECT/CTA paper's Eq. 11–12),
//! fitted to point correspondences with a bending-energy penalty.
//!
//! The displacement of a point is the sum of one tensor-product cubic B-spline
//! per level, `u(p) = Σ_l Σ_ijk B_i(u)B_j(v)B_k(w) ΔP^l_ijk`, each level's
//! lattice covering the source's bounding box (plus a margin) with `n³` cells
//! (default 4³ then 8³: coarse-to-fine). Each level is fitted to the residual
//! the coarser levels leave, by alternating
//!
//! 1. correspondences for the warped source `p + u(p)`: robust nearest
//!    neighbours (source→target and target→source, Tukey-weighted by the
//!    residual's robust spread) or GMM posteriors (the shared E-step, CPD's σ²
//!    schedule), giving per point a target position and a weight;
//! 2. the level's control displacements minimising
//!    `Σ w_i |r_i − Σ_j B_ij ΔP_j|² / Σ w_i + λ · E_bend(ΔP)`, a sparse linear
//!    system solved by preconditioned conjugate gradients.
//!
//! `E_bend` is the exact thin-plate bending energy of the spline over the
//! lattice, `∫ Σ_de (∂²u/∂t_d∂t_e)²`, in lattice units (a cell is 1), so λ does
//! not depend on the cloud's size in mm. Cubic B-splines reproduce affine maps
//! and the bending energy does not penalise them, so the similarity left after
//! coarse registration is absorbed by the field.
//!
//! The field is zero farther than two cells outside the lattice, and smooth
//! everywhere, so it can be evaluated on any voxel grid.

use crate::cancel::CancelFlag;
use crate::pointcloud::KdTree;
use crate::registration::checks::{invalid, rms_residual, validate_inputs};
use crate::registration::gmm::{EStepMode, GaussianMixture};
use crate::registration::{
    Diagnostics, DisplacementField, Registrar, Registration, RegistrationError, Transform,
};
use nalgebra::{Point3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use serde_json::json;
use std::sync::Arc;
use std::time::Instant;

/// How the warped source is matched to the target.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum FfdCorrespondence {
    /// Nearest neighbours both ways, Tukey-biweighted.
    Nearest,
    /// Soft GMM posteriors with σ² re-estimated each round (as CPD), the
    /// shared E-step; smoother pulls than nearest neighbours.
    #[default]
    Gmm,
}

/// Multi-level B-spline FFD with its parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Ffd {
    /// Cells per axis of each level's lattice, coarse to fine (default `[4, 8]`).
    pub levels: Vec<usize>,
    /// Bending-energy weight λ (≥ 0, lattice units; default 0.001).
    pub bending_weight: f64,
    /// Correspondence model (default gmm).
    pub correspondence: FfdCorrespondence,
    /// Match source→target and target→source (nearest mode; default true):
    /// the reverse pairs keep the warped source spread over the whole target.
    pub symmetric: bool,
    /// Tukey biweight cut-off in robust standard deviations of the residual
    /// (nearest mode; default 4.685, 95 % Gaussian efficiency).
    pub tukey_c: f64,
    /// Outlier weight of the GMM (gmm mode; default 0: with an outlier term
    /// and a small σ, source points far from the target lose all weight and
    /// stop being pulled).
    pub gmm_w: f64,
    /// Correspondence/fit rounds per level (default 20).
    pub iterations_per_level: usize,
    /// A level stops when the RMS change of the displacement at the source
    /// points falls below this (mm; default 0.01).
    pub tolerance_mm: f64,
    /// Lattice margin around the source's bounding box, as a fraction of its
    /// extent on each side (default 0.1).
    pub margin: f64,
}

impl Default for Ffd {
    fn default() -> Self {
        Ffd {
            levels: vec![4, 8],
            bending_weight: 0.001,
            correspondence: FfdCorrespondence::Gmm,
            symmetric: true,
            tukey_c: 4.685,
            gmm_w: 0.0,
            iterations_per_level: 20,
            tolerance_mm: 1e-2,
            margin: 0.1,
        }
    }
}

/// Most cells per axis: 64³ cells already hold 300k control points.
const MAX_CELLS: usize = 64;
/// Conjugate-gradient limits per solve.
/// The outer loop re-solves with fresh correspondences and a warm start, so
/// each solve only has to be accurate to well below the correspondence noise.
const CG_MAX_ITERATIONS: usize = 200;
const CG_RELATIVE_TOLERANCE: f64 = 1e-4;
/// Keeps the system definite where a control point has neither data nor
/// curvature (far corners of the lattice): pulls such controls gently to 0.
const TIKHONOV: f64 = 1e-6;

impl Ffd {
    fn validate(&self) -> Result<(), RegistrationError> {
        if self.levels.is_empty() || self.levels.iter().any(|&n| n == 0 || n > MAX_CELLS) {
            return Err(invalid(
                "levels",
                "one or more cell counts per axis, each 1..=64",
            ));
        }
        if !(self.bending_weight >= 0.0 && self.bending_weight.is_finite()) {
            return Err(invalid("bending_weight", "must be finite and ≥ 0"));
        }
        if !(self.tukey_c > 0.0 && self.tukey_c.is_finite()) {
            return Err(invalid("tukey_c", "must be > 0"));
        }
        if !(0.0..1.0).contains(&self.gmm_w) {
            return Err(invalid("gmm_w", "must lie in [0, 1)"));
        }
        if self.iterations_per_level == 0 {
            return Err(invalid("iterations_per_level", "must be ≥ 1"));
        }
        if !(self.tolerance_mm >= 0.0 && self.tolerance_mm.is_finite()) {
            return Err(invalid("tolerance_mm", "must be finite and ≥ 0"));
        }
        if !(self.margin >= 0.0 && self.margin.is_finite()) {
            return Err(invalid("margin", "must be finite and ≥ 0"));
        }
        Ok(())
    }
}

/// The cubic B-spline basis weights of local coordinate `u ∈ [0, 1)` for the
/// controls `c−1, c, c+1, c+2` of cell `c`.
fn basis(u: f64) -> [f64; 4] {
    let v = 1.0 - u;
    [
        v * v * v / 6.0,
        (3.0 * u * u * u - 6.0 * u * u + 4.0) / 6.0,
        (-3.0 * u * u * u + 3.0 * u * u + 3.0 * u + 1.0) / 6.0,
        u * u * u / 6.0,
    ]
}

/// The centred cubic B-spline β(s) and its first two derivatives.
fn bspline_derivatives(s: f64) -> [f64; 3] {
    let a = s.abs();
    let sign = s.signum();
    if a >= 2.0 {
        [0.0, 0.0, 0.0]
    } else if a >= 1.0 {
        let t = 2.0 - a;
        [t * t * t / 6.0, -sign * t * t / 2.0, t]
    } else {
        [
            2.0 / 3.0 - a * a + a * a * a / 2.0,
            sign * (-2.0 * a + 1.5 * a * a),
            -2.0 + 3.0 * a,
        ]
    }
}

/// One level: a regular lattice of `(cells+3)³` control displacements.
#[derive(Debug, Clone)]
struct Lattice {
    /// World position (mm) of lattice coordinate 0 (control index 1).
    origin: Vector3<f64>,
    /// Cell edge per axis (mm).
    spacing: Vector3<f64>,
    /// Cells per axis.
    cells: usize,
    /// Control displacements (mm), x fastest; control index i ↦ lattice coordinate i − 1.
    coefficients: Vec<Vector3<f64>>,
}

impl Lattice {
    fn covering(points: &[Point3<f64>], cells: usize, margin: f64) -> Self {
        let (lo, hi) = points.iter().fold(
            (
                Vector3::repeat(f64::INFINITY),
                Vector3::repeat(f64::NEG_INFINITY),
            ),
            |(lo, hi), p| (lo.inf(&p.coords), hi.sup(&p.coords)),
        );
        let extent = hi - lo;
        // a flat cloud still needs a lattice of positive thickness
        let floor = extent.max() * 0.05 + 1e-9;
        let extent = extent.map(|e| e.max(floor));
        let lo = lo - extent * margin;
        let spacing = extent * (1.0 + 2.0 * margin) / cells as f64;
        let n = cells + 3;
        Lattice {
            origin: lo,
            spacing,
            cells,
            coefficients: vec![Vector3::zeros(); n * n * n],
        }
    }

    fn side(&self) -> usize {
        self.cells + 3
    }

    /// The ≤ 64 (control index, weight) pairs of `p`; empty far outside.
    fn stencil(&self, p: &Point3<f64>, out: &mut Vec<(usize, f64)>) {
        out.clear();
        let n = self.side() as i64;
        let mut axis = [[(0i64, 0.0f64); 4]; 3];
        for d in 0..3 {
            let t = (p[d] - self.origin[d]) / self.spacing[d];
            let c = t.floor();
            let w = basis(t - c);
            for (k, wk) in w.iter().enumerate() {
                // control index = lattice coordinate + 1
                axis[d][k] = (c as i64 - 1 + k as i64 + 1, *wk);
            }
        }
        for &(k, wz) in &axis[2] {
            if !(0..n).contains(&k) {
                continue;
            }
            for &(j, wy) in &axis[1] {
                if !(0..n).contains(&j) {
                    continue;
                }
                for &(i, wx) in &axis[0] {
                    if !(0..n).contains(&i) {
                        continue;
                    }
                    out.push(((i + n * (j + n * k)) as usize, wx * wy * wz));
                }
            }
        }
    }

    /// The 4×4×4 control block of a point inside the lattice's cells:
    /// the block's first control index and the 64 weights (x fastest).
    fn block(&self, p: &Point3<f64>) -> Option<Block> {
        let n = self.side();
        let mut corner = [0usize; 3];
        let mut axis = [[0.0; 4]; 3];
        for d in 0..3 {
            let t = (p[d] - self.origin[d]) / self.spacing[d];
            let c = t.floor().clamp(0.0, (self.cells - 1) as f64);
            // control index of coordinate c − 1 is c
            corner[d] = c as usize;
            axis[d] = basis(t - c);
        }
        if corner.iter().any(|&c| c + 3 >= n) {
            return None;
        }
        let mut weights = [0.0; 64];
        for (l, w) in weights.iter_mut().enumerate() {
            *w = axis[0][l % 4] * axis[1][(l / 4) % 4] * axis[2][l / 16];
        }
        Some(Block {
            first: corner[0] + n * (corner[1] + n * corner[2]),
            weights,
        })
    }

    fn displacement(&self, p: &Point3<f64>) -> Vector3<f64> {
        let mut st = Vec::with_capacity(64);
        self.stencil(p, &mut st);
        st.iter()
            .fold(Vector3::zeros(), |a, &(j, w)| a + self.coefficients[j] * w)
    }
}

/// A point's 64 B-spline weights on the control block starting at `first`.
#[derive(Debug, Clone, Copy)]
struct Block {
    first: usize,
    weights: [f64; 64],
}

/// Index tables of a 4×4×4 block in a lattice of `side³` controls.
struct BlockLayout {
    /// Control index of local control `l` relative to the block's first.
    delta: [usize; 64],
    /// Band offset `(dx+3) + 7(dy+3) + 49(dz+3)` between local controls `l1` and `l2`.
    band: Vec<[u16; 64]>,
}

impl BlockLayout {
    fn new(side: usize) -> Self {
        let local = |l: usize| [l % 4, (l / 4) % 4, l / 16];
        let mut delta = [0; 64];
        let mut band = vec![[0u16; 64]; 64];
        for (l1, (d, row)) in delta.iter_mut().zip(band.iter_mut()).enumerate() {
            let a = local(l1);
            *d = a[0] + side * (a[1] + side * a[2]);
            for (l2, off) in row.iter_mut().enumerate() {
                let b = local(l2);
                *off = ((b[0] + 3 - a[0]) + 7 * (b[1] + 3 - a[1]) + 49 * (b[2] + 3 - a[2])) as u16;
            }
        }
        BlockLayout { delta, band }
    }
}

/// The fitted multi-level field: the sum of its levels.
#[derive(Debug, Clone)]
pub struct FfdField {
    levels: Vec<Lattice>,
}

impl DisplacementField for FfdField {
    fn displacement(&self, p: &Point3<f64>) -> Vector3<f64> {
        self.levels
            .iter()
            .fold(Vector3::zeros(), |a, l| a + l.displacement(p))
    }

    fn describe(&self) -> serde_json::Value {
        json!({
            "kind": "bspline-ffd",
            "formula": "u(p) = sum over levels of sum_ijk B(t_x - i + 1) B(t_y - j + 1) B(t_z - k + 1) c_ijk, t = (p - origin_mm) / spacing_mm, B the centred cubic B-spline",
            "levels": self.levels.iter().map(|l| json!({
                "cells_per_axis": l.cells,
                "origin_mm": [l.origin.x, l.origin.y, l.origin.z],
                "spacing_mm": [l.spacing.x, l.spacing.y, l.spacing.z],
                "coefficients_mm": l.coefficients.iter().map(|c| [c.x, c.y, c.z]).collect::<Vec<_>>(),
            })).collect::<Vec<_>>(),
        })
    }
}

/// A dense 1-D Gram matrix over control indices.
type Gram1d = Vec<Vec<f64>>;

/// 1-D Gram matrices `∫ β^(k)(t−a) β^(k)(t−b) dt` over `[0, cells]` for
/// k = 0, 1, 2, indexed by control `a, b ∈ 0..cells+3` (coordinate a − 1).
/// Four-point Gauss–Legendre per cell is exact for these degree-≤6 products.
fn gram_1d(cells: usize) -> [Gram1d; 3] {
    let n = cells + 3;
    let nodes = [
        (
            0.5 - 0.339_981_043_584_856 / 2.0,
            0.652_145_154_862_546 / 2.0,
        ),
        (
            0.5 + 0.339_981_043_584_856 / 2.0,
            0.652_145_154_862_546 / 2.0,
        ),
        (
            0.5 - 0.861_136_311_594_053 / 2.0,
            0.347_854_845_137_454 / 2.0,
        ),
        (
            0.5 + 0.861_136_311_594_053 / 2.0,
            0.347_854_845_137_454 / 2.0,
        ),
    ];
    let mut g = [
        vec![vec![0.0; n]; n],
        vec![vec![0.0; n]; n],
        vec![vec![0.0; n]; n],
    ];
    for c in 0..cells {
        for &(x, w) in &nodes {
            let t = c as f64 + x;
            let values: Vec<[f64; 3]> = (0..n)
                .map(|a| bspline_derivatives(t - (a as f64 - 1.0)))
                .collect();
            for (k, gk) in g.iter_mut().enumerate() {
                for (row, da) in gk.iter_mut().zip(&values) {
                    for (entry, db) in row.iter_mut().zip(&values) {
                        *entry += w * da[k] * db[k];
                    }
                }
            }
        }
    }
    g
}

/// The symmetric system `A = Σ w_i b_i b_iᵀ / Σw + λH + εI` in a 7³-band
/// layout: row `a` stores its couplings to controls at offsets in [−3, 3]³.
struct BandedSystem {
    side: usize,
    values: Vec<[f64; 343]>,
}

impl BandedSystem {
    fn coords(&self, j: usize) -> [usize; 3] {
        let n = self.side;
        [j % n, (j / n) % n, j / (n * n)]
    }

    /// Bending energy (weighted) plus the Tikhonov floor.
    fn bending(side: usize, cells: usize, weight: f64) -> Self {
        let [m0, m1, m2] = gram_1d(cells);
        let n = side;
        let terms: [(&Gram1d, &Gram1d, &Gram1d, f64); 6] = [
            (&m2, &m0, &m0, 1.0),
            (&m0, &m2, &m0, 1.0),
            (&m0, &m0, &m2, 1.0),
            (&m1, &m1, &m0, 2.0),
            (&m1, &m0, &m1, 2.0),
            (&m0, &m1, &m1, 2.0),
        ];
        let mut values = vec![[0.0; 343]; n * n * n];
        for (a, row) in values.iter_mut().enumerate() {
            let ai = [a % n, (a / n) % n, a / (n * n)];
            for (off, v) in row.iter_mut().enumerate() {
                let delta = [off % 7, (off / 7) % 7, off / 49];
                let b: Vec<i64> = (0..3).map(|d| ai[d] as i64 + delta[d] as i64 - 3).collect();
                if b.iter().any(|&x| !(0..n as i64).contains(&x)) {
                    continue;
                }
                let (bx, by, bz) = (b[0] as usize, b[1] as usize, b[2] as usize);
                let h: f64 = terms
                    .iter()
                    .map(|(gx, gy, gz, c)| c * gx[ai[0]][bx] * gy[ai[1]][by] * gz[ai[2]][bz])
                    .sum();
                *v = weight * h;
            }
            row[171] += TIKHONOV; // offset (0, 0, 0)
        }
        BandedSystem { side, values }
    }

    fn add_block(&mut self, block: &Block, layout: &BlockLayout, weight: f64) {
        for (l1, w1) in block.weights.iter().enumerate() {
            let row = &mut self.values[block.first + layout.delta[l1]];
            let w1 = weight * w1;
            for (off, w2) in layout.band[l1].iter().zip(&block.weights) {
                row[*off as usize] += w1 * w2;
            }
        }
    }

    fn apply(&self, x: &[Vector3<f64>]) -> Vec<Vector3<f64>> {
        let n = self.side;
        self.values
            .par_iter()
            .enumerate()
            .map(|(a, row)| {
                let ac = self.coords(a);
                // offsets whose neighbour lies inside the lattice on each axis
                let range = |c: usize| (3usize.saturating_sub(c))..(7.min(n + 3 - c));
                let mut acc = Vector3::zeros();
                for dz in range(ac[2]) {
                    for dy in range(ac[1]) {
                        let base = (ac[1] + dy - 3) * n + (ac[2] + dz - 3) * n * n;
                        for dx in range(ac[0]) {
                            let v = row[dx + 7 * dy + 49 * dz];
                            if v != 0.0 {
                                acc += x[base + ac[0] + dx - 3] * v;
                            }
                        }
                    }
                }
                acc
            })
            .collect()
    }

    /// Jacobi-preconditioned conjugate gradients for the three coordinates at
    /// once (they share `A`), warm-started at `x`.
    fn solve(&self, rhs: &[Vector3<f64>], x: &mut [Vector3<f64>]) {
        let diag: Vec<f64> = self.values.iter().map(|r| r[171].max(1e-300)).collect();
        let ax = self.apply(x);
        let mut r: Vec<Vector3<f64>> = rhs.iter().zip(&ax).map(|(b, a)| b - a).collect();
        let mut z: Vec<Vector3<f64>> = r.iter().zip(&diag).map(|(r, d)| r / *d).collect();
        let mut p = z.clone();
        let dot = |a: &[Vector3<f64>], b: &[Vector3<f64>]| -> Vector3<f64> {
            a.iter()
                .zip(b)
                .fold(Vector3::zeros(), |s, (u, v)| s + u.component_mul(v))
        };
        let rhs_norm = dot(rhs, rhs).map(|v| v.sqrt().max(1e-300));
        let mut rz = dot(&r, &z);
        for _ in 0..CG_MAX_ITERATIONS {
            let rr = dot(&r, &r).map(f64::sqrt);
            if rr.component_div(&rhs_norm).max() < CG_RELATIVE_TOLERANCE {
                break;
            }
            let ap = self.apply(&p);
            let pap = dot(&p, &ap);
            let alpha = rz.zip_map(&pap, |a, b| if b > 0.0 { a / b } else { 0.0 });
            for ((xi, pi), (ri, api)) in x.iter_mut().zip(&p).zip(r.iter_mut().zip(&ap)) {
                *xi += pi.component_mul(&alpha);
                *ri -= api.component_mul(&alpha);
            }
            for ((zi, ri), d) in z.iter_mut().zip(&r).zip(&diag) {
                *zi = ri / *d;
            }
            let rz_new = dot(&r, &z);
            let beta = rz_new.zip_map(&rz, |a, b| if b > 0.0 { a / b } else { 0.0 });
            for (pi, zi) in p.iter_mut().zip(&z) {
                *pi = zi + pi.component_mul(&beta);
            }
            rz = rz_new;
        }
    }
}

/// Where each source point should go and how much to trust it.
struct Targets {
    position: Vec<Point3<f64>>,
    weight: Vec<f64>,
}

/// Tukey biweight of `d` for the cut-off `c·s`.
fn tukey(d: f64, cutoff: f64) -> f64 {
    if d >= cutoff {
        0.0
    } else {
        let r = d / cutoff;
        (1.0 - r * r).powi(2)
    }
}

fn robust_cutoff(distances: &[f64], c: f64, floor: f64) -> f64 {
    let mut sorted = distances.to_vec();
    sorted.sort_by(f64::total_cmp);
    let median = sorted.get(sorted.len() / 2).copied().unwrap_or(0.0);
    c * (1.4826 * median).max(floor)
}

impl Ffd {
    fn nearest_targets(
        &self,
        warped: &[Point3<f64>],
        target: &[Point3<f64>],
        target_tree: &KdTree,
        floor: f64,
    ) -> Result<Targets, RegistrationError> {
        let forward: Vec<(usize, f64)> = warped
            .par_iter()
            .map(|w| {
                let hit = target_tree.nearest(w);
                (hit.index, hit.distance_squared.sqrt())
            })
            .collect();
        let fd: Vec<f64> = forward.iter().map(|f| f.1).collect();
        let cut_f = robust_cutoff(&fd, self.tukey_c, floor);
        let mut sum = vec![Vector3::zeros(); warped.len()];
        let mut weight = vec![0.0; warped.len()];
        for (i, &(j, d)) in forward.iter().enumerate() {
            let w = tukey(d, cut_f);
            sum[i] += target[j].coords * w;
            weight[i] += w;
        }
        if self.symmetric {
            let warped_tree = KdTree::new(warped).map_err(|e| {
                RegistrationError::Numerical(format!("k-d tree over the warped source: {e}"))
            })?;
            let backward: Vec<(usize, f64)> = target
                .par_iter()
                .map(|x| {
                    let hit = warped_tree.nearest(x);
                    (hit.index, hit.distance_squared.sqrt())
                })
                .collect();
            let bd: Vec<f64> = backward.iter().map(|b| b.1).collect();
            let cut_b = robust_cutoff(&bd, self.tukey_c, floor);
            // each direction carries the same total weight whatever the sizes
            let ratio = warped.len() as f64 / target.len() as f64;
            for (n, &(i, d)) in backward.iter().enumerate() {
                let w = tukey(d, cut_b) * ratio;
                sum[i] += target[n].coords * w;
                weight[i] += w;
            }
        }
        let position = sum
            .iter()
            .zip(&weight)
            .zip(warped)
            .map(|((s, w), p)| if *w > 0.0 { Point3::from(s / *w) } else { *p })
            .collect();
        Ok(Targets { position, weight })
    }

    fn gmm_targets(
        &self,
        warped: &[Point3<f64>],
        target: &[Point3<f64>],
        sigma2: &mut f64,
        cancel: &CancelFlag,
    ) -> Result<Targets, RegistrationError> {
        let (m, n) = (warped.len() as f64, target.len() as f64);
        let c = (2.0 * std::f64::consts::PI * *sigma2).powf(1.5) * self.gmm_w / (1.0 - self.gmm_w)
            * m
            / n;
        let r = GaussianMixture {
            centres: warped,
            sigma2: *sigma2,
            weights: None,
            outlier: c,
        }
        .e_step(target, EStepMode::Truncated { epsilon: 1e-10 }, cancel)?;
        let np = r.total.max(f64::MIN_POSITIVE);
        let sx: f64 = r
            .pt1
            .iter()
            .zip(target)
            .map(|(p, x)| p * x.coords.norm_squared())
            .sum();
        let cross: f64 =
            r.px.iter()
                .zip(warped)
                .map(|(px, y)| px.dot(&y.coords))
                .sum();
        let sy: f64 =
            r.p1.iter()
                .zip(warped)
                .map(|(p, y)| p * y.coords.norm_squared())
                .sum();
        // CPD's σ² update, floored so a perfect fit stays representable
        *sigma2 = ((sx - 2.0 * cross + sy) / (3.0 * np)).max(1e-8);
        let position =
            r.px.iter()
                .zip(&r.p1)
                .zip(warped)
                .map(|((px, p), y)| {
                    if *p > 1e-12 {
                        Point3::from(px / *p)
                    } else {
                        *y
                    }
                })
                .collect();
        Ok(Targets {
            position,
            weight: r.p1,
        })
    }
}

impl Registrar for Ffd {
    fn name(&self) -> &'static str {
        "ffd"
    }

    fn check_params(&self) -> Result<(), RegistrationError> {
        self.validate()
    }

    fn register(
        &self,
        source: &[Point3<f64>],
        target: &[Point3<f64>],
        cancel: &CancelFlag,
    ) -> Result<Registration, RegistrationError> {
        let start = Instant::now();
        self.validate()?;
        validate_inputs(source, target, 4)?;
        let target_tree =
            KdTree::new(target).map_err(|e| RegistrationError::Numerical(e.to_string()))?;
        let extent = {
            let lat = Lattice::covering(source, 1, 0.0);
            lat.spacing.max()
        };
        // robust spread floor: 0.1 % of the cloud, so a perfect fit keeps weights finite
        let floor = 1e-3 * extent;
        let mut field = FfdField { levels: Vec::new() };
        let mut current: Vec<Vector3<f64>> = vec![Vector3::zeros(); source.len()];
        // GMM σ² starts at the mean squared nearest-neighbour residual, not
        // CPD's all-pairs spread: a B-spline's bending energy does not resist
        // an affine collapse onto the centroid, which the all-pairs posterior
        // of a wide σ asks for; FFD is a fine stage after coarse alignment
        let mut sigma2 = source
            .iter()
            .map(|p| target_tree.nearest(p).distance_squared)
            .sum::<f64>()
            / source.len() as f64;
        sigma2 = sigma2.max(floor * floor);
        let mut iterations = 0;
        let mut converged = true;
        for &cells in &self.levels {
            let mut lattice = Lattice::covering(source, cells, self.margin);
            let side = lattice.side();
            // source points lie inside the lattice's cells by construction
            let blocks: Vec<Block> = source
                .iter()
                .map(|p| lattice.block(p).expect("the lattice covers the source"))
                .collect();
            let layout = BlockLayout::new(side);
            let bending = BandedSystem::bending(side, cells, self.bending_weight);
            let mut level_disp = vec![Vector3::zeros(); source.len()];
            let mut level_converged = false;
            for _ in 0..self.iterations_per_level {
                if cancel.is_cancelled() {
                    return Err(RegistrationError::Cancelled);
                }
                iterations += 1;
                let warped: Vec<Point3<f64>> = source
                    .iter()
                    .zip(&current)
                    .zip(&level_disp)
                    .map(|((p, u), l)| p + u + l)
                    .collect();
                let goal = match self.correspondence {
                    FfdCorrespondence::Nearest => {
                        self.nearest_targets(&warped, target, &target_tree, floor)?
                    }
                    FfdCorrespondence::Gmm => {
                        self.gmm_targets(&warped, target, &mut sigma2, cancel)?
                    }
                };
                let total: f64 = goal.weight.iter().sum();
                if total.is_nan() || total <= 0.0 {
                    return Err(RegistrationError::Degenerate(
                        "no source point found a trusted correspondence; check the overlap".into(),
                    ));
                }
                let mut system = BandedSystem {
                    side,
                    values: bending.values.clone(),
                };
                let mut rhs = vec![Vector3::zeros(); side * side * side];
                for (i, block) in blocks.iter().enumerate() {
                    let w = goal.weight[i] / total;
                    if w == 0.0 {
                        continue;
                    }
                    system.add_block(block, &layout, w);
                    let r = goal.position[i] - source[i] - current[i];
                    for (l, b) in block.weights.iter().enumerate() {
                        rhs[block.first + layout.delta[l]] += r * (w * b);
                    }
                }
                system.solve(&rhs, &mut lattice.coefficients);
                let new_disp: Vec<Vector3<f64>> = blocks
                    .iter()
                    .map(|block| {
                        block
                            .weights
                            .iter()
                            .zip(&layout.delta)
                            .fold(Vector3::zeros(), |a, (b, d)| {
                                a + lattice.coefficients[block.first + d] * *b
                            })
                    })
                    .collect();
                let change = (new_disp
                    .iter()
                    .zip(&level_disp)
                    .map(|(a, b)| (a - b).norm_squared())
                    .sum::<f64>()
                    / source.len() as f64)
                    .sqrt();
                level_disp = new_disp;
                if change < self.tolerance_mm {
                    level_converged = true;
                    break;
                }
            }
            converged &= level_converged;
            for (u, l) in current.iter_mut().zip(&level_disp) {
                *u += l;
            }
            field.levels.push(lattice);
        }
        let transform = Transform::displacement(Arc::new(field));
        Ok(Registration {
            diagnostics: Diagnostics {
                method: self.name().to_string(),
                iterations,
                converged,
                final_sigma2: (self.correspondence == FfdCorrespondence::Gmm).then_some(sigma2),
                final_rmse_mm: Some(rms_residual(&target_tree, source, &transform)),
                elapsed_s: start.elapsed().as_secs_f64(),
                source_points: source.len(),
                target_points: target.len(),
            },
            transform,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::bcpd::synthetic::{best_affine, correspondence_rmse, deformed_pair};

    #[test]
    fn basis_is_a_partition_of_unity_matching_the_centred_spline() {
        for k in 0..=10 {
            let u = k as f64 / 10.0;
            let b = basis(u);
            assert!((b.iter().sum::<f64>() - 1.0).abs() < 1e-14);
            for (j, bj) in b.iter().enumerate() {
                // control c−1+j sits at distance u + 1 − j from the point
                let beta = bspline_derivatives(u + 1.0 - j as f64)[0];
                assert!((bj - beta).abs() < 1e-14, "u {u} j {j}");
            }
        }
    }

    #[test]
    fn spline_derivatives_match_finite_differences() {
        for k in -25..=25 {
            let s = k as f64 * 0.083 + 0.01;
            let h = 1e-5;
            let [f, d1, d2] = bspline_derivatives(s);
            let fp = bspline_derivatives(s + h)[0];
            let fm = bspline_derivatives(s - h)[0];
            assert!(((fp - fm) / (2.0 * h) - d1).abs() < 1e-6, "s {s}");
            assert!(((fp - 2.0 * f + fm) / (h * h) - d2).abs() < 1e-3, "s {s}");
        }
    }

    #[test]
    fn bending_energy_vanishes_on_affine_fields_and_matches_a_quadratic() {
        let cells = 4;
        let n = cells + 3;
        let h = BandedSystem::bending(n, cells, 1.0);
        // control values sampled from f(t) reproduce f for polynomials of degree ≤ 1;
        // for f = t_x² the spline is t_x² + 1/3 and its energy is ∫ (2)² = 4·cells³
        let field = |f: &dyn Fn(f64, f64, f64) -> f64| -> Vec<Vector3<f64>> {
            (0..n * n * n)
                .map(|j| {
                    let (i, jj, k) = (j % n, (j / n) % n, j / (n * n));
                    let v = f(i as f64 - 1.0, jj as f64 - 1.0, k as f64 - 1.0);
                    Vector3::new(v, 0.0, 0.0)
                })
                .collect()
        };
        let energy = |c: &[Vector3<f64>]| -> f64 {
            let hc = h.apply(c);
            c.iter().zip(&hc).map(|(a, b)| a.dot(b)).sum()
        };
        let affine = field(&|x, y, z| 2.0 + 0.5 * x - 1.5 * y + 0.25 * z);
        // only the Tikhonov floor remains
        let floor: f64 = TIKHONOV * affine.iter().map(|c| c.norm_squared()).sum::<f64>();
        assert!(
            (energy(&affine) - floor).abs() < 1e-9,
            "{} vs {floor}",
            energy(&affine)
        );
        let quad = field(&|x, _, _| x * x);
        let want = 4.0 * (cells * cells * cells) as f64
            + TIKHONOV * quad.iter().map(|c| c.norm_squared()).sum::<f64>();
        assert!(
            (energy(&quad) - want).abs() < 1e-6 * want,
            "{} vs {want}",
            energy(&quad)
        );
    }

    #[test]
    fn ffd_reproduces_an_affine_map_exactly_inside_the_lattice() {
        let (source, _) = deformed_pair(300, 0, 21);
        let a = nalgebra::Matrix3::new(1.02, 0.03, 0.0, -0.02, 0.98, 0.01, 0.0, 0.02, 1.03);
        let t = Vector3::new(1.0, -2.0, 0.5);
        let target: Vec<Point3<f64>> = source
            .iter()
            .map(|p| Point3::from(a * p.coords + t))
            .collect();
        let ffd = Ffd {
            levels: vec![4],
            correspondence: FfdCorrespondence::Nearest,
            symmetric: false,
            iterations_per_level: 30,
            ..Ffd::default()
        };
        let reg = ffd.register(&source, &target, &CancelFlag::new()).unwrap();
        let err = source
            .iter()
            .map(|p| (reg.transform.apply(p) - Point3::from(a * p.coords + t)).norm())
            .fold(0.0, f64::max);
        assert!(err < 0.05, "max error {err} mm");
    }

    #[test]
    fn ffd_reduces_true_correspondence_error_below_the_best_affine_fit() {
        let (source, target) = deformed_pair(800, 300, 22);
        let affine = best_affine(&source);
        let affine_err = correspondence_rmse(&source, |p| affine.transform_point(p));
        // nearest neighbours jitter more, so they want a stiffer spline
        for (correspondence, bending_weight) in [
            (FfdCorrespondence::Gmm, 0.001),
            (FfdCorrespondence::Nearest, 0.01),
        ] {
            let ffd = Ffd {
                correspondence,
                bending_weight,
                ..Ffd::default()
            };
            let reg = ffd.register(&source, &target, &CancelFlag::new()).unwrap();
            let err = correspondence_rmse(&source, |p| reg.transform.apply(p));
            eprintln!(
                "{correspondence:?}: ffd {err:.3} mm vs affine oracle {affine_err:.3} mm; {:?}",
                reg.diagnostics
            );
            assert!(
                err < affine_err,
                "{correspondence:?}: {err} vs {affine_err}"
            );
        }
    }

    #[test]
    fn ffd_field_is_zero_far_outside_and_smooth_across_cells() {
        let (source, target) = deformed_pair(400, 0, 23);
        let reg = Ffd::default()
            .register(&source, &target, &CancelFlag::new())
            .unwrap();
        let Some(Stage::Displacement(u)) = reg.transform.stages().first() else {
            panic!("ffd returns one displacement stage");
        };
        assert_eq!(
            u.displacement(&Point3::new(1e4, 0.0, 0.0)),
            Vector3::zeros()
        );
        // C² spline: tiny steps change the field by tiny amounts everywhere
        let p = source[17];
        let step = Vector3::new(1e-4, -1e-4, 1e-4);
        assert!((u.displacement(&(p + step)) - u.displacement(&p)).norm() < 1e-3);
        assert_eq!(reg.transform.apply(&p), p + u.displacement(&p));
    }

    #[test]
    fn ffd_is_deterministic_and_honours_cancellation() {
        let (source, target) = deformed_pair(300, 100, 24);
        let a = Ffd::default()
            .register(&source, &target, &CancelFlag::new())
            .unwrap();
        let b = Ffd::default()
            .register(&source, &target, &CancelFlag::new())
            .unwrap();
        for p in &source {
            assert_eq!(a.transform.apply(p), b.transform.apply(p));
        }
        let cancel = CancelFlag::new();
        cancel.cancel();
        assert_eq!(
            Ffd::default()
                .register(&source, &target, &cancel)
                .unwrap_err(),
            RegistrationError::Cancelled
        );
        assert!(matches!(
            Ffd {
                levels: vec![],
                ..Ffd::default()
            }
            .register(&source, &target, &CancelFlag::new()),
            Err(RegistrationError::InvalidParameter { name: "levels", .. })
        ));
    }

    use crate::registration::Stage;
}
