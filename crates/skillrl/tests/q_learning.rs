//! LDCQ's core: the sum tree and prioritized replay against their distributions and hand-computed
//! weights, the Q-networks' support scoring, the support-set target on a hand-built chain (one
//! exact target, and a fit to the closed-form fixed point), the two target rules, and an exact
//! save/resume of the learner.
//!
//! Every network is built through `QNet::new`/`QLearner::new`, which seed burn's process-wide RNG
//! under a lock (see `nn::init_seeded`), so the tests are deterministic in parallel.

use proptest::prelude::*;
use proptest::test_runner::RngSeed;
use rand::RngExt;
use skillrl::Error;
use skillrl::nn::{self, Module, OptimConfig, Schedule, named_params, tensor_from, to_vec};
use skillrl::q::{
    HostQNet, PriorityKind, QArch, QBatch, QLearner, QLearnerConfig, QNet, QNetConfig, Replay, ReplayConfig, SumTree, TargetRule,
    support_targets,
};
use skillrl::rng;

fn config_message(result: Result<impl std::fmt::Debug, Error>) -> String {
    match result {
        Err(Error::Config { what, fix }) => format!("{what}; fix: {fix}"),
        other => panic!("expected a config error, got {other:?}"),
    }
}

/// Pearson's χ² of observed counts against expected probabilities.
fn chi_square(counts: &[u64], probs: &[f64]) -> f64 {
    let n: u64 = counts.iter().sum();
    counts
        .iter()
        .zip(probs)
        .map(|(&c, &p)| {
            let e = p * n as f64;
            (c as f64 - e).powi(2) / e
        })
        .sum()
}

/// χ²(7) at p = 0.001 (upper tail): a correct sampler exceeds it once in a thousand seeds.
const CHI2_7_P001: f64 = 24.322;

#[test]
fn sum_tree_samples_in_proportion_to_priority() {
    // Ten leaves (not a power of two), two of them empty: 8 non-empty cells, χ² with 7 dof.
    let p = [1.0, 2.0, 0.0, 3.0, 4.0, 5.0, 0.5, 0.0, 2.5, 1.5];
    let tree = SumTree::from_priorities(&p);
    assert_eq!(tree.total(), 19.5);
    let cells: Vec<usize> = (0..p.len()).filter(|&i| p[i] > 0.0).collect();
    let probs: Vec<f64> = cells.iter().map(|&i| p[i] / tree.total()).collect();
    let mut rng = rng::seeded(7);

    let mut iid = vec![0u64; p.len()];
    for _ in 0..200_000 {
        let u: f64 = rng.random();
        iid[tree.find(u * tree.total())] += 1;
    }
    let mut strat = vec![0u64; p.len()];
    for _ in 0..2_000 {
        for i in tree.sample_stratified(100, &mut rng) {
            strat[i] += 1;
        }
    }
    for counts in [&iid, &strat] {
        assert_eq!(counts[2] + counts[7], 0, "an empty leaf was drawn: {counts:?}");
        let observed: Vec<u64> = cells.iter().map(|&i| counts[i]).collect();
        let chi2 = chi_square(&observed, &probs);
        println!("counts {observed:?}, χ² = {chi2:.2}");
        assert!(chi2 < CHI2_7_P001, "χ² = {chi2} ≥ {CHI2_7_P001}: {observed:?}");
    }
}

#[test]
fn sum_tree_sums_and_searches_on_a_non_power_of_two() {
    let mut t = SumTree::from_priorities(&[1.0, 0.0, 2.0, 3.0, 0.5]);
    assert_eq!(t.total(), 6.5);
    // Cumulative: [0,1) → 0, item 1 empty, [1,3) → 2, [3,6) → 3, [6,6.5) → 4.
    let cases = [(0.0, 0), (0.999, 0), (1.0, 2), (2.5, 2), (3.0, 3), (5.99, 3), (6.0, 4), (6.49, 4)];
    for (prefix, want) in cases {
        assert_eq!(t.find(prefix), want, "prefix {prefix}");
    }
    // At or past the total (rounding): the last positive item, never the padding.
    assert_eq!(t.find(6.5), 4);
    assert_eq!(t.find(100.0), 4);
    t.set(4, 0.0);
    assert_eq!(t.total(), 6.0);
    assert_eq!(t.find(6.0), 3);
    t.set(1, 4.0);
    assert_eq!(t.total(), 10.0);
    assert_eq!(t.find(1.5), 1);
    assert_eq!(t.get(1), 4.0);
    // Incremental sets give exactly the tree of a fresh build (inner nodes are recomputed).
    let p: Vec<f64> = (0..37).map(|i| ((i * 7919) % 13) as f64 * 0.37).collect();
    let mut t = SumTree::new(p.len());
    for (i, &v) in p.iter().enumerate().rev() {
        t.set(i, v);
    }
    assert_eq!(t, SumTree::from_priorities(&p));
}

