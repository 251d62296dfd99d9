//! The `skillrl` binary end to end: generate, inspect, train, evaluate, and its error messages.

use std::path::Path;
use std::process::{Command, Output};

fn skillrl(dir: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_skillrl"))
        .args(args)
        .current_dir(dir)
        .output()
        .expect("the binary runs")
}

fn ok(dir: &Path, args: &[&str]) -> String {
    let out = skillrl(dir, args);
    assert!(
        out.status.success(),
        "skillrl {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

fn fails(dir: &Path, args: &[&str]) -> String {
    let out = skillrl(dir, args);
    assert!(!out.status.success(), "skillrl {args:?} should fail");
    String::from_utf8(out.stderr).unwrap()
}

#[test]
fn generate_inspect_train_and_evaluate() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    ok(
        d,
        &[
            "data",
            "gen",
            "maze2d-umaze-v1",
            "--samples",
            "3000",
            "--seed",
            "1",
            "--out",
            "umaze.hdf5",
        ],
    );
    let info: serde_json::Value = serde_json::from_str(&ok(d, &["data", "info", "umaze.hdf5", "--json"])).unwrap();
    assert_eq!(
        (info["rows"].as_u64(), info["obs_dim"].as_u64(), info["act_dim"].as_u64()),
        (Some(3000), Some(4), Some(2))
    );
    assert!(info["episodes"].as_u64().unwrap() > 5);
    let keys: Vec<&str> = info["keys"].as_array().unwrap().iter().map(|k| k.as_str().unwrap()).collect();
    for key in [
        "observations",
        "actions",
        "rewards",
        "terminals",
        "timeouts",
        "infos/goal",
        "infos/qpos",
        "infos/qvel",
    ] {
        assert!(keys.contains(&key), "{key} missing from {keys:?}");
    }
    assert!(ok(d, &["data", "info", "umaze.hdf5"]).contains("rows        3000"));

    let report: serde_json::Value = serde_json::from_str(&ok(
        d,
        &[
            "eval",
            "--task",
            "maze2d-umaze-v1",
            "--policy",
            "expert",
            "--episodes",
            "5",
            "--json",
        ],
    ))
    .unwrap();
    for field in [
        "task",
        "episodes",
        "return_mean",
        "return_stderr",
        "normalized_mean",
        "normalized_stderr",
        "success_rate",
    ] {
        assert!(!report[field].is_null(), "eval --json lacks `{field}`: {report}");
    }
    assert_eq!(report["success_rate"], 1.0);

    ok(d, &["train", "bc", "--dataset", "umaze.hdf5", "--steps", "5", "--out", "bc"]);
    let bc: serde_json::Value = serde_json::from_str(&ok(d, &["eval", "--policy", "bc", "--episodes", "3", "--json"])).unwrap();
    assert_eq!(
        (bc["policy"].as_str(), bc["task"].as_str(), bc["episodes"].as_u64()),
        (Some("bc"), Some("maze2d-umaze-v1"), Some(3))
    );
}

#[test]
fn bad_input_names_the_problem_and_the_fix() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let err = fails(d, &["data", "info", "nowhere.hdf5"]);
    assert!(err.contains("nowhere.hdf5") && err.contains("skillrl data gen"), "{err}");
    let err = fails(d, &["eval", "--task", "maze2d-tiny-v1", "--policy", "expert"]);
    assert!(
        err.contains("unknown task `maze2d-tiny-v1`") && err.contains("maze2d-large-v1"),
        "{err}"
    );
    let err = fails(d, &["eval", "--task", "maze2d-umaze-v1", "--policy", "genius"]);
    assert!(err.contains("unknown policy `genius`") && err.contains("run directory"), "{err}");
    let err = fails(d, &["eval", "--policy", "expert"]);
    assert!(err.contains("--task is required"), "{err}");
    let err = fails(d, &["data", "gen", "maze2d-umaze-v1", "--physics", "mj9"]);
    assert!(err.contains("unknown physics profile `mj9`"), "{err}");
    std::fs::write(d.join("bad.toml"), "[vae]\nbogus = 1\n").unwrap();
    ok(d, &["data", "gen", "maze2d-umaze-v1", "--samples", "500", "--out", "u.hdf5"]);
    let err = fails(d, &["train", "vae", "--dataset", "u.hdf5", "--config", "bad.toml"]);
    assert!(err.contains("bad.toml") && err.contains("unknown field `bogus`"), "{err}");
}

