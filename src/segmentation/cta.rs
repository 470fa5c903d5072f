//! CTA: slice-wise U-Net segmentation of the LV and RV epicardial regions.
//!
//! The volume is cut into axial slices by its LPS geometry ([`AxialSlicing`]: the
//! index axis closest to S/I, shown with the patient's left along columns and
//! posterior along rows, whatever the patient position or slice order). The heart
//! localiser ([`locate_heart`]) runs the network coarsely over the whole field of
//! view; then every slice through the heart is normalised (the card's HU window),
//! resampled in-plane to the network grid around the heart ([`SliceFrame`]), batched
//! through the model, and its class probabilities are read back on the original
//! voxels through the exact inverse map. Labels are the arg-max; each class then
//! keeps its largest 3D component and has its holes filled.

use super::card::{InputSpec, ModelCard};
use super::locate::{locate_heart, HeartLocation, LocatorParams};
use super::morphology::{fill_holes, keep_largest_component};
use super::runtime::{ModelVersion, Models};
use super::slices::{AxialSlicing, SliceFrame};
use super::surface::{downsample_uniform, surface_points};
use super::{SegmentOptions, SegmentationError};
use crate::imaging::Volume;
use nalgebra::Point3;
use rayon::prelude::*;

/// Label of the LV epicardial region (myocardium + cavity) in `cta_labels.nii.gz`.
pub const CTA_LV_LABEL: u8 = 1;
/// Label of the RV epicardial region in `cta_labels.nii.gz`.
pub const CTA_RV_LABEL: u8 = 2;
/// Class names a CTA model card must list, in label order (index = label value).
pub const CTA_CLASSES: [&str; 3] = ["background", "lv_epicardial_region", "rv_epicardial_region"];

/// What CTA segmentation produces.
#[derive(Debug, Clone)]
pub struct CtaSegmentation {
    /// Labels on the CTA grid: 0 background, 1 LV epicardial region, 2 RV region.
    pub labels: Volume<u8>,
    /// LV epicardial surface, LPS mm, uniformly downsampled.
    pub lv_surface: Vec<Point3<f64>>,
    /// RV epicardial surface, LPS mm, uniformly downsampled.
    pub rv_surface: Vec<Point3<f64>>,
    /// The model that produced it.
    pub model: ModelVersion,
}

/// Checks that a CTA card lists exactly the CTA classes, in label order.
///
/// # Errors
/// [`SegmentationError::IncompatibleModel`].
pub fn check_cta_card(card: &ModelCard) -> Result<(), SegmentationError> {
    if card.input.classes != CTA_CLASSES {
        return Err(SegmentationError::IncompatibleModel {
            model: card.name.clone(),
            reason: format!(
                "classes {:?}, expected {:?}",
                card.input.classes, CTA_CLASSES
            ),
        });
    }
    Ok(())
}

/// The network input for `(slice, frame)` items of `volume` (slices cut by
/// `slicing`): `[items.len(), H, W]`, normalised and resampled exactly as at
/// inference (also used to export training data, so training and inference cannot
/// drift apart). Voxels that are not finite, and the area beyond the field of
/// view, read as the bottom of the window.
pub fn cta_network_input(
    volume: &Volume<f32>,
    spec: &InputSpec,
    slicing: &AxialSlicing,
    items: &[(usize, SliceFrame)],
) -> Vec<f32> {
    let plane = spec.input_size[0] * spec.input_size[1];
    let low = spec.normalisation.apply(f32::NEG_INFINITY, 1.0);
    let mut out = vec![0.0f32; items.len() * plane];
    out.par_chunks_mut(plane)
        .zip(items.par_iter())
        .for_each(|(dst, (s, frame))| {
            let mut src = vec![0.0f32; slicing.plane_len()];
            slicing.gather(&volume.data, *s, &mut src);
            for v in src.iter_mut() {
                *v = if v.is_finite() {
                    spec.normalisation.apply(*v, 1.0)
                } else {
                    low
                };
            }
            frame.slice_to_network(&src, low, dst);
        });
    out
}

/// Reads per-class probabilities (`[C, H, W]` of one slice) back onto the slice's
/// voxels and writes the arg-max label of each voxel into `labels` (`nu × nv`,
/// `u` fastest); voxels the network map does not cover are background.
fn probabilities_to_labels(frame: &SliceFrame, classes: usize, probs: &[f32], labels: &mut [u8]) {
    let [nu, _] = frame.slice_dims;
    let plane = frame.height * frame.width;
    labels.fill(0);
    let (us, vs) = frame.covered();
    for v in vs {
        for u in us.clone() {
            let Some(tap) = frame.network_tap(u as f64, v as f64) else {
                continue;
            };
            let mut best = (0usize, f32::NEG_INFINITY);
            for c in 0..classes {
                let p = tap.sample(&probs[c * plane..(c + 1) * plane]);
                if p > best.1 {
                    best = (c, p);
                }
            }
            labels[u + nu * v] = best.0 as u8;
        }
    }
}

