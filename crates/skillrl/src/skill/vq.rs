//! VQSkills' skill model (thesis §3.4.1, Algorithm 2, Appendix A.2; reference-spec.md §7.3).
//!
//! - encoder: the β-VAE's GRU stack ([`Encoder`]) with a deterministic head that emits n latents
//!   z_e = (z_e1, …, z_en) of `z_dim` numbers each, the n code slots of one skill;
//! - codebook Q: k vectors of `z_dim` numbers, shared by every slot; each slot is quantised to its
//!   nearest code (squared Euclidean distance, the lowest index on a tie), z_q = (z_q1, …, z_qn);
//! - policy decoder π(a_t | s_t, z) and world model p_ψ(s_{t+H} | s_t, z) on the concatenated
//!   n·`z_dim` latent, the same networks as the β-VAE's ([`PolicyDecoder`], [`WorldModel`]);
//! - two priors given the first state: a Gaussian p_ω(z_e | s_t) over the n·`z_dim` numbers,
//!   which planning whitens with (ch. 3), and a categorical p(c_j | s_t) over the k codes of each
//!   slot j (Appendix A.2). The reference keeps both (reference-spec.md §9 item 18).
//!
//! The loss of a batch of B chunks is Algorithm 2's, squared norms taken over all n·`z_dim`
//! numbers and averaged over the batch; the action term is per step, the others per chunk:
//!
//! L = α‖sg(z_e) − z_q‖² + β‖z_e − sg(z_q)‖² + γ‖z_e‖² − (1/BH)·Σ log π(a_t | s_t, z_e + sg(z_q − z_e))
//!     − log p_ψ(s_{t+H} | s_t, sg(z_q)) − log p_ω(sg(z_e) | s_t) − Σ_j log p(c_j | s_t).
//!
//! Where the thesis, the public code (V) and this implementation part:
//! - **α and β.** α weighs the codebook term, which moves only the codes (towards the encoder's
//!   outputs); β the commitment term, which moves only the encoder (towards its codes): the
//!   thesis' Algorithm 2, and van den Oord et al.'s naming. V computes
//!   mean((sg(z_q) − z_e)²) + β_c·mean((z_q − sg(z_e))²), which puts its β_c on the codebook term
//!   (swapped) and averages over numbers instead of summing; its scripts pass β_c = 1, where the
//!   swap is moot, hence the defaults α = β = 1.
//! - **γ‖z_e‖²** is the thesis' and missing from V. It holds the encoder's outputs, and with them
//!   the codes, roughly inside the unit ball, which is what lets a continuous search (CEM) move
//!   between discrete skills (§3.4). No value is published: the default 0.01 is ours.
//! - **Straight-through**: the decoder sees z_e + sg(z_q − z_e), whose value is z_q and whose
//!   gradient is the decoder's, handed to z_e unchanged.
//! - **The world model** sees sg(z_q): the codes planning will feed it, and no gradient into the
//!   encoder or the codebook (the causal fix of §3.3.1, as [`SkillVae`](super::SkillVae)).
//! - **The Gaussian prior fits sg(z_e)**, not Algorithm 2's z_q: sampling it and snapping then
//!   draws each code about as often as the encoder picks it there (z_q is the snap of z_e), and
//!   it does not collapse onto the k points. V's prior variants fit z_e too, with no gradient into
//!   the encoder (its M-step).
//! - The priors and the world model train parameters no other term reaches, on detached inputs,
//!   so a weight on their terms would only rescale their own gradients, which Adam undoes: they
//!   have none.
//!
//! **Codebook collapse.** Codes that no encoder output is nearest to get no gradient and stay
//! dead. [`CodeUsage`] counts the codes of a set of encoder outputs (how many are used, and the
//! perplexity of their frequencies), and [`VqSkillModel::reseed_dead`] moves every unused code
//! onto a randomly chosen one of those outputs, where it is in use again. The training stage does
//! both after every epoch ([`vq_train`](super::vq_train)).

use rand::seq::index;
use serde::{Deserialize, Serialize};

use super::WorldModel;
use super::vae::{DecoderKind, Encoder, PolicyDecoder, Pooling};
use crate::error::{Error, Result};
use crate::nn::{
    self, DiagGaussian, Distribution, GaussianMlp, GaussianMlpConfig, Int, Mlp, MlpConfig, Module, Param, Tensor, TensorData, activation,
};
use crate::plan::Codebook;
use crate::rng::Rng;

