//! Optimisation: Adam/AdamW with PyTorch's defaults and semantics, global-norm gradient
//! clipping, learning-rate schedules, exact save/resume, and an exponential moving average of
//! weights.
//!
//! # Why not burn's clipping
//!
//! burn's `GradientClippingConfig::Norm` clips **each parameter tensor separately** (the
//! module optimiser calls `clip_gradient` on one gradient at a time). PyTorch's
//! `clip_grad_norm_`, which the reference uses (max norm 1.0 per Q-net), rescales all gradients
//! together by the norm of their concatenation. [`clip_grad_norm`] does the latter.
//!
//! # Resume
//!
//! burn keys optimiser state by [`ParamId`], a random id per parameter that safetensors does not
//! store. [`Optimizer::state_bytes`] therefore records which id each parameter *path* had, and
//! [`Optimizer::load_state`] gives the freshly loaded module those ids back, so moments and step
//! counts re-attach to the right tensors.

use std::collections::{BTreeMap, HashSet};
use std::path::Path;

use burn::optim::decay::WeightDecayConfig;
use burn::optim::{AdamConfig, AdamWConfig, ModuleOptimizer};
use burn::tensor::Bytes;
use serde::{Deserialize, Serialize};

use super::{GradientsParams, Module, ModuleMapper, ModuleVisitor, Param, ParamId, Tensor, scalar};
use crate::error::{Error, Result};

/// Which update rule.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OptimKind {
    /// `torch.optim.Adam`: weight decay, if any, is an L2 term added to the gradient.
    Adam,
    /// `torch.optim.AdamW`: decoupled weight decay, θ ← θ·(1 − lr·wd) before the Adam step.
    #[serde(rename = "adamw")]
    AdamW,
}

/// Learning rate as a function of the optimiser step `s` (0 for the first update), as a
/// multiple of the base `lr`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Schedule {
    /// Always 1.
    Constant,
    /// Linear warm-up then half-cosine decay to `final_fraction`:
    /// `(s+1)/warmup_steps` for `s < warmup_steps`; then with
    /// `p = min(1, (s − warmup_steps)/(total_steps − warmup_steps))`,
    /// `final_fraction + (1 − final_fraction)·½(1 + cos πp)`; flat at `final_fraction` after
    /// `total_steps`. The warm-up counts from `1/warmup_steps` so that no step is wasted at lr 0.
    Cosine {
        /// Steps of linear warm-up (0 for none).
        warmup_steps: u64,
        /// Step at which the decay reaches `final_fraction`; greater than `warmup_steps`.
        total_steps: u64,
        /// Final multiple of the base lr, in [0, 1].
        final_fraction: f64,
    },
    /// `min(1, (s+1)/warmup_steps)`, then constant.
    LinearWarmup {
        /// Steps to reach the base lr; at least 1.
        warmup_steps: u64,
    },
    /// `gamma^⌊s/every_steps⌋`: `torch.optim.lr_scheduler.StepLR` counted in optimiser steps
    /// (the reference's Q-nets: every 50 epochs, γ 0.3, so `every_steps` = 50 × steps/epoch).
    Step {
        /// Steps between decays; at least 1.
        every_steps: u64,
        /// Factor per decay, > 0.
        gamma: f64,
    },
    /// The reference diffusion schedule, quirk included (reference-spec.md §3.4):
    /// `1 + cos(π·e/half_period_epochs)` with epoch `e = ⌊s/epoch_steps⌋`, i.e. 2× the base lr at
    /// the start, 0 at `e = half_period_epochs`, rising again afterwards (there is no ½ factor and
    /// the period is 2·half_period_epochs). With base lr 1e-4 and 75 this is the reference.
    ReferenceCosine {
        /// Optimiser steps per epoch (the lr is constant within an epoch); at least 1.
        epoch_steps: u64,
        /// Epochs from the peak to 0 (75 in the reference); at least 1.
        half_period_epochs: u64,
    },
}

