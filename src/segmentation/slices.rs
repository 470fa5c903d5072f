//! In-plane resampling between a volume's axial slices and a network's fixed-size input.
//!
//! [`AxialSlicing`] decides from the geometry (LPS direction cosines, never the index
//! order) which index axis runs along the body and how the other two are shown: the
//! CTA U-Net always sees an axial slice with the patient's left along increasing
//! columns and posterior along increasing rows, whether the study was written
//! head-first or feet-first, with a positive or negative slice step, or as a stack
//! along another index axis. For the usual head-first grid (identity direction) this
//! is the plain `(i, j)` slice at constant `k`.
//!
//! [`SliceFrame`] maps a slice to `height × width` network pixels of a fixed physical
//! size (the card's `input_spacing`, mm) around a chosen centre (the localised heart,
//! see `locate`): fixing the pixel size in mm rather than stretching the field of view
//! keeps the heart the same size in pixels whatever the reconstruction field.
//! Probabilities come back through the exact inverse map, bilinearly interpolated, so
//! the label boundary keeps sub-pixel position.

use crate::imaging::Geometry;

/// How a volume is cut into axial slices for the network (module docs).
///
/// In-plane coordinates are `(u, v)`: `u` indexes the volume axis shown along the
/// network columns, `v` the one shown along the rows, both in the volume's own index
/// order (the signs say whether the network runs with or against it).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AxialSlicing {
    /// Volume dimensions.
    pub dims: [usize; 3],
    /// Index axis across slices: the one closest to the body (S/I) axis.
    pub slice_axis: usize,
    /// Index axis along network columns: of the other two, the one closest to L/R.
    pub column_axis: usize,
    /// Index axis along network rows (the remaining one, closest to A/P).
    pub row_axis: usize,
    /// +1 when the column axis index grows towards the patient's left, else −1.
    pub column_sign: i8,
    /// +1 when the row axis index grows towards posterior, else −1.
    pub row_sign: i8,
}

impl AxialSlicing {
    /// The slicing of `geometry` (module docs).
    pub fn of(geometry: &Geometry) -> Self {
        let d = geometry.direction;
        // column c of the direction matrix is the LPS unit vector of index axis c
        let slice_axis = (0..3)
            .max_by(|&a, &b| d[a][2].abs().total_cmp(&d[b][2].abs()))
            .unwrap_or(2);
        let others: Vec<usize> = (0..3).filter(|&a| a != slice_axis).collect();
        let (column_axis, row_axis) = if d[others[0]][0].abs() >= d[others[1]][0].abs() {
            (others[0], others[1])
        } else {
            (others[1], others[0])
        };
        let sign = |v: f64| if v < 0.0 { -1 } else { 1 };
        AxialSlicing {
            dims: geometry.dims,
            slice_axis,
            column_axis,
            row_axis,
            column_sign: sign(d[column_axis][0]),
            row_sign: sign(d[row_axis][1]),
        }
    }

    /// Number of slices.
    pub fn slice_count(&self) -> usize {
        self.dims[self.slice_axis]
    }

    /// In-plane dimensions `[nu, nv]` (column axis, row axis).
    pub fn plane_dims(&self) -> [usize; 2] {
        [self.dims[self.column_axis], self.dims[self.row_axis]]
    }

    /// Voxels per slice.
    pub fn plane_len(&self) -> usize {
        self.dims[self.column_axis] * self.dims[self.row_axis]
    }

    /// Voxel index `[i, j, k]` of in-plane `(u, v)` on slice `s`.
    pub fn index_of(&self, s: usize, u: usize, v: usize) -> [usize; 3] {
        let mut ijk = [0; 3];
        ijk[self.slice_axis] = s;
        ijk[self.column_axis] = u;
        ijk[self.row_axis] = v;
        ijk
    }

    /// Fractional `(s, u, v)` of a fractional voxel index `[i, j, k]`.
    pub fn split(&self, ijk: [f64; 3]) -> (f64, f64, f64) {
        (
            ijk[self.slice_axis],
            ijk[self.column_axis],
            ijk[self.row_axis],
        )
    }

    fn strides(&self) -> [usize; 3] {
        let [nx, ny, _] = self.dims;
        let stride = [1, nx, nx * ny];
        [
            stride[self.slice_axis],
            stride[self.column_axis],
            stride[self.row_axis],
        ]
    }

