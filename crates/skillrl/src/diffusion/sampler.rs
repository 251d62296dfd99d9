//! Samplers of the latent diffusion prior, all written against the x₀ prediction
//! ([`X0Predictor`]): DDPM ancestral sampling (thesis Alg. 3/4, the reference's `sample`), DDIM
//! (Song et al. 2021) and DPM-Solver++(2M) (Lu et al. 2022), with classifier-free guidance and the
//! reference's "extra steps".
//!
//! Every update is linear in the current latent and the (guided) prediction,
//! z_next = c_z·z + c_x·x̂₀ + σ·ξ with ξ ~ N(0, I) drawn from the caller's [`Rng`], so the
//! coefficients are computed in f64 from the [`Schedule`] and only the combination runs on the
//! tensors.
//!
//! # Timesteps
//!
//! DDIM and DPM-Solver++ visit M ≤ T steps spaced "trailing" (Lin et al. 2024):
//! t_i = T − round(i·T/M) for i = 0..M−1, then 0. The first step is always t = T, the only step
//! whose input distribution the sampler controls (it is the noise); "leading" spacing would
//! start at a t < T and, with zero terminal SNR, never use the pure-noise step at all. T = 100 and
//! M = 10 give 100, 90, …, 10, 0; M = T gives every step, as DDPM.
//!
//! # Reference mode
//!
//! With [`AlphaBarMode::Reference`] the table's ᾱ_0 is α_0 < 1, and every sampler takes it at face
//! value, as the reference's loop does: the last step lands on noise level ᾱ_0, so DDPM's last
//! update returns ≈ ½·z₁ + ½·x̂₀ and DDIM's keeps √(1 − α_0) ≈ 0.01 of its noise estimate. The
//! extra steps ([`SamplerConfig::extra_steps`]) are the reference's remedy.
//!
//! [`AlphaBarMode::Reference`]: super::schedule::AlphaBarMode::Reference

use serde::{Deserialize, Serialize};

use super::X0Predictor;
use super::schedule::Schedule;
use crate::error::{Error, Result};
use crate::nn::{self, Device, Tensor};
use crate::rng::Rng;

/// Which reverse process.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SamplerKind {
    /// Ancestral DDPM from t = T down to 1, one model evaluation per step, in the posterior-mean
    /// form z_{t−1} = (√α_t(1 − ᾱ_{t−1})/(1 − ᾱ_t))·z_t + (√ᾱ_{t−1}β_t/(1 − ᾱ_t))·x̂₀ + σ_t·ξ, with
    /// no noise at t = 1. Algebraically the reference's ε-form
    /// (1/√α_t)(z_t − β_t/√(1 − ᾱ_t)·ε̂) + √β_t·ξ with ε̂ = (z_t − √ᾱ_t·x̂₀)/√(1 − ᾱ_t), in either
    /// [`AlphaBarMode`](super::schedule::AlphaBarMode), because ᾱ_{t−1} = ᾱ_t/α_t holds in both.
    Ddpm,
    /// DDIM: z_s = √ᾱ_s·x̂₀ + √(1 − ᾱ_s − σ²)·ε̂ + σ·ξ with
    /// σ = η·√((1 − ᾱ_s)/(1 − ᾱ_t))·√(1 − ᾱ_t/ᾱ_s); η = 0 is deterministic given the noise, and
    /// η = 1 with every step is DDPM with [`DdpmVariance::Posterior`].
    Ddim,
    /// DPM-Solver++(2M) in the data-prediction form: the exponential integrator in
    /// λ = ½·log SNR with the x̂₀ of the previous step as a second-order (linear in λ) correction,
    /// D = x̂₀ + (h/2h_prev)·(x̂₀ − x̂₀_prev), z_s = (σ_s/σ_t)·z_t + α_s(1 − e^{−h})·D.
    /// Deterministic. A step falls back to first order (D = x̂₀, which is DDIM with η = 0)
    /// where the correction has no history or is undefined: the first step; any step next to
    /// an infinite λ, i.e. the step after t = T when ᾱ_T = 0 (h_prev = ∞, so the correction's
    /// weight h/2h_prev is 0 in the limit) and the last step when ᾱ_0 = 1 (h = ∞: the
    /// exponential integrator lands exactly on D, and a weight ∞·(x̂₀ − x̂₀_prev) has no limit,
    /// so the last prediction x̂₀ is returned as is).
    #[serde(rename = "dpmpp-2m")]
    DpmSolverPp2M,
}

