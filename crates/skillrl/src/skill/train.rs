//! Fitting the skill model to a dataset's H-step chunks with the shared training loop.

use std::cell::RefCell;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{SkillVae, SkillVaeConfig};
use crate::data::{ChunkBatch, ChunkSpec, Chunks, Dataset};
use crate::error::{Error, Result};
use crate::nn::{self, Device, Tensor};
use crate::rng::{self, Rng, tag};
use crate::train::{self, Losses, Objective, Progress, TrainConfig, TrainState};

/// Everything the VAE stage needs besides the dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VaeStageConfig {
    /// The model.
    pub model: SkillVaeConfig,
    /// The loop (reference: Adam, lr 5e-5, batch 128).
    pub train: TrainConfig,
    /// Rows between chunk starts (1 = every window, as the reference).
    pub stride: usize,
    /// Fraction of episodes held out for validation (the reference holds out 20% of chunks).
    pub val_fraction: f64,
}

impl Default for VaeStageConfig {
    fn default() -> Self {
        let mut train = TrainConfig::default();
        train.optim.lr = 5e-5;
        VaeStageConfig {
            model: SkillVaeConfig::default(),
            train,
            stride: 1,
            val_fraction: 0.2,
        }
    }
}

impl VaeStageConfig {
    /// Checks every value.
    pub fn validate(&self) -> Result<()> {
        self.model.validate()?;
        self.train.validate()?;
        if !(0.0..1.0).contains(&self.val_fraction) {
            return Err(Error::config(
                format!("`val_fraction` = {} is outside [0, 1)", self.val_fraction),
                "use e.g. 0.2",
            ));
        }
        ChunkSpec {
            stride: self.stride,
            ..ChunkSpec::new(self.model.horizon)
        }
        .validate()
    }

    /// The chunks the VAE trains on: no terminal windows, whose outcome state is a placeholder.
    pub fn chunk_spec(&self) -> ChunkSpec {
        ChunkSpec {
            stride: self.stride,
            terminal_windows: false,
            ..ChunkSpec::new(self.model.horizon)
        }
    }
}

/// The VAE loss on batches of chunks.
pub struct VaeObjective<'a> {
    chunks: &'a Chunks<'a>,
    device: Device,
    z_dim: usize,
    batch: RefCell<ChunkBatch>,
}

impl<'a> VaeObjective<'a> {
    /// The objective over `chunks`, computing on `device`.
    pub fn new(chunks: &'a Chunks<'a>, z_dim: usize, device: Device) -> Self {
        VaeObjective {
            chunks,
            device,
            z_dim,
            batch: RefCell::new(ChunkBatch::default()),
        }
    }

    /// States `[B, H+1, S]` and actions `[B, H, A]` of chunks `idx`.
    pub fn tensors(&self, idx: &[usize]) -> (Tensor<3>, Tensor<3>) {
        let mut batch = self.batch.borrow_mut();
        self.chunks.gather(idx, &mut batch);
        let (b, h, s, a) = (batch.size, batch.horizon, batch.obs_dim, batch.act_dim);
        (
            nn::tensor_from(&batch.states, [b, h + 1, s], &self.device),
            nn::tensor_from(&batch.actions, [b, h, a], &self.device),
        )
    }
}

impl Objective for VaeObjective<'_> {
    type Model = SkillVae;

    fn loss(&self, model: &SkillVae, batch: &[usize], rng: &mut Rng) -> Losses {
        let (states, actions) = self.tensors(batch);
        let eps = nn::standard_normal(rng, [batch.len(), self.z_dim], &self.device);
        let l = model.loss(states, actions, eps);
        Losses {
            total: l.total,
            terms: vec![("action_nll", l.action_nll), ("kl", l.kl), ("world_model_nll", l.world_model_nll)],
        }
    }
}

/// Trains (or resumes training) the skill model on `dataset`, checkpointing into `dir`.
pub fn train_vae(
    dataset: &Dataset,
    cfg: &VaeStageConfig,
    dir: &Path,
    progress: &mut dyn FnMut(&Progress),
) -> Result<(SkillVae, TrainState)> {
    cfg.validate()?;
    let chunks = Chunks::new(dataset, &cfg.chunk_spec())?;
    let (train_idx, val_idx) = chunks.split(cfg.val_fraction, rng::derive(cfg.train.seed, tag::SPLIT))?;
    let device = nn::device();
    let model = SkillVae::new(
        &cfg.model,
        dataset.obs_dim(),
        dataset.act_dim(),
        rng::derive(cfg.train.seed, tag::INIT),
        &device,
    )?;
    let objective = VaeObjective::new(&chunks, cfg.model.z_dim, device);
    train::train(&objective, model, &train_idx, &val_idx, &cfg.train, dir, progress)
}
