//! The in-memory dataset: D4RL's flat per-step arrays as a struct of arrays, plus an episode index.
//!
//! Every loader ends in [`Dataset::new`], so every file format gets the same validation: equal
//! lengths, positive dimensions, finite values. Episodes end after every row whose `terminals` or
//! `timeouts` flag is set (D4RL's `sequence_dataset` rule); a trailing run without a flag is a
//! partial episode and is kept.

use std::collections::BTreeMap;
use std::ops::Range;
use std::path::Path;

use crate::error::{Error, Result};

/// A row-major matrix of `f32`: `rows() × cols`.
#[derive(Debug, Clone, PartialEq)]
pub struct Matrix {
    cols: usize,
    data: Vec<f32>,
}

impl Matrix {
    /// A matrix with `cols` columns over `data` (row-major). Panics if `data` is not a whole number of rows.
    pub fn new(cols: usize, data: Vec<f32>) -> Self {
        assert!(
            cols > 0 && data.len().is_multiple_of(cols),
            "matrix data of {} values is not a multiple of {cols} columns",
            data.len()
        );
        Matrix { cols, data }
    }

    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.data.len() / self.cols
    }

    /// Number of columns.
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// Row `i`.
    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.cols..(i + 1) * self.cols]
    }

    /// All values, row-major.
    pub fn as_slice(&self) -> &[f32] {
        &self.data
    }
}

/// A value under the file's `metadata/` group.
#[derive(Debug, Clone, PartialEq)]
pub enum Meta {
    /// A string (h5py writes fixed-length byte strings, e.g. `b"SAC"`).
    Str(String),
    /// An integer scalar.
    Int(i64),
    /// A floating-point scalar.
    Float(f64),
    /// A numeric array of any rank (e.g. the weights of the data-collecting policy).
    Array {
        /// The array's shape.
        shape: Vec<usize>,
        /// Its values, row-major.
        data: Vec<f64>,
    },
}

/// The arrays a [`Dataset`] is built from; all per-step arrays have the same number of rows.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DatasetParts {
    /// `observations[t]`.
    pub observations: Option<Matrix>,
    /// `actions[t]`, taken at `observations[t]`.
    pub actions: Option<Matrix>,
    /// `rewards[t]`.
    pub rewards: Vec<f32>,
    /// `terminals[t]`: the MDP ended at row `t` (no bootstrap).
    pub terminals: Vec<bool>,
    /// `timeouts[t]`: the episode was cut at row `t` (bootstrap allowed).
    pub timeouts: Vec<bool>,
    /// `next_observations[t]` where the file has them (D4RL locomotion, Minari).
    pub next_observations: Option<Matrix>,
    /// The `infos/` group: `goal`, `qpos`, `qvel`, ...
    pub infos: BTreeMap<String, Matrix>,
    /// The `metadata/` group, keyed by path below it (`policy/fc0/weight`).
    pub metadata: BTreeMap<String, Meta>,
}

/// A validated offline RL dataset with its episode index.
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    parts: DatasetParts,
    episodes: Vec<Range<usize>>,
}

