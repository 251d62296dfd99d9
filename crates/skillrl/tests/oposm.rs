//! OPOSM: the whitened rollout (ε = 0 is the prior's mean skill; z = μ_ω + σ_ω·ε at every
//! predicted state), the goal cost on a constructed case, planning improving on the prior's plan,
//! and whole episodes on maze2d through the evaluator.

use skillrl::env::Task;
use skillrl::env::maze2d::Profile;
use skillrl::eval::{EvalOptions, evaluate};
use std::collections::HashMap;

use skillrl::nn::{self, Module, Tensor};
use skillrl::plan::CemConfig;
use skillrl::policy::oposm::{goal_cost, rollout};
use skillrl::policy::{Decode, OposmConfig, OposmPolicy, Policy, SkillPolicyConfig};
use skillrl::rng;
use skillrl::skill::{DecoderKind, SkillVae, SkillVaeConfig};

mod common;
use common::{SetParams, matrix};

const OBS: usize = 4;
const ACT: usize = 2;
const Z: usize = 3;

/// An untrained skill model for maze2d's shapes (4-d states, 2-d actions) with a world model.
fn vae(world_model: bool) -> SkillVae {
    let cfg = SkillVaeConfig {
        horizon: 5,
        z_dim: Z,
        hidden: 16,
        encoder_layers: 1,
        decoder: DecoderKind::Mlp,
        world_model,
        ..SkillVaeConfig::default()
    };
    SkillVae::new(&cfg, OBS, ACT, 3, &nn::device()).unwrap()
}

fn small_cfg() -> OposmConfig {
    OposmConfig {
        cem: CemConfig {
            population: 12,
            iterations: 3,
            depth: 3,
            ..CemConfig::default()
        },
        execute: SkillPolicyConfig {
            replan_every: 5,
            decode: Decode::Sample,
        },
    }
}

fn states(rows: &[[f32; OBS]]) -> Tensor<2> {
    nn::tensor_from(&rows.concat(), [rows.len(), OBS], &nn::device())
}

/// Row `b`, step `i` of a `[B, L, W]` tensor's values.
fn at(v: &[f32], width: usize, depth: usize, b: usize, i: usize) -> &[f32] {
    let k = (b * depth + i) * width;
    &v[k..k + width]
}

fn close(a: &[f32], b: &[f32], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}");
    for (x, y) in a.iter().zip(b) {
        assert!((x - y).abs() < 1e-5, "{what}: {a:?} vs {b:?}");
    }
}

#[test]
fn the_rollout_whitens_with_the_prior_at_each_predicted_state() {
    let vae = vae(true);
    let wm = vae.world_model.as_ref().unwrap();
    let device = nn::device();
    let start = states(&[[1.0, 1.0, 0.1, -0.2], [3.0, 2.0, 0.0, 0.5]]);
    let depth = 4;
    let mut r = rng::seeded(5);
    for eps in [
        Tensor::zeros([2, depth, Z], &device),
        nn::standard_normal(&mut r, [2, depth, Z], &device),
    ] {
        let out = rollout(&vae, start.clone(), eps.clone()).unwrap();
        assert_eq!(out.latents.dims(), [2, depth, Z]);
        assert_eq!(out.states.dims(), [2, depth, OBS]);
        let (latents, predicted, e) = (nn::to_vec(out.latents), nn::to_vec(out.states), nn::to_vec(eps));
        for b in 0..2 {
            let mut s = nn::to_vec(start.clone().narrow(0, b, 1));
            for i in 0..depth {
                // By hand: z_i = μ_ω(s_{i−1}) + σ_ω(s_{i−1})·ε_i, s_i = E[p_ψ(· | s_{i−1}, z_i)].
                let prior = vae.prior(nn::tensor_from(&s, [1, OBS], &device));
                let (mu, sigma) = (nn::to_vec(prior.mean), nn::to_vec(prior.std));
                let z: Vec<f32> = (0..Z).map(|j| mu[j] + sigma[j] * at(&e, Z, depth, b, i)[j]).collect();
                close(at(&latents, Z, depth, b, i), &z, &format!("z of row {b} step {i}"));
                let next = wm.forward(nn::tensor_from(&s, [1, OBS], &device), nn::tensor_from(&z, [1, Z], &device));
                s = nn::to_vec(next.mean);
                close(at(&predicted, OBS, depth, b, i), &s, &format!("state of row {b} step {i}"));
            }
        }
    }
}

