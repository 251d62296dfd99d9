//! Training the latent diffusion prior on a trained skill VAE's latents (thesis eq. 4.2).
//!
//! The pairs (c, z₀) are made once: every chunk is encoded by the VAE's posterior q_φ(z | τ), and
//! its condition c is the chunk's first state s₀ — or s₀ ⊕ g for the goal-conditioned prior of
//! LDGC, which **reuses the same VAE** (thesis §4.3.3; the reference retrains the VAE on
//! goal-augmented states, reference-spec §9 item 12). Each step then draws t ~ U{1..T} and
//! ε ~ N(0, I) per row, noises z₀, drops the condition with probability p (classifier-free
//! guidance), and minimises min(SNR(t), γ)·‖z₀ − f_ψ(z_t, c, t)‖² (x₀-prediction with
//! Min-SNR-γ weighting).

use std::path::Path;

use rand::RngExt;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use super::schedule::{Schedule, ScheduleConfig};
use super::{Denoiser, DenoiserConfig};
use crate::data::{ChunkSpec, Chunks, Dataset, GoalSource, HindsightGoal};
use crate::error::{Error, Result};
use crate::nn::{self, Device, Module};
use crate::rng::{self, Rng, tag};
use crate::skill::SkillVae;
use crate::skill::train::VaeObjective;
use crate::train::{self, Losses, Objective, Progress, TrainConfig, TrainState};

/// Which latent of q_φ(z | τ) a stage trains on: the prior its targets, the Q stage its
/// transitions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LatentTarget {
    /// The posterior mean (the reference's `sample_z = 0`).
    Mean,
    /// A fresh draw z ~ q_φ(z | τ) every step (the thesis' wording).
    Sample,
}

/// Where LDGC's goals come from during training.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GoalKind {
    /// No goal: p(z | s₀), the prior of LDCQ and LDCP.
    None,
    /// The behaviour policy's waypoint `infos/goal` at the chunk's first row (the reference).
    Infos,
    /// A position the chunk's own episode reaches at or after s_{t+H} (hindsight relabelling).
    Hindsight,
}

/// Everything the prior stage needs besides the VAE and the dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PriorStageConfig {
    /// The network.
    pub model: DenoiserConfig,
    /// The noise schedule.
    pub schedule: ScheduleConfig,
    /// The loop (reference: Adam, lr 1e-4, batch 32; here with an EMA of the weights).
    pub train: TrainConfig,
    /// Posterior mean or sample.
    pub latents: LatentTarget,
    /// Probability of dropping the condition per row, so that the network also learns the
    /// unconditional f(z_t, ∅, t) that guidance needs (the authors' runs: 0.2; reference default 0).
    pub condition_drop: f64,
    /// γ of the Min-SNR-γ weight (reference: 5).
    pub min_snr_gamma: f64,
    /// The goal condition (LDGC) or none.
    pub goal: GoalKind,
    /// Goal features: the first `goal_dims` observation columns (xy in maze2d) for hindsight goals;
    /// `infos/goal`'s width for `infos`.
    pub goal_dims: usize,
    /// Rows between the chunks that are encoded (1 = every window). Encoding is a forward pass of
    /// the GRU per chunk, so a stride keeps this stage cheap on large datasets.
    pub stride: usize,
    /// Fraction of episodes held out for validation.
    pub val_fraction: f64,
}

impl Default for PriorStageConfig {
    fn default() -> Self {
        let mut train = TrainConfig {
            batch_size: 32,
            ema_decay: Some(0.999),
            ..TrainConfig::default()
        };
        train.optim.lr = 1e-4;
        PriorStageConfig {
            model: DenoiserConfig::default(),
            schedule: ScheduleConfig::default(),
            train,
            latents: LatentTarget::Mean,
            condition_drop: 0.1,
            min_snr_gamma: 5.0,
            goal: GoalKind::None,
            goal_dims: 2,
            stride: 1,
            val_fraction: 0.1,
        }
    }
}

impl PriorStageConfig {
    /// Checks every value.
    pub fn validate(&self) -> Result<()> {
        self.model.validate()?;
        self.schedule.validate()?;
        self.train.validate()?;
        if !(0.0..1.0).contains(&self.condition_drop) {
            return Err(Error::config(
                format!("prior `condition_drop` = {} is outside [0, 1)", self.condition_drop),
                "use e.g. 0.1 (0 disables classifier-free guidance)",
            ));
        }
        if !(self.min_snr_gamma.is_finite() && self.min_snr_gamma > 0.0) {
            return Err(Error::config(
                format!("prior `min_snr_gamma` = {} must be positive", self.min_snr_gamma),
                "use 5 (the reference)",
            ));
        }
        if !(0.0..1.0).contains(&self.val_fraction) {
            return Err(Error::config(
                format!("prior `val_fraction` = {} is outside [0, 1)", self.val_fraction),
                "use e.g. 0.1",
            ));
        }
        if self.stride == 0 || (self.goal != GoalKind::None && self.goal_dims == 0) {
            return Err(Error::config(
                "prior `stride` and (with a goal) `goal_dims` must be positive",
                "e.g. stride = 1, goal_dims = 2",
            ));
        }
        Ok(())
    }

