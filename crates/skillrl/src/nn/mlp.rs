//! A plain multi-layer perceptron: `Linear (– LayerNorm) – activation` per hidden layer, then a
//! final `Linear` with no activation.

use serde::{Deserialize, Serialize};

use super::{Device, LayerNorm, LayerNormConfig, Linear, LinearConfig, Module, Tensor, activation};
use crate::error::{Error, Result};

/// The nonlinearity between hidden layers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    /// max(0, x).
    Relu,
    /// Exact (erf) GELU, PyTorch's `nn.GELU()` default.
    Gelu,
    /// x·sigmoid(x) (a.k.a. swish).
    Silu,
    /// tanh(x).
    Tanh,
}

impl Activation {
    /// Applies the nonlinearity elementwise.
    pub fn apply<const D: usize>(self, x: Tensor<D>) -> Tensor<D> {
        match self {
            Activation::Relu => activation::relu(x),
            Activation::Gelu => super::gelu(x),
            Activation::Silu => activation::silu(x),
            Activation::Tanh => activation::tanh(x),
        }
    }
}

/// Shape of an [`Mlp`]. Plain data, so it serialises with the run config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MlpConfig {
    /// Input features.
    pub input: usize,
    /// Width of each hidden layer, input side first. Empty gives a single Linear.
    pub hidden: Vec<usize>,
    /// Output features.
    pub output: usize,
    /// Nonlinearity after each hidden layer (never after the output layer).
    pub activation: Activation,
    /// Put a LayerNorm (ε = 1e-5, learnable scale and shift, as PyTorch's default) between each
    /// hidden Linear and its activation: `Linear – LN – act`, the thesis' Q-network style.
    pub layer_norm: bool,
}

impl MlpConfig {
    /// `input → hidden… → output` with ReLU and no LayerNorm.
    pub fn new(input: usize, hidden: Vec<usize>, output: usize) -> Self {
        MlpConfig {
            input,
            hidden,
            output,
            activation: Activation::Relu,
            layer_norm: false,
        }
    }

    /// Every width must be at least 1.
    pub fn validate(&self) -> Result<()> {
        if self.input == 0 || self.output == 0 {
            return Err(Error::config(
                format!(
                    "MLP input and output widths must be at least 1, got {} → {}",
                    self.input, self.output
                ),
                "set `input` and `output` to the feature dimensions of the data",
            ));
        }
        if let Some(i) = self.hidden.iter().position(|&h| h == 0) {
            return Err(Error::config(
                format!("MLP hidden layer {i} has width 0 (hidden = {:?})", self.hidden),
                "give every hidden layer a positive width, e.g. 256, or remove it",
            ));
        }
        Ok(())
    }

    /// Builds the network on `device` with burn's default Linear initialisation, which is
    /// PyTorch's: weight and bias ~ U(−1/√fan_in, 1/√fan_in). Wrap the call in
    /// [`init_seeded`](super::init_seeded) for reproducible weights.
    pub fn init(&self, device: &Device) -> Result<Mlp> {
        self.validate()?;
        let mut widths = vec![self.input];
        widths.extend(&self.hidden);
        widths.push(self.output);
        let layers = widths.windows(2).map(|w| LinearConfig::new(w[0], w[1]).init(device)).collect();
        let norms = if self.layer_norm {
            self.hidden.iter().map(|&h| LayerNormConfig::new(h).init(device)).collect()
        } else {
            Vec::new()
        };
        Ok(Mlp {
            layers,
            norms,
            activation: self.activation,
        })
    }
}

/// The network of an [`MlpConfig`].
///
/// Parameter names (checkpoints, optimiser state) follow burn's Module derive: `layers.{i}.weight`
/// of shape `[in, out]` (transposed relative to PyTorch's `[out, in]`), `layers.{i}.bias`, and with
/// LayerNorm `norms.{i}.gamma` / `norms.{i}.beta` for hidden layer `i`.
#[derive(Module, Debug)]
pub struct Mlp {
    /// The Linear layers, input side first; the last one is the output layer.
    pub layers: Vec<Linear>,
    /// One LayerNorm per hidden layer, or none.
    pub norms: Vec<LayerNorm>,
    /// Not a parameter: it is part of the config, so it is skipped by save/load and optimisers.
    #[module(skip)]
    activation: Activation,
}

impl Mlp {
    /// Maps `[..., input]` to `[..., output]`.
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let last = self.layers.len() - 1;
        let mut x = x;
        for (i, layer) in self.layers.iter().enumerate() {
            x = super::linear(layer, x);
            if i < last {
                x = match (self.norms.get(i), self.activation) {
                    (Some(norm), Activation::Gelu) => super::norm_gelu(x, norm, None),
                    (Some(norm), act) => act.apply(norm.forward(x)),
                    (None, act) => act.apply(x),
                };
            }
        }
        x
    }

    /// The nonlinearity between hidden layers.
    pub fn activation(&self) -> Activation {
        self.activation
    }
}
