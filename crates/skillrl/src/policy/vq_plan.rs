//! VQSkills' planners (thesis §3.4.2, eq. 3.5; reference-spec.md §7.3), for maze2d's goal cost.
//!
//! Both plan a sequence of L skills, each skill n codes (one per slot), roll it out on the world
//! model's mean from the current state, cost it with OPOSM's [`goal_cost`] (the distance from
//! the goal to the nearest predicted position), and execute the first skill's quantised latent
//! closed loop, replanning every k ≤ H steps.
//!
//! - [`VqCemPolicy`], the thesis' modified CEM, whose public code does not exist (V plans by
//!   exhaustive search). CEM searches the prior-whitened space as OPOSM does: plan step i is ε_i,
//!   its continuous skill z_i⁽⁰⁾ = μ_ω(s_{i−1}) + σ_ω(s_{i−1})·ε_i, and every candidate is
//!   snapped **inside the rollout**, slot by slot, to its nearest codes z_i = VQ(z_i⁽⁰⁾) before the
//!   world model sees it (eq. 3.5), so every costed plan is a code sequence.
//!
//!   Why inside the rollout, not through CEM's projection hook: μ_ω and σ_ω are evaluated at the
//!   predicted states, so the whitened candidate's codes exist only once the rollout has reached
//!   step i; a projection before the rollout could only snap in z-space, where there is no prior
//!   to centre the search on. Snapping inside also keeps CEM's refit continuous: the elites are
//!   refitted as the ε that produced them, spread over the codes' cells, whereas refitting the
//!   snapped points would collapse the search onto one code sequence (σ at CEM's floor) as soon as
//!   the elites agree, and stop exploring. ε = 0 is the snapped prior mean, and ε ~ N(0, 1) draws
//!   codes about as the encoder would at that state (the prior fits z_e).
//!
//! - [`VqSearchPolicy`], V's exhaustive search: every one of the k^(n·L) code sequences is rolled
//!   out and the cheapest kept (the lowest in lexicographic order on a tie), when there are at
//!   most `limit`; otherwise construction fails and says to use CEM.
//!
//! Each episode's CEM draws only from its own stream of its seed, and its action noise from
//! another, so an episode's plan does not depend on which episodes share its batch.

use serde::{Deserialize, Serialize};

use super::Policy;
use super::latent_loop::LatentLoop;
use super::oposm::{PLAN_STREAM, Rollout, goal_cost, plan_towards, roll_with, xy_goal};
use super::skill_bc::SkillPolicyConfig;
use crate::error::{Error, Result};
use crate::nn::{self, Device, Int, Tensor};
use crate::plan::{Cem, CemConfig, Codebook, code_sequences};
use crate::rng;
use crate::skill::{VqSkillModel, indices};

/// The snapped CEM planner's settings.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VqCemConfig {
    /// The search over whitened skills (Appendix A.2: "the same planning parameters as OPOSM";
    /// depth 10, 10 iterations, population 100, half elite).
    pub cem: CemConfig,
    /// How the first planned skill runs: replan every k ≤ H steps, sampled or mean actions.
    pub execute: SkillPolicyConfig,
}

impl VqCemConfig {
    /// The planner's settings and `execute.replan_every` ∈ 1..=`horizon`.
    pub fn validate(&self, horizon: usize) -> Result<()> {
        self.cem.validate()?;
        self.execute.validate(horizon)
    }
}

/// The exhaustive planner's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VqSearchConfig {
    /// Skills L per plan. V plans 4 skills of one code each over k = 16 (16⁴ = 65,536); with the
    /// thesis' n = 4 slots and k = 8 codes only one skill fits the default limit (8⁴ = 4096), the
    /// default.
    pub depth: usize,
    /// The most code sequences, k^(n·L), to enumerate (65,536, V's antmaze search).
    pub limit: usize,
    /// Code sequences rolled out per world-model pass, for every episode at once (V: 5000).
    pub chunk: usize,
    /// How the first planned skill runs.
    pub execute: SkillPolicyConfig,
}

impl Default for VqSearchConfig {
    fn default() -> Self {
        VqSearchConfig {
            depth: 1,
            limit: 65_536,
            chunk: 4096,
            execute: SkillPolicyConfig::default(),
        }
    }
}

