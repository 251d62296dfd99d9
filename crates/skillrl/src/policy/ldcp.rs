//! LDCP, latent diffusion-constrained planning (thesis §4.3.4, Algorithm 4): at a replanning
//! step draw n latents from the prior p_ψ(z | s), predict where each skill ends with the world
//! model's mean, and execute the latent whose predicted outcome is closest to the goal.
//!
//! With `depth` d > 1 (the reference's greedy planner uses 3), every branch is rolled on for
//! d − 1 more skills, each a single fresh draw from the prior at the branch's predicted state,
//! and the branch is scored by its final predicted position; the first latent of the best branch
//! is executed. Depth 1 is the thesis' algorithm.

use serde::{Deserialize, Serialize};

use super::latent_loop::LatentLoop;
use super::{Policy, SkillPolicyConfig};
use crate::diffusion::{LatentPrior, PriorSampling};
use crate::error::{Error, Result};
use crate::nn::{self, Device, Int, Tensor};
use crate::rng::{self, Rng};
use crate::skill::SkillVae;

/// LDCP's planning settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LdcpConfig {
    /// Skills per branch (1: the thesis; 3: the reference's greedy planner).
    pub depth: usize,
}

impl Default for LdcpConfig {
    fn default() -> Self {
        LdcpConfig { depth: 1 }
    }
}

impl LdcpConfig {
    /// `depth` ≥ 1.
    pub fn validate(&self) -> Result<()> {
        if self.depth == 0 {
            return Err(Error::config("LDCP `depth` is 0", "plan at least one skill ahead: depth = 1"));
        }
        Ok(())
    }
}

/// Plans with the prior and the world model.
pub struct LdcpPolicy {
    vae: SkillVae,
    prior: LatentPrior,
    sampling: PriorSampling,
    cfg: LdcpConfig,
    goal: [f32; 2],
    exec: LatentLoop,
    rngs: Vec<Rng>,
}

impl LdcpPolicy {
    /// The planner of a trained VAE (with its world model) and state-conditioned prior, heading
    /// for the xy position `goal` (observation columns 0 and 1).
    pub fn new(
        vae: SkillVae,
        prior: LatentPrior,
        sampling: PriorSampling,
        cfg: LdcpConfig,
        skill: SkillPolicyConfig,
        goal: [f32; 2],
        device: Device,
    ) -> Result<Self> {
        let (obs_dim, act_dim) = (vae.obs_dim(), vae.act_dim());
        cfg.validate()?;
        skill.validate(vae.horizon())?;
        if vae.world_model.is_none() {
            return Err(Error::config(
                "LDCP plans with the world model, and this VAE was trained without one",
                "retrain the VAE with `world_model = true` (the default)",
            ));
        }
        if prior.net().cond_dim() != obs_dim {
            return Err(Error::config(
                format!(
                    "the prior takes {} condition features, the states have {obs_dim}",
                    prior.net().cond_dim()
                ),
                "LDCP needs the state-conditioned prior: `skillrl train prior --vae RUNDIR` (no --goal)",
            ));
        }
        Ok(LdcpPolicy {
            vae,
            prior,
            sampling,
            cfg,
            goal,
            exec: LatentLoop::new(skill, obs_dim, act_dim, device),
            rngs: Vec::new(),
        })
    }
}

/// One planning step for n episodes.
#[derive(Debug, Clone)]
pub struct Plan {
    /// The first latents of every branch, `[n·m, Z]`, grouped by episode.
    pub candidates: Tensor<2>,
    /// Squared distance of each branch's final predicted position to the goal, `[n, m]`.
    pub costs: Tensor<2>,
    /// The executed latents, `[n, Z]`: each episode's candidate of least cost.
    pub chosen: Tensor<2>,
}

/// Plans for states `[n, S]`, episode k drawing from `rngs[k]`.
fn plan(
    vae: &SkillVae,
    prior: &LatentPrior,
    sampling: &PriorSampling,
    cfg: &LdcpConfig,
    goal: [f32; 2],
    rngs: &mut [Rng],
    states: Tensor<2>,
) -> Result<Plan> {
    let [n, s] = states.dims();
    let m = sampling.samples;
    let wm = vae.world_model.as_ref().expect("checked in LdcpPolicy::new");
    let candidates = prior.sample(states.clone(), m, &sampling.sampler, rngs)?;
    let mut predicted = wm
        .forward(
            states.unsqueeze_dim::<3>(1).repeat_dim(1, m).reshape([n * m, s]),
            candidates.clone(),
        )
        .mean;
    for _ in 1..cfg.depth {
        // One fresh draw per branch; episode k's m branches draw from its stream.
        let z = prior.sample(predicted.clone(), 1, &sampling.sampler, rngs)?;
        predicted = wm.forward(predicted, z).mean;
    }
    let device = predicted.device();
    let goal = nn::tensor_from(&goal, [1, 2], &device);
    let costs = (predicted.narrow(1, 0, 2) - goal).powi_scalar(2).sum_dim(1).reshape([n, m]);
    let best = costs.clone().argmin(1).reshape([n]) + Tensor::<1, Int>::arange(0..n as i64, &device).mul_scalar(m as i64);
    Ok(Plan {
        chosen: candidates.clone().select(0, best),
        candidates,
        costs,
    })
}

impl LdcpPolicy {
    /// The plan for states `[n, S]` of the episodes started by the last [`Policy::reset`]
    /// (what [`Policy::act`] executes on a replanning step; exposed for inspection and tests).
    pub fn plan(&mut self, states: Tensor<2>) -> Result<Plan> {
        plan(&self.vae, &self.prior, &self.sampling, &self.cfg, self.goal, &mut self.rngs, states)
    }
}

impl Policy for LdcpPolicy {
    fn name(&self) -> String {
        "ldcp".into()
    }

    fn reset(&mut self, seeds: &[u64]) {
        self.exec.reset(seeds);
        self.rngs = seeds.iter().map(|&s| rng::stream(s, rng::tag::PRIOR)).collect();
    }

    fn act(&mut self, obs: &[f64], actions: &mut [f64]) -> Result<()> {
        let LdcpPolicy {
            vae,
            prior,
            sampling,
            cfg,
            goal,
            exec,
            rngs,
        } = self;
        exec.act(vae, obs, actions, |states| {
            Ok(plan(vae, prior, sampling, cfg, *goal, rngs, states)?.chosen)
        })
    }
}