impl Schedule {
    /// The lr multiple at step `s` (0-based).
    pub fn factor(&self, s: u64) -> f64 {
        match *self {
            Schedule::Constant => 1.0,
            Schedule::Cosine {
                warmup_steps,
                total_steps,
                final_fraction,
            } => {
                if s < warmup_steps {
                    (s + 1) as f64 / warmup_steps as f64
                } else {
                    let p = ((s - warmup_steps) as f64 / (total_steps - warmup_steps) as f64).min(1.0);
                    final_fraction + (1.0 - final_fraction) * 0.5 * (1.0 + (std::f64::consts::PI * p).cos())
                }
            }
            Schedule::LinearWarmup { warmup_steps } => ((s + 1) as f64 / warmup_steps as f64).min(1.0),
            Schedule::Step { every_steps, gamma } => gamma.powf((s / every_steps) as f64),
            Schedule::ReferenceCosine {
                epoch_steps,
                half_period_epochs,
            } => {
                let e = (s / epoch_steps) as f64;
                1.0 + (std::f64::consts::PI * e / half_period_epochs as f64).cos()
            }
        }
    }

    fn validate(&self) -> Result<()> {
        let bad = |what: String, fix: &str| Err(Error::config(what, fix));
        match *self {
            Schedule::Constant => Ok(()),
            Schedule::Cosine {
                warmup_steps,
                total_steps,
                final_fraction,
            } => {
                if total_steps <= warmup_steps {
                    return bad(
                        format!("cosine schedule total_steps ({total_steps}) must exceed warmup_steps ({warmup_steps})"),
                        "set total_steps to the planned number of optimiser steps",
                    );
                }
                if !(0.0..=1.0).contains(&final_fraction) {
                    return bad(
                        format!("cosine schedule final_fraction must be in [0, 1], got {final_fraction}"),
                        "use e.g. 0 (decay to zero) or 0.1",
                    );
                }
                Ok(())
            }
            Schedule::LinearWarmup { warmup_steps: 0 } => bad(
                "linear warm-up needs warmup_steps ≥ 1, got 0".into(),
                "use schedule constant for no warm-up",
            ),
            Schedule::LinearWarmup { .. } => Ok(()),
            Schedule::Step { every_steps, gamma } => {
                if every_steps == 0 {
                    return bad(
                        "step schedule needs every_steps ≥ 1, got 0".into(),
                        "set every_steps, e.g. 50 × steps per epoch",
                    );
                }
                if !(gamma.is_finite() && gamma > 0.0) {
                    return bad(format!("step schedule gamma must be finite and > 0, got {gamma}"), "use e.g. 0.3");
                }
                Ok(())
            }
            Schedule::ReferenceCosine {
                epoch_steps,
                half_period_epochs,
            } => {
                if epoch_steps == 0 || half_period_epochs == 0 {
                    return bad(
                        format!(
                            "reference cosine schedule needs epoch_steps and half_period_epochs ≥ 1, got {epoch_steps} and {half_period_epochs}"
                        ),
                        "set epoch_steps to ⌊N/batch⌋ and half_period_epochs to 75 (the reference)",
                    );
                }
                Ok(())
            }
        }
    }
}

/// Optimiser settings. Plain data; defaults are PyTorch's Adam (lr 1e-3, betas (0.9, 0.999),
/// eps 1e-8, no weight decay), no clipping, constant lr. burn's own default eps is 1e-5; the
/// reference is PyTorch, hence 1e-8.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct OptimConfig {
    /// Update rule.
    pub kind: OptimKind,
    /// Base learning rate (the schedule multiplies it).
    pub lr: f64,
    /// (β1, β2), each in [0, 1).
    pub betas: (f64, f64),
    /// ε added to √v̂, > 0.
    pub eps: f64,
    /// Weight decay (L2 for Adam, decoupled for AdamW), ≥ 0.
    pub weight_decay: f64,
    /// Clip the global gradient norm (over all parameters together, as `clip_grad_norm_`) to
    /// this value before each update.
    pub grad_clip_norm: Option<f64>,
    /// Learning-rate schedule over optimiser steps.
    pub schedule: Schedule,
}

