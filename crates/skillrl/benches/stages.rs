//! skillrl's side of the PyTorch side-by-side benchmark (`scripts/bench/peer.sh`; the peer is
//! `bench/peer/peer.py`): one call of each pipeline stage at the reference shapes, through the
//! library's public API, timed after warm-up.
//!
//! | stage | one call |
//! |---|---|
//! | `vae_step` | skill-VAE training step, batch 128, H = 30, `SkillVaeConfig::default()` |
//! | `prior_step_b32`, `prior_step_b128` | diffusion-prior training step ([`PriorObjective`]) |
//! | `sample_ddpm105`, `sample_ddim10` | 50 latents for each of 100 states ([`SupportSource`]) |
//! | `q_step` | [`QLearner::update`], batch 128, 100 support latents, reference Q-net |
//! | `q_step_cpu`, `q_step_cpu_conservative` | the `cpu` preset's update: the thesis' MLP Q-net, 16 support latents, without and with the conservative term (α = 0.1, 16 latents at each own state) (ours only) |
//! | `policy_decision` | an LDCQ replanning step for 100 episodes ([`LdcqPolicy`]) |
//! | `policy_decision_1` | the same for one episode: the latency of one decision |
//! | `matmul_1024` | one 1024 × 1024 by 1024 × 1024 product (`nn::dense::matmul`): our products' best here |
//! | `fma_peak` | multiply-adds in registers on every thread: this CPU's limit (ours only) |
//!
//! `cargo bench -p skillrl --bench stages -- [--stage NAME]... [--reps N] [--warmup N]` (every
//! stage by default; 10 and 2). Prints one JSON line per stage: `side`, `stage`, `median_ms`,
//! `min_ms`, `max_ms`, `samples`, `flops` (per call, counted as bench/peer/README.md says) and
//! `threads` (rayon's pool: set `RAYON_NUM_THREADS`).

use std::time::Instant;

use rand::RngExt;
use skillrl::diffusion::train::{LatentPairs, PriorObjective, PriorStageConfig};
use skillrl::diffusion::{PriorSampling, SamplerConfig};
use skillrl::nn::dense::Mat;
use skillrl::nn::{self, Optimizer};
use skillrl::policy::{LdcqPolicy, Policy, Proposal, SkillPolicyConfig};
use skillrl::q::{QArch, QBatch, QLearner, QLearnerConfig, QNetConfig, SupportSource};
use skillrl::rng;
use skillrl::skill::{SkillVae, SkillVaeConfig};
use skillrl::train::{Objective, TrainConfig};

#[path = "setup/peak.rs"]
mod peak;
#[path = "setup/prior.rs"]
mod prior_setup;
#[path = "setup/vae.rs"]
mod vae_setup;

use prior_setup::{DenoiserMacs, SAMPLES, STATES};
use vae_setup::{ACT, BATCH, OBS, VaeStep};

/// Support latents per next state in a Q update (the reference's subset of 100).
const SUPPORT: usize = 100;
/// Encoded (state, latent) pairs the prior's batches are drawn from.
const PAIRS: usize = 4096;
/// The `cpu` preset's Q-net (the default, the thesis' 4-layer MLP of width 128) and support
/// latents per state (`configs/cpu-maze2d.toml`).
const CPU_Q: QArch = QArch::Mlp { hidden: 128, layers: 4 };
const CPU_SUPPORT: usize = 16;

/// One call of a stage.
type Call = Box<dyn FnMut()>;

/// A stage, built: the call to time and its FLOPs.
struct Stage {
    call: Call,
    flops: u64,
}

const STAGES: [&str; 12] = [
    "vae_step",
    "prior_step_b32",
    "prior_step_b128",
    "sample_ddpm105",
    "sample_ddim10",
    "q_step",
    "q_step_cpu",
    "q_step_cpu_conservative",
    "policy_decision",
    "policy_decision_1",
    "matmul_1024",
    "fma_peak",
];