impl VqSearchConfig {
    /// Positive counts, `execute.replan_every` ∈ 1..=H, and at most `limit` sequences for the
    /// model's k codes and n slots.
    pub fn validate(&self, model: &VqSkillModel) -> Result<()> {
        let positive = [("depth", self.depth), ("limit", self.limit), ("chunk", self.chunk)];
        crate::error::require_positive("VQ exhaustive search", &positive, "defaults: depth 1, limit 65536, chunk 4096")?;
        self.execute.validate(model.horizon())?;
        let (k, slots) = (model.codes(), model.slots() * self.depth);
        let count = u32::try_from(slots).ok().and_then(|s| k.checked_pow(s));
        if count.is_none_or(|c| c > self.limit) {
            return Err(Error::config(
                format!(
                    "VQ exhaustive search over {k}^({} slots · {} skills) code sequences exceeds `limit` = {}",
                    model.slots(),
                    self.depth,
                    self.limit
                ),
                "plan with CEM and snapping (VqCemPolicy) instead, or lower `depth`, or raise `limit`",
            ));
        }
        Ok(())
    }
}

/// The planned code sequences of a batch of n episodes.
#[derive(Debug, Clone, PartialEq)]
pub struct VqPlan {
    /// Code indices, `[n, L, slots]`.
    pub codes: Vec<usize>,
    /// Their codebook vectors, the skills the world model rolled out, `[n, L, slots·z_dim]`.
    pub latents: Vec<f32>,
    /// The cost of each episode's plan, `[n]`.
    pub cost: Vec<f32>,
    depth: usize,
    slots: usize,
    width: usize,
}

impl VqPlan {
    /// Episode `p`'s code sequence, `L × slots`.
    pub fn codes_of(&self, p: usize) -> &[usize] {
        let len = self.depth * self.slots;
        &self.codes[p * len..(p + 1) * len]
    }

    /// The first skill of every episode's plan, `[n, slots·z_dim]`: what is executed.
    pub fn first_latents(&self) -> Vec<f32> {
        self.latents
            .chunks(self.depth * self.width)
            .flat_map(|plan| &plan[..self.width])
            .copied()
            .collect()
    }
}

/// Rolls whitened plans `eps` `[B, L, n·z_dim]` out from `start` `[B, S]`: at each step the
/// prior's z⁽⁰⁾ = μ_ω + σ_ω·ε at the predicted state, snapped slot by slot to the codebook, then
/// the world model's mean. Returns the rollout (its latents are codebook vectors) and the code
/// indices `[B, L, n]`.
pub fn snapped_rollout(model: &VqSkillModel, start: Tensor<2>, eps: Tensor<3>) -> (Rollout, Tensor<3, Int>) {
    let mut codes = Vec::new();
    let rollout = roll_with(&model.world_model, start, eps, |state, eps| {
        let q = model.quantize(model.prior(state).rsample(eps));
        codes.push(q.codes);
        q.z_q.detach()
    });
    (rollout, Tensor::stack(codes, 1))
}

/// Plans snapped whitened skill sequences towards a goal and executes the first skill of each.
pub struct VqCemPolicy {
    model: VqSkillModel,
    planner: Cem,
    goal: [f32; 2],
    exec: LatentLoop,
}

impl VqCemPolicy {
    /// The policy of a trained VQ skill model heading for `goal` (maze2d:
    /// `task.make_env(profile).target()`).
    pub fn new(model: VqSkillModel, cfg: VqCemConfig, goal: [f64; 2], obs_dim: usize, act_dim: usize, device: Device) -> Result<Self> {
        cfg.validate(model.horizon())?;
        Ok(VqCemPolicy {
            planner: Cem::new(cfg.cem, model.latent_dim())?,
            goal: xy_goal("VQ-CEM", goal, obs_dim)?,
            exec: LatentLoop::new(cfg.execute, obs_dim, act_dim, device),
            model,
        })
    }

    /// Plans from `states` `[n, S]`, one problem per episode of the last [`reset`](Policy::reset).
    pub fn plan(&mut self, states: Tensor<2>) -> Result<VqPlan> {
        cem_plan(&self.model, &mut self.planner, self.goal, states)
    }
}

impl Policy for VqCemPolicy {
    fn name(&self) -> String {
        "vq-cem".into()
    }

    fn reset(&mut self, seeds: &[u64]) {
        self.planner.reset(seeds.iter().map(|&s| rng::stream(s, PLAN_STREAM)).collect());
        self.exec.reset(seeds);
    }

    fn act(&mut self, obs: &[f64], actions: &mut [f64]) -> Result<()> {
        let (model, planner, goal) = (&self.model, &mut self.planner, self.goal);
        self.exec.act_with(&model.decoder, obs, actions, |states| {
            first_latents(cem_plan(model, planner, goal, states.clone())?, states)
        })
    }
}

/// Plans by trying every code sequence and executes the first skill of the cheapest.
pub struct VqSearchPolicy {
    model: VqSkillModel,
    codebook: Codebook,
    cfg: VqSearchConfig,
    goal: [f32; 2],
    exec: LatentLoop,
}

