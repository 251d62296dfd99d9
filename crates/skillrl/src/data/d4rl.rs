//! D4RL's HDF5 layout: flat per-step arrays at the root (`observations`, `actions`, `rewards`,
//! `terminals`, `timeouts`, optionally `next_observations`), an `infos/` group of per-step arrays and
//! a `metadata/` group of scalars, strings and arrays.
//!
//! The reader accepts what D4RL's and h5py's writers produce: any chunk shape, gzip or no filter,
//! `float32`/`float64` (and integer) arrays, numpy bools (an HDF5 enum `{FALSE, TRUE}`) or float
//! terminals (antmaze and kitchen store `float32`; nonzero is true), `rewards`/`terminals` as `(N,)`
//! or `(N, 1)`. The writer produces what D4RL's scripts produce: gzip-compressed chunked `float32`
//! arrays and h5py-compatible bools, so h5py and D4RL's `get_dataset` read the files unchanged.
//!
//! The HDF5 work is done by the pure-Rust `rust-hdf5` crate (no C library); chunks are compressed
//! on rayon's pool here, since deflate dominates the time of writing a multi-million-row file.

use std::collections::{BTreeMap, HashSet};
use std::io::Write;
use std::path::{Path, PathBuf};

use flate2::Compression;
use flate2::write::ZlibEncoder;
use rayon::prelude::*;
use rust_hdf5::format::messages::datatype::EnumMember;
use rust_hdf5::{ByteOrder, DatatypeMessage, H5Dataset, H5File, H5Group, H5Type, Hdf5Error};

use super::dataset::{Dataset, DatasetParts, Matrix, Meta};
use crate::error::{Error, Result};

/// How [`save`] writes a file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SaveOptions {
    /// Deflate (gzip) level of the per-step arrays, 0 to 9: 0 writes them uncompressed, 4 is
    /// h5py's default for `compression='gzip'`, 9 is smallest and slowest.
    pub compression_level: u8,
}

impl Default for SaveOptions {
    fn default() -> Self {
        SaveOptions { compression_level: 4 }
    }
}

/// The fix offered when a dataset file is absent.
const FIX_NOT_FOUND: &str =
    "check the path, or create a dataset with `skillrl data gen <task> --out PATH` (or download the D4RL/Minari file)";
/// The fix offered when a file cannot be parsed.
const FIX_CORRUPT: &str =
    "the file is truncated, corrupt or not HDF5: regenerate it (`skillrl data gen <task> --out PATH`) or download it again";
/// The keys every D4RL file has.
const REQUIRED: [&str; 4] = ["observations", "actions", "rewards", "terminals"];

/// Reads a D4RL-layout HDF5 file.
///
/// `observations`, `actions`, `rewards` and `terminals` are required; `timeouts` (absent: all
/// false), `next_observations`, `infos/*` and `metadata/*` are read when present; other keys are
/// ignored. Float arrays of any width are converted to `f32`. Lengths and finiteness are checked by
/// [`Dataset::new`].
pub fn load(path: &Path) -> Result<Dataset> {
    let file = Reader::open(path)?;
    let names: HashSet<&str> = file.names.iter().map(String::as_str).collect();
    if let Some(missing) = REQUIRED.iter().find(|k| !names.contains(**k)) {
        return Err(file.err(
            format!("missing key `{missing}`"),
            "a D4RL file needs `observations`, `actions`, `rewards` and `terminals`; check that this is a D4RL-format HDF5 file",
        ));
    }
    let mut parts = DatasetParts {
        observations: Some(file.matrix("observations")?),
        actions: Some(file.matrix("actions")?),
        rewards: file.column("rewards")?,
        terminals: file.flags("terminals")?,
        ..DatasetParts::default()
    };
    parts.timeouts = if names.contains("timeouts") {
        file.flags("timeouts")?
    } else {
        vec![false; parts.terminals.len()]
    };
    if names.contains("next_observations") {
        parts.next_observations = Some(file.matrix("next_observations")?);
    }
    for name in &file.names {
        if let Some(key) = name.strip_prefix("infos/") {
            parts.infos.insert(key.to_string(), file.info(name)?);
        } else if let Some(key) = name.strip_prefix("metadata/") {
            parts.metadata.insert(key.to_string(), file.meta(name)?);
        }
    }
    Dataset::new(parts, path)
}

