//! Forward + backward of the skill encoder's GRU at the reference shapes (reference-spec §2.1):
//! B = 128, T = 30, hidden 256, bidirectional, 2 and 4 layers, input 256 + 2 (state embedding and
//! the maze2d action). Ours (`skillrl::nn::gru`, fused gates) against burn's own `BiGru` stacked to
//! the same depth. framework-bench.md's W2 used input 6; the `in6` cases repeat that shape.
//!
//! The loss is Σ out ⊙ R for a fixed random R, and the input requires a gradient (in the encoder it
//! is a learned embedding). Run with `RAYON_NUM_THREADS=2 cargo bench -p skillrl --bench gru`;
//! criterion's filter picks cases, e.g. `-- 2layers`.

use std::hint::black_box;
use std::time::Duration;

use burn::nn::{BiGru, BiGruConfig};
use criterion::{Criterion, SamplingMode, criterion_group, criterion_main};
use skillrl::nn::gru::GruConfig;
use skillrl::nn::{self, Device, Module, Tensor};

const BATCH: usize = 128;
const TIME: usize = 30;
const HIDDEN: usize = 256;

/// burn's bidirectional GRU stacked `layers` deep, each layer reading the previous one's 2H outputs.
fn burn_stack(input: usize, layers: usize, device: &Device) -> Vec<BiGru> {
    (0..layers)
        .map(|l| BiGruConfig::new(if l == 0 { input } else { 2 * HIDDEN }, HIDDEN, true).init(device))
        .collect()
}

fn burn_forward(stack: &[BiGru], x: Tensor<3>) -> Tensor<3> {
    stack.iter().fold(x, |x, layer| layer.forward(x, None).0)
}

fn bench(c: &mut Criterion) {
    let device = nn::device();
    let mut rng = skillrl::rng::seeded(0);
    let weights = nn::standard_normal(&mut rng, [BATCH, TIME, 2 * HIDDEN], &device);

    let mut group = c.benchmark_group("gru");
    group
        .sample_size(10)
        .sampling_mode(SamplingMode::Flat)
        .warm_up_time(Duration::from_secs(2))
        .measurement_time(Duration::from_secs(8));
    for (input, tag) in [(HIDDEN + 2, "in258"), (6, "in6")] {
        let x = nn::standard_normal(&mut rng, [BATCH, TIME, input], &device).require_grad();
        for layers in [2, 4] {
            if tag == "in6" && layers == 4 {
                continue;
            }
            let ours = nn::init_seeded(&device, 1, |d| {
                GruConfig::new(input, HIDDEN, layers, true).init(d).expect("valid config")
            });
            group.bench_function(format!("ours/{layers}layers/{tag}/fwd_bwd"), |b| {
                b.iter(|| {
                    let (out, _) = ours.forward(x.clone(), None);
                    black_box((out * weights.clone()).sum().backward())
                })
            });
            let stack = nn::init_seeded(&device, 1, |d| burn_stack(input, layers, d));
            group.bench_function(format!("burn/{layers}layers/{tag}/fwd_bwd"), |b| {
                b.iter(|| {
                    let out = burn_forward(&stack, x.clone());
                    black_box((out * weights.clone()).sum().backward())
                })
            });
            if tag == "in258" && layers == 2 {
                // Forward alone, off the autodiff device: no graph is recorded.
                let (x, ours, stack) = (x.clone().detach().without_autodiff(), ours.valid(), stack.valid());
                group.bench_function(format!("ours/{layers}layers/{tag}/fwd"), |b| {
                    b.iter(|| black_box(nn::to_vec(ours.forward(x.clone(), None).0.sum())))
                });
                group.bench_function(format!("burn/{layers}layers/{tag}/fwd"), |b| {
                    b.iter(|| black_box(nn::to_vec(burn_forward(&stack, x.clone()).sum())))
                });
            }
        }
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
