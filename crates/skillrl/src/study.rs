//! The over-optimisation study (thesis §3.5.2, Table 3.2): does planning harder make a skill
//! model's agent worse? The same trained models are planned with a short CEM (the thesis'
//! default: population 100, 10 iterations) and an over-optimised one (population 10,000, 1000
//! iterations): OPOSM's continuous latents, and VQSkills with codebooks of k codes. With a
//! continuous latent a long search finds plans that exploit the world model's errors, and the
//! score drops; a small codebook leaves little to exploit, a very small one little to plan with
//! (on antmaze-large the thesis has OPOSM 70% → 46% success, VQ k = 8 74% → 64%, k = 128 68% → 18%).
//!
//! Each model is one `skillrl run` directory, trained or reused through [`Experiment`]; each
//! model × budget cell is one evaluation, kept in the run directory as
//! `eval-cem-<population>x<iterations>.json` together with the config the policy acted with, so
//! that a study run again (after an interruption, or with another long budget) redoes only the
//! cells it lacks. The table (markdown) and its records (JSON beside it) are rewritten after every
//! cell, the short column of every model first: the long budget costs orders of magnitude more.

use std::fmt::{self, Write as _};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::env::Task;
use crate::error::{Error, Result};
use crate::eval::EvalOptions;
use crate::experiment::{self, ConfigSource, DataSource, EVAL_SEED, EvalRecord, Experiment, Trained};
use crate::fsio;
use crate::pipeline::{Algo, RunConfig};
use crate::plan::CemConfig;

/// A CEM search budget: candidates per iteration and iterations. Every other CEM value (depth,
/// elite fraction, σs) is the run's config's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CemBudget {
    /// Candidates drawn per problem and iteration.
    pub population: usize,
    /// Refits per plan.
    pub iterations: usize,
}

impl CemBudget {
    /// The thesis' planner (Appendix A.1.2: 10 iterations; the OPOSM code's population 100).
    pub const SHORT: CemBudget = CemBudget {
        population: 100,
        iterations: 10,
    };
    /// The thesis' over-optimised planner (§3.5.2).
    pub const LONG: CemBudget = CemBudget {
        population: 10_000,
        iterations: 1000,
    };

    /// `cem` with this budget.
    pub fn apply(self, cem: &CemConfig) -> CemConfig {
        CemConfig {
            population: self.population,
            iterations: self.iterations,
            ..cem.clone()
        }
    }
}

/// `<population>x<iterations>`, as the command line takes it and the cache files are named.
impl fmt::Display for CemBudget {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}x{}", self.population, self.iterations)
    }
}

/// A row of the table: OPOSM's skill VAE, or a VQ skill model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", tag = "kind")]
pub enum Model {
    /// The β-VAE with its world model, planned over whitened continuous skills.
    Oposm,
    /// VQSkills with `codes` codes (k), planned with CEM snapped to the codebook (`vq-cem`).
    Vq {
        /// The codebook size k.
        codes: usize,
    },
}

impl Model {
    /// The algorithm the model's run trains and acts as.
    pub fn algo(self) -> Algo {
        match self {
            Model::Oposm => Algo::Oposm,
            Model::Vq { .. } => Algo::VqCem,
        }
    }

    /// Whether the model has a single plan: VQ with one code snaps every CEM sample to the same
    /// code sequence, so no budget changes what it executes (its 1000×10 cell on maze2d-large
    /// matched its 100×10 cell episode for episode) and the study evaluates it once.
    pub fn has_one_plan(self) -> bool {
        self == Model::Vq { codes: 1 }
    }

    /// The model's planner in a run's config.
    fn cem_mut(self, cfg: &mut RunConfig) -> &mut CemConfig {
        match self {
            Model::Oposm => &mut cfg.oposm,
            Model::Vq { .. } => &mut cfg.vq_cem,
        }
    }
}

