//! What to generate: the seed and the two image grids.

use serde::{Deserialize, Serialize};

/// Named grid sizes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    /// CTA 512×512×256 at 0.4×0.4×0.5 mm; SPECT 64³ at 6.4 mm (clinical sizes).
    #[default]
    Standard,
    /// CTA 128×128×96 at 1.6×1.6×2.0 mm; SPECT 64³ at 3.2 mm (fast, for tests).
    Small,
}

/// Which generator draws the patient and how it is imaged.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Family {
    /// The original generator: axis-aligned short-axis SPECT, centred heart,
    /// spheroid LV, no hot extracardiac focus. Bit-for-bit stable per seed.
    #[default]
    Basic,
    /// Clinical variety ([`super::clinical`]): oblique short-axis or transaxial
    /// SPECT, hot liver/stomach/bowel foci, adult LV sizes, CTA fields of view,
    /// slice orders and patient positions as scanners write them.
    Clinical,
}

impl Family {
    /// Name as written on the command line and in truth.json / cohort.json.
    pub fn name(self) -> &'static str {
        match self {
            Family::Basic => "basic",
            Family::Clinical => "clinical",
        }
    }

    /// Version of the family's generator: a case is its family, this version
    /// and its seed. The basic family is frozen at 1 (byte-identical per seed,
    /// tests/phantom_basic_unchanged.rs); the clinical one is
    /// [`super::clinical::GENERATOR_VERSION`].
    pub fn generator_version(self) -> u32 {
        match self {
            Family::Basic => 1,
            Family::Clinical => super::clinical::GENERATOR_VERSION,
        }
    }

    /// `true` for [`Family::Basic`] (its truth.json omits the field, as before).
    pub fn is_basic(&self) -> bool {
        *self == Family::Basic
    }
}

/// A voxel grid request: dimensions and spacing (mm) along i, j, k.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GridSpec {
    /// Voxels along i, j, k.
    pub dims: [usize; 3],
    /// Spacing along i, j, k (mm).
    pub spacing: [f64; 3],
}

impl GridSpec {
    /// Field of view along each axis (mm).
    pub fn extent(&self) -> [f64; 3] {
        [
            self.dims[0] as f64 * self.spacing[0],
            self.dims[1] as f64 * self.spacing[1],
            self.dims[2] as f64 * self.spacing[2],
        ]
    }
}

/// Everything [`super::generate`] needs. The seed decides the patient; the
/// rest decides how it is imaged and sampled.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PhantomConfig {
    /// Decides anatomy, transform, defects and noise; same seed, same study.
    pub seed: u64,
    /// Preset the grids came from (recorded in truth.json).
    pub preset: Preset,
    /// Generator family. Absent in truth.json means [`Family::Basic`].
    #[serde(default, skip_serializing_if = "Family::is_basic")]
    pub family: Family,
    /// CTA grid (axis-aligned LPS, axial slices). For [`Family::Clinical`]:
    /// the in-plane matrix and the largest slice count; the drawn field of
    /// view, spacing and slice order are in `truth.cta_geometry`.
    pub cta_grid: GridSpec,
    /// SPECT grid (axis-aligned in SPECT world, short-axis orientation). For
    /// [`Family::Clinical`]: dimensions and spacing; the drawn orientation and
    /// position are in `truth.spect_geometry`.
    pub spect_grid: GridSpec,
    /// Landmarks sampled along each interventricular groove, apex included.
    pub groove_points: usize,
    /// Target spacing (mm) of the truth epicardial surface clouds.
    pub surface_spacing_mm: f64,
    /// Upper bound of the non-rigid displacement magnitude (mm), per RBF bump.
    pub max_deformation_mm: f64,
}

