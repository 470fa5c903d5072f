//! Displacement fields that are finite kernel expansions `u(p) = Σ_k κ(p, c_k) a_k`.
//!
//! BCPD's Gaussian-process posterior mean and CluReg's Laplacian-kernel
//! displacement both have this form, so one type evaluates them anywhere
//! (source points, landmarks, a whole voxel grid). Centres and coefficients
//! live in the normalised source frame the method worked in; the field maps
//! mm in, mm out.

use crate::registration::gmm::exp_nonpositive;
use crate::registration::normalise::Normalisation;
use crate::registration::DisplacementField;
use nalgebra::{Point3, Vector3};
use serde_json::json;

/// Kernel `κ(p, c)` of an expansion, with its width in normalised units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Kernel {
    /// `exp(−|p − c|² / (2β²))` (BCPD's motion-coherence prior).
    Gaussian {
        /// Width β.
        beta: f64,
    },
    /// `exp(−|p − c|₁ / θ)` (CluReg's ℓ1-induced Laplacian kernel).
    LaplacianL1 {
        /// Width θ.
        theta: f64,
    },
}

impl Kernel {
    /// κ(p, c).
    pub fn eval(&self, p: &Point3<f64>, c: &Point3<f64>) -> f64 {
        match *self {
            Kernel::Gaussian { beta } => {
                exp_nonpositive(-(p - c).norm_squared() / (2.0 * beta * beta))
            }
            Kernel::LaplacianL1 { theta } => exp_nonpositive(-(p - c).abs().sum() / theta),
        }
    }
}

/// `u(p) = scale · Σ_k κ(p̃, c_k) a_k` with `p̃` the normalised `p`.
#[derive(Debug, Clone)]
pub struct KernelExpansionField {
    method: &'static str,
    kernel: Kernel,
    frame: Normalisation,
    centres: Vec<Point3<f64>>,
    coefficients: Vec<Vector3<f64>>,
}

impl KernelExpansionField {
    /// A field of `method` (for `describe`), in the normalised `frame` of the source.
    pub(crate) fn new(
        method: &'static str,
        kernel: Kernel,
        frame: Normalisation,
        centres: Vec<Point3<f64>>,
        coefficients: Vec<Vector3<f64>>,
    ) -> Self {
        debug_assert_eq!(centres.len(), coefficients.len());
        KernelExpansionField {
            method,
            kernel,
            frame,
            centres,
            coefficients,
        }
    }

    /// Displacement in normalised units at a normalised point.
    pub(crate) fn displacement_normalised(&self, p: &Point3<f64>) -> Vector3<f64> {
        self.centres
            .iter()
            .zip(&self.coefficients)
            .fold(Vector3::zeros(), |acc, (c, a)| {
                acc + a * self.kernel.eval(p, c)
            })
    }

    /// Number of kernel centres (cost of one evaluation).
    pub fn centre_count(&self) -> usize {
        self.centres.len()
    }
}

impl DisplacementField for KernelExpansionField {
    fn displacement(&self, p: &Point3<f64>) -> Vector3<f64> {
        self.displacement_normalised(&self.frame.forward(p)) * self.frame.scale
    }

    fn describe(&self) -> serde_json::Value {
        let (kind, width) = match self.kernel {
            Kernel::Gaussian { beta } => ("gaussian", json!({ "beta": beta })),
            Kernel::LaplacianL1 { theta } => ("laplacian-l1", json!({ "theta": theta })),
        };
        json!({
            "kind": "kernel-expansion",
            "method": self.method,
            "kernel": kind,
            "width_normalised": width,
            "frame": {
                "mean_mm": [self.frame.centre.x, self.frame.centre.y, self.frame.centre.z],
                "scale_mm": self.frame.scale,
            },
            "formula": "u(p) = scale_mm * sum_k kernel((p - mean_mm)/scale_mm, c_k) a_k",
            "centres": self.centres.iter().map(|c| [c.x, c.y, c.z]).collect::<Vec<_>>(),
            "coefficients": self.coefficients.iter().map(|a| [a.x, a.y, a.z]).collect::<Vec<_>>(),
        })
    }
}