#[test]
fn the_cost_is_the_nearest_predicted_position_to_the_goal() {
    let device = nn::device();
    // Two plans of three predicted states; only the first two dims are a position.
    #[rustfmt::skip]
    let predicted = [
        4.0, 5.0, 9.0, 9.0,   1.0, 1.0, -7.0, 0.0,   2.0, 3.0, 0.0, 0.0,
        0.0, 0.0, 0.0, 0.0,   1.0, 9.0, 1.0, 1.0,   -2.0, 1.0, 5.0, 5.0,
    ];
    let cost = nn::to_vec(goal_cost(nn::tensor_from(&predicted, [2, 3, OBS], &device), [1.0, 5.0]));
    // Plan 0: distances 3, 4, √5 → √5. Plan 1: √26, 4, 5 → 4.
    close(&cost, &[5f32.sqrt(), 4.0], "costs");

    // And on a real rollout, the cost is the host-computed minimum over its positions.
    let vae = vae(true);
    let mut r = rng::seeded(6);
    let out = rollout(
        &vae,
        states(&[[1.0, 1.0, 0.0, 0.0]; 3]),
        nn::standard_normal(&mut r, [3, 5, Z], &device),
    )
    .unwrap();
    let goal = [3.0f32, 1.0];
    let cost = nn::to_vec(goal_cost(out.states.clone(), goal));
    let s = nn::to_vec(out.states);
    let by_hand: Vec<f32> = (0..3)
        .map(|b| {
            (0..5)
                .map(|i| {
                    let p = at(&s, OBS, 5, b, i);
                    ((p[0] - goal[0]).powi(2) + (p[1] - goal[1]).powi(2)).sqrt()
                })
                .fold(f32::INFINITY, f32::min)
        })
        .collect();
    close(&cost, &by_hand, "rollout costs");
}

#[test]
fn planning_beats_the_prior_mean_plan_and_reports_its_cost() {
    let device = nn::device();
    let goal = [3.0f32, 1.0];
    let model = vae(true);
    let mut policy = OposmPolicy::new(model.clone(), small_cfg(), goal.map(f64::from), OBS, ACT, device.clone()).unwrap();
    policy.reset(&[1, 2]);
    let start = states(&[[1.0, 1.0, 0.0, 0.0], [2.5, 3.0, 0.1, 0.1]]);
    let plan = policy.plan(start.clone()).unwrap();
    assert_eq!((plan.best.len(), plan.best_cost.len()), (2 * 3 * Z, 2));
    let cost_of = |eps: Vec<f32>| {
        let out = rollout(&model, start.clone(), nn::tensor_from(&eps, [2, 3, Z], &device)).unwrap();
        nn::to_vec(goal_cost(out.states, goal))
    };
    // The reported cost is the best plan's, re-rolled in a batch of 2 instead of 2 × 12.
    close(&cost_of(plan.best.clone()), &plan.best_cost, "best cost");
    let prior_plan = cost_of(vec![0.0; 2 * 3 * Z]);
    for (b, (planned, prior)) in plan.best_cost.iter().zip(&prior_plan).enumerate() {
        assert!(planned < prior, "episode {b}: planned {planned} vs the prior's mean skills {prior}");
    }
    println!("planned {:?}, prior mean plan {prior_plan:?}", plan.best_cost);
}

