//! The pipeline behind `skillrl train` and `skillrl eval --policy RUNDIR`: one resolved
//! [`RunConfig`] per run directory, the stages it trains (top to bottom), and the policy it yields.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::data::{self, Dataset, Meta};
use crate::diffusion::schedule::Schedule;
use crate::diffusion::train::{GoalKind, PriorStageConfig, train_prior};
use crate::diffusion::{LatentPrior, PriorSampling};
use crate::env::Task;
use crate::env::maze2d::Profile;
use crate::error::{Error, Result};
use crate::nn::{self, Module};
use crate::plan::CemConfig;
use crate::policy::bc::{BcStageConfig, train_bc};
use crate::policy::ldcp::{LdcpConfig, LdcpPolicy};
use crate::policy::ldcq::{LdcqPolicy, Proposal};
use crate::policy::ldgc::LdgcPolicy;
use crate::policy::vq_plan::{VqCemConfig, VqCemPolicy, VqSearchConfig, VqSearchPolicy};
use crate::policy::{BcPolicy, OposmConfig, OposmPolicy, Policy, SkillBcPolicy, SkillPolicyConfig};
use crate::q::stage::{QStageConfig, build_support, train_q, trained_learner};
use crate::q::support::{Anchor, SupportProgress, SupportSet, SupportSource};
use crate::run::RunDir;
use crate::skill::train::{VaeStageConfig, train_vae};
use crate::skill::vq_train::{VqStageConfig, train_vq};
use crate::skill::{SkillVae, VqSkillModel};
use crate::train::{Progress, TrainConfig, files};

/// The algorithms a run can train.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Algo {
    /// Behaviour cloning.
    Bc,
    /// The skill VAE, acting with its prior's mean skill.
    SkillBc,
    /// The VAE and a goal-conditioned diffusion prior, acting with the prior's draw for the task's
    /// goal (thesis §4.3.3).
    Ldgc,
    /// The VAE (with its world model) and the diffusion prior, planning one or more skills ahead
    /// (thesis §4.3.4).
    Ldcp,
    /// The VAE (with its world model), planning skills with CEM in the prior-whitened latent
    /// space (OPOSM, thesis §3.3).
    Oposm,
    /// VQSkills: the VQ-VAE skill model, planned with CEM whose samples snap to the codebook
    /// (thesis §3.4).
    VqCem,
    /// VQSkills planned by exhaustive search over code sequences.
    VqSearch,
    /// LDCQ: the VAE, the diffusion prior, latent support sets drawn from it, and batch-constrained
    /// Q-learning over them; acts with the argmax of min(Q₀, Q₁) over prior draws (thesis §4.3.2).
    Ldcq,
    /// BCQ-H: LDCQ with the VAE's Gaussian prior in place of the diffusion prior.
    BcqH,
}

impl Algo {
    /// The stages the algorithm trains, in order.
    pub fn stages(self) -> &'static [&'static str] {
        match self {
            Algo::Bc => &["bc"],
            Algo::SkillBc => &["vae"],
            Algo::Ldgc => &["vae", stage::GOAL_PRIOR],
            Algo::Ldcp => &["vae", stage::PRIOR],
            Algo::Oposm => &["vae"],
            Algo::VqCem | Algo::VqSearch => &["vq"],
            Algo::Ldcq => &["vae", stage::PRIOR, stage::SUPPORT, stage::Q],
            Algo::BcqH => &["vae", stage::SUPPORT, stage::Q],
        }
    }

    /// The name runs of this algorithm are called by (`runs/<name>-<task>-s<seed>`, `--policy name:RUNDIR`).
    pub fn name(self) -> &'static str {
        match self {
            Algo::Bc => "bc",
            Algo::SkillBc => "skill-bc",
            Algo::Ldgc => "ldgc",
            Algo::Ldcp => "ldcp",
            Algo::Oposm => "oposm",
            Algo::VqCem => "vq-cem",
            Algo::VqSearch => "vq-search",
            Algo::Ldcq => "ldcq",
            Algo::BcqH => "bcq-h",
        }
    }

    /// Every algorithm.
    pub const ALL: [Algo; 9] = [
        Algo::Bc,
        Algo::SkillBc,
        Algo::Ldgc,
        Algo::Ldcp,
        Algo::Oposm,
        Algo::VqCem,
        Algo::VqSearch,
        Algo::Ldcq,
        Algo::BcqH,
    ];

    /// The config sections the algorithm's policy acts by, besides its trained stages: what its
    /// evaluation depends on ([`RunConfig::eval_inputs`]).
    pub fn acting_sections(self) -> &'static [&'static str] {
        match self {
            Algo::Bc => &[],
            Algo::SkillBc => &["skill_policy"],
            Algo::Ldcq | Algo::BcqH | Algo::Ldgc => &["skill_policy", "sampling"],
            Algo::Ldcp => &["skill_policy", "sampling", "ldcp"],
            Algo::Oposm => &["skill_policy", "oposm"],
            Algo::VqCem => &["skill_policy", "vq_cem"],
            Algo::VqSearch => &["skill_policy", "vq_search"],
        }
    }

    /// The algorithm called `name`.
    pub fn parse(name: &str) -> Option<Algo> {
        Algo::ALL.into_iter().find(|a| a.name() == name)
    }
}

