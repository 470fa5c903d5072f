//! Training and evaluation data: phantom cases, network-ready samples, `.npy` files.
//!
//! Training samples are cut by the very functions inference uses
//! ([`cta_network_input`], [`spect_network_input`]), so the U-Nets are trained on
//! exactly what they will see. Targets are the phantom's truth labels carried onto
//! the same network grids.

use crate::imaging::{read_nifti, ImagingError, LoadOptions, Volume};
use crate::phantom::{
    cohort_case_seed, generate, Family, PhantomConfig, PhantomError, Preset, Truth,
};
use crate::segmentation::card::InputSpec;
use crate::segmentation::cta::{cta_network_input, CTA_CLASSES, CTA_LV_LABEL};
use crate::segmentation::polar::sample_polar_stack;
use crate::segmentation::slices::{AxialSlicing, SliceFrame};
use crate::segmentation::spect::{spect_network_input, SPECT_CLASSES, SPECT_LV_LABEL};
use crate::segmentation::SegmentationError;
use nalgebra::Point3;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};

/// One study with its truth labels, as the phantom writes them.
#[derive(Debug, Clone)]
pub struct LabelledCase {
    /// Case name (folder name or `seed-N`).
    pub name: String,
    /// CTA in HU.
    pub cta: Volume<f32>,
    /// CTA truth: 0 background, 1 LV epicardial region, 2 RV region.
    pub cta_labels: Volume<u8>,
    /// SPECT counts (SAX).
    pub spect: Volume<f32>,
    /// SPECT truth: 0 background, 1 LV myocardium.
    pub spect_labels: Volume<u8>,
    /// The truth LV apex and base centre in SPECT world (from `truth.json`; `None`
    /// for a folder without one).
    pub spect_lv_truth: Option<LvTruth>,
}

/// The truth LV long axis of a SPECT study (LPS mm, SPECT world).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LvTruth {
    /// Epicardial apex.
    pub apex: Point3<f64>,
    /// Centre of the base plane.
    pub base_centre: Point3<f64>,
}

impl LvTruth {
    fn from_truth(truth: &Truth) -> Self {
        let s = &truth.landmarks.spect;
        LvTruth {
            apex: Point3::from(s.apex_mm),
            base_centre: Point3::from(s.base_centre_mm),
        }
    }
}

