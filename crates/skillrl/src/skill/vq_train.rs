//! Fitting VQSkills' skill model to a dataset's H-step chunks with the shared training loop,
//! and guarding its codebook against collapse.
//!
//! After every epoch (the loop's [`Objective::end_epoch`]) the stage encodes a sample of the
//! training chunks with the weights just trained, logs how many codes they use and the
//! perplexity of the code frequencies, and re-seeds each code that none of them is nearest to
//! onto a random one of those encoder outputs (the outputs of the current weights are the most
//! recent there are). "Dead for an epoch" is therefore judged on that end-of-epoch pass, not
//! accumulated over the epoch's steps: a count carried across steps would be lost by a run that
//! resumes mid-epoch, so its re-seeds, and with them its weights, would differ from an
//! uninterrupted run's. The pass is a function of the weights, the epoch and the data alone, and
//! resume stays exact.
//!
//! A re-seeded code keeps its Adam moments (the codebook is one parameter, and its id must stay
//! for exact resume): zero for a code that never had a gradient, and for one that was in use
//! earlier, its first moment has decayed by β1 = 0.9 per step since, so it barely pushes the code
//! off its new place.

use std::path::Path;

use rand::seq::index;
use serde::{Deserialize, Serialize};

use super::train::{ChunkTensors, skill_chunks, validate_chunking};
use super::{CodeUsage, VqSkillConfig, VqSkillModel, indices};
use crate::data::{ChunkSpec, Chunks, Dataset};
use crate::error::{Error, Result};
use crate::nn::{self, Device, Tensor};
use crate::rng::{self, Rng, tag};
use crate::train::{self, EpochEnd, Losses, Objective, Progress, TrainConfig, TrainState};

/// Chunks encoded per forward pass of the end-of-epoch usage count.
const USAGE_BATCH: usize = 256;

/// The guard against codebook collapse.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CodebookGuard {
    /// Re-seed the codes that no sampled chunk uses at the end of an epoch (on by default; V has
    /// no guard). Usage is logged either way.
    pub reseed_dead: bool,
    /// Training chunks encoded at the end of every epoch to count code usage, and whose outputs
    /// dead codes are re-seeded to (4096: with n slots that is 4096·n assignments, plenty for
    /// k ≤ 1024, at a small fraction of an epoch's cost). All of them if the set is smaller.
    pub usage_chunks: usize,
}

impl Default for CodebookGuard {
    fn default() -> Self {
        CodebookGuard {
            reseed_dead: true,
            usage_chunks: 4096,
        }
    }
}

/// Everything the VQSkills stage needs besides the dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VqStageConfig {
    /// The model.
    pub model: VqSkillConfig,
    /// The loop (V: Adam, lr 5e-5).
    pub train: TrainConfig,
    /// Rows between chunk starts (1 = every window).
    pub stride: usize,
    /// Fraction of episodes held out for validation.
    pub val_fraction: f64,
    /// Code usage metrics and dead-code re-seeding.
    pub codebook: CodebookGuard,
}

impl Default for VqStageConfig {
    fn default() -> Self {
        let mut train = TrainConfig::default();
        train.optim.lr = 5e-5;
        VqStageConfig {
            model: VqSkillConfig::default(),
            train,
            stride: 1,
            val_fraction: 0.2,
            codebook: CodebookGuard::default(),
        }
    }
}

impl VqStageConfig {
    /// Checks every value.
    pub fn validate(&self) -> Result<()> {
        self.model.validate()?;
        self.train.validate()?;
        if self.codebook.usage_chunks == 0 {
            return Err(Error::config(
                "`codebook.usage_chunks` is 0",
                "count code usage on some chunks, e.g. 4096 (the default)",
            ));
        }
        if self.codebook.reseed_dead && self.train.ema_decay.is_some() {
            return Err(Error::config(
                "`train.ema_decay` is set while `codebook.reseed_dead` is on: the weight average would blend each re-seeded code with the dead one it replaced",
                "unset `train.ema_decay` (VQSkills trains without an average), or set `codebook.reseed_dead = false`",
            ));
        }
        validate_chunking(self.model.horizon, self.stride, self.val_fraction)
    }

    /// The chunks the model trains on: no terminal windows, whose outcome state is a stand-in.
    pub fn chunk_spec(&self) -> ChunkSpec {
        skill_chunks(self.model.horizon, self.stride)
    }
}

