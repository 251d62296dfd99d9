//! The diffusion samplers against an exact denoiser.
//!
//! The data are 2-D Gaussian mixtures conditioned on a discrete state c ∈ {0, 1}; the
//! unconditional distribution is their 50/50 mixture. For a mixture the posterior mean
//! E[x₀ | x_t] is known in closed form, so the model below is the Bayes-optimal x₀-predictor of
//! the forward process the schedule defines, and any distributional error of the samples is the
//! sampler's (its discretisation, its start distribution), never a network's.
//!
//! Statistical checks compare against the exact mixture: the fraction of samples nearest to
//! each mode (reference fractions from 200 000 exact draws, since the components' tails overlap
//! a little), the mean, and the covariance. Tolerances are Z_TOL standard errors, estimated from
//! the sample itself (binomial for fractions, s/√n for means, the spread of the centred
//! products for covariances), plus an allowance for the sampler's own bias where one is stated.

use std::cell::Cell;

use rand::RngExt;
use rand_distr::{Distribution, StandardNormal};
use skillrl::diffusion::{
    AlphaBarMode, BetaSchedule, DdpmVariance, SamplerConfig, SamplerKind, Schedule, ScheduleConfig, X0Predictor, sample,
};
use skillrl::nn::{self, Device, Tensor};
use skillrl::rng::{self, Rng};

/// One isotropic Gaussian component.
#[derive(Debug, Clone, Copy)]
struct Component {
    weight: f64,
    mean: [f64; 2],
    std: f64,
}

const fn comp(weight: f64, mean: [f64; 2], std: f64) -> Component {
    Component { weight, mean, std }
}

/// c = 0: two modes; c = 1: two other modes, far enough from the first two that nearest-mode
/// assignment is nearly unambiguous.
const MIXTURES: [[Component; 2]; 2] = [
    [comp(0.3, [-2.0, 0.0], 0.3), comp(0.7, [2.0, 1.0], 0.5)],
    [comp(0.6, [0.0, -3.0], 0.4), comp(0.4, [-1.0, 3.0], 0.3)],
];

fn conditional(c: usize) -> Vec<Component> {
    MIXTURES[c].to_vec()
}

fn unconditional() -> Vec<Component> {
    MIXTURES
        .iter()
        .flatten()
        .map(|k| Component {
            weight: 0.5 * k.weight,
            ..*k
        })
        .collect()
}

fn modes(mix: &[Component]) -> Vec<[f64; 2]> {
    mix.iter().map(|k| k.mean).collect()
}

/// E[x₀ | x_t = x] for x₀ ~ `mix` and x_t = √ᾱ·x₀ + √(1 − ᾱ)·ε: per component
/// x_t | k ~ N(√ᾱ·μ_k, v_k·I) with v_k = ᾱσ_k² + 1 − ᾱ, and E[x₀ | x_t, k] = μ_k + √ᾱ·σ_k²/v_k·(x − √ᾱ·μ_k).
fn posterior_mean(mix: &[Component], ab: f64, x: [f64; 2]) -> [f64; 2] {
    let sa = ab.sqrt();
    let terms: Vec<(f64, [f64; 2])> = mix
        .iter()
        .map(|k| {
            let v = ab * k.std * k.std + 1.0 - ab;
            let d = [x[0] - sa * k.mean[0], x[1] - sa * k.mean[1]];
            // log of weight × 2-D normal density, up to a constant shared by all components.
            let log_p = k.weight.ln() - v.ln() - (d[0] * d[0] + d[1] * d[1]) / (2.0 * v);
            let g = sa * k.std * k.std / v;
            (log_p, [k.mean[0] + g * d[0], k.mean[1] + g * d[1]])
        })
        .collect();
    let max = terms.iter().map(|t| t.0).fold(f64::NEG_INFINITY, f64::max);
    let (mut norm, mut out) = (0.0, [0.0; 2]);
    for (log_p, m) in &terms {
        let r = (log_p - max).exp();
        norm += r;
        out[0] += r * m[0];
        out[1] += r * m[1];
    }
    [out[0] / norm, out[1] / norm]
}

