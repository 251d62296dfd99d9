//! The diffusion prior trained end to end: it learns a conditional, multi-modal latent
//! distribution (and, through condition dropout, the unconditional one), its stage resumes
//! exactly with the weight average, and the LDGC and LDCP policies built on it behave as their
//! algorithms say.

use skillrl::diffusion::sampler::{SamplerConfig, SamplerKind};
use skillrl::diffusion::schedule::{AlphaBarMode, Schedule, ScheduleConfig};
use skillrl::diffusion::train::{GoalKind, LatentPairs, PriorObjective, PriorStageConfig, train_prior};
use skillrl::diffusion::{DenoiserConfig, LatentPrior, PriorSampling};
use skillrl::nn;
use skillrl::policy::ldcp::{LdcpConfig, LdcpPolicy};
use skillrl::policy::ldgc::LdgcPolicy;
use skillrl::policy::{Policy, SkillPolicyConfig};
use skillrl::rng;
use skillrl::skill::{SkillVae, SkillVaeConfig};
use skillrl::train::{TrainConfig, train};

mod common;

fn small_stage(steps: u64) -> PriorStageConfig {
    let mut train = TrainConfig {
        steps,
        batch_size: 128,
        steps_per_epoch: Some(100),
        log_every: 50,
        ema_decay: None,
        ..TrainConfig::default()
    };
    train.optim.lr = 3e-3;
    PriorStageConfig {
        model: DenoiserConfig {
            widths: vec![32, 16],
            embed: 32,
            time_features: 16,
        },
        schedule: ScheduleConfig {
            mode: AlphaBarMode::Correct,
            zero_terminal_snr: true,
            ..ScheduleConfig::default()
        },
        condition_drop: 0.2,
        train,
        ..PriorStageConfig::default()
    }
}

/// Condition +1: two modes at (±2, 0); condition −1: one mode at (0, 2); σ = 0.15 each.
fn bimodal_pairs(n: usize) -> LatentPairs {
    use rand_distr::{Distribution, Normal};
    let mut rng = rng::seeded(11);
    let noise = Normal::new(0.0f32, 0.15).unwrap();
    let (mut conditions, mut means) = (Vec::new(), Vec::new());
    for i in 0..n {
        let (c, mode) = match i % 4 {
            0 => (1.0, [2.0, 0.0]),
            1 => (1.0, [-2.0, 0.0]),
            _ => (-1.0, [0.0, 2.0]),
        };
        conditions.push(c);
        means.extend(mode.map(|m| m + noise.sample(&mut rng)));
    }
    LatentPairs {
        conditions,
        stds: vec![0.0; means.len()],
        means,
        cond_dim: 1,
        z_dim: 2,
    }
}

/// Fractions of `z` (`[n, 2]`) within 0.75 of each of `modes`.
fn mode_fractions(z: &[f32], modes: &[[f32; 2]]) -> Vec<f64> {
    let n = z.len() / 2;
    modes
        .iter()
        .map(|m| {
            z.chunks(2)
                .filter(|p| ((p[0] - m[0]).powi(2) + (p[1] - m[1]).powi(2)).sqrt() < 0.75)
                .count() as f64
                / n as f64
        })
        .collect()
}

#[test]
fn prior_learns_a_conditional_multimodal_distribution() {
    let pairs = bimodal_pairs(1024);
    let cfg = small_stage(300);
    let device = nn::device();
    let objective = PriorObjective::new(&pairs, &cfg, device.clone()).unwrap();
    let net = cfg.init(2, 1, 3, &device).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let idx: Vec<usize> = (0..pairs.len()).collect();
    let (net, _) = train(&objective, net, &idx, &[], &cfg.train, dir.path(), &mut |_| {}).unwrap();
    let prior = LatentPrior::new(net, Schedule::new(&cfg.schedule).unwrap());
    let ddim = SamplerConfig {
        kind: SamplerKind::Ddim,
        steps: Some(10),
        extra_steps: 0,
        ..SamplerConfig::default()
    };
    let m = 200;
    let draw = |c: f32, sampler: &SamplerConfig| {
        let cond = nn::tensor_from(&[c], [1, 1], &device);
        nn::to_vec(prior.sample(cond, m, sampler, &mut [rng::seeded(5)]).unwrap())
    };
    let modes = [[2.0, 0.0], [-2.0, 0.0], [0.0, 2.0]];

    let plus = mode_fractions(&draw(1.0, &ddim), &modes);
    // Both modes of +1, about half each, and almost nothing in between or at −1's mode: a
    // Gaussian prior would put its mass around the origin.
    eprintln!("+1 {plus:?}");
    assert!((0.3..0.7).contains(&plus[0]) && (0.3..0.7).contains(&plus[1]), "+1: {plus:?}");
    assert!(plus[0] + plus[1] > 0.9 && plus[2] < 0.05, "+1: {plus:?}");
    let minus = mode_fractions(&draw(-1.0, &ddim), &modes);
    assert!(minus[2] > 0.9, "−1: {minus:?}");

    // w = 0 samples the unconditional model that condition dropout trained: the data's mixture,
    // a quarter, a quarter and a half.
    let uncond = SamplerConfig {
        guidance: 0.0,
        ..ddim.clone()
    };
    let all = mode_fractions(&draw(1.0, &uncond), &modes);
    assert!(all.iter().all(|&f| f > 0.1) && all[2] > 0.3, "unconditional: {all:?}");
}