/// `OPOSM`, `VQ k=8`: the table's row names.
impl fmt::Display for Model {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Model::Oposm => f.write_str("OPOSM"),
            Model::Vq { codes } => write!(f, "VQ k={codes}"),
        }
    }
}

/// The study's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OveroptStudy {
    /// The task (the thesis ran it on antmaze-large-diverse; maze2d-large-v1 by default here).
    pub task: String,
    /// The config of every model; the VQ models' codebook size (`vq.model.codes`) is set over it.
    pub config: ConfigSource,
    /// Seed of every training stage.
    pub seed: u64,
    /// The dataset every model trains on.
    pub data: DataSource,
    /// Where the models' run directories live: OPOSM's is `skillrl run oposm`'s own, so that the
    /// study reuses it; VQ's are `skillrl run vq-cem`'s with `-k<codes>` appended.
    pub runs_dir: PathBuf,
    /// The VQ codebook sizes k, one model each (thesis: 1, 4, 8, 32, 128 and 1024).
    pub codes: Vec<usize>,
    /// The planner every model is evaluated with first.
    pub short: CemBudget,
    /// The over-optimised planner.
    pub long: CemBudget,
    /// Evaluation episodes per cell (thesis Table 3.2: 50).
    pub episodes: usize,
    /// Evaluation seed: every cell sees the same start states.
    pub eval_seed: u64,
    /// The markdown table (its records go beside it, `.json`); `None`:
    /// `<runs_dir>/overopt-<task>-<config label>-s<seed>.md`.
    pub out: Option<PathBuf>,
}

impl Default for OveroptStudy {
    fn default() -> Self {
        OveroptStudy {
            task: "maze2d-large-v1".into(),
            config: ConfigSource::default(),
            seed: 0,
            data: DataSource::default(),
            runs_dir: PathBuf::from("runs"),
            codes: vec![1, 4, 8, 32, 128],
            short: CemBudget::SHORT,
            long: CemBudget::LONG,
            episodes: 50,
            eval_seed: EVAL_SEED,
            out: None,
        }
    }
}

/// Candidates one world-model pass may roll out, all episodes of an evaluation batch together.
/// The long budget's 10,000 candidates for a batch of 100 episodes would take gigabytes per hidden
/// layer, so its episodes are batched 10 at a time; results do not depend on the batch.
const CANDIDATES_PER_PASS: usize = 100_000;

impl OveroptStudy {
    /// Checks the study's own values and the planners they make with the config's other CEM
    /// values, before any dataset is generated or model trained. The rest of the config is
    /// checked as `skillrl run` checks it, when each model's run resolves it.
    pub fn validate(&self) -> Result<()> {
        Task::from_id(&self.task)?;
        if self.codes.is_empty() {
            return Err(Error::config(
                "the study's `codes` list is empty",
                "list the VQ codebook sizes to compare, e.g. --codes 1,4,8,32,128 (the thesis' Table 3.2)",
            ));
        }
        if self.codes.contains(&0) {
            return Err(Error::config(
                "the study's `codes` has k = 0, a codebook without codes",
                "use sizes k ≥ 1 (k = 1 is the thesis' degenerate case: a skill without information)",
            ));
        }
        if let Some(k) = self
            .codes
            .iter()
            .enumerate()
            .find_map(|(i, k)| self.codes[..i].contains(k).then_some(k))
        {
            return Err(Error::config(
                format!("the study's `codes` lists k = {k} twice"),
                "list each codebook size once",
            ));
        }
        if self.episodes == 0 {
            return Err(Error::config(
                "the study's `episodes` is 0",
                "evaluate every cell on some episodes: the thesis' Table 3.2 used 50",
            ));
        }
        if self.short == self.long {
            return Err(Error::config(
                format!("the study's `short` and `long` CEM budgets are the same ({})", self.short),
                "over-optimise with a larger `long` budget, e.g. 10000x1000 (the thesis')",
            ));
        }
        if self.out_path().extension().is_some_and(|e| e == "json") {
            return Err(Error::config(
                format!("the study's `out` {} is a .json file", self.out_path().display()),
                "name a markdown file such as results/overopt.md: its records are written beside it as .json",
            ));
        }
        let (oposm, vq) = (
            self.config.load(&self.task, Algo::Oposm)?,
            self.config.load(&self.task, Algo::VqCem)?,
        );
        for (field, budget) in [("short", self.short), ("long", self.long)] {
            for (section, cem) in [("oposm", &oposm.oposm), ("vq_cem", &vq.vq_cem)] {
                check_budget(field, budget, section, cem)?;
            }
        }
        for &codes in &self.codes {
            let mut vq = vq.vq.clone();
            vq.model.codes = codes;
            vq.validate()?;
        }
        Ok(())
    }

