//! One GRU direction over a whole sequence as a single fused CPU operation, forward and
//! backward, registered with burn as a custom autodiff op for the flex backend; and both
//! directions of a bidirectional layer as one op, run side by side.
//!
//! # Why
//!
//! Composed from burn tensor ops, a GRU step is about fifteen kernels (slices, sigmoids, products,
//! sums), each allocating its output and each recorded in the autodiff graph; the backward pass
//! then runs one small weight-gradient matmul per step and adds the results up. On flex the
//! elementwise kernels also run on one thread. Here:
//!
//! - the gate arithmetic of a step is one pass over `[B, H]`, split over the rayon pool by batch rows;
//! - the forward pass runs one `[B, H] × [H, 3H]` matmul per step (the recurrence) and one input
//!   projection for the whole sequence;
//! - the backward pass runs one `[B, 3H] × [3H, H]` matmul per step (the gradient through the
//!   recurrence) and computes every weight gradient and the input gradient as one large matmul
//!   over all T·B rows, where the matmul kernel is most efficient;
//! - a bidirectional layer runs its two directions at once, one on each half of the pool
//!   ([`GruKernelBackend::gru_bidirectional`]), instead of splitting each direction's small steps
//!   over every thread.
//!
//! The equations are [`super::gru`]'s (PyTorch's `nn.GRU`); the gradients are derived in
//! [`backward`]. `tests/gru.rs` checks this kernel against the composed implementation and
//! against finite differences.

use burn::backend::autodiff::NodeId;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, ExtensionType, Flex, backend_extension};
use burn::tensor::Tensor;
use rayon::prelude::*;
use std::sync::Arc;

use super::dense::{Mat, column_sums, matmul};
use super::fastmath::exp;
use super::flex::{dense, slice, tensor as flex_tensor};

/// Sizes of one direction's problem.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dims {
    /// Time steps T.
    pub time: usize,
    /// Batch rows B.
    pub batch: usize,
    /// Input features per step.
    pub input: usize,
    /// Hidden size H.
    pub hidden: usize,
}

/// The forward pass's by-products that the backward pass needs, per step (time order) and
/// batch row: the gates r, z, n and the hidden side's candidate term W_hn h + b_hn, side by
/// side as `[T·B, 4H]`.
#[derive(Clone, Debug)]
pub struct Saved(Arc<Vec<f32>>);

/// One value per operand of a GRU direction, in the op's order. Row-major shapes: `x`
/// `[T·B, in]` time-major (row `t·B + b`), `w_ih` `[in, 3H]` and `w_hh` `[H, 3H]` with gates r,
/// z, n side by side, biases `[3H]`, `h0` `[B, H]`.
#[derive(Clone, Copy, Debug)]
pub struct PerOperand<T> {
    /// The input sequence.
    pub x: T,
    /// Input-side weight.
    pub w_ih: T,
    /// Hidden-side weight.
    pub w_hh: T,
    /// Input-side bias.
    pub b_ih: T,
    /// Hidden-side bias.
    pub b_hh: T,
    /// Initial hidden state.
    pub h0: T,
}

impl<T> PerOperand<T> {
    /// `[x, w_ih, w_hh, b_ih, b_hh, h0]`.
    pub fn into_array(self) -> [T; 6] {
        [self.x, self.w_ih, self.w_hh, self.b_ih, self.b_hh, self.h0]
    }

    /// `f` applied to every operand.
    pub fn map<U>(self, f: impl FnMut(T) -> U) -> PerOperand<U> {
        let [x, w_ih, w_hh, b_ih, b_hh, h0] = self.into_array().map(f);
        PerOperand {
            x,
            w_ih,
            w_hh,
            b_ih,
            b_hh,
            h0,
        }
    }
}

/// The operands' values.
pub type Operands<'a> = PerOperand<&'a [f32]>;

/// The gradients with respect to the operands, shaped as them (`x` empty when not asked for).
pub type Grads = PerOperand<Vec<f32>>;

/// Rows per rayon task in the elementwise passes: about 16k values, enough to outweigh the
/// task's cost.
fn rows_per_task(width: usize) -> usize {
    (16_384 / width.max(1)).max(1)
}

