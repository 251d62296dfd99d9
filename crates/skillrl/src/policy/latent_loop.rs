//! Executing a latent closed loop, the part every skill policy shares: hold each episode's
//! current latent z, ask for a new one every k ≤ H steps, and in between decode π_θ(a | s, z) at
//! the current state (closed loop), with each episode's action noise from its own stream.

use rand_distr::{Distribution, StandardNormal};

use super::skill_bc::{Decode, SkillPolicyConfig};
use crate::error::Result;
use crate::nn::{self, Device, Tensor};
use crate::rng::{self, Rng};
use crate::skill::{PolicyDecoder, SkillVae};

/// The per-episode state of a skill policy between replanning steps.
pub(crate) struct LatentLoop {
    cfg: SkillPolicyConfig,
    obs_dim: usize,
    act_dim: usize,
    device: Device,
    z: Option<Tensor<2>>,
    t: usize,
    rngs: Vec<Rng>,
}

impl LatentLoop {
    /// A loop that is not running yet; [`reset`](Self::reset) starts its episodes.
    pub(crate) fn new(cfg: SkillPolicyConfig, obs_dim: usize, act_dim: usize, device: Device) -> Self {
        LatentLoop {
            cfg,
            obs_dim,
            act_dim,
            device,
            z: None,
            t: 0,
            rngs: Vec::new(),
        }
    }

    /// Starts one episode per seed; episode k's action noise comes from `seeds[k]` alone.
    pub(crate) fn reset(&mut self, seeds: &[u64]) {
        self.rngs = seeds.iter().map(|&s| rng::seeded(s)).collect();
        self.z = None;
        self.t = 0;
    }

    /// One action per episode from `vae`'s decoder. On a replanning step `choose` gets the states `[n, S]` and returns
    /// the latents `[n, Z]` to execute until the next one.
    pub(crate) fn act(
        &mut self,
        vae: &SkillVae,
        obs: &[f64],
        actions: &mut [f64],
        choose: impl FnOnce(Tensor<2>) -> Result<Tensor<2>>,
    ) -> Result<()> {
        self.act_with(&vae.decoder, obs, actions, choose)
    }

    /// [`act`](Self::act) with `decoder` alone, for skill models other than [`SkillVae`]
    /// (VQSkills' latents are its codes, concatenated).
    pub(crate) fn act_with(
        &mut self,
        decoder: &PolicyDecoder,
        obs: &[f64],
        actions: &mut [f64],
        choose: impl FnOnce(Tensor<2>) -> Result<Tensor<2>>,
    ) -> Result<()> {
        let n = obs.len() / self.obs_dim;
        let states = nn::tensor_from(&obs.iter().map(|&v| v as f32).collect::<Vec<_>>(), [n, self.obs_dim], &self.device);
        let z = match &self.z {
            Some(z) if !self.t.is_multiple_of(self.cfg.replan_every) => z.clone(),
            _ => choose(states.clone())?,
        };
        self.z = Some(z.clone());
        self.t += 1;
        let noise: Vec<f32> = match self.cfg.decode {
            Decode::Mean => vec![0.0; n * self.act_dim],
            // Each episode draws from its own stream, so its actions do not depend on the batch.
            Decode::Sample => self
                .rngs
                .iter_mut()
                .flat_map(|r| (0..self.act_dim).map(|_| StandardNormal.sample(r)).collect::<Vec<f32>>())
                .collect(),
        };
        let noise = nn::tensor_from(&noise, [n, self.act_dim], &self.device);
        let a = nn::to_vec(decoder.sample(states, z, noise));
        for (dst, src) in actions.iter_mut().zip(a) {
            *dst = f64::from(src);
        }
        Ok(())
    }
}