fn build(name: &str) -> Stage {
    match name {
        "vae_step" => {
            let cfg = SkillVaeConfig::default();
            let mut step = VaeStep::new(&cfg);
            Stage {
                flops: vae_setup::train_flops(&cfg),
                call: Box::new(move || {
                    step.run();
                }),
            }
        }
        "prior_step_b32" => prior_step(32),
        "prior_step_b128" => prior_step(128),
        "sample_ddpm105" => sample(SamplerConfig::default()),
        "sample_ddim10" => sample(PriorSampling::default().sampler),
        "q_step" => q_step(QArch::Reference, SUPPORT, 0.0),
        "q_step_cpu" => q_step(CPU_Q, CPU_SUPPORT, 0.0),
        "q_step_cpu_conservative" => q_step(CPU_Q, CPU_SUPPORT, 0.1),
        "policy_decision" => policy_decision(STATES),
        "policy_decision_1" => policy_decision(1),
        "matmul_1024" => matmul(1024),
        "fma_peak" => Stage {
            flops: peak::flops(rayon::current_num_threads()),
            call: Box::new(peak::run),
        },
        other => panic!("unknown stage `{other}`; the stages are {STAGES:?}"),
    }
}

/// Multiply-accumulates of a Q-net per state (the work [`QNet::forward_support`] does once per
/// state) and per (state, latent) pair.
///
/// [`QNet::forward_support`]: skillrl::q::QNet::forward_support
fn q_macs(arch: QArch) -> (u64, u64) {
    let z = prior_setup::Z;
    let (state, pair) = match arch {
        // reference-spec.md §5.1. Per state: the state branch s → 256 → 256 and the state rows
        // of the joint Linear 384 → 128. Per pair: the latent branch z → 128 → 128, the latent
        // rows of the joint Linear, the tail 128 → 32 → 1.
        QArch::Reference => (OBS * 256 + 256 * 256 + 256 * 128, z * 128 + 128 * 128 + 128 * 128 + 128 * 32 + 32),
        // The joint Linear's state rows; its latent rows, the hidden layers and the output.
        QArch::Mlp { hidden, layers } => (OBS * hidden, z * hidden + (layers - 2) * hidden * hidden + hidden),
    };
    (state as u64, pair as u64)
}

/// FLOPs of the Q-net on `b` states with `n` latents each, the state work once per state
/// (`QNet::forward_support`; n = 1 is the plain `forward`).
fn support_flops(arch: QArch, b: usize, n: usize) -> u64 {
    let (state, pair) = q_macs(arch);
    2 * (b as u64 * state + (b * n) as u64 * pair)
}

fn prior_step(batch: usize) -> Stage {
    let device = nn::device();
    let cfg = PriorStageConfig {
        train: TrainConfig {
            batch_size: batch,
            ..PriorStageConfig::default().train
        },
        ..PriorStageConfig::default()
    };
    let mut r = rng::seeded(3);
    let random = |r: &mut rng::Rng, n: usize| nn::to_vec(nn::standard_normal::<1>(r, [n], &device));
    let pairs = LatentPairs {
        conditions: random(&mut r, PAIRS * OBS),
        means: random(&mut r, PAIRS * prior_setup::Z),
        stds: random(&mut r, PAIRS * prior_setup::Z).iter().map(|v| v.abs()).collect(),
        cond_dim: OBS,
        z_dim: prior_setup::Z,
    };
    let mut model = Some(cfg.init(prior_setup::Z, OBS, 0, &device).expect("a valid config"));
    let mut optim = Optimizer::new(cfg.train.optim.clone()).expect("a valid optimiser");
    let macs = DenoiserMacs::reference();
    Stage {
        // Every row has its own step and condition: all three parts run per row.
        flops: 6 * batch as u64 * (macs.time + macs.condition + macs.latent),
        call: Box::new(move || {
            // The objective borrows the pairs and the config, so it lives inside the call.
            let objective = PriorObjective::new(&pairs, &cfg, device.clone()).expect("a valid config");
            let idx: Vec<usize> = (0..batch).map(|_| r.random_range(0..PAIRS)).collect();
            let m = model.take().expect("put back after every step");
            let loss = objective.loss(&m, &idx, &mut r).total;
            model = Some(optim.step(m, loss).0);
        }),
    }
}