/// Writes `dataset` to `path` in D4RL's layout, atomically.
///
/// The file is written to a temporary file in the same directory and renamed over `path`, so a
/// failed or interrupted save leaves an existing file at `path` untouched (and removes the
/// temporary file). Per-step arrays are chunked `float32` compressed at
/// [`SaveOptions::compression_level`]; `terminals`/`timeouts` are numpy-compatible bools;
/// `metadata/` strings are fixed-length strings, integers `int64`, floats and arrays `float64`.
pub fn save(dataset: &Dataset, path: &Path, opts: &SaveOptions) -> Result<()> {
    if opts.compression_level > 9 {
        return Err(Error::config(
            format!("compression_level {} is out of range", opts.compression_level),
            "use 0 (uncompressed) to 9; h5py's gzip default is 4",
        ));
    }
    if path.is_dir() {
        return Err(Error::dataset(
            path,
            "cannot write the dataset: the path is a directory",
            "give the path of a .hdf5 file to write",
        ));
    }
    crate::fsio::write_with(path, |tmp| {
        write_file(dataset, tmp, opts.compression_level).map_err(|e| match e {
            Hdf5Error::Io(io) => Error::io(path, io),
            other => Error::dataset(
                path,
                format!("cannot write the HDF5 file: {other}"),
                "check that the directory exists, is writable and has free space",
            ),
        })
    })
}

// ---------------------------------------------------------------------------------------------
// Reading
// ---------------------------------------------------------------------------------------------

/// An open HDF5 file with error messages that name the file and the key (shared with Minari's reader).
pub(crate) struct Reader {
    pub(crate) file: H5File,
    pub(crate) path: PathBuf,
    /// Every dataset in the file, by full path (`infos/goal`), in the file's order.
    pub(crate) names: Vec<String>,
}

/// Numbers read from one HDF5 dataset, with its shape.
pub(crate) struct Array {
    pub(crate) shape: Vec<usize>,
    pub(crate) data: Vec<f32>,
}