/// The variance σ_t² of a DDPM step (t > 1; the step at t = 1 adds no noise).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DdpmVariance {
    /// σ_t² = β_t: thesis Alg. 4 and the reference. With zero terminal SNR β_T = 1, so the step
    /// from T adds unit noise where the true posterior has 1 − ᾱ_{T−1}.
    Beta,
    /// σ_t² = β̃_t = β_t(1 − ᾱ_{t−1})/(1 − ᾱ_t), the variance of q(z_{t−1} | z_t, z₀).
    Posterior,
}

/// How to sample, as plain data. The defaults are the reference's evaluation setting with its
/// guidance off: DDPM over all T steps with σ² = β, 5 extra steps, thesis w = 1 (the reference
/// code's w = 0), i.e. T + 5 model evaluations.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SamplerConfig {
    /// The reverse process.
    pub kind: SamplerKind,
    /// Number of model steps M for DDIM and DPM-Solver++, 1..=T (unset: T). DDPM always takes T
    /// steps: unset or T.
    pub steps: Option<usize>,
    /// DDIM's stochasticity η ∈ [0, 1] (0 deterministic, 1 DDPM-like). Must be 0 for the other
    /// samplers, which have no such knob.
    pub eta: f64,
    /// Repetitions E of the noise-free DDPM t = 1 update after the main loop, each with a fresh
    /// x̂₀ = f(z, 1): a **parity option** for the reference's `sample_extra` (E = 5 in its Q-data
    /// collection and antmaze/maze2d evaluation, 4 for kitchen/locomotion; not in the thesis). In
    /// Reference mode each repetition halves the residual ½·z₁ of the last step; in Correct mode
    /// the t = 1 update is z ← f(z, 1), a re-projection. Costs E evaluations (2E with guidance).
    pub extra_steps: usize,
    /// Classifier-free guidance weight w in the thesis' form x̂₀ = f(z, ∅) + w·(f(z, s) − f(z, ∅)).
    /// w = 1 is the conditional model alone and w = 0 the unconditional alone (one evaluation
    /// per step either way); any other finite w evaluates both. The reference code writes
    /// (1 + w')·f(z, s) − w'·f(z, ∅), so its w' = w − 1 (its default w' = 0 is w = 1; the
    /// thesis' w = 0.5 is w' = −0.5, not the code's 0.5).
    pub guidance: f64,
    /// σ² of the DDPM steps (ignored by the other samplers).
    pub ddpm_variance: DdpmVariance,
}

impl Default for SamplerConfig {
    fn default() -> Self {
        SamplerConfig {
            kind: SamplerKind::Ddpm,
            steps: None,
            eta: 0.0,
            extra_steps: 5,
            guidance: 1.0,
            ddpm_variance: DdpmVariance::Beta,
        }
    }
}

