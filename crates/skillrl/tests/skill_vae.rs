//! The skill β-VAE: decoder factorisation, the detached world model, overfitting a tiny dataset,
//! exact resume of its training, and divergence detection.

use std::path::Path;

use skillrl::data::Chunks;
use skillrl::nn::{self, GradientsParams, Tensor};
use skillrl::rng;
use skillrl::skill::train::{VaeObjective, VaeStageConfig, train_vae};
use skillrl::skill::{DecoderKind, SkillVae, SkillVaeConfig};
use skillrl::train::Objective;

mod common;
use common::smooth_dataset as dataset;

fn small(decoder: DecoderKind) -> SkillVaeConfig {
    SkillVaeConfig {
        horizon: 4,
        z_dim: 3,
        hidden: 24,
        encoder_layers: 1,
        decoder,
        ..SkillVaeConfig::default()
    }
}

fn model(cfg: &SkillVaeConfig) -> SkillVae {
    SkillVae::new(cfg, 3, 2, 7, &nn::device()).unwrap()
}

/// ln N(x; μ, σ) in f64.
fn log_normal(x: f64, mu: f64, sigma: f64) -> f64 {
    -0.5 * ((x - mu) / sigma).powi(2) - sigma.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln()
}

#[test]
fn autoregressive_log_prob_is_the_sum_of_its_dimensions() {
    let vae = model(&small(DecoderKind::Autoregressive));
    let device = nn::device();
    let s = nn::tensor_from(&[0.1, -0.2, 0.3, 0.5, 0.0, -0.4], [2, 3], &device);
    let a = nn::tensor_from(&[0.25, -0.5, 0.1, 0.9], [2, 2], &device);
    let z = nn::tensor_from(&[0.3, 0.1, -0.2, 0.0, 0.4, 0.2], [2, 3], &device);
    let total = nn::to_vec(vae.decoder.log_prob(s.clone(), a.clone(), z.clone()));
    let mut by_hand = [0.0f64; 2];
    for i in 0..2 {
        let d = vae.decoder.dimension(i, s.clone(), a.clone(), z.clone());
        let (mu, sd) = (nn::to_vec(d.mean), nn::to_vec(d.std));
        let av = nn::to_vec(a.clone());
        for row in 0..2 {
            by_hand[row] += log_normal(f64::from(av[2 * row + i]), f64::from(mu[row]), f64::from(sd[row]));
        }
    }
    for row in 0..2 {
        assert!(
            (f64::from(total[row]) - by_hand[row]).abs() < 1e-4,
            "row {row}: {} vs {}",
            total[row],
            by_hand[row]
        );
    }
    // Dimension 0 sees no action; dimension 1 sees a^0.
    let a2 = nn::tensor_from(&[-0.25, 0.7, 0.6, -0.3], [2, 2], &device);
    let d0 = |a: Tensor<2>| nn::to_vec(vae.decoder.dimension(0, s.clone(), a, z.clone()).mean);
    assert_eq!(d0(a.clone()), d0(a2.clone()));
    let d1 = |a: Tensor<2>| nn::to_vec(vae.decoder.dimension(1, s.clone(), a, z.clone()).mean);
    assert_ne!(d1(a), d1(a2), "dimension 1 reads a^0");
}

#[test]
fn world_model_loss_sends_no_gradient_to_the_encoder() {
    let vae = model(&small(DecoderKind::Mlp));
    let data = dataset(3);
    let chunks = Chunks::new(
        &data,
        &VaeStageConfig {
            model: small(DecoderKind::Mlp),
            ..Default::default()
        }
        .chunk_spec(),
    )
    .unwrap();
    let objective = VaeObjective::new(&chunks, 3, nn::device());
    let (states, actions) = objective.tensors(&[0, 5, 9, 12]);
    let eps = nn::standard_normal(&mut rng::seeded(0), [4, 3], &nn::device());
    let loss = vae.loss(states.clone(), actions.clone(), eps.clone());
    let wm = GradientsParams::from_grads(loss.world_model_nll.backward(), &vae);
    assert_eq!(
        nn::grad_norm(&vae.encoder, &wm),
        0.0,
        "the world model's loss must not reach the encoder"
    );
    assert!(nn::grad_norm(vae.world_model.as_ref().unwrap(), &wm) > 0.0);
    // The encoder is connected: the KL and action terms do reach it.
    let loss = vae.loss(states, actions, eps);
    let rest = GradientsParams::from_grads((loss.action_nll + loss.kl).backward(), &vae);
    assert!(nn::grad_norm(&vae.encoder, &rest) > 0.0);
}

