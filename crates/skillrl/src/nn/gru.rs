//! A stacked, optionally bidirectional GRU with fused gates, following PyTorch's `nn.GRU`
//! (batch-first) equation for equation, so that weights move between the two unchanged.
//!
//! # Equations
//!
//! Per layer and direction, with σ the logistic function and ⊙ the elementwise product:
//!
//! ```text
//! r  = σ(W_ir x + b_ir + W_hr h + b_hr)
//! z  = σ(W_iz x + b_iz + W_hz h + b_hz)
//! n  = tanh(W_in x + b_in + r ⊙ (W_hn h + b_hn))
//! h' = (1 − z) ⊙ n + z ⊙ h
//! ```
//!
//! The reset gate multiplies the *projected* hidden state (PyTorch's choice, and burn's
//! `reset_after = true`). Layer l > 0 reads the concatenated `[forward, backward]` outputs of
//! layer l − 1; the backward direction runs over reversed time.
//!
//! # Why fused
//!
//! burn's `Gru` keeps a separate `Linear` pair per gate: six small matmuls per time step
//! (framework-bench.md, W2). Here each direction has one weight per side, with the three gates
//! side by side in the order r, z, n:
//!
//! - `w_ih` `[in, 3H]`: the input side. Its product with the inputs does not depend on the
//!   recurrence, so it is taken out of the time loop and done for [`INPUT_CHUNK`] steps at a
//!   time as one `[chunk·B, in] × [in, 3H]` matmul.
//! - `w_hh` `[H, 3H]`: the hidden side, one `[B, H] × [H, 3H]` matmul per step.
//!
//! The gates are slices of those two products.
//!
//! Two further choices come from profiling the backward pass on flex (`benches/gru.rs`):
//!
//! - burn's autodiff differentiates a slice by writing the slice's gradient into a zero tensor
//!   the size of the *sliced* tensor. Slicing T steps out of one whole-sequence product would
//!   cost O(T²) memory traffic (2.2 s instead of 1.1 s per 2-layer step at the reference
//!   shapes), so the input projection runs in blocks of [`INPUT_CHUNK`] steps, and layer l + 1's
//!   blocks are concatenated from layer l's per-step outputs rather than sliced (the gradient of
//!   a concatenation is a set of views).
//! - tanh is computed as 2σ(2a) − 1. flex's tanh is a scalar libm call that burn's autodiff
//!   also recomputes in the backward pass; with it the step took about 30% longer.
//!
//! On flex, [`Gru::forward`] goes further: each layer and direction is one custom op
//! ([`super::gru_kernel`]) with its own backward pass, which computes the weight gradients as one
//! matmul over all steps. The composed implementation above remains for other backends
//! ([`Gru::forward_composed`]) and as the reference the kernel is tested against.
//!
//! # Layout and names
//!
//! Parameters are named `layers.{l}.fwd.{w_ih, w_hh, b_ih, b_hh}`, with `bwd` for the reverse
//! direction of a bidirectional GRU. Weights are stored `[in, out]`, burn's row layout: they
//! are PyTorch's `weight_ih_l{l}` / `weight_hh_l{l}` transposed, with the same gate order. See
//! [`Gru::load_pytorch`] and [`Gru::to_pytorch`].

use burn::module::{Module, Param};
use burn::tensor::activation::sigmoid;
use burn::tensor::module::linear;
use burn::tensor::{Device, Distribution, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use super::flex::runs_on_flex;
use super::gru_kernel;
use crate::{Error, Result};

/// Time steps per input-projection matmul (see the [module docs](self)). Measured at T = 30:
/// 6 and 3 were equally fast; 1 (no hoisting) and 30 (one matmul) were slower.
pub const INPUT_CHUNK: usize = 6;

/// Shape of a [`Gru`]. Plain data: serialise it with the rest of a model's configuration.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct GruConfig {
    /// Features per time step of the input.
    pub input: usize,
    /// Hidden size H of every layer and direction.
    pub hidden: usize,
    /// Number of stacked layers.
    pub layers: usize,
    /// Whether every layer also runs over reversed time (the output is then 2H wide).
    pub bidirectional: bool,
}

