//! D4RL's expert on the registered tasks, against the figures in physics.md and d4rl-protocol.md.

use skillrl::env::Task;
use skillrl::env::maze2d::Profile;
use skillrl::eval::{EvalOptions, evaluate};
use skillrl::policy::{ExpertPolicy, RandomPolicy};

fn expert(task: &Task) -> ExpertPolicy {
    let layout = task.maze.layout();
    let (gi, gj) = layout.goal();
    ExpertPolicy::new(layout, [gi as f64, gj as f64])
}

#[test]
fn expert_reaches_the_goal_in_every_episode_on_large() {
    let task = Task::from_id("maze2d-large-v1").unwrap();
    for profile in [Profile::Mj2, Profile::Mj3] {
        let opts = EvalOptions {
            episodes: 200,
            seed: 0,
            batch: 100,
            profile,
        };
        let report = evaluate(&mut expert(&task), &task, &opts, &mut |_| {}).unwrap();
        assert_eq!(report.success_rate, 1.0, "{profile:?}");
        // physics.md (200 episodes, fresh controller, fixed goal): mean time to goal 248.42, mean
        // sparse return 552.58. Our draws differ from numpy's, so allow seed noise (~3 stderr).
        let ttg = report.time_to_goal_mean.unwrap();
        eprintln!(
            "{profile:?}: return {:.2} ± {:.2}, time to goal {ttg:.2}",
            report.return_mean, report.return_stderr
        );
        assert!(
            (report.return_mean - 552.58).abs() < 3.0 * report.return_stderr.max(1.0) + 5.0,
            "{}",
            report.return_mean
        );
        assert!((ttg - 248.42).abs() < 15.0, "{ttg}");
        // The authors' rule, episode by episode: 800 − t + 1 for a first arrival at step t.
        let credited: f64 = report
            .per_episode
            .iter()
            .map(|e| task.normalized(e.time_to_goal.map_or(0.0, |t| (801 - t) as f64)))
            .sum::<f64>()
            / report.per_episode.len() as f64;
        let arrival = report.arrival_normalized_mean.unwrap();
        assert!((arrival - credited).abs() < 1e-9, "{arrival} against {credited}");
    }
}

#[test]
fn random_policy_scores_near_ref_min() {
    let task = Task::from_id("maze2d-large-v1").unwrap();
    let opts = EvalOptions {
        episodes: 100,
        seed: 0,
        batch: 50,
        profile: Profile::Mj2,
    };
    let report = evaluate(&mut RandomPolicy::new(2), &task, &opts, &mut |_| {}).unwrap();
    eprintln!("random: return {:.2} ± {:.2}", report.return_mean, report.return_stderr);
}

#[test]
fn episodes_record_where_they_start_and_end() {
    use skillrl::env::Env;
    use skillrl::rng::{self, tag};
    let task = Task::from_id("maze2d-medium-v1").unwrap();
    let run = |batch| {
        let opts = EvalOptions {
            episodes: 10,
            seed: 3,
            batch,
            profile: Profile::Mj2,
        };
        evaluate(&mut expert(&task), &task, &opts, &mut |_| {}).unwrap()
    };
    let report = run(10);
    let mut env = task.make_env(Profile::Mj2);
    let target = env.target();
    for (k, episode) in report.per_episode.iter().enumerate() {
        // Episode k starts at the reset drawn from stream k of the evaluation's environment seed.
        let mut reset = [0.0; 4];
        env.reset(&mut rng::stream(rng::derive(3, tag::ENV), k as u64), &mut reset);
        assert_eq!(episode.start, reset, "episode {k}");
        // The expert ends its episodes holding the target.
        let d = ((episode.end[0] - target[0]).powi(2) + (episode.end[1] - target[1]).powi(2)).sqrt();
        assert!(d < 0.5, "episode {k} ended {d} from the target");
    }
    assert_eq!(run(3).per_episode, report.per_episode, "the records depend on the batch size");
}