/// The VQ loss on batches of chunks, with the codebook guard at the end of every epoch.
pub struct VqObjective<'a> {
    data: ChunkTensors<'a>,
    guard: CodebookGuard,
}

impl<'a> VqObjective<'a> {
    /// The objective over `chunks`, computing on `device`.
    pub fn new(chunks: &'a Chunks<'a>, guard: CodebookGuard, device: Device) -> Self {
        VqObjective {
            data: ChunkTensors::new(chunks, device),
            guard,
        }
    }

    /// States `[B, H+1, S]` and actions `[B, H, A]` of chunks `idx`.
    pub fn tensors(&self, idx: &[usize]) -> (Tensor<3>, Tensor<3>) {
        self.data.get(idx)
    }

    /// The code usage of chunks `idx` under `model`, and the encoder's output slots they were
    /// counted on, `[idx.len()·n, z_dim]` row-major.
    pub fn usage(&self, model: &VqSkillModel, idx: &[usize]) -> (CodeUsage, Vec<f32>) {
        let (mut codes, mut outputs) = (Vec::new(), Vec::new());
        for batch in idx.chunks(USAGE_BATCH) {
            let (states, actions) = self.tensors(batch);
            let [_, h1, _] = states.dims();
            let z_e = model.encoder.forward(states.narrow(1, 0, h1 - 1), actions).detach();
            codes.extend(indices(model.quantize(z_e.clone()).codes));
            outputs.extend(nn::to_vec(z_e));
        }
        (CodeUsage::new(model.codes(), &codes), outputs)
    }
}

impl Objective for VqObjective<'_> {
    type Model = VqSkillModel;

    fn loss(&self, model: &VqSkillModel, batch: &[usize], _rng: &mut Rng) -> Losses {
        let (states, actions) = self.tensors(batch);
        let l = model.loss(states, actions);
        Losses {
            total: l.total,
            terms: vec![
                ("action_nll", l.action_nll),
                ("codebook", l.vq.codebook),
                ("commitment", l.vq.commitment),
                ("latent_norm", l.vq.norm),
                ("world_model_nll", l.world_model_nll),
                ("prior_nll", l.prior_nll),
                ("code_prior_nll", l.code_prior_nll),
            ],
        }
    }

    /// Counts code usage on up to `usage_chunks` training chunks (a sample drawn from `rng`),
    /// logs `codes_used` and `code_perplexity`, and with `reseed_dead` re-seeds the unused codes
    /// (`codes_reseeded`).
    fn end_epoch(&self, model: VqSkillModel, _epoch: u64, train_idx: &[usize], rng: &mut Rng) -> Result<EpochEnd<VqSkillModel>> {
        let sample: Vec<usize> = if train_idx.len() <= self.guard.usage_chunks {
            train_idx.to_vec()
        } else {
            index::sample(rng, train_idx.len(), self.guard.usage_chunks)
                .into_iter()
                .map(|i| train_idx[i])
                .collect()
        };
        let (usage, outputs) = self.usage(&model, &sample);
        let mut metrics = vec![("codes_used", usage.used() as f64), ("code_perplexity", usage.perplexity())];
        if !self.guard.reseed_dead {
            return Ok(EpochEnd { model, metrics });
        }
        let (model, reseeded) = model.reseed_dead(&usage, &outputs, rng)?;
        metrics.push(("codes_reseeded", reseeded as f64));
        Ok(EpochEnd { model, metrics })
    }
}

/// Trains (or resumes training) VQSkills' model on `dataset`, checkpointing into `dir`.
pub fn train_vq(
    dataset: &Dataset,
    cfg: &VqStageConfig,
    dir: &Path,
    progress: &mut dyn FnMut(&Progress),
) -> Result<(VqSkillModel, TrainState)> {
    cfg.validate()?;
    let chunks = Chunks::new(dataset, &cfg.chunk_spec())?;
    let (train_idx, val_idx) = chunks.split(cfg.val_fraction, rng::derive(cfg.train.seed, tag::SPLIT))?;
    let device = nn::device();
    let model = VqSkillModel::new(
        &cfg.model,
        dataset.obs_dim(),
        dataset.act_dim(),
        rng::derive(cfg.train.seed, tag::INIT),
        &device,
    )?;
    let objective = VqObjective::new(&chunks, cfg.codebook.clone(), device);
    train::train(&objective, model, &train_idx, &val_idx, &cfg.train, dir, progress)
}
