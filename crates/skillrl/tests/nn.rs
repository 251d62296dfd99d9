//! The burn layer: distributions against closed forms, layers, the optimiser against hand-computed
//! PyTorch updates, exact resume, checkpoints and EMA.
//!
//! Every module here is built through `init_seeded`: burn's RNG is process-wide and its
//! initialisers are lazy, so one unseeded build in a parallel test could steal draws from a
//! seeded one.

use skillrl::Error;
use skillrl::nn::checkpoint;
use skillrl::nn::{
    Activation, Device, DiagGaussian, Ema, GaussianHeadConfig, GradientsParams, Mlp, MlpConfig, Module, ModuleVisitor, OptimConfig,
    OptimKind, Optimizer, Param, Schedule, Tensor, clip_grad_norm, device, grad_norm, kl, named_params, sinusoidal, standard_normal,
    tensor_from, to_vec, try_init_seeded,
};

const LN_2PI: f64 = 1.837_877_066_409_345_5;

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * (1.0 + b.abs())
}

fn assert_close(got: &[f32], want: &[f64], tol: f64) {
    assert_eq!(got.len(), want.len());
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        assert!(close(g as f64, w, tol), "element {i}: got {g}, want {w}");
    }
}

fn gaussian(mean: &[f32], std: &[f32], shape: [usize; 2], dev: &Device) -> DiagGaussian<2> {
    DiagGaussian {
        mean: tensor_from(mean, shape, dev),
        std: tensor_from(std, shape, dev),
    }
}

// Two rows of three dimensions.
const MQ: [f32; 6] = [0.3, -1.2, 2.0, 0.0, 0.5, -0.7];
const SQ: [f32; 6] = [0.8, 1.5, 0.2, 1.0, 2.5, 0.6];
const MP: [f32; 6] = [-0.4, 0.1, 1.7, 0.9, -0.5, 0.0];
const SP: [f32; 6] = [1.1, 0.7, 0.3, 0.5, 1.0, 2.0];

fn row_sums(f: impl Fn(usize) -> f64) -> Vec<f64> {
    (0..2).map(|r| (0..3).map(|c| f(r * 3 + c)).sum()).collect()
}

#[test]
fn log_prob_and_entropy_match_closed_form() {
    let dev = device();
    let x = [0.1f32, -0.9, 2.3, 1.4, 0.0, -3.0];
    let g = gaussian(&MQ, &SQ, [2, 3], &dev);
    let lp = g.log_prob(tensor_from(&x, [2, 3], &dev));
    assert_eq!(lp.dims(), [2, 1]);
    let want = row_sums(|i| {
        let (m, s, x) = (MQ[i] as f64, SQ[i] as f64, x[i] as f64);
        -(x - m).powi(2) / (2.0 * s * s) - s.ln() - 0.5 * LN_2PI
    });
    assert_close(&to_vec(lp), &want, 1e-6);
    let want = row_sums(|i| 0.5 + 0.5 * LN_2PI + (SQ[i] as f64).ln());
    assert_close(&to_vec(g.entropy()), &want, 1e-6);
}

#[test]
fn kl_matches_closed_form_is_zero_on_itself_and_nonnegative() {
    let dev = device();
    let q = gaussian(&MQ, &SQ, [2, 3], &dev);
    let p = gaussian(&MP, &SP, [2, 3], &dev);
    let want = row_sums(|i| {
        let (mq, sq, mp, sp) = (MQ[i] as f64, SQ[i] as f64, MP[i] as f64, SP[i] as f64);
        (sp / sq).ln() + (sq * sq + (mq - mp).powi(2)) / (2.0 * sp * sp) - 0.5
    });
    assert_close(&to_vec(kl(&q, &p)), &want, 1e-5);
    for v in to_vec(q.kl(&q)) {
        assert!(v.abs() < 1e-6, "KL(q‖q) = {v}");
    }
    // Standard-normal KL equals the general one against N(0, 1).
    let n01 = gaussian(&[0.0; 6], &[1.0; 6], [2, 3], &dev);
    let general = to_vec(kl(&q, &n01));
    let special = to_vec(q.kl_standard_normal());
    for (a, b) in general.iter().zip(&special) {
        assert!((a - b).abs() < 1e-5, "{a} vs {b}");
    }
    // KL ≥ 0 on many random pairs.
    let mut rng = skillrl::rng::seeded(11);
    let shape = [64, 5];
    let mq = standard_normal(&mut rng, shape, &dev);
    let mp = standard_normal(&mut rng, shape, &dev);
    let sq = standard_normal(&mut rng, shape, &dev).exp();
    let sp = standard_normal(&mut rng, shape, &dev).exp();
    let q = DiagGaussian { mean: mq, std: sq };
    let p = DiagGaussian { mean: mp, std: sp };
    for v in to_vec(kl(&q, &p)) {
        assert!(v >= -1e-6, "KL = {v}");
    }
}

