//! Latent support sets: for every chunk's outcome state s_{t+H}, n latents proposed by a sampler
//! of p(z | s_{t+H}), the candidates the batch-constrained TD target maximises over (thesis
//! Alg. 3 lines 5–10; reference-spec.md §4, §9 item 8). The same kind of set at each chunk's
//! first state s_t ([`Anchor::Start`]) feeds the optional conservative term of
//! [`QLearnerConfig::conservative`](super::QLearnerConfig::conservative).
//!
//! - [`SupportSource::Diffusion`] (LDCQ): the latent diffusion prior p_ψ(z | s) with a sampler.
//! - [`SupportSource::GaussianPrior`] (BCQ-H): the skill VAE's conditional Gaussian prior,
//!   z ~ N(μ_ω(s), σ_ω(s)).
//!
//! # Precomputed, not resampled
//!
//! The thesis draws fresh latents at every iteration; the reference draws 1000 per next state
//! once and reuses them (a random 100-subset per batch). A draw costs a full reverse process, so
//! resampling inside the loop would multiply the Q stage's cost by the sampler's evaluations
//! (10 to 105 denoiser passes per latent). Here the sets are drawn **once**, `samples` per state
//! (default 100, the size the reference's target actually uses), and every batch uses each
//! sampled chunk's whole set.
//!
//! # Reproducible per chunk
//!
//! Chunk i's latents come from stream i of the generation seed alone ([`rng::stream`]): its set is
//! the same whatever the generation batch size, and whether or not generation was interrupted
//! and resumed with another batch size.
//!
//! # Files
//!
//! Two files in the stage directory:
//!
//! - [`SUPPORT_FILE`]: a 64-byte header ([`MAGIC`], then chunks, samples and z_dim as u64 LE,
//!   zero padding) followed by chunks × samples × z_dim IEEE binary16 (f16) values, little
//!   endian, chunk-major. f16 halves the bytes of f32 (maze2d-large at stride 1: 4 M chunks × 100
//!   × 16 latents is 12.8 GB in f16) at a relative rounding error of 2^-11, far below the spread of
//!   any sampler's draws.
//! - [`META_FILE`]: JSON naming what the set was generated from (source, sampler, seed, a hash
//!   of the model's weights and of the conditioning states) and how many chunks are done.
//!
//! Generation writes one batch of chunks at a time in place into the preallocated data file,
//! syncs it, and only then advances `done` in the metadata, which is replaced atomically. A run
//! killed at any point therefore leaves a metadata file whose `done` chunks are all on disk; the
//! next call resumes from there (later bytes, perhaps half written, are rewritten). A set made
//! from another model, seed, sampler or dataset is refused rather than silently reused.
//!
//! Reading gathers rows from the file (positioned reads), so the set need not fit in memory: the
//! operating system's page cache keeps it in RAM when it does.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use half::f16;
use serde::{Deserialize, Serialize};

use crate::data::Chunks;
use crate::diffusion::sampler::SamplerKind;
use crate::diffusion::{LatentPrior, SamplerConfig};
use crate::error::{Error, Result};
use crate::fsio;
use crate::nn::{self, Module, Tensor};
use crate::rng::{self, Rng};
use crate::skill::SkillVae;

/// The data file's name inside the stage directory.
pub const SUPPORT_FILE: &str = "support.f16";
/// The metadata file's name inside the stage directory.
pub const META_FILE: &str = "support.json";
/// Start of [`SUPPORT_FILE`].
pub const MAGIC: &[u8; 8] = b"SKRLSUP1";
/// Bytes before the first latent of [`SUPPORT_FILE`].
const HEADER: u64 = 64;
/// The largest finite f16.
const F16_MAX: f32 = 65504.0;

/// Where candidate latents come from: p(z | s) as a sampler.
#[derive(Debug, Clone, Copy)]
pub enum SupportSource<'a> {
    /// The latent diffusion prior p_ψ(z | s), drawn with this sampler (LDCQ).
    Diffusion(&'a LatentPrior, &'a SamplerConfig),
    /// The skill VAE's prior N(μ_ω(s), σ_ω(s)) (BCQ-H; N(0, I) for a VAE without a learned prior).
    GaussianPrior(&'a SkillVae),
}