    /// Copies slice `s` of `data` (the volume, `i` fastest) into `plane`
    /// (`nu × nv`, `u` fastest).
    pub fn gather<T: Copy>(&self, data: &[T], s: usize, plane: &mut [T]) {
        let [ss, su, sv] = self.strides();
        let [nu, nv] = self.plane_dims();
        for v in 0..nv {
            let row = s * ss + v * sv;
            let out = &mut plane[v * nu..(v + 1) * nu];
            if su == 1 {
                out.copy_from_slice(&data[row..row + nu]);
            } else {
                for (u, o) in out.iter_mut().enumerate() {
                    *o = data[row + u * su];
                }
            }
        }
    }

    /// Writes `plane` (`nu × nv`, `u` fastest) into slice `s` of `data`; the
    /// exact inverse of [`AxialSlicing::gather`].
    pub fn scatter<T: Copy>(&self, plane: &[T], s: usize, data: &mut [T]) {
        let [ss, su, sv] = self.strides();
        let [nu, nv] = self.plane_dims();
        for v in 0..nv {
            let row = s * ss + v * sv;
            let src = &plane[v * nu..(v + 1) * nu];
            if su == 1 {
                data[row..row + nu].copy_from_slice(src);
            } else {
                for (u, x) in src.iter().enumerate() {
                    data[row + u * su] = *x;
                }
            }
        }
    }
}

/// The affine map between a slice's in-plane indices `(u, v)` and network pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SliceFrame {
    /// Network rows (along `v`).
    pub height: usize,
    /// Network columns (along `u`).
    pub width: usize,
    /// Voxels of the volume per network column (`pixel_mm / spacing_u`).
    pub voxels_per_column: f64,
    /// Voxels of the volume per network row (`pixel_mm / spacing_v`).
    pub voxels_per_row: f64,
    /// Slice dimensions `(nu, nv)`.
    pub slice_dims: [usize; 2],
    /// Fractional `(u, v)` of the network image centre.
    pub centre: [f64; 2],
    /// Direction of `u` per column and of `v` per row (±1, from [`AxialSlicing`]).
    pub signs: [f64; 2],
}

impl SliceFrame {
    /// The frame for slices cut by `slicing` from `geometry`, fed to a network of
    /// `[height, width]` pixels of `[row_mm, column_mm]`, with the network centre
    /// at fractional in-plane index `centre` (`(u, v)`).
    pub fn new(
        geometry: &Geometry,
        slicing: &AxialSlicing,
        input_size: [usize; 2],
        input_spacing: [f64; 2],
        centre: [f64; 2],
    ) -> Self {
        SliceFrame {
            height: input_size[0],
            width: input_size[1],
            voxels_per_row: input_spacing[0] / geometry.spacing[slicing.row_axis],
            voxels_per_column: input_spacing[1] / geometry.spacing[slicing.column_axis],
            slice_dims: slicing.plane_dims(),
            centre,
            signs: [f64::from(slicing.column_sign), f64::from(slicing.row_sign)],
        }
    }

    /// [`SliceFrame::new`] centred on the slice centre.
    pub fn centred(
        geometry: &Geometry,
        slicing: &AxialSlicing,
        input_size: [usize; 2],
        input_spacing: [f64; 2],
    ) -> Self {
        let [nu, nv] = slicing.plane_dims();
        let centre = [(nu as f64 - 1.0) / 2.0, (nv as f64 - 1.0) / 2.0];
        Self::new(geometry, slicing, input_size, input_spacing, centre)
    }

    /// Fractional in-plane index `(u, v)` of network pixel `(row, column)`.
    pub fn pixel_to_index(&self, row: f64, column: f64) -> (f64, f64) {
        let u = self.centre[0]
            + self.signs[0] * (column - (self.width as f64 - 1.0) / 2.0) * self.voxels_per_column;
        let v = self.centre[1]
            + self.signs[1] * (row - (self.height as f64 - 1.0) / 2.0) * self.voxels_per_row;
        (u, v)
    }

    /// Fractional network pixel `(row, column)` of in-plane index `(u, v)`; exact
    /// inverse of [`SliceFrame::pixel_to_index`].
    pub fn index_to_pixel(&self, u: f64, v: f64) -> (f64, f64) {
        let column = self.signs[0] * (u - self.centre[0]) / self.voxels_per_column
            + (self.width as f64 - 1.0) / 2.0;
        let row = self.signs[1] * (v - self.centre[1]) / self.voxels_per_row
            + (self.height as f64 - 1.0) / 2.0;
        (row, column)
    }

