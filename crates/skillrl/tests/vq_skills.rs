//! VQSkills: quantisation and the straight-through gradient, each loss term by hand, the γ term,
//! dead-code re-seeding through the training loop, overfitting a tiny dataset, exact resume, and
//! the two planners (exhaustive search and CEM with snapping) on a hand-set world model, batch
//! independence, and whole episodes on maze2d. Snapping itself is tested in `cem.rs`.

use std::collections::HashMap;
use std::path::Path;

use skillrl::data::Chunks;
use skillrl::env::Task;
use skillrl::env::maze2d::Profile;
use skillrl::eval::{EvalOptions, evaluate};
use skillrl::nn::{self, Module, Tensor};
use skillrl::plan::CemConfig;
use skillrl::policy::vq_plan::snapped_rollout;
use skillrl::policy::{Decode, Policy, SkillPolicyConfig, VqCemConfig, VqCemPolicy, VqSearchConfig, VqSearchPolicy};
use skillrl::rng;
use skillrl::skill::vq_train::{CodebookGuard, VqObjective, VqStageConfig, train_vq};
use skillrl::skill::{CodeUsage, DecoderKind, VqSkillConfig, VqSkillModel, vq_terms};
use skillrl::train::{Objective, TrainConfig};

mod common;
use common::{SetParams, matrix, smooth_dataset as dataset};

/// A small model for the 3-d states and 2-d actions of `smooth_dataset`.
fn small(codes: usize, slots: usize) -> VqSkillConfig {
    VqSkillConfig {
        horizon: 4,
        z_dim: 3,
        slots,
        codes,
        hidden: 24,
        encoder_layers: 1,
        ..VqSkillConfig::default()
    }
}

fn model(cfg: &VqSkillConfig, obs: usize, act: usize) -> VqSkillModel {
    VqSkillModel::new(cfg, obs, act, 7, &nn::device()).unwrap()
}

fn close(a: &[f32], b: &[f32], tol: f32, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    for (x, y) in a.iter().zip(b) {
        assert!((x - y).abs() <= tol, "{what}: {a:?} vs {b:?}");
    }
}

/// A leaf tensor that keeps its gradient.
fn leaf(values: &[f32], shape: [usize; 2]) -> Tensor<2> {
    nn::tensor_from(values, shape, &nn::device()).require_grad()
}

fn codes_of(t: Tensor<2, skillrl::nn::Int>) -> Vec<i64> {
    t.into_data().try_into_vec_as::<i64>().unwrap()
}

#[test]
fn quantization_returns_the_nearest_codebook_vectors() {
    let m = model(&small(5, 3), 3, 2);
    let book = m.codebook().unwrap();
    let z_e = nn::standard_normal(&mut rng::seeded(1), [6, 9], &nn::device()).mul_scalar(0.3);
    let q = m.quantize(z_e.clone());
    let (e, zq, st, codes) = (
        nn::to_vec(z_e),
        nn::to_vec(q.z_q),
        nn::to_vec(q.straight_through),
        codes_of(q.codes.clone()),
    );
    assert_eq!(q.codes.dims(), [6, 3]);
    let mut used = std::collections::HashSet::new();
    for (slot, code) in codes.iter().enumerate() {
        let code = *code as usize;
        used.insert(code);
        let span = slot * 3..(slot + 1) * 3;
        assert_eq!(&zq[span.clone()], book.vector(code), "slot {slot} is exactly code {code}");
        assert_eq!(code, book.nearest(&e[span.clone()]), "slot {slot}: the nearest code");
        // The straight-through value is z_e + (z_q − z_e): z_q up to rounding.
        close(&st[span.clone()], &zq[span], 1e-6, "straight-through value");
    }
    assert!(used.len() > 1, "a spread of inputs uses several codes: {used:?}");
}

