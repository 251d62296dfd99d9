//! One LDCQ learner update (thesis Alg. 3 lines 10–12; reference-spec.md §5.2–5.3): clipped
//! double Q-learning over latent support sets, with Polyak target nets and per-sample
//! importance weights.
//!
//! The learner owns two online Q-nets, their Polyak averages (the target nets, an [`Ema`] with
//! decay 1 − τ) and one optimiser per net. It does not own the replay buffer or the latent prior:
//! the pipeline samples indices and weights from a [`Replay`](super::Replay), gathers a
//! [`QBatch`] (support sets drawn from the diffusion prior at the next states, or a stored bank),
//! calls [`QLearner::update`] and writes the returned TD errors back as priorities.
//!
//! # The loss
//!
//! Net j minimises mean_i w_i·(Q_j(s_i, z_i) − y_ij)², with y from [`support_targets`]
//! computed from the target nets without gradients. The weights multiply **per sample**: the
//! reference multiplies a `(B, 1)` TD² by `(B,)` weights, which broadcasts to `(B, B)` and
//! reduces to mean(w)·mean(δ²), so its importance weighting only rescales the loss
//! (reference-spec.md §5.4, §9 item 7).
//!
//! # The conservative term (off by default; not in the thesis)
//!
//! With α = [`QLearnerConfig::conservative`] > 0, net j's loss also has
//! α·mean_i w_i·(log Σ_k exp Q_j(s_i, ẑ_ik) − Q_j(s_i, z_i)), the CQL(H) regulariser of Kumar et
//! al. (2020) with the prior's proposals ẑ_ik ~ p(z | s_i) at the transition's own state in place
//! of CQL's uniform actions. It lowers Q on the latents the prior proposes at s_i, the largest the
//! most, and raises it on the latent the data took there. Why: on maze2d-large the prior proposes,
//! at a state by a wall, latents that push into that wall (they move freely one cell away), and Q
//! rates them as it would there; the policy's argmax then picks them and the agent stalls
//! (issue 5). The TD loss alone never corrects Q on a latent no transition took.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::network::{HostQNet, QNet, QNetConfig};
use super::replay::ReplayConfig;
use super::target::{SupportTargets, TargetRule, first_argmax, support_targets};
use crate::error::{Error, Result};
use crate::fsio;
use crate::nn::{self, Device, Ema, Module, OptimConfig, Optimizer, Tensor};
use crate::rng;

/// Everything the Q-learning stage needs to build its learner and its replay buffer. Plain data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct QLearnerConfig {
    /// The Q-network architecture (both nets).
    pub net: QNetConfig,
    /// Optimiser of each net. Default: the reference's Adam, lr 1e-3, global-norm clip 1.0
    /// (the thesis gives neither).
    pub optim: OptimConfig,
    /// Polyak rate τ in (0, 1]: after every update θ_targ ← τ·θ + (1 − τ)·θ_targ (reference:
    /// 0.005, which its code calls "tau = 0.995").
    pub polyak_tau: f64,
    /// How the support set's scores become a target.
    pub target_rule: TargetRule,
    /// The replay buffer the pipeline samples batches from.
    pub replay: ReplayConfig,
    /// Weight α ≥ 0 of the conservative term (module docs); 0, the thesis and the reference,
    /// turns it off. When on, batches carry support sets at their own states.
    pub conservative: f64,
}

impl Default for QLearnerConfig {
    fn default() -> Self {
        QLearnerConfig {
            net: QNetConfig::default(),
            optim: OptimConfig {
                grad_clip_norm: Some(1.0),
                ..OptimConfig::adam(1e-3)
            },
            polyak_tau: 0.005,
            target_rule: TargetRule::MaxMin,
            replay: ReplayConfig::default(),
            conservative: 0.0,
        }
    }
}

impl QLearnerConfig {
    /// Checks every part.
    pub fn validate(&self) -> Result<()> {
        self.net.validate()?;
        self.optim.validate()?;
        self.replay.validate()?;
        if !(self.polyak_tau > 0.0 && self.polyak_tau <= 1.0) {
            return Err(Error::config(
                format!("Q-learning `polyak_tau` must be in (0, 1], got {}", self.polyak_tau),
                "use 0.005 (the reference; 1 copies the online nets every update)",
            ));
        }
        if !(self.conservative.is_finite() && self.conservative >= 0.0) {
            return Err(Error::config(
                format!("Q-learning `conservative` must be a finite α ≥ 0, got {}", self.conservative),
                "use 0 (off, the thesis) or a weight such as 1",
            ));
        }
        Ok(())
    }
}

