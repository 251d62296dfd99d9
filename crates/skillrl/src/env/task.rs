//! The D4RL task registry: ids, episode lengths and the reference scores used to normalise
//! returns (d4rl-protocol.md §1.4, copied from D4RL's registrations).

use serde::{Deserialize, Serialize};

use super::maze2d::{Maze2d, MazeKind, Profile};
use crate::error::{Error, Result};

/// Sparse or dense reward.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RewardKind {
    /// 1 within 0.5 of the goal, else 0.
    Sparse,
    /// exp(−distance to the goal).
    Dense,
}

/// A registered task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Task {
    /// D4RL's id, e.g. `maze2d-large-v1`.
    pub id: String,
    /// The maze.
    pub maze: MazeKind,
    /// The reward.
    pub reward: RewardKind,
    /// Time limit (gym's `max_episode_steps`).
    pub max_episode_steps: usize,
    /// Return of D4RL's random reference policy.
    pub ref_min: f64,
    /// Return of D4RL's expert reference policy.
    pub ref_max: f64,
    /// Rows in D4RL's released dataset for this task (1M / 2M / 4M for umaze / medium / large).
    pub dataset_samples: usize,
}

/// (id, maze, reward, max_episode_steps, ref_min, ref_max).
const REGISTRY: &[(&str, MazeKind, RewardKind, usize, f64, f64)] = {
    use MazeKind::*;
    use RewardKind::*;
    &[
        ("maze2d-open-v0", Open, Sparse, 150, 0.01, 20.66),
        ("maze2d-umaze-v0", Umaze, Sparse, 150, 0.94, 62.6),
        ("maze2d-medium-v0", Medium, Sparse, 250, 5.77, 85.14),
        ("maze2d-large-v0", Large, Sparse, 600, 4.83, 191.99),
        ("maze2d-umaze-v1", Umaze, Sparse, 300, 23.85, 161.86),
        ("maze2d-medium-v1", Medium, Sparse, 600, 13.13, 277.39),
        ("maze2d-large-v1", Large, Sparse, 800, 6.7, 273.99),
        ("maze2d-eval-umaze-v1", EvalUmaze, Sparse, 300, 36.63, 141.4),
        ("maze2d-eval-medium-v1", EvalMedium, Sparse, 600, 13.07, 204.93),
        ("maze2d-eval-large-v1", EvalLarge, Sparse, 800, 16.4, 302.22),
        ("maze2d-open-dense-v0", Open, Dense, 150, 11.17817, 27.166538620695782),
        ("maze2d-umaze-dense-v0", Umaze, Dense, 150, 23.249793, 81.78995240126592),
        ("maze2d-medium-dense-v0", Medium, Dense, 250, 19.477620, 96.03474232952358),
        ("maze2d-large-dense-v0", Large, Dense, 600, 27.388310, 215.09965671563742),
        ("maze2d-umaze-dense-v1", Umaze, Dense, 300, 68.537689, 193.66285642381482),
        ("maze2d-medium-dense-v1", Medium, Dense, 600, 44.264742, 297.4552547777125),
        ("maze2d-large-dense-v1", Large, Dense, 800, 30.569041, 303.4857382709002),
        ("maze2d-eval-umaze-dense-v1", EvalUmaze, Dense, 300, 56.95455, 178.21373133248397),
        ("maze2d-eval-medium-dense-v1", EvalMedium, Dense, 600, 42.28578, 235.5658957482388),
        // D4RL registers the eval-umaze-dense ref_min here too (a copy-paste slip); kept as registered.
        ("maze2d-eval-large-dense-v1", EvalLarge, Dense, 800, 56.95455, 326.09647655082637),
    ]
};

impl Task {
    /// Every registered task id.
    pub fn ids() -> impl Iterator<Item = &'static str> {
        REGISTRY.iter().map(|r| r.0)
    }

    /// The task with D4RL id `id`.
    pub fn from_id(id: &str) -> Result<Task> {
        let &(id, maze, reward, max_episode_steps, ref_min, ref_max) = REGISTRY.iter().find(|r| r.0 == id).ok_or_else(|| {
            Error::config(
                format!("unknown task `{id}`"),
                format!("use one of: {}", Task::ids().collect::<Vec<_>>().join(", ")),
            )
        })?;
        let dataset_samples = match maze {
            MazeKind::Medium | MazeKind::EvalMedium => 2_000_000,
            MazeKind::Large | MazeKind::EvalLarge => 4_000_000,
            MazeKind::Open | MazeKind::Umaze | MazeKind::EvalUmaze => 1_000_000,
        };
        Ok(Task {
            id: id.to_string(),
            maze,
            reward,
            max_episode_steps,
            ref_min,
            ref_max,
            dataset_samples,
        })
    }

    /// D4RL's normalized score ×100 of an episode return.
    pub fn normalized(&self, episode_return: f64) -> f64 {
        100.0 * (episode_return - self.ref_min) / (self.ref_max - self.ref_min)
    }

    /// The normalized score as the authors' maze2d evaluation counts it (reference-spec.md §6.3),
    /// the rule behind the thesis' maze2d numbers: an episode that first reaches the goal at step
    /// t (1-based) earns `max_episode_steps − t + 1`, the return it would have had by staying
    /// there, and one that never does earns 0; the mean of those, normalized as D4RL's score.
    /// Computed from the success rate and the successful episodes' mean arrival step, which
    /// determine that mean exactly. `None` on dense-reward tasks, where arrival is no score.
    pub fn arrival_normalized(&self, success_rate: f64, time_to_goal_mean: Option<f64>) -> Option<f64> {
        let steps = self.max_episode_steps as f64;
        let credited = time_to_goal_mean.map_or(0.0, |t| success_rate * (steps + 1.0 - t));
        (self.reward == RewardKind::Sparse).then(|| self.normalized(credited))
    }

    /// A fresh environment for this task.
    pub fn make_env(&self, profile: Profile) -> Maze2d {
        Maze2d::new(self.maze.layout(), self.reward, profile)
    }
}

#[cfg(test)]
mod tests {
    use super::Task;

    /// Worked by hand for maze2d-large-v1 (800 steps, ref_min 6.7, ref_max 273.99).
    #[test]
    fn arrival_score_credits_the_steps_after_the_first_arrival() {
        let large = Task::from_id("maze2d-large-v1").unwrap();
        // Half the episodes arrive, at step 201 on average: (0.5 · 600 − 6.7) / 267.29.
        let half = large.arrival_normalized(0.5, Some(201.0)).unwrap();
        assert!((half - 100.0 * 293.3 / 267.29).abs() < 1e-9, "{half}");
        // Arriving on the first step earns every step; never arriving earns 0.
        assert!((large.arrival_normalized(1.0, Some(1.0)).unwrap() - large.normalized(800.0)).abs() < 1e-9);
        assert!((large.arrival_normalized(0.0, None).unwrap() - large.normalized(0.0)).abs() < 1e-12);
        assert_eq!(
            Task::from_id("maze2d-large-dense-v1").unwrap().arrival_normalized(1.0, Some(5.0)),
            None
        );
    }
}
