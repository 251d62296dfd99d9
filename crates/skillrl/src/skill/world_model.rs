//! The temporally abstract world model (TAWM) p_ψ(s_{t+H} | s_t, z): where a skill ends up.
//!
//! It is trained on the skill's outcome s_{t+H} (the reference uses s_{t+H−1}, an off-by-one:
//! reference-spec.md §9 item 4) with z **detached**, so that its loss shapes only ψ and never the
//! encoder (thesis eq. 3.1–3.4, the causal fix). The detach lives in
//! [`SkillVae::loss`](super::SkillVae::loss), where the latent is handed over.

use crate::Result;
use crate::nn::{DiagGaussian, GaussianMlp, GaussianMlpConfig, Module, Tensor};

/// p_ψ(s_{t+H} | s_t, z) as a diagonal Gaussian over the absolute next state.
#[derive(Module, Debug)]
pub struct WorldModel {
    net: GaussianMlp,
}

impl WorldModel {
    /// A world model for `obs_dim` states and `z_dim` latents.
    pub fn new(obs_dim: usize, z_dim: usize, hidden: usize, min_std: f64, device: &crate::nn::Device) -> Result<Self> {
        Ok(WorldModel {
            net: GaussianMlpConfig {
                input: obs_dim + z_dim,
                hidden,
                output: obs_dim,
                min_std,
            }
            .init(device)?,
        })
    }

    /// The predicted distribution of s_{t+H} for states `[B, S]` and latents `[B, Z]`.
    pub fn forward(&self, state: Tensor<2>, z: Tensor<2>) -> DiagGaussian<2> {
        self.net.forward(Tensor::cat(vec![state, z], 1))
    }
}