#[test]
fn straight_through_hands_the_decoder_gradient_to_z_e() {
    let m = model(&small(4, 2), 3, 2);
    let device = nn::device();
    let mut r = rng::seeded(2);
    let states = nn::standard_normal(&mut r, [5, 3], &device);
    let actions = nn::standard_normal(&mut r, [5, 2], &device);
    let e: Vec<f32> = nn::to_vec(nn::standard_normal(&mut r, [5, 6], &device).mul_scalar(0.2));

    let z_e = leaf(&e, [5, 6]);
    let q = m.quantize(z_e.clone());
    let z_q_values = nn::to_vec(q.z_q.clone());
    let loss = m.decoder.log_prob(states.clone(), actions.clone(), q.straight_through).mean();
    let grads = loss.backward();
    let through = nn::to_vec(z_e.grad(&grads).expect("z_e gets a gradient"));
    let codebook = m.codebook.val().grad(&grads).map(nn::to_vec).unwrap_or_default();
    assert!(
        codebook.iter().all(|&g| g == 0.0),
        "the decoder's loss must not reach the codebook: {codebook:?}"
    );

    // Independently: the decoder's gradient with respect to z_q itself, as a leaf.
    let z_q = leaf(&z_q_values, [5, 6]);
    let direct = m.decoder.log_prob(states, actions, z_q.clone()).mean().backward();
    let direct = nn::to_vec(z_q.grad(&direct).unwrap());
    assert!(direct.iter().any(|&g| g != 0.0));
    close(&through, &direct, 1e-5, "∂L/∂z_e vs ∂L/∂z_q");
}

#[test]
fn each_loss_term_matches_a_hand_computation() {
    // Two chunks of two slots of z_dim 2 against codes c0 = (0, 0), c1 = (1, 0), c2 = (0, −1).
    let cfg = VqSkillConfig {
        z_dim: 2,
        codebook_weight: 0.3,
        commitment_weight: 0.7,
        norm_weight: 0.2,
        ..small(3, 2)
    };
    let m = model(&cfg, 3, 2).with_codebook(&[0.0, 0.0, 1.0, 0.0, 0.0, -1.0]).unwrap();
    let e = [0.2, 0.1, 0.9, -0.3, 0.1, -0.8, -0.4, 0.0];
    let z_e = leaf(&e, [2, 4]);
    let q = m.quantize(z_e.clone());
    // Nearest codes: (0.2, 0.1) → c0, (0.9, −0.3) → c1, (0.1, −0.8) → c2, (−0.4, 0) → c0.
    assert_eq!(codes_of(q.codes.clone()), vec![0, 1, 2, 0]);
    let t = vq_terms(z_e.clone(), q.z_q.clone());
    // ‖z_e − z_q‖² per chunk: 0.05 + 0.10 = 0.15 and 0.05 + 0.16 = 0.21, mean 0.18;
    // ‖z_e‖²: 0.95 and 0.81, mean 0.88.
    close(&nn::to_vec(t.codebook.clone()), &[0.18], 1e-6, "codebook term");
    close(&nn::to_vec(t.commitment.clone()), &[0.18], 1e-6, "commitment term");
    close(&nn::to_vec(t.norm.clone()), &[0.88], 1e-6, "norm term");

    let book_grad = |loss: Tensor<1>| {
        let g = loss.backward();
        let book = m.codebook.val().grad(&g).map(nn::to_vec).unwrap_or(vec![0.0; 6]);
        let enc = z_e.grad(&g).map(nn::to_vec).unwrap_or(vec![0.0; 8]);
        (book, enc)
    };
    // The codebook term moves only the codes: ∂/∂c = (2/B)·Σ_{slots on c} (c − z_e).
    let (book, enc) = book_grad(t.codebook);
    close(&book, &[0.2, -0.1, 0.1, 0.3, -0.1, -0.2], 1e-6, "codebook term → codes");
    assert!(enc.iter().all(|&g| g == 0.0), "codebook term → z_e: {enc:?}");
    // The commitment term moves only the encoder: ∂/∂z_e = (2/B)·(z_e − z_q).
    let (book, enc) = book_grad(t.commitment);
    assert!(book.iter().all(|&g| g == 0.0), "commitment term → codes: {book:?}");
    close(&enc, &[0.2, 0.1, -0.1, -0.3, 0.1, 0.2, -0.4, 0.0], 1e-6, "commitment term → z_e");
    // ‖z_e‖²: ∂/∂z_e = (2/B)·z_e.
    let (_, enc) = book_grad(t.norm);
    close(&enc, &e, 1e-6, "norm term → z_e");

    // The model's loss: every term wired as documented, and the total their weighted sum.
    let data = dataset(2);
    let stage = VqStageConfig {
        model: cfg.clone(),
        ..VqStageConfig::default()
    };
    let chunks = Chunks::new(&data, &stage.chunk_spec()).unwrap();
    let objective = VqObjective::new(&chunks, CodebookGuard::default(), nn::device());
    let (states, actions) = objective.tensors(&[0, 3, 9]);
    let l = m.loss(states.clone(), actions.clone());
    let seq = states.clone().narrow(1, 0, 4);
    let first = states.clone().narrow(1, 0, 1).reshape([3, 3]);
    let outcome = states.narrow(1, 4, 1).reshape([3, 3]);
    let z_e = m.encoder.forward(seq.clone(), actions.clone());
    let q = m.quantize(z_e.clone());
    let v = |t: Tensor<1>| nn::to_vec(t)[0];
    let t = vq_terms(z_e.clone(), q.z_q.clone());
    let z_steps = q.z_q.clone().unsqueeze_dim::<3>(1).expand([3, 4, 4]);
    let by_hand = [
        -v(m.decoder.log_prob(seq, actions, z_steps).mean()),
        v(t.codebook),
        v(t.commitment),
        v(t.norm),
        -v(m.world_model.forward(first.clone(), q.z_q.clone()).log_prob(outcome).mean()),
        -v(m.prior(first.clone()).log_prob(z_e).mean()),
    ];
    let log_p = nn::to_vec(m.code_log_probs(first));
    let codes = codes_of(q.codes);
    let code_nll = -(0..3)
        .map(|b| (0..2).map(|j| log_p[(b * 2 + j) * 3 + codes[b * 2 + j] as usize]).sum::<f32>())
        .sum::<f32>()
        / 3.0;
    let terms = [
        v(l.action_nll),
        v(l.vq.codebook),
        v(l.vq.commitment),
        v(l.vq.norm),
        v(l.world_model_nll.clone()),
        v(l.prior_nll.clone()),
        v(l.code_prior_nll.clone()),
    ];
    close(&terms[..6], &by_hand, 1e-5, "terms");
    close(&terms[6..], &[code_nll], 1e-5, "code prior term");
    let weighted = terms[0] + 0.3 * terms[1] + 0.7 * terms[2] + 0.2 * terms[3] + terms[4] + terms[5] + terms[6];
    close(&[v(l.total)], &[weighted], 1e-4, "total");

    // The world model and the Gaussian prior train on detached latents: nothing reaches the
    // encoder or the codes from them.
    for (name, term) in [
        ("world model", l.world_model_nll),
        ("prior", l.prior_nll),
        ("code prior", l.code_prior_nll),
    ] {
        let g = nn::GradientsParams::from_grads(term.backward(), &m);
        assert_eq!(nn::grad_norm(&m.encoder, &g), 0.0, "{name} → encoder");
        assert_eq!(nn::grad_norm(&m.codebook, &g), 0.0, "{name} → codebook");
    }
}