/// The exact x₀-predictor for rows whose conditions are `conds`, counting calls per branch.
struct Exact {
    alpha_bar: Vec<f64>,
    conds: Vec<usize>,
    mixtures: [Vec<Component>; 2],
    uncond: Vec<Component>,
    cond_calls: Cell<usize>,
    uncond_calls: Cell<usize>,
}

impl Exact {
    fn new(schedule: &Schedule, conds: Vec<usize>) -> Self {
        Exact {
            alpha_bar: (0..=schedule.steps()).map(|t| schedule.alpha_bar(t)).collect(),
            conds,
            mixtures: [conditional(0), conditional(1)],
            uncond: unconditional(),
            cond_calls: Cell::new(0),
            uncond_calls: Cell::new(0),
        }
    }

    /// The prediction on the host, row by row.
    fn host(&self, z: &[[f64; 2]], t: usize, conditioned: bool) -> Vec<[f64; 2]> {
        assert!((1..self.alpha_bar.len()).contains(&t), "t = {t} outside 1..=T");
        z.iter()
            .zip(&self.conds)
            .map(|(x, &c)| {
                let mix = if conditioned { &self.mixtures[c] } else { &self.uncond };
                posterior_mean(mix, self.alpha_bar[t], *x)
            })
            .collect()
    }
}

impl X0Predictor for Exact {
    fn predict_x0(&self, z_t: Tensor<2>, t: usize, conditioned: bool) -> Tensor<2> {
        let calls = if conditioned { &self.cond_calls } else { &self.uncond_calls };
        calls.set(calls.get() + 1);
        let device = z_t.device();
        let z = rows(z_t);
        assert_eq!(z.len(), self.conds.len());
        from_rows(&self.host(&z, t, conditioned), &device)
    }
}

/// A model whose two branches are swapped.
struct Swapped<'a>(&'a Exact);

impl X0Predictor for Swapped<'_> {
    fn predict_x0(&self, z_t: Tensor<2>, t: usize, conditioned: bool) -> Tensor<2> {
        self.0.predict_x0(z_t, t, !conditioned)
    }
}

fn rows(t: Tensor<2>) -> Vec<[f64; 2]> {
    assert_eq!(t.dims()[1], 2);
    nn::to_vec(t).chunks(2).map(|r| [f64::from(r[0]), f64::from(r[1])]).collect()
}

fn from_rows(r: &[[f64; 2]], device: &Device) -> Tensor<2> {
    let flat: Vec<f32> = r.iter().flat_map(|x| [x[0] as f32, x[1] as f32]).collect();
    nn::tensor_from(&flat, [r.len(), 2], device)
}

fn draw(mix: &[Component], rng: &mut Rng) -> [f64; 2] {
    let u: f64 = rng.random();
    let mut acc = 0.0;
    let k = mix
        .iter()
        .find(|k| {
            acc += k.weight;
            u < acc
        })
        .unwrap_or(&mix[mix.len() - 1]);
    let (e0, e1): (f64, f64) = (StandardNormal.sample(rng), StandardNormal.sample(rng));
    [k.mean[0] + k.std * e0, k.mean[1] + k.std * e1]
}

fn schedule(mode: AlphaBarMode, zero_terminal_snr: bool) -> Schedule {
    Schedule::new(&ScheduleConfig {
        steps: 100,
        betas: BetaSchedule::Linear { start: 1e-4, end: 0.02 },
        mode,
        zero_terminal_snr,
    })
    .unwrap()
}

/// Moments and nearest-mode fractions of a sample, with their standard errors.
#[derive(Debug)]
struct Stats {
    fractions: Vec<f64>,
    mean: [f64; 2],
    /// (xx, xy, yy)
    cov: [f64; 3],
    mean_se: [f64; 2],
    cov_se: [f64; 3],
}

fn nearest(x: [f64; 2], modes: &[[f64; 2]]) -> usize {
    let d = |m: &[f64; 2]| (x[0] - m[0]).powi(2) + (x[1] - m[1]).powi(2);
    (0..modes.len()).min_by(|&a, &b| d(&modes[a]).total_cmp(&d(&modes[b]))).unwrap()
}

