//! The skill β-VAE (thesis §3.3 and §4.3.1; reference-spec.md §2).
//!
//! - posterior q_φ(z | τ): per-step state embedding, concatenated with the raw action, through a
//!   stacked bidirectional GRU, pooled, then a Gaussian head;
//! - policy decoder π_θ(a_t | s_t, z): an MLP Gaussian, or autoregressive over action dimensions
//!   (block i sees s_t, a_t^{<i} and z);
//! - conditional prior p_ω(z | s_t), trained jointly through the KL term;
//! - world model p_ψ(s_{t+H} | s_t, z) on a detached z (see [`WorldModel`]).
//!
//! Loss, as the reference writes it (every term per time step, i.e. the ELBO divided by H):
//! L = −(1/BH)·Σ log π(a|s,z) + β·(1/BH)·Σ KL(q ‖ p) − (1/BH)·Σ log p_ψ(s_{t+H} | s_t, sg(z)).

use serde::{Deserialize, Serialize};

use super::WorldModel;
use crate::error::{Error, Result};
use crate::nn::{
    self, DiagGaussian, GaussianHead, GaussianHeadConfig, GaussianMlp, GaussianMlpConfig, Gru, GruConfig, Mlp, MlpConfig, Module, Tensor,
    activation,
};

/// How the GRU's outputs become one vector per trajectory.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Pooling {
    /// The top layer's final hidden state of each direction: the forward pass after the whole
    /// sequence and the backward pass after the whole reversed sequence.
    FinalHidden,
    /// The top layer's output at the last time index, as the reference does: the backward
    /// direction then contributes a one-step summary (reference-spec.md §2.1 item 4).
    LastStep,
}

/// The policy decoder's factorisation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DecoderKind {
    /// One Gaussian over all action dimensions.
    Mlp,
    /// One scalar Gaussian per action dimension, each conditioned on the dimensions before it
    /// (the reference's default).
    Autoregressive,
}

/// Every shape and weight of the skill model. Defaults are the reference code's except where the
/// doc says otherwise and why.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SkillVaeConfig {
    /// Skill horizon H: actions per skill (thesis: 30 maze2d and antmaze, 20 kitchen, 10 locomotion).
    pub horizon: usize,
    /// Latent size (reference: 16).
    pub z_dim: usize,
    /// Width of every hidden layer and of the GRU (256 in both).
    pub hidden: usize,
    /// Stacked bidirectional GRU layers of the encoder. The thesis says 2, the reference code
    /// runs 4. Measured on maze2d-umaze-v1 at the quick budget (1,500 steps, 128 units, 3 seeds,
    /// `scripts/experiments/encoder_layers.sh`): 1, 2 and 4 layers reach the same validation loss
    /// (0.971, 0.972, 0.976) and skill-BC score (−14.3, −14.2, −14.6) in 140, 213 and 377 s per
    /// VAE (medians). So the presets run 1; the default keeps the thesis' 2, about half the
    /// encoder cost of the reference's 4 and no worse in that measurement.
    pub encoder_layers: usize,
    /// How the encoder pools over time. Default `final-hidden`: the reference's `last-step`
    /// wastes the backward direction's whole pass on a one-step summary.
    pub pooling: Pooling,
    /// Policy decoder factorisation (reference default: autoregressive).
    pub decoder: DecoderKind,
    /// KL weight β. The reference code's default is 0.05; the thesis' appendix says 1e-3 (with
    /// a sweep of 0.01–2 in the authors' runs). Default 0.05, the value the public results came from.
    pub beta: f64,
    /// Floor added to every σ (0 in the reference, which lets log-densities blow up when a σ
    /// collapses; 1e-4 is harmless to the fit and keeps them finite).
    pub min_std: f64,
    /// Learn p_ω(z | s_t) (true, the reference) or use N(0, I).
    pub conditional_prior: bool,
    /// Train the world model alongside (needed by LDCP, OPOSM and the maze2d `q` policy).
    pub world_model: bool,
}

impl Default for SkillVaeConfig {
    fn default() -> Self {
        SkillVaeConfig {
            horizon: 30,
            z_dim: 16,
            hidden: 256,
            encoder_layers: 2,
            pooling: Pooling::FinalHidden,
            decoder: DecoderKind::Autoregressive,
            beta: 0.05,
            min_std: 1e-4,
            conditional_prior: true,
            world_model: true,
        }
    }
}

