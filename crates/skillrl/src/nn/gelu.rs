//! GELU as our own flex op, forward and backward, for training.
//!
//! # Why
//!
//! flex's GELU and its backward call libm's `erff` per element (the backward `expf` as well):
//! a quarter of a diffusion-prior training step's profile (batch 128), on one thread. Here both
//! directions are one vectorised sweep, split over the rayon pool when large, with
//! [`super::fastmath`]'s erf (GELU within 1.2e-6 of the exact function; the inference pass
//! [`super::norm_gelu`] uses it too) and its exp for the density in the derivative.
//!
//! Off flex, [`gelu`] is burn's; the tests compare the two, values and gradients.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Dispatch, Flex, backend_extension};
use burn::tensor::{Tensor, activation};
use rayon::prelude::*;

use super::fastmath::{gelu as gelu_of, gelu_derivative};
use super::flex::{dense, runs_on_flex, slice, tensor as flex_tensor};

/// Elements per rayon task; smaller tensors are computed on the calling thread (about what
/// the pool's hand-off costs, as in [`super::norm_gelu`]).
const TASK: usize = 1 << 15;

/// GELU(x) = x·Φ(x), elementwise, with gradients where `x` is tracked.
pub fn gelu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    if !runs_on_flex(&x.device()) {
        return activation::gelu(x);
    }
    let dims = x.dims();
    let flat = x.reshape([-1]).into_dispatch();
    Tensor::<1>::from_dispatch(<Dispatch as GeluBackend>::gelu_sweep(flat)).reshape(dims)
}

/// The op, on flex with and without autodiff.
#[backend_extension(Flex, Autodiff)]
pub trait GeluBackend: Backend {
    /// GELU of every element of a 1-D tensor.
    fn gelu_sweep(x: FloatTensor<Self>) -> FloatTensor<Self>;
}

impl GeluBackend for Flex {
    fn gelu_sweep(x: FlexTensor) -> FlexTensor {
        let x = dense(x);
        let x = slice(&x);
        flex_tensor(sweep(x, None), [x.len()])
    }
}

#[derive(Debug)]
struct GeluBackward;

impl Backward<Flex, 1> for GeluBackward {
    /// The op's input.
    type State = FlexTensor;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let g = dense(grads.consume::<Flex>(&ops.node));
        if let Some(parent) = &ops.parents[0] {
            let x = slice(&ops.state);
            grads.register::<Flex>(parent.id, flex_tensor(sweep(x, Some(slice(&g))), [x.len()]));
        }
    }
}

impl<C: CheckpointStrategy> GeluBackend for Autodiff<Flex, C> {
    fn gelu_sweep(x: FloatTensor<Self>) -> FloatTensor<Self> {
        let node = x.node();
        let x = dense(x.into_primitive());
        let y = flex_tensor(sweep(slice(&x), None), [slice(&x).len()]);
        match GeluBackward.prepare::<C>([node]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish(x, y),
            OpsKind::UnTracked(prep) => prep.finish(y),
        }
    }
}

/// GELU(x), or with `grad` = ∂L/∂GELU(x) the gradient ∂L/∂x = grad·GELU′(x), elementwise.
fn sweep(x: &[f32], grad: Option<&[f32]>) -> Vec<f32> {
    let mut out = vec![0.0f32; x.len()];
    if x.len() < 2 * TASK {
        run(x, grad, &mut out);
    } else {
        out.par_chunks_mut(TASK).enumerate().for_each(|(i, out)| {
            let span = i * TASK..i * TASK + out.len();
            run(&x[span.clone()], grad.map(|g| &g[span]), out);
        });
    }
    out
}

/// [`sweep`] of one block, compiled for the widest vectors the CPU has.
fn run(x: &[f32], grad: Option<&[f32]>, out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F, all the copy is compiled for.
            return unsafe { run_avx512(x, grad, out) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: as above, for AVX2 and FMA.
            return unsafe { run_avx2(x, grad, out) };
        }
    }
    elementwise::<false>(x, grad, out);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn run_avx512(x: &[f32], grad: Option<&[f32]>, out: &mut [f32]) {
    elementwise::<true>(x, grad, out);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn run_avx2(x: &[f32], grad: Option<&[f32]>, out: &mut [f32]) {
    elementwise::<true>(x, grad, out);
}

#[inline(always)]
fn elementwise<const FMA: bool>(x: &[f32], grad: Option<&[f32]>, out: &mut [f32]) {
    match grad {
        None => out.iter_mut().zip(x).for_each(|(y, &x)| *y = gelu_of::<FMA>(x)),
        Some(grad) => out
            .iter_mut()
            .zip(x)
            .zip(grad)
            .for_each(|((dx, &x), &g)| *dx = g * gelu_derivative::<FMA>(x)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every compiled copy of the sweep that this CPU can run gives GELU and its gradient to
    /// f32 precision of each other (the FMA and plain copies round differently): the portable
    /// copy and the AVX2 one are otherwise unused on an AVX-512 machine.
    #[test]
    fn every_copy_of_the_sweep_agrees() {
        let x: Vec<f32> = (-800..=800).map(|i| i as f32 * 0.01).collect();
        let g: Vec<f32> = x.iter().map(|v| (v * 3.1).cos()).collect();
        for grad in [None, Some(&g[..])] {
            let mut want = vec![0.0; x.len()];
            elementwise::<false>(&x, grad, &mut want);
            let mut copies = vec![sweep(&x, grad)];
            #[cfg(target_arch = "x86_64")]
            {
                if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                    let mut out = vec![0.0; x.len()];
                    // SAFETY: the CPU has AVX2 and FMA (checked).
                    unsafe { run_avx2(&x, grad, &mut out) };
                    copies.push(out);
                }
            }
            for got in copies {
                let worst = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
                assert!(worst < 1e-6, "gradient {}: copies differ by {worst}", grad.is_some());
            }
        }
    }
}