fn stats(points: &[[f64; 2]], modes: &[[f64; 2]]) -> Stats {
    let n = points.len() as f64;
    let mut fractions = vec![0.0; modes.len()];
    for &p in points {
        fractions[nearest(p, modes)] += 1.0 / n;
    }
    let mean = [0, 1].map(|i| points.iter().map(|p| p[i]).sum::<f64>() / n);
    let pairs = [(0, 0), (0, 1), (1, 1)];
    let products: Vec<Vec<f64>> = pairs
        .iter()
        .map(|&(i, j)| points.iter().map(|p| (p[i] - mean[i]) * (p[j] - mean[j])).collect())
        .collect();
    let avg = |v: &[f64]| v.iter().sum::<f64>() / n;
    let se = |v: &[f64]| {
        let m = avg(v);
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0) / n).sqrt()
    };
    let cov = [0, 1, 2].map(|k| avg(&products[k]));
    Stats {
        fractions,
        mean,
        cov,
        mean_se: [cov[0].sqrt() / n.sqrt(), cov[2].sqrt() / n.sqrt()],
        cov_se: [0, 1, 2].map(|k| se(&products[k])),
    }
}

/// The exact mean and covariance (xx, xy, yy) of a mixture.
fn moments(mix: &[Component]) -> ([f64; 2], [f64; 3]) {
    let mean = [0, 1].map(|i| mix.iter().map(|k| k.weight * k.mean[i]).sum::<f64>());
    let second = |i: usize, j: usize| {
        mix.iter()
            .map(|k| k.weight * (k.mean[i] * k.mean[j] + if i == j { k.std * k.std } else { 0.0 }))
            .sum::<f64>()
            - mean[i] * mean[j]
    };
    (mean, [second(0, 0), second(0, 1), second(1, 1)])
}

/// Nearest-mode fractions of 200 000 exact draws (standard error ≤ 0.0012).
fn exact_fractions(mix: &[Component], modes: &[[f64; 2]]) -> Vec<f64> {
    let mut rng = rng::stream(7, 99);
    let points: Vec<[f64; 2]> = (0..200_000).map(|_| draw(mix, &mut rng)).collect();
    stats(&points, modes).fractions
}

const N: usize = 4000;

/// N rows of condition 0 then N of condition 1.
fn conds() -> Vec<usize> {
    (0..2 * N).map(|i| i / N).collect()
}

/// z_T ~ N(0, I).
fn gaussian_start(seed: u64, device: &Device) -> Tensor<2> {
    nn::standard_normal(&mut rng::stream(seed, 1), [2 * N, 2], device)
}

/// z_T drawn from the forward process' exact marginal q(z_T | c) = ∫ q(z_T | x₀) p(x₀ | c): what
/// the reverse process should start from when ᾱ_T > 0.
fn exact_start(schedule: &Schedule, seed: u64, device: &Device) -> Tensor<2> {
    let mut rng = rng::stream(seed, 2);
    let ab = schedule.alpha_bar(schedule.steps());
    let start: Vec<[f64; 2]> = conds()
        .iter()
        .map(|&c| {
            let x0 = draw(&MIXTURES[c], &mut rng);
            let (e0, e1): (f64, f64) = (StandardNormal.sample(&mut rng), StandardNormal.sample(&mut rng));
            [
                ab.sqrt() * x0[0] + (1.0 - ab).sqrt() * e0,
                ab.sqrt() * x0[1] + (1.0 - ab).sqrt() * e1,
            ]
        })
        .collect();
    from_rows(&start, device)
}

/// Standard errors allowed between a sample statistic and its exact value. Each check would
/// fail with probability 6·10⁻⁵ for an exact sampler; with fixed seeds the outcome is fixed, and
/// this is the margin against a change of seed or of floating-point order.
const Z_TOL: f64 = 4.0;