impl SkillVaeConfig {
    /// Checks every value before anything is built.
    pub fn validate(&self) -> Result<()> {
        let positive = [
            ("horizon", self.horizon),
            ("z_dim", self.z_dim),
            ("hidden", self.hidden),
            ("encoder_layers", self.encoder_layers),
        ];
        crate::error::require_positive("skill model", &positive, "see SkillVaeConfig's defaults")?;
        if !(self.beta.is_finite() && self.beta >= 0.0) {
            return Err(Error::config(
                format!("skill model `beta` = {} is not a finite value ≥ 0", self.beta),
                "use 0.05 (the reference) or 1e-3 (the thesis)",
            ));
        }
        if !(self.min_std.is_finite() && self.min_std >= 0.0) {
            return Err(Error::config(
                format!("skill model `min_std` = {} is not a finite value ≥ 0", self.min_std),
                "use 1e-4, or 0 as the reference",
            ));
        }
        Ok(())
    }
}

/// The trajectory encoder: a per-step state embedding, concatenated with the raw action, through
/// a stacked bidirectional GRU, pooled over time, then a head on the pooled vector. With the
/// default head it is the β-VAE's posterior q_φ(z | s_{t..t+H−1}, a_{t..t+H−1}); VQSkills puts a
/// plain [`Mlp`] there for its deterministic z_e (the same stack, reference-spec.md §7.3).
#[derive(Module, Debug)]
pub struct Encoder<H: Module = GaussianHead> {
    embed: Mlp,
    gru: Gru,
    head: H,
    #[module(skip)]
    pooling: Pooling,
}

impl<H: Module> Encoder<H> {
    /// An encoder of `obs_dim` states and `act_dim` actions whose embedding and GRU are `hidden`
    /// wide; `head(width)` builds the head on the pooled vector of `width` features.
    pub(crate) fn new(
        obs_dim: usize,
        act_dim: usize,
        hidden: usize,
        layers: usize,
        pooling: Pooling,
        device: &nn::Device,
        head: impl FnOnce(usize) -> Result<H>,
    ) -> Result<Self> {
        let gru = GruConfig::new(hidden + act_dim, hidden, layers, true);
        let embed = MlpConfig::new(obs_dim, vec![hidden], hidden).init(device)?;
        let head = head(gru.output_size())?;
        Ok(Encoder {
            embed,
            head,
            gru: gru.init(device)?,
            pooling,
        })
    }

    /// The pooled GRU features of states `[B, H, S]` and actions `[B, H, A]`: `[B, width]`.
    fn pooled(&self, states: Tensor<3>, actions: Tensor<3>) -> Tensor<2> {
        let [b, h, _] = states.dims();
        let embedded = activation::relu(self.embed.forward(nn::rows(states)));
        let width = embedded.dims()[1];
        let embedded = embedded.reshape([b, h, width]);
        let (outputs, hidden) = self.gru.forward(Tensor::cat(vec![embedded, actions], 2), None);
        match self.pooling {
            Pooling::LastStep => {
                let [b, t, w] = outputs.dims();
                outputs.narrow(1, t - 1, 1).reshape([b, w])
            }
            Pooling::FinalHidden => {
                // h_n is [layers·dirs, B, H] in PyTorch's order: the top layer's two directions are last.
                let [ld, b, h] = hidden.dims();
                let dirs = self.gru.directions();
                hidden.narrow(0, ld - dirs, dirs).swap_dims(0, 1).reshape([b, dirs * h])
            }
        }
    }
}

impl Encoder {
    /// The posterior for states `[B, H, S]` and actions `[B, H, A]`.
    pub fn forward(&self, states: Tensor<3>, actions: Tensor<3>) -> DiagGaussian<2> {
        self.head.forward(self.pooled(states, actions))
    }
}

impl Encoder<Mlp> {
    /// The deterministic latent for states `[B, H, S]` and actions `[B, H, A]`: `[B, output]`.
    pub fn forward(&self, states: Tensor<3>, actions: Tensor<3>) -> Tensor<2> {
        self.head.forward(self.pooled(states, actions))
    }
}

/// π_θ(a_t | s_t, z).
#[derive(Module, Debug)]
pub struct PolicyDecoder {
    /// One block (MLP decoder) or one per action dimension (autoregressive).
    blocks: Vec<GaussianMlp>,
    #[module(skip)]
    kind: DecoderKind,
}

impl PolicyDecoder {
    /// A `kind` decoder of `obs_dim` states and `z_dim` latents into `act_dim` actions, every
    /// block `hidden` wide with σ floored at `min_std`.
    pub(crate) fn new(
        kind: DecoderKind,
        obs_dim: usize,
        act_dim: usize,
        z_dim: usize,
        hidden: usize,
        min_std: f64,
        device: &nn::Device,
    ) -> Result<Self> {
        let block = |extra: usize, output: usize| {
            GaussianMlpConfig {
                input: obs_dim + extra + z_dim,
                hidden,
                output,
                min_std,
            }
            .init(device)
        };
        let blocks = match kind {
            DecoderKind::Mlp => vec![block(0, act_dim)?],
            DecoderKind::Autoregressive => (0..act_dim).map(|i| block(i, 1)).collect::<Result<_>>()?,
        };
        Ok(PolicyDecoder { blocks, kind })
    }

