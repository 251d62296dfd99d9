//! The skill-VAE training step at the reference shapes (reference-spec.md §2): batch 128, the
//! maze2d dimensions (state 4, action 2), one fixed random batch; the rest from the config.
//! Shared by the `vae` and `stages` benches, with its FLOP count (bench/peer/README.md).

use skillrl::nn::{self, Device, OptimConfig, Optimizer, Tensor};
use skillrl::rng::{self, Rng};
use skillrl::skill::{DecoderKind, SkillVae, SkillVaeConfig};

/// Chunks per batch (the reference's VAE batch).
pub const BATCH: usize = 128;
/// maze2d's state size.
pub const OBS: usize = 4;
/// maze2d's action size.
pub const ACT: usize = 2;

/// A model, its optimiser and a batch, ready to be stepped.
pub struct VaeStep {
    /// Taken out for the optimiser step, which consumes the model, and put back after it.
    model: Option<SkillVae>,
    optim: Optimizer,
    states: Tensor<3>,
    actions: Tensor<3>,
    rng: Rng,
    z_dim: usize,
    device: Device,
}

impl VaeStep {
    /// A fresh model of `cfg` with the reference's Adam (lr 5e-5) and a batch of `cfg.horizon`.
    pub fn new(cfg: &SkillVaeConfig) -> Self {
        let device = nn::device();
        let mut rng = rng::seeded(0);
        let states = nn::standard_normal::<3>(&mut rng, [BATCH, cfg.horizon + 1, OBS], &device);
        let actions = nn::standard_normal::<3>(&mut rng, [BATCH, cfg.horizon, ACT], &device).clamp(-1.0, 1.0);
        VaeStep {
            model: Some(SkillVae::new(cfg, OBS, ACT, 0, &device).expect("a valid config")),
            optim: Optimizer::new(OptimConfig::adam(5e-5)).expect("a valid optimiser"),
            states,
            actions,
            rng,
            z_dim: cfg.z_dim,
            device,
        }
    }

    /// One forward pass, backward pass and Adam update with fresh reparameterisation noise;
    /// returns the loss (read back, as training does).
    pub fn run(&mut self) -> f64 {
        let model = self.model.take().expect("put back after every step");
        let eps = nn::standard_normal::<2>(&mut self.rng, [BATCH, self.z_dim], &self.device);
        let loss = model.loss(self.states.clone(), self.actions.clone(), eps).total;
        let (model, stats) = self.optim.step(model, loss);
        self.model = Some(model);
        stats.loss
    }
}

/// Multiply-accumulates per row of a `GaussianMlp` `input → h → h` with two `h → h → output` heads.
fn gaussian_mlp_macs(input: usize, h: usize, output: usize) -> u64 {
    (input * h + h * h + 2 * (h * h + h * output)) as u64
}

/// Multiply-accumulates per row of the autoregressive decoder of `cfg` (block i reads s, a^{<i}, z).
pub fn decoder_macs(cfg: &SkillVaeConfig) -> u64 {
    assert_eq!(cfg.decoder, DecoderKind::Autoregressive, "counted for the autoregressive decoder");
    (0..ACT).map(|i| gaussian_mlp_macs(OBS + i + cfg.z_dim, cfg.hidden, 1)).sum()
}

/// FLOPs of one [`VaeStep::run`] of `cfg`: 2 per MAC, 3× the forward pass's. The forward pass is
/// the state embedding and the decoder on B·H rows, the bidirectional GRU (input and hidden
/// projections of every step, layer and direction), and the posterior head, prior and world
/// model on B rows.
pub fn train_flops(cfg: &SkillVaeConfig) -> u64 {
    assert!(
        cfg.conditional_prior && cfg.world_model,
        "counted with the prior and the world model"
    );
    let (h, z) = (cfg.hidden, cfg.z_dim);
    let rows = (BATCH * cfg.horizon) as u64;
    let gru: u64 = (0..cfg.encoder_layers)
        .map(|l| {
            let input = if l == 0 { h + ACT } else { 2 * h };
            2 * rows * (input * 3 * h + h * 3 * h) as u64
        })
        .sum();
    let embed = rows * (OBS * h + h * h) as u64;
    let head = (BATCH * 2 * (2 * h * h + h * z)) as u64;
    let per_chunk = gaussian_mlp_macs(OBS, h, z) + gaussian_mlp_macs(OBS + z, h, OBS);
    6 * (embed + gru + head + rows * decoder_macs(cfg) + BATCH as u64 * per_chunk)
}
