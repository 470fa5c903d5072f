//! Dice of the SPECT myocardium resampled onto the CTA grid.
//!
//! Definition: take the SPECT truth myocardium (label 1 of
//! `spect_labels.nii.gz`) and pull it onto the CTA grid by nearest neighbour (for every CTA voxel
//! centre `x`, the label of the SPECT voxel nearest `T⁻¹(x)`), once through
//! the estimated SPECT → CTA map and once through the true one; the Dice of
//! the two CTA-grid masks, `2|A ∩ B| / (|A| + |B|)`, is the figure. It scores
//! the transform where it matters for fusion (the myocardium), independent of
//! how well either study was segmented.
//!
//! Only the CTA voxels that can receive the label are resampled: the bounding
//! box, in CTA index space, of the images of the corners of every labelled
//! SPECT voxel, padded by two CTA voxels. A nearest-neighbour pull can only
//! land on a labelled SPECT voxel inside that voxel's cube, so for maps that
//! are smooth on the scale of a SPECT voxel nothing outside the box is lost.

use super::EvaluationError;
use crate::cancel::CancelFlag;
use crate::fusion::fuse::{fuse, FusionOptions};
use crate::imaging::{Geometry, Interpolation, Volume};
use crate::registration::Transform;
use nalgebra::{Point3, Vector3};

/// Dice of two sets of voxel offsets, each sorted ascending without
/// duplicates; `None` when both are empty (nothing to compare).
pub fn dice_of_sorted(a: &[usize], b: &[usize]) -> Option<f64> {
    if a.is_empty() && b.is_empty() {
        return None;
    }
    let (mut i, mut j, mut common) = (0, 0, 0usize);
    while i < a.len() && j < b.len() {
        match a[i].cmp(&b[j]) {
            std::cmp::Ordering::Less => i += 1,
            std::cmp::Ordering::Greater => j += 1,
            std::cmp::Ordering::Equal => {
                common += 1;
                i += 1;
                j += 1;
            }
        }
    }
    crate::metrics::dice(common, a.len(), b.len())
}

/// Dice of two equally long boolean masks; `None` when both are empty or the
/// lengths differ.
pub fn dice_of_masks(a: &[bool], b: &[bool]) -> Option<f64> {
    if a.len() != b.len() {
        return None;
    }
    let (mut common, mut size_a, mut size_b) = (0usize, 0usize, 0usize);
    for (&x, &y) in a.iter().zip(b) {
        common += usize::from(x && y);
        size_a += usize::from(x);
        size_b += usize::from(y);
    }
    crate::metrics::dice(common, size_a, size_b)
}

/// The sub-grid of `grid` spanning index box `lo..=hi` (same spacing and directions).
fn sub_grid(grid: &Geometry, lo: [usize; 3], hi: [usize; 3]) -> Geometry {
    let origin = grid.index_to_point(&Point3::new(lo[0] as f64, lo[1] as f64, lo[2] as f64));
    Geometry {
        dims: std::array::from_fn(|a| hi[a] - lo[a] + 1),
        spacing: grid.spacing,
        origin: [origin.x, origin.y, origin.z],
        direction: grid.direction,
    }
}

