//! Branch-free f32 `exp` and ELU that the kernels' loops vectorise (libm's `expf` is a scalar
//! call per value, about a tenth of a batch-1 decode).
//!
//! `exp` is Cephes' single-precision scheme: `x = n ln 2 + r` with `n` rounded to nearest and
//! `|r| <= ln 2 / 2` (Cody-Waite split of `ln 2`), a degree-7 polynomial for `e^r`, and `2^n`
//! built in the exponent bits. Rounding uses the `1.5 * 2^23` trick instead of `round`, so the
//! whole function is adds, multiplies, a min/max and integer bit operations, all of them in
//! SSE2 and AVX2. Inputs are clamped to `[-87, 88]`: below, the answer is the smallest normal
//! scale instead of a subnormal or 0 (an ELU gives -1 either way, a softmax adds under 1e-37 to
//! a sum of at least 1); above, `f32::MAX` is near.

/// `1.5 * 2^23`: adding it rounds an f32 of magnitude under `2^22` to an integer.
const ROUND: f32 = 12_582_912.0;
/// `ln 2` in two parts: `LN2_HI` has few mantissa bits, so `n * LN2_HI` is exact.
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;

/// `e^x`, within 2 units in the last place of `f32::exp` on `[-87, 88]`.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    let t = x * std::f32::consts::LOG2_E + ROUND;
    let n = t - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let mut p = 1.987_569_1e-4;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let e_r = p * r * r + r + 1.0;
    // t's low mantissa bits hold n (two's complement offset from ROUND's bits)
    let n_int = t.to_bits().wrapping_sub(ROUND.to_bits()) as i32;
    let scale = f32::from_bits((n_int.wrapping_add(127) as u32) << 23);
    e_r * scale
}

/// ELU with alpha 1: `x` above 0, `e^x - 1` otherwise; a select, no branch.
#[inline(always)]
pub fn elu(x: f32) -> f32 {
    let negative = exp(x.min(0.0)) - 1.0;
    if x > 0.0 { x } else { negative }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Units in the last place between two positive f32s.
    fn ulps(a: f32, b: f32) -> u32 {
        a.to_bits().abs_diff(b.to_bits())
    }

    #[test]
    fn exp_matches_libm_within_two_ulps_across_its_range() {
        let mut worst = 0;
        let steps = 200_000;
        for i in 0..=steps {
            let x = -87.0 + 175.0 * i as f32 / steps as f32;
            let (got, want) = (exp(x), x.exp());
            assert!(got.is_finite() && got > 0.0, "exp({x}) = {got}");
            worst = worst.max(ulps(got, want));
        }
        assert!(worst <= 2, "worst error {worst} ulps");
    }

    #[test]
    fn exp_has_its_exact_points_and_clamps() {
        assert_eq!(exp(0.0), 1.0);
        assert!((exp(1.0) - std::f32::consts::E).abs() <= f32::EPSILON * 3.0);
        // far below the range: the smallest normal scale, not 0 or a subnormal
        let tiny = exp(-1000.0);
        assert!(tiny > 0.0 && tiny < 1e-37, "{tiny}");
        assert!(exp(1000.0).is_finite() && exp(1000.0) > 1e38);
        assert!(exp(f32::NAN).is_nan());
    }

    #[test]
    fn elu_is_the_identity_above_zero_and_exp_minus_one_below() {
        assert_eq!(elu(2.5), 2.5);
        assert_eq!(elu(0.0), 0.0);
        assert!((elu(-1.0) - ((-1.0f32).exp() - 1.0)).abs() < 1e-7);
        assert_eq!(elu(-200.0), -1.0);
        for i in 0..1000 {
            let x = -10.0 + i as f32 * 0.01;
            assert!((elu(x) - (x.exp() - 1.0)).abs() < 2e-7, "{x}");
        }
    }
}