/// A sampler's allowed bias on top of the statistical tolerance.
#[derive(Debug, Clone, Copy)]
struct Bias {
    /// On each nearest-mode fraction.
    fraction: f64,
    /// On each mean coordinate.
    mean: f64,
    /// On each covariance entry, relative to the exact value.
    cov_rel: f64,
}

/// DDPM over all T = 100 steps: its discretisation bias is below the sampling error of N = 4000
/// (the largest error observed is 2.2 SE, and ancestral sampling with the exact posterior mean is
/// consistent as β → 0), so it gets none.
const NO_BIAS: Bias = Bias {
    fraction: 0.0,
    mean: 0.0,
    cov_rel: 0.0,
};

/// The 10-step deterministic samplers' allowances, from the convergence study in
/// `deterministic_samplers_converge_to_the_mixture` (the same start noise gives errors that shrink
/// to the sampling error as the steps grow) and the largest errors seen at 10 steps, rounded up.
/// The worst case is the zero-terminal-SNR schedule: the first step jumps from λ = −∞ to
/// ᾱ_90 = 0.024 holding x̂₀ at the prior mean (all a t = T prediction can be), and the coarse
/// steps after it contract the modes. DDIM there loses 13% of the total variance and up to 21%
/// of one covariance entry (the within-mode spread of y for c = 0), and shifts ≈ 2 points of
/// weight to the heavier mode; DPM-Solver++ inherits the first-order first step and corrects the
/// rest, losing 6% of the total variance and ≈ 10% of an entry at most.
const DDIM_10_BIAS: Bias = Bias {
    fraction: 0.03,
    mean: 0.15,
    cov_rel: 0.25,
};

/// See [`DDIM_10_BIAS`].
const DPM_10_BIAS: Bias = Bias {
    fraction: 0.03,
    mean: 0.15,
    cov_rel: 0.12,
};

/// Asserts that `points` match `mix` within the statistical tolerance plus `bias`, and prints the
/// comparison (see it with `--nocapture`).
fn check(label: &str, points: &[[f64; 2]], mix: &[Component], bias: Bias) {
    let modes = modes(mix);
    let got = stats(points, &modes);
    let want_f = exact_fractions(mix, &modes);
    let (want_m, want_c) = moments(mix);
    let n = points.len() as f64;
    println!(
        "{label}: fractions {:.4?} (exact {:.4?}), mean {:.3?} (exact {:.3?}), cov {:.3?} (exact {:.3?})",
        got.fractions, want_f, got.mean, want_m, got.cov, want_c
    );
    let within = |what: String, g: f64, w: f64, tol: f64| {
        assert!((g - w).abs() <= tol, "{label}: {what} {g:.4} vs {w:.4} (tolerance {tol:.4})");
    };
    for (k, (&g, &w)) in got.fractions.iter().zip(&want_f).enumerate() {
        within(
            format!("mode {k} fraction"),
            g,
            w,
            Z_TOL * (w * (1.0 - w) / n).sqrt() + bias.fraction,
        );
    }
    for (i, ((&g, &w), &se)) in got.mean.iter().zip(&want_m).zip(&got.mean_se).enumerate() {
        within(format!("mean[{i}]"), g, w, Z_TOL * se + bias.mean);
    }
    for (k, ((&g, &w), &se)) in got.cov.iter().zip(&want_c).zip(&got.cov_se).enumerate() {
        within(format!("cov[{k}]"), g, w, Z_TOL * se + bias.cov_rel * w.abs());
    }
}

/// The largest |error|/SE of the nearest-mode fractions.
fn fraction_z(points: &[[f64; 2]], mix: &[Component]) -> f64 {
    let modes = modes(mix);
    let got = stats(points, &modes).fractions;
    let want = exact_fractions(mix, &modes);
    let n = points.len() as f64;
    got.iter()
        .zip(&want)
        .map(|(g, w)| (g - w).abs() / (w * (1.0 - w) / n).sqrt())
        .fold(0.0, f64::max)
}

fn ddpm(variance: DdpmVariance) -> SamplerConfig {
    SamplerConfig {
        kind: SamplerKind::Ddpm,
        ddpm_variance: variance,
        extra_steps: 0,
        ..Default::default()
    }
}

