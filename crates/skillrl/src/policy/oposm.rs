//! OPOSM, online planning with offline skill models (thesis §3.3.2; reference-spec.md §7.2).
//!
//! At a replanning step, CEM searches over sequences of L = `depth` skills in the prior-whitened
//! space: plan step i is ε_i, and its skill is z_i = μ_ω(s_{i−1}) + σ_ω(s_{i−1})·ε_i, so ε = 0 is
//! the prior's mean skill and the unit ball around 0 is where the data's skills lie, whatever the
//! state. A plan is costed on the world model's **mean** rollout s_i = E[p_ψ(s_{t+H} | s_{i−1}, z_i)]
//! from the current state s_0. The maze cost is the thesis' C: the Euclidean distance from the
//! goal to the nearest predicted position (the first two observation dimensions are xy).
//!
//! Only predicted states s_1..s_L count. The OPOSM code also counts s_0 (and uses the mean
//! squared xy error): then every plan that predicts no progress costs the same, the distance
//! from where the agent already is, and CEM has nothing to rank.
//!
//! The first planned skill is executed closed loop like skill-BC's, and the agent replans every
//! k ≤ H steps.

use serde::{Deserialize, Serialize};

use super::Policy;
use super::latent_loop::LatentLoop;
use super::skill_bc::SkillPolicyConfig;
use crate::error::{Error, Result};
use crate::nn::{self, Device, Tensor};
use crate::plan::{Cem, CemConfig, Plan};
use crate::rng;
use crate::skill::{SkillVae, WorldModel};

/// The stream of an episode's seed that its CEM draws from; stream 0 is the action noise
/// (as skill-BC's), so planning and acting never share numbers.
pub(crate) const PLAN_STREAM: u64 = 1;

/// OPOSM's settings.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OposmConfig {
    /// The planner over whitened skills (thesis: depth 10, 10 iterations; the code: population
    /// 100, half elite; a cold start every replan).
    pub cem: CemConfig,
    /// How the first planned skill runs: replan every k ≤ H steps (10, as the OPOSM code, which
    /// executes 10 steps of each skill), sampled or mean actions.
    pub execute: SkillPolicyConfig,
}

impl OposmConfig {
    /// The planner's settings and `execute.replan_every` ∈ 1..=`horizon`.
    pub fn validate(&self, horizon: usize) -> Result<()> {
        self.cem.validate()?;
        self.execute.validate(horizon)
    }
}

/// The world model's mean rollout of a batch of B whitened plans.
#[derive(Debug, Clone)]
pub struct Rollout {
    /// The skills z_1..z_L, `[B, L, Z]`.
    pub latents: Tensor<3>,
    /// The predicted states s_1..s_L, `[B, L, S]`.
    pub states: Tensor<3>,
}

/// Rolls whitened plans `eps` `[B, L, Z]` out from `start` `[B, S]` with the prior and the mean
/// of `vae`'s world model: one prior and one world-model call per plan step, for all B plans.
pub fn rollout(vae: &SkillVae, start: Tensor<2>, eps: Tensor<3>) -> Result<Rollout> {
    Ok(roll(vae, world_model(vae)?, start, eps))
}

/// The mean rollout of plans `[B, L, P]` from `start` `[B, S]`: plan step i becomes the skill
/// z_i = `latent(s_{i−1}, plan_i)` (`[B, P]` to `[B, Z]`) and s_i = E[p_ψ(· | s_{i−1}, z_i)].
/// Every skill planner's rollout: OPOSM's whitening, VQSkills' whitening and snapping, and the
/// identity for plans that are latents already.
pub(crate) fn roll_with(
    wm: &WorldModel,
    start: Tensor<2>,
    plans: Tensor<3>,
    mut latent: impl FnMut(Tensor<2>, Tensor<2>) -> Tensor<2>,
) -> Rollout {
    let [b, depth, width] = plans.dims();
    let mut state = start;
    let (mut latents, mut states) = (Vec::with_capacity(depth), Vec::with_capacity(depth));
    for i in 0..depth {
        let z = latent(state.clone(), plans.clone().narrow(1, i, 1).reshape([b, width]));
        state = wm.forward(state, z.clone()).mean;
        latents.push(z);
        states.push(state.clone());
    }
    Rollout {
        latents: Tensor::stack(latents, 1),
        states: Tensor::stack(states, 1),
    }
}

/// The thesis' maze cost of predicted states `[B, L, S]`: min over i of ‖s_i[0..2] − goal‖, `[B]`.
pub fn goal_cost(states: Tensor<3>, goal: [f32; 2]) -> Tensor<1> {
    let [b, depth, _] = states.dims();
    let goal = nn::tensor_from(&goal, [1, 1, 2], &states.device()).expand([b, depth, 2]);
    let distance = (states.narrow(2, 0, 2) - goal).square().sum_dim(2).sqrt();
    distance.min_dim(1).reshape([b])
}

