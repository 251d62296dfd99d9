//! LDCQ and BCQ-H end to end: the latent support sets (reproducible per chunk, independent of the
//! generation batch, resumable, BCQ-H's with the Gaussian prior's moments), the Q stage's exact
//! resume and its stop on divergence, the policy's choice among its candidates and its
//! independence of the batch, and a tiny run through every stage.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::Path;

use skillrl::data::{Chunks, Dataset, DatasetParts, Matrix};
use skillrl::diffusion::sampler::{SamplerConfig, SamplerKind};
use skillrl::diffusion::schedule::{AlphaBarMode, Schedule, ScheduleConfig};
use skillrl::diffusion::train::{LatentTarget, PriorStageConfig, train_prior};
use skillrl::diffusion::{DenoiserConfig, LatentPrior};
use skillrl::nn::{self, Module, named_params};
use skillrl::policy::{LdcqPolicy, Policy, Proposal, SkillPolicyConfig};
use skillrl::q::stage::{REPLAY_FILE, checkpoint_dir};
use skillrl::q::{
    Anchor, QArch, QLearner, QLearnerConfig, QNetConfig, QStageConfig, Replay, SupportConfig, SupportSet, SupportSource, TerminalRule,
    build_support, train_q, trained_learner,
};
use skillrl::rng;
use skillrl::skill::train::{VaeStageConfig, train_vae};
use skillrl::skill::{SkillVae, SkillVaeConfig};
use skillrl::train::TrainConfig;
use skillrl::{Error, Result};

/// Episodes of 12 rows, 3-D states, 2-D actions (smooth in the state), a reward that grows along
/// the first state column, and a true terminal ending every third episode.
fn rewarded_dataset(episodes: usize) -> Dataset {
    let rows = 12 * episodes;
    let (mut obs, mut act, mut rewards) = (Vec::new(), Vec::new(), Vec::new());
    for t in 0..rows {
        let (e, k) = ((t / 12) as f32, (t % 12) as f32);
        obs.extend([0.1 * k, (e * 0.7).sin(), 0.05 * k * (e * 0.3).cos()]);
        act.extend([(0.3 * k + e).sin() * 0.5, (e * 0.9).cos() * 0.5]);
        rewards.push(if k >= 9.0 { 1.0 } else { 0.0 });
    }
    let last = |t: usize| t % 12 == 11;
    Dataset::new(
        DatasetParts {
            observations: Some(Matrix::new(3, obs)),
            actions: Some(Matrix::new(2, act)),
            rewards,
            terminals: (0..rows).map(|t| last(t) && (t / 12).is_multiple_of(3)).collect(),
            timeouts: (0..rows).map(|t| last(t) && !(t / 12).is_multiple_of(3)).collect(),
            ..Default::default()
        },
        Path::new("<test>"),
    )
    .unwrap()
}

fn vae_config() -> SkillVaeConfig {
    SkillVaeConfig {
        horizon: 4,
        z_dim: 3,
        hidden: 16,
        encoder_layers: 1,
        ..SkillVaeConfig::default()
    }
}

fn tiny_vae() -> SkillVae {
    SkillVae::new(&vae_config(), 3, 2, 9, &nn::device()).unwrap()
}

fn prior_stage(steps: u64) -> PriorStageConfig {
    let mut train = TrainConfig {
        steps,
        batch_size: 16,
        steps_per_epoch: Some(5),
        log_every: 1,
        ..TrainConfig::default()
    };
    train.optim.lr = 3e-3;
    PriorStageConfig {
        model: DenoiserConfig {
            widths: vec![16, 8],
            embed: 16,
            time_features: 8,
        },
        schedule: ScheduleConfig {
            mode: AlphaBarMode::Correct,
            zero_terminal_snr: true,
            ..ScheduleConfig::default()
        },
        train,
        ..PriorStageConfig::default()
    }
}

fn untrained_prior() -> LatentPrior {
    let cfg = prior_stage(1);
    LatentPrior::new(cfg.init(3, 3, 4, &nn::device()).unwrap(), Schedule::new(&cfg.schedule).unwrap())
}

fn ddim() -> SamplerConfig {
    SupportConfig::default().sampler
}

/// DDPM over all T steps plus the reference's 5 extra steps: ancestral noise at every step.
fn ddpm() -> SamplerConfig {
    SamplerConfig::default()
}

