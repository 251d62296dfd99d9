//! H-step windows over a dataset: boundaries, reward sums, goals, the episode split and gather.
//!
//! The synthetic datasets encode the row index in every array. Observation t is [t, t+0.5, −t],
//! action t is [10t, 10t+1] and `infos/goal` t is [1000+t, 2000+t]. A test can therefore read off
//! exactly which rows a chunk covers.

use std::collections::BTreeMap;
use std::path::Path;

use proptest::prelude::*;
use skillrl::Error;
use skillrl::data::{ChunkBatch, ChunkSpec, Chunks, Dataset, DatasetParts, GoalSource, HindsightGoal, Matrix};

/// How an episode ends.
#[derive(Debug, Clone, Copy, PartialEq)]
enum End {
    Terminal,
    Timeout,
    /// No flag (only meaningful for the last episode; elsewhere it becomes a timeout).
    Open,
}

fn step_reward(t: usize) -> f32 {
    ((t * 7) % 5) as f32 - 1.5
}

/// A dataset of episodes of the given lengths and ends.
fn dataset_with(episodes: &[(usize, End)], rewards: Option<&[f32]>, with_goal: bool) -> Dataset {
    let rows: usize = episodes.iter().map(|e| e.0).sum();
    let (mut terminals, mut timeouts) = (vec![false; rows], vec![false; rows]);
    let mut end = 0;
    for (k, &(len, how)) in episodes.iter().enumerate() {
        end += len;
        match how {
            End::Terminal => terminals[end - 1] = true,
            End::Open if k + 1 == episodes.len() => {}
            _ => timeouts[end - 1] = true,
        }
    }
    let obs = (0..rows).flat_map(|t| [t as f32, t as f32 + 0.5, -(t as f32)]).collect();
    let act = (0..rows).flat_map(|t| [10.0 * t as f32, 10.0 * t as f32 + 1.0]).collect();
    let mut infos = BTreeMap::new();
    if with_goal {
        let g = (0..rows).flat_map(|t| [1000.0 + t as f32, 2000.0 + t as f32]).collect();
        infos.insert("goal".to_string(), Matrix::new(2, g));
    }
    let parts = DatasetParts {
        observations: Some(Matrix::new(3, obs)),
        actions: Some(Matrix::new(2, act)),
        rewards: rewards.map_or_else(|| (0..rows).map(step_reward).collect(), <[f32]>::to_vec),
        terminals,
        timeouts,
        infos,
        ..Default::default()
    };
    let d = Dataset::new(parts, Path::new("<test>")).unwrap();
    assert_eq!(d.episodes().len(), episodes.len());
    d
}

fn dataset(episodes: &[(usize, End)]) -> Dataset {
    dataset_with(episodes, None, true)
}

/// The dataset row a state slice came from (checking the encoding).
fn row_of(state: &[f32]) -> usize {
    let t = state[0];
    assert_eq!((state[1], state[2]), (t + 0.5, -t), "not an observation row: {state:?}");
    t as usize
}

fn config_message(e: Error) -> String {
    assert!(matches!(e, Error::Config { .. }), "expected a config error, got {e:?}");
    e.to_string()
}

fn end_strategy() -> impl Strategy<Value = End> {
    prop_oneof![Just(End::Terminal), Just(End::Timeout), Just(End::Open)]
}

