//! GELU(LayerNorm(x) · scale + shift) as one pass over the rows, for inference on flex: the
//! denoiser's block (LayerNorm, FiLM, GELU), and every LayerNorm–GELU pair without FiLM (the
//! denoiser's embeddings, the Q-nets, LayerNorm MLPs).
//!
//! # Why
//!
//! Composed, the block is four flex kernels (LayerNorm, a product and a sum that broadcast the
//! FiLM terms, GELU), each allocating its output and sweeping it again; flex's GELU calls libm's
//! `erff` per element, which profiles of DDIM sampling put at a quarter of the time. Here each row
//! gets its moments, is normalised and gets both affine maps, and then a GELU whose erf is
//! Abramowitz & Stegun 7.1.26 (|error| < 1.5e-7, below f32's resolution near 1) sweeps a few KiB
//! of rows at a time, while they are in L1.
//!
//! Sampling (decisions, support sets, figures) and the Q targets run off autodiff, so the fused
//! pass has no backward: [`norm_gelu`] uses it only for tensors on flex without autodiff, and
//! everything else (training, other backends) takes the composed ops, which the tests compare it
//! with.

use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Backend, Dispatch, ExtensionType, Flex, TensorMetadata, backend_extension};
use burn::tensor::{Tensor, activation};
use rayon::prelude::*;

use super::LayerNorm;
use super::flex::{dense, runs_on_flex_without_autodiff, slice, tensor as flex_tensor};

/// burn's LayerNorm ε (`LayerNormConfig`'s default, which every norm in skillrl uses).
const EPSILON: f32 = 1e-5;

/// Outputs below this many elements are computed on the calling thread: a pooled GELU kernel
/// tried earlier lost to flex's single-threaded one at the decision's `[50, 128]` sizes. The
/// threshold itself is a choice, not a measurement.
const PARALLEL_ELEMENTS: usize = 1 << 16;

/// Rows per parallel task.
const ROWS_PER_TASK: usize = 64;

/// GELU(LN(x)·scale + shift) for `x` `[..., d]`. `film` is `(scale, shift)`, each `[K, 1, d]`
/// with `x` `[N, M, d]` and K ∈ {1, N} (row n of x uses FiLM row n, or row 0 for all): the
/// denoiser's broadcast. Without `film`, GELU(LN(x)).
pub fn norm_gelu<const D: usize>(x: Tensor<D>, norm: &LayerNorm, film: Option<(&Tensor<3>, &Tensor<3>)>) -> Tensor<D> {
    if !runs_on_flex_without_autodiff(&x.device()) {
        return composed(x, norm, film);
    }
    let dims = x.dims();
    let d = dims[D - 1];
    let rows = dims[..D - 1].iter().product::<usize>();
    let gamma = norm.gamma.val();
    let beta = norm.beta.as_ref().map_or_else(|| gamma.zeros_like(), |b| b.val());
    let (scale, shift, film_rows) = match film {
        Some((scale, shift)) => (scale.clone().reshape([-1]), shift.clone().reshape([-1]), scale.dims()[0]),
        // Without FiLM the op skips its second affine map; γ and β only fill the slots (handles,
        // not copies), so that this hot path allocates nothing for them.
        None => (gamma.clone(), beta.clone(), 0),
    };
    let inputs = NormGeluInputs {
        x: x.reshape([rows, d]).into_dispatch(),
        gamma: gamma.into_dispatch(),
        beta: beta.into_dispatch(),
        scale: scale.into_dispatch(),
        shift: shift.into_dispatch(),
    };
    let out = Tensor::<2>::from_dispatch(<Dispatch as NormGeluBackend>::norm_gelu(inputs, film_rows));
    out.reshape(dims)
}