/// A tiny LDCP run, a goal prior added to it, every skill policy evaluated from it, and both
/// figures drawn.
#[test]
fn diffusion_pipeline_end_to_end() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    ok(d, &["data", "gen", "maze2d-umaze-v1", "--samples", "3000", "--out", "u.hdf5"]);
    let tiny = "[vae.model]\nhorizon = 8\nhidden = 16\nencoder_layers = 1\n[vae.train]\nbatch_size = 8\n\
                [prior]\nstride = 4\n[prior.model]\nwidths = [16, 8]\nembed = 16\ntime_features = 8\n[prior.train]\nbatch_size = 16\n\
                [goal_prior.model]\nwidths = [16, 8]\nembed = 16\ntime_features = 8\n[goal_prior.train]\nbatch_size = 16\n\
                [vq.model]\nhorizon = 8\nhidden = 16\nencoder_layers = 1\n[vq.train]\nbatch_size = 8\n[vq_cem]\npopulation = 8\niterations = 2\ndepth = 2\n[vq_search]\nlimit = 100000\n\
                [q]\nbatch_size = 8\nstride = 4\n[q.support]\nsamples = 4\n\
                [skill_policy]\nreplan_every = 4\n[sampling]\nsamples = 3\n[oposm]\npopulation = 8\niterations = 2\ndepth = 2\n";
    std::fs::write(d.join("tiny.toml"), tiny).unwrap();
    let base = ["--dataset", "u.hdf5", "--config", "tiny.toml", "--out", "run"];
    ok(
        d,
        &[&["train", "ldcp"][..], &base, &["--steps", "4", "--prior-steps", "4"]].concat(),
    );
    let err = fails(d, &["eval", "--policy", "ldgc:run", "--episodes", "1"]);
    assert!(err.contains("goal-prior") && err.contains("skillrl train"), "{err}");
    let out = ok(d, &["train", "prior", "--vae", "run", "--goal", "hindsight", "--steps", "3"]);
    assert!(out.contains("--policy ldgc:run"), "{out}");
    for policy in ["run", "ldgc:run", "skill-bc:run", "oposm:run"] {
        let report: serde_json::Value = serde_json::from_str(&ok(
            d,
            &[
                "eval",
                "--policy",
                policy,
                "--episodes",
                "2",
                "--sampler",
                "dpm",
                "--steps",
                "4",
                "--json",
            ],
        ))
        .unwrap();
        assert_eq!(report["episodes"], 2, "{policy}: {report}");
    }
    let err = fails(d, &["eval", "--policy", "run", "--sampler", "ddim", "--steps", "1000"]);
    assert!(err.contains("steps") && err.contains("1000"), "{err}");
    let err = fails(d, &["eval", "--policy", "dqn:run"]);
    assert!(err.contains("unknown algorithm `dqn`"), "{err}");
    // A stage's config is fixed once it has started: another model needs another directory.
    std::fs::write(d.join("wider.toml"), "[model]\nembed = 32\n").unwrap();
    let err = fails(d, &["train", "prior", "--vae", "run", "--config", "wider.toml"]);
    assert!(err.contains("another config") && err.contains("delete"), "{err}");
    ok(d, &[&["train", "vq"][..], &base[..4], &["--out", "vq", "--steps", "3"]].concat());
    for policy in ["vq", "vq-search:vq"] {
        let report: serde_json::Value = serde_json::from_str(&ok(d, &["eval", "--policy", policy, "--episodes", "2", "--json"])).unwrap();
        assert_eq!(report["episodes"], 2, "{policy}: {report}");
    }
    for (algo, out) in [("ldcq", "ldcq"), ("bcq-h", "bcqh")] {
        ok(
            d,
            &[
                &["train", algo][..],
                &base[..4],
                &["--out", out, "--steps", "3", "--prior-steps", "3", "--q-steps", "3"],
            ]
            .concat(),
        );
        let report: serde_json::Value = serde_json::from_str(&ok(d, &["eval", "--policy", out, "--episodes", "2", "--json"])).unwrap();
        assert_eq!(
            (report["policy"].as_str(), report["episodes"].as_u64()),
            (Some(algo), Some(2)),
            "{report}"
        );
    }
    ok(d, &["plot", "latents", "run"]);
    ok(d, &["plot", "curves", "run"]);
    for png in ["latents.png", "curves-vae.png", "curves-prior.png"] {
        assert!(std::fs::read(d.join("run").join(png)).unwrap().starts_with(b"\x89PNG"), "{png}");
    }
}