impl GruConfig {
    /// A configuration; check it with [`validate`](Self::validate) or let [`init`](Self::init) do so.
    pub fn new(input: usize, hidden: usize, layers: usize, bidirectional: bool) -> Self {
        Self {
            input,
            hidden,
            layers,
            bidirectional,
        }
    }

    /// 2 for a bidirectional GRU, 1 otherwise.
    pub fn directions(&self) -> usize {
        if self.bidirectional { 2 } else { 1 }
    }

    /// Width of the output per time step: `directions · hidden`.
    pub fn output_size(&self) -> usize {
        self.directions() * self.hidden
    }

    /// Checks that every size is positive.
    pub fn validate(&self) -> Result<()> {
        let positive = [("input", self.input), ("hidden", self.hidden), ("layers", self.layers)];
        for (name, value) in positive {
            if value == 0 {
                return Err(Error::config(
                    format!("gru.{name} is 0"),
                    format!(
                        "set gru.{name} to a positive integer (the skill encoder uses input = 256 + action dim, hidden = 256, layers = 4)"
                    ),
                ));
            }
        }
        Ok(())
    }

    /// A GRU on `device` with PyTorch's initialisation: every weight and bias drawn from
    /// U(−1/√H, 1/√H). The draws happen here, not lazily, from burn's process-wide generator:
    /// build inside [`crate::nn::init_seeded`] for reproducible weights.
    pub fn init(&self, device: &Device) -> Result<Gru> {
        self.validate()?;
        let k = 1.0 / (self.hidden as f64).sqrt();
        let layers = (0..self.layers)
            .map(|l| {
                let input = self.layer_input(l);
                let direction = || GruDirection::uniform(input, self.hidden, k, device);
                GruLayer {
                    fwd: direction(),
                    bwd: self.bidirectional.then(direction),
                }
            })
            .collect();
        Ok(Gru {
            layers,
            input: self.input,
            hidden: self.hidden,
        })
    }

    /// Input width of layer `l`: `input` for the first layer, `directions · hidden` above it.
    fn layer_input(&self, l: usize) -> usize {
        if l == 0 { self.input } else { self.output_size() }
    }
}

/// The weights of one direction of one layer, gates in the order r, z, n.
#[derive(Module, Debug)]
pub struct GruDirection {
    /// Input-side weight `[in, 3H]` (PyTorch's `weight_ih_l{l}` transposed).
    pub w_ih: Param<Tensor<2>>,
    /// Hidden-side weight `[H, 3H]` (PyTorch's `weight_hh_l{l}` transposed).
    pub w_hh: Param<Tensor<2>>,
    /// Input-side bias `[3H]`.
    pub b_ih: Param<Tensor<1>>,
    /// Hidden-side bias `[3H]`.
    pub b_hh: Param<Tensor<1>>,
}

/// One layer: a forward direction and, if bidirectional, a backward one.
#[derive(Module, Debug)]
pub struct GruLayer {
    /// Runs over time 0, 1, …, T−1.
    pub fwd: GruDirection,
    /// Runs over time T−1, …, 0; `None` for a unidirectional GRU.
    pub bwd: Option<GruDirection>,
}

/// A stacked, optionally bidirectional GRU; see the [module docs](self). Built by [`GruConfig::init`].
#[derive(Module, Debug)]
pub struct Gru {
    /// The layers, bottom first.
    pub layers: Vec<GruLayer>,
    input: usize,
    hidden: usize,
}

impl GruDirection {
    fn uniform(input: usize, hidden: usize, k: f64, device: &Device) -> Self {
        let u = Distribution::Uniform(-k, k);
        Self {
            w_ih: Param::from_tensor(Tensor::random([input, 3 * hidden], u, device)),
            w_hh: Param::from_tensor(Tensor::random([hidden, 3 * hidden], u, device)),
            b_ih: Param::from_tensor(Tensor::random([3 * hidden], u, device)),
            b_hh: Param::from_tensor(Tensor::random([3 * hidden], u, device)),
        }
    }