#[test]
fn rsample_has_the_right_moments_and_is_reparameterised() {
    let dev = device();
    let n = 20_000;
    let (mu, sigma) = ([1.5f32, -2.0], [0.5f32, 2.0]);
    let mean = tensor_from(&mu, [1, 2], &dev).repeat_dim(0, n);
    let std = tensor_from(&sigma, [1, 2], &dev).repeat_dim(0, n);
    let g = DiagGaussian { mean, std };
    let mut rng = skillrl::rng::seeded(3);
    let z = to_vec(g.rsample(standard_normal(&mut rng, [n, 2], &dev)));
    for d in 0..2 {
        let col: Vec<f64> = z.iter().skip(d).step_by(2).map(|&v| v as f64).collect();
        let m = col.iter().sum::<f64>() / n as f64;
        let var = col.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (n - 1) as f64;
        let se = sigma[d] as f64 / (n as f64).sqrt();
        assert!((m - mu[d] as f64).abs() < 4.0 * se, "dim {d}: mean {m}");
        assert!((var.sqrt() / sigma[d] as f64 - 1.0).abs() < 0.03, "dim {d}: std {}", var.sqrt());
    }
    // Gradients reach μ and σ: d/dμ Σ z = n, d/dσ Σ z = Σ ε.
    let mean = tensor_from(&[0.0], [1, 1], &dev).require_grad();
    let std = tensor_from(&[1.0], [1, 1], &dev).require_grad();
    let g = DiagGaussian {
        mean: mean.clone(),
        std: std.clone(),
    };
    let eps = tensor_from(&[0.25, -1.0, 2.0], [3, 1], &dev);
    let grads = g.rsample(eps).sum().backward();
    assert_eq!(to_vec(mean.grad(&grads).unwrap()), [3.0]);
    assert_eq!(to_vec(std.grad(&grads).unwrap()), [1.25]);
}

#[test]
fn gaussian_head_outputs_positive_std_above_the_floor() {
    let dev = device();
    let cfg = GaussianHeadConfig {
        min_std: 0.05,
        ..GaussianHeadConfig::new(6, 16, 3)
    };
    let head = try_init_seeded(&dev, 1, |d| cfg.init(d)).unwrap();
    let mut rng = skillrl::rng::seeded(1);
    let out = head.forward(standard_normal(&mut rng, [10, 6], &dev).mul_scalar(5.0));
    assert_eq!(out.mean.dims(), [10, 3]);
    assert!(to_vec(out.std).iter().all(|&s| s > 0.05));
    let names: Vec<String> = named_params(&head).into_iter().map(|p| p.0).collect();
    assert_eq!(
        names,
        [
            "mean.layers.0.weight",
            "mean.layers.0.bias",
            "mean.layers.1.weight",
            "mean.layers.1.bias",
            "std.layers.0.weight",
            "std.layers.0.bias",
            "std.layers.1.weight",
            "std.layers.1.bias"
        ]
    );
    assert!(GaussianHeadConfig { min_std: -1.0, ..cfg }.validate().is_err());
}

fn mlp(seed: u64, cfg: &MlpConfig) -> Mlp {
    try_init_seeded(&device(), seed, |d| cfg.init(d)).unwrap()
}

#[test]
fn mlp_shapes_names_and_validation() {
    let dev = device();
    let cfg = MlpConfig {
        activation: Activation::Gelu,
        layer_norm: true,
        ..MlpConfig::new(5, vec![8, 7], 3)
    };
    let net = mlp(0, &cfg);
    assert_eq!(net.forward(Tensor::<2>::zeros([4, 5], &dev)).dims(), [4, 3]);
    assert_eq!(net.forward(Tensor::<3>::zeros([2, 4, 5], &dev)).dims(), [2, 4, 3]);
    let params = named_params(&net);
    let summary: Vec<(&str, &[usize])> = params.iter().map(|(n, s, _)| (n.as_str(), s.as_slice())).collect();
    assert_eq!(
        summary,
        [
            ("layers.0.weight", &[5, 8][..]),
            ("layers.0.bias", &[8]),
            ("layers.1.weight", &[8, 7]),
            ("layers.1.bias", &[7]),
            ("layers.2.weight", &[7, 3]),
            ("layers.2.bias", &[3]),
            ("norms.0.gamma", &[8]),
            ("norms.0.beta", &[8]),
            ("norms.1.gamma", &[7]),
            ("norms.1.beta", &[7]),
        ]
    );
    for a in [Activation::Relu, Activation::Silu, Activation::Tanh] {
        let net = mlp(
            0,
            &MlpConfig {
                activation: a,
                ..cfg.clone()
            },
        );
        assert_eq!(net.forward(Tensor::<2>::zeros([1, 5], &dev)).dims(), [1, 3]);
    }
    let bad = MlpConfig::new(5, vec![8, 0], 3);
    match bad.validate() {
        Err(Error::Config { what, .. }) => assert!(what.contains("hidden layer 1"), "{what}"),
        other => panic!("expected a config error, got {other:?}"),
    }
    let json = serde_json::to_string(&cfg).unwrap();
    assert_eq!(serde_json::from_str::<MlpConfig>(&json).unwrap(), cfg);
}