proptest! {
    #[test]
    fn windows_stay_inside_episodes(
        episodes in prop::collection::vec((1usize..40, end_strategy()), 1..6),
        h in 1usize..12,
        stride in 1usize..6,
        terminal_windows in any::<bool>(),
    ) {
        let d = dataset(&episodes);
        let spec = ChunkSpec { stride, terminal_windows, gamma: 0.9, ..ChunkSpec::new(h) };
        let expected: Vec<(usize, usize)> = d
            .episodes()
            .iter()
            .map(|ep| {
                let l = ep.len();
                let regular = if l > h { (l - 1 - h) / stride + 1 } else { 0 };
                let terminal = usize::from(terminal_windows && d.terminals()[ep.end - 1] && l >= h);
                (regular, terminal)
            })
            .collect();
        let total: usize = expected.iter().map(|(r, t)| r + t).sum();
        let c = match Chunks::new(&d, &spec) {
            Err(e) => {
                prop_assert_eq!(total, 0);
                let msg = config_message(e);
                prop_assert!(msg.contains("shorter"), "{}", msg);
                return Ok(());
            }
            Ok(c) => c,
        };
        prop_assert_eq!(c.len(), total);
        let mut previous = None;
        for (k, ep) in d.episodes().iter().enumerate() {
            let range = c.episode_chunks(k);
            let (regular, terminal) = expected[k];
            prop_assert_eq!(range.len(), regular + terminal);
            for (j, i) in range.enumerate() {
                prop_assert_eq!(c.episode(i), k);
                let t = c.start(i);
                prop_assert!(previous.is_none_or(|p| p < t), "starts ascend");
                previous = Some(t);
                let states: Vec<usize> = c.states(i).map(row_of).collect();
                prop_assert_eq!(states.len(), h + 1);
                prop_assert_eq!(row_of(c.first_state(i)), t);
                prop_assert_eq!(row_of(c.outcome_state(i)), states[h]);
                for (step, &row) in states.iter().enumerate() {
                    prop_assert_eq!(row_of(c.state(i, step)), row);
                    if step < h {
                        prop_assert_eq!(row, t + step);
                        prop_assert_eq!(c.action(i, step), &[10.0 * row as f32, 10.0 * row as f32 + 1.0][..]);
                    }
                }
                prop_assert!(ep.contains(&t) && ep.contains(&(t + h - 1)), "actions inside the episode");
                prop_assert!(states.iter().all(|r| ep.contains(r)), "states inside the episode");
                if j < regular {
                    prop_assert!(!c.done(i));
                    prop_assert_eq!(t, ep.start + j * stride);
                    prop_assert_eq!(states[h], t + h);
                } else {
                    prop_assert!(c.done(i));
                    prop_assert!(d.terminals()[ep.end - 1]);
                    prop_assert_eq!(t + h, ep.end, "the done window's last action is the terminal row");
                    prop_assert_eq!(states[h], ep.end - 1, "placeholder outcome repeats the terminal row");
                }
                let r: f64 = (0..h).map(|k| 0.9f64.powi(k as i32) * f64::from(step_reward(t + k))).sum();
                prop_assert!((f64::from(c.reward(i)) - r).abs() < 1e-4, "reward {} vs {}", c.reward(i), r);
                prop_assert_eq!(c.step_rewards(i), &d.rewards()[t..t + h]);
            }
        }
    }

    #[test]
    fn hindsight_goals_come_from_later_in_the_episode(
        episodes in prop::collection::vec((1usize..30, end_strategy()), 1..5),
        h in 1usize..6,
        seed in any::<u64>(),
    ) {
        let d = dataset(&episodes);
        let spec = ChunkSpec { goal: GoalSource::Hindsight(HindsightGoal::Future), seed, ..ChunkSpec::new(h) };
        let Ok(c) = Chunks::new(&d, &spec) else { return Ok(()) };
        let again = Chunks::new(&d, &spec).unwrap();
        prop_assert_eq!(c.goal_dim(), 2);
        for i in 0..c.len() {
            let ep = &d.episodes()[c.episode(i)];
            let g = c.goal(i).unwrap();
            prop_assert_eq!(g.len(), 2);
            let r = g[0] as usize;
            prop_assert_eq!(g, &d.observations().row(r)[..2]);
            prop_assert!(ep.contains(&r));
            prop_assert!(r >= (c.start(i) + h).min(ep.end - 1), "goal row {} before s_(t+H)", r);
            prop_assert_eq!(again.goal(i), Some(g), "deterministic in the seed");
        }
    }
}