impl SamplerConfig {
    /// Checks the config against the schedule it will run on.
    pub fn validate(&self, schedule: &Schedule) -> Result<()> {
        let t_max = schedule.steps();
        match (self.kind, self.steps) {
            (_, Some(0)) => {
                return Err(Error::config(
                    "sampler `steps` = 0",
                    format!("set `steps` to 1..={t_max} (the schedule's T), or leave it unset for T"),
                ));
            }
            (_, Some(m)) if m > t_max => {
                return Err(Error::config(
                    format!("sampler `steps` = {m} exceeds the schedule's T = {t_max}"),
                    format!("set `steps` to at most {t_max}, or raise the schedule's `steps`"),
                ));
            }
            (SamplerKind::Ddpm, Some(m)) if m != t_max => {
                return Err(Error::config(
                    format!("sampler `steps` = {m} with `kind` = \"ddpm\", which always takes all T = {t_max} steps"),
                    // Unsetting does not help where a preset below the file sets `steps`.
                    format!("set `steps` = {t_max} (or leave it unset) for DDPM, or use `kind` = \"ddim\" or \"dpmpp-2m\" for fewer steps"),
                ));
            }
            _ => {}
        }
        if !(self.eta.is_finite() && (0.0..=1.0).contains(&self.eta)) {
            return Err(Error::config(
                format!("sampler `eta` = {} is outside [0, 1]", self.eta),
                "use 0 (deterministic DDIM) to 1 (DDPM-like)",
            ));
        }
        if self.eta != 0.0 && self.kind != SamplerKind::Ddim {
            return Err(Error::config(
                format!("sampler `eta` = {} is set for `kind` = {:?}, which has no η", self.eta, self.kind),
                "set `eta` = 0, or use `kind` = \"ddim\"",
            ));
        }
        if !self.guidance.is_finite() {
            return Err(Error::config(
                format!("sampler `guidance` = {} is not finite", self.guidance),
                "use 1 (conditional only), 0 (unconditional only), or e.g. 0.5 (the thesis)",
            ));
        }
        Ok(())
    }

    /// Whether the sampler draws noise after z_T (DDPM, DDIM with η > 0). Without, each latent's
    /// trajectory is a function of its own z_T: the latents of a call can be sampled in parts.
    pub fn draws_ancestral_noise(&self) -> bool {
        self.kind == SamplerKind::Ddpm || self.eta > 0.0
    }

    /// The timesteps visited, from T down to the final 0: every t for DDPM, the trailing
    /// spacing of the module docs for DDIM and DPM-Solver++. One model evaluation (two with
    /// guidance) per element but the last.
    pub fn timesteps(&self, schedule: &Schedule) -> Vec<usize> {
        let t_max = schedule.steps();
        let m = match self.kind {
            SamplerKind::Ddpm => t_max,
            SamplerKind::Ddim | SamplerKind::DpmSolverPp2M => self.steps.unwrap_or(t_max),
        };
        // round(i·T/M) in integers; T/M ≥ 1 makes the steps distinct and the last one ≥ 1.
        let mut ts: Vec<usize> = (0..m).map(|i| t_max - (2 * i * t_max + m) / (2 * m)).collect();
        ts.push(0);
        ts
    }

    /// Model evaluations one [`sample`] call makes (each on the whole batch): the main loop's
    /// steps plus the extra steps, twice that when the guidance needs both branches.
    pub fn evaluations(&self, schedule: &Schedule) -> usize {
        (self.timesteps(schedule).len() - 1 + self.extra_steps) * self.branches()
    }

    fn branches(&self) -> usize {
        if self.guidance == 1.0 || self.guidance == 0.0 { 1 } else { 2 }
    }
}

/// Runs the reverse process from the initial latents `noise` (z_T, `[N, Z]`, normally N(0, I))
/// and returns z₀ `[N, Z]` on the same device. Ancestral noise (DDPM; DDIM with η > 0) is drawn
/// from `rng` through [`nn::standard_normal`], one `[N, Z]` draw per noisy step in step order, so
/// a result is a function of `noise` and `rng`'s state alone.
///
/// # Panics
/// If `cfg.validate(schedule)` fails (validate configs when they are loaded), or if the model
/// returns a prediction of another shape.
pub fn sample<M: X0Predictor + ?Sized>(model: &M, schedule: &Schedule, cfg: &SamplerConfig, noise: Tensor<2>, rng: &mut Rng) -> Tensor<2> {
    sample_grouped(model, schedule, cfg, noise, std::slice::from_mut(rng))
}

