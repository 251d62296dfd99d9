//! The denoiser f_ψ(z_t, c, t) → ẑ₀: the reference's MLP "U-Net" (reference-spec.md §3.2) with a
//! working condition mask and with its condition and time paths factored out so that they are
//! computed once and shared.
//!
//! # Architecture
//!
//! - time: sinusoidal features of the raw step t (128), then Linear–LN–GELU twice (→ 256);
//! - condition c (the state, or state ⊕ goal for LDGC): Linear–LN–GELU twice (→ 256);
//! - a body over the latent: Linear(z→128), a down path of residual blocks over the widths
//!   128/32/16/8, an up path back with skip additions, a final block, Linear(128→z). Every block is
//!   FiLM-modulated by the time embedding and fed LN(Linear(e_c)); the width LayerNorms between
//!   levels are shared between the down and up paths, and each block's one LayerNorm serves its
//!   three uses, all as in the reference.
//!
//! # Condition mask
//!
//! The reference's forward ignores its `context_mask`, so classifier-free guidance does nothing
//! there (reference-spec §9 item 1). Here a dropped condition zeroes the condition embedding e_c:
//! each block then sees LN(bias), a learned "∅" token.
//!
//! # Shared conditioning
//!
//! Of a block's first Linear on [x, c], the c half and the bias depend only on the condition, and
//! the FiLM scale/shift only on t. [`Denoiser::condition`] computes the former once per condition
//! row and [`Denoiser::time`] the latter once per step, and [`Denoiser::forward`] broadcasts both
//! over `[conditions, samples, Z]`: sampling m latents for n states does the condition work n
//! times instead of n·m, and the time work once per step. Training uses the same path with one
//! sample per condition, so there is one implementation of the network.

use std::collections::HashMap;
use std::fmt;
use std::sync::{Arc, Mutex, OnceLock, PoisonError};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use rayon::prelude::*;

use crate::nn::{self, Device, FrozenLinear, FrozenNorm, LayerNorm, LayerNormConfig, Linear, LinearConfig, Module, Tensor};

/// Shape of a [`Denoiser`]. Defaults are the reference's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DenoiserConfig {
    /// Widths of the levels of the body, outermost first (reference: 128, 32, 16, 8).
    pub widths: Vec<usize>,
    /// Width of the time and condition embeddings (256).
    pub embed: usize,
    /// Sinusoidal features of t (128).
    pub time_features: usize,
}

impl Default for DenoiserConfig {
    fn default() -> Self {
        DenoiserConfig {
            widths: vec![128, 32, 16, 8],
            embed: 256,
            time_features: 128,
        }
    }
}

impl DenoiserConfig {
    /// Every width positive, at least one level, an even number ≥ 4 of time features.
    pub fn validate(&self) -> Result<()> {
        if self.widths.is_empty() || self.widths.contains(&0) || self.embed == 0 {
            return Err(Error::config(
                format!(
                    "denoiser widths {:?} / embed {} must be non-empty and positive",
                    self.widths, self.embed
                ),
                "use the reference's widths = [128, 32, 16, 8], embed = 256",
            ));
        }
        if self.time_features < 4 || !self.time_features.is_multiple_of(2) {
            return Err(Error::config(
                format!("denoiser `time_features` = {} must be even and ≥ 4", self.time_features),
                "use 128 (the reference)",
            ));
        }
        Ok(())
    }

