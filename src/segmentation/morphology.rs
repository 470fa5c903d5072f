//! Label clean-up after inference: keep the largest 3D connected component of each
//! class, then fill the holes it encloses.
//!
//! Foreground components use 26-connectivity and background (holes) 6-connectivity,
//! the usual pairing that keeps a closed shell closed: a 6-connected background can
//! not leak through the diagonal gaps of a 26-connected wall.

use crate::imaging::Volume;

/// Neighbour offsets of the 6-connectivity (faces).
const FACE_NEIGHBOURS: [[i64; 3]; 6] = [
    [-1, 0, 0],
    [1, 0, 0],
    [0, -1, 0],
    [0, 1, 0],
    [0, 0, -1],
    [0, 0, 1],
];

fn neighbours_26() -> Vec<[i64; 3]> {
    let mut n = Vec::with_capacity(26);
    for dz in -1..=1 {
        for dy in -1..=1 {
            for dx in -1..=1 {
                if (dx, dy, dz) != (0, 0, 0) {
                    n.push([dx, dy, dz]);
                }
            }
        }
    }
    n
}

/// Labels the connected components of `inside` (flat, `dims`, i fastest) with
/// `offsets` connectivity. Returns per-voxel component ids (0 = outside, 1.. = components)
/// and each component's voxel count (index 0 unused).
fn components(inside: &[bool], dims: [usize; 3], offsets: &[[i64; 3]]) -> (Vec<u32>, Vec<usize>) {
    let full = SubBox { lo: [0; 3], dims };
    let padded = full.padded_mask(|v| inside[v], dims);
    let (id, sizes) = padded_components(&padded, full.padded_dims(), offsets);
    (full.unpad(&id), sizes)
}

/// A box of the grid, `dims` voxels from corner `lo`.
#[derive(Debug, Clone, Copy)]
struct SubBox {
    lo: [usize; 3],
    dims: [usize; 3],
}

impl SubBox {
    /// The bounding box of the voxels equal to `label`, grown by `margin` and
    /// clamped to the grid; `None` when there is no such voxel.
    fn around(labels: &Volume<u8>, label: u8, margin: usize) -> Option<SubBox> {
        let [nx, ny, _] = labels.geometry.dims;
        let mut lo = [usize::MAX; 3];
        let mut hi = [0usize; 3];
        for (v, _) in labels.data.iter().enumerate().filter(|(_, &x)| x == label) {
            let ijk = [v % nx, (v / nx) % ny, v / (nx * ny)];
            for a in 0..3 {
                lo[a] = lo[a].min(ijk[a]);
                hi[a] = hi[a].max(ijk[a]);
            }
        }
        if lo[0] == usize::MAX {
            return None;
        }
        let dims = labels.geometry.dims;
        let mut out = SubBox { lo, dims: [0; 3] };
        for a in 0..3 {
            out.lo[a] = lo[a].saturating_sub(margin);
            out.dims[a] = (hi[a] + margin).min(dims[a] - 1) + 1 - out.lo[a];
        }
        Some(out)
    }

    fn padded_dims(&self) -> [usize; 3] {
        self.dims.map(|d| d + 2)
    }

    /// The box's voxels where `inside(grid offset)` holds, with a one-voxel
    /// frame of `false` around them, so a flood fill needs no bounds checks.
    fn padded_mask(&self, inside: impl Fn(usize) -> bool, grid: [usize; 3]) -> Vec<bool> {
        let [px, py, pz] = self.padded_dims();
        let mut mask = vec![false; px * py * pz];
        for k in 0..self.dims[2] {
            for j in 0..self.dims[1] {
                let row = self.lo[0] + grid[0] * (self.lo[1] + j + grid[1] * (self.lo[2] + k));
                let prow = 1 + px * (j + 1 + py * (k + 1));
                for i in 0..self.dims[0] {
                    mask[prow + i] = inside(row + i);
                }
            }
        }
        mask
    }

    /// Box-sized values from a padded array (the frame dropped).
    fn unpad<T: Copy>(&self, padded: &[T]) -> Vec<T> {
        let [px, py, _] = self.padded_dims();
        let mut out = Vec::with_capacity(self.dims.iter().product());
        for k in 0..self.dims[2] {
            for j in 0..self.dims[1] {
                let prow = 1 + px * (j + 1 + py * (k + 1));
                out.extend_from_slice(&padded[prow..prow + self.dims[0]]);
            }
        }
        out
    }

