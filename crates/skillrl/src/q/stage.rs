//! The Q-learning stage of LDCQ and BCQ-H (thesis §4.3.2, Alg. 3; reference-spec.md §4–5): the
//! chunks and their latents, the support sets at the outcome states, and the prioritized-replay
//! loop around [`QLearner::update`].
//!
//! Two steps, each resumable in its own directory:
//!
//! 1. [`build_support`]: n latents per outcome state s_{t+H} from the diffusion prior (LDCQ) or
//!    the VAE's Gaussian prior (BCQ-H), on disk ([`SupportSet`]).
//! 2. [`train_q`]: every chunk becomes a transition (s_t, z, R, γ^H, done, s_{t+H}) with z the
//!    VAE posterior's mean (as the reference; §9 item 9) or, with `latents = "sample"`, a fresh
//!    draw from the posterior at every update (as Alg. 3), and R the γ-discounted in-chunk reward.
//!    Each step samples a batch by priority, gathers the support sets of its chunks, updates
//!    both Q-nets and writes the TD errors back as priorities.
//!
//! With the conservative term on ([`QLearnerConfig::conservative`]), step 1 also draws a set at
//! every chunk's first state s_t ([`Anchor::Start`]), from its own seed, and step 2 gathers it.
//!
//! # Discount and terminals
//!
//! The target is the thesis' y = R + γ^H·(1 − d)·max_k min_j Q_j^targ(s_{t+H}, z_k) with
//! R = Σ_{k<H} γ^k r_{t+k}, so that chunk targets telescope into the per-step γ-return. (The
//! reference sums rewards undiscounted and bootstraps with γ alone for maze, §9 item 5.) The done
//! flag d follows [`TerminalRule`].
//!
//! # Checkpoints and exact resume
//!
//! Every `checkpoint_every` steps and at the end, the learner (nets, targets, optimisers) and the
//! replay priorities go into a fresh directory `checkpoint-<step>`; then `state.json` is replaced
//! atomically to name that step, and older checkpoint directories are removed. A crash at any
//! point leaves `state.json` naming a complete checkpoint. Batch draws come from stream `step`
//! of the replay seed, sampled latents from stream `step` of their own seed, and the chunks,
//! their posteriors and the support sets are deterministic, so training N steps, stopping, and
//! resuming to N + M gives the same weights, bit for bit, as N + M steps in one go. A loss, Q-value or gradient that is not finite stops the stage with the
//! step and the values, before anything is written: the last checkpoint stays as it was.

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::learner::{QBatch, QLearner, QLearnerConfig};
use super::replay::Replay;
use super::support::{Anchor, SupportConfig, SupportProgress, SupportSet, SupportSource};
use crate::data::{ChunkSpec, Chunks, Dataset};
use crate::diffusion::train::{LatentPairs, LatentTarget};
use crate::error::{Error, Result};
use crate::fsio;
use crate::nn::{self, Device, Module};
use crate::rng::{self, Rng, tag};
use crate::run::MetricsLog;
use crate::skill::SkillVae;
use crate::train::{self, Progress, TrainState, files};

/// Which chunks end the episode for the Q target (no bootstrap).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TerminalRule {
    /// The chunk's done flag: its last action is a true terminal of the dataset
    /// ([`Chunks::done`]). Correct for every task; maze2d has no terminals, so every chunk
    /// bootstraps there.
    #[default]
    Dataset,
    /// The reference's maze rule: a chunk with any non-zero reward is terminal (as well as a
    /// dataset terminal). It makes reaching the goal region once the end of the task.
    MazeReward,
}