/// A skill model whose world model moves the position by the skill's first two numbers,
/// E[s_{t+H}] = s + (z_0, z_1, 0, 0), and whose prior is the state-independent N(μ, σ²) with
/// μ = (0.5, 0, 0), σ = 0.5: so the prior's mean skills drift +0.5 in x per skill.
///
/// A ReLU network is linear on inputs it sees as (x, −x) pairs: each hidden layer carries x⁺ in
/// units 0..7 and x⁻ in units 7..14 of its 16, and x = x⁺ − x⁻ is recovered at the next layer.
fn drifting_vae() -> SkillVae {
    let cfg = SkillVaeConfig {
        horizon: 5,
        z_dim: Z,
        hidden: 16,
        encoder_layers: 1,
        decoder: DecoderKind::Mlp,
        min_std: 0.0,
        ..SkillVaeConfig::default()
    };
    let vae = SkillVae::new(&cfg, OBS, ACT, 3, &nn::device()).unwrap();
    let n = OBS + Z;
    let split: Vec<_> = (0..n).flat_map(|k| [(k, k, 1.0), (k, n + k, -1.0)]).collect();
    let carry: Vec<_> = (0..n)
        .flat_map(|k| [(k, k, 1.0), (n + k, k, -1.0), (k, n + k, -1.0), (n + k, n + k, 1.0)])
        .collect();
    // out_j = Σ_k M_jk x_k with M = [I_4 | (z_0 → x, z_1 → y)].
    let m = [(0, 0), (1, 1), (2, 2), (3, 3), (4, 0), (5, 1)];
    let out: Vec<_> = m.iter().flat_map(|&(k, j)| [(k, j, 1.0), (n + k, j, -1.0)]).collect();
    let softplus_inv = |y: f32| (y.exp() - 1.0).ln();
    let values: HashMap<String, Vec<f32>> = [
        ("world_model.net.trunk.layers.0.weight", matrix(n, 16, &split)),
        ("world_model.net.trunk.layers.0.bias", vec![0.0; 16]),
        ("world_model.net.trunk.layers.1.weight", matrix(16, 16, &carry)),
        ("world_model.net.trunk.layers.1.bias", vec![0.0; 16]),
        ("world_model.net.head.mean.layers.0.weight", matrix(16, 16, &carry)),
        ("world_model.net.head.mean.layers.0.bias", vec![0.0; 16]),
        ("world_model.net.head.mean.layers.1.weight", matrix(16, OBS, &out)),
        ("world_model.net.head.mean.layers.1.bias", vec![0.0; OBS]),
        ("prior.head.mean.layers.1.weight", vec![0.0; 16 * Z]),
        ("prior.head.mean.layers.1.bias", vec![0.5, 0.0, 0.0]),
        ("prior.head.std.layers.1.weight", vec![0.0; 16 * Z]),
        ("prior.head.std.layers.1.bias", vec![softplus_inv(0.5); Z]),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    let mut mapper = SetParams {
        path: Vec::new(),
        set: 0,
        values,
    };
    let vae = vae.map(&mut mapper);
    assert_eq!(
        mapper.set,
        12,
        "a parameter path is wrong: {:?}",
        nn::named_params(&vae).iter().map(|p| &p.0).collect::<Vec<_>>()
    );
    vae
}

#[test]
fn planning_reaches_the_goal_with_a_known_world_model() {
    let device = nn::device();
    let (start, goal) = ([1.0f32, 1.0, 0.0, 0.0], [3.0f32, 1.0]);
    let model = drifting_vae();
    // The hand-set model does what it says: the prior's mean plan drifts 0.5 per skill, so three
    // skills end 0.5 short of the goal.
    let eps0 = Tensor::zeros([1, 3, Z], &device);
    let out = rollout(&model, states(&[start]), eps0).unwrap();
    close(
        &nn::to_vec(out.states.clone()),
        &[1.5, 1.0, 0.0, 0.0, 2.0, 1.0, 0.0, 0.0, 2.5, 1.0, 0.0, 0.0],
        "prior mean rollout",
    );
    close(&nn::to_vec(goal_cost(out.states, goal)), &[0.5], "prior mean cost");

    let cfg = OposmConfig {
        cem: CemConfig {
            depth: 3,
            ..CemConfig::default()
        },
        ..small_cfg()
    };
    let mut policy = OposmPolicy::new(model.clone(), cfg, goal.map(f64::from), OBS, ACT, device.clone()).unwrap();
    policy.reset(&[8]);
    let plan = policy.plan(states(&[start])).unwrap();
    // Positions are start + Σ_{i ≤ t} (μ + σ·ε_i)[0..2] by construction: check by hand, and that the
    // nearest one is at the goal.
    let (mut x, mut y, mut nearest) = (start[0], start[1], f32::INFINITY);
    for step in plan.best.chunks(Z) {
        x += 0.5 + 0.5 * step[0];
        y += 0.5 * step[1];
        nearest = nearest.min(((x - goal[0]).powi(2) + (y - goal[1]).powi(2)).sqrt());
    }
    assert!((nearest - plan.best_cost[0]).abs() < 1e-5, "{nearest} vs {}", plan.best_cost[0]);
    println!("planned cost {} with plan {:?}", plan.best_cost[0], plan.best);
    assert!(plan.best_cost[0] < 0.05, "planned cost {}", plan.best_cost[0]);
}

#[test]
fn runs_episodes_on_maze2d_through_the_evaluator() {
    let task = Task::from_id("maze2d-umaze-v1").unwrap();
    let target = task.make_env(Profile::Mj2).target();
    let opts = EvalOptions {
        episodes: 2,
        batch: 2,
        seed: 4,
        ..EvalOptions::default()
    };
    let run = || {
        let mut policy = OposmPolicy::new(vae(true), small_cfg(), target, OBS, ACT, nn::device()).unwrap();
        assert_eq!(policy.name(), "oposm");
        evaluate(&mut policy, &task, &opts, &mut |_| {}).unwrap()
    };
    let report = run();
    assert_eq!((report.episodes, report.policy.as_str()), (2, "oposm"));
    assert!(report.per_episode.iter().all(|e| e.ret.is_finite()));
    println!("returns {:?}", report.per_episode.iter().map(|e| e.ret).collect::<Vec<_>>());
    assert_eq!(run().per_episode, report.per_episode, "a rerun with the same seed differs");
}

#[test]
fn refuses_a_model_without_world_model_and_bad_settings() {
    let device = nn::device();
    let err = OposmPolicy::new(vae(false), small_cfg(), [1.0, 1.0], OBS, ACT, device.clone())
        .err()
        .unwrap();
    assert!(err.to_string().contains("world_model"), "{err}");
    let mut cfg = small_cfg();
    cfg.execute.replan_every = 6;
    let err = OposmPolicy::new(vae(true), cfg, [1.0, 1.0], OBS, ACT, device.clone())
        .err()
        .unwrap();
    assert!(err.to_string().contains("replan_every"), "{err}");
    let mut policy = OposmPolicy::new(vae(true), small_cfg(), [1.0, 1.0], OBS, ACT, device).unwrap();
    policy.reset(&[1]);
    assert!(policy.plan(states(&[[0.0; OBS]; 2])).is_err(), "two states for one episode");
}
