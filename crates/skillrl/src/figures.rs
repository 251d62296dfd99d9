//! The thesis' figures, made from a run directory.
//!
//! - [`latents`]: figure 4.3, the latents of the skills that start the dataset's episodes
//!   (posterior means, the "ground truth"), projected on their own two principal axes, beside one
//!   draw from the diffusion prior and one from the VAE's Gaussian prior for each of the same
//!   start states, projected on the same axes. Where the behaviour is multi-modal the diffusion
//!   prior reproduces the clusters and the Gaussian prior smears between them.
//! - [`learning_curves`]: every stage's training and validation loss against the step.

use std::path::Path;

use serde_json::Value;

use crate::data::Chunks;
use crate::diffusion::train::LatentPairs;
use crate::error::{Error, Result};
use crate::nn;
use crate::pipeline::{self, RunConfig, stage};
use crate::plot::{Color, LineChart, LineSeries, Pca, Scatter, ScatterSeries};
use crate::rng;
use crate::run::RunDir;
use crate::train::files;

/// Figure 4.3 for the run in `run_dir` from at most `max_states` episode starts, with `seed`
/// for the choice of episodes and the prior draws.
pub fn latents(run_dir: &Path, max_states: usize, seed: u64) -> Result<Scatter> {
    let cfg: RunConfig = RunDir::open(run_dir)?.config()?;
    let dataset = pipeline::load_dataset(&cfg)?;
    let vae = pipeline::trained_vae(&cfg, run_dir)?;
    let prior = pipeline::trained_prior(&cfg, run_dir, stage::PRIOR)?;
    let chunks = Chunks::new(&dataset, &cfg.vae.chunk_spec())?;
    let mut starts: Vec<usize> = (0..dataset.episodes().len())
        .map(|e| chunks.episode_chunks(e))
        .filter(|r| !r.is_empty())
        .map(|r| r.start)
        .collect();
    if starts.len() > max_states {
        use rand::seq::SliceRandom;
        starts.shuffle(&mut rng::seeded(seed));
        starts.truncate(max_states);
    }
    if starts.len() < 3 {
        return Err(Error::dataset(
            &cfg.dataset,
            format!(
                "only {} episodes are long enough for an H = {} skill",
                starts.len(),
                cfg.vae.model.horizon
            ),
            "use a dataset with more episodes",
        ));
    }
    let device = nn::device();
    let pairs = LatentPairs::encode(&vae, &chunks, &starts, &device);
    let n = pairs.len();
    let z = pairs.z_dim;
    let states = nn::tensor_from(&pairs.conditions, [n, pairs.cond_dim], &device);

    let mut rngs: Vec<rng::Rng> = (0..n as u64).map(|k| rng::stream(seed, k)).collect();
    let diffusion = nn::to_vec(prior.sample(states.clone(), 1, &cfg.sampling.sampler, &mut rngs)?);
    let gaussian = vae
        .prior(states)
        .rsample(nn::standard_normal(&mut rng::stream(seed, n as u64), [n, z], &device));
    let gaussian = nn::to_vec(gaussian);

    let pca = Pca::fit(&pairs.means, n, z, 2);
    let ratio = pca.explained_variance_ratio();
    let mut fig = Scatter::new(
        format!("Latents of the skills at {n} episode starts ({})", cfg.task),
        format!("PC 1 of the posterior latents ({:.0}% of variance)", 100.0 * ratio[0]),
        format!("PC 2 ({:.0}%)", 100.0 * ratio[1]),
    );
    for (k, (name, data)) in [
        ("posterior q(z | τ) (ground truth)", &pairs.means),
        ("diffusion prior p(z | s)", &diffusion),
        ("VAE Gaussian prior p(z | s)", &gaussian),
    ]
    .into_iter()
    .enumerate()
    {
        let mut series = ScatterSeries::from_rows(name, &pca.project(data, n), 2, Color::series(k));
        series.alpha = 0.45;
        fig.series.push(series);
    }
    Ok(fig)
}

/// Every trained stage's loss curves (training loss every `log_every` steps, validation loss
/// at each epoch), one chart per stage, in pipeline order.
pub fn learning_curves(run_dir: &Path) -> Result<Vec<(String, LineChart)>> {
    let cfg: RunConfig = RunDir::open(run_dir)?.config()?;
    let mut charts = Vec::new();
    for &name in cfg.algo.stages() {
        let Some((train, val)) = loss_curves(&run_dir.join(name).join(files::METRICS))? else {
            continue;
        };
        let mut chart = LineChart::new(format!("{}: {name}", cfg.task), "step", "loss");
        chart.series.push(LineSeries::new("training", train, Color::series(0)));
        if !val.is_empty() {
            chart.series.push(LineSeries::new("validation", val, Color::series(1)));
        }
        charts.push((name.to_string(), chart));
    }
    Ok(charts)
}

/// The training loss of every stage across the seeds of one task, algorithm and config: one chart
/// per stage, a line per seed. `runs` holds each seed with its run directory.
pub fn seed_curves(runs: &[(u64, &Path)]) -> Result<Vec<(String, LineChart)>> {
    let Some((_, first)) = runs.first() else {
        return Ok(Vec::new());
    };
    let cfg: RunConfig = RunDir::open(first)?.config()?;
    let mut charts = Vec::new();
    for &name in cfg.algo.stages() {
        let title = format!("{} {}: {name}", cfg.algo.name(), cfg.task);
        let mut chart = LineChart::new(title, "step", "training loss");
        for (k, (seed, dir)) in runs.iter().enumerate() {
            if let Some((train, _)) = loss_curves(&dir.join(name).join(files::METRICS))? {
                chart.series.push(LineSeries::new(format!("seed {seed}"), train, Color::series(k)));
            }
        }
        if !chart.series.is_empty() {
            charts.push((name.to_string(), chart));
        }
    }
    Ok(charts)
}

/// (step, loss) points.
type Curve = Vec<(f64, f64)>;

/// The (step, loss) points of a stage's metrics log, training and validation rows apart; `None`
/// when the stage logs none (the support sets).
fn loss_curves(path: &Path) -> Result<Option<(Curve, Curve)>> {
    if !path.is_file() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let (mut train, mut val) = (Vec::new(), Vec::new());
    for line in text.lines() {
        let row: Value = serde_json::from_str(line).map_err(|e| {
            Error::config(
                format!("{}: a line is not JSON ({e})", path.display()),
                "the metrics file is damaged; retrain the stage to rewrite it",
            )
        })?;
        let (Some(step), Some(loss)) = (row["step"].as_f64(), row["loss"].as_f64()) else {
            continue;
        };
        match row["split"].as_str() {
            Some("val") => val.push((step, loss)),
            _ => train.push((step, loss)),
        }
    }
    Ok(Some((train, val)))
}