/// Everything the Q stage needs besides the dataset, the VAE and the support source. Plain data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct QStageConfig {
    /// The Q-nets, their optimisers, Polyak rate, target rule and replay buffer.
    pub learner: QLearnerConfig,
    /// How the support sets are generated.
    pub support: SupportConfig,
    /// Q updates in all. Default 100 000, the replay's default β-annealing length.
    pub steps: u64,
    /// Transitions per update (reference: 128).
    pub batch_size: usize,
    /// The per-step discount γ in (0, 1] (reference: 0.995). In-chunk rewards are discounted by
    /// γ^k and the bootstrap by γ^H (the thesis' target).
    pub gamma: f64,
    /// Rows between the chunk starts that become transitions (1 = every window, the reference).
    pub stride: usize,
    /// Which chunks are terminal.
    pub terminal: TerminalRule,
    /// The latent z of each transition (s_t, z): the posterior mean (the reference's PER path),
    /// or a fresh draw z ~ q_φ(z | τ) at every update (the thesis' Algorithm 3), which shows the
    /// Q-nets the spread of latents around each mean rather than the means alone.
    pub latents: LatentTarget,
    /// Steps between checkpoints (the last step always writes one). Reference: 3000 (maze).
    pub checkpoint_every: u64,
    /// Steps between metrics rows.
    pub log_every: u64,
    /// Seed of the Q-nets' weights, the replay draws and the support sets.
    pub seed: u64,
}

impl Default for QStageConfig {
    fn default() -> Self {
        QStageConfig {
            learner: QLearnerConfig::default(),
            support: SupportConfig::default(),
            steps: 100_000,
            batch_size: 128,
            gamma: 0.995,
            stride: 1,
            terminal: TerminalRule::Dataset,
            latents: LatentTarget::Mean,
            checkpoint_every: 3000,
            log_every: 50,
            seed: 0,
        }
    }
}

impl QStageConfig {
    /// Checks every value.
    pub fn validate(&self) -> Result<()> {
        self.learner.validate()?;
        self.support.validate()?;
        let positive = [
            ("steps", self.steps),
            ("batch_size", self.batch_size as u64),
            ("checkpoint_every", self.checkpoint_every),
            ("log_every", self.log_every),
        ];
        crate::error::require_positive(
            "Q stage",
            &positive,
            "defaults: steps 100000, batch_size 128, checkpoint_every 3000, log_every 50",
        )?;
        if !(self.gamma > 0.0 && self.gamma <= 1.0) {
            return Err(Error::config(
                format!("Q stage `gamma` must be in (0, 1], got {}", self.gamma),
                "use 0.995 (the reference)",
            ));
        }
        if self.stride == 0 {
            return Err(Error::config("Q stage `stride` is 0", "use 1 (every window) or more"));
        }
        Ok(())
    }

    /// The chunks that become transitions for a VAE of horizon `horizon`: γ-discounted rewards,
    /// with the done windows that end at true terminals.
    pub fn chunk_spec(&self, horizon: usize) -> ChunkSpec {
        ChunkSpec {
            stride: self.stride,
            gamma: self.gamma,
            terminal_windows: true,
            ..ChunkSpec::new(horizon)
        }
    }

    /// The seed of the support sets at `anchor` (chunk i draws from stream i of it).
    pub fn support_seed(&self, anchor: Anchor) -> u64 {
        let seed = rng::derive(self.seed, tag::PRIOR);
        match anchor {
            Anchor::Outcome => seed,
            // Any tag gives the start sets a stream of their own; INIT is the one they were
            // first drawn with.
            Anchor::Start => rng::derive(seed, tag::INIT),
        }
    }
}

/// Generates (or resumes, or opens) the support sets of the Q stage's chunks at their `anchor`
/// states into `dir`: the `support` stage at [`Anchor::Outcome`].
pub fn build_support(
    dataset: &Dataset,
    vae: &SkillVae,
    source: &SupportSource<'_>,
    cfg: &QStageConfig,
    anchor: Anchor,
    dir: &Path,
    progress: &mut dyn FnMut(&SupportProgress),
) -> Result<SupportSet> {
    cfg.validate()?;
    if source.z_dim() != vae.z_dim() {
        return Err(Error::config(
            format!(
                "the {} support source draws {}-dimensional latents, the skill model has z_dim {}",
                source.name(),
                source.z_dim(),
                vae.z_dim()
            ),
            "use the prior trained on this run's VAE",
        ));
    }
    let chunks = Chunks::new(dataset, &cfg.chunk_spec(vae.horizon()))?;
    SupportSet::build(anchor, &chunks, source, &cfg.support, cfg.support_seed(anchor), dir, progress)
}

/// Name of the directory of the checkpoint taken after `step` updates.
pub fn checkpoint_dir(dir: &Path, step: u64) -> PathBuf {
    dir.join(format!("checkpoint-{step}"))
}