fn tiny_vae() -> SkillVae {
    let cfg = SkillVaeConfig {
        horizon: 4,
        z_dim: 3,
        hidden: 16,
        encoder_layers: 1,
        ..SkillVaeConfig::default()
    };
    SkillVae::new(&cfg, 3, 2, 9, &nn::device()).unwrap()
}

fn tiny_prior_stage(steps: u64, goal: GoalKind) -> PriorStageConfig {
    let mut cfg = small_stage(steps);
    cfg.model.widths = vec![16, 8];
    cfg.model.embed = 16;
    cfg.model.time_features = 8;
    cfg.train.batch_size = 16;
    cfg.train.steps_per_epoch = Some(5);
    cfg.train.ema_decay = Some(0.9);
    cfg.goal = goal;
    cfg
}

#[test]
fn prior_stage_resumes_exactly_with_its_weight_average() {
    let data = common::smooth_dataset(8);
    let vae = tiny_vae();
    let (once, twice) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let (a, _) = train_prior(&data, &vae, &tiny_prior_stage(12, GoalKind::Hindsight), once.path(), &mut |_| {}).unwrap();
    train_prior(&data, &vae, &tiny_prior_stage(7, GoalKind::Hindsight), twice.path(), &mut |_| {}).unwrap();
    let (b, state) = train_prior(&data, &vae, &tiny_prior_stage(12, GoalKind::Hindsight), twice.path(), &mut |_| {}).unwrap();
    assert_eq!(state.step, 12);
    assert_eq!(nn::named_params(&a), nn::named_params(&b), "weights after resume");
    // Compare the saved weights, not the files' bytes: the safetensors header's key order is not fixed.
    let stage = tiny_prior_stage(12, GoalKind::Hindsight);
    for file in ["ema.safetensors", "best.safetensors"] {
        let read = |d: &std::path::Path| nn::named_params(&nn::load(stage.init(3, 3, 0, &nn::device()).unwrap(), d.join(file)).unwrap());
        assert_eq!(read(once.path()), read(twice.path()), "{file} after resume");
    }
    // The goal-conditioned prior takes the state and the 2-D hindsight goal.
    assert_eq!(a.cond_dim(), 3 + 2);
}

fn sampling(samples: usize) -> PriorSampling {
    PriorSampling {
        samples,
        ..PriorSampling::default()
    }
}

fn untrained_prior(goal: GoalKind) -> LatentPrior {
    let cfg = tiny_prior_stage(1, goal);
    let net = cfg.init(3, 3, 4, &nn::device()).unwrap();
    LatentPrior::new(net, Schedule::new(&cfg.schedule).unwrap())
}

fn skill() -> SkillPolicyConfig {
    SkillPolicyConfig {
        replan_every: 2,
        ..SkillPolicyConfig::default()
    }
}