    /// The in-plane index ranges `(u, v)` whose voxels the network map covers
    /// (within half a pixel of its outermost centres), clipped to the slice;
    /// voxels outside them read nothing back.
    pub fn covered(&self) -> (std::ops::Range<usize>, std::ops::Range<usize>) {
        let (u0, v0) = self.pixel_to_index(-0.5, -0.5);
        let (u1, v1) = self.pixel_to_index(self.height as f64 - 0.5, self.width as f64 - 0.5);
        let range = |a: f64, b: f64, n: usize| {
            let (lo, hi) = (a.min(b), a.max(b));
            let lo = lo.ceil().max(0.0) as usize;
            let hi = (hi.floor() + 1.0).clamp(0.0, n as f64) as usize;
            lo.min(hi)..hi
        };
        (
            range(u0, u1, self.slice_dims[0]),
            range(v0, v1, self.slice_dims[1]),
        )
    }

    /// Resamples one slice (`nu × nv`, `u` fastest, as [`AxialSlicing::gather`] writes it) onto the network grid. Where a
    /// network pixel is larger than a voxel, it is the mean of bilinear samples
    /// spread over its footprint (a box filter: no aliasing of voxel noise);
    /// samples beyond the slice (more than half a voxel out) count as `fill`.
    pub fn slice_to_network(&self, slice: &[f32], fill: f32, out: &mut [f32]) {
        let [nx, ny] = self.slice_dims;
        let per_column = self.voxels_per_column.ceil().max(1.0) as usize;
        let per_row = self.voxels_per_row.ceil().max(1.0) as usize;
        let weight = 1.0 / (per_column * per_row) as f32;
        for row in 0..self.height {
            for column in 0..self.width {
                let mut acc = 0.0;
                for sr in 0..per_row {
                    let r = row as f64 + (sr as f64 + 0.5) / per_row as f64 - 0.5;
                    for sc in 0..per_column {
                        let c = column as f64 + (sc as f64 + 0.5) / per_column as f64 - 0.5;
                        let (i, j) = self.pixel_to_index(r, c);
                        acc += bilinear(slice, nx, ny, i, j).unwrap_or(fill);
                    }
                }
                out[row * self.width + column] = acc * weight;
            }
        }
    }

    /// Reads one channel of a network-sized map (`height × width`, row-major) at
    /// in-plane index `(u, v)`, bilinearly; pixels beyond the map read `fill`.
    pub fn network_value_at(&self, map: &[f32], u: f64, v: f64, fill: f32) -> f32 {
        self.network_tap(u, v).map_or(fill, |tap| tap.sample(map))
    }

    /// The bilinear taps of in-plane index `(u, v)` on the network grid (`None`
    /// beyond the map), to read several channels at one position for the cost
    /// of one; `tap.sample(map)` equals [`Self::network_value_at`] there.
    pub fn network_tap(&self, u: f64, v: f64) -> Option<BilinearTap> {
        let (row, column) = self.index_to_pixel(u, v);
        BilinearTap::new(self.width, self.height, column, row)
    }
}

/// The four pixels and weights of one bilinear sample of an `nx × ny` image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BilinearTap {
    offsets: [usize; 4],
    fx: f32,
    fy: f32,
}

impl BilinearTap {
    /// Taps at fractional `(x, y)`; `None` more than half a pixel outside the
    /// outermost centres (the rule of [`bilinear`]).
    pub fn new(nx: usize, ny: usize, x: f64, y: f64) -> Option<BilinearTap> {
        if !(x >= -0.5 && x <= nx as f64 - 0.5 && y >= -0.5 && y <= ny as f64 - 0.5) {
            return None;
        }
        let x = x.clamp(0.0, (nx - 1) as f64);
        let y = y.clamp(0.0, (ny - 1) as f64);
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(nx - 1), (y0 + 1).min(ny - 1));
        Some(BilinearTap {
            offsets: [x0 + nx * y0, x1 + nx * y0, x0 + nx * y1, x1 + nx * y1],
            fx: (x - x0 as f64) as f32,
            fy: (y - y0 as f64) as f32,
        })
    }

    /// The interpolated value of `image` (same size as the taps were made for).
    pub fn sample(&self, image: &[f32]) -> f32 {
        let [a, b, c, d] = self.offsets.map(|o| image[o]);
        let top = a * (1.0 - self.fx) + b * self.fx;
        let bottom = c * (1.0 - self.fx) + d * self.fx;
        top * (1.0 - self.fy) + bottom * self.fy
    }
}