impl Reader {
    /// Opens `path`, distinguishing a missing file from one that is not readable HDF5.
    pub(crate) fn open(path: &Path) -> Result<Self> {
        match std::fs::metadata(path) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(Error::dataset(
                    path,
                    format!("no dataset file at {}", path.display()),
                    FIX_NOT_FOUND,
                ));
            }
            Err(e) => return Err(Error::io(path, e)),
            Ok(m) if m.is_dir() => {
                return Err(Error::dataset(
                    path,
                    "is a directory, not an HDF5 file",
                    "give the path of the .hdf5 file (a Minari dataset directory is read by `skillrl::data::load`)",
                ));
            }
            Ok(_) => {}
        }
        check_not_truncated(path)?;
        let file = H5File::open(path).map_err(|e| match e {
            Hdf5Error::Io(io) if io.kind() == std::io::ErrorKind::PermissionDenied => Error::io(path, io),
            other => Error::dataset(path, format!("not a readable HDF5 file ({other})"), FIX_CORRUPT),
        })?;
        let names = file.dataset_names();
        Ok(Reader {
            file,
            path: path.to_path_buf(),
            names,
        })
    }

    /// A dataset error on this file.
    pub(crate) fn err(&self, what: impl Into<String>, fix: impl Into<String>) -> Error {
        Error::dataset(&self.path, what, fix)
    }

    /// The error for a dataset whose contents cannot be read (truncated or corrupt storage).
    fn read_err(&self, key: &str, e: Hdf5Error) -> Error {
        self.err(format!("cannot read key `{key}` ({e})"), FIX_CORRUPT)
    }

    fn dataset(&self, key: &str) -> Result<H5Dataset> {
        self.file.dataset(key).map_err(|e| match e {
            Hdf5Error::NotFound(_) => self.err(
                format!("missing key `{key}`"),
                "check that this is a D4RL- or Minari-format HDF5 file",
            ),
            other => self.read_err(key, other),
        })
    }

    /// A numeric dataset (float, integer or bool) as `f32`.
    pub(crate) fn numbers(&self, key: &str) -> Result<Array> {
        let ds = self.dataset(key)?;
        let shape = ds.shape();
        let dt = ds.datatype().map_err(|e| self.read_err(key, e))?;
        let data = match &dt {
            DatatypeMessage::FloatingPoint {
                size: 4,
                byte_order: ByteOrder::LittleEndian,
                ..
            } => ds.read_raw::<f32>(),
            DatatypeMessage::FloatingPoint { .. } => ds.read_numeric_as::<f64>().map(|v| v.into_iter().map(|x| x as f32).collect()),
            DatatypeMessage::FixedPoint { .. } | DatatypeMessage::Enum { .. } => {
                ds.read_numeric_as::<i64>().map(|v| v.into_iter().map(|x| x as f32).collect())
            }
            other => {
                return Err(self.err(
                    format!("key `{key}` has datatype {other}, expected a float, integer or bool array"),
                    "store per-step data as numeric arrays (float32 for D4RL); this file was written by an incompatible script",
                ));
            }
        }
        .map_err(|e| self.read_err(key, e))?;
        Ok(Array { shape, data })
    }

    /// A dataset of shape `(rows, cols)`.
    pub(crate) fn matrix(&self, key: &str) -> Result<Matrix> {
        let a = self.numbers(key)?;
        self.to_matrix(key, a, false)
    }

    /// `a` as a matrix: 2-D, or 1-D as one column where `allow_1d`.
    pub(crate) fn to_matrix(&self, key: &str, a: Array, allow_1d: bool) -> Result<Matrix> {
        let cols = match a.shape[..] {
            [_, c] => c,
            [_] if allow_1d => 1,
            _ => {
                let expected = if allow_1d { "(rows,) or (rows, dim)" } else { "(rows, dim)" };
                return Err(self.err(
                    format!("key `{key}` has shape {} but must be {expected}", fmt_shape(&a.shape)),
                    format!(
                        "write `{key}` as a {}-D array with one row per step",
                        if allow_1d { "1- or 2" } else { "2" }
                    ),
                ));
            }
        };
        if cols == 0 {
            return Err(self.err(
                format!("key `{key}` has shape {} with no columns", fmt_shape(&a.shape)),
                "regenerate the file: every step needs at least one value",
            ));
        }
        Ok(Matrix::new(cols, a.data))
    }

    /// A per-step scalar of shape `(rows,)` or `(rows, 1)`.
    pub(crate) fn column(&self, key: &str) -> Result<Vec<f32>> {
        let a = self.numbers(key)?;
        match a.shape[..] {
            [_] | [_, 1] => Ok(a.data),
            _ => Err(self.err(
                format!("key `{key}` has shape {} but must be (rows,) or (rows, 1)", fmt_shape(&a.shape)),
                format!("write `{key}` with one value per step"),
            )),
        }
    }

    /// A per-step flag (bool, or a number where nonzero is true) of shape `(rows,)` or `(rows, 1)`.
    pub(crate) fn flags(&self, key: &str) -> Result<Vec<bool>> {
        Ok(self.column(key)?.into_iter().map(|v| v != 0.0).collect())
    }

    /// An `infos/*` array: 2-D, or 1-D as one column; bools become 0/1.
    fn info(&self, key: &str) -> Result<Matrix> {
        let a = self.numbers(key)?;
        self.to_matrix(key, a, true)
    }

    /// A `metadata/*` value: a scalar string, integer or float, or a numeric array.
    fn meta(&self, key: &str) -> Result<Meta> {
        let ds = self.dataset(key)?;
        let shape = ds.shape();
        let dt = ds.datatype().map_err(|e| self.read_err(key, e))?;
        let scalar = shape.is_empty();
        let fail = |e| self.read_err(key, e);
        match &dt {
            DatatypeMessage::FixedString { .. } | DatatypeMessage::VarLenString { .. } if shape.iter().product::<usize>() == 1 => {
                let mut s = ds.read_strings().map_err(fail)?;
                Ok(Meta::Str(s.pop().unwrap_or_default()))
            }
            DatatypeMessage::FloatingPoint { .. } if scalar => Ok(Meta::Float(first(ds.read_numeric_as::<f64>().map_err(fail)?))),
            DatatypeMessage::FixedPoint { .. } | DatatypeMessage::Enum { .. } if scalar => {
                Ok(Meta::Int(first(ds.read_numeric_as::<i64>().map_err(fail)?)))
            }
            DatatypeMessage::FloatingPoint { .. } => Ok(Meta::Array {
                shape,
                data: ds.read_numeric_as::<f64>().map_err(fail)?,
            }),
            DatatypeMessage::FixedPoint { .. } | DatatypeMessage::Enum { .. } => Ok(Meta::Array {
                shape,
                data: ds.read_numeric_as::<i64>().map_err(fail)?.into_iter().map(|v| v as f64).collect(),
            }),
            other => Err(self.err(
                format!(
                    "key `{key}` has datatype {other} and shape {}, which metadata cannot hold",
                    fmt_shape(&shape)
                ),
                "metadata values must be a scalar string, a scalar number or a numeric array; remove or convert this key",
            )),
        }
    }
}

/// The HDF5 format signature, found at offset 0 or after a user block of 512, 1024, 2048, ... bytes.
const SIGNATURE: &[u8; 8] = b"\x89HDF\r\n\x1a\n";

