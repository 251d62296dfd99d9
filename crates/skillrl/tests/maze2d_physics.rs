//! The native maze2d simulator against closed forms, physics.md's constants, and MuJoCo 3.17
//! itself (reference trajectories from `scripts/fixtures/mujoco_reference.py`).

use serde_json::Value;
use skillrl::env::maze2d::physics::{self, MASS, Profile, State, contacts};
use skillrl::env::maze2d::{Layout, MazeKind};

const H: f64 = 0.01;
const DAMPING: f64 = 1.0;
const GEAR: f64 = 100.0;

fn large() -> Layout {
    MazeKind::Large.layout()
}

fn run(layout: &Layout, profile: Profile, mut s: State, action: [f64; 2], steps: usize) -> State {
    for _ in 0..steps {
        s = physics::step(layout, profile, s, action).0;
    }
    s
}

#[test]
fn constants_match_mujocos_compiled_model() {
    assert_eq!(MASS, 4.188790204786391);
    assert_eq!(Profile::Mj2.margin(), 0.002);
    assert_eq!(Profile::Mj3.margin(), 0.004);
    assert!((Profile::Mj2.contact_weight() - 0.15915494309189532).abs() < 1e-16);
    assert!((Profile::Mj3.contact_weight() - 0.23873241463784298).abs() < 1e-16);
}

#[test]
fn one_full_force_step_from_rest_uses_implicit_damping() {
    let s = run(
        &large(),
        Profile::Mj2,
        State {
            pos: [1.0, 1.0],
            vel: [0.0, 0.0],
        },
        [1.0, 0.0],
        1,
    );
    // physics.md: 0.238164 (implicit), 0.238732 with explicit damping; MuJoCo 3.17 gives exactly this.
    assert_eq!(s.vel[0], 0.23816384035097887);
    assert_eq!(s.vel[1], 0.0);
    assert_eq!(s.pos[0], 1.0 + H * s.vel[0]);
}

#[test]
fn free_motion_follows_the_closed_form() {
    // Semi-implicit Euler with implicit damping under a constant force F:
    // v_n = v∞ + (v0 − v∞)·ρⁿ with ρ = m/(m + c·h), v∞ = F/c; p_n = p0 + h·Σ_{k=1..n} v_k.
    let layout = MazeKind::Open.layout();
    let (u, v0) = ([0.004, -0.003], [0.2, 0.1]);
    let p0 = [2.0, 3.0];
    let rho = MASS / (MASS + DAMPING * H);
    let mut s = State { pos: p0, vel: v0 };
    for n in 1..=150 {
        s = physics::step(&layout, Profile::Mj2, s, u).0;
        for d in 0..2 {
            let vinf = GEAR * u[d] / DAMPING;
            let v = vinf + (v0[d] - vinf) * rho.powi(n);
            let sum: f64 = (1..=n).map(|k| vinf + (v0[d] - vinf) * rho.powi(k)).sum();
            assert!((s.vel[d] - v).abs() < 1e-12, "step {n} axis {d}");
            assert!((s.pos[d] - (p0[d] + H * sum)).abs() < 1e-12, "step {n} axis {d}");
        }
    }
    assert!(contacts(&layout, Profile::Mj2, s.pos).is_empty());
}

#[test]
fn velocity_and_action_are_clipped_before_the_step() {
    let layout = large();
    let s = State {
        pos: [3.0, 3.0],
        vel: [7.0, -9.0],
    };
    let clipped = State {
        pos: s.pos,
        vel: [5.0, -5.0],
    };
    assert_eq!(
        physics::step(&layout, Profile::Mj2, s, [3.0, -0.5]),
        physics::step(&layout, Profile::Mj2, clipped, [1.0, -0.5])
    );
}

/// The exact resting distance under a constant push of `force` newtons into one wall: at rest
/// a = 0, so the contact force D·aref = D·K·imp·|r| must equal the push; solved by bisection on
/// r = dist − margin, independently of the step code.
fn resting_dist(profile: Profile, force: f64) -> f64 {
    let (k, d0, dmax, width) = (1.0 / (0.95f64 * 0.95 * 0.02 * 0.02), 0.9, 0.95, 0.001);
    let imp = |x: f64| {
        let x = x / width;
        if x >= 1.0 {
            dmax
        } else {
            d0 + (dmax - d0) * if x <= 0.5 { 2.0 * x * x } else { 1.0 - 2.0 * (1.0 - x) * (1.0 - x) }
        }
    };
    let push = |r: f64| imp(r) / ((1.0 - imp(r)) * profile.contact_weight()) * k * imp(r) * r;
    let (mut lo, mut hi) = (0.0, 0.01);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if push(mid) < force { lo = mid } else { hi = mid }
    }
    profile.margin() - 0.5 * (lo + hi)
}

