//! `skillrl run` as a library call: dataset generation, every stage of LDCQ, the cached
//! evaluation, skipping finished stages, resuming an interrupted one, and `from`.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::Path;
use std::time::SystemTime;

mod common;

use skillrl::env::Task;
use skillrl::experiment::{ConfigSource, Event, Experiment, read_eval};
use skillrl::pipeline::{Algo, RunConfig, UserConfig, read_timings};
use skillrl::report::Report;
use skillrl::run::RunDir;
use skillrl::train::read_state;

/// Every stage at toy size, so that a whole LDCQ run takes seconds.
const TINY: &str = "[vae.model]\nhorizon = 8\nhidden = 16\nencoder_layers = 1\n\
    [vae.train]\nsteps = 6\nbatch_size = 8\nsteps_per_epoch = 3\n\
    [bc]\nhidden = 16\n[bc.train]\nsteps = 6\nbatch_size = 16\nsteps_per_epoch = 3\n\
    [prior]\nstride = 4\n[prior.model]\nwidths = [16, 8]\nembed = 16\ntime_features = 8\n\
    [prior.train]\nsteps = 4\nbatch_size = 16\nsteps_per_epoch = 2\n\
    [q]\nsteps = 4\nbatch_size = 8\nstride = 4\ncheckpoint_every = 2\n[q.support]\nsamples = 4\n\
    [skill_policy]\nreplan_every = 4\n[sampling]\nsamples = 3\n";

fn experiment(dir: &Path, algo: Algo, config: &str) -> Experiment {
    let path = dir.join(format!("{}.toml", algo.name()));
    std::fs::write(&path, config).unwrap();
    let mut exp = Experiment::new(algo, "maze2d-umaze-v1");
    exp.config = ConfigSource::file(path);
    exp.data.dir = dir.join("data");
    exp.data.generate_rows = Some(3000);
    exp.out = Some(dir.join(algo.name()));
    exp.eval.episodes = 2;
    exp
}

fn modified(path: &Path) -> SystemTime {
    std::fs::metadata(path).unwrap().modified().unwrap()
}