impl SupportSource<'_> {
    /// Latent size.
    pub fn z_dim(&self) -> usize {
        match self {
            SupportSource::Diffusion(prior, _) => prior.net().z_dim(),
            SupportSource::GaussianPrior(vae) => vae.z_dim(),
        }
    }

    /// A short name: `diffusion` or `gaussian-prior`.
    pub fn name(&self) -> &'static str {
        match self {
            SupportSource::Diffusion(..) => "diffusion",
            SupportSource::GaussianPrior(_) => "gaussian-prior",
        }
    }

    /// Checks that the source can condition on `obs_dim`-dimensional states, with a sampler
    /// that fits the prior's schedule.
    pub fn validate(&self, obs_dim: usize) -> Result<()> {
        if let SupportSource::Diffusion(prior, sampler) = self {
            if prior.net().cond_dim() != obs_dim {
                return Err(Error::config(
                    format!(
                        "the diffusion prior takes {} condition features, the states have {obs_dim}",
                        prior.net().cond_dim()
                    ),
                    "LDCQ's latents come from the state-conditioned prior (the `prior` stage, no goal)",
                ));
            }
            sampler.validate(prior.schedule())?;
        }
        Ok(())
    }

    /// `samples` latents for each row of `states` `[N, S]`, as `[N·samples, Z]` grouped by row, on
    /// the states' device without autodiff.
    ///
    /// The rows are split into `rngs.len()` equal consecutive groups, and a group's draws come
    /// from its generator alone (as [`LatentPrior::sample`]), so a group's latents do not depend
    /// on the other groups of the batch.
    ///
    /// # Panics
    /// If `rngs` is empty or its length does not divide N.
    pub fn sample(&self, states: Tensor<2>, samples: usize, rngs: &mut [Rng]) -> Result<Tensor<2>> {
        // The draws run off autodiff, as `LatentPrior::sample`'s do: a support set's thousands of
        // prior evaluations on the autodiff device would make every later Q update crawl.
        let states = states.without_autodiff();
        match self {
            SupportSource::Diffusion(prior, sampler) => prior.sample(states, samples, sampler, rngs),
            SupportSource::GaussianPrior(vae) => {
                let [n, _] = states.dims();
                assert!(
                    !rngs.is_empty() && n.is_multiple_of(rngs.len()),
                    "{} generators do not split {n} states",
                    rngs.len()
                );
                let (z, device) = (vae.z_dim(), states.device());
                let rows = n / rngs.len() * samples;
                let eps: Vec<Tensor<2>> = rngs.iter_mut().map(|r| nn::standard_normal(r, [rows, z], &device)).collect();
                let prior = vae.valid().prior(states);
                let repeat = |t: Tensor<2>| t.unsqueeze_dim::<3>(1).repeat_dim(1, samples).reshape([n * samples, z]);
                Ok(repeat(prior.mean) + repeat(prior.std) * Tensor::cat(eps, 0))
            }
        }
    }

    /// A hash of the weights the draws depend on: the denoiser, or the VAE's prior head.
    fn model_hash(&self) -> u64 {
        let params = match self {
            SupportSource::Diffusion(prior, _) => nn::named_params(prior.net()),
            SupportSource::GaussianPrior(vae) => vae.prior.as_ref().map(nn::named_params).unwrap_or_default(),
        };
        let mut h = Fnv::new();
        for (path, dims, values) in &params {
            h.bytes(path.as_bytes());
            dims.iter().for_each(|&d| h.bytes(&(d as u64).to_le_bytes()));
            values.iter().for_each(|v| h.bytes(&v.to_bits().to_le_bytes()));
        }
        h.0
    }
}

/// How support sets are generated. Plain data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SupportConfig {
    /// Latents per next state, at least 1 (default 100: the reference precomputes 1000 and
    /// subsamples 100 per target; here all of them serve every target).
    pub samples: usize,
    /// The diffusion sampler (ignored by the Gaussian prior). Default DDIM with 10 steps, η = 0,
    /// no extra steps, w = 1: 10 evaluations per latent where the reference's DDPM takes 105.
    pub sampler: SamplerConfig,
    /// Chunks per generation batch (`batch_size × samples` latents per denoiser pass); each batch
    /// is one resumable block on disk. Does not change the latents.
    pub batch_size: usize,
}

impl Default for SupportConfig {
    fn default() -> Self {
        SupportConfig {
            samples: 100,
            sampler: SamplerConfig {
                kind: SamplerKind::Ddim,
                steps: Some(10),
                extra_steps: 0,
                ..SamplerConfig::default()
            },
            batch_size: 64,
        }
    }
}