fn q_stage(steps: u64) -> QStageConfig {
    QStageConfig {
        learner: QLearnerConfig {
            net: QNetConfig {
                arch: QArch::Mlp { hidden: 16, layers: 3 },
            },
            ..QLearnerConfig::default()
        },
        support: SupportConfig {
            samples: 4,
            sampler: ddim(),
            batch_size: 8,
        },
        steps,
        batch_size: 16,
        checkpoint_every: 4,
        log_every: 2,
        seed: 3,
        ..QStageConfig::default()
    }
}

fn chunks_of<'a>(data: &'a Dataset, cfg: &QStageConfig) -> Chunks<'a> {
    Chunks::new(data, &cfg.chunk_spec(4)).unwrap()
}

fn read_all(set: &mut SupportSet) -> Vec<f32> {
    let mut out = Vec::new();
    set.gather(&(0..set.len()).collect::<Vec<_>>(), &mut out).unwrap();
    out
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// A chunk's set depends on the seed and its index alone: the same for every generation batch
/// size, equal to a draw for that chunk alone, and different under another seed. The prior runs
/// the reference's schedule with DDPM and no extra steps, so every latent keeps about half of
/// its last ancestral noise and any leak of one chunk's draws into another's would show.
#[test]
fn support_sets_are_reproducible_per_chunk_and_independent_of_the_batch() {
    let data = rewarded_dataset(2);
    let mut cfg = q_stage(1);
    cfg.support.sampler = SamplerConfig { extra_steps: 0, ..ddpm() };
    let chunks = chunks_of(&data, &cfg);
    let stage = prior_stage(1);
    let schedule = ScheduleConfig::default();
    let prior = LatentPrior::new(stage.init(3, 3, 4, &nn::device()).unwrap(), Schedule::new(&schedule).unwrap());
    let source = SupportSource::Diffusion(&prior, &cfg.support.sampler);
    let build = |batch_size: usize, seed: u64| {
        let dir = tempfile::tempdir().unwrap();
        let support = SupportConfig {
            batch_size,
            ..cfg.support.clone()
        };
        let mut set = SupportSet::build(Anchor::Outcome, &chunks, &source, &support, seed, dir.path(), &mut |_| {}).unwrap();
        read_all(&mut set)
    };
    let reference = build(1, 17);
    let n = cfg.support.samples * 3;
    assert_eq!(reference.len(), chunks.len() * n);
    for batch_size in [5, 64] {
        assert_eq!(bits(&build(batch_size, 17)), bits(&reference), "batch size {batch_size}");
    }
    // Chunk 7 alone, from stream 7 of the seed, rounded to f16 as stored.
    let state = nn::tensor_from(chunks.outcome_state(7), [1, 3], &nn::device());
    let alone = nn::to_vec(source.sample(state, cfg.support.samples, &mut [rng::stream(17, 7)]).unwrap());
    let rounded: Vec<f32> = alone.iter().map(|&v| half::f16::from_f32(v).to_f32()).collect();
    assert_eq!(bits(&rounded), bits(&reference[7 * n..8 * n]));
    let other = build(64, 18);
    let changed = other.iter().zip(&reference).filter(|(a, b)| a != b).count();
    assert!(
        changed > reference.len() * 9 / 10,
        "{changed} of {} latents changed with the seed",
        reference.len()
    );
    println!(
        "{} chunks × {} latents; chunk 7: {:?}",
        chunks.len(),
        cfg.support.samples,
        &reference[7 * n..7 * n + 3]
    );
}

/// Generation killed after three blocks resumes there (with another batch size) and ends with
/// the bytes of an uninterrupted run; a set made under another config is refused.
#[test]
fn interrupted_generation_resumes_to_the_same_file() {
    let data = rewarded_dataset(3);
    let cfg = q_stage(1);
    let chunks = chunks_of(&data, &cfg);
    let vae = tiny_vae();
    let source = SupportSource::GaussianPrior(&vae);
    let support = |batch_size| SupportConfig {
        batch_size,
        ..cfg.support.clone()
    };
    let whole = tempfile::tempdir().unwrap();
    SupportSet::build(Anchor::Outcome, &chunks, &source, &support(64), 5, whole.path(), &mut |_| {}).unwrap();

    let dir = tempfile::tempdir().unwrap();
    let killed = catch_unwind(AssertUnwindSafe(|| {
        SupportSet::build(Anchor::Outcome, &chunks, &source, &support(4), 5, dir.path(), &mut |p| {
            if p.done >= 12 {
                panic!("killed after {} of {} chunks", p.done, p.total);
            }
        })
    }));
    assert!(killed.is_err());
    let meta: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.path().join("support.json")).unwrap()).unwrap();
    assert_eq!(meta["done"], 12);
    match SupportSet::open(dir.path()) {
        Err(Error::Config { what, .. }) => assert!(what.contains(&format!("12 of {}", chunks.len())), "{what}"),
        other => panic!("an incomplete set opened: {other:?}"),
    }
    let mut reports = Vec::new();
    SupportSet::build(Anchor::Outcome, &chunks, &source, &support(7), 5, dir.path(), &mut |p| {
        reports.push(p.done)
    })
    .unwrap();
    assert_eq!(chunks.len(), 25, "3 episodes of 8 windows and one terminal window");
    assert_eq!(reports, vec![19, 25], "resumed from chunk 12");
    let file = |d: &Path| std::fs::read(d.join("support.f16")).unwrap();
    assert_eq!(file(dir.path()), file(whole.path()));

    let more = SupportConfig { samples: 5, ..support(4) };
    match SupportSet::build(Anchor::Outcome, &chunks, &source, &more, 5, dir.path(), &mut |_| {}) {
        Err(Error::Config { what, fix }) => {
            assert!(
                what.contains("another model, sampler, seed or dataset") && fix.contains("delete"),
                "{what}; {fix}"
            )
        }
        other => panic!("a set of another config was reused: {other:?}"),
    }
}