/// The composed ops [`norm_gelu`] stands for.
pub fn composed<const D: usize>(x: Tensor<D>, norm: &LayerNorm, film: Option<(&Tensor<3>, &Tensor<3>)>) -> Tensor<D> {
    let h = norm.forward(x);
    match film {
        None => activation::gelu(h),
        Some((scale, shift)) => {
            let dims = h.dims();
            let [k, _, d] = scale.dims();
            let h3 = h.reshape([k as i32, -1, d as i32]);
            activation::gelu(h3 * scale.clone() + shift.clone()).reshape(dims)
        }
    }
}

/// The operands of [`NormGeluBackend::norm_gelu`]: `x` `[R, d]`; `gamma`, `beta` `[d]`;
/// `scale`, `shift` `[K·d]` (FiLM row k for the k-th of K equal groups of x's rows).
#[derive(ExtensionType)]
pub struct NormGeluInputs<B: Backend> {
    /// Rows to normalise.
    pub x: FloatTensor<B>,
    /// LayerNorm scale.
    pub gamma: FloatTensor<B>,
    /// LayerNorm shift.
    pub beta: FloatTensor<B>,
    /// FiLM scale rows.
    pub scale: FloatTensor<B>,
    /// FiLM shift rows.
    pub shift: FloatTensor<B>,
}

/// The fused pass, on flex (inference only: see the module docs).
#[backend_extension(Flex)]
pub trait NormGeluBackend: Backend {
    /// GELU(LN(x)·scale + shift), with `film_rows` FiLM rows over equal groups of x's rows
    /// (0: GELU(LN(x)), `scale` and `shift` unread).
    fn norm_gelu(#[extension_type] inputs: NormGeluInputs<Self>, film_rows: usize) -> FloatTensor<Self>;
}

impl NormGeluBackend for Flex {
    fn norm_gelu(p: NormGeluInputs<Self>, film_rows: usize) -> FlexTensor {
        let [rows, d] = p.x.shape().dims();
        let [x, gamma, beta, scale, shift] = [p.x, p.gamma, p.beta, p.scale, p.shift].map(dense);
        let film = (film_rows > 0).then(|| ([slice(&scale), slice(&shift)], film_rows));
        let out = forward(slice(&x), d, [slice(&gamma), slice(&beta)], film);
        flex_tensor(out, [rows, d])
    }
}

/// GELU(LN(x)·scale + shift) over the rows of `x` (`[R, d]` row-major), with `norm` = (γ, β)
/// and `film` = ((scale, shift), K): K rows each, row k serving the k-th of K equal groups of
/// rows. Without `film`, GELU(LN(x)).
pub fn forward(x: &[f32], d: usize, norm: [&[f32]; 2], film: Option<([&[f32]; 2], usize)>) -> Vec<f32> {
    let rows = x.len() / d;
    let group = film.map_or(rows.max(1), |(_, k)| {
        assert_eq!(rows % k, 0, "{rows} rows do not split into {k} FiLM groups");
        rows / k
    });
    let mut out = x.to_vec();
    // Rows `first..` of the output, in place, cut where the FiLM row changes.
    let rows_pass = |first: usize, y: &mut [f32]| {
        let mut r = first;
        for run in split_at_groups(y, d, first, group) {
            let k = r / group;
            r += run.len() / d;
            let film = film.map(|([scale, shift], _)| [&scale[k * d..(k + 1) * d], &shift[k * d..(k + 1) * d]]);
            norm_gelu_rows_in_place(run, d, norm, film);
        }
    };
    if x.len() < PARALLEL_ELEMENTS {
        rows_pass(0, &mut out);
    } else {
        out.par_chunks_mut(ROWS_PER_TASK * d)
            .enumerate()
            .for_each(|(task, y)| rows_pass(task * ROWS_PER_TASK, y));
    }
    out
}

/// `y`'s `d`-wide rows, numbered from `first`, cut into runs that each stay within one group of
/// `group` rows.
fn split_at_groups(y: &mut [f32], d: usize, first: usize, group: usize) -> impl Iterator<Item = &mut [f32]> {
    let mut rest = y;
    let mut r = first;
    std::iter::from_fn(move || {
        if rest.is_empty() {
            return None;
        }
        let rows = (group - r % group).min(rest.len() / d);
        let (run, tail) = std::mem::take(&mut rest).split_at_mut(rows * d);
        rest = tail;
        r += rows;
        Some(run)
    })
}

/// Elements per sweep of [`norm_gelu_rows`]: its rows are normalised one by one, then GELU runs
/// over all of them at once, so that narrow rows (the denoiser's 8 and 16) fill the vector lanes
/// instead of each falling to a scalar remainder loop. 4 KiB, so that the GELU reads L1.
const SWEEP: usize = 1024;

/// GELU(LN(row)·scale + shift) of every `d`-wide row of `y`, in place, with one `film` =
/// (scale, shift) for all of them; without `film`, GELU(LN(row)).
pub(crate) fn norm_gelu_rows_in_place(y: &mut [f32], d: usize, norm: [&[f32]; 2], film: Option<[&[f32]; 2]>) {
    assert_eq!(y.len() % d, 0, "{} elements are not rows of {d}", y.len());
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F, which is all the function's target features ask for.
            return unsafe { norm_gelu_avx512(y, d, norm, film) };
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: as above, for AVX2.
            return unsafe { norm_gelu_avx2(y, d, norm, film) };
        }
    }
    norm_gelu_rows::<false>(y, d, norm, film);
}