/// Every shape and weight of the VQ skill model. Defaults are the thesis' best maze2d and antmaze
/// model (§3.5.1: `z_dim` 8, n = 4 slots, k = 8 codes, T = 20) on the β-VAE's networks
/// (Appendix A.2: "identical to OPOSM").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VqSkillConfig {
    /// Skill horizon H: actions per skill (thesis T = 20 for maze2d and antmaze).
    pub horizon: usize,
    /// Size of each code, and of each of the encoder's n latents (thesis: 8).
    pub z_dim: usize,
    /// Code slots n per skill: the encoder emits n latents, each quantised on its own (thesis: 4;
    /// the k-ablation of Table 3.2 keeps 4, NoCrash uses 1).
    pub slots: usize,
    /// Codebook size k (thesis: 8; Table 3.2 tries 1, 4, 8, 32, 128 and 1024).
    pub codes: usize,
    /// Width of every hidden layer and of the GRU (256).
    pub hidden: usize,
    /// Stacked bidirectional GRU layers of the encoder (2, as the β-VAE's default).
    pub encoder_layers: usize,
    /// How the encoder pools over time (as the β-VAE's).
    pub pooling: Pooling,
    /// Policy decoder factorisation (as the β-VAE's).
    pub decoder: DecoderKind,
    /// α, the weight of the codebook term ‖sg(z_e) − z_q‖² (1: V's scripts).
    pub codebook_weight: f64,
    /// β, the weight of the commitment term ‖z_e − sg(z_q)‖² (1: V's scripts; van den Oord et al.
    /// use 0.25).
    pub commitment_weight: f64,
    /// γ, the weight of ‖z_e‖², which keeps the latents near the unit ball (thesis, no value
    /// given; V has no such term; 0.01 is ours).
    pub norm_weight: f64,
    /// Floor added to every σ (as the β-VAE's).
    pub min_std: f64,
}

impl Default for VqSkillConfig {
    fn default() -> Self {
        VqSkillConfig {
            horizon: 20,
            z_dim: 8,
            slots: 4,
            codes: 8,
            hidden: 256,
            encoder_layers: 2,
            pooling: Pooling::FinalHidden,
            decoder: DecoderKind::Autoregressive,
            codebook_weight: 1.0,
            commitment_weight: 1.0,
            norm_weight: 0.01,
            min_std: 1e-4,
        }
    }
}

impl VqSkillConfig {
    /// Checks every value before anything is built.
    pub fn validate(&self) -> Result<()> {
        let positive = [
            ("horizon", self.horizon),
            ("z_dim", self.z_dim),
            ("slots", self.slots),
            ("codes", self.codes),
            ("hidden", self.hidden),
            ("encoder_layers", self.encoder_layers),
        ];
        crate::error::require_positive("VQ skill model", &positive, "see VqSkillConfig's defaults")?;
        let weights = [
            ("codebook_weight", self.codebook_weight),
            ("commitment_weight", self.commitment_weight),
            ("norm_weight", self.norm_weight),
            ("min_std", self.min_std),
        ];
        if let Some((name, v)) = weights.iter().find(|(_, v)| !(v.is_finite() && *v >= 0.0)) {
            return Err(Error::config(
                format!("VQ skill model `{name}` = {v} is not a finite value ≥ 0"),
                format!("set `{name}` to a value ≥ 0 (defaults: codebook and commitment 1, norm 0.01, min_std 1e-4)"),
            ));
        }
        Ok(())
    }
}

/// The quantisation of a batch of encoder outputs `[B, n·z_dim]`.
#[derive(Debug, Clone)]
pub struct Quantized {
    /// The nearest code of each slot, concatenated, `[B, n·z_dim]`: rows of the codebook, with
    /// the gradient into the codebook.
    pub z_q: Tensor<2>,
    /// z_e + sg(z_q − z_e): the value of `z_q` with the gradient into z_e (straight-through).
    pub straight_through: Tensor<2>,
    /// The code index of each slot, `[B, n]`.
    pub codes: Tensor<2, Int>,
}

/// The three embedding terms of Algorithm 2 for encoder outputs z_e and their codes z_q, both
/// `[B, W]`, unweighted: each a batch mean of a squared norm over the W numbers.
#[derive(Debug, Clone)]
pub struct VqTerms {
    /// ‖sg(z_e) − z_q‖²: its gradient reaches only the codes.
    pub codebook: Tensor<1>,
    /// ‖z_e − sg(z_q)‖²: its gradient reaches only the encoder.
    pub commitment: Tensor<1>,
    /// ‖z_e‖².
    pub norm: Tensor<1>,
}