/// Names of the stage directories inside a run.
pub mod stage {
    /// The state-conditioned diffusion prior p(z | s).
    pub const PRIOR: &str = "prior";
    /// The goal-conditioned diffusion prior p(z | s, g) of LDGC.
    pub const GOAL_PRIOR: &str = "goal-prior";
    /// The latent support sets of the chunks' next states (LDCQ, BCQ-H).
    pub const SUPPORT: &str = "support";
    /// The Q-learning stage.
    pub const Q: &str = "q";
    /// The evaluation `skillrl run` ends with (a file, `eval.json`, not a directory).
    pub const EVAL: &str = "eval";
}

/// Everything a run did, resolved: written to the run directory's `config.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// What is trained.
    pub algo: Algo,
    /// The dataset file.
    pub dataset: PathBuf,
    /// The task evaluated on (and whose reference scores normalise returns).
    pub task: String,
    /// Observation size of the dataset.
    pub obs_dim: usize,
    /// Action size of the dataset.
    pub act_dim: usize,
    /// The skill VAE stage.
    #[serde(default)]
    pub vae: VaeStageConfig,
    /// The BC stage.
    #[serde(default)]
    pub bc: BcStageConfig,
    /// How skill policies act.
    #[serde(default)]
    pub skill_policy: SkillPolicyConfig,
    /// The state-conditioned diffusion prior stage.
    #[serde(default)]
    pub prior: PriorStageConfig,
    /// The goal-conditioned diffusion prior stage (LDGC).
    #[serde(default = "default_goal_prior")]
    pub goal_prior: PriorStageConfig,
    /// How the diffusion policies sample their prior.
    #[serde(default)]
    pub sampling: PriorSampling,
    /// LDCP's planner.
    #[serde(default)]
    pub ldcp: LdcpConfig,
    /// OPOSM's planner (its execution settings are `skill_policy`'s).
    #[serde(default)]
    pub oposm: CemConfig,
    /// The VQ skill model stage.
    #[serde(default)]
    pub vq: VqStageConfig,
    /// VQSkills' snapped CEM (execution settings are `skill_policy`'s).
    #[serde(default)]
    pub vq_cem: CemConfig,
    /// VQSkills' exhaustive search.
    #[serde(default)]
    pub vq_search: VqSearchConfig,
    /// The support-set and Q-learning stages (LDCQ, BCQ-H).
    #[serde(default)]
    pub q: QStageConfig,
}

/// The goal-conditioned prior's default: hindsight goals (see [`GoalKind`]). Measured on
/// maze2d-umaze-v1 with `configs/cpu-maze2d.toml` (one seed, 100 episodes): LDGC 56.0 ± 2.0 with
/// hindsight goals, 48.2 ± 1.6 with the behaviour's `infos/goal` waypoints.
pub fn default_goal_prior() -> PriorStageConfig {
    PriorStageConfig {
        goal: GoalKind::Hindsight,
        ..PriorStageConfig::default()
    }
}

