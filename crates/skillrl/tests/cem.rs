//! The CEM planner and codebook snapping: convergence on a quadratic and out of a bad start on a
//! bimodal cost, batch independence, the projection hook, warm starts, snapping, and exhaustive
//! enumeration of code sequences.

use std::collections::HashSet;

use skillrl::plan::{Cem, CemConfig, Codebook, code_sequences};
use skillrl::rng;

/// Σ_j (x_j − target_j)², problem p aiming at `targets[p]` (all targets one plan long).
fn quadratic(targets: &[Vec<f32>]) -> impl FnMut(&[f32], &mut [f32]) + '_ {
    move |candidates, costs| {
        let len = targets[0].len();
        let per_problem = candidates.len() / targets.len();
        for (i, (x, c)) in candidates.chunks(len).zip(costs.iter_mut()).enumerate() {
            let t = &targets[i * len / per_problem];
            *c = x.iter().zip(t).map(|(a, b)| (a - b).powi(2)).sum();
        }
    }
}

fn planner(cfg: CemConfig, dim: usize, seeds: &[u64]) -> Cem {
    let mut cem = Cem::new(cfg, dim).unwrap();
    cem.reset(seeds.iter().map(|&s| rng::stream(s, 1)).collect());
    cem
}

/// The largest coordinate error.
fn error(x: &[f32], target: &[f32]) -> f32 {
    x.iter().zip(target).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max)
}

#[test]
fn finds_the_minimum_of_a_shifted_quadratic() {
    // 3 steps × 2 dims, up to 2 σ_0 from the start at 0 (cost 11.6 there).
    let target = vec![1.5, -2.0, 0.5, 2.0, -1.0, 0.25];
    for seed in 0..5 {
        let mut cem = planner(
            CemConfig {
                depth: 3,
                ..CemConfig::default()
            },
            2,
            &[seed],
        );
        let plan = cem.plan(quadratic(std::slice::from_ref(&target)));
        // With the thesis' 10 iterations the search Gaussian contracts from σ = 1 to 0.14–0.20
        // (observed; asserted < 0.25), and CEM cannot place its best sample much more finely than
        // its σ: a coordinate whose σ shrank early lags by 1–2 σ (observed worst: 0.31, seed 3).
        // So the error bound is 2 σ at the largest σ allowed, 0.5, against 2.0 at the start.
        let sigma = plan.std.iter().copied().fold(0.0f32, f32::max);
        assert!(sigma < 0.25, "seed {seed}: σ only contracted to {sigma}");
        assert!(error(&plan.best, &target) < 0.5, "seed {seed}: best {:?}", plan.best);
        assert!(error(&plan.mean, &target) < 0.5, "seed {seed}: mean {:?}", plan.mean);
        assert!(plan.best_cost[0] < 0.3, "seed {seed}: best cost {}", plan.best_cost[0]);
        let recomputed: f32 = plan.best.iter().zip(&target).map(|(a, b)| (a - b).powi(2)).sum();
        assert_eq!(recomputed, plan.best_cost[0], "the reported cost is the best plan's");
    }
}

#[test]
fn escapes_a_bad_start_to_the_better_mode() {
    // min(‖x − a‖², ‖x − b‖² + 2) over 2 steps × 2 dims: both modes 3 σ_0 from the start at 0,
    // where the cost is 9; `a` (cost 0) beats `b` (cost 2).
    let a = [3.0f32, 0.0, 0.0, 0.0];
    let b = [-3.0f32, 0.0, 0.0, 0.0];
    let cost = |candidates: &[f32], costs: &mut [f32]| {
        for (x, c) in candidates.chunks(4).zip(costs.iter_mut()) {
            let d = |m: &[f32; 4]| x.iter().zip(m).map(|(u, v)| (u - v).powi(2)).sum::<f32>();
            *c = d(&a).min(d(&b) + 2.0);
        }
    };
    // Over seeds 0..50 every final mean was within 0.5 of `a` and every best within 0.18. (From
    // 4 σ_0 with a margin of 0.5, CEM ends in `b` for a third of the seeds: it is a local method,
    // and this test pins down how far its first, wide iterations reach.)
    for seed in 0..20 {
        let mut cem = planner(
            CemConfig {
                depth: 2,
                ..CemConfig::default()
            },
            2,
            &[seed],
        );
        let plan = cem.plan(cost);
        assert!(error(&plan.best, &a) < 0.3, "seed {seed}: best {:?}", plan.best);
        assert!(error(&plan.mean, &a) < 0.5, "seed {seed}: mean {:?}", plan.mean);
    }
}