    /// Builds the network for `z_dim` latents and `cond_dim` condition features (wrap in
    /// [`nn::init_seeded`] for reproducible weights).
    pub fn init(&self, z_dim: usize, cond_dim: usize, device: &Device) -> Result<Denoiser> {
        self.validate()?;
        if z_dim == 0 || cond_dim == 0 {
            return Err(Error::config(
                format!("a denoiser needs latents and a condition, got z_dim {z_dim} and cond_dim {cond_dim}"),
                "check the VAE's z_dim and the dataset's observation size",
            ));
        }
        let e = self.embed;
        let w = &self.widths;
        let block = |d: usize| ResBlock {
            film: LinearConfig::new(e, 2 * d).init(device),
            cond: LinearConfig::new(e, d).init(device),
            fc1: LinearConfig::new(2 * d, d).init(device),
            fc2: LinearConfig::new(d, d).init(device),
            norm: LayerNormConfig::new(d).init(device),
        };
        // Down path: one block per level; up path: one per level back to the top, then the final.
        let mut blocks: Vec<ResBlock> = w.iter().map(|&d| block(d)).collect();
        blocks.extend(w.iter().rev().skip(1).map(|&d| block(d)));
        blocks.push(block(w[0]));
        Ok(Denoiser {
            time: Embedding::new(self.time_features, e, device),
            condition: Embedding::new(cond_dim, e, device),
            input: LinearConfig::new(z_dim, w[0]).init(device),
            down: w.windows(2).map(|p| LinearConfig::new(p[0], p[1]).init(device)).collect(),
            up: w.windows(2).map(|p| LinearConfig::new(p[1], p[0]).init(device)).collect(),
            level_norms: w.iter().map(|&d| LayerNormConfig::new(d).init(device)).collect(),
            blocks,
            output: LinearConfig::new(w[0], z_dim).init(device),
            time_features: self.time_features,
            cond_dim,
        })
    }
}

/// Linear–LN–GELU–Linear–LN–GELU.
#[derive(Module, Debug)]
struct Embedding {
    fc1: Linear,
    ln1: LayerNorm,
    fc2: Linear,
    ln2: LayerNorm,
}

impl Embedding {
    fn new(input: usize, width: usize, device: &Device) -> Self {
        Embedding {
            fc1: LinearConfig::new(input, width).init(device),
            ln1: LayerNormConfig::new(width).init(device),
            fc2: LinearConfig::new(width, width).init(device),
            ln2: LayerNormConfig::new(width).init(device),
        }
    }

    fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let x = nn::norm_gelu(nn::linear(&self.fc1, x), &self.ln1, None);
        nn::norm_gelu(nn::linear(&self.fc2, x), &self.ln2, None)
    }
}

/// One FiLM residual block of width d.
#[derive(Module, Debug)]
struct ResBlock {
    /// e_t → (scale, shift).
    film: Linear,
    /// e_c → c.
    cond: Linear,
    /// [x, c] → d; applied as x·W_x + (c·W_c + b) so the second term can be shared.
    fc1: Linear,
    fc2: Linear,
    /// The one LayerNorm of the block (used three times, as the reference).
    norm: LayerNorm,
}

impl ResBlock {
    fn width(&self) -> usize {
        self.fc2.weight.val().dims()[0]
    }

    /// The condition's share of fc1: LN(cond(e_c))·W_c + b, for `e_c` `[N, E]` → `[N, 1, d]`.
    fn condition_term(&self, e_c: Tensor<2>) -> Tensor<3> {
        let d = self.width();
        let c = self.norm.forward(nn::linear(&self.cond, e_c));
        let w_c = self.fc1.weight.val().narrow(0, d, d);
        nn::affine(c, w_c, self.fc1.bias.as_ref().map(|b| b.val())).unsqueeze_dim(1)
    }

    /// (1 + scale, shift) for `e_t` `[K, E]` (K = 1 or one per condition row) → two `[K, 1, d]`.
    fn time_terms(&self, e_t: Tensor<2>) -> (Tensor<3>, Tensor<3>) {
        let d = self.width();
        let film = nn::linear(&self.film, e_t);
        let scale = film.clone().narrow(1, 0, d).add_scalar(1.0).unsqueeze_dim(1);
        let shift = film.narrow(1, d, d).unsqueeze_dim(1);
        (scale, shift)
    }

    fn forward(&self, x: Tensor<3>, cond: &Tensor<3>, time: &(Tensor<3>, Tensor<3>)) -> Tensor<3> {
        let d = self.width();
        let w_x = self.fc1.weight.val().narrow(0, 0, d);
        let h = nn::norm_gelu(
            nn::affine(x.clone(), w_x, None) + cond.clone(),
            &self.norm,
            Some((&time.0, &time.1)),
        );
        let h = nn::norm_gelu(nn::linear(&self.fc2, h), &self.norm, None);
        h + x
    }
}