#[test]
fn code_usage_counts_and_perplexity() {
    let u = CodeUsage::new(4, &[0, 1, 1, 0]);
    assert_eq!((u.used(), u.dead()), (2, vec![2, 3]));
    assert!((u.perplexity() - 2.0).abs() < 1e-12);
    assert!((CodeUsage::new(3, &[2, 2, 2]).perplexity() - 1.0).abs() < 1e-12);
    assert!((CodeUsage::new(3, &[0, 1, 2]).perplexity() - 3.0).abs() < 1e-12);
}

/// A training stage on `smooth_dataset` that validates and checkpoints every 5 steps.
fn stage(steps: u64, model: VqSkillConfig) -> VqStageConfig {
    let mut cfg = VqStageConfig {
        model,
        val_fraction: 0.25,
        ..VqStageConfig::default()
    };
    cfg.train.steps = steps;
    cfg.train.batch_size = 16;
    cfg.train.steps_per_epoch = Some(5);
    cfg.train.log_every = 5;
    cfg.train.optim.lr = 3e-3;
    cfg
}

/// The mean ‖z_e‖² of `model` over every chunk of `data`.
fn mean_norm(model: &VqSkillModel, data: &skillrl::data::Dataset, cfg: &VqStageConfig) -> f32 {
    let chunks = Chunks::new(data, &cfg.chunk_spec()).unwrap();
    let objective = VqObjective::new(&chunks, cfg.codebook.clone(), nn::device());
    let idx: Vec<usize> = (0..chunks.len()).collect();
    let (_, outputs) = objective.usage(model, &idx);
    outputs.iter().map(|v| v * v).sum::<f32>() / chunks.len() as f32
}

