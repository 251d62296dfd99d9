//! Dataset generation reproduces D4RL's procedure and its quirks (d4rl-protocol.md §2.3).

use skillrl::env::Task;
use skillrl::env::collect::{CollectOptions, collect};
use skillrl::env::maze2d::Profile;

fn small(task: &str, seed: u64) -> skillrl::data::Dataset {
    let task = Task::from_id(task).unwrap();
    let opts = CollectOptions {
        samples: 20_000,
        ..CollectOptions::for_task(&task, seed)
    };
    collect(&task, &opts, &mut |_| {}).unwrap()
}

#[test]
fn segments_rewards_and_infos_follow_d4rl() {
    let task = Task::from_id("maze2d-umaze-v1").unwrap();
    let d = small("maze2d-umaze-v1", 0);
    assert_eq!((d.rows(), d.obs_dim(), d.act_dim()), (20_000, 4, 2));
    assert!(d.terminals().iter().all(|&t| !t), "maze2d never terminates");
    let obs = d.observations();
    let qpos = &d.infos()["qpos"];
    let goals = d.goals().unwrap();
    let episodes = d.episodes();
    assert!(episodes.len() > 20);
    for (k, ep) in episodes.iter().enumerate() {
        // A segment ends when the target is solved or after max_episode_steps + 1 rows (ts ≥ limit).
        assert!(ep.len() <= task.max_episode_steps + 1, "segment {k} has {} rows", ep.len());
        // The target is constant within a segment.
        assert!(ep.clone().all(|t| goals.row(t) == goals.row(ep.start)));
        if k + 1 < episodes.len() {
            let (last, next) = (ep.end - 1, ep.end);
            // D4RL does not advance `s` at a boundary: the next row repeats the observation ...
            assert_eq!(obs.row(next), obs.row(last));
            // ... while infos/qpos already holds the true state.
            assert_ne!(qpos.row(next), &obs.row(next)[..2]);
            let solved = goals.row(last).iter().zip(obs.row(last)).all(|(g, o)| (g.round() - o).abs() < 0.1);
            assert!(
                solved || ep.len() == task.max_episode_steps + 1,
                "segment {k} ended neither solved nor timed out"
            );
        }
        for t in ep.start + 1..ep.end {
            assert_eq!(qpos.row(t), &obs.row(t)[..2], "row {t}");
        }
    }
    // Rewards are relabelled against the fixed goal (1,1) from observations[t].
    for t in 0..d.rows() {
        let o = obs.row(t);
        let near = ((f64::from(o[0]) - 1.0).powi(2) + (f64::from(o[1]) - 1.0).powi(2)).sqrt() <= 0.5;
        assert_eq!(d.rewards()[t], f32::from(u8::from(near)));
    }
    assert!(d.actions().as_slice().iter().all(|a| (-1.0..=1.0).contains(a)));
    let reached = d.rewards().iter().filter(|&&r| r > 0.0).count();
    assert!(reached > 100, "the expert visits the goal");
}

#[test]
fn generation_is_deterministic_in_the_seed() {
    assert_eq!(small("maze2d-medium-v1", 7), small("maze2d-medium-v1", 7));
    assert_ne!(
        small("maze2d-medium-v1", 7).observations(),
        small("maze2d-medium-v1", 8).observations()
    );
}

#[test]
fn dense_rewards_and_physics_profiles() {
    let d = small("maze2d-large-dense-v1", 0);
    let o = d.observations().row(0);
    let dist = ((f64::from(o[0]) - 7.0).powi(2) + (f64::from(o[1]) - 9.0).powi(2)).sqrt();
    assert_eq!(d.rewards()[0], (-dist).exp() as f32);
    let task = Task::from_id("maze2d-large-v1").unwrap();
    let mj3 = CollectOptions {
        samples: 5_000,
        profile: Profile::Mj3,
        ..CollectOptions::for_task(&task, 0)
    };
    let d3 = collect(&task, &mj3, &mut |_| {}).unwrap();
    assert_eq!(d3.metadata()["physics"], skillrl::data::Meta::Str("mj3".into()));
}

#[test]
fn zero_samples_is_an_error_that_says_what_to_do() {
    let task = Task::from_id("maze2d-umaze-v1").unwrap();
    let opts = CollectOptions {
        samples: 0,
        ..CollectOptions::for_task(&task, 0)
    };
    let err = collect(&task, &opts, &mut |_| {}).unwrap_err().to_string();
    assert!(err.contains("`samples` is 0") && err.contains("--samples"), "{err}");
}