/// [`VqTerms`] of `z_e` and `z_q`.
pub fn vq_terms(z_e: Tensor<2>, z_q: Tensor<2>) -> VqTerms {
    let squared = |t: Tensor<2>| t.square().sum_dim(1).mean();
    VqTerms {
        codebook: squared(z_q.clone() - z_e.clone().detach()),
        commitment: squared(z_e.clone() - z_q.detach()),
        norm: squared(z_e),
    }
}

/// The loss terms of one batch, each averaged as in the module docs.
#[derive(Debug, Clone)]
pub struct VqLoss {
    /// What is minimised: the sum of the terms below, the embedding terms weighted.
    pub total: Tensor<1>,
    /// Action negative log-likelihood per step.
    pub action_nll: Tensor<1>,
    /// The embedding terms, unweighted.
    pub vq: VqTerms,
    /// World-model negative log-likelihood of s_{t+H} given sg(z_q), per chunk.
    pub world_model_nll: Tensor<1>,
    /// Gaussian prior negative log-likelihood of sg(z_e), per chunk.
    pub prior_nll: Tensor<1>,
    /// Categorical prior negative log-likelihood of the n codes, per chunk.
    pub code_prior_nll: Tensor<1>,
}

/// How often each code is the nearest, over a set of encoder outputs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CodeUsage {
    /// Slots quantised to each code.
    pub counts: Vec<u64>,
}

impl CodeUsage {
    /// The usage of `codes` codes by the code indices `assigned`.
    pub fn new(codes: usize, assigned: &[usize]) -> Self {
        let mut counts = vec![0; codes];
        for &c in assigned {
            counts[c] += 1;
        }
        CodeUsage { counts }
    }

    /// Codes that are nearest to at least one output.
    pub fn used(&self) -> usize {
        self.counts.iter().filter(|&&c| c > 0).count()
    }

    /// exp of the entropy of the code frequencies: k when all k codes are used equally, 1 when
    /// one code takes everything (and 0 for no outputs at all).
    pub fn perplexity(&self) -> f64 {
        let total = self.counts.iter().sum::<u64>() as f64;
        if total == 0.0 {
            return 0.0;
        }
        let entropy: f64 = self
            .counts
            .iter()
            .filter(|&&c| c > 0)
            .map(|&c| {
                let p = c as f64 / total;
                -p * p.ln()
            })
            .sum();
        entropy.exp()
    }

    /// The codes no output is nearest to, in index order.
    pub fn dead(&self) -> Vec<usize> {
        (0..self.counts.len()).filter(|&i| self.counts[i] == 0).collect()
    }
}

/// The VQ skill model.
#[derive(Module, Debug)]
pub struct VqSkillModel {
    /// The deterministic encoder of z_e, `[B, n·z_dim]`.
    pub encoder: Encoder<Mlp>,
    /// The k codes, `[k, z_dim]`.
    pub codebook: Param<Tensor<2>>,
    /// π(a | s, z) on the concatenated n codes.
    pub decoder: PolicyDecoder,
    /// p_ψ(s_{t+H} | s_t, z) on the concatenated n codes.
    pub world_model: WorldModel,
    /// The Gaussian p_ω(z_e | s_t) over n·z_dim numbers, which planning whitens with.
    pub prior: GaussianMlp,
    /// The logits of the categorical p(c_j | s_t), n·k of them, slot-major.
    pub code_prior: Mlp,
    #[module(skip)]
    horizon: usize,
    #[module(skip)]
    z_dim: usize,
    #[module(skip)]
    slots: usize,
    #[module(skip)]
    codes: usize,
    #[module(skip)]
    weights: [f64; 3],
}

impl VqSkillModel {
    /// A freshly initialised model for `obs_dim`-dimensional states and `act_dim`-dimensional
    /// actions; the weights are a function of `seed` alone. The codes start U(−1/k, 1/k), as V's.
    pub fn new(cfg: &VqSkillConfig, obs_dim: usize, act_dim: usize, seed: u64, device: &nn::Device) -> Result<Self> {
        cfg.validate()?;
        super::vae::check_dims(obs_dim, act_dim)?;
        nn::try_init_seeded(device, seed, |device| Self::build(cfg, obs_dim, act_dim, device))
    }

