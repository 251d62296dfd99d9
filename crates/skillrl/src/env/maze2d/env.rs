//! The maze2d environment: D4RL's reset distribution, step and rewards on the native physics.

use rand::RngExt;
use rand_distr::{Distribution, StandardNormal};

use super::layout::Layout;
use super::physics::{self, Profile, State};
use crate::env::{Env, RewardKind, Step};
use crate::rng::Rng;

/// Within this distance of the target the sparse reward is 1 (and the episode counts as a success).
pub const GOAL_RADIUS: f64 = 0.5;

/// maze2d with a fixed target (D4RL's `reset_target=False`, every registered id).
#[derive(Debug, Clone)]
pub struct Maze2d {
    layout: Layout,
    reward: RewardKind,
    profile: Profile,
    target: [f64; 2],
    state: State,
}

impl Maze2d {
    /// The environment on `layout`, with the target at its goal cell (exactly, no noise).
    pub fn new(layout: Layout, reward: RewardKind, profile: Profile) -> Self {
        let (gi, gj) = layout.goal();
        Maze2d {
            layout,
            reward,
            profile,
            target: [gi as f64, gj as f64],
            state: State::default(),
        }
    }

    /// The maze.
    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    /// The physics profile.
    pub fn profile(&self) -> Profile {
        self.profile
    }

    /// The current simulator state.
    pub fn state(&self) -> State {
        self.state
    }

    /// Overwrites the simulator state (D4RL's `set_state`).
    pub fn set_state(&mut self, state: State) {
        self.state = state;
    }

    /// The target position.
    pub fn target(&self) -> [f64; 2] {
        self.target
    }

    /// Moves the target (data collection does; evaluation never does).
    pub fn set_target(&mut self, target: [f64; 2]) {
        self.target = target;
    }

    /// A random reset cell plus U(−0.1, 0.1)² (D4RL's `set_target()` without an argument).
    pub fn random_target(&self, rng: &mut Rng) -> [f64; 2] {
        self.jittered_cell(rng)
    }

    fn jittered_cell(&self, rng: &mut Rng) -> [f64; 2] {
        let cells = self.layout.reset_cells();
        let (i, j) = cells[rng.random_range(0..cells.len())];
        [i as f64 + rng.random_range(-0.1..0.1), j as f64 + rng.random_range(-0.1..0.1)]
    }

    /// The task's reward at position `pos`.
    pub fn reward_at(&self, pos: [f64; 2]) -> f64 {
        let d = distance(pos, self.target);
        match self.reward {
            RewardKind::Sparse => f64::from(u8::from(d <= GOAL_RADIUS)),
            RewardKind::Dense => (-d).exp(),
        }
    }

    fn write_obs(&self, obs: &mut [f64]) {
        obs.copy_from_slice(&[self.state.pos[0], self.state.pos[1], self.state.vel[0], self.state.vel[1]]);
    }
}

/// Euclidean distance in the plane, computed as numpy's `linalg.norm` does (not `hypot`), so
/// that threshold tests agree with D4RL's to the last bit.
pub fn distance(a: [f64; 2], b: [f64; 2]) -> f64 {
    let (dx, dy) = (a[0] - b[0], a[1] - b[1]);
    (dx * dx + dy * dy).sqrt()
}

impl Env for Maze2d {
    fn obs_dim(&self) -> usize {
        4
    }

    fn act_dim(&self) -> usize {
        2
    }

    /// D4RL's `reset_model`: a uniform reset cell plus U(−0.1, 0.1)², velocity N(0, 0.1²)².
    fn reset(&mut self, rng: &mut Rng, obs: &mut [f64]) {
        let pos = self.jittered_cell(rng);
        let vx: f64 = StandardNormal.sample(rng);
        let vy: f64 = StandardNormal.sample(rng);
        self.state = State {
            pos,
            vel: [0.1 * vx, 0.1 * vy],
        };
        self.write_obs(obs);
    }

    fn step(&mut self, action: &[f64], obs: &mut [f64]) -> Step {
        let (next, _) = physics::step(&self.layout, self.profile, self.state, [action[0], action[1]]);
        self.state = next;
        self.write_obs(obs);
        Step {
            reward: self.reward_at(next.pos),
            terminal: false,
            success: distance(next.pos, self.target) <= GOAL_RADIUS,
        }
    }

    fn goal(&self) -> Option<Vec<f64>> {
        Some(self.target.to_vec())
    }
}
