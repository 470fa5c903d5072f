//! Centring and isotropic scaling of a cloud, the one normalisation every
//! probabilistic method runs in, so that kernel widths, variances and
//! tolerances mean the same thing for a 60 mm heart and a 2 m body.
//!
//! Two conventions for the spread are in use and each method names its own
//! ([`Spread`]): CPD and CluReg follow their references and divide by the RMS
//! distance of the points from their centroid; BCPD follows Hirose's `bcpd`
//! and divides by the RMS over all N·D centred coordinates, which is the
//! former over √3.

use nalgebra::{Point3, Vector3};

/// How [`Normalisation::of`] measures a cloud's spread (its unit length).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Spread {
    /// `√(Σ|p − c|² / N)`: RMS distance of a point from the centroid
    /// (Myronenko & Song's CPD; CluReg's reference).
    PointRms,
    /// `√(Σ|p − c|² / (3 N))`: RMS of one centred coordinate (Hirose's
    /// `bcpd`); `PointRms / √3`.
    CoordinateRms,
}

/// `p ↦ (p − centre) / scale` and back.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Normalisation {
    /// Centroid (mm).
    pub(crate) centre: Vector3<f64>,
    /// Unit length (mm); > 0.
    pub(crate) scale: f64,
}

impl Normalisation {
    /// The normalisation of `points` with its spread measured as `spread`;
    /// `None` when the cloud is empty or has no spread.
    pub(crate) fn of(points: &[Point3<f64>], spread: Spread) -> Option<Self> {
        if points.is_empty() {
            return None;
        }
        let n = points.len() as f64;
        let centre = points.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n;
        let ss: f64 = points
            .iter()
            .map(|p| (p.coords - centre).norm_squared())
            .sum();
        let scale = match spread {
            Spread::PointRms => (ss / n).sqrt(),
            Spread::CoordinateRms => (ss / (3.0 * n)).sqrt(),
        };
        (scale.is_finite() && scale > 0.0).then_some(Normalisation { centre, scale })
    }

    /// The same unit length about another centre (CPD moves both clouds by
    /// their own centroids but scales them by the target's spread).
    pub(crate) fn centred_at(&self, centre: Vector3<f64>) -> Self {
        Normalisation {
            centre,
            scale: self.scale,
        }
    }

    /// mm → normalised.
    pub(crate) fn forward(&self, p: &Point3<f64>) -> Point3<f64> {
        Point3::from((p.coords - self.centre) / self.scale)
    }

    /// normalised → mm.
    pub(crate) fn inverse(&self, p: &Point3<f64>) -> Point3<f64> {
        Point3::from(p.coords * self.scale + self.centre)
    }

    /// Normalises a whole cloud.
    pub(crate) fn forward_all(&self, points: &[Point3<f64>]) -> Vec<Point3<f64>> {
        points.iter().map(|p| self.forward(p)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud() -> Vec<Point3<f64>> {
        (0..50)
            .map(|i| {
                let t = i as f64;
                Point3::new(3.0 * t.sin() + 10.0, t.cos() - 4.0, 0.1 * t)
            })
            .collect()
    }

    #[test]
    fn normalised_cloud_has_zero_mean_and_unit_rms_coordinate_spread() {
        let pts = cloud();
        let n = Normalisation::of(&pts, Spread::CoordinateRms).unwrap();
        let q = n.forward_all(&pts);
        let mean = q.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / 50.0;
        let ms: f64 = q.iter().map(|p| p.coords.norm_squared()).sum::<f64>() / 150.0;
        assert!(mean.norm() < 1e-12);
        assert!((ms - 1.0).abs() < 1e-12);
        assert!((n.inverse(&q[7]) - pts[7]).norm() < 1e-12);
        assert!(Normalisation::of(&[Point3::origin(); 3], Spread::CoordinateRms).is_none());
    }

    #[test]
    fn point_rms_spread_gives_unit_rms_point_norm_and_is_sqrt3_times_the_coordinate_one() {
        let pts = cloud();
        let n = Normalisation::of(&pts, Spread::PointRms).unwrap();
        let q = n.forward_all(&pts);
        let ms: f64 = q.iter().map(|p| p.coords.norm_squared()).sum::<f64>() / 50.0;
        assert!((ms - 1.0).abs() < 1e-12);
        let c = Normalisation::of(&pts, Spread::CoordinateRms).unwrap();
        assert!((n.scale - c.scale * 3f64.sqrt()).abs() < 1e-12 * n.scale);
        assert_eq!(n.centre, c.centre);
        assert!(Normalisation::of(&[], Spread::PointRms).is_none());
    }
}
