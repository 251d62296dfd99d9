//! One skill-VAE training step (forward, backward, Adam update) at the reference shapes:
//! batch 128, H = 30, bidirectional GRU with 256 hidden units, z = 16, autoregressive decoder,
//! maze2d dimensions (state 4, action 2); with the thesis' 2 encoder layers and the code's 4.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use skillrl::nn::{self, OptimConfig, Optimizer};
use skillrl::rng;
use skillrl::skill::{SkillVae, SkillVaeConfig};

const BATCH: usize = 128;
const H: usize = 30;
const OBS: usize = 4;
const ACT: usize = 2;

fn vae_step(c: &mut Criterion) {
    let device = nn::device();
    let mut group = c.benchmark_group("vae_train_step");
    group.sample_size(10);
    let mut r = rng::seeded(0);
    let states = nn::standard_normal::<3>(&mut r, [BATCH, H + 1, OBS], &device);
    let actions = nn::standard_normal::<3>(&mut r, [BATCH, H, ACT], &device).clamp(-1.0, 1.0);
    for layers in [2, 4] {
        let cfg = SkillVaeConfig {
            encoder_layers: layers,
            ..SkillVaeConfig::default()
        };
        let mut model = Some(SkillVae::new(&cfg, OBS, ACT, 0, &device).unwrap());
        let mut optim = Optimizer::new(OptimConfig::adam(5e-5)).unwrap();
        group.bench_function(format!("b128_h30_gru256x{layers}_bidir_z16"), |b| {
            b.iter(|| {
                let m = model.take().unwrap();
                let eps = nn::standard_normal::<2>(&mut r, [BATCH, cfg.z_dim], &device);
                let loss = m.loss(states.clone(), actions.clone(), eps).total;
                let (m, stats) = optim.step(m, loss);
                model = Some(m);
                black_box(stats.loss)
            })
        });
    }
    group.finish();
}

criterion_group!(benches, vae_step);
criterion_main!(benches);
