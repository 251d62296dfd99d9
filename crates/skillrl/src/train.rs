//! The training loop every stage uses (skill VAE, BC, diffusion prior, Q-learning).
//!
//! - **Seeded**: the batch order of epoch e is a permutation drawn from stream e of the shuffle
//!   seed, and the noise of step s from stream s of the noise seed. Both are functions of the
//!   step alone, so a run resumed from a checkpoint draws exactly what an uninterrupted run draws.
//! - **Exact resume**: a checkpoint holds the weights, the optimizer's full state (moments and
//!   step count) and the loop's position; training N steps, stopping, and resuming to N + M gives
//!   the same weights as training N + M in one go.
//! - **Validation** at the end of every epoch and at the last step, on a fixed prefix of the
//!   validation set; the best weights by validation loss are kept beside the latest.
//! - **End of epoch**: an objective may change the weights after each epoch's last step
//!   ([`Objective::end_epoch`]; VQSkills re-seeds dead codes), before validation and the
//!   checkpoint, so the saved weights are the changed ones and a resumed run sees them too.
//! - **EMA** (optional): with `ema_decay` the loop keeps an exponential moving average of the
//!   weights; validation and the best checkpoint then use the average, which is what a stage
//!   deploys (the diffusion prior's usual practice).
//! - **NaN/inf** in a loss or gradient stops training with the step, the loss terms and the
//!   learning rate; the last checkpoint stays as it was.

use std::path::Path;
use std::time::Instant;

use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::fsio;
use crate::nn::{self, Ema, Module, OptimConfig, Optimizer, Tensor};
use crate::rng::{self, Rng};
use crate::run::MetricsLog;

/// How long and how to train. Plain data; part of every stage's config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Total optimisation steps.
    pub steps: u64,
    /// Samples per step.
    pub batch_size: usize,
    /// Steps per epoch (validation and checkpoint interval). `None`: one pass over the training set.
    pub steps_per_epoch: Option<u64>,
    /// Log training losses every this many steps.
    pub log_every: u64,
    /// Validation batches per epoch (from the start of the validation set, always the same ones).
    pub val_batches: usize,
    /// Seed of the batch order and of the noise.
    pub seed: u64,
    /// Optimizer, learning rate and schedule.
    pub optim: OptimConfig,
    /// Keep an exponential moving average of the weights with this decay (e.g. 0.999), validate
    /// and select the best checkpoint with it. `None`: no average.
    pub ema_decay: Option<f64>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            steps: 10_000,
            batch_size: 128,
            steps_per_epoch: None,
            log_every: 50,
            val_batches: 20,
            seed: 0,
            optim: OptimConfig::default(),
            ema_decay: None,
        }
    }
}

impl TrainConfig {
    /// Checks the values before a run starts.
    pub fn validate(&self) -> Result<()> {
        if self.batch_size == 0 || self.log_every == 0 || self.steps_per_epoch == Some(0) {
            return Err(Error::config(
                "training `batch_size`, `log_every` and `steps_per_epoch` must be positive",
                "e.g. batch_size = 128, log_every = 50",
            ));
        }
        if let Some(d) = self.ema_decay
            && !(0.0..1.0).contains(&d)
        {
            return Err(Error::config(
                format!("training `ema_decay` = {d} is outside [0, 1)"),
                "use e.g. 0.999, or leave it out for no averaging",
            ));
        }
        self.optim.validate()
    }
}

/// A model's loss on a batch of sample indices.
pub trait Objective {
    /// The model being trained.
    type Model: Module;
    /// The loss to minimise on `batch` (indices into the objective's samples), plus named terms
    /// to log; `rng` is this step's noise stream.
    fn loss(&self, model: &Self::Model, batch: &[usize], rng: &mut Rng) -> Losses;

    /// Runs after the last step of every epoch (`epoch` counts from 0), before validation and the
    /// checkpoint, and may change the weights: VQSkills re-seeds its dead codes here. Returns the
    /// weights to go on with and metrics to log (a row with `"split": "epoch"` when not empty).
    /// `train_idx` is the training set and `rng` the epoch's own stream.
    ///
    /// Exact resume holds if the result depends only on the weights, `epoch`, the objective's data
    /// and `rng` (no state carried between calls: a resumed run starts with no memory of the
    /// epoch it resumes in), and the weights keep every parameter's id (change values with
    /// [`Param::map`](crate::nn::Param::map)), so that the optimizer's moments stay attached.
    /// The default changes nothing.
    fn end_epoch(&self, model: Self::Model, epoch: u64, train_idx: &[usize], rng: &mut Rng) -> Result<EpochEnd<Self::Model>> {
        let _ = (epoch, train_idx, rng);
        Ok(EpochEnd {
            model,
            metrics: Vec::new(),
        })
    }
}

