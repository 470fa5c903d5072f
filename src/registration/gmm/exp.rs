//! Branch-free `eˣ` for `x ≤ 0`, so the kernel loops vectorise (the libm
//! call does not).

/// `eˣ` for `x ≤ 0`, written branch-free so the exact E-step's inner loop
/// vectorises (the libm call does not). Cody–Waite reduction by ln 2 and a
/// degree-12 Taylor polynomial on |r| ≤ ln2/2: relative error < 1e-15 on
/// [−708, 0]; exactly 0 below −708 (where eˣ < 3e-308).
#[inline(always)]
pub fn exp_nonpositive(x: f64) -> f64 {
    exp_nonpositive_taylor::<12, false>(x)
}

/// [`exp_nonpositive`] with the polynomial in fused multiply-adds, for loops
/// inside [`wide_vector_dispatch`] copies (one `vfmadd` per term there;
/// elsewhere each term is a correctly rounded libm `fma` call, slow but
/// giving the same bits, so results do not depend on the CPU).
#[inline(always)]
pub(crate) fn exp_nonpositive_fused(x: f64) -> f64 {
    exp_nonpositive_taylor::<12, true>(x)
}

/// `eˣ` for `x ≤ 0` to a relative error < 3e-10 (degree-8 polynomial, four
/// fewer multiply-adds than [`exp_nonpositive`], fused as in
/// [`exp_nonpositive_fused`]): for the Nyström kernel blocks, whose
/// approximation error is orders of magnitude larger.
#[inline(always)]
pub(crate) fn exp_nonpositive_kernel(x: f64) -> f64 {
    exp_nonpositive_taylor::<8, true>(x)
}

/// `1/k!` for k = 0..=12.
const INV_FACTORIAL: [f64; 13] = [
    1.0,
    1.0,
    0.5,
    1.0 / 6.0,
    1.0 / 24.0,
    1.0 / 120.0,
    1.0 / 720.0,
    1.0 / 5_040.0,
    1.0 / 40_320.0,
    1.0 / 362_880.0,
    1.0 / 3_628_800.0,
    1.0 / 39_916_800.0,
    1.0 / 479_001_600.0,
];

/// Cody–Waite reduction by ln 2, then the degree-`DEGREE` Taylor polynomial
/// of eʳ on |r| ≤ ln2/2 (relative error ≈ (ln2/2)^(DEGREE+1)/(DEGREE+1)!).
#[inline(always)]
fn exp_nonpositive_taylor<const DEGREE: usize, const FUSED: bool>(x: f64) -> f64 {
    const LOG2E: f64 = std::f64::consts::LOG2_E;
    const LN2_HI: f64 = 6.931_471_803_691_238e-1;
    const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;
    // 1.5·2⁵²: adding it rounds to an integer held in the low mantissa bits
    const SHIFTER: f64 = 6_755_399_441_055_744.0;
    let clamped = x.max(-708.0);
    let shifted = clamped * LOG2E + SHIFTER;
    let n = shifted - SHIFTER;
    let r = (clamped - n * LN2_HI) - n * LN2_LO;
    let mut p = INV_FACTORIAL[DEGREE];
    let mut k = DEGREE;
    while k > 0 {
        k -= 1;
        p = if FUSED {
            p.mul_add(r, INV_FACTORIAL[k])
        } else {
            p * r + INV_FACTORIAL[k]
        };
    }
    // 2ⁿ from the integer in `shifted`'s low bits (the shifter's bits fall off)
    let two_n = f64::from_bits(shifted.to_bits().wrapping_add(1023) << 52);
    let value = p * two_n;
    if x < -708.0 {
        0.0
    } else {
        value
    }
}
