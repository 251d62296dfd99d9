//! Prioritized experience replay over dataset indices (Schaul et al. 2016; thesis §4.3.2;
//! reference-spec.md §5.4).
//!
//! The buffer holds only priorities: item i stands for chunk i of the pipeline's chunk view, and
//! the data itself is gathered from there. Item i is drawn with probability
//! P(i) = p_i^α / Σ_k p_k^α and carries the importance weight
//! w_i = (N·P(i))^{−β} / max_{j ∈ batch} w_j, with β annealed linearly from `beta_start` to
//! `beta_end` over `beta_anneal_steps` updates.
//!
//! # Which max normalises the weights
//!
//! The weights are divided by the **largest weight in the batch**, as the reference does, not by
//! the global bound (N·min_k P(k))^{−β}. (Schaul et al. normalise by 1/max_i w_i "for stability
//! reasons", so that weights only scale updates down, without fixing the set the max runs over.)
//! With the global bound a single item whose priority has fallen close to ε (a transition fit
//! almost exactly) makes every weight tiny, so the effective learning rate drifts with the
//! worst-fit item of the whole dataset; the batch max keeps the largest weight of every batch at
//! 1, so the step size stays that of the optimiser config. The cost is that weights of different
//! batches share no common scale. It also needs no second (min) tree.
//!
//! # Priorities
//!
//! Each update gives the sampled items a priority from the TD errors of the two Q-nets:
//! [`PriorityKind::AbsTd`] (Schaul's proportional variant, the default) uses ½(|δ₀|+|δ₁|)+ε;
//! [`PriorityKind::Reference`] the reference code's ½(δ₀²+δ₁²)+ε (squared errors, §9 item 7).
//! Items enter at the largest priority seen so far (Schaul's rule: an item whose error is not
//! known yet is drawn soon), which starts at `initial_priority`.

use std::path::Path;

use rand::RngExt;
use serde::{Deserialize, Serialize};

use super::sum_tree::SumTree;
use crate::error::{Error, Result};
use crate::fsio;
use crate::rng::Rng;

/// How a TD error becomes a priority.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PriorityKind {
    /// ½(|δ₀| + |δ₁|) + ε: Schaul's proportional priority, averaged over the two Q-nets.
    AbsTd,
    /// ½(δ₀² + δ₁²) + ε: the reference code (which uses ε = 5e-6).
    Reference,
}

/// Replay settings. Plain data; the defaults are the thesis' where it gives a value.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReplayConfig {
    /// Sample by priority (true) or uniformly with unit weights (false, plain replay).
    pub prioritized: bool,
    /// Priority exponent α in [0, 1] (thesis 0.7; reference 0.6; 0 is uniform).
    pub alpha: f64,
    /// Importance-sampling exponent β at update 0, in [0, 1] (thesis and reference: 0.3).
    pub beta_start: f64,
    /// β after `beta_anneal_steps` updates and ever after, in [0, 1] (1.0: full correction).
    pub beta_end: f64,
    /// Updates over which β grows linearly from `beta_start` to `beta_end`, at least 1. The
    /// thesis anneals "throughout training": set this to the planned number of updates. (The
    /// reference adds 0.01 per epoch, i.e. reaches 1.0 after 70 epochs: 70 × ⌊N/batch⌋.)
    pub beta_anneal_steps: u64,
    /// ε > 0 added to every priority, so that no item becomes impossible to draw (the
    /// reference's value is 5e-6).
    pub epsilon: f64,
    /// How TD errors become priorities.
    pub priority: PriorityKind,
    /// The priority of every item before its first update, > 0 (reference: 100).
    pub initial_priority: f64,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        ReplayConfig {
            prioritized: true,
            alpha: 0.7,
            beta_start: 0.3,
            beta_end: 1.0,
            beta_anneal_steps: 100_000,
            epsilon: 1e-6,
            priority: PriorityKind::AbsTd,
            initial_priority: 1.0,
        }
    }
}

impl ReplayConfig {
    /// The reference code's buffer (reference-spec.md §5.4): α 0.6, squared-error priorities
    /// with ε 5e-6, initial priority 100. Its β schedule is per epoch; give
    /// `beta_anneal_steps` = 70 × updates per epoch for the same end point.
    pub fn reference(beta_anneal_steps: u64) -> Self {
        ReplayConfig {
            alpha: 0.6,
            beta_anneal_steps,
            epsilon: 5e-6,
            priority: PriorityKind::Reference,
            initial_priority: 100.0,
            ..ReplayConfig::default()
        }
    }

