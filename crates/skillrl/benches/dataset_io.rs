//! D4RL HDF5 I/O on a maze2d-large-sized dataset: 4M rows of observations (4), actions (2),
//! rewards, terminals, timeouts and infos/goal|qpos|qvel (2 each), written with the default gzip
//! level 4 and read back. Run with `cargo bench -p skillrl --bench dataset_io`.

use std::hint::black_box;
use std::path::Path;
use std::time::Duration;

use criterion::{Criterion, SamplingMode, criterion_group, criterion_main};
use skillrl::data::d4rl::{self, SaveOptions};
use skillrl::data::{Dataset, DatasetParts, Matrix};

const ROWS: usize = 4_000_000;

/// A deterministic maze2d-like dataset: smooth trajectories with noise in the low bits, so deflate
/// sees data about as compressible as a real point-mass log.
fn maze2d_like() -> Dataset {
    let mut state: u64 = 0x2545_f491_4f6c_dd1d;
    let mut noise = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 40) as f32 / (1u64 << 24) as f32 - 0.5
    };
    let mut column = |cols: usize, scale: f32| -> Matrix {
        let data = (0..ROWS * cols)
            .map(|i| ((i / cols) as f32 * 1e-3 + (i % cols) as f32).sin() * scale + 0.01 * noise())
            .collect();
        Matrix::new(cols, data)
    };
    let observations = column(4, 3.0);
    let actions = column(2, 1.0);
    let goal = column(2, 3.0);
    let qpos = column(2, 3.0);
    let qvel = column(2, 5.0);
    let mut parts = DatasetParts {
        observations: Some(observations),
        actions: Some(actions),
        rewards: (0..ROWS).map(|i| f32::from(i % 7 == 0)).collect(),
        terminals: vec![false; ROWS],
        timeouts: (0..ROWS).map(|i| i % 800 == 799).collect(),
        ..DatasetParts::default()
    };
    parts.infos.insert("goal".into(), goal);
    parts.infos.insert("qpos".into(), qpos);
    parts.infos.insert("qvel".into(), qvel);
    Dataset::new(parts, Path::new("synthetic maze2d")).expect("valid dataset")
}

fn dataset_io(c: &mut Criterion) {
    let dataset = maze2d_like();
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("maze2d_4m.hdf5");
    let opts = SaveOptions::default();
    d4rl::save(&dataset, &path, &opts).expect("save");
    let size = std::fs::metadata(&path).expect("written").len();
    println!(
        "maze2d-like 4M rows: {:.1} MB on disk at gzip level {}",
        size as f64 / 1e6,
        opts.compression_level
    );

    let mut group = c.benchmark_group("d4rl_4m_rows");
    // One iteration per sample (each takes seconds): ten samples are ten saves and ten loads.
    group
        .sample_size(10)
        .sampling_mode(SamplingMode::Flat)
        .measurement_time(Duration::from_secs(30))
        .warm_up_time(Duration::from_secs(1));
    group.bench_function("save", |b| b.iter(|| d4rl::save(black_box(&dataset), &path, &opts).expect("save")));
    group.bench_function("load", |b| b.iter(|| black_box(d4rl::load(&path).expect("load"))));
    group.finish();
}

criterion_group!(benches, dataset_io);
criterion_main!(benches);
