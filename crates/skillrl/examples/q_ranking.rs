//! Does a trained LDCQ run's Q rank the prior's candidates by what they really earn at the goal?
//!
//!     cargo run --release --example q_ranking -- RUNDIR [STATES] [CANDIDATES] [QRUN...]
//!
//! For STATES (default 12) states at rest at the maze2d target (plus U(−0.2, 0.2)² jitter), it
//! draws CANDIDATES (default 50) latents from the run's diffusion prior with the run's decision
//! sampler, scores each as the policy does, min_j Q_j(s, z), and executes each one closed loop for
//! H steps in the simulator from that state, summing the γ-discounted reward. At the goal the
//! best skill is the one that stays there, so the H-step reward is the truth a good Q should rank
//! by. Printed per state and on average: the reward of Q's choice beside the best and the mean
//! candidate's, of the world model's choice (least predicted distance to the goal, LDCP's rule),
//! and Spearman's rank correlation of Q with the reward. With QRUN directories (other Q stages
//! trained on RUNDIR's VAE and prior), the score is the mean of every run's min_j Q_j: an
//! ensemble over Q seeds.

use std::path::PathBuf;

use rand::RngExt;
use rand_distr::{Distribution, StandardNormal};
use skillrl::env::Env;
use skillrl::env::maze2d::Maze2d;
use skillrl::env::maze2d::physics::{Profile, State};
use skillrl::env::task::Task;
use skillrl::nn::{self, Device, Module, Tensor};
use skillrl::pipeline::{self, RunConfig};
use skillrl::q::{QLearner, SupportSource, trained_learner};
use skillrl::rng;
use skillrl::run::RunDir;
use skillrl::skill::SkillVae;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage = "usage: q_ranking RUNDIR [STATES] [CANDIDATES] [QRUN...] (LDCQ runs on a maze2d task)";
    let dir = PathBuf::from(args.first().ok_or(usage)?);
    let states: usize = args.get(1).map_or(Ok(12), |s| s.parse()).map_err(|_| usage)?;
    let m: usize = args.get(2).map_or(Ok(50), |s| s.parse()).map_err(|_| usage)?;

    let cfg: RunConfig = RunDir::open(&dir)?.config()?;
    let vae = pipeline::trained_vae(&cfg, &dir)?.valid();
    let prior = pipeline::trained_prior(&cfg, &dir, "prior")?;
    let learners = std::iter::once(dir.clone())
        .chain(args.iter().skip(3).map(PathBuf::from))
        .map(|run| -> Result<QLearner, Box<dyn std::error::Error>> {
            let cfg: RunConfig = RunDir::open(&run)?.config()?;
            Ok(trained_learner(&cfg.q, &run.join("q"), &nn::device())?.into_inference())
        })
        .collect::<Result<Vec<_>, _>>()?;
    let source = SupportSource::Diffusion(&prior, &cfg.sampling.sampler);
    let env = Task::from_id(&cfg.task)?.make_env(Profile::default());
    let device = nn::device().without_autodiff();
    let goal = env.target();

    let mut jitter = rng::seeded(7);
    let mut sums = [0.0f64; 5];
    println!("start          H-step reward of: Q's choice   best   mean   WM's choice   Spearman(Q, reward)");
    for p in 0..states {
        let start = State {
            pos: [goal[0] + jitter.random_range(-0.2..0.2), goal[1] + jitter.random_range(-0.2..0.2)],
            vel: [0.0, 0.0],
        };
        let obs: Vec<f32> = [start.pos[0], start.pos[1], 0.0, 0.0].map(|v| v as f32).to_vec();
        let state = nn::tensor_from(&obs, [1, obs.len()], &device);
        let z = source.sample(state.clone(), m, &mut [rng::stream(p as u64, rng::tag::PRIOR)])?;
        let q = ensemble_q(&learners, state.clone(), z.clone());
        let wm = wm_closeness(&vae, state, z.clone(), goal);
        let reward = rollout_rewards(&vae, &env, start, z, cfg.q.gamma, &mut rng::seeded(1000 + p as u64), &device);
        let best = reward.iter().copied().fold(f32::MIN, f32::max);
        let mean = reward.iter().sum::<f32>() / m as f32;
        let row = [reward[argmax(&q)], best, mean, reward[argmax(&wm)]].map(f64::from);
        let rho = spearman(&q, &reward);
        println!(
            "({:5.2}, {:5.2})  {:28.2} {:6.2} {:6.2} {:13.2} {:21.2}",
            start.pos[0], start.pos[1], row[0], row[1], row[2], row[3], rho
        );
        for (s, v) in sums.iter_mut().zip(row.into_iter().chain([rho])) {
            *s += v / states as f64;
        }
    }
    println!(
        "mean            {:28.2} {:6.2} {:6.2} {:13.2} {:21.2}",
        sums[0], sums[1], sums[2], sums[3], sums[4]
    );
    Ok(())
}

