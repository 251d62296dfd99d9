//! Layouts, resets, rewards, the task registry and the waypoint planner.

use std::collections::VecDeque;

use skillrl::env::expert::{WaypointController, gridify};
use skillrl::env::maze2d::{Layout, MazeKind, Profile};
use skillrl::env::{Env, Task};
use skillrl::rng;

/// Grid distance from every free cell to the goal by breadth-first search.
fn bfs(layout: &Layout, from: (usize, usize)) -> Vec<Vec<Option<usize>>> {
    let mut dist = vec![vec![None; layout.cols()]; layout.rows()];
    dist[from.0][from.1] = Some(0);
    let mut queue = VecDeque::from([from]);
    while let Some((i, j)) = queue.pop_front() {
        for (di, dj) in [(0i64, 1i64), (0, -1), (1, 0), (-1, 0)] {
            let (ni, nj) = (i as i64 + di, j as i64 + dj);
            if layout.is_free(ni, nj) && dist[ni as usize][nj as usize].is_none() {
                dist[ni as usize][nj as usize] = Some(dist[i][j].unwrap() + 1);
                queue.push_back((ni as usize, nj as usize));
            }
        }
    }
    dist
}

#[test]
fn layouts_have_d4rls_sizes_goals_and_distances() {
    // (maze, rows, cols, goal, free cells incl. goal, farthest grid distance to the goal): d4rl-protocol.md §1.3.
    let expected = [
        (MazeKind::Open, 5, 7, (2, 3), 15, 3),
        (MazeKind::Umaze, 5, 5, (1, 1), 7, 6),
        (MazeKind::Medium, 8, 8, (6, 6), 26, 10),
        (MazeKind::Large, 9, 12, (7, 9), 46, 18),
        (MazeKind::EvalUmaze, 5, 5, (1, 3), 7, 6),
        (MazeKind::EvalMedium, 8, 8, (1, 6), 26, 11),
        (MazeKind::EvalLarge, 9, 12, (1, 9), 47, 18),
    ];
    for (kind, rows, cols, goal, free, far) in expected {
        let l = kind.layout();
        assert_eq!(
            (l.rows(), l.cols(), l.goal(), l.reset_cells().len()),
            (rows, cols, goal, free),
            "{kind:?}"
        );
        let dist = bfs(&l, goal);
        let max = l
            .reset_cells()
            .iter()
            .map(|&(i, j)| dist[i][j].expect("every free cell is reachable"))
            .max();
        assert_eq!(max, Some(far), "{kind:?}");
    }
}

#[test]
fn bad_layouts_are_rejected_with_a_reason() {
    assert!(Layout::parse("###\\#O#\\###").unwrap_err().contains("no goal"));
    assert!(Layout::parse("###\\#GG\\###").unwrap_err().contains("more than one goal"));
    assert!(Layout::parse("###\\#G\\###").unwrap_err().contains("row 1"));
    assert!(Layout::parse("###\\#Gx\\###").unwrap_err().contains("unknown cell `x`"));
}

#[test]
fn registry_has_d4rls_reference_scores_and_horizons() {
    let t = Task::from_id("maze2d-large-v1").unwrap();
    assert_eq!(
        (t.max_episode_steps, t.ref_min, t.ref_max, t.dataset_samples),
        (800, 6.7, 273.99, 4_000_000)
    );
    assert_eq!(Task::from_id("maze2d-umaze-v0").unwrap().max_episode_steps, 150);
    assert_eq!(Task::from_id("maze2d-medium-v1").unwrap().max_episode_steps, 600);
    assert_eq!(Task::from_id("maze2d-eval-medium-dense-v1").unwrap().ref_max, 235.5658957482388);
    assert_eq!(Task::ids().count(), 20);
    assert!((t.normalized(273.99) - 100.0).abs() < 1e-12 && t.normalized(6.7).abs() < 1e-12);
    let err = Task::from_id("maze2d-huge-v1").unwrap_err().to_string();
    assert!(
        err.contains("unknown task `maze2d-huge-v1`") && err.contains("maze2d-large-v1"),
        "{err}"
    );
}

#[test]
fn reset_follows_d4rls_distribution_and_rewards_follow_the_goal() {
    let task = Task::from_id("maze2d-umaze-dense-v1").unwrap();
    let mut env = task.make_env(Profile::Mj2);
    let mut rng = rng::seeded(3);
    let mut obs = [0.0; 4];
    let mut speed2 = 0.0;
    let n = 4000;
    let mut cells = std::collections::BTreeMap::new();
    for _ in 0..n {
        env.reset(&mut rng, &mut obs);
        let cell = gridify([obs[0], obs[1]]);
        assert!((obs[0] - cell.0 as f64).abs() <= 0.1 && (obs[1] - cell.1 as f64).abs() <= 0.1);
        *cells.entry(cell).or_insert(0) += 1;
        speed2 += obs[2] * obs[2] + obs[3] * obs[3];
    }
    // 7 reset cells (6 `O` + the goal), uniform; qvel ~ N(0, 0.1²)² so E|v|² = 0.02.
    assert_eq!(cells.len(), 7);
    assert!(cells.values().all(|&c| (c as f64 - n as f64 / 7.0).abs() < 100.0), "{cells:?}");
    assert!((speed2 / n as f64 - 0.02).abs() < 0.002);
    assert_eq!(env.goal(), Some(vec![1.0, 1.0]));
    assert!((env.reward_at([1.3, 1.4]) - (-0.5f64).exp()).abs() < 1e-15);
    let sparse = Task::from_id("maze2d-umaze-v1").unwrap().make_env(Profile::Mj2);
    assert_eq!((sparse.reward_at([1.3, 1.4]), sparse.reward_at([1.3, 1.41])), (1.0, 0.0));
}

#[test]
fn plan_is_a_shortest_path_with_jittered_waypoints() {
    let layout = MazeKind::Large.layout();
    let goal = layout.goal();
    let dist = bfs(&layout, goal);
    let mut rng = rng::seeded(1);
    for &(i, j) in layout.reset_cells() {
        let mut c = WaypointController::new(layout.clone());
        c.act([i as f64, j as f64], [0.0, 0.0], [goal.0 as f64, goal.1 as f64], &mut rng);
        let wps = c.waypoints();
        // One waypoint per move (at least one: "stay" when starting in the goal cell).
        assert_eq!(wps.len(), dist[i][j].unwrap().max(1), "from ({i},{j})");
        assert_eq!(*wps.last().unwrap(), [goal.0 as f64, goal.1 as f64]);
        let mut prev = (i as i64, j as i64);
        for wp in &wps[..wps.len() - 1] {
            // Jitter shifts each coordinate down by U[0,1)·0.2, so the cell is the ceiling.
            let cell = (wp[0].ceil() as i64, wp[1].ceil() as i64);
            assert!(wp[0] > cell.0 as f64 - 0.2 && wp[1] > cell.1 as f64 - 0.2);
            assert_eq!(
                (cell.0 - prev.0).abs() + (cell.1 - prev.1).abs(),
                1,
                "waypoints are grid neighbours"
            );
            assert!(layout.is_free(cell.0, cell.1));
            prev = cell;
        }
    }
}

#[test]
fn gridify_rounds_half_to_even_like_python() {
    assert_eq!(gridify([0.5, 1.5]), (0, 2));
    assert_eq!(gridify([2.5, -0.5]), (2, 0));
    assert_eq!(gridify([2.4999, 3.5001]), (2, 4));
}