/// The user's part of a run config: what a `--config FILE` holds. Dimensions and the task are
/// filled in from the dataset by [`RunConfig::resolve`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct UserConfig {
    /// The skill VAE stage.
    pub vae: VaeStageConfig,
    /// The BC stage.
    pub bc: BcStageConfig,
    /// How skill policies act.
    pub skill_policy: SkillPolicyConfig,
    /// The state-conditioned prior stage.
    pub prior: PriorStageConfig,
    /// The goal-conditioned prior stage.
    pub goal_prior: PriorStageConfig,
    /// How the diffusion policies sample.
    pub sampling: PriorSampling,
    /// LDCP's planner.
    pub ldcp: LdcpConfig,
    /// OPOSM's planner.
    pub oposm: CemConfig,
    /// The VQ skill model stage.
    pub vq: VqStageConfig,
    /// VQSkills' snapped CEM.
    pub vq_cem: CemConfig,
    /// VQSkills' exhaustive search.
    pub vq_search: VqSearchConfig,
    /// The support-set and Q-learning stages.
    pub q: QStageConfig,
}

impl Default for UserConfig {
    fn default() -> Self {
        UserConfig {
            vae: VaeStageConfig::default(),
            bc: BcStageConfig::default(),
            skill_policy: SkillPolicyConfig::default(),
            prior: PriorStageConfig::default(),
            goal_prior: default_goal_prior(),
            sampling: PriorSampling::default(),
            ldcp: LdcpConfig::default(),
            oposm: CemConfig::default(),
            vq: VqStageConfig::default(),
            vq_cem: CemConfig::default(),
            vq_search: VqSearchConfig::default(),
            q: QStageConfig::default(),
        }
    }
}

impl RunConfig {
    /// The full config of a run of `algo` on `dataset`: the task comes from `task` or the file's
    /// `metadata/task`; `seed`, if given, seeds every stage.
    pub fn resolve(
        algo: Algo,
        dataset_path: &Path,
        dataset: &Dataset,
        task: Option<&str>,
        user: UserConfig,
        seed: Option<u64>,
    ) -> Result<RunConfig> {
        let task = match (task, dataset.metadata().get("task")) {
            (Some(t), _) => t.to_string(),
            (None, Some(Meta::Str(t))) => t.clone(),
            _ => {
                return Err(Error::config(
                    format!("{} does not say which task it is for (no metadata/task)", dataset_path.display()),
                    "pass --task, e.g. --task maze2d-large-v1",
                ));
            }
        };
        Task::from_id(&task)?;
        RunConfig::assemble(algo, dataset_path, task, (dataset.obs_dim(), dataset.act_dim()), user, seed)
    }

