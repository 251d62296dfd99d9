//! Uniform random actions in [−1, 1]: D4RL's `ref_min` policy (`action_space.sample()`).

use rand::RngExt;

use super::Policy;
use crate::error::Result;
use crate::rng::{self, Rng};

/// Independent uniform actions per episode.
#[derive(Debug, Clone)]
pub struct RandomPolicy {
    act_dim: usize,
    rngs: Vec<Rng>,
}

impl RandomPolicy {
    /// A random policy over `act_dim` actions.
    pub fn new(act_dim: usize) -> Self {
        RandomPolicy { act_dim, rngs: Vec::new() }
    }
}

impl Policy for RandomPolicy {
    fn name(&self) -> String {
        "random".into()
    }

    fn reset(&mut self, seeds: &[u64]) {
        self.rngs = seeds.iter().map(|&s| rng::seeded(s)).collect();
    }

    fn act(&mut self, _obs: &[f64], actions: &mut [f64]) -> Result<()> {
        for (row, rng) in actions.chunks_exact_mut(self.act_dim).zip(&mut self.rngs) {
            for a in row {
                *a = rng.random_range(-1.0..=1.0);
            }
        }
        Ok(())
    }
}