fn sample(sampler: SamplerConfig) -> Stage {
    let device = nn::device();
    let prior = prior_setup::prior(&device);
    let states = prior_setup::states(&device);
    let flops = DenoiserMacs::reference().sample_flops(STATES, sampler.evaluations(prior.schedule()));
    Stage {
        flops,
        call: Box::new(move || {
            let mut rngs: Vec<_> = (0..STATES as u64).map(rng::seeded).collect();
            let source = SupportSource::Diffusion(&prior, &sampler);
            nn::to_vec(source.sample(states.clone(), SAMPLES, &mut rngs).expect("a valid sampler"));
        }),
    }
}

/// The learner config of the Q stages: defaults with the Q-net `arch` and conservative weight
/// `alpha`.
fn learner_config(arch: QArch, alpha: f64) -> QLearnerConfig {
    QLearnerConfig {
        net: QNetConfig { arch },
        conservative: alpha,
        ..QLearnerConfig::default()
    }
}

/// A Q update on batch 128 with `support` latents per next state, and with the conservative
/// term at weight `alpha` when it is above 0: the online nets then also score (and
/// backpropagate through) `support` prior proposals at each own state.
fn q_step(arch: QArch, support: usize, alpha: f64) -> Stage {
    let device = nn::device();
    let z = prior_setup::Z;
    let mut learner = QLearner::new(&learner_config(arch, alpha), OBS, z, 0, &device).expect("a valid config");
    let mut r = rng::seeded(4);
    let random = |r: &mut rng::Rng, n: usize| nn::to_vec(nn::standard_normal::<1>(r, [n], &device));
    let batch = QBatch {
        state_dim: OBS,
        z_dim: z,
        n_support: support,
        states: random(&mut r, BATCH * OBS),
        latents: random(&mut r, BATCH * z),
        rewards: (0..BATCH).map(|_| r.random::<f32>()).collect(),
        discounts: vec![0.995; BATCH],
        dones: (0..BATCH).map(|_| r.random::<f64>() < 0.05).collect(),
        next_states: random(&mut r, BATCH * OBS),
        support: random(&mut r, BATCH * support * z),
        start_support: if alpha > 0.0 {
            random(&mut r, BATCH * support * z)
        } else {
            Vec::new()
        },
    };
    let weights = vec![1.0; BATCH];
    // The online nets' training passes (forward and backward, 3× the forward's FLOPs) run on
    // the batch's own latents and, with the term, on the proposals at the same states.
    let proposals = if alpha > 0.0 { support_flops(arch, BATCH, support) } else { 0 };
    let trained = support_flops(arch, BATCH, 1) + proposals;
    Stage {
        // Both target nets score the support sets; both online nets take a training step.
        flops: 2 * support_flops(arch, BATCH, support) + 3 * 2 * trained,
        call: Box::new(move || {
            learner.update(&batch, &weights).expect("a finite update");
        }),
    }
}

