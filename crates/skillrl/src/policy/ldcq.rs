//! LDCQ's policy (thesis §4.3.2, "Policy Execution"): at a replanning step draw n candidate
//! latents from the prior at the current state s, score each with min(Q_0, Q_1)(s, z) under the
//! online Q-nets, and execute the best one closed loop until the next replanning step. With the
//! VAE's Gaussian prior as the proposal it is BCQ-H, the thesis' baseline.
//!
//! The candidates are drawn and scored at the **current** state. The reference's maze2d script
//! instead predicts each candidate's outcome with the world model and scores a second round of
//! latents there, executing the latent best for the predicted future state at twice the
//! sampling cost (reference-spec.md §6.3, §9 item 14); that is not LDCQ and is not reproduced.

use super::latent_loop::LatentLoop;
use super::{Policy, SkillPolicyConfig};
use crate::diffusion::{LatentPrior, SamplerConfig};
use crate::error::{Error, Result};
use crate::nn::{self, Device, Module, Tensor};
use crate::q::{QLearner, SupportSource};
use crate::rng::{self, Rng};
use crate::skill::SkillVae;

/// Where the candidate latents come from.
#[derive(Debug)]
pub enum Proposal {
    /// The latent diffusion prior with a sampler: LDCQ.
    Diffusion {
        /// p_ψ(z | s) (boxed: the variant would otherwise make every `Proposal` its size).
        prior: Box<LatentPrior>,
        /// How it is sampled at decision time.
        sampler: SamplerConfig,
    },
    /// The skill VAE's prior N(μ_ω(s), σ_ω(s)): BCQ-H.
    GaussianPrior,
}

/// Chooses latents by their Q-value among the prior's proposals.
pub struct LdcqPolicy {
    vae: SkillVae,
    learner: QLearner,
    proposal: Proposal,
    samples: usize,
    exec: LatentLoop,
    rngs: Vec<Rng>,
}

impl LdcqPolicy {
    /// The policy of a trained VAE, Q learner and proposal, scoring `samples` candidates per
    /// decision (the reference: 50).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        vae: SkillVae,
        learner: QLearner,
        proposal: Proposal,
        samples: usize,
        skill: SkillPolicyConfig,
        obs_dim: usize,
        act_dim: usize,
        device: Device,
    ) -> Result<Self> {
        skill.validate(vae.horizon())?;
        if samples == 0 {
            return Err(Error::config(
                "LDCQ `samples` is 0",
                "score at least one candidate per decision, e.g. 50",
            ));
        }
        let net = learner.online(0);
        if net.state_dim() != obs_dim || net.z_dim() != vae.z_dim() {
            return Err(Error::config(
                format!(
                    "the Q-nets take {}-dimensional states and {}-dimensional latents; the task has {obs_dim} and the VAE {}",
                    net.state_dim(),
                    net.z_dim(),
                    vae.z_dim()
                ),
                "use the Q stage trained on this run's dataset and VAE",
            ));
        }
        // Acting runs off autodiff: forward passes on the autodiff device would leave graph
        // entries behind for the whole evaluation (see `QLearner::into_inference`).
        let policy = LdcqPolicy {
            vae: vae.valid(),
            learner: learner.into_inference(),
            proposal,
            samples,
            exec: LatentLoop::new(skill, obs_dim, act_dim, device.without_autodiff()),
            rngs: Vec::new(),
        };
        let source = source(&policy.proposal, &policy.vae);
        source.validate(obs_dim)?;
        if source.z_dim() != policy.vae.z_dim() {
            return Err(Error::config(
                format!(
                    "the prior draws {}-dimensional latents, the VAE has z_dim {}",
                    source.z_dim(),
                    policy.vae.z_dim()
                ),
                "use the prior trained on this run's VAE",
            ));
        }
        Ok(policy)
    }

    /// The plan for states `[n, S]` of the episodes started by the last [`Policy::reset`]
    /// (what [`Policy::act`] executes on a replanning step; exposed for inspection and tests).
    /// Its tensors are on the states' device without autodiff.
    pub fn plan(&mut self, states: Tensor<2>) -> Result<Plan> {
        plan(
            &source(&self.proposal, &self.vae),
            &self.learner,
            self.samples,
            &mut self.rngs,
            states,
        )
    }
}

fn source<'a>(proposal: &'a Proposal, vae: &'a SkillVae) -> SupportSource<'a> {
    match proposal {
        Proposal::Diffusion { prior, sampler } => SupportSource::Diffusion(prior, sampler),
        Proposal::GaussianPrior => SupportSource::GaussianPrior(vae),
    }
}

/// One decision for n episodes.
#[derive(Debug, Clone)]
pub struct Plan {
    /// The m candidates of every episode, `[n·m, Z]`, grouped by episode.
    pub candidates: Tensor<2>,
    /// max_k min_j Q_j(s, z_k) per episode, `[n]`: the chosen candidate's value.
    pub values: Vec<f32>,
    /// The index (0..m) of each episode's chosen candidate.
    pub index: Vec<usize>,
    /// The executed latents, `[n, Z]`.
    pub chosen: Tensor<2>,
}

/// Draws m candidates per state from `source`, episode k from `rngs[k]`, and picks the best.
fn plan(source: &SupportSource<'_>, learner: &QLearner, m: usize, rngs: &mut [Rng], states: Tensor<2>) -> Result<Plan> {
    let states = states.without_autodiff();
    let [n, _] = states.dims();
    let z = source.z_dim();
    let candidates = source.sample(states.clone(), m, rngs)?;
    let (values, index) = learner.value(states, candidates.clone().reshape([n, m, z]));
    let all = nn::to_vec(candidates.clone());
    let chosen: Vec<f32> = index
        .iter()
        .enumerate()
        .flat_map(|(k, &i)| &all[(k * m + i) * z..(k * m + i + 1) * z])
        .copied()
        .collect();
    Ok(Plan {
        chosen: nn::tensor_from(&chosen, [n, z], &candidates.device()),
        candidates,
        values,
        index,
    })
}

impl Policy for LdcqPolicy {
    fn name(&self) -> String {
        match self.proposal {
            Proposal::Diffusion { .. } => "ldcq".into(),
            Proposal::GaussianPrior => "bcq-h".into(),
        }
    }

    fn reset(&mut self, seeds: &[u64]) {
        self.exec.reset(seeds);
        // The proposals get a stream of their own, apart from the action noise.
        self.rngs = seeds.iter().map(|&s| rng::stream(s, rng::tag::PRIOR)).collect();
    }

    fn act(&mut self, obs: &[f64], actions: &mut [f64]) -> Result<()> {
        let LdcqPolicy {
            vae,
            learner,
            proposal,
            samples,
            exec,
            rngs,
        } = self;
        let proposals = source(proposal, vae);
        exec.act(vae, obs, actions, |states| {
            Ok(plan(&proposals, learner, *samples, rngs, states)?.chosen)
        })
    }
}
