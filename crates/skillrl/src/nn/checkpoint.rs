//! Model checkpoints as safetensors files, written atomically.
//!
//! Tensors are named by their path in the module (`layers.0.weight`, `mean.layers.1.bias`), the
//! names burn's Module derive gives, so a checkpoint is readable by any safetensors tool. Values
//! are stored in the parameter's dtype (f32) and round-trip bit for bit.
//!
//! Safetensors carries no burn [`ParamId`](super::ParamId)s: a loaded module keeps the ids of the
//! module it was loaded into. Optimiser state, which burn keys by id, is re-attached by
//! [`Optimizer::load_state`](super::Optimizer::load_state) from parameter paths instead.

use std::path::Path;

use burn::store::{ApplyError, ModuleSnapshot, SafetensorsStore};

use super::Module;
use crate::error::{Error, Result};

/// What to tell a user whose checkpoint does not fit the model.
const SHAPE_FIX: &str = "load the checkpoint into a model built with the same config (layer widths, input and \
     output dimensions) as the run that saved it, or point to the checkpoint of this config";

/// The safetensors bytes of `module`'s parameters: equal weights give equal bytes.
pub fn to_bytes<M: Module>(module: &M) -> Result<Vec<u8>> {
    let bug = |e: &dyn std::fmt::Display| Error::config(format!("cannot serialise the model to safetensors: {e}"), "report this as a bug");
    let mut store = SafetensorsStore::from_bytes(None);
    module.save_into(&mut store).map_err(|e| bug(&e))?;
    let bytes = store.get_bytes().map_err(|e| bug(&e))?;
    canonical_header(bytes).map_err(|e| bug(&e))
}

/// Rewrites a safetensors header with its keys sorted. burn writes its `__metadata__` from a
/// hash map, so two saves of the same weights differ in byte order, which would make checkpoints
/// useless for comparing runs by hash. The data section, and the offsets into it, are untouched.
fn canonical_header(bytes: Vec<u8>) -> std::result::Result<Vec<u8>, String> {
    let len = bytes
        .get(..8)
        .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")) as usize)
        .ok_or("no header length")?;
    let header = bytes.get(8..8 + len).ok_or("header past the end")?;
    // A BTreeMap at every level sorts the keys whatever serde_json's features.
    type Sorted = std::collections::BTreeMap<String, serde_json::Value>;
    let parsed: std::collections::BTreeMap<String, Sorted> = serde_json::from_slice(header).map_err(|e| e.to_string())?;
    let mut text = serde_json::to_vec(&parsed).map_err(|e| e.to_string())?;
    // The format pads the header with spaces so that the data starts 8-byte aligned.
    text.resize(text.len().div_ceil(8) * 8, b' ');
    let mut out = Vec::with_capacity(8 + text.len() + bytes.len() - 8 - len);
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(&text);
    out.extend_from_slice(&bytes[8 + len..]);
    Ok(out)
}

/// Writes `module`'s parameters to `path` (safetensors), creating the parent directory if needed.
///
/// The file is written to a temporary file in the same directory, flushed to disk and renamed
/// over `path`, so a crash or a full disk never leaves a truncated checkpoint: readers see the
/// old file or the new one. An existing file is replaced.
pub fn save<M: Module>(module: &M, path: impl AsRef<Path>) -> Result<()> {
    let bytes = to_bytes(module)?;
    crate::fsio::write_atomic(path.as_ref(), &bytes)
}

/// Loads the parameters saved at `path` into `module` (which fixes the architecture) and returns
/// it. Every parameter of the model must be in the file with the same shape, and the file must
/// hold nothing else; otherwise the error names the file, the parameters and both shapes.
pub fn load<M: Module>(module: M, path: impl AsRef<Path>) -> Result<M> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    from_bytes(module, bytes, path)
}

/// [`load`] from bytes already in memory; `origin` names them in error messages.
pub fn from_bytes<M: Module>(mut module: M, bytes: Vec<u8>, origin: &Path) -> Result<M> {
    let file = origin.display();
    // Let burn apply what it can and report everything, so the error can say exactly what
    // differs instead of burn's own one-line summary.
    let mut store = SafetensorsStore::from_bytes(Some(bytes)).validate(false).allow_partial(true);
    let result = module.load_from(&mut store).map_err(|e| {
        Error::config(
            format!("{file}: not a readable safetensors checkpoint ({e})"),
            "check that the path names a checkpoint written by skillrl (it may be truncated or another format)",
        )
    })?;

    let mut problems = Vec::new();
    for error in &result.errors {
        problems.push(match error {
            ApplyError::ShapeMismatch { path, expected, found } => format!(
                "parameter `{path}` has shape {:?} in the checkpoint but {:?} in the model",
                found.as_slice(),
                expected.as_slice()
            ),
            ApplyError::DTypeMismatch { path, expected, found } => {
                format!("parameter `{path}` has dtype {found:?} in the checkpoint but {expected:?} in the model")
            }
            ApplyError::AdapterError { path, message } | ApplyError::LoadError { path, message } => {
                format!("parameter `{path}` could not be read: {message}")
            }
        });
    }
    for (path, _container) in &result.missing {
        problems.push(format!("model parameter `{path}` is missing from the checkpoint"));
    }
    for path in &result.unused {
        problems.push(format!("checkpoint parameter `{path}` does not exist in the model"));
    }
    if problems.is_empty() {
        Ok(module)
    } else {
        Err(Error::config(
            format!("{file}: checkpoint does not fit the model: {}", problems.join("; ")),
            SHAPE_FIX,
        ))
    }
}