/// Bilinear sample of an `nx × ny` image (x fastest) at fractional `(x, y)`;
/// `None` more than half a pixel outside the outermost centres.
pub fn bilinear(image: &[f32], nx: usize, ny: usize, x: f64, y: f64) -> Option<f32> {
    BilinearTap::new(nx, ny, x, y).map(|tap| tap.sample(image))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame() -> SliceFrame {
        let g = Geometry::axis_aligned([200, 150, 3], [0.5, 0.8, 1.0], [0.0; 3]).unwrap();
        SliceFrame::centred(&g, &AxialSlicing::of(&g), [64, 48], [1.6, 2.0])
    }

    #[test]
    fn index_to_pixel_inverts_pixel_to_index() {
        let f = frame();
        let (i, j) = f.pixel_to_index(10.25, 33.5);
        let (r, c) = f.index_to_pixel(i, j);
        assert!((r - 10.25).abs() < 1e-12 && (c - 33.5).abs() < 1e-12);
        // the centre pixel sits on the slice centre
        let (ic, jc) = f.pixel_to_index(31.5, 23.5);
        assert!((ic - 99.5).abs() < 1e-12 && (jc - 74.5).abs() < 1e-12);
        // one column is 2 mm = 4 voxels of 0.5 mm
        let (i1, _) = f.pixel_to_index(0.0, 1.0);
        let (i0, _) = f.pixel_to_index(0.0, 0.0);
        assert!((i1 - i0 - 4.0).abs() < 1e-12);
    }

    #[test]
    fn voxel_noise_is_averaged_over_each_pixel_footprint() {
        // 2 mm pixels over 0.5 mm voxels: a ±1 checkerboard averages to 0
        let g = Geometry::axis_aligned([64, 64, 1], [0.5, 0.5, 1.0], [0.0; 3]).unwrap();
        let f = SliceFrame::centred(&g, &AxialSlicing::of(&g), [8, 8], [2.0, 2.0]);
        let slice: Vec<f32> = (0..64 * 64)
            .map(|v| {
                if (v % 64 + v / 64) % 2 == 0 {
                    1.0
                } else {
                    -1.0
                }
            })
            .collect();
        let mut net = vec![9.0; 64];
        f.slice_to_network(&slice, 0.0, &mut net);
        assert!(net.iter().all(|v| v.abs() < 1e-6), "{net:?}");
    }

    #[test]
    fn linear_slice_is_resampled_exactly_and_read_back_exactly() {
        let f = frame();
        let [nx, ny] = f.slice_dims;
        let slice: Vec<f32> = (0..nx * ny)
            .map(|v| (v % nx) as f32 * 0.5 + (v / nx) as f32 * 2.0)
            .collect();
        let mut net = vec![0.0; f.height * f.width];
        f.slice_to_network(&slice, -1.0, &mut net);
        for (row, column) in [(5usize, 7usize), (40, 20), (30, 10), (63, 47)] {
            let (i, j) = f.pixel_to_index(row as f64, column as f64);
            let expect = i * 0.5 + j * 2.0;
            let got = net[row * f.width + column];
            // the box average of a linear ramp is its value at the pixel centre
            let (lo_i, lo_j) = f.pixel_to_index(row as f64 - 0.5, column as f64 - 0.5);
            let (hi_i, hi_j) = f.pixel_to_index(row as f64 + 0.5, column as f64 + 0.5);
            if lo_i >= 0.0 && lo_j >= 0.0 && hi_i <= (nx - 1) as f64 && hi_j <= (ny - 1) as f64 {
                assert!((got as f64 - expect).abs() < 1e-3, "{got} vs {expect}");
            } else if i > nx as f64 + 4.0 || j > ny as f64 + 4.0 {
                assert_eq!(got, -1.0);
            }
        }
        // reading the network map back at a voxel reproduces the ramp there
        let back = f.network_value_at(&net, 100.0, 70.0, -1.0);
        assert!(
            (back as f64 - (100.0 * 0.5 + 70.0 * 2.0)).abs() < 1e-2,
            "{back}"
        );
    }

    /// A grid whose index axes are the LPS axes permuted and flipped by `axes`
    /// (`axes[c] = (lps_axis, sign)` for index axis `c`).
    fn permuted(dims: [usize; 3], axes: [(usize, f64); 3]) -> Geometry {
        let mut d = nalgebra::Matrix3::zeros();
        for (c, (a, sign)) in axes.iter().enumerate() {
            d[(*a, c)] = *sign;
        }
        Geometry::new(dims, [0.7, 0.9, 1.3], [5.0, -3.0, 40.0], d).unwrap()
    }

    #[test]
    fn head_first_identity_grid_is_sliced_along_k_with_i_along_columns() {
        let g = Geometry::axis_aligned([5, 4, 3], [1.0; 3], [0.0; 3]).unwrap();
        let s = AxialSlicing::of(&g);
        assert_eq!((s.slice_axis, s.column_axis, s.row_axis), (2, 0, 1));
        assert_eq!((s.column_sign, s.row_sign), (1, 1));
        // the centred frame of an identity grid is the original slice-centre frame
        let f = SliceFrame::centred(&g, &s, [8, 8], [1.0, 1.0]);
        let (u, v) = f.pixel_to_index(3.5, 3.5);
        assert_eq!((u, v), (2.0, 1.5));
    }

    #[test]
    fn feet_first_negative_step_and_sagittal_stacks_show_left_along_columns_posterior_along_rows() {
        // feet-first (x and z flipped), a negative z step, and a stack whose k runs L/R
        for axes in [
            [(0, -1.0), (1, 1.0), (2, -1.0)],
            [(0, 1.0), (1, 1.0), (2, -1.0)],
            [(1, -1.0), (2, 1.0), (0, -1.0)],
            [(2, 1.0), (0, -1.0), (1, 1.0)],
        ] {
            let g = permuted([6, 7, 8], axes);
            let s = AxialSlicing::of(&g);
            let f = SliceFrame::centred(&g, &s, [16, 16], [2.0, 2.0]);
            // one column to the right is towards +L, one row down towards +P, same slice
            let world = |row: f64, column: f64| {
                let (u, v) = f.pixel_to_index(row, column);
                let mut ijk = [0.0; 3];
                ijk[s.slice_axis] = 2.0;
                ijk[s.column_axis] = u;
                ijk[s.row_axis] = v;
                g.index_to_point(&nalgebra::Point3::from(ijk))
            };
            let (p, right, down) = (world(4.0, 4.0), world(4.0, 5.0), world(5.0, 4.0));
            let (dr, dd) = (right - p, down - p);
            assert!(
                (dr - nalgebra::Vector3::new(2.0, 0.0, 0.0)).norm() < 1e-9,
                "{axes:?}: {dr}"
            );
            assert!(
                (dd - nalgebra::Vector3::new(0.0, 2.0, 0.0)).norm() < 1e-9,
                "{axes:?}: {dd}"
            );
            // gather then scatter is the identity on the slice, and reads the right voxels
            let data: Vec<u32> = (0..g.voxel_count() as u32).collect();
            let mut plane = vec![0u32; s.plane_len()];
            s.gather(&data, 3, &mut plane);
            let [nu, _] = s.plane_dims();
            let [i, j, k] = s.index_of(3, 1, 2);
            assert_eq!(plane[1 + nu * 2] as usize, g.offset(i, j, k));
            let mut back = vec![0u32; data.len()];
            s.scatter(&plane, 3, &mut back);
            assert!(back
                .iter()
                .enumerate()
                .all(|(o, &x)| x == 0 || x as usize == o));
            assert_eq!(back.iter().filter(|&&x| x != 0).count(), s.plane_len());
        }
    }

    #[test]
    fn covered_ranges_are_the_voxels_within_half_a_pixel_of_the_map() {
        let g = Geometry::axis_aligned([100, 80, 1], [1.0; 3], [0.0; 3]).unwrap();
        let s = AxialSlicing::of(&g);
        // 10×10 pixels of 2 mm centred at (20, 70): u 10.0..=30.0, v 60.0..=80.0 (clipped)
        let f = SliceFrame::new(&g, &s, [10, 10], [2.0, 2.0], [20.0, 70.0]);
        let (us, vs) = f.covered();
        assert_eq!((us, vs), (10..31, 60..80));
        for u in [9.0, 10.0, 30.0, 31.0] {
            assert_eq!(
                f.network_tap(u, 65.0).is_some(),
                (10.0..=30.0).contains(&u),
                "{u}"
            );
        }
    }
}