#[test]
fn layer_norm_mlp_trains_every_parameter() {
    let dev = device();
    let net = mlp(
        5,
        &MlpConfig {
            layer_norm: true,
            ..MlpConfig::new(4, vec![16, 16], 2)
        },
    );
    let mut rng = skillrl::rng::seeded(5);
    let x = standard_normal(&mut rng, [32, 4], &dev);
    let y = standard_normal(&mut rng, [32, 2], &dev);
    let loss = (net.forward(x) - y).square().mean();
    let grads = GradientsParams::from_grads(loss.backward(), &net);

    struct Check<'a>(&'a GradientsParams, Vec<usize>);
    impl ModuleVisitor for Check<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let g = self.0.get::<D>(param.id).map(|g| to_vec(g).iter().map(|v| v.abs()).sum::<f32>());
            assert!(g.is_some_and(|s| s > 0.0), "parameter {} has no gradient", self.1.len());
            self.1.push(0);
        }
    }
    let mut check = Check(&grads, Vec::new());
    net.visit(&mut check);
    assert_eq!(check.1.len(), 10);
}

#[test]
fn seeded_init_is_reproducible() {
    let cfg = MlpConfig::new(6, vec![32], 4);
    let a = named_params(&mlp(42, &cfg));
    let b = named_params(&mlp(42, &cfg));
    let c = named_params(&mlp(43, &cfg));
    assert_eq!(a, b);
    assert_ne!(a, c);
    // PyTorch's default Linear init: U(±1/√fan_in).
    let bound = 1.0 / 6f32.sqrt();
    assert!(a[0].2.iter().all(|w| w.abs() <= bound));
}

#[test]
fn sinusoidal_embedding_matches_hand_computation() {
    let dev = device();
    let t = [1.0f32, 50.0, 100.0];
    let e = sinusoidal(tensor_from(&t, [3], &dev), 8);
    assert_eq!(e.dims(), [3, 8]);
    // half = 4: f_k = 10000^(−k/3) = 1, 10^(−4/3), 10^(−8/3), 1e−4.
    let freqs = [1.0, 10f64.powf(-4.0 / 3.0), 10f64.powf(-8.0 / 3.0), 1e-4];
    let want: Vec<f64> = t
        .iter()
        .flat_map(|&t| {
            let t = t as f64;
            let sin = freqs.iter().map(move |f| (t * f).sin());
            let cos = freqs.iter().map(move |f| (t * f).cos());
            sin.chain(cos)
        })
        .collect();
    let got = to_vec(e);
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert!((*g as f64 - w).abs() < 2e-5, "element {i}: {g} vs {w}");
    }
}

/// A one-parameter module: a `Param` is itself a module (its path is empty).
fn scalar_param(v: &[f32]) -> Param<Tensor<1>> {
    Param::from_tensor(tensor_from(v, [v.len()], &device()))
}

/// torch.optim.Adam / AdamW on f(w) = Σ (w − 3)², in f64.
fn torch_adam(w0: f64, steps: usize, lr: f64, wd: f64, decoupled: bool) -> f64 {
    let (b1, b2, eps) = (0.9f64, 0.999f64, 1e-8);
    let (mut w, mut m, mut v) = (w0, 0.0, 0.0);
    for t in 1..=steps {
        let mut g = 2.0 * (w - 3.0);
        if decoupled {
            w *= 1.0 - lr * wd;
        } else {
            g += wd * w;
        }
        m = b1 * m + (1.0 - b1) * g;
        v = b2 * v + (1.0 - b2) * g * g;
        let (bc1, bc2) = (1.0 - b1.powi(t as i32), 1.0 - b2.powi(t as i32));
        w -= lr / bc1 * m / ((v / bc2).sqrt() + eps);
    }
    w
}

