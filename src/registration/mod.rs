//! Point-cloud registration: SPECT (source, moving) → CTA (target, fixed), in mm.
//!
//! Every method implements [`Registrar`]: source and target clouds in, a
//! [`Transform`] mapping source-world to target-world out, with [`Diagnostics`].

pub mod bcpd;
pub(crate) mod checks;
pub mod clureg;
pub mod coarse;
pub mod cpd;
pub mod ffd;
pub mod gmm;
pub mod icp;
pub mod method;
pub(crate) mod normalise;
pub mod procrustes;
pub mod sicp;
#[cfg(test)]
mod testing;
pub mod transform;

pub use method::Method;

pub use transform::{affine_matrix, DisplacementField, Similarity, Stage, Transform};

use crate::cancel::CancelFlag;
use nalgebra::Point3;
use serde::{Deserialize, Serialize};

/// What a registration run reports besides its transform.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct Diagnostics {
    /// Method name as accepted by the API and CLI (`icp`, `bcpd++`, …).
    pub method: String,
    /// Iterations actually run.
    pub iterations: usize,
    /// Whether the convergence tolerance was met before the iteration cap.
    pub converged: bool,
    /// Final GMM variance σ² (mm²) for probabilistic methods.
    pub final_sigma2: Option<f64>,
    /// Final RMS nearest-neighbour residual (mm) of the moved source to the target.
    pub final_rmse_mm: Option<f64>,
    /// Wall time of the registration (s).
    pub elapsed_s: f64,
    /// Points used from the source (after any downsampling).
    pub source_points: usize,
    /// Points used from the target (after any downsampling).
    pub target_points: usize,
}

/// A transform with its diagnostics.
#[derive(Debug, Clone)]
pub struct Registration {
    /// Source-world → target-world (SPECT → CTA), mm.
    pub transform: Transform,
    /// How the run went.
    pub diagnostics: Diagnostics,
}

/// Why a registration could not produce a transform. Each says what to change.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RegistrationError {
    /// A cloud is too small for the model; supply more points.
    #[error("the {cloud} cloud has {got} points; the method needs at least {needed}")]
    TooFewPoints {
        /// `source` or `target`.
        cloud: &'static str,
        /// Points supplied.
        got: usize,
        /// Minimum the method needs.
        needed: usize,
    },
    /// A coordinate is NaN or infinite; clean the input.
    #[error("the {cloud} cloud has a non-finite coordinate at index {index}")]
    NonFinite {
        /// `source` or `target`.
        cloud: &'static str,
        /// First offending point.
        index: usize,
    },
    /// The cloud is degenerate for this model (collinear/coplanar, zero spread).
    #[error("degenerate input: {0}")]
    Degenerate(String),
    /// A parameter is out of its documented range.
    #[error("invalid parameter {name}: {reason}")]
    InvalidParameter {
        /// Parameter name as in the JSON params.
        name: &'static str,
        /// What is allowed.
        reason: String,
    },
    /// The numerics broke down (σ² collapsed, matrix not invertible); try other parameters.
    #[error("numerical failure: {0}")]
    Numerical(String),
    /// The caller raised the cancel flag.
    #[error("registration cancelled")]
    Cancelled,
}

/// A point-set registration method with its parameters bound.
pub trait Registrar: Send + Sync {
    /// The method's API name (`icp`, `sicp`, `cpd-rigid`, `cpd-affine`, `clureg`, `ffd`, `bcpd++`).
    fn name(&self) -> &'static str;

    /// Checks the parameters' bounds without any cloud, so that a job with a
    /// bad value is refused when it is submitted rather than failing at its
    /// register stage; [`Registrar::register`] runs the same check.
    ///
    /// # Errors
    /// [`RegistrationError::InvalidParameter`] naming the field.
    fn check_params(&self) -> Result<(), RegistrationError>;

    /// Registers `source` onto `target`, polling `cancel` inside its loops.
    ///
    /// # Errors
    /// [`RegistrationError`] for unusable input, bad parameters, numerical
    /// breakdown or cancellation.
    fn register(
        &self,
        source: &[Point3<f64>],
        target: &[Point3<f64>],
        cancel: &CancelFlag,
    ) -> Result<Registration, RegistrationError>;
}

impl From<crate::pointcloud::PointCloudError> for RegistrationError {
    fn from(e: crate::pointcloud::PointCloudError) -> Self {
        use crate::pointcloud::PointCloudError as P;
        match e {
            P::TooFewPoints { cloud, got, needed } => {
                RegistrationError::TooFewPoints { cloud, got, needed }
            }
            P::NonFinite { cloud, index } => RegistrationError::NonFinite { cloud, index },
        }
    }
}
