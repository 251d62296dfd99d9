//! Evaluation: roll a policy out on a task for N episodes and report D4RL's normalized score.
//!
//! Episodes run in lockstep batches. Episode k's reset draws from stream k of the environment
//! seed and its policy from seed k of the policy seed, so results do not depend on the batch size.

use serde::Serialize;

use crate::env::maze2d::Profile;
use crate::env::score::Summary;
use crate::env::{Step, Task, VecEnv};
use crate::error::{Error, Result};
use crate::policy::Policy;
use crate::rng::{self, tag};

/// How to evaluate.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalOptions {
    /// Episodes to run (D4RL protocol and the thesis: 100).
    pub episodes: usize,
    /// Seed of the resets and of the policy's randomness.
    pub seed: u64,
    /// Episodes stepped in lockstep (the policy's batch size).
    pub batch: usize,
    /// Physics profile.
    pub profile: Profile,
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions {
            episodes: 100,
            seed: 0,
            batch: 100,
            profile: Profile::Mj2,
        }
    }
}

/// The outcome of one episode.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Episode {
    /// Undiscounted return.
    pub ret: f64,
    /// D4RL normalized score ×100.
    pub normalized: f64,
    /// The goal was reached at some step.
    pub success: bool,
    /// Steps until the goal was first reached (1-based), if it was.
    pub time_to_goal: Option<usize>,
    /// The first observation (the reset's).
    pub start: Vec<f64>,
    /// The last observation: at termination, or after the last step. Where a failed episode
    /// ends says where the policy got stuck.
    pub end: Vec<f64>,
}

/// Aggregated results.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalReport {
    /// Task id.
    pub task: String,
    /// Policy name.
    pub policy: String,
    /// Evaluation seed.
    pub seed: u64,
    /// Number of episodes.
    pub episodes: usize,
    /// Mean return.
    pub return_mean: f64,
    /// Standard error of the return.
    pub return_stderr: f64,
    /// Mean normalized score ×100.
    pub normalized_mean: f64,
    /// Standard error of the normalized score.
    pub normalized_stderr: f64,
    /// Fraction of episodes that reached the goal.
    pub success_rate: f64,
    /// Mean steps to the goal over successful episodes (None if none succeeded).
    pub time_to_goal_mean: Option<f64>,
    /// The normalized score as the authors' maze2d evaluation counts it, staying at the goal
    /// credited from the first arrival on ([`Task::arrival_normalized`]; None on dense tasks).
    pub arrival_normalized_mean: Option<f64>,
    /// Physics profile.
    pub physics: &'static str,
    /// Per-episode outcomes, in episode order.
    pub per_episode: Vec<Episode>,
}

/// Runs `policy` on `task`; `progress` gets the number of environment steps done so far.
pub fn evaluate(policy: &mut dyn Policy, task: &Task, opts: &EvalOptions, progress: &mut dyn FnMut(u64)) -> Result<EvalReport> {
    if opts.episodes == 0 || opts.batch == 0 {
        return Err(Error::config("`episodes` and `batch` must be positive", "use e.g. --episodes 100"));
    }
    let env_seed = rng::derive(opts.seed, tag::ENV);
    let policy_seed = rng::derive(opts.seed, tag::POLICY);
    let env = task.make_env(opts.profile);
    let (obs_dim, act_dim) = (crate::env::Env::obs_dim(&env), crate::env::Env::act_dim(&env));
    let mut results = Vec::with_capacity(opts.episodes);
    let mut done_steps = 0u64;
    for first in (0..opts.episodes).step_by(opts.batch) {
        let ids: Vec<u64> = (first..opts.episodes.min(first + opts.batch)).map(|k| k as u64).collect();
        let n = ids.len();
        let mut envs = VecEnv::new(env.clone(), n);
        let mut env_rngs: Vec<_> = ids.iter().map(|&k| rng::stream(env_seed, k)).collect();
        envs.reset(&mut env_rngs);
        let starts = envs.obs().to_vec();
        let seeds: Vec<u64> = ids.iter().map(|&k| rng::derive(policy_seed, k)).collect();
        policy.reset(&seeds);
        let mut actions = vec![0.0; n * act_dim];
        let mut steps = vec![
            Step {
                reward: 0.0,
                terminal: false,
                success: false
            };
            n
        ];
        let mut returns = vec![0.0; n];
        let mut first_hit: Vec<Option<usize>> = vec![None; n];
        let mut running = vec![true; n];
        // The last observation of each episode that terminated, taken when it did.
        let mut ended: Vec<Option<Vec<f64>>> = vec![None; n];
        debug_assert_eq!(envs.obs().len(), n * obs_dim);
        for t in 0..task.max_episode_steps {
            policy.act(envs.obs(), &mut actions)?;
            if let Some(i) = actions.iter().position(|a| !a.is_finite()) {
                return Err(Error::config(
                    format!(
                        "policy `{}` returned a non-finite action ({}) in episode {}",
                        policy.name(),
                        actions[i],
                        ids[i / act_dim]
                    ),
                    "the policy's weights are broken (NaN); retrain it or load an earlier checkpoint",
                ));
            }
            envs.step(&actions, &mut steps);
            for k in 0..n {
                if !running[k] {
                    continue;
                }
                returns[k] += steps[k].reward;
                if steps[k].success && first_hit[k].is_none() {
                    first_hit[k] = Some(t + 1);
                }
                running[k] = !steps[k].terminal;
                if !running[k] {
                    ended[k] = Some(envs.obs()[k * obs_dim..(k + 1) * obs_dim].to_vec());
                }
            }
            done_steps += n as u64;
            progress(done_steps);
            if !running.iter().any(|&r| r) {
                break;
            }
        }
        let row = |obs: &[f64], k: usize| obs[k * obs_dim..(k + 1) * obs_dim].to_vec();
        results.extend((0..n).map(|k| Episode {
            ret: returns[k],
            normalized: task.normalized(returns[k]),
            success: first_hit[k].is_some(),
            time_to_goal: first_hit[k],
            start: row(&starts, k),
            end: ended[k].take().unwrap_or_else(|| row(envs.obs(), k)),
        }));
    }
    Ok(report(task, &policy.name(), opts, results))
}

fn report(task: &Task, policy: &str, opts: &EvalOptions, per_episode: Vec<Episode>) -> EvalReport {
    let returns = Summary::of(&per_episode.iter().map(|e| e.ret).collect::<Vec<_>>());
    let normalized = Summary::of(&per_episode.iter().map(|e| e.normalized).collect::<Vec<_>>());
    let hits: Vec<f64> = per_episode.iter().filter_map(|e| e.time_to_goal.map(|t| t as f64)).collect();
    let success_rate = hits.len() as f64 / per_episode.len() as f64;
    let time_to_goal_mean = (!hits.is_empty()).then(|| hits.iter().sum::<f64>() / hits.len() as f64);
    EvalReport {
        task: task.id.clone(),
        policy: policy.to_string(),
        seed: opts.seed,
        episodes: per_episode.len(),
        return_mean: returns.mean,
        return_stderr: returns.stderr,
        normalized_mean: normalized.mean,
        normalized_stderr: normalized.stderr,
        success_rate,
        time_to_goal_mean,
        arrival_normalized_mean: task.arrival_normalized(success_rate, time_to_goal_mean),
        physics: opts.profile.name(),
        per_episode,
    }
}
