//! The exact (erf) GELU, `x·Φ(x) = ½x·(1 + erf(x/√2))`, as one fused and parallel flex op with
//! its backward pass.
//!
//! # Why
//!
//! flex computes GELU through libm's scalar `erff`, on one thread, and its autodiff derivative
//! through a chain of further elementwise kernels. Profiles of the Q-learning step and of DDIM
//! sampling (`benches/stages.rs` under `perf`) put a third of their time in `erff` alone. Here
//! erf is the Abramowitz–Stegun rational approximation 7.1.26 (absolute error below 1.5·10⁻⁷,
//! under f32's resolution of GELU's values), one exp per element, and the work is split over the
//! rayon pool. On other backends [`gelu`] is burn's own.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, TensorMetadata, backend_extension};
use burn::tensor::{Tensor, activation};
use rayon::prelude::*;

use super::flex::{dense, runs_on_flex, slice, tensor};

/// Elements per rayon task: enough work to outweigh the task's cost.
const TASK: usize = 16_384;

/// erf(x), Abramowitz & Stegun 7.1.26 on |x| with erf's odd symmetry.
fn erf(x: f32) -> f32 {
    const P: f32 = 0.327_591_1;
    const A: [f32; 5] = [0.254_829_6, -0.284_496_74, 1.421_413_8, -1.453_152, 1.061_405_4];
    let a = x.abs();
    let t = 1.0 / (1.0 + P * a);
    let poly = t * (A[0] + t * (A[1] + t * (A[2] + t * (A[3] + t * A[4]))));
    let y = 1.0 - poly * (-a * a).exp();
    y.copysign(x)
}

const FRAC_1_SQRT_2: f32 = std::f32::consts::FRAC_1_SQRT_2;
/// 1/√(2π), the standard normal density's constant.
const INV_SQRT_2PI: f32 = 0.398_942_3;

fn gelu_value(x: f32) -> f32 {
    0.5 * x * (1.0 + erf(x * FRAC_1_SQRT_2))
}

/// d/dx x·Φ(x) = Φ(x) + x·φ(x).
fn gelu_slope(x: f32) -> f32 {
    0.5 * (1.0 + erf(x * FRAC_1_SQRT_2)) + x * INV_SQRT_2PI * (-0.5 * x * x).exp()
}

fn map(x: &[f32], f: impl Fn(f32) -> f32 + Sync) -> Vec<f32> {
    let mut out = vec![0.0f32; x.len()];
    out.par_chunks_mut(TASK)
        .zip(x.par_chunks(TASK))
        .for_each(|(o, x)| o.iter_mut().zip(x).for_each(|(o, &x)| *o = f(x)));
    out
}

fn like(values: Vec<f32>, t: &FlexTensor) -> FlexTensor {
    tensor(values, t.shape())
}

/// The fused GELU on flex.
#[backend_extension(Flex, Autodiff)]
pub trait GeluBackend: Backend {
    /// Exact GELU, elementwise.
    fn fused_gelu(x: FloatTensor<Self>) -> FloatTensor<Self>;
}

impl GeluBackend for Flex {
    fn fused_gelu(x: FlexTensor) -> FlexTensor {
        let x = dense(x);
        like(map(slice(&x), gelu_value), &x)
    }
}

#[derive(Debug)]
struct GeluBackward;

impl Backward<Flex, 1> for GeluBackward {
    type State = FlexTensor;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let grad = dense(grads.consume::<Flex>(&ops.node));
        let [parent] = ops.parents;
        if let Some(node) = parent {
            let x = ops.state;
            let mut dx = vec![0.0f32; grad.shape().num_elements()];
            dx.par_chunks_mut(TASK)
                .zip(slice(&x).par_chunks(TASK))
                .zip(slice(&grad).par_chunks(TASK))
                .for_each(|((d, x), g)| {
                    for ((d, &x), &g) in d.iter_mut().zip(x).zip(g) {
                        *d = g * gelu_slope(x);
                    }
                });
            grads.register::<Flex>(node.id, like(dx, &x));
        }
    }
}

impl<C: CheckpointStrategy> GeluBackend for Autodiff<Flex, C> {
    fn fused_gelu(x: FloatTensor<Self>) -> FloatTensor<Self> {
        let node = x.node();
        let x = dense(x.into_primitive());
        let out = like(map(slice(&x), gelu_value), &x);
        match GeluBackward.prepare::<C>([node]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish(x, out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
    }
}

/// Exact GELU: the fused kernel on flex, burn's `gelu` elsewhere.
pub fn gelu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    if runs_on_flex(&x.device()) {
        Tensor::from_dispatch(<Dispatch as GeluBackend>::fused_gelu(x.into_dispatch()))
    } else {
        activation::gelu(x)
    }
}