impl Default for OptimConfig {
    fn default() -> Self {
        OptimConfig {
            kind: OptimKind::Adam,
            lr: 1e-3,
            betas: (0.9, 0.999),
            eps: 1e-8,
            weight_decay: 0.0,
            grad_clip_norm: None,
            schedule: Schedule::Constant,
        }
    }
}

impl OptimConfig {
    /// PyTorch-default Adam at learning rate `lr`.
    pub fn adam(lr: f64) -> Self {
        OptimConfig { lr, ..Default::default() }
    }

    /// Checks every range (see the field docs).
    pub fn validate(&self) -> Result<()> {
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return Err(Error::config(
                format!("optimiser lr must be finite and > 0, got {}", self.lr),
                "use e.g. 1e-3",
            ));
        }
        let (b1, b2) = self.betas;
        if !((0.0..1.0).contains(&b1) && (0.0..1.0).contains(&b2)) {
            return Err(Error::config(
                format!("optimiser betas must each be in [0, 1), got ({b1}, {b2})"),
                "use (0.9, 0.999), PyTorch's default",
            ));
        }
        if !(self.eps.is_finite() && self.eps > 0.0) {
            return Err(Error::config(
                format!("optimiser eps must be finite and > 0, got {}", self.eps),
                "use 1e-8 (PyTorch)",
            ));
        }
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            return Err(Error::config(
                format!("optimiser weight_decay must be finite and ≥ 0, got {}", self.weight_decay),
                "use 0 for none",
            ));
        }
        if let Some(c) = self.grad_clip_norm
            && !(c.is_finite() && c > 0.0)
        {
            return Err(Error::config(
                format!("grad_clip_norm must be finite and > 0, got {c}"),
                "use e.g. 1.0, or leave it unset for no clipping",
            ));
        }
        self.schedule.validate()
    }

    /// The learning rate of step `s` (0-based).
    pub fn lr_at(&self, s: u64) -> f64 {
        self.lr * self.schedule.factor(s)
    }

    fn build(&self) -> ModuleOptimizer {
        let (b1, b2) = self.betas;
        match self.kind {
            OptimKind::Adam => AdamConfig::new()
                .with_beta_1(b1 as f32)
                .with_beta_2(b2 as f32)
                .with_epsilon(self.eps as f32)
                .with_weight_decay((self.weight_decay > 0.0).then(|| WeightDecayConfig::new(self.weight_decay as f32)))
                .init(),
            OptimKind::AdamW => AdamWConfig::new()
                .with_beta_1(b1 as f32)
                .with_beta_2(b2 as f32)
                .with_epsilon(self.eps as f32)
                .with_weight_decay(self.weight_decay as f32)
                .init(),
        }
    }
}

/// What one update did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepStats {
    /// The loss value (NaN for [`Optimizer::step_grads`], which never sees the loss).
    pub loss: f64,
    /// Global L2 norm of the gradients before clipping (what `clip_grad_norm_` returns).
    pub grad_norm: f64,
    /// Learning rate used for this update.
    pub lr: f64,
}

/// Adam/AdamW for one module: owns burn's optimiser state, counts steps, applies the schedule
/// and clipping.
#[derive(Clone)]
pub struct Optimizer {
    config: OptimConfig,
    inner: ModuleOptimizer,
    steps: u64,
}

impl std::fmt::Debug for Optimizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Optimizer")
            .field("config", &self.config)
            .field("steps", &self.steps)
            .finish()
    }
}

/// Start of a state blob from [`Optimizer::state_bytes`].
const STATE_MAGIC: &[u8; 8] = b"SKRLOPT1";

/// The header of a state blob: everything but burn's own record.
#[derive(Serialize, Deserialize)]
struct StateHeader {
    kind: OptimKind,
    steps: u64,
    /// Parameter path → (burn ParamId, shape) at save time.
    params: BTreeMap<String, (u64, Vec<usize>)>,
}