/// One batch of LDCQ transitions (s, z, R, γ_eff, done, s', support(s')), as flat row-major
/// host arrays: what a chunk view gathers cheaply. B is `rewards.len()`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct QBatch {
    /// S, features per state.
    pub state_dim: usize,
    /// Z, features per latent.
    pub z_dim: usize,
    /// n, latents in each next state's support set (at least 1).
    pub n_support: usize,
    /// s_t, `[B, S]`.
    pub states: Vec<f32>,
    /// The skill latent z of each transition, `[B, Z]`.
    pub latents: Vec<f32>,
    /// R = Σ_{k<H} γ^k r_{t+k}, the chunk's discounted in-chunk reward, `[B]`.
    pub rewards: Vec<f32>,
    /// γ_eff, the bootstrap discount (γ^H for a full window), `[B]`.
    pub discounts: Vec<f32>,
    /// Whether the chunk ended the episode (no bootstrap), `[B]`.
    pub dones: Vec<bool>,
    /// s_{t+H}, `[B, S]` (any finite stand-in where done).
    pub next_states: Vec<f32>,
    /// Candidate latents at each next state, `[B, n, Z]`.
    pub support: Vec<f32>,
    /// Candidate latents at each transition's own state s_t, `[B, n, Z]`, for the conservative
    /// term; empty when it is off.
    pub start_support: Vec<f32>,
}

impl QBatch {
    /// B, the number of transitions.
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    /// Whether the batch has no transitions.
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// Checks that every array has the length its dims say and that the batch is not empty.
    pub fn validate(&self) -> Result<()> {
        let b = self.len();
        if b == 0 || self.state_dim == 0 || self.z_dim == 0 || self.n_support == 0 {
            return Err(Error::config(
                format!(
                    "Q batch has B = {b}, state_dim = {}, z_dim = {}, n_support = {}; all must be at least 1",
                    self.state_dim, self.z_dim, self.n_support
                ),
                "gather at least one transition with its state, latent and support set",
            ));
        }
        // `start_support` is optional: empty, or one set per transition.
        let start_support = if self.start_support.is_empty() {
            0
        } else {
            b * self.n_support * self.z_dim
        };
        let lengths = [
            ("states", self.states.len(), b * self.state_dim),
            ("latents", self.latents.len(), b * self.z_dim),
            ("discounts", self.discounts.len(), b),
            ("dones", self.dones.len(), b),
            ("next_states", self.next_states.len(), b * self.state_dim),
            ("support", self.support.len(), b * self.n_support * self.z_dim),
            ("start_support", self.start_support.len(), start_support),
        ];
        if let Some((name, got, want)) = lengths.iter().find(|(_, got, want)| got != want) {
            return Err(Error::config(
                format!("Q batch `{name}` has {got} values, expected {want} (B = {b})"),
                "gather every array of the batch for the same B transitions",
            ));
        }
        Ok(())
    }
}

/// What one [`QLearner::update`] did. TD errors are δ = Q_j(s, z) − y_j, before the update.
#[derive(Debug, Clone, PartialEq)]
pub struct QUpdate {
    /// Weighted loss of net 0.
    pub loss0: f64,
    /// Weighted loss of net 1.
    pub loss1: f64,
    /// Per-sample TD errors of net 0 (for the replay priorities).
    pub td0: Vec<f32>,
    /// Per-sample TD errors of net 1.
    pub td1: Vec<f32>,
    /// Global gradient norm of net 0 before clipping.
    pub grad_norm0: f64,
    /// Global gradient norm of net 1 before clipping.
    pub grad_norm1: f64,
    /// Mean of Q_j(s_i, z_i) over the batch and both nets, before the update.
    pub q_mean: f64,
    /// Mean target over the batch and both nets.
    pub target_mean: f64,
    /// The conservative term before α, mean_i w_i·(log Σ_k exp Q_j(s_i, ẑ_ik) − Q_j(s_i, z_i)),
    /// averaged over both nets; 0 when it is off.
    pub conservative: f64,
}

/// One online net, its target, its optimiser.
#[derive(Debug)]
struct Critic {
    online: QNet,
    target: Ema<QNet>,
    optim: Optimizer,
}

