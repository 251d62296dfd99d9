//! Minari's HDF5 layout: `data/main_data.hdf5` inside a dataset directory (beside
//! `metadata.json`), one group `episode_<id>` per episode holding `observations` (T+1 rows: the
//! reset observation and one per step; a subgroup of keys for a Dict space), `actions`, `rewards`,
//! `terminations`, `truncations` (T rows) and an `infos/` group.
//!
//! Episodes are flattened into D4RL's per-step arrays in order of their id: `observations` are the
//! first T rows, `next_observations` rows 1..=T, `terminals` = `terminations`, `timeouts` =
//! `truncations`, and an episode that ends with neither flag gets a timeout on its last row so that
//! consecutive episodes never merge. For a Dict space `observation` is the observation;
//! `desired_goal` becomes `infos/goal` (where goal-conditioned code looks), `achieved_goal` and any
//! other keys become `infos/<key>` (first T rows). An info with T+1 rows (recorded at reset too) is
//! taken from row 1 on, so row t holds the info returned by step t.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::d4rl::{Array, Reader, fmt_shape};
use super::dataset::{Dataset, DatasetParts, Matrix};
use crate::error::Result;

/// Reads a Minari dataset: its directory (holding `data/main_data.hdf5`) or the HDF5 file itself.
pub fn load(path: &Path) -> Result<Dataset> {
    let file = Reader::open(&data_file(path))?;
    let episodes = episode_groups(&file);
    if episodes.is_empty() {
        return Err(file.err(
            "no `episode_<id>` groups at the root",
            "this is not a Minari data file; read D4RL-layout files with `skillrl::data::d4rl::load`",
        ));
    }
    let mut acc = Accumulator::default();
    for (_, group) in &episodes {
        acc.episode(&file, group)?;
    }
    let origin = file.path.clone();
    Dataset::new(acc.into_parts(), &origin)
}

/// Whether `path` is a Minari dataset: a directory, or an HDF5 file whose root holds `episode_*` groups.
pub fn looks_like_minari(path: &Path) -> bool {
    if path.is_dir() {
        return true;
    }
    Reader::open(path).is_ok_and(|f| !episode_groups(&f).is_empty())
}

/// The HDF5 file of a Minari dataset given as a directory or a file.
fn data_file(path: &Path) -> PathBuf {
    if path.is_dir() {
        path.join("data").join("main_data.hdf5")
    } else {
        path.to_path_buf()
    }
}

/// The episode groups, sorted by their `id` attribute (or the number in their name).
fn episode_groups(file: &Reader) -> Vec<(i64, String)> {
    let names = file.file.root_group().group_names().unwrap_or_default();
    let mut episodes: Vec<(i64, String)> = names
        .into_iter()
        .filter_map(|name| {
            let suffix = name.strip_prefix("episode_")?;
            let id = file
                .file
                .root_group()
                .group(&name)
                .ok()
                .and_then(|g| g.attr("id").ok())
                .and_then(|a| a.read_numeric_as::<i64>().ok())
                .and_then(|v| v.first().copied())
                .or_else(|| suffix.parse().ok())?;
            Some((id, name))
        })
        .collect();
    episodes.sort();
    episodes
}

/// The flat arrays, grown one episode at a time.
#[derive(Default)]
struct Accumulator {
    obs_cols: usize,
    act_cols: usize,
    observations: Vec<f32>,
    next_observations: Vec<f32>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    terminals: Vec<bool>,
    timeouts: Vec<bool>,
    /// `infos/<key>`: columns and values.
    infos: BTreeMap<String, (usize, Vec<f32>)>,
    episodes: usize,
}