/// CTA labels after inference and clean-up, before the surfaces are extracted.
#[derive(Debug, Clone)]
pub struct CtaLabels {
    /// Labels on the CTA grid: 0 background, 1 LV epicardial region, 2 RV region;
    /// each class reduced to its largest component with its holes filled.
    pub labels: Volume<u8>,
    /// Where the localiser put the heart (the fine pass's window and slices).
    pub location: HeartLocation,
    /// The model that produced them.
    pub model: ModelVersion,
}

/// Segments the LV and RV epicardial regions of a CTA volume (HU) and extracts their
/// surfaces: [`segment_cta_labels`] then [`cta_surfaces`].
///
/// # Errors
/// As those two functions.
pub fn segment_cta(
    volume: &Volume<f32>,
    models: &mut Models,
    options: &SegmentOptions,
) -> Result<CtaSegmentation, SegmentationError> {
    cta_surfaces(segment_cta_labels(volume, models, options)?, options)
}

/// The heart localiser's coarse pass ([`locate_heart`]), then the CTA U-Net on the
/// window around the heart, slice by slice over the heart's slices, the
/// probabilities read back onto every voxel, then per class the largest 3D
/// component with its holes filled. Slices follow the LPS geometry
/// ([`AxialSlicing`]), not the index order.
///
/// # Errors
/// [`SegmentationError::IncompatibleModel`] for a card with other classes,
/// [`SegmentationError::Runtime`] when inference fails,
/// [`SegmentationError::NotFound`] when the localiser finds no heart or a
/// structure is absent, [`SegmentationError::Cancelled`].
pub fn segment_cta_labels(
    volume: &Volume<f32>,
    models: &mut Models,
    options: &SegmentOptions,
) -> Result<CtaLabels, SegmentationError> {
    segment_cta_labels_with(volume, models, options, &LocatorParams::default())
}

/// [`segment_cta_labels`] with explicit localiser settings.
///
/// # Errors
/// As [`segment_cta_labels`].
pub fn segment_cta_labels_with(
    volume: &Volume<f32>,
    models: &mut Models,
    options: &SegmentOptions,
    locator: &LocatorParams,
) -> Result<CtaLabels, SegmentationError> {
    let model = &mut models.cta;
    check_cta_card(model.card())?;
    let card = model.card().clone();
    let spec = &card.input;
    let geometry = &volume.geometry;
    let slicing = AxialSlicing::of(geometry);
    let classes = spec.classes.len();
    let batch = models.batch_size;
    let inputs = |items: &[(usize, SliceFrame)]| cta_network_input(volume, spec, &slicing, items);
    let mut network = |n: usize, images: &[f32]| -> Result<Vec<f32>, SegmentationError> {
        Ok(model.probabilities(n, images)?)
    };
    let location = locate_heart(
        geometry,
        &slicing,
        spec.input_size,
        spec.input_spacing,
        classes,
        locator,
        batch,
        &options.cancel,
        &inputs,
        &mut network,
    )?;
    let mut location = location;
    let mut fine = |location: &HeartLocation| -> Result<Volume<u8>, SegmentationError> {
        let frame = SliceFrame::new(
            geometry,
            &slicing,
            spec.input_size,
            spec.input_spacing,
            location.centre_uv,
        );
        let plane = frame.height * frame.width;
        let slice_len = slicing.plane_len();
        let mut labels = Volume::filled(geometry.clone(), 0u8);
        let slices: Vec<usize> = location.slices.clone().collect();
        let mut planes = vec![0u8; batch * slice_len];
        for chunk in slices.chunks(batch) {
            if options.cancel.is_cancelled() {
                return Err(SegmentationError::Cancelled);
            }
            let items: Vec<(usize, SliceFrame)> = chunk.iter().map(|&s| (s, frame)).collect();
            let probs = network(items.len(), &inputs(&items))?;
            planes[..chunk.len() * slice_len]
                .par_chunks_mut(slice_len)
                .zip(probs.par_chunks(classes * plane))
                .for_each(|(slice_labels, slice_probs)| {
                    probabilities_to_labels(&frame, classes, slice_probs, slice_labels)
                });
            for (n, &s) in chunk.iter().enumerate() {
                slicing.scatter(
                    &planes[n * slice_len..(n + 1) * slice_len],
                    s,
                    &mut labels.data,
                );
            }
        }
        // LV first, then RV: the RV clean-up never touches LV voxels, so the LV
        // surface does not depend on it
        for label in [CTA_LV_LABEL, CTA_RV_LABEL] {
            keep_largest_component(&mut labels, label);
            fill_holes(&mut labels, label);
        }
        Ok(labels)
    };
    let mut labels = fine(&location)?;
    // the coarse pass sees the heart at a few slices and 3 mm cells; when the labels
    // run into the window's side or the end of the slice range inside the field,
    // the window was off: centre it on what was found and segment once more
    if let Some(refined) = refit_window(&labels, &slicing, spec, &location) {
        location = refined;
        labels = fine(&location)?;
    }
    Ok(CtaLabels {
        labels,
        location,
        model: models.cta.version(),
    })
}

