//! D4RL and Minari HDF5 compatibility: the readers against files written by h5py
//! (`scripts/fixtures/make_hdf5_fixtures.py`, expected values in `hdf5_expected.json`), the writer
//! against the reader and against h5py, and every error path's message.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;
use skillrl::data::d4rl::{self, SaveOptions};
use skillrl::data::{self, Dataset, DatasetParts, Matrix, Meta, minari};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests").join("fixtures").join(name)
}

fn expected() -> Value {
    let text = std::fs::read_to_string(fixture("hdf5_expected.json")).expect("hdf5_expected.json");
    serde_json::from_str(&text).expect("valid JSON")
}

/// FNV-1a 64 of the values as little-endian `f32`, as the fixture script computes it.
fn fnv1a64(values: &[f32]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for v in values {
        for b in v.to_le_bytes() {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    format!("{h:016x}")
}

/// The per-step float array `key` of `ds`, as (columns, values).
fn array<'a>(ds: &'a Dataset, key: &str) -> (usize, &'a [f32]) {
    let m: &Matrix = match key {
        "observations" => ds.observations(),
        "actions" => ds.actions(),
        "next_observations" => ds.next_observations().expect("next_observations"),
        "rewards" => return (1, ds.rewards()),
        _ => &ds.infos()[key.strip_prefix("infos/").expect("an infos/ key")],
    };
    (m.cols(), m.as_slice())
}

fn f(v: &Value) -> f64 {
    v.as_f64().expect("a number")
}

/// Compares `ds` with an entry of hdf5_expected.json: hashes and sampled rows exactly.
fn assert_matches(ds: &Dataset, entry: &Value) {
    let rows = entry["rows"].as_u64().unwrap() as usize;
    assert_eq!(ds.rows(), rows);
    let arrays = entry["arrays"].as_object().unwrap();
    let mut keys: Vec<String> = arrays.keys().cloned().collect();
    keys.extend(["terminals", "timeouts"].map(String::from));
    keys.extend(entry["metadata"].as_object().unwrap().keys().map(|k| format!("metadata/{k}")));
    keys.sort();
    assert_eq!(ds.keys(), keys, "key set");
    for (key, exp) in arrays {
        let (cols, values) = array(ds, key);
        let shape: Vec<usize> = exp["shape"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as usize)
            .collect();
        let want_cols = if key == "rewards" { 1 } else { shape.get(1).copied().unwrap_or(1) };
        assert_eq!((values.len() / cols, cols), (shape[0], want_cols), "{key}: shape");
        assert_eq!(fnv1a64(values), exp["fnv1a64_f32"].as_str().unwrap(), "{key}: hash of all values");
        for (row, want) in exp["rows"].as_object().unwrap() {
            let i: usize = row.parse().unwrap();
            let want: Vec<f32> = want.as_array().unwrap().iter().map(|v| f(v) as f32).collect();
            assert_eq!(&values[i * cols..(i + 1) * cols], &want[..], "{key}: row {i}");
        }
        let sum: f64 = values.iter().map(|&v| f64::from(v)).sum();
        let want = f(&exp["sum"]);
        assert!((sum - want).abs() <= 1e-9 * want.abs().max(1.0), "{key}: sum {sum} vs {want}");
    }
    for (key, flags) in [("terminals", ds.terminals()), ("timeouts", ds.timeouts())] {
        let exp = &entry["bools"][key];
        assert_eq!(flags.len() as u64, exp["len"].as_u64().unwrap(), "{key}: length");
        let trues: Vec<u64> = flags.iter().enumerate().filter(|(_, b)| **b).map(|(i, _)| i as u64).collect();
        let want: Vec<u64> = exp["true"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
        assert_eq!(trues, want, "{key}: rows that are true");
    }
    let episodes: Vec<[u64; 2]> = ds.episodes().iter().map(|r| [r.start as u64, r.end as u64]).collect();
    let want: Vec<[u64; 2]> = entry["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| [e[0].as_u64().unwrap(), e[1].as_u64().unwrap()])
        .collect();
    assert_eq!(episodes, want, "episode index");
    for (key, exp) in entry["metadata"].as_object().unwrap() {
        let want = if let Some(s) = exp.get("str") {
            Meta::Str(s.as_str().unwrap().into())
        } else if let Some(i) = exp.get("int") {
            Meta::Int(i.as_i64().unwrap())
        } else if let Some(x) = exp.get("float") {
            Meta::Float(f(x))
        } else {
            Meta::Array {
                shape: exp["shape"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_u64().unwrap() as usize)
                    .collect(),
                data: exp["data"].as_array().unwrap().iter().map(f).collect(),
            }
        };
        assert_eq!(ds.metadata()[key], want, "metadata/{key}");
    }
}

#[test]
fn maze2d_fixture_matches_h5py() {
    let ds = d4rl::load(&fixture("d4rl_maze2d_small.hdf5")).unwrap();
    assert_matches(&ds, &expected()["d4rl_maze2d_small.hdf5"]);
    assert_eq!((ds.obs_dim(), ds.act_dim()), (4, 2));
    assert!(ds.next_observations().is_none());
    assert_eq!(ds.goals().unwrap().cols(), 2);
}

#[test]
fn maze2d_episodes_split_after_timeouts() {
    let ds = d4rl::load(&fixture("d4rl_maze2d_small.hdf5")).unwrap();
    // timeouts at rows 99, 249 and 399; the unflagged tail is a partial episode.
    assert_eq!(ds.episodes(), &[0..100, 100..250, 250..400, 400..500]);
    assert!(ds.terminals().iter().all(|t| !t));
}

#[test]
fn locomotion_fixture_matches_h5py() {
    let ds = d4rl::load(&fixture("d4rl_locomotion_small.hdf5")).unwrap();
    assert_matches(&ds, &expected()["d4rl_locomotion_small.hdf5"]);
    assert_eq!(ds.metadata()["algorithm"], Meta::Str("SAC".into()));
    assert_eq!(ds.metadata()["iteration"], Meta::Int(7));
    assert_eq!(ds.episodes(), &[0..58, 58..100, 100..131, 131..200]);
}

#[test]
fn float_terminals_and_column_rewards_are_read() {
    let ds = d4rl::load(&fixture("d4rl_float_terminals_small.hdf5")).unwrap();
    assert_matches(&ds, &expected()["d4rl_float_terminals_small.hdf5"]);
    assert!(ds.timeouts().iter().all(|t| !t), "absent timeouts are all false");
}

#[test]
fn minari_fixture_matches_h5py() {
    let exp = expected();
    let entry = &exp["minari_pointmaze_small"];
    let dir = fixture("minari_pointmaze_small");
    let ds = minari::load(&dir).unwrap();
    assert_matches(&ds, entry);
    let from_file = minari::load(&dir.join("data").join("main_data.hdf5")).unwrap();
    assert_eq!(from_file, ds);
    // Episode 2 has neither flag on its last step: the reader closes it with a timeout.
    assert_eq!(ds.episodes(), &[0..20, 20..50, 50..75]);
    assert_eq!(ds.goals().unwrap().row(0), ds.infos()["goal"].row(19));
}

#[test]
fn load_sniffs_the_format() {
    let dir = fixture("minari_pointmaze_small");
    assert_eq!(data::load(&dir).unwrap(), minari::load(&dir).unwrap());
    let file = dir.join("data").join("main_data.hdf5");
    assert_eq!(data::load(&file).unwrap(), minari::load(&dir).unwrap());
    let maze = fixture("d4rl_maze2d_small.hdf5");
    assert_eq!(data::load(&maze).unwrap(), d4rl::load(&maze).unwrap());
    let missing = fixture("no_such_dataset.hdf5");
    assert!(data::load(&missing).unwrap_err().to_string().contains("skillrl data gen"));
}

fn all_fixture_datasets() -> Vec<(&'static str, Dataset)> {
    vec![
        ("d4rl_maze2d_small.hdf5", d4rl::load(&fixture("d4rl_maze2d_small.hdf5")).unwrap()),
        (
            "d4rl_locomotion_small.hdf5",
            d4rl::load(&fixture("d4rl_locomotion_small.hdf5")).unwrap(),
        ),
        (
            "d4rl_float_terminals_small.hdf5",
            d4rl::load(&fixture("d4rl_float_terminals_small.hdf5")).unwrap(),
        ),
        ("minari_pointmaze_small", minari::load(&fixture("minari_pointmaze_small")).unwrap()),
    ]
}

#[test]
fn round_trip_through_our_writer_is_exact() {
    let tmp = tempfile::tempdir().unwrap();
    for (name, ds) in all_fixture_datasets() {
        for level in [0, 4, 9] {
            let out = tmp.path().join(format!("{name}.{level}.hdf5"));
            d4rl::save(&ds, &out, &SaveOptions { compression_level: level }).unwrap();
            let back = d4rl::load(&out).unwrap();
            assert_eq!(back, ds, "{name} at level {level}");
        }
    }
    assert_eq!(SaveOptions::default().compression_level, 4);
}

#[test]
fn round_trip_of_multi_chunk_arrays() {
    // More rows than one 256 KiB chunk holds, with a partial last chunk, 1 to 7 columns.
    let rows = 70_001;
    let m = |cols: usize, seed: f32| Matrix::new(cols, (0..rows * cols).map(|i| (i as f32 * 0.37 + seed).sin()).collect());
    let mut parts = DatasetParts {
        observations: Some(m(7, 0.0)),
        actions: Some(m(1, 1.0)),
        rewards: (0..rows).map(|i| i as f32).collect(),
        terminals: (0..rows).map(|i| i % 997 == 0).collect(),
        timeouts: (0..rows).map(|i| i % 1000 == 999).collect(),
        next_observations: Some(m(7, 2.0)),
        ..DatasetParts::default()
    };
    parts.infos.insert("goal".into(), m(2, 3.0));
    parts.metadata.insert(
        "policy/fc0/weight".into(),
        Meta::Array {
            shape: vec![2, 3],
            data: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.5],
        },
    );
    parts.metadata.insert("policy/nonlinearity".into(), Meta::Str("relu".into()));
    parts.metadata.insert("name".into(), Meta::Str("maze2d-ü".into()));
    parts.metadata.insert("empty".into(), Meta::Str(String::new()));
    parts.metadata.insert("discount".into(), Meta::Float(0.99));
    parts.metadata.insert("seed".into(), Meta::Int(-5));
    let ds = Dataset::new(parts, Path::new("synthetic")).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("big.hdf5");
    d4rl::save(&ds, &out, &SaveOptions::default()).unwrap();
    assert_eq!(d4rl::load(&out).unwrap(), ds);
}

#[test]
fn save_is_atomic() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("data.hdf5");
    std::fs::write(&out, b"previous contents").unwrap();
    // `seed` as a dataset and as a group: the write fails after the arrays are written.
    let mut parts = d4rl::load(&fixture("d4rl_maze2d_small.hdf5")).unwrap().into_parts();
    parts.metadata.insert("seed".into(), Meta::Int(1));
    parts.metadata.insert("seed/value".into(), Meta::Int(2));
    let ds = Dataset::new(parts, Path::new("synthetic")).unwrap();
    let err = d4rl::save(&ds, &out, &SaveOptions::default()).unwrap_err().to_string();
    assert!(err.contains("cannot write"), "{err}");
    assert_eq!(std::fs::read(&out).unwrap(), b"previous contents");
    let left: Vec<_> = std::fs::read_dir(tmp.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(left, vec![std::ffi::OsString::from("data.hdf5")], "the temporary file is removed");

    // A good save replaces the old file.
    let good = d4rl::load(&fixture("d4rl_maze2d_small.hdf5")).unwrap();
    d4rl::save(&good, &out, &SaveOptions::default()).unwrap();
    assert_eq!(d4rl::load(&out).unwrap(), good);
    assert_eq!(std::fs::read_dir(tmp.path()).unwrap().count(), 1);
}

#[test]
fn save_errors_name_the_problem() {
    let ds = d4rl::load(&fixture("d4rl_float_terminals_small.hdf5")).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let err = d4rl::save(&ds, &tmp.path().join("x.hdf5"), &SaveOptions { compression_level: 10 })
        .unwrap_err()
        .to_string();
    assert!(err.contains("compression_level 10") && err.contains("fix:"), "{err}");
    // A missing parent directory is created ...
    let nested = tmp.path().join("new_dir").join("x.hdf5");
    d4rl::save(&ds, &nested, &SaveOptions::default()).unwrap();
    assert_eq!(d4rl::load(&nested).unwrap(), ds);
    // ... but a parent that is a file cannot be, and the error names it.
    let err = d4rl::save(&ds, &nested.join("y.hdf5"), &SaveOptions::default())
        .unwrap_err()
        .to_string();
    assert!(err.contains("x.hdf5"), "{err}");
    let err = d4rl::save(&ds, tmp.path(), &SaveOptions::default()).unwrap_err().to_string();
    assert!(err.contains("directory"), "{err}");
}

#[test]
fn h5py_reads_our_files_back() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let python = root.join(".venv/bin/python");
    if !python.exists() {
        println!(
            "skipped: {} not found (run scripts/fixtures/setup_venv.sh to enable this check)",
            python.display()
        );
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let mut args: Vec<PathBuf> = Vec::new();
    for (name, ds) in all_fixture_datasets().into_iter().filter(|(n, _)| n.starts_with("d4rl_")) {
        let out = tmp.path().join(name);
        d4rl::save(&ds, &out, &SaveOptions::default()).unwrap();
        args.extend([out, fixture(name)]);
    }
    let script = root.join("scripts/fixtures/make_hdf5_fixtures.py");
    let run = Command::new(&python).arg(script).arg("--check").args(&args).output().unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&run.stdout), String::from_utf8_lossy(&run.stderr));
    assert!(run.status.success(), "h5py check failed:\n{text}");
    assert_eq!(text.matches("OK ").count(), 3, "{text}");
}

