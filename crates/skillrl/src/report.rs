//! `skillrl report`: finished `skillrl run` directories aggregated per task, algorithm and config
//! into a markdown results table (mean ± standard error over seeds, beside the published numbers),
//! with one learning-curve chart per group and stage, a line per seed.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::env::score::Summary;
use crate::error::{Error, Result};
use crate::experiment::{EvalRecord, read_eval};
use crate::figures;
use crate::pipeline::{self, Algo};

/// A published score to compare with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reference {
    /// Where it is published.
    pub source: &'static str,
    /// The task.
    pub task: &'static str,
    /// The algorithm.
    pub algo: Algo,
    /// Normalized score ×100.
    pub mean: f64,
    /// Its standard error, where given.
    pub stderr: Option<f64>,
}

const THESIS: &str = "thesis Table 4.1";
const D4RL: &str = "D4RL paper (Fu et al. 2020) Table 2";

/// The published maze2d numbers (thesis Table 4.1 has maze2d-large-v1 only; D4RL's paper gives BC
/// on all three mazes).
pub const REFERENCES: &[Reference] = &[
    Reference {
        source: THESIS,
        task: "maze2d-large-v1",
        algo: Algo::Ldcq,
        mean: 150.1,
        stderr: Some(2.9),
    },
    Reference {
        source: THESIS,
        task: "maze2d-large-v1",
        algo: Algo::Ldgc,
        mean: 206.8,
        stderr: Some(3.1),
    },
    Reference {
        source: THESIS,
        task: "maze2d-large-v1",
        algo: Algo::Ldcp,
        mean: 184.3,
        stderr: None,
    },
    Reference {
        source: THESIS,
        task: "maze2d-large-v1",
        algo: Algo::Bc,
        mean: 5.0,
        stderr: None,
    },
    Reference {
        source: D4RL,
        task: "maze2d-umaze-v1",
        algo: Algo::Bc,
        mean: 3.8,
        stderr: None,
    },
    Reference {
        source: D4RL,
        task: "maze2d-medium-v1",
        algo: Algo::Bc,
        mean: 30.3,
        stderr: None,
    },
];

/// The published number for `algo` on `task`, preferring the thesis.
pub fn reference(task: &str, algo: Algo) -> Option<&'static Reference> {
    REFERENCES.iter().find(|r| r.task == task && r.algo == algo)
}

/// Lines that put a score on `task` in context: the published numbers for `algo` and for BC.
pub fn reference_lines(task: &str, algo: Algo) -> Vec<String> {
    let mut algos = vec![algo];
    if algo != Algo::Bc {
        algos.push(Algo::Bc);
    }
    algos
        .into_iter()
        .filter_map(|a| reference(task, a))
        .map(|r| format!("published: {} {} ({})", r.algo.name(), format_score(r.mean, r.stderr), r.source))
        .collect()
}

fn format_score(mean: f64, stderr: Option<f64>) -> String {
    match stderr {
        Some(se) => format!("{mean:.1} ± {se:.1}"),
        None => format!("{mean:.1}"),
    }
}

/// One finished run.
#[derive(Debug, Clone)]
pub struct RunResult {
    /// Its directory.
    pub dir: PathBuf,
    /// Its evaluation.
    pub eval: EvalRecord,
    /// Wall seconds per stage (including `eval`).
    pub timings: BTreeMap<String, f64>,
}

/// The seeds of one task, algorithm and config.
#[derive(Debug, Clone)]
pub struct Group {
    /// Task id.
    pub task: String,
    /// Algorithm.
    pub algo: Algo,
    /// Config label.
    pub config: String,
    /// Its runs, by training seed.
    pub runs: Vec<RunResult>,
}

impl Group {
    /// Mean and standard error over seeds of each seed's mean normalized score.
    pub fn score(&self) -> Summary {
        Summary::of(&self.runs.iter().map(|r| r.eval.normalized_mean).collect::<Vec<_>>())
    }

    /// Mean and standard error over seeds of each seed's score under the authors' maze2d rule
    /// ([`EvalRecord::arrival_normalized`]); `None` for a task without one.
    pub fn arrival_score(&self) -> Option<Summary> {
        let scores: Option<Vec<f64>> = self.runs.iter().map(|r| r.eval.arrival_normalized()).collect();
        Some(Summary::of(&scores?))
    }

    /// Mean success rate over seeds.
    pub fn success(&self) -> f64 {
        self.runs.iter().map(|r| r.eval.success_rate).sum::<f64>() / self.runs.len() as f64
    }

    /// Mean wall seconds per run, all stages.
    pub fn wall_seconds(&self) -> f64 {
        let total: f64 = self.runs.iter().map(|r| r.timings.values().sum::<f64>()).sum();
        total / self.runs.len() as f64
    }
}

/// Run directories grouped for a results table.
#[derive(Debug, Clone, Default)]
pub struct Report {
    /// The groups, sorted by task, algorithm, config.
    pub groups: Vec<Group>,
    /// Directories that have no evaluation yet, with the reason.
    pub unfinished: Vec<(PathBuf, String)>,
}