    /// The models, in the table's order: OPOSM, then VQ with each of `codes`.
    pub fn models(&self) -> Vec<Model> {
        let vq = self.codes.iter().map(|&codes| Model::Vq { codes });
        std::iter::once(Model::Oposm).chain(vq).collect()
    }

    /// Where the markdown table goes.
    pub fn out_path(&self) -> PathBuf {
        self.out.clone().unwrap_or_else(|| {
            let name = format!("overopt-{}-{}-s{}.md", self.task, self.config.label(), self.seed);
            self.runs_dir.join(name)
        })
    }

    /// The `skillrl run` that trains `model` and evaluates it with this study's options.
    pub fn experiment(&self, model: Model) -> Experiment {
        let mut exp = Experiment::new(model.algo(), &self.task);
        exp.config = self.config.clone();
        exp.seed = self.seed;
        exp.data = self.data.clone();
        exp.eval.episodes = self.episodes;
        exp.eval.seed = self.eval_seed;
        let plain = exp.run_name();
        exp.out = Some(match model {
            Model::Oposm => self.runs_dir.join(&plain),
            Model::Vq { codes } => {
                exp.config.set.push(format!("[vq.model]\ncodes = {codes}\n"));
                // `skillrl run vq-cem` or `vq-search` of the same config may have trained this
                // model already (when its k is the config's own), under the plain name.
                exp.share = [Algo::VqCem, Algo::VqSearch]
                    .iter()
                    .map(|&algo| self.runs_dir.join(Experiment { algo, ..exp.clone() }.run_name()))
                    .collect();
                self.runs_dir.join(format!("{plain}-k{codes}"))
            }
        });
        exp
    }

    /// Trains (or reuses) every model, evaluates each under the short budget, then each with more
    /// than one plan under the long one, writing the table after every cell; cells already in a
    /// run directory, made with the same config and evaluation options, are read instead of
    /// evaluated.
    pub fn run(&self, events: &mut dyn FnMut(Event)) -> Result<OveroptTable> {
        self.validate()?;
        let out = self.out_path();
        let mut table = OveroptTable {
            study: self.clone(),
            rows: Vec::new(),
        };
        let mut runs = Vec::new();
        for model in self.models() {
            let exp = self.experiment(model);
            let trained = exp.train(&mut |event| {
                events(Event::Progress {
                    model,
                    budget: None,
                    event,
                })
            })?;
            events(Event::Trained { model, trained: &trained });
            let short = self.cell(&exp, &trained, model, self.short, events)?;
            table.rows.push(Row {
                model,
                run_dir: trained.run_dir.clone(),
                short: Some(short),
                long: None,
            });
            table.write(&out)?;
            runs.push((exp, trained));
        }
        for (i, (exp, trained)) in runs.iter().enumerate() {
            let model = table.rows[i].model;
            if model.has_one_plan() {
                continue;
            }
            table.rows[i].long = Some(self.cell(exp, trained, model, self.long, events)?);
            table.write(&out)?;
        }
        Ok(table)
    }