/// Loads `name` and returns the error message, which must name the file.
fn load_err(path: &Path) -> String {
    let msg = data::load(path).unwrap_err().to_string();
    assert!(msg.contains(&path.display().to_string()), "the message names the file: {msg}");
    msg
}

fn assert_has(msg: &str, parts: &[&str]) {
    for p in parts {
        assert!(msg.contains(p), "`{p}` not in: {msg}");
    }
}

#[test]
fn error_file_not_found() {
    let msg = load_err(&fixture("no_such_dataset.hdf5"));
    assert_has(&msg, &["no dataset file at", "fix:", "skillrl data gen <task> --out PATH"]);
    let msg = minari::load(&fixture("no_such_minari_dir")).unwrap_err().to_string();
    assert_has(&msg, &["no_such_minari_dir", "skillrl data gen"]);
}

#[test]
fn error_not_hdf5() {
    let msg = load_err(&fixture("hdf5_expected.json"));
    assert_has(&msg, &["not a readable HDF5 file (", "signature", "fix:", "corrupt"]);
}

#[test]
fn error_truncated() {
    let msg = load_err(&fixture("d4rl_truncated.hdf5"));
    assert_has(
        &msg,
        &[
            "the file is truncated: it has 20351 bytes but its HDF5 superblock records 40702",
            "fix:",
            "download it again",
        ],
    );
}

