//! The latent Q-network Q(s, z) (thesis App. A.3; reference-spec.md §5.1).
//!
//! Both architectures share one shape: an optional encoder per input, a **joint** Linear on the
//! concatenation [a(s); b(z)], LayerNorm and GELU, then an MLP tail down to one value:
//!
//! - [`QArch::Mlp`], the thesis' "4 layer MLP, 128 hidden, LayerNorm before each activation":
//!   no encoders, joint Linear(s+z → h), then `layers − 2` hidden Linear(h → h) and Linear(h → 1),
//!   each hidden layer `Linear – LN – GELU`.
//! - [`QArch::Reference`], the reference code's two-branch net: a(s) = Linear(s→256)–LN–GELU–
//!   Linear(256→256)–LN–GELU, b(z) = Linear(z→128)–LN–GELU–Linear(128→128)–LN–GELU, joint
//!   Linear(384→128)–LN–GELU, tail Linear(128→32)–LN–GELU–Linear(32→1).
//!
//! # Scoring a support set
//!
//! The target and the policy score n candidate latents per state. Because the joint layer is
//! linear in its input, W·[a; b] + c = (W_a·a + c) + W_b·b, so [`QNet::forward_support`] computes
//! the state encoder and the state block W_a·a + c **once per state** and broadcasts it over the
//! n latents; only the latent encoder, W_b·b and the tail run per pair. For the reference net
//! that cuts the per-pair cost from ≈145 k to ≈38 k MACs (the 256-wide state branch and two
//! thirds of the joint layer leave the inner loop). The joint weight is one parameter, sliced at
//! run time, so the checkpoint and the initialisation are exactly those of a Linear on the
//! concatenation.
//!
//! # On the host
//!
//! Scoring needs no gradients, and through burn the per-op cost dominates it: one decision's 50
//! candidates took 234 µs for both reference nets, for about 4 M multiply-adds. [`HostQNet`] is a
//! frozen copy that runs [`QNet::forward_support`] tile by tile on plain arrays, the way the
//! denoiser's sampling pass does ([`crate::nn::frozen`]), with the same arithmetic, so its values
//! are the burn path's bit for bit on flex (tested).

use std::borrow::Cow;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::nn::{
    self, Activation, Device, FrozenLinear, FrozenMlp, FrozenNorm, LayerNorm, LayerNormConfig, Linear, LinearConfig, Mlp, MlpConfig,
    Module, Tensor,
};

/// Which Q-network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum QArch {
    /// The reference code's two-branch network (state 2×256, latent 2×128, head 384→128→32→1).
    Reference,
    /// An MLP on [s, z] with `layers` Linear layers (the last one the scalar output) of width
    /// `hidden`, LayerNorm before each GELU. The thesis: `hidden` 128, `layers` 4.
    Mlp {
        /// Width of every hidden layer, at least 1.
        hidden: usize,
        /// Linear layers including the output layer, at least 2.
        layers: usize,
    },
}

/// Q-network settings. Plain data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct QNetConfig {
    /// The architecture. Default: the thesis' 4-layer, 128-wide MLP.
    pub arch: QArch,
}

impl Default for QNetConfig {
    fn default() -> Self {
        QNetConfig {
            arch: QArch::Mlp { hidden: 128, layers: 4 },
        }
    }
}

/// Widths of the reference network (reference-spec.md §5.1).
const REF_STATE: usize = 256;
const REF_LATENT: usize = 128;
const REF_JOINT: usize = 128;
const REF_TAIL: usize = 32;

impl QNetConfig {
    /// Checks the architecture's sizes.
    pub fn validate(&self) -> Result<()> {
        if let QArch::Mlp { hidden, layers } = self.arch {
            if hidden == 0 {
                return Err(Error::config(
                    "Q-network `arch.hidden` is 0",
                    "use a positive width, e.g. 128 (the thesis)",
                ));
            }
            if layers < 2 {
                return Err(Error::config(
                    format!("Q-network `arch.layers` must be at least 2 (a hidden layer and the output), got {layers}"),
                    "use 4 (the thesis)",
                ));
            }
        }
        Ok(())
    }