impl Dataset {
    /// Validates `parts` (read from `origin`, which error messages name) and indexes its episodes.
    pub fn new(parts: DatasetParts, origin: &Path) -> Result<Self> {
        let bad = |what: String, fix: &str| Error::dataset(origin, what, fix);
        let truncated = "the file is truncated or was written by a broken script: regenerate it (`skillrl data gen`) or download it again";
        let observations = parts.observations.as_ref().ok_or_else(|| {
            bad(
                "missing key `observations`".into(),
                "a D4RL file needs `observations`, `actions`, `rewards` and `terminals`; check that this is a D4RL-format HDF5 file",
            )
        })?;
        let actions = parts.actions.as_ref().ok_or_else(|| {
            bad(
                "missing key `actions`".into(),
                "a D4RL file needs `observations`, `actions`, `rewards` and `terminals`; check that this is a D4RL-format HDF5 file",
            )
        })?;
        let rows = observations.rows();
        if rows == 0 {
            return Err(bad(
                "key `observations` has no rows".into(),
                "the dataset is empty: regenerate it with `skillrl data gen`",
            ));
        }
        let mut lengths: Vec<(&str, usize)> = vec![
            ("actions", actions.rows()),
            ("rewards", parts.rewards.len()),
            ("terminals", parts.terminals.len()),
            ("timeouts", parts.timeouts.len()),
        ];
        if let Some(next) = &parts.next_observations {
            lengths.push(("next_observations", next.rows()));
            if next.cols() != observations.cols() {
                return Err(bad(
                    format!(
                        "key `next_observations` has {} columns but `observations` has {}",
                        next.cols(),
                        observations.cols()
                    ),
                    truncated,
                ));
            }
        }
        let info_keys: Vec<String> = parts.infos.keys().map(|k| format!("infos/{k}")).collect();
        for (key, m) in info_keys.iter().zip(parts.infos.values()) {
            lengths.push((key, m.rows()));
        }
        for (key, len) in lengths {
            if len != rows {
                return Err(bad(format!("key `{key}` has {len} rows but `observations` has {rows}"), truncated));
            }
        }
        let mut floats: Vec<(&str, &[f32])> = vec![
            ("observations", observations.as_slice()),
            ("actions", actions.as_slice()),
            ("rewards", &parts.rewards),
        ];
        if let Some(next) = &parts.next_observations {
            floats.push(("next_observations", next.as_slice()));
        }
        for (key, m) in info_keys.iter().zip(parts.infos.values()) {
            floats.push((key, m.as_slice()));
        }
        for (key, values) in floats {
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                let cols = if key == "rewards" { 1 } else { values.len() / rows };
                return Err(bad(
                    format!("key `{key}` holds a non-finite value ({}) at row {}", values[i], i / cols),
                    "drop or repair the rows with NaN/inf before training; a NaN in the data poisons every network trained on it",
                ));
            }
        }
        let episodes = episode_ranges(&parts.terminals, &parts.timeouts);
        Ok(Dataset { parts, episodes })
    }

    /// Number of rows (transitions).
    pub fn rows(&self) -> usize {
        self.observations().rows()
    }

    /// Observation dimension.
    pub fn obs_dim(&self) -> usize {
        self.observations().cols()
    }

    /// Action dimension.
    pub fn act_dim(&self) -> usize {
        self.actions().cols()
    }

    /// `observations`, one row per step.
    pub fn observations(&self) -> &Matrix {
        self.parts.observations.as_ref().expect("validated in Dataset::new")
    }

    /// `actions`, one row per step.
    pub fn actions(&self) -> &Matrix {
        self.parts.actions.as_ref().expect("validated in Dataset::new")
    }

    /// `rewards`, one per step.
    pub fn rewards(&self) -> &[f32] {
        &self.parts.rewards
    }

    /// `terminals`, one per step.
    pub fn terminals(&self) -> &[bool] {
        &self.parts.terminals
    }

    /// `timeouts`, one per step.
    pub fn timeouts(&self) -> &[bool] {
        &self.parts.timeouts
    }

    /// `next_observations`, where the file has them.
    pub fn next_observations(&self) -> Option<&Matrix> {
        self.parts.next_observations.as_ref()
    }

    /// The `infos/` arrays.
    pub fn infos(&self) -> &BTreeMap<String, Matrix> {
        &self.parts.infos
    }

    /// `infos/goal`, where present.
    pub fn goals(&self) -> Option<&Matrix> {
        self.parts.infos.get("goal")
    }

    /// The `metadata/` values.
    pub fn metadata(&self) -> &BTreeMap<String, Meta> {
        &self.parts.metadata
    }

    /// Row ranges of the episodes, in order; they cover every row exactly once.
    pub fn episodes(&self) -> &[Range<usize>] {
        &self.episodes
    }

    /// The arrays back, e.g. to edit and revalidate.
    pub fn into_parts(self) -> DatasetParts {
        self.parts
    }

    /// All key paths present, as HDF5 would name them (`infos/goal`, `metadata/algorithm`).
    pub fn keys(&self) -> Vec<String> {
        let mut keys: Vec<String> = ["observations", "actions", "rewards", "terminals", "timeouts"]
            .map(String::from)
            .to_vec();
        if self.parts.next_observations.is_some() {
            keys.push("next_observations".into());
        }
        keys.extend(self.parts.infos.keys().map(|k| format!("infos/{k}")));
        keys.extend(self.parts.metadata.keys().map(|k| format!("metadata/{k}")));
        keys.sort();
        keys
    }
}

/// Episodes end after each row with a terminal or timeout flag; a trailing unflagged run is kept.
fn episode_ranges(terminals: &[bool], timeouts: &[bool]) -> Vec<Range<usize>> {
    let mut episodes = Vec::new();
    let mut start = 0;
    for (t, (&term, &timeout)) in terminals.iter().zip(timeouts).enumerate() {
        if term || timeout {
            episodes.push(start..t + 1);
            start = t + 1;
        }
    }
    if start < terminals.len() {
        episodes.push(start..terminals.len());
    }
    episodes
}