impl Accumulator {
    fn episode(&mut self, file: &Reader, group: &str) -> Result<()> {
        let key = |k: &str| format!("{group}/{k}");
        let actions = file.numbers(&key("actions"))?;
        let steps = actions.shape.first().copied().unwrap_or(0);
        let actions = file.to_matrix(&key("actions"), actions, true)?;
        let rewards = file.column(&key("rewards"))?;
        let terminals = file.flags(&key("terminations"))?;
        let mut timeouts = file.flags(&key("truncations"))?;
        for (name, len) in [
            ("rewards", rewards.len()),
            ("terminations", terminals.len()),
            ("truncations", timeouts.len()),
        ] {
            if len != steps {
                return Err(file.err(
                    format!("key `{}` has {len} rows but `{}` has {steps}", key(name), key("actions")),
                    "the episode is truncated or was written by a broken script: regenerate or download the dataset again",
                ));
            }
        }
        if steps == 0 {
            return Err(file.err(format!("episode `{group}` has no steps"), "remove empty episodes from the dataset"));
        }
        if !terminals[steps - 1] && !timeouts[steps - 1] {
            timeouts[steps - 1] = true;
        }

        // Observations: a dataset (Box space) or a group of keys (Dict space), T+1 rows each.
        let obs_key = key("observations");
        let mut infos: Vec<(String, Matrix)> = Vec::new();
        let observation = if file.names.contains(&obs_key) {
            self.observation_rows(file, &obs_key, steps)?
        } else {
            let prefix = format!("{obs_key}/");
            let keys: Vec<&str> = file.names.iter().filter_map(|n| n.strip_prefix(&prefix)).collect();
            if !keys.contains(&"observation") {
                return Err(file.err(
                    format!("missing key `{obs_key}/observation` (the Dict observation has keys {keys:?})"),
                    "only Box observations and Dict observations with an `observation` key can be flattened",
                ));
            }
            for k in keys.iter().filter(|k| **k != "observation") {
                let m = self.observation_rows(file, &format!("{prefix}{k}"), steps)?;
                let name = if *k == "desired_goal" { "goal" } else { k };
                infos.push((name.to_string(), first_rows(&m, steps)));
            }
            self.observation_rows(file, &format!("{prefix}observation"), steps)?
        };
        let info_prefix = key("infos/");
        for name in file.names.iter().filter(|n| n.starts_with(&info_prefix)) {
            let a = file.numbers(name)?;
            let rows = a.shape.first().copied().unwrap_or(0);
            let m = file.to_matrix(name, a, true)?;
            let m = match rows {
                r if r == steps => m,
                r if r == steps + 1 => Matrix::new(m.cols(), m.as_slice()[m.cols()..].to_vec()),
                r => {
                    return Err(file.err(
                        format!("key `{name}` has {r} rows but the episode has {steps} steps"),
                        "infos need one row per step (or one more, recorded at reset)",
                    ));
                }
            };
            infos.push((name[info_prefix.len()..].to_string(), m));
        }

        // Append, checking that every episode has the same keys and dimensions.
        let first = self.episodes == 0;
        if first {
            self.obs_cols = observation.cols();
            self.act_cols = actions.cols();
        }
        for (what, have, want) in [
            ("observations", observation.cols(), self.obs_cols),
            ("actions", actions.cols(), self.act_cols),
        ] {
            if have != want {
                return Err(file.err(
                    format!("episode `{group}` has {have}-dimensional {what} but earlier episodes have {want}"),
                    "all episodes of a dataset must share one observation and action space",
                ));
            }
        }
        let cols = observation.cols();
        self.observations.extend_from_slice(&observation.as_slice()[..steps * cols]);
        self.next_observations.extend_from_slice(&observation.as_slice()[cols..]);
        self.actions.extend_from_slice(actions.as_slice());
        self.rewards.extend(rewards);
        self.terminals.extend(terminals);
        self.timeouts.extend(timeouts);
        let mut seen = 0;
        for (name, m) in infos {
            match self.infos.get_mut(&name) {
                Some((c, values)) if *c == m.cols() => values.extend_from_slice(m.as_slice()),
                None if first => {
                    self.infos.insert(name, (m.cols(), m.as_slice().to_vec()));
                }
                _ => {
                    return Err(file.err(
                        format!(
                            "episode `{group}` has info `{name}` with {} columns, unlike the earlier episodes",
                            m.cols()
                        ),
                        "all episodes of a dataset must record the same infos with the same shapes",
                    ));
                }
            }
            seen += 1;
        }
        if seen != self.infos.len() {
            return Err(file.err(
                format!(
                    "episode `{group}` lacks some of the infos of earlier episodes ({:?})",
                    self.infos.keys().collect::<Vec<_>>()
                ),
                "all episodes of a dataset must record the same infos",
            ));
        }
        self.episodes += 1;
        Ok(())
    }

    /// An observation array of T+1 rows.
    fn observation_rows(&self, file: &Reader, key: &str, steps: usize) -> Result<Matrix> {
        let a: Array = file.numbers(key)?;
        let shape = a.shape.clone();
        let m = file.to_matrix(key, a, true)?;
        if m.rows() != steps + 1 {
            return Err(file.err(
                format!("key `{key}` has shape {} but the episode has {steps} steps, so {} observation rows", fmt_shape(&shape), steps + 1),
                "Minari stores T+1 observations per episode (the reset observation and one per step); the file is truncated or not Minari-format",
            ));
        }
        Ok(m)
    }

    fn into_parts(self) -> DatasetParts {
        DatasetParts {
            observations: Some(Matrix::new(self.obs_cols, self.observations)),
            actions: Some(Matrix::new(self.act_cols, self.actions)),
            rewards: self.rewards,
            terminals: self.terminals,
            timeouts: self.timeouts,
            next_observations: Some(Matrix::new(self.obs_cols, self.next_observations)),
            infos: self
                .infos
                .into_iter()
                .map(|(k, (cols, values))| (k, Matrix::new(cols, values)))
                .collect(),
            metadata: BTreeMap::new(),
        }
    }
}

/// The first `rows` rows of `m`.
fn first_rows(m: &Matrix, rows: usize) -> Matrix {
    Matrix::new(m.cols(), m.as_slice()[..rows * m.cols()].to_vec())
}