impl SupportConfig {
    /// `samples` and `batch_size` at least 1. (The sampler is checked against the prior's
    /// schedule by [`SupportSource::validate`].)
    pub fn validate(&self) -> Result<()> {
        if self.samples == 0 {
            return Err(Error::config(
                "support `samples` is 0",
                "draw at least one latent per next state, e.g. samples = 100",
            ));
        }
        if self.batch_size == 0 {
            return Err(Error::config(
                "support `batch_size` is 0",
                "generate at least one chunk's set per batch, e.g. batch_size = 64",
            ));
        }
        Ok(())
    }
}

/// What a support-generation progress display is told after every batch.
#[derive(Debug, Clone, Copy)]
pub struct SupportProgress {
    /// Chunks whose sets are on disk.
    pub done: usize,
    /// Chunks in all.
    pub total: usize,
    /// Latents generated per second by this call so far.
    pub latents_per_s: f64,
}

/// Which state of each chunk a support set is drawn at.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Anchor {
    /// s_{t+H}, where the TD target bootstraps.
    #[default]
    Outcome,
    /// s_t, the transition's own state.
    Start,
}

impl Anchor {
    fn state<'a>(self, chunks: &Chunks<'a>, i: usize) -> &'a [f32] {
        match self {
            Anchor::Outcome => chunks.outcome_state(i),
            Anchor::Start => chunks.first_state(i),
        }
    }
}

/// What a set was generated from: a set is reused only for the same key.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct SupportKey {
    /// Absent from sets made before start-state sets existed, which are all outcome sets.
    #[serde(default)]
    anchor: Anchor,
    chunks: usize,
    samples: usize,
    z_dim: usize,
    seed: u64,
    source: String,
    /// The diffusion sampler; `None` for the Gaussian prior.
    sampler: Option<SamplerConfig>,
    model_hash: u64,
    conditions_hash: u64,
}

/// What [`META_FILE`] holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct SupportMeta {
    key: SupportKey,
    /// Chunks 0..done are on disk.
    done: usize,
}

/// A complete support set on disk: `samples` latents of `z_dim` for each of `len` chunks.
#[derive(Debug)]
pub struct SupportSet {
    file: File,
    path: PathBuf,
    key: SupportKey,
    row: Vec<u8>,
}

