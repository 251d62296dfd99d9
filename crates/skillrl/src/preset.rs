//! The run configs shipped in `configs/`, built into the library so that `skillrl run` works from
//! any directory. A preset is a partial [`UserConfig`] over the defaults, chosen by name and task:
//! `<preset>-<family>.toml` (the family is the task id's first word, `maze2d`), then
//! `<preset>-<task>.toml` over it for what one task needs differently, then
//! `<preset>-<family>.<algo>.toml` and `<preset>-<task>.<algo>.toml` for what one algorithm needs
//! (OPOSM's own β-VAE, say); the `default` preset drops the prefix (`maze2d.toml`,
//! `maze2d.oposm.toml`).

use crate::error::{Error, Result};
use crate::pipeline::{Algo, UserConfig};

/// The preset a run uses when it names none.
pub const DEFAULT: &str = "default";

/// Every shipped config file, by name.
const FILES: &[(&str, &str)] = &[
    ("maze2d.toml", include_str!("../../../configs/maze2d.toml")),
    ("cpu-maze2d.toml", include_str!("../../../configs/cpu-maze2d.toml")),
    ("quick-maze2d.toml", include_str!("../../../configs/quick-maze2d.toml")),
    ("maze2d.oposm.toml", include_str!("../../../configs/maze2d.oposm.toml")),
    ("cpu-maze2d.oposm.toml", include_str!("../../../configs/cpu-maze2d.oposm.toml")),
    ("quick-maze2d.oposm.toml", include_str!("../../../configs/quick-maze2d.oposm.toml")),
    ("cpu-maze2d.ldgc.toml", include_str!("../../../configs/cpu-maze2d.ldgc.toml")),
    ("quick-maze2d.ldgc.toml", include_str!("../../../configs/quick-maze2d.ldgc.toml")),
];

/// A preset resolved for a task.
#[derive(Debug, Clone, PartialEq)]
pub struct Preset {
    /// The preset's name (`default`, `cpu`, `quick`).
    pub name: String,
    /// The files it came from, the later over the earlier, e.g. `configs/quick-maze2d.toml`.
    pub files: Vec<String>,
    /// The config: the files' keys over the defaults.
    pub config: UserConfig,
}

/// The task families presets are written for (a task id's first word).
const FAMILIES: &[&str] = &["maze2d"];

/// The preset names that exist for some task.
pub fn names() -> Vec<&'static str> {
    names_in(FILES)
}