fn few_steps(kind: SamplerKind, steps: usize) -> SamplerConfig {
    SamplerConfig {
        kind,
        steps: Some(steps),
        extra_steps: 0,
        ..Default::default()
    }
}

/// Samples both conditions (rows 0..N condition 0, N..2N condition 1) and checks each.
fn check_conditionals(label: &str, schedule: &Schedule, cfg: &SamplerConfig, start: Tensor<2>, bias: Bias) {
    let model = Exact::new(schedule, conds());
    let out = rows(sample(&model, schedule, cfg, start, &mut rng::stream(11, 3)));
    assert_eq!(model.cond_calls.get(), cfg.evaluations(schedule));
    assert_eq!(model.uncond_calls.get(), 0);
    for c in 0..2 {
        check(&format!("{label} c={c}"), &out[c * N..(c + 1) * N], &conditional(c), bias);
    }
}

#[test]
fn reference_schedule_terminal_alpha_bar() {
    // The schedule the reference trains and samples with; its signal leak follows from ᾱ_T.
    let s = schedule(AlphaBarMode::Reference, false);
    let b1 = 1e-4;
    assert_eq!(s.alpha_bar(1), (1.0 - b1) * (1.0 - b1));
    assert_eq!(s.alpha_bar(0), 1.0 - b1);
    let ab = s.alpha_bar(100);
    println!(
        "reference T = 100: ᾱ_T = {ab:.6}, √ᾱ_T = {:.4}, SNR_T = {:.4}",
        ab.sqrt(),
        s.snr(100)
    );
    // reference-spec §3.3: ᾱ_T = 0.3635, √ᾱ_T = 0.603, SNR_T = 0.571.
    assert!((ab - 0.3635).abs() < 5e-5, "ᾱ_T = {ab}");
    assert!((ab.sqrt() - 0.603).abs() < 5e-4);
    assert!((s.snr(100) - 0.571).abs() < 5e-4);
}

#[test]
fn ddpm_recovers_the_mixture() {
    let device = nn::device();
    let ztsnr = schedule(AlphaBarMode::Correct, true);
    let linear = schedule(AlphaBarMode::Correct, false);
    for (name, variance) in [("β", DdpmVariance::Beta), ("β̃", DdpmVariance::Posterior)] {
        let cfg = ddpm(variance);
        check_conditionals(&format!("ztsnr ddpm {name}"), &ztsnr, &cfg, gaussian_start(5, &device), NO_BIAS);
        // ᾱ_T = 0.366 here: start from q(z_T | c), not N(0, I) (see `signal_leak_...`).
        check_conditionals(
            &format!("linear ddpm {name}"),
            &linear,
            &cfg,
            exact_start(&linear, 5, &device),
            NO_BIAS,
        );
    }
}

#[test]
fn ten_step_samplers_recover_the_mixture() {
    let device = nn::device();
    let ztsnr = schedule(AlphaBarMode::Correct, true);
    let linear = schedule(AlphaBarMode::Correct, false);
    for (name, kind, bias) in [
        ("ddim", SamplerKind::Ddim, DDIM_10_BIAS),
        ("dpm++2m", SamplerKind::DpmSolverPp2M, DPM_10_BIAS),
    ] {
        let cfg = few_steps(kind, 10);
        check_conditionals(&format!("ztsnr {name} 10"), &ztsnr, &cfg, gaussian_start(5, &device), bias);
        check_conditionals(&format!("linear {name} 10"), &linear, &cfg, exact_start(&linear, 5, &device), bias);
    }
}

/// The relative error of the total variance (trace of the covariance), the largest over both
/// conditions: the statistic the deterministic samplers' discretisation error shows in most.
fn variance_error(schedule: &Schedule, cfg: &SamplerConfig, start: &Tensor<2>) -> f64 {
    let model = Exact::new(schedule, conds());
    let out = rows(sample(&model, schedule, cfg, start.clone(), &mut rng::stream(11, 3)));
    (0..2)
        .map(|c| {
            let mix = conditional(c);
            let got = stats(&out[c * N..(c + 1) * N], &modes(&mix));
            let (_, want) = moments(&mix);
            ((got.cov[0] + got.cov[2]) / (want[0] + want[2]) - 1.0).abs()
        })
        .fold(0.0, f64::max)
}

