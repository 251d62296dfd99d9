//! The latent diffusion prior p_ψ(z | s) (thesis §4.3.1; reference-spec.md §3): noise schedules,
//! the denoiser network, samplers, and training on a VAE's latents.
//!
//! The denoiser predicts the clean latent z₀ (x₀-prediction, as the thesis and the reference);
//! every sampler is written in terms of that prediction through [`X0Predictor`], so a sampler can
//! be tested against an analytic model and run unchanged on the trained network.

pub mod denoiser;
pub mod prior;
pub mod sampler;
pub mod schedule;
pub mod train;

pub use denoiser::{Bound, Denoiser, DenoiserConfig, HostNet};
pub use prior::{LatentPrior, PriorSampling};
pub use sampler::{DdpmVariance, SamplerConfig, SamplerKind, sample, sample_n};
pub use schedule::{AlphaBarMode, BetaSchedule, Schedule, ScheduleConfig};

use crate::nn::Tensor;

/// What a sampler needs from a denoiser: the predicted clean latent.
///
/// The condition (states, goals) is bound inside the implementor, so that work that depends only
/// on it is done once per sampling call rather than once per step.
pub trait X0Predictor {
    /// x̂₀ = f(z_t, c, t) for noisy latents `z_t` `[N, Z]` at schedule step `t` ∈ 1..=T; with
    /// `conditioned == false` the unconditional model f(z_t, ∅, t) (classifier-free guidance).
    fn predict_x0(&self, z_t: Tensor<2>, t: usize, conditioned: bool) -> Tensor<2>;
}
