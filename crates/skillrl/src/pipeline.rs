//! The pipeline behind `skillrl train` and `skillrl eval --policy RUNDIR`: one resolved
//! [`RunConfig`] per run directory, the stages it trains (top to bottom), and the policy it yields.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::data::{self, Dataset, Meta};
use crate::env::Task;
use crate::error::{Error, Result};
use crate::nn;
use crate::policy::bc::{BcStageConfig, train_bc};
use crate::policy::{BcPolicy, Policy, SkillBcPolicy, SkillPolicyConfig};
use crate::run::RunDir;
use crate::skill::SkillVae;
use crate::skill::train::{VaeStageConfig, train_vae};
use crate::train::{Progress, files};

/// The algorithms a run can train.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Algo {
    /// Behaviour cloning.
    Bc,
    /// The skill VAE, acting with its prior's mean skill.
    SkillBc,
}

impl Algo {
    /// The stages the algorithm trains, in order.
    pub fn stages(self) -> &'static [&'static str] {
        match self {
            Algo::Bc => &["bc"],
            Algo::SkillBc => &["vae"],
        }
    }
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
}

/// The user's part of a run config: what a `--config FILE` holds. Dimensions and the task are
/// filled in from the dataset by [`RunConfig::resolve`].
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct UserConfig {
    /// The skill VAE stage.
    pub vae: VaeStageConfig,
    /// The BC stage.
    pub bc: BcStageConfig,
    /// How skill policies act.
    pub skill_policy: SkillPolicyConfig,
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
        let UserConfig {
            mut vae,
            mut bc,
            skill_policy,
        } = user;
        if let Some(seed) = seed {
            vae.train.seed = seed;
            bc.train.seed = seed;
        }
        let cfg = RunConfig {
            algo,
            dataset: dataset_path.to_path_buf(),
            task,
            obs_dim: dataset.obs_dim(),
            act_dim: dataset.act_dim(),
            vae,
            bc,
            skill_policy,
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
        }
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

/// Trains every stage of `cfg` into the run directory `out` (resuming whatever is there).
/// `progress` gets the stage name with each step's progress.
pub fn train(cfg: &RunConfig, dataset: &Dataset, out: &Path, progress: &mut dyn FnMut(&str, &Progress)) -> Result<RunDir> {
    cfg.check_dataset(dataset)?;
    let run = RunDir::create_or_resume(out, cfg)?;
    for &stage in cfg.algo.stages() {
        let dir = run.stage(stage)?;
        let mut report = |p: &Progress| progress(stage, p);
        match stage {
            "vae" => drop(train_vae(dataset, &cfg.vae, &dir, &mut report)?),
            "bc" => drop(train_bc(dataset, &cfg.bc, &dir, &mut report)?),
            other => unreachable!("unknown stage {other}"),
        }
    }
    Ok(run)
}

/// The policy a trained run acts with, its task, and its config.
pub fn load_policy(run_dir: &Path) -> Result<(Box<dyn Policy>, Task, RunConfig)> {
    let run = RunDir::open(run_dir)?;
    let cfg: RunConfig = run.config()?;
    let task = Task::from_id(&cfg.task)?;
    let device = nn::device();
    let weights = |stage: &str| -> Result<PathBuf> {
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
    };
    let policy: Box<dyn Policy> = match cfg.algo {
        Algo::Bc => {
            let net = cfg.bc.init(cfg.obs_dim, cfg.act_dim, 0, &device)?;
            Box::new(BcPolicy::new(nn::load(net, weights("bc")?)?, cfg.obs_dim, device))
        }
        Algo::SkillBc => {
            let vae = SkillVae::new(&cfg.vae.model, cfg.obs_dim, cfg.act_dim, 0, &device)?;
            let vae = nn::load(vae, weights("vae")?)?;
            Box::new(SkillBcPolicy::new(vae, cfg.skill_policy.clone(), cfg.obs_dim, cfg.act_dim, device)?)
        }
    };
    Ok((policy, task, cfg))
}

/// Loads the dataset a config names.
pub fn load_dataset(cfg: &RunConfig) -> Result<Dataset> {
    data::load(&cfg.dataset)
}