/// σ(x) = 1 / (1 + e^−x), with the vectorisable [`exp`].
#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// The time step processed `i`-th: `i`, or `T − 1 − i` for the reverse direction.
fn step(i: usize, time: usize, reverse: bool) -> usize {
    if reverse { time - 1 - i } else { i }
}

/// Runs one direction. Returns the hidden state after every step, `[T·B, H]` in time order (not
/// processing order), and, when `save`, what [`backward`] needs.
pub fn forward(d: Dims, op: Operands, reverse: bool, save: bool) -> (Vec<f32>, Option<Saved>) {
    let (time, batch, input, h) = (d.time, d.batch, d.input, d.hidden);
    let rows = time * batch;
    // Input projections of every step at once; the gate pass adds their bias.
    let mut gi = vec![0.0f32; rows * 3 * h];
    matmul(&mut gi, Mat::new(op.x, rows, input), Mat::new(op.w_ih, input, 3 * h), false);

    let mut out = vec![0.0f32; rows * h];
    let mut saved = if save { vec![0.0f32; rows * 4 * h] } else { Vec::new() };
    let mut gh = vec![0.0f32; batch * 3 * h];
    let mut h_prev = op.h0.to_vec();
    for i in 0..time {
        let t = step(i, time, reverse);
        for row in gh.chunks_exact_mut(3 * h) {
            row.copy_from_slice(op.b_hh);
        }
        matmul(&mut gh, Mat::new(&h_prev, batch, h), Mat::new(op.w_hh, h, 3 * h), true);
        let block = t * batch..(t + 1) * batch;
        let out_t = &mut out[block.start * h..block.end * h];
        let gi_t = &gi[block.start * 3 * h..block.end * 3 * h];
        let task = rows_per_task(h);
        let rows_of_step = out_t
            .par_chunks_mut(task * h)
            .zip(gi_t.par_chunks(task * 3 * h))
            .zip(gh.par_chunks(task * 3 * h))
            .zip(h_prev.par_chunks(task * h));
        if save {
            let saved_t = &mut saved[block.start * 4 * h..block.end * 4 * h];
            rows_of_step
                .zip(saved_t.par_chunks_mut(task * 4 * h))
                .for_each(|((((o, gi), gh), hp), sv)| gates_forward(op.b_ih, o, gi, gh, hp, Some(sv)));
        } else {
            rows_of_step.for_each(|(((o, gi), gh), hp)| gates_forward(op.b_ih, o, gi, gh, hp, None));
        }
        h_prev.copy_from_slice(out_t);
    }
    (out, save.then(|| Saved(Arc::new(saved))))
}

/// One step's gate arithmetic for a block of batch rows: `out = n + z·(h_prev − n)` from the
/// input (`gi`, without its bias `b_ih`) and hidden (`gh`) projections, `[rows, 3H]` each;
/// `saved` `[rows, 4H]` receives r, z, n and the hidden candidate term.
fn gates_forward(b_ih: &[f32], out: &mut [f32], gi: &[f32], gh: &[f32], h_prev: &[f32], saved: Option<&mut [f32]>) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F, the only feature the copy is compiled for.
            return unsafe { gates_forward_avx512(b_ih, out, gi, gh, h_prev, saved) };
        }
    }
    gates_forward_rows(b_ih, out, gi, gh, h_prev, saved);
}

/// [`gates_forward_rows`] compiled for AVX-512, where its loop runs 16 lanes at a time. The
/// arithmetic is the same elementwise IEEE operations, so the bits are the same as without.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn gates_forward_avx512(b_ih: &[f32], out: &mut [f32], gi: &[f32], gh: &[f32], h_prev: &[f32], saved: Option<&mut [f32]>) {
    gates_forward_rows(b_ih, out, gi, gh, h_prev, saved);
}