impl Optimizer {
    /// A fresh optimiser (step 0, no moments).
    pub fn new(config: OptimConfig) -> Result<Self> {
        config.validate()?;
        let inner = config.build();
        Ok(Optimizer { config, inner, steps: 0 })
    }

    /// The settings.
    pub fn config(&self) -> &OptimConfig {
        &self.config
    }

    /// Updates taken so far.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// The learning rate the next update will use.
    pub fn lr(&self) -> f64 {
        self.config.lr_at(self.steps)
    }

    /// Backpropagates `loss` (one element) into `module`'s parameters, clips, and updates.
    /// Returns the updated module.
    pub fn step<M: Module>(&mut self, module: M, loss: Tensor<1>) -> (M, StepStats) {
        let value = scalar(loss.clone());
        let grads = GradientsParams::from_grads(loss.backward(), &module);
        self.update(module, grads, value)
    }

    /// Updates `module` from gradients already extracted (e.g. with
    /// `GradientsParams::from_module(&mut loss.backward(), &module)` when one backward pass feeds
    /// several modules).
    pub fn step_grads<M: Module>(&mut self, module: M, grads: GradientsParams) -> (M, StepStats) {
        self.update(module, grads, f64::NAN)
    }

    fn update<M: Module>(&mut self, module: M, mut grads: GradientsParams, loss: f64) -> (M, StepStats) {
        let lr = self.lr();
        let grad_norm = match self.config.grad_clip_norm {
            Some(max) => clip_grad_norm(&module, &mut grads, max),
            None => grad_norm(&module, &grads),
        };
        let module = self.inner.step(lr, module, grads);
        self.steps += 1;
        (module, StepStats { loss, grad_norm, lr })
    }

    /// The full optimiser state (step counter, Adam moments and per-parameter step counts) as
    /// bytes, for an exact resume with [`load_state`](Self::load_state). `module` is the module
    /// this optimiser steps, in its current state.
    pub fn state_bytes<M: Module>(&self, module: &M) -> Result<Vec<u8>> {
        let header = StateHeader {
            kind: self.config.kind,
            steps: self.steps,
            params: param_table(module),
        };
        let header = serde_json::to_vec(&header)
            .map_err(|e| Error::config(format!("cannot encode optimiser state: {e}"), "report this as a bug"))?;
        let record = self
            .inner
            .into_bytes()
            .map_err(|e| Error::config(format!("cannot encode optimiser state: {e}"), "report this as a bug"))?;
        let mut out = Vec::with_capacity(16 + header.len() + record.len());
        out.extend_from_slice(STATE_MAGIC);
        out.extend_from_slice(&(header.len() as u64).to_le_bytes());
        out.extend_from_slice(&header);
        out.extend_from_slice(&record);
        Ok(out)
    }

    /// Restores the state saved by [`state_bytes`](Self::state_bytes) and re-attaches it to
    /// `module` (typically just loaded from a checkpoint), which is returned with the parameter
    /// ids the state refers to. `origin` names the bytes in errors.
    pub fn load_state<M: Module>(&mut self, bytes: &[u8], module: M, origin: &Path) -> Result<M> {
        let file = origin.display();
        let corrupt = |what: String| {
            Error::config(
                format!("{file}: not a skillrl optimiser state ({what})"),
                "point to the optimiser file saved next to the checkpoint; it may be truncated",
            )
        };
        if bytes.len() < 16 || &bytes[..8] != STATE_MAGIC {
            return Err(corrupt("bad header".into()));
        }
        let len = u64::from_le_bytes(bytes[8..16].try_into().expect("8 bytes")) as usize;
        let body = &bytes[16..];
        if body.len() < len {
            return Err(corrupt("header runs past the end".into()));
        }
        let header: StateHeader = serde_json::from_slice(&body[..len]).map_err(|e| corrupt(e.to_string()))?;
        if header.kind != self.config.kind {
            return Err(Error::config(
                format!(
                    "{file}: optimiser state was saved by {:?} but this optimiser is {:?}",
                    header.kind, self.config.kind
                ),
                "resume with the optimiser kind of the original run",
            ));
        }
        let current = param_table(&module);
        for (path, (_, shape)) in &header.params {
            match current.get(path) {
                None => {
                    return Err(Error::config(
                        format!("{file}: optimiser state has parameter `{path}` that the model lacks"),
                        "resume with the model config of the original run",
                    ));
                }
                Some((_, now)) if now != shape => {
                    return Err(Error::config(
                        format!("{file}: parameter `{path}` has shape {shape:?} in the optimiser state but {now:?} in the model"),
                        "resume with the model config of the original run",
                    ));
                }
                Some(_) => {}
            }
        }
        if let Some(path) = current.keys().find(|p| !header.params.contains_key(*p)) {
            return Err(Error::config(
                format!("{file}: model parameter `{path}` is missing from the optimiser state"),
                "resume with the model config of the original run",
            ));
        }
        let record = Bytes::from_bytes_vec(body[len..].to_vec());
        let inner = self.config.build().from_bytes(record).map_err(|e| corrupt(e.to_string()))?;
        let ids = header.params.into_iter().map(|(path, (id, _))| (path, id)).collect();
        let module = module.map(&mut Reassign { path: Vec::new(), ids });
        self.inner = inner;
        self.steps = header.steps;
        Ok(module)
    }