/// CTA voxels (flat offsets into `cta`, ascending) that receive `label` when
/// `spect_labels` is pulled onto `cta` through `spect_to_cta` by nearest neighbour.
///
/// # Errors
/// [`EvaluationError::Dice`] when the map cannot be inverted on the CTA grid
/// or the job is cancelled.
pub fn pulled_label_voxels(
    cta: &Geometry,
    spect_labels: &Volume<u8>,
    label: u8,
    spect_to_cta: &Transform,
    cancel: &CancelFlag,
) -> Result<Vec<usize>, EvaluationError> {
    let sg = &spect_labels.geometry;
    let [nx, ny, _] = sg.dims;
    let world_to_cta = cta.world_to_index();
    let (mut lo, mut hi) = (
        Vector3::repeat(f64::INFINITY),
        Vector3::repeat(f64::NEG_INFINITY),
    );
    let mut any = false;
    for (n, &l) in spect_labels.data.iter().enumerate() {
        if l != label {
            continue;
        }
        any = true;
        let (i, j, k) = (n % nx, (n / nx) % ny, n / (nx * ny));
        for corner in 0..8 {
            let d = |bit: usize| if corner & bit == 0 { -0.5 } else { 0.5 };
            let ijk = Point3::new(i as f64 + d(1), j as f64 + d(2), k as f64 + d(4));
            let q = world_to_cta.transform_point(&spect_to_cta.apply(&sg.index_to_point(&ijk)));
            if q.coords.iter().all(|c| c.is_finite()) {
                lo = lo.inf(&q.coords);
                hi = hi.sup(&q.coords);
            }
        }
    }
    if !any || !lo.iter().all(|c| c.is_finite()) {
        return Ok(Vec::new());
    }
    let pad = 2.0;
    let mut box_lo = [0usize; 3];
    let mut box_hi = [0usize; 3];
    for a in 0..3 {
        let top = cta.dims[a] as f64 - 1.0;
        let l = (lo[a] - pad).floor().max(0.0);
        let h = (hi[a] + pad).ceil().min(top);
        if l > h {
            return Ok(Vec::new()); // lands outside the CTA field of view
        }
        box_lo[a] = l as usize;
        box_hi[a] = h as usize;
    }
    let crop = sub_grid(cta, box_lo, box_hi);
    let mask = spect_labels.map(|&l| if l == label { 1.0f32 } else { 0.0 });
    let options = FusionOptions {
        interpolation: Interpolation::Nearest,
        fill: 0.0,
        ..FusionOptions::default()
    };
    let pulled = fuse(&mask, &crop, spect_to_cta, &options, cancel)
        .map_err(|e| EvaluationError::Dice(e.to_string()))?
        .spect_on_cta;
    let [cx, cy, _] = crop.dims;
    Ok(pulled
        .data
        .iter()
        .enumerate()
        .filter(|(_, v)| **v > 0.5)
        .map(|(n, _)| {
            let (i, j, k) = (n % cx, (n / cx) % cy, n / (cx * cy));
            cta.offset(i + box_lo[0], j + box_lo[1], k + box_lo[2])
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::imaging::resample::{resample_affine, Interpolant};
    use crate::registration::Similarity;
    use nalgebra::Matrix3;

    #[test]
    fn dice_of_known_masks() {
        // |A| = 4, |B| = 2, |A ∩ B| = 2 → 2·2/6
        assert!((dice_of_sorted(&[1, 2, 3, 4], &[3, 4]).unwrap() - 4.0 / 6.0).abs() < 1e-12);
        assert_eq!(dice_of_sorted(&[1, 2], &[1, 2]), Some(1.0));
        assert_eq!(dice_of_sorted(&[1, 2], &[5]), Some(0.0));
        assert_eq!(dice_of_sorted(&[], &[5]), Some(0.0));
        assert_eq!(dice_of_sorted(&[], &[]), None);
        let a = [true, true, false, false];
        let b = [true, false, true, false];
        assert_eq!(dice_of_masks(&a, &b), Some(0.5));
        assert_eq!(dice_of_masks(&[false], &[false]), None);
        assert_eq!(dice_of_masks(&[true], &[true, false]), None);
    }

    fn grids() -> (Geometry, Volume<u8>) {
        let cta =
            Geometry::axis_aligned([40, 40, 30], [1.0, 1.0, 1.5], [-20.0, -20.0, -20.0]).unwrap();
        let sg =
            Geometry::axis_aligned([16, 16, 16], [3.0, 3.0, 3.0], [-22.0, -22.0, -22.0]).unwrap();
        let mut labels = Volume::filled(sg.clone(), 0u8);
        for k in 5..9 {
            for j in 4..10 {
                for i in 6..11 {
                    let o = sg.offset(i, j, k);
                    labels.data[o] = 1;
                }
            }
        }
        (cta, labels)
    }

    #[test]
    fn pulled_voxels_equal_a_full_grid_nearest_resampling() {
        let (cta, labels) = grids();
        let map = Similarity::from_scaled_axis(
            Vector3::new(0.1, -0.05, 0.2),
            1.05,
            Vector3::new(2.0, -1.0, 3.0),
        );
        let t = Transform::linear(map.to_matrix());
        let got = pulled_label_voxels(&cta, &labels, 1, &t, &CancelFlag::new()).unwrap();
        // oracle: the whole CTA grid resampled, no cropping
        let f = labels.map(|&l| f32::from(l));
        let full = resample_affine(
            &Interpolant::new(&f, Interpolation::Nearest),
            &cta,
            &map.inverse().to_matrix(),
            0.0,
        );
        let expected: Vec<usize> = full
            .data
            .iter()
            .enumerate()
            .filter(|(_, v)| **v > 0.5)
            .map(|(n, _)| n)
            .collect();
        assert!(!expected.is_empty());
        assert_eq!(got, expected);
        assert_eq!(dice_of_sorted(&got, &expected), Some(1.0));
    }

    #[test]
    fn a_shift_lowers_dice_and_a_far_map_finds_nothing() {
        let (cta, labels) = grids();
        let id = Transform::identity();
        let a = pulled_label_voxels(&cta, &labels, 1, &id, &CancelFlag::new()).unwrap();
        let shifted = Transform::linear(
            Similarity {
                scale: 1.0,
                rotation: Matrix3::identity(),
                translation: Vector3::new(4.0, 0.0, 0.0),
            }
            .to_matrix(),
        );
        let b = pulled_label_voxels(&cta, &labels, 1, &shifted, &CancelFlag::new()).unwrap();
        let d = dice_of_sorted(&a, &b).unwrap();
        // 15 mm wide box moved 4 mm along x: about 11/15 overlap
        assert!(d > 0.6 && d < 0.85, "{d}");
        let far = Transform::linear(
            Similarity {
                scale: 1.0,
                rotation: Matrix3::identity(),
                translation: Vector3::new(500.0, 0.0, 0.0),
            }
            .to_matrix(),
        );
        assert!(
            pulled_label_voxels(&cta, &labels, 1, &far, &CancelFlag::new())
                .unwrap()
                .is_empty()
        );
    }
}