    /// Builds the network for `state_dim`-dimensional states and `z_dim`-dimensional latents
    /// with burn's default (PyTorch's) initialisation. Use [`QNet::new`] for seeded weights.
    pub fn init(&self, state_dim: usize, z_dim: usize, device: &Device) -> Result<QNet> {
        self.validate()?;
        if state_dim == 0 || z_dim == 0 {
            return Err(Error::config(
                format!("a Q-network needs states and latents, got state_dim {state_dim} and z_dim {z_dim}"),
                "check the dataset's observation size and the skill model's z_dim",
            ));
        }
        let hidden_mlp = |input: usize, hidden: Vec<usize>, output: usize| MlpConfig {
            activation: Activation::Gelu,
            layer_norm: true,
            ..MlpConfig::new(input, hidden, output)
        };
        let branch = |input: usize, width: usize| -> Result<Branch> {
            Ok(Branch {
                mlp: hidden_mlp(input, vec![width], width).init(device)?,
                norm: LayerNormConfig::new(width).init(device),
            })
        };
        let (state_branch, latent_branch, state_width, latent_width, joint, tail) = match self.arch {
            QArch::Reference => (
                Some(branch(state_dim, REF_STATE)?),
                Some(branch(z_dim, REF_LATENT)?),
                REF_STATE,
                REF_LATENT,
                REF_JOINT,
                hidden_mlp(REF_JOINT, vec![REF_TAIL], 1),
            ),
            QArch::Mlp { hidden, layers } => (
                None,
                None,
                state_dim,
                z_dim,
                hidden,
                hidden_mlp(hidden, vec![hidden; layers - 2], 1),
            ),
        };
        Ok(QNet {
            state_branch,
            latent_branch,
            joint: LinearConfig::new(state_width + latent_width, joint).init(device),
            joint_norm: LayerNormConfig::new(joint).init(device),
            tail: tail.init(device)?,
            state_dim,
            z_dim,
            state_width,
        })
    }
}

/// An encoder `Linear – LN – GELU – Linear – LN – GELU`: an [`Mlp`] with one hidden layer plus
/// the LayerNorm and GELU its output layer lacks.
#[derive(Module, Debug)]
struct Branch {
    mlp: Mlp,
    norm: LayerNorm,
}

impl Branch {
    fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        nn::norm_gelu(self.mlp.forward(x), &self.norm, None)
    }
}

/// Q(s, z). Parameter names: `state_branch.*` and `latent_branch.*` (reference only),
/// `joint.weight` `[state_width + latent_width, hidden]` (state rows first), `joint.bias`,
/// `joint_norm.*`, `tail.*`.
#[derive(Module, Debug)]
pub struct QNet {
    state_branch: Option<Branch>,
    latent_branch: Option<Branch>,
    joint: Linear,
    joint_norm: LayerNorm,
    tail: Mlp,
    #[module(skip)]
    state_dim: usize,
    #[module(skip)]
    z_dim: usize,
    /// Rows of `joint.weight` that multiply the state features.
    #[module(skip)]
    state_width: usize,
}

impl QNet {
    /// A freshly initialised network whose weights are a function of `seed` alone.
    pub fn new(cfg: &QNetConfig, state_dim: usize, z_dim: usize, seed: u64, device: &Device) -> Result<Self> {
        nn::try_init_seeded(device, seed, |d| cfg.init(state_dim, z_dim, d))
    }

    /// State features.
    pub fn state_dim(&self) -> usize {
        self.state_dim
    }

    /// Latent features.
    pub fn z_dim(&self) -> usize {
        self.z_dim
    }

    fn encode_state<const D: usize>(&self, s: Tensor<D>) -> Tensor<D> {
        match &self.state_branch {
            Some(b) => b.forward(s),
            None => s,
        }
    }

    fn encode_latent<const D: usize>(&self, z: Tensor<D>) -> Tensor<D> {
        match &self.latent_branch {
            Some(b) => b.forward(z),
            None => z,
        }
    }

    /// Everything after the joint Linear: LN, GELU, tail. `[..., hidden]` → `[..., 1]`.
    fn head<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        self.tail.forward(nn::norm_gelu(x, &self.joint_norm, None))
    }

    /// Q(s_i, z_i) for states `[B, S]` and latents `[B, Z]`, as `[B]`.
    ///
    /// # Panics
    /// On shapes that do not match the network (a caller bug).
    pub fn forward(&self, states: Tensor<2>, z: Tensor<2>) -> Tensor<1> {
        let [b, s] = states.dims();
        let [bz, zd] = z.dims();
        assert!(
            s == self.state_dim && zd == self.z_dim && bz == b,
            "QNet::forward: states {:?} and latents {:?} for a net of state_dim {} and z_dim {}",
            [b, s],
            [bz, zd],
            self.state_dim,
            self.z_dim
        );
        let x = Tensor::cat(vec![self.encode_state(states), self.encode_latent(z)], 1);
        self.head(nn::linear(&self.joint, x)).reshape([b])
    }

    /// Q(s_i, z_ik) for states `[B, S]` and a support set of n latents per state `[B, n, Z]`,
    /// as `[B, n]`. Equals [`forward`](Self::forward) on each state repeated n times, with the
    /// state-only work done once per state (module docs).
    ///
    /// # Panics
    /// On shapes that do not match the network, or n = 0.
    pub fn forward_support(&self, states: Tensor<2>, support: Tensor<3>) -> Tensor<2> {
        let [b, s] = states.dims();
        let [bz, n, zd] = support.dims();
        assert!(
            s == self.state_dim && zd == self.z_dim && bz == b && n > 0,
            "QNet::forward_support: states {:?} and support {:?} for a net of state_dim {} and z_dim {}",
            [b, s],
            [bz, n, zd],
            self.state_dim,
            self.z_dim
        );
        let w = self.joint.weight.val();
        let [rows, hidden] = w.dims();
        let bias = self.joint.bias.as_ref().map(|b| b.val());
        let per_state = nn::affine(self.encode_state(states), w.clone().narrow(0, 0, self.state_width), bias);
        let latents = self.encode_latent(support.reshape([b * n, zd]));
        let per_pair = nn::affine(latents, w.narrow(0, self.state_width, rows - self.state_width), None).reshape([b, n, hidden]);
        let x = per_pair + per_state.unsqueeze_dim::<3>(1);
        self.head(x).reshape([b, n])
    }
}