impl VqSearchPolicy {
    /// The policy of a trained VQ skill model heading for `goal`; fails, saying to use CEM, when
    /// there are more than `cfg.limit` code sequences.
    pub fn new(model: VqSkillModel, cfg: VqSearchConfig, goal: [f64; 2], obs_dim: usize, act_dim: usize, device: Device) -> Result<Self> {
        cfg.validate(&model)?;
        Ok(VqSearchPolicy {
            codebook: model.codebook()?,
            goal: xy_goal("VQ search", goal, obs_dim)?,
            exec: LatentLoop::new(cfg.execute.clone(), obs_dim, act_dim, device),
            cfg,
            model,
        })
    }

    /// The cheapest code sequence from each row of `states` `[n, S]`.
    pub fn plan(&self, states: Tensor<2>) -> Result<VqPlan> {
        search(&self.model, &self.codebook, &self.cfg, self.goal, states)
    }
}

impl Policy for VqSearchPolicy {
    fn name(&self) -> String {
        "vq-search".into()
    }

    fn reset(&mut self, seeds: &[u64]) {
        self.exec.reset(seeds);
    }

    fn act(&mut self, obs: &[f64], actions: &mut [f64]) -> Result<()> {
        let (model, codebook, cfg, goal) = (&self.model, &self.codebook, &self.cfg, self.goal);
        self.exec.act_with(&model.decoder, obs, actions, |states| {
            first_latents(search(model, codebook, cfg, goal, states.clone())?, states)
        })
    }
}

/// The plan's first skills as the latents `[n, n·z_dim]` to execute from `states`.
fn first_latents(plan: VqPlan, states: Tensor<2>) -> Result<Tensor<2>> {
    let [n, _] = states.dims();
    Ok(nn::tensor_from(&plan.first_latents(), [n, plan.width], &states.device()))
}

/// One snapped CEM search per row of `states`; the best whitened plans are rolled out once more
/// from the real states for their codes.
fn cem_plan(model: &VqSkillModel, planner: &mut Cem, goal: [f32; 2], states: Tensor<2>) -> Result<VqPlan> {
    let plan = plan_towards("VQ-CEM", planner, goal, states.clone(), |start, eps| {
        snapped_rollout(model, start, eps).0.states
    })?;
    let [n, _] = states.dims();
    let (depth, width) = (planner.config().depth, planner.dim());
    let eps = nn::tensor_from(&plan.best, [n, depth, width], &states.device());
    let (rollout, codes) = snapped_rollout(model, states, eps);
    Ok(VqPlan {
        cost: nn::to_vec(goal_cost(rollout.states, goal)),
        codes: indices(codes),
        latents: nn::to_vec(rollout.latents),
        depth,
        slots: model.slots(),
        width,
    })
}

/// Every code sequence rolled out from every row of `states`, `cfg.chunk` sequences per pass.
fn search(model: &VqSkillModel, codebook: &Codebook, cfg: &VqSearchConfig, goal: [f32; 2], states: Tensor<2>) -> Result<VqPlan> {
    let [n, s] = states.dims();
    let (depth, slots, width) = (cfg.depth, model.slots(), model.latent_dim());
    let device = states.device();
    let mut sequences = code_sequences(model.codes(), slots * depth, cfg.limit)?;
    // The cheapest sequence per episode; the first one seen always counts, even at +∞.
    let mut best: Vec<Option<(f32, Vec<usize>)>> = vec![None; n];
    loop {
        let chunk: Vec<Vec<usize>> = sequences.by_ref().take(cfg.chunk).collect();
        if chunk.is_empty() {
            break;
        }
        let c = chunk.len();
        let latents: Vec<f32> = chunk.iter().flat_map(|seq| codebook.gather(seq)).collect();
        // Row p·c + j is episode p's sequence j.
        let plans = nn::tensor_from(&latents, [c, depth, width], &device)
            .unsqueeze_dim::<4>(0)
            .expand([n, c, depth, width])
            .reshape([n * c, depth, width]);
        let start = states.clone().unsqueeze_dim::<3>(1).expand([n, c, s]).reshape([n * c, s]);
        let predicted = roll_with(&model.world_model, start, plans, |_, z| z).states;
        let costs = nn::to_vec(goal_cost(predicted, goal));
        for (p, slot) in best.iter_mut().enumerate() {
            for (j, seq) in chunk.iter().enumerate() {
                let cost = match costs[p * c + j] {
                    v if v.is_nan() => f32::INFINITY,
                    v => v,
                };
                if slot.as_ref().is_none_or(|(b, _)| cost < *b) {
                    *slot = Some((cost, seq.clone()));
                }
            }
        }
    }
    let (cost, codes): (Vec<f32>, Vec<Vec<usize>>) = best.into_iter().map(|b| b.expect("at least one code sequence")).unzip();
    let codes: Vec<usize> = codes.concat();
    Ok(VqPlan {
        latents: codebook.gather(&codes),
        codes,
        cost,
        depth,
        slots,
        width,
    })
}
