//! The over-optimisation study as a library call: every model trained once and evaluated under
//! both budgets, every finished cell reused by a second call, a changed budget evaluated alone,
//! its validation, and the table's format.

use std::path::{Path, PathBuf};
use std::time::SystemTime;

use skillrl::experiment::{ConfigSource, DataSource, EvalRecord, Experiment};
use skillrl::pipeline::{Algo, RunConfig};
use skillrl::run::RunDir;
use skillrl::study::{CemBudget, Event, Model, OveroptStudy, OveroptTable, Row};

/// OPOSM's VAE and the VQ models at toy size, planning two skills ahead, so that training and
/// evaluating every model takes seconds.
const TINY: &str = "[vae.model]\nhorizon = 8\nhidden = 16\nencoder_layers = 1\n\
    [vae.train]\nsteps = 6\nbatch_size = 8\nsteps_per_epoch = 3\n\
    [vq.model]\nhorizon = 8\nhidden = 16\nencoder_layers = 1\ncodes = 2\n\
    [vq.train]\nsteps = 6\nbatch_size = 8\nsteps_per_epoch = 3\n\
    [oposm]\ndepth = 2\n[vq_cem]\ndepth = 2\n[skill_policy]\nreplan_every = 4\n";

const SHORT: CemBudget = CemBudget {
    population: 4,
    iterations: 1,
};
const LONG: CemBudget = CemBudget {
    population: 6,
    iterations: 2,
};

fn study(dir: &Path) -> OveroptStudy {
    let config = dir.join("tiny.toml");
    std::fs::write(&config, TINY).unwrap();
    OveroptStudy {
        task: "maze2d-umaze-v1".into(),
        config: ConfigSource::file(config),
        data: DataSource {
            dir: dir.join("data"),
            generate_rows: Some(3000),
            ..DataSource::default()
        },
        runs_dir: dir.join("runs"),
        codes: vec![1, 2],
        short: SHORT,
        long: LONG,
        episodes: 2,
        out: Some(dir.join("results/overopt.md")),
        ..OveroptStudy::default()
    }
}