fn quadratic(w: &Param<Tensor<1>>) -> Tensor<1> {
    (w.val().sub_scalar(3.0)).square().sum()
}

#[test]
fn adam_and_adamw_match_torch_updates() {
    for (kind, wd) in [(OptimKind::Adam, 0.0), (OptimKind::Adam, 0.1), (OptimKind::AdamW, 0.1)] {
        let mut opt = Optimizer::new(OptimConfig {
            kind,
            weight_decay: wd,
            ..OptimConfig::adam(0.1)
        })
        .unwrap();
        let mut w = scalar_param(&[1.0]);
        for _ in 0..3 {
            let loss = quadratic(&w);
            (w, _) = opt.step(w, loss);
        }
        let want = torch_adam(1.0, 3, 0.1, wd, kind == OptimKind::AdamW);
        let got = to_vec(w.val())[0] as f64;
        // burn forms the bias corrections 1 − β^t in f32 (torch in f64): 1 − 0.999 loses ~4 digits,
        // which moves each early step by ~1e-5 relative. 5e-6 on a 0.3 total move allows that.
        assert!((got - want).abs() < 5e-6, "{kind:?} wd {wd}: {got} vs torch {want}");
        assert_eq!(opt.steps(), 3);
    }
}

#[test]
fn global_norm_clipping_matches_torch() {
    // Loss Σ a·ga + Σ b·gb has gradients ga, gb: global norm √(9 + 16 + 144) = 13.
    let model = vec![scalar_param(&[1.0, 2.0]), scalar_param(&[3.0])];
    let dev = device();
    let grads_of = |m: &Vec<Param<Tensor<1>>>| {
        let loss = (m[0].val() * tensor_from(&[3.0, 4.0], [2], &dev)).sum() + (m[1].val() * tensor_from(&[12.0], [1], &dev)).sum();
        GradientsParams::from_grads(loss.backward(), m)
    };
    let get = |g: &GradientsParams, i: usize| to_vec(g.get::<1>(model[i].id).unwrap());

    let mut grads = grads_of(&model);
    assert!((grad_norm(&model, &grads) - 13.0).abs() < 1e-5);
    let norm = clip_grad_norm(&model, &mut grads, 6.5);
    assert!((norm - 13.0).abs() < 1e-5);
    let f = 6.5 / (13.0 + 1e-6);
    // Per-tensor clipping would give [3, 4]·6.5/5 and [6.5]; global scales all by 6.5/13.
    assert_close(&get(&grads, 0), &[3.0 * f, 4.0 * f], 1e-6);
    assert_close(&get(&grads, 1), &[12.0 * f], 1e-6);

    let mut grads = grads_of(&model);
    clip_grad_norm(&model, &mut grads, 20.0);
    assert_eq!(get(&grads, 0), [3.0, 4.0]);
    assert_eq!(get(&grads, 1), [12.0]);
}

