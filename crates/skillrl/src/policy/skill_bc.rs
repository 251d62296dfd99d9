//! Skill behaviour cloning: at a replanning step, take the prior's mean latent z = μ_ω(s) and
//! decode it with π_θ(a | s, z) closed loop (the current state at every step) until the next
//! replanning step, every k ≤ H steps.

use serde::{Deserialize, Serialize};

use super::Policy;
use super::latent_loop::LatentLoop;
use crate::error::{Error, Result};
use crate::nn::Device;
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
    exec: LatentLoop,
}

impl SkillBcPolicy {
    /// The policy of a trained skill model.
    pub fn new(vae: SkillVae, cfg: SkillPolicyConfig, obs_dim: usize, act_dim: usize, device: Device) -> Result<Self> {
        cfg.validate(vae.horizon())?;
        Ok(SkillBcPolicy {
            vae,
            exec: LatentLoop::new(cfg, obs_dim, act_dim, device),
        })
    }
}

impl Policy for SkillBcPolicy {
    fn name(&self) -> String {
        "skill-bc".into()
    }

    fn reset(&mut self, seeds: &[u64]) {
        self.exec.reset(seeds);
    }

    fn act(&mut self, obs: &[f64], actions: &mut [f64]) -> Result<()> {
        let vae = &self.vae;
        self.exec.act(vae, obs, actions, |states| Ok(vae.prior(states).mean))
    }
}