#[test]
fn reward_sum_by_hand() {
    // One episode of 6 rows ending in a terminal, rewards 1..=6, γ = 0.9, H = 3.
    let rewards = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
    let d = dataset_with(&[(6, End::Terminal)], Some(&rewards), false);
    let spec = ChunkSpec {
        gamma: 0.9,
        ..ChunkSpec::new(3)
    };
    let c = Chunks::new(&d, &spec).unwrap();
    // Windows of 4 states start at 0, 1, 2; the done window ends on the terminal row 5.
    assert_eq!((0..c.len()).map(|i| c.start(i)).collect::<Vec<_>>(), [0, 1, 2, 3]);
    assert_eq!((0..c.len()).map(|i| c.done(i)).collect::<Vec<_>>(), [false, false, false, true]);
    let by_hand = [
        1.0 + 0.9 * 2.0 + 0.81 * 3.0, // 5.23
        2.0 + 0.9 * 3.0 + 0.81 * 4.0, // 7.94
        3.0 + 0.9 * 4.0 + 0.81 * 5.0, // 10.65
        4.0 + 0.9 * 5.0 + 0.81 * 6.0, // 13.36
    ];
    for (i, want) in by_hand.into_iter().enumerate() {
        assert!((c.reward(i) - want).abs() < 1e-5, "chunk {i}: {} vs {want}", c.reward(i));
    }
    assert!((c.discount() - 0.729).abs() < 1e-12);
    // The last regular window ends on the terminal row's state and still bootstraps.
    assert_eq!(row_of(c.outcome_state(2)), 5);
    // Without terminal windows the terminal transition is dropped.
    let c = Chunks::new(
        &d,
        &ChunkSpec {
            terminal_windows: false,
            ..spec
        },
    )
    .unwrap();
    assert_eq!(c.len(), 3);
    assert!((0..3).all(|i| !c.done(i)));
}

#[test]
fn timeouts_never_make_done_windows() {
    let d = dataset(&[(10, End::Timeout), (10, End::Timeout), (7, End::Open)]);
    let c = Chunks::new(&d, &ChunkSpec::new(4)).unwrap();
    assert_eq!(c.len(), 6 + 6 + 3);
    assert!((0..c.len()).all(|i| !c.done(i)));
}

#[test]
fn infos_goal_is_the_goal_at_the_first_row() {
    let d = dataset(&[(12, End::Timeout), (9, End::Terminal)]);
    let c = Chunks::new(
        &d,
        &ChunkSpec {
            goal: GoalSource::Infos,
            ..ChunkSpec::new(3)
        },
    )
    .unwrap();
    assert_eq!(c.goal_dim(), 2);
    for i in 0..c.len() {
        let t = c.start(i) as f32;
        assert_eq!(c.goal(i), Some(&[1000.0 + t, 2000.0 + t][..]));
    }
    let none = Chunks::new(&d, &ChunkSpec::new(3)).unwrap();
    assert_eq!((none.goal_dim(), none.goal(0)), (0, None));
}

#[test]
fn final_hindsight_goal_is_the_episode_end_and_seeds_matter_for_future() {
    let d = dataset(&[(40, End::Timeout), (30, End::Terminal), (25, End::Open)]);
    let spec = ChunkSpec {
        goal: GoalSource::Hindsight(HindsightGoal::Final),
        goal_dims: 3,
        ..ChunkSpec::new(5)
    };
    let c = Chunks::new(&d, &spec).unwrap();
    assert_eq!(c.goal_dim(), 3);
    for i in 0..c.len() {
        let last = d.episodes()[c.episode(i)].end - 1;
        assert_eq!(c.goal(i).unwrap(), d.observations().row(last));
    }
    let future = |seed| {
        let spec = ChunkSpec {
            goal: GoalSource::Hindsight(HindsightGoal::Future),
            seed,
            ..ChunkSpec::new(5)
        };
        let c = Chunks::new(&d, &spec).unwrap();
        (0..c.len()).map(|i| c.goal(i).unwrap()[0]).collect::<Vec<_>>()
    };
    assert_eq!(future(1), future(1));
    assert_ne!(future(1), future(2));
}

