//! The cross-entropy method (thesis §3.3.2 and §3.4.2; reference-spec.md §7.2), batched over
//! independent problems.
//!
//! A plan is `depth × dim` numbers (for OPOSM: `depth` whitened skills ε_1..ε_L of the latent
//! size). Each problem (one per episode of an evaluation batch) keeps a diagonal Gaussian over its
//! plans. Every iteration draws `population` candidates per problem, costs all of them with **one**
//! call of the caller's cost function (so the caller can evaluate `n × population` candidates in a
//! single batched world-model pass), and refits the Gaussian to each problem's elites: the
//! `elite_fraction` of candidates with the lowest cost. The best candidate seen in any iteration
//! is the answer.
//!
//! Problem p draws only from its own random stream, so its plan is the same whichever other
//! problems share the batch.

use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::rng::Rng;

/// CEM's settings. Defaults are the thesis' (Appendix A.1.2: depth 10, 10 iterations) and the
/// OPOSM code's (population 100, half of it elite).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CemConfig {
    /// Candidates drawn per problem and iteration (100).
    pub population: usize,
    /// Fraction of the population the Gaussian is refitted to (0.5; the kitchen scripts use 0.1).
    pub elite_fraction: f64,
    /// Refits per plan (10, the thesis: more over-optimises a learned world model, §3.5.2; the
    /// OPOSM code runs 100).
    pub iterations: usize,
    /// Steps per plan: skills in OPOSM (10).
    pub depth: usize,
    /// σ of the initial Gaussian around the initial mean (1: in the whitened space that is the
    /// prior itself).
    pub init_std: f64,
    /// Floor on every refitted σ. The reference has none (0); 1e-3 keeps the search from
    /// collapsing onto one point when the elites coincide (as snapped VQ candidates do), and is
    /// far below the unit scale of the whitened space, so it does not change a 10-iteration search.
    pub min_std: f64,
    /// Start each plan from the previous one shifted by one step (padded with the prior mean 0)
    /// instead of from 0. Off by default, as in the OPOSM code (a cold start every replan). The
    /// shift assumes one step of the plan has been executed since: with skills, replan every H
    /// steps when this is on.
    pub warm_start: bool,
}

impl Default for CemConfig {
    fn default() -> Self {
        CemConfig {
            population: 100,
            elite_fraction: 0.5,
            iterations: 10,
            depth: 10,
            init_std: 1.0,
            min_std: 1e-3,
            warm_start: false,
        }
    }
}

impl CemConfig {
    /// Every count positive, σs finite and positive (`min_std` may be 0), and at least two elites
    /// (a standard deviation needs two).
    pub fn validate(&self) -> Result<()> {
        let positive = [
            ("population", self.population),
            ("iterations", self.iterations),
            ("depth", self.depth),
        ];
        crate::error::require_positive("CEM", &positive, "defaults: population 100, iterations 10, depth 10")?;
        if !(self.elite_fraction > 0.0 && self.elite_fraction <= 1.0) {
            return Err(Error::config(
                format!("CEM `elite_fraction` = {} is not in (0, 1]", self.elite_fraction),
                "use 0.5 (the OPOSM code) or 0.1 (its kitchen scripts)",
            ));
        }
        if self.elites() < 2 {
            return Err(Error::config(
                format!(
                    "CEM keeps {} elite(s) of a population of {} (`elite_fraction` = {}); refitting a σ needs at least 2",
                    self.elites(),
                    self.population,
                    self.elite_fraction
                ),
                "raise `population` or `elite_fraction` (defaults 100 and 0.5)",
            ));
        }
        if !(self.init_std.is_finite() && self.init_std > 0.0) {
            return Err(Error::config(
                format!("CEM `init_std` = {} is not a finite value > 0", self.init_std),
                "use 1, the prior's own scale in the whitened space",
            ));
        }
        if !(self.min_std.is_finite() && self.min_std >= 0.0) {
            return Err(Error::config(
                format!("CEM `min_std` = {} is not a finite value ≥ 0", self.min_std),
                "use 1e-3, or 0 for no floor (the reference)",
            ));
        }
        Ok(())
    }

    /// ⌊elite_fraction · population⌋, the candidates each refit uses.
    pub fn elites(&self) -> usize {
        // The nudge keeps fractions such as 0.29 · 100 = 28.999… from losing an elite to rounding.
        (self.elite_fraction * self.population as f64 + 1e-9).floor() as usize
    }
}

/// The outcome of one [`Cem::plan`] call, for all problems.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// The lowest-cost candidate seen in any iteration, per problem: `[n, depth, dim]`, row-major.
    pub best: Vec<f32>,
    /// Its cost, per problem: `[n]`.
    pub best_cost: Vec<f32>,
    /// The mean of the last refit: `[n, depth, dim]`.
    pub mean: Vec<f32>,
    /// The σ of the last refit (floored): `[n, depth, dim]`.
    pub std: Vec<f32>,
    depth: usize,
    dim: usize,
}

impl Plan {
    /// Problem `p`'s best plan, `depth × dim`.
    pub fn best_of(&self, p: usize) -> &[f32] {
        let len = self.depth * self.dim;
        &self.best[p * len..(p + 1) * len]
    }

    /// The first step of every problem's best plan, `[n, dim]`: what a receding-horizon controller
    /// executes.
    pub fn first_steps(&self) -> Vec<f32> {
        self.best
            .chunks(self.depth * self.dim)
            .flat_map(|plan| &plan[..self.dim])
            .copied()
            .collect()
    }
}