/// The mean over `learners` of min_j Q_j(s, z_k) under the online nets, per candidate: with one
/// learner, the policy's score.
fn ensemble_q(learners: &[QLearner], state: Tensor<2>, z: Tensor<2>) -> Vec<f32> {
    let [m, z_dim] = z.dims();
    let support = z.reshape([1, m, z_dim]);
    let mut sum = vec![0.0f32; m];
    for learner in learners {
        let q0 = nn::to_vec(learner.online(0).forward_support(state.clone(), support.clone()));
        let q1 = nn::to_vec(learner.online(1).forward_support(state.clone(), support.clone()));
        for ((s, a), b) in sum.iter_mut().zip(&q0).zip(&q1) {
            *s += a.min(*b) / learners.len() as f32;
        }
    }
    sum
}

/// Minus the squared distance from the world model's predicted s_{t+H} to the goal, per
/// candidate (larger is better, like Q).
fn wm_closeness(vae: &SkillVae, state: Tensor<2>, z: Tensor<2>, goal: [f64; 2]) -> Vec<f32> {
    let [m, _] = z.dims();
    let world_model = vae.world_model.as_ref().expect("LDCQ's VAE has a world model");
    let predicted = nn::to_vec(world_model.forward(state.repeat_dim(0, m), z).mean);
    predicted
        .chunks(vae.obs_dim())
        .map(|s| -((s[0] - goal[0] as f32).powi(2) + (s[1] - goal[1] as f32).powi(2)))
        .collect()
}

/// Σ_t γ^t r_t over H steps of each candidate executed closed loop from `start`, all in lockstep,
/// with the decoder's action noise.
fn rollout_rewards(vae: &SkillVae, env: &Maze2d, start: State, z: Tensor<2>, gamma: f64, rng: &mut rng::Rng, device: &Device) -> Vec<f32> {
    let [m, _] = z.dims();
    let (obs_dim, act_dim) = (vae.obs_dim(), vae.act_dim());
    let mut envs = vec![env.clone(); m];
    let mut obs = vec![0.0f64; m * obs_dim];
    for (e, o) in envs.iter_mut().zip(obs.chunks_mut(obs_dim)) {
        e.set_state(start);
        o.copy_from_slice(&[start.pos[0], start.pos[1], start.vel[0], start.vel[1]]);
    }
    let mut reward = vec![0.0f32; m];
    for t in 0..vae.horizon() {
        let states = nn::tensor_from(&obs.iter().map(|&v| v as f32).collect::<Vec<_>>(), [m, obs_dim], device);
        let noise: Vec<f32> = (0..m * act_dim).map(|_| StandardNormal.sample(rng)).collect();
        let actions = nn::to_vec(vae.decoder.sample(states, z.clone(), nn::tensor_from(&noise, [m, act_dim], device)));
        for k in 0..m {
            let action: Vec<f64> = actions[k * act_dim..(k + 1) * act_dim].iter().map(|&a| f64::from(a)).collect();
            let step = envs[k].step(&action, &mut obs[k * obs_dim..(k + 1) * obs_dim]);
            reward[k] += (gamma.powi(t as i32) * step.reward) as f32;
        }
    }
    reward
}

fn argmax(v: &[f32]) -> usize {
    (0..v.len()).max_by(|&a, &b| v[a].total_cmp(&v[b])).expect("at least one candidate")
}

/// Ranks from 0, ties sharing their mean rank.
fn ranks(v: &[f32]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..v.len()).collect();
    order.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
    let mut ranks = vec![0.0; v.len()];
    let mut i = 0;
    while i < order.len() {
        let tied = order[i..].iter().take_while(|&&k| v[k] == v[order[i]]).count();
        for &k in &order[i..i + tied] {
            ranks[k] = i as f64 + (tied - 1) as f64 / 2.0;
        }
        i += tied;
    }
    ranks
}

/// Spearman's ρ: Pearson's correlation of the ranks (NaN when either side is constant).
fn spearman(a: &[f32], b: &[f32]) -> f64 {
    let (ra, rb) = (ranks(a), ranks(b));
    let mean = |r: &[f64]| r.iter().sum::<f64>() / r.len() as f64;
    let (ma, mb) = (mean(&ra), mean(&rb));
    let cov: f64 = ra.iter().zip(&rb).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let var = |r: &[f64], m: f64| r.iter().map(|x| (x - m).powi(2)).sum::<f64>();
    cov / (var(&ra, ma) * var(&rb, mb)).sqrt()
}
