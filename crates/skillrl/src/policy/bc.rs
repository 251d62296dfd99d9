//! Behaviour cloning: a Gaussian policy π(a | s) fit to the dataset's (s, a) pairs by maximum
//! likelihood, and acting with its mean. The thesis' simplest baseline.
//!
//! The pairs are horizon-1 chunks, so BC shares the episode-wise train/validation split and the
//! batching of every other stage.

use std::cell::RefCell;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::Policy;
use crate::data::{ChunkBatch, ChunkSpec, Chunks, Dataset};
use crate::error::{Error, Result};
use crate::nn::{self, Device, GaussianMlp, GaussianMlpConfig};
use crate::rng::{self, Rng, tag};
use crate::train::{self, Losses, Objective, Progress, TrainConfig, TrainState};

/// The BC network and its training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BcStageConfig {
    /// Hidden width of the trunk and the heads.
    pub hidden: usize,
    /// Floor on σ.
    pub min_std: f64,
    /// The loop.
    pub train: TrainConfig,
    /// Fraction of episodes held out for validation.
    pub val_fraction: f64,
}

impl Default for BcStageConfig {
    fn default() -> Self {
        let mut train = TrainConfig {
            batch_size: 256,
            ..TrainConfig::default()
        };
        train.optim.lr = 3e-4;
        BcStageConfig {
            hidden: 256,
            min_std: 1e-4,
            train,
            val_fraction: 0.1,
        }
    }
}

impl BcStageConfig {
    fn net(&self, obs_dim: usize, act_dim: usize) -> GaussianMlpConfig {
        GaussianMlpConfig {
            input: obs_dim,
            hidden: self.hidden,
            output: act_dim,
            min_std: self.min_std,
        }
    }

    /// Builds the network with weights drawn from `seed`.
    pub fn init(&self, obs_dim: usize, act_dim: usize, seed: u64, device: &Device) -> Result<GaussianMlp> {
        let cfg = self.net(obs_dim, act_dim);
        if obs_dim == 0 || act_dim == 0 || self.hidden == 0 {
            return Err(Error::config(
                format!("BC widths must be positive (obs {obs_dim}, act {act_dim}, hidden {})", self.hidden),
                "set `bc.hidden`, e.g. 256",
            ));
        }
        nn::try_init_seeded(device, seed, |d| cfg.init(d))
    }
}

/// −log π(a | s) on batches of horizon-1 chunks.
struct BcObjective<'a> {
    chunks: &'a Chunks<'a>,
    device: Device,
    batch: RefCell<ChunkBatch>,
}

impl Objective for BcObjective<'_> {
    type Model = GaussianMlp;

    fn loss(&self, model: &GaussianMlp, idx: &[usize], _rng: &mut Rng) -> Losses {
        let mut batch = self.batch.borrow_mut();
        self.chunks.gather(idx, &mut batch);
        let (b, s, a) = (batch.size, batch.obs_dim, batch.act_dim);
        // Each chunk holds (s_t, s_{t+1}) and a_t; BC reads s_t and a_t.
        let states = nn::tensor_from(&batch.states, [b, 2, s], &self.device)
            .narrow(1, 0, 1)
            .reshape([b, s]);
        let actions = nn::tensor_from(&batch.actions, [b, a], &self.device);
        let nll = model.forward(states).log_prob(actions).mean().neg();
        Losses {
            total: nll.clone(),
            terms: vec![("action_nll", nll)],
        }
    }
}

/// Trains (or resumes) BC on `dataset`, checkpointing into `dir`.
pub fn train_bc(
    dataset: &Dataset,
    cfg: &BcStageConfig,
    dir: &Path,
    progress: &mut dyn FnMut(&Progress),
) -> Result<(GaussianMlp, TrainState)> {
    let chunks = Chunks::new(
        dataset,
        &ChunkSpec {
            terminal_windows: false,
            ..ChunkSpec::new(1)
        },
    )?;
    let (train_idx, val_idx) = chunks.split(cfg.val_fraction, rng::derive(cfg.train.seed, tag::SPLIT))?;
    let device = nn::device();
    let model = cfg.init(
        dataset.obs_dim(),
        dataset.act_dim(),
        rng::derive(cfg.train.seed, tag::INIT),
        &device,
    )?;
    let objective = BcObjective {
        chunks: &chunks,
        device,
        batch: RefCell::new(ChunkBatch::default()),
    };
    train::train(&objective, model, &train_idx, &val_idx, &cfg.train, dir, progress)
}

/// Acts with the mean of π(a | s).
pub struct BcPolicy {
    net: GaussianMlp,
    obs_dim: usize,
    device: Device,
}

impl BcPolicy {
    /// The policy of a trained network.
    pub fn new(net: GaussianMlp, obs_dim: usize, device: Device) -> Self {
        BcPolicy { net, obs_dim, device }
    }
}

impl Policy for BcPolicy {
    fn name(&self) -> String {
        "bc".into()
    }

    fn reset(&mut self, _seeds: &[u64]) {}

    fn act(&mut self, obs: &[f64], actions: &mut [f64]) -> Result<()> {
        let n = obs.len() / self.obs_dim;
        let states = nn::tensor_from(&obs.iter().map(|&v| v as f32).collect::<Vec<_>>(), [n, self.obs_dim], &self.device);
        let mean = nn::to_vec(self.net.forward(states).mean);
        for (a, m) in actions.iter_mut().zip(mean) {
            *a = f64::from(m);
        }
        Ok(())
    }
}