fn stage(steps: u64) -> VaeStageConfig {
    let mut cfg = VaeStageConfig {
        model: small(DecoderKind::Autoregressive),
        val_fraction: 0.25,
        ..Default::default()
    };
    cfg.train.steps = steps;
    cfg.train.batch_size = 16;
    cfg.train.steps_per_epoch = Some(5);
    cfg.train.log_every = 5;
    cfg.train.optim.lr = 3e-3;
    cfg
}

#[test]
fn vae_overfits_a_tiny_dataset() {
    let data = dataset(8);
    let dir = tempfile::tempdir().unwrap();
    let cfg = stage(400);
    let (vae, state) = train_vae(&data, &cfg, dir.path(), &mut |_| {}).unwrap();
    assert_eq!(state.step, 400);
    // Reconstruct every training chunk (the split is the one train_vae made) from its posterior mean and the decoder's mean action.
    let chunks = Chunks::new(&data, &cfg.chunk_spec()).unwrap();
    let objective = VaeObjective::new(&chunks, 3, nn::device());
    let (idx, _) = chunks
        .split(cfg.val_fraction, rng::derive(cfg.train.seed, rng::tag::SPLIT))
        .unwrap();
    let (states, actions) = objective.tensors(&idx);
    let [b, h1, s] = states.dims();
    let seq = states.narrow(1, 0, h1 - 1);
    let z = vae.encoder.forward(seq.clone(), actions.clone()).mean;
    let z_steps = z.unsqueeze_dim::<3>(1).expand([b, h1 - 1, 3]).reshape([b * (h1 - 1), 3]);
    let noise = Tensor::zeros([b * (h1 - 1), 2], &nn::device());
    let decoded = vae.decoder.sample(seq.reshape([b * (h1 - 1), s]), z_steps, noise);
    let err = nn::to_vec((decoded - actions.reshape([b * (h1 - 1), 2])).square().mean());
    // The actions have variance ≈ 0.125; a fit that learned nothing stays near it.
    assert!(err[0] < 0.01, "reconstruction MSE {}", err[0]);
    let metrics = std::fs::read_to_string(dir.path().join("metrics.jsonl")).unwrap();
    assert!(metrics.lines().any(|l| l.contains("\"val\"")), "validation rows are logged");
    assert!(dir.path().join("best.safetensors").exists());
}

#[test]
fn resumed_training_equals_uninterrupted_training() {
    let data = dataset(6);
    let (once, twice) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let (a, _) = train_vae(&data, &stage(12), once.path(), &mut |_| {}).unwrap();
    train_vae(&data, &stage(7), twice.path(), &mut |_| {}).unwrap();
    let (b, state) = train_vae(&data, &stage(12), twice.path(), &mut |_| {}).unwrap();
    assert_eq!(state.step, 12);
    assert_eq!(
        nn::named_params(&a),
        nn::named_params(&b),
        "resume must reproduce the uninterrupted run bit for bit"
    );
    let rows = |d: &Path| {
        std::fs::read_to_string(d.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .filter(|l| l.contains("\"train\""))
            .count()
    };
    assert_eq!(rows(once.path()), rows(twice.path()), "no duplicated metric rows after a resume");
}

#[test]
fn divergence_stops_with_a_diagnosis_and_keeps_the_checkpoint() {
    struct Poisoned<'a>(VaeObjective<'a>);
    impl Objective for Poisoned<'_> {
        type Model = SkillVae;
        fn loss(&self, model: &SkillVae, batch: &[usize], rng: &mut rng::Rng) -> skillrl::train::Losses {
            let mut l = self.0.loss(model, batch, rng);
            l.total = l.total.mul_scalar(f64::NAN);
            l
        }
    }
    let data = dataset(4);
    let cfg = stage(3);
    let chunks = Chunks::new(&data, &cfg.chunk_spec()).unwrap();
    let objective = Poisoned(VaeObjective::new(&chunks, 3, nn::device()));
    let dir = tempfile::tempdir().unwrap();
    let idx: Vec<usize> = (0..chunks.len()).collect();
    let err = skillrl::train::train(&objective, model(&cfg.model), &idx, &[], &cfg.train, dir.path(), &mut |_| {})
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("diverged at step 0") && err.contains("loss = NaN") && err.contains("lower the learning rate"),
        "{err}"
    );
    assert!(err.contains("kl = "), "the loss terms are named: {err}");
    assert!(!dir.path().join("state.json").exists(), "no checkpoint of diverged weights");
}