/// The location to segment again when the LV or RV labels reach the side of the
/// fine pass's window or the first/last slice of its range where the field goes
/// on: the window centred on the LV labels' in-plane bounding box, the range grown
/// by a quarter of the window on each side the labels reach. `None` when the labels
/// lie inside (or nothing moved).
fn refit_window(
    labels: &Volume<u8>,
    slicing: &AxialSlicing,
    spec: &InputSpec,
    location: &HeartLocation,
) -> Option<HeartLocation> {
    let geometry = &labels.geometry;
    let frame = SliceFrame::new(
        geometry,
        slicing,
        spec.input_size,
        spec.input_spacing,
        location.centre_uv,
    );
    let [nx, ny, _] = geometry.dims;
    // in-plane (u, v) and slice bounds of all labels, and of the LV
    let (mut lo, mut hi) = ([usize::MAX; 3], [0usize; 3]);
    let (mut lv_lo, mut lv_hi) = ([usize::MAX; 2], [0usize; 2]);
    for (o, &l) in labels.data.iter().enumerate() {
        if l == 0 {
            continue;
        }
        let ijk = [o % nx, o / nx % ny, o / (nx * ny)];
        let suv = [
            ijk[slicing.slice_axis],
            ijk[slicing.column_axis],
            ijk[slicing.row_axis],
        ];
        for a in 0..3 {
            lo[a] = lo[a].min(suv[a]);
            hi[a] = hi[a].max(suv[a]);
        }
        if l == CTA_LV_LABEL {
            for a in 0..2 {
                lv_lo[a] = lv_lo[a].min(suv[a + 1]);
                lv_hi[a] = lv_hi[a].max(suv[a + 1]);
            }
        }
    }
    if lv_lo[0] == usize::MAX {
        return None;
    }
    let (us, vs) = frame.covered();
    let [nu, nv] = slicing.plane_dims();
    let ns = slicing.slice_count();
    let cut_in_plane = (lo[1] == us.start && us.start > 0)
        || (hi[1] + 1 == us.end && us.end < nu)
        || (lo[2] == vs.start && vs.start > 0)
        || (hi[2] + 1 == vs.end && vs.end < nv);
    let range = &location.slices;
    let grow = ((0.25 * spec.input_size[0] as f64 * spec.input_spacing[0])
        / geometry.spacing[slicing.slice_axis])
        .ceil() as usize;
    let start = if lo[0] == range.start && range.start > 0 {
        range.start.saturating_sub(grow)
    } else {
        range.start
    };
    let end = if hi[0] + 1 == range.end && range.end < ns {
        (range.end + grow).min(ns)
    } else {
        range.end
    };
    let centre = if cut_in_plane {
        [
            0.5 * (lv_lo[0] + lv_hi[0]) as f64,
            0.5 * (lv_lo[1] + lv_hi[1]) as f64,
        ]
    } else {
        location.centre_uv
    };
    let moved = (centre[0] - location.centre_uv[0]).abs() >= 1.0
        || (centre[1] - location.centre_uv[1]).abs() >= 1.0;
    if !moved && start == range.start && end == range.end {
        return None;
    }
    let mut ijk = [0.0; 3];
    ijk[slicing.slice_axis] = 0.5 * (start + end - 1) as f64;
    ijk[slicing.column_axis] = centre[0];
    ijk[slicing.row_axis] = centre[1];
    let c = geometry.index_to_point(&nalgebra::Point3::from(ijk));
    Some(HeartLocation {
        centre_uv: centre,
        centre_mm: [c.x, c.y, c.z],
        slices: start..end,
        refitted: true,
        ..location.clone()
    })
}