/// [`sample`] with the rows split into `rngs.len()` equal consecutive groups, group k's ancestral
/// noise drawn from `rngs[k]` alone: with one generator per episode, an episode's draws do not
/// depend on which other episodes share its batch.
///
/// # Panics
/// As [`sample`], and if `rngs` is empty or its length does not divide N.
pub fn sample_grouped<M: X0Predictor + ?Sized>(
    model: &M,
    schedule: &Schedule,
    cfg: &SamplerConfig,
    noise: Tensor<2>,
    rngs: &mut [Rng],
) -> Tensor<2> {
    run(model, schedule, cfg, noise, &mut |shape, device| group_noise(rngs, shape, device))
}

/// [`sample`] for a sampler that draws no ancestral noise
/// ([`SamplerConfig::draws_ancestral_noise`]): the latents from `noise` = z_T alone.
///
/// # Panics
/// As [`sample`], and if the sampler draws ancestral noise.
pub fn sample_from_terminal<M: X0Predictor + ?Sized>(model: &M, schedule: &Schedule, cfg: &SamplerConfig, noise: Tensor<2>) -> Tensor<2> {
    assert!(
        !cfg.draws_ancestral_noise(),
        "diffusion::sample_from_terminal: {:?} draws ancestral noise",
        cfg.kind
    );
    run(model, schedule, cfg, noise, &mut |_, _| {
        unreachable!("a sampler without ancestral noise drew some")
    })
}

/// N(0, I) of a shape on a device: a sampler's ancestral noise.
type AncestralNoise<'a> = dyn FnMut([usize; 2], &Device) -> Tensor<2> + 'a;

/// The reverse process from z_T = `noise`, its ancestral noise from `ancestral`.
fn run<M: X0Predictor + ?Sized>(
    model: &M,
    schedule: &Schedule,
    cfg: &SamplerConfig,
    noise: Tensor<2>,
    ancestral: &mut AncestralNoise,
) -> Tensor<2> {
    if let Err(e) = cfg.validate(schedule) {
        panic!("diffusion::sample: {e}");
    }
    let shape = noise.dims();
    let device = noise.device();
    let ts = cfg.timesteps(schedule);
    let mut z = noise;
    match cfg.kind {
        SamplerKind::Ddpm => {
            for &t in &ts[..ts.len() - 1] {
                let x0 = guided(model, z.clone(), t, cfg.guidance, shape);
                z = ddpm_step(schedule, t, cfg.ddpm_variance).apply(z, x0, ancestral, &device);
            }
        }
        SamplerKind::Ddim => {
            for w in ts.windows(2) {
                let x0 = guided(model, z.clone(), w[0], cfg.guidance, shape);
                z = ddim_step(schedule, w[0], w[1], cfg.eta).apply(z, x0, ancestral, &device);
            }
        }
        SamplerKind::DpmSolverPp2M => {
            // The previous step's prediction and its λ-step h_prev.
            let mut history: Option<(Tensor<2>, f64)> = None;
            for w in ts.windows(2) {
                let (t, s) = (w[0], w[1]);
                let x0 = guided(model, z.clone(), t, cfg.guidance, shape);
                let h = log_snr_half(schedule, s) - log_snr_half(schedule, t);
                let d = match &history {
                    Some((x0_prev, h_prev)) if h.is_finite() && h_prev.is_finite() => {
                        x0.clone() + (x0.clone() - x0_prev.clone()).mul_scalar(h / (2.0 * h_prev))
                    }
                    _ => x0.clone(),
                };
                // The first-order exponential-integrator coefficients are DDIM's at η = 0.
                z = ddim_step(schedule, t, s, 0.0).apply(z, d, ancestral, &device);
                history = Some((x0, h));
            }
        }
    }
    let last = ddpm_step(schedule, 1, cfg.ddpm_variance);
    for _ in 0..cfg.extra_steps {
        let x0 = guided(model, z.clone(), 1, cfg.guidance, shape);
        z = last.apply(z, x0, ancestral, &device);
    }
    z
}

/// [`sample`] from fresh z_T ~ N(0, I) of shape `[n, z_dim]` drawn from `rng` (before the
/// ancestral noise), on `device`.
///
/// # Panics
/// As [`sample`].
pub fn sample_n<M: X0Predictor + ?Sized>(
    model: &M,
    schedule: &Schedule,
    cfg: &SamplerConfig,
    shape: [usize; 2],
    device: &Device,
    rng: &mut Rng,
) -> Tensor<2> {
    let noise = nn::standard_normal(rng, shape, device);
    sample(model, schedule, cfg, noise, rng)
}