#[inline(always)]
fn gates_forward_rows(b_ih: &[f32], out: &mut [f32], gi: &[f32], gh: &[f32], h_prev: &[f32], mut saved: Option<&mut [f32]>) {
    let h = b_ih.len() / 3;
    let bias = thirds(b_ih, h);
    for b in 0..out.len() / h {
        let gi = thirds(&gi[b * 3 * h..(b + 1) * 3 * h], h);
        let gh = thirds(&gh[b * 3 * h..(b + 1) * 3 * h], h);
        let (o, hp) = (&mut out[b * h..(b + 1) * h], &h_prev[b * h..(b + 1) * h]);
        match saved.as_deref_mut() {
            Some(s) => {
                let (s_r, rest) = s[b * 4 * h..(b + 1) * 4 * h].split_at_mut(h);
                let (s_z, rest) = rest.split_at_mut(h);
                let (s_n, s_ghn) = rest.split_at_mut(h);
                for j in 0..h {
                    let [r, z, n] = gate(j, gi, bias, gh);
                    (s_r[j], s_z[j], s_n[j], s_ghn[j]) = (r, z, n, gh[2][j]);
                    o[j] = n + z * (hp[j] - n);
                }
            }
            None => {
                for j in 0..h {
                    let [_, z, n] = gate(j, gi, bias, gh);
                    o[j] = n + z * (hp[j] - n);
                }
            }
        }
    }
}

/// The r, z and n gates of hidden unit `j`.
#[inline(always)]
fn gate(j: usize, gi: [&[f32]; 3], bias: [&[f32]; 3], gh: [&[f32]; 3]) -> [f32; 3] {
    let r = sigmoid((gi[0][j] + bias[0][j]) + gh[0][j]);
    let z = sigmoid((gi[1][j] + bias[1][j]) + gh[1][j]);
    // tanh(a) = 2σ(2a) − 1: one exp, and exact in both tails.
    let n = 2.0 * sigmoid(2.0 * ((gi[2][j] + bias[2][j]) + r * gh[2][j])) - 1.0;
    [r, z, n]
}

/// `v` (3·`h` long) as its r, z and n thirds.
#[inline(always)]
fn thirds(v: &[f32], h: usize) -> [&[f32]; 3] {
    let (r, zn) = v.split_at(h);
    let (z, n) = zn.split_at(h);
    [r, z, &n[..h]]
}

/// Gradients of a loss L with respect to every operand, given `dout` = ∂L/∂out `[T·B, H]`
/// (time order) and the forward pass's `out` and `saved`.
///
/// With g = ∂L/∂h' (from `dout` and from the later steps) and h' = n + z·(h − n):
///
/// ```text
/// ∂a_n = g·(1 − z)·(1 − n²)          a_n = gi_n + r·gh_n,  n = tanh(a_n)
/// ∂a_z = g·(h − n)·z·(1 − z)         a_z = gi_z + gh_z,    z = σ(a_z)
/// ∂a_r = ∂a_n·gh_n·r·(1 − r)         a_r = gi_r + gh_r,    r = σ(a_r)
/// ∂gi  = [∂a_r, ∂a_z, ∂a_n]          ∂gh = [∂a_r, ∂a_z, r·∂a_n]
/// ∂h   = g·z + ∂gh·W_hhᵀ             (to the previous step)
/// ```
///
/// Then over all steps at once: ∂W_ih = xᵀ·∂GI, ∂W_hh = H_prevᵀ·∂GH, the biases' gradients are
/// the column sums of ∂GI and ∂GH, and ∂x = ∂GI·W_ihᵀ (only when `want_x`).
pub fn backward(d: Dims, op: Operands, reverse: bool, out: &[f32], saved: &Saved, dout: &[f32], want_x: bool) -> Grads {
    let (time, batch, input, h) = (d.time, d.batch, d.input, d.hidden);
    let rows = time * batch;
    let saved = saved.0.as_slice();
    let mut dgi = vec![0.0f32; rows * 3 * h];
    let mut dgh = vec![0.0f32; rows * 3 * h];
    // The state each step started from, in time order: what ∂W_hh multiplies.
    let mut h_prev = vec![0.0f32; rows * h];
    let mut dh = vec![0.0f32; batch * h];
    let mut dh_prev = vec![0.0f32; batch * h];
    let block = |t: usize, width: usize| t * batch * width..(t + 1) * batch * width;
    for i in (0..time).rev() {
        let t = step(i, time, reverse);
        let hp: &[f32] = if i == 0 {
            op.h0
        } else {
            &out[block(step(i - 1, time, reverse), h)]
        };
        h_prev[block(t, h)].copy_from_slice(hp);
        let task = rows_per_task(h);
        dgi[block(t, 3 * h)]
            .par_chunks_mut(task * 3 * h)
            .zip(dgh[block(t, 3 * h)].par_chunks_mut(task * 3 * h))
            .zip(dh_prev.par_chunks_mut(task * h))
            .zip(dh.par_chunks(task * h))
            .zip(dout[block(t, h)].par_chunks(task * h))
            .zip(saved[block(t, 4 * h)].par_chunks(task * 4 * h))
            .zip(hp.par_chunks(task * h))
            .for_each(|((((((dgi, dgh), dh_prev), dh), dout), sv), hp)| gates_backward(h, dgi, dgh, dh_prev, dh, dout, sv, hp));
        matmul(
            &mut dh_prev,
            Mat::new(&dgh[block(t, 3 * h)], batch, 3 * h),
            Mat::new(op.w_hh, h, 3 * h).t(),
            true,
        );
        std::mem::swap(&mut dh, &mut dh_prev);
    }

    let mut w_ih = vec![0.0f32; input * 3 * h];
    matmul(&mut w_ih, Mat::new(op.x, rows, input).t(), Mat::new(&dgi, rows, 3 * h), false);
    let mut w_hh = vec![0.0f32; h * 3 * h];
    matmul(&mut w_hh, Mat::new(&h_prev, rows, h).t(), Mat::new(&dgh, rows, 3 * h), false);
    let mut x = Vec::new();
    if want_x {
        x = vec![0.0f32; rows * input];
        matmul(&mut x, Mat::new(&dgi, rows, 3 * h), Mat::new(op.w_ih, input, 3 * h).t(), false);
    }
    PerOperand {
        x,
        w_ih,
        w_hh,
        b_ih: column_sums(&dgi, 3 * h),
        b_hh: column_sums(&dgh, 3 * h),
        h0: dh,
    }
}

