//! Noise schedules of the latent diffusion prior (thesis §2.4, reference-spec.md §3.3), and the
//! two training-side pieces every trainer needs: the forward noising q(z_t | z₀) and the
//! Min-SNR-γ loss weight.
//!
//! A [`Schedule`] is a table of f64 values for t = 0..=T. Everything in it follows from ᾱ_t
//! (`alpha_bar`) and the rule α_t = ᾱ_t/ᾱ_{t−1} (`alpha`), β_t = 1 − α_t (`beta`), which holds for
//! every t ≥ 1 in both [`AlphaBarMode`]s, so the samplers can be written once.
//!
//! # The reference's schedule and its consequences
//!
//! The reference indexes k = 0..T, sets β_0 := β_1 and multiplies from k = 0, so ᾱ_t carries one
//! α factor too many ([`AlphaBarMode::Reference`]). With its T = 100 and the linear 1e-4 → 0.02
//! betas (designed for T = 1000):
//!
//! - ᾱ_1 = (1 − β1)² and ᾱ_0 = α_0 = 1 − β1, not 1: the chain "ends" at a slightly noisy level,
//!   and its last DDPM step returns ≈ ½·z₁ + ½·x̂₀ (the reference's "extra steps" paper over this);
//! - ᾱ_T ≈ 0.3635 (√ᾱ_T ≈ 0.603, SNR_T ≈ 0.571): the forward process is far from pure noise at
//!   t = T, yet sampling starts from N(0, I), a train–test mismatch ("signal leak"). The standard
//!   product ([`AlphaBarMode::Correct`]) does not fix this (ᾱ_T ≈ 0.366); a longer chain, the
//!   cosine schedule or `zero_terminal_snr` does.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::nn::{self, Tensor};

/// The per-step noise variances β_1..β_T before any [`AlphaBarMode`] or zero-terminal-SNR rule.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum BetaSchedule {
    /// β_k = start + (end − start)(k − 1)/(T − 1), k = 1..T (DDPM's; the reference's with 1e-4
    /// and 0.02).
    Linear {
        /// β_1, in (0, 1).
        start: f64,
        /// β_T, in [start, 1).
        end: f64,
    },
    /// Nichol & Dhariwal (2021): ᾱ(t) = f(t)/f(0) with f(t) = cos²(π/2·(t/T + s)/(1 + s)), and
    /// β_k = 1 − ᾱ(k)/ᾱ(k−1) clipped at 0.999 (their clip: the last β would otherwise be 1,
    /// which [`AlphaBarMode::Correct`] with `zero_terminal_snr` does on purpose instead).
    Cosine {
        /// Offset that keeps β_1 from vanishing (0.008 in the paper); finite, ≥ 0.
        s: f64,
    },
}

impl Default for BetaSchedule {
    fn default() -> Self {
        BetaSchedule::Linear { start: 1e-4, end: 0.02 }
    }
}

/// How ᾱ_t is formed from the betas.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum AlphaBarMode {
    /// The reference code's: β_0 := β_1 and ᾱ_t = Π_{k=0}^{t} α_k, so ᾱ_0 = α_0 < 1 and every ᾱ_t
    /// has an extra α_0 factor. For parity with the reference only.
    Reference,
    /// The standard DDPM product ᾱ_t = Π_{k=1}^{t} α_k with ᾱ_0 = 1 (β_0 = 0).
    Correct,
}

/// Which noise schedule, as plain data. Defaults are the reference's (T = 100, linear
/// 1e-4 → 0.02, its ᾱ product, no rescaling); `mode = "correct"` with `zero_terminal_snr = true`
/// is the deliberate fix of its signal leak (see the module docs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScheduleConfig {
    /// Number of diffusion steps T (the reference's default 100; the thesis says 200 in §4.4.4 and
    /// 100 in App. A.3); at least 2.
    pub steps: usize,
    /// The betas before the ᾱ rule.
    pub betas: BetaSchedule,
    /// How ᾱ is formed.
    pub mode: AlphaBarMode,
    /// Rescale √ᾱ_t affinely so that ᾱ_T = 0 exactly while ᾱ_1 is kept (Lin et al. 2024, "Common
    /// diffusion noise schedules and sample steps are flawed", Alg. 1): the chain then ends at
    /// pure noise, which is what sampling from N(0, I) assumes. Needs [`AlphaBarMode::Correct`].
    /// It makes β_T = 1 and SNR_T = 0, so a Min-SNR-weighted loss never trains t = T, where the
    /// best x₀ prediction is the condition's mean latent; every sampler's first step uses that
    /// prediction only scaled by √ᾱ of the step it goes to, which is small.
    pub zero_terminal_snr: bool,
}

impl Default for ScheduleConfig {
    fn default() -> Self {
        ScheduleConfig {
            steps: 100,
            betas: BetaSchedule::default(),
            mode: AlphaBarMode::Reference,
            zero_terminal_snr: false,
        }
    }
}

