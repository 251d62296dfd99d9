//! D4RL's maze2d: a point mass pushed through a maze by a 2-D force.

mod env;
pub mod layout;
pub mod physics;

pub use env::{GOAL_RADIUS, Maze2d, distance};
pub use layout::{Layout, MazeKind};
pub use physics::{Profile, State};