    /// Grid offset of box voxel `(i, j, k)`.
    fn grid_offset(&self, grid: [usize; 3], i: usize, j: usize, k: usize) -> usize {
        (self.lo[0] + i) + grid[0] * ((self.lo[1] + j) + grid[1] * (self.lo[2] + k))
    }
}

/// Components of a padded mask (its frame is `false`): flood fill over linear
/// offsets, no coordinate arithmetic per voxel.
fn padded_components(
    mask: &[bool],
    padded_dims: [usize; 3],
    offsets: &[[i64; 3]],
) -> (Vec<u32>, Vec<usize>) {
    let [px, py, _] = padded_dims;
    let steps: Vec<isize> = offsets
        .iter()
        .map(|o| (o[0] + px as i64 * (o[1] + py as i64 * o[2])) as isize)
        .collect();
    let mut id = vec![0u32; mask.len()];
    let mut sizes = vec![0usize];
    let mut stack = Vec::new();
    for start in 0..mask.len() {
        if !mask[start] || id[start] != 0 {
            continue;
        }
        let label = sizes.len() as u32;
        let mut size = 0;
        id[start] = label;
        stack.push(start);
        while let Some(v) = stack.pop() {
            size += 1;
            for &d in &steps {
                // in range: v is inside, so never on the frame
                let n = v.wrapping_add_signed(d);
                if mask[n] && id[n] == 0 {
                    id[n] = label;
                    stack.push(n);
                }
            }
        }
        sizes.push(size);
    }
    (id, sizes)
}

/// The 26-connected components of `inside` (flat, `dims`, i fastest): per-voxel
/// component ids (0 = outside, 1.. = components) and each component's voxel count
/// (index 0 unused).
pub fn label_components(inside: &[bool], dims: [usize; 3]) -> (Vec<u32>, Vec<usize>) {
    components(inside, dims, &neighbours_26())
}

/// The 6-connected (face) components of `inside`, as [`label_components`]: regions
/// that touch only along an edge or a corner stay apart.
pub fn label_face_components(inside: &[bool], dims: [usize; 3]) -> (Vec<u32>, Vec<usize>) {
    components(inside, dims, &FACE_NEIGHBOURS)
}

/// Keeps only the largest 26-connected component of voxels equal to `label`; the
/// other voxels of that label become 0. Returns the number of voxels removed.
///
/// Works inside the label's bounding box (the components cannot leave it),
/// which on a 512×512×256 CTA is a few percent of the grid.
pub fn keep_largest_component(labels: &mut Volume<u8>, label: u8) -> usize {
    let Some(sub) = SubBox::around(labels, label, 0) else {
        return 0;
    };
    let grid = labels.geometry.dims;
    let mask = sub.padded_mask(|v| labels.data[v] == label, grid);
    let (id, sizes) = padded_components(&mask, sub.padded_dims(), &neighbours_26());
    let Some(largest) = (1..sizes.len()).max_by_key(|&c| (sizes[c], std::cmp::Reverse(c))) else {
        return 0;
    };
    let id = sub.unpad(&id);
    let mut removed = 0;
    let mut box_voxel = 0;
    for k in 0..sub.dims[2] {
        for j in 0..sub.dims[1] {
            for i in 0..sub.dims[0] {
                let c = id[box_voxel] as usize;
                box_voxel += 1;
                if c != 0 && c != largest {
                    labels.data[sub.grid_offset(grid, i, j, k)] = 0;
                    removed += 1;
                }
            }
        }
    }
    removed
}