    fn build(cfg: &VqSkillConfig, obs_dim: usize, act_dim: usize, device: &nn::Device) -> Result<Self> {
        let (h, width) = (cfg.hidden, cfg.slots * cfg.z_dim);
        let encoder = Encoder::new(obs_dim, act_dim, h, cfg.encoder_layers, cfg.pooling, device, |pooled| {
            // The β-VAE's μ head, alone: Linear(pooled → h)–ReLU–Linear(h → n·z_dim).
            MlpConfig::new(pooled, vec![h], width).init(device)
        })?;
        let bound = 1.0 / cfg.codes as f64;
        let codebook = Param::from_tensor(Tensor::random([cfg.codes, cfg.z_dim], Distribution::Uniform(-bound, bound), device));
        Ok(VqSkillModel {
            encoder,
            codebook,
            decoder: PolicyDecoder::new(cfg.decoder, obs_dim, act_dim, width, h, cfg.min_std, device)?,
            world_model: WorldModel::new(obs_dim, width, h, cfg.min_std, device)?,
            prior: GaussianMlpConfig {
                input: obs_dim,
                hidden: h,
                output: width,
                min_std: cfg.min_std,
            }
            .init(device)?,
            // The Gaussian prior's trunk and one layer of logits: Linear(s → h)–ReLU–Linear(h → h)–ReLU–Linear(h → n·k).
            code_prior: MlpConfig::new(obs_dim, vec![h, h], cfg.slots * cfg.codes).init(device)?,
            horizon: cfg.horizon,
            z_dim: cfg.z_dim,
            slots: cfg.slots,
            codes: cfg.codes,
            weights: [cfg.codebook_weight, cfg.commitment_weight, cfg.norm_weight],
        })
    }

    /// Quantises encoder outputs `z_e` `[B, n·z_dim]` slot by slot to their nearest codes.
    pub fn quantize(&self, z_e: Tensor<2>) -> Quantized {
        let [b, width] = z_e.dims();
        assert_eq!(
            width,
            self.latent_dim(),
            "quantize: {width} numbers per row for {} slots of {}",
            self.slots,
            self.z_dim
        );
        let rows = z_e.clone().reshape([b * self.slots, self.z_dim]).detach();
        let book = self.codebook.val();
        // ‖x − c‖² = ‖x‖² − 2x·c + ‖c‖²; ‖x‖² is the same for every code, so the argmin needs only
        // the other two, one matrix product for all rows (argmin takes the lowest index on a tie).
        let book_sq = book.clone().detach().square().sum_dim(1).reshape([1, self.codes]);
        let distance = book_sq - rows.matmul(book.clone().detach().transpose()).mul_scalar(2.0);
        let codes = distance.argmin(1).reshape([b * self.slots]);
        let z_q = book.select(0, codes.clone()).reshape([b, width]);
        let straight_through = z_e.clone() + (z_q.clone() - z_e).detach();
        Quantized {
            z_q,
            straight_through,
            codes: codes.reshape([b, self.slots]),
        }
    }

    /// The codebook, copied to the host for planning.
    pub fn codebook(&self) -> Result<Codebook> {
        Codebook::new(nn::to_vec(self.codebook.val()), self.z_dim)
    }

    /// The model with its codebook replaced by `vectors` (`[k, z_dim]`, row-major). The
    /// parameter keeps its id, so an optimizer's state for it stays attached.
    pub fn with_codebook(self, vectors: &[f32]) -> Result<Self> {
        if vectors.len() != self.codes * self.z_dim || vectors.iter().any(|v| !v.is_finite()) {
            return Err(Error::config(
                format!("a codebook of {} values for {} codes of {}", vectors.len(), self.codes, self.z_dim),
                "pass k·z_dim finite values, row-major",
            ));
        }
        let shape = [self.codes, self.z_dim];
        let codebook = self.codebook.map(|old| {
            let trainable = old.is_require_grad();
            Tensor::from_data(TensorData::new(vectors.to_vec(), shape), &old.device()).set_require_grad(trainable)
        });
        Ok(VqSkillModel { codebook, ..self })
    }