#[test]
fn problems_planned_together_match_each_planned_alone() {
    let targets = vec![vec![1.0, -1.0, 0.5, 0.0], vec![-2.0, 0.3, 1.2, 0.7], vec![0.0, 0.0, -1.5, 2.0]];
    let seeds = [3, 4, 5];
    let cfg = CemConfig {
        depth: 2,
        population: 30,
        ..CemConfig::default()
    };
    let together = planner(cfg.clone(), 2, &seeds).plan(quadratic(&targets));
    for p in 0..3 {
        let alone = planner(cfg.clone(), 2, &seeds[p..=p]).plan(quadratic(&targets[p..=p]));
        // Bit-identical: problem p's draws come from its own stream and its refit sees only its costs.
        assert_eq!(together.best_of(p), alone.best_of(0), "problem {p}");
        assert_eq!(together.best_cost[p], alone.best_cost[0], "problem {p}");
        assert_eq!(&together.mean[4 * p..4 * p + 4], &alone.mean[..], "problem {p}");
    }
}

#[test]
fn the_projection_is_applied_before_costing_and_refitting() {
    let book = Codebook::new(vec![0.0, 0.0, 1.0, 0.0, 0.0, 1.0, -1.0, -1.0], 2).unwrap();
    let codes: Vec<&[f32]> = (0..4).map(|i| book.vector(i)).collect();
    let mut cem = planner(
        CemConfig {
            depth: 3,
            population: 20,
            ..CemConfig::default()
        },
        2,
        &[1, 2],
    );
    let target = [1.0f32, 0.0, 0.0, 1.0, -1.0, -1.0];
    let mut calls = 0;
    let plan = cem.plan_projected(
        |candidates, costs| {
            calls += 1;
            assert_eq!(
                (candidates.len(), costs.len()),
                (2 * 20 * 3 * 2, 2 * 20),
                "one call for all problems"
            );
            assert!(
                candidates.chunks(2).all(|slot| codes.contains(&slot)),
                "a candidate was costed unsnapped"
            );
            for (x, c) in candidates.chunks(6).zip(costs.iter_mut()) {
                *c = x.iter().zip(&target).map(|(a, b)| (a - b).powi(2)).sum();
            }
        },
        |candidates| {
            book.snap(candidates);
        },
    );
    assert_eq!(calls, 10, "one cost call per iteration");
    assert!(plan.best.chunks(2).all(|slot| codes.contains(&slot)));
    assert_eq!(plan.best_cost, vec![0.0, 0.0], "both problems find the code sequence 1, 2, 3");
    assert_eq!(plan.best_of(0), target);
    // The refit saw snapped candidates: once the elites all agree, the mean is that code sequence.
    assert_eq!(plan.mean[..6], target);
}

#[test]
fn a_warm_start_shifts_the_previous_plan_by_one_step() {
    // σ_0 tiny and one iteration, so the candidates show the initial mean.
    let cfg = CemConfig {
        depth: 3,
        population: 4,
        iterations: 1,
        init_std: 1e-6,
        warm_start: true,
        ..CemConfig::default()
    };
    let zero_cost = |_: &[f32], costs: &mut [f32]| costs.fill(0.0);
    let mut cem = planner(cfg.clone(), 2, &[9]);
    // The first plan is forced to 1..6 by the projection.
    let first = cem.plan_projected(zero_cost, |x| {
        x.chunks_mut(6).for_each(|p| p.copy_from_slice(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]))
    });
    assert_eq!(first.best, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    let expect_start = |mean: [f32; 6]| {
        move |candidates: &[f32], costs: &mut [f32]| {
            assert!(
                candidates.chunks(6).all(|c| error(c, &mean) < 1e-4),
                "candidates {candidates:?}, expected near {mean:?}"
            );
            costs.fill(0.0);
        }
    };
    cem.plan(expect_start([3.0, 4.0, 5.0, 6.0, 0.0, 0.0]));
    // A reset forgets the previous plans; without warm starts every plan starts at 0.
    cem.reset(vec![rng::seeded(9)]);
    cem.plan(expect_start([0.0; 6]));
    let mut cold = planner(CemConfig { warm_start: false, ..cfg }, 2, &[9]);
    cold.plan_projected(zero_cost, |x| x.fill(7.0));
    cold.plan(expect_start([0.0; 6]));
}