/// The trained network (see the module docs).
///
/// Parameter names follow the fields: `time.fc1.weight`, `blocks.3.film.weight`, ...
#[derive(Module, Debug)]
pub struct Denoiser {
    time: Embedding,
    condition: Embedding,
    input: Linear,
    down: Vec<Linear>,
    up: Vec<Linear>,
    level_norms: Vec<LayerNorm>,
    blocks: Vec<ResBlock>,
    output: Linear,
    #[module(skip)]
    time_features: usize,
    #[module(skip)]
    cond_dim: usize,
}

/// The condition-dependent terms of every block, for N condition rows (see the module docs).
#[derive(Debug, Clone)]
pub struct Condition {
    terms: Vec<Tensor<3>>,
}

impl Condition {
    /// Number of condition rows.
    pub fn len(&self) -> usize {
        self.terms[0].dims()[0]
    }

    /// Whether there are no rows.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The time-dependent FiLM terms of every block, for one step or one step per condition row.
#[derive(Debug, Clone)]
pub struct Time {
    terms: Vec<(Tensor<3>, Tensor<3>)>,
}

impl Denoiser {
    /// Condition features the network was built for.
    pub fn cond_dim(&self) -> usize {
        self.cond_dim
    }

    /// Latent size.
    pub fn z_dim(&self) -> usize {
        self.output.weight.val().dims()[1]
    }

    /// The condition terms for `cond` `[N, C]`. `keep` `[N]` (1 keeps, 0 drops the row's
    /// condition, i.e. gives ∅) is the classifier-free-guidance mask; `None` keeps every row.
    pub fn condition(&self, cond: Tensor<2>, keep: Option<Tensor<1>>) -> Condition {
        let mut e_c = self.condition.forward(cond);
        if let Some(keep) = keep {
            e_c = e_c * keep.unsqueeze_dim(1);
        }
        Condition {
            terms: self.blocks.iter().map(|b| b.condition_term(e_c.clone())).collect(),
        }
    }

    /// The unconditional model's condition terms (∅), for `n` rows.
    pub fn unconditioned(&self, n: usize, device: &Device) -> Condition {
        let cond = Tensor::zeros([n, self.cond_dim], device);
        self.condition(cond, Some(Tensor::zeros([n], device)))
    }

    /// The time terms for steps `t` `[K]` (raw step numbers 1..=T as floats).
    pub fn time(&self, t: Tensor<1>) -> Time {
        let e_t = self.time.forward(nn::sinusoidal(t, self.time_features));
        Time {
            terms: self.blocks.iter().map(|b| b.time_terms(e_t.clone())).collect(),
        }
    }

    /// ẑ₀ for noisy latents `z_t` `[N, M, Z]`: M samples for each of the N condition rows of
    /// `cond`, at the steps of `time` (one step for all, or one per condition row).
    pub fn forward(&self, z_t: Tensor<3>, cond: &Condition, time: &Time) -> Tensor<3> {
        let levels = self.down.len() + 1;
        let run = |i: usize, x: Tensor<3>| self.blocks[i].forward(x, &cond.terms[i], &time.terms[i]);
        let level = |i: usize, linear: &Linear, x: Tensor<3>| nn::norm_gelu(nn::linear(linear, x), &self.level_norms[i], None);

        let x0 = nn::linear(&self.input, z_t);
        let mut skips = vec![run(0, x0.clone())];
        for i in 1..levels {
            let x = level(i, &self.down[i - 1], skips[i - 1].clone());
            skips.push(run(i, x));
        }
        let mut u = skips[levels - 1].clone();
        for (k, i) in (0..levels - 1).rev().enumerate() {
            u = run(levels + k, level(i, &self.up[i], u) + skips[i].clone());
        }
        let u = run(2 * levels - 1, u + x0);
        nn::linear(&self.output, u)
    }