/// LDCP executes, per episode, the sampled latent whose world-model outcome is nearest the goal
/// (checked against the world model called independently), at depth 1 and deeper.
#[test]
fn ldcp_executes_the_latent_predicted_closest_to_the_goal() {
    let goal = [0.5f32, -0.25];
    for depth in [1, 3] {
        let vae = tiny_vae();
        let mut policy = LdcpPolicy::new(
            tiny_vae(),
            untrained_prior(GoalKind::None),
            sampling(6),
            LdcpConfig { depth },
            skill(),
            goal,
            nn::device(),
        )
        .unwrap();
        policy.reset(&[1, 2]);
        let states = nn::tensor_from(&[0.1, 0.2, 0.3, -0.4, 0.5, 0.0], [2, 3], &nn::device());
        let plan = policy.plan(states.clone()).unwrap();
        let costs = nn::to_vec(plan.costs);
        let candidates = nn::to_vec(plan.candidates.clone());
        let chosen = nn::to_vec(plan.chosen);
        for k in 0..2 {
            let row = &costs[k * 6..(k + 1) * 6];
            let best = (0..6).min_by(|&a, &b| row[a].total_cmp(&row[b])).unwrap();
            assert_eq!(&chosen[k * 3..(k + 1) * 3], &candidates[(k * 6 + best) * 3..(k * 6 + best + 1) * 3]);
        }
        if depth == 1 {
            let repeated = states.unsqueeze_dim::<3>(1).repeat_dim(1, 6).reshape([12, 3]);
            let outcome = nn::to_vec(vae.world_model.as_ref().unwrap().forward(repeated, plan.candidates).mean);
            for (i, cost) in costs.iter().enumerate() {
                let d = (outcome[i * 3] - goal[0]).powi(2) + (outcome[i * 3 + 1] - goal[1]).powi(2);
                assert!((d - cost).abs() < 1e-5, "branch {i}: {d} vs {cost}");
            }
        }
    }
}

/// An episode's actions depend on its own seed only, not on the episodes that share its batch.
#[test]
fn diffusion_policies_are_independent_of_the_batch() {
    let obs = [0.1, 0.2, 0.3, -0.4, 0.5, 0.0, 0.9, -0.1, 0.2];
    let run = |policy: &mut dyn Policy, seeds: &[u64], obs: &[f64]| {
        policy.reset(seeds);
        let mut actions = vec![0.0; seeds.len() * 2];
        let mut out = Vec::new();
        for _ in 0..3 {
            policy.act(obs, &mut actions).unwrap();
            out.push(actions.clone());
        }
        out
    };
    let policies: Vec<Box<dyn Fn() -> Box<dyn Policy>>> = vec![
        Box::new(|| {
            let sampler = SamplerConfig::default(); // DDPM: ancestral noise at every step.
            Box::new(
                LdgcPolicy::new(
                    tiny_vae(),
                    untrained_prior(GoalKind::Hindsight),
                    PriorSampling { sampler, samples: 1 },
                    skill(),
                    vec![0.5, -0.25],
                    nn::device(),
                )
                .unwrap(),
            )
        }),
        Box::new(|| {
            Box::new(
                LdcpPolicy::new(
                    tiny_vae(),
                    untrained_prior(GoalKind::None),
                    sampling(4),
                    LdcpConfig { depth: 2 },
                    skill(),
                    [0.5, -0.25],
                    nn::device(),
                )
                .unwrap(),
            )
        }),
    ];
    for make in &policies {
        let together = run(make().as_mut(), &[7, 8, 9], &obs);
        let alone = run(make().as_mut(), &[8], &obs[3..6]);
        for (t, a) in together.iter().zip(&alone) {
            assert_eq!(&t[2..4], &a[..], "episode 8's actions changed with its batch");
        }
    }
}

/// One state's latents from a sampler without ancestral noise, which a pool of several threads
/// samples in parts side by side, are the latents of a one-thread pool, bit for bit; the DDPM
/// sampler, which draws ancestral noise, keeps one part and its own stream.
#[test]
fn one_states_latents_do_not_depend_on_the_thread_count() {
    let prior = untrained_prior(GoalKind::None);
    let state = nn::tensor_from(&[0.1, 0.2, 0.3], [1, 3], &nn::device());
    let ddim = PriorSampling::default().sampler;
    let dpm = SamplerConfig {
        kind: SamplerKind::DpmSolverPp2M,
        ..ddim.clone()
    };
    let guided = SamplerConfig {
        guidance: 1.5,
        ..ddim.clone()
    };
    for sampler in [ddim, dpm, guided, SamplerConfig::default()] {
        let draw = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let latents = pool.install(|| prior.sample(state.clone(), 50, &sampler, &mut [rng::stream(3, 0)]).unwrap());
            nn::to_vec(latents).iter().map(|v| v.to_bits()).collect::<Vec<u32>>()
        };
        let one = draw(1);
        assert_eq!(one.len(), 50 * prior.net().z_dim());
        for threads in [2, 3] {
            assert!(one == draw(threads), "{:?}: {threads} threads changed the latents", sampler.kind);
        }
    }
}