impl SupportSet {
    /// Generates the support set of every chunk's `anchor` state (the TD target's: the outcome
    /// state) into `dir`, or resumes an interrupted generation there, or opens a finished one;
    /// chunk i's set is drawn from stream i of `seed`. Fails if `dir` holds a set generated from
    /// anything else (see the module docs).
    pub fn build(
        anchor: Anchor,
        chunks: &Chunks<'_>,
        source: &SupportSource<'_>,
        cfg: &SupportConfig,
        seed: u64,
        dir: &Path,
        progress: &mut dyn FnMut(&SupportProgress),
    ) -> Result<SupportSet> {
        cfg.validate()?;
        source.validate(chunks.obs_dim())?;
        let key = SupportKey {
            anchor,
            chunks: chunks.len(),
            samples: cfg.samples,
            z_dim: source.z_dim(),
            seed,
            source: source.name().to_string(),
            sampler: match source {
                SupportSource::Diffusion(_, sampler) => Some((*sampler).clone()),
                SupportSource::GaussianPrior(_) => None,
            },
            model_hash: source.model_hash(),
            conditions_hash: conditions_hash(chunks, anchor),
        };
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let (data_path, meta_path) = (dir.join(SUPPORT_FILE), dir.join(META_FILE));
        let mut done = match read_meta(&meta_path)? {
            Some(meta) if meta.key != key => {
                return Err(Error::config(
                    format!(
                        "{} holds a support set generated from another model, sampler, seed or dataset",
                        dir.display()
                    ),
                    format!("delete {} and {} to regenerate it", data_path.display(), meta_path.display()),
                ));
            }
            Some(meta) if data_file_fits(&data_path, &key) => meta.done.min(key.chunks),
            // No metadata, or a data file that does not match it: start over.
            _ => 0,
        };
        let row_bytes = key.samples * key.z_dim * 2;
        let mut file = if done == 0 {
            create_data_file(&data_path, &key)?
        } else {
            OpenOptions::new()
                .write(true)
                .open(&data_path)
                .map_err(|e| Error::io(&data_path, e))?
        };
        write_meta(&meta_path, &SupportMeta { key: key.clone(), done })?;

        let device = nn::device();
        let started = Instant::now();
        let first = done;
        let mut bytes = Vec::new();
        while done < key.chunks {
            let end = (done + cfg.batch_size).min(key.chunks);
            let states: Vec<f32> = (done..end).flat_map(|i| anchor.state(chunks, i)).copied().collect();
            let states = nn::tensor_from(&states, [end - done, chunks.obs_dim()], &device);
            let mut rngs: Vec<Rng> = (done..end).map(|i| rng::stream(seed, i as u64)).collect();
            let latents = nn::to_vec(source.sample(states, key.samples, &mut rngs)?);
            bytes.clear();
            bytes.reserve(latents.len() * 2);
            for (k, &v) in latents.iter().enumerate() {
                if !(v.is_finite() && v.abs() <= F16_MAX) {
                    return Err(Error::training(
                        format!(
                            "support latent {v} for chunk {} (sample {}) is not a finite value within f16's ±{F16_MAX}",
                            done + k / (key.samples * key.z_dim),
                            k / key.z_dim % key.samples
                        ),
                        "the prior diverged: retrain it (or check its sampler config); the support set on disk so far is kept",
                    ));
                }
                bytes.extend_from_slice(&f16::from_f32(v).to_bits().to_le_bytes());
            }
            let offset = HEADER + (done * row_bytes) as u64;
            file.seek(SeekFrom::Start(offset))
                .and_then(|_| file.write_all(&bytes))
                .and_then(|()| file.sync_data())
                .map_err(|e| Error::io(&data_path, e))?;
            // Only now, with the block on disk, may the metadata say it is done.
            done = end;
            write_meta(&meta_path, &SupportMeta { key: key.clone(), done })?;
            let latents_made = ((done - first) * key.samples) as f64;
            progress(&SupportProgress {
                done,
                total: key.chunks,
                latents_per_s: latents_made / started.elapsed().as_secs_f64().max(1e-9),
            });
        }
        drop(file);
        SupportSet::open(dir)
    }

    /// The finished support set in `dir`.
    pub fn open(dir: &Path) -> Result<SupportSet> {
        let (data_path, meta_path) = (dir.join(SUPPORT_FILE), dir.join(META_FILE));
        let meta = read_meta(&meta_path)?.ok_or_else(|| {
            Error::config(
                format!("{} holds no support set ({} is missing)", dir.display(), meta_path.display()),
                "generate it first (the `support` stage)",
            )
        })?;
        if meta.done < meta.key.chunks {
            return Err(Error::config(
                format!(
                    "the support set in {} is incomplete: {} of {} chunks",
                    dir.display(),
                    meta.done,
                    meta.key.chunks
                ),
                "rerun the `support` stage, which resumes where it stopped",
            ));
        }
        if !data_file_fits(&data_path, &meta.key) {
            return Err(Error::config(
                format!("{}: header or length does not match {}", data_path.display(), meta_path.display()),
                format!(
                    "the support set is damaged: delete {} and {} to regenerate it",
                    data_path.display(),
                    meta_path.display()
                ),
            ));
        }
        let file = File::open(&data_path).map_err(|e| Error::io(&data_path, e))?;
        Ok(SupportSet {
            file,
            path: data_path,
            row: vec![0; meta.key.samples * meta.key.z_dim * 2],
            key: meta.key,
        })
    }

    /// Chunks, one set each.
    pub fn len(&self) -> usize {
        self.key.chunks
    }

    /// Whether there are no sets.
    pub fn is_empty(&self) -> bool {
        self.key.chunks == 0
    }

    /// Latents per set, n.
    pub fn samples(&self) -> usize {
        self.key.samples
    }

    /// Latent size Z.
    pub fn z_dim(&self) -> usize {
        self.key.z_dim
    }

    /// The generator that drew the set (`diffusion` or `gaussian-prior`).
    pub fn source(&self) -> &str {
        &self.key.source
    }

    /// The seed chunk i's set was drawn from stream i of.
    pub fn seed(&self) -> u64 {
        self.key.seed
    }

    /// The chunk state the set was drawn at.
    pub fn anchor(&self) -> Anchor {
        self.key.anchor
    }