#[test]
fn schedules_give_the_documented_values() {
    let cos = Schedule::Cosine {
        warmup_steps: 10,
        total_steps: 110,
        final_fraction: 0.1,
    };
    for (s, want) in [(0, 0.1), (4, 0.5), (9, 1.0), (10, 1.0), (60, 0.55), (110, 0.1), (500, 0.1)] {
        assert!(close(cos.factor(s), want, 1e-12), "cosine step {s}: {}", cos.factor(s));
    }
    let warm = Schedule::LinearWarmup { warmup_steps: 4 };
    assert_eq!([0, 1, 3, 100].map(|s| warm.factor(s)), [0.25, 0.5, 1.0, 1.0]);
    let step = Schedule::Step {
        every_steps: 10,
        gamma: 0.3,
    };
    assert!(close(step.factor(25), 0.09, 1e-12) && step.factor(9) == 1.0);
    let reference = Schedule::ReferenceCosine {
        epoch_steps: 7,
        half_period_epochs: 75,
    };
    // Epoch 0 → 2×, epoch 75 → 0, epoch 100 → 1 + cos(4π/3) = 0.5; constant within an epoch.
    assert!(close(reference.factor(6), 2.0, 1e-12));
    assert!(reference.factor(75 * 7).abs() < 1e-12);
    assert!(close(reference.factor(100 * 7 + 6), 0.5, 1e-12));

    // The optimiser applies it per step.
    let mut opt = Optimizer::new(OptimConfig {
        schedule: cos,
        ..OptimConfig::adam(0.01)
    })
    .unwrap();
    let mut w = scalar_param(&[0.0]);
    for s in 0..3 {
        let loss = quadratic(&w);
        let stats;
        (w, stats) = opt.step(w, loss);
        assert!(close(stats.lr, 0.01 * (s + 1) as f64 / 10.0, 1e-12));
        assert!(stats.loss > 0.0 && stats.grad_norm > 0.0);
    }
    let bad = OptimConfig {
        schedule: Schedule::Cosine {
            warmup_steps: 10,
            total_steps: 10,
            final_fraction: 0.0,
        },
        ..OptimConfig::default()
    };
    assert!(Optimizer::new(bad).is_err());
    assert!(
        Optimizer::new(OptimConfig {
            eps: 0.0,
            ..OptimConfig::default()
        })
        .is_err()
    );
    // Plain serde data with PyTorch defaults for what is left out.
    let cfg: OptimConfig = serde_json::from_str(r#"{"kind":"adamw","lr":0.0005,"grad_clip_norm":1.0}"#).unwrap();
    assert_eq!(
        (cfg.kind, cfg.eps, cfg.betas, cfg.weight_decay),
        (OptimKind::AdamW, 1e-8, (0.9, 0.999), 0.0)
    );
    let json = serde_json::to_string(&OptimConfig {
        schedule: cos,
        ..cfg.clone()
    })
    .unwrap();
    assert_eq!(serde_json::from_str::<OptimConfig>(&json).unwrap().schedule, cos);
}

fn train(mut net: Mlp, opt: &mut Optimizer, steps: usize, data_seed: u64) -> Mlp {
    let dev = device();
    let mut rng = skillrl::rng::seeded(data_seed);
    for _ in 0..steps {
        let x = standard_normal(&mut rng, [16, 3], &dev);
        let y = standard_normal(&mut rng, [16, 2], &dev);
        let loss = (net.forward(x) - y).square().mean();
        (net, _) = opt.step(net, loss);
    }
    net
}

#[test]
fn resume_from_saved_state_is_bitwise_exact() {
    let cfg = MlpConfig {
        layer_norm: true,
        ..MlpConfig::new(3, vec![8], 2)
    };
    let ocfg = OptimConfig {
        grad_clip_norm: Some(0.5),
        schedule: Schedule::Cosine {
            warmup_steps: 2,
            total_steps: 6,
            final_fraction: 0.0,
        },
        ..OptimConfig::adam(0.05)
    };
    let (n, m) = (3, 2);
    // Straight through: N + M steps (data seeds 1 then 2, as in the resumed run).
    let mut opt = Optimizer::new(ocfg.clone()).unwrap();
    let net = train(mlp(9, &cfg), &mut opt, n, 1);
    let straight = named_params(&train(net, &mut opt, m, 2));

    // N steps, save both, reload into fresh objects (other seed), M more.
    let dir = tempfile::tempdir().unwrap();
    let mut opt = Optimizer::new(ocfg.clone()).unwrap();
    let net = train(mlp(9, &cfg), &mut opt, n, 1);
    checkpoint::save(&net, dir.path().join("net.safetensors")).unwrap();
    opt.save_state(&net, dir.path().join("net.optim")).unwrap();
    drop((net, opt));

    let mut opt = Optimizer::new(ocfg).unwrap();
    let net = checkpoint::load(mlp(1234, &cfg), dir.path().join("net.safetensors")).unwrap();
    let net = opt.load_state_file(dir.path().join("net.optim"), net).unwrap();
    assert_eq!(opt.steps(), n as u64);
    let resumed = named_params(&train(net, &mut opt, m, 2));
    assert_eq!(straight, resumed, "resumed weights differ");

    // A state file does not fit a model of another shape.
    let other = mlp(0, &MlpConfig::new(3, vec![9], 2));
    let err = Optimizer::new(OptimConfig::default())
        .unwrap()
        .load_state_file(dir.path().join("net.optim"), other)
        .unwrap_err()
        .to_string();
    assert!(err.contains("net.optim") && err.contains("layers.0"), "{err}");
}

#[test]
fn checkpoint_round_trip_is_exact_atomic_and_overwrites() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sub").join("q.safetensors");
    let cfg = MlpConfig {
        layer_norm: true,
        ..MlpConfig::new(4, vec![8], 2)
    };
    let a = mlp(1, &cfg);
    checkpoint::save(&a, &path).unwrap();
    let b = mlp(2, &cfg);
    checkpoint::save(&b, &path).unwrap(); // over an existing file
    let loaded = checkpoint::load(mlp(3, &cfg), &path).unwrap();
    assert_eq!(named_params(&loaded), named_params(&b));
    assert_ne!(named_params(&loaded), named_params(&a));
    let files: Vec<_> = std::fs::read_dir(path.parent().unwrap())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(files, ["q.safetensors"], "temp files left behind");
    // The loaded model still trains.
    let mut opt = Optimizer::new(OptimConfig::default()).unwrap();
    train_once(loaded, &mut opt);
}

