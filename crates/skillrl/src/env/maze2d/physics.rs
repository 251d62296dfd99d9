//! The maze2d point mass, simulated natively and exactly as MuJoCo does it (physics.md, Part 2).
//!
//! One step: clip the action and the velocity, compute the unconstrained acceleration, find the
//! sphere-vs-box contacts at the pre-step position, solve MuJoCo's soft-constraint problem
//! exactly (it is a tiny piecewise quadratic, so we enumerate active sets instead of iterating),
//! then integrate with semi-implicit Euler and implicit joint damping.

use serde::{Deserialize, Serialize};

use super::layout::Layout;

/// Timestep h (s).
pub const TIMESTEP: f64 = 0.01;
/// Joint damping c of both slide joints.
pub const DAMPING: f64 = 1.0;
/// Motor gear G.
pub const GEAR: f64 = 100.0;
/// Sphere radius r.
pub const RADIUS: f64 = 0.1;
/// Sphere mass m = 4/3·π·r³·1000 (density 1000).
pub const MASS: f64 = 4.0 / 3.0 * std::f64::consts::PI * RADIUS * RADIUS * RADIUS * 1000.0;
/// D4RL clips each velocity component to ±5 before every step.
pub const VELOCITY_CLIP: f64 = 5.0;
/// Half extent of a wall box in the plane.
const HALF: f64 = 0.5;
/// Wall (i, j) is centred at qpos (i − 0.2, j − 0.2): world walls sit at (i+1, j+1), the body at (1.2, 1.2).
pub const WALL_OFFSET: f64 = 0.2;
/// solref time constant τ and damping ratio ζ (MuJoCo defaults).
const SOLREF_TAU: f64 = 0.02;
const SOLREF_ZETA: f64 = 1.0;
/// solimp (d0, dmax, width); midpoint 0.5 and power 2 are folded into [`impedance`].
const SOLIMP_D0: f64 = 0.9;
const SOLIMP_DMAX: f64 = 0.95;
const SOLIMP_WIDTH: f64 = 0.001;
/// Stiffness K = 1/(dmax²τ²ζ²) and damping B = 2/(dmax·τ) of MuJoCo's reference acceleration.
const STIFFNESS: f64 = 1.0 / (SOLIMP_DMAX * SOLIMP_DMAX * SOLREF_TAU * SOLREF_TAU * SOLREF_ZETA * SOLREF_ZETA);
const DAMPER: f64 = 2.0 / (SOLIMP_DMAX * SOLREF_TAU);
/// Corner and seam contacts involve at most two boxes in practice; four leaves room.
pub const MAX_CONTACTS: usize = 4;

/// Which MuJoCo version's contact rules to reproduce.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Profile {
    /// MuJoCo ≤ 2.3 (the D4RL era): pair margin 0.002, contact weight 2/(3m).
    #[default]
    Mj2,
    /// MuJoCo ≥ 3.8 (incl. 3.17): pair margin 0.004 (summed), contact weight 1/m, and a
    /// sphere centre inside a box reports the face depth plus the radius.
    Mj3,
}

impl Profile {
    /// Contact activation margin μ of a sphere–wall pair.
    pub fn margin(self) -> f64 {
        match self {
            Profile::Mj2 => 0.002,
            Profile::Mj3 => 0.004,
        }
    }

    /// MuJoCo's `diagApprox` of a contact row: the inverse weight used to scale the regulariser.
    pub fn contact_weight(self) -> f64 {
        match self {
            Profile::Mj2 => 2.0 / (3.0 * MASS),
            Profile::Mj3 => 1.0 / MASS,
        }
    }

    /// Parses `mj2` or `mj3`.
    pub fn parse(s: &str) -> Option<Profile> {
        match s {
            "mj2" => Some(Profile::Mj2),
            "mj3" => Some(Profile::Mj3),
            _ => None,
        }
    }

    /// The name `parse` accepts.
    pub fn name(self) -> &'static str {
        match self {
            Profile::Mj2 => "mj2",
            Profile::Mj3 => "mj3",
        }
    }
}

/// Position and velocity of the point mass, in qpos coordinates.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct State {
    /// qpos (x, y).
    pub pos: [f64; 2],
    /// qvel (x, y).
    pub vel: [f64; 2],
}

/// One active sphere–wall contact.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Contact {
    /// Unit normal pointing out of the wall towards the sphere.
    pub normal: [f64; 2],
    /// Signed distance between the surfaces (negative when penetrating).
    pub dist: f64,
}

/// Contacts at one position; a fixed-size list so the hot loop never allocates.
#[derive(Debug, Clone, Copy, Default)]
pub struct Contacts {
    items: [Option<Contact>; MAX_CONTACTS],
    len: usize,
}

impl Contacts {
    /// The active contacts.
    pub fn iter(&self) -> impl Iterator<Item = &Contact> {
        self.items[..self.len].iter().flatten()
    }

    /// How many are active.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether none is active.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    fn push(&mut self, c: Contact) {
        assert!(self.len < MAX_CONTACTS, "more than {MAX_CONTACTS} simultaneous wall contacts");
        self.items[self.len] = Some(c);
        self.len += 1;
    }
}