#[test]
fn replay_samples_items_in_proportion_to_priority_to_the_alpha() {
    let cfg = ReplayConfig {
        alpha: 0.7,
        epsilon: 1e-3,
        ..ReplayConfig::default()
    };
    let mut replay = Replay::new(&cfg, 8).unwrap();
    let td = [0.1f32, 2.0, 0.7, 5.0, 0.02, 1.0, 3.0, 0.4];
    let idx: Vec<usize> = (0..8).collect();
    replay.update(&idx, &td, &td).unwrap();
    let probs: Vec<f64> = (0..8).map(|i| (f64::from(td[i]) + 1e-3).powf(0.7)).collect();
    let total: f64 = probs.iter().sum();
    let probs: Vec<f64> = probs.iter().map(|p| p / total).collect();
    for (i, &want) in probs.iter().enumerate() {
        assert!((replay.probability(i) - want).abs() < 1e-12, "P({i})");
    }
    let mut counts = [0u64; 8];
    let mut rng = rng::seeded(11);
    for step in 0..1_000 {
        for i in replay.sample(64, step, &mut rng).0 {
            counts[i] += 1;
        }
    }
    let chi2 = chi_square(&counts, &probs);
    println!("counts {counts:?}, χ² = {chi2:.2}");
    assert!(chi2 < CHI2_7_P001, "χ² = {chi2}: {counts:?}");
}

#[test]
fn importance_weights_are_per_sample_and_match_hand_values() {
    let cfg = ReplayConfig {
        alpha: 0.5,
        beta_start: 0.4,
        beta_end: 1.0,
        beta_anneal_steps: 10,
        epsilon: 1e-9,
        priority: PriorityKind::Reference,
        ..ReplayConfig::default()
    };
    assert_eq!(cfg.beta(0), 0.4);
    assert!((cfg.beta(5) - 0.7).abs() < 1e-12);
    assert_eq!(cfg.beta(10), 1.0);
    assert_eq!(cfg.beta(1_000), 1.0);

    // Reference priorities ½(δ0² + δ1²) + ε with δ0 = δ1 = 1, 2, 3, 4 give p = 1, 4, 9, 16,
    // p^α = 1, 2, 3, 4 (total 10), P = 0.1, 0.2, 0.3, 0.4.
    let mut replay = Replay::new(&cfg, 4).unwrap();
    let td = [1.0f32, 2.0, 3.0, 4.0];
    replay.update(&[0, 1, 2, 3], &td, &td).unwrap();
    assert!((replay.priority(2) - 9.0).abs() < 1e-8);
    assert!((replay.max_priority() - 16.0).abs() < 1e-8);

    // A batch of 10 cuts the mass into unit segments: item k owns k+1 of them, whatever the draws.
    let (mut idx, w) = replay.sample(10, 5, &mut rng::seeded(3));
    // β = 0.7 at step 5; w_i = (N·P(i))^−β / max = (P(i)/0.1)^−0.7 = (i+1)^−0.7, the batch's
    // max being item 0's weight (item 0 is always in the batch).
    for (&i, &w) in idx.iter().zip(&w) {
        let want = ((i + 1) as f64).powf(-0.7);
        assert!((f64::from(w) - want).abs() < 1e-6, "item {i}: weight {w}, want {want}");
    }
    assert_eq!(w.iter().copied().fold(0.0, f32::max), 1.0);
    idx.sort_unstable();
    assert_eq!(idx, [0, 1, 1, 2, 2, 2, 3, 3, 3, 3]);

    // Uniform mode: unit weights, updates checked but ignored.
    let uniform = ReplayConfig {
        prioritized: false,
        ..cfg.clone()
    };
    let mut replay = Replay::new(&uniform, 5).unwrap();
    replay.update(&[0, 1], &[9.0, 9.0], &[9.0, 9.0]).unwrap();
    let (idx, w) = replay.sample(200, 0, &mut rng::seeded(1));
    assert!(idx.iter().all(|&i| i < 5) && w.iter().all(|&w| w == 1.0));
    assert!((0..5).all(|i| idx.contains(&i)));
    assert_eq!(replay.probability(0), 0.2);
}