/// BCQ-H's support latents are draws from N(μ_ω(s'), σ_ω(s')): their sample mean and standard
/// deviation per dimension match the VAE prior's closed form.
#[test]
fn gaussian_prior_support_has_the_priors_moments() {
    let data = rewarded_dataset(3);
    let mut cfg = q_stage(1);
    cfg.support.samples = 4000;
    let chunks = chunks_of(&data, &cfg);
    let vae = tiny_vae();
    let dir = tempfile::tempdir().unwrap();
    let mut set = SupportSet::build(
        Anchor::Outcome,
        &chunks,
        &SupportSource::GaussianPrior(&vae),
        &cfg.support,
        1,
        dir.path(),
        &mut |_| {},
    )
    .unwrap();
    let n = cfg.support.samples as f64;
    let mut worst = (0.0f64, 0.0f64);
    for i in [0, 11, 24] {
        let mut z = Vec::new();
        set.gather(&[i], &mut z).unwrap();
        let prior = vae.prior(nn::tensor_from(chunks.outcome_state(i), [1, 3], &nn::device()));
        let (mu, sigma) = (nn::to_vec(prior.mean), nn::to_vec(prior.std));
        for d in 0..3 {
            let col: Vec<f64> = z.iter().skip(d).step_by(3).map(|&v| f64::from(v)).collect();
            let mean = col.iter().sum::<f64>() / n;
            let std = (col.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
            let (m, s) = (f64::from(mu[d]), f64::from(sigma[d]));
            // Standard errors σ/√n and σ/√(2n); 4 of them is a 6e-5 two-sided chance each.
            let (em, es) = ((mean - m).abs() / (s / n.sqrt()), (std - s).abs() / (s / (2.0 * n).sqrt()));
            assert!(em < 4.0 && es < 4.0, "chunk {i} dim {d}: mean {mean} vs {m}, std {std} vs {s}");
            worst = (worst.0.max(em), worst.1.max(es));
        }
    }
    println!("largest deviations: mean {:.2} and std {:.2} standard errors", worst.0, worst.1);
}

fn support_for(data: &Dataset, vae: &SkillVae, cfg: &QStageConfig, dir: &Path) -> SupportSet {
    support_at(Anchor::Outcome, data, vae, cfg, dir)
}

fn support_at(anchor: Anchor, data: &Dataset, vae: &SkillVae, cfg: &QStageConfig, dir: &Path) -> SupportSet {
    build_support(data, vae, &SupportSource::GaussianPrior(vae), cfg, anchor, dir, &mut |_| {}).unwrap()
}

/// The conservative Q stage: its start-state set holds chunk i's draws at chunk i's first state,
/// from its own seed; the stage trains with it and logs the term, and refuses to run without it,
/// with the outcome set in its place, with a start set while the term is off, or with sets that
/// another seed or count of latents drew.
#[test]
fn conservative_q_stage_trains_on_start_state_sets() {
    let data = rewarded_dataset(4);
    let vae = tiny_vae();
    let mut cfg = q_stage(4);
    cfg.learner.conservative = 1.0;
    let dirs: Vec<_> = (0..4).map(|_| tempfile::tempdir().unwrap()).collect();
    let mut outcome = support_at(Anchor::Outcome, &data, &vae, &cfg, dirs[0].path());
    let mut start = support_at(Anchor::Start, &data, &vae, &cfg, dirs[1].path());
    assert_eq!((outcome.anchor(), start.anchor()), (Anchor::Outcome, Anchor::Start));
    let chunks = chunks_of(&data, &cfg);
    let n = cfg.support.samples * vae.z_dim();
    let state = nn::tensor_from(chunks.first_state(5), [1, 3], &nn::device());
    let alone =
        SupportSource::GaussianPrior(&vae).sample(state, cfg.support.samples, &mut [rng::stream(cfg.support_seed(Anchor::Start), 5)]);
    let rounded: Vec<f32> = nn::to_vec(alone.unwrap())
        .iter()
        .map(|&v| half::f16::from_f32(v).to_f32())
        .collect();
    assert_eq!(bits(&rounded), bits(&read_all(&mut start)[5 * n..6 * n]), "chunk 5's start set");
    assert_ne!(read_all(&mut start), read_all(&mut outcome));

    let (trained, state) = train_q(&data, &vae, &mut outcome, Some(&mut start), &cfg, dirs[2].path(), &mut |_| {}).unwrap();
    assert_eq!((state.step, trained.updates()), (4, 4));
    let logged = metrics(dirs[2].path());
    assert!(
        logged
            .iter()
            .all(|m| m["conservative"].as_f64().is_some_and(|v| v.is_finite() && v != 0.0)),
        "{logged:?}"
    );

    let refused = |result: Result<(QLearner, skillrl::train::TrainState)>| match result {
        Err(Error::Config { what, .. }) => what,
        other => panic!("expected a config error, got {:?}", other.map(|(_, s)| s)),
    };
    let dir = dirs[3].path();
    assert!(refused(train_q(&data, &vae, &mut outcome, None, &cfg, dir, &mut |_| {})).contains("conservative"));
    let mut outcome_again = support_at(Anchor::Outcome, &data, &vae, &cfg, dirs[0].path());
    assert!(refused(train_q(&data, &vae, &mut outcome, Some(&mut outcome_again), &cfg, dir, &mut |_| {})).contains("Outcome"));
    assert!(refused(train_q(&data, &vae, &mut start, None, &q_stage(4), dir, &mut |_| {})).contains("first states"));
    assert!(refused(train_q(&data, &vae, &mut outcome, Some(&mut start), &q_stage(4), dir, &mut |_| {})).contains("off"));
    // Sets drawn for another `q.seed` or count (a support stage linked from another run).
    let reseeded = QStageConfig {
        seed: cfg.seed + 1,
        ..cfg.clone()
    };
    assert!(refused(train_q(&data, &vae, &mut outcome, Some(&mut start), &reseeded, dir, &mut |_| {})).contains("seed"));
    let more = QStageConfig {
        support: SupportConfig {
            samples: cfg.support.samples + 1,
            ..cfg.support.clone()
        },
        ..cfg.clone()
    };
    assert!(refused(train_q(&data, &vae, &mut outcome, Some(&mut start), &more, dir, &mut |_| {})).contains("latents per chunk"));
    assert!(!dir.join("state.json").exists(), "a refused stage wrote a checkpoint");
}

/// The metrics rows, without the timing column.
fn metrics(dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            v.as_object_mut().unwrap().remove("steps_per_s");
            v
        })
        .collect()
}