    /// [`resolve`](Self::resolve) for a known task and dataset dimensions, without the dataset:
    /// what `skillrl run` checks before it generates one.
    pub fn assemble(
        algo: Algo,
        dataset_path: &Path,
        task: String,
        (obs_dim, act_dim): (usize, usize),
        user: UserConfig,
        seed: Option<u64>,
    ) -> Result<RunConfig> {
        let UserConfig {
            mut vae,
            mut bc,
            skill_policy,
            mut prior,
            mut goal_prior,
            sampling,
            ldcp,
            oposm,
            mut vq,
            vq_cem,
            vq_search,
            mut q,
        } = user;
        if let Some(seed) = seed {
            vae.train.seed = seed;
            bc.train.seed = seed;
            prior.train.seed = seed;
            goal_prior.train.seed = seed;
            vq.train.seed = seed;
            q.seed = seed;
        }
        let cfg = RunConfig {
            algo,
            dataset: dataset_path.to_path_buf(),
            task,
            obs_dim,
            act_dim,
            vae,
            bc,
            skill_policy,
            prior,
            goal_prior,
            sampling,
            ldcp,
            oposm,
            vq,
            vq_cem,
            vq_search,
            q,
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks every stage the algorithm uses.
    pub fn validate(&self) -> Result<()> {
        match self.algo {
            Algo::Bc => self.bc.train.validate(),
            Algo::SkillBc => {
                self.vae.validate()?;
                self.skill_policy.validate(self.vae.model.horizon)
            }
            Algo::Ldgc | Algo::Ldcp => {
                self.vae.validate()?;
                self.skill_policy.validate(self.vae.model.horizon)?;
                let prior = self.prior_config(if self.algo == Algo::Ldgc { stage::GOAL_PRIOR } else { stage::PRIOR });
                prior.validate()?;
                self.sampling.validate(&Schedule::new(&prior.schedule)?)?;
                self.ldcp.validate()
            }
            Algo::Oposm => {
                self.vae.validate()?;
                self.skill_policy.validate(self.vae.model.horizon)?;
                self.oposm.validate()
            }
            Algo::VqCem | Algo::VqSearch => {
                self.vq.validate()?;
                self.skill_policy.validate(self.vq.model.horizon)?;
                self.vq_cem.validate()
            }
            Algo::Ldcq | Algo::BcqH => {
                self.vae.validate()?;
                self.skill_policy.validate(self.vae.model.horizon)?;
                self.q.validate()?;
                if self.algo == Algo::Ldcq {
                    self.prior.validate()?;
                    let schedule = Schedule::new(&self.prior.schedule)?;
                    self.q.support.sampler.validate(&schedule)?;
                    self.sampling.validate(&schedule)?;
                }
                Ok(())
            }
        }
    }

    /// The config of a prior stage ([`stage::PRIOR`] or [`stage::GOAL_PRIOR`]).
    pub fn prior_config(&self, name: &str) -> &PriorStageConfig {
        if name == stage::GOAL_PRIOR { &self.goal_prior } else { &self.prior }
    }

    /// The seed a run of this config is named by: its first stage's.
    pub fn seed(&self) -> u64 {
        match self.algo {
            Algo::Bc => self.bc.train.seed,
            Algo::VqCem | Algo::VqSearch => self.vq.train.seed,
            _ => self.vae.train.seed,
        }
    }

    /// The first of the algorithm's stages whose result would differ if it were trained with
    /// `other` instead of `self` (every later stage depends on it), or [`stage::EVAL`] when only
    /// the evaluation differs (how the policy acts, or the task), or `None` when the two are the
    /// same for this algorithm: sections only other algorithms read may differ.
    pub fn first_changed_stage(&self, other: &RunConfig) -> Option<&'static str> {
        let stages = self.algo.stages();
        if self.algo != other.algo {
            return stages.first().copied();
        }
        match stages.iter().find(|s| self.stage_inputs(s) != other.stage_inputs(s)) {
            Some(&s) => Some(s),
            None if self.eval_inputs() != other.eval_inputs() => Some(stage::EVAL),
            None => None,
        }
    }

    /// What the evaluation reads besides the trained stages: the task and the sections of the
    /// config the algorithm's policy acts by. A preset that gains a section for another algorithm
    /// (`[vq]`, say) leaves an LDCQ run's evaluation standing.
    pub fn eval_inputs(&self) -> serde_json::Value {
        let all = to_json(self);
        let acting: serde_json::Map<String, serde_json::Value> = self
            .algo
            .acting_sections()
            .iter()
            .map(|&s| (s.to_string(), all[s].clone()))
            .collect();
        serde_json::json!({ "task": self.task, "acting": acting })
    }

    /// Everything stage `name`'s artifact depends on, as a comparable value: the dataset, the
    /// stage's own config and, recursively, the inputs of the stages it reads. Two runs (of any
    /// algorithms) with equal inputs to a stage would train the same artifact, so one may reuse
    /// the other's.
    pub fn stage_inputs(&self, name: &str) -> serde_json::Value {
        let q = &self.q;
        let (own, reads): (serde_json::Value, &[&str]) = match name {
            "vae" => (to_json(&self.vae), &[]),
            "bc" => (to_json(&self.bc), &[]),
            "vq" => (to_json(&self.vq), &[]),
            stage::PRIOR | stage::GOAL_PRIOR => (to_json(self.prior_config(name)), &["vae"]),
            // The support sets depend on the chunks (stride, γ), the draws (seed), the sampler
            // and the source: LDCQ's diffusion prior or BCQ-H's Gaussian one.
            stage::SUPPORT => {
                let own = serde_json::json!({
                    "support": to_json(&q.support), "stride": q.stride, "gamma": q.gamma, "seed": q.seed,
                    "source": if self.algo == Algo::Ldcq { "diffusion" } else { "gaussian-prior" },
                });
                let reads: &[&str] = if self.algo == Algo::Ldcq {
                    &["vae", stage::PRIOR]
                } else {
                    &["vae"]
                };
                (own, reads)
            }
            stage::Q => (to_json(q), &["vae", stage::SUPPORT]),
            other => unreachable!("unknown stage {other}"),
        };
        serde_json::json!({
            "stage": name,
            "dataset": self.dataset,
            "dims": [self.obs_dim, self.act_dim],
            "config": own,
            "reads": reads.iter().map(|r| self.stage_inputs(r)).collect::<Vec<_>>(),
        })
    }

    fn check_dataset(&self, dataset: &Dataset) -> Result<()> {
        if (dataset.obs_dim(), dataset.act_dim()) != (self.obs_dim, self.act_dim) {
            return Err(Error::dataset(
                &self.dataset,
                format!(
                    "the dataset has obs_dim {} and act_dim {}, but the run was made for {} and {}",
                    dataset.obs_dim(),
                    dataset.act_dim(),
                    self.obs_dim,
                    self.act_dim
                ),
                "train a new run for this dataset (another --out), or point the run at its own dataset",
            ));
        }
        Ok(())
    }
}

/// What [`train`] did with one stage.
#[derive(Debug, Clone, PartialEq)]
pub struct StageRecord {
    /// The stage's name (its directory).
    pub name: &'static str,
    /// The stage was already finished, so nothing ran.
    pub skipped: bool,
    /// Wall time spent on the stage in this call.
    pub seconds: f64,
}

/// File in a run directory with the wall seconds each stage has taken, summed over the calls
/// that worked on it (a call that was killed adds nothing).
pub const TIMINGS_FILE: &str = "timings.json";

/// The wall seconds each stage of the run at `run_dir` has taken so far (empty for a new run).
pub fn read_timings(run_dir: &Path) -> Result<BTreeMap<String, f64>> {
    let path = run_dir.join(TIMINGS_FILE);
    if !path.is_file() {
        return Ok(Default::default());
    }
    let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
    serde_json::from_str(&text).map_err(|e| {
        Error::config(
            format!("{}: {e}", path.display()),
            format!("the file is damaged; delete {} (it only holds wall times)", path.display()),
        )
    })
}

/// Adds `seconds` to `stage`'s wall time in the run's [`TIMINGS_FILE`].
pub fn add_timing(run_dir: &Path, stage: &str, seconds: f64) -> Result<()> {
    let mut timings = read_timings(run_dir)?;
    *timings.entry(stage.to_string()).or_default() += seconds;
    write_timings(run_dir, &timings)
}

/// Drops the wall times of `stages` from the run's [`TIMINGS_FILE`] (they are being retrained).
pub fn forget_timings(run_dir: &Path, stages: &[&str]) -> Result<()> {
    let mut timings = read_timings(run_dir)?;
    timings.retain(|stage, _| !stages.contains(&stage.as_str()));
    write_timings(run_dir, &timings)
}

fn write_timings(run_dir: &Path, timings: &BTreeMap<String, f64>) -> Result<()> {
    let text = serde_json::to_string_pretty(timings).expect("a map of numbers serialises");
    crate::fsio::write_atomic(&run_dir.join(TIMINGS_FILE), text.as_bytes())
}

/// Trains every stage of `cfg` into the run directory `out`: a finished stage is skipped, an
/// interrupted one resumes from its last checkpoint. `progress` gets the stage name with each
/// step's progress. Returns the run and what happened to each stage, in order.
pub fn train(
    cfg: &RunConfig,
    dataset: &Dataset,
    out: &Path,
    progress: &mut dyn FnMut(&str, &Progress),
) -> Result<(RunDir, Vec<StageRecord>)> {
    cfg.check_dataset(dataset)?;
    let run = RunDir::create_or_resume(out, cfg)?;
    let mut records = Vec::new();
    for &stage in cfg.algo.stages() {
        let start = std::time::Instant::now();
        let skipped = stage_finished(cfg, run.root(), stage)?;
        if !skipped {
            train_stage(cfg, dataset, &run, stage, &mut |p| progress(stage, p))?;
            add_timing(run.root(), stage, start.elapsed().as_secs_f64())?;
        }
        records.push(StageRecord {
            name: stage,
            skipped,
            seconds: start.elapsed().as_secs_f64(),
        });
    }
    Ok((run, records))
}

/// Whether `stage` of the run at `run_dir` has done all the steps `cfg` asks of it. A finished
/// stage is not even opened for training, which matters for the stages that encode the whole
/// dataset before their first step.
pub fn stage_finished(cfg: &RunConfig, run_dir: &Path, stage: &str) -> Result<bool> {
    let dir = run_dir.join(stage);
    let steps = match stage {
        "vae" => cfg.vae.train.steps,
        "bc" => cfg.bc.train.steps,
        "vq" => cfg.vq.train.steps,
        stage::PRIOR | stage::GOAL_PRIOR => cfg.prior_config(stage).train.steps,
        // The Q stage keeps its weights in checkpoint directories, not in best.safetensors.
        stage::Q => return Ok(crate::train::read_state(&dir)?.is_some_and(|s| s.step >= cfg.q.steps)),
        // An incomplete or damaged set fails to open; building it again resumes or explains.
        stage::SUPPORT => return Ok(SupportSet::open(&dir).is_ok()),
        other => unreachable!("unknown stage {other}"),
    };
    let state = crate::train::read_state(&dir)?;
    Ok(state.is_some_and(|s| s.step >= steps) && dir.join(files::BEST).is_file())
}

/// Trains (or resumes) one stage of the run.
fn train_stage(cfg: &RunConfig, dataset: &Dataset, run: &RunDir, stage: &str, report: &mut dyn FnMut(&Progress)) -> Result<()> {
    let dir = run.stage(stage)?;
    match stage {
        "vae" => drop(train_vae(dataset, &cfg.vae, &dir, report)?),
        "bc" => drop(train_bc(dataset, &cfg.bc, &dir, report)?),
        "vq" => drop(train_vq(dataset, &cfg.vq, &dir, report)?),
        stage::SUPPORT => {
            let vae = trained_vae(cfg, run.root())?;
            let prior = support_prior(cfg, run.root())?;
            let source = support_source(cfg, &vae, prior.as_ref());
            drop(build_support(dataset, &vae, &source, &cfg.q, Anchor::Outcome, &dir, &mut |p| {
                report(&support_progress(p))
            })?)
        }
        stage::Q => {
            let vae = trained_vae(cfg, run.root())?;
            let mut support = SupportSet::open(&run.root().join(stage::SUPPORT))?;
            // The conservative term's sets at the chunks' own states live with the stage that
            // alone reads them, so that turning it on retrains only this stage.
            let mut start = if cfg.q.learner.conservative > 0.0 {
                let prior = support_prior(cfg, run.root())?;
                let source = support_source(cfg, &vae, prior.as_ref());
                Some(build_support(
                    dataset,
                    &vae,
                    &source,
                    &cfg.q,
                    Anchor::Start,
                    &dir.join(START_SUPPORT),
                    &mut |p| report(&support_progress(p)),
                )?)
            } else {
                None
            };
            drop(train_q(dataset, &vae, &mut support, start.as_mut(), &cfg.q, &dir, report)?)
        }
        stage::PRIOR | stage::GOAL_PRIOR => {
            let vae = trained_vae(cfg, run.root())?;
            drop(train_prior(dataset, &vae, cfg.prior_config(stage), &dir, report)?)
        }
        other => unreachable!("unknown stage {other}"),
    }
    Ok(())
}

/// Trains one prior stage into an existing run that has a trained VAE (`skillrl train prior`).
///
/// The stage's config is `prior` (or `goal_prior`, when `prior.goal` names a goal), and it is
/// written into the run's config: a stage's config may change until the stage has started, and
/// after that only the same config resumes it.
pub fn train_prior_stage(
    run_dir: &Path,
    prior: PriorStageConfig,
    progress: &mut dyn FnMut(&str, &Progress),
) -> Result<(RunDir, &'static str)> {
    let run = RunDir::open(run_dir)?;
    let mut cfg: RunConfig = run.config()?;
    let name = if prior.goal == GoalKind::None {
        stage::PRIOR
    } else {
        stage::GOAL_PRIOR
    };
    if *cfg.prior_config(name) != prior {
        // More (or fewer) steps continue the same stage; anything else would be another model.
        let same_but_steps = PriorStageConfig {
            train: TrainConfig {
                steps: cfg.prior_config(name).train.steps,
                ..prior.train.clone()
            },
            ..prior.clone()
        } == *cfg.prior_config(name);
        if !same_but_steps && crate::train::read_state(&run_dir.join(name))?.is_some() {
            return Err(Error::config(
                format!("{} already holds a `{name}` stage trained with another config", run_dir.display()),
                format!(
                    "resume it with the config in {}, or delete {} to retrain",
                    run_dir.join("config.toml").display(),
                    run_dir.join(name).display()
                ),
            ));
        }
        if name == stage::GOAL_PRIOR {
            cfg.goal_prior = prior
        } else {
            cfg.prior = prior
        };
        run.replace_config(&cfg)?;
    }
    let dataset = load_dataset(&cfg)?;
    cfg.check_dataset(&dataset)?;
    let vae = trained_vae(&cfg, run.root())?;
    let dir = run.stage(name)?;
    train_prior(&dataset, &vae, cfg.prior_config(name), &dir, &mut |p| progress(name, p))?;
    Ok((run, name))
}

/// A config as JSON, for comparing stage inputs.
fn to_json<T: Serialize>(value: &T) -> serde_json::Value {
    serde_json::to_value(value).expect("a config serialises to JSON")
}

/// The best weights of a trained stage, or an error that says how to get them.
fn stage_weights(run_dir: &Path, stage: &str) -> Result<PathBuf> {
    let path = run_dir.join(stage).join(files::BEST);
    if !path.is_file() {
        return Err(Error::config(
            format!(
                "{} has no trained `{stage}` stage ({} is missing)",
                run_dir.display(),
                path.display()
            ),
            "finish training first: rerun the same `skillrl train` command, which resumes",
        ));
    }
    Ok(path)
}

/// Inside the Q stage's directory: the support sets at the chunks' own states (conservative
/// term only).
const START_SUPPORT: &str = "start-support";

/// The prior the Q stage's support sets are drawn from: LDCQ's diffusion prior; `None` for
/// BCQ-H, whose sets come from the VAE's Gaussian prior.
fn support_prior(cfg: &RunConfig, run_dir: &Path) -> Result<Option<LatentPrior>> {
    match cfg.algo {
        Algo::Ldcq => Ok(Some(trained_prior(cfg, run_dir, stage::PRIOR)?)),
        _ => Ok(None),
    }
}

/// Support-set generation as a stage's progress: the bar shows the generation rate where the
/// other stages show their loss.
fn support_progress(p: &SupportProgress) -> Progress {
    Progress {
        step: p.done as u64,
        steps: p.total as u64,
        loss: p.latents_per_s,
        val: None,
    }
}

/// The support sets' source: `prior` with the Q stage's sampler, else the VAE's Gaussian prior.
fn support_source<'a>(cfg: &'a RunConfig, vae: &'a SkillVae, prior: Option<&'a LatentPrior>) -> SupportSource<'a> {
    match prior {
        Some(prior) => SupportSource::Diffusion(prior, &cfg.q.support.sampler),
        None => SupportSource::GaussianPrior(vae),
    }
}

