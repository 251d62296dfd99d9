//! A run directory: the resolved config, one folder per pipeline stage with its checkpoints and
//! metrics, so that a run can be inspected, resumed, or continued from any stage.
//!
//! ```text
//! runs/<name>/
//!   config.toml          the resolved config (every default written out)
//!   <stage>/             e.g. vae/, prior/, q/
//!     state.json         where training stands (step, epoch, best validation loss)
//!     latest.safetensors weights at the last checkpoint   latest.optim  optimizer state
//!     best.safetensors   weights with the best validation loss
//!     metrics.jsonl      one JSON object per logged step or validation
//! ```

use std::io::Write;
use std::path::{Path, PathBuf};

use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::error::{Error, Result};
use crate::fsio;

/// A run directory on disk.
#[derive(Debug, Clone)]
pub struct RunDir {
    root: PathBuf,
}

impl RunDir {
    /// Opens the run at `root`, creating it with `config` if it is new. An existing run must have
    /// been made with the same config, so that a resumed run is the run it claims to be.
    pub fn create_or_resume<C: Serialize + DeserializeOwned + PartialEq>(root: &Path, config: &C) -> Result<RunDir> {
        let path = root.join("config.toml");
        let text = to_toml(config)?;
        if path.exists() {
            let existing: C = read_toml(&path)?;
            if existing != *config {
                return Err(Error::config(
                    format!("run directory {} was made with a different config", root.display()),
                    "pass the same config (its config.toml) to resume, or choose a new run directory with --out",
                ));
            }
        } else {
            std::fs::create_dir_all(root).map_err(|e| Error::io(root, e))?;
            fsio::write_atomic(&path, text.as_bytes())?;
        }
        Ok(RunDir { root: root.to_path_buf() })
    }

    /// Rewrites the run's config (atomically), for a stage whose config may still change because
    /// it has not started.
    pub fn replace_config<C: Serialize>(&self, config: &C) -> Result<()> {
        let text = to_toml(config)?;
        fsio::write_atomic(&self.root.join("config.toml"), text.as_bytes())
    }

    /// Opens an existing run.
    pub fn open(root: &Path) -> Result<RunDir> {
        if !root.join("config.toml").is_file() {
            return Err(Error::config(
                format!("{} is not a run directory (no config.toml)", root.display()),
                "pass the directory that `skillrl train` wrote (its --out)",
            ));
        }
        Ok(RunDir { root: root.to_path_buf() })
    }

    /// The run's resolved config.
    pub fn config<C: DeserializeOwned>(&self) -> Result<C> {
        read_toml(&self.root.join("config.toml"))
    }

    /// The run's root directory.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The directory of `stage`, created if needed.
    pub fn stage(&self, stage: &str) -> Result<PathBuf> {
        let dir = self.root.join(stage);
        std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        Ok(dir)
    }
}

/// A config as the TOML a run directory keeps.
fn to_toml<C: Serialize>(config: &C) -> Result<String> {
    toml::to_string_pretty(config).map_err(|e| Error::config(format!("cannot write the config as TOML: {e}"), "report this as a bug"))
}

/// Reads and parses a TOML file, naming the file and the problem on failure.
pub fn read_toml<C: DeserializeOwned>(path: &Path) -> Result<C> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    toml::from_str(&text).map_err(|e| bad_toml(&path.display().to_string(), e))
}

/// Reads a partial config: the keys the file sets, over `C::default()` for every key it omits,
/// at any depth. (Plain serde defaults would refill an omitted key from its *type's* default, so
/// a `[vae.train]` table that sets only `steps` would lose the VAE's own learning rate.)
pub fn read_toml_over_default<C: Default + Serialize + DeserializeOwned>(path: &Path) -> Result<C> {
    read_toml_over(path, &C::default())
}

/// Reads a partial config over `base`: the keys the file sets, `base`'s values for the rest.
pub fn read_toml_over<C: Serialize + DeserializeOwned>(path: &Path, base: &C) -> Result<C> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    parse_toml_over(&text, base, &path.display().to_string())
}

/// Parses a partial config `text` over `base`, as [`read_toml_over`]; `origin` names the text in
/// errors (a file path, or a preset's name).
pub fn parse_toml_over<C: Serialize + DeserializeOwned>(text: &str, base: &C, origin: &str) -> Result<C> {
    let user: toml::Table = toml::from_str(text).map_err(|e| bad_toml(origin, e))?;
    let mut merged = toml::Table::try_from(base).expect("a config serialises to a TOML table");
    merge(&mut merged, user);
    merged.try_into().map_err(|e| bad_toml(origin, e))
}

fn merge(base: &mut toml::Table, over: toml::Table) {
    for (key, value) in over {
        match (base.get_mut(&key), value) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, value) => {
                base.insert(key, value);
            }
        }
    }
}

fn bad_toml(origin: &str, e: toml::de::Error) -> Error {
    Error::config(
        format!("{origin}: {}", e.message()),
        "correct the value named above; unknown keys are rejected, so check the spelling",
    )
}

/// Appends JSON lines to a stage's `metrics.jsonl`.
#[derive(Debug)]
pub struct MetricsLog {
    path: PathBuf,
}

impl MetricsLog {
    /// The log at `path`, keeping only rows with `step` ≤ `keep_until` (the resumed checkpoint's
    /// step), so that a resumed run does not repeat the rows logged after its last checkpoint.
    pub fn open(path: &Path, keep_until: u64) -> Result<MetricsLog> {
        if path.exists() {
            let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
            let kept: String = text
                .lines()
                .filter(|line| {
                    serde_json::from_str::<serde_json::Value>(line)
                        .ok()
                        .and_then(|v| v["step"].as_u64())
                        .is_some_and(|s| s <= keep_until)
                })
                .flat_map(|line| [line, "\n"])
                .collect();
            fsio::write_atomic(path, kept.as_bytes())?;
        }
        Ok(MetricsLog { path: path.to_path_buf() })
    }

    /// Appends one row.
    pub fn append(&mut self, row: &serde_json::Value) -> Result<()> {
        let mut file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.path)
            .map_err(|e| Error::io(&self.path, e))?;
        writeln!(file, "{row}").map_err(|e| Error::io(&self.path, e))
    }
}
