//! D4RL's waypoint controller (`d4rl/pointmaze/waypoint_controller.py` with `q_iteration.py`),
//! the "expert" that made the maze2d datasets and defines `ref_max`.
//!
//! Planning: 50 sweeps of hard Q-iteration (γ = 0.99) on the cell grid with reward 1 in the
//! target cell, then a greedy rollout whose cells become waypoints, each but the last jittered by
//! −U(0,1)·0.2 per axis. Control: a PD law towards the current waypoint. Rounding is Python's
//! round-half-to-even, as D4RL's `int(round(x))`.

use rand::RngExt;

use super::maze2d::{Layout, distance};
use crate::rng::Rng;

/// Grid moves in D4RL's action order: stay, (0,−1), (0,+1), (−1,0), (+1,0). Ties go to the first.
const MOVES: [(i64, i64); 5] = [(0, 0), (0, -1), (0, 1), (-1, 0), (1, 0)];
const SWEEPS: usize = 50;
const DISCOUNT: f64 = 0.99;
const MAX_WAYPOINTS: usize = 100;
const JITTER: f64 = 0.2;
/// Distance and per-step displacement below which a waypoint counts as reached.
const SOLVE_THRESH: f64 = 0.1;
const P_GAIN: f64 = 10.0;
const D_GAIN: f64 = -1.0;

/// The cell a position rounds to, as Python's `int(round(x))`.
pub fn gridify(pos: [f64; 2]) -> (i64, i64) {
    (pos[0].round_ties_even() as i64, pos[1].round_ties_even() as i64)
}

/// Where a grid move from `cell` lands: into a free in-bounds neighbour, otherwise nowhere.
fn next_cell(layout: &Layout, cell: (i64, i64), m: (i64, i64)) -> (i64, i64) {
    let to = (cell.0 + m.0, cell.1 + m.1);
    let inside = to.0 >= 0 && to.1 >= 0 && (to.0 as usize) < layout.rows() && (to.1 as usize) < layout.cols();
    if inside && !layout.is_wall(to.0, to.1) { to } else { cell }
}

/// Hard Q-iteration over every cell (walls included, as gridcraft does): Q[s][a].
fn q_iteration(layout: &Layout, target: (i64, i64)) -> Vec<[f64; 5]> {
    let (rows, cols) = (layout.rows() as i64, layout.cols() as i64);
    let idx = |c: (i64, i64)| (c.0 * cols + c.1) as usize;
    let next: Vec<[usize; 5]> = (0..rows)
        .flat_map(|i| (0..cols).map(move |j| (i, j)))
        .map(|c| MOVES.map(|m| idx(next_cell(layout, c, m))))
        .collect();
    let reward: Vec<f64> = (0..rows)
        .flat_map(|i| (0..cols).map(move |j| f64::from(u8::from((i, j) == target))))
        .collect();
    let mut q = vec![[0.0; 5]; next.len()];
    let mut v = vec![0.0; next.len()];
    for _ in 0..SWEEPS {
        for (s, vs) in v.iter_mut().enumerate() {
            *vs = q[s].iter().copied().fold(f64::NEG_INFINITY, f64::max);
        }
        for s in 0..q.len() {
            for a in 0..5 {
                q[s][a] = reward[s] + DISCOUNT * v[next[s][a]];
            }
        }
    }
    q
}

/// The first action with the largest value, as `np.argmax`.
fn argmax(q: &[f64; 5]) -> usize {
    let mut best = 0;
    for a in 1..5 {
        if q[a] > q[best] {
            best = a;
        }
    }
    best
}

/// D4RL's waypoint controller for one maze; it keeps its plan until the target cell changes.
#[derive(Debug, Clone)]
pub struct WaypointController {
    layout: Layout,
    /// The rounded target the plan was made for; (0, 0) initially, as D4RL's `-1000 * ONES`
    /// with `ONES` defined as zeros (cell (0,0) is always a wall, so the first call plans).
    target: (i64, i64),
    waypoints: Vec<[f64; 2]>,
    index: usize,
    prev_pos: [f64; 2],
}

impl WaypointController {
    /// A controller with no plan yet.
    pub fn new(layout: Layout) -> Self {
        WaypointController {
            layout,
            target: (0, 0),
            waypoints: Vec::new(),
            index: 0,
            prev_pos: [0.0; 2],
        }
    }

    /// The current waypoints.
    pub fn waypoints(&self) -> &[[f64; 2]] {
        &self.waypoints
    }

    /// Plans from `pos` to the cell of `target`.
    fn plan(&mut self, pos: [f64; 2], target: [f64; 2], rng: &mut Rng) {
        let start = gridify(pos);
        let goal = gridify(target);
        let q = q_iteration(&self.layout, goal);
        let cols = self.layout.cols() as i64;
        let mut s = start;
        self.waypoints.clear();
        for _ in 0..MAX_WAYPOINTS {
            let a = argmax(&q[(s.0 * cols + s.1) as usize]);
            let next = next_cell(&self.layout, s, MOVES[a]);
            let mut wp = [next.0 as f64, next.1 as f64];
            if next != goal {
                let (jx, jy): (f64, f64) = (rng.random(), rng.random());
                wp = [wp[0] - jx * JITTER, wp[1] - jy * JITTER];
            }
            self.waypoints.push(wp);
            s = next;
            if next == goal {
                break;
            }
        }
        self.index = 0;
        self.prev_pos = [start.0 as f64, start.1 as f64];
        self.target = goal;
    }

    /// The action at (`pos`, `vel`) towards `target`, and whether the controller deems the task solved.
    pub fn act(&mut self, pos: [f64; 2], vel: [f64; 2], target: [f64; 2], rng: &mut Rng) -> ([f64; 2], bool) {
        if gridify(target) != self.target {
            self.plan(pos, target, rng);
        }
        let cell = [self.target.0 as f64, self.target.1 as f64];
        let dist = distance(pos, cell);
        // D4RL calls this "velocity", but it is the displacement since the last call.
        let moved = distance(self.prev_pos, pos);
        let unsolved = dist >= SOLVE_THRESH || moved >= SOLVE_THRESH;
        let aim = if unsolved { self.waypoints[self.index] } else { cell };
        let action = [
            (P_GAIN * (aim[0] - pos[0]) + D_GAIN * vel[0]).clamp(-1.0, 1.0),
            (P_GAIN * (aim[1] - pos[1]) + D_GAIN * vel[1]).clamp(-1.0, 1.0),
        ];
        if unsolved && distance(pos, aim) < SOLVE_THRESH && moved < SOLVE_THRESH && self.index + 1 < self.waypoints.len() {
            self.index += 1;
        }
        self.prev_pos = pos;
        (action, !unsolved)
    }
}