#[test]
fn deterministic_samplers_converge_to_the_mixture() {
    // The start noise is shared by every run, so the differences between step counts are the
    // discretisation error, free of most sampling noise; the floor left is ≈ 1–2% (DDPM's error
    // on the same noise is 0.2–1.1%).
    let device = nn::device();
    let ztsnr = schedule(AlphaBarMode::Correct, true);
    let start = gaussian_start(5, &device);
    let errors = |kind| -> Vec<f64> {
        [5, 10, 20, 50]
            .iter()
            .map(|&m| variance_error(&ztsnr, &few_steps(kind, m), &start))
            .collect()
    };
    let ddim = errors(SamplerKind::Ddim);
    let dpm = errors(SamplerKind::DpmSolverPp2M);
    println!("variance error at 5, 10, 20, 50 steps: ddim {ddim:.4?}, dpm++2m {dpm:.4?}");
    assert!(ddim.windows(2).all(|w| w[0] > w[1]), "DDIM error does not shrink: {ddim:?}");
    assert!(
        dpm[..3].windows(2).all(|w| w[0] > w[1]),
        "DPM-Solver++ error does not shrink: {dpm:?}"
    );
    // Second order pays once the first step's error no longer dominates.
    assert!(
        dpm[1] < ddim[1] && dpm[2] < ddim[2],
        "DPM-Solver++ {dpm:?} not better than DDIM {ddim:?}"
    );
    assert!(
        dpm[3] < 0.03 && ddim[3] < 0.04,
        "not converged at 50 steps: ddim {ddim:?}, dpm++2m {dpm:?}"
    );
    // Converged, they pass the test DDPM passes, with no bias allowance.
    check_conditionals(
        "ztsnr dpm++2m 50",
        &ztsnr,
        &few_steps(SamplerKind::DpmSolverPp2M, 50),
        start.clone(),
        NO_BIAS,
    );
    check_conditionals("ztsnr ddim 100", &ztsnr, &few_steps(SamplerKind::Ddim, 100), start, NO_BIAS);
}

#[test]
fn guidance_one_is_the_conditional_sampler_alone() {
    let device = nn::device();
    let s = schedule(AlphaBarMode::Correct, true);
    let n = 64;
    let noise = nn::standard_normal(&mut rng::stream(3, 1), [n, 2], &device);
    let conds: Vec<usize> = (0..n).map(|i| i % 2).collect();
    for cfg in [
        SamplerConfig {
            extra_steps: 2,
            ..ddpm(DdpmVariance::Beta)
        },
        few_steps(SamplerKind::DpmSolverPp2M, 10),
    ] {
        let model = Exact::new(&s, conds.clone());
        let guided = nn::to_vec(sample(&model, &s, &cfg, noise.clone(), &mut rng::stream(3, 2)));
        assert_eq!(
            model.uncond_calls.get(),
            0,
            "{:?}: w = 1 evaluated the unconditional branch",
            cfg.kind
        );
        assert_eq!(model.cond_calls.get(), cfg.evaluations(&s));
        // w = 0 on a model with swapped branches runs the conditional branch alone: the same
        // numbers bit for bit, ancestral noise included.
        let inner = Exact::new(&s, conds.clone());
        let swapped = SamplerConfig {
            guidance: 0.0,
            ..cfg.clone()
        };
        let alone = nn::to_vec(sample(&Swapped(&inner), &s, &swapped, noise.clone(), &mut rng::stream(3, 2)));
        assert_eq!(guided, alone);
        assert_eq!((inner.cond_calls.get(), inner.uncond_calls.get()), (cfg.evaluations(&s), 0));
        // Any other w evaluates both branches at every step.
        let model = Exact::new(&s, conds.clone());
        let both = SamplerConfig {
            guidance: 0.5,
            ..cfg.clone()
        };
        sample(&model, &s, &both, noise.clone(), &mut rng::stream(3, 2));
        assert_eq!(model.cond_calls.get(), model.uncond_calls.get());
        assert_eq!(model.cond_calls.get() + model.uncond_calls.get(), both.evaluations(&s));
    }
}

