//! Linear layers, y = x·W + b, as our own flex op, forward and backward: [`linear`] for a burn
//! [`Linear`], [`affine`] for a weight and bias given as tensors (the Q-net's sliced joint layer).
//!
//! # Why
//!
//! burn-flex allocates each matmul's output as a zeroed byte buffer and then copies it into an
//! aligned one (`FlexTensor::empty` reallocates its `Vec<u8>` to 16-byte alignment), copies the
//! transposed operands of the backward products into contiguous ones, and sums the bias gradient
//! in its generic reduction. In a profile of the `cpu` preset's conservative Q update, memset and
//! memmove took 22% of the samples and the reduction 6%. Here the three products go to
//! [`super::dense`] (the gemm crate, on the pool when large, or the direct kernel), the
//! transposes as strides, into buffers that become tensors without a copy; the bias gradient is
//! one vectorised sweep of column sums.
//!
//! Every rank goes in as the matrix of its rows, one product of all of them (as [`super::rows`]
//! does for burn's Linear). The op is for training, on flex with autodiff: off autodiff the
//! host passes ([`super::frozen`], `q::HostQNet`) reproduce burn's products bit for bit, so
//! inference keeps those, and other backends keep burn's `linear` throughout; the tests compare
//! the two, values and gradients.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, ExtensionType, Flex, TensorMetadata, backend_extension};
use burn::tensor::Tensor;
use rayon::prelude::*;

use super::Linear;
use super::dense::{Mat, column_sums, matmul, matmul_bias};
use super::flex::{dense, runs_on_flex, runs_on_flex_without_autodiff, slice, tensor as flex_tensor};

/// Rows per task of the bias gradient's column sums when the gradient is large (below
/// 2 · this many rows it is one sweep on the calling thread).
const SUM_ROWS: usize = 512;

/// `layer`'s output for `x` `[..., in]`: x·W + b, `[..., out]`.
pub fn linear<const D: usize>(layer: &Linear, x: Tensor<D>) -> Tensor<D> {
    affine(x, layer.weight.val(), layer.bias.as_ref().map(|b| b.val()))
}

/// x·W + b for `x` `[..., in]`, `weight` `[in, out]` (burn's layout) and `bias` `[out]`, with
/// gradients for whichever of the three is tracked.
///
/// # Panics
/// If x's last dimension is not W's first (a caller bug).
pub fn affine<const D: usize>(x: Tensor<D>, weight: Tensor<2>, bias: Option<Tensor<1>>) -> Tensor<D> {
    // Off autodiff, inference keeps burn's products, whose bits the host passes reproduce
    // (`HostQNet` is tested against them bit for bit).
    if !runs_on_flex(&x.device()) || runs_on_flex_without_autodiff(&x.device()) {
        return burn::tensor::module::linear(x, weight, bias);
    }
    let mut dims = x.dims();
    let [d_in, d_out] = weight.dims();
    assert_eq!(dims[D - 1], d_in, "linear: input {dims:?} for a weight [{d_in}, {d_out}]");
    let rows = dims[..D - 1].iter().product::<usize>();
    dims[D - 1] = d_out;
    let has_bias = bias.is_some();
    let inputs = LinearInputs {
        x: x.reshape([rows, d_in]).into_dispatch(),
        // Without a bias the slot holds the weight itself and is not read: any other tensor
        // made here would be a node of the graph that never receives its gradient.
        bias: bias.map_or_else(|| weight.clone().into_dispatch(), |b| b.into_dispatch()),
        weight: weight.into_dispatch(),
    };
    Tensor::<2>::from_dispatch(<Dispatch as LinearBackend>::linear(inputs, has_bias)).reshape(dims)
}

/// The operands of [`LinearBackend::linear`]: `x` `[R, in]`, `weight` `[in, out]`, `bias`
/// `[out]`.
#[derive(ExtensionType)]
pub struct LinearInputs<B: Backend> {
    /// The input rows.
    pub x: FloatTensor<B>,
    /// The weight, `[in, out]`.
    pub weight: FloatTensor<B>,
    /// The bias (unread without one).
    pub bias: FloatTensor<B>,
}

