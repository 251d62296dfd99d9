//! Does a trained LDCQ run's Q rank the prior's candidates by what they really achieve?
//!
//!     cargo run --release --example q_ranking -- [--far] RUNDIR [STATES] [CANDIDATES] [QRUN...]
//!
//! For STATES (default 12) start states it draws CANDIDATES (default 50) latents from the run's
//! diffusion prior with the run's decision sampler, scores each as the policy does,
//! min_j Q_j(s, z), and executes each one closed loop for H steps in the simulator from that
//! state. What a candidate achieves is measured two ways:
//! - at the goal (the default): the starts are at rest at the maze2d target (plus U(−0.2, 0.2)²
//!   jitter), where the best skill is the one that stays, so the truth is the γ-discounted H-step
//!   reward;
//! - far from it (`--far`): the starts are the evaluation's own resets (D4RL's distribution,
//!   drawn in order from one seed) whose path to the target is at least 4 units long, and the
//!   truth is progress, how much shorter that path is after the H steps. The path length is the
//!   shortest route through free cells, on a grid of 0.1 units.
//!
//! Printed per state and on average: the truth of Q's choice beside the best and the mean
//! candidate's, of the world model's choice (least predicted distance to the goal, LDCP's rule),
//! and Spearman's rank correlation of Q with the truth. With `--far` also each start's path
//! length, Q's value there, and how far Q's choice and the mean candidate moved (in a straight
//! line); the means apart for the starts within 3.5 of the target in a straight line (behind a
//! wall from it, since their paths are at least 4); and over the starts the rank correlation of
//! Q's value with the path length (a Q that has carried the goal's value that far falls with the
//! distance). With QRUN directories (other Q stages trained on RUNDIR's VAE and prior), the score is the mean of
//! every run's min_j Q_j: an ensemble over Q seeds.

use std::path::PathBuf;

use rand::RngExt;
use rand_distr::{Distribution, StandardNormal};
use skillrl::env::Env;
use skillrl::env::maze2d::physics::{Profile, State, WALL_OFFSET};
use skillrl::env::maze2d::{Layout, Maze2d, distance};
use skillrl::env::task::Task;
use skillrl::nn::{self, Device, Module, Tensor};
use skillrl::pipeline::{self, RunConfig};
use skillrl::q::{QLearner, SupportSource, trained_learner};
use skillrl::rng;
use skillrl::run::RunDir;
use skillrl::skill::SkillVae;

/// The shortest path a `--far` start must have to the target, in maze units (cells are 1 wide).
const FAR: f64 = 4.0;
/// `--far` also averages the starts within this straight-line distance of the target apart: such
/// a start with a path of [`FAR`] or more has a wall between it and the target.
const NEAR: f64 = 3.5;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let far = args.iter().any(|a| a == "--far");
    args.retain(|a| a != "--far");
    let usage = "usage: q_ranking [--far] RUNDIR [STATES] [CANDIDATES] [QRUN...] (LDCQ runs on a maze2d task)";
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
    let paths = PathLength::to(env.layout(), goal);
    let starts = if far {
        far_starts(&env, &paths, states)
    } else {
        goal_starts(goal, states)
    };

    // Per start: the printed columns (Q's choice, best, mean, WM's choice, Spearman, and with
    // --far how far Q's choice and the mean candidate moved) and whether it is near the target.
    let mut rows: Vec<([f64; 7], bool)> = Vec::new();
    let (mut lengths, mut values) = (Vec::new(), Vec::new());
    let truth = if far { "progress" } else { "H-step reward" };
    println!(
        "start          {truth} of: Q's choice   best   mean   WM's choice   Spearman(Q, {truth}){}",
        if far {
            "   path   Q's value   moved: Q's choice   mean"
        } else {
            ""
        }
    );
    for (p, &start) in starts.iter().enumerate() {
        let obs: Vec<f32> = [start.pos[0], start.pos[1], start.vel[0], start.vel[1]].map(|v| v as f32).to_vec();
        let state = nn::tensor_from(&obs, [1, obs.len()], &device);
        let z = source.sample(state.clone(), m, &mut [rng::stream(p as u64, rng::tag::PRIOR)])?;
        let q = ensemble_q(&learners, state.clone(), z.clone());
        let wm = wm_closeness(&vae, state, z.clone(), goal);
        let (reward, ends) = rollout(&vae, &env, start, z, cfg.q.gamma, &mut rng::seeded(1000 + p as u64), &device);
        let length = paths.at(start.pos);
        let achieved: Vec<f32> = if far {
            ends.iter().map(|&end| (length - paths.at(end)) as f32).collect()
        } else {
            reward
        };
        let best = achieved.iter().copied().fold(f32::MIN, f32::max);
        let mean = achieved.iter().sum::<f32>() / m as f32;
        let chosen = argmax(&q);
        let row = [achieved[chosen], best, mean, achieved[argmax(&wm)]].map(f64::from);
        let rho = spearman(&q, &achieved);
        print!(
            "({:5.2}, {:5.2})  {:28.2} {:6.2} {:6.2} {:13.2} {:21.2}",
            start.pos[0], start.pos[1], row[0], row[1], row[2], row[3], rho
        );
        let moved: Vec<f64> = ends.iter().map(|&end| distance(end, start.pos)).collect();
        let mean_moved = moved.iter().sum::<f64>() / m as f64;
        if far {
            print!(" {:6.2} {:11.2} {:17.2} {:6.2}", length, q[chosen], moved[chosen], mean_moved);
            lengths.push(-length as f32);
            values.push(q[chosen]);
        }
        println!();
        let [a, b, c, d] = row;
        rows.push(([a, b, c, d, rho, moved[chosen], mean_moved], distance(start.pos, goal) < NEAR));
    }
    print_mean("mean", rows.iter().map(|(r, _)| r), far);
    if far {
        print_mean(
            &format!("mean, < {NEAR} from the target"),
            rows.iter().filter(|(_, near)| *near).map(|(r, _)| r),
            far,
        );
        print_mean(
            &format!("mean, ≥ {NEAR} from it"),
            rows.iter().filter(|(_, near)| !*near).map(|(r, _)| r),
            far,
        );
        println!(
            "Spearman(Q's value, −path length) over the starts: {:.2}",
            spearman(&values, &lengths)
        );
    }
    Ok(())
}