    /// Runs this direction over a time-major sequence.
    ///
    /// `chunks` are consecutive blocks of time steps, each `[steps·B, in]` with row `s·B + b`
    /// holding step `s` of the block for batch row `b`. Returns the hidden state after every
    /// step, in time order (not processing order), each `[B, H]`.
    fn run(&self, chunks: &[Tensor<2>], batch: usize, h0: Option<Tensor<2>>, reverse: bool) -> Vec<Tensor<2>> {
        let device = chunks[0].device();
        let hidden = self.w_hh.dims()[0];
        let w_ih = self.w_ih.val();
        let b_ih = self.b_ih.val();
        let w_hh = self.w_hh.val();
        let b_hh = self.b_hh.val();

        // Input projections per chunk, split into steps up front so the time loop only indexes.
        let mut projected: Vec<Tensor<2>> = Vec::new();
        for chunk in chunks {
            let gi = linear(chunk.clone(), w_ih.clone(), Some(b_ih.clone()));
            let steps = chunk.dims()[0] / batch;
            projected.extend((0..steps).map(|s| gi.clone().narrow(0, s * batch, batch)));
        }

        let steps = projected.len();
        let gates = |t: &Tensor<2>, from: usize, to: usize| t.clone().slice([0..batch, from * hidden..to * hidden]);
        let mut outputs: Vec<Option<Tensor<2>>> = vec![None; steps];
        let mut h = h0.unwrap_or_else(|| Tensor::zeros([batch, hidden], &device));
        for i in 0..steps {
            let t = if reverse { steps - 1 - i } else { i };
            let gi = &projected[t];
            let gh = linear(h.clone(), w_hh.clone(), Some(b_hh.clone()));
            let rz = sigmoid(gates(gi, 0, 2) + gates(&gh, 0, 2));
            let (r, z) = (gates(&rz, 0, 1), gates(&rz, 1, 2));
            // tanh(a) = 2σ(2a) − 1: flex's tanh is a scalar libm call, and burn's autodiff
            // recomputes it in the backward pass; its sigmoid is several times cheaper.
            let n = sigmoid((gates(gi, 2, 3) + r * gates(&gh, 2, 3)) * 2.0) * 2.0 - 1.0;
            // (1 − z) ⊙ n + z ⊙ h, with one multiplication fewer.
            h = n.clone() + z * (h - n);
            outputs[t] = Some(h.clone());
        }
        outputs.into_iter().map(|h| h.expect("every step ran")).collect()
    }

    fn to_pytorch(&self, suffix: &str, out: &mut Vec<(String, Vec<usize>, Vec<f32>)>) {
        for (name, value) in [("weight_ih", self.w_ih.val()), ("weight_hh", self.w_hh.val())] {
            let t = value.transpose();
            let dims = t.dims().to_vec();
            out.push((format!("{name}{suffix}"), dims, values(t.into_data())));
        }
        for (name, value) in [("bias_ih", self.b_ih.val()), ("bias_hh", self.b_hh.val())] {
            let dims = value.dims().to_vec();
            out.push((format!("{name}{suffix}"), dims, values(value.into_data())));
        }
    }
}

fn values(data: TensorData) -> Vec<f32> {
    data.try_into_vec_as::<f32>().expect("a float tensor converts to f32")
}

impl Gru {
    /// Features per input time step.
    pub fn input_size(&self) -> usize {
        self.input
    }

    /// Hidden size H.
    pub fn hidden_size(&self) -> usize {
        self.hidden
    }

    /// Number of stacked layers.
    pub fn num_layers(&self) -> usize {
        self.layers.len()
    }

    /// 2 if bidirectional, 1 otherwise.
    pub fn directions(&self) -> usize {
        if self.layers[0].bwd.is_some() { 2 } else { 1 }
    }

    /// The configuration this GRU was built from.
    pub fn config(&self) -> GruConfig {
        GruConfig::new(self.input, self.hidden, self.num_layers(), self.directions() == 2)
    }