/// A [`QNet`] frozen on the host, for scoring support sets without burn (module docs).
#[derive(Debug, Clone)]
pub struct HostQNet {
    state_branch: Option<HostBranch>,
    latent_branch: Option<HostBranch>,
    /// The joint Linear's state rows, with its bias, and its latent rows.
    joint: [FrozenLinear; 2],
    joint_norm: FrozenNorm,
    tail: FrozenMlp,
    state_dim: usize,
    z_dim: usize,
}

/// A [`Branch`] frozen on the host.
#[derive(Debug, Clone)]
struct HostBranch {
    mlp: FrozenMlp,
    norm: FrozenNorm,
}

impl HostBranch {
    fn new(branch: &Branch) -> Self {
        HostBranch {
            mlp: FrozenMlp::new(&branch.mlp),
            norm: FrozenNorm::new(&branch.norm),
        }
    }

    /// The branch's features of the rows of `x`, or the rows themselves without a branch.
    fn encode<'a>(branch: &Option<HostBranch>, x: &'a [f32]) -> Cow<'a, [f32]> {
        match branch {
            Some(b) => {
                let mut y = b.mlp.forward(x);
                b.norm.gelu_rows(&mut y, None);
                Cow::Owned(y)
            }
            None => Cow::Borrowed(x),
        }
    }
}

impl HostQNet {
    /// A copy of `net`'s current weights.
    pub fn new(net: &QNet) -> Self {
        let rows = net.joint.weight.val().dims()[0];
        HostQNet {
            state_branch: net.state_branch.as_ref().map(HostBranch::new),
            latent_branch: net.latent_branch.as_ref().map(HostBranch::new),
            joint: [
                FrozenLinear::input_rows(&net.joint, 0, net.state_width, true),
                FrozenLinear::input_rows(&net.joint, net.state_width, rows - net.state_width, false),
            ],
            joint_norm: FrozenNorm::new(&net.joint_norm),
            tail: FrozenMlp::new(&net.tail),
            state_dim: net.state_dim,
            z_dim: net.z_dim,
        }
    }

    /// [`QNet::forward_support`] on host arrays: Q(s_i, z_ik) `[B·n]` for states `[B, S]` and
    /// support sets `[B, n, Z]`, in tiles within one state's set ([`nn::frozen::group_tiles`]),
    /// so that a state's values do not depend on the other states of the call.
    ///
    /// # Panics
    /// On arrays whose sizes do not match the network or each other (a caller bug).
    pub fn forward_support(&self, states: &[f32], support: &[f32]) -> Vec<f32> {
        let (s, z) = (self.state_dim, self.z_dim);
        let b = states.len() / s;
        assert!(
            b > 0 && states.len() == b * s && support.len().is_multiple_of(b * z) && !support.is_empty(),
            "HostQNet::forward_support: {} state values and {} support values for a net of state_dim {s} and z_dim {z}",
            states.len(),
            support.len()
        );
        let n = support.len() / (b * z);
        let per_state = self.joint[0].apply(&HostBranch::encode(&self.state_branch, states));
        let hidden = self.joint[0].output();
        let tiles: Vec<Vec<f32>> = nn::frozen::group_tiles(b * n, n)
            .par_iter()
            .map(|&(start, len)| {
                let latents = HostBranch::encode(&self.latent_branch, &support[start * z..(start + len) * z]);
                // The state's block is the tile's bias: added to the product, as burn adds it.
                let state = &per_state[start / n * hidden..(start / n + 1) * hidden];
                let mut x = self.joint[1].apply_with_bias(&latents, state);
                self.joint_norm.gelu_rows(&mut x, None);
                self.tail.forward(&x)
            })
            .collect();
        tiles.concat()
    }
}