    /// The chunks encoded for a VAE of horizon `horizon`.
    pub fn chunk_spec(&self, horizon: usize) -> ChunkSpec {
        ChunkSpec {
            stride: self.stride,
            terminal_windows: false,
            goal: match self.goal {
                GoalKind::None => GoalSource::None,
                GoalKind::Infos => GoalSource::Infos,
                GoalKind::Hindsight => GoalSource::Hindsight(HindsightGoal::Future),
            },
            goal_dims: self.goal_dims,
            seed: rng::derive(self.train.seed, tag::SPLIT),
            ..ChunkSpec::new(horizon)
        }
    }

    /// Condition features for `obs_dim`-dimensional states.
    pub fn cond_dim(&self, obs_dim: usize) -> usize {
        obs_dim + if self.goal == GoalKind::None { 0 } else { self.goal_dims }
    }

    /// A freshly initialised denoiser for this stage.
    pub fn init(&self, z_dim: usize, obs_dim: usize, seed: u64, device: &Device) -> Result<Denoiser> {
        nn::try_init_seeded(device, seed, |d| self.model.init(z_dim, self.cond_dim(obs_dim), d))
    }
}

/// The encoded training pairs: one condition row and one posterior per chunk.
#[derive(Debug, Clone)]
pub struct LatentPairs {
    /// Conditions `[N, C]`, row-major.
    pub conditions: Vec<f32>,
    /// Posterior means `[N, Z]`.
    pub means: Vec<f32>,
    /// Posterior standard deviations `[N, Z]`.
    pub stds: Vec<f32>,
    /// Condition features C.
    pub cond_dim: usize,
    /// Latent size Z.
    pub z_dim: usize,
}

impl LatentPairs {
    /// Number of pairs.
    pub fn len(&self) -> usize {
        self.means.len() / self.z_dim
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.means.is_empty()
    }

    /// Encodes chunks `idx` with `vae`'s posterior, 256 chunks per forward pass; pair k is chunk
    /// `idx[k]`.
    pub fn encode(vae: &SkillVae, chunks: &Chunks<'_>, idx: &[usize], device: &Device) -> LatentPairs {
        // Untracked weights: with tracked ones every pass would add to an autodiff graph that no
        // backward pass ever frees (0.6 GB/s on maze2d).
        let vae = vae.clone().no_grad();
        let z_dim = vae.z_dim();
        let objective = VaeObjective::new(chunks, z_dim, device.clone());
        let (mut means, mut stds) = (Vec::new(), Vec::new());
        for batch in idx.chunks(256) {
            let (states, actions) = objective.tensors(batch);
            let h = chunks.horizon();
            let posterior = vae.encoder.forward(states.narrow(1, 0, h), actions);
            means.extend(nn::to_vec(posterior.mean));
            stds.extend(nn::to_vec(posterior.std));
        }
        let mut conditions = Vec::with_capacity(idx.len() * (chunks.obs_dim() + chunks.goal_dim()));
        for &i in idx {
            conditions.extend_from_slice(chunks.first_state(i));
            if let Some(g) = chunks.goal(i) {
                conditions.extend_from_slice(g);
            }
        }
        LatentPairs {
            cond_dim: chunks.obs_dim() + chunks.goal_dim(),
            conditions,
            means,
            stds,
            z_dim,
        }
    }

    /// The latents of pairs `idx`, `[idx.len(), Z]` row-major: their posterior means, or one
    /// draw mean + std·ε each from `rng`, ε drawn in row-major order.
    pub fn latents(&self, idx: &[usize], target: LatentTarget, rng: &mut Rng) -> Vec<f32> {
        let mut latents = LatentPairs::rows(&self.means, self.z_dim, idx);
        if target == LatentTarget::Sample {
            for (v, std) in latents.iter_mut().zip(LatentPairs::rows(&self.stds, self.z_dim, idx)) {
                *v += std * Distribution::<f32>::sample(&StandardNormal, rng);
            }
        }
        latents
    }

    /// Rows `idx` of a row-major `[N, width]` table.
    pub(crate) fn rows(data: &[f32], width: usize, idx: &[usize]) -> Vec<f32> {
        idx.iter().flat_map(|&i| &data[i * width..(i + 1) * width]).copied().collect()
    }
}

/// The prior's loss on batches of encoded pairs.
pub struct PriorObjective<'a> {
    pairs: &'a LatentPairs,
    schedule: Schedule,
    cfg: &'a PriorStageConfig,
    device: Device,
}

impl<'a> PriorObjective<'a> {
    /// The objective over `pairs`.
    pub fn new(pairs: &'a LatentPairs, cfg: &'a PriorStageConfig, device: Device) -> Result<Self> {
        Ok(PriorObjective {
            pairs,
            schedule: Schedule::new(&cfg.schedule)?,
            cfg,
            device,
        })
    }
}