    /// Runs the GRU over a batch-first sequence.
    ///
    /// - `x`: `[B, T, input]`.
    /// - `h0`: initial hidden states `[layers·dirs, B, H]`, or zeros when `None`. Row
    ///   `l·dirs + d` belongs to layer l, direction d (0 forward, 1 backward), as in PyTorch.
    ///
    /// Returns the top layer's outputs `[B, T, dirs·H]` (forward then backward features) and the
    /// final hidden state of every layer and direction `[layers·dirs, B, H]`, in the same order
    /// as `h0`. The backward direction's final state is its state after time step 0.
    ///
    /// Gradients flow to `x`, `h0` and every parameter when they are tracked.
    ///
    /// # Panics
    ///
    /// If `x` has T = 0 or B = 0, a feature size other than the configured input size, or `h0` a
    /// shape other than `[layers·dirs, B, H]`.
    pub fn forward(&self, x: Tensor<3>, h0: Option<Tensor<3>>) -> (Tensor<3>, Tensor<3>) {
        self.check_input(&x, h0.as_ref());
        if runs_on_flex(&x.device()) {
            self.forward_fused(x, h0)
        } else {
            self.forward_composed(x, h0)
        }
    }

    /// [`forward`](Self::forward) through the fused kernel of [`gru_kernel`]: one custom op per
    /// layer (both directions in one), flex devices only.
    fn forward_fused(&self, x: Tensor<3>, h0: Option<Tensor<3>>) -> (Tensor<3>, Tensor<3>) {
        let [batch, time, features] = x.dims();
        let (dirs, hidden) = (self.directions(), self.hidden);
        let device = x.device();
        let initial = |row: usize| match &h0 {
            Some(h0) => h0.clone().narrow(0, row, 1).reshape([batch, hidden]),
            None => Tensor::zeros([batch, hidden], &device),
        };
        let params = |d: &GruDirection| gru_kernel::DirectionParams {
            w_ih: d.w_ih.val(),
            w_hh: d.w_hh.val(),
            b_ih: d.b_ih.val(),
            b_hh: d.b_hh.val(),
        };
        let mut rows = x.swap_dims(0, 1).reshape([time * batch, features]);
        let mut finals = Vec::with_capacity(self.layers.len() * dirs);
        for (l, layer) in self.layers.iter().enumerate() {
            rows = match &layer.bwd {
                Some(bwd) => {
                    let directions = [(params(&layer.fwd), initial(l * dirs)), (params(bwd), initial(l * dirs + 1))];
                    let out = gru_kernel::run_bidirectional(rows, directions);
                    // The forward direction ends at the last step, the reverse one at the first.
                    finals.push(out.clone().narrow(0, (time - 1) * batch, batch).narrow(1, 0, hidden));
                    finals.push(out.clone().narrow(0, 0, batch).narrow(1, hidden, hidden));
                    out
                }
                None => {
                    let out = gru_kernel::run_direction(rows, params(&layer.fwd), initial(l * dirs), false);
                    finals.push(out.clone().narrow(0, (time - 1) * batch, batch));
                    out
                }
            };
        }
        let out = rows.reshape([time, batch, dirs * hidden]).swap_dims(0, 1);
        (out, Tensor::stack(finals, 0))
    }

