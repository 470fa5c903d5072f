//! In-plane resampling between a volume's slices and a network's fixed-size input.
//!
//! The CTA U-Net sees axial slices (constant `k`) resampled to `height × width`
//! pixels of a fixed physical size (the card's `input_spacing`, mm), centred on the
//! slice centre; row = `j`, column = `i`. Fixing the pixel size in mm rather than
//! stretching the field of view keeps the heart the same size in pixels whatever the
//! scanner's reconstruction field. Probabilities come back through the exact inverse
//! map, bilinearly interpolated, so the label boundary keeps sub-pixel position.

use crate::imaging::Geometry;

/// The affine map between a slice's in-plane voxel indices and network pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SliceFrame {
    /// Network rows (along `j`).
    pub height: usize,
    /// Network columns (along `i`).
    pub width: usize,
    /// Voxels of the volume per network column (`pixel_mm / spacing_i`).
    pub voxels_per_column: f64,
    /// Voxels of the volume per network row (`pixel_mm / spacing_j`).
    pub voxels_per_row: f64,
    /// Slice dimensions `(nx, ny)`.
    pub slice_dims: [usize; 2],
}

impl SliceFrame {
    /// The frame for slices of `geometry` fed to a network of `[height, width]` pixels
    /// of `[row_mm, column_mm]`.
    pub fn new(geometry: &Geometry, input_size: [usize; 2], input_spacing: [f64; 2]) -> Self {
        SliceFrame {
            height: input_size[0],
            width: input_size[1],
            voxels_per_row: input_spacing[0] / geometry.spacing[1],
            voxels_per_column: input_spacing[1] / geometry.spacing[0],
            slice_dims: [geometry.dims[0], geometry.dims[1]],
        }
    }

    /// Fractional in-plane index `(i, j)` of network pixel `(row, column)`.
    pub fn pixel_to_index(&self, row: f64, column: f64) -> (f64, f64) {
        let ci = (self.slice_dims[0] as f64 - 1.0) / 2.0;
        let cj = (self.slice_dims[1] as f64 - 1.0) / 2.0;
        let i = ci + (column - (self.width as f64 - 1.0) / 2.0) * self.voxels_per_column;
        let j = cj + (row - (self.height as f64 - 1.0) / 2.0) * self.voxels_per_row;
        (i, j)
    }

    /// Fractional network pixel `(row, column)` of in-plane index `(i, j)`; exact
    /// inverse of [`SliceFrame::pixel_to_index`].
    pub fn index_to_pixel(&self, i: f64, j: f64) -> (f64, f64) {
        let ci = (self.slice_dims[0] as f64 - 1.0) / 2.0;
        let cj = (self.slice_dims[1] as f64 - 1.0) / 2.0;
        let column = (i - ci) / self.voxels_per_column + (self.width as f64 - 1.0) / 2.0;
        let row = (j - cj) / self.voxels_per_row + (self.height as f64 - 1.0) / 2.0;
        (row, column)
    }

    /// Resamples one slice (`nx × ny`, i fastest) onto the network grid. Where a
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
    /// in-plane index `(i, j)`, bilinearly; pixels beyond the map read `fill`.
    pub fn network_value_at(&self, map: &[f32], i: f64, j: f64, fill: f32) -> f32 {
        self.network_tap(i, j).map_or(fill, |tap| tap.sample(map))
    }

    /// The bilinear taps of in-plane index `(i, j)` on the network grid (`None`
    /// beyond the map), to read several channels at one position for the cost
    /// of one; `tap.sample(map)` equals [`Self::network_value_at`] there.
    pub fn network_tap(&self, i: f64, j: f64) -> Option<BilinearTap> {
        let (row, column) = self.index_to_pixel(i, j);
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
        SliceFrame::new(&g, [64, 48], [1.6, 2.0])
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
        let f = SliceFrame::new(&g, [8, 8], [2.0, 2.0]);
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
}