/// The two online Q-nets, their Polyak targets and optimisers.
#[derive(Debug)]
pub struct QLearner {
    config: QLearnerConfig,
    device: Device,
    /// Always two, net j at index j. A Vec so that an update can move the nets through their
    /// optimisers (which take the module by value) and put them back.
    critics: Vec<Critic>,
    updates: u64,
    /// The online nets frozen on the host, once [`into_inference`](Self::into_inference) has
    /// fixed them, where the device is flex.
    frozen: Option<[HostQNet; 2]>,
}

/// File names inside a learner directory ([`QLearner::save`]).
pub mod files {
    /// Update count and dimensions; written last.
    pub const STATE: &str = "learner.json";

    /// Online weights of net `j`.
    pub fn online(j: usize) -> String {
        format!("q{j}.safetensors")
    }

    /// Target weights of net `j`.
    pub fn target(j: usize) -> String {
        format!("q{j}_target.safetensors")
    }

    /// Optimiser state of net `j`.
    pub fn optim(j: usize) -> String {
        format!("q{j}.optim")
    }
}

/// What [`files::STATE`] holds.
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct LearnerState {
    updates: u64,
    state_dim: usize,
    z_dim: usize,
}

impl QLearner {
    /// A fresh learner for `state_dim`-dimensional states and `z_dim`-dimensional latents.
    /// Net j's weights are a function of `seed` and j; each target starts as a copy of its net.
    pub fn new(config: &QLearnerConfig, state_dim: usize, z_dim: usize, seed: u64, device: &Device) -> Result<Self> {
        config.validate()?;
        let critics = (0..2u64)
            .map(|j| {
                let online = QNet::new(&config.net, state_dim, z_dim, rng::derive(seed, j), device)?;
                Ok(Critic {
                    target: Ema::new(&online, 1.0 - config.polyak_tau)?,
                    online,
                    optim: Optimizer::new(config.optim.clone())?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(QLearner {
            config: config.clone(),
            device: device.clone(),
            critics,
            updates: 0,
            frozen: None,
        })
    }

    /// The settings.
    pub fn config(&self) -> &QLearnerConfig {
        &self.config
    }

    /// Updates taken so far.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// Online net `j` (0 or 1).
    pub fn online(&self, j: usize) -> &QNet {
        &self.critics[j].online
    }

    /// Target net `j` (0 or 1).
    pub fn target(&self, j: usize) -> &QNet {
        self.critics[j].target.module()
    }

    /// The learning rate the next update will use.
    pub fn lr(&self) -> f64 {
        self.critics[0].optim.lr()
    }

    fn check_dims(&self, batch: &QBatch) -> Result<()> {
        batch.validate()?;
        let net = self.online(0);
        if batch.state_dim != net.state_dim() || batch.z_dim != net.z_dim() {
            return Err(Error::config(
                format!(
                    "Q batch has state_dim {} and z_dim {}, but the Q-nets were built for {} and {}",
                    batch.state_dim,
                    batch.z_dim,
                    net.state_dim(),
                    net.z_dim()
                ),
                "build the learner with the dataset's state size and the skill model's z_dim",
            ));
        }
        Ok(())
    }

    /// The TD targets of `batch` under the configured rule, from the target nets (no gradients),
    /// with the support index each bootstrap used.
    pub fn targets(&self, batch: &QBatch) -> Result<SupportTargets> {
        self.check_dims(batch)?;
        let n = batch.n_support;
        let (q0, q1) = if nn::flex::runs_on_flex(&self.device) {
            let score = |j: usize| HostQNet::new(self.target(j)).forward_support(&batch.next_states, &batch.support);
            (score(0), score(1))
        } else {
            // Off autodiff: the support sets are most of an update's work and need no graph
            // (`Module::valid` copies handles, not weights).
            let device = self.device.clone().without_autodiff();
            let next = nn::tensor_from(&batch.next_states, [batch.len(), batch.state_dim], &device);
            let support = nn::tensor_from(&batch.support, [batch.len(), n, batch.z_dim], &device);
            let score = |j: usize| nn::to_vec(self.target(j).clone().valid().forward_support(next.clone(), support.clone()));
            (score(0), score(1))
        };
        Ok(support_targets(
            self.config.target_rule,
            [&q0, &q1],
            n,
            &batch.rewards,
            &batch.discounts,
            &batch.dones,
        ))
    }

    /// One update of both nets on `batch` with importance weights `weights` (B values ≥ 0; all
    /// 1 without PER), then one Polyak step of both targets.
    ///
    /// Fails before changing anything on a malformed batch or weights, or when a Q-value or
    /// target is not finite. A gradient norm that is not finite is detected after the step; the
    /// learner is then unusable and should be reloaded from its last checkpoint.
    pub fn update(&mut self, batch: &QBatch, weights: &[f32]) -> Result<QUpdate> {
        let targets = self.targets(batch)?;
        let b = batch.len();
        if weights.len() != b || !weights.iter().all(|w| w.is_finite() && *w >= 0.0) {
            return Err(Error::config(
                format!(
                    "Q update: {} importance weights for {b} samples, or a weight that is negative or not finite",
                    weights.len()
                ),
                "pass the weights Replay::sample returned with the batch's indices (or all 1)",
            ));
        }
        let alpha = self.config.conservative;
        if alpha > 0.0 && batch.start_support.is_empty() {
            return Err(Error::config(
                "Q update: the conservative term is on but the batch has no support sets at its own states",
                "gather `start_support` with the batch (the Q stage does, from its start-state support set)",
            ));
        }
        let states = nn::tensor_from(&batch.states, [b, batch.state_dim], &self.device);
        let latents = nn::tensor_from(&batch.latents, [b, batch.z_dim], &self.device);
        let w = nn::tensor_from(weights, [b], &self.device);
        let start_support = (alpha > 0.0).then(|| nn::tensor_from(&batch.start_support, [b, batch.n_support, batch.z_dim], &self.device));
        let mut conservative = 0.0;

        let mut losses = Vec::with_capacity(2);
        let mut tds = Vec::with_capacity(2);
        let mut q_sum = 0.0;
        for (j, y) in targets.y.iter().enumerate() {
            let q = self.online(j).forward(states.clone(), latents.clone());
            let q_host = nn::to_vec(q.clone());
            let td: Vec<f32> = q_host.iter().zip(y).map(|(q, y)| q - y).collect();
            if let Some(i) = td.iter().position(|d| !d.is_finite()) {
                return Err(Error::training(
                    format!(
                        "Q update {}: net {j} has Q = {} against target {} at sample {i}",
                        self.updates, q_host[i], y[i]
                    ),
                    "the Q-nets diverged or the batch holds a non-finite reward or state: lower the learning rate, check the rewards' scale, and resume from the last checkpoint",
                ));
            }
            q_sum += q_host.iter().map(|&v| f64::from(v)).sum::<f64>();
            let y = nn::tensor_from(y, [b], &self.device);
            let mut loss = (q.clone() - y).square().mul(w.clone()).mean();
            if let Some(proposals) = &start_support {
                let scores = self.online(j).forward_support(states.clone(), proposals.clone());
                // log Σ_k exp, shifted by the (constant) row max for stability.
                let shift = scores.clone().max_dim(1).detach();
                let lse = (scores - shift.clone()).exp().sum_dim(1).log() + shift;
                let term = (lse.reshape([b]) - q).mul(w.clone()).mean();
                conservative += f64::from(nn::to_vec(term.clone())[0]) / 2.0;
                loss = loss + term.mul_scalar(alpha);
            }
            losses.push(loss);
            tds.push(td);
        }

        let mut stats = Vec::with_capacity(2);
        let critics = std::mem::take(&mut self.critics);
        self.critics = critics
            .into_iter()
            .zip(losses)
            .map(|(mut c, loss)| {
                let (online, s) = c.optim.step(c.online, loss);
                // Each target follows only its own net, so its Polyak step can follow its own
                // update: the same as stepping both targets after both nets (the reference).
                c.target.update(&online);
                stats.push(s);
                Critic { online, ..c }
            })
            .collect();
        self.updates += 1;
        if let Some(j) = stats.iter().position(|s| !(s.loss.is_finite() && s.grad_norm.is_finite())) {
            return Err(Error::training(
                format!(
                    "Q update {}: net {j} has loss {} and gradient norm {}",
                    self.updates - 1,
                    stats[j].loss,
                    stats[j].grad_norm
                ),
                "lower the learning rate or set optim.grad_clip_norm, and resume from the last checkpoint",
            ));
        }
        let n = (2 * b) as f64;
        let target_mean = targets.y.iter().flatten().map(|&v| f64::from(v)).sum::<f64>() / n;
        let [td0, td1]: [Vec<f32>; 2] = tds.try_into().expect("two nets");
        Ok(QUpdate {
            loss0: stats[0].loss,
            loss1: stats[1].loss,
            td0,
            td1,
            grad_norm0: stats[0].grad_norm,
            grad_norm1: stats[1].grad_norm,
            q_mean: q_sum / n,
            target_mean,
            conservative,
        })
    }

    /// The learner for acting: its online nets moved off autodiff ([`Module::valid`]), so that
    /// [`value`](Self::value) on states and candidates without autodiff records nothing. (A
    /// forward pass on the autodiff device leaves graph entries that only later backward passes
    /// sweep; an evaluation would pile them up.) Such a learner can no longer be trained.
    pub fn into_inference(mut self) -> Self {
        self.frozen = nn::flex::runs_on_flex(&self.device).then(|| [0, 1].map(|j| HostQNet::new(self.online(j))));
        self.critics = self
            .critics
            .into_iter()
            .map(|c| Critic {
                online: c.online.valid(),
                ..c
            })
            .collect();
        self
    }

    /// The value of acting from each of B states `[B, S]` with the best of its n candidate
    /// latents `[B, n, Z]`: max_k min_j Q_j(s, z_k) under the online nets, and that k.
    pub fn value(&self, states: Tensor<2>, support: Tensor<3>) -> (Vec<f32>, Vec<usize>) {
        let [b, n, _] = support.dims();
        let min = match &self.frozen {
            Some(nets) => {
                let (states, support) = (nn::to_vec(states), nn::to_vec(support));
                let [q0, q1] = nets.each_ref().map(|net| net.forward_support(&states, &support));
                q0.iter().zip(&q1).map(|(a, b)| a.min(*b)).collect()
            }
            None => {
                let q0 = self.online(0).forward_support(states.clone(), support.clone());
                let q1 = self.online(1).forward_support(states, support);
                nn::to_vec(q0.min_pair(q1))
            }
        };
        (0..b)
            .map(|i| {
                let row = &min[i * n..(i + 1) * n];
                let k = first_argmax(row.iter().copied());
                (row[k], k)
            })
            .unzip()
    }

    /// Saves both nets, both targets, both optimiser states and the update count into `dir`,
    /// each file written atomically; the state file goes last, so an interrupted save leaves the
    /// previous state file next to weights at least as new.
    pub fn save(&self, dir: impl AsRef<Path>) -> Result<()> {
        let dir = dir.as_ref();
        for (j, c) in self.critics.iter().enumerate() {
            nn::save(&c.online, dir.join(files::online(j)))?;
            nn::save(c.target.module(), dir.join(files::target(j)))?;
            c.optim.save_state(&c.online, dir.join(files::optim(j)))?;
        }
        let net = self.online(0);
        let state = LearnerState {
            updates: self.updates,
            state_dim: net.state_dim(),
            z_dim: net.z_dim(),
        };
        let text = serde_json::to_string_pretty(&state).expect("plain data serialises");
        fsio::write_atomic(&dir.join(files::STATE), text.as_bytes())
    }

    /// A learner restored from `dir` (written by [`save`](Self::save)) with `config`, which must
    /// have the saved run's architecture and optimiser kind. Updating it continues exactly as the
    /// saved learner would have.
    pub fn load(config: &QLearnerConfig, dir: impl AsRef<Path>, device: &Device) -> Result<Self> {
        config.validate()?;
        let dir = dir.as_ref();
        let path = dir.join(files::STATE);
        let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
        let state: LearnerState = serde_json::from_str(&text).map_err(|e| {
            Error::config(
                format!("{}: {e}", path.display()),
                "the Q-learning checkpoint is damaged: delete its directory to retrain the stage",
            )
        })?;
        let critics = (0..2)
            .map(|j| {
                // The seed is irrelevant: every parameter is overwritten by the checkpoint.
                let fresh = |seed| QNet::new(&config.net, state.state_dim, state.z_dim, seed, device);
                let online = nn::load(fresh(0)?, dir.join(files::online(j)))?;
                let target = nn::load(fresh(1)?, dir.join(files::target(j)))?;
                let mut optim = Optimizer::new(config.optim.clone())?;
                let online = optim.load_state_file(dir.join(files::optim(j)), online)?;
                Ok(Critic {
                    online,
                    target: Ema::new(&target, 1.0 - config.polyak_tau)?,
                    optim,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(QLearner {
            config: config.clone(),
            device: device.clone(),
            critics,
            updates: state.updates,
            frozen: None,
        })
    }
}