impl ScheduleConfig {
    /// Checks every value before a schedule is built.
    pub fn validate(&self) -> Result<()> {
        if self.steps < 2 {
            return Err(Error::config(
                format!("diffusion schedule `steps` = {} is below 2", self.steps),
                "set `steps` (T) to at least 2; the reference uses 100",
            ));
        }
        match self.betas {
            BetaSchedule::Linear { start, end } => {
                if !(start.is_finite() && end.is_finite() && start > 0.0 && start <= end && end < 1.0) {
                    return Err(Error::config(
                        format!("diffusion schedule linear betas need 0 < start ≤ end < 1, got start = {start}, end = {end}"),
                        "use start = 1e-4, end = 0.02 (the reference)",
                    ));
                }
            }
            BetaSchedule::Cosine { s } => {
                if !(s.is_finite() && s >= 0.0) {
                    return Err(Error::config(
                        format!("diffusion schedule cosine offset `s` = {s} is not a finite value ≥ 0"),
                        "use s = 0.008 (Nichol & Dhariwal)",
                    ));
                }
            }
        }
        if self.zero_terminal_snr && self.mode == AlphaBarMode::Reference {
            return Err(Error::config(
                "diffusion schedule `zero_terminal_snr` is set with `mode` = \"reference\"; the rescaling keeps ᾱ_1 and needs ᾱ_0 = 1",
                "set `mode` = \"correct\", or `zero_terminal_snr` = false for parity with the reference",
            ));
        }
        Ok(())
    }
}

/// A built noise schedule: f64 tables for t = 0..=T.
#[derive(Debug, Clone, PartialEq)]
pub struct Schedule {
    mode: AlphaBarMode,
    alpha_bar: Vec<f64>,
    beta: Vec<f64>,
}

impl Schedule {
    /// Builds the tables of `cfg` (validated first).
    pub fn new(cfg: &ScheduleConfig) -> Result<Self> {
        cfg.validate()?;
        let t_max = cfg.steps;
        // base[k] = β_k for k = 1..T; index 0 is filled in by the mode below.
        let mut beta = vec![0.0; t_max + 1];
        match cfg.betas {
            BetaSchedule::Linear { start, end } => {
                for (k, b) in beta.iter_mut().enumerate().skip(1) {
                    *b = start + (end - start) * (k - 1) as f64 / (t_max - 1) as f64;
                }
            }
            BetaSchedule::Cosine { s } => {
                let f = |t: usize| {
                    ((t as f64 / t_max as f64 + s) / (1.0 + s) * std::f64::consts::FRAC_PI_2)
                        .cos()
                        .powi(2)
                };
                for (k, b) in beta.iter_mut().enumerate().skip(1) {
                    *b = (1.0 - f(k) / f(k - 1)).min(0.999);
                }
            }
        }
        let mut alpha_bar = vec![1.0; t_max + 1];
        if cfg.mode == AlphaBarMode::Reference {
            beta[0] = beta[1];
            alpha_bar[0] = 1.0 - beta[0];
        }
        for t in 1..=t_max {
            alpha_bar[t] = alpha_bar[t - 1] * (1.0 - beta[t]);
        }
        if cfg.zero_terminal_snr {
            let kept = alpha_bar[1];
            let first = kept.sqrt();
            let last = alpha_bar[t_max].sqrt();
            for ab in alpha_bar.iter_mut().skip(1) {
                *ab = ((ab.sqrt() - last) * first / (first - last)).powi(2);
            }
            // Exact, not a rounding residue: samplers branch on ᾱ_T = 0 (λ_T = −∞).
            alpha_bar[t_max] = 0.0;
            alpha_bar[1] = kept;
            for t in 1..=t_max {
                beta[t] = 1.0 - alpha_bar[t] / alpha_bar[t - 1];
            }
        }
        Ok(Schedule {
            mode: cfg.mode,
            alpha_bar,
            beta,
        })
    }

    /// T, the number of diffusion steps.
    pub fn steps(&self) -> usize {
        self.alpha_bar.len() - 1
    }

    /// How ᾱ was formed.
    pub fn mode(&self) -> AlphaBarMode {
        self.mode
    }

    /// ᾱ_t, t = 0..=T. ᾱ_0 is 1 in [`AlphaBarMode::Correct`] and α_0 = 1 − β_1 in
    /// [`AlphaBarMode::Reference`].
    ///
    /// # Panics
    /// If t > T.
    pub fn alpha_bar(&self, t: usize) -> f64 {
        self.alpha_bar[t]
    }