#[test]
fn a_file_cut_anywhere_is_an_error_not_zeros() {
    let tmp = tempfile::tempdir().unwrap();
    for name in ["d4rl_maze2d_small.hdf5", "minari_pointmaze_small/data/main_data.hdf5"] {
        let bytes = std::fs::read(fixture(name)).unwrap();
        let cut_path = tmp.path().join("cut.hdf5");
        for cut in (0..bytes.len()).step_by(1999).chain([bytes.len() - 1]) {
            std::fs::write(&cut_path, &bytes[..cut]).unwrap();
            let msg = data::load(&cut_path).unwrap_err().to_string();
            assert!(
                msg.contains("truncated") || msg.contains("not a readable HDF5 file"),
                "{name} cut at {cut}: {msg}"
            );
        }
    }
}

#[test]
fn error_missing_key() {
    let msg = load_err(&fixture("d4rl_missing_actions.hdf5"));
    assert_has(
        &msg,
        &[
            "missing key `actions`",
            "fix:",
            "`observations`, `actions`, `rewards` and `terminals`",
        ],
    );
}

#[test]
fn error_length_mismatch() {
    let msg = load_err(&fixture("d4rl_length_mismatch.hdf5"));
    assert_has(&msg, &["key `rewards` has 9 rows but `observations` has 10", "fix:", "truncated"]);
}

