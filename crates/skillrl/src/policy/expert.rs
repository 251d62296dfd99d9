//! D4RL's waypoint controller as a policy, with a fresh plan for every episode.
//!
//! D4RL's reference-score script instead keeps one controller for all episodes, so only the
//! first episode plans (d4rl-protocol.md §2.4); a fresh plan is what a user means by "the expert".

use super::Policy;
use crate::env::expert::WaypointController;
use crate::env::maze2d::Layout;
use crate::error::Result;
use crate::rng::{self, Rng};

/// The waypoint controller driving to a fixed target.
#[derive(Debug, Clone)]
pub struct ExpertPolicy {
    layout: Layout,
    target: [f64; 2],
    episodes: Vec<(WaypointController, Rng)>,
}

impl ExpertPolicy {
    /// The expert for `layout`, heading for `target`.
    pub fn new(layout: Layout, target: [f64; 2]) -> Self {
        ExpertPolicy {
            layout,
            target,
            episodes: Vec::new(),
        }
    }
}

impl Policy for ExpertPolicy {
    fn name(&self) -> String {
        "expert".into()
    }

    fn reset(&mut self, seeds: &[u64]) {
        self.episodes = seeds
            .iter()
            .map(|&s| (WaypointController::new(self.layout.clone()), rng::seeded(s)))
            .collect();
    }

    fn act(&mut self, obs: &[f64], actions: &mut [f64]) -> Result<()> {
        for ((o, a), (controller, rng)) in obs.chunks_exact(4).zip(actions.chunks_exact_mut(2)).zip(&mut self.episodes) {
            let (action, _) = controller.act([o[0], o[1]], [o[2], o[3]], self.target, rng);
            a.copy_from_slice(&action);
        }
        Ok(())
    }
}