/// Fills with `label` every background (0) region that is enclosed by `label`: the
/// 6-connected components of "not `label`" that touch neither the grid border nor a
/// voxel of another class. Returns the number of voxels filled.
///
/// Works inside the label's bounding box grown by one voxel: everything outside
/// it is one open region reaching the border, so a component is enclosed exactly
/// when it stays off the grown box's faces.
pub fn fill_holes(labels: &mut Volume<u8>, label: u8) -> usize {
    let Some(sub) = SubBox::around(labels, label, 1) else {
        return 0;
    };
    let grid = labels.geometry.dims;
    let mask = sub.padded_mask(|v| labels.data[v] != label, grid);
    let (id, sizes) = padded_components(&mask, sub.padded_dims(), &FACE_NEIGHBOURS);
    let id = sub.unpad(&id);
    let [nx, ny, nz] = sub.dims;
    // a component is a hole unless it reaches the box's faces or holds another class
    let mut open = vec![false; sizes.len()];
    let mut box_voxel = 0;
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let c = id[box_voxel] as usize;
                box_voxel += 1;
                if c == 0 || open[c] {
                    continue;
                }
                let face = i == 0 || j == 0 || k == 0 || i + 1 == nx || j + 1 == ny || k + 1 == nz;
                if face || labels.data[sub.grid_offset(grid, i, j, k)] != 0 {
                    open[c] = true;
                }
            }
        }
    }
    let mut filled = 0;
    let mut box_voxel = 0;
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let c = id[box_voxel] as usize;
                box_voxel += 1;
                if c != 0 && !open[c] {
                    labels.data[sub.grid_offset(grid, i, j, k)] = label;
                    filled += 1;
                }
            }
        }
    }
    filled
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::imaging::Geometry;

    fn grid(n: usize) -> Volume<u8> {
        Volume::filled(
            Geometry::axis_aligned([n; 3], [1.0; 3], [0.0; 3]).unwrap(),
            0,
        )
    }

    fn set_box(v: &mut Volume<u8>, lo: [usize; 3], hi: [usize; 3], value: u8) {
        for k in lo[2]..hi[2] {
            for j in lo[1]..hi[1] {
                for i in lo[0]..hi[0] {
                    let o = v.geometry.offset(i, j, k);
                    v.data[o] = value;
                }
            }
        }
    }

    /// The whole-grid flood fill the cropped versions must equal.
    fn oracle_components(
        inside: &[bool],
        dims: [usize; 3],
        offsets: &[[i64; 3]],
    ) -> (Vec<u32>, Vec<usize>) {
        let [nx, ny, nz] = dims;
        let mut id = vec![0u32; inside.len()];
        let mut sizes = vec![0usize];
        for start in 0..inside.len() {
            if !inside[start] || id[start] != 0 {
                continue;
            }
            let label = sizes.len() as u32;
            sizes.push(0);
            id[start] = label;
            let mut stack = vec![start];
            while let Some(v) = stack.pop() {
                sizes[label as usize] += 1;
                let (i, j, k) = (v % nx, (v / nx) % ny, v / (nx * ny));
                for o in offsets {
                    let (a, b, c) = (i as i64 + o[0], j as i64 + o[1], k as i64 + o[2]);
                    if a < 0 || b < 0 || c < 0 || a >= nx as i64 || b >= ny as i64 || c >= nz as i64
                    {
                        continue;
                    }
                    let n = a as usize + nx * (b as usize + ny * c as usize);
                    if inside[n] && id[n] == 0 {
                        id[n] = label;
                        stack.push(n);
                    }
                }
            }
        }
        (id, sizes)
    }

    fn oracle_keep_largest(labels: &mut Volume<u8>, label: u8) {
        let inside: Vec<bool> = labels.data.iter().map(|&v| v == label).collect();
        let (id, sizes) = oracle_components(&inside, labels.geometry.dims, &neighbours_26());
        if let Some(largest) = (1..sizes.len()).max_by_key(|&c| (sizes[c], std::cmp::Reverse(c))) {
            for (v, &c) in labels.data.iter_mut().zip(&id) {
                if c != 0 && c as usize != largest {
                    *v = 0;
                }
            }
        }
    }

    fn oracle_fill_holes(labels: &mut Volume<u8>, label: u8) {
        let [nx, ny, nz] = labels.geometry.dims;
        let outside: Vec<bool> = labels.data.iter().map(|&v| v != label).collect();
        let (id, sizes) = oracle_components(&outside, labels.geometry.dims, &FACE_NEIGHBOURS);
        let mut open = vec![false; sizes.len()];
        for v in 0..labels.data.len() {
            let (i, j, k) = (v % nx, (v / nx) % ny, v / (nx * ny));
            let border = i == 0 || j == 0 || k == 0 || i + 1 == nx || j + 1 == ny || k + 1 == nz;
            if border || labels.data[v] != 0 {
                open[id[v] as usize] = true;
            }
        }
        for (v, &c) in labels.data.iter_mut().zip(&id) {
            if c != 0 && !open[c as usize] {
                *v = label;
            }
        }
    }

    /// Regression for the 30 s CTA clean-up: the bounding-box versions give
    /// exactly the whole-grid result, on random shells, blobs and holes.
    #[test]
    fn cropped_clean_up_equals_whole_grid_oracle() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for case in 0..40 {
            let g = Geometry::axis_aligned([19, 17, 15], [1.0; 3], [0.0; 3]).unwrap();
            let mut v = Volume::filled(g, 0u8);
            for _ in 0..rng.random_range(1..6) {
                let lo = [
                    rng.random_range(0..17),
                    rng.random_range(0..15),
                    rng.random_range(0..13),
                ];
                let hi = lo.map(|a| a + rng.random_range(1..9));
                let hi = [hi[0].min(19), hi[1].min(17), hi[2].min(15)];
                set_box(&mut v, lo, hi, rng.random_range(1..3));
                if rng.random_bool(0.6) {
                    // carve a cavity, sometimes reaching a face
                    let c = lo.map(|a| a + 1);
                    let d = [
                        hi[0].saturating_sub(1),
                        hi[1].saturating_sub(1),
                        hi[2].saturating_sub(1),
                    ];
                    if c.iter().zip(&d).all(|(a, b)| a < b) {
                        set_box(&mut v, c, d, 0);
                    }
                }
            }
            for voxel in v.data.iter_mut() {
                if rng.random_bool(0.03) {
                    *voxel = rng.random_range(0..3);
                }
            }
            for label in [1u8, 2] {
                let (mut a, mut b) = (v.clone(), v.clone());
                keep_largest_component(&mut a, label);
                oracle_keep_largest(&mut b, label);
                assert_eq!(a.data, b.data, "keep_largest case {case} label {label}");
                fill_holes(&mut a, label);
                oracle_fill_holes(&mut b, label);
                assert_eq!(a.data, b.data, "fill_holes case {case} label {label}");
            }
        }
    }

    #[test]
    fn largest_component_survives_and_smaller_ones_are_removed() {
        let mut v = grid(12);
        set_box(&mut v, [1, 1, 1], [5, 5, 5], 1); // 64 voxels
        set_box(&mut v, [8, 8, 8], [10, 10, 10], 1); // 8 voxels
        set_box(&mut v, [8, 1, 1], [10, 3, 3], 2); // other class untouched
        assert_eq!(keep_largest_component(&mut v, 1), 8);
        assert_eq!(v.data.iter().filter(|&&x| x == 1).count(), 64);
        assert_eq!(v.data.iter().filter(|&&x| x == 2).count(), 8);
    }

    #[test]
    fn diagonal_contact_joins_components() {
        let mut v = grid(6);
        set_box(&mut v, [1, 1, 1], [2, 2, 2], 1);
        set_box(&mut v, [2, 2, 2], [3, 3, 3], 1);
        assert_eq!(keep_largest_component(&mut v, 1), 0);
    }

    #[test]
    fn enclosed_cavity_is_filled_but_open_cavity_is_not() {
        let mut v = grid(12);
        set_box(&mut v, [2, 2, 2], [9, 9, 9], 1);
        set_box(&mut v, [4, 4, 4], [7, 7, 7], 0); // 27-voxel hole
        assert_eq!(fill_holes(&mut v, 1), 27);
        assert_eq!(*v.at(5, 5, 5), 1);

        let mut open = grid(12);
        set_box(&mut open, [2, 2, 2], [9, 9, 9], 1);
        set_box(&mut open, [4, 4, 4], [7, 7, 9], 0); // reaches the top face of the box …
        set_box(&mut open, [4, 4, 9], [7, 7, 12], 0); // … and the grid border
        assert_eq!(fill_holes(&mut open, 1), 0);
    }

    #[test]
    fn hole_holding_another_class_is_left_alone() {
        let mut v = grid(10);
        set_box(&mut v, [1, 1, 1], [9, 9, 9], 1);
        set_box(&mut v, [3, 3, 3], [7, 7, 7], 0);
        set_box(&mut v, [4, 4, 4], [5, 5, 5], 2);
        assert_eq!(fill_holes(&mut v, 1), 0);
        assert_eq!(*v.at(4, 4, 4), 2);
    }
}