    /// Checks every range (see the field docs).
    pub fn validate(&self) -> Result<()> {
        let unit = [("alpha", self.alpha), ("beta_start", self.beta_start), ("beta_end", self.beta_end)];
        if let Some((name, v)) = unit.iter().find(|(_, v)| !(0.0..=1.0).contains(v)) {
            return Err(Error::config(
                format!("replay `{name}` must be in [0, 1], got {v}"),
                "use the thesis' values: alpha 0.7, beta_start 0.3, beta_end 1.0",
            ));
        }
        if self.beta_anneal_steps == 0 {
            return Err(Error::config(
                "replay `beta_anneal_steps` must be at least 1, got 0",
                "set it to the planned number of Q updates (or beta_start = beta_end for a constant β)",
            ));
        }
        if !(self.epsilon.is_finite() && self.epsilon > 0.0) {
            return Err(Error::config(
                format!("replay `epsilon` must be finite and > 0, got {}", self.epsilon),
                "use e.g. 1e-6 (the reference: 5e-6)",
            ));
        }
        if !(self.initial_priority.is_finite() && self.initial_priority > 0.0) {
            return Err(Error::config(
                format!("replay `initial_priority` must be finite and > 0, got {}", self.initial_priority),
                "use 1.0 (the reference: 100)",
            ));
        }
        Ok(())
    }

    /// β at update `step`: linear from `beta_start` to `beta_end`, then constant.
    pub fn beta(&self, step: u64) -> f64 {
        let progress = (step as f64 / self.beta_anneal_steps as f64).min(1.0);
        self.beta_start + (self.beta_end - self.beta_start) * progress
    }
}

/// A replay buffer of priorities over items 0..len.
#[derive(Debug, Clone)]
pub struct Replay {
    config: ReplayConfig,
    len: usize,
    /// Raw priorities p_i (before the α power), for save/load and [`Replay::priority`].
    priorities: Vec<f64>,
    /// p_i^α for i < len, 0 beyond (spare capacity). Unused in uniform mode.
    tree: SumTree,
    max_priority: f64,
}

/// Start of a file written by [`Replay::save`].
const MAGIC: &[u8; 8] = b"SKRLPER1";

impl Replay {
    /// A buffer of `len` items, all at `initial_priority`.
    pub fn new(config: &ReplayConfig, len: usize) -> Result<Self> {
        config.validate()?;
        let mut replay = Replay {
            config: config.clone(),
            len: 0,
            priorities: Vec::new(),
            tree: SumTree::new(len.max(1)),
            max_priority: config.initial_priority,
        };
        replay.extend(len);
        Ok(replay)
    }

    /// Adds `count` items (indices `len()..len()+count`) at the largest priority seen so far, so
    /// that each is drawn soon after it arrives; returns their index range.
    pub fn extend(&mut self, count: usize) -> std::ops::Range<usize> {
        let start = self.len;
        let new_len = start + count;
        self.priorities.resize(new_len, self.max_priority);
        if new_len > self.tree.capacity() {
            // Double the capacity so that a stream of small extends costs O(1) amortised per item.
            let mut leaves = vec![0.0; new_len.max(2 * self.tree.capacity())];
            for (leaf, &p) in leaves.iter_mut().zip(&self.priorities) {
                *leaf = p.powf(self.config.alpha);
            }
            self.tree = SumTree::from_priorities(&leaves);
        } else {
            let leaf = self.max_priority.powf(self.config.alpha);
            for i in start..new_len {
                self.tree.set(i, leaf);
            }
        }
        self.len = new_len;
        start..new_len
    }

    /// The settings.
    pub fn config(&self) -> &ReplayConfig {
        &self.config
    }

    /// Number of items.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether the buffer has no items.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The raw priority p_i of item `i` (before the α power).
    pub fn priority(&self, i: usize) -> f64 {
        self.priorities[i]
    }

    /// The largest priority seen so far (new items enter with it).
    pub fn max_priority(&self) -> f64 {
        self.max_priority
    }

    /// P(i), the probability that one draw picks item `i` (1/N in uniform mode).
    pub fn probability(&self, i: usize) -> f64 {
        assert!(i < self.len, "Replay::probability: item {i} out of range (len {})", self.len);
        if self.config.prioritized {
            self.tree.get(i) / self.tree.total()
        } else {
            1.0 / self.len as f64
        }
    }

    /// A batch of `batch` item indices (with replacement) and their importance weights, for
    /// update `step` (which sets β). Prioritized: one stratified draw per equal segment of the
    /// priority mass, weights as in the module docs. Uniform: independent uniform draws, weights 1.
    ///
    /// # Panics
    /// If the buffer is empty.
    pub fn sample(&self, batch: usize, step: u64, rng: &mut Rng) -> (Vec<usize>, Vec<f32>) {
        assert!(self.len > 0, "Replay::sample: the buffer is empty");
        if !self.config.prioritized {
            let idx = (0..batch).map(|_| rng.random_range(0..self.len)).collect();
            return (idx, vec![1.0; batch]);
        }
        let idx = self.tree.sample_stratified(batch, rng);
        let beta = self.config.beta(step);
        let n = self.len as f64;
        let raw: Vec<f64> = idx.iter().map(|&i| (n * self.probability(i)).powf(-beta)).collect();
        let max = raw.iter().copied().fold(0.0, f64::max);
        let weights = raw.iter().map(|w| (w / max) as f32).collect();
        (idx, weights)
    }