/// [`norm_gelu_rows`] compiled for AVX-512F (which brings FMA).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn norm_gelu_avx512(y: &mut [f32], d: usize, norm: [&[f32]; 2], film: Option<[&[f32]; 2]>) {
    norm_gelu_rows::<true>(y, d, norm, film);
}

/// [`norm_gelu_rows`] compiled for AVX2: the builds target baseline x86-64 (SSE2), where the
/// loops vectorise only 4 wide.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn norm_gelu_avx2(y: &mut [f32], d: usize, norm: [&[f32]; 2], film: Option<[&[f32]; 2]>) {
    norm_gelu_rows::<true>(y, d, norm, film);
}

/// The pass, written so that every loop vectorises: sums over independent lanes, and a
/// branch-free GELU whose erf and exp are polynomials rather than libm calls.
#[inline(always)]
fn norm_gelu_rows<const FMA: bool>(y: &mut [f32], d: usize, norm: [&[f32]; 2], film: Option<[&[f32]; 2]>) {
    for sweep in y.chunks_mut((SWEEP / d).max(1) * d) {
        for row in sweep.chunks_mut(d) {
            normalize_row::<FMA>(row, norm, film);
        }
        for v in sweep.iter_mut() {
            *v = gelu::<FMA>(*v);
        }
    }
}

/// LN(y)·scale + shift of one row, in place; without `film`, LN(y).
#[inline(always)]
fn normalize_row<const FMA: bool>(y: &mut [f32], [gamma, beta]: [&[f32]; 2], film: Option<[&[f32]; 2]>) {
    let n = y.len() as f32;
    let mean = lane_sum(y, |v| v) / n;
    let var = lane_sum(y, |v| (v - mean) * (v - mean)) / n;
    let inv = 1.0 / (var + EPSILON).sqrt();
    let normed = y.iter_mut().zip(gamma).zip(beta);
    match film {
        Some([scale, shift]) => {
            for (((y, g), b), (s, t)) in normed.zip(scale.iter().zip(shift)) {
                *y = madd::<FMA>(madd::<FMA>((*y - mean) * inv, *g, *b), *s, *t);
            }
        }
        None => {
            for ((y, g), b) in normed {
                *y = madd::<FMA>((*y - mean) * inv, *g, *b);
            }
        }
    }
}

/// Σ f(x) over 16 independent partial sums, which the compiler keeps in vector registers (a
/// single running f32 sum cannot be reordered, so it stays scalar).
#[inline(always)]
fn lane_sum(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    const LANES: usize = 16;
    let mut acc = [0.0f32; LANES];
    let chunks = x.chunks_exact(LANES);
    let rest: f32 = chunks.remainder().iter().map(|&v| f(v)).sum();
    for chunk in chunks {
        for (a, &v) in acc.iter_mut().zip(chunk) {
            *a += f(v);
        }
    }
    acc.iter().sum::<f32>() + rest
}