/// The run's trained skill model, frozen: its weights are untracked, so that inference builds no
/// autodiff graph (which only a backward pass would free).
pub fn trained_vae(cfg: &RunConfig, run_dir: &Path) -> Result<SkillVae> {
    let vae = SkillVae::new(&cfg.vae.model, cfg.obs_dim, cfg.act_dim, 0, &nn::device())?;
    Ok(nn::load(vae, stage_weights(run_dir, "vae")?)?.no_grad())
}

/// The run's trained VQ skill model, frozen as [`trained_vae`].
fn trained_vq(cfg: &RunConfig, run_dir: &Path) -> Result<VqSkillModel> {
    let model = VqSkillModel::new(&cfg.vq.model, cfg.obs_dim, cfg.act_dim, 0, &nn::device())?;
    Ok(nn::load(model, stage_weights(run_dir, "vq")?)?.no_grad())
}

/// The run's trained prior of stage `name`, frozen as [`trained_vae`].
pub fn trained_prior(cfg: &RunConfig, run_dir: &Path, name: &str) -> Result<LatentPrior> {
    let stage = cfg.prior_config(name);
    let net = stage.init(cfg.vae.model.z_dim, cfg.obs_dim, 0, &nn::device())?;
    Ok(LatentPrior::new(
        nn::load(net, stage_weights(run_dir, name)?)?.no_grad(),
        Schedule::new(&stage.schedule)?,
    ))
}

