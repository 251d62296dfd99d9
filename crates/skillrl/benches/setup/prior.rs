//! The diffusion prior at decision-time shapes (reference-spec.md §3, §6): 100 states (episodes)
//! × 50 latents, z = 16, maze2d's 4-dim state, the default (the reference's) denoiser and
//! schedule. Shared by the `diffusion` and `stages` benches, with the FLOP counts
//! (bench/peer/README.md).

use skillrl::diffusion::{Denoiser, DenoiserConfig, LatentPrior, Schedule, ScheduleConfig};
use skillrl::nn::{self, Device, Module, Tensor};
use skillrl::rng;

/// Conditions per call.
pub const STATES: usize = 100;
/// Latents per condition.
pub const SAMPLES: usize = 50;
/// Latent size.
pub const Z: usize = 16;
/// State size (the condition).
pub const S: usize = 4;

/// The default denoiser with seeded weights, without gradients.
pub fn denoiser(device: &Device) -> Denoiser {
    nn::init_seeded(device, 0, |d| DenoiserConfig::default().init(Z, S, d).expect("a valid config")).no_grad()
}

/// [`denoiser`] on the default schedule.
pub fn prior(device: &Device) -> LatentPrior {
    LatentPrior::new(
        denoiser(device),
        Schedule::new(&ScheduleConfig::default()).expect("a valid schedule"),
    )
}

/// [`STATES`] random conditions.
pub fn states(device: &Device) -> Tensor<2> {
    nn::standard_normal::<2>(&mut rng::seeded(2), [STATES, S], device)
}

/// Multiply-accumulates per row of the parts of the denoiser (`diffusion/denoiser.rs`).
pub struct DenoiserMacs {
    /// Time embedding and every block's FiLM projection, per step.
    pub time: u64,
    /// Condition embedding and every block's condition term, per condition row.
    pub condition: u64,
    /// Everything else (input, blocks, level Linears, output), per latent.
    pub latent: u64,
}

impl DenoiserMacs {
    /// The counts of the default denoiser, the reference's.
    pub fn reference() -> Self {
        let cfg = DenoiserConfig::default();
        let (e, w) = (cfg.embed, &cfg.widths);
        // Down path, up path back to the top, final block: the order `DenoiserConfig::init` builds.
        let blocks: Vec<usize> = w.iter().chain(w.iter().rev().skip(1)).chain(&w[..1]).copied().collect();
        let levels: usize = w.windows(2).map(|p| p[0] * p[1]).sum();
        DenoiserMacs {
            time: (cfg.time_features * e + e * e + blocks.iter().map(|d| e * 2 * d).sum::<usize>()) as u64,
            condition: (S * e + e * e + blocks.iter().map(|d| e * d + d * d).sum::<usize>()) as u64,
            latent: (2 * Z * w[0] + blocks.iter().map(|d| 2 * d * d).sum::<usize>() + 2 * levels) as u64,
        }
    }

    /// FLOPs of drawing [`SAMPLES`] latents for each of `states` conditions with `evaluations`
    /// network calls and shared conditioning: the condition terms once per state, the time terms
    /// once per call, the rest per latent and call.
    pub fn sample_flops(&self, states: usize, evaluations: usize) -> u64 {
        let (n, m, k) = (states as u64, SAMPLES as u64, evaluations as u64);
        2 * (n * self.condition + k * (self.time + n * m * self.latent))
    }
}
