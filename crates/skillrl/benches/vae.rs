//! One skill-VAE training step (forward, backward, Adam update) at the reference shapes:
//! batch 128, H = 30, bidirectional GRU with 256 hidden units, z = 16, autoregressive decoder,
//! maze2d dimensions (state 4, action 2); with the thesis' 2 encoder layers and the code's 4.
//! Throughput is in FLOPs (bench/peer/README.md).

use std::hint::black_box;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use skillrl::skill::SkillVaeConfig;

#[path = "setup/vae.rs"]
mod vae_setup;

use vae_setup::VaeStep;

fn vae_step(c: &mut Criterion) {
    let mut group = c.benchmark_group("vae_train_step");
    group.sample_size(10);
    for layers in [2, 4] {
        let cfg = SkillVaeConfig {
            encoder_layers: layers,
            ..SkillVaeConfig::default()
        };
        let mut step = VaeStep::new(&cfg);
        group.throughput(Throughput::Elements(vae_setup::train_flops(&cfg)));
        group.bench_function(format!("b128_h30_gru256x{layers}_bidir_z16"), |b| b.iter(|| black_box(step.run())));
    }
    group.finish();
}

criterion_group!(benches, vae_step);
criterion_main!(benches);