/// One module's `named_params`.
type Params = Vec<(String, Vec<usize>, Vec<f32>)>;

fn learner_params(l: &QLearner) -> Vec<Params> {
    (0..2)
        .flat_map(|j| [named_params(l.online(j)), named_params(l.target(j))])
        .collect()
}

/// With sampled latents, 6 steps, stop, resume to 10 equals 10 in one go (nets, targets,
/// priorities, metrics) and differs from 10 steps on the posterior means; then a diverging resume
/// stops with a diagnosis and leaves the checkpoint of step 10 as it was.
#[test]
fn q_stage_resumes_exactly_and_stops_on_divergence() {
    // Sampled latents: the transitions' own random draws must resume exactly too.
    let sampled = |steps| QStageConfig {
        latents: LatentTarget::Sample,
        ..q_stage(steps)
    };
    let data = rewarded_dataset(4);
    let vae = tiny_vae();
    let support_dir = tempfile::tempdir().unwrap();
    let mut support = support_for(&data, &vae, &sampled(10), support_dir.path());
    let (once, twice) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let (a, state) = train_q(&data, &vae, &mut support, None, &sampled(10), once.path(), &mut |_| {}).unwrap();
    assert_eq!(state.step, 10);
    let mut seen = Vec::new();
    train_q(&data, &vae, &mut support, None, &sampled(6), twice.path(), &mut |p| {
        seen.push(p.step)
    })
    .unwrap();
    let (b, _) = train_q(&data, &vae, &mut support, None, &sampled(10), twice.path(), &mut |p| {
        seen.push(p.step)
    })
    .unwrap();
    assert_eq!(seen, (1..=10).collect::<Vec<_>>());
    assert_eq!(learner_params(&a), learner_params(&b), "weights after resume");
    assert_eq!(b.updates(), 10);
    let replay = |d: &Path| {
        let r = Replay::load(&sampled(10).learner.replay, checkpoint_dir(d, 10).join(REPLAY_FILE)).unwrap();
        (0..r.len()).map(|i| r.priority(i)).collect::<Vec<_>>()
    };
    assert_eq!(replay(once.path()), replay(twice.path()), "priorities after resume");
    assert!(replay(once.path()).iter().any(|&p| p != 1.0), "no priority was updated");
    assert_eq!(metrics(once.path()), metrics(twice.path()));
    assert_eq!(metrics(once.path()).len(), 5);
    // Only the latest checkpoint is kept.
    assert!(checkpoint_dir(twice.path(), 10).is_dir() && !checkpoint_dir(twice.path(), 8).exists());
    println!("metrics at step 10: {}", metrics(once.path())[4]);
    let means = tempfile::tempdir().unwrap();
    let (c, _) = train_q(&data, &vae, &mut support, None, &q_stage(10), means.path(), &mut |_| {}).unwrap();
    assert_ne!(learner_params(&a), learner_params(&c), "sampled latents trained as the means");

    let mut wild = sampled(40);
    wild.learner.optim.lr = 1e30;
    let err = train_q(&data, &vae, &mut support, None, &wild, twice.path(), &mut |_| {}).unwrap_err();
    let Error::Training { what, fix } = &err else {
        panic!("expected a training error, got {err:?}")
    };
    println!("{what}; fix: {fix}");
    let stopped_at: u64 = what
        .strip_prefix("Q stage stopped at step ")
        .unwrap()
        .split(':')
        .next()
        .unwrap()
        .parse()
        .unwrap();
    assert!(stopped_at >= 10, "{what}");
    assert!(fix.contains("untouched"), "{fix}");
    // The resumed run checkpoints every 4 steps from step 10 on.
    let last = ((stopped_at / 4) * 4).max(10);
    assert!(fix.contains(&format!("step {last} ")), "{fix}");
    let reloaded = trained_learner(&wild, twice.path(), &nn::device()).unwrap();
    assert_eq!(reloaded.updates(), last);
    if last == 10 {
        assert_eq!(learner_params(&reloaded), learner_params(&a));
    }
}