#[test]
fn the_norm_term_shrinks_the_latents() {
    let data = dataset(6);
    let mut norms = Vec::new();
    for gamma in [0.0, 1.0] {
        let cfg = stage(
            100,
            VqSkillConfig {
                norm_weight: gamma,
                ..small(8, 2)
            },
        );
        let dir = tempfile::tempdir().unwrap();
        let (m, _) = train_vq(&data, &cfg, dir.path(), &mut |_| {}).unwrap();
        norms.push(mean_norm(&m, &data, &cfg));
    }
    println!("mean ‖z_e‖² without γ {}, with γ = 1 {}", norms[0], norms[1]);
    assert!(norms[1] < 0.5 * norms[0], "γ = 1 gives {} against {} without", norms[1], norms[0]);
}

#[test]
fn dead_codes_are_reseeded_to_encoder_outputs() {
    let data = dataset(4);
    let cfg = small(4, 1);
    let stage = VqStageConfig {
        model: cfg.clone(),
        ..VqStageConfig::default()
    };
    // Code 3 sits far from anything the encoder emits: it is never nearest.
    let fresh = model(&cfg, 3, 2);
    let mut book = nn::to_vec(fresh.codebook.val());
    book[9..12].copy_from_slice(&[50.0, 50.0, 50.0]);
    let fresh = fresh.with_codebook(&book).unwrap();

    let chunks = Chunks::new(&data, &stage.chunk_spec()).unwrap();
    let objective = VqObjective::new(&chunks, CodebookGuard::default(), nn::device());
    let idx: Vec<usize> = (0..chunks.len()).collect();
    let (before, _) = objective.usage(&fresh, &idx);
    assert_eq!(before.counts[3], 0, "code 3 starts dead");

    let train = TrainConfig {
        steps: 3,
        batch_size: 8,
        steps_per_epoch: Some(3),
        log_every: 1,
        ..TrainConfig::default()
    };
    let dir = tempfile::tempdir().unwrap();
    let (trained, _) = skillrl::train::train(&objective, fresh, &idx, &[], &train, dir.path(), &mut |_| {}).unwrap();

    // Code 3 now sits exactly on one of the encoder's outputs (the encoder is the one the epoch
    // ended with: re-seeding changes only the codebook), so it is in use.
    let moved = nn::to_vec(trained.codebook.val())[9..12].to_vec();
    let (after, outputs) = objective.usage(&trained, &idx);
    assert!(
        outputs.chunks(3).any(|o| o == moved.as_slice()),
        "code 3 = {moved:?} is not an encoder output"
    );
    assert!(after.counts[3] > 0, "the re-seeded code is used: {:?}", after.counts);

    let metrics = std::fs::read_to_string(dir.path().join("metrics.jsonl")).unwrap();
    let row: serde_json::Value = metrics
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .find(|r: &serde_json::Value| r["split"] == "epoch")
        .expect("an end-of-epoch row");
    println!("{row}");
    let (used, perplexity, reseeded) = (
        row["codes_used"].as_f64().unwrap(),
        row["code_perplexity"].as_f64().unwrap(),
        row["codes_reseeded"].as_f64().unwrap(),
    );
    assert_eq!((row["step"].as_u64(), row["epoch"].as_u64()), (Some(3), Some(0)));
    assert!(used <= 3.0 && reseeded == 4.0 - used, "used {used}, re-seeded {reseeded}");
    assert!((1.0..=used).contains(&perplexity), "perplexity {perplexity} of {used} codes");

    // With re-seeding off the guard only measures.
    let off = VqObjective::new(
        &chunks,
        CodebookGuard {
            reseed_dead: false,
            ..CodebookGuard::default()
        },
        nn::device(),
    );
    let end = off.end_epoch(trained.clone(), 1, &idx, &mut rng::seeded(0)).unwrap();
    assert_eq!(
        nn::named_params(&end.model),
        nn::named_params(&trained),
        "without re-seeding nothing moves"
    );
    assert_eq!(
        end.metrics.iter().map(|m| m.0).collect::<Vec<_>>(),
        vec!["codes_used", "code_perplexity"]
    );
}