#[test]
fn new_items_enter_at_the_max_priority_and_bad_updates_change_nothing() {
    let cfg = ReplayConfig::default();
    let mut replay = Replay::new(&cfg, 3).unwrap();
    assert_eq!(replay.priority(2), 1.0);
    replay.update(&[1], &[6.0], &[2.0]).unwrap();
    // AbsTd: ½(|6| + |2|) + ε.
    assert!((replay.priority(1) - 4.0).abs() < 1e-5);
    let range = replay.extend(5);
    assert_eq!(range, 3..8);
    assert_eq!(replay.len(), 8);
    assert!(range.clone().all(|i| replay.priority(i) == replay.max_priority()));
    assert!((replay.probability(5) - replay.probability(1)).abs() < 1e-15);

    let before: Vec<f64> = (0..8).map(|i| replay.probability(i)).collect();
    let err = replay.update(&[0, 4], &[1.0, f32::NAN], &[1.0, 1.0]).unwrap_err();
    assert!(matches!(err, Error::Training { .. }), "{err}");
    assert!(config_message(replay.update(&[9], &[1.0], &[1.0])).contains("out of range"));
    assert!(config_message(replay.update(&[0, 1], &[1.0], &[1.0])).contains("TD errors"));
    let after: Vec<f64> = (0..8).map(|i| replay.probability(i)).collect();
    assert_eq!(before, after);

    // Save and load: the same priorities, so the same draws.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("replay.per");
    replay.save(&path).unwrap();
    let loaded = Replay::load(&cfg, &path).unwrap();
    assert_eq!(loaded.len(), 8);
    assert_eq!(loaded.max_priority(), replay.max_priority());
    assert_eq!(loaded.sample(16, 3, &mut rng::seeded(5)), replay.sample(16, 3, &mut rng::seeded(5)));
    std::fs::write(&path, b"SKRLPER1 truncated").unwrap();
    assert!(config_message(Replay::load(&cfg, &path)).contains("not a skillrl replay file"));
}

#[test]
fn configs_validate_naming_the_field() {
    let bad_alpha = ReplayConfig {
        alpha: 1.5,
        ..ReplayConfig::default()
    };
    assert!(config_message(Replay::new(&bad_alpha, 4)).contains("`alpha`"));
    let bad_eps = ReplayConfig {
        epsilon: 0.0,
        ..ReplayConfig::default()
    };
    assert!(config_message(bad_eps.validate()).contains("`epsilon`"));
    let shallow = QNetConfig {
        arch: QArch::Mlp { hidden: 128, layers: 1 },
    };
    assert!(config_message(shallow.validate()).contains("`arch.layers`"));
    let no_polyak = QLearnerConfig {
        polyak_tau: 0.0,
        ..QLearnerConfig::default()
    };
    assert!(config_message(no_polyak.validate()).contains("`polyak_tau`"));
    let negative = QLearnerConfig {
        conservative: -1.0,
        ..QLearnerConfig::default()
    };
    assert!(config_message(negative.validate()).contains("`conservative`"));

    // Plain serde data: defaults round-trip through TOML, unknown keys are refused.
    let cfg = QLearnerConfig::default();
    assert_eq!(cfg.optim.grad_clip_norm, Some(1.0));
    assert_eq!(cfg.replay.alpha, 0.7);
    let text = toml::to_string(&cfg).unwrap();
    assert_eq!(toml::from_str::<QLearnerConfig>(&text).unwrap(), cfg);
    let reference: QLearnerConfig = toml::from_str("target_rule = \"reference\"\n[net.arch]\nkind = \"reference\"\n").unwrap();
    assert_eq!(reference.target_rule, TargetRule::Reference);
    assert_eq!(reference.net.arch, QArch::Reference);
    assert!(toml::from_str::<QLearnerConfig>("polyak = 0.1").is_err());
}

fn uniform_values(rng: &mut rng::Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
}

#[test]
fn forward_support_equals_forward_on_repeated_rows() {
    let dev = nn::device();
    let (b, n, s, z) = (3, 5, 7, 4);
    for arch in [QArch::Reference, QArch::Mlp { hidden: 128, layers: 4 }] {
        let net = QNet::new(&QNetConfig { arch }, s, z, 42, &dev).unwrap();
        let mut rng = rng::seeded(1);
        let states = uniform_values(&mut rng, b * s);
        let support = uniform_values(&mut rng, b * n * z);
        let fast = to_vec(net.forward_support(tensor_from(&states, [b, s], &dev), tensor_from(&support, [b, n, z], &dev)));
        let repeated: Vec<f32> = (0..b * n).flat_map(|r| states[(r / n) * s..(r / n + 1) * s].to_vec()).collect();
        let slow = to_vec(net.forward(tensor_from(&repeated, [b * n, s], &dev), tensor_from(&support, [b * n, z], &dev)));
        let worst = fast.iter().zip(&slow).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
        println!("{arch:?}: max |forward_support − forward| = {worst:e}");
        assert!(worst < 1e-5, "{arch:?}: {fast:?} vs {slow:?}");
        // Off autodiff (the target nets' scoring) the LayerNorm–GELU pairs run fused.
        let plain = dev.clone().without_autodiff();
        let frozen = net.clone().valid();
        let off = to_vec(frozen.forward_support(tensor_from(&states, [b, s], &plain), tensor_from(&support, [b, n, z], &plain)));
        let worst = off.iter().zip(&fast).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
        assert!(worst < 1e-5, "{arch:?} off autodiff: {off:?} vs {fast:?}");
    }
}