/// Prints the column means of `rows` under `label` (with their count), with the moved columns
/// where `far`.
fn print_mean<'a>(label: &str, rows: impl Iterator<Item = &'a [f64; 7]>, far: bool) {
    let (mut sums, mut n) = ([0.0f64; 7], 0usize);
    for row in rows {
        sums.iter_mut().zip(row).for_each(|(s, v)| *s += v);
        n += 1;
    }
    let m = sums.map(|s| s / n.max(1) as f64);
    print!(
        "{label} ({n} starts)\n{:43.2} {:6.2} {:6.2} {:13.2} {:21.2}",
        m[0], m[1], m[2], m[3], m[4]
    );
    if far {
        print!(" {:37.2} {:6.2}", m[5], m[6]);
    }
    println!();
}

/// `n` states at rest at the target, jittered by U(−0.2, 0.2)².
fn goal_starts(goal: [f64; 2], n: usize) -> Vec<State> {
    let mut jitter = rng::seeded(7);
    (0..n)
        .map(|_| State {
            pos: [goal[0] + jitter.random_range(-0.2..0.2), goal[1] + jitter.random_range(-0.2..0.2)],
            vel: [0.0, 0.0],
        })
        .collect()
}

/// The first `n` of the evaluation's resets (D4RL's distribution, seed 100) whose path to the
/// target is at least [`FAR`] long.
fn far_starts(env: &Maze2d, paths: &PathLength, n: usize) -> Vec<State> {
    let (mut env, mut rng) = (env.clone(), rng::seeded(100));
    let mut obs = [0.0f64; 4];
    std::iter::repeat_with(|| {
        env.reset(&mut rng, &mut obs);
        env.state()
    })
    .filter(|s| paths.at(s.pos) >= FAR)
    .take(n)
    .collect()
}

/// Shortest-path lengths to one point through the maze's free cells: Dijkstra on a grid of
/// `1 / RES` units with 8-neighbour moves (diagonal ones only where both orthogonal neighbours are
/// free, so that no path cuts a wall's corner).
struct PathLength {
    rows: usize,
    cols: usize,
    dist: Vec<f64>,
}

const RES: usize = 10;

impl PathLength {
    fn to(layout: &Layout, target: [f64; 2]) -> Self {
        let (rows, cols) = (layout.rows() * RES, layout.cols() * RES);
        // Node (a, b) sits at the centre of its sub-cell. Cell i's walls span
        // (i − 0.5 − WALL_OFFSET, i + 0.5 − WALL_OFFSET), as the simulator puts them.
        let free = |a: i64, b: i64| {
            a >= 0 && b >= 0 && (a as usize) < rows && (b as usize) < cols && layout.is_free(a / RES as i64, b / RES as i64)
        };
        let mut dist = vec![f64::INFINITY; rows * cols];
        let start = Self::node(rows, cols, target);
        dist[start.0 * cols + start.1] = 0.0;
        let mut heap = std::collections::BinaryHeap::new();
        heap.push((std::cmp::Reverse(0u64), start));
        while let Some((_, (a, b))) = heap.pop() {
            let d = dist[a * cols + b];
            for (da, db) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)] {
                let (na, nb) = (a as i64 + da, b as i64 + db);
                let diagonal = da != 0 && db != 0;
                if !free(na, nb) || (diagonal && !(free(a as i64 + da, b as i64) && free(a as i64, b as i64 + db))) {
                    continue;
                }
                let step = if diagonal { std::f64::consts::SQRT_2 } else { 1.0 } / RES as f64;
                let k = na as usize * cols + nb as usize;
                if d + step < dist[k] {
                    dist[k] = d + step;
                    // Non-negative f64s order as their bits do.
                    heap.push((std::cmp::Reverse((d + step).to_bits()), (na as usize, nb as usize)));
                }
            }
        }
        PathLength { rows, cols, dist }
    }

    /// The sub-cell a position lies in (clamped into the grid).
    fn node(rows: usize, cols: usize, pos: [f64; 2]) -> (usize, usize) {
        let at = |x: f64, n: usize| (((x + 0.5 + WALL_OFFSET) * RES as f64).floor().max(0.0) as usize).min(n - 1);
        (at(pos[0], rows), at(pos[1], cols))
    }

    /// The path length from `pos`: its sub-cell's, plus the straight line to that sub-cell's centre.
    fn at(&self, pos: [f64; 2]) -> f64 {
        let (a, b) = Self::node(self.rows, self.cols, pos);
        let centre = |k: usize| (k as f64 + 0.5) / RES as f64 - 0.5 - WALL_OFFSET;
        let centre = [centre(a), centre(b)];
        self.dist[a * self.cols + b] + distance(pos, centre)
    }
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

/// Each candidate executed closed loop for H steps from `start`, all in lockstep, with the
/// decoder's action noise: Σ_t γ^t r_t and the position it ends at.
fn rollout(
    vae: &SkillVae,
    env: &Maze2d,
    start: State,
    z: Tensor<2>,
    gamma: f64,
    rng: &mut rng::Rng,
    device: &Device,
) -> (Vec<f32>, Vec<[f64; 2]>) {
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
    (reward, envs.iter().map(|e| e.state().pos).collect())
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