/// File of the replay priorities inside a checkpoint directory.
pub const REPLAY_FILE: &str = "replay.per";

/// The learner of the stage's last checkpoint in `dir`, with its state. `None` if the stage has
/// not written one yet.
pub fn load_checkpoint(cfg: &QStageConfig, dir: &Path, device: &Device) -> Result<Option<(QLearner, TrainState)>> {
    let Some(state) = train::read_state(dir)? else {
        return Ok(None);
    };
    let learner = QLearner::load(&cfg.learner, checkpoint_dir(dir, state.step), device)?;
    if learner.updates() != state.step {
        return Err(Error::config(
            format!(
                "{}: the learner has {} updates, the stage state says {}",
                checkpoint_dir(dir, state.step).display(),
                learner.updates(),
                state.step
            ),
            format!("the checkpoint is damaged: delete {} to retrain the stage", dir.display()),
        ));
    }
    Ok(Some((learner, state)))
}

/// The trained learner of the stage in `dir` (what a policy scores with), or an error that says
/// how to get one.
pub fn trained_learner(cfg: &QStageConfig, dir: &Path, device: &Device) -> Result<QLearner> {
    load_checkpoint(cfg, dir, device)?.map(|(learner, _)| learner).ok_or_else(|| {
        Error::config(
            format!("{} holds no trained Q stage (no {})", dir.display(), files::STATE),
            "train it first: rerun the same `skillrl train` command, which resumes",
        )
    })
}

/// The transitions of the Q stage, gathered into batches.
struct Transitions<'a> {
    chunks: Chunks<'a>,
    /// s_t `[N, S]` and the posteriors of z `[N, Z]`.
    pairs: LatentPairs,
    latents: LatentTarget,
    dones: Vec<bool>,
    discount: f32,
}

impl Transitions<'_> {
    /// Transitions `idx` into `out`, with their support sets at the outcome states and, where
    /// given, at their own states; `rng` draws the latents where they are sampled.
    fn batch(
        &self,
        idx: &[usize],
        support: &mut SupportSet,
        start: Option<&mut SupportSet>,
        rng: &mut Rng,
        out: &mut QBatch,
    ) -> Result<()> {
        let (s, z) = (self.chunks.obs_dim(), self.pairs.z_dim);
        out.state_dim = s;
        out.z_dim = z;
        out.n_support = support.samples();
        out.states = LatentPairs::rows(&self.pairs.conditions, s, idx);
        out.latents = self.pairs.latents(idx, self.latents, rng);
        out.rewards = idx.iter().map(|&i| self.chunks.reward(i)).collect();
        out.discounts = vec![self.discount; idx.len()];
        out.dones = idx.iter().map(|&i| self.dones[i]).collect();
        out.next_states = idx.iter().flat_map(|&i| self.chunks.outcome_state(i)).copied().collect();
        out.support.clear();
        support.gather(idx, &mut out.support)?;
        out.start_support.clear();
        start.map_or(Ok(()), |set| set.gather(idx, &mut out.start_support))
    }
}

