//! H-step windows ("chunks") over a [`Dataset`], as index views: a chunk is a start row plus a few
//! precomputed scalars, and every state or action slice it hands out borrows the dataset's arrays.
//!
//! # Why H+1 states
//!
//! A skill of horizon H takes H actions a_t..a_{t+H−1}. Its outcome is the state those actions lead
//! to, s_{t+H}. The reference code cuts windows of H states s_t..s_{t+H−1}. It then uses s_{t+H−1} as
//! the skill's "next state", for the state decoder and for Q-learning alike. That is off by one: the
//! skill's effective length becomes H−1 transitions, and the reward r_{t+H−1} is counted twice, once
//! in this chunk and once in the chunk starting at s_{t+H−1} (reference-spec §1.2, §9 item 4). Here
//! a window holds H actions and **H+1 states s_t..s_{t+H}**, and [`Chunks::outcome_state`] is
//! s_{t+H}, so the Q-learning transition is (s_t, z, R, s_{t+H}) with
//! R = Σ_{k=0}^{H−1} γ^k r_{t+k} and the bootstrap discounted by γ^H ([`Chunks::discount`]).
//!
//! # Which windows
//!
//! For every episode of [`Dataset::episodes`] (rows `start..end`), windows start at
//! t = start, start+stride, ... while t+H ≤ end−1, so that all H+1 state rows lie inside the
//! episode. A window never crosses an episode boundary. An episode of L rows gives
//! ⌊(L−1−H)/stride⌋+1 such windows when L−1 ≥ H, and none otherwise. The action and reward of the
//! episode's last row are never used by these windows, because that row's successor is not in the
//! data.
//!
//! # Done and terminal windows
//!
//! Episodes end after every `terminals` or `timeouts` row, so a flag can only sit on an episode's
//! last row e = end−1. In D4RL, `terminals[e]` means that taking a_e in s_e ended the MDP. s_e
//! itself is an ordinary state in which the agent still acts. A window of H+1 states ends at row
//! t+H ≤ e, so its actions stop at row e−1 and never hit the terminal transition. **Such windows
//! are never done**: they bootstrap from s_{t+H}, including the one whose last state is s_e.
//!
//! To keep the terminal transition itself (the only place where a terminal's reward is seen),
//! [`ChunkSpec::terminal_windows`] (on by default) adds, for every episode that ends in a true
//! terminal at row e and has at least H rows, one extra window with start t = e−H+1. Its H
//! actions end at the terminal row, and it is **done** ([`Chunks::done`]): the Q target is R
//! alone. Its outcome s_{t+H} is not in the data. As a stand-in, [`Chunks::outcome_state`]
//! (and `state(i, H)`, and [`Chunks::gather`]) repeats s_e, the terminal row's observation.
//! The stand-in must be masked wherever an outcome is used (the Q bootstrap, a state decoder's
//! target). This extra window is not aligned to the stride. Timeouts and a trailing unflagged run
//! never produce done windows. Maze2d, the first user, has no terminals, so every chunk
//! bootstraps there.
//!
//! # Goals
//!
//! [`GoalSource::Infos`] reads `infos/goal` at the window's first row (the behaviour policy's
//! waypoint, as the reference's LDGC does). [`GoalSource::Hindsight`] relabels each chunk with the
//! first `goal_dims` observation columns (the xy position in maze2d/antmaze) of a state the episode
//! reaches at or after s_{t+H}. This is a goal the chunk's own trajectory actually attains.
//! [`HindsightGoal::Future`] draws that state uniformly from rows t+H..=e with a seeded generator.
//! [`HindsightGoal::Final`] always takes the episode's final state s_e. Hindsight goals are drawn
//! once, at construction, and stored (`goal_dims` floats per chunk).
//!
//! # Splits
//!
//! The reference picks its test set per chunk, so overlapping windows of one trajectory land on
//! both sides of the split (§1.3). [`Chunks::split`] assigns whole episodes to one side instead.

use std::fmt;
use std::ops::Range;