    /// [`forward`](Self::forward) composed from burn tensor ops: runs on every backend, and is
    /// what `forward` uses where the fused kernel does not apply (e.g. CUDA). Public so that the
    /// two can be checked against each other.
    pub fn forward_composed(&self, x: Tensor<3>, h0: Option<Tensor<3>>) -> (Tensor<3>, Tensor<3>) {
        self.check_input(&x, h0.as_ref());
        let [batch, time, features] = x.dims();
        let dirs = self.directions();
        let hidden = self.hidden;
        let initial = |row: usize| h0.as_ref().map(|h0| h0.clone().narrow(0, row, 1).reshape([batch, hidden]));

        // Time-major rows (t·B + b), so that every time step is a contiguous block of rows.
        let rows = x.swap_dims(0, 1).reshape([time * batch, features]);
        let mut chunks = split_rows(rows, batch, time, INPUT_CHUNK);
        let mut finals = Vec::with_capacity(self.layers.len() * dirs);
        let mut steps = Vec::new();
        for (l, layer) in self.layers.iter().enumerate() {
            let fwd = layer.fwd.run(&chunks, batch, initial(l * dirs), false);
            finals.push(fwd[time - 1].clone());
            steps = match &layer.bwd {
                Some(bwd) => {
                    let bwd = bwd.run(&chunks, batch, initial(l * dirs + 1), true);
                    finals.push(bwd[0].clone());
                    fwd.into_iter().zip(bwd).map(|(f, b)| Tensor::cat(vec![f, b], 1)).collect()
                }
                None => fwd,
            };
            if l + 1 < self.layers.len() {
                // The next layer's input chunks are concatenated from per-step outputs rather than
                // sliced out of one tensor: the gradient of a concatenation is a set of views.
                chunks = steps
                    .chunks(INPUT_CHUNK)
                    .map(|block| {
                        if block.len() == 1 {
                            block[0].clone()
                        } else {
                            Tensor::cat(block.to_vec(), 0)
                        }
                    })
                    .collect();
            }
        }
        (Tensor::stack(steps, 1), Tensor::stack(finals, 0))
    }

    /// The shape checks documented on [`forward`](Self::forward).
    fn check_input(&self, x: &Tensor<3>, h0: Option<&Tensor<3>>) {
        let [batch, time, features] = x.dims();
        assert!(batch > 0 && time > 0, "Gru::forward: empty input of shape {:?}", x.dims());
        assert_eq!(
            features, self.input,
            "Gru::forward: input has {features} features per step, the GRU expects {}",
            self.input
        );
        if let Some(h0) = h0 {
            let expected = [self.layers.len() * self.directions(), batch, self.hidden];
            assert_eq!(h0.dims(), expected, "Gru::forward: h0 must be [layers·dirs, B, H]");
        }
    }

    /// PyTorch's parameter names and shapes for this GRU, in `nn.GRU.named_parameters()` order:
    /// `weight_ih_l{l}{_reverse}` `[3H, in]`, `weight_hh_l{l}{_reverse}` `[3H, H]`,
    /// `bias_ih_l{l}{_reverse}` and `bias_hh_l{l}{_reverse}` `[3H]`.
    pub fn pytorch_shapes(&self) -> Vec<(String, Vec<usize>)> {
        let config = self.config();
        let h3 = 3 * self.hidden;
        let mut shapes = Vec::new();
        for l in 0..self.layers.len() {
            for suffix in direction_suffixes(l, self.directions()) {
                shapes.push((format!("weight_ih{suffix}"), vec![h3, config.layer_input(l)]));
                shapes.push((format!("weight_hh{suffix}"), vec![h3, self.hidden]));
                shapes.push((format!("bias_ih{suffix}"), vec![h3]));
                shapes.push((format!("bias_hh{suffix}"), vec![h3]));
            }
        }
        shapes
    }