/// What [`Objective::end_epoch`] hands back.
pub struct EpochEnd<M> {
    /// The weights to go on with.
    pub model: M,
    /// Values to log, e.g. `("codes_used", 7.0)`.
    pub metrics: Vec<(&'static str, f64)>,
}

/// A loss and the terms it is made of.
pub struct Losses {
    /// What is minimised.
    pub total: Tensor<1>,
    /// Terms for the logs, e.g. `("kl", ...)`.
    pub terms: Vec<(&'static str, Tensor<1>)>,
}

/// Where a stage's training stands; saved with every checkpoint.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    /// Optimisation steps done.
    pub step: u64,
    /// Best validation loss so far.
    pub best_val: Option<f64>,
    /// The step at which it was reached.
    pub best_step: Option<u64>,
}

/// What a progress display is told after every step.
#[derive(Debug, Clone, Copy)]
pub struct Progress {
    /// Steps done.
    pub step: u64,
    /// Total steps.
    pub steps: u64,
    /// This step's loss.
    pub loss: f64,
    /// The last validation loss, once there is one.
    pub val: Option<f64>,
}

impl Progress {
    /// Progress of work without a loss (data generation, evaluation): `done` of `total`.
    pub fn count(done: u64, total: u64) -> Progress {
        Progress {
            step: done,
            steps: total,
            loss: f64::NAN,
            val: None,
        }
    }
}

/// File names inside a stage directory.
pub mod files {
    /// Loop position.
    pub const STATE: &str = "state.json";
    /// Latest weights.
    pub const LATEST: &str = "latest.safetensors";
    /// Latest optimizer state.
    pub const OPTIM: &str = "latest.optim";
    /// Best weights by validation loss (the average's, with EMA).
    pub const BEST: &str = "best.safetensors";
    /// Latest weight average, with EMA.
    pub const EMA: &str = "ema.safetensors";
    /// Metrics log.
    pub const METRICS: &str = "metrics.jsonl";
}

/// Reads a stage's [`TrainState`], if it has one.
pub fn read_state(dir: &Path) -> Result<Option<TrainState>> {
    let path = dir.join(files::STATE);
    if !path.exists() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
    serde_json::from_str(&text).map(Some).map_err(|e| {
        Error::config(
            format!("{}: {e}", path.display()),
            "the checkpoint is damaged: delete the stage directory to retrain it",
        )
    })
}

/// Trains `model` on `objective` for `cfg.steps` steps, checkpointing into `dir` and resuming
/// from it if it holds a checkpoint. Returns the latest weights and the final state.
pub fn train<O: Objective>(
    objective: &O,
    model: O::Model,
    train_idx: &[usize],
    val_idx: &[usize],
    cfg: &TrainConfig,
    dir: &Path,
    progress: &mut dyn FnMut(&Progress),
) -> Result<(O::Model, TrainState)> {
    cfg.validate()?;
    if train_idx.is_empty() {
        return Err(Error::config(
            "the training set is empty",
            "use a larger dataset or a smaller horizon",
        ));
    }
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let mut optimizer = Optimizer::new(cfg.optim.clone())?;
    let (mut model, mut state) = match read_state(dir)? {
        Some(state) => {
            let model = nn::load(model, dir.join(files::LATEST))?;
            let model = optimizer.load_state_file(dir.join(files::OPTIM), model)?;
            (model, state)
        }
        None => (model, TrainState::default()),
    };
    let mut ema = match cfg.ema_decay {
        Some(decay) if state.step > 0 => Some(Ema::new(&nn::load(model.clone(), dir.join(files::EMA))?, decay)?),
        Some(decay) => Some(Ema::new(&model, decay)?),
        None => None,
    };
    let mut metrics = MetricsLog::open(&dir.join(files::METRICS), state.step)?;

    let batch = cfg.batch_size.min(train_idx.len());
    let steps_per_epoch = cfg.steps_per_epoch.unwrap_or((train_idx.len() / batch) as u64).max(1);
    let shuffle_seed = rng::derive(cfg.seed, rng::tag::SHUFFLE);
    let noise_seed = rng::derive(cfg.seed, rng::tag::NOISE);
    let epoch_seed = rng::derive(cfg.seed, rng::tag::EPOCH);
    let mut order: Vec<usize> = Vec::new();
    let mut order_epoch = u64::MAX;
    let mut last_val = state.best_val;
    let started = Instant::now();
    let start_step = state.step;

    while state.step < cfg.steps {
        let epoch = state.step / steps_per_epoch;
        if epoch != order_epoch {
            order = train_idx.to_vec();
            order.shuffle(&mut rng::stream(shuffle_seed, epoch));
            order_epoch = epoch;
        }
        let k = (state.step % steps_per_epoch) as usize * batch % order.len();
        let idx: Vec<usize> = (0..batch).map(|j| order[(k + j) % order.len()]).collect();

        let losses = objective.loss(&model, &idx, &mut rng::stream(noise_seed, state.step));
        let terms: Vec<(&str, f64)> = losses.terms.iter().map(|(name, t)| (*name, nn::scalar(t.clone()))).collect();
        let (next, stats) = optimizer.step(model, losses.total);
        model = next;
        if let Some(ema) = &mut ema {
            ema.update(&model);
        }
        if !stats.loss.is_finite() || !stats.grad_norm.is_finite() {
            let detail: Vec<String> = terms.iter().map(|(n, v)| format!("{n} = {v}")).collect();
            return Err(Error::training(
                format!(
                    "training diverged at step {}: loss = {}, gradient norm = {}, lr = {} ({})",
                    state.step,
                    stats.loss,
                    stats.grad_norm,
                    stats.lr,
                    detail.join(", ")
                ),
                format!(
                    "lower the learning rate, set a gradient clip (optim.grad_clip_norm), or raise min_std; the last good checkpoint in {} is untouched and resumes with the new config",
                    dir.display()
                ),
            ));
        }
        state.step += 1;

        if state.step.is_multiple_of(cfg.log_every) {
            let mut row = serde_json::json!({ "step": state.step, "split": "train", "loss": stats.loss, "grad_norm": stats.grad_norm, "lr": stats.lr,
                "steps_per_s": (state.step - start_step) as f64 / started.elapsed().as_secs_f64() });
            for (name, v) in &terms {
                row[name] = serde_json::json!(v);
            }
            metrics.append(&row)?;
        }
        let epoch_end = state.step.is_multiple_of(steps_per_epoch);
        let last = state.step == cfg.steps;
        if epoch_end {
            let epoch = state.step / steps_per_epoch - 1;
            let end = objective.end_epoch(model, epoch, train_idx, &mut rng::stream(epoch_seed, epoch))?;
            model = end.model;
            if !end.metrics.is_empty() {
                let mut row = serde_json::json!({ "step": state.step, "split": "epoch", "epoch": epoch });
                for (name, v) in end.metrics {
                    row[name] = serde_json::json!(v);
                }
                metrics.append(&row)?;
            }
        }
        if (epoch_end || last) && !val_idx.is_empty() {
            let deployed = ema.as_ref().map_or(&model, Ema::module);
            let val = validate(objective, deployed, val_idx, batch, cfg.val_batches, noise_seed);
            metrics.append(&serde_json::json!({ "step": state.step, "split": "val", "loss": val }))?;
            if state.best_val.is_none_or(|best| val < best) {
                state.best_val = Some(val);
                state.best_step = Some(state.step);
                nn::save(deployed, dir.join(files::BEST))?;
            }
            last_val = Some(val);
        }
        if epoch_end || last {
            if let Some(ema) = &ema {
                nn::save(ema.module(), dir.join(files::EMA))?;
            }
            checkpoint(&model, &optimizer, &state, dir)?;
        }
        progress(&Progress {
            step: state.step,
            steps: cfg.steps,
            loss: stats.loss,
            val: last_val,
        });
    }
    if val_idx.is_empty() && !dir.join(files::BEST).exists() {
        // Without a validation set the latest weights are the best we know.
        nn::save(ema.as_ref().map_or(&model, Ema::module), dir.join(files::BEST))?;
    }
    Ok((model, state))
}

/// Mean loss over the first `batches` validation batches, with fixed noise, so that epochs compare.
fn validate<O: Objective>(objective: &O, model: &O::Model, val_idx: &[usize], batch: usize, batches: usize, noise_seed: u64) -> f64 {
    let mut rng = rng::stream(noise_seed ^ rng::tag::VALIDATION, 0);
    let losses: Vec<f64> = val_idx
        .chunks(batch)
        .take(batches.max(1))
        .map(|idx| nn::scalar(objective.loss(model, idx, &mut rng).total.detach()))
        .collect();
    losses.iter().sum::<f64>() / losses.len() as f64
}

/// Writes weights, optimizer state and loop state; the state file goes last, so a crash in
/// between leaves the previous checkpoint's state pointing at files that are at least as new.
fn checkpoint<M: Module>(model: &M, optimizer: &Optimizer, state: &TrainState, dir: &Path) -> Result<()> {
    nn::save(model, dir.join(files::LATEST))?;
    optimizer.save_state(model, dir.join(files::OPTIM))?;
    let text = serde_json::to_string_pretty(state).expect("plain data serialises");
    fsio::write_atomic(&dir.join(files::STATE), text.as_bytes())
}
