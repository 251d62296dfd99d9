//! A trained diffusion prior as its users see it: the denoiser with its schedule, drawing latents
//! for a batch of conditions (LDGC, LDCP, LDCQ's support sets, the latent figure).

use std::sync::OnceLock;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::sampler::{self, SamplerConfig, SamplerKind};
use super::schedule::Schedule;
use super::{Bound, Denoiser, HostNet};
use crate::error::{Error, Result};
use crate::nn::{self, Module, Tensor};
use crate::rng::Rng;

/// p_ψ(z | c): a denoiser and the schedule it was trained with.
#[derive(Debug)]
pub struct LatentPrior {
    net: Denoiser,
    schedule: Schedule,
    /// The host pass's frozen parts of `net`, made by the first sampling call on the CPU.
    host: OnceLock<HostNet>,
}

impl LatentPrior {
    /// The prior of a trained `net` on `schedule`.
    pub fn new(net: Denoiser, schedule: Schedule) -> Self {
        LatentPrior {
            net,
            schedule,
            host: OnceLock::new(),
        }
    }

    /// The network.
    pub fn net(&self) -> &Denoiser {
        &self.net
    }

    /// The schedule.
    pub fn schedule(&self) -> &Schedule {
        &self.schedule
    }

    /// `samples` latents for each row of `cond` `[N, C]`, as `[N·samples, Z]` grouped by row.
    ///
    /// The rows are split into `rngs.len()` equal consecutive groups (one per episode, say), and
    /// a group's initial and ancestral noise come from its generator alone, so an episode's
    /// latents do not depend on which other episodes share the batch. Fails if `sampler` does not
    /// fit the schedule.
    ///
    /// # Panics
    /// If `rngs` is empty or its length does not divide N.
    pub fn sample(&self, cond: Tensor<2>, samples: usize, sampler: &SamplerConfig, rngs: &mut [Rng]) -> Result<Tensor<2>> {
        sampler.validate(&self.schedule)?;
        let [n, _] = cond.dims();
        assert!(
            !rngs.is_empty() && n.is_multiple_of(rngs.len()),
            "{} generators do not split {n} condition rows",
            rngs.len()
        );
        // Sampling runs off autodiff (`Module::valid` copies handles, not weights): a forward pass
        // on the autodiff device leaves graph entries behind, even untracked, which burn sweeps
        // only during later backward passes, one layer per pass, each pass walking all of them;
        // and off autodiff the denoiser's blocks take the fused LayerNorm–FiLM–GELU pass.
        let device = cond.device();
        let (net, cond) = (self.net.clone().valid(), cond.without_autodiff());
        let rows = n / rngs.len() * samples;
        let z = net.z_dim();
        let noise: Vec<Tensor<2>> = rngs.iter_mut().map(|r| nn::standard_normal(r, [rows, z], &cond.device())).collect();
        let bound = Bound::with_host(&net, cond, &self.host);
        let noise = Tensor::cat(noise, 0);
        let parts = if n == 1 && bound.on_host() && !sampler.draws_ancestral_noise() {
            rayon::current_num_threads().min(rows / MIN_PART_ROWS)
        } else {
            1
        };
        let latents = if parts > 1 {
            sample_in_parts(&bound, &self.schedule, sampler, noise, parts)
        } else {
            sampler::sample_grouped(&bound, &self.schedule, sampler, noise, rngs)
        };
        Ok(latents.to_device(&device))
    }
}

/// Fewest latents per part of [`sample_in_parts`].
const MIN_PART_ROWS: usize = 16;

/// A sampler without ancestral noise run from `noise` = z_T in `parts` near-equal parts of its
/// rows, side by side on rayon's pool: one state's samples (an episode's decision) then use every
/// core, where the host pass's tiles of one state are a single task per step. The latents are
/// those of one call, bit for bit: the host pass computes each latent's prediction alone
/// ([`Bound::on_host`]), and nothing else in the sampler mixes rows. One LDCQ decision on 2
/// cores took 1.7 ms against 2.8 in one part, back to back (`benches/stages.rs`); with a few
/// idle milliseconds between decisions both were slower on the 2-vCPU VM, and the parts still
/// ahead (README, issue 7).
fn sample_in_parts(bound: &Bound<'_>, schedule: &Schedule, sampler: &SamplerConfig, noise: Tensor<2>, parts: usize) -> Tensor<2> {
    let [rows, z] = noise.dims();
    let bounds: Vec<usize> = (0..=parts).map(|i| i * rows / parts).collect();
    let latents: Vec<Tensor<2>> = bounds
        .par_windows(2)
        .map(|w| sampler::sample_from_terminal(bound, schedule, sampler, noise.clone().slice([w[0]..w[1], 0..z])))
        .collect();
    Tensor::cat(latents, 0)
}

/// How a policy samples the prior at decision time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PriorSampling {
    /// The sampler. Default: DDIM with 10 steps and η = 0, no extra steps, w = 1 — a tenth of
    /// the reference's 105 evaluations per latent.
    pub sampler: SamplerConfig,
    /// Latents per decision for the policies that choose among several (LDCP, LDCQ; the
    /// reference's 50). LDGC executes a single draw.
    pub samples: usize,
}

impl Default for PriorSampling {
    fn default() -> Self {
        PriorSampling {
            sampler: SamplerConfig {
                kind: SamplerKind::Ddim,
                steps: Some(10),
                extra_steps: 0,
                ..SamplerConfig::default()
            },
            samples: 50,
        }
    }
}

impl PriorSampling {
    /// `samples` ≥ 1 and a sampler that fits `schedule`.
    pub fn validate(&self, schedule: &Schedule) -> Result<()> {
        if self.samples == 0 {
            return Err(Error::config(
                "prior sampling `samples` is 0",
                "draw at least one latent per decision, e.g. 50",
            ));
        }
        self.sampler.validate(schedule)
    }
}