    /// β_t, t = 0..=T; for t ≥ 1 it equals 1 − ᾱ_t/ᾱ_{t−1} (up to rounding). β_0 is the
    /// reference's β_0 := β_1 in Reference mode and 0 in Correct mode.
    ///
    /// # Panics
    /// If t > T.
    pub fn beta(&self, t: usize) -> f64 {
        self.beta[t]
    }

    /// α_t = 1 − β_t, t = 0..=T.
    ///
    /// # Panics
    /// If t > T.
    pub fn alpha(&self, t: usize) -> f64 {
        1.0 - self.beta[t]
    }

    /// SNR(t) = ᾱ_t/(1 − ᾱ_t): +∞ at t = 0 in Correct mode, 0 at t = T with zero terminal SNR.
    ///
    /// # Panics
    /// If t > T.
    pub fn snr(&self, t: usize) -> f64 {
        let ab = self.alpha_bar[t];
        ab / (1.0 - ab)
    }

    /// The x₀-prediction Min-SNR-γ loss weight min(SNR(t), γ) (Hang et al. 2023; the reference's
    /// γ = 5). It is 0 at t = T with zero terminal SNR: that step carries no information about
    /// z₀, so its loss is dropped.
    ///
    /// # Panics
    /// If t > T.
    pub fn min_snr_weight(&self, t: usize, gamma: f64) -> f64 {
        self.snr(t).min(gamma)
    }