    /// [`state_bytes`](Self::state_bytes) written atomically to `path`.
    pub fn save_state<M: Module>(&self, module: &M, path: impl AsRef<Path>) -> Result<()> {
        crate::fsio::write_atomic(path.as_ref(), &self.state_bytes(module)?)
    }

    /// [`load_state`](Self::load_state) from the file at `path`.
    pub fn load_state_file<M: Module>(&mut self, path: impl AsRef<Path>, module: M) -> Result<M> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        self.load_state(&bytes, module, path)
    }
}

/// Path → (id, shape) of every float parameter.
fn param_table<M: Module>(module: &M) -> BTreeMap<String, (u64, Vec<usize>)> {
    struct Table {
        path: Vec<String>,
        out: BTreeMap<String, (u64, Vec<usize>)>,
    }
    impl ModuleVisitor for Table {
        fn enter_module(&mut self, name: &str, _: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.out.insert(self.path.join("."), (param.id.val(), param.lazy_shape().to_vec()));
        }
    }
    let mut t = Table {
        path: Vec::new(),
        out: BTreeMap::new(),
    };
    module.visit(&mut t);
    t.out
}

/// Gives each float parameter the id recorded for its path.
struct Reassign {
    path: Vec<String>,
    ids: BTreeMap<String, u64>,
}

impl ModuleMapper for Reassign {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.path.pop();
    }
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        match self.ids.get(&self.path.join(".")) {
            Some(&id) => {
                let (_, value, mapper) = param.consume();
                Param::from_mapped_value(ParamId::from(id), value, mapper)
            }
            None => param,
        }
    }
}

/// Global L2 norm of `module`'s gradients in `grads`: √(Σ over parameters Σ g²). Parameters
/// without a gradient count as zero; a parameter shared by several fields counts once.
pub fn grad_norm<M: Module>(module: &M, grads: &GradientsParams) -> f64 {
    struct SumSq<'a> {
        grads: &'a GradientsParams,
        seen: HashSet<ParamId>,
        total: Option<Tensor<1>>,
    }
    impl ModuleVisitor for SumSq<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if !self.seen.insert(param.id) {
                return;
            }
            if let Some(g) = self.grads.get::<D>(param.id) {
                // Summed on the device, read back once.
                let s = g.square().sum();
                self.total = Some(match self.total.take() {
                    Some(t) => t + s,
                    None => s,
                });
            }
        }
    }
    let mut v = SumSq {
        grads,
        seen: HashSet::new(),
        total: None,
    };
    module.visit(&mut v);
    v.total.map_or(0.0, |t| scalar(t).sqrt())
}

