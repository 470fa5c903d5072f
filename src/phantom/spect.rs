//! SPECT simulation in the short-axis frame: tracer uptake of the anatomy seen
//! through the truth transform, perfusion defects, resolution blur, Poisson
//! counts, and the SPECT LV-myocardium labels.
//!
//! Every SPECT voxel centre `q` (SPECT world) shows the tissue at
//! `T(q)` in CTA world, `T` = the SPECT→CTA truth: so the SPECT anatomy is the
//! CTA anatomy moved by `T⁻¹`.

use super::anatomy::{Anatomy, Tissue};
use super::blur::gaussian_blur;
use super::clinical::Focus;
use super::rng::{stream, Stream};
use crate::imaging::{Geometry, Volume};
use crate::registration::Transform;
use nalgebra::{Point3, Vector3};
use rand_distr::{Distribution, Poisson};
use rayon::prelude::*;

/// SPECT label values (`spect_labels.nii.gz`).
pub mod label {
    /// Background.
    pub const BACKGROUND: u8 = 0;
    /// LV myocardium.
    pub const LV_MYOCARDIUM: u8 = 1;
}

/// Sub-samples per axis for a voxel of `spacing` mm: fine enough (≤ 2.2 mm)
/// that partial volume of a 8–12 mm wall is resolved.
fn subsamples(spacing: f64) -> usize {
    (spacing / 2.2).ceil().max(1.0) as usize
}

/// Renders the SPECT counts and LV-myocardium labels on `geometry` (SPECT
/// world), pulling anatomy through `spect_to_cta`: [`expected_counts`], then
/// Poisson noise.
pub fn render(
    anatomy: &Anatomy,
    geometry: &Geometry,
    spect_to_cta: &Transform,
    seed: u64,
) -> (Volume<f32>, Volume<u8>) {
    let (mut counts, labels) = expected_counts(anatomy, geometry, spect_to_cta);
    let plane = geometry.dims[0] * geometry.dims[1];
    counts
        .data
        .par_chunks_mut(plane)
        .enumerate()
        .for_each(|(k, values)| {
            let mut rng = stream(seed, Stream::SpectNoise, k as u64);
            for v in values.iter_mut() {
                let lambda = *v as f64;
                *v = match Poisson::new(lambda) {
                    Ok(p) if lambda > 0.0 => p.sample(&mut rng) as f32,
                    _ => 0.0,
                };
            }
        });
    (counts, labels)
}

/// Fraction of each voxel of `geometry` inside `focus` (CTA world), through
/// `spect_to_cta`; sub-sampled only near the focus boundary.
fn focus_occupancy(
    focus: &Focus,
    geometry: &Geometry,
    spect_to_cta: &Transform,
    offsets: &[Vector3<f64>],
    reach: f64,
) -> Vec<f32> {
    let [nx, ny, _] = geometry.dims;
    let to_world = geometry.index_to_world();
    // the ellipsoid estimate changes by at most 2 per mm
    let margin = 2.0 * reach + 0.5;
    let mut out = vec![0.0f32; geometry.voxel_count()];
    out.par_chunks_mut(nx * ny).enumerate().for_each(|(k, o)| {
        for j in 0..ny {
            for i in 0..nx {
                let centre = to_world.transform_point(&Point3::new(i as f64, j as f64, k as f64));
                let d = focus.signed_distance(&spect_to_cta.apply(&centre));
                o[i + nx * j] = if d > margin {
                    0.0
                } else if d < -margin {
                    1.0
                } else {
                    let inside = offsets
                        .iter()
                        .filter(|off| {
                            let ijk =
                                Point3::new(i as f64 + off.x, j as f64 + off.y, k as f64 + off.z);
                            let x = spect_to_cta.apply(&to_world.transform_point(&ijk));
                            focus.signed_distance(&x) <= 0.0
                        })
                        .count();
                    (inside as f64 / offsets.len() as f64) as f32
                };
            }
        }
    });
    out
}