    /// Writes new priorities for `indices` from the two nets' TD errors (`td0[k]`, `td1[k]` for
    /// `indices[k]`). A repeated index takes its last value. A no-op in uniform mode beyond the
    /// checks.
    ///
    /// Fails, changing nothing, on a length mismatch, an index out of range, or a non-finite TD
    /// error (a diverged Q-net: a NaN priority would poison every later draw).
    pub fn update(&mut self, indices: &[usize], td0: &[f32], td1: &[f32]) -> Result<()> {
        if td0.len() != indices.len() || td1.len() != indices.len() {
            return Err(Error::config(
                format!(
                    "replay update: {} indices but {} and {} TD errors",
                    indices.len(),
                    td0.len(),
                    td1.len()
                ),
                "pass the TD errors of the batch the indices were sampled for",
            ));
        }
        if let Some(&i) = indices.iter().find(|&&i| i >= self.len) {
            return Err(Error::config(
                format!("replay update: index {i} is out of range (len {})", self.len),
                "pass indices returned by Replay::sample on this buffer",
            ));
        }
        if let Some(k) = (0..indices.len()).find(|&k| !(td0[k].is_finite() && td1[k].is_finite())) {
            return Err(Error::training(
                format!("replay update: TD errors of item {} are {} and {}", indices[k], td0[k], td1[k]),
                "the Q-nets diverged: lower the learning rate or check the rewards' scale",
            ));
        }
        if !self.config.prioritized {
            return Ok(());
        }
        for (k, &i) in indices.iter().enumerate() {
            let (d0, d1) = (f64::from(td0[k]), f64::from(td1[k]));
            let p = match self.config.priority {
                PriorityKind::AbsTd => 0.5 * (d0.abs() + d1.abs()),
                PriorityKind::Reference => 0.5 * (d0 * d0 + d1 * d1),
            } + self.config.epsilon;
            self.priorities[i] = p;
            self.tree.set(i, p.powf(self.config.alpha));
            self.max_priority = self.max_priority.max(p);
        }
        Ok(())
    }

    /// Writes the priorities (and the running max) to `path`, atomically. A buffer rebuilt with
    /// [`load`](Self::load) samples exactly as this one, so a resumed run draws the same batches.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let mut bytes = Vec::with_capacity(24 + 8 * self.len);
        bytes.extend_from_slice(MAGIC);
        bytes.extend_from_slice(&(self.len as u64).to_le_bytes());
        bytes.extend_from_slice(&self.max_priority.to_le_bytes());
        for p in &self.priorities {
            bytes.extend_from_slice(&p.to_le_bytes());
        }
        fsio::write_atomic(path.as_ref(), &bytes)
    }

    /// A buffer with `config` and the priorities saved at `path`.
    pub fn load(config: &ReplayConfig, path: impl AsRef<Path>) -> Result<Self> {
        config.validate()?;
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        let corrupt = |what: &str| {
            Error::config(
                format!("{}: not a skillrl replay file ({what})", path.display()),
                "point to the replay file saved with the Q-learning checkpoint; it may be truncated",
            )
        };
        if bytes.len() < 24 || &bytes[..8] != MAGIC {
            return Err(corrupt("bad header"));
        }
        let word = |k: usize| <[u8; 8]>::try_from(&bytes[8 * k..8 * k + 8]).expect("8 bytes");
        let len = u64::from_le_bytes(word(1)) as usize;
        if bytes.len() != 24 + 8 * len {
            return Err(corrupt("length does not match the item count"));
        }
        let max_priority = f64::from_le_bytes(word(2));
        let priorities: Vec<f64> = (0..len).map(|i| f64::from_le_bytes(word(3 + i))).collect();
        if !priorities.iter().chain([&max_priority]).all(|p| p.is_finite() && *p > 0.0) {
            return Err(corrupt("a priority is not finite and positive"));
        }
        let mut leaves: Vec<f64> = priorities.iter().map(|p| p.powf(config.alpha)).collect();
        if leaves.is_empty() {
            leaves.push(0.0);
        }
        Ok(Replay {
            config: config.clone(),
            len,
            priorities,
            tree: SumTree::from_priorities(&leaves),
            max_priority,
        })
    }
}
