//! LDGC, latent diffusion goal conditioning (thesis §4.3.3): at a replanning step draw one latent
//! from the goal-conditioned prior p_ψ(z | s, g) with the task's goal as g, and decode it closed
//! loop until the next replanning step. No value function and no model: the prior alone, pushed
//! towards the goal by classifier-free guidance.

use super::latent_loop::LatentLoop;
use super::{Policy, SkillPolicyConfig};
use crate::diffusion::{LatentPrior, PriorSampling};
use crate::error::{Error, Result};
use crate::nn::{self, Device, Tensor};
use crate::rng::{self, Rng};
use crate::skill::SkillVae;

/// Executes the goal-conditioned prior's latents.
pub struct LdgcPolicy {
    vae: SkillVae,
    prior: LatentPrior,
    sampling: PriorSampling,
    goal: Vec<f32>,
    exec: LatentLoop,
    rngs: Vec<Rng>,
}

impl LdgcPolicy {
    /// The policy of a trained VAE and a prior conditioned on (state, goal), heading for `goal`.
    pub fn new(
        vae: SkillVae,
        prior: LatentPrior,
        sampling: PriorSampling,
        skill: SkillPolicyConfig,
        goal: Vec<f32>,
        device: Device,
    ) -> Result<Self> {
        let (obs_dim, act_dim) = (vae.obs_dim(), vae.act_dim());
        skill.validate(vae.horizon())?;
        if prior.net().cond_dim() != obs_dim + goal.len() {
            return Err(Error::config(
                format!(
                    "the prior takes {} condition features, but states ({obs_dim}) and the goal ({}) make {}",
                    prior.net().cond_dim(),
                    goal.len(),
                    obs_dim + goal.len()
                ),
                "LDGC needs a goal-conditioned prior: `skillrl train prior --vae RUNDIR --goal hindsight`",
            ));
        }
        Ok(LdgcPolicy {
            vae,
            prior,
            sampling,
            goal,
            exec: LatentLoop::new(skill, obs_dim, act_dim, device),
            rngs: Vec::new(),
        })
    }
}

impl Policy for LdgcPolicy {
    fn name(&self) -> String {
        "ldgc".into()
    }

    fn reset(&mut self, seeds: &[u64]) {
        self.exec.reset(seeds);
        // The prior's draws get a stream of their own, apart from the action noise.
        self.rngs = seeds.iter().map(|&s| rng::stream(s, rng::tag::PRIOR)).collect();
    }

    fn act(&mut self, obs: &[f64], actions: &mut [f64]) -> Result<()> {
        let (prior, sampling, goal, rngs) = (&self.prior, &self.sampling, &self.goal, &mut self.rngs);
        self.exec.act(&self.vae, obs, actions, |states| {
            let [n, _] = states.dims();
            let goals = nn::tensor_from(goal, [1, goal.len()], &states.device()).repeat_dim(0, n);
            prior.sample(Tensor::cat(vec![states, goals], 1), 1, &sampling.sampler, rngs)
        })
    }
}