/// One step's gradient arithmetic for a block of batch rows (see [`backward`]): fills `dgi`,
/// `dgh` and the direct part g·z of `dh_prev` from `dh` (later steps) + `dout` (this step's output).
#[allow(clippy::too_many_arguments)]
fn gates_backward(
    h: usize,
    dgi: &mut [f32],
    dgh: &mut [f32],
    dh_prev: &mut [f32],
    dh: &[f32],
    dout: &[f32],
    saved: &[f32],
    h_prev: &[f32],
) {
    for b in 0..dh.len() / h {
        let (dgi, dgh) = (&mut dgi[b * 3 * h..(b + 1) * 3 * h], &mut dgh[b * 3 * h..(b + 1) * 3 * h]);
        let sv = &saved[b * 4 * h..(b + 1) * 4 * h];
        let rows = b * h..(b + 1) * h;
        let (dh_prev, dh, dout, hp) = (&mut dh_prev[rows.clone()], &dh[rows.clone()], &dout[rows.clone()], &h_prev[rows]);
        for j in 0..h {
            let (r, z, n, ghn) = (sv[j], sv[h + j], sv[2 * h + j], sv[3 * h + j]);
            let g = dh[j] + dout[j];
            let da_n = g * (1.0 - z) * (1.0 - n * n);
            let da_z = g * (hp[j] - n) * z * (1.0 - z);
            let da_r = da_n * ghn * r * (1.0 - r);
            dgi[j] = da_r;
            dgi[h + j] = da_z;
            dgi[2 * h + j] = da_n;
            dgh[j] = da_r;
            dgh[h + j] = da_z;
            dgh[2 * h + j] = r * da_n;
            dh_prev[j] = g * z;
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The burn custom op.

/// The operands of [`GruKernelBackend::gru_direction`], as backend tensors.
#[derive(ExtensionType)]
pub struct GruInputs<B: Backend> {
    /// `[T·B, in]`, time-major.
    pub x: FloatTensor<B>,
    /// `[in, 3H]`.
    pub w_ih: FloatTensor<B>,
    /// `[H, 3H]`.
    pub w_hh: FloatTensor<B>,
    /// `[3H]`.
    pub b_ih: FloatTensor<B>,
    /// `[3H]`.
    pub b_hh: FloatTensor<B>,
    /// `[B, H]`.
    pub h0: FloatTensor<B>,
}

/// The operands of [`GruKernelBackend::gru_bidirectional`]: one input sequence, and each
/// direction's weights, biases and initial state, shaped as in [`GruInputs`].
#[derive(ExtensionType)]
pub struct BiGruInputs<B: Backend> {
    /// `[T·B, in]`, time-major, read by both directions.
    pub x: FloatTensor<B>,
    /// The forward direction's `[in, 3H]` input-side weight.
    pub fwd_w_ih: FloatTensor<B>,
    /// The forward direction's `[H, 3H]` hidden-side weight.
    pub fwd_w_hh: FloatTensor<B>,
    /// The forward direction's `[3H]` input-side bias.
    pub fwd_b_ih: FloatTensor<B>,
    /// The forward direction's `[3H]` hidden-side bias.
    pub fwd_b_hh: FloatTensor<B>,
    /// The forward direction's `[B, H]` initial state.
    pub fwd_h0: FloatTensor<B>,
    /// The reverse direction's `[in, 3H]` input-side weight.
    pub bwd_w_ih: FloatTensor<B>,
    /// The reverse direction's `[H, 3H]` hidden-side weight.
    pub bwd_w_hh: FloatTensor<B>,
    /// The reverse direction's `[3H]` input-side bias.
    pub bwd_b_ih: FloatTensor<B>,
    /// The reverse direction's `[3H]` hidden-side bias.
    pub bwd_b_hh: FloatTensor<B>,
    /// The reverse direction's `[B, H]` initial state.
    pub bwd_h0: FloatTensor<B>,
}

/// GRU directions over a sequence, on flex with and without autodiff.
#[backend_extension(Flex, Autodiff)]
pub trait GruKernelBackend: Backend {
    /// Every step's hidden state `[T·B, H]` (time order); `reverse` runs over T−1, …, 0.
    fn gru_direction(#[extension_type] inputs: GruInputs<Self>, reverse: bool) -> FloatTensor<Self>;

    /// Both directions of a bidirectional layer at once, each on its own share of the threads:
    /// every step's states `[T·B, 2H]` (time order), the forward direction's in the first H
    /// columns. One after the other, each direction's small per-step products and gate passes
    /// were split over the two cores and waited on each other 30 times a pass; side by side they
    /// took 26–31% less time (the VAE's layer shapes, forward and backward).
    fn gru_bidirectional(#[extension_type] inputs: BiGruInputs<Self>) -> FloatTensor<Self>;
}

/// flex tensors made dense (contiguous from offset 0), with the problem's sizes.
#[derive(Clone)]
struct Dense {
    dims: Dims,
    tensors: PerOperand<FlexTensor>,
}

impl std::fmt::Debug for Dense {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Dense({:?})", self.dims)
    }
}

impl Dense {
    fn new(tensors: PerOperand<FlexTensor>) -> Self {
        use burn::backend::TensorMetadata;
        let [batch, hidden] = tensors.h0.shape().dims();
        let [rows, input] = tensors.x.shape().dims();
        Self {
            dims: Dims {
                time: rows / batch,
                batch,
                input,
                hidden,
            },
            tensors: tensors.map(dense),
        }
    }

    fn operands(&self) -> Operands<'_> {
        let t = &self.tensors;
        PerOperand {
            x: &t.x,
            w_ih: &t.w_ih,
            w_hh: &t.w_hh,
            b_ih: &t.b_ih,
            b_hh: &t.b_hh,
            h0: &t.h0,
        }
        .map(slice)
    }

    /// The operands' shapes, in [`PerOperand`] order.
    fn shapes(&self) -> PerOperand<Vec<usize>> {
        let Dims {
            time,
            batch,
            input,
            hidden,
        } = self.dims;
        PerOperand {
            x: vec![time * batch, input],
            w_ih: vec![input, 3 * hidden],
            w_hh: vec![hidden, 3 * hidden],
            b_ih: vec![3 * hidden],
            b_hh: vec![3 * hidden],
            h0: vec![batch, hidden],
        }
    }
}

impl<B: Backend> GruInputs<B> {
    fn per_operand(self) -> PerOperand<FloatTensor<B>> {
        PerOperand {
            x: self.x,
            w_ih: self.w_ih,
            w_hh: self.w_hh,
            b_ih: self.b_ih,
            b_hh: self.b_hh,
            h0: self.h0,
        }
    }
}

impl<B: Backend> BiGruInputs<B> {
    /// The operands of each direction, `x` in both.
    fn per_direction(self) -> [PerOperand<FloatTensor<B>>; 2] {
        [
            PerOperand {
                x: self.x.clone(),
                w_ih: self.fwd_w_ih,
                w_hh: self.fwd_w_hh,
                b_ih: self.fwd_b_ih,
                b_hh: self.fwd_b_hh,
                h0: self.fwd_h0,
            },
            PerOperand {
                x: self.x,
                w_ih: self.bwd_w_ih,
                w_hh: self.bwd_w_hh,
                b_ih: self.bwd_b_ih,
                b_hh: self.bwd_b_hh,
                h0: self.bwd_h0,
            },
        ]
    }
}

/// Both directions' [`Dense`] operands, the input made dense once and shared.
fn dense_pair([fwd, bwd]: [PerOperand<FlexTensor>; 2]) -> [Dense; 2] {
    let x = dense(fwd.x);
    [Dense::new(PerOperand { x: x.clone(), ..fwd }), Dense::new(PerOperand { x, ..bwd })]
}

/// [`forward`] of both directions side by side.
fn forward_pair(pair: &[Dense; 2], save: bool) -> [(Vec<f32>, Option<Saved>); 2] {
    let [f, b] = pair;
    let (f, b) = rayon::join(
        || forward(f.dims, f.operands(), false, save),
        || forward(b.dims, b.operands(), true, save),
    );
    [f, b]
}

/// The two directions' states `[T·B, H]` each, side by side as the layer's `[T·B, 2H]` output.
fn side_by_side(fwd: &[f32], bwd: &[f32], d: Dims) -> FlexTensor {
    let mut out = Vec::with_capacity(2 * fwd.len());
    for (f, b) in fwd.chunks_exact(d.hidden).zip(bwd.chunks_exact(d.hidden)) {
        out.extend_from_slice(f);
        out.extend_from_slice(b);
    }
    flex_tensor(out, [d.time * d.batch, 2 * d.hidden])
}

impl GruKernelBackend for Flex {
    fn gru_direction(p: GruInputs<Self>, reverse: bool) -> FlexTensor {
        let d = Dense::new(p.per_operand());
        let (out, _) = forward(d.dims, d.operands(), reverse, false);
        flex_tensor(out, [d.dims.time * d.dims.batch, d.dims.hidden])
    }

    fn gru_bidirectional(p: BiGruInputs<Self>) -> FlexTensor {
        let pair = dense_pair(p.per_direction());
        let [(f, _), (b, _)] = forward_pair(&pair, false);
        side_by_side(&f, &b, pair[0].dims)
    }
}

/// What the backward step keeps from the forward pass.
#[derive(Clone, Debug)]
struct GruState {
    inputs: Dense,
    out: FlexTensor,
    saved: Saved,
    reverse: bool,
}

#[derive(Debug)]
struct GruBackward;

impl Backward<Flex, 6> for GruBackward {
    type State = GruState;

    fn backward(self, ops: Ops<Self::State, 6>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let dout = dense(grads.consume::<Flex>(&ops.node));
        let GruState {
            inputs,
            out,
            saved,
            reverse,
        } = ops.state;
        let d = inputs.dims;
        let want_x = ops.parents[0].is_some();
        let g = backward(d, inputs.operands(), reverse, slice(&out), &saved, slice(&dout), want_x);
        let parents = ops.parents.map(|p| p.map(|node| node.id));
        register(grads, parents, g.into_array(), inputs.shapes().into_array());
    }
}

/// What the backward step of a bidirectional layer keeps: each direction's operands, states
/// (`[T·B, H]`) and by-products.
#[derive(Clone, Debug)]
struct BiGruState {
    inputs: [Dense; 2],
    outs: [Arc<Vec<f32>>; 2],
    saved: [Saved; 2],
}

#[derive(Debug)]
struct BiGruBackward;

impl Backward<Flex, 11> for BiGruBackward {
    type State = BiGruState;

    fn backward(self, ops: Ops<Self::State, 11>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let dout = dense(grads.consume::<Flex>(&ops.node));
        let BiGruState { inputs, outs, saved } = ops.state;
        let d = inputs[0].dims;
        let h = d.hidden;
        // Each direction's columns of ∂L/∂out, made contiguous.
        let mut douts = [Vec::with_capacity(d.time * d.batch * h), Vec::with_capacity(d.time * d.batch * h)];
        for row in slice(&dout).chunks_exact(2 * h) {
            douts[0].extend_from_slice(&row[..h]);
            douts[1].extend_from_slice(&row[h..]);
        }
        let want_x = ops.parents[0].is_some();
        let run = |i: usize| backward(d, inputs[i].operands(), i == 1, &outs[i], &saved[i], &douts[i], want_x);
        let (mut fwd, bwd) = rayon::join(|| run(0), || run(1));
        // x feeds both directions: its gradient is the sum of theirs.
        fwd.x.iter_mut().zip(&bwd.x).for_each(|(a, b)| *a += b);
        // In the op's operand order: x, then each direction's five (the reverse one's x is summed).
        let values = fwd.into_array().into_iter().chain(bwd.into_array().into_iter().skip(1));
        let [fs, bs] = [inputs[0].shapes(), inputs[1].shapes()];
        let shapes = fs.into_array().into_iter().chain(bs.into_array().into_iter().skip(1));
        register(grads, ops.parents.map(|p| p.map(|node| node.id)), values, shapes);
    }
}

/// Registers the gradient of each tracked operand (`parents`, its node's id where tracked) with
/// `grads`: `values` of `shapes`, in the same order.
fn register(
    grads: &mut Gradients,
    parents: impl IntoIterator<Item = Option<NodeId>>,
    values: impl IntoIterator<Item = Vec<f32>>,
    shapes: impl IntoIterator<Item = Vec<usize>>,
) {
    for ((id, values), shape) in parents.into_iter().zip(values).zip(shapes) {
        if let Some(id) = id {
            grads.register::<Flex>(id, flex_tensor(values, shape));
        }
    }
}

impl<C: CheckpointStrategy> GruKernelBackend for Autodiff<Flex, C> {
    fn gru_bidirectional(p: BiGruInputs<Self>) -> FloatTensor<Self> {
        let nodes = [
            p.x.node(),
            p.fwd_w_ih.node(),
            p.fwd_w_hh.node(),
            p.fwd_b_ih.node(),
            p.fwd_b_hh.node(),
            p.fwd_h0.node(),
            p.bwd_w_ih.node(),
            p.bwd_w_hh.node(),
            p.bwd_b_ih.node(),
            p.bwd_b_hh.node(),
            p.bwd_h0.node(),
        ];
        let pair = dense_pair(p.per_direction().map(|dir| dir.map(|t| t.into_primitive())));
        let d = pair[0].dims;
        match BiGruBackward.prepare::<C>(nodes).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let [(f, fs), (b, bs)] = forward_pair(&pair, true);
                let out = side_by_side(&f, &b, d);
                let state = BiGruState {
                    inputs: pair,
                    outs: [Arc::new(f), Arc::new(b)],
                    saved: [fs, bs].map(|s| s.expect("forward saves when asked to")),
                };
                prep.finish(state, out)
            }
            OpsKind::UnTracked(prep) => {
                let [(f, _), (b, _)] = forward_pair(&pair, false);
                prep.finish(side_by_side(&f, &b, d))
            }
        }
    }

    fn gru_direction(p: GruInputs<Self>, reverse: bool) -> FloatTensor<Self> {
        let p = p.per_operand();
        let nodes = [p.x.node(), p.w_ih.node(), p.w_hh.node(), p.b_ih.node(), p.b_hh.node(), p.h0.node()];
        let d = Dense::new(p.map(|t| t.into_primitive()));
        let shape = [d.dims.time * d.dims.batch, d.dims.hidden];
        match GruBackward.prepare::<C>(nodes).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (out, saved) = forward(d.dims, d.operands(), reverse, true);
                let out = flex_tensor(out, shape);
                let state = GruState {
                    inputs: d,
                    out: out.clone(),
                    saved: saved.expect("forward saves when asked to"),
                    reverse,
                };
                prep.finish(state, out)
            }
            OpsKind::UnTracked(prep) => {
                let (out, _) = forward(d.dims, d.operands(), reverse, false);
                prep.finish(flex_tensor(out, shape))
            }
        }
    }
}