    /// The plain training-time call: one latent per condition row, each at its own step.
    /// `z_t` `[B, Z]`, `cond` `[B, C]`, `t` `[B]`, `keep` the guidance mask.
    pub fn predict(&self, z_t: Tensor<2>, cond: Tensor<2>, t: Tensor<1>, keep: Option<Tensor<1>>) -> Tensor<2> {
        let [b, z] = z_t.dims();
        let c = self.condition(cond, keep);
        let time = self.time(t);
        self.forward(z_t.reshape([b, 1, z]), &c, &time).reshape([b, z])
    }
}

/// The denoiser bound to a batch of condition rows: what a sampler drives. The latents of a call
/// are grouped by condition row (`[row 0 sample 0, row 0 sample 1, …, row 1 sample 0, …]`), as
/// many per row as the call brings.
///
/// On flex without autodiff (every sampling call on the CPU) the body runs as one host pass over
/// tiles of latents ([`HostNet`]); elsewhere through burn's ops.
pub struct Bound<'a> {
    net: &'a Denoiser,
    terms: BoundTerms<'a>,
}

/// The condition terms of a [`Bound`], for ∅ (one row) and for the bound rows.
enum BoundTerms<'a> {
    Tensors { cond: Condition, uncond: Condition },
    Host { host: HostRef<'a>, cond: HostCondition },
}

/// A [`HostNet`] of the bound call's own, or one that outlives it.
enum HostRef<'a> {
    Owned(Box<HostNet>),
    Shared(&'a HostNet),
}

impl HostRef<'_> {
    fn get(&self) -> &HostNet {
        match self {
            HostRef::Owned(host) => host,
            HostRef::Shared(host) => host,
        }
    }
}

impl<'a> Bound<'a> {
    /// Binds `net` to the condition rows `cond` `[N, C]`, freezing what the host pass needs for
    /// this binding alone (see [`Bound::with_host`] to keep it).
    pub fn new(net: &'a Denoiser, cond: Tensor<2>) -> Self {
        let host = nn::flex::runs_on_flex_without_autodiff(&cond.device()).then(|| HostRef::Owned(Box::new(HostNet::new(net))));
        Self::bind(net, cond, host)
    }

    /// [`Bound::new`] with the host pass's frozen parts kept in `host`, which then serve every
    /// binding of the same `net`: made from `net` by the first binding on flex without autodiff,
    /// and neither made nor read elsewhere.
    pub fn with_host(net: &'a Denoiser, cond: Tensor<2>, host: &'a OnceLock<HostNet>) -> Self {
        let host = nn::flex::runs_on_flex_without_autodiff(&cond.device()).then(|| HostRef::Shared(host.get_or_init(|| HostNet::new(net))));
        Self::bind(net, cond, host)
    }

    /// Whether the body runs as the host pass, whose latents are computed row by row: a latent's
    /// prediction does not depend on the other latents of the call (`tests/diffusion_prior.rs`).
    pub fn on_host(&self) -> bool {
        matches!(self.terms, BoundTerms::Host { .. })
    }

    fn bind(net: &'a Denoiser, cond: Tensor<2>, host: Option<HostRef<'a>>) -> Self {
        let cond = net.condition(cond, None);
        let terms = match host {
            Some(host) => BoundTerms::Host {
                host,
                cond: HostCondition::new(&cond),
            },
            None => {
                let uncond = net.unconditioned(1, &cond.terms[0].device());
                BoundTerms::Tensors { cond, uncond }
            }
        };
        Bound { net, terms }
    }
}