    /// Fails unless the set was generated for exactly these chunks (count and anchor states),
    /// so that row i is chunk i's set.
    pub fn check_chunks(&self, chunks: &Chunks<'_>) -> Result<()> {
        if self.key.chunks != chunks.len() || self.key.conditions_hash != conditions_hash(chunks, self.key.anchor) {
            return Err(Error::config(
                format!(
                    "the support set {} was generated for {} other chunks, not these {}",
                    self.path.display(),
                    self.key.chunks,
                    chunks.len()
                ),
                "regenerate it (the `support` stage) with the Q stage's stride, gamma and the run's dataset and VAE",
            ));
        }
        Ok(())
    }

    /// Appends the sets of chunks `idx` (in that order, repeats allowed) to `out` as f32,
    /// `[idx.len(), n, Z]` row-major.
    ///
    /// # Panics
    /// If an index is out of range.
    pub fn gather(&mut self, idx: &[usize], out: &mut Vec<f32>) -> Result<()> {
        out.reserve(idx.len() * self.key.samples * self.key.z_dim);
        let row_bytes = self.row.len() as u64;
        for &i in idx {
            assert!(
                i < self.key.chunks,
                "support set: chunk {i} out of range ({} chunks)",
                self.key.chunks
            );
            self.file
                .seek(SeekFrom::Start(HEADER + i as u64 * row_bytes))
                .and_then(|_| self.file.read_exact(&mut self.row))
                .map_err(|e| Error::io(&self.path, e))?;
            out.extend(
                self.row
                    .chunks_exact(2)
                    .map(|b| f16::from_bits(u16::from_le_bytes([b[0], b[1]])).to_f32()),
            );
        }
        Ok(())
    }
}

/// The data file's header for `key`.
fn header(key: &SupportKey) -> [u8; HEADER as usize] {
    let mut h = [0u8; HEADER as usize];
    h[..8].copy_from_slice(MAGIC);
    for (k, v) in [key.chunks, key.samples, key.z_dim].into_iter().enumerate() {
        h[8 + 8 * k..16 + 8 * k].copy_from_slice(&(v as u64).to_le_bytes());
    }
    h
}

/// Whether the data file at `path` has `key`'s header and length.
fn data_file_fits(path: &Path, key: &SupportKey) -> bool {
    let expected = HEADER + (key.chunks * key.samples * key.z_dim * 2) as u64;
    let mut h = [0u8; HEADER as usize];
    File::open(path)
        .and_then(|mut f| Ok((f.metadata()?.len(), f.read_exact(&mut h)?)))
        .is_ok_and(|(len, ())| len == expected && h == header(key))
}

/// A fresh data file of the full length (zeros after the header), synced.
fn create_data_file(path: &Path, key: &SupportKey) -> Result<File> {
    let len = HEADER + (key.chunks * key.samples * key.z_dim * 2) as u64;
    let mut file = OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(true)
        .open(path)
        .map_err(|e| Error::io(path, e))?;
    file.write_all(&header(key))
        .and_then(|()| file.set_len(len))
        .and_then(|()| file.sync_all())
        .map_err(|e| Error::io(path, e))?;
    Ok(file)
}

fn read_meta(path: &Path) -> Result<Option<SupportMeta>> {
    if !path.exists() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_str(&text).map(Some).map_err(|e| {
        Error::config(
            format!("{}: {e}", path.display()),
            "the support set's metadata is damaged: delete it and the data file beside it to regenerate",
        )
    })
}

fn write_meta(path: &Path, meta: &SupportMeta) -> Result<()> {
    let text = serde_json::to_string_pretty(meta).expect("plain data serialises");
    fsio::write_atomic(path, text.as_bytes())
}

/// A hash of every chunk's `anchor` state, in order: a set belongs to one list of conditions.
fn conditions_hash(chunks: &Chunks<'_>, anchor: Anchor) -> u64 {
    let mut h = Fnv::new();
    for i in 0..chunks.len() {
        anchor.state(chunks, i).iter().for_each(|v| h.bytes(&v.to_bits().to_le_bytes()));
    }
    h.0
}

/// FNV-1a, 64 bit: a stable hash (std's `DefaultHasher` may change between Rust releases, and
/// these hashes are stored in files).
struct Fnv(u64);

impl Fnv {
    fn new() -> Self {
        Fnv(0xcbf2_9ce4_8422_2325)
    }

    fn bytes(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0 ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
}