/// The op, on flex with and without autodiff.
#[backend_extension(Flex, Autodiff)]
pub trait LinearBackend: Backend {
    /// x·W (+ b when `has_bias`), `[R, out]`.
    fn linear(#[extension_type] inputs: LinearInputs<Self>, has_bias: bool) -> FloatTensor<Self>;
}

impl LinearBackend for Flex {
    fn linear(p: LinearInputs<Self>, has_bias: bool) -> FlexTensor {
        let [x, weight, bias] = [p.x, p.weight, p.bias].map(dense);
        forward(&x, &weight, has_bias.then_some(&bias))
    }
}

/// x·W + b of dense flex tensors.
fn forward(x: &FlexTensor, weight: &FlexTensor, bias: Option<&FlexTensor>) -> FlexTensor {
    let [rows, d_in] = x.shape().dims();
    let [_, d_out] = weight.shape().dims();
    let (a, w) = (Mat::new(slice(x), rows, d_in), Mat::new(slice(weight), d_in, d_out));
    let mut y = vec![0.0f32; rows * d_out];
    match bias {
        Some(b) => matmul_bias(&mut y, a, w, slice(b)),
        None => matmul(&mut y, a, w, false),
    }
    flex_tensor(y, [rows, d_out])
}

/// What the backward step keeps: the input rows and the weight (handles, not copies).
#[derive(Clone, Debug)]
struct LinearState {
    x: FlexTensor,
    weight: FlexTensor,
    has_bias: bool,
}

#[derive(Debug)]
struct LinearBackward;

impl Backward<Flex, 3> for LinearBackward {
    type State = LinearState;

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let dy = dense(grads.consume::<Flex>(&ops.node));
        let LinearState { x, weight, has_bias } = ops.state;
        let [rows, d_in] = x.shape().dims();
        let [_, d_out] = weight.shape().dims();
        let dy = slice(&dy);
        let g = Mat::new(dy, rows, d_out);
        let [px, pw, pb] = ops.parents.map(|p| p.map(|node| node.id));
        if let Some(id) = px {
            // ∂x = ∂y·Wᵀ
            let mut dx = vec![0.0f32; rows * d_in];
            matmul(&mut dx, g, Mat::new(slice(&weight), d_in, d_out).t(), false);
            grads.register::<Flex>(id, flex_tensor(dx, [rows, d_in]));
        }
        if let Some(id) = pw {
            // ∂W = xᵀ·∂y
            let mut dw = vec![0.0f32; d_in * d_out];
            matmul(&mut dw, Mat::new(slice(&x), rows, d_in).t(), g, false);
            grads.register::<Flex>(id, flex_tensor(dw, [d_in, d_out]));
        }
        if let (true, Some(id)) = (has_bias, pb) {
            grads.register::<Flex>(id, flex_tensor(bias_gradient(dy, d_out), [d_out]));
        }
    }
}

impl<C: CheckpointStrategy> LinearBackend for Autodiff<Flex, C> {
    fn linear(p: LinearInputs<Self>, has_bias: bool) -> FloatTensor<Self> {
        let nodes = [p.x.node(), p.weight.node(), p.bias.node()];
        let [x, weight, bias] = [p.x, p.weight, p.bias].map(|t| dense(t.into_primitive()));
        let y = forward(&x, &weight, has_bias.then_some(&bias));
        match LinearBackward.prepare::<C>(nodes).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish(LinearState { x, weight, has_bias }, y),
            OpsKind::UnTracked(prep) => prep.finish(y),
        }
    }
}

/// The column sums of the `width`-wide rows of `dy` (the bias gradient): on the pool in blocks
/// of [`SUM_ROWS`] rows when there are many, each block summed row after row.
fn bias_gradient(dy: &[f32], width: usize) -> Vec<f32> {
    if dy.len() < 2 * SUM_ROWS * width {
        return column_sums(dy, width);
    }
    let partials: Vec<Vec<f32>> = dy.par_chunks(SUM_ROWS * width).map(|block| column_sums(block, width)).collect();
    column_sums(&partials.concat(), width)
}
