//! Diagonal Gaussians: the output head that the reference builds for every distribution (skill
//! posterior, prior, policy decoder, TAWM; reference-spec.md §2), and the closed-form
//! log-density, entropy and KL divergence the losses need.

use serde::{Deserialize, Serialize};

use super::mlp::{Activation, Mlp, MlpConfig};
use super::{Device, Module, Tensor, activation};
use crate::error::{Error, Result};

/// ½·ln(2π).
const HALF_LN_2PI: f64 = 0.918_938_533_204_672_8;

/// Shape of a [`GaussianHead`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GaussianHeadConfig {
    /// Input features (the trunk's output width).
    pub input: usize,
    /// Hidden width of each of the two heads (256 in the reference).
    pub hidden: usize,
    /// Dimensions of the Gaussian.
    pub output: usize,
    /// Floor added to σ after the Softplus: σ = softplus(·) + min_std. The reference has no
    /// floor (0, the default); a small positive value (1e-4, say) keeps log-densities finite when
    /// the network drives softplus towards 0.
    #[serde(default)]
    pub min_std: f64,
}

impl GaussianHeadConfig {
    /// `input → hidden → output` heads with no σ floor (the reference).
    pub fn new(input: usize, hidden: usize, output: usize) -> Self {
        GaussianHeadConfig {
            input,
            hidden,
            output,
            min_std: 0.0,
        }
    }

    /// Widths at least 1; `min_std` finite and ≥ 0.
    pub fn validate(&self) -> Result<()> {
        if self.input == 0 || self.hidden == 0 || self.output == 0 {
            return Err(Error::config(
                format!(
                    "Gaussian head widths must be at least 1, got input {} hidden {} output {}",
                    self.input, self.hidden, self.output
                ),
                "set input/hidden/output to positive widths (hidden 256 in the reference)",
            ));
        }
        if !(self.min_std.is_finite() && self.min_std >= 0.0) {
            return Err(Error::config(
                format!("Gaussian head min_std must be finite and ≥ 0, got {}", self.min_std),
                "use 0 (the reference: no floor) or a small positive floor such as 1e-4",
            ));
        }
        Ok(())
    }

    /// Builds the head with PyTorch-style default Linear initialisation.
    pub fn init(&self, device: &Device) -> Result<GaussianHead> {
        self.validate()?;
        let head = MlpConfig {
            input: self.input,
            hidden: vec![self.hidden],
            output: self.output,
            activation: Activation::Relu,
            layer_norm: false,
        };
        Ok(GaussianHead {
            mean: head.init(device)?,
            std: head.init(device)?,
            min_std: self.min_std,
        })
    }
}

/// μ head Linear(in→h)–ReLU–Linear(h→out) and σ head Linear(in→h)–ReLU–Linear(h→out)–Softplus
/// (+ `min_std`), side by side on the same input.
///
/// Parameters: `mean.layers.{0,1}.{weight,bias}` and `std.layers.{0,1}.{weight,bias}`.
#[derive(Module, Debug)]
pub struct GaussianHead {
    /// The μ head.
    pub mean: Mlp,
    /// The σ head, before the Softplus.
    pub std: Mlp,
    /// Floor added after the Softplus.
    min_std: f64,
}

impl GaussianHead {
    /// The distribution for features `x` of shape `[..., input]`; μ and σ are `[..., output]`.
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> DiagGaussian<D> {
        let mean = self.mean.forward(x.clone());
        // PyTorch's Softplus (β = 1, linear above 20), which burn's matches.
        let mut std = activation::softplus(self.std.forward(x), 1.0);
        if self.min_std > 0.0 {
            std = std.add_scalar(self.min_std);
        }
        DiagGaussian { mean, std }
    }
}

/// A Gaussian with independent components over the last dimension: N(μ, diag σ²).
///
/// Reductions ([`log_prob`](Self::log_prob), [`entropy`](Self::entropy), [`kl`]) sum over the last
/// dimension and keep it with size 1, so a `[B, Z]` distribution gives `[B, 1]`.
#[derive(Debug, Clone)]
pub struct DiagGaussian<const D: usize> {
    /// μ.
    pub mean: Tensor<D>,
    /// σ (standard deviation, not variance), > 0.
    pub std: Tensor<D>,
}

impl<const D: usize> DiagGaussian<D> {
    /// log N(x; μ, σ) = Σ_i −(x_i − μ_i)²/(2σ_i²) − ln σ_i − ½ ln 2π.
    pub fn log_prob(&self, x: Tensor<D>) -> Tensor<D> {
        let z = (x - self.mean.clone()) / self.std.clone();
        let per_dim = z.square().mul_scalar(-0.5) - self.std.clone().log();
        let per_dim = per_dim.sub_scalar(HALF_LN_2PI);
        per_dim.sum_dim(D - 1)
    }

    /// Differential entropy Σ_i ½ + ½ ln 2π + ln σ_i.
    pub fn entropy(&self) -> Tensor<D> {
        self.std.clone().log().add_scalar(0.5 + HALF_LN_2PI).sum_dim(D - 1)
    }

    /// Reparameterised sample μ + σ·ε. The caller draws ε ~ N(0, 1) with the shape of μ from a
    /// seeded source ([`standard_normal`](super::standard_normal)), so the sample is reproducible
    /// and gradients flow to μ and σ.
    pub fn rsample(&self, eps: Tensor<D>) -> Tensor<D> {
        self.mean.clone() + self.std.clone() * eps
    }

    /// KL(self ‖ N(0, I)) = Σ_i ½(σ_i² + μ_i² − 1) − ln σ_i.
    pub fn kl_standard_normal(&self) -> Tensor<D> {
        let half = (self.std.clone().square() + self.mean.clone().square())
            .sub_scalar(1.0)
            .mul_scalar(0.5);
        (half - self.std.clone().log()).sum_dim(D - 1)
    }

    /// KL(self ‖ p); see [`kl`].
    pub fn kl(&self, p: &DiagGaussian<D>) -> Tensor<D> {
        kl(self, p)
    }
}

/// Analytic KL(q ‖ p) = Σ_i ln(σp_i/σq_i) + (σq_i² + (μq_i − μp_i)²)/(2σp_i²) − ½, summed over
/// the last dimension. Gradients flow to both q and p (the reference trains its prior this way).
pub fn kl<const D: usize>(q: &DiagGaussian<D>, p: &DiagGaussian<D>) -> Tensor<D> {
    let var_p = p.std.clone().square();
    let num = q.std.clone().square() + (q.mean.clone() - p.mean.clone()).square();
    let per_dim = p.std.clone().log() - q.std.clone().log() + (num / var_p.mul_scalar(2.0)).sub_scalar(0.5);
    per_dim.sum_dim(D - 1)
}