/// What one call did: per cell (model, budget, cached), and whether anything was generated,
/// trained or evaluated.
#[derive(Default)]
struct Seen {
    cells: Vec<(Model, CemBudget, bool)>,
    reused: Vec<(Model, Vec<&'static str>)>,
    worked: bool,
}

fn run(study: &OveroptStudy) -> (OveroptTable, Seen) {
    let mut seen = Seen::default();
    let table = study
        .run(&mut |e| match e {
            Event::Progress { .. } => seen.worked = true,
            Event::Trained { model, trained } => seen.reused.push((model, trained.reused.iter().map(|(s, _)| *s).collect())),
            Event::Cell { model, budget, cached, .. } => seen.cells.push((model, budget, cached)),
        })
        .unwrap();
    (table, seen)
}

fn modified(path: &Path) -> SystemTime {
    std::fs::metadata(path).unwrap().modified().unwrap()
}

#[test]
fn every_model_is_trained_once_and_evaluated_under_both_budgets_and_a_rerun_reuses_every_cell() {
    let dir = tempfile::tempdir().unwrap();
    let study = study(dir.path());
    // `skillrl run vq-cem` of the same config trained k = 2 (the config's own) before: the study
    // links that model instead of training it again.
    let mut plain = Experiment::new(Algo::VqCem, &study.task);
    (plain.config, plain.data) = (study.config.clone(), study.data.clone());
    plain.out = Some(study.runs_dir.join(plain.run_name()));
    plain.train(&mut |_| {}).unwrap();

    let (table, seen) = run(&study);
    let (oposm, k1, k2) = (Model::Oposm, Model::Vq { codes: 1 }, Model::Vq { codes: 2 });
    let models: Vec<Model> = table.rows.iter().map(|r| r.model).collect();
    assert_eq!(models, [oposm, k1, k2]);
    // Every short cell comes before the first long one; k = 1, one plan, has no long cell.
    let expected: Vec<(Model, CemBudget, bool)> = [SHORT, LONG]
        .into_iter()
        .flat_map(|b| models.iter().filter(move |m| b == SHORT || **m != k1).map(move |&m| (m, b, false)))
        .collect();
    assert_eq!(seen.cells, expected);
    assert_eq!(seen.reused, [(oposm, vec![]), (k1, vec![]), (k2, vec!["vq"])]);
    assert!(table.rows[1].long.is_none() && k1.has_one_plan() && !k2.has_one_plan());
    for row in &table.rows {
        for eval in [&row.short, &row.long].into_iter().filter(|e| e.is_some() || row.model != k1) {
            let eval = eval.as_ref().unwrap();
            assert_eq!((eval.algo, eval.episodes), (row.model.algo(), 2));
            assert!(eval.normalized_mean.is_finite());
        }
    }
    let runs = &study.runs_dir;
    let dirs: Vec<PathBuf> = table.rows.iter().map(|r| r.run_dir.clone()).collect();
    assert_eq!(
        dirs,
        [
            runs.join("oposm-maze2d-umaze-v1-tiny-s0"),
            runs.join("vq-cem-maze2d-umaze-v1-tiny-s0-k1"),
            runs.join("vq-cem-maze2d-umaze-v1-tiny-s0-k2"),
        ]
    );
    let config = |run: &Path| RunDir::open(run).unwrap().config::<RunConfig>().unwrap();
    assert_eq!(config(&dirs[1]).vq.model.codes, 1);
    assert_eq!(config(&dirs[2]).vq.model.codes, 2);
    // Each cell keeps the planner it acted with: the budget over the run's other CEM values.
    let cell: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dirs[2].join("eval-cem-6x2.json")).unwrap()).unwrap();
    assert_eq!(
        (&cell["config"]["vq_cem"]["population"], &cell["config"]["vq_cem"]["iterations"]),
        (&6.into(), &2.into())
    );
    assert_eq!(cell["config"]["vq_cem"]["depth"], 2);
    // The run's own config is untouched: the budgets exist only at evaluation.
    assert_eq!(config(&dirs[0]).oposm.population, 100);

    let out = dir.path().join("results/overopt.md");
    let markdown = std::fs::read_to_string(&out).unwrap();
    assert_eq!(markdown, table.markdown());
    assert!(markdown.starts_with("| model | score, CEM 4x1 | success, CEM 4x1 | score, CEM 6x2 | success, CEM 6x2 |\n"));
    for model in ["OPOSM", "VQ k=1", "VQ k=2"] {
        assert_eq!(markdown.matches(&format!("\n| {model} | ")).count(), 1, "{markdown}");
    }
    assert!(!markdown.contains("| – |"), "{markdown}");
    assert!(
        markdown.contains("| VQ k=1 | ") && markdown.contains(" | as short (one plan) | as short |"),
        "{markdown}"
    );
    assert!(!dirs[1].join("eval-cem-6x2.json").exists());
    let records: OveroptTable = serde_json::from_str(&std::fs::read_to_string(out.with_extension("json")).unwrap()).unwrap();
    assert_eq!(records, table);

    // The same study again trains and evaluates nothing: every cell is read back.
    let cells: Vec<PathBuf> = dirs
        .iter()
        .flat_map(|d| [d.join("eval-cem-4x1.json"), d.join("eval-cem-6x2.json")])
        .filter(|c| c.is_file())
        .collect();
    assert_eq!(cells.len(), 5);
    let weights = [dirs[0].join("vae/best.safetensors"), dirs[1].join("vq/best.safetensors")];
    let stamps: Vec<SystemTime> = cells.iter().chain(&weights).map(|p| modified(p)).collect();
    let (again, seen) = run(&study);
    assert!(!seen.worked, "a finished study reported work");
    assert!(seen.cells.iter().all(|&(_, _, cached)| cached), "{:?}", seen.cells);
    assert_eq!(seen.cells.len(), 5);
    assert_eq!(again.rows, table.rows);
    let after: Vec<SystemTime> = cells.iter().chain(&weights).map(|p| modified(p)).collect();
    assert_eq!(stamps, after);

    // Another long budget evaluates only the long column.
    let longer = CemBudget {
        population: 8,
        iterations: 2,
    };
    let (third, seen) = run(&OveroptStudy {
        long: longer,
        ..study.clone()
    });
    let evaluated: Vec<(Model, CemBudget)> = seen.cells.iter().filter(|c| !c.2).map(|&(m, b, _)| (m, b)).collect();
    assert_eq!(evaluated, [(oposm, longer), (k2, longer)]);
    assert_eq!(
        third.rows.iter().map(|r| &r.short).collect::<Vec<_>>(),
        table.rows.iter().map(|r| &r.short).collect::<Vec<_>>()
    );
    assert!(dirs[0].join("eval-cem-8x2.json").is_file() && dirs[0].join("eval-cem-6x2.json").is_file());
}