    /// log π(a | s, z) summed over action dimensions, for `[..., S]`, `[..., A]`, `[..., Z]`: `[..., 1]`.
    /// Teacher-forced: block i conditions on the data's a^{<i}.
    pub fn log_prob<const D: usize>(&self, states: Tensor<D>, actions: Tensor<D>, z: Tensor<D>) -> Tensor<D> {
        let mut dims = states.dims();
        dims[D - 1] = 1;
        self.log_prob_rows(nn::rows(states), nn::rows(actions), nn::rows(z)).reshape(dims)
    }

    /// [`log_prob`](Self::log_prob) of `[N, ·]` rows, every row one step.
    fn log_prob_rows(&self, states: Tensor<2>, actions: Tensor<2>, z: Tensor<2>) -> Tensor<2> {
        if self.kind == DecoderKind::Mlp {
            return self.blocks[0].forward(Tensor::cat(vec![states, z], 1)).log_prob(actions);
        }
        (0..self.blocks.len())
            .map(|i| {
                self.dimension(i, states.clone(), actions.clone(), z.clone())
                    .log_prob(actions.clone().narrow(1, i, 1))
            })
            .reduce(|a, b| a + b)
            .expect("at least one action dimension")
    }

    /// The autoregressive decoder's distribution of action dimension `i`; it reads a^{<i}, the
    /// first `i` columns of `actions` (later columns are ignored, and may be anything).
    pub fn dimension<const D: usize>(&self, i: usize, states: Tensor<D>, actions: Tensor<D>, z: Tensor<D>) -> DiagGaussian<D> {
        assert_eq!(
            self.kind,
            DecoderKind::Autoregressive,
            "only the autoregressive decoder factorises over dimensions"
        );
        let input = if i == 0 {
            vec![states, z]
        } else {
            vec![states, actions.narrow(D - 1, 0, i), z]
        };
        self.blocks[i].forward(Tensor::cat(input, D - 1))
    }

    /// An action for each row of `states` `[N, S]` and `z` `[N, Z]`. `noise` `[N, A]` is the
    /// standard-normal draw per dimension (zeros give the mean action of each block in turn).
    pub fn sample(&self, states: Tensor<2>, z: Tensor<2>, noise: Tensor<2>) -> Tensor<2> {
        if self.kind == DecoderKind::Mlp {
            return self.blocks[0].forward(Tensor::cat(vec![states, z], 1)).rsample(noise);
        }
        // Left to right: block i sees the dimensions sampled before it.
        let mut columns: Vec<Tensor<2>> = Vec::with_capacity(self.blocks.len());
        for i in 0..self.blocks.len() {
            let previous = if i == 0 { noise.clone() } else { Tensor::cat(columns.clone(), 1) };
            columns.push(
                self.dimension(i, states.clone(), previous, z.clone())
                    .rsample(noise.clone().narrow(1, i, 1)),
            );
        }
        Tensor::cat(columns, 1)
    }
}

/// The loss terms of one batch (each already averaged as in the module docs).
#[derive(Debug, Clone)]
pub struct VaeLoss {
    /// L_a + β·L_KL + L_s: what is minimised.
    pub total: Tensor<1>,
    /// Action negative log-likelihood per step.
    pub action_nll: Tensor<1>,
    /// KL(q ‖ p) per step.
    pub kl: Tensor<1>,
    /// World-model negative log-likelihood of s_{t+H}, per step (0 without a world model).
    pub world_model_nll: Tensor<1>,
}

/// The whole skill model.
#[derive(Module, Debug)]
pub struct SkillVae {
    /// q_φ(z | τ).
    pub encoder: Encoder,
    /// π_θ(a | s, z).
    pub decoder: PolicyDecoder,
    /// p_ω(z | s); `None` means N(0, I).
    pub prior: Option<GaussianMlp>,
    /// p_ψ(s_{t+H} | s_t, z).
    pub world_model: Option<WorldModel>,
    #[module(skip)]
    beta: f64,
    #[module(skip)]
    horizon: usize,
    #[module(skip)]
    z_dim: usize,
    #[module(skip)]
    obs_dim: usize,
    #[module(skip)]
    act_dim: usize,
}