fn train_once(net: Mlp, opt: &mut Optimizer) {
    let dev = device();
    let loss = net.forward(Tensor::<2>::ones([2, 4], &dev)).square().mean();
    let (_, stats) = opt.step(net, loss);
    assert!(stats.grad_norm > 0.0);
}

#[test]
fn equal_weights_give_equal_checkpoint_bytes() {
    // burn's safetensors metadata comes from a hash map with a random order per map; the saved
    // header is sorted so that runs can be compared by file hash.
    let net = mlp(1, &MlpConfig::new(4, vec![8], 2));
    let first = checkpoint::to_bytes(&net).unwrap();
    for _ in 0..8 {
        assert_eq!(checkpoint::to_bytes(&net).unwrap(), first);
    }
    let header = u64::from_le_bytes(first[..8].try_into().unwrap()) as usize;
    assert_eq!((8 + header) % 8, 0, "the data section starts 8-byte aligned");
}

#[test]
fn checkpoint_that_does_not_fit_names_file_parameter_and_shapes() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("policy.safetensors");
    checkpoint::save(&mlp(1, &MlpConfig::new(4, vec![8], 2)), &path).unwrap();

    let err = checkpoint::load(mlp(1, &MlpConfig::new(4, vec![6], 2)), &path).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, Error::Config { .. }));
    for needle in ["policy.safetensors", "layers.0.weight", "[4, 8]", "[4, 6]", "fix:"] {
        assert!(msg.contains(needle), "missing {needle:?} in: {msg}");
    }
    let msg = checkpoint::load(mlp(1, &MlpConfig::new(4, vec![8, 8], 2)), &path)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("layers.2.weight") && msg.contains("missing"), "{msg}");

    assert!(matches!(
        checkpoint::load(mlp(1, &MlpConfig::new(4, vec![8], 2)), dir.path().join("nope")),
        Err(Error::Io { .. })
    ));
    std::fs::write(dir.path().join("junk"), b"not a checkpoint").unwrap();
    let msg = checkpoint::load(mlp(1, &MlpConfig::new(4, vec![8], 2)), dir.path().join("junk"))
        .unwrap_err()
        .to_string();
    assert!(msg.contains("junk") && msg.contains("safetensors"), "{msg}");
}

#[test]
fn ema_matches_the_hand_computed_average() {
    let d = 0.9;
    let mut ema = Ema::new(&scalar_param(&[1.0]), d).unwrap();
    let mut want = 1.0f64;
    for v in [2.0f32, 3.0, 5.0, -1.0] {
        ema.update(&scalar_param(&[v]));
        want = d * want + (1.0 - d) * v as f64;
    }
    assert_eq!(ema.updates(), 4);
    let got = to_vec(ema.module().val())[0] as f64;
    assert!((got - want).abs() < 1e-6, "{got} vs {want}");
    assert!(!ema.module().val().is_require_grad(), "the average must not collect gradients");
    assert!(Ema::new(&scalar_param(&[0.0]), 1.5).is_err());

    // On a real network: decay 0 copies, decay 1 freezes.
    let cfg = MlpConfig::new(3, vec![4], 1);
    let (a, b) = (mlp(1, &cfg), mlp(2, &cfg));
    let mut copy = Ema::new(&a, 0.0).unwrap();
    copy.update(&b);
    assert_eq!(named_params(copy.module()), named_params(&b));
    let mut frozen = Ema::new(&a, 1.0).unwrap();
    frozen.update(&b);
    assert_eq!(named_params(frozen.module()), named_params(&a));
}