/// The weights and biases of one direction, for [`run_direction`] and [`run_bidirectional`].
pub struct DirectionParams {
    /// `[in, 3H]`.
    pub w_ih: Tensor<2>,
    /// `[H, 3H]`.
    pub w_hh: Tensor<2>,
    /// `[3H]`.
    pub b_ih: Tensor<1>,
    /// `[3H]`.
    pub b_hh: Tensor<1>,
}

/// Both directions of a bidirectional layer through the fused kernel, side by side: `x`
/// `[T·B, in]` time-major, each direction's `h0` `[B, H]`; returns every step's states
/// `[T·B, 2H]` in time order, the forward direction's first. Gradients flow to every tracked
/// operand.
pub fn run_bidirectional(x: Tensor<2>, [fwd, bwd]: [(DirectionParams, Tensor<2>); 2]) -> Tensor<2> {
    let ((f, fh0), (b, bh0)) = (fwd, bwd);
    let inputs = BiGruInputs {
        x: x.into_dispatch(),
        fwd_w_ih: f.w_ih.into_dispatch(),
        fwd_w_hh: f.w_hh.into_dispatch(),
        fwd_b_ih: f.b_ih.into_dispatch(),
        fwd_b_hh: f.b_hh.into_dispatch(),
        fwd_h0: fh0.into_dispatch(),
        bwd_w_ih: b.w_ih.into_dispatch(),
        bwd_w_hh: b.w_hh.into_dispatch(),
        bwd_b_ih: b.b_ih.into_dispatch(),
        bwd_b_hh: b.b_hh.into_dispatch(),
        bwd_h0: bh0.into_dispatch(),
    };
    Tensor::from_dispatch(<Dispatch as GruKernelBackend>::gru_bidirectional(inputs))
}