#[test]
fn host_scoring_is_the_burn_path_bit_for_bit() {
    // The host copy scores support sets for the targets and the policy on flex; it must give
    // exactly the values of the network it copies, so that switching paths changes no result.
    // Shapes: one state (a decision), several states with sets that are not multiples of a tile
    // (64), a set of one latent.
    let plain = nn::device().without_autodiff();
    let (s, z) = (7, 4);
    for arch in [QArch::Reference, QArch::Mlp { hidden: 128, layers: 4 }] {
        let net = QNet::new(&QNetConfig { arch }, s, z, 42, &plain).unwrap();
        let host = HostQNet::new(&net);
        for (b, n) in [(1, 50), (3, 70), (5, 1), (2, 129)] {
            let mut rng = rng::seeded(b as u64 * 1000 + n as u64);
            let states = uniform_values(&mut rng, b * s);
            let support = uniform_values(&mut rng, b * n * z);
            let burn = to_vec(net.forward_support(tensor_from(&states, [b, s], &plain), tensor_from(&support, [b, n, z], &plain)));
            let ours = host.forward_support(&states, &support);
            assert_eq!(ours.len(), b * n);
            let same = ours.iter().zip(&burn).all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(same, "{arch:?}, {b} states × {n}: host {ours:?} against burn {burn:?}");
            // A state's values do not depend on the others in the call.
            if b > 1 {
                let alone = host.forward_support(&states[s..2 * s], &support[n * z..2 * n * z]);
                assert_eq!(alone, ours[n..2 * n], "{arch:?}: state 1 scored alone");
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The hand-built chain. One-hot states s0 → s1 → s2 (terminal), latents z_a = (1, 0) and
// z_b = (0, 1), γ = 0.9:
//
//   c0: (s0, z_a) → s1, R = 1.0, γ_eff = γ² = 0.81 (H = 2)
//   c1: (s1, z_a) → s2, R = 2.0, done
//   c2: (s0, z_b) → s1, R = 0.5, γ_eff = γ = 0.9 (a one-step window)
//   c3: (s1, z_b) → s2, R = 3.0, done
//
// with support {z_a, z_b} at every next state. The fixed point: Q(s1, z_a) = 2, Q(s1, z_b) = 3,
// V(s1) = max(2, 3) = 3, Q(s0, z_a) = 1 + 0.81·3 = 3.43, Q(s0, z_b) = 0.5 + 0.9·3 = 3.2.
// ---------------------------------------------------------------------------------------------

const S0: [f32; 3] = [1.0, 0.0, 0.0];
const S1: [f32; 3] = [0.0, 1.0, 0.0];
const S2: [f32; 3] = [0.0, 0.0, 1.0];
const ZA: [f32; 2] = [1.0, 0.0];
const ZB: [f32; 2] = [0.0, 1.0];
const CHAIN_Q: [f64; 4] = [3.43, 2.0, 3.2, 3.0];

fn chain_batch() -> QBatch {
    QBatch {
        state_dim: 3,
        z_dim: 2,
        n_support: 2,
        states: [S0, S1, S0, S1].concat(),
        latents: [ZA, ZA, ZB, ZB].concat(),
        rewards: vec![1.0, 2.0, 0.5, 3.0],
        discounts: vec![0.81, 0.81, 0.9, 0.9],
        dones: vec![false, true, false, true],
        next_states: [S1, S2, S1, S2].concat(),
        support: [ZA, ZB].concat().repeat(4),
        start_support: Vec::new(),
    }
}

fn small_config() -> QLearnerConfig {
    QLearnerConfig {
        net: QNetConfig {
            arch: QArch::Mlp { hidden: 32, layers: 3 },
        },
        ..QLearnerConfig::default()
    }
}

#[test]
fn one_chain_target_equals_the_hand_computation() {
    let dev = nn::device();
    for rule in [TargetRule::MaxMin, TargetRule::Reference] {
        let cfg = QLearnerConfig {
            target_rule: rule,
            ..small_config()
        };
        let learner = QLearner::new(&cfg, 3, 2, 9, &dev).unwrap();
        // Q_j^targ(s1, z_a) and Q_j^targ(s1, z_b), read pair by pair.
        let q: Vec<Vec<f64>> = (0..2)
            .map(|j| {
                let states = tensor_from(&[S1, S1].concat(), [2, 3], &dev);
                let z = tensor_from(&[ZA, ZB].concat(), [2, 2], &dev);
                to_vec(learner.target(j).forward(states, z)).into_iter().map(f64::from).collect()
            })
            .collect();
        let min = [q[0][0].min(q[1][0]), q[0][1].min(q[1][1])];
        // (argmax, value) per net: the thesis' max-min, or double-Q (argmax under the other net).
        let boot: Vec<(usize, f64)> = (0..2)
            .map(|j| {
                let k = match rule {
                    TargetRule::MaxMin => usize::from(min[1] > min[0]),
                    TargetRule::Reference => usize::from(q[1 - j][1] > q[1 - j][0]),
                };
                (k, min[k])
            })
            .collect();
        let targets = learner.targets(&chain_batch()).unwrap();
        for (j, &(k, v)) in boot.iter().enumerate() {
            let want = [1.0 + 0.81 * v, 2.0, 0.5 + 0.9 * v, 3.0];
            println!("{rule:?} net {j}: targets {:?}, by hand {want:?}", targets.y[j]);
            for (i, (&got, want)) in targets.y[j].iter().zip(want).enumerate() {
                assert!((f64::from(got) - want).abs() < 1e-6, "{rule:?} net {j} sample {i}");
            }
            assert_eq!(targets.argmax[j][0], k);
            assert_eq!(targets.argmax[j][2], k);
        }
        // Done samples are exactly their reward.
        assert_eq!((targets.y[0][1], targets.y[1][3]), (2.0, 3.0));
    }
}

#[test]
fn fitted_q_reaches_the_chains_fixed_point() {
    let dev = nn::device();
    let cfg = QLearnerConfig {
        // At a constant rate Adam reaches the fixed point (within 1e-5 by 1,000 updates) and then
        // jitters about it by up to 1e-2, its steps of about lr·m/√v staying near lr as the
        // gradients vanish: where the 3,000th update landed depended on the build's rounding.
        // Decayed to 1% of it, the jitter dies out.
        optim: OptimConfig {
            grad_clip_norm: Some(1.0),
            schedule: Schedule::Cosine {
                warmup_steps: 0,
                total_steps: 3_000,
                final_fraction: 0.01,
            },
            ..OptimConfig::adam(3e-3)
        },
        polyak_tau: 0.05,
        ..small_config()
    };
    let mut learner = QLearner::new(&cfg, 3, 2, 5, &dev).unwrap();
    let batch = chain_batch();
    let mut last = None;
    for _ in 0..3_000 {
        last = Some(learner.update(&batch, &[1.0; 4]).unwrap());
    }
    let last = last.unwrap();
    let states = tensor_from(&batch.states, [4, 3], &dev);
    let latents = tensor_from(&batch.latents, [4, 2], &dev);
    for j in 0..2 {
        let q = to_vec(learner.online(j).forward(states.clone(), latents.clone()));
        println!("net {j}: Q = {q:?}, closed form {CHAIN_Q:?}");
        for (i, (&got, &want)) in q.iter().zip(&CHAIN_Q).enumerate() {
            assert!((f64::from(got) - want).abs() < 1e-3, "net {j}, c{i}: Q = {got}, want {want}");
        }
    }
    println!("last update: loss {:.2e} / {:.2e}", last.loss0, last.loss1);
    // Acting: from s0 the best latent is z_a (3.43 > 3.2), from s1 it is z_b (3 > 2).
    let (v, k) = learner.value(
        tensor_from(&[S0, S1].concat(), [2, 3], &dev),
        tensor_from(&[ZA, ZB].concat().repeat(2), [2, 2, 2], &dev),
    );
    println!("value {v:?}, argmax {k:?}");
    assert_eq!(k, [0, 1]);
    assert!(
        (f64::from(v[0]) - 3.43).abs() < 0.01 && (f64::from(v[1]) - 3.0).abs() < 0.01,
        "{v:?}"
    );
}

#[test]
fn max_min_and_reference_rules_differ_where_the_nets_disagree() {
    // One sample, two latents. Target net 0 likes z_1 (5 > 1), net 1 likes z_0 (4 > 2).
    let q0 = [1.0f32, 5.0];
    let q1 = [4.0f32, 2.0];
    let (r, g) = ([0.5f32], [0.9f32]);
    // max-min: min over nets = (1, 2), max at z_1: y = 0.5 + 0.9·2 = 2.3 for both nets.
    let maxmin = support_targets(TargetRule::MaxMin, [&q0, &q1], 2, &r, &g, &[false]);
    assert_eq!(maxmin.argmax, [vec![1], vec![1]]);
    assert!((maxmin.y[0][0] - 2.3).abs() < 1e-6 && maxmin.y[0] == maxmin.y[1]);
    // Reference: net 0 bootstraps where net 1 is best (z_0): min(1, 4) = 1, y0 = 1.4; net 1 where
    // net 0 is best (z_1): min(5, 2) = 2, y1 = 2.3.
    let reference = support_targets(TargetRule::Reference, [&q0, &q1], 2, &r, &g, &[false]);
    assert_eq!(reference.argmax, [vec![0], vec![1]]);
    assert!((reference.y[0][0] - 1.4).abs() < 1e-6, "{:?}", reference.y);
    assert!((reference.y[1][0] - 2.3).abs() < 1e-6, "{:?}", reference.y);
    // Done: the reward alone under both rules, even with a non-finite bootstrap.
    let inf = [f32::INFINITY, f32::INFINITY];
    for rule in [TargetRule::MaxMin, TargetRule::Reference] {
        assert_eq!(support_targets(rule, [&inf, &inf], 2, &r, &g, &[true]).y, [vec![0.5], vec![0.5]]);
    }
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 64,
        rng_seed: RngSeed::Fixed(0x5151),
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    /// The bootstrap latent is always one of the n given, and the best one under the rule.
    #[test]
    fn support_argmax_stays_inside_the_set(
        (b, n, q0, q1) in (1usize..6, 1usize..9).prop_flat_map(|(b, n)| {
            let q = prop::collection::vec(-100.0f32..100.0, b * n);
            (Just(b), Just(n), q.clone(), q)
        }),
        reference in any::<bool>(),
    ) {
        let rule = if reference { TargetRule::Reference } else { TargetRule::MaxMin };
        let t = support_targets(rule, [&q0, &q1], n, &vec![0.0; b], &vec![1.0; b], &vec![false; b]);
        for j in 0..2 {
            for i in 0..b {
                let k = t.argmax[j][i];
                prop_assert!(k < n);
                let min = |k: usize| q0[i * n + k].min(q1[i * n + k]);
                prop_assert_eq!(t.y[j][i], min(k));
                let scored: Vec<f32> = match rule {
                    TargetRule::MaxMin => (0..n).map(min).collect(),
                    TargetRule::Reference => (0..n).map(|k| [&q1, &q0][j][i * n + k]).collect(),
                };
                prop_assert!(scored.iter().all(|&v| v <= scored[k]));
            }
        }
    }

    /// The learner's acting value picks a latent of the set, and its value is that latent's
    /// min over both online nets, no worse than any other latent's.
    #[test]
    fn acting_value_picks_a_latent_of_the_set(b in 1usize..4, n in 1usize..7, seed in 0u64..1_000) {
        let dev = nn::device();
        let learner = QLearner::new(&small_config(), 3, 2, seed, &dev).unwrap();
        let mut rng = rng::seeded(seed);
        let states = uniform_values(&mut rng, b * 3);
        let support = uniform_values(&mut rng, b * n * 2);
        let (v, k) = learner.value(tensor_from(&states, [b, 3], &dev), tensor_from(&support, [b, n, 2], &dev));
        let repeated: Vec<f32> = (0..b * n).flat_map(|r| states[(r / n) * 3..(r / n + 1) * 3].to_vec()).collect();
        let each: Vec<Vec<f32>> = (0..2)
            .map(|j| to_vec(learner.online(j).forward(tensor_from(&repeated, [b * n, 3], &dev), tensor_from(&support, [b * n, 2], &dev))))
            .collect();
        for i in 0..b {
            prop_assert!(k[i] < n);
            let min = |k: usize| each[0][i * n + k].min(each[1][i * n + k]);
            prop_assert!((v[i] - min(k[i])).abs() < 1e-5);
            prop_assert!((0..n).all(|k| min(k) <= v[i] + 1e-5));
        }
    }
}

/// A batch of random transitions for update `step` (B = 6, S = 3, Z = 2, n = 4).
fn random_batch(step: u64) -> QBatch {
    let mut rng = rng::stream(77, step);
    let b = 6;
    QBatch {
        state_dim: 3,
        z_dim: 2,
        n_support: 4,
        states: uniform_values(&mut rng, b * 3),
        latents: uniform_values(&mut rng, b * 2),
        rewards: uniform_values(&mut rng, b),
        discounts: vec![0.9; b],
        dones: (0..b).map(|i| i % 3 == 0).collect(),
        next_states: uniform_values(&mut rng, b * 3),
        support: uniform_values(&mut rng, b * 4 * 2),
        start_support: Vec::new(),
    }
}

#[test]
fn weights_multiply_each_sample_and_a_zero_weight_gives_no_gradient() {
    let dev = nn::device();
    let cfg = small_config();
    let weights = [1.0f32, 0.5, 0.0, 1.0, 0.25, 2.0];
    let batch = random_batch(0);
    // The same batch with sample 2 replaced by anything else.
    let mut other = batch.clone();
    for x in other.states[6..9]
        .iter_mut()
        .chain(&mut other.latents[4..6])
        .chain(&mut other.next_states[6..9])
    {
        *x = 3.0 - *x;
    }
    other.rewards[2] = 40.0;
    other.dones[2] = false;

    let run = |batch: &QBatch, weights: &[f32]| {
        let mut learner = QLearner::new(&cfg, 3, 2, 21, &dev).unwrap();
        let update = learner.update(batch, weights).unwrap();
        let params: Vec<_> = (0..2).map(|j| named_params(learner.online(j))).collect();
        (update, params)
    };
    let (u, params) = run(&batch, &weights);
    let (u_other, params_other) = run(&other, &weights);

    // Per-sample weighting: the loss is mean_i w_i δ_i², not the reference's mean(w)·mean(δ²).
    for (loss, td) in [(u.loss0, &u.td0), (u.loss1, &u.td1)] {
        let per_sample = td.iter().zip(&weights).map(|(d, w)| f64::from(w * d * d)).sum::<f64>() / 6.0;
        let broadcast = weights.iter().map(|&w| f64::from(w)).sum::<f64>() / 6.0 * td.iter().map(|&d| f64::from(d * d)).sum::<f64>() / 6.0;
        println!("loss {loss:.6}: per-sample {per_sample:.6}, broadcast-bug {broadcast:.6}");
        assert!((loss - per_sample).abs() < 1e-5 * (1.0 + per_sample));
        assert!((loss - broadcast).abs() > 1e-3);
    }
    // Sample 2 changed its TD error but, at weight 0, not a single parameter.
    assert_ne!(u.td0[2], u_other.td0[2]);
    assert_eq!(params, params_other, "a zero-weight sample moved the weights");
    assert_eq!((u.grad_norm0, u.loss0), (u_other.grad_norm0, u_other.loss0));
    // With weight 1 the same change does move them (the comparison has power).
    let mut ones = weights;
    ones[2] = 1.0;
    assert_ne!(run(&batch, &ones).1, run(&other, &ones).1);
}

/// `random_batch` with support sets at its own states too.
fn conservative_batch(step: u64) -> QBatch {
    let mut rng = rng::stream(78, step);
    let batch = random_batch(step);
    QBatch {
        start_support: uniform_values(&mut rng, batch.len() * batch.n_support * batch.z_dim),
        ..batch
    }
}

/// The conservative term of net j on `batch`, mean_i w_i·(log Σ_k exp Q_j(s_i, ẑ_ik) − Q_j(s_i, z_i)),
/// computed pair by pair with `forward` (not the learner's `forward_support`) and summed in f64.
fn conservative_by_hand(learner: &QLearner, j: usize, batch: &QBatch, weights: &[f32]) -> f64 {
    let dev = nn::device();
    let (b, n, s, z) = (batch.len(), batch.n_support, batch.state_dim, batch.z_dim);
    let q = |states: Vec<f32>, latents: &[f32], rows: usize| -> Vec<f64> {
        let states = tensor_from(&states, [rows, s], &dev);
        let latents = tensor_from(latents, [rows, z], &dev);
        to_vec(learner.online(j).forward(states, latents))
            .into_iter()
            .map(f64::from)
            .collect()
    };
    let data = q(batch.states.clone(), &batch.latents, b);
    let repeated: Vec<f32> = batch.states.chunks(s).flat_map(|row| row.repeat(n)).collect();
    let proposals = q(repeated, &batch.start_support, b * n);
    (0..b)
        .map(|i| {
            let lse = proposals[i * n..(i + 1) * n].iter().map(|v| v.exp()).sum::<f64>().ln();
            f64::from(weights[i]) * (lse - data[i])
        })
        .sum::<f64>()
        / b as f64
}

#[test]
fn conservative_loss_adds_alpha_times_the_logsumexp_gap() {
    let dev = nn::device();
    let alpha = 0.7;
    let cfg = QLearnerConfig {
        conservative: alpha,
        ..small_config()
    };
    let weights = [1.0f32, 0.5, 0.0, 1.0, 0.25, 2.0];
    let batch = conservative_batch(0);
    let mut learner = QLearner::new(&cfg, 3, 2, 21, &dev).unwrap();
    let by_hand: Vec<f64> = (0..2).map(|j| conservative_by_hand(&learner, j, &batch, &weights)).collect();
    let update = learner.update(&batch, &weights).unwrap();
    // The TD part alone is what the same learner without the term reports.
    let mut plain = QLearner::new(&small_config(), 3, 2, 21, &dev).unwrap();
    let td_only = plain
        .update(
            &QBatch {
                start_support: Vec::new(),
                ..batch.clone()
            },
            &weights,
        )
        .unwrap();
    assert_eq!(update.td0, td_only.td0, "the term changed the TD errors");
    for (j, (loss, td_loss)) in [(update.loss0, td_only.loss0), (update.loss1, td_only.loss1)]
        .into_iter()
        .enumerate()
    {
        let want = td_loss + alpha * by_hand[j];
        println!("net {j}: loss {loss:.6}, TD {td_loss:.6} + α·{:.6} = {want:.6}", by_hand[j]);
        assert!((loss - want).abs() < 1e-5 * (1.0 + want.abs()), "net {j}");
    }
    let mean = (by_hand[0] + by_hand[1]) / 2.0;
    assert!((update.conservative - mean).abs() < 1e-5 * (1.0 + mean.abs()));
    assert_eq!(td_only.conservative, 0.0);
    // log Σ exp over n = 4 proposals is at least their max, so the term is no smaller than the
    // gap to the best proposal: with random nets it is positive here.
    assert!(mean > 0.0);
}

#[test]
fn conservative_training_lowers_the_proposals_against_the_data_latent() {
    let dev = nn::device();
    let gap_after = |alpha: f64| {
        let cfg = QLearnerConfig {
            conservative: alpha,
            ..small_config()
        };
        let mut learner = QLearner::new(&cfg, 3, 2, 5, &dev).unwrap();
        let batch = conservative_batch(3);
        let ones = vec![1.0f32; batch.len()];
        for _ in 0..60 {
            learner.update(&batch, &ones).unwrap();
        }
        (0..2).map(|j| conservative_by_hand(&learner, j, &batch, &ones)).sum::<f64>() / 2.0
    };
    let (off, on) = (gap_after(0.0), gap_after(5.0));
    println!("log Σ exp Q(s, ẑ) − Q(s, z) after 60 updates: {off:.3} without the term, {on:.3} with α = 5");
    assert!(on < off - 0.5, "{on} against {off}");
}

#[test]
fn conservative_learner_refuses_a_batch_without_start_sets() {
    let dev = nn::device();
    let cfg = QLearnerConfig {
        conservative: 1.0,
        ..small_config()
    };
    let mut learner = QLearner::new(&cfg, 3, 2, 21, &dev).unwrap();
    let message = config_message(learner.update(&random_batch(0), &[1.0; 6]));
    assert!(message.contains("start_support"), "{message}");
    let mut short = conservative_batch(0);
    short.start_support.pop();
    let message = config_message(learner.update(&short, &[1.0; 6]));
    assert!(message.contains("`start_support`"), "{message}");
    assert_eq!(learner.updates(), 0);
}

#[test]
fn save_load_continue_equals_uninterrupted_updates() {
    let dev = nn::device();
    for rule in [TargetRule::MaxMin, TargetRule::Reference] {
        let cfg = QLearnerConfig {
            target_rule: rule,
            ..small_config()
        };
        let weights = [1.0, 0.8, 0.6, 0.4, 0.2, 1.0];
        let mut straight = QLearner::new(&cfg, 3, 2, 3, &dev).unwrap();
        let mut resumed = QLearner::new(&cfg, 3, 2, 3, &dev).unwrap();
        let dir = tempfile::tempdir().unwrap();
        for step in 0..3 {
            straight.update(&random_batch(step), &weights).unwrap();
            resumed.update(&random_batch(step), &weights).unwrap();
        }
        resumed.save(dir.path()).unwrap();
        drop(resumed);
        let mut resumed = QLearner::load(&cfg, dir.path(), &dev).unwrap();
        assert_eq!(resumed.updates(), 3);
        for step in 3..6 {
            let a = straight.update(&random_batch(step), &weights).unwrap();
            let b = resumed.update(&random_batch(step), &weights).unwrap();
            assert_eq!(a, b, "{rule:?}: update {step} differs after resume");
        }
        for j in 0..2 {
            assert_eq!(named_params(straight.online(j)), named_params(resumed.online(j)), "online {j}");
            assert_eq!(named_params(straight.target(j)), named_params(resumed.target(j)), "target {j}");
        }
        assert_eq!(resumed.updates(), 6);
    }
    // Loading into another architecture names the mismatch.
    let dir = tempfile::tempdir().unwrap();
    QLearner::new(&small_config(), 3, 2, 0, &dev).unwrap().save(dir.path()).unwrap();
    let wide = QLearnerConfig {
        net: QNetConfig {
            arch: QArch::Mlp { hidden: 64, layers: 3 },
        },
        ..small_config()
    };
    assert!(config_message(QLearner::load(&wide, dir.path(), &dev)).contains("shape"));
}

#[test]
fn malformed_batches_and_diverged_values_are_refused_before_any_change() {
    let dev = nn::device();
    let mut learner = QLearner::new(&small_config(), 3, 2, 1, &dev).unwrap();
    let before = named_params(learner.online(0));
    let mut short = random_batch(0);
    short.support.pop();
    assert!(config_message(learner.update(&short, &[1.0; 6])).contains("`support`"));
    assert!(config_message(learner.update(&random_batch(0), &[1.0; 5])).contains("importance weights"));
    assert!(config_message(learner.update(&random_batch(0), &[-1.0; 6])).contains("importance weights"));
    let mut nan = random_batch(0);
    nan.rewards[1] = f32::NAN;
    let err = learner.update(&nan, &[1.0; 6]).unwrap_err();
    assert!(matches!(err, Error::Training { .. }), "{err}");
    assert_eq!(learner.updates(), 0);
    assert_eq!(named_params(learner.online(0)), before);
}