#[test]
fn split_keeps_episodes_whole() {
    // 60 episodes of 20..=79 rows, like maze2d's timeout segments in miniature.
    let episodes: Vec<(usize, End)> = (0..60).map(|k| (20 + (k * 37) % 60, End::Timeout)).collect();
    let d = dataset(&episodes);
    let c = Chunks::new(&d, &ChunkSpec::new(10)).unwrap();
    for seed in 0..5 {
        let (train, val) = c.split(0.2, seed).unwrap();
        let mut side = vec![None; c.len()];
        for (i, s) in train.iter().map(|&i| (i, 0)).chain(val.iter().map(|&i| (i, 1))) {
            assert!(side[i].is_none(), "chunk {i} on both sides");
            side[i] = Some(s);
        }
        assert!(side.iter().all(Option::is_some), "the split covers every chunk");
        for k in 0..d.episodes().len() {
            let sides: Vec<_> = c.episode_chunks(k).map(|i| side[i]).collect();
            assert!(sides.windows(2).all(|w| w[0] == w[1]), "episode {k} on both sides");
        }
        let fraction = val.len() as f64 / c.len() as f64;
        assert!((fraction - 0.2).abs() < 0.03, "validation fraction {fraction}");
        assert!(train.windows(2).all(|w| w[0] < w[1]) && val.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(
            c.split(0.2, seed).unwrap(),
            (train.clone(), val.clone()),
            "deterministic in the seed"
        );
        let (train_eps, val_eps) = c.split_episodes(0.2, seed).unwrap();
        assert_eq!(train_eps.len() + val_eps.len(), 60);
        assert!(val_eps.iter().all(|&k| c.episode_chunks(k).all(|i| val.binary_search(&i).is_ok())));
    }
    assert_ne!(c.split(0.2, 0).unwrap(), c.split(0.2, 1).unwrap());
    let (train, val) = c.split(0.0, 0).unwrap();
    assert_eq!((train.len(), val.len()), (c.len(), 0));
}

#[test]
fn split_puts_an_episode_on_each_side() {
    // Episode 1 is too short for a chunk and takes no part.
    let d = dataset(&[(30, End::Timeout), (3, End::Timeout), (8, End::Timeout)]);
    let c = Chunks::new(&d, &ChunkSpec::new(4)).unwrap();
    for f in [0.01, 0.5, 0.99] {
        let (train, val) = c.split_episodes(f, 3).unwrap();
        assert_eq!((train.len(), val.len()), (1, 1), "fraction {f}");
        let mut all = [train, val].concat();
        all.sort();
        assert_eq!(all, [0, 2]);
    }
    let one = dataset(&[(30, End::Timeout)]);
    let c = Chunks::new(&one, &ChunkSpec::new(4)).unwrap();
    assert_eq!(c.split_episodes(0.5, 0).unwrap(), (vec![0], vec![]));
    for bad in [-0.1, 1.0, f64::NAN] {
        assert!(config_message(c.split(bad, 0).unwrap_err()).contains("validation fraction"));
    }
}

#[test]
fn gather_copies_the_right_rows() {
    let d = dataset(&[(10, End::Timeout), (6, End::Terminal)]);
    let spec = ChunkSpec {
        goal: GoalSource::Infos,
        gamma: 0.5,
        ..ChunkSpec::new(3)
    };
    let c = Chunks::new(&d, &spec).unwrap();
    let done = c.len() - 1;
    assert!(c.done(done) && c.start(done) == 13);
    let idx = [2, 0, done, 2];
    let mut batch = ChunkBatch::default();
    c.gather(&idx, &mut batch);
    assert_eq!(
        (batch.size, batch.horizon, batch.obs_dim, batch.act_dim, batch.goal_dim),
        (4, 3, 3, 2, 2)
    );
    assert_eq!(batch.states.len(), 4 * 4 * 3);
    assert_eq!(batch.actions.len(), 4 * 3 * 2);
    let state_rows: Vec<usize> = batch.states.chunks(3).map(row_of).collect();
    assert_eq!(state_rows, [2, 3, 4, 5, 0, 1, 2, 3, 13, 14, 15, 15, 2, 3, 4, 5]);
    let action_rows: Vec<usize> = batch.actions.chunks(2).map(|a| (a[0] / 10.0) as usize).collect();
    assert_eq!(action_rows, [2, 3, 4, 0, 1, 2, 13, 14, 15, 2, 3, 4]);
    assert_eq!(batch.rewards, idx.map(|i| c.reward(i)));
    assert_eq!(batch.dones, [0.0, 0.0, 1.0, 0.0]);
    assert_eq!(batch.goals, [1002.0, 2002.0, 1000.0, 2000.0, 1013.0, 2013.0, 1002.0, 2002.0]);
    for (b, &i) in idx.iter().enumerate() {
        assert_eq!(&batch.actions[b * 6..(b + 1) * 6], c.actions(i));
        for k in 0..=3 {
            assert_eq!(&batch.states[(b * 4 + k) * 3..(b * 4 + k + 1) * 3], c.state(i, k));
        }
    }
    // A refill reuses the buffers.
    let ptr = batch.states.as_ptr();
    c.gather(&[1], &mut batch);
    assert_eq!(batch.states.as_ptr(), ptr);
    assert_eq!((batch.size, batch.states.len(), batch.rewards.len()), (1, 12, 1));
    assert_eq!(batch.states.chunks(3).map(row_of).collect::<Vec<_>>(), [1, 2, 3, 4]);
}

#[test]
fn bad_parameters_are_config_errors() {
    let d = dataset(&[(20, End::Timeout)]);
    let err = |spec: ChunkSpec| config_message(Chunks::new(&d, &spec).unwrap_err());
    assert!(err(ChunkSpec::new(0)).contains("horizon"));
    assert!(
        err(ChunkSpec {
            stride: 0,
            ..ChunkSpec::new(3)
        })
        .contains("stride")
    );
    for gamma in [0.0, -0.5, 1.5, f64::NAN] {
        assert!(
            err(ChunkSpec {
                gamma,
                ..ChunkSpec::new(3)
            })
            .contains("gamma"),
            "gamma {gamma}"
        );
    }
    assert!(
        ChunkSpec {
            gamma: 1.0,
            ..ChunkSpec::new(3)
        }
        .validate()
        .is_ok()
    );
    let hindsight = GoalSource::Hindsight(HindsightGoal::Future);
    assert!(
        err(ChunkSpec {
            goal: hindsight,
            goal_dims: 0,
            ..ChunkSpec::new(3)
        })
        .contains("goal_dims")
    );
    assert!(
        err(ChunkSpec {
            goal: hindsight,
            goal_dims: 4,
            ..ChunkSpec::new(3)
        })
        .contains("goal_dims")
    );
}

#[test]
fn infos_goal_missing_suggests_hindsight() {
    let d = dataset_with(&[(20, End::Timeout)], None, false);
    let msg = config_message(
        Chunks::new(
            &d,
            &ChunkSpec {
                goal: GoalSource::Infos,
                ..ChunkSpec::new(3)
            },
        )
        .unwrap_err(),
    );
    assert!(msg.contains("`infos/goal`") && msg.contains("use --goal hindsight"), "{msg}");
}

#[test]
fn episodes_shorter_than_the_horizon_are_an_error() {
    let d = dataset(&[(5, End::Timeout), (8, End::Timeout), (3, End::Open)]);
    let msg = config_message(Chunks::new(&d, &ChunkSpec::new(8)).unwrap_err());
    assert!(msg.contains("shorter than the H+1 = 9 states"), "{msg}");
    assert!(msg.contains("smaller horizon (at most 7"), "{msg}");
    // H = 7 fits exactly once (8 rows = H+1 states).
    assert_eq!(Chunks::new(&d, &ChunkSpec::new(7)).unwrap().len(), 1);
}