use rand::RngExt;
use rand::seq::SliceRandom;

use crate::data::dataset::{Dataset, Matrix};
use crate::error::{Error, Result};
use crate::rng;

/// Where a chunk's goal comes from (goal-conditioned models such as LDGC).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum GoalSource {
    /// No goal: [`Chunks::goal`] is `None`.
    #[default]
    None,
    /// The dataset's `infos/goal` row at the window's first row t.
    Infos,
    /// A state the same episode reaches at or after s_{t+H}. Its first [`ChunkSpec::goal_dims`]
    /// observation columns become the goal.
    Hindsight(HindsightGoal),
}

/// Which later state of the episode a hindsight goal is taken from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HindsightGoal {
    /// A row drawn uniformly from t+H..=e (e = the episode's last row), with [`ChunkSpec::seed`].
    /// For a terminal window, where t+H is past the data, it is row e.
    Future,
    /// The episode's last row e (deterministic).
    Final,
}

/// How to cut a [`Dataset`] into chunks. This is plain data: set the fields, then call
/// [`Chunks::new`], which validates them.
#[derive(Debug, Clone, PartialEq)]
pub struct ChunkSpec {
    /// H: actions per chunk. A chunk holds H+1 states. At least 1.
    pub horizon: usize,
    /// Rows between consecutive window starts within an episode. At least 1.
    pub stride: usize,
    /// Where goals come from.
    pub goal: GoalSource,
    /// Observation columns taken as a hindsight goal (2: the xy position). Used only by
    /// [`GoalSource::Hindsight`]. At least 1 and at most the observation dimension.
    pub goal_dims: usize,
    /// γ for the in-chunk reward sum R = Σ_{k<H} γ^k r_{t+k}, in (0, 1]. Set it to the Q-learning
    /// discount so that R + γ^H·V(s_{t+H}) telescopes.
    pub gamma: f64,
    /// Add the done window that ends at each true terminal (see the module docs).
    pub terminal_windows: bool,
    /// Seed for [`HindsightGoal::Future`] draws.
    pub seed: u64,
}

impl ChunkSpec {
    /// Horizon `horizon` with stride 1, no goal, `goal_dims` 2, γ = 0.995 (the reference's
    /// maze/antmaze Q discount), terminal windows on, and seed 0.
    pub fn new(horizon: usize) -> Self {
        ChunkSpec {
            horizon,
            stride: 1,
            goal: GoalSource::None,
            goal_dims: 2,
            gamma: 0.995,
            terminal_windows: true,
            seed: 0,
        }
    }

    /// Checks the dataset-independent ranges: horizon ≥ 1, stride ≥ 1, goal_dims ≥ 1,
    /// γ ∈ (0, 1].
    pub fn validate(&self) -> Result<()> {
        if self.horizon == 0 {
            return Err(Error::config(
                "chunk horizon must be at least 1, got 0",
                "set the horizon (H, actions per skill) to a positive number, e.g. 30 for maze2d/antmaze",
            ));
        }
        if self.stride == 0 {
            return Err(Error::config(
                "chunk stride must be at least 1, got 0",
                "set the stride to 1 (every window start) or more",
            ));
        }
        if self.goal_dims == 0 {
            return Err(Error::config(
                "goal_dims must be at least 1, got 0",
                "set goal_dims to the number of leading observation columns that make a goal (2 for an xy position)",
            ));
        }
        if !(self.gamma > 0.0 && self.gamma <= 1.0) {
            return Err(Error::config(
                format!("chunk gamma must be in (0, 1], got {}", self.gamma),
                "use the Q-learning discount, e.g. 0.995, or 1 for an undiscounted reward sum",
            ));
        }
        Ok(())
    }
}

/// Where [`Chunks::goal`] reads from.
#[derive(Clone)]
enum Goals<'a> {
    None,
    Infos(&'a Matrix),
    Stored { dims: usize, data: Vec<f32> },
}