/// Plans whitened skill sequences towards a fixed goal and executes the first skill of each.
pub struct OposmPolicy {
    vae: SkillVae,
    planner: Cem,
    goal: [f32; 2],
    exec: LatentLoop,
}

impl OposmPolicy {
    /// The policy of a trained skill model that has a world model, heading for `goal` (the task's
    /// target: `task.make_env(profile).target()` on maze2d).
    pub fn new(vae: SkillVae, cfg: OposmConfig, goal: [f64; 2], obs_dim: usize, act_dim: usize, device: Device) -> Result<Self> {
        cfg.validate(vae.horizon())?;
        world_model(&vae)?;
        // SkillVae keeps its latent size private; the prior's output width is it.
        let z_dim = vae.z_dim();
        Ok(OposmPolicy {
            planner: Cem::new(cfg.cem, z_dim)?,
            goal: xy_goal("OPOSM", goal, obs_dim)?,
            exec: LatentLoop::new(cfg.execute, obs_dim, act_dim, device),
            vae,
        })
    }

    /// Plans from `states` `[n, S]`, one problem per episode of the last [`reset`](Policy::reset):
    /// the whitened plans, in the planner's layout `[n, depth, Z]`, with their costs.
    pub fn plan(&mut self, states: Tensor<2>) -> Result<Plan> {
        plan(&self.vae, &mut self.planner, self.goal, states)
    }
}

impl Policy for OposmPolicy {
    fn name(&self) -> String {
        "oposm".into()
    }

    fn reset(&mut self, seeds: &[u64]) {
        self.planner.reset(seeds.iter().map(|&s| rng::stream(s, PLAN_STREAM)).collect());
        self.exec.reset(seeds);
    }

    fn act(&mut self, obs: &[f64], actions: &mut [f64]) -> Result<()> {
        let (vae, planner, goal) = (&self.vae, &mut self.planner, self.goal);
        self.exec.act(vae, obs, actions, |states| {
            let plan = plan(vae, planner, goal, states.clone())?;
            let [n, _] = states.dims();
            // The first skill at the real state, which is the rollout's s_0: the planned z_1.
            let eps = nn::tensor_from(&plan.first_steps(), [n, planner.dim()], &states.device());
            Ok(vae.prior(states).rsample(eps))
        })
    }
}

/// The world model OPOSM plans with.
fn world_model(vae: &SkillVae) -> Result<&WorldModel> {
    vae.world_model.as_ref().ok_or_else(|| {
        Error::config(
            "OPOSM plans with the skill model's world model, but this model has none",
            "train the skill model with `world_model = true` (the default)",
        )
    })
}

/// `goal` for [`goal_cost`], if observations start with a position (`who` names the planner).
pub(crate) fn xy_goal(who: &str, goal: [f64; 2], obs_dim: usize) -> Result<[f32; 2]> {
    if obs_dim < 2 {
        return Err(Error::config(
            format!("{who}'s goal cost reads xy from the first two observation dimensions, but obs_dim is {obs_dim}"),
            "use a maze task, whose observations start with the position",
        ));
    }
    Ok(goal.map(|g| g as f32))
}

/// [`rollout`] with the world model in hand.
fn roll(vae: &SkillVae, wm: &WorldModel, start: Tensor<2>, eps: Tensor<3>) -> Rollout {
    roll_with(wm, start, eps, |state, eps| vae.prior(state).rsample(eps))
}

/// One CEM search per row of `states`, every candidate of every row costed in one rollout.
fn plan(vae: &SkillVae, planner: &mut Cem, goal: [f32; 2], states: Tensor<2>) -> Result<Plan> {
    let wm = world_model(vae)?;
    plan_towards("OPOSM", planner, goal, states, |start, eps| roll(vae, wm, start, eps).states)
}

/// One CEM search per row of `states` towards `goal` (`who` names the planner in errors):
/// `rollout(start, plans)` predicts the states `[B, L, S]` of plans `[B, L, dim]` from `start`
/// `[B, S]`, and is called once per CEM iteration with every candidate of every row.
pub(crate) fn plan_towards(
    who: &str,
    planner: &mut Cem,
    goal: [f32; 2],
    states: Tensor<2>,
    mut rollout: impl FnMut(Tensor<2>, Tensor<3>) -> Tensor<3>,
) -> Result<Plan> {
    let [n, s] = states.dims();
    if planner.problems() != n {
        return Err(Error::config(
            format!("{who} was reset for {} episodes but got {n} states", planner.problems()),
            "call `reset` with one seed per episode before acting",
        ));
    }
    let (pop, depth, dim) = (planner.config().population, planner.config().depth, planner.dim());
    let device = states.device();
    // Candidate c of problem p is row p·pop + c, the planner's layout.
    let start = states.unsqueeze_dim::<3>(1).expand([n, pop, s]).reshape([n * pop, s]);
    Ok(planner.plan(|candidates, costs| {
        let plans = nn::tensor_from(candidates, [n * pop, depth, dim], &device);
        costs.copy_from_slice(&nn::to_vec(goal_cost(rollout(start.clone(), plans), goal)));
    }))
}
