//! Pure-arithmetic elementary functions for the filter's inner loops, written so that one
//! body serves a scalar call and a loop that the compiler vectorises: IEEE add, subtract,
//! multiply, comparisons, selects and integer bit operations only, with no fused
//! multiply-add, no table and no libm. Every lane of a vector therefore rounds exactly as
//! the scalar call does, so a pass compiled for AVX2 gives the same bits as the baseline
//! build's, on every platform.

/// Beyond this, e^-e would leave the normal range; [`exp_neg`] stops there.
pub const EXP_NEG_MAX: f64 = 700.0;

/// e^-e for 0 <= e <= [`EXP_NEG_MAX`] (larger e, and NaN, give e^-700, about 1e-304),
/// within 2 ulp of libm's. The filter's likelihood takes one per contact a particle is
/// gated into, for arguments up to half the gate squared (18 at 6 sigma); libm's exp is a
/// call with branches that no loop over particles can vectorise.
///
/// Cody and Waite's reduction, e^x = 2^n e^r with n = round(x log2 e) and
/// |r| <= ln 2 / 2 (ln 2 split in two so that n ln2_hi is exact), then e^r by its Taylor
/// series to degree 13, whose first omitted term is below 5e-18 on that interval.
#[inline(always)]
pub fn exp_neg(e: f64) -> f64 {
    // 1.5 * 2^52: adding it rounds to the nearest integer, which sits in the low bits.
    const SHIFT: f64 = 6_755_399_441_055_744.0;
    const LN2_HI: f64 = 6.931_471_803_691_238e-1;
    const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;
    // 1 / k! for k = 13 down to 2.
    const C: [f64; 12] = [
        1.0 / 6_227_020_800.0,
        1.0 / 479_001_600.0,
        1.0 / 39_916_800.0,
        1.0 / 3_628_800.0,
        1.0 / 362_880.0,
        1.0 / 40_320.0,
        1.0 / 5_040.0,
        1.0 / 720.0,
        1.0 / 120.0,
        1.0 / 24.0,
        1.0 / 6.0,
        0.5,
    ];
    // A select rather than f64::min, whose NaN rule costs a vector loop extra work.
    let x = -(if e < EXP_NEG_MAX { e } else { EXP_NEG_MAX });
    let shifted = x * std::f64::consts::LOG2_E + SHIFT;
    let n = shifted - SHIFT;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let mut p = C[0];
    for &c in &C[1..] {
        p = p * r + c;
    }
    p = p * r + 1.0;
    p = p * r + 1.0;
    // n is the difference of the shifted value's bits and the shift's; 2^n is n + 1023 in
    // the exponent field (n >= -1010 here, so always a normal number).
    let n_bits = shifted.to_bits().wrapping_sub(SHIFT.to_bits());
    p * f64::from_bits(n_bits.wrapping_add(1023) << 52)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn ulps(a: f64, b: f64) -> f64 {
        (a - b).abs() / (b * f64::EPSILON)
    }

    #[test]
    fn exp_neg_is_within_two_ulp_of_libm_over_its_range() {
        let mut worst = 0.0f64;
        for k in 0..=700_000 {
            let e = k as f64 * 1e-3;
            worst = worst.max(ulps(exp_neg(e), (-e).exp()));
        }
        assert!(worst <= 2.0, "worst {worst} ulp");
        assert_eq!(exp_neg(0.0), 1.0);
    }

    #[test]
    fn exp_neg_stops_at_its_limit() {
        assert_eq!(exp_neg(1e6), exp_neg(EXP_NEG_MAX));
        assert_eq!(exp_neg(f64::NAN), exp_neg(EXP_NEG_MAX));
        assert!(exp_neg(EXP_NEG_MAX) > 0.0 && exp_neg(EXP_NEG_MAX).is_normal());
    }

    proptest! {
        #[test]
        fn exp_neg_matches_libm(e in 0.0f64..700.0) {
            prop_assert!(ulps(exp_neg(e), (-e).exp()) <= 2.0);
        }
    }
}
