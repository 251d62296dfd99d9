//! GELU(LayerNorm(x) · scale + shift) as one op on flex, forward and backward: the denoiser's
//! block (LayerNorm, FiLM, GELU), and every LayerNorm–GELU pair without FiLM (the denoiser's
//! embeddings, the Q-nets, LayerNorm MLPs).
//!
//! # Why
//!
//! Composed, the block is four flex kernels (LayerNorm, a product and a sum that broadcast the
//! FiLM terms, GELU), each allocating its output and sweeping it again; flex's GELU calls libm's
//! `erff` per element, which profiles of DDIM sampling put at a quarter of the time. Here each row
//! gets its moments, is normalised and gets both affine maps, and then a GELU whose erf is
//! Abramowitz & Stegun 7.1.28 (GELU within 1e-6 of the exact function, see
//! [`super::fastmath::erf`]) sweeps a few KiB of rows at a time, while they are in L1.
//!
//! In training the composed block was worse still: burn's LayerNorm is about ten autodiff ops
//! (moments, centring, division, both affine maps), each a single-threaded flex kernel with an
//! output of its own, and their backward passes as many again; with the conservative Q term's
//! proposals on the graph they took about half of a Q update. On the autodiff device the op's
//! forward pass is the inference pass (so training and acting compute the same values), and its
//! backward pass computes every gradient in one sweep per row, from the moments recomputed from
//! x. Other backends take burn's ops throughout ([`composed`], which the tests compare both
//! passes and the gradients with).

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, ExtensionType, Flex, TensorMetadata, backend_extension};
use burn::tensor::{Tensor, activation};
use rayon::prelude::*;

