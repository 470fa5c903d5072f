//! Vectorisable reductions in fixed lanes (deterministic for any thread
//! count: the order depends on the length only) and the run-time AVX2+FMA
//! dispatch every hot loop of the E-steps goes through.

/// The smallest value (+∞ for none), in four lanes so it vectorises.
#[inline(always)]
pub(crate) fn lane_min(values: &[f64]) -> f64 {
    lane_extreme(values, f64::INFINITY, |v, best| v < best)
}

/// The largest value (−∞ for none), as [`lane_min`].
#[inline(always)]
pub(crate) fn lane_max(values: &[f64]) -> f64 {
    lane_extreme(values, f64::NEG_INFINITY, |v, best| v > best)
}

/// The value `better` than every other (`start` for none), kept in four
/// lanes: a select per lane vectorises where a running `min`/`max` does not.
#[inline(always)]
fn lane_extreme(values: &[f64], start: f64, better: impl Fn(f64, f64) -> bool) -> f64 {
    let pick = |best: f64, v: f64| if better(v, best) { v } else { best };
    let mut lanes = [start; 4];
    let chunks = values.chunks_exact(4);
    let tail = chunks.remainder().iter().copied().fold(start, pick);
    for chunk in chunks {
        for (lane, &v) in lanes.iter_mut().zip(chunk) {
            *lane = pick(*lane, v);
        }
    }
    lanes.iter().copied().fold(tail, pick)
}

/// `Σ v` in eight interleaved partial sums (a vectorisable reduction; the
/// order is fixed by the length only, so results stay deterministic).
#[inline(always)]
pub(crate) fn lane_sum(values: &[f64]) -> f64 {
    let mut lanes = [0.0f64; 8];
    let chunks = values.chunks_exact(8);
    let tail: f64 = chunks.remainder().iter().sum();
    for chunk in chunks {
        for (lane, v) in lanes.iter_mut().zip(chunk) {
            *lane += v;
        }
    }
    lanes.iter().sum::<f64>() + tail
}

/// `Σ aᵢ bᵢ` in eight interleaved partial sums (vectorisable, deterministic).
#[inline(always)]
pub(crate) fn lane_dot(a: &[f64], b: &[f64]) -> f64 {
    let mut lanes = [0.0f64; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f64 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (xa, xb) in ca.zip(cb) {
        for ((lane, x), y) in lanes.iter_mut().zip(xa).zip(xb) {
            *lane += x * y;
        }
    }
    lanes.iter().sum::<f64>() + tail
}

/// Defines `fn NAME(args)` that calls the `#[inline(always)]` function
/// `PORTABLE(args)` (or the body given, in the second form) from a copy
/// compiled for AVX2+FMA when the CPU has them,
/// so its loops are vectorised four doubles wide (the crate itself targets
/// baseline x86-64, SSE2 only); elsewhere it calls `PORTABLE` directly.
macro_rules! wide_vector_dispatch {
    ($(#[$meta:meta])* $vis:vis fn $name:ident => $portable:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)?) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                unsafe fn wide($($arg: $ty),*) $(-> $ret)? {
                    $portable($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    // SAFETY: the CPU supports the features `wide` is compiled for.
                    return unsafe { wide($($arg),*) };
                }
            }
            $portable($($arg),*)
        }
    };
    // the body given here: compiled once per copy, nothing else calls it
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            fn portable($($arg: $ty),*) $(-> $ret)? $body
            $crate::registration::gmm::wide_vector_dispatch!(
                fn dispatch => portable($($arg: $ty),*) $(-> $ret)?
            );
            dispatch($($arg),*)
        }
    };
}
pub(crate) use wide_vector_dispatch;