/// The noise-free SPECT (expected counts per voxel) and the LV-myocardium
/// labels: uptake with partial volume, resolution blur, scaled so the
/// brightest blurred myocardial voxel of the heart alone expects
/// `peak_counts`; each clinical-family focus is blurred on its own and added
/// with its peak at `peak_ratio` times that.
pub fn expected_counts(
    anatomy: &Anatomy,
    geometry: &Geometry,
    spect_to_cta: &Transform,
) -> (Volume<f32>, Volume<u8>) {
    let [nx, ny, _] = geometry.dims;
    let plane = nx * ny;
    let to_world = geometry.index_to_world();
    let uptake = anatomy.layer_uptake();
    let n = [0, 1, 2].map(|a| subsamples(geometry.spacing[a]));
    let offsets: Vec<Vector3<f64>> = (0..n[2])
        .flat_map(|c| (0..n[1]).flat_map(move |b| (0..n[0]).map(move |a| (a, b, c))))
        .map(|(a, b, c)| {
            Vector3::new(
                (a as f64 + 0.5) / n[0] as f64 - 0.5,
                (b as f64 + 0.5) / n[1] as f64 - 0.5,
                (c as f64 + 0.5) / n[2] as f64 - 0.5,
            )
        })
        .collect();
    let count = offsets.len() as f64;
    // a SPECT voxel's corners lie within this distance (CTA mm) of its centre's image
    let stretch = anatomy.spect().scale
        * (1.0 + super::GaussianRbfField::new(anatomy.spect().bumps.clone()).lipschitz_bound());
    let half_diagonal = 0.5 * geometry.spacing.iter().map(|s| s * s).sum::<f64>().sqrt();
    let reach = stretch * half_diagonal;
    let mut activity = vec![0.0f32; geometry.voxel_count()];
    let mut labels = vec![label::BACKGROUND; geometry.voxel_count()];
    activity
        .par_chunks_mut(plane)
        .zip(labels.par_chunks_mut(plane))
        .enumerate()
        .for_each(|(k, (act, labs))| {
            for j in 0..ny {
                for i in 0..nx {
                    let centre =
                        to_world.transform_point(&Point3::new(i as f64, j as f64, k as f64));
                    let x = spect_to_cta.apply(&centre);
                    if let Some(d) = anatomy.uniform_distances(&x, reach, 0.0) {
                        // one tissue fills the voxel
                        let t = d.tissue();
                        let mut a = uptake[t as usize];
                        if t == Tissue::LvMyocardium {
                            a *= anatomy.perfusion(&d.heart);
                        }
                        act[i + nx * j] = a as f32;
                        labs[i + nx * j] = if t == Tissue::LvMyocardium {
                            label::LV_MYOCARDIUM
                        } else {
                            label::BACKGROUND
                        };
                        continue;
                    }
                    let mut sum = 0.0;
                    let mut myo = 0usize;
                    for o in &offsets {
                        let ijk = Point3::new(i as f64 + o.x, j as f64 + o.y, k as f64 + o.z);
                        let x = spect_to_cta.apply(&to_world.transform_point(&ijk));
                        let d = anatomy.distances(&x);
                        let t = d.tissue();
                        let mut a = uptake[t as usize];
                        if t == Tissue::LvMyocardium {
                            a *= anatomy.perfusion(&d.heart);
                            myo += 1;
                        }
                        sum += a;
                    }
                    act[i + nx * j] = (sum / count) as f32;
                    labs[i + nx * j] = if 2 * myo >= offsets.len() {
                        label::LV_MYOCARDIUM
                    } else {
                        label::BACKGROUND
                    };
                }
            }
        });
    // the box average already blurs by a box of one voxel (variance h²/12)
    let fwhm_to_sigma = 1.0 / (8.0f64.ln() * 2.0).sqrt();
    let sigma_mm = anatomy.spect().fwhm_mm * fwhm_to_sigma;
    let sigma_voxels = [0, 1, 2].map(|a| {
        let h = geometry.spacing[a];
        (sigma_mm * sigma_mm - h * h / 12.0).max(0.0).sqrt() / h
    });
    gaussian_blur(&mut activity, geometry.dims, sigma_voxels);
    // scale so the brightest myocardial voxel expects `peak_counts` (a large
    // organ such as the liver may still come out brighter, as in clinical scans)
    let myocardial_peak = activity
        .iter()
        .zip(&labels)
        .filter(|(_, &l)| l == label::LV_MYOCARDIUM)
        .map(|(&a, _)| a)
        .fold(0.0f32, f32::max);
    let peak = if myocardial_peak > 0.0 {
        myocardial_peak
    } else {
        activity.iter().cloned().fold(0.0f32, f32::max)
    }
    .max(1e-6);
    let foci = anatomy.clinical().map_or(&[][..], |c| c.foci.as_slice());
    for focus in foci {
        let mut channel = focus_occupancy(focus, geometry, spect_to_cta, &offsets, reach);
        gaussian_blur(&mut channel, geometry.dims, sigma_voxels);
        let focus_peak = channel.iter().cloned().fold(0.0f32, f32::max);
        // a focus wholly outside the field of view adds nothing
        if focus_peak > 0.0 {
            let w = focus.peak_ratio as f32 * peak / focus_peak;
            activity
                .par_iter_mut()
                .zip(&channel)
                .for_each(|(a, &c)| *a += w * c);
        }
    }
    let scale = anatomy.spect().peak_counts as f32 / peak;
    activity.par_iter_mut().for_each(|v| *v *= scale);
    (
        Volume {
            geometry: geometry.clone(),
            data: activity,
        },
        Volume {
            geometry: geometry.clone(),
            data: labels,
        },
    )
}