#[test]
fn guidance_zero_samples_the_unconditional_mixture() {
    let device = nn::device();
    let s = schedule(AlphaBarMode::Correct, true);
    let cfg = SamplerConfig {
        guidance: 0.0,
        ..ddpm(DdpmVariance::Posterior)
    };
    let model = Exact::new(&s, conds());
    let out = rows(sample(&model, &s, &cfg, gaussian_start(8, &device), &mut rng::stream(8, 3)));
    assert_eq!((model.cond_calls.get(), model.uncond_calls.get()), (0, 100));
    // Both conditions' rows follow the 50/50 mixture of all four modes.
    for c in 0..2 {
        check(
            &format!("ztsnr ddpm w=0 rows of c={c}"),
            &out[c * N..(c + 1) * N],
            &unconditional(),
            NO_BIAS,
        );
    }
}

#[test]
fn ddim_with_eta_zero_is_deterministic_given_the_noise() {
    let device = nn::device();
    let s = schedule(AlphaBarMode::Correct, true);
    let conds: Vec<usize> = (0..256).map(|i| i % 2).collect();
    let noise = nn::standard_normal(&mut rng::stream(4, 1), [256, 2], &device);
    let cfg = few_steps(SamplerKind::Ddim, 10);
    let run = |seed| {
        let mut rng = rng::stream(seed, 2);
        let out = nn::to_vec(sample(&Exact::new(&s, conds.clone()), &s, &cfg, noise.clone(), &mut rng));
        (out, nn::to_vec(nn::standard_normal(&mut rng, [1, 4], &device)))
    };
    let (a, after_a) = run(1);
    let (b, _) = run(2);
    assert_eq!(a, b, "η = 0 output depends on the generator");
    // It draws nothing: the generator is where it was.
    assert_eq!(after_a, nn::to_vec(nn::standard_normal(&mut rng::stream(1, 2), [1, 4], &device)));
}

#[test]
fn ddim_with_eta_one_over_every_step_is_ddpm_with_posterior_variance() {
    // Same coefficients and the same draws in the same order (DDIM draws where σ > 0, which with
    // η = 1 and ᾱ_0 = 1 is every step but the last, as DDPM), so the samples agree path by path,
    // hence in distribution; ddpm_recovers_the_mixture checks that distribution.
    let device = nn::device();
    for s in [schedule(AlphaBarMode::Correct, true), schedule(AlphaBarMode::Correct, false)] {
        let noise = gaussian_start(6, &device);
        let ddim = SamplerConfig {
            eta: 1.0,
            ..few_steps(SamplerKind::Ddim, 100)
        };
        let a = rows(sample(&Exact::new(&s, conds()), &s, &ddim, noise.clone(), &mut rng::stream(6, 2)));
        let b = rows(sample(
            &Exact::new(&s, conds()),
            &s,
            &ddpm(DdpmVariance::Posterior),
            noise,
            &mut rng::stream(6, 2),
        ));
        let diff = a
            .iter()
            .zip(&b)
            .flat_map(|(x, y)| [(x[0] - y[0]).abs(), (x[1] - y[1]).abs()])
            .fold(0.0, f64::max);
        println!("ddim η = 1 vs ddpm β̃: max |Δ| = {diff:.2e}");
        assert!(diff < 1e-4, "max |Δ| = {diff}");
    }
}