impl super::X0Predictor for Bound<'_> {
    fn predict_x0(&self, z_t: Tensor<2>, t: usize, conditioned: bool) -> Tensor<2> {
        let [rows, z] = z_t.dims();
        let device = z_t.device();
        match &self.terms {
            BoundTerms::Tensors { cond, uncond } => {
                let time = self.net.time(Tensor::from_data([t as f32], &device));
                // ∅ is the same for every row: one condition row broadcast over all latents.
                let cond = if conditioned { cond } else { uncond };
                let n = cond.len();
                assert_eq!(rows % n, 0, "{rows} latents do not split over {n} condition rows");
                self.net.forward(z_t.reshape([n, rows / n, z]), cond, &time).reshape([rows, z])
            }
            BoundTerms::Host { host, cond } => {
                assert_eq!(rows % cond.rows, 0, "{rows} latents do not split over {} condition rows", cond.rows);
                let group = rows / cond.rows;
                let host = host.get();
                let cond = if conditioned { cond } else { &host.uncond };
                let time = host.time(self.net, t, &device);
                let x0 = host.body.forward(&nn::to_vec(z_t), cond, &time, group);
                nn::tensor_from(&x0, [rows, z], &device)
            }
        }
    }
}

/// The parts of a [`Denoiser`] that the host pass needs beside the condition rows, frozen once:
/// the body, the ∅ terms, and every step's time terms from the step's first use. A
/// [`super::LatentPrior`] keeps one for its lifetime (its weights never change), so that a
/// decision pays neither the weight copies nor the time embedding: through burn that is one-row
/// Linears whose gemm packs the whole weight on every call, 40% of one episode's decision.
pub struct HostNet {
    body: HostBody,
    uncond: HostCondition,
    times: Mutex<HashMap<usize, Arc<HostTime>>>,
}

impl HostNet {
    /// The frozen parts of `net` (on flex without autodiff, where [`Bound`] reads them).
    pub fn new(net: &Denoiser) -> Self {
        let device = net.output.weight.val().device();
        HostNet {
            body: HostBody::new(net),
            uncond: HostCondition::new(&net.unconditioned(1, &device)),
            times: Mutex::default(),
        }
    }

    /// The time terms of step `t`, computed by `net` the first time.
    fn time(&self, net: &Denoiser, t: usize, device: &Device) -> Arc<HostTime> {
        let mut times = self.times.lock().unwrap_or_else(PoisonError::into_inner);
        let time = times
            .entry(t)
            .or_insert_with(|| Arc::new(HostTime::new(&net.time(Tensor::from_data([t as f32], device)))));
        Arc::clone(time)
    }
}

impl fmt::Debug for HostNet {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("HostNet").finish_non_exhaustive()
    }
}

/// A [`Condition`] copied to the host: per block, the terms `[N·d]` of its N rows.
struct HostCondition {
    rows: usize,
    terms: Vec<Vec<f32>>,
}

impl HostCondition {
    fn new(cond: &Condition) -> Self {
        HostCondition {
            rows: cond.len(),
            terms: cond.terms.iter().map(|t| nn::to_vec(t.clone())).collect(),
        }
    }
}

/// A one-step [`Time`] copied to the host: per block, (1 + scale, shift) `[d]` each.
struct HostTime(Vec<[Vec<f32>; 2]>);

impl HostTime {
    fn new(time: &Time) -> Self {
        HostTime(
            time.terms
                .iter()
                .map(|(scale, shift)| [nn::to_vec(scale.clone()), nn::to_vec(shift.clone())])
                .collect(),
        )
    }
}

/// The denoiser's body (input layer, blocks, levels, output layer) frozen on the host: the
/// network of [`Denoiser::forward`] with the same arithmetic, run tile by tile.
struct HostBody {
    input: FrozenLinear,
    down: Vec<FrozenLinear>,
    up: Vec<FrozenLinear>,
    level_norms: Vec<FrozenNorm>,
    /// Per block: the x half of fc1, fc2, and the block's norm.
    blocks: Vec<(FrozenLinear, FrozenLinear, FrozenNorm)>,
    output: FrozenLinear,
}