#[test]
fn error_nan() {
    let msg = load_err(&fixture("d4rl_nan.hdf5"));
    assert_has(&msg, &["key `observations` holds a non-finite value (NaN) at row 3", "fix:", "NaN"]);
}

#[test]
fn error_wrong_rank() {
    let msg = load_err(&fixture("d4rl_wrong_rank.hdf5"));
    assert_has(
        &msg,
        &["key `observations` has shape (10, 2, 2) but must be (rows, dim)", "fix:", "2-D"],
    );
}

#[test]
fn error_wrong_dtype() {
    let msg = load_err(&fixture("d4rl_wrong_dtype.hdf5"));
    assert_has(
        &msg,
        &[
            "key `actions` has datatype string",
            "expected a float, integer or bool array",
            "fix:",
        ],
    );
}

#[test]
fn error_directory_given_to_d4rl_reader() {
    let dir = fixture("minari_pointmaze_small");
    let msg = d4rl::load(&dir).unwrap_err().to_string();
    assert_has(&msg, &["is a directory", "fix:", "data::load"]);
}

#[test]
fn error_d4rl_file_given_to_minari_reader() {
    let msg = minari::load(&fixture("d4rl_maze2d_small.hdf5")).unwrap_err().to_string();
    assert_has(&msg, &["no `episode_<id>` groups", "fix:", "d4rl::load"]);
}

#[test]
fn metadata_keys_are_paths_below_metadata() {
    let ds = d4rl::load(&fixture("d4rl_locomotion_small.hdf5")).unwrap();
    let keys: Vec<&str> = ds.metadata().keys().map(String::as_str).collect();
    assert_eq!(
        keys,
        [
            "algorithm",
            "discount",
            "iteration",
            "policy/fc0/weight",
            "policy/nonlinearity",
            "seed"
        ]
    );
    let want: BTreeMap<&str, usize> = [("observations", 11), ("next_observations", 11), ("actions", 3)].into();
    for (key, cols) in want {
        assert_eq!(array(&ds, key).0, cols, "{key}");
    }
}