#[test]
fn invalid_settings_name_the_field() {
    let bad = |cfg: CemConfig, field: &str| {
        let msg = Cem::new(cfg, 2).unwrap_err().to_string();
        assert!(msg.contains(field), "{msg}");
    };
    bad(
        CemConfig {
            population: 0,
            ..CemConfig::default()
        },
        "population",
    );
    bad(
        CemConfig {
            population: 3,
            ..CemConfig::default()
        },
        "elite_fraction",
    );
    bad(
        CemConfig {
            elite_fraction: 1.5,
            ..CemConfig::default()
        },
        "elite_fraction",
    );
    bad(
        CemConfig {
            init_std: 0.0,
            ..CemConfig::default()
        },
        "init_std",
    );
    bad(
        CemConfig {
            min_std: f64::NAN,
            ..CemConfig::default()
        },
        "min_std",
    );
    assert!(Cem::new(CemConfig::default(), 0).is_err());
    assert_eq!(
        CemConfig {
            elite_fraction: 0.29,
            ..CemConfig::default()
        }
        .elites(),
        29
    );
}

#[test]
fn snapping_returns_the_nearest_codebook_vectors() {
    let book = Codebook::new(vec![0.0, 0.0, 0.0, 1.0, 0.5, 0.5, -0.7, 0.2, 0.3, -0.9, 0.0, 0.0], 3).unwrap();
    assert_eq!((book.codes(), book.dim()), (4, 3));
    let mut r = rng::seeded(4);
    let original: Vec<f32> = (0..3 * 50)
        .map(|_| rand_distr::Distribution::sample(&rand_distr::StandardNormal, &mut r))
        .collect();
    let mut plan = original.clone();
    let indices = book.snap(&mut plan);
    assert_eq!(indices.len(), 50);
    let sq = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f32>();
    for ((slot, before), &i) in plan.chunks(3).zip(original.chunks(3)).zip(&indices) {
        assert_eq!(slot, book.vector(i), "a snapped slot is its code's vector");
        assert!(
            (0..4).all(|j| sq(before, book.vector(i)) <= sq(before, book.vector(j))),
            "code {i} is not the nearest"
        );
    }
    // On codebook vectors snapping is the identity, and recovers the indices.
    let codes = [3, 0, 2, 2, 1];
    let mut exact = book.gather(&codes);
    let copy = exact.clone();
    assert_eq!(book.snap(&mut exact), codes);
    assert_eq!(exact, copy);
    assert!(Codebook::new(vec![1.0, 2.0, 3.0], 2).is_err());
    assert!(Codebook::new(vec![1.0, f32::NAN], 2).is_err());
}

#[test]
fn exhaustive_enumeration_yields_every_code_sequence_once() {
    let sequences = code_sequences(3, 4, 100).unwrap();
    assert_eq!(sequences.len(), 81);
    let all: Vec<Vec<usize>> = sequences.collect();
    assert_eq!(all.len(), 81);
    assert_eq!(all.iter().collect::<HashSet<_>>().len(), 81, "sequences repeat");
    assert!(all.iter().all(|s| s.len() == 4 && s.iter().all(|&i| i < 3)));
    assert!(all.windows(2).all(|w| w[0] < w[1]), "not in lexicographic order");
    assert_eq!((all[0].clone(), all[80].clone()), (vec![0; 4], vec![2; 4]));
    assert_eq!(code_sequences(1, 5, 1).unwrap().collect::<Vec<_>>(), vec![vec![0; 5]]);
    // 3^4 = 81 is over a limit of 80; 16^20 overflows usize's count but is refused, not wrapped.
    assert!(code_sequences(3, 4, 80).is_err());
    assert!(code_sequences(16, 20, usize::MAX).is_err());
    assert!(code_sequences(0, 2, 10).is_err());
}