/// a·b + c, fused into one rounding where the row pass is compiled with FMA (where it is not,
/// `mul_add` would be a libm call).
#[inline(always)]
fn madd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA { a.mul_add(b, c) } else { a * b + c }
}

/// GELU(u) = u·Φ(u) with the erf below.
#[inline(always)]
fn gelu<const FMA: bool>(u: f32) -> f32 {
    0.5 * u * (1.0 + erf::<FMA>(u * std::f32::consts::FRAC_1_SQRT_2))
}

/// erf by Abramowitz & Stegun 7.1.26: |error| < 1.5e-7 everywhere.
#[inline(always)]
fn erf<const FMA: bool>(x: f32) -> f32 {
    const P: f32 = 0.327_591_1;
    const A: [f32; 5] = [0.254_829_6, -0.284_496_74, 1.421_413_8, -1.453_152_1, 1.061_405_4];
    let t = 1.0 / madd::<FMA>(P, x.abs(), 1.0);
    let poly = t * madd::<FMA>(t, madd::<FMA>(t, madd::<FMA>(t, madd::<FMA>(t, A[4], A[3]), A[2]), A[1]), A[0]);
    (1.0 - poly * exp_non_positive::<FMA>(-x * x)).copysign(x)
}

/// eˣ for x ≤ 0 (relative error ≈ 1e-7; 0 below e⁻⁸⁷, where f32 has no normal numbers left):
/// x = n·ln 2 + r with |r| ≤ ln 2 / 2, eʳ by its degree-6 minimax polynomial (Cephes' `expf`
/// coefficients), 2ⁿ by writing the exponent bits. No branches, so it vectorises.
#[inline(always)]
fn exp_non_positive<const FMA: bool>(x: f32) -> f32 {
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Adding 1.5·2²³ rounds to an integer in the low mantissa bits, without a libm call.
    const ROUND: f32 = 12_582_912.0;
    let x = x.max(-87.0);
    let shifted = madd::<FMA>(x, std::f32::consts::LOG2_E, ROUND);
    let n = shifted - ROUND;
    let r = madd::<FMA>(-n, LN2_LO, madd::<FMA>(-n, LN2_HI, x));
    let p = 1.987_569_1e-4;
    let p = madd::<FMA>(p, r, 1.398_199_9e-3);
    let p = madd::<FMA>(p, r, 8.333_452e-3);
    let p = madd::<FMA>(p, r, 4.166_579_6e-2);
    let p = madd::<FMA>(p, r, 1.666_666_5e-1);
    let p = madd::<FMA>(p, r, 0.5);
    let e_r = madd::<FMA>(p * r, r, r) + 1.0;
    // The low bits of `shifted` hold n + 2²² (two's complement for negative n).
    let n_int = (shifted.to_bits() as i32) - 0x4B40_0000;
    e_r * f32::from_bits(((n_int + 127) << 23) as u32)
}

#[cfg(test)]
mod tests {
    use super::exp_non_positive;

    /// Against f64's exp on a fine grid of [-87, 0], and 0-ish below it, with and without FMA.
    #[test]
    fn exp_matches_libm_to_f32_precision() {
        fn check<const FMA: bool>() {
            let worst = (0..=870_000)
                .map(|i| -(i as f32) * 1e-4)
                .map(|x| {
                    let exact = f64::from(x).exp();
                    (f64::from(exp_non_positive::<FMA>(x)) - exact).abs() / exact
                })
                .fold(0.0, f64::max);
            assert!(worst < 3e-7, "FMA {FMA}: relative error {worst}");
            assert!(exp_non_positive::<FMA>(-200.0) < 1e-37);
        }
        check::<false>();
        check::<true>();
    }
}
