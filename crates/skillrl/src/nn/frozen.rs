//! Frozen copies of trained layers as plain f32 arrays, for whole-network inference passes on the
//! host (the denoiser's sampling pass, [`crate::diffusion::Bound`]; the Q-nets' scoring of
//! support sets, [`crate::q::HostQNet`]).
//!
//! # Why
//!
//! Through burn, a network pays per operation: every op allocates its `[rows, width]` output and
//! sweeps it once more, and a LayerNorm–GELU pair is several such sweeps. The denoiser runs
//! thousands of latents per sampling step through widths of 8 to 128, where that cost is most of
//! the time. A frozen copy instead runs the whole network over a tile of rows at a time: one gemm
//! per layer, the elementwise work fused into one pass over the tile, the intermediates small
//! enough to stay in cache. The copies are read once per sampling call, not per step.

use super::dense::{Mat, matmul, matmul_bias};
use super::norm_gelu::norm_gelu_rows_in_place;
use super::{Activation, LayerNorm, Linear, Mlp, to_vec};

/// Latents per task of a host pass: every intermediate of a tile (at most 128 wide) then takes
/// 32 KiB, so that a tile's whole trip through the network stays in this CPU's L2. Tiles of 64,
/// 128 and 256 rows measured within 15% of each other (DDIM-10 for 100 × 50 latents). Cutting one
/// state's 50 latents into two tiles, so that a single episode's decision used both cores,
/// measured no faster (the second worker's wake-up costs what the halved tile saves): a single
/// state's sampling is split into whole trajectories instead (`diffusion::prior`).
pub const TILE_ROWS: usize = 64;

/// The tiles (first row, rows) of `rows` rows that come in groups of `group` (one state's
/// samples): each group is cut into tiles of at most [`TILE_ROWS`] from its first row, so that no
/// tile straddles two groups. A row's arithmetic, the matmuls' blocking included, then does not
/// depend on which other groups share the call: an episode's decision does not depend on its
/// batch.
pub fn group_tiles(rows: usize, group: usize) -> Vec<(usize, usize)> {
    assert!(
        group > 0 && rows.is_multiple_of(group),
        "{rows} rows do not split into groups of {group}"
    );
    (0..rows)
        .step_by(group)
        .flat_map(|g| {
            (g..g + group)
                .step_by(TILE_ROWS)
                .map(move |start| (start, TILE_ROWS.min(g + group - start)))
        })
        .collect()
}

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
        Self::input_rows(linear, 0, input, true)
    }

    /// The map of `linear`'s inputs `start..start + len` alone, with its bias or without: the
    /// share of one part of a concatenated input.
    pub fn input_rows(linear: &Linear, start: usize, len: usize, bias: bool) -> Self {
        let w = linear.weight.val();
        let output = w.dims()[1];
        FrozenLinear {
            weight: to_vec(w.narrow(0, start, len)),
            bias: linear.bias.as_ref().filter(|_| bias).map(|b| to_vec(b.val())),
            input: len,
            output,
        }
    }

    /// Output features.
    pub fn output(&self) -> usize {
        self.output
    }

    /// `y = x·W + b` for the rows of `x` (`[rows, input]` → `[rows, output]`, row-major), the
    /// bias added to the product as burn's Linear adds it ([`matmul_bias`]).
    pub fn forward(&self, x: &[f32], y: &mut [f32]) {
        self.product(x, y, self.bias.as_deref());
    }

    /// `x·W + bias` into a new buffer, with a bias of the caller's (`output` values, for every
    /// row) in place of the layer's own: a per-call term such as a condition's.
    pub fn apply_with_bias(&self, x: &[f32], bias: &[f32]) -> Vec<f32> {
        let mut y = vec![0.0f32; x.len() / self.input * self.output];
        self.product(x, &mut y, Some(bias));
        y
    }

    /// `y = x·W`, plus `bias` on every row.
    fn product(&self, x: &[f32], y: &mut [f32], bias: Option<&[f32]>) {
        let rows = x.len() / self.input;
        assert_eq!(y.len(), rows * self.output, "frozen linear: output buffer of the wrong size");
        let (a, w) = (Mat::new(x, rows, self.input), Mat::new(&self.weight, self.input, self.output));
        match bias {
            Some(bias) => matmul_bias(y, a, w, bias),
            None => matmul(y, a, w, false),
        }
    }

    /// [`forward`](Self::forward) into a new buffer.
    pub fn apply(&self, x: &[f32]) -> Vec<f32> {
        let mut y = vec![0.0f32; x.len() / self.input * self.output];
        self.forward(x, &mut y);
        y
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

/// An [`Mlp`] with a LayerNorm per hidden layer and GELU (`Linear – LN – GELU` per hidden layer,
/// then a Linear), copied to the host. The same arithmetic as [`Mlp::forward`] on flex.
#[derive(Debug, Clone)]
pub struct FrozenMlp {
    layers: Vec<FrozenLinear>,
    norms: Vec<FrozenNorm>,
}

impl FrozenMlp {
    /// A copy of `mlp`.
    ///
    /// # Panics
    /// If `mlp` lacks its LayerNorms or does not use GELU: the host passes need no other kind.
    pub fn new(mlp: &Mlp) -> Self {
        assert!(
            mlp.activation() == Activation::Gelu && mlp.norms.len() + 1 == mlp.layers.len(),
            "FrozenMlp copies LayerNorm–GELU MLPs only"
        );
        FrozenMlp {
            layers: mlp.layers.iter().map(FrozenLinear::new).collect(),
            norms: mlp.norms.iter().map(FrozenNorm::new).collect(),
        }
    }

    /// The network on the rows of `x`, into a new buffer.
    pub fn forward(&self, x: &[f32]) -> Vec<f32> {
        let mut y = self.layers[0].apply(x);
        for (layer, norm) in self.layers[1..].iter().zip(&self.norms) {
            norm.gelu_rows(&mut y, None);
            y = layer.apply(&y);
        }
        y
    }
}