/// Trains (or resumes) the Q-nets on `dataset`'s chunks, with the support sets `support` (built by
/// [`build_support`] with the same `cfg`) and, for the conservative term, `start_support` (the
/// same at [`Anchor::Start`]), checkpointing into `dir`. Returns the learner and the final state.
pub fn train_q(
    dataset: &Dataset,
    vae: &SkillVae,
    support: &mut SupportSet,
    mut start_support: Option<&mut SupportSet>,
    cfg: &QStageConfig,
    dir: &Path,
    progress: &mut dyn FnMut(&Progress),
) -> Result<(QLearner, TrainState)> {
    cfg.validate()?;
    let chunks = Chunks::new(dataset, &cfg.chunk_spec(vae.horizon()))?;
    check_sets(cfg, support, start_support.as_deref())?;
    support.check_chunks(&chunks)?;
    if let Some(set) = start_support.as_deref() {
        set.check_chunks(&chunks)?;
    }
    if support.z_dim() != vae.z_dim() {
        return Err(Error::config(
            format!(
                "the support set holds {}-dimensional latents, the skill model has z_dim {}",
                support.z_dim(),
                vae.z_dim()
            ),
            "regenerate the support set (the `support` stage) from this run's VAE and prior",
        ));
    }
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let device = nn::device();
    let (mut learner, mut state, mut replay) = match load_checkpoint(cfg, dir, &device)? {
        Some((learner, state)) => {
            let replay = Replay::load(&cfg.learner.replay, checkpoint_dir(dir, state.step).join(REPLAY_FILE))?;
            (learner, state, replay)
        }
        None => (
            QLearner::new(
                &cfg.learner,
                dataset.obs_dim(),
                vae.z_dim(),
                rng::derive(cfg.seed, tag::INIT),
                &device,
            )?,
            TrainState::default(),
            Replay::new(&cfg.learner.replay, chunks.len())?,
        ),
    };
    if state.step >= cfg.steps {
        return Ok((learner, state));
    }
    if replay.len() != chunks.len() {
        return Err(Error::config(
            format!(
                "the checkpoint's replay buffer has {} items, the Q stage has {} chunks",
                replay.len(),
                chunks.len()
            ),
            format!(
                "the checkpoint was made for another dataset or stride: delete {} to retrain",
                dir.display()
            ),
        ));
    }
    let transitions = Transitions {
        // Off autodiff, so that the encoder's forward passes leave no graph entries for the Q
        // updates' backward passes to sweep (see `SupportSource::sample`).
        pairs: LatentPairs::encode(
            &vae.valid(),
            &chunks,
            &(0..chunks.len()).collect::<Vec<_>>(),
            &device.clone().without_autodiff(),
        ),
        dones: (0..chunks.len())
            .map(|i| match cfg.terminal {
                TerminalRule::Dataset => chunks.done(i),
                TerminalRule::MazeReward => chunks.done(i) || chunks.step_rewards(i).iter().any(|&r| r != 0.0),
            })
            .collect(),
        latents: cfg.latents,
        discount: chunks.discount() as f32,
        chunks,
    };
    let mut metrics = MetricsLog::open(&dir.join(files::METRICS), state.step)?;
    let sample_seed = rng::derive(cfg.seed, tag::SHUFFLE);
    let latent_seed = rng::derive(cfg.seed, tag::NOISE);
    let started = Instant::now();
    let start_step = state.step;
    // The step of the checkpoint `state.json` names (0: none yet).
    let mut last_checkpoint = state.step;
    let mut batch = QBatch::default();

    while state.step < cfg.steps {
        let step = state.step;
        let (idx, weights) = replay.sample(cfg.batch_size, step, &mut rng::stream(sample_seed, step));
        transitions.batch(
            &idx,
            support,
            start_support.as_deref_mut(),
            &mut rng::stream(latent_seed, step),
            &mut batch,
        )?;
        let update = learner
            .update(&batch, &weights)
            .and_then(|u| replay.update(&idx, &u.td0, &u.td1).map(|()| u))
            .map_err(|e| diverged(e, step, dir, last_checkpoint))?;
        state.step += 1;

        if state.step.is_multiple_of(cfg.log_every) {
            let td = update.td0.iter().chain(&update.td1).map(|d| f64::from(d.abs()));
            let (td_sum, td_max) = td.fold((0.0, 0.0f64), |(s, m), d| (s + d, m.max(d)));
            let weight_mean = weights.iter().map(|&w| f64::from(w)).sum::<f64>() / weights.len() as f64;
            metrics.append(&serde_json::json!({
                "step": state.step, "split": "train",
                "loss": 0.5 * (update.loss0 + update.loss1), "loss0": update.loss0, "loss1": update.loss1,
                "q_mean": update.q_mean, "target_mean": update.target_mean, "conservative": update.conservative,
                "td_abs_mean": td_sum / (2 * idx.len()) as f64, "td_abs_max": td_max,
                "grad_norm0": update.grad_norm0, "grad_norm1": update.grad_norm1,
                "beta": cfg.learner.replay.beta(step), "weight_mean": weight_mean, "lr": learner.lr(),
                "steps_per_s": (state.step - start_step) as f64 / started.elapsed().as_secs_f64(),
            }))?;
        }
        if state.step.is_multiple_of(cfg.checkpoint_every) || state.step == cfg.steps {
            checkpoint(&learner, &replay, &state, dir)?;
            last_checkpoint = state.step;
        }
        progress(&Progress {
            step: state.step,
            steps: cfg.steps,
            loss: 0.5 * (update.loss0 + update.loss1),
            val: None,
        });
    }
    Ok((learner, state))
}