/// One direction through the fused kernel: `x` `[T·B, in]` time-major, `h0` `[B, H]`; returns
/// every step's state `[T·B, H]` in time order. Gradients flow to every tracked operand.
pub fn run_direction(x: Tensor<2>, params: DirectionParams, h0: Tensor<2>, reverse: bool) -> Tensor<2> {
    let inputs = GruInputs {
        x: x.into_dispatch(),
        w_ih: params.w_ih.into_dispatch(),
        w_hh: params.w_hh.into_dispatch(),
        b_ih: params.b_ih.into_dispatch(),
        b_hh: params.b_hh.into_dispatch(),
        h0: h0.into_dispatch(),
    };
    Tensor::from_dispatch(<Dispatch as GruKernelBackend>::gru_direction(inputs, reverse))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sigmoid_saturates_cleanly() {
        // 0 or 1 to every digit a GRU state can hold, tanh = 2σ(2a) − 1 exactly −1, NaN kept.
        assert_eq!(sigmoid(1e6), 1.0);
        assert!(sigmoid(-1e6) < 1e-37);
        assert_eq!(2.0 * sigmoid(2.0 * -1e6) - 1.0, -1.0);
        assert!(sigmoid(f32::NAN).is_nan());
    }

    #[test]
    fn vectorised_gate_pass_has_the_portable_bits() {
        let (rows, h) = (5, 37);
        let values = |len: usize, salt: f32| -> Vec<f32> { (0..len).map(|i| 4.0 * ((i as f32 + salt) * 0.618_034).sin()).collect() };
        let (b_ih, gi, gh, hp) = (
            values(3 * h, 0.5),
            values(rows * 3 * h, 1.5),
            values(rows * 3 * h, 2.5),
            values(rows * h, 3.5),
        );
        let (mut out, mut saved) = (vec![0.0; rows * h], vec![0.0; rows * 4 * h]);
        gates_forward(&b_ih, &mut out, &gi, &gh, &hp, Some(&mut saved));
        let (mut out_ref, mut saved_ref) = (vec![0.0; rows * h], vec![0.0; rows * 4 * h]);
        gates_forward_rows(&b_ih, &mut out_ref, &gi, &gh, &hp, Some(&mut saved_ref));
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&out), bits(&out_ref));
        assert_eq!(bits(&saved), bits(&saved_ref));
        // And the pass computes the GRU's gates: unit 0 of row 0 by hand, in f64.
        let s = |x: f64| 1.0 / (1.0 + (-x).exp());
        let (r, z) = (s((gi[0] + b_ih[0] + gh[0]) as f64), s((gi[h] + b_ih[h] + gh[h]) as f64));
        let n = ((gi[2 * h] + b_ih[2 * h]) as f64 + r * gh[2 * h] as f64).tanh();
        let want = n + z * (hp[0] as f64 - n);
        assert!((out[0] as f64 - want).abs() < 1e-6, "{} against {want}", out[0]);
    }
}