/// Why a case could not be read or made.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A file of a cohort case could not be read; check the folder holds the
    /// phantom's fixed file names.
    #[error("case {case}: {source}")]
    Imaging {
        /// The case folder.
        case: PathBuf,
        /// The reader's error.
        source: ImagingError,
    },
    /// A label volume holds values other than the documented labels.
    #[error("case {case}: {file} holds label value {value}, not one of 0..={max}")]
    BadLabel {
        /// The case folder.
        case: PathBuf,
        /// The label file.
        file: &'static str,
        /// The offending value.
        value: f32,
        /// Largest valid label.
        max: u8,
    },
    /// The phantom generator failed for this seed.
    #[error(transparent)]
    Phantom(#[from] PhantomError),
    /// The cohort folder could not be listed or holds no case.
    #[error("cohort {0}: no case folders with cta.nii.gz found")]
    EmptyCohort(PathBuf),
    /// Sample extraction failed (no LV found in the SPECT, …).
    #[error(transparent)]
    Segmentation(#[from] SegmentationError),
    /// Writing the sample files failed.
    #[error("writing {path}: {source}")]
    Write {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
}

fn labels_from(
    volume: Volume<f32>,
    case: &Path,
    file: &'static str,
    max: u8,
) -> Result<Volume<u8>, DatasetError> {
    if let Some(&value) = volume
        .data
        .iter()
        .find(|v| !(v.fract() == 0.0 && **v >= 0.0 && **v <= max as f32))
    {
        return Err(DatasetError::BadLabel {
            case: case.to_path_buf(),
            file,
            value,
            max,
        });
    }
    Ok(volume.map(|&v| v as u8))
}

impl LabelledCase {
    /// Reads a case folder written by `cardiofuse phantom`: `cta.nii.gz`,
    /// `cta_labels.nii.gz`, `spect.nii.gz`, `spect_labels.nii.gz`.
    ///
    /// # Errors
    /// [`DatasetError::Imaging`] or [`DatasetError::BadLabel`].
    pub fn read(dir: &Path) -> Result<Self, DatasetError> {
        let options = LoadOptions::default();
        let read = |file: &str| {
            read_nifti(&dir.join(file), &options).map_err(|source| DatasetError::Imaging {
                case: dir.to_path_buf(),
                source,
            })
        };
        Ok(LabelledCase {
            name: dir
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
            cta: read("cta.nii.gz")?,
            cta_labels: labels_from(read("cta_labels.nii.gz")?, dir, "cta_labels.nii.gz", 2)?,
            spect: read("spect.nii.gz")?,
            spect_labels: labels_from(read("spect_labels.nii.gz")?, dir, "spect_labels.nii.gz", 1)?,
            spect_lv_truth: Truth::load(&dir.join("truth.json"))
                .ok()
                .map(|t| LvTruth::from_truth(&t)),
        })
    }

    /// Generates case `index` of the cohort `cardiofuse phantom cohort --seed
    /// base_seed --family <family>` would write (same per-case seed), in memory.
    ///
    /// # Errors
    /// [`DatasetError::Phantom`].
    pub fn generate(
        family: Family,
        preset: Preset,
        base_seed: u64,
        index: u64,
    ) -> Result<Self, DatasetError> {
        let seed = cohort_case_seed(base_seed, index);
        let p = generate(&PhantomConfig::family_preset(family, preset, seed))?;
        Ok(LabelledCase {
            name: format!("case-{index:03}"),
            cta: p.cta,
            cta_labels: p.cta_labels,
            spect: p.spect,
            spect_labels: p.spect_labels,
            spect_lv_truth: Some(LvTruth::from_truth(&p.truth)),
        })
    }
}

/// The case folders of a cohort (sub-folders holding `cta.nii.gz`), sorted by name.
///
/// # Errors
/// [`DatasetError::EmptyCohort`] when there are none.
pub fn cohort_cases(cohort: &Path) -> Result<Vec<PathBuf>, DatasetError> {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(cohort)
        .map_err(|_| DatasetError::EmptyCohort(cohort.to_path_buf()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("cta.nii.gz").is_file())
        .collect();
    dirs.sort();
    if dirs.is_empty() {
        return Err(DatasetError::EmptyCohort(cohort.to_path_buf()));
    }
    Ok(dirs)
}

/// Network-ready images with their target class maps.
#[derive(Debug, Clone, PartialEq)]
pub struct Samples {
    /// Number of images.
    pub count: usize,
    /// Image height (rows).
    pub height: usize,
    /// Image width (columns).
    pub width: usize,
    /// `[count, height, width]` network inputs.
    pub images: Vec<f32>,
    /// `[count, height, width]` target class indices.
    pub targets: Vec<u8>,
}

impl Samples {
    fn empty(spec: &InputSpec) -> Self {
        Samples {
            count: 0,
            height: spec.input_size[0],
            width: spec.input_size[1],
            images: Vec::new(),
            targets: Vec::new(),
        }
    }

    /// Appends another set of the same image size.
    pub fn extend(&mut self, other: Samples) {
        debug_assert_eq!((self.height, self.width), (other.height, other.width));
        self.count += other.count;
        self.images.extend(other.images);
        self.targets.extend(other.targets);
    }
}

/// The in-plane centre `(u, v)` of the truth LV's bounding box (the point the heart
/// localiser aims the fine pass at), or the slice centre when there is no LV.
pub fn truth_heart_centre(labels: &Volume<u8>, slicing: &AxialSlicing) -> [f64; 2] {
    let (mut lo, mut hi) = ([usize::MAX; 2], [0usize; 2]);
    let [nx, ny, _] = labels.geometry.dims;
    for (o, _) in labels
        .data
        .iter()
        .enumerate()
        .filter(|(_, &l)| l == CTA_LV_LABEL)
    {
        let ijk = [o % nx, o / nx % ny, o / (nx * ny)];
        for (axis, x) in [ijk[slicing.column_axis], ijk[slicing.row_axis]]
            .into_iter()
            .enumerate()
        {
            lo[axis] = lo[axis].min(x);
            hi[axis] = hi[axis].max(x);
        }
    }
    if lo[0] == usize::MAX {
        let [nu, nv] = slicing.plane_dims();
        return [(nu as f64 - 1.0) / 2.0, (nv as f64 - 1.0) / 2.0];
    }
    [0.5 * (lo[0] + hi[0]) as f64, 0.5 * (lo[1] + hi[1]) as f64]
}

/// CTA training slices of one case: every axial slice ([`AxialSlicing`]) holding LV
/// or RV truth, and every `background_every`-th slice of the others (0: none), in a
/// window centred on the truth LV ([`truth_heart_centre`], as the localiser centres
/// it at inference). Targets are the majority truth label over each network
/// pixel's footprint.
pub fn cta_samples(case: &LabelledCase, spec: &InputSpec, background_every: usize) -> Samples {
    let geometry = &case.cta.geometry;
    let slicing = AxialSlicing::of(geometry);
    let frame = SliceFrame::new(
        geometry,
        &slicing,
        spec.input_size,
        spec.input_spacing,
        truth_heart_centre(&case.cta_labels, &slicing),
    );
    let mut samples = Samples::empty(spec);
    let mut others = 0usize;
    let mut slice = vec![0u8; slicing.plane_len()];
    for s in 0..slicing.slice_count() {
        slicing.gather(&case.cta_labels.data, s, &mut slice);
        if !slice.iter().any(|&l| l != 0) {
            others += 1;
            if background_every == 0 || !others.is_multiple_of(background_every) {
                continue;
            }
        }
        samples
            .images
            .extend(cta_network_input(&case.cta, spec, &slicing, &[(s, frame)]));
        samples
            .targets
            .extend(majority_labels(&frame, &slice, CTA_CLASSES.len()));
        samples.count += 1;
    }
    samples
}

/// The majority label of each network pixel's footprint (the same sub-samples
/// [`SliceFrame::slice_to_network`] averages), nearest voxel per sub-sample.
fn majority_labels(frame: &SliceFrame, slice: &[u8], classes: usize) -> Vec<u8> {
    let [nx, ny] = frame.slice_dims;
    let per_column = frame.voxels_per_column.ceil().max(1.0) as usize;
    let per_row = frame.voxels_per_row.ceil().max(1.0) as usize;
    let mut out = vec![0u8; frame.height * frame.width];
    let mut votes = vec![0usize; classes];
    for row in 0..frame.height {
        for column in 0..frame.width {
            votes.iter_mut().for_each(|v| *v = 0);
            for sr in 0..per_row {
                let r = row as f64 + (sr as f64 + 0.5) / per_row as f64 - 0.5;
                for sc in 0..per_column {
                    let c = column as f64 + (sc as f64 + 0.5) / per_column as f64 - 0.5;
                    let (i, j) = frame.pixel_to_index(r, c);
                    let (i, j) = (i.round(), j.round());
                    let label = if i >= 0.0 && j >= 0.0 && (i as usize) < nx && (j as usize) < ny {
                        slice[i as usize + nx * j as usize] as usize
                    } else {
                        0
                    };
                    votes[label.min(classes - 1)] += 1;
                }
            }
            let best = (0..classes)
                .max_by_key(|&c| (votes[c], std::cmp::Reverse(c)))
                .unwrap_or(0);
            out[row * frame.width + column] = best as u8;
        }
    }
    out
}

/// SPECT training images of one case: its 20 polar images, and as targets the
/// truth myocardium sampled on the same polar grid (trilinear, ≥ ½ is myocardium).
///
/// # Errors
/// As [`spect_network_input`] (no LV uptake found, incompatible spec).
pub fn spect_samples(case: &LabelledCase, spec: &InputSpec) -> Result<Samples, SegmentationError> {
    let (frame, grid, images) = spect_network_input(&case.spect, spec, "training spec")?;
    let truth = case
        .spect_labels
        .map(|&l| if l == SPECT_LV_LABEL { 1.0f32 } else { 0.0 });
    let polar = sample_polar_stack(&truth, &frame, &grid, 0.0, &|v| v);
    Ok(Samples {
        count: polar.len() / grid.image_len(),
        height: grid.rows,
        width: grid.columns,
        images,
        targets: polar.iter().map(|&p| u8::from(p >= 0.5)).collect(),
    })
}

/// The input specs of both networks, as `training/spec.json` holds them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingSpec {
    /// CTA slice U-Net.
    pub cta: InputSpec,
    /// SPECT polar U-Net.
    pub spect: InputSpec,
}

/// Checks that the specs list the classes the stages read.
///
/// # Errors
/// A sentence naming the mismatch.
pub fn check_training_spec(spec: &TrainingSpec) -> Result<(), String> {
    spec.cta.validate()?;
    spec.spect.validate()?;
    if spec.cta.classes != CTA_CLASSES || spec.spect.classes != SPECT_CLASSES {
        return Err(format!(
            "classes must be {CTA_CLASSES:?} (cta) and {SPECT_CLASSES:?} (spect)"
        ));
    }
    Ok(())
}

/// Writes a little-endian `.npy` (format 1.0) array.
///
/// # Errors
/// I/O errors as [`DatasetError::Write`].
pub fn write_npy<T: NpyElement>(
    path: &Path,
    shape: &[usize],
    data: &[T],
) -> Result<(), DatasetError> {
    let fail = |source| DatasetError::Write {
        path: path.to_path_buf(),
        source,
    };
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_text = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut header = format!(
        "{{'descr': '{}', 'fortran_order': False, 'shape': {shape_text}, }}",
        T::DESCR
    );
    // magic (6) + version (2) + length (2) + header + '\n' is a multiple of 64
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut bytes = Vec::with_capacity(10 + header.len() + data.len() * T::SIZE);
    bytes.extend_from_slice(b"\x93NUMPY\x01\x00");
    bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    for v in data {
        v.put(&mut bytes);
    }
    let mut f = std::fs::File::create(path).map_err(fail)?;
    f.write_all(&bytes).map_err(fail)?;
    Ok(())
}

/// Element types [`write_npy`] writes.
pub trait NpyElement: Copy {
    /// numpy dtype string.
    const DESCR: &'static str;
    /// Bytes per element.
    const SIZE: usize;
    /// Appends the little-endian bytes.
    fn put(&self, out: &mut Vec<u8>);
}

impl NpyElement for f32 {
    const DESCR: &'static str = "<f4";
    const SIZE: usize = 4;
    fn put(&self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
}

impl NpyElement for u8 {
    const DESCR: &'static str = "|u1";
    const SIZE: usize = 1;
    fn put(&self, out: &mut Vec<u8>) {
        out.push(*self);
    }
}

/// Writes `prefix_images.npy` and `prefix_targets.npy` in `dir`.
///
/// # Errors
/// [`DatasetError::Write`].
pub fn write_samples(dir: &Path, prefix: &str, samples: &Samples) -> Result<(), DatasetError> {
    let shape = [samples.count, samples.height, samples.width];
    write_npy(
        &dir.join(format!("{prefix}_images.npy")),
        &shape,
        &samples.images,
    )?;
    write_npy(
        &dir.join(format!("{prefix}_targets.npy")),
        &shape,
        &samples.targets,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn npy_header_is_aligned_and_describes_the_array() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.npy");
        write_npy(&p, &[2, 3], &[1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0]).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        assert_eq!(&bytes[..8], b"\x93NUMPY\x01\x00");
        let len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        assert_eq!((10 + len) % 64, 0);
        let header = std::str::from_utf8(&bytes[10..10 + len]).unwrap();
        assert!(header.contains("'descr': '<f4'") && header.contains("'shape': (2, 3)"));
        assert_eq!(bytes.len(), 10 + len + 24);
        assert_eq!(&bytes[10 + len..10 + len + 4], &1.0f32.to_le_bytes());
    }

    #[test]
    fn majority_label_of_a_footprint_wins() {
        use crate::imaging::Geometry;
        let g = Geometry::axis_aligned([8, 8, 1], [1.0; 3], [0.0; 3]).unwrap();
        // 2×2 network pixels of 4 mm over an 8×8 slice of 1 mm voxels
        let frame = SliceFrame::centred(&g, &AxialSlicing::of(&g), [2, 2], [4.0, 4.0]);
        let mut slice = vec![0u8; 64];
        for j in 0..4 {
            for i in 0..4 {
                // 10 of the 16 voxels of the top-left pixel are class 1
                if i + j < 4 || (i == 3 && j == 1) {
                    slice[i + 8 * j] = 1;
                }
            }
        }
        slice[7 + 8 * 7] = 2; // one voxel of class 2 in the bottom-right pixel
        let m = majority_labels(&frame, &slice, 3);
        assert_eq!(m, vec![1, 0, 0, 0]);
    }
}