#[test]
fn reference_mode_ddpm_is_the_reference_loop() {
    // The reference's update, z_{t−1} = (1/√α_t)(z_t − β_t/√(1 − ᾱ_t)·ε̂) + √β_t·ξ with
    // ε̂ = (z_t − √ᾱ_t·x̂₀)/√(1 − ᾱ_t), on its schedule, with its guidance formula
    // (1 + w')·f(s) − w'·f(∅) at w' = w − 1 and 5 extra noise-free t = 1 steps, in f64 on the host,
    // fed the same draws.
    let device = nn::device();
    let s = schedule(AlphaBarMode::Reference, false);
    let n = 256;
    let conds: Vec<usize> = (0..n).map(|i| i % 2).collect();
    let model = Exact::new(&s, conds);
    let cfg = SamplerConfig {
        guidance: 0.5,
        ..Default::default()
    };
    assert_eq!(
        (cfg.kind, cfg.ddpm_variance, cfg.extra_steps),
        (SamplerKind::Ddpm, DdpmVariance::Beta, 5)
    );
    let noise = nn::standard_normal(&mut rng::stream(9, 1), [n, 2], &device);
    let got = rows(sample(&model, &s, &cfg, noise.clone(), &mut rng::stream(9, 2)));
    assert_eq!(model.cond_calls.get() + model.uncond_calls.get(), cfg.evaluations(&s));

    let code_w = cfg.guidance - 1.0;
    let mut xi = rng::stream(9, 2);
    let mut z = rows(noise);
    let steps = (1..=100).rev().chain(std::iter::repeat_n(1, 5));
    for (i, t) in steps.enumerate() {
        let (ab, a, b) = (s.alpha_bar(t), s.alpha(t), s.beta(t));
        let (fs, fu) = (model.host(&z, t, true), model.host(&z, t, false));
        let noisy = i < 99;
        let draws = if noisy {
            rows(nn::standard_normal(&mut xi, [n, 2], &device))
        } else {
            vec![[0.0; 2]; n]
        };
        for (r, zr) in z.iter_mut().enumerate() {
            for d in 0..2 {
                let x0 = (1.0 + code_w) * fs[r][d] - code_w * fu[r][d];
                let eps = (zr[d] - ab.sqrt() * x0) / (1.0 - ab).sqrt();
                zr[d] = (zr[d] - b / (1.0 - ab).sqrt() * eps) / a.sqrt() + b.sqrt() * draws[r][d];
            }
        }
    }
    let diff = got
        .iter()
        .zip(&z)
        .flat_map(|(x, y)| [(x[0] - y[0]).abs(), (x[1] - y[1]).abs()])
        .fold(0.0, f64::max);
    println!("reference loop vs sampler: max |Δ| = {diff:.2e}");
    assert!(diff < 1e-4, "max |Δ| = {diff}");
}

#[test]
fn signal_leak_of_the_reference_schedule_is_visible() {
    // From N(0, I), the reference's own sampler (DDPM, σ² = β, 5 extra steps) on its schedule
    // (ᾱ_T = 0.3635) puts ≈ 43% of condition 0's mass on the 30% mode: the start ignores the
    // √ᾱ_T·x₀ that training saw at t = T. The same noise through the zero-terminal-SNR schedule
    // lands within the statistical tolerance (ddpm_recovers_the_mixture checks all of it), and
    // the standard product on the same betas (ᾱ_T = 0.366) leaks as much as the reference: the
    // culprit is T = 100 with betas made for T = 1000, not the extra α_0 factor.
    let device = nn::device();
    let runs = [
        ("reference", schedule(AlphaBarMode::Reference, false), SamplerConfig::default()),
        ("correct linear", schedule(AlphaBarMode::Correct, false), ddpm(DdpmVariance::Beta)),
        ("ztsnr", schedule(AlphaBarMode::Correct, true), ddpm(DdpmVariance::Beta)),
    ];
    let z: Vec<f64> = runs
        .iter()
        .map(|(name, s, cfg)| {
            let out = rows(sample(
                &Exact::new(s, conds()),
                s,
                cfg,
                gaussian_start(5, &device),
                &mut rng::stream(11, 3),
            ));
            let z = fraction_z(&out[..N], &conditional(0));
            println!("{name} from N(0, I): condition-0 fractions off by {z:.1} SE");
            z
        })
        .collect();
    assert!(z[0] > 10.0 && z[1] > 10.0, "no visible leak: {z:?}");
    assert!(z[2] < Z_TOL, "zero terminal SNR off by {} SE", z[2]);
}