fn names_in(files: &[(&'static str, &str)]) -> Vec<&'static str> {
    let mut names: Vec<&str> = files
        .iter()
        .filter_map(|(file, _)| FAMILIES.iter().find_map(|f| file.find(f).map(|at| &file[..at])))
        .map(|prefix| prefix.strip_suffix('-').unwrap_or(DEFAULT))
        .collect();
    names.sort_unstable();
    names.dedup();
    names
}

/// The preset `name` for `algo` on `task`, or an error that lists what exists.
pub fn lookup(name: &str, task: &str, algo: Algo) -> Result<Preset> {
    lookup_in(FILES, name, task, algo)
}

fn lookup_in(shipped: &[(&'static str, &str)], name: &str, task: &str, algo: Algo) -> Result<Preset> {
    let family = task.split('-').next().unwrap_or(task);
    let (family_algo, task_algo) = (format!("{family}.{}", algo.name()), format!("{task}.{}", algo.name()));
    let candidates: Vec<String> = [family, task, &family_algo, &task_algo]
        .iter()
        .map(|stem| {
            if name == DEFAULT {
                format!("{stem}.toml")
            } else {
                format!("{name}-{stem}.toml")
            }
        })
        .collect();
    let mut config = UserConfig::default();
    let mut files = Vec::new();
    for (file, text) in candidates.iter().filter_map(|c| shipped.iter().find(|(file, _)| file == c)) {
        let file = format!("configs/{file}");
        config = crate::run::parse_toml_over(text, &config, &file)?;
        files.push(file);
    }
    if files.is_empty() {
        return Err(Error::config(
            format!(
                "there is no `{name}` preset for {task} (looked for configs/{})",
                candidates.join(", configs/")
            ),
            format!(
                "use one of the presets {} on a maze2d task, or pass --config FILE",
                names_in(shipped).join(", ")
            ),
        ));
    }
    Ok(Preset {
        name: name.to_string(),
        files,
        config,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_shipped_preset_parses_and_validates_for_each_maze() {
        for name in names() {
            for task in ["maze2d-umaze-v1", "maze2d-medium-v1", "maze2d-large-v1"] {
                for algo in Algo::ALL {
                    let preset = lookup(name, task, algo).unwrap();
                    assert!(preset.files[0].ends_with("maze2d.toml"), "{:?}", preset.files);
                    validate_stages(&preset.config);
                }
            }
        }
        assert_eq!(names(), vec!["cpu", DEFAULT, "quick"]);
    }

    /// Every stage a config sets must pass its own checks.
    fn validate_stages(c: &UserConfig) {
        c.vae.validate().unwrap();
        c.prior.validate().unwrap();
        c.goal_prior.validate().unwrap();
        c.vq.validate().unwrap();
        c.q.validate().unwrap();
        c.bc.train.validate().unwrap();
    }

    #[test]
    fn every_study_file_layers_over_every_preset_and_changes_one() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/study");
        let mut files: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|entry| entry.unwrap().path())
            .filter(|path| path.extension().is_some_and(|ext| ext == "toml"))
            .collect();
        files.sort();
        assert!(files.len() >= 3, "{files:?}");
        for file in files {
            // A file may restate one preset's value (the default preset has 2 encoder layers
            // already), but one that changes no preset measures nothing.
            let mut changes_a_preset = false;
            for name in names() {
                let source = crate::experiment::ConfigSource {
                    preset: Some(name.to_string()),
                    file: Some(file.clone()),
                    set: Vec::new(),
                };
                for algo in Algo::ALL {
                    let over = source.load("maze2d-umaze-v1", algo).unwrap();
                    validate_stages(&over);
                    changes_a_preset |= over != lookup(name, "maze2d-umaze-v1", algo).unwrap().config;
                }
            }
            assert!(changes_a_preset, "{} changes no preset", file.display());
        }
    }

    #[test]
    fn the_shipped_algorithm_files_change_only_their_algorithm() {
        for name in ["quick", "cpu", DEFAULT] {
            let ldcq = lookup(name, "maze2d-medium-v1", Algo::Ldcq).unwrap().config;
            let oposm = lookup(name, "maze2d-medium-v1", Algo::Oposm).unwrap().config;
            assert_eq!((oposm.vae.model.beta, oposm.vae.model.horizon), (1.0, 20), "{name}");
            assert_eq!(ldcq.vae.model.beta, 0.05, "{name}");
            assert_eq!(
                (oposm.vae.train.clone(), oposm.sampling.clone()),
                (ldcq.vae.train.clone(), ldcq.sampling.clone())
            );
        }
        for name in ["quick", "cpu"] {
            let ldgc = lookup(name, "maze2d-umaze-v1", Algo::Ldgc).unwrap().config;
            let ldcq = lookup(name, "maze2d-umaze-v1", Algo::Ldcq).unwrap().config;
            assert_eq!(
                (ldgc.sampling.sampler.guidance, ldcq.sampling.sampler.guidance),
                (1.5, 1.0),
                "{name}"
            );
            assert_eq!(ldgc.vae, ldcq.vae, "LDGC shares LDCQ's VAE");
        }
    }

    #[test]
    fn a_preset_overrides_only_the_keys_it_sets() {
        let quick = lookup("quick", "maze2d-umaze-v1", Algo::Ldcq).unwrap().config;
        let default = UserConfig::default();
        assert_ne!(quick.vae.train.steps, default.vae.train.steps);
        // The quick file does not touch the VAE's β, so it keeps the library's value.
        assert_eq!(quick.vae.model.beta, default.vae.model.beta);
    }

    #[test]
    fn a_task_file_layers_over_its_family_file() {
        let shipped = [
            ("quick-maze2d.toml", "[vae.train]\nsteps = 10\nbatch_size = 4\n"),
            ("quick-maze2d-large-v1.toml", "[vae.train]\nsteps = 20\n"),
            ("maze2d.toml", ""),
        ];
        let large = lookup_in(&shipped, "quick", "maze2d-large-v1", Algo::Ldcq).unwrap();
        assert_eq!(large.files, ["configs/quick-maze2d.toml", "configs/quick-maze2d-large-v1.toml"]);
        assert_eq!((large.config.vae.train.steps, large.config.vae.train.batch_size), (20, 4));
        let umaze = lookup_in(&shipped, "quick", "maze2d-umaze-v1", Algo::Ldcq).unwrap();
        assert_eq!(umaze.config.vae.train.steps, 10);
        assert_eq!(names_in(&shipped), [DEFAULT, "quick"]);
    }

    #[test]
    fn an_algorithm_file_layers_over_the_task_file_for_that_algorithm_only() {
        let shipped = [
            ("quick-maze2d.toml", "[vae.train]\nsteps = 10\nbatch_size = 4\n"),
            ("quick-maze2d-large-v1.toml", "[vae.train]\nsteps = 20\n"),
            ("quick-maze2d.oposm.toml", "[vae.model]\nbeta = 1.0\n[vae.train]\nsteps = 30\n"),
            ("quick-maze2d-umaze-v1.oposm.toml", "[vae.model]\nhorizon = 20\n"),
        ];
        let large = lookup_in(&shipped, "quick", "maze2d-large-v1", Algo::Oposm).unwrap();
        assert_eq!(
            large.files,
            [
                "configs/quick-maze2d.toml",
                "configs/quick-maze2d-large-v1.toml",
                "configs/quick-maze2d.oposm.toml"
            ]
        );
        let vae = &large.config.vae;
        assert_eq!(
            (vae.model.beta, vae.model.horizon, vae.train.steps, vae.train.batch_size),
            (1.0, 30, 30, 4)
        );
        let umaze = lookup_in(&shipped, "quick", "maze2d-umaze-v1", Algo::Oposm).unwrap();
        assert_eq!((umaze.config.vae.model.beta, umaze.config.vae.model.horizon), (1.0, 20));
        let ldcq = lookup_in(&shipped, "quick", "maze2d-large-v1", Algo::Ldcq).unwrap();
        assert_eq!(
            (ldcq.config.vae.model.beta, ldcq.config.vae.train.steps),
            (UserConfig::default().vae.model.beta, 20)
        );
        assert_eq!(names_in(&shipped), ["quick"]);
    }

    #[test]
    fn an_unknown_preset_or_family_names_the_files_it_looked_for() {
        let err = lookup("fast", "maze2d-umaze-v1", Algo::Ldcq).unwrap_err().to_string();
        assert!(err.contains("configs/fast-maze2d.toml") && err.contains("quick"), "{err}");
        let err = lookup("quick", "antmaze-large-diverse-v2", Algo::Ldcq).unwrap_err().to_string();
        assert!(err.contains("configs/quick-antmaze.toml"), "{err}");
    }
}