    /// Replaces every parameter with PyTorch-layout values (see [`pytorch_shapes`](Self::pytorch_shapes)),
    /// row-major f32 as in a `state_dict`. `lookup` maps a PyTorch name to its values.
    ///
    /// Parameter ids, devices and gradient settings are kept, so this also works on a model
    /// already on an autodiff device.
    pub fn load_pytorch<'a>(self, mut lookup: impl FnMut(&str) -> Option<&'a [f32]>) -> Result<Self> {
        let dirs = self.directions();
        let mut fetch = |name: String, shape: [usize; 2]| -> Result<Vec<f32>> {
            let values = lookup(&name).ok_or_else(|| {
                Error::config(
                    format!("GRU weight {name} is missing"),
                    "pass every name listed by Gru::pytorch_shapes",
                )
            })?;
            let expected: usize = shape.iter().product();
            if values.len() != expected {
                return Err(Error::config(
                    format!("GRU weight {name} has {} values, expected {expected} ({shape:?})", values.len()),
                    "check the GRU's input size, hidden size and layer count against the checkpoint",
                ));
            }
            Ok(values.to_vec())
        };
        let hidden = self.hidden;
        let config = self.config();
        let mut layers = Vec::with_capacity(self.layers.len());
        for (l, layer) in self.layers.into_iter().enumerate() {
            let input = config.layer_input(l);
            let suffixes = direction_suffixes(l, dirs);
            let mut load = |direction: GruDirection, suffix: &str| -> Result<GruDirection> {
                let w_ih = fetch(format!("weight_ih{suffix}"), [3 * hidden, input])?;
                let w_hh = fetch(format!("weight_hh{suffix}"), [3 * hidden, hidden])?;
                let b_ih = fetch(format!("bias_ih{suffix}"), [3 * hidden, 1])?;
                let b_hh = fetch(format!("bias_hh{suffix}"), [3 * hidden, 1])?;
                Ok(GruDirection {
                    w_ih: replace_transposed(direction.w_ih, w_ih, [3 * hidden, input]),
                    w_hh: replace_transposed(direction.w_hh, w_hh, [3 * hidden, hidden]),
                    b_ih: replace(direction.b_ih, b_ih),
                    b_hh: replace(direction.b_hh, b_hh),
                })
            };
            let fwd = load(layer.fwd, &suffixes[0])?;
            let bwd = match layer.bwd {
                Some(bwd) => Some(load(bwd, &suffixes[1])?),
                None => None,
            };
            layers.push(GruLayer { fwd, bwd });
        }
        Ok(Self { layers, ..self })
    }

    /// Every parameter in PyTorch's layout and naming (see [`pytorch_shapes`](Self::pytorch_shapes)):
    /// `(name, shape, row-major values)`, in `named_parameters()` order. Reads the values back
    /// from the device.
    pub fn to_pytorch(&self) -> Vec<(String, Vec<usize>, Vec<f32>)> {
        let mut out = Vec::new();
        for (l, layer) in self.layers.iter().enumerate() {
            let suffixes = direction_suffixes(l, self.directions());
            layer.fwd.to_pytorch(&suffixes[0], &mut out);
            if let Some(bwd) = &layer.bwd {
                bwd.to_pytorch(&suffixes[1], &mut out);
            }
        }
        out
    }
}

/// `_l{l}` and, for the backward direction, `_l{l}_reverse`.
fn direction_suffixes(l: usize, dirs: usize) -> Vec<String> {
    let mut suffixes = vec![format!("_l{l}")];
    if dirs == 2 {
        suffixes.push(format!("_l{l}_reverse"));
    }
    suffixes
}

/// Splits time-major rows `[T·B, in]` into blocks of at most `steps` time steps (views).
fn split_rows(rows: Tensor<2>, batch: usize, time: usize, steps: usize) -> Vec<Tensor<2>> {
    if time <= steps {
        return vec![rows];
    }
    (0..time)
        .step_by(steps)
        .map(|start| {
            let end = (start + steps).min(time);
            rows.clone().narrow(0, start * batch, (end - start) * batch)
        })
        .collect()
}

/// `param` with PyTorch's `[out, in]` values, stored transposed as `[in, out]`.
fn replace_transposed(param: Param<Tensor<2>>, values: Vec<f32>, shape: [usize; 2]) -> Param<Tensor<2>> {
    let device = param.lazy_device();
    let tensor = Tensor::<2>::from_data(TensorData::new(values, shape), &device).transpose();
    // A contiguous copy, so that the matmuls see the same layout as a freshly initialised weight.
    let tensor = Tensor::from_data(tensor.into_data(), &device);
    let id = param.id;
    param.transform_for_load(tensor, id)
}

fn replace(param: Param<Tensor<1>>, values: Vec<f32>) -> Param<Tensor<1>> {
    let device = param.lazy_device();
    let n = values.len();
    let tensor = Tensor::<1>::from_data(TensorData::new(values, [n]), &device);
    let id = param.id;
    param.transform_for_load(tensor, id)
}
