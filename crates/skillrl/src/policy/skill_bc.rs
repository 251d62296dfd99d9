//! Skill behaviour cloning: at a replanning step, take the prior's mean latent z = μ_ω(s) and
//! decode it with π_θ(a | s, z) closed loop (the current state at every step) until the next
//! replanning step, every k ≤ H steps.

use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use super::Policy;
use crate::error::{Error, Result};
use crate::nn::{self, Device, Tensor};
use crate::rng::{self, Rng};
use crate::skill::SkillVae;

/// How a skill policy turns a latent into actions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Decode {
    /// Sample each action from π(a | s, z) (the reference).
    Sample,
    /// Take the mean of each (autoregressive) component.
    Mean,
}

/// Settings of every policy that executes skills.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SkillPolicyConfig {
    /// Choose a new latent every this many steps (k ≤ H; the reference replans every 10 on maze2d).
    pub replan_every: usize,
    /// Sampled or mean actions.
    pub decode: Decode,
}

impl Default for SkillPolicyConfig {
    fn default() -> Self {
        SkillPolicyConfig {
            replan_every: 10,
            decode: Decode::Sample,
        }
    }
}

impl SkillPolicyConfig {
    /// `replan_every` must be in 1..=H.
    pub fn validate(&self, horizon: usize) -> Result<()> {
        if self.replan_every == 0 || self.replan_every > horizon {
            return Err(Error::config(
                format!(
                    "`replan_every` = {} must be between 1 and the skill horizon {horizon}",
                    self.replan_every
                ),
                "a skill is decoded for at most H steps; use e.g. 10",
            ));
        }
        Ok(())
    }
}

/// Executes the prior's mean skill.
pub struct SkillBcPolicy {
    vae: SkillVae,
    cfg: SkillPolicyConfig,
    obs_dim: usize,
    act_dim: usize,
    device: Device,
    z: Option<Tensor<2>>,
    t: usize,
    rngs: Vec<Rng>,
}

impl SkillBcPolicy {
    /// The policy of a trained skill model.
    pub fn new(vae: SkillVae, cfg: SkillPolicyConfig, obs_dim: usize, act_dim: usize, device: Device) -> Result<Self> {
        cfg.validate(vae.horizon())?;
        Ok(SkillBcPolicy {
            vae,
            cfg,
            obs_dim,
            act_dim,
            device,
            z: None,
            t: 0,
            rngs: Vec::new(),
        })
    }
}

impl Policy for SkillBcPolicy {
    fn name(&self) -> String {
        "skill-bc".into()
    }

    fn reset(&mut self, seeds: &[u64]) {
        self.rngs = seeds.iter().map(|&s| rng::seeded(s)).collect();
        self.z = None;
        self.t = 0;
    }

    fn act(&mut self, obs: &[f64], actions: &mut [f64]) -> Result<()> {
        let n = obs.len() / self.obs_dim;
        let states = nn::tensor_from(&obs.iter().map(|&v| v as f32).collect::<Vec<_>>(), [n, self.obs_dim], &self.device);
        if self.t.is_multiple_of(self.cfg.replan_every) || self.z.is_none() {
            self.z = Some(self.vae.prior(states.clone()).mean);
        }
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
        let a = nn::to_vec(self.vae.decoder.sample(states, self.z.clone().expect("set above"), noise));
        for (dst, src) in actions.iter_mut().zip(a) {
            *dst = f64::from(src);
        }
        Ok(())
    }
}