    /// One cell: read from `trained`'s run directory if it is there, made the same way;
    /// otherwise evaluated and stored there.
    fn cell(
        &self,
        exp: &Experiment,
        trained: &Trained,
        model: Model,
        budget: CemBudget,
        events: &mut dyn FnMut(Event),
    ) -> Result<EvalRecord> {
        let path = trained.run_dir.join(format!("eval-cem-{budget}.json"));
        let adjust = |cfg: &mut RunConfig| {
            let cem = model.cem_mut(cfg);
            *cem = budget.apply(cem);
        };
        let mut config = trained.config.clone();
        adjust(&mut config);
        if let Some(cell) = read_cell(&path)?
            && cell.config == config
            && cell.eval.made_with(&exp.eval)
        {
            events(Event::Cell {
                model,
                budget,
                eval: &cell.eval,
                cached: true,
            });
            return Ok(cell.eval);
        }
        let mut exp = exp.clone();
        exp.eval.batch = (CANDIDATES_PER_PASS / budget.population).clamp(1, EvalOptions::default().batch);
        let eval = exp.evaluate(&trained.run_dir, adjust, &mut |event| {
            events(Event::Progress {
                model,
                budget: Some(budget),
                event,
            })
        })?;
        let cell = StoredCell { config, eval };
        let text = serde_json::to_string_pretty(&cell).expect("a study cell serialises");
        fsio::write_atomic(&path, text.as_bytes())?;
        events(Event::Cell {
            model,
            budget,
            eval: &cell.eval,
            cached: false,
        });
        Ok(cell.eval)
    }
}

/// `budget`'s counts, and the planner it makes with the other values of `cem`, the config's
/// `[section]` (`field` names the budget).
fn check_budget(field: &str, budget: CemBudget, section: &str, cem: &CemConfig) -> Result<()> {
    if budget.population == 0 || budget.iterations == 0 {
        return Err(Error::config(
            format!("the study's `{field}` CEM budget {budget} has a zero count"),
            format!("give `{field}` as POPULATIONxITERATIONS with both positive, e.g. 100x10"),
        ));
    }
    let planner = budget.apply(cem);
    let fraction = cem.elite_fraction;
    if fraction > 0.0 && fraction <= 1.0 && planner.elites() < 2 {
        // The smallest population that keeps two elites: at most ⌈2 / fraction⌉.
        let elites = |population| {
            CemConfig {
                population,
                ..planner.clone()
            }
            .elites()
        };
        let bound = (2.0 / fraction).ceil() as usize;
        let least = (1..=bound).find(|&p| elites(p) >= 2).unwrap_or(bound);
        return Err(Error::config(
            format!(
                "the study's `{field}` CEM budget {budget} keeps {} elite(s) at [{section}] elite_fraction = {fraction}; refitting a σ needs at least 2",
                planner.elites(),
            ),
            format!("give `{field}` a population of at least {least}"),
        ));
    }
    planner.validate().map_err(|e| match e {
        Error::Config { what, fix } => Error::config(format!("[{section}] with the study's `{field}` budget {budget}: {what}"), fix),
        other => other,
    })
}

/// A cell as a run directory keeps it: the evaluation, and the run's config as the policy acted
/// with it (the budget applied), which a later study must match to reuse the cell.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct StoredCell {
    config: RunConfig,
    eval: EvalRecord,
}

/// The cell stored at `path`, if there is one.
fn read_cell(path: &Path) -> Result<Option<StoredCell>> {
    let text = match std::fs::read_to_string(path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(Error::io(path, e)),
    };
    serde_json::from_str(&text).map(Some).map_err(|e| {
        Error::config(
            format!("{}: {e}", path.display()),
            "the file is damaged: delete it, and the study evaluates that cell again",
        )
    })
}

