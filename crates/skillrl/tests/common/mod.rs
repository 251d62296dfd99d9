//! Fixtures shared by the integration tests.

use std::path::Path;

use skillrl::data::{Dataset, DatasetParts, Matrix};

/// Episodes of 12 rows with 3-D states and 2-D actions; actions are a smooth function of the
/// state so that skills are learnable.
pub fn smooth_dataset(episodes: usize) -> Dataset {
    let rows = 12 * episodes;
    let mut obs = Vec::new();
    let mut act = Vec::new();
    for t in 0..rows {
        let (e, k) = ((t / 12) as f32, (t % 12) as f32);
        obs.extend([0.1 * k, (e * 0.7).sin(), 0.05 * k * (e * 0.3).cos()]);
        act.extend([(0.3 * k + e).sin() * 0.5, (e * 0.9).cos() * 0.5]);
    }
    let timeouts = (0..rows).map(|t| t % 12 == 11).collect();
    Dataset::new(
        DatasetParts {
            observations: Some(Matrix::new(3, obs)),
            actions: Some(Matrix::new(2, act)),
            rewards: vec![0.0; rows],
            terminals: vec![false; rows],
            timeouts,
            ..Default::default()
        },
        Path::new("<test>"),
    )
    .unwrap()
}