/// `skillrl run` for two algorithms, run again (all cached), then `skillrl report` over both.
#[test]
fn run_then_report() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    ok(d, &["data", "gen", "maze2d-umaze-v1", "--samples", "3000", "--out", "u.hdf5"]);
    let tiny = "[vae.model]\nhorizon = 8\nhidden = 16\nencoder_layers = 1\n[vae.train]\nsteps = 4\nbatch_size = 8\n\
                [bc]\nhidden = 16\n[bc.train]\nsteps = 4\nbatch_size = 16\n\
                [prior]\nstride = 4\n[prior.model]\nwidths = [16, 8]\nembed = 16\ntime_features = 8\n[prior.train]\nsteps = 3\nbatch_size = 16\n\
                [goal_prior]\nstride = 4\n[goal_prior.model]\nwidths = [16, 8]\nembed = 16\ntime_features = 8\n[goal_prior.train]\nsteps = 3\nbatch_size = 16\n\
                [q]\nsteps = 3\nlog_every = 1\nbatch_size = 8\nstride = 4\n[q.support]\nsamples = 4\n\
                [skill_policy]\nreplan_every = 4\n[sampling]\nsamples = 3\n";
    std::fs::write(d.join("tiny.toml"), tiny).unwrap();
    let run = [
        "run",
        "ldcq,ldcp,bc",
        "--task",
        "maze2d-umaze-v1",
        "--config",
        "tiny.toml",
        "--dataset",
        "u.hdf5",
        "--episodes",
        "2",
    ];
    let out = ok(d, &run);
    assert!(
        out.contains("runs/ldcq-maze2d-umaze-v1-tiny-s0") && out.contains("runs/bc-maze2d-umaze-v1-tiny-s0"),
        "{out}"
    );
    assert!(out.contains("maze2d-umaze-v1      ldcq      normalized"), "{out}");
    assert!(out.contains("published: bc 3.8"), "{out}");
    // LDCP takes LDCQ's VAE and prior instead of training its own.
    assert_eq!(out.matches("reused from runs/ldcq-maze2d-umaze-v1-tiny-s0").count(), 2, "{out}");
    let again = ok(d, &run);
    assert_eq!(again.matches("done before").count(), 5 + 3 + 2, "{again}");

    // A later call reuses the stages of the runs it is pointed at.
    let ldgc = [&run[..1], &["ldgc"], &run[2..], &["--share", "runs/ldcq-maze2d-umaze-v1-tiny-s0"]].concat();
    let out = ok(d, &ldgc);
    assert!(out.contains("vae          reused from runs/ldcq-maze2d-umaze-v1-tiny-s0"), "{out}");

    let err = fails(d, &["run", "ldcq", "--task", "maze2d-umaze-v1", "--preset", "fast"]);
    assert!(err.contains("no `fast` preset") && err.contains("quick"), "{err}");
    let err = fails(d, &["run", "ldcq", "--task", "maze2d-umaze-v1", "--dataset", "missing.hdf5"]);
    assert!(err.contains("missing.hdf5") && err.contains("does not exist"), "{err}");

    let out = ok(
        d,
        &[
            "report",
            "runs/ldcq-maze2d-umaze-v1-tiny-s0",
            "runs/bc-maze2d-umaze-v1-tiny-s0",
            "--out",
            "results/table.md",
        ],
    );
    assert!(out.contains("results/table.md"), "{out}");
    let table = std::fs::read_to_string(d.join("results/table.md")).unwrap();
    assert!(
        table.contains("| maze2d-umaze-v1 | bc | tiny | 0 |") && table.contains("| 3.8 |"),
        "{table}"
    );
    assert!(table.contains("| maze2d-umaze-v1 | ldcq | tiny | 0 |"), "{table}");
    let png = d.join("results/curves-maze2d-umaze-v1-ldcq-tiny-q.png");
    assert!(std::fs::read(&png).unwrap().starts_with(b"\x89PNG"));
    let err = fails(d, &["report", "runs/nothing"]);
    assert!(err.contains("not a run directory"), "{err}");
}

