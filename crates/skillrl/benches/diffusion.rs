//! The diffusion prior at decision-time shapes: 100 states (episodes) × 50 latents, z = 16,
//! maze2d's 4-dim state, the reference's denoiser widths.
//!
//! - `denoiser_forward`: one network evaluation for all 5000 latents, through the shared
//!   condition/time terms vs the plain per-sample call on repeated rows (what the reference does);
//! - `prior_sample`: a whole draw of the 5000 latents with the reference's DDPM (100 steps + 5
//!   extra), DDIM with 10 steps and DPM-Solver++(2M) with 10 steps. Latents/s = 5000 / time;
//!   the throughput criterion prints is in FLOPs (bench/peer/README.md);
//! - `norm_gelu_50xd`: the fused LayerNorm–FiLM–GELU pass ([`nn::norm_gelu::forward`]) on one
//!   state's 50 latents at each of the denoiser's widths, 22 of which a sampling step runs.

use std::hint::black_box;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use skillrl::diffusion::{Bound, SamplerConfig, SamplerKind, X0Predictor};
use skillrl::nn::{self, Tensor};
use skillrl::rng;

#[path = "setup/prior.rs"]
mod prior_setup;

use prior_setup::{DenoiserMacs, S, SAMPLES, STATES, Z};

fn denoiser_forward(c: &mut Criterion) {
    let device = nn::device();
    let net = prior_setup::denoiser(&device);
    let states = prior_setup::states(&device);
    let z = nn::standard_normal::<2>(&mut rng::seeded(1), [STATES * SAMPLES, Z], &device);
    let mut group = c.benchmark_group("denoiser_forward_100x50");
    group.sample_size(20);
    group.bench_function("shared_conditioning", |b| {
        b.iter(|| {
            let bound = Bound::new(&net, states.clone());
            black_box(nn::to_vec(bound.predict_x0(z.clone(), 50, true)))
        })
    });
    let repeated = states
        .clone()
        .unsqueeze_dim::<3>(1)
        .repeat_dim(1, SAMPLES)
        .reshape([STATES * SAMPLES, S]);
    let t = Tensor::<1>::full([STATES * SAMPLES], 50.0, &device);
    group.bench_function("per_sample", |b| {
        b.iter(|| black_box(nn::to_vec(net.predict(z.clone(), repeated.clone(), t.clone(), None))))
    });
    group.finish();
}

fn prior_sample(c: &mut Criterion) {
    let device = nn::device();
    let prior = prior_setup::prior(&device);
    let states = prior_setup::states(&device);
    let macs = DenoiserMacs::reference();
    let samplers = [
        ("ddpm100_extra5", SamplerConfig::default()),
        (
            "ddim10",
            SamplerConfig {
                kind: SamplerKind::Ddim,
                steps: Some(10),
                extra_steps: 0,
                ..SamplerConfig::default()
            },
        ),
        (
            "dpmpp2m10",
            SamplerConfig {
                kind: SamplerKind::DpmSolverPp2M,
                steps: Some(10),
                extra_steps: 0,
                ..SamplerConfig::default()
            },
        ),
    ];
    let mut group = c.benchmark_group("prior_sample_100x50");
    group.sample_size(10);
    for (name, sampler) in samplers {
        group.throughput(Throughput::Elements(
            macs.sample_flops(STATES, sampler.evaluations(prior.schedule())),
        ));
        group.bench_function(name, |b| {
            b.iter(|| {
                let mut rngs: Vec<_> = (0..STATES as u64).map(rng::seeded).collect();
                black_box(nn::to_vec(prior.sample(states.clone(), SAMPLES, &sampler, &mut rngs).unwrap()))
            })
        });
    }
    group.finish();
}

fn norm_gelu(c: &mut Criterion) {
    let mut group = c.benchmark_group("norm_gelu_50xd");
    for d in [8, 16, 32, 128] {
        let wave = |n: usize, f: f32| -> Vec<f32> { (0..n).map(|i| (i as f32 * f).sin()).collect() };
        let (x, gamma, beta, scale, shift) = (wave(SAMPLES * d, 0.37), wave(d, 0.1), wave(d, 0.2), wave(d, 0.3), wave(d, 0.4));
        group.throughput(Throughput::Elements((SAMPLES * d) as u64));
        group.bench_function(format!("d{d}"), |b| {
            b.iter(|| {
                black_box(nn::norm_gelu::forward(
                    black_box(&x),
                    d,
                    [&gamma, &beta],
                    Some(([&scale, &shift], 1)),
                ))
            })
        });
    }
    group.finish();
}

criterion_group!(benches, denoiser_forward, prior_sample, norm_gelu);
criterion_main!(benches);