#[test]
fn run_generates_the_dataset_trains_every_stage_evaluates_then_skips_it_all() {
    let dir = tempfile::tempdir().unwrap();
    let exp = experiment(dir.path(), Algo::Ldcq, TINY);
    let mut generated_rows = 0;
    let first = exp
        .run(&mut |e| {
            if let Event::Dataset { done, .. } = e {
                generated_rows = done;
            }
        })
        .unwrap();
    assert_eq!(generated_rows, 3000);
    assert!(first.dataset.1, "the dataset was absent, so this call generated it");
    let names: Vec<&str> = first.stages.iter().map(|s| s.name).collect();
    assert_eq!(names, ["vae", "prior", "support", "q", "eval"]);
    assert!(first.stages.iter().all(|s| !s.skipped));
    assert_eq!((first.eval.algo, first.eval.episodes), (Algo::Ldcq, 2));
    assert!(first.eval.normalized_mean.is_finite());
    assert_eq!(read_eval(&first.run_dir).unwrap(), first.eval);
    let timings = read_timings(&first.run_dir).unwrap();
    assert_eq!(timings.keys().collect::<Vec<_>>(), ["eval", "prior", "q", "support", "vae"]);

    // The same call again does nothing: every stage and the evaluation are cached.
    let stamps: Vec<SystemTime> = ["vae/best.safetensors", "prior/best.safetensors", "q/state.json", "eval.json"]
        .iter()
        .map(|f| modified(&first.run_dir.join(f)))
        .collect();
    let mut trained = false;
    let again = exp
        .run(&mut |e| trained |= matches!(e, Event::Train { .. } | Event::Eval { .. } | Event::Dataset { .. }))
        .unwrap();
    assert!(!trained, "a finished run reported work");
    assert!(!again.dataset.1);
    assert!(again.stages.iter().all(|s| s.skipped), "{:?}", again.stages);
    assert_eq!(again.eval, first.eval);
    let after: Vec<SystemTime> = ["vae/best.safetensors", "prior/best.safetensors", "q/state.json", "eval.json"]
        .iter()
        .map(|f| modified(&first.run_dir.join(f)))
        .collect();
    assert_eq!(stamps, after);

    // Other evaluation options evaluate again without retraining.
    let mut more = exp.clone();
    more.eval.episodes = 3;
    let third = more.run(&mut |_| {}).unwrap();
    assert_eq!(third.eval.episodes, 3);
    assert!(third.stages[..4].iter().all(|s| s.skipped) && !third.stages[4].skipped);

    // A section only other algorithms read may change: nothing is redone, and the run's
    // config.toml takes the new section, so that the next call finds the config it resolves.
    let mut vq_changed = more.clone();
    vq_changed.config.set = vec!["[vq.model]\ncodes = 3\n".into()];
    let fourth = vq_changed.run(&mut |_| {}).unwrap();
    assert!(fourth.stages.iter().all(|s| s.skipped), "{:?}", fourth.stages);
    let stored: RunConfig = RunDir::open(&first.run_dir).unwrap().config().unwrap();
    assert_eq!(stored.vq.model.codes, 3);

    // LDCP and BCQ-H of the same seed reuse what LDCQ trained with the same inputs, not more.
    let mut ldcp = experiment(dir.path(), Algo::Ldcp, TINY);
    ldcp.share = vec![first.run_dir.clone()];
    let shared = ldcp.run(&mut |_| {}).unwrap();
    let reused: Vec<&str> = shared.reused.iter().map(|(s, _)| *s).collect();
    assert_eq!(reused, ["vae", "prior"]);
    let bytes = |run: &Path, f: &str| std::fs::read(run.join(f)).unwrap();
    assert_eq!(
        bytes(&shared.run_dir, "prior/best.safetensors"),
        bytes(&first.run_dir, "prior/best.safetensors")
    );
    assert_eq!(read_timings(&shared.run_dir).unwrap()["vae"], timings["vae"]);
    let mut bcqh = experiment(dir.path(), Algo::BcqH, TINY);
    bcqh.share = vec![first.run_dir.clone()];
    let own_support = bcqh.run(&mut |_| {}).unwrap();
    assert_eq!(own_support.reused.iter().map(|(s, _)| *s).collect::<Vec<_>>(), ["vae"]);
    assert!(!own_support.stages[1].skipped, "BCQ-H's support comes from another prior");
    let mut other_vae = experiment(
        dir.path(),
        Algo::SkillBc,
        &TINY.replace("hidden = 16\nencoder", "hidden = 12\nencoder"),
    );
    other_vae.share = vec![first.run_dir.clone()];
    assert!(other_vae.run(&mut |_| {}).unwrap().reused.is_empty());

    // The report counts the run, and names a directory that has not been evaluated.
    let bare = dir.path().join("bare");
    std::fs::create_dir_all(&bare).unwrap();
    std::fs::copy(first.run_dir.join("config.toml"), bare.join("config.toml")).unwrap();
    let report = Report::collect(&[first.run_dir.clone(), bare]).unwrap();
    assert_eq!(report.groups.len(), 1);
    assert_eq!(report.unfinished.len(), 1);
    let table = report.markdown();
    assert!(table.contains("| maze2d-umaze-v1 | ldcq | ldcq | 0 |"), "{table}");
    // The arrival-credited cell follows the success cell (one seed: no ± over seeds).
    let eval = &report.groups[0].runs[0].eval;
    let arrival = Task::from_id(&eval.task)
        .unwrap()
        .arrival_normalized(eval.success_rate, eval.time_to_goal_mean)
        .unwrap();
    assert!(table.contains(&format!("% | {arrival:.1} | ")), "{table}");
    assert!(table.contains("Not counted") && table.contains("eval.json"), "{table}");
}

#[test]
fn an_interrupted_stage_resumes_to_the_same_weights_as_an_uninterrupted_run() {
    let dir = tempfile::tempdir().unwrap();
    let config = TINY.replace(
        "steps = 6\nbatch_size = 8\nsteps_per_epoch = 3",
        "steps = 12\nbatch_size = 8\nsteps_per_epoch = 4",
    );
    let whole = experiment(dir.path(), Algo::SkillBc, &config);
    whole.run(&mut |_| {}).unwrap();

    let mut cut = whole.clone();
    cut.out = Some(dir.path().join("cut"));
    // Dies at step 10, after the checkpoint at step 8: like a killed process.
    let died = catch_unwind(AssertUnwindSafe(|| {
        cut.run(&mut |e| {
            if let Event::Train { progress, .. } = e {
                assert!(progress.step < 10, "interrupted");
            }
        })
    }));
    assert!(died.is_err());
    let vae = dir.path().join("cut/vae");
    assert_eq!(read_state(&vae).unwrap().unwrap().step, 8);
    assert!(!dir.path().join("cut").join("eval.json").exists());

    let mut steps_seen = Vec::new();
    let resumed = cut
        .run(&mut |e| {
            if let Event::Train { progress, .. } = e {
                steps_seen.push(progress.step);
            }
        })
        .unwrap();
    assert_eq!(steps_seen.first(), Some(&9), "training resumed after the checkpoint");
    assert!(!resumed.stages[0].skipped);
    let bytes = |run: &str| std::fs::read(dir.path().join(run).join("vae/latest.safetensors")).unwrap();
    assert_eq!(
        bytes("cut"),
        bytes("skill-bc"),
        "resumed weights differ from the uninterrupted run's"
    );
    assert_eq!(
        read_eval(&dir.path().join("cut")).unwrap().normalized,
        read_eval(&dir.path().join("skill-bc")).unwrap().normalized
    );
}