use super::LayerNorm;
use super::dense::column_sums;
use super::fastmath::{gelu, gelu_derivative, madd};
use super::flex::{dense, runs_on_flex, slice, tensor as flex_tensor};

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
    if !runs_on_flex(&x.device()) {
        return normed(x, norm, film, super::gelu);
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

/// The composed burn ops [`norm_gelu`] stands for (the tests' reference).
pub fn composed<const D: usize>(x: Tensor<D>, norm: &LayerNorm, film: Option<(&Tensor<3>, &Tensor<3>)>) -> Tensor<D> {
    normed(x, norm, film, activation::gelu)
}

/// `gelu`(LN(x)·scale + shift) from burn's LayerNorm and broadcasts: the path off flex with
/// [`super::gelu`], the tests' reference with burn's.
fn normed<const D: usize>(
    x: Tensor<D>,
    norm: &LayerNorm,
    film: Option<(&Tensor<3>, &Tensor<3>)>,
    gelu: fn(Tensor<3>) -> Tensor<3>,
) -> Tensor<D> {
    let h = norm.forward(x);
    let dims = h.dims();
    let h3 = match film {
        None => h.reshape([1, -1, dims[D - 1] as i32]),
        Some((scale, shift)) => {
            let [k, _, d] = scale.dims();
            h.reshape([k as i32, -1, d as i32]) * scale.clone() + shift.clone()
        }
    };
    gelu(h3).reshape(dims)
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

/// The fused pass, on flex with and without autodiff.
#[backend_extension(Flex, Autodiff)]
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

/// What the backward step keeps: the op's operands (handles, not copies). The moments are
/// computed again from `x` rather than kept, which costs one more sweep of the rows and keeps
/// nothing `[R, d]`-sized beyond the input that the graph holds anyway.
#[derive(Clone, Debug)]
struct NormGeluState {
    operands: [FlexTensor; 5],
    film_rows: usize,
}

#[derive(Debug)]
struct NormGeluBackward;

impl Backward<Flex, 5> for NormGeluBackward {
    type State = NormGeluState;

    fn backward(self, ops: Ops<Self::State, 5>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let dy = dense(grads.consume::<Flex>(&ops.node));
        let NormGeluState { operands, film_rows } = ops.state;
        let [x, gamma, beta, scale, shift] = operands.each_ref().map(slice);
        let d = gamma.len();
        let film = (film_rows > 0).then_some(([scale, shift], film_rows));
        let g = backward(x, slice(&dy), d, [gamma, beta], film);
        let mut values = [g.x, g.gamma, g.beta, g.scale, g.shift].into_iter();
        let shapes = operands.each_ref().map(|t| t.shape());
        // Without FiLM the last two slots hold γ and β again (see `norm_gelu`): no gradients.
        let slots = if film_rows > 0 { 5 } else { 3 };
        for (parent, shape) in ops.parents.iter().zip(shapes).take(slots) {
            let values = values.next().expect("a gradient per operand");
            if let Some(node) = parent {
                grads.register::<Flex>(node.id, flex_tensor(values, shape));
            }
        }
    }
}

impl<C: CheckpointStrategy> NormGeluBackend for Autodiff<Flex, C> {
    fn norm_gelu(p: NormGeluInputs<Self>, film_rows: usize) -> FloatTensor<Self> {
        let nodes = [p.x.node(), p.gamma.node(), p.beta.node(), p.scale.node(), p.shift.node()];
        let operands = [p.x, p.gamma, p.beta, p.scale, p.shift].map(|t| dense(t.into_primitive()));
        let [rows, d] = operands[0].shape().dims();
        let out = {
            let [x, gamma, beta, scale, shift] = operands.each_ref().map(slice);
            let film = (film_rows > 0).then_some(([scale, shift], film_rows));
            flex_tensor(forward(x, d, [gamma, beta], film), [rows, d])
        };
        match NormGeluBackward.prepare::<C>(nodes).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish(NormGeluState { operands, film_rows }, out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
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
        for (k, run) in split_at_groups(y, d, first, group) {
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

/// The gradients of [`forward`]'s output with respect to its operands (`scale` and `shift`
/// empty without FiLM).
struct Grads {
    x: Vec<f32>,
    gamma: Vec<f32>,
    beta: Vec<f32>,
    scale: Vec<f32>,
    shift: Vec<f32>,
}

/// The gradients of y = GELU(LN(x)·scale + shift) given `dy` = ∂L/∂y, for [`forward`]'s
/// operands.
///
/// With x̂ = (x − μ)·r, r = 1/√(σ² + ε), h = x̂·γ + β and u = h·scale + shift: ∂u = dy·GELU′(u);
/// ∂scale = Σ ∂u·h and ∂shift = Σ ∂u over the rows of the FiLM row's group; ∂h = ∂u·scale;
/// ∂γ = Σ ∂h·x̂ and ∂β = Σ ∂h over all rows; and per row, with g = ∂h·γ,
/// ∂x = r·(g − mean(g) − x̂·mean(g·x̂)).
fn backward(x: &[f32], dy: &[f32], d: usize, norm: [&[f32]; 2], film: Option<([&[f32]; 2], usize)>) -> Grads {
    let rows = x.len() / d;
    let groups = film.map_or(0, |(_, k)| k);
    // Rows per FiLM row; without FiLM there is nothing to sum per group, and a group is a row.
    let group = rows.checked_div(groups).unwrap_or(1);
    // A task holds whole groups, so that it alone writes its groups' FiLM gradients.
    let task_rows = if x.len() < PARALLEL_ELEMENTS {
        rows
    } else {
        ROWS_PER_TASK.div_ceil(group) * group
    };
    let task_groups = task_rows / group;
    let mut dx = vec![0.0f32; x.len()];
    let [mut dscale, mut dshift] = [vec![0.0f32; groups * d], vec![0.0f32; groups * d]];
    // Task t's rows, with its groups' FiLM rows: its partial sums of ∂γ and ∂β, `[2d]`.
    let task = |t: usize, dx: &mut [f32], dfilm: Option<[&mut [f32]; 2]>| -> Vec<f32> {
        let span = t * task_rows * d..t * task_rows * d + dx.len();
        let film = film.map(|([scale, shift], _)| {
            let own = t * task_groups * d..((t + 1) * task_groups).min(groups) * d;
            [&scale[own.clone()], &shift[own]]
        });
        let mut dnorm = vec![0.0f32; 2 * d];
        let input = RowsIn {
            x: &x[span.clone()],
            dy: &dy[span],
            d,
            norm,
            film: film.map(|f| (f, group)),
        };
        let out = RowsOut {
            dx,
            dfilm,
            dnorm: &mut dnorm,
        };
        backward_rows(input, out);
        dnorm
    };
    let partials: Vec<Vec<f32>> = if task_rows >= rows {
        vec![task(0, &mut dx, film.map(|_| [&mut dscale[..], &mut dshift[..]]))]
    } else if film.is_some() {
        let chunk = task_groups * d;
        dx.par_chunks_mut(task_rows * d)
            .zip(dscale.par_chunks_mut(chunk).zip(dshift.par_chunks_mut(chunk)))
            .enumerate()
            .map(|(t, (dx, (ds, dt)))| task(t, dx, Some([ds, dt])))
            .collect()
    } else {
        dx.par_chunks_mut(task_rows * d)
            .enumerate()
            .map(|(t, dx)| task(t, dx, None))
            .collect()
    };
    let mut dnorm = column_sums(&partials.concat(), 2 * d);
    let dbeta = dnorm.split_off(d);
    Grads {
        x: dx,
        gamma: dnorm,
        beta: dbeta,
        scale: dscale,
        shift: dshift,
    }
}

/// The operands of [`backward`] for a run of consecutive rows: `film` holds the FiLM rows of
/// the run's groups (numbered from 0) and the group length.
#[derive(Clone, Copy)]
struct RowsIn<'a> {
    x: &'a [f32],
    dy: &'a [f32],
    d: usize,
    norm: [&'a [f32]; 2],
    film: Option<([&'a [f32]; 2], usize)>,
}

/// What [`backward_rows`] writes for a run of rows: ∂x, and added into them the run's groups'
/// FiLM gradients and ∂γ ‖ ∂β (`[2d]`).
struct RowsOut<'a> {
    dx: &'a mut [f32],
    dfilm: Option<[&'a mut [f32]; 2]>,
    dnorm: &'a mut [f32],
}

/// [`backward`] of a run of rows, compiled for the widest vectors the CPU has.
fn backward_rows(input: RowsIn, out: RowsOut) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F, all the copy is compiled for.
            return unsafe { backward_rows_avx512(input, out) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: as above, for AVX2 and FMA.
            return unsafe { backward_rows_avx2(input, out) };
        }
    }
    backward_rows_of::<false>(input, out);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn backward_rows_avx512(input: RowsIn, out: RowsOut) {
    backward_rows_of::<true>(input, out);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn backward_rows_avx2(input: RowsIn, out: RowsOut) {
    backward_rows_of::<true>(input, out);
}

/// The row loop of [`backward_rows`], in portable code written to vectorise.
#[inline(always)]
fn backward_rows_of<const FMA: bool>(input: RowsIn, out: RowsOut) {
    let RowsIn {
        x,
        dy,
        d,
        norm: [gamma, beta],
        film,
    } = input;
    let RowsOut { dx, mut dfilm, dnorm } = out;
    let (dgamma, dbeta) = dnorm.split_at_mut(d);
    let n = d as f32;
    let rows = x.chunks_exact(d).zip(dy.chunks_exact(d)).zip(dx.chunks_exact_mut(d));
    for (i, ((x, dy), dx)) in rows.enumerate() {
        let mean = lane_sum(x, |v| v) / n;
        let var = lane_sum(x, |v| (v - mean) * (v - mean)) / n;
        let inv = 1.0 / (var + EPSILON).sqrt();
        let xh = |v: f32| (v - mean) * inv;
        // `dx` holds ∂h, then ∂x̂, then ∂x.
        match (film, dfilm.as_mut()) {
            (Some(([scale, shift], group)), Some([dscale, dshift])) => {
                let k = i / group * d..(i / group + 1) * d;
                let film = scale[k.clone()].iter().zip(&shift[k.clone()]);
                let dfilm = dscale[k.clone()].iter_mut().zip(&mut dshift[k]);
                let terms = dx.iter_mut().zip(x).zip(dy).zip(gamma.iter().zip(beta)).zip(film).zip(dfilm);
                for (((((dh, &x), &dy), (&g, &b)), (&s, &t)), (ds, dt)) in terms {
                    let h = madd::<FMA>(xh(x), g, b);
                    let du = dy * gelu_derivative::<FMA>(madd::<FMA>(h, s, t));
                    *ds += du * h;
                    *dt += du;
                    *dh = du * s;
                }
            }
            _ => {
                for (((dh, &x), &dy), (&g, &b)) in dx.iter_mut().zip(x).zip(dy).zip(gamma.iter().zip(beta)) {
                    *dh = dy * gelu_derivative::<FMA>(madd::<FMA>(xh(x), g, b));
                }
            }
        }
        for (((dh, &x), &g), (dg, db)) in dx.iter_mut().zip(x).zip(gamma).zip(dgamma.iter_mut().zip(dbeta.iter_mut())) {
            *dg += *dh * xh(x);
            *db += *dh;
            *dh *= g;
        }
        let mean_g = lane_sum(dx, |v| v) / n;
        let mean_gx = lane_sum_of_products(dx, x, |g, v| g * xh(v)) / n;
        for (dx, &x) in dx.iter_mut().zip(x) {
            *dx = inv * (*dx - mean_g - xh(x) * mean_gx);
        }
    }
}

/// `y`'s `d`-wide rows, numbered from `first`, cut into runs that each stay within one group of
/// `group` rows, each with its group's index.
fn split_at_groups(y: &mut [f32], d: usize, first: usize, group: usize) -> impl Iterator<Item = (usize, &mut [f32])> {
    let mut rest = y;
    let mut r = first;
    std::iter::from_fn(move || {
        if rest.is_empty() {
            return None;
        }
        let rows = (group - r % group).min(rest.len() / d);
        let (run, tail) = std::mem::take(&mut rest).split_at_mut(rows * d);
        rest = tail;
        let k = r / group;
        r += rows;
        Some((k, run))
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
    // The closure inherits the function's AVX-512F, which `normalize_block` needs.
    norm_gelu_sweeps::<true>(y, d, |block| avx512::normalize_block(block, d, norm, film));
}

/// [`norm_gelu_rows`] compiled for AVX2: the builds target baseline x86-64 (SSE2), where the
/// loops vectorise only 4 wide.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn norm_gelu_avx2(y: &mut [f32], d: usize, norm: [&[f32]; 2], film: Option<[&[f32]; 2]>) {
    norm_gelu_rows::<true>(y, d, norm, film);
}

/// The pass in portable code, a row at a time, written so that every loop vectorises: sums over
/// independent lanes, and a branch-free GELU whose erf is a polynomial rather than a libm call.
#[inline(always)]
fn norm_gelu_rows<const FMA: bool>(y: &mut [f32], d: usize, norm: [&[f32]; 2], film: Option<[&[f32]; 2]>) {
    norm_gelu_sweeps::<FMA>(y, d, |block| {
        for row in block.chunks_mut(d) {
            normalize_row::<FMA>(row, norm, film);
        }
    });
}

/// The pass over sweeps of about [`SWEEP`] elements, a whole number of blocks of [`LANES`] rows:
/// `normalize_block` normalises each block's rows in place (moments, then both affine maps), and
/// then GELU runs over the sweep.
#[inline(always)]
fn norm_gelu_sweeps<const FMA: bool>(y: &mut [f32], d: usize, mut normalize_block: impl FnMut(&mut [f32])) {
    let sweep_rows = (SWEEP / d).max(1).next_multiple_of(LANES);
    for sweep in y.chunks_mut(sweep_rows * d) {
        sweep.chunks_mut(LANES * d).for_each(&mut normalize_block);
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

/// Vector lanes of the row sums, and rows per block of the AVX-512 pass.
const LANES: usize = 16;

/// Σ f(x) over 16 independent partial sums, which the compiler keeps in vector registers (a
/// single running f32 sum cannot be reordered, so it stays scalar).
#[inline(always)]
fn lane_sum(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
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

/// Σ f(aᵢ, bᵢ) over 16 independent partial sums, as [`lane_sum`].
#[inline(always)]
fn lane_sum_of_products(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32) -> f32 {
    let mut acc = [0.0f32; LANES];
    let (chunks_a, chunks_b) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let rest: f32 = chunks_a.remainder().iter().zip(chunks_b.remainder()).map(|(&a, &b)| f(a, b)).sum();
    for (ca, cb) in chunks_a.zip(chunks_b) {
        for ((s, &a), &b) in acc.iter_mut().zip(ca).zip(cb) {
            *s += f(a, b);
        }
    }
    acc.iter().sum::<f32>() + rest
}

/// The AVX-512 pass's block normaliser: [`normalize_row`] for up to 16 rows at once, with the
/// same operations in the same order, so the same bits (the tests compare the two passes).
///
/// # Why
///
/// A row's moments are two chains of dependent adds (its 16 lane sums added one after another,
/// for the mean and then the variance) with a square root and a division behind them, and at the
/// denoiser's widths of 8 to 128 a row is too short to hide them; rows narrower than 16 also fall
/// to scalar loops. Here the chains of 16 rows run side by side, one row per vector lane: a row's
/// lane sums are gathered across rows, and a narrow row's elements are gathered column by column
/// (`cargo bench --bench diffusion -- norm_gelu` times the pass at the denoiser's widths).
#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    use super::{EPSILON, LANES};

    /// Normalises the `d`-wide rows of `block` (at most [`LANES`]) in place:
    /// ((y − mean)·inv)·γ + β, then ·scale + shift with `film`, with FMA.
    #[target_feature(enable = "avx512f")]
    pub(super) fn normalize_block(block: &mut [f32], d: usize, [gamma, beta]: [&[f32]; 2], film: Option<[&[f32]; 2]>) {
        let count = block.len() / d;
        debug_assert!((1..=LANES).contains(&count) && block.len() == count * d);
        // Lane r reads row r; the lanes past the block read its last row, and are discarded.
        let rows: [i32; LANES] = std::array::from_fn(|r| (r.min(count - 1) * d) as i32);
        // SAFETY: `rows` holds offsets of rows of `block`, and the sums read columns 0..d.
        let (mean, inv) = unsafe {
            let rows = _mm512_loadu_epi32(rows.as_ptr());
            let n = _mm512_set1_ps(d as f32);
            let mean = _mm512_div_ps(lane_sums(block, d, count, rows, None), n);
            let var = _mm512_div_ps(lane_sums(block, d, count, rows, Some(mean)), n);
            let inv = _mm512_div_ps(_mm512_set1_ps(1.0), _mm512_sqrt_ps(_mm512_add_ps(var, _mm512_set1_ps(EPSILON))));
            (to_array(mean), to_array(inv))
        };
        let full = d / LANES * LANES;
        let tail: __mmask16 = ((1u32 << (d - full)) - 1) as u16;
        for (r, row) in block.chunks_exact_mut(d).enumerate() {
            let (m, i) = (_mm512_set1_ps(mean[r]), _mm512_set1_ps(inv[r]));
            let mut k = 0;
            while k < d {
                let lanes = if k < full { u16::MAX } else { tail };
                // SAFETY: the masked lanes are k..min(k + 16, d), inside the row and the maps.
                unsafe {
                    let load = |p: &[f32]| _mm512_maskz_loadu_ps(lanes, p.as_ptr().add(k));
                    let mut h = _mm512_fmadd_ps(_mm512_mul_ps(_mm512_sub_ps(load(row), m), i), load(gamma), load(beta));
                    if let Some([scale, shift]) = film {
                        h = _mm512_fmadd_ps(h, load(scale), load(shift));
                    }
                    _mm512_mask_storeu_ps(row.as_mut_ptr().add(k), lanes, h);
                }
                k += LANES;
            }
        }
    }

    /// [`super::lane_sum`] of every row of `block`, row r in lane r, with f(x) = x (`center`
    /// None) or (x − center_r)²: the full chunks' 16 partial sums per row, added one after
    /// another from −0.0 (as `Iterator::sum` starts), plus the remainder's sum from −0.0.
    ///
    /// # Safety
    /// `rows` are the offsets of `d`-wide rows of `block`; its first `count` are the block's.
    #[target_feature(enable = "avx512f")]
    unsafe fn lane_sums(block: &[f32], d: usize, count: usize, rows: __m512i, center: Option<__m512>) -> __m512 {
        let f = |v: __m512, c: __m512| match center {
            Some(_) => {
                let t = _mm512_sub_ps(v, c);
                _mm512_mul_ps(t, t)
            }
            None => v,
        };
        let full = d / LANES * LANES;
        let centers = center.map_or([0.0; LANES], |c| to_array(c));
        // Lane j of partials[r] is row r's partial sum j; the rows past `count` stay 0.
        let mut partials = [[0.0f32; LANES]; LANES];
        let mut sums = _mm512_setzero_ps();
        if full > 0 {
            for (r, partial) in partials.iter_mut().enumerate().take(count) {
                let c = _mm512_set1_ps(centers[r]);
                let mut acc = _mm512_setzero_ps();
                for k in (0..full).step_by(LANES) {
                    // SAFETY: row r's elements k..k + 16 lie within its first `full`.
                    acc = _mm512_add_ps(acc, f(unsafe { _mm512_loadu_ps(block.as_ptr().add(r * d + k)) }, c));
                }
                // SAFETY: a partial is 16 floats.
                unsafe { _mm512_storeu_ps(partial.as_mut_ptr(), acc) };
            }
            // Partial j of every row: the column j of `partials`, 16 floats apart.
            let column = _mm512_setr_epi32(0, 16, 32, 48, 64, 80, 96, 112, 128, 144, 160, 176, 192, 208, 224, 240);
            sums = _mm512_set1_ps(-0.0);
            for j in 0..LANES {
                let at = _mm512_add_epi32(column, _mm512_set1_epi32(j as i32));
                // SAFETY: the offsets are below 256, inside `partials`.
                sums = _mm512_add_ps(sums, unsafe { _mm512_i32gather_ps::<4>(at, partials.as_ptr().cast()) });
            }
        }
        // Without full chunks the sum of the 16 zero partials from −0.0 is +0.0: `sums` as set.
        let mut rests = _mm512_set1_ps(-0.0);
        let c = center.unwrap_or_else(|| _mm512_setzero_ps());
        for k in full..d {
            let at = _mm512_add_epi32(rows, _mm512_set1_epi32(k as i32));
            // SAFETY: every offset is a row's start plus a column below d (the caller's `rows`).
            rests = _mm512_add_ps(rests, f(unsafe { _mm512_i32gather_ps::<4>(at, block.as_ptr()) }, c));
        }
        _mm512_add_ps(sums, rests)
    }

    #[target_feature(enable = "avx512f")]
    fn to_array(v: __m512) -> [f32; LANES] {
        let mut out = [0.0; LANES];
        // SAFETY: `out` is 16 floats.
        unsafe { _mm512_storeu_ps(out.as_mut_ptr(), v) };
        out
    }
}

#[cfg(test)]
mod tests {
    use super::norm_gelu_rows;

    /// The AVX-512 pass against the portable one a row at a time, bit for bit: widths around the
    /// lane count and the denoiser's, row counts around the block of 16 and the sweep, with and
    /// without FiLM; one row is all −0.0, where the sums' starting value shows. (Without
    /// AVX-512 there is nothing to compare.)
    #[test]
    fn avx512_pass_is_the_row_at_a_time_bits() {
        #[cfg(target_arch = "x86_64")]
        {
            if !std::arch::is_x86_feature_detected!("avx512f") {
                eprintln!("no AVX-512F on this CPU: nothing to compare");
                return;
            }
            use rand::RngExt;
            let mut rng = crate::rng::seeded(7);
            let mut uniform = move || rng.random_range(-3.0f32..3.0);
            for d in (1..=40).chain([47, 64, 100, 127, 128, 129, 256, 300]) {
                for rows in [1, 2, 15, 16, 17, 33, 50, 64, 100] {
                    let mut x: Vec<f32> = (0..rows * d).map(|_| uniform()).collect();
                    x[..d].fill(-0.0);
                    let params: Vec<Vec<f32>> = (0..4).map(|_| (0..d).map(|_| uniform()).collect()).collect();
                    let norm = [&params[0][..], &params[1][..]];
                    for film in [None, Some([&params[2][..], &params[3][..]])] {
                        let (mut wide, mut portable) = (x.clone(), x.clone());
                        // SAFETY: the CPU has AVX-512F (checked above).
                        unsafe { super::norm_gelu_avx512(&mut wide, d, norm, film) };
                        norm_gelu_rows::<true>(&mut portable, d, norm, film);
                        let bits = |v: &[f32]| v.iter().map(|v| v.to_bits()).collect::<Vec<u32>>();
                        assert_eq!(bits(&wide), bits(&portable), "d {d}, {rows} rows, FiLM {}", film.is_some());
                    }
                }
            }
        }
    }
}