/// The guided prediction f(∅) + w·(f(s) − f(∅)), skipping the branch that w = 1 or w = 0 does
/// not need, so that those two cost one evaluation and are exactly that branch's output.
fn guided<M: X0Predictor + ?Sized>(model: &M, z: Tensor<2>, t: usize, w: f64, shape: [usize; 2]) -> Tensor<2> {
    let x0 = if w == 1.0 {
        model.predict_x0(z, t, true)
    } else if w == 0.0 {
        model.predict_x0(z, t, false)
    } else {
        let uncond = model.predict_x0(z.clone(), t, false);
        let cond = model.predict_x0(z, t, true);
        uncond.clone() + (cond - uncond).mul_scalar(w)
    };
    assert_eq!(x0.dims(), shape, "X0Predictor returned {:?} for latents {shape:?}", x0.dims());
    x0
}

/// λ_t = ½·log(ᾱ_t/(1 − ᾱ_t)): −∞ at ᾱ = 0, +∞ at ᾱ = 1.
fn log_snr_half(schedule: &Schedule, t: usize) -> f64 {
    let ab = schedule.alpha_bar(t);
    0.5 * (ab.ln() - (1.0 - ab).ln())
}

/// One update z_next = z·z + x0·x̂₀ + sigma·ξ.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Step {
    z: f64,
    x0: f64,
    sigma: f64,
}

impl Step {
    fn apply(self, z: Tensor<2>, x0: Tensor<2>, ancestral: &mut AncestralNoise, device: &Device) -> Tensor<2> {
        let mean = z.clone().mul_scalar(self.z) + x0.mul_scalar(self.x0);
        if self.sigma > 0.0 {
            mean + ancestral(z.dims(), device).mul_scalar(self.sigma)
        } else {
            mean
        }
    }
}

/// The DDPM update from t to t − 1 (t ≥ 1), posterior-mean form; no noise at t = 1.
fn ddpm_step(schedule: &Schedule, t: usize, variance: DdpmVariance) -> Step {
    let (ab_t, ab_prev, beta) = (schedule.alpha_bar(t), schedule.alpha_bar(t - 1), schedule.beta(t));
    let var = match variance {
        _ if t == 1 => 0.0,
        DdpmVariance::Beta => beta,
        DdpmVariance::Posterior => beta * (1.0 - ab_prev) / (1.0 - ab_t),
    };
    Step {
        z: schedule.alpha(t).sqrt() * (1.0 - ab_prev) / (1.0 - ab_t),
        x0: ab_prev.sqrt() * beta / (1.0 - ab_t),
        sigma: var.sqrt(),
    }
}

/// The DDIM update from t to s < t (t ≥ 1, so 1 − ᾱ_t > 0; s < T, so ᾱ_s > 0).
fn ddim_step(schedule: &Schedule, t: usize, s: usize, eta: f64) -> Step {
    let (ab_t, ab_s) = (schedule.alpha_bar(t), schedule.alpha_bar(s));
    let sigma = eta * ((1.0 - ab_s) / (1.0 - ab_t) * (1.0 - ab_t / ab_s)).sqrt();
    // ε̂ = (z − √ᾱ_t·x̂₀)/√(1 − ᾱ_t), expanded into z and x̂₀; the max guards rounding at η = 1.
    let z = (1.0 - ab_s - sigma * sigma).max(0.0).sqrt() / (1.0 - ab_t).sqrt();
    Step {
        z,
        x0: ab_s.sqrt() - z * ab_t.sqrt(),
        sigma,
    }
}