/// The LV and RV epicardial surfaces of cleaned CTA labels, LPS mm, uniformly
/// downsampled to `options.surface.target_points`.
///
/// # Errors
/// [`SegmentationError::NotFound`] when a class has no surface (absent from the
/// labels); [`SegmentationError::Cancelled`].
pub fn cta_surfaces(
    labels: CtaLabels,
    options: &SegmentOptions,
) -> Result<CtaSegmentation, SegmentationError> {
    let mut surfaces = Vec::new();
    for (label, name) in [
        (CTA_LV_LABEL, "LV epicardial region"),
        (CTA_RV_LABEL, "RV epicardial region"),
    ] {
        if options.cancel.is_cancelled() {
            return Err(SegmentationError::Cancelled);
        }
        let pts = surface_points(&labels.labels, label, options.surface.smoothing_voxels);
        if pts.is_empty() {
            return Err(SegmentationError::NotFound {
                structure: name.into(),
            });
        }
        surfaces.push(downsample_uniform(&pts, options.surface.target_points));
    }
    let rv_surface = surfaces.pop().unwrap_or_default();
    let lv_surface = surfaces.pop().unwrap_or_default();
    Ok(CtaSegmentation {
        labels: labels.labels,
        lv_surface,
        rv_surface,
        model: labels.model,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::imaging::Geometry;
    use crate::segmentation::card::{InputSpec, Normalisation};

    fn card() -> ModelCard {
        ModelCard {
            name: "cta".into(),
            version: "1".into(),
            file: "m.onnx".into(),
            sha256: "0".repeat(64),
            input: InputSpec {
                input_size: [32, 32],
                input_spacing: [2.0, 2.0],
                normalisation: Normalisation::Window {
                    low: -200.0,
                    high: 600.0,
                },
                classes: CTA_CLASSES.iter().map(|s| s.to_string()).collect(),
            },
            details: Default::default(),
        }
    }

    #[test]
    fn network_input_is_the_windowed_slice_resampled_around_its_centre() {
        let g = Geometry::axis_aligned([64, 64, 2], [1.0; 3], [0.0; 3]).unwrap();
        let mut v = Volume::filled(g.clone(), -1000.0f32);
        // a bright square of 600 HU in the middle of slice 1
        for j in 24..40 {
            for i in 24..40 {
                let o = g.offset(i, j, 1);
                v.data[o] = 600.0;
            }
        }
        v.data[0] = f32::NAN;
        let spec = card().input;
        let slicing = AxialSlicing::of(&g);
        let frame = SliceFrame::centred(&g, &slicing, spec.input_size, spec.input_spacing);
        let x = cta_network_input(&v, &spec, &slicing, &[(0, frame), (1, frame)]);
        assert_eq!(x.len(), 2 * 32 * 32);
        assert!(
            x[..1024].iter().all(|&p| p == 0.0),
            "slice 0 is air → 0, NaN too"
        );
        assert_eq!(x[1024 + 16 * 32 + 16], 1.0);
        assert_eq!(x[1024], 0.0);
    }

    #[test]
    fn probabilities_come_back_as_the_argmax_on_the_voxels() {
        let g = Geometry::axis_aligned([64, 64, 1], [1.0; 3], [0.0; 3]).unwrap();
        let frame = SliceFrame::centred(&g, &AxialSlicing::of(&g), [32, 32], [2.0, 2.0]);
        // class 1 wins in the left half of the network image, class 2 in the right
        let plane = 32 * 32;
        let mut probs = vec![0.0f32; 3 * plane];
        for r in 0..32 {
            for c in 0..32 {
                let p = r * 32 + c;
                if c < 16 {
                    probs[plane + p] = 0.9;
                } else {
                    probs[2 * plane + p] = 0.9;
                }
                probs[p] = 0.1;
            }
        }
        let mut labels = vec![0u8; 64 * 64];
        probabilities_to_labels(&frame, 3, &probs, &mut labels);
        // column 15.5 of the network = i 31.5: the boundary falls between i = 31 and 32
        assert_eq!(labels[31 + 64 * 10], 1);
        assert_eq!(labels[32 + 64 * 10], 2);
        assert_eq!(labels[0], 1);
    }

    #[test]
    fn voxels_beyond_an_off_centre_window_are_background() {
        let g = Geometry::axis_aligned([100, 100, 1], [1.0; 3], [0.0; 3]).unwrap();
        // 32 × 2 mm window centred at (20, 75): covers i −12..=52, j 43..=107 (clipped)
        let frame = SliceFrame::new(
            &g,
            &AxialSlicing::of(&g),
            [32, 32],
            [2.0, 2.0],
            [20.0, 75.0],
        );
        let probs: Vec<f32> = (0..3 * 32 * 32)
            .map(|p| if p / 1024 == 1 { 0.8 } else { 0.1 })
            .collect();
        let mut labels = vec![7u8; 100 * 100];
        probabilities_to_labels(&frame, 3, &probs, &mut labels);
        for (o, &l) in labels.iter().enumerate() {
            let (i, j) = (o % 100, o / 100);
            let inside = i <= 52 && (43..=107).contains(&j);
            assert_eq!(l, u8::from(inside), "({i}, {j})");
        }
    }

    #[test]
    fn card_with_other_classes_is_refused() {
        let mut c = card();
        c.input.classes.pop();
        assert!(matches!(
            check_cta_card(&c),
            Err(SegmentationError::IncompatibleModel { .. })
        ));
    }
}
