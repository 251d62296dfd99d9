//! Frozen copies of trained layers as plain f32 arrays, for whole-network inference passes on the
//! host (the denoiser's sampling pass, [`crate::diffusion::Bound`]).
//!
//! # Why
//!
//! Through burn, a network pays per operation: every op allocates its `[rows, width]` output and
//! sweeps it once more, and a LayerNorm–GELU pair is several such sweeps. The denoiser runs
//! thousands of latents per sampling step through widths of 8 to 128, where that cost is most of
//! the time. A frozen copy instead runs the whole network over a tile of rows at a time: one gemm
//! per layer, the elementwise work fused into one pass over the tile, the intermediates small
//! enough to stay in cache. The copies are read once per sampling call, not per step.

use super::dense::{Mat, matmul};
use super::norm_gelu::norm_gelu_rows_in_place;
use super::{LayerNorm, Linear, to_vec};

/// A [`Linear`]'s weight `[input, output]` (row-major) and bias, copied to the host.
#[derive(Debug, Clone)]
pub struct FrozenLinear {
    weight: Vec<f32>,
    bias: Option<Vec<f32>>,
    input: usize,
    output: usize,
}

impl FrozenLinear {
    /// A copy of `linear`.
    pub fn new(linear: &Linear) -> Self {
        let [input, _] = linear.weight.val().dims();
        let mut frozen = Self::input_rows(linear, 0, input);
        frozen.bias = linear.bias.as_ref().map(|b| to_vec(b.val()));
        frozen
    }

    /// The map of `linear`'s inputs `start..start + len` alone, without the bias: the share of
    /// one part of a concatenated input.
    pub fn input_rows(linear: &Linear, start: usize, len: usize) -> Self {
        let w = linear.weight.val();
        let output = w.dims()[1];
        FrozenLinear {
            weight: to_vec(w.narrow(0, start, len)),
            bias: None,
            input: len,
            output,
        }
    }

    /// Input features.
    pub fn input(&self) -> usize {
        self.input
    }

    /// Output features.
    pub fn output(&self) -> usize {
        self.output
    }

    /// `y = x·W + b` for the rows of `x` (`[rows, input]` → `[rows, output]`, row-major).
    pub fn forward(&self, x: &[f32], y: &mut [f32]) {
        let rows = x.len() / self.input;
        assert_eq!(y.len(), rows * self.output, "frozen linear: output buffer of the wrong size");
        if let Some(bias) = &self.bias {
            for row in y.chunks_mut(self.output) {
                row.copy_from_slice(bias);
            }
        }
        let a = Mat::new(x, rows, self.input);
        matmul(y, a, Mat::new(&self.weight, self.input, self.output), self.bias.is_some());
    }
}

/// A [`LayerNorm`]'s γ and β, copied to the host, applied together with a GELU.
#[derive(Debug, Clone)]
pub struct FrozenNorm {
    gamma: Vec<f32>,
    beta: Vec<f32>,
}

impl FrozenNorm {
    /// A copy of `norm`.
    pub fn new(norm: &LayerNorm) -> Self {
        let gamma = to_vec(norm.gamma.val());
        let beta = norm.beta.as_ref().map_or_else(|| vec![0.0; gamma.len()], |b| to_vec(b.val()));
        FrozenNorm { gamma, beta }
    }

    /// GELU(LN(row)·scale + shift) of every row of `rows` (each as wide as the norm) in place,
    /// `film` = (scale, shift) for all of them; without it GELU(LN(row)). The same arithmetic as
    /// [`super::norm_gelu`].
    pub fn gelu_rows(&self, rows: &mut [f32], film: Option<[&[f32]; 2]>) {
        norm_gelu_rows_in_place(rows, self.gamma.len(), [&self.gamma, &self.beta], film);
    }
}