/// The chunks of a [`Dataset`]: start rows plus per-chunk reward sums, done flags and (hindsight)
/// goals. Chunks are ordered by episode, then by start row, so start rows ascend.
#[derive(Clone)]
pub struct Chunks<'a> {
    data: &'a Dataset,
    horizon: usize,
    stride: usize,
    gamma: f64,
    starts: Vec<u32>,
    rewards: Vec<f32>,
    dones: Vec<bool>,
    /// Per dataset episode, the range of its chunk indices (empty for too-short episodes).
    episode_chunks: Vec<Range<usize>>,
    goals: Goals<'a>,
}

impl fmt::Debug for Chunks<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Chunks")
            .field("len", &self.len())
            .field("horizon", &self.horizon)
            .field("stride", &self.stride)
            .field("gamma", &self.gamma)
            .field("episodes", &self.episode_chunks.len())
            .field("goal_dim", &self.goal_dim())
            .finish()
    }
}

impl<'a> Chunks<'a> {
    /// Cuts `data` into chunks as `spec` says. Fails on an invalid spec, on
    /// [`GoalSource::Infos`] without `infos/goal`, on `goal_dims` above the observation
    /// dimension, and when no episode is long enough for a single chunk.
    pub fn new(data: &'a Dataset, spec: &ChunkSpec) -> Result<Self> {
        spec.validate()?;
        let h = spec.horizon;
        if u32::try_from(data.rows()).is_err() {
            return Err(Error::config(
                format!(
                    "the dataset has {} rows, more than chunk indices support ({})",
                    data.rows(),
                    u32::MAX
                ),
                "split the dataset into smaller files",
            ));
        }
        let infos_goal = match spec.goal {
            GoalSource::Infos => Some(data.goals().ok_or_else(|| {
                Error::config(
                    "goals from infos need the dataset key `infos/goal`, which this dataset lacks",
                    "use --goal hindsight (goals relabelled from states the episode reaches later), or a dataset that records `infos/goal`",
                )
            })?),
            _ => None,
        };
        if matches!(spec.goal, GoalSource::Hindsight(_)) && spec.goal_dims > data.obs_dim() {
            return Err(Error::config(
                format!(
                    "goal_dims = {} exceeds the observation dimension {}",
                    spec.goal_dims,
                    data.obs_dim()
                ),
                "set goal_dims to at most the observation dimension (2 for the xy position in maze2d/antmaze)",
            ));
        }

        let terminals = data.terminals();
        let mut starts = Vec::new();
        let mut dones = Vec::new();
        let mut episode_chunks = Vec::with_capacity(data.episodes().len());
        for ep in data.episodes() {
            let first = starts.len();
            let mut t = ep.start;
            while t + h < ep.end {
                starts.push(t as u32);
                dones.push(false);
                t += spec.stride;
            }
            let last = ep.end - 1;
            if spec.terminal_windows && terminals[last] && ep.len() >= h {
                starts.push((last + 1 - h) as u32);
                dones.push(true);
            }
            episode_chunks.push(first..starts.len());
        }
        if starts.is_empty() {
            let longest = data.episodes().iter().map(|ep| ep.len()).max().unwrap_or(0);
            let fix = if longest >= 2 {
                format!("use a smaller horizon (at most {} fits the longest episode)", longest - 1)
            } else {
                "every episode has a single row: check the dataset's `terminals` and `timeouts` flags".to_string()
            };
            return Err(Error::config(
                format!(
                    "no chunk of horizon {h} fits: all {} episodes are shorter than the H+1 = {} states a chunk needs (the longest has {longest} rows)",
                    data.episodes().len(),
                    h + 1
                ),
                fix,
            ));
        }

        let powers: Vec<f64> = std::iter::successors(Some(1.0f64), |p| Some(p * spec.gamma)).take(h).collect();
        let r = data.rewards();
        let rewards = starts
            .iter()
            .map(|&t| {
                let t = t as usize;
                r[t..t + h].iter().zip(&powers).map(|(&r, &p)| f64::from(r) * p).sum::<f64>() as f32
            })
            .collect();

        let goals = match spec.goal {
            GoalSource::None => Goals::None,
            GoalSource::Infos => Goals::Infos(infos_goal.expect("checked above")),
            GoalSource::Hindsight(mode) => {
                let dims = spec.goal_dims;
                let obs = data.observations();
                let mut rng = rng::seeded(spec.seed);
                let mut goals = Vec::with_capacity(starts.len() * dims);
                for (ep, chunks) in data.episodes().iter().zip(&episode_chunks) {
                    let last = ep.end - 1;
                    for &t in &starts[chunks.clone()] {
                        let from = t as usize + h;
                        let row = match mode {
                            HindsightGoal::Future if from <= last => rng.random_range(from..=last),
                            _ => last,
                        };
                        goals.extend_from_slice(&obs.row(row)[..dims]);
                    }
                }
                Goals::Stored { dims, data: goals }
            }
        };

        Ok(Chunks {
            data,
            horizon: h,
            stride: spec.stride,
            gamma: spec.gamma,
            starts,
            rewards,
            dones,
            episode_chunks,
            goals,
        })
    }

