//! What the phantom's truth says about a CTA grid: the AHA frame of the true
//! LV and the grid's voxels inside the true myocardium. The cohort evaluation
//! and a job given a `truth.json` score a registration on these (so the job
//! path does not import the evaluation tooling).

use super::anatomy::{Anatomy, Tissue};
use super::Truth;
use crate::imaging::Geometry;
use crate::metrics::{AhaFrame, MetricsError};
use nalgebra::Point3;

/// Most anatomy evaluations [`Truth::myocardium_voxels`] spends on one case: on
/// fine grids it takes every k-th voxel along each axis to stay under it.
const MAX_MYOCARDIUM_PROBES: usize = 400_000;

impl Truth {
    /// The truth's AHA frame: apex and base centre of the CTA truth landmarks,
    /// the RV insertions at the centroids of the anterior and inferior groove
    /// landmarks (the phantom's LV–RV junction curves), and the apical cap
    /// ending where the cavity does (the apical wall thickness above the apex).
    ///
    /// # Errors
    /// [`MetricsError`] when the truth landmarks give no frame.
    pub fn aha_frame(&self) -> Result<AhaFrame, MetricsError> {
        let truth = self;
        let l = &truth.landmarks.cta;
        let mean = |pts: &[[f64; 3]]| {
            let n = pts.len().max(1) as f64;
            Point3::from(
                pts.iter().fold(nalgebra::Vector3::zeros(), |a, p| {
                    a + nalgebra::Vector3::new(p[0], p[1], p[2])
                }) / n,
            )
        };
        let (apex, base) = (point(&l.apex_mm), point(&l.base_centre_mm));
        let cap = truth.generator.shape.lv_apex_wall_mm / (base - apex).norm();
        AhaFrame::new(
            apex,
            base,
            mean(&l.anterior_groove_mm),
            mean(&l.inferior_groove_mm),
            cap,
        )
    }

    /// Centres of the CTA voxels of `grid` inside the true LV myocardium (the
    /// shell between the truth anatomy's epicardium and cavity, below the base
    /// plane), searched in the LV's bounding box; on grids where that box holds
    /// more than [`MAX_MYOCARDIUM_PROBES`] voxels, every k-th voxel along each
    /// axis (the same k on all three).
    pub fn myocardium_voxels(&self, grid: &Geometry) -> Vec<Point3<f64>> {
        let truth = self;
        let anatomy = Anatomy::new(truth.generator.clone());
        let [a, b, c] = anatomy.epi_semi_axes();
        let zb = anatomy.z_base();
        let to_index = grid.world_to_index();
        let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for corner in 0..8 {
            let h = Point3::new(
                if corner & 1 == 0 { -a } else { a },
                if corner & 2 == 0 { -b } else { b },
                if corner & 4 == 0 { -c } else { zb },
            );
            let q = to_index.transform_point(&anatomy.heart_to_world(&h));
            for ax in 0..3 {
                lo[ax] = lo[ax].min(q[ax]);
                hi[ax] = hi[ax].max(q[ax]);
            }
        }
        let range = |ax: usize| {
            let top = grid.dims[ax] as f64 - 1.0;
            let l = (lo[ax] - 1.0).floor().clamp(0.0, top) as usize;
            let h = (hi[ax] + 1.0).ceil().clamp(0.0, top) as usize;
            (l, h)
        };
        let r = [range(0), range(1), range(2)];
        let volume: usize = r.iter().map(|(l, h)| h + 1 - l).product();
        let stride = ((volume as f64 / MAX_MYOCARDIUM_PROBES as f64).cbrt().ceil() as usize).max(1);
        let mut out = Vec::new();
        for k in (r[2].0..=r[2].1).step_by(stride) {
            for j in (r[1].0..=r[1].1).step_by(stride) {
                for i in (r[0].0..=r[0].1).step_by(stride) {
                    let x = grid.index_to_point(&Point3::new(i as f64, j as f64, k as f64));
                    let d = anatomy.distances(&x);
                    if d.d[Tissue::LvMyocardium as usize] <= 0.0
                        && d.d[Tissue::LvCavity as usize] > 0.0
                    {
                        out.push(x);
                    }
                }
            }
        }
        out
    }
}

fn point(a: &[f64; 3]) -> Point3<f64> {
    Point3::new(a[0], a[1], a[2])
}
