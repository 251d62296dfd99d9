//! The conditional Gaussian every skill-model network is made of (reference-spec.md §2.2–2.4):
//! a trunk Linear(in→h)–ReLU–Linear(h→h)–ReLU followed by a [`GaussianHead`].

use serde::{Deserialize, Serialize};

use super::gaussian::{DiagGaussian, GaussianHead, GaussianHeadConfig};
use super::mlp::{Mlp, MlpConfig};
use super::{Device, Module, Tensor, activation};
use crate::error::Result;

/// Shape of a [`GaussianMlp`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GaussianMlpConfig {
    /// Input features.
    pub input: usize,
    /// Width of the trunk and of the two heads.
    pub hidden: usize,
    /// Dimensions of the Gaussian.
    pub output: usize,
    /// Floor added to σ after the Softplus (0 in the reference).
    pub min_std: f64,
}

impl GaussianMlpConfig {
    /// Builds the network (wrap in [`init_seeded`](super::init_seeded) for reproducible weights).
    pub fn init(&self, device: &Device) -> Result<GaussianMlp> {
        Ok(GaussianMlp {
            trunk: MlpConfig::new(self.input, vec![self.hidden], self.hidden).init(device)?,
            head: GaussianHeadConfig {
                min_std: self.min_std,
                ..GaussianHeadConfig::new(self.hidden, self.hidden, self.output)
            }
            .init(device)?,
        })
    }
}

/// x ↦ N(μ(x), diag σ(x)²) through a two-layer ReLU trunk.
#[derive(Module, Debug)]
pub struct GaussianMlp {
    /// Linear–ReLU–Linear; a ReLU follows it in [`forward`](Self::forward).
    pub trunk: Mlp,
    /// The μ and σ heads.
    pub head: GaussianHead,
}

impl GaussianMlp {
    /// The distribution for features `x` of shape `[..., input]`.
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> DiagGaussian<D> {
        self.head.forward(activation::relu(self.trunk.forward(x)))
    }
}