    /// Number of chunks.
    pub fn len(&self) -> usize {
        self.starts.len()
    }

    /// Whether there are no chunks (never true for a successfully built `Chunks`).
    pub fn is_empty(&self) -> bool {
        self.starts.is_empty()
    }

    /// H: actions per chunk (a chunk has H+1 states).
    pub fn horizon(&self) -> usize {
        self.horizon
    }

    /// The stride between window starts.
    pub fn stride(&self) -> usize {
        self.stride
    }

    /// γ of the in-chunk reward sums.
    pub fn gamma(&self) -> f64 {
        self.gamma
    }

    /// γ^H, the discount of the bootstrap term: the target is R + γ^H·(1 − done)·V(s_{t+H}).
    pub fn discount(&self) -> f64 {
        self.gamma.powi(self.horizon as i32)
    }

    /// The dataset the chunks index.
    pub fn dataset(&self) -> &'a Dataset {
        self.data
    }

    /// Observation dimension.
    pub fn obs_dim(&self) -> usize {
        self.data.obs_dim()
    }

    /// Action dimension.
    pub fn act_dim(&self) -> usize {
        self.data.act_dim()
    }

    /// Floats per goal: 0 without goals, the `infos/goal` width, or `goal_dims` for hindsight.
    pub fn goal_dim(&self) -> usize {
        match &self.goals {
            Goals::None => 0,
            Goals::Infos(m) => m.cols(),
            Goals::Stored { dims, .. } => *dims,
        }
    }

    /// The dataset row t where chunk `i` starts.
    pub fn start(&self, i: usize) -> usize {
        self.starts[i] as usize
    }

    /// The index (into [`Dataset::episodes`]) of chunk `i`'s episode.
    pub fn episode(&self, i: usize) -> usize {
        assert!(i < self.len(), "chunk {i} out of range ({} chunks)", self.len());
        self.episode_chunks.partition_point(|r| r.end <= i)
    }

    /// The chunk indices of dataset episode `episode` (empty when it is too short).
    pub fn episode_chunks(&self, episode: usize) -> Range<usize> {
        self.episode_chunks[episode].clone()
    }

    /// The dataset row of state `k` of chunk `i`. This is t+k, except for the outcome of a done
    /// chunk, which repeats its last row t+H−1.
    fn state_row(&self, i: usize, k: usize) -> usize {
        assert!(k <= self.horizon, "state {k} out of range: a chunk has states 0..={}", self.horizon);
        let t = self.start(i);
        if k == self.horizon && self.dones[i] { t + k - 1 } else { t + k }
    }

    /// State s_{t+k} of chunk `i`, for k in 0..=H. For a done chunk, k = H gives the stand-in
    /// s_{t+H−1} (see the module docs).
    pub fn state(&self, i: usize, k: usize) -> &'a [f32] {
        self.data.observations().row(self.state_row(i, k))
    }

    /// The H+1 states of chunk `i`, s_t..=s_{t+H}, as in [`Chunks::state`].
    pub fn states(&self, i: usize) -> impl Iterator<Item = &'a [f32]> {
        let obs = self.data.observations();
        let (t, h, done) = (self.start(i), self.horizon, self.dones[i]);
        (0..=h).map(move |k| obs.row(if k == h && done { t + k - 1 } else { t + k }))
    }

    /// s_t, the chunk's first state.
    pub fn first_state(&self, i: usize) -> &'a [f32] {
        self.state(i, 0)
    }

    /// s_{t+H}, the state the chunk's actions lead to. It is a stand-in when [`Chunks::done`].
    pub fn outcome_state(&self, i: usize) -> &'a [f32] {
        self.state(i, self.horizon)
    }

    /// Action a_{t+k} of chunk `i`, for k in 0..H.
    pub fn action(&self, i: usize, k: usize) -> &'a [f32] {
        assert!(k < self.horizon, "action {k} out of range: a chunk has actions 0..{}", self.horizon);
        self.data.actions().row(self.start(i) + k)
    }

    /// The H actions of chunk `i`, a_t..a_{t+H−1}, row-major (H × act_dim) in one slice.
    pub fn actions(&self, i: usize) -> &'a [f32] {
        let (t, a) = (self.start(i), self.act_dim());
        &self.data.actions().as_slice()[t * a..(t + self.horizon) * a]
    }

    /// The H per-step rewards r_t..r_{t+H−1} of chunk `i`.
    pub fn step_rewards(&self, i: usize) -> &'a [f32] {
        let t = self.start(i);
        &self.data.rewards()[t..t + self.horizon]
    }

    /// R = Σ_{k=0}^{H−1} γ^k r_{t+k} (computed in f64).
    pub fn reward(&self, i: usize) -> f32 {
        self.rewards[i]
    }

    /// Whether the chunk's last action ended the episode with a true terminal: then the Q target
    /// does not bootstrap, and the outcome state is a stand-in.
    pub fn done(&self, i: usize) -> bool {
        self.dones[i]
    }

    /// Chunk `i`'s goal: `infos/goal` at row t, or its hindsight goal; `None` without goals.
    pub fn goal(&self, i: usize) -> Option<&[f32]> {
        match &self.goals {
            Goals::None => None,
            Goals::Infos(m) => Some(m.row(self.start(i))),
            Goals::Stored { dims, data } => Some(&data[i * dims..(i + 1) * dims]),
        }
    }

    /// Copies chunks `idx` (in that order, repeats allowed) into `out`'s contiguous row-major
    /// buffers, reusing their allocations. Panics if an index is out of range.
    pub fn gather(&self, idx: &[usize], out: &mut ChunkBatch) {
        let (h, od, ad, gd) = (self.horizon, self.obs_dim(), self.act_dim(), self.goal_dim());
        let b = idx.len();
        out.size = b;
        out.horizon = h;
        out.obs_dim = od;
        out.act_dim = ad;
        out.goal_dim = gd;
        out.states.clear();
        out.actions.clear();
        out.rewards.clear();
        out.dones.clear();
        out.goals.clear();
        out.states.reserve(b * (h + 1) * od);
        out.actions.reserve(b * h * ad);
        out.rewards.reserve(b);
        out.dones.reserve(b);
        out.goals.reserve(b * gd);
        let obs = self.data.observations().as_slice();
        for &i in idx {
            let t = self.start(i);
            if self.dones[i] {
                out.states.extend_from_slice(&obs[t * od..(t + h) * od]);
                out.states.extend_from_slice(&obs[(t + h - 1) * od..(t + h) * od]);
            } else {
                out.states.extend_from_slice(&obs[t * od..(t + h + 1) * od]);
            }
            out.actions.extend_from_slice(self.actions(i));
            out.rewards.push(self.rewards[i]);
            out.dones.push(if self.dones[i] { 1.0 } else { 0.0 });
            if let Some(g) = self.goal(i) {
                out.goals.extend_from_slice(g);
            }
        }
    }

    /// Assigns whole episodes to a training and a validation side. Returns their episode indices
    /// (into [`Dataset::episodes`]), ascending. Only episodes with at least one chunk take part.
    ///
    /// Episodes are shuffled with `seed`. Each is then added to the validation side if that
    /// brings its chunk count closer to `val_fraction` of all chunks. With at least two episodes
    /// and `val_fraction > 0`, each side gets at least one episode. With a single episode,
    /// everything is training. Fails unless 0 ≤ `val_fraction` < 1.
    pub fn split_episodes(&self, val_fraction: f64, seed: u64) -> Result<(Vec<usize>, Vec<usize>)> {
        if !(0.0..1.0).contains(&val_fraction) {
            return Err(Error::config(
                format!("validation fraction must be in [0, 1), got {val_fraction}"),
                "use e.g. 0.1 to hold out a tenth of the episodes, or 0 for no validation set",
            ));
        }
        let count = |ep: usize| self.episode_chunks[ep].len();
        let mut order: Vec<usize> = (0..self.episode_chunks.len()).filter(|&ep| count(ep) > 0).collect();
        order.shuffle(&mut rng::seeded(seed));
        let target = val_fraction * self.len() as f64;
        let mut is_val = vec![false; self.episode_chunks.len()];
        let (mut n_val, mut val_eps) = (0usize, 0usize);
        for &ep in &order {
            let c = count(ep);
            if n_val as f64 + c as f64 / 2.0 <= target {
                is_val[ep] = true;
                n_val += c;
                val_eps += 1;
            }
        }
        if val_eps == 0 && order.len() >= 2 && val_fraction > 0.0 {
            let smallest = *order.iter().min_by_key(|&&ep| count(ep)).expect("two or more episodes");
            is_val[smallest] = true;
        } else if val_eps > 0 && val_eps == order.len() {
            let largest = *order.iter().max_by_key(|&&ep| count(ep)).expect("at least one episode");
            is_val[largest] = false;
        }
        let (mut train, mut val) = (Vec::new(), Vec::new());
        for ep in (0..self.episode_chunks.len()).filter(|&ep| count(ep) > 0) {
            if is_val[ep] { val.push(ep) } else { train.push(ep) }
        }
        Ok((train, val))
    }

    /// Training and validation chunk indices, ascending, from [`Chunks::split_episodes`]. Every
    /// chunk of an episode falls on the same side, so overlapping windows never leak across the
    /// split. Together the two lists cover `0..len()` exactly once.
    pub fn split(&self, val_fraction: f64, seed: u64) -> Result<(Vec<usize>, Vec<usize>)> {
        let (train, val) = self.split_episodes(val_fraction, seed)?;
        let chunks = |eps: Vec<usize>| eps.into_iter().flat_map(|ep| self.episode_chunks(ep)).collect();
        Ok((chunks(train), chunks(val)))
    }
}

/// A batch of chunks in contiguous row-major buffers, filled by [`Chunks::gather`]. Keep one
/// around and refill it: the buffers keep their allocations.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ChunkBatch {
    /// B: chunks in the batch.
    pub size: usize,
    /// H: actions per chunk.
    pub horizon: usize,
    /// Observation dimension.
    pub obs_dim: usize,
    /// Action dimension.
    pub act_dim: usize,
    /// Floats per goal (0 without goals).
    pub goal_dim: usize,
    /// B × (H+1) × obs_dim: s_t..=s_{t+H} per chunk (a done chunk's last state is a stand-in).
    pub states: Vec<f32>,
    /// B × H × act_dim: a_t..a_{t+H−1} per chunk.
    pub actions: Vec<f32>,
    /// B: the discounted in-chunk reward sums R.
    pub rewards: Vec<f32>,
    /// B: 1.0 where the chunk is done (no bootstrap), else 0.0.
    pub dones: Vec<f32>,
    /// B × goal_dim (empty without goals).
    pub goals: Vec<f32>,
}