/// N(0, I) of `shape` whose rows are split into `rngs.len()` equal consecutive groups, group k
/// drawn from `rngs[k]` alone.
fn group_noise(rngs: &mut [Rng], shape: [usize; 2], device: &Device) -> Tensor<2> {
    let [rows, z] = shape;
    assert!(
        !rngs.is_empty() && rows.is_multiple_of(rngs.len()),
        "{} generators do not split {rows} latents",
        rngs.len()
    );
    if rngs.len() == 1 {
        return nn::standard_normal(&mut rngs[0], shape, device);
    }
    let per = rows / rngs.len();
    Tensor::cat(rngs.iter_mut().map(|r| nn::standard_normal(r, [per, z], device)).collect(), 0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::diffusion::schedule::{AlphaBarMode, BetaSchedule, ScheduleConfig};

    fn schedule(mode: AlphaBarMode, zero_terminal_snr: bool) -> Schedule {
        Schedule::new(&ScheduleConfig {
            mode,
            zero_terminal_snr,
            ..Default::default()
        })
        .unwrap()
    }

    #[test]
    fn ddpm_coefficients_are_the_references_epsilon_form() {
        for (mode, ztsnr) in [
            (AlphaBarMode::Reference, false),
            (AlphaBarMode::Correct, false),
            (AlphaBarMode::Correct, true),
        ] {
            let s = schedule(mode, ztsnr);
            for t in 1..=s.steps() {
                let step = ddpm_step(&s, t, DdpmVariance::Beta);
                let (ab, a, b) = (s.alpha_bar(t), s.alpha(t), s.beta(t));
                // (1/√α)(z − β/√(1−ᾱ)·ε̂), ε̂ = (z − √ᾱ·x̂₀)/√(1−ᾱ): coefficients of z and x̂₀.
                let z = (1.0 - b / (1.0 - ab)) / a.sqrt();
                let x0 = b * ab.sqrt() / ((1.0 - ab) * a.sqrt());
                if a > 0.0 {
                    assert!(
                        (step.z - z).abs() < 1e-9 && (step.x0 - x0).abs() < 1e-9,
                        "{mode:?} t = {t}: {step:?} vs ({z}, {x0})"
                    );
                } else {
                    // α_T = 0 (zero terminal SNR): the ε-form divides by 0; its limit is z_{T−1} = √ᾱ_{T−1}·x̂₀.
                    assert_eq!(step.z, 0.0);
                    assert!((step.x0 - s.alpha_bar(t - 1).sqrt()).abs() < 1e-12);
                }
                assert_eq!(step.sigma, if t == 1 { 0.0 } else { b.sqrt() });
            }
        }
    }

    #[test]
    fn reference_last_step_averages_latent_and_prediction() {
        let s = schedule(AlphaBarMode::Reference, false);
        let step = ddpm_step(&s, 1, DdpmVariance::Beta);
        assert!((step.z - 0.5).abs() < 1e-4 && (step.x0 - 0.5).abs() < 1e-4, "{step:?}");
        let correct = ddpm_step(&schedule(AlphaBarMode::Correct, false), 1, DdpmVariance::Beta);
        assert_eq!(correct.z, 0.0);
        assert!((correct.x0 - 1.0).abs() < 1e-9);
    }

    #[test]
    fn ddim_at_eta_one_over_every_step_is_ddpm_with_posterior_variance() {
        for (mode, ztsnr) in [(AlphaBarMode::Correct, false), (AlphaBarMode::Correct, true)] {
            let s = schedule(mode, ztsnr);
            for t in 1..=s.steps() {
                let ddim = ddim_step(&s, t, t - 1, 1.0);
                let ddpm = ddpm_step(&s, t, DdpmVariance::Posterior);
                for (a, b) in [(ddim.z, ddpm.z), (ddim.x0, ddpm.x0), (ddim.sigma, ddpm.sigma)] {
                    assert!((a - b).abs() < 1e-9, "t = {t}: {ddim:?} vs {ddpm:?}");
                }
            }
        }
    }

    #[test]
    fn trailing_timesteps_start_at_t() {
        let s = schedule(AlphaBarMode::Correct, true);
        let ddim = |steps| SamplerConfig {
            kind: SamplerKind::Ddim,
            steps,
            extra_steps: 0,
            ..Default::default()
        };
        assert_eq!(ddim(Some(10)).timesteps(&s), vec![100, 90, 80, 70, 60, 50, 40, 30, 20, 10, 0]);
        assert_eq!(ddim(Some(3)).timesteps(&s), vec![100, 67, 33, 0]);
        assert_eq!(ddim(Some(1)).timesteps(&s), vec![100, 0]);
        assert_eq!(ddim(None).timesteps(&s), (0..=100).rev().collect::<Vec<_>>());
        let odd = Schedule::new(&ScheduleConfig {
            steps: 7,
            betas: BetaSchedule::Cosine { s: 0.008 },
            mode: AlphaBarMode::Correct,
            zero_terminal_snr: false,
        })
        .unwrap();
        for m in 1..=7 {
            let ts = ddim(Some(m)).timesteps(&odd);
            assert_eq!(ts.len(), m + 1);
            assert_eq!(ts[0], 7);
            assert!(ts.windows(2).all(|w| w[0] > w[1]), "{ts:?}");
        }
    }

    #[test]
    fn evaluations_count_steps_extras_and_guidance_branches() {
        let s = schedule(AlphaBarMode::Reference, false);
        assert_eq!(SamplerConfig::default().evaluations(&s), 105);
        let cfg = SamplerConfig {
            kind: SamplerKind::DpmSolverPp2M,
            steps: Some(10),
            extra_steps: 0,
            guidance: 0.5,
            ..Default::default()
        };
        assert_eq!(cfg.evaluations(&s), 20);
        assert_eq!(
            SamplerConfig {
                guidance: 0.0,
                ..cfg.clone()
            }
            .evaluations(&s),
            10
        );
        assert_eq!(SamplerConfig { extra_steps: 2, ..cfg }.evaluations(&s), 24);
    }

    #[test]
    fn validate_names_the_field() {
        let s = schedule(AlphaBarMode::Correct, true);
        let ddim = SamplerConfig {
            kind: SamplerKind::Ddim,
            ..Default::default()
        };
        let bad = [
            (
                SamplerConfig {
                    steps: Some(0),
                    ..ddim.clone()
                },
                "`steps` = 0",
            ),
            (
                SamplerConfig {
                    steps: Some(101),
                    ..ddim.clone()
                },
                "`steps` = 101",
            ),
            (
                SamplerConfig {
                    steps: Some(50),
                    ..Default::default()
                },
                "\"ddpm\"",
            ),
            (SamplerConfig { eta: 1.5, ..ddim.clone() }, "`eta`"),
            (SamplerConfig { eta: -0.1, ..ddim.clone() }, "`eta`"),
            (
                SamplerConfig {
                    eta: 0.5,
                    ..Default::default()
                },
                "`eta`",
            ),
            (
                SamplerConfig {
                    guidance: f64::NAN,
                    ..ddim.clone()
                },
                "`guidance`",
            ),
        ];
        for (cfg, field) in bad {
            let msg = cfg.validate(&s).unwrap_err().to_string();
            assert!(msg.contains(field), "{msg:?} does not name {field:?}");
        }
        for ok in [
            SamplerConfig::default(),
            SamplerConfig {
                steps: Some(100),
                ..Default::default()
            },
            SamplerConfig {
                steps: Some(1),
                eta: 1.0,
                ..ddim.clone()
            },
            SamplerConfig { guidance: -2.0, ..ddim },
        ] {
            ok.validate(&s).unwrap();
        }
    }

    #[test]
    fn config_reads_from_toml() {
        let cfg: SamplerConfig =
            toml::from_str("kind = \"dpmpp-2m\"\nsteps = 10\nguidance = 0.5\nddpm_variance = \"posterior\"\n").unwrap();
        assert_eq!(cfg.kind, SamplerKind::DpmSolverPp2M);
        assert_eq!(cfg.steps, Some(10));
        assert_eq!(cfg.ddpm_variance, DdpmVariance::Posterior);
        assert_eq!(cfg.extra_steps, 5);
        assert!(toml::from_str::<SamplerConfig>("sampler = \"ddim\"\n").is_err());
    }
}