/// An LDCQ replanning step for `episodes` episodes at once.
fn policy_decision(episodes: usize) -> Stage {
    let device = nn::device();
    let vae_cfg = SkillVaeConfig::default();
    let vae = SkillVae::new(&vae_cfg, OBS, ACT, 0, &device).expect("a valid config");
    let learner = QLearner::new(&learner_config(QArch::Reference, 0.0), OBS, vae_cfg.z_dim, 0, &device).expect("a valid config");
    let sampling = PriorSampling::default();
    let prior = prior_setup::prior(&device);
    let evaluations = sampling.sampler.evaluations(prior.schedule());
    let proposal = Proposal::Diffusion {
        prior: Box::new(prior),
        sampler: sampling.sampler,
    };
    let mut policy = LdcqPolicy::new(
        vae,
        learner,
        proposal,
        sampling.samples,
        SkillPolicyConfig::default(),
        OBS,
        ACT,
        device,
    )
    .expect("a valid policy");
    let obs: Vec<f64> = (0..episodes * OBS).map(|i| (i as f64 * 0.37).sin()).collect();
    let seeds: Vec<u64> = (0..episodes as u64).collect();
    let mut actions = vec![0.0; episodes * ACT];
    Stage {
        flops: DenoiserMacs::reference().sample_flops(episodes, evaluations)
            + 2 * support_flops(QArch::Reference, episodes, sampling.samples)
            + 2 * episodes as u64 * vae_setup::decoder_macs(&vae_cfg),
        call: Box::new(move || {
            // A fresh episode batch: its first step is a replanning step.
            policy.reset(&seeds);
            policy.act(&obs, &mut actions).expect("a valid step");
        }),
    }
}

/// One `n` × `n` by `n` × `n` product of random matrices through [`nn::dense::matmul`], the
/// product that the fused GRU and the frozen passes call (the gemm crate on rayon's threads;
/// burn's own matmul runs on one thread in this build, as burn-flex's `rayon` feature is off).
fn matmul(n: usize) -> Stage {
    let mut r = rng::seeded(5);
    let mut random = || -> Vec<f32> { (0..n * n).map(|_| r.random::<f32>() - 0.5).collect() };
    let (a, b) = (random(), random());
    let mut c = vec![0.0f32; n * n];
    Stage {
        flops: 2 * (n as u64).pow(3),
        call: Box::new(move || {
            nn::dense::matmul(&mut c, Mat::new(&a, n, n), Mat::new(&b, n, n), false);
        }),
    }
}

struct Args {
    stages: Vec<String>,
    reps: usize,
    warmup: usize,
}

fn args() -> Args {
    let mut a = Args {
        stages: Vec::new(),
        reps: 10,
        warmup: 2,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().unwrap_or_else(|| panic!("`{flag}` needs a value"));
        match flag.as_str() {
            "--stage" => a.stages.push(value()),
            "--reps" => a.reps = value().parse().expect("--reps takes a count"),
            "--warmup" => a.warmup = value().parse().expect("--warmup takes a count"),
            // cargo bench passes this to every harness = false bench.
            "--bench" => {}
            other => panic!("unknown argument `{other}`; use --stage NAME, --reps N, --warmup N"),
        }
    }
    if a.stages.is_empty() {
        a.stages = STAGES.iter().map(|s| s.to_string()).collect();
    }
    assert!(a.reps > 0, "--reps must be at least 1");
    a
}

fn main() {
    // As the CLI does, so that the stages are timed the way `skillrl` runs them.
    let _ = skillrl::malloc::keep_freed_memory();
    let args = args();
    for name in &args.stages {
        let mut stage = build(name);
        for _ in 0..args.warmup {
            (stage.call)();
        }
        let mut ms: Vec<f64> = (0..args.reps)
            .map(|_| {
                let start = Instant::now();
                (stage.call)();
                start.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        ms.sort_by(f64::total_cmp);
        let n = ms.len();
        let median = if n % 2 == 1 { ms[n / 2] } else { (ms[n / 2 - 1] + ms[n / 2]) / 2.0 };
        let row = serde_json::json!({
            "side": "ours",
            "stage": name,
            "median_ms": median,
            "min_ms": ms[0],
            "max_ms": ms[n - 1],
            "samples": n,
            "flops": stage.flops,
            "threads": rayon::current_num_threads(),
        });
        println!("{row}");
    }
}