#[test]
fn vq_overfits_a_tiny_dataset() {
    let data = dataset(8);
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = stage(400, small(8, 2));
    // Decayed to 0, so that the check reads a converged fit rather than wherever Adam's jitter at
    // lr 3e-3 left the last step (0.0012–0.0197 at 400–800 constant-lr steps on an AMD EPYC).
    cfg.train.optim.schedule = nn::Schedule::Cosine {
        warmup_steps: 0,
        total_steps: 400,
        final_fraction: 0.0,
    };
    let (m, state) = train_vq(&data, &cfg, dir.path(), &mut |_| {}).unwrap();
    assert_eq!(state.step, 400);
    // Reconstruct every training chunk from its quantised latent and the decoder's mean action.
    let chunks = Chunks::new(&data, &cfg.chunk_spec()).unwrap();
    let objective = VqObjective::new(&chunks, cfg.codebook.clone(), nn::device());
    let (idx, _) = chunks
        .split(cfg.val_fraction, rng::derive(cfg.train.seed, rng::tag::SPLIT))
        .unwrap();
    let (states, actions) = objective.tensors(&idx);
    let [b, h1, s] = states.dims();
    let h = h1 - 1;
    let seq = states.narrow(1, 0, h);
    let z = m.quantize(m.encoder.forward(seq.clone(), actions.clone())).z_q;
    let z_steps = z.unsqueeze_dim::<3>(1).expand([b, h, 6]).reshape([b * h, 6]);
    let noise = Tensor::zeros([b * h, 2], &nn::device());
    let decoded = m.decoder.sample(seq.reshape([b * h, s]), z_steps, noise);
    let err = nn::to_vec((decoded - actions.reshape([b * h, 2])).square().mean())[0];
    let (usage, _) = objective.usage(&m, &idx);
    println!(
        "reconstruction MSE {err}, code usage {:?}, perplexity {}",
        usage.counts,
        usage.perplexity()
    );
    // The actions have variance ≈ 0.125; a fit that learned nothing stays near it.
    assert!(err < 0.01, "reconstruction MSE {err}");
    let metrics = std::fs::read_to_string(dir.path().join("metrics.jsonl")).unwrap();
    assert!(metrics.lines().any(|l| l.contains("\"val\"")), "validation rows are logged");
    assert!(metrics.lines().any(|l| l.contains("code_perplexity")), "usage rows are logged");
    assert!(dir.path().join("best.safetensors").exists());
}