#[test]
fn resting_gap_against_a_wall_per_profile() {
    // Cell (1,1) of the large maze: the wall (0,1) occupies x ∈ [−0.7, 0.3], so the sphere touches it at x = 0.4.
    let layout = large();
    for (profile, mm) in [(Profile::Mj2, 1.5), (Profile::Mj3, 3.4)] {
        let s = run(
            &layout,
            profile,
            State {
                pos: [1.0, 1.0],
                vel: [0.0, 0.0],
            },
            [-1.0, 0.0],
            600,
        );
        let gap = s.pos[0] - 0.4;
        assert!((gap - resting_dist(profile, GEAR)).abs() < 1e-12, "{profile:?}: gap {gap}");
        assert!(
            (gap * 1e3 - mm).abs() < 0.1,
            "{profile:?}: physics.md says about {mm} mm, got {:.4} mm",
            gap * 1e3
        );
        assert!(s.vel[0].abs() < 1e-12);
    }
    // MuJoCo 3.17 after 300 steps of the same push (fixture script's sanity figure).
    let s = run(
        &layout,
        Profile::Mj3,
        State {
            pos: [1.0, 1.0],
            vel: [0.0, 0.0],
        },
        [-1.0, 0.0],
        300,
    );
    assert!((s.pos[0] - 0.4033721268520908).abs() < 1e-12);
}

#[test]
fn corners_and_seams_make_one_contact_per_box() {
    let layout = large();
    // Inside corner of cell (1,1): walls (0,1) above and (1,0) to the side, both touched.
    let corner = contacts(&layout, Profile::Mj2, [0.4, 0.4]);
    let normals: Vec<[f64; 2]> = corner.iter().map(|c| c.normal).collect();
    assert_eq!(normals, vec![[1.0, 0.0], [0.0, 1.0]]);
    // Along row 0 at the seam between walls (0,1) and (0,2): two boxes, the same normal.
    let seam = contacts(&layout, Profile::Mj2, [0.4, 1.3]);
    assert_eq!(seam.len(), 2);
    assert!(seam.iter().all(|c| c.normal == [1.0, 0.0] && c.dist.abs() < 1e-15));
}

#[test]
fn matches_mujoco_3_17_step_by_step() {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/mujoco/maze2d_mj3.json")).unwrap();
    let fixture: Value = serde_json::from_str(&text).unwrap();
    assert_eq!(fixture["mujoco_version"], "3.17.0");
    let (mut steps, mut in_contact, mut worst) = (0usize, 0usize, 0.0f64);
    for (name, maze) in fixture["mazes"].as_object().unwrap() {
        let layout = Layout::parse(maze["layout"].as_str().unwrap()).unwrap();
        for episode in maze["episodes"].as_array().unwrap() {
            for row in episode["steps"].as_array().unwrap() {
                let r: Vec<f64> = row.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
                let before = State {
                    pos: [r[0], r[1]],
                    vel: [r[2], r[3]],
                };
                let (after, ncon) = physics::step(&layout, Profile::Mj3, before, [r[4], r[5]]);
                let err = [after.pos[0] - r[6], after.pos[1] - r[7], after.vel[0] - r[8], after.vel[1] - r[9]]
                    .iter()
                    .fold(0.0f64, |m, e| m.max(e.abs()));
                assert!(err <= 1e-9, "{name} {}: step {steps} off by {err:e}", episode["kind"]);
                assert_eq!(ncon, r[10] as usize, "{name}: contact count at step {steps}");
                worst = worst.max(err);
                steps += 1;
                in_contact += usize::from(ncon > 0);
            }
        }
    }
    eprintln!("{steps} steps, {in_contact} with wall contact, worst |Δ| = {worst:e}");
    assert!(steps > 5000 && in_contact * 4 > steps, "the fixture must exercise contacts");
}