/// What [`OveroptStudy::run`] is doing, as a progress display sees it.
#[derive(Debug, Clone, Copy)]
pub enum Event<'a> {
    /// Progress of `model`'s run: its dataset and training (`budget` is `None`), or its evaluation
    /// under `budget`.
    Progress {
        /// The model.
        model: Model,
        /// The budget being evaluated, if it is an evaluation.
        budget: Option<CemBudget>,
        /// What the run reports.
        event: experiment::Event<'a>,
    },
    /// `model`'s run is trained: each stage trained in this call, done before, or reused.
    Trained {
        /// The model.
        model: Model,
        /// Its run.
        trained: &'a Trained,
    },
    /// A cell is done.
    Cell {
        /// The model.
        model: Model,
        /// The budget.
        budget: CemBudget,
        /// Its evaluation.
        eval: &'a EvalRecord,
        /// It was read from the run directory, not evaluated in this call.
        cached: bool,
    },
}

/// The study's results: one row per model, a cell per budget.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OveroptTable {
    /// The study that made it.
    pub study: OveroptStudy,
    /// The models, in the study's order.
    pub rows: Vec<Row>,
}

/// One model's results.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Row {
    /// The model.
    pub model: Model,
    /// Its run directory.
    pub run_dir: PathBuf,
    /// Its evaluation under the short budget (`None` until done).
    pub short: Option<EvalRecord>,
    /// Its evaluation under the long budget (`None` until done).
    pub long: Option<EvalRecord>,
}

impl OveroptTable {
    /// The table as markdown, with what its numbers are and the thesis' own below it.
    pub fn markdown(&self) -> String {
        let study = &self.study;
        let (short, long) = (study.short, study.long);
        let mut s = String::new();
        let _ = writeln!(
            s,
            "| model | score, CEM {short} | success, CEM {short} | score, CEM {long} | success, CEM {long} |"
        );
        s.push_str("|---|---|---|---|---|\n");
        for row in &self.rows {
            let [a, b] = cells(row.short.as_ref());
            let [c, d] = if row.model.has_one_plan() {
                ["as short (one plan)".to_string(), "as short".to_string()]
            } else {
                cells(row.long.as_ref())
            };
            let _ = writeln!(s, "| {} | {a} | {b} | {c} | {d} |", row.model);
        }
        let _ = writeln!(
            s,
            "\n{}, config `{}`, training seed {}; {} evaluation episodes (seed {}) per cell. Score: D4RL \
             normalized ×100, mean ± standard error over episodes; success: episodes that reached the goal. \
             CEM P×I: population P, I iterations, every other planner value the run's ([oposm], [vq_cem]). \
             –: not evaluated yet. One plan: with a single code every plan is the same, so the long budget \
             cannot change the result and is not run.",
            study.task,
            study.config.label(),
            study.seed,
            study.episodes,
            study.eval_seed
        );
        s.push_str(
            "\nThesis Table 3.2 (antmaze-large-diverse, success % of 50 episodes), CEM 100×10: k=1 0, k=4 66, \
             k=8 74.3, k=32 72, k=128 68, k=1024 68, OPOSM 70.2; CEM 10000×1000: k=4 48, k=8 64, k=32 58, \
             k=128 36, k=1024 18, OPOSM 46.\n",
        );
        s
    }

    /// Writes the markdown table to `out` and every record to `out` with the extension `.json`,
    /// each atomically. Returns the two files.
    pub fn write(&self, out: &Path) -> Result<[PathBuf; 2]> {
        let json = out.with_extension("json");
        fsio::write_atomic(out, self.markdown().as_bytes())?;
        let text = serde_json::to_string_pretty(self).expect("a study table serialises");
        fsio::write_atomic(&json, text.as_bytes())?;
        Ok([out.to_path_buf(), json])
    }
}

/// The score and success cells of one evaluation, `–` for one not done.
fn cells(eval: Option<&EvalRecord>) -> [String; 2] {
    match eval {
        Some(e) => [
            format!("{:.1} ± {:.1}", e.normalized_mean, e.normalized_stderr),
            format!(
                "{:.0}% ({}/{})",
                100.0 * e.success_rate,
                (e.success_rate * e.episodes as f64).round() as usize,
                e.episodes
            ),
        ],
        None => ["–".into(), "–".into()],
    }
}
