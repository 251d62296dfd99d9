//! Dataset generation by D4RL's own procedure (`scripts/generation/generate_maze2d_datasets.py`
//! followed by `relabel_maze2d_rewards.py`; d4rl-protocol.md §2.3).
//!
//! One continuous run: the ball is reset once, then the expert chases random targets. A segment
//! ends when the controller reports the target solved or the time limit hits; D4RL then draws a
//! new target but does *not* advance its observation, so the row after each boundary repeats the
//! previous observation while `infos/qpos` holds the true state. We reproduce that quirk, since
//! it is in every released file. Rewards are relabelled against the task's fixed goal using
//! `observations[t]` (not t+1), as D4RL's relabel script does.

use std::collections::BTreeMap;
use std::path::Path;

use rand_distr::{Distribution, Normal};

use super::expert::WaypointController;
use super::maze2d::{GOAL_RADIUS, Profile, distance};
use super::{Env, RewardKind, Task};
use crate::data::{Dataset, DatasetParts, Matrix, Meta};
use crate::error::{Error, Result};
use crate::rng::{self, tag};

/// How to generate a dataset.
#[derive(Debug, Clone, PartialEq)]
pub struct CollectOptions {
    /// Rows to record (D4RL: 1M / 2M / 4M for umaze / medium / large).
    pub samples: usize,
    /// Seed of every draw: reset, targets, waypoint jitter, action noise.
    pub seed: u64,
    /// Physics profile.
    pub profile: Profile,
    /// Standard deviation of the Gaussian noise added to the expert's actions (D4RL's `--noisy`: 0.5).
    pub action_noise: f64,
}

impl CollectOptions {
    /// D4RL's settings for `task`: its dataset size, noise 0.5, profile `mj2`.
    pub fn for_task(task: &Task, seed: u64) -> Self {
        CollectOptions {
            samples: task.dataset_samples,
            seed,
            profile: Profile::Mj2,
            action_noise: 0.5,
        }
    }
}

/// Generates `task`'s dataset; `progress` is called with the number of rows done, every 10 000 rows.
pub fn collect(task: &Task, opts: &CollectOptions, progress: &mut dyn FnMut(usize)) -> Result<Dataset> {
    if opts.samples == 0 {
        return Err(Error::config("`samples` is 0", "ask for at least one row, e.g. --samples 1000000"));
    }
    if !(opts.action_noise >= 0.0 && opts.action_noise.is_finite()) {
        return Err(Error::config(
            format!("action noise {} is not a finite non-negative number", opts.action_noise),
            "use 0.5 (D4RL's) or 0 for noise-free data",
        ));
    }
    let n = opts.samples;
    let mut rng = rng::seeded(rng::derive(opts.seed, tag::COLLECT));
    let noise = Normal::new(0.0, opts.action_noise).expect("checked above");
    let mut env = task.make_env(opts.profile);
    let mut controller = WaypointController::new(env.layout().clone());

    let mut observations = Vec::with_capacity(4 * n);
    let mut actions = Vec::with_capacity(2 * n);
    let mut timeouts = Vec::with_capacity(n);
    let (mut goals, mut qpos, mut qvel) = (Vec::with_capacity(2 * n), Vec::with_capacity(2 * n), Vec::with_capacity(2 * n));

    let target = env.random_target(&mut rng);
    env.set_target(target);
    let mut obs = [0.0; 4];
    env.reset(&mut rng, &mut obs);
    let mut next = [0.0; 4];
    let mut ts = 0;
    for row in 0..n {
        let (pos, vel) = ([obs[0], obs[1]], [obs[2], obs[3]]);
        let (mut action, solved) = controller.act(pos, vel, env.target(), &mut rng);
        for a in &mut action {
            *a = (*a + noise.sample(&mut rng)).clamp(-1.0, 1.0);
        }
        let done = solved || ts >= task.max_episode_steps;
        let state = env.state();
        observations.extend(obs.map(|v| v as f32));
        actions.extend(action.map(|v| v as f32));
        timeouts.push(done);
        goals.extend(env.target().map(|v| v as f32));
        qpos.extend(state.pos.map(|v| v as f32));
        qvel.extend(state.vel.map(|v| v as f32));
        env.step(&action, &mut next);
        ts += 1;
        if done {
            let target = env.random_target(&mut rng);
            env.set_target(target);
            ts = 0;
        } else {
            obs = next;
        }
        if (row + 1).is_multiple_of(10_000) || row + 1 == n {
            progress(row + 1);
        }
    }

    let (gi, gj) = env.layout().goal();
    let goal = [gi as f64, gj as f64];
    let rewards = observations
        .chunks_exact(4)
        .map(|o| {
            let d = distance([f64::from(o[0]), f64::from(o[1])], goal);
            match task.reward {
                RewardKind::Sparse => f32::from(u8::from(d <= GOAL_RADIUS)),
                RewardKind::Dense => (-d).exp() as f32,
            }
        })
        .collect();
    let infos = BTreeMap::from([
        ("goal".to_string(), Matrix::new(2, goals)),
        ("qpos".to_string(), Matrix::new(2, qpos)),
        ("qvel".to_string(), Matrix::new(2, qvel)),
    ]);
    let metadata = BTreeMap::from([
        ("generator".to_string(), Meta::Str(format!("skillrl {}", env!("CARGO_PKG_VERSION")))),
        ("task".to_string(), Meta::Str(task.id.clone())),
        ("physics".to_string(), Meta::Str(opts.profile.name().to_string())),
        ("seed".to_string(), Meta::Int(opts.seed as i64)),
        ("action_noise".to_string(), Meta::Float(opts.action_noise)),
    ]);
    let parts = DatasetParts {
        observations: Some(Matrix::new(4, observations)),
        actions: Some(Matrix::new(2, actions)),
        rewards,
        terminals: vec![false; n],
        timeouts,
        next_observations: None,
        infos,
        metadata,
    };
    Dataset::new(parts, Path::new(&format!("<generated {}>", task.id)))
}