/// Fails unless `support` is drawn at the outcome states and, exactly when the conservative term
/// is on, `start` at the first states with the same z_dim; and unless both were drawn with the
/// seed and the count of latents that `cfg` gives them.
fn check_sets(cfg: &QStageConfig, support: &SupportSet, start: Option<&SupportSet>) -> Result<()> {
    let regenerate = "regenerate the support sets (the `support` stage, and `start-support` in the Q stage's directory)";
    if support.anchor() != Anchor::Outcome {
        return Err(Error::config(
            "the Q stage's support set is drawn at the chunks' first states, not their outcome states",
            regenerate,
        ));
    }
    match (cfg.learner.conservative > 0.0, start) {
        (true, None) => Err(Error::config(
            "the conservative term is on (`q.learner.conservative` > 0) but no support set at the chunks' first states was given",
            "build one with build_support(…, Anchor::Start, …); `skillrl run` does",
        )),
        (false, Some(_)) => Err(Error::config(
            "a support set at the chunks' first states was given but the conservative term is off",
            "set `q.learner.conservative` > 0, or pass none",
        )),
        (true, Some(set)) if set.anchor() != Anchor::Start || set.z_dim() != support.z_dim() => Err(Error::config(
            format!(
                "the start-state support set holds {}-dimensional latents drawn at the {:?} states, the outcome set {}-dimensional ones",
                set.z_dim(),
                set.anchor(),
                support.z_dim()
            ),
            regenerate,
        )),
        _ => Ok(()),
    }?;
    // A set is part of the stage's config: one linked from a run of another `q.seed` would train
    // a stage that its own config cannot reproduce.
    for set in std::iter::once(support).chain(start) {
        let seed = cfg.support_seed(set.anchor());
        if set.seed() != seed || set.samples() != cfg.support.samples {
            return Err(Error::config(
                format!(
                    "the support set at the {:?} states was drawn with seed {} and {} latents per chunk; this Q stage's config draws its sets with seed {seed} (from `q.seed`) and {} latents (`q.support.samples`)",
                    set.anchor(),
                    set.seed(),
                    set.samples(),
                    cfg.support.samples
                ),
                format!("{regenerate}, or train with the `q.seed` and `q.support` that drew them"),
            ));
        }
    }
    Ok(())
}

/// A failed update as the stage reports it: the step, what the learner said, and where the
/// intact checkpoint is.
fn diverged(e: Error, step: u64, dir: &Path, checkpoint: u64) -> Error {
    let resume = if checkpoint > 0 {
        format!("the checkpoint of step {checkpoint} in {} is untouched and resumes", dir.display())
    } else {
        format!("no checkpoint was written yet in {}", dir.display())
    };
    match e {
        Error::Training { what, fix } => Error::training(format!("Q stage stopped at step {step}: {what}"), format!("{fix}; {resume}")),
        other => other,
    }
}

/// Writes the learner and the replay priorities into `checkpoint-<step>`, then points
/// `state.json` at it, then removes every other checkpoint directory.
fn checkpoint(learner: &QLearner, replay: &Replay, state: &TrainState, dir: &Path) -> Result<()> {
    let target = checkpoint_dir(dir, state.step);
    learner.save(&target)?;
    replay.save(target.join(REPLAY_FILE))?;
    let text = serde_json::to_string_pretty(state).expect("plain data serialises");
    fsio::write_atomic(&dir.join(files::STATE), text.as_bytes())?;
    let entries = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    for entry in entries.flatten() {
        let path = entry.path();
        let stale = entry.file_name().to_str().is_some_and(|n| n.starts_with("checkpoint-")) && path != target;
        if stale && path.is_dir() {
            std::fs::remove_dir_all(&path).map_err(|e| Error::io(&path, e))?;
        }
    }
    Ok(())
}