/// The contacts MuJoCo would create for a sphere centred at `pos`: one per wall box within the margin.
pub fn contacts(layout: &Layout, profile: Profile, pos: [f64; 2]) -> Contacts {
    let mut found = Contacts::default();
    let ci = (pos[0] + HALF + WALL_OFFSET).floor() as i64;
    let cj = (pos[1] + HALF + WALL_OFFSET).floor() as i64;
    for i in ci - 1..=ci + 1 {
        for j in cj - 1..=cj + 1 {
            if !layout.is_wall(i, j) {
                continue;
            }
            let d = [pos[0] - (i as f64 - WALL_OFFSET), pos[1] - (j as f64 - WALL_OFFSET)];
            let contact = if d[0].abs() > HALF || d[1].abs() > HALF {
                let e = [d[0] - d[0].clamp(-HALF, HALF), d[1] - d[1].clamp(-HALF, HALF)];
                let len = (e[0] * e[0] + e[1] * e[1]).sqrt();
                Contact {
                    normal: [e[0] / len, e[1] / len],
                    dist: len - RADIUS,
                }
            } else {
                // Centre inside the box: MuJoCo pushes out along the shallower axis.
                let depth = [HALF - d[0].abs(), HALF - d[1].abs()];
                let k = if depth[1] < depth[0] { 1 } else { 0 };
                let mut normal = [0.0; 2];
                normal[k] = d[k].signum();
                let dist = match profile {
                    Profile::Mj2 => -depth[k],
                    Profile::Mj3 => -depth[k] - RADIUS,
                };
                Contact { normal, dist }
            };
            if contact.dist < profile.margin() {
                found.push(contact);
            }
        }
    }
    found
}

/// MuJoCo's solimp impedance for violation ratio x = |r|/width (midpoint 0.5, power 2).
fn impedance(x: f64) -> f64 {
    if x >= 1.0 {
        return SOLIMP_DMAX;
    }
    let y = if x <= 0.5 { 2.0 * x * x } else { 1.0 - 2.0 * (1.0 - x) * (1.0 - x) };
    SOLIMP_D0 + (SOLIMP_DMAX - SOLIMP_D0) * y
}

/// One contact row of the soft-constraint problem.
#[derive(Clone, Copy)]
struct Row {
    n: [f64; 2],
    aref: f64,
    /// D = 1/R, the row's constraint stiffness.
    d: f64,
}

/// The constrained acceleration: argmin ½m|a − a0|² + Σ ½D_k·min(0, n_k·a − aref_k)².
///
/// The objective is strictly convex and piecewise quadratic, so the minimiser is the solution
/// of the one active set S whose KKT conditions hold; with ≤ 4 rows we try all 2^k sets.
fn solve(rows: &[Row], a0: [f64; 2]) -> [f64; 2] {
    let k = rows.len();
    for set in 0u32..(1 << k) {
        let (mut a11, mut a12, mut a22) = (MASS, 0.0, MASS);
        let (mut b1, mut b2) = (MASS * a0[0], MASS * a0[1]);
        for (idx, r) in rows.iter().enumerate() {
            if set & (1 << idx) != 0 {
                a11 += r.d * r.n[0] * r.n[0];
                a12 += r.d * r.n[0] * r.n[1];
                a22 += r.d * r.n[1] * r.n[1];
                b1 += r.d * r.aref * r.n[0];
                b2 += r.d * r.aref * r.n[1];
            }
        }
        let det = a11 * a22 - a12 * a12;
        let a = [(a22 * b1 - a12 * b2) / det, (a11 * b2 - a12 * b1) / det];
        let consistent = rows.iter().enumerate().all(|(idx, r)| {
            let na = r.n[0] * a[0] + r.n[1] * a[1];
            if set & (1 << idx) != 0 { na <= r.aref } else { na >= r.aref }
        });
        if consistent {
            return a;
        }
    }
    unreachable!("a strictly convex problem has a minimiser; some active set satisfies its KKT conditions")
}

/// Advances `state` by one D4RL step under `action`; returns the new state and the number of
/// wall contacts that acted.
pub fn step(layout: &Layout, profile: Profile, state: State, action: [f64; 2]) -> (State, usize) {
    let u = [action[0].clamp(-1.0, 1.0), action[1].clamp(-1.0, 1.0)];
    let p = state.pos;
    let v = [
        state.vel[0].clamp(-VELOCITY_CLIP, VELOCITY_CLIP),
        state.vel[1].clamp(-VELOCITY_CLIP, VELOCITY_CLIP),
    ];
    let drive = [GEAR * u[0], GEAR * u[1]];
    let a0 = [(drive[0] - DAMPING * v[0]) / MASS, (drive[1] - DAMPING * v[1]) / MASS];

    let found = contacts(layout, profile, p);
    let mut force = [0.0; 2];
    if !found.is_empty() {
        let mut rows = [Row {
            n: [0.0; 2],
            aref: 0.0,
            d: 0.0,
        }; MAX_CONTACTS];
        for (row, c) in rows.iter_mut().zip(found.iter()) {
            let r = c.dist - profile.margin();
            let imp = impedance(r.abs() / SOLIMP_WIDTH);
            let aref = -DAMPER * (c.normal[0] * v[0] + c.normal[1] * v[1]) - STIFFNESS * imp * r;
            let reg = (1.0 - imp) / imp * profile.contact_weight();
            *row = Row {
                n: c.normal,
                aref,
                d: 1.0 / reg,
            };
        }
        let a = solve(&rows[..found.len()], a0);
        force = [MASS * (a[0] - a0[0]), MASS * (a[1] - a0[1])];
    }

    let denom = MASS + DAMPING * TIMESTEP;
    let vel = [
        (MASS * v[0] + TIMESTEP * (drive[0] + force[0])) / denom,
        (MASS * v[1] + TIMESTEP * (drive[1] + force[1])) / denom,
    ];
    let pos = [p[0] + TIMESTEP * vel[0], p[1] + TIMESTEP * vel[1]];
    (State { pos, vel }, found.len())
}