#[test]
fn a_changed_config_needs_from_and_from_retrains_that_stage_and_what_follows() {
    let dir = tempfile::tempdir().unwrap();
    let exp = experiment(dir.path(), Algo::Ldcp, TINY);
    let first = exp.run(&mut |_| {}).unwrap();
    let vae_stamp = modified(&first.run_dir.join("vae/best.safetensors"));

    let longer = TINY.replace("[prior.train]\nsteps = 4", "[prior.train]\nsteps = 6");
    let mut changed = experiment(dir.path(), Algo::Ldcp, &longer);
    let err = changed.run(&mut |_| {}).unwrap_err().to_string();
    assert!(err.contains("`prior` stage") && err.contains("--from prior"), "{err}");
    // Nothing was touched by the refused call.
    assert_eq!(read_state(&first.run_dir.join("prior")).unwrap().unwrap().step, 4);

    changed.from = Some("q".into());
    let err = changed.run(&mut |_| {}).unwrap_err().to_string();
    assert!(err.contains("no stage `q`") && err.contains("vae, prior, eval"), "{err}");
    changed.from = Some("eval".into());
    let err = changed.run(&mut |_| {}).unwrap_err().to_string();
    assert!(err.contains("comes before `eval`") && err.contains("--from prior"), "{err}");

    changed.from = Some("prior".into());
    let second = changed.run(&mut |_| {}).unwrap();
    let skipped: Vec<bool> = second.stages.iter().map(|s| s.skipped).collect();
    assert_eq!(skipped, [true, false, false]);
    assert_eq!(modified(&first.run_dir.join("vae/best.safetensors")), vae_stamp);
    assert_eq!(read_state(&first.run_dir.join("prior")).unwrap().unwrap().step, 6);
    // The new config is the run's now: the same call without --from finds nothing to do.
    changed.from = None;
    assert!(changed.run(&mut |_| {}).unwrap().stages.iter().all(|s| s.skipped));
}

#[test]
fn the_first_changed_stage_is_the_earliest_whose_inputs_differ() {
    let data = common::smooth_dataset(4);
    let resolve =
        |user: UserConfig| RunConfig::resolve(Algo::Ldcq, Path::new("d.hdf5"), &data, Some("maze2d-umaze-v1"), user, None).unwrap();
    let base = resolve(UserConfig::default());
    let changed = |edit: &dyn Fn(&mut UserConfig)| {
        let mut user = UserConfig::default();
        edit(&mut user);
        base.first_changed_stage(&resolve(user))
    };
    assert_eq!(changed(&|_| {}), None);
    assert_eq!(changed(&|u| u.vae.model.beta = 0.1), Some("vae"));
    assert_eq!(changed(&|u| u.prior.train.steps += 1), Some("prior"));
    assert_eq!(changed(&|u| u.q.support.samples = 7), Some("support"));
    assert_eq!(changed(&|u| u.q.stride = 3), Some("support"));
    assert_eq!(changed(&|u| u.q.learner.polyak_tau = 0.01), Some("q"));
    assert_eq!(changed(&|u| u.sampling.samples = 7), Some("eval"));
    assert_eq!(changed(&|u| u.skill_policy.replan_every = 3), Some("eval"));
    // Sections only other algorithms read leave every LDCQ stage and its evaluation standing.
    assert_eq!(changed(&|u| u.goal_prior.stride = 9), None);
    assert_eq!(changed(&|u| u.vq.model.codes = 32), None);
    assert_eq!(changed(&|u| u.oposm.population = 7), None);
    // Another task with the same dataset only evaluates elsewhere; another dataset retrains all.
    let elsewhere = |dataset: &str, task: &str| {
        let other = RunConfig::resolve(Algo::Ldcq, Path::new(dataset), &data, Some(task), UserConfig::default(), None).unwrap();
        base.first_changed_stage(&other)
    };
    assert_eq!(elsewhere("d.hdf5", "maze2d-medium-v1"), Some("eval"));
    assert_eq!(elsewhere("e.hdf5", "maze2d-umaze-v1"), Some("vae"));
}

#[test]
fn a_config_that_cannot_run_is_refused_before_the_dataset_is_generated() {
    let dir = tempfile::tempdir().unwrap();
    let exp = experiment(
        dir.path(),
        Algo::Ldcq,
        &TINY.replace("batch_size = 8\nsteps_per_epoch = 3", "batch_size = 0\nsteps_per_epoch = 3"),
    );
    let mut generated = false;
    let err = exp.run(&mut |e| generated |= matches!(e, Event::Dataset { .. })).unwrap_err();
    assert!(err.to_string().contains("batch_size"), "{err}");
    assert!(
        !generated && !exp.dataset_path().exists(),
        "the dataset was generated for a config that cannot run"
    );
}