/// Why a configuration was rejected. Each variant names the field to fix.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// A grid dimension is below the minimum that holds a heart.
    #[error("{grid} grid dimension {dims:?} must be at least 16 on every axis")]
    GridTooSmall {
        /// `cta` or `spect`.
        grid: &'static str,
        /// The requested dimensions.
        dims: [usize; 3],
    },
    /// A grid holds more voxels than the generator accepts (memory).
    #[error("{grid} grid of {dims:?} exceeds the limit of {limit} voxels")]
    GridTooLarge {
        /// `cta` or `spect`.
        grid: &'static str,
        /// The requested dimensions.
        dims: [usize; 3],
        /// Largest accepted voxel count.
        limit: u64,
    },
    /// A spacing is not finite and positive.
    #[error("{grid} spacing {spacing:?} must be finite and positive")]
    BadSpacing {
        /// `cta` or `spect`.
        grid: &'static str,
        /// The requested spacing.
        spacing: [f64; 3],
    },
    /// The field of view cannot hold the heart (needs 120 mm on every axis for CTA,
    /// 160 mm for SPECT).
    #[error("{grid} field of view {extent_mm:?} mm is smaller than {needed_mm} mm on some axis")]
    FieldOfViewTooSmall {
        /// `cta` or `spect`.
        grid: &'static str,
        /// The requested extent.
        extent_mm: [f64; 3],
        /// Minimum per axis.
        needed_mm: f64,
    },
    /// Fewer than 3 groove landmarks were asked for.
    #[error("groove_points must be at least 3, got {0}")]
    TooFewGroovePoints(usize),
    /// Surface spacing outside 0.5–20 mm.
    #[error("surface_spacing_mm must lie in 0.5..=20, got {0}")]
    BadSurfaceSpacing(f64),
    /// Deformation bound outside 0–8 mm (larger folds the field).
    #[error("max_deformation_mm must lie in 0..=8, got {0}")]
    BadDeformation(f64),
}

/// Largest grid the generator accepts (about 1 GiB of f32 working buffers).
pub const MAX_GRID_VOXELS: u64 = 1 << 28;

impl PhantomConfig {
    /// The configuration of `preset` for `seed` in `family`.
    pub fn family_preset(family: Family, preset: Preset, seed: u64) -> Self {
        PhantomConfig {
            family,
            ..Self::preset(preset, seed)
        }
    }

    /// The configuration of `preset` for `seed` (basic family).
    pub fn preset(preset: Preset, seed: u64) -> Self {
        let (cta_grid, spect_grid) = match preset {
            Preset::Standard => (
                GridSpec {
                    dims: [512, 512, 256],
                    spacing: [0.4, 0.4, 0.5],
                },
                GridSpec {
                    dims: [64, 64, 64],
                    spacing: [6.4, 6.4, 6.4],
                },
            ),
            Preset::Small => (
                GridSpec {
                    dims: [128, 128, 96],
                    spacing: [1.6, 1.6, 2.0],
                },
                GridSpec {
                    dims: [64, 64, 64],
                    spacing: [3.2, 3.2, 3.2],
                },
            ),
        };
        PhantomConfig {
            seed,
            preset,
            family: Family::Basic,
            cta_grid,
            spect_grid,
            groove_points: 9,
            surface_spacing_mm: 2.5,
            max_deformation_mm: 4.0,
        }
    }

    /// Checks every field.
    ///
    /// # Errors
    /// The first offending field as a [`ConfigError`].
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (grid, spec, needed_mm) in [
            ("cta", &self.cta_grid, 120.0),
            ("spect", &self.spect_grid, 160.0),
        ] {
            if spec.dims.iter().any(|&d| d < 16) {
                return Err(ConfigError::GridTooSmall {
                    grid,
                    dims: spec.dims,
                });
            }
            if crate::imaging::Geometry::check_voxel_limit(spec.dims, MAX_GRID_VOXELS).is_err() {
                return Err(ConfigError::GridTooLarge {
                    grid,
                    dims: spec.dims,
                    limit: MAX_GRID_VOXELS,
                });
            }
            if spec.spacing.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
                return Err(ConfigError::BadSpacing {
                    grid,
                    spacing: spec.spacing,
                });
            }
            let extent_mm = spec.extent();
            if extent_mm.iter().any(|&e| e < needed_mm) {
                return Err(ConfigError::FieldOfViewTooSmall {
                    grid,
                    extent_mm,
                    needed_mm,
                });
            }
        }
        if self.groove_points < 3 {
            return Err(ConfigError::TooFewGroovePoints(self.groove_points));
        }
        if !(0.5..=20.0).contains(&self.surface_spacing_mm) {
            return Err(ConfigError::BadSurfaceSpacing(self.surface_spacing_mm));
        }
        if !(0.0..=8.0).contains(&self.max_deformation_mm) {
            return Err(ConfigError::BadDeformation(self.max_deformation_mm));
        }
        Ok(())
    }
}
