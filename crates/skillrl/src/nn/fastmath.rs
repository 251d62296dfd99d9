//! The elementwise functions of our own kernels, written to vectorise: polynomials and bit
//! tricks, no branches and no libm calls (a call per element is what made flex's GELU and the
//! GRU's first gate pass slow), each tested against f64.
//!
//! They are `#[inline(always)]` so that a loop over them compiles to vector code, and the copy of
//! that loop inside a `#[target_feature]` function to the CPU's widest vectors.

/// a·b + c, fused into one rounding in the copies compiled with FMA (without it, `mul_add` would
/// be a libm call).
#[inline(always)]
pub fn madd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA { a.mul_add(b, c) } else { a * b + c }
}

/// GELU(u) = u·Φ(u) with the erf below.
#[inline(always)]
pub fn gelu<const FMA: bool>(u: f32) -> f32 {
    0.5 * u * (1.0 + erf::<FMA>(u * std::f32::consts::FRAC_1_SQRT_2))
}

/// GELU′(u) = Φ(u) + u·φ(u), with the erf and exp below: the backward pass of GELU
/// ([`super::gelu`]) and of the LayerNorm–GELU op ([`super::norm_gelu`]).
#[inline(always)]
pub fn gelu_derivative<const FMA: bool>(u: f32) -> f32 {
    let cdf = 0.5 * (1.0 + erf::<FMA>(u * std::f32::consts::FRAC_1_SQRT_2));
    // 1/√(2π)
    let pdf = 0.398_942_3 * exp(-0.5 * u * u);
    cdf + u * pdf
}

/// erf by Abramowitz & Stegun 7.1.28: erf x = 1 − (1 + a₁x + … + a₆x⁶)⁻¹⁶ for x ≥ 0, |error|
/// ≤ 3e-7 in exact arithmetic. In f32 the 16th power takes 16 roundings' worth of error, up to
/// 1.9e-6 in erf near 0, where GELU multiplies it by u ≈ 0: GELU's own error stays below 9e-7,
/// against 4.7e-7 with 7.1.26's e^(−x²) form (both measured on a grid of f32 inputs). It has no
/// exp, so it costs half the instructions, and the pass at the denoiser's width 128 took 25% less
/// time. Large x overflow the power to ∞, which gives exactly 1.
#[inline(always)]
pub fn erf<const FMA: bool>(x: f32) -> f32 {
    /// a₆ … a₁, Horner's order.
    const A: [f32; 6] = [4.306_38e-5, 2.765_672e-4, 1.520_143e-4, 9.270_527e-3, 4.228_201e-2, 7.052_307_6e-2];
    let ax = x.abs();
    let p = madd::<FMA>(A[1..].iter().fold(A[0], |p, &a| madd::<FMA>(p, ax, a)), ax, 1.0);
    let p16 = (0..4).fold(p, |power, _| power * power);
    (1.0 - 1.0 / p16).copysign(x)
}

/// e^x within one ulp (0.99 at worst on a 10⁻⁴ grid of [−87, 88], tested). libm's `expf` is a
/// call per element: with the scalar loop around it, it took over a third of the GRU's forward
/// pass. Arguments are clamped to [−87, 88], where 2^n stays a normal float, so a sigmoid built on
/// it saturates at 6·10⁻³⁹ instead of 0, far below any difference a GRU state can show. NaN stays
/// NaN.
///
/// Cody–Waite reduction x = n·ln 2 + r, |r| ≤ ln 2 / 2, then Cephes' polynomial for e^r and the
/// exponent bits of 2^n. Plain multiplies and adds (no FMA): every build, vectorised or not,
/// computes the same bits.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    // Rounds to the nearest integer by adding 1.5·2²³, which leaves n in the low mantissa bits.
    const SHIFTER: f32 = 12_582_912.0;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    let x = x.clamp(-87.0, 88.0);
    let t = x * std::f32::consts::LOG2_E + SHIFTER;
    let n = t - SHIFTER;
    let r = x - n * LN2_HI - n * LN2_LO;
    let mut p = 1.987_569_1e-4;
    for c in [1.398_2e-3, 8.333_452e-3, 4.166_579_6e-2, 1.666_666_5e-1, 0.5] {
        p = p * r + c;
    }
    let e_r = p * r * r + r + 1.0;
    let bits = t.to_bits().wrapping_sub(SHIFTER.to_bits()).wrapping_add(127) << 23;
    e_r * f32::from_bits(bits)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Units in the last place between `got` and the correctly rounded `want`.
    fn ulps(got: f32, want: f64) -> f64 {
        let want32 = want as f32;
        let ulp = (f32::from_bits(want32.to_bits() + 1) - want32) as f64;
        (got as f64 - want).abs() / ulp
    }

    #[test]
    fn exp_is_within_one_ulp_of_f64_and_saturates_cleanly() {
        let mut worst = 0.0f64;
        for i in 0..=1_750_000 {
            let x = -87.0 + i as f32 * 1e-4;
            worst = worst.max(ulps(exp(x), (x as f64).exp()));
        }
        assert!(worst < 1.0, "worst error {worst} ulp on [−87, 88]");
        // Beyond the clamp: finite and positive.
        assert_eq!(exp(1e6), exp(88.0));
        assert!(exp(88.0).is_finite() && exp(-1e6) > 0.0);
        assert!(exp(f32::NAN).is_nan());
    }

    /// erf by its Taylor series in f64, accurate to about 1e-9 for |x| ≤ 4.5.
    fn erf_series(x: f64) -> f64 {
        let (mut term, mut sum) = (x, x);
        for n in 1..120 {
            term *= -x * x / n as f64;
            sum += term / (2 * n + 1) as f64;
        }
        sum * 2.0 / std::f64::consts::PI.sqrt()
    }

    /// GELU against u·Φ(u) in f64 on a fine grid of [-6, 6], with and without FMA; beyond, it is
    /// u or 0 (erf(6/√2) is 1 − 2e-9, so there the f64 reference is u or 0 as well, to f32).
    #[test]
    fn gelu_matches_the_exact_function_to_f32_precision() {
        fn check<const FMA: bool>() {
            let worst = (-60_000..=60_000)
                .map(|i| i as f32 * 1e-4)
                .map(|u| {
                    let exact = 0.5 * f64::from(u) * (1.0 + erf_series(f64::from(u) / std::f64::consts::SQRT_2));
                    (f64::from(gelu::<FMA>(u)) - exact).abs()
                })
                .fold(0.0, f64::max);
            assert!(worst < 1.2e-6, "FMA {FMA}: absolute error {worst}");
            for u in [6.5f32, 40.0, 1e4, f32::MAX] {
                assert_eq!(gelu::<FMA>(u), u, "FMA {FMA}: GELU({u})");
                assert_eq!(gelu::<FMA>(-u), 0.0, "FMA {FMA}: GELU({})", -u);
            }
            assert!(gelu::<FMA>(f32::NAN).is_nan());
        }
        check::<false>();
        check::<true>();
    }
}