impl Objective for PriorObjective<'_> {
    type Model = Denoiser;

    fn loss(&self, model: &Denoiser, batch: &[usize], rng: &mut Rng) -> Losses {
        let (p, b, z) = (self.pairs, batch.len(), self.pairs.z_dim);
        let z0 = nn::tensor_from(&p.latents(batch, self.cfg.latents, rng), [b, z], &self.device);
        let steps = self.schedule.steps();
        let t: Vec<usize> = (0..b).map(|_| rng.random_range(1..=steps)).collect();
        let keep: Vec<f32> = (0..b)
            .map(|_| if rng.random::<f64>() < self.cfg.condition_drop { 0.0 } else { 1.0 })
            .collect();
        let eps = nn::standard_normal(rng, [b, z], &self.device);
        let z_t = self.schedule.noise(z0.clone(), eps, &t);
        let cond = nn::tensor_from(&LatentPairs::rows(&p.conditions, p.cond_dim, batch), [b, p.cond_dim], &self.device);
        let t_float: Vec<f32> = t.iter().map(|&t| t as f32).collect();
        let x0 = model.predict(
            z_t,
            cond,
            nn::tensor_from(&t_float, [b], &self.device),
            Some(nn::tensor_from(&keep, [b], &self.device)),
        );
        let weights: Vec<f32> = t
            .iter()
            .map(|&t| self.schedule.min_snr_weight(t, self.cfg.min_snr_gamma) as f32)
            .collect();
        let mse = (z0 - x0).powi_scalar(2).mean_dim(1).reshape([b]);
        let total = (mse.clone() * nn::tensor_from(&weights, [b], &self.device)).mean();
        Losses {
            total,
            terms: vec![("mse", mse.mean())],
        }
    }
}

/// Trains (or resumes) the prior on `vae`'s latents of `dataset`, checkpointing into `dir`.
pub fn train_prior(
    dataset: &Dataset,
    vae: &SkillVae,
    cfg: &PriorStageConfig,
    dir: &Path,
    progress: &mut dyn FnMut(&Progress),
) -> Result<(Denoiser, TrainState)> {
    cfg.validate()?;
    let chunks = Chunks::new(dataset, &cfg.chunk_spec(vae.horizon()))?;
    let (train_idx, val_idx) = chunks.split(cfg.val_fraction, rng::derive(cfg.train.seed, tag::SPLIT))?;
    let device = nn::device();
    let all: Vec<usize> = (0..chunks.len()).collect();
    let pairs = LatentPairs::encode(vae, &chunks, &all, &device);
    let model = cfg.init(vae.z_dim(), dataset.obs_dim(), rng::derive(cfg.train.seed, tag::INIT), &device)?;
    let objective = PriorObjective::new(&pairs, cfg, device)?;
    train::train(&objective, model, &train_idx, &val_idx, &cfg.train, dir, progress)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two pairs with known posteriors (one of them a point mass in one dimension).
    fn pairs() -> LatentPairs {
        LatentPairs {
            conditions: vec![0.0; 2],
            means: vec![1.0, -2.0, 0.5, 3.0],
            stds: vec![0.1, 2.0, 0.0, 1.0],
            cond_dim: 1,
            z_dim: 2,
        }
    }

    #[test]
    fn mean_latents_are_the_posterior_means_in_batch_order() {
        let latents = pairs().latents(&[1, 0, 1], LatentTarget::Mean, &mut rng::seeded(0));
        assert_eq!(latents, [0.5, 3.0, 1.0, -2.0, 0.5, 3.0]);
    }

    /// Sampled latents have the posteriors' moments (within 5 standard errors over 20 000
    /// draws), and a stream gives the same draws again (what exact resume needs).
    #[test]
    fn sampled_latents_have_the_posterior_moments_and_are_reproducible() {
        let n = 20_000;
        let mut rng = rng::seeded(5);
        let draws: Vec<Vec<f32>> = (0..n).map(|_| pairs().latents(&[1, 0], LatentTarget::Sample, &mut rng)).collect();
        let expected = [(0.5, 0.0), (3.0, 1.0), (1.0, 0.1), (-2.0, 2.0)];
        for (k, (mean, std)) in expected.into_iter().enumerate() {
            let v: Vec<f64> = draws.iter().map(|d| f64::from(d[k])).collect();
            let m = v.iter().sum::<f64>() / n as f64;
            let s = (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt();
            assert!(
                (m - mean).abs() <= 5.0 * std / (n as f64).sqrt() + 1e-6,
                "dim {k}: mean {m}, want {mean}"
            );
            assert!(
                (s - std).abs() <= 5.0 * std / (2.0 * n as f64).sqrt() + 1e-6,
                "dim {k}: std {s}, want {std}"
            );
        }
        let again = |seed| pairs().latents(&[0, 1], LatentTarget::Sample, &mut rng::stream(seed, 9));
        assert_eq!(again(1), again(1));
        assert_ne!(again(1), again(2));
    }
}