#[test]
fn resumed_training_equals_uninterrupted_training() {
    // 16 codes for one slot: some die, so the runs re-seed at the epoch ends (steps 5 and 10),
    // and the interrupted run stops mid-epoch (step 7), where nothing of the epoch is kept.
    let data = dataset(6);
    let cfg = |steps| stage(steps, small(16, 1));
    let (once, twice) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let (a, _) = train_vq(&data, &cfg(12), once.path(), &mut |_| {}).unwrap();
    train_vq(&data, &cfg(7), twice.path(), &mut |_| {}).unwrap();
    let (b, state) = train_vq(&data, &cfg(12), twice.path(), &mut |_| {}).unwrap();
    assert_eq!(state.step, 12);
    assert_eq!(
        nn::named_params(&a),
        nn::named_params(&b),
        "resume must reproduce the uninterrupted run bit for bit"
    );
    let rows = |d: &Path, split: &str| {
        std::fs::read_to_string(d.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .filter(|l| l.contains(&format!("\"split\":\"{split}\"")))
            .map(|l| {
                let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
                v.as_object_mut().unwrap().remove("steps_per_s");
                v
            })
            .collect::<Vec<_>>()
    };
    assert_eq!(
        rows(once.path(), "train"),
        rows(twice.path(), "train"),
        "the same training rows, none repeated"
    );
    let epochs = rows(once.path(), "epoch");
    assert_eq!(epochs, rows(twice.path(), "epoch"));
    println!("{epochs:?}");
    assert_eq!(epochs.len(), 2);
    assert!(
        epochs.iter().any(|r| r["codes_reseeded"].as_f64().unwrap() > 0.0),
        "the test must cover a re-seed: {epochs:?}"
    );
}

#[test]
fn bad_settings_name_the_field() {
    let err = VqSkillModel::new(&small(0, 2), 3, 2, 0, &nn::device()).err().unwrap().to_string();
    assert!(err.contains("`codes`"), "{err}");
    let err = VqSkillModel::new(
        &VqSkillConfig {
            norm_weight: -1.0,
            ..small(4, 2)
        },
        3,
        2,
        0,
        &nn::device(),
    )
    .err()
    .unwrap()
    .to_string();
    assert!(err.contains("`norm_weight`"), "{err}");
    let mut cfg = stage(10, small(4, 2));
    cfg.train.ema_decay = Some(0.99);
    let err = cfg.validate().unwrap_err().to_string();
    assert!(err.contains("ema_decay") && err.contains("reseed_dead"), "{err}");
    cfg.codebook.reseed_dead = false;
    cfg.validate().unwrap();
    cfg.codebook.usage_chunks = 0;
    assert!(cfg.validate().unwrap_err().to_string().contains("usage_chunks"));
}

// ---- Planning -------------------------------------------------------------------------------

const OBS: usize = 4;
const ACT: usize = 2;

/// A maze2d-shaped model (4-d states, 2-d actions) of 2 slots of z_dim 2 and 3 codes.
fn planning_cfg() -> VqSkillConfig {
    VqSkillConfig {
        horizon: 5,
        z_dim: 2,
        slots: 2,
        codes: 3,
        hidden: 16,
        encoder_layers: 1,
        decoder: DecoderKind::Mlp,
        min_std: 0.0,
        ..VqSkillConfig::default()
    }
}

/// The codes c0 = (1, 0), c1 = (0, 1), c2 = (−1, 0).
const CODES: [[f32; 2]; 3] = [[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]];

/// A model whose world model moves the position by the first slot's code plus twice the
/// second's, E[s_{t+H}] = s + (z_0 + 2z_2, z_1 + 2z_3, 0, 0), so the nine skills move by nine
/// different steps; its prior is N(0, I) at every state, so whitened and plain latents coincide.
///
/// A ReLU network is linear on inputs it sees as (x, −x) pairs (as in the OPOSM tests): each
/// hidden layer carries x⁺ in units 0..8 and x⁻ in units 8..16, and x = x⁺ − x⁻ at the next.
fn stepping_model() -> VqSkillModel {
    let m = model(&planning_cfg(), OBS, ACT);
    let n = OBS + 4;
    let split: Vec<_> = (0..n).flat_map(|k| [(k, k, 1.0), (k, n + k, -1.0)]).collect();
    let carry: Vec<_> = (0..n)
        .flat_map(|k| [(k, k, 1.0), (n + k, k, -1.0), (k, n + k, -1.0), (n + k, n + k, 1.0)])
        .collect();
    let m_out = [
        (0, 0, 1.0),
        (1, 1, 1.0),
        (2, 2, 1.0),
        (3, 3, 1.0),
        (4, 0, 1.0),
        (5, 1, 1.0),
        (6, 0, 2.0),
        (7, 1, 2.0),
    ];
    let out: Vec<_> = m_out.iter().flat_map(|&(k, j, w)| [(k, j, w), (n + k, j, -w)]).collect();
    let softplus_inv = |y: f32| (y.exp() - 1.0).ln();
    let values: HashMap<String, Vec<f32>> = [
        ("world_model.net.trunk.layers.0.weight", matrix(n, 16, &split)),
        ("world_model.net.trunk.layers.0.bias", vec![0.0; 16]),
        ("world_model.net.trunk.layers.1.weight", matrix(16, 16, &carry)),
        ("world_model.net.trunk.layers.1.bias", vec![0.0; 16]),
        ("world_model.net.head.mean.layers.0.weight", matrix(16, 16, &carry)),
        ("world_model.net.head.mean.layers.0.bias", vec![0.0; 16]),
        ("world_model.net.head.mean.layers.1.weight", matrix(16, OBS, &out)),
        ("world_model.net.head.mean.layers.1.bias", vec![0.0; OBS]),
        ("prior.head.mean.layers.1.weight", vec![0.0; 16 * 4]),
        ("prior.head.mean.layers.1.bias", vec![0.0; 4]),
        ("prior.head.std.layers.1.weight", vec![0.0; 16 * 4]),
        ("prior.head.std.layers.1.bias", vec![softplus_inv(1.0); 4]),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    let mut mapper = SetParams {
        path: Vec::new(),
        set: 0,
        values,
    };
    let m = m.map(&mut mapper);
    assert_eq!(
        mapper.set,
        12,
        "a parameter path is wrong: {:?}",
        nn::named_params(&m).iter().map(|p| &p.0).collect::<Vec<_>>()
    );
    m.with_codebook(&CODES.concat()).unwrap()
}

/// By hand: the cost of every code sequence (2 slots per skill, `depth` skills) from `start` and
/// the first cheapest in lexicographic order.
fn brute_force(start: [f32; 2], goal: [f32; 2], depth: usize) -> (Vec<usize>, f32) {
    let total = 3usize.pow(2 * depth as u32);
    let mut best = (Vec::new(), f32::INFINITY);
    for index in 0..total {
        // Lexicographic: the last slot changes fastest.
        let seq: Vec<usize> = (0..2 * depth).rev().map(|d| index / 3usize.pow(d as u32) % 3).collect();
        let (mut p, mut cost) = (start, f32::INFINITY);
        for skill in seq.chunks(2) {
            let (a, b) = (CODES[skill[0]], CODES[skill[1]]);
            p = [p[0] + a[0] + 2.0 * b[0], p[1] + a[1] + 2.0 * b[1]];
            cost = cost.min(((p[0] - goal[0]).powi(2) + (p[1] - goal[1]).powi(2)).sqrt());
        }
        if cost < best.1 {
            best = (seq, cost);
        }
    }
    best
}

fn states(rows: &[[f32; OBS]]) -> Tensor<2> {
    nn::tensor_from(&rows.concat(), [rows.len(), OBS], &nn::device())
}

fn execute() -> SkillPolicyConfig {
    SkillPolicyConfig {
        replan_every: 5,
        decode: Decode::Sample,
    }
}

const GOAL: [f32; 2] = [6.0, 2.0];

#[test]
fn exhaustive_search_finds_the_cheapest_code_sequence() {
    let m = stepping_model();
    let cfg = VqSearchConfig {
        depth: 2,
        limit: 81,
        // 81 sequences in passes of 10: nine full passes and one of 1.
        chunk: 10,
        execute: execute(),
    };
    let policy = VqSearchPolicy::new(m.clone(), cfg.clone(), GOAL.map(f64::from), OBS, ACT, nn::device()).unwrap();
    let starts = [[1.0, 1.0, 0.0, 0.0], [2.0, -1.0, 0.3, 0.3], [-3.0, 4.0, 0.0, 0.0]];
    let plan = policy.plan(states(&starts)).unwrap();
    for (p, s) in starts.iter().enumerate() {
        let (seq, cost) = brute_force([s[0], s[1]], GOAL, 2);
        println!(
            "start {s:?}: {:?} at {} (by hand {seq:?} at {cost})",
            plan.codes_of(p),
            plan.cost[p]
        );
        assert_eq!(plan.codes_of(p), seq.as_slice(), "start {s:?}");
        assert!((plan.cost[p] - cost).abs() < 1e-5, "start {s:?}: {} vs {cost}", plan.cost[p]);
    }
    // From (1, 1) the goal is 5 right and 1 up: (3, 0) = c0 + 2c0, then (2, 1) = c1 + 2c0, or the
    // other order; the lexicographic first is taken.
    assert_eq!(plan.codes_of(0), &[0, 0, 1, 0]);
    assert_eq!(plan.cost[0], 0.0);
    // The executed skill is the first one's codebook vectors.
    assert_eq!(&plan.first_latents()[..4], &[1.0, 0.0, 1.0, 0.0]);

    // Past the limit it refuses, and says to use CEM.
    let err = VqSearchPolicy::new(m, VqSearchConfig { depth: 3, ..cfg }, [0.0; 2], OBS, ACT, nn::device())
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("exceeds `limit`") && err.contains("CEM"), "{err}");
}

fn cem_cfg(depth: usize) -> VqCemConfig {
    VqCemConfig {
        cem: CemConfig {
            depth,
            ..CemConfig::default()
        },
        execute: execute(),
    }
}

#[test]
fn snapped_cem_finds_the_optimum_on_codebook_vectors_only() {
    let m = stepping_model();
    let book = m.codebook().unwrap();
    let start = [1.0f32, 1.0, 0.0, 0.0];
    let mut policy = VqCemPolicy::new(m.clone(), cem_cfg(2), GOAL.map(f64::from), OBS, ACT, nn::device()).unwrap();
    for seed in 0..5 {
        policy.reset(&[seed]);
        let plan = policy.plan(states(&[start])).unwrap();
        println!("seed {seed}: {:?} at {}", plan.codes_of(0), plan.cost[0]);
        // Every latent is the codebook vector of its code, and the plan is an optimum (cost 0).
        for (slot, &code) in plan.codes_of(0).iter().enumerate() {
            assert_eq!(&plan.latents[slot * 2..slot * 2 + 2], book.vector(code), "seed {seed} slot {slot}");
        }
        assert!(
            [[0, 0, 1, 0], [1, 0, 0, 0]].iter().any(|s| s == plan.codes_of(0)),
            "seed {seed}: {:?}",
            plan.codes_of(0)
        );
        assert_eq!(plan.cost[0], 0.0, "seed {seed}");
    }

    // A deeper search (3⁶ = 729 sequences): CEM reaches the exhaustive optimum too.
    let goal = [-2.0f32, 6.0];
    let (_, optimum) = brute_force([start[0], start[1]], goal, 3);
    let mut policy = VqCemPolicy::new(m.clone(), cem_cfg(3), goal.map(f64::from), OBS, ACT, nn::device()).unwrap();
    policy.reset(&[11]);
    let plan = policy.plan(states(&[start])).unwrap();
    println!("depth 3: {:?} at {} (optimum {optimum})", plan.codes_of(0), plan.cost[0]);
    assert!((plan.cost[0] - optimum).abs() < 1e-5, "{} vs {optimum}", plan.cost[0]);

    // The snapped rollout at ε = 0 is the prior mean snapped: (0, 0) is equally near c0, c1, c2 → c0.
    let (out, codes) = snapped_rollout(&m, states(&[start]), Tensor::zeros([1, 2, 4], &nn::device()));
    assert_eq!(codes.into_data().try_into_vec_as::<i64>().unwrap(), vec![0, 0, 0, 0]);
    close(
        &nn::to_vec(out.states),
        &[4.0, 1.0, 0.0, 0.0, 7.0, 1.0, 0.0, 0.0],
        1e-6,
        "ε = 0 rollout",
    );
}

#[test]
fn planning_is_batch_independent() {
    // An untrained model: real floating-point rollouts, not the hand-set exact ones.
    let m = model(&planning_cfg(), OBS, ACT);
    let (a, b) = ([0.5f32, 2.0, 0.1, -0.1], [3.0f32, 1.0, 0.0, 0.2]);
    let goal = [2.0, 2.0];

    let mut cem = VqCemPolicy::new(m.clone(), cem_cfg(3), goal, OBS, ACT, nn::device()).unwrap();
    cem.reset(&[5, 6]);
    let together = cem.plan(states(&[a, b])).unwrap();
    cem.reset(&[6]);
    let alone = cem.plan(states(&[b])).unwrap();
    assert_eq!(together.codes_of(1), alone.codes_of(0), "CEM codes");
    assert_eq!(together.cost[1], alone.cost[0], "CEM cost");
    assert_eq!(&together.latents[12..], &alone.latents[..], "CEM latents");

    let cfg = VqSearchConfig {
        depth: 2,
        limit: 81,
        chunk: 7,
        execute: execute(),
    };
    let search = VqSearchPolicy::new(m, cfg, goal, OBS, ACT, nn::device()).unwrap();
    let together = search.plan(states(&[a, b])).unwrap();
    let alone = search.plan(states(&[b])).unwrap();
    assert_eq!(together.codes_of(1), alone.codes_of(0), "search codes");
    assert_eq!(together.cost[1], alone.cost[0], "search cost");
}

#[test]
fn both_planners_run_episodes_on_maze2d_through_the_evaluator() {
    let task = Task::from_id("maze2d-umaze-v1").unwrap();
    let target = task.make_env(Profile::Mj2).target();
    let opts = EvalOptions {
        episodes: 2,
        batch: 2,
        seed: 4,
        ..EvalOptions::default()
    };
    let small_cem = VqCemConfig {
        cem: CemConfig {
            population: 12,
            iterations: 3,
            depth: 3,
            ..CemConfig::default()
        },
        execute: execute(),
    };
    let search = VqSearchConfig {
        depth: 1,
        execute: execute(),
        ..VqSearchConfig::default()
    };
    let policies: [&dyn Fn() -> Box<dyn Policy>; 2] = [
        &|| Box::new(VqCemPolicy::new(model(&planning_cfg(), OBS, ACT), small_cem.clone(), target, OBS, ACT, nn::device()).unwrap()),
        &|| Box::new(VqSearchPolicy::new(model(&planning_cfg(), OBS, ACT), search.clone(), target, OBS, ACT, nn::device()).unwrap()),
    ];
    for (make, name) in policies.iter().zip(["vq-cem", "vq-search"]) {
        let run = || {
            let mut policy = make();
            assert_eq!(policy.name(), name);
            evaluate(policy.as_mut(), &task, &opts, &mut |_| {}).unwrap()
        };
        let report = run();
        assert_eq!((report.episodes, report.policy.as_str()), (2, name));
        assert!(report.per_episode.iter().all(|e| e.ret.is_finite()));
        assert_eq!(run().per_episode, report.per_episode, "{name}: a rerun with the same seed differs");
    }
}