    /// The forward process z_t = √ᾱ_t·z₀ + √(1 − ᾱ_t)·ε for a batch: `z0` and `eps` are `[N, Z]`,
    /// `t[i]` ∈ 0..=T is row i's step. The result is on `z0`'s device and carries `z0`'s and
    /// `eps`'s autodiff graphs, if any.
    ///
    /// # Panics
    /// If `t.len()` is not N, the shapes differ, or some t > T.
    pub fn noise(&self, z0: Tensor<2>, eps: Tensor<2>, t: &[usize]) -> Tensor<2> {
        let [n, _] = z0.dims();
        assert_eq!(eps.dims(), z0.dims(), "Schedule::noise: z0 and eps shapes differ");
        assert_eq!(t.len(), n, "Schedule::noise: {} steps for {n} rows", t.len());
        let device = z0.device();
        let signal: Vec<f32> = t.iter().map(|&t| self.alpha_bar[t].sqrt() as f32).collect();
        let noise: Vec<f32> = t.iter().map(|&t| (1.0 - self.alpha_bar[t]).sqrt() as f32).collect();
        z0 * nn::tensor_from(&signal, [n, 1], &device) + eps * nn::tensor_from(&noise, [n, 1], &device)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn schedule(steps: usize, betas: BetaSchedule, mode: AlphaBarMode, zero_terminal_snr: bool) -> Schedule {
        Schedule::new(&ScheduleConfig {
            steps,
            betas,
            mode,
            zero_terminal_snr,
        })
        .unwrap()
    }

    #[test]
    fn reference_mode_matches_the_documented_numbers() {
        let s = Schedule::new(&ScheduleConfig::default()).unwrap();
        assert_eq!(s.steps(), 100);
        let b1: f64 = 1e-4;
        assert_eq!(s.beta(0), b1);
        assert_eq!(s.alpha_bar(0), 1.0 - b1);
        assert_eq!(s.alpha_bar(1), (1.0 - b1) * (1.0 - b1));
        assert!((s.beta(100) - 0.02).abs() < 1e-15);
        // reference-spec §3.3 (T = 100 is checked in tests/diffusion_sampler.rs): T = 200 gives ᾱ_T = 0.132.
        let long = schedule(200, BetaSchedule::default(), AlphaBarMode::Reference, false);
        assert!((long.alpha_bar(200) - 0.132).abs() < 5e-4, "T = 200: ᾱ_T = {}", long.alpha_bar(200));
    }

    #[test]
    fn correct_mode_starts_at_one_and_keeps_the_product_rule() {
        let s = schedule(100, BetaSchedule::default(), AlphaBarMode::Correct, false);
        assert_eq!(s.alpha_bar(0), 1.0);
        assert_eq!(s.beta(0), 0.0);
        assert_eq!(s.alpha_bar(1), 1.0 - 1e-4);
        assert_eq!(s.snr(0), f64::INFINITY);
        assert_eq!(s.min_snr_weight(0, 5.0), 5.0);
        for t in 1..=100 {
            let ratio = s.alpha_bar(t) / s.alpha_bar(t - 1);
            assert!((ratio - s.alpha(t)).abs() < 1e-14, "t = {t}");
        }
        // The standard product leaks about as much signal as the reference's at T = 100.
        assert!((s.alpha_bar(100) - 0.3635 / (1.0 - 1e-4)).abs() < 5e-5);
    }

    #[test]
    fn zero_terminal_snr_ends_at_pure_noise_and_keeps_the_first_step() {
        for betas in [BetaSchedule::default(), BetaSchedule::Cosine { s: 0.008 }] {
            let plain = schedule(100, betas, AlphaBarMode::Correct, false);
            let s = schedule(100, betas, AlphaBarMode::Correct, true);
            assert_eq!(s.alpha_bar(100), 0.0);
            assert_eq!(s.snr(100), 0.0);
            assert_eq!(s.min_snr_weight(100, 5.0), 0.0);
            assert!((s.beta(100) - 1.0).abs() < 1e-15);
            assert_eq!(s.alpha_bar(0), 1.0);
            assert!((s.alpha_bar(1) - plain.alpha_bar(1)).abs() < 1e-15);
            for t in 1..=100 {
                assert!(s.alpha_bar(t) < s.alpha_bar(t - 1), "{betas:?}: ᾱ not decreasing at t = {t}");
                assert!((0.0..=1.0).contains(&s.beta(t)));
                assert!((s.alpha_bar(t) - s.alpha_bar(t - 1) * s.alpha(t)).abs() < 1e-14);
            }
        }
    }

    #[test]
    fn cosine_betas_are_clipped_and_follow_the_closed_form() {
        let s = schedule(50, BetaSchedule::Cosine { s: 0.008 }, AlphaBarMode::Correct, false);
        let f = |t: f64| ((t / 50.0 + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2).cos().powi(2);
        for t in 1..50 {
            assert!((s.alpha_bar(t) - f(t as f64) / f(0.0)).abs() < 1e-12, "t = {t}");
        }
        // f(T) = 0 would make β_T = 1; the clip leaves 0.999.
        assert_eq!(s.beta(50), 0.999);
        assert!(s.alpha_bar(50) > 0.0);
    }

    #[test]
    fn noise_uses_each_rows_step() {
        let s = schedule(10, BetaSchedule::default(), AlphaBarMode::Correct, true);
        let dev = nn::device();
        let z0 = nn::tensor_from(&[1.0, 2.0, -1.0, 0.5, 3.0, -2.0], [3, 2], &dev);
        let eps = nn::tensor_from(&[0.5, -0.5, 2.0, 1.0, -1.0, 0.25], [3, 2], &dev);
        let t = [0, 4, 10];
        let got = nn::to_vec(s.noise(z0.clone(), eps.clone(), &t));
        let (z0, eps) = (nn::to_vec(z0), nn::to_vec(eps));
        for (i, &g) in got.iter().enumerate() {
            let ab = s.alpha_bar(t[i / 2]);
            let want = ab.sqrt() * f64::from(z0[i]) + (1.0 - ab).sqrt() * f64::from(eps[i]);
            assert!((f64::from(g) - want).abs() < 1e-6, "element {i}: {g} vs {want}");
        }
        // t = 0 is the clean latent, t = T (zero terminal SNR) pure noise.
        assert_eq!(&got[..2], &z0[..2]);
        assert_eq!(&got[4..], &eps[4..]);
    }

    #[test]
    fn validate_names_the_field() {
        let bad = [
            (
                ScheduleConfig {
                    steps: 1,
                    ..Default::default()
                },
                "steps",
            ),
            (
                ScheduleConfig {
                    betas: BetaSchedule::Linear { start: 0.0, end: 0.02 },
                    ..Default::default()
                },
                "start",
            ),
            (
                ScheduleConfig {
                    betas: BetaSchedule::Linear { start: 0.1, end: 0.01 },
                    ..Default::default()
                },
                "start ≤ end",
            ),
            (
                ScheduleConfig {
                    betas: BetaSchedule::Cosine { s: f64::NAN },
                    ..Default::default()
                },
                "`s`",
            ),
            (
                ScheduleConfig {
                    zero_terminal_snr: true,
                    ..Default::default()
                },
                "zero_terminal_snr",
            ),
        ];
        for (cfg, field) in bad {
            let msg = cfg.validate().unwrap_err().to_string();
            assert!(msg.contains(field), "{msg:?} does not name {field:?}");
            assert!(Schedule::new(&cfg).is_err());
        }
    }

    #[test]
    fn config_reads_from_toml_and_rejects_unknown_fields() {
        let cfg: ScheduleConfig =
            toml::from_str("steps = 200\nmode = \"correct\"\nzero_terminal_snr = true\n[betas]\nkind = \"cosine\"\ns = 0.008\n").unwrap();
        assert_eq!(cfg.steps, 200);
        assert_eq!(cfg.betas, BetaSchedule::Cosine { s: 0.008 });
        assert_eq!(cfg.mode, AlphaBarMode::Correct);
        cfg.validate().unwrap();
        assert!(toml::from_str::<ScheduleConfig>("step = 200\n").is_err());
        assert!(toml::from_str::<ScheduleConfig>("[betas]\nkind = \"linear\"\nstart = 1e-4\nend = 0.02\nextra = 1\n").is_err());
    }
}
