//! GELU(LayerNorm(x) · scale + shift) as one pass over the rows, for inference on flex: the
//! denoiser's block (LayerNorm, FiLM, GELU), and every LayerNorm–GELU pair without FiLM (the
//! denoiser's embeddings, the Q-nets, LayerNorm MLPs).
//!
//! # Why
//!
//! Composed, the block is four flex kernels (LayerNorm, a product and a sum that broadcast the
//! FiLM terms, GELU), each allocating its output and sweeping it again; flex's GELU calls libm's
//! `erff` per element, which profiles of DDIM sampling put at a quarter of the time. Here one pass
//! per row computes the moments, normalises, applies both affine maps and a GELU whose erf is
//! Abramowitz & Stegun 7.1.26 (|error| < 1.5e-7, below f32's resolution near 1).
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
    let mut out = vec![0.0f32; x.len()];
    let row_pass = |r: usize, x: &[f32], y: &mut [f32]| {
        let k = r / group;
        let film = film.map(|([scale, shift], _)| [&scale[k * d..(k + 1) * d], &shift[k * d..(k + 1) * d]]);
        norm_gelu_row(x, y, norm, film);
    };
    if x.len() < PARALLEL_ELEMENTS {
        for (r, (x, y)) in x.chunks(d).zip(out.chunks_mut(d)).enumerate() {
            row_pass(r, x, y);
        }
    } else {
        out.par_chunks_mut(ROWS_PER_TASK * d)
            .zip(x.par_chunks(ROWS_PER_TASK * d))
            .enumerate()
            .for_each(|(task, (y, x))| {
                for (i, (x, y)) in x.chunks(d).zip(y.chunks_mut(d)).enumerate() {
                    row_pass(task * ROWS_PER_TASK + i, x, y);
                }
            });
    }
    out
}

fn norm_gelu_row(x: &[f32], y: &mut [f32], [gamma, beta]: [&[f32]; 2], film: Option<[&[f32]; 2]>) {
    let n = x.len() as f32;
    let mean = x.iter().sum::<f32>() / n;
    let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
    let inv = 1.0 / (var + EPSILON).sqrt();
    let gelu = |u: f32| 0.5 * u * (1.0 + erf(u * std::f32::consts::FRAC_1_SQRT_2));
    match film {
        Some([scale, shift]) => {
            for i in 0..x.len() {
                y[i] = gelu(((x[i] - mean) * inv * gamma[i] + beta[i]) * scale[i] + shift[i]);
            }
        }
        None => {
            for i in 0..x.len() {
                y[i] = gelu((x[i] - mean) * inv * gamma[i] + beta[i]);
            }
        }
    }
}

/// erf by Abramowitz & Stegun 7.1.26: |error| < 1.5e-7 everywhere.
fn erf(x: f32) -> f32 {
    const P: f32 = 0.327_591_1;
    const A: [f32; 5] = [0.254_829_6, -0.284_496_74, 1.421_413_8, -1.453_152_1, 1.061_405_4];
    let t = 1.0 / (1.0 + P * x.abs());
    let poly = t * (A[0] + t * (A[1] + t * (A[2] + t * (A[3] + t * A[4]))));
    let e = 1.0 - poly * (-x * x).exp();
    if x < 0.0 { -e } else { e }
}
