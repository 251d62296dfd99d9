//! Environments: the [`Env`] interface, the D4RL task registry, maze2d simulated natively, D4RL's
//! expert controller, dataset collection and the normalized score.

pub mod collect;
pub mod expert;
pub mod maze2d;
pub mod score;
pub mod task;
mod vec_env;

pub use task::{RewardKind, Task};
pub use vec_env::VecEnv;

use crate::rng::Rng;

/// What one step reports besides the observation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    /// The reward for the transition (computed on the new state).
    pub reward: f64,
    /// The MDP ended (never on maze2d, which only has a time limit).
    pub terminal: bool,
    /// The agent is at the goal (maze2d: within 0.5 of the target).
    pub success: bool,
}

/// A single environment; observations and actions are `f64` slices of fixed size.
pub trait Env: Send {
    /// Observation size.
    fn obs_dim(&self) -> usize;
    /// Action size.
    fn act_dim(&self) -> usize;
    /// Starts an episode with draws from `rng` and writes the first observation.
    fn reset(&mut self, rng: &mut Rng, obs: &mut [f64]);
    /// Applies `action` and writes the next observation.
    fn step(&mut self, action: &[f64], obs: &mut [f64]) -> Step;
    /// The goal the episode is judged against, if the task has one.
    fn goal(&self) -> Option<Vec<f64>>;
}
