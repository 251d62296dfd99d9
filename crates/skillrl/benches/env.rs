//! Environment throughput: raw maze2d physics steps, D4RL env steps, and dataset generation.
//!
//! Targets (issue "Foundation"): ≥ 10M env steps/s on one core; generating and writing
//! maze2d-large-v1 (4M rows) in ≤ 30 s (the write half lives in `dataset_io`).

use std::hint::black_box;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use rand::RngExt;
use skillrl::env::collect::{CollectOptions, collect};
use skillrl::env::maze2d::physics::{self, Profile, State};
use skillrl::env::{Env, Task};
use skillrl::rng;

const STEPS: usize = 100_000;

/// Random actions held for 20 steps, so the ball travels and hits walls as learned policies do.
fn actions() -> Vec<[f64; 2]> {
    let mut rng = rng::seeded(0);
    let mut a = [0.0; 2];
    (0..STEPS)
        .map(|t| {
            if t.is_multiple_of(20) {
                a = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
            }
            a
        })
        .collect()
}

fn env_steps(c: &mut Criterion) {
    let task = Task::from_id("maze2d-large-v1").unwrap();
    let acts = actions();
    let mut group = c.benchmark_group("maze2d-large");
    group.throughput(Throughput::Elements(STEPS as u64));
    for profile in [Profile::Mj2, Profile::Mj3] {
        let layout = task.maze.layout();
        group.bench_function(format!("physics_step/{}", profile.name()), |b| {
            b.iter(|| {
                let mut s = State {
                    pos: [1.0, 1.0],
                    vel: [0.0, 0.0],
                };
                for a in &acts {
                    s = physics::step(&layout, profile, s, *a).0;
                }
                black_box(s)
            })
        });
    }
    group.bench_function("env_step/mj2", |b| {
        let mut env = task.make_env(Profile::Mj2);
        let mut obs = [0.0; 4];
        env.reset(&mut rng::seeded(0), &mut obs);
        b.iter(|| {
            let mut ret = 0.0;
            for a in &acts {
                ret += env.step(a, &mut obs).reward;
            }
            black_box(ret)
        })
    });
    group.finish();
}

fn generation(c: &mut Criterion) {
    let task = Task::from_id("maze2d-large-v1").unwrap();
    let mut group = c.benchmark_group("collect");
    group.sample_size(10);
    group.throughput(Throughput::Elements(task.dataset_samples as u64));
    group.bench_function("maze2d-large-v1/4M", |b| {
        let opts = CollectOptions::for_task(&task, 0);
        b.iter(|| black_box(collect(&task, &opts, &mut |_| {}).unwrap().rows()))
    });
    group.finish();
}

criterion_group!(benches, env_steps, generation);
criterion_main!(benches);