fn learner(seed: u64) -> QLearner {
    QLearner::new(&q_stage(1).learner, 3, 3, seed, &nn::device()).unwrap()
}

fn skill() -> SkillPolicyConfig {
    SkillPolicyConfig {
        replan_every: 2,
        ..SkillPolicyConfig::default()
    }
}

fn policy(proposal: Proposal, samples: usize) -> LdcqPolicy {
    LdcqPolicy::new(tiny_vae(), learner(5), proposal, samples, skill(), 3, 2, nn::device()).unwrap()
}

fn proposals(sampler: fn() -> SamplerConfig) -> Vec<Proposal> {
    vec![
        Proposal::Diffusion {
            prior: Box::new(untrained_prior()),
            sampler: sampler(),
        },
        Proposal::GaussianPrior,
    ]
}

/// The executed latent is each episode's candidate of largest min(Q₀, Q₁), recomputed with
/// `QNet::forward` on the repeated states, and it is one of the candidates exactly.
#[test]
fn ldcq_policy_executes_the_candidate_of_largest_min_q() {
    let m = 6;
    let q = learner(5);
    for proposal in proposals(ddim) {
        let mut policy = policy(proposal, m);
        policy.reset(&[1, 2]);
        let states = nn::tensor_from(&[0.1, 0.2, 0.3, -0.4, 0.5, 0.0], [2, 3], &nn::device());
        let plan = policy.plan(states.clone()).unwrap();
        let candidates = nn::to_vec(plan.candidates.clone());
        let chosen = nn::to_vec(plan.chosen.clone());
        // The plan runs off autodiff; so does this check.
        let repeated = states.without_autodiff().unsqueeze_dim::<3>(1).repeat_dim(1, m).reshape([2 * m, 3]);
        let score = |j: usize| nn::to_vec(q.online(j).valid().forward(repeated.clone(), plan.candidates.clone()));
        let min: Vec<f32> = score(0).iter().zip(score(1)).map(|(a, b)| a.min(b)).collect();
        for k in 0..2 {
            let row = &min[k * m..(k + 1) * m];
            let best = (0..m).max_by(|&a, &b| row[a].total_cmp(&row[b])).unwrap();
            assert_eq!(plan.index[k], best, "{}: episode {k} scores {row:?}", policy.name());
            assert!((plan.values[k] - row[best]).abs() < 1e-5, "{} vs {}", plan.values[k], row[best]);
            assert_eq!(&chosen[k * 3..(k + 1) * 3], &candidates[(k * m + best) * 3..(k * m + best + 1) * 3]);
            println!("{}: episode {k} picks {best} of {row:?}", policy.name());
        }
    }
}

