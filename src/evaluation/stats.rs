//! Summary statistics of one metric over cases: mean ± sample standard
//! deviation (the tables) and Tukey box-plot figures (the plots).

use serde::{Deserialize, Serialize};

/// Mean and sample standard deviation (`n − 1` in the denominator; 0 for a
/// single value) of the finite values of a set.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MeanSd {
    /// Arithmetic mean.
    pub mean: f64,
    /// Sample standard deviation.
    pub sd: f64,
    /// Number of finite values used.
    pub n: usize,
}

impl MeanSd {
    /// Mean ± sd of the finite entries of `values`; `None` when there are none.
    pub fn of(values: &[f64]) -> Option<MeanSd> {
        let v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
        if v.is_empty() {
            return None;
        }
        let n = v.len();
        let mean = v.iter().sum::<f64>() / n as f64;
        let sd = if n > 1 {
            (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
        } else {
            0.0
        };
        Some(MeanSd { mean, sd, n })
    }
}

pub use crate::metrics::quantile_sorted;

/// Tukey box-plot figures: quartiles (type 7), whiskers at the most extreme
/// values within 1.5 IQR of the box, and the values beyond them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BoxStats {
    /// First quartile.
    pub q1: f64,
    /// Median.
    pub median: f64,
    /// Third quartile.
    pub q3: f64,
    /// Lowest value ≥ `q1 − 1.5 IQR`.
    pub whisker_low: f64,
    /// Highest value ≤ `q3 + 1.5 IQR`.
    pub whisker_high: f64,
    /// Values outside the whiskers, ascending.
    pub outliers: Vec<f64>,
    /// Mean (drawn as a mark).
    pub mean: f64,
    /// Number of finite values.
    pub n: usize,
}

impl BoxStats {
    /// Box-plot figures of the finite entries of `values`; `None` when there are none.
    pub fn of(values: &[f64]) -> Option<BoxStats> {
        let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        let q1 = quantile_sorted(&v, 0.25)?;
        let median = quantile_sorted(&v, 0.5)?;
        let q3 = quantile_sorted(&v, 0.75)?;
        let iqr = q3 - q1;
        let (lo_fence, hi_fence) = (q1 - 1.5 * iqr, q3 + 1.5 * iqr);
        let inside: Vec<f64> = v
            .iter()
            .copied()
            .filter(|x| (lo_fence..=hi_fence).contains(x))
            .collect();
        // the quartiles lie inside the fences, so `inside` holds at least the middle values
        let whisker_low = inside.first().copied().unwrap_or(q1);
        let whisker_high = inside.last().copied().unwrap_or(q3);
        Some(BoxStats {
            q1,
            median,
            q3,
            whisker_low,
            whisker_high,
            outliers: v
                .iter()
                .copied()
                .filter(|x| !(lo_fence..=hi_fence).contains(x))
                .collect(),
            mean: v.iter().sum::<f64>() / v.len() as f64,
            n: v.len(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_and_sample_sd_of_known_numbers() {
        // 2,4,4,4,5,5,7,9: mean 5, population sd 2, sample sd sqrt(32/7)
        let m = MeanSd::of(&[2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0]).unwrap();
        assert_eq!(m.n, 8);
        assert!((m.mean - 5.0).abs() < 1e-12);
        assert!((m.sd - (32.0f64 / 7.0).sqrt()).abs() < 1e-12);
        let one = MeanSd::of(&[3.5]).unwrap();
        assert_eq!((one.mean, one.sd, one.n), (3.5, 0.0, 1));
    }

    #[test]
    fn non_finite_values_are_left_out_and_empty_sets_have_no_summary() {
        let m = MeanSd::of(&[1.0, f64::NAN, 3.0, f64::INFINITY]).unwrap();
        assert_eq!((m.mean, m.n), (2.0, 2));
        assert!(MeanSd::of(&[]).is_none());
        assert!(MeanSd::of(&[f64::NAN]).is_none());
        assert!(BoxStats::of(&[f64::NAN]).is_none());
    }

    #[test]
    fn quartiles_match_numpy_linear_interpolation() {
        // numpy.percentile([1..=9, 100], [25, 50, 75]) = [3.25, 5.5, 7.75]
        let mut data: Vec<f64> = (1..=9).map(f64::from).collect();
        data.push(100.0);
        let b = BoxStats::of(&data).unwrap();
        assert!((b.q1 - 3.25).abs() < 1e-12);
        assert!((b.median - 5.5).abs() < 1e-12);
        assert!((b.q3 - 7.75).abs() < 1e-12);
        // IQR 4.5: fences −3.5 and 14.5; 100 is an outlier, the whisker stops at 9
        assert_eq!(b.whisker_low, 1.0);
        assert_eq!(b.whisker_high, 9.0);
        assert_eq!(b.outliers, vec![100.0]);
        assert!((b.mean - 14.5).abs() < 1e-12);
        assert_eq!(quantile_sorted(&[4.0], 0.3), Some(4.0));
        assert_eq!(quantile_sorted(&[], 0.3), None);
    }

    #[test]
    fn order_of_the_input_does_not_matter() {
        let a = BoxStats::of(&[5.0, 1.0, 3.0, 2.0, 4.0]).unwrap();
        let b = BoxStats::of(&[1.0, 2.0, 3.0, 4.0, 5.0]).unwrap();
        assert_eq!(a, b);
        assert_eq!((a.q1, a.median, a.q3), (2.0, 3.0, 4.0));
        assert!(a.outliers.is_empty());
    }
}