/// `skillrl study overopt` at toy size: every model trained and evaluated under both budgets, the
/// table written, then the same call again reading every cell back; and its argument errors.
#[test]
fn study_overopt_then_again_from_the_cache() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    ok(d, &["data", "gen", "maze2d-umaze-v1", "--samples", "3000", "--out", "u.hdf5"]);
    let tiny = "[vae.model]\nhorizon = 8\nhidden = 16\nencoder_layers = 1\n[vae.train]\nsteps = 4\nbatch_size = 8\n\
                [vq.model]\nhorizon = 8\nhidden = 16\nencoder_layers = 1\n[vq.train]\nsteps = 4\nbatch_size = 8\n\
                [oposm]\ndepth = 2\n[vq_cem]\ndepth = 2\n[skill_policy]\nreplan_every = 4\n";
    std::fs::write(d.join("tiny.toml"), tiny).unwrap();
    let study = [
        "study",
        "overopt",
        "--task",
        "maze2d-umaze-v1",
        "--config",
        "tiny.toml",
        "--dataset",
        "u.hdf5",
        "--codes",
        "1,2",
        "--short",
        "4x1",
        "--long",
        "6x2",
        "--episodes",
        "2",
        "--out",
        "results/overopt.md",
    ];
    let out = ok(d, &study);
    for line in ["runs/oposm-maze2d-umaze-v1-tiny-s0", "runs/vq-cem-maze2d-umaze-v1-tiny-s0-k2"] {
        assert!(out.contains(line), "{line} missing from:\n{out}");
    }
    assert!(out.contains("VQ k=2    CEM 6x2         normalized"), "{out}");
    assert!(
        out.contains("wrote results/overopt.md") && out.contains("wrote results/overopt.json"),
        "{out}"
    );
    let table = std::fs::read_to_string(d.join("results/overopt.md")).unwrap();
    assert!(
        table.starts_with("| model | score, CEM 4x1 | success, CEM 4x1 | score, CEM 6x2 | success, CEM 6x2 |"),
        "{table}"
    );
    assert_eq!(
        table
            .lines()
            .filter(|l| l.starts_with("| OPOSM |") || l.starts_with("| VQ k="))
            .count(),
        3,
        "{table}"
    );
    let records: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d.join("results/overopt.json")).unwrap()).unwrap();
    assert_eq!(records["rows"].as_array().unwrap().len(), 3, "{records}");
    assert_eq!(records["rows"][0]["long"]["episodes"], 2, "{records}");

    let again = ok(d, &study);
    assert_eq!(again.matches("done before").count(), 3, "{again}");
    // Five cells: k = 1 has one plan, so its long cell is never run.
    assert_eq!(again.matches(", cached)").count(), 5, "{again}");

    let err = fails(d, &[&study[..10], &["--short", "100"]].concat());
    assert!(
        err.contains("`100` is not a CEM budget") && err.contains("POPULATIONxITERATIONS"),
        "{err}"
    );
    let err = fails(d, &[&study[..8], &["--codes", "0,8"]].concat());
    assert!(err.contains("k = 0") && err.contains("k ≥ 1"), "{err}");
}

#[test]
fn output_into_a_closed_pipe_ends_quietly() {
    // `skillrl tasks | head -0`: the reader is gone before the first line is printed.
    let mut child = Command::new(env!("CARGO_BIN_EXE_skillrl"))
        .arg("tasks")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("the binary runs");
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
}