/// The fused GELU(LN(x)·scale + shift) pass that inference on flex uses, against the composed
/// burn ops on the autodiff device: with and without FiLM, one FiLM row for all or one per
/// group, odd sizes, narrow rows swept many at a time (groups ending mid-sweep), and batches
/// large enough to run on the pool (groups ending mid-task).
#[test]
fn fused_norm_gelu_equals_the_composed_ops() {
    use skillrl::nn::{LayerNormConfig, norm_gelu};
    let dev = device();
    let plain = dev.clone().without_autodiff();
    let randn = |seed: u64, shape: [usize; 3]| standard_normal(&mut skillrl::rng::seeded(seed), shape, &dev);
    for (n, m, d, film_rows) in [
        (3, 5, 7, 3),
        (3, 5, 7, 1),
        (4, 301, 8, 4),
        (2, 700, 64, 2),
        (5, 1700, 8, 5),
        (1, 1, 1, 1),
    ] {
        let mut norm = LayerNormConfig::new(d).init(&dev);
        norm.gamma = Param::from_tensor(randn(10, [1, 1, d]).reshape([d]));
        norm.beta = Some(Param::from_tensor(randn(11, [1, 1, d]).reshape([d])));
        // Large inputs reach GELU's tails, where the erf approximation is furthest off.
        let x = randn(12, [n, m, d]).mul_scalar(3.0);
        let (scale, shift) = (randn(13, [film_rows, 1, d]), randn(14, [film_rows, 1, d]));
        for film in [Some((&scale, &shift)), None] {
            let want = to_vec(norm_gelu::composed(x.clone(), &norm, film));
            let film_plain = film.map(|(a, b)| (a.clone().without_autodiff(), b.clone().without_autodiff()));
            let got = norm_gelu(
                x.clone().without_autodiff(),
                &norm.clone().valid(),
                film_plain.as_ref().map(|(a, b)| (a, b)),
            );
            assert_eq!(got.device(), plain, "the fused pass stays off autodiff");
            let got = to_vec(got);
            let worst = got.iter().zip(&want).map(|(g, w)| (g - w).abs()).fold(0.0, f32::max);
            assert!(
                worst < 2e-5,
                "[{n}, {m}, {d}] with {film_rows} FiLM rows (film {}): max diff {worst}",
                film.is_some()
            );
        }
    }
}

/// The LayerNorm–GELU op on the autodiff device (what training runs on flex) against burn's
/// composed ops: values and the gradients of a weighted sum with respect to x, γ, β and the FiLM
/// terms, with and without FiLM, one FiLM row for all or one per group, and inputs large enough
/// to run on the pool in tasks of whole groups (a group of one row, as the denoiser trains;
/// groups longer than a task; groups shorter than one).
#[test]
fn norm_gelu_op_matches_burns_values_and_gradients() {
    use skillrl::nn::{LayerNorm, LayerNormConfig, norm_gelu};
    let dev = device();
    let randn = |seed: u64, shape: [usize; 3]| standard_normal(&mut skillrl::rng::seeded(seed), shape, &dev);
    for (n, m, d, film_rows) in [
        (3, 5, 7, 3),
        (3, 5, 7, 1),
        (700, 1, 128, 700),
        (2, 700, 64, 2),
        (40, 30, 100, 40),
        (1, 1, 1, 1),
    ] {
        let mut norm = LayerNormConfig::new(d).init(&dev);
        norm.gamma = Param::from_tensor(randn(20, [1, 1, d]).reshape([d]));
        norm.beta = Some(Param::from_tensor(randn(21, [1, 1, d]).reshape([d])));
        let x = randn(22, [n, m, d]).mul_scalar(3.0).require_grad();
        let (scale, shift) = (
            randn(23, [film_rows, 1, d]).require_grad(),
            randn(24, [film_rows, 1, d]).require_grad(),
        );
        let weights = randn(25, [n, m, d]);
        for with_film in [true, false] {
            let film = with_film.then_some((&scale, &shift));
            let run = |f: fn(Tensor<3>, &LayerNorm, Option<(&Tensor<3>, &Tensor<3>)>) -> Tensor<3>| {
                let y = f(x.clone(), &norm, film);
                let grads = (y.clone() * weights.clone()).sum().backward();
                let grad = |t: Option<Tensor<1>>| to_vec(t.expect("tracked"));
                let mut got = vec![to_vec(y), grad(x.grad(&grads).map(|g| g.reshape([-1])))];
                got.push(grad(norm.gamma.val().grad(&grads)));
                got.push(grad(norm.beta.as_ref().unwrap().val().grad(&grads)));
                if with_film {
                    got.extend([&scale, &shift].map(|t| grad(t.grad(&grads).map(|g| g.reshape([-1])))));
                }
                got
            };
            let (fused, composed) = (run(norm_gelu), run(norm_gelu::composed));
            for (k, (a, b)) in fused.iter().zip(&composed).enumerate() {
                // The gradients of γ, β and the FiLM terms sum up to n·m rows' terms.
                let largest = b.iter().fold(1.0f32, |s, v| s.max(v.abs()));
                let worst = a.iter().zip(b).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max) / largest;
                assert!(
                    worst < 2e-5,
                    "[{n}, {m}, {d}], {film_rows} FiLM rows, film {with_film}: output {k} off by {worst} of max(1, its largest {largest})"
                );
            }
        }
    }
}