/// PyTorch's `clip_grad_norm_(params, max_norm)`: if the global norm exceeds `max_norm`, scales
/// every gradient by `max_norm / (norm + 1e-6)`. Returns the norm before clipping.
pub fn clip_grad_norm<M: Module>(module: &M, grads: &mut GradientsParams, max_norm: f64) -> f64 {
    struct Scale<'a> {
        grads: &'a mut GradientsParams,
        seen: HashSet<ParamId>,
        factor: f64,
    }
    impl ModuleVisitor for Scale<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if self.seen.insert(param.id)
                && let Some(g) = self.grads.remove::<D>(param.id)
            {
                self.grads.register::<D>(param.id, g.mul_scalar(self.factor));
            }
        }
    }
    let norm = grad_norm(module, grads);
    let factor = max_norm / (norm + 1e-6);
    // torch multiplies by the factor clamped to 1; multiplying by exactly 1 changes nothing, so
    // skip the pass. A NaN norm also skips it: the gradients are already NaN.
    if factor < 1.0 {
        let mut s = Scale {
            grads,
            seen: HashSet::new(),
            factor,
        };
        module.visit(&mut s);
    }
    norm
}

/// Exponential moving average of a module's weights: after each [`update`](Self::update),
/// `θ_ema ← decay·θ_ema + (1 − decay)·θ`, PyTorch-Polyak style (the reference's target nets:
/// "tau" 0.995 means decay 0.995).
///
/// The average starts as a copy of the module given to [`new`](Self::new). Its parameters never
/// require gradients, so it can serve as a target network without leaking gradients into the
/// live module; save it with [`checkpoint::save`](super::checkpoint::save) and resume with
/// `Ema::new(&loaded, decay)`.
#[derive(Debug, Clone)]
pub struct Ema<M: Module> {
    decay: f64,
    shadow: M,
    updates: u64,
}

impl<M: Module> Ema<M> {
    /// An average that starts at `module`'s weights. `decay` in [0, 1].
    pub fn new(module: &M, decay: f64) -> Result<Self> {
        if !(0.0..=1.0).contains(&decay) {
            return Err(Error::config(
                format!("EMA decay must be in [0, 1], got {decay}"),
                "use e.g. 0.995 (the reference's target-network tau)",
            ));
        }
        // `no_grad` re-wraps every parameter, so the copy shares no autodiff leaf with `module`.
        let shadow = module.clone().no_grad();
        Ok(Ema { decay, shadow, updates: 0 })
    }

    /// Folds `module`'s current weights into the average. `module` must have the architecture of
    /// the one the average started from.
    pub fn update(&mut self, module: &M) {
        struct Collect(Vec<Tensor<1>>);
        impl ModuleVisitor for Collect {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                let v = param.val().inner();
                let n = v.shape().num_elements();
                self.0.push(v.reshape([n]));
            }
        }
        struct Blend {
            live: std::vec::IntoIter<Tensor<1>>,
            decay: f64,
        }
        impl ModuleMapper for Blend {
            fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
                let live = self.live.next().expect("EMA: the module has more parameters than its average");
                let (decay, keep) = (self.decay, 1.0 - self.decay);
                param.map(|shadow| {
                    let shape = shadow.shape();
                    let autodiff = shadow.is_autodiff();
                    let blended = shadow.inner().mul_scalar(decay) + live.reshape(shape).mul_scalar(keep);
                    if autodiff { blended.autodiff() } else { blended }
                })
            }
        }
        let mut live = Collect(Vec::new());
        module.visit(&mut live);
        let shadow = self.shadow.clone();
        let mut blend = Blend {
            live: live.0.into_iter(),
            decay: self.decay,
        };
        self.shadow = shadow.map(&mut blend);
        assert!(blend.live.next().is_none(), "EMA: the module has fewer parameters than its average");
        self.updates += 1;
    }

    /// The averaged module.
    pub fn module(&self) -> &M {
        &self.shadow
    }

    /// The averaged module, by value.
    pub fn into_module(self) -> M {
        self.shadow
    }

    /// The decay.
    pub fn decay(&self) -> f64 {
        self.decay
    }

    /// Updates folded in so far.
    pub fn updates(&self) -> u64 {
        self.updates
    }
}
