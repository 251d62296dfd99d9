//! N environments stepped in lockstep, so that a policy acts on a batch of observations.

use super::{Env, Step};
use crate::rng::Rng;

/// A batch of environments of one kind.
#[derive(Debug, Clone)]
pub struct VecEnv<E> {
    envs: Vec<E>,
    obs: Vec<f64>,
    obs_dim: usize,
}

impl<E: Env + Clone> VecEnv<E> {
    /// `n` copies of `env`.
    pub fn new(env: E, n: usize) -> Self {
        let obs_dim = env.obs_dim();
        VecEnv {
            envs: vec![env; n],
            obs: vec![0.0; n * obs_dim],
            obs_dim,
        }
    }

    /// Number of environments.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// Whether the batch is empty.
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// The environments.
    pub fn envs(&self) -> &[E] {
        &self.envs
    }

    /// The current observations, `len() × obs_dim`.
    pub fn obs(&self) -> &[f64] {
        &self.obs
    }

    /// Resets environment k with `rngs[k]`.
    pub fn reset(&mut self, rngs: &mut [Rng]) {
        for ((env, obs), rng) in self.envs.iter_mut().zip(self.obs.chunks_exact_mut(self.obs_dim)).zip(rngs) {
            env.reset(rng, obs);
        }
    }

    /// Steps environment k with row k of `actions`, writing `steps[k]`.
    pub fn step(&mut self, actions: &[f64], steps: &mut [Step]) {
        let act_dim = actions.len() / self.envs.len();
        for (((env, obs), action), step) in self
            .envs
            .iter_mut()
            .zip(self.obs.chunks_exact_mut(self.obs_dim))
            .zip(actions.chunks_exact(act_dim))
            .zip(steps)
        {
            *step = env.step(action, obs);
        }
    }
}