/// A CEM planner for a batch of independent problems with plans of `depth × dim`.
#[derive(Debug, Clone)]
pub struct Cem {
    cfg: CemConfig,
    dim: usize,
    rngs: Vec<Rng>,
    /// Each problem's last best plan, for the warm start.
    previous: Option<Vec<f32>>,
}

impl Cem {
    /// A planner for plans of `cfg.depth` steps of `dim` numbers each; [`reset`](Self::reset)
    /// sets the problems.
    pub fn new(cfg: CemConfig, dim: usize) -> Result<Self> {
        cfg.validate()?;
        if dim == 0 {
            return Err(Error::config(
                "CEM plan steps have 0 dimensions",
                "plan over something: for skills, dim is the latent size z_dim",
            ));
        }
        Ok(Cem {
            cfg,
            dim,
            rngs: Vec::new(),
            previous: None,
        })
    }

    /// The settings.
    pub fn config(&self) -> &CemConfig {
        &self.cfg
    }

    /// Numbers per plan step.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Starts `rngs.len()` new problems; problem p draws its candidates from `rngs[p]` only. Forgets
    /// the previous plans (no warm start across a reset).
    pub fn reset(&mut self, rngs: Vec<Rng>) {
        self.rngs = rngs;
        self.previous = None;
    }

    /// The number of problems, from [`reset`](Self::reset).
    pub fn problems(&self) -> usize {
        self.rngs.len()
    }

    /// Plans every problem. `cost(candidates, costs)` gets all candidates as `[n, population,
    /// depth, dim]` and writes one cost per candidate, `[n, population]` (lower is better; NaN
    /// counts as +∞).
    pub fn plan(&mut self, cost: impl FnMut(&[f32], &mut [f32])) -> Plan {
        self.plan_projected(cost, |_| {})
    }

    /// [`plan`](Self::plan) with `project` applied in place to every batch of candidates (same
    /// layout) before it is costed; the refit then uses the projected candidates, so the search
    /// moves within the projection's image (snapping to a codebook, say).
    pub fn plan_projected(&mut self, mut cost: impl FnMut(&[f32], &mut [f32]), mut project: impl FnMut(&mut [f32])) -> Plan {
        let (n, pop, elites) = (self.rngs.len(), self.cfg.population, self.cfg.elites());
        let len = self.cfg.depth * self.dim;
        let mut mean = match (&self.previous, self.cfg.warm_start) {
            (Some(previous), true) => shifted(previous, len, self.dim),
            _ => vec![0.0; n * len],
        };
        let mut std = vec![self.cfg.init_std as f32; n * len];
        let mut candidates = vec![0.0f32; n * pop * len];
        let mut costs = vec![0.0f32; n * pop];
        let mut best = vec![0.0f32; n * len];
        let mut best_cost = vec![f32::INFINITY; n];
        let mut order: Vec<usize> = Vec::with_capacity(pop);
        for iteration in 0..self.cfg.iterations {
            for (p, rng) in self.rngs.iter_mut().enumerate() {
                let (mu, sigma) = (&mean[p * len..(p + 1) * len], &std[p * len..(p + 1) * len]);
                for candidate in candidates[p * pop * len..(p + 1) * pop * len].chunks_mut(len) {
                    for ((x, &m), &s) in candidate.iter_mut().zip(mu).zip(sigma) {
                        let e: f32 = StandardNormal.sample(rng);
                        *x = m + s * e;
                    }
                }
            }
            project(&mut candidates);
            cost(&candidates, &mut costs);
            for p in 0..n {
                let key = |c: usize| {
                    let v = costs[p * pop + c];
                    if v.is_nan() { f32::INFINITY } else { v }
                };
                order.clear();
                order.extend(0..pop);
                // Stable, so equal costs keep the draw order and the result is deterministic.
                order.sort_by(|&a, &b| key(a).total_cmp(&key(b)));
                let top = order[0];
                // The first iteration always sets a best, even if every cost is +∞ or NaN.
                if iteration == 0 || key(top) < best_cost[p] {
                    best_cost[p] = key(top);
                    best[p * len..(p + 1) * len].copy_from_slice(&candidates[(p * pop + top) * len..(p * pop + top + 1) * len]);
                }
                refit(
                    &candidates[p * pop * len..(p + 1) * pop * len],
                    &order[..elites],
                    len,
                    self.cfg.min_std as f32,
                    &mut mean[p * len..(p + 1) * len],
                    &mut std[p * len..(p + 1) * len],
                );
            }
        }
        self.previous = Some(best.clone());
        Plan {
            best,
            best_cost,
            mean,
            std,
            depth: self.cfg.depth,
            dim: self.dim,
        }
    }
}

/// Each `len`-long plan of `plans` moved one `dim`-step earlier, with a 0 step at the end.
fn shifted(plans: &[f32], len: usize, dim: usize) -> Vec<f32> {
    plans
        .chunks(len)
        .flat_map(|plan| plan[dim..].iter().copied().chain(std::iter::repeat_n(0.0, dim)))
        .collect()
}

/// Maximum-likelihood mean and unbiased σ (the OPOSM code's) of the `elites` rows of `candidates`,
/// σ floored at `min_std`.
fn refit(candidates: &[f32], elites: &[usize], len: usize, min_std: f32, mean: &mut [f32], std: &mut [f32]) {
    let m = elites.len() as f32;
    for j in 0..len {
        let mu = elites.iter().map(|&e| candidates[e * len + j]).sum::<f32>() / m;
        let var = elites.iter().map(|&e| (candidates[e * len + j] - mu).powi(2)).sum::<f32>() / (m - 1.0);
        mean[j] = mu;
        std[j] = var.sqrt().max(min_std);
    }
}