impl HostBody {
    fn new(net: &Denoiser) -> Self {
        let frozen = |l: &Vec<Linear>| l.iter().map(FrozenLinear::new).collect();
        HostBody {
            input: FrozenLinear::new(&net.input),
            down: frozen(&net.down),
            up: frozen(&net.up),
            level_norms: net.level_norms.iter().map(FrozenNorm::new).collect(),
            blocks: net
                .blocks
                .iter()
                .map(|b| {
                    let fc1_x = FrozenLinear::input_rows(&b.fc1, 0, b.width(), false);
                    (fc1_x, FrozenLinear::new(&b.fc2), FrozenNorm::new(&b.norm))
                })
                .collect(),
            output: FrozenLinear::new(&net.output),
        }
    }

    /// x̂₀ for the latents `z` `[R, Z]`, grouped by the condition rows of `cond`, at `time`, in
    /// tiles of one group of `group` latents (one state's samples) at most
    /// ([`nn::frozen::group_tiles`]: an episode's actions do not depend on its batch,
    /// `tests/diffusion_prior.rs`, in the ∅ pass as well).
    fn forward(&self, z: &[f32], cond: &HostCondition, time: &HostTime, group: usize) -> Vec<f32> {
        let z_dim = self.output.output();
        let rows = z.len() / z_dim;
        assert_eq!(rows % cond.rows, 0, "{rows} latents do not split over {} condition rows", cond.rows);
        let per_cond_row = rows / cond.rows;
        let outputs: Vec<Vec<f32>> = nn::frozen::group_tiles(rows, group)
            .par_iter()
            .map(|&(start, len)| {
                // A group lies within one condition row's latents (`group` is theirs, or the ∅
                // pass has one row for all), and a tile within a group.
                let cond_row = start / per_cond_row;
                debug_assert_eq!((start + len - 1) / per_cond_row, cond_row);
                let mut out = vec![0.0f32; len * z_dim];
                self.tile(&z[start * z_dim..(start + len) * z_dim], &mut out, cond_row, cond, time);
                out
            })
            .collect();
        outputs.concat()
    }

    /// [`Denoiser::forward`] for one tile of latents, all of condition row `cond_row`.
    fn tile(&self, z: &[f32], out: &mut [f32], cond_row: usize, cond: &HostCondition, time: &HostTime) {
        let levels = self.down.len() + 1;
        let run = |i: usize, x: &[f32]| self.block(i, x, cond_row, cond, time);
        let level = |i: usize, linear: &FrozenLinear, x: &[f32]| {
            let mut y = linear.apply(x);
            self.level_norms[i].gelu_rows(&mut y, None);
            y
        };

        let x0 = self.input.apply(z);
        let mut skips = vec![run(0, &x0)];
        for i in 1..levels {
            let x = level(i, &self.down[i - 1], &skips[i - 1]);
            skips.push(run(i, &x));
        }
        let mut u = skips[levels - 1].clone();
        for (k, i) in (0..levels - 1).rev().enumerate() {
            let mut x = level(i, &self.up[i], &u);
            add(&mut x, &skips[i]);
            u = run(levels + k, &x);
        }
        add(&mut u, &x0);
        let u = run(2 * levels - 1, &u);
        self.output.forward(&u, out);
    }

    /// [`ResBlock::forward`] of block `i` on the tile `x`, of condition row `cond_row`.
    fn block(&self, i: usize, x: &[f32], cond_row: usize, cond: &HostCondition, time: &HostTime) -> Vec<f32> {
        let (fc1_x, fc2, norm) = &self.blocks[i];
        let d = fc2.output();
        let [scale, shift] = &time.0[i];
        // The condition's term (its half of fc1 and the bias) is the tile's bias.
        let mut h = fc1_x.apply_with_bias(x, &cond.terms[i][cond_row * d..(cond_row + 1) * d]);
        norm.gelu_rows(&mut h, Some([scale, shift]));
        let mut y = fc2.apply(&h);
        norm.gelu_rows(&mut y, None);
        add(&mut y, x);
        y
    }
}

/// `a += b`, elementwise.
fn add(a: &mut [f32], b: &[f32]) {
    a.iter_mut().zip(b).for_each(|(a, b)| *a += b);
}