#[test]
fn a_bad_study_is_refused_before_anything_runs_naming_the_field_and_the_fix() {
    let dir = tempfile::tempdir().unwrap();
    let base = study(dir.path());
    let budget = |population, iterations| CemBudget { population, iterations };
    let few_elites = dir.path().join("few-elites.toml");
    std::fs::write(&few_elites, "[oposm]\nelite_fraction = 0.1\n").unwrap();
    let cases: Vec<(OveroptStudy, &[&str])> = vec![
        (
            OveroptStudy {
                codes: vec![],
                ..base.clone()
            },
            &["`codes` list is empty", "--codes 1,4,8,32,128"],
        ),
        (
            OveroptStudy {
                codes: vec![4, 0],
                ..base.clone()
            },
            &["`codes` has k = 0", "k ≥ 1"],
        ),
        (
            OveroptStudy {
                codes: vec![4, 8, 4],
                ..base.clone()
            },
            &["k = 4 twice", "once"],
        ),
        (
            OveroptStudy {
                long: budget(3, 10),
                ..base.clone()
            },
            &[
                "`long` CEM budget 3x10 keeps 1 elite",
                "elite_fraction = 0.5",
                "population of at least 4",
            ],
        ),
        (
            OveroptStudy {
                config: ConfigSource::file(&few_elites),
                short: budget(10, 10),
                ..base.clone()
            },
            &[
                "`short` CEM budget 10x10 keeps 1 elite",
                "[oposm] elite_fraction = 0.1",
                "at least 20",
            ],
        ),
        (
            OveroptStudy {
                short: budget(0, 10),
                ..base.clone()
            },
            &["`short` CEM budget 0x10 has a zero count", "e.g. 100x10"],
        ),
        (
            OveroptStudy {
                long: SHORT,
                ..base.clone()
            },
            &["`short` and `long` CEM budgets are the same (4x1)", "10000x1000"],
        ),
        (
            OveroptStudy {
                episodes: 0,
                ..base.clone()
            },
            &["`episodes` is 0", "50"],
        ),
        (
            OveroptStudy {
                task: "maze2d-huge-v1".into(),
                ..base.clone()
            },
            &["unknown task `maze2d-huge-v1`"],
        ),
        (
            OveroptStudy {
                out: Some(dir.path().join("table.json")),
                ..base.clone()
            },
            &["is a .json file", "markdown file"],
        ),
    ];
    for (study, expected) in cases {
        let err = study.run(&mut |_| panic!("a refused study reported work")).unwrap_err().to_string();
        for part in expected {
            assert!(err.contains(part), "`{part}` missing from: {err}");
        }
    }
    assert!(!base.runs_dir.exists() && !base.data.dir.exists(), "a refused study left files");
}

fn record(normalized_mean: f64, normalized_stderr: f64, success_rate: f64) -> EvalRecord {
    EvalRecord {
        algo: Algo::Oposm,
        task: "maze2d-large-v1".into(),
        config: "cpu".into(),
        train_seed: 1,
        eval_seed: 100,
        episodes: 4,
        physics: "mj2".into(),
        normalized_mean,
        normalized_stderr,
        return_mean: 0.0,
        success_rate,
        time_to_goal_mean: None,
        normalized: vec![],
        wall_seconds: 1.0,
    }
}

#[test]
fn the_table_has_a_row_per_model_and_a_score_and_success_column_per_budget() {
    let row = |model, short, long| Row {
        model,
        run_dir: PathBuf::from("runs/x"),
        short,
        long,
    };
    let table = OveroptTable {
        study: OveroptStudy {
            config: ConfigSource::preset("cpu"),
            seed: 1,
            episodes: 4,
            ..OveroptStudy::default()
        },
        rows: vec![
            row(Model::Oposm, Some(record(61.24, 4.04, 0.75)), Some(record(-1.0, 0.5, 0.0))),
            row(Model::Vq { codes: 8 }, Some(record(100.0, 0.0, 1.0)), None),
        ],
    };
    let expected = "\
| model | score, CEM 100x10 | success, CEM 100x10 | score, CEM 10000x1000 | success, CEM 10000x1000 |
|---|---|---|---|---|
| OPOSM | 61.2 ± 4.0 | 75% (3/4) | -1.0 ± 0.5 | 0% (0/4) |
| VQ k=8 | 100.0 ± 0.0 | 100% (4/4) | – | – |

maze2d-large-v1, config `cpu`, training seed 1; 4 evaluation episodes (seed 100) per cell. Score: D4RL \
normalized ×100, mean ± standard error over episodes; success: episodes that reached the goal. CEM P×I: \
population P, I iterations, every other planner value the run's ([oposm], [vq_cem]). –: not evaluated yet. \
One plan: with a single code every plan is the same, so the long budget cannot change the result and is \
not run.

Thesis Table 3.2 (antmaze-large-diverse, success % of 50 episodes), CEM 100×10: k=1 0, k=4 66, k=8 74.3, \
k=32 72, k=128 68, k=1024 68, OPOSM 70.2; CEM 10000×1000: k=4 48, k=8 64, k=32 58, k=128 36, k=1024 18, \
OPOSM 46.
";
    assert_eq!(table.markdown(), expected);
}