/// A skill model needs both states and actions.
pub(crate) fn check_dims(obs_dim: usize, act_dim: usize) -> Result<()> {
    if obs_dim == 0 || act_dim == 0 {
        return Err(Error::config(
            format!("a skill model needs states and actions, got obs_dim {obs_dim} and act_dim {act_dim}"),
            "check the dataset: `skillrl data info PATH`",
        ));
    }
    Ok(())
}

impl SkillVae {
    /// A freshly initialised model for `obs_dim`-dimensional states and `act_dim`-dimensional
    /// actions; the weights are a function of `seed` alone.
    pub fn new(cfg: &SkillVaeConfig, obs_dim: usize, act_dim: usize, seed: u64, device: &nn::Device) -> Result<Self> {
        cfg.validate()?;
        check_dims(obs_dim, act_dim)?;
        nn::try_init_seeded(device, seed, |device| Self::build(cfg, obs_dim, act_dim, device))
    }

    fn build(cfg: &SkillVaeConfig, obs_dim: usize, act_dim: usize, device: &nn::Device) -> Result<SkillVae> {
        let h = cfg.hidden;
        let encoder = Encoder::new(obs_dim, act_dim, h, cfg.encoder_layers, cfg.pooling, device, |width| {
            GaussianHeadConfig {
                min_std: cfg.min_std,
                ..GaussianHeadConfig::new(width, h, cfg.z_dim)
            }
            .init(device)
        })?;
        let prior = cfg
            .conditional_prior
            .then(|| {
                GaussianMlpConfig {
                    input: obs_dim,
                    hidden: h,
                    output: cfg.z_dim,
                    min_std: cfg.min_std,
                }
                .init(device)
            })
            .transpose()?;
        let world_model = cfg
            .world_model
            .then(|| WorldModel::new(obs_dim, cfg.z_dim, h, cfg.min_std, device))
            .transpose()?;
        Ok(SkillVae {
            encoder,
            decoder: PolicyDecoder::new(cfg.decoder, obs_dim, act_dim, cfg.z_dim, h, cfg.min_std, device)?,
            prior,
            world_model,
            beta: cfg.beta,
            horizon: cfg.horizon,
            z_dim: cfg.z_dim,
            obs_dim,
            act_dim,
        })
    }

    /// p(z | s) for states `[N, S]`: the learned prior, or N(0, I).
    pub fn prior(&self, states: Tensor<2>) -> DiagGaussian<2> {
        match &self.prior {
            Some(p) => p.forward(states),
            None => {
                let [n, _] = states.dims();
                let device = states.device();
                DiagGaussian {
                    mean: Tensor::zeros([n, self.z_dim], &device),
                    std: Tensor::ones([n, self.z_dim], &device),
                }
            }
        }
    }

    /// The loss on a batch: `states` `[B, H+1, S]` (s_t..s_{t+H}), `actions` `[B, H, A]`, and the
    /// reparameterisation noise `eps` `[B, Z]`.
    pub fn loss(&self, states: Tensor<3>, actions: Tensor<3>, eps: Tensor<2>) -> VaeLoss {
        let [b, h1, s] = states.dims();
        let h = h1 - 1;
        assert_eq!(h, self.horizon, "batch horizon {h} but the model was built for {}", self.horizon);
        let seq = states.clone().narrow(1, 0, h);
        let first = states.clone().narrow(1, 0, 1).reshape([b, s]);
        let outcome = states.narrow(1, h, 1).reshape([b, s]);

        let posterior = self.encoder.forward(seq.clone(), actions.clone());
        let z = posterior.rsample(eps);
        let [_, zd] = z.dims();
        let z_steps = z.clone().unsqueeze_dim::<3>(1).expand([b, h, zd]);
        let action_nll = self.decoder.log_prob(seq, actions, z_steps).mean().neg();

        let kl = posterior.kl(&self.prior(first.clone())).mean().div_scalar(h as f64);
        let world_model_nll = match &self.world_model {
            // Detached: the world model must not shape the skills it predicts (thesis eq. 3.4).
            Some(wm) => wm.forward(first, z.detach()).log_prob(outcome).mean().neg().div_scalar(h as f64),
            None => Tensor::zeros([1], &kl.device()),
        };
        let total = action_nll.clone() + kl.clone().mul_scalar(self.beta) + world_model_nll.clone();
        VaeLoss {
            total,
            action_nll,
            kl,
            world_model_nll,
        }
    }

    /// The horizon H the model was built for.
    pub fn horizon(&self) -> usize {
        self.horizon
    }

    /// The latent size.
    pub fn z_dim(&self) -> usize {
        self.z_dim
    }

    /// The state size the model was built for.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// The action size the model was built for.
    pub fn act_dim(&self) -> usize {
        self.act_dim
    }
}