/// The Linear op on the autodiff device (what every layer runs on flex) against burn's `linear`:
/// values and the gradients of a weighted sum with respect to x, W and b, for ranks 2 and 3, with
/// and without a bias, a weight read through a row slice (the Q-net's joint layer), and shapes
/// for the direct kernel, for the gemm crate on the pool, and for the pooled bias sums.
#[test]
fn linear_op_matches_burns_values_and_gradients() {
    use skillrl::nn::affine;
    let dev = device();
    let randn = |seed: u64, shape: [usize; 3]| standard_normal(&mut skillrl::rng::seeded(seed), shape, &dev);
    for (n, m, d_in, d_out) in [(1, 1, 1, 1), (3, 5, 7, 9), (8, 30, 64, 128), (2, 1500, 200, 33), (2048, 1, 16, 1)] {
        let x = randn(30, [n, m, d_in]).require_grad();
        // The weight is rows 2.. of a larger tracked parameter, as the Q-net slices its joint layer.
        let full = randn(31, [1, d_in + 2, d_out]).reshape([d_in + 2, d_out]).require_grad();
        let bias = randn(32, [1, 1, d_out]).reshape([d_out]).require_grad();
        let weights = randn(33, [n, m, d_out]);
        for with_bias in [true, false] {
            let run = |f: fn(Tensor<3>, Tensor<2>, Option<Tensor<1>>) -> Tensor<3>| {
                let w = full.clone().narrow(0, 2, d_in);
                let y = f(x.clone(), w, with_bias.then(|| bias.clone()));
                let grads = (y.clone() * weights.clone()).sum().backward();
                let mut got = vec![
                    to_vec(y),
                    to_vec(x.grad(&grads).unwrap().reshape([-1])),
                    to_vec(full.grad(&grads).unwrap().reshape([-1])),
                ];
                if with_bias {
                    got.push(to_vec(bias.grad(&grads).unwrap()));
                }
                got
            };
            let (ours, burns) = (run(affine), run(burn::tensor::module::linear));
            for (k, (a, b)) in ours.iter().zip(&burns).enumerate() {
                let largest = b.iter().fold(1.0f32, |s, v| s.max(v.abs()));
                let worst = a.iter().zip(b).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max) / largest;
                assert!(
                    worst < 1e-5,
                    "[{n}, {m}, {d_in}] × [{d_in}, {d_out}], bias {with_bias}: output {k} off by {worst} of max(1, its largest {largest})"
                );
            }
            // The slice's gradient lands on rows 2.., the rows above it get none.
            assert!(ours[2][..2 * d_out].iter().all(|&g| g == 0.0));
        }
    }
}

/// Our GELU op (flex, with autodiff) against burn's `gelu`, which calls libm's erf: values and
/// the gradient of a weighted sum, on a grid through both tails and on a tensor large enough to
/// run on the pool. The derivative Φ(x) + x·φ(x) is also checked by hand at 0 and 1.
#[test]
fn gelu_op_matches_burns_values_and_gradients() {
    use skillrl::nn::{activation, gelu};
    let dev = device();
    let grid: Vec<f32> = (-1200..=1200).map(|i| i as f32 * 0.01).collect();
    let mut rng = skillrl::rng::seeded(5);
    let big = to_vec(standard_normal::<1>(&mut rng, [70_001], &dev).mul_scalar(3.0));
    for xs in [grid, big] {
        let n = xs.len();
        let weights: Vec<f32> = (0..n).map(|i| ((i as f32) * 0.618).sin()).collect();
        let run = |f: fn(Tensor<1>) -> Tensor<1>| {
            let x = tensor_from(&xs, [n], &dev).require_grad();
            let y = f(x.clone());
            let grads = (y.clone() * tensor_from(&weights, [n], &dev)).sum().backward();
            (to_vec(y), to_vec(x.grad(&grads).expect("x is tracked")))
        };
        let (y, dx) = run(gelu);
        let (y_ref, dx_ref) = run(activation::gelu);
        let worst = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
        assert!(worst(&y, &y_ref) < 2e-6, "{n} values: GELU off by {}", worst(&y, &y_ref));
        assert!(worst(&dx, &dx_ref) < 4e-6, "{n} values: gradient off by {}", worst(&dx, &dx_ref));
    }
    // GELU′(0) = 1/2; GELU′(1) = Φ(1) + φ(1) = 0.841345 + 0.241971.
    let x = tensor_from(&[0.0, 1.0], [2], &dev).require_grad();
    let grads = gelu(x.clone()).sum().backward();
    assert_close(&to_vec(x.grad(&grads).unwrap()), &[0.5, 1.083_315], 2e-6);
}