impl Report {
    /// Reads every run in `dirs`. A directory that is not a run is an error (a typo should not
    /// pass silently); a run without an evaluation is listed in [`Report::unfinished`].
    pub fn collect(dirs: &[PathBuf]) -> Result<Report> {
        let mut groups: BTreeMap<(String, String, String), Group> = BTreeMap::new();
        let mut unfinished = Vec::new();
        for dir in dirs {
            crate::run::RunDir::open(dir)?;
            let eval = match read_eval(dir) {
                Ok(eval) => eval,
                Err(e) => {
                    unfinished.push((dir.clone(), e.to_string()));
                    continue;
                }
            };
            let key = (eval.task.clone(), eval.algo.name().to_string(), eval.config.clone());
            let group = groups.entry(key).or_insert_with(|| Group {
                task: eval.task.clone(),
                algo: eval.algo,
                config: eval.config.clone(),
                runs: Vec::new(),
            });
            let timings = pipeline::read_timings(dir)?;
            group.runs.push(RunResult {
                dir: dir.clone(),
                eval,
                timings,
            });
        }
        let mut groups: Vec<Group> = groups.into_values().collect();
        for g in &mut groups {
            g.runs.sort_by_key(|r| r.eval.train_seed);
            let seeds: Vec<u64> = g.runs.iter().map(|r| r.eval.train_seed).collect();
            if let Some(w) = seeds.windows(2).find(|w| w[0] == w[1]) {
                return Err(Error::config(
                    format!("two runs of {} {} ({}) have seed {}", g.algo.name(), g.task, g.config, w[0]),
                    "pass each seed's run directory once",
                ));
            }
        }
        Ok(Report { groups, unfinished })
    }

    /// The results table as markdown.
    pub fn markdown(&self) -> String {
        let mut s = String::new();
        s.push_str(
            "| task | algorithm | config | seeds | normalized score | success | arrival-credited | published | wall time per run |\n",
        );
        s.push_str("|---|---|---|---|---|---|---|---|---|\n");
        for g in &self.groups {
            let score = g.score();
            let scored = if score.n > 1 {
                format!("{:.1} ± {:.1}", score.mean, score.stderr)
            } else {
                // One seed has no spread over seeds; say what the ± is instead.
                let e = &g.runs[0].eval;
                format!("{:.1} ± {:.1} (episodes)", e.normalized_mean, e.normalized_stderr)
            };
            let seeds: Vec<String> = g.runs.iter().map(|r| r.eval.train_seed.to_string()).collect();
            let published = reference(&g.task, g.algo).map_or("–".to_string(), |r| format_score(r.mean, r.stderr));
            let arrival = g
                .arrival_score()
                .map_or("–".to_string(), |a| format_score(a.mean, (a.n > 1).then_some(a.stderr)));
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {scored} | {:.0}% | {arrival} | {published} | {} |",
                g.task,
                g.algo.name(),
                g.config,
                seeds.join(", "),
                100.0 * g.success(),
                format_duration(g.wall_seconds())
            );
        }
        let episodes: Vec<usize> = self.groups.iter().flat_map(|g| g.runs.iter().map(|r| r.eval.episodes)).collect();
        if let (Some(lo), Some(hi)) = (episodes.iter().min(), episodes.iter().max()) {
            let n = if lo == hi { lo.to_string() } else { format!("{lo}–{hi}") };
            let _ = writeln!(
                s,
                "\nD4RL normalized score ×100, {n} evaluation episodes per seed; ± is the standard error over seeds \
                 (over episodes where a row has one seed). Arrival-credited: the same score as the authors' maze2d \
                 evaluation counts it, each episode credited with every step from its first arrival at the goal on \
                 (as if it stayed there), the rule behind the thesis' maze2d numbers; ± over seeds. Published: {}.",
                [THESIS, D4RL].join("; ")
            );
        }
        for (dir, why) in &self.unfinished {
            let _ = writeln!(s, "\nNot counted: {} ({why})", dir.display());
        }
        s
    }

    /// Writes the table to `out` (a markdown file) and one learning-curve PNG per group and stage
    /// beside it. Returns the files written.
    pub fn write(&self, out: &Path) -> Result<Vec<PathBuf>> {
        crate::fsio::write_atomic(out, self.markdown().as_bytes())?;
        let mut written = vec![out.to_path_buf()];
        let dir = out.parent().unwrap_or(Path::new("."));
        for g in &self.groups {
            let runs: Vec<(u64, &Path)> = g.runs.iter().map(|r| (r.eval.train_seed, r.dir.as_path())).collect();
            for (stage, chart) in figures::seed_curves(&runs)? {
                let path = dir.join(format!("curves-{}-{}-{}-{stage}.png", g.task, g.algo.name(), g.config));
                chart.save(&path)?;
                written.push(path);
            }
        }
        Ok(written)
    }
}

fn format_duration(seconds: f64) -> String {
    if seconds < 120.0 {
        format!("{seconds:.0} s")
    } else if seconds < 7200.0 {
        format!("{:.1} min", seconds / 60.0)
    } else {
        format!("{:.1} h", seconds / 3600.0)
    }
}