/// The policy a trained run acts with, its task, and its config. `algo` picks another policy the
/// run's stages support (`ldcp` from an `ldgc` run's VAE and prior, say); `adjust` may change how
/// the policy acts (sampler, samples) before it is built.
pub fn load_policy(run_dir: &Path, algo: Option<Algo>, adjust: impl FnOnce(&mut RunConfig)) -> Result<(Box<dyn Policy>, Task, RunConfig)> {
    let run = RunDir::open(run_dir)?;
    let mut cfg: RunConfig = run.config()?;
    if let Some(algo) = algo {
        cfg.algo = algo;
    }
    adjust(&mut cfg);
    cfg.validate()?;
    let task = Task::from_id(&cfg.task)?;
    let device = nn::device();
    let goal = task.make_env(Profile::default()).target().map(|v| v as f32);
    let (obs_dim, act_dim) = (cfg.obs_dim, cfg.act_dim);
    let policy: Box<dyn Policy> = match cfg.algo {
        Algo::Bc => {
            let net = cfg.bc.init(obs_dim, act_dim, 0, &device)?;
            Box::new(BcPolicy::new(
                nn::load(net, stage_weights(run_dir, "bc")?)?.no_grad(),
                obs_dim,
                device,
            ))
        }
        Algo::SkillBc => Box::new(SkillBcPolicy::new(
            trained_vae(&cfg, run_dir)?,
            cfg.skill_policy.clone(),
            obs_dim,
            act_dim,
            device,
        )?),
        Algo::Ldgc => Box::new(LdgcPolicy::new(
            trained_vae(&cfg, run_dir)?,
            trained_prior(&cfg, run_dir, stage::GOAL_PRIOR)?,
            cfg.sampling.clone(),
            cfg.skill_policy.clone(),
            goal_features(&cfg.goal_prior, goal)?,
            device,
        )?),
        Algo::Ldcp => Box::new(LdcpPolicy::new(
            trained_vae(&cfg, run_dir)?,
            trained_prior(&cfg, run_dir, stage::PRIOR)?,
            cfg.sampling.clone(),
            cfg.ldcp.clone(),
            cfg.skill_policy.clone(),
            goal,
            device,
        )?),
        Algo::Oposm => Box::new(OposmPolicy::new(
            trained_vae(&cfg, run_dir)?,
            OposmConfig {
                cem: cfg.oposm.clone(),
                execute: cfg.skill_policy.clone(),
            },
            goal.map(f64::from),
            obs_dim,
            act_dim,
            device,
        )?),
        Algo::VqCem | Algo::VqSearch => {
            let model = trained_vq(&cfg, run_dir)?;
            let (execute, goal) = (cfg.skill_policy.clone(), goal.map(f64::from));
            if cfg.algo == Algo::VqCem {
                let plan = VqCemConfig {
                    cem: cfg.vq_cem.clone(),
                    execute,
                };
                Box::new(VqCemPolicy::new(model, plan, goal, obs_dim, act_dim, device)?)
            } else {
                let plan = VqSearchConfig {
                    execute,
                    ..cfg.vq_search.clone()
                };
                Box::new(VqSearchPolicy::new(model, plan, goal, obs_dim, act_dim, device)?)
            }
        }
        Algo::Ldcq | Algo::BcqH => {
            let learner = trained_learner(&cfg.q, &run_dir.join(stage::Q), &device)?;
            let proposal = if cfg.algo == Algo::Ldcq {
                Proposal::Diffusion {
                    prior: Box::new(trained_prior(&cfg, run_dir, stage::PRIOR)?),
                    sampler: cfg.sampling.sampler.clone(),
                }
            } else {
                Proposal::GaussianPrior
            };
            Box::new(LdcqPolicy::new(
                trained_vae(&cfg, run_dir)?,
                learner,
                proposal,
                cfg.sampling.samples,
                cfg.skill_policy.clone(),
                obs_dim,
                act_dim,
                device,
            )?)
        }
    };
    Ok((policy, task, cfg))
}

/// The goal features a goal-conditioned prior was trained with, for the task's goal position:
/// both of maze2d's goal sources (`infos/goal` and hindsight xy) are positions.
fn goal_features(prior: &PriorStageConfig, goal: [f32; 2]) -> Result<Vec<f32>> {
    if prior.goal_dims != goal.len() {
        return Err(Error::config(
            format!(
                "the goal prior was trained on {}-dimensional goals; the task's goal is an xy position",
                prior.goal_dims
            ),
            "train the goal prior with goal_dims = 2",
        ));
    }
    Ok(goal.to_vec())
}

/// Loads the dataset a config names.
pub fn load_dataset(cfg: &RunConfig) -> Result<Dataset> {
    data::load(&cfg.dataset)
}
