//! Datasets: the in-memory [`Dataset`] and the file formats it is read from and written to.

pub mod chunks;
pub mod d4rl;
pub mod dataset;
pub mod minari;

pub use chunks::{ChunkBatch, ChunkSpec, Chunks, GoalSource, HindsightGoal};
pub use dataset::{Dataset, DatasetParts, Matrix, Meta};

use std::path::Path;

use crate::error::Result;

/// Reads a dataset in whichever format `path` holds: a Minari dataset (a directory, or an HDF5 file
/// whose root holds `episode_*` groups) or else a D4RL-layout HDF5 file.
pub fn load(path: &Path) -> Result<Dataset> {
    if minari::looks_like_minari(path) {
        minari::load(path)
    } else {
        d4rl::load(path)
    }
}