/// Rejects a file shorter than the end-of-file address its superblock records, as libhdf5 does:
/// `rust-hdf5` reads such a file without complaint and returns zeros for whatever is cut off.
fn check_not_truncated(path: &Path) -> Result<()> {
    use std::io::{Read, Seek, SeekFrom};
    let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let len = f.metadata().map_err(|e| Error::io(path, e))?.len();
    let mut at = 0u64;
    while at + 64 <= len {
        let mut head = [0u8; 64];
        f.seek(SeekFrom::Start(at))
            .and_then(|_| f.read_exact(&mut head))
            .map_err(|e| Error::io(path, e))?;
        if &head[..8] == SIGNATURE {
            let version = head[8];
            let (offset_size, base_at, eof_at) = match version {
                0 => (head[13], 24, 24 + 2 * usize::from(head[13])),
                1 => (head[13], 28, 28 + 2 * usize::from(head[13])),
                _ => (head[9], 12, 12 + 2 * usize::from(head[9])),
            };
            let width = usize::from(offset_size);
            if !matches!(width, 2 | 4 | 8) || eof_at + width > head.len() {
                return Ok(()); // let the parser report the malformed superblock
            }
            let read = |i: usize| head[i..i + width].iter().rev().fold(0u64, |acc, &b| (acc << 8) | u64::from(b));
            let end = read(base_at).max(at).saturating_add(read(eof_at));
            if end > len {
                return Err(Error::dataset(
                    path,
                    format!("the file is truncated: it has {len} bytes but its HDF5 superblock records {end}"),
                    FIX_CORRUPT,
                ));
            }
            return Ok(());
        }
        at = if at == 0 { 512 } else { at * 2 };
    }
    Ok(())
}

fn first<T: Default>(v: Vec<T>) -> T {
    v.into_iter().next().unwrap_or_default()
}

/// A shape as numpy prints it: `(10, 2, 2)`, `(10,)`, `()`.
pub(crate) fn fmt_shape(shape: &[usize]) -> String {
    match shape {
        [one] => format!("({one},)"),
        _ => format!("({})", shape.iter().map(ToString::to_string).collect::<Vec<_>>().join(", ")),
    }
}

// ---------------------------------------------------------------------------------------------
// Writing
// ---------------------------------------------------------------------------------------------

/// Bytes of one uncompressed chunk: 256 KiB, large enough for deflate, small for partial reads.
const CHUNK_BYTES: usize = 1 << 18;
/// Chunks compressed in parallel before they are written, bounding the memory held.
const CHUNKS_PER_BATCH: usize = 64;

/// An element type of an array we write.
trait Element: H5Type + Copy + Sync {
    const SIZE: usize;
    fn put(self, out: &mut Vec<u8>);
}