/// An episode's actions depend on its own seed only, not on the episodes that share its batch,
/// for both proposals (DDPM: ancestral noise at every denoising step).
#[test]
fn ldcq_policy_is_independent_of_the_batch() {
    let obs = [0.1, 0.2, 0.3, -0.4, 0.5, 0.0, 0.9, -0.1, 0.2];
    let run = |policy: &mut LdcqPolicy, seeds: &[u64], obs: &[f64]| {
        policy.reset(seeds);
        let mut actions = vec![0.0; seeds.len() * 2];
        (0..3)
            .map(|_| {
                policy.act(obs, &mut actions).unwrap();
                actions.clone()
            })
            .collect::<Vec<_>>()
    };
    for (together, alone) in proposals(ddpm).into_iter().zip(proposals(ddpm)) {
        let together = run(&mut policy(together, 4), &[7, 8, 9], &obs);
        let alone = run(&mut policy(alone, 4), &[8], &obs[3..6]);
        for (t, a) in together.iter().zip(&alone) {
            assert_eq!(&t[2..4], &a[..], "episode 8's actions changed with its batch");
        }
    }
}

/// VAE → prior → support → Q → policy on a tiny dataset, for LDCQ and BCQ-H: every stage
/// completes and writes its files, and the policy acts with the trained Q-nets.
#[test]
fn tiny_ldcq_and_bcq_h_runs_complete() -> Result<()> {
    let data = rewarded_dataset(6);
    let run = tempfile::tempdir().unwrap();
    let dir = |stage: &str| run.path().join(stage);
    let mut vae_cfg = VaeStageConfig {
        model: vae_config(),
        ..VaeStageConfig::default()
    };
    vae_cfg.train.steps = 3;
    vae_cfg.train.batch_size = 16;
    let (vae, _) = train_vae(&data, &vae_cfg, &dir("vae"), &mut |_| {})?;
    let prior_cfg = prior_stage(3);
    let (net, _) = train_prior(&data, &vae, &prior_cfg, &dir("prior"), &mut |_| {})?;
    let prior = LatentPrior::new(net, Schedule::new(&prior_cfg.schedule)?);
    let mut cfg = q_stage(5);
    cfg.terminal = TerminalRule::MazeReward;

    for (name, source) in [
        ("ldcq", SupportSource::Diffusion(&prior, &cfg.support.sampler)),
        ("bcq-h", SupportSource::GaussianPrior(&vae)),
    ] {
        let (support_dir, q_dir) = (dir(&format!("{name}-support")), dir(&format!("{name}-q")));
        let mut reports = Vec::new();
        let mut support = build_support(&data, &vae, &source, &cfg, Anchor::Outcome, &support_dir, &mut |p| {
            reports.push((p.done, p.total))
        })?;
        assert_eq!(support.source(), source.name());
        assert_eq!(reports.last(), Some(&(support.len(), support.len())));
        let (trained, state) = train_q(&data, &vae, &mut support, None, &cfg, &q_dir, &mut |_| {})?;
        assert_eq!(state.step, 5);
        for file in ["support.f16", "support.json"] {
            assert!(support_dir.join(file).is_file(), "{name}: {file}");
        }
        let checkpoint =
            ["learner.json", "q0.safetensors", "q1_target.safetensors", "q0.optim", "replay.per"].map(|f| format!("checkpoint-5/{f}"));
        for file in ["state.json", "metrics.jsonl"]
            .into_iter()
            .chain(checkpoint.iter().map(String::as_str))
        {
            assert!(q_dir.join(file).is_file(), "{name}: {file}");
        }
        assert!(!q_dir.join("checkpoint-4").exists(), "{name}: the checkpoint of step 4 was kept");
        let learner = trained_learner(&cfg, &q_dir, &nn::device())?;
        assert_eq!(learner_params(&learner), learner_params(&trained));
        let proposal = match source {
            SupportSource::Diffusion(..) => Proposal::Diffusion {
                prior: Box::new(LatentPrior::new(
                    nn::load(prior_cfg.init(3, 3, 0, &nn::device())?, dir("prior").join("best.safetensors"))?,
                    Schedule::new(&prior_cfg.schedule)?,
                )),
                sampler: ddim(),
            },
            SupportSource::GaussianPrior(_) => Proposal::GaussianPrior,
        };
        let mut policy = LdcqPolicy::new(
            nn::load(tiny_vae(), dir("vae").join("best.safetensors"))?,
            learner,
            proposal,
            8,
            skill(),
            3,
            2,
            nn::device(),
        )?;
        assert_eq!(policy.name(), name);
        policy.reset(&[1, 2]);
        let mut actions = [0.0; 4];
        for _ in 0..3 {
            policy.act(&[0.1, 0.2, 0.3, 0.4, 0.5, 0.6], &mut actions)?;
            assert!(actions.iter().all(|a| a.is_finite()), "{actions:?}");
        }
        println!("{name}: {} chunks, last metrics {}", support.len(), metrics(&q_dir).last().unwrap());
    }
    Ok(())
}