    /// Moves every code that `usage` found dead onto one of `outputs` (encoder output slots,
    /// `[m, z_dim]` row-major, the ones `usage` counted), drawn by `rng` without replacement while
    /// there are enough: a code placed on an output is nearest to it, so it is in use again and
    /// gets gradient. Returns the model and how many codes moved.
    pub fn reseed_dead(self, usage: &CodeUsage, outputs: &[f32], rng: &mut Rng) -> Result<(Self, usize)> {
        let dead = usage.dead();
        let m = outputs.len() / self.z_dim;
        if dead.is_empty() || m == 0 {
            return Ok((self, 0));
        }
        let picks = index::sample(rng, m, dead.len().min(m)).into_vec();
        let mut book = nn::to_vec(self.codebook.val());
        let z = self.z_dim;
        for (j, &code) in dead.iter().enumerate() {
            let row = picks[j % picks.len()];
            book[code * z..(code + 1) * z].copy_from_slice(&outputs[row * z..(row + 1) * z]);
        }
        Ok((self.with_codebook(&book)?, dead.len()))
    }

    /// p_ω(z_e | s) for states `[N, S]`, over n·z_dim numbers.
    pub fn prior(&self, states: Tensor<2>) -> DiagGaussian<2> {
        self.prior.forward(states)
    }

    /// log p(c_j = i | s) for states `[N, S]`: `[N, n, k]`.
    pub fn code_log_probs(&self, states: Tensor<2>) -> Tensor<3> {
        let [n, _] = states.dims();
        activation::log_softmax(self.code_prior.forward(states).reshape([n, self.slots, self.codes]), 2)
    }

    /// The loss on a batch: `states` `[B, H+1, S]` (s_t..s_{t+H}) and `actions` `[B, H, A]`.
    pub fn loss(&self, states: Tensor<3>, actions: Tensor<3>) -> VqLoss {
        let [b, h1, s] = states.dims();
        let h = h1 - 1;
        assert_eq!(h, self.horizon, "batch horizon {h} but the model was built for {}", self.horizon);
        let seq = states.clone().narrow(1, 0, h);
        let first = states.clone().narrow(1, 0, 1).reshape([b, s]);
        let outcome = states.narrow(1, h, 1).reshape([b, s]);

        let z_e = self.encoder.forward(seq.clone(), actions.clone());
        let q = self.quantize(z_e.clone());
        let vq = vq_terms(z_e.clone(), q.z_q.clone());
        let width = self.latent_dim();
        let z_steps = q.straight_through.unsqueeze_dim::<3>(1).expand([b, h, width]);
        let action_nll = self.decoder.log_prob(seq, actions, z_steps).mean().neg();
        let world_model_nll = self
            .world_model
            .forward(first.clone(), q.z_q.detach())
            .log_prob(outcome)
            .mean()
            .neg();
        let prior_nll = self.prior(first.clone()).log_prob(z_e.detach()).mean().neg();
        let code_prior_nll = self
            .code_log_probs(first)
            .gather(2, q.codes.unsqueeze_dim::<3>(2))
            .sum_dim(1)
            .mean()
            .neg();
        let [alpha, beta, gamma] = self.weights;
        let total = action_nll.clone()
            + vq.codebook.clone().mul_scalar(alpha)
            + vq.commitment.clone().mul_scalar(beta)
            + vq.norm.clone().mul_scalar(gamma)
            + world_model_nll.clone()
            + prior_nll.clone()
            + code_prior_nll.clone();
        VqLoss {
            total,
            action_nll,
            vq,
            world_model_nll,
            prior_nll,
            code_prior_nll,
        }
    }

    /// The horizon H the model was built for.
    pub fn horizon(&self) -> usize {
        self.horizon
    }

    /// The size of each code.
    pub fn z_dim(&self) -> usize {
        self.z_dim
    }

    /// Code slots n per skill.
    pub fn slots(&self) -> usize {
        self.slots
    }

    /// Codebook size k.
    pub fn codes(&self) -> usize {
        self.codes
    }

    /// The numbers per skill latent the decoder and world model take: n·z_dim.
    pub fn latent_dim(&self) -> usize {
        self.slots * self.z_dim
    }
}

/// The values of an index tensor, as `usize`.
pub(crate) fn indices<const D: usize>(t: Tensor<D, Int>) -> Vec<usize> {
    t.into_data()
        .try_into_vec_as::<i64>()
        .expect("an index tensor converts to i64")
        .into_iter()
        .map(|i| usize::try_from(i).expect("code indices are non-negative"))
        .collect()
}
