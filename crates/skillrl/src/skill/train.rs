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
        validate_chunking(self.model.horizon, self.stride, self.val_fraction)
    }

    /// The chunks the VAE trains on: no terminal windows, whose outcome state is a stand-in.
    pub fn chunk_spec(&self) -> ChunkSpec {
        skill_chunks(self.model.horizon, self.stride)
    }
}

/// The chunks a skill model of `horizon` trains on, one every `stride` rows: no terminal
/// windows, whose outcome state is a stand-in.
pub(crate) fn skill_chunks(horizon: usize, stride: usize) -> ChunkSpec {
    ChunkSpec {
        stride,
        terminal_windows: false,
        ..ChunkSpec::new(horizon)
    }
}

/// A skill stage's `val_fraction` in [0, 1) and its chunking valid.
pub(crate) fn validate_chunking(horizon: usize, stride: usize, val_fraction: f64) -> Result<()> {
    if !(0.0..1.0).contains(&val_fraction) {
        return Err(Error::config(
            format!("`val_fraction` = {val_fraction} is outside [0, 1)"),
            "use e.g. 0.2",
        ));
    }
    skill_chunks(horizon, stride).validate()
}

/// Batches of chunks as tensors, gathered through one reused host buffer.
pub struct ChunkTensors<'a> {
    chunks: &'a Chunks<'a>,
    device: Device,
    batch: RefCell<ChunkBatch>,
}

impl<'a> ChunkTensors<'a> {
    /// Batches of `chunks` on `device`.
    pub fn new(chunks: &'a Chunks<'a>, device: Device) -> Self {
        ChunkTensors {
            chunks,
            device,
            batch: RefCell::new(ChunkBatch::default()),
        }
    }

    /// States `[B, H+1, S]` and actions `[B, H, A]` of chunks `idx`.
    pub fn get(&self, idx: &[usize]) -> (Tensor<3>, Tensor<3>) {
        let mut batch = self.batch.borrow_mut();
        self.chunks.gather(idx, &mut batch);
        let (b, h, s, a) = (batch.size, batch.horizon, batch.obs_dim, batch.act_dim);
        (
            nn::tensor_from(&batch.states, [b, h + 1, s], &self.device),
            nn::tensor_from(&batch.actions, [b, h, a], &self.device),
        )
    }

    /// The device the tensors are made on.
    pub fn device(&self) -> &Device {
        &self.device
    }
}

/// The VAE loss on batches of chunks.
pub struct VaeObjective<'a> {
    data: ChunkTensors<'a>,
    z_dim: usize,
}

impl<'a> VaeObjective<'a> {
    /// The objective over `chunks`, computing on `device`.
    pub fn new(chunks: &'a Chunks<'a>, z_dim: usize, device: Device) -> Self {
        VaeObjective {
            data: ChunkTensors::new(chunks, device),
            z_dim,
        }
    }

    /// States `[B, H+1, S]` and actions `[B, H, A]` of chunks `idx`.
    pub fn tensors(&self, idx: &[usize]) -> (Tensor<3>, Tensor<3>) {
        self.data.get(idx)
    }
}

impl Objective for VaeObjective<'_> {
    type Model = SkillVae;

    fn loss(&self, model: &SkillVae, batch: &[usize], rng: &mut Rng) -> Losses {
        let (states, actions) = self.tensors(batch);
        let eps = nn::standard_normal(rng, [batch.len(), self.z_dim], self.data.device());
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