/// Support generation speed on maze2d's shape (S = 4, Z = 16, the reference denoiser, 64 states ×
/// 100 samples per batch): DDIM-10 against the reference's DDPM-100 + 5 extra steps.
/// `cargo test -p skillrl --test ldcq -- --ignored --nocapture support_generation_speed`
#[test]
#[ignore]
fn support_generation_speed() {
    let cfg = PriorStageConfig::default();
    let prior = LatentPrior::new(cfg.init(16, 4, 0, &nn::device()).unwrap(), Schedule::new(&cfg.schedule).unwrap());
    let (states, samples) = (64, 100);
    let cond = nn::tensor_from(
        &(0..states * 4).map(|i| (i as f32 * 0.37).sin()).collect::<Vec<_>>(),
        [states, 4],
        &nn::device(),
    );
    let time = |sampler: &SamplerConfig, reps: usize| {
        let source = SupportSource::Diffusion(&prior, sampler);
        let mut rngs: Vec<_> = (0..states as u64).map(|i| rng::stream(1, i)).collect();
        nn::to_vec(source.sample(cond.clone(), samples, &mut rngs).unwrap()); // warm-up
        let start = std::time::Instant::now();
        for _ in 0..reps {
            nn::to_vec(source.sample(cond.clone(), samples, &mut rngs).unwrap());
        }
        (reps * states * samples) as f64 / start.elapsed().as_secs_f64()
    };
    let fast = time(&ddim(), 3);
    let reference = SamplerConfig {
        kind: SamplerKind::Ddpm,
        ..SamplerConfig::default()
    };
    let slow = time(&reference, 1);
    println!(
        "DDIM-10: {fast:.0} latents/s; DDPM-100+5: {slow:.0} latents/s ({:.1}x); {} vs {} evaluations",
        fast / slow,
        ddim().evaluations(prior.schedule()),
        reference.evaluations(prior.schedule())
    );
}