impl Element for f32 {
    const SIZE: usize = 4;
    fn put(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
}

impl Element for u8 {
    const SIZE: usize = 1;
    fn put(self, out: &mut Vec<u8>) {
        out.push(self);
    }
}

/// numpy's bool as h5py stores it: an enum over `int8` with `FALSE = 0`, `TRUE = 1`.
fn bool_type() -> DatatypeMessage {
    DatatypeMessage::Enum {
        base: Box::new(DatatypeMessage::i8_type()),
        members: vec![
            EnumMember {
                name: "FALSE".into(),
                value: vec![0],
            },
            EnumMember {
                name: "TRUE".into(),
                value: vec![1],
            },
        ],
    }
}

fn write_file(dataset: &Dataset, path: &Path, level: u8) -> Result<(), Hdf5Error> {
    let file = H5File::create(path)?;
    let root = file.root_group();
    let obs = dataset.observations();
    write_array(&root, "observations", obs.as_slice(), Some(obs.cols()), level, None)?;
    let act = dataset.actions();
    write_array(&root, "actions", act.as_slice(), Some(act.cols()), level, None)?;
    write_array(&root, "rewards", dataset.rewards(), None, level, None)?;
    let bools = |v: &[bool]| v.iter().map(|&b| u8::from(b)).collect::<Vec<u8>>();
    write_array(&root, "terminals", &bools(dataset.terminals()), None, level, Some(bool_type()))?;
    write_array(&root, "timeouts", &bools(dataset.timeouts()), None, level, Some(bool_type()))?;
    if let Some(next) = dataset.next_observations() {
        write_array(&root, "next_observations", next.as_slice(), Some(next.cols()), level, None)?;
    }
    if !dataset.infos().is_empty() {
        let infos = root.create_group("infos")?;
        for (key, m) in dataset.infos() {
            write_array(&infos, key, m.as_slice(), Some(m.cols()), level, None)?;
        }
    }
    if !dataset.metadata().is_empty() {
        write_metadata(&root.create_group("metadata")?, dataset.metadata())?;
    }
    file.close()
}

/// Writes a 1-D (`cols: None`) or 2-D array, chunked by rows and deflated at `level` (0: contiguous,
/// uncompressed). Chunks are compressed in parallel and stored with `write_chunk_raw`.
fn write_array<T: Element>(
    group: &H5Group,
    name: &str,
    data: &[T],
    cols: Option<usize>,
    level: u8,
    datatype: Option<DatatypeMessage>,
) -> Result<(), Hdf5Error> {
    let width = cols.unwrap_or(1);
    let rows = data.len() / width;
    let shape: Vec<usize> = cols.map_or(vec![rows], |c| vec![rows, c]);
    let mut builder = group.new_dataset::<T>().shape(&shape);
    if let Some(dt) = datatype {
        builder = builder.datatype(dt);
    }
    if level == 0 || rows == 0 {
        return builder.create(name)?.write_raw(data);
    }
    let chunk_rows = (CHUNK_BYTES / (width * T::SIZE)).clamp(1, rows);
    let chunk: Vec<usize> = cols.map_or(vec![chunk_rows], |c| vec![chunk_rows, c]);
    let ds = builder.chunk(&chunk).deflate(u32::from(level)).create(name)?;
    let per_chunk = chunk_rows * width;
    for (b, batch) in data.chunks(per_chunk * CHUNKS_PER_BATCH).enumerate() {
        let compressed: Vec<Vec<u8>> = batch
            .par_chunks(per_chunk)
            .map(|c| deflate(c, per_chunk, level))
            .collect::<std::io::Result<_>>()?;
        for (i, bytes) in compressed.iter().enumerate() {
            ds.write_chunk_raw(b * CHUNKS_PER_BATCH + i, bytes, 0)?;
        }
    }
    Ok(())
}

/// One chunk, zero-padded to its full size (HDF5 stores edge chunks whole), as a zlib stream.
fn deflate<T: Element>(values: &[T], per_chunk: usize, level: u8) -> std::io::Result<Vec<u8>> {
    let mut raw = Vec::with_capacity(per_chunk * T::SIZE);
    for &v in values {
        v.put(&mut raw);
    }
    raw.resize(per_chunk * T::SIZE, 0);
    let mut z = ZlibEncoder::new(Vec::with_capacity(raw.len() / 2), Compression::new(u32::from(level)));
    z.write_all(&raw)?;
    z.finish()
}

/// The `metadata/` tree: keys with slashes become nested groups.
fn write_metadata(root: &H5Group, metadata: &BTreeMap<String, Meta>) -> Result<(), Hdf5Error> {
    // Every group path, parents before children (a prefix sorts before its extensions).
    let mut dirs = std::collections::BTreeSet::new();
    for key in metadata.keys() {
        let mut end = 0;
        while let Some(i) = key[end..].find('/') {
            end += i;
            dirs.insert(&key[..end]);
            end += 1;
        }
    }
    let mut groups: BTreeMap<&str, H5Group> = BTreeMap::new();
    for dir in dirs {
        let (parent, name) = match dir.rsplit_once('/') {
            Some((parent, name)) => (&groups[parent], name),
            None => (root, dir),
        };
        let group = parent.create_group(name)?;
        groups.insert(dir, group);
    }
    for (key, value) in metadata {
        let (parent, name) = match key.rsplit_once('/') {
            Some((dir, name)) => (&groups[dir], name),
            None => (root, key.as_str()),
        };
        match value {
            Meta::Str(s) => {
                let dt = DatatypeMessage::FixedString {
                    size: s.len().max(1) as u32,
                    padding: 1,
                    charset: u8::from(!s.is_ascii()),
                };
                let mut bytes = s.as_bytes().to_vec();
                bytes.resize(s.len().max(1), 0);
                parent
                    .new_dataset::<u8>()
                    .datatype(dt)
                    .scalar()
                    .create(name)?
                    .write_raw_bytes(&bytes)?;
            }
            Meta::Int(v) => parent.new_dataset::<i64>().scalar().create(name)?.write_raw(&[*v])?,
            Meta::Float(v) => parent.new_dataset::<f64>().scalar().create(name)?.write_raw(&[*v])?,
            Meta::Array { shape, data } if shape.is_empty() => parent.new_dataset::<f64>().scalar().create(name)?.write_raw(data)?,
            Meta::Array { shape, data } => parent.new_dataset::<f64>().shape(shape).create(name)?.write_raw(data)?,
        }
    }
    Ok(())
}
