//! Seeded random streams.
//!
//! Every random quantity of a study comes from a ChaCha8 stream derived from
//! the study seed and a named purpose (and, for voxel noise, the slice index),
//! so results do not depend on how rayon schedules slices.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Purpose tags: distinct streams for independent parts of the generator.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Stream {
    /// Anatomy, transform and defect parameters.
    Parameters = 1,
    /// CTA Gaussian noise (one sub-stream per slice).
    CtaNoise = 2,
    /// SPECT Poisson noise (one sub-stream per slice).
    SpectNoise = 3,
    /// Clinical-family parameters (anatomy, acquisition, foci).
    Clinical = 4,
}

/// SplitMix64 finaliser: spreads nearby inputs over the whole 64-bit range.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The stream for `purpose`, sub-stream `index` (e.g. slice number), of study `seed`.
pub(crate) fn stream(seed: u64, purpose: Stream, index: u64) -> ChaCha8Rng {
    let key = mix(mix(seed) ^ mix((purpose as u64) << 32) ^ mix(index.wrapping_add(0xA5A5)));
    ChaCha8Rng::seed_from_u64(key)
}

/// Seed of case `index` of a cohort started from `base_seed`.
pub fn cohort_case_seed(base_seed: u64, index: u64) -> u64 {
    mix(base_seed ^ mix(index.wrapping_mul(0x2545_F491_4F6C_DD1D)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let a: u64 = stream(7, Stream::CtaNoise, 3).random();
        let b: u64 = stream(7, Stream::CtaNoise, 3).random();
        let c: u64 = stream(7, Stream::CtaNoise, 4).random();
        let d: u64 = stream(7, Stream::SpectNoise, 3).random();
        let e: u64 = stream(8, Stream::CtaNoise, 3).random();
        assert_eq!(a, b);
        assert!(a != c && a != d && a != e);
    }
}
