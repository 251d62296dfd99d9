//! `skillrl`: the command-line face of the library. Commands only parse arguments, call the
//! library and print; no algorithm lives here.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use skillrl::data;
use skillrl::diffusion::sampler::SamplerKind;
use skillrl::diffusion::train::{GoalKind, PriorStageConfig};
use skillrl::env::Task;
use skillrl::env::collect::{CollectOptions, collect};
use skillrl::env::maze2d::Profile;
use skillrl::env::score::Summary;
use skillrl::eval::{EvalOptions, EvalReport, evaluate};
use skillrl::experiment::{ConfigSource, DataSource, Event, Experiment, Outcome};
use skillrl::pipeline::{self, Algo, RunConfig, StageRecord, UserConfig, stage};
use skillrl::policy::{ExpertPolicy, Policy, RandomPolicy};
use skillrl::study::{CemBudget, Event as StudyEvent, OveroptStudy};
use skillrl::train::Progress;

#[derive(Parser)]
#[command(
    name = "skillrl",
    version,
    about = "Offline RL with latent skill models: datasets, environments, training, evaluation"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Datasets in D4RL's format: generate them, inspect them.
    #[command(subcommand)]
    Data(DataCommand),
    /// Run an algorithm on a task end to end: dataset (generated if absent), every training stage,
    /// evaluation. Each stage is cached in the run directory: a finished one is skipped, an
    /// interrupted one resumes.
    Run(RunArgs),
    /// Aggregate `skillrl run` directories into a markdown results table (mean ± stderr over
    /// seeds, beside the thesis' numbers) and learning-curve PNGs.
    Report(ReportArgs),
    /// Train a model into a run directory (resumes if the directory holds an unfinished run).
    #[command(subcommand)]
    Train(TrainCommand),
    /// Roll policies out on a task and print D4RL's normalized score (mean ± standard error).
    Eval(EvalArgs),
    /// List the registered tasks with their horizons and reference scores.
    Tasks,
    /// Figures from a run directory, as PNG.
    #[command(subcommand)]
    Plot(PlotCommand),
    /// Studies of the thesis that compare trained models under several settings.
    #[command(subcommand)]
    Study(StudyCommand),
}

#[derive(Subcommand)]
enum StudyCommand {
    /// Thesis Table 3.2: OPOSM and VQSkills with several codebook sizes, each planned with a short
    /// and an over-optimised CEM. Models are `skillrl run` directories (trained or reused); each
    /// model × budget evaluation is cached in its run directory, so a rerun redoes only what is
    /// missing.
    Overopt(OveroptArgs),
}

#[derive(Args)]
struct OveroptArgs {
    /// D4RL task id.
    #[arg(long, default_value = "maze2d-large-v1")]
    task: String,
    #[command(flatten)]
    source: RunSource,
    /// VQ codebook sizes k, comma-separated: one VQSkills model each, beside OPOSM.
    #[arg(long, value_delimiter = ',', default_value = "1,4,8,32,128")]
    codes: Vec<usize>,
    /// The short CEM budget, POPULATIONxITERATIONS (the thesis' planner).
    #[arg(long, value_parser = parse_budget, default_value = "100x10")]
    short: CemBudget,
    /// The over-optimised CEM budget, POPULATIONxITERATIONS.
    #[arg(long, value_parser = parse_budget, default_value = "10000x1000")]
    long: CemBudget,
    /// Evaluation episodes per model and budget (the thesis: 50).
    #[arg(long, default_value_t = 50)]
    episodes: usize,
    /// Evaluation seed (resets and policy randomness).
    #[arg(long, default_value_t = skillrl::experiment::EVAL_SEED)]
    eval_seed: u64,
    /// The markdown table; its records go beside it as .json
    /// [default: runs/overopt-<task>-<preset>-s<seed>.md].
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(Args)]
struct RunArgs {
    /// Algorithms, comma-separated, run one after the other on the same dataset: ldcq, bcq-h,
    /// ldgc, ldcp, bc, skill-bc, oposm, vq-cem or vq-search.
    #[arg(value_parser = parse_algo, value_delimiter = ',', required = true)]
    algos: Vec<Algo>,
    /// D4RL task id, e.g. maze2d-umaze-v1 (`skillrl tasks` lists them).
    #[arg(long)]
    task: String,
    #[command(flatten)]
    source: RunSource,
    /// The run directory, for a single algorithm [default: runs/<algo>-<task>-<preset>-s<seed>].
    #[arg(long)]
    out: Option<PathBuf>,
    /// Retrain this stage and every later one (`eval` re-evaluates); needed to change the config
    /// of a run that has started.
    #[arg(long)]
    from: Option<String>,
    /// Evaluation episodes.
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Evaluation seed (resets and policy randomness).
    #[arg(long, default_value_t = skillrl::experiment::EVAL_SEED)]
    eval_seed: u64,
    /// Other run directories, comma-separated, whose finished stages are reused (hard-linked)
    /// where they have the same inputs: a variant of the prior trains on an existing VAE.
    #[arg(long, value_delimiter = ',')]
    share: Vec<PathBuf>,
}

/// What `skillrl run` trains on and with, shared by the commands that make runs.
#[derive(Args)]
struct RunSource {
    /// A shipped preset: `default` (the reference's architecture and per-step settings; for LDCQ
    /// on maze2d-large about 4.5 hours on 2 cores), `cpu` (about 20 minutes there on idle cores,
    /// a third of it the VAE and a third the conservative Q stage) or `quick` (minutes) [default:
    /// default, unless --config is given alone].
    #[arg(long)]
    preset: Option<String>,
    /// A TOML file with the run's settings (any section of a run's config.toml): over --preset if
    /// one is given, else over the library's defaults. Runs are named by its stem.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Seed of every training stage.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The dataset [default: data/<task>.hdf5, generated by D4RL's procedure if absent].
    #[arg(long)]
    dataset: Option<PathBuf>,
}

impl RunSource {
    fn config(&self) -> ConfigSource {
        ConfigSource {
            preset: self.preset.clone(),
            file: self.config.clone(),
            ..ConfigSource::default()
        }
    }
}

#[derive(Args)]
struct ReportArgs {
    /// Run directories made by `skillrl run` (e.g. runs/*); unfinished ones are listed, not counted.
    #[arg(required = true)]
    runs: Vec<PathBuf>,
    /// Write the markdown table here (and the curves beside it) instead of printing it.
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(Subcommand)]
enum PlotCommand {
    /// The thesis' figure 4.3: PCA of the posterior latents at episode starts, with draws from the
    /// diffusion prior and from the VAE's Gaussian prior at the same states.
    Latents(LatentsArgs),
    /// Training and validation loss of every stage.
    Curves(CurvesArgs),
}

#[derive(Args)]
struct LatentsArgs {
    /// A run directory with a trained VAE and prior (`skillrl train ldcp`, or `train prior`).
    run: PathBuf,
    /// Output file [default: RUN/latents.png].
    #[arg(long)]
    out: Option<PathBuf>,
    /// Episode starts to plot at most.
    #[arg(long, default_value_t = 2000)]
    max_states: usize,
    /// Seed of the episode choice and of the prior draws.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

#[derive(Args)]
struct CurvesArgs {
    /// A run directory.
    run: PathBuf,
}

#[derive(Subcommand)]
enum DataCommand {
    /// Generate a task's dataset by D4RL's own procedure (expert + N(0, 0.5²) action noise).
    Gen(GenArgs),
    /// Print a dataset's rows, dimensions, episodes, keys and reward statistics.
    Info(InfoArgs),
}

#[derive(Subcommand)]
enum TrainCommand {
    /// The skill β-VAE (encoder, decoder, prior, world model); evaluates as `skill-bc`.
    Vae(TrainArgs),
    /// Behaviour cloning.
    Bc(TrainArgs),
    /// LDGC: the VAE, then a goal-conditioned diffusion prior on its latents.
    Ldgc(TrainArgs),
    /// LDCP: the VAE (with its world model), then the state-conditioned diffusion prior.
    Ldcp(TrainArgs),
    /// OPOSM: the VAE (with its world model), planned with CEM at evaluation.
    Oposm(TrainArgs),
    /// VQSkills: the VQ-VAE skill model (evaluates as `vq-cem`, or `vq-search:RUNDIR`).
    Vq(TrainArgs),
    /// LDCQ: the VAE, the diffusion prior, latent support sets, then batch-constrained Q-learning.
    Ldcq(TrainArgs),
    /// BCQ-H: the VAE, support sets from its Gaussian prior, then the same Q-learning.
    BcqH(TrainArgs),
    /// A diffusion prior on the latents of a run's trained VAE, added to that run.
    Prior(PriorArgs),
}

#[derive(Args)]
struct PriorArgs {
    /// A run directory with a trained VAE (from `skillrl train vae|ldgc|ldcp`).
    #[arg(long)]
    vae: PathBuf,
    /// Condition on goals too (LDGC): `infos` (the dataset's infos/goal waypoints) or `hindsight`
    /// (positions the chunk's episode reaches later). `none`: the state-conditioned prior.
    #[arg(long, default_value = "none", value_parser = parse_goal)]
    goal: GoalKind,
    /// A TOML file with the prior stage's settings (PriorStageConfig); omitted keys keep the run's.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Training steps (overrides the config's).
    #[arg(long)]
    steps: Option<u64>,
    /// Seed of the stage (overrides the config's).
    #[arg(long)]
    seed: Option<u64>,
}

#[derive(Args)]
struct TrainArgs {
    /// A D4RL-format dataset (`skillrl data gen` makes one).
    #[arg(long)]
    dataset: PathBuf,
    /// A TOML file with [vae], [bc] and [skill_policy] sections; omitted keys keep their defaults.
    #[arg(long)]
    config: Option<PathBuf>,
    /// The run directory [default: runs/<algo>-<task>-s<seed>].
    #[arg(long)]
    out: Option<PathBuf>,
    /// Seed of every stage (overrides the config's).
    #[arg(long)]
    seed: Option<u64>,
    /// Task to evaluate on [default: the dataset's metadata/task].
    #[arg(long)]
    task: Option<String>,
    /// Training steps of the first stage (VAE or BC), overriding the config's.
    #[arg(long)]
    steps: Option<u64>,
    /// Training steps of the diffusion prior (LDGC, LDCP, LDCQ), overriding the config's.
    #[arg(long)]
    prior_steps: Option<u64>,
    /// Q-learning steps (LDCQ, BCQ-H), overriding the config's.
    #[arg(long)]
    q_steps: Option<u64>,
}

#[derive(Args)]
struct GenArgs {
    /// D4RL task id, e.g. maze2d-large-v1 (`skillrl tasks` lists them).
    task: String,
    /// Output file [default: data/<task>.hdf5].
    #[arg(long)]
    out: Option<PathBuf>,
    /// Rows to generate [default: D4RL's size for the task: 1M umaze, 2M medium, 4M large].
    #[arg(long)]
    samples: Option<usize>,
    /// Seed of every random draw.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Physics profile: mj2 (MuJoCo 2.x, the D4RL era) or mj3 (MuJoCo ≥ 3.8).
    #[arg(long, default_value = "mj2", value_parser = parse_profile)]
    physics: Profile,
}

#[derive(Args)]
struct InfoArgs {
    /// A D4RL HDF5 file, or a Minari dataset directory / main_data.hdf5.
    path: PathBuf,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct EvalArgs {
    /// D4RL task id, e.g. maze2d-large-v1 [default: a run directory's own task].
    #[arg(long)]
    task: Option<String>,
    /// Policies, comma-separated: `expert` (D4RL's waypoint controller, fresh plan per episode),
    /// `random`, a run directory made by `skillrl train` (acting as its algorithm), or
    /// `ALGO:RUNDIR` to act as another algorithm the run's stages support (`skill-bc`, `ldgc`,
    /// `ldcp`, `oposm`, `vq-cem`, `vq-search`, `ldcq`, `bcq-h`).
    #[arg(long, value_delimiter = ',', default_value = "expert")]
    policy: Vec<String>,
    /// Diffusion sampler of LDCQ, LDGC and LDCP: ddpm, ddim or dpm (DPM-Solver++(2M)) [default: the run's].
    #[arg(long, value_parser = parse_sampler)]
    sampler: Option<SamplerKind>,
    /// Sampler steps (DDIM/DPM; DDPM always takes the schedule's T) [default: the run's].
    #[arg(long)]
    steps: Option<usize>,
    /// Latents drawn per decision (LDCQ, BCQ-H, LDCP) [default: the run's].
    #[arg(long)]
    samples: Option<usize>,
    /// Classifier-free guidance weight w, thesis form f(∅) + w·(f(s) − f(∅)) [default: the run's].
    #[arg(long)]
    cfg: Option<f64>,
    /// LDCP's planning depth in skills [default: the run's].
    #[arg(long)]
    depth: Option<usize>,
    /// Episodes per policy.
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Seed of resets and policy randomness.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Episodes stepped in lockstep (the policy's batch).
    #[arg(long, default_value_t = 100)]
    batch: usize,
    /// Physics profile: mj2 or mj3.
    #[arg(long, default_value = "mj2", value_parser = parse_profile)]
    physics: Profile,
    /// Print one JSON object per policy instead of text.
    #[arg(long)]
    json: bool,
}

fn parse_sampler(s: &str) -> Result<SamplerKind, String> {
    match s {
        "ddpm" => Ok(SamplerKind::Ddpm),
        "ddim" => Ok(SamplerKind::Ddim),
        "dpm" => Ok(SamplerKind::DpmSolverPp2M),
        other => Err(format!("unknown sampler `{other}`: use ddpm, ddim or dpm")),
    }
}

fn parse_algo(s: &str) -> Result<Algo, String> {
    Algo::parse(s).ok_or_else(|| format!("unknown algorithm `{s}`: use ldcq, bcq-h, ldgc, ldcp, bc, skill-bc, oposm, vq-cem or vq-search"))
}

fn parse_goal(s: &str) -> Result<GoalKind, String> {
    match s {
        "none" => Ok(GoalKind::None),
        "infos" => Ok(GoalKind::Infos),
        "hindsight" => Ok(GoalKind::Hindsight),
        other => Err(format!("unknown goal source `{other}`: use none, infos or hindsight")),
    }
}

fn parse_budget(s: &str) -> Result<CemBudget, String> {
    let counts = s.split_once('x').and_then(|(p, i)| Some((p.parse().ok()?, i.parse().ok()?)));
    let (population, iterations) =
        counts.ok_or_else(|| format!("`{s}` is not a CEM budget: give POPULATIONxITERATIONS, e.g. 100x10 or 10000x1000"))?;
    Ok(CemBudget { population, iterations })
}

fn parse_profile(s: &str) -> Result<Profile, String> {
    Profile::parse(s).ok_or_else(|| format!("unknown physics profile `{s}`: use mj2 (MuJoCo 2.x, D4RL's) or mj3 (MuJoCo ≥ 3.8)"))
}

fn main() -> ExitCode {
    restore_sigpipe();
    // A speed setting only: where the allocator does not take it, nothing else changes.
    let _ = skillrl::malloc::keep_freed_memory();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Rust ignores SIGPIPE, which makes every print to a closed pipe (`skillrl report … | head`) a
/// panic; a command-line tool should end quietly there, as the shell's own tools do.
fn restore_sigpipe() {
    #[cfg(unix)]
    // SAFETY: called first in `main`, before any other thread exists; SIG_DFL is a valid action.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Data(DataCommand::Gen(args)) => data_gen(args),
        Command::Data(DataCommand::Info(args)) => data_info(args),
        Command::Run(args) => run_experiment(args),
        Command::Report(args) => report(args),
        Command::Train(TrainCommand::Vae(args)) => train(Algo::SkillBc, args),
        Command::Train(TrainCommand::Bc(args)) => train(Algo::Bc, args),
        Command::Train(TrainCommand::Ldgc(args)) => train(Algo::Ldgc, args),
        Command::Train(TrainCommand::Ldcp(args)) => train(Algo::Ldcp, args),
        Command::Train(TrainCommand::Oposm(args)) => train(Algo::Oposm, args),
        Command::Train(TrainCommand::Vq(args)) => train(Algo::VqCem, args),
        Command::Train(TrainCommand::Ldcq(args)) => train(Algo::Ldcq, args),
        Command::Train(TrainCommand::BcqH(args)) => train(Algo::BcqH, args),
        Command::Train(TrainCommand::Prior(args)) => train_prior(args),
        Command::Eval(args) => eval(args),
        Command::Study(StudyCommand::Overopt(args)) => overopt(args),
        Command::Plot(PlotCommand::Latents(args)) => {
            let fig = skillrl::figures::latents(&args.run, args.max_states, args.seed)?;
            let out = args.out.unwrap_or_else(|| args.run.join("latents.png"));
            fig.save(&out)?;
            println!("wrote {}", out.display());
            Ok(())
        }
        Command::Plot(PlotCommand::Curves(args)) => {
            for (stage, chart) in skillrl::figures::learning_curves(&args.run)? {
                let out = args.run.join(format!("curves-{stage}.png"));
                chart.save(&out)?;
                println!("wrote {}", out.display());
            }
            Ok(())
        }
        Command::Tasks => {
            println!(
                "{:<30} {:>6} {:>12} {:>12} {:>10}",
                "task", "steps", "ref_min", "ref_max", "dataset"
            );
            for id in Task::ids() {
                let t = Task::from_id(id)?;
                println!(
                    "{:<30} {:>6} {:>12.2} {:>12.2} {:>10}",
                    t.id, t.max_episode_steps, t.ref_min, t.ref_max, t.dataset_samples
                );
            }
            Ok(())
        }
    }
}

/// A progress bar on stderr with a rate; indicatif hides it when stderr is not a terminal.
fn progress_bar(len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {human_pos}/{human_len} {per_sec} eta {eta}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_message(what.to_string());
    bar.enable_steady_tick(Duration::from_millis(200));
    bar
}

fn data_gen(args: GenArgs) -> Result<()> {
    let task = Task::from_id(&args.task)?;
    let mut opts = CollectOptions::for_task(&task, args.seed);
    opts.profile = args.physics;
    if let Some(n) = args.samples {
        opts.samples = n;
    }
    let out = args.out.unwrap_or_else(|| Path::new("data").join(format!("{}.hdf5", task.id)));
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create the output directory {}", dir.display()))?;
    }
    let start = Instant::now();
    let bar = progress_bar(opts.samples as u64, &format!("generating {}", task.id));
    let dataset = collect(&task, &opts, &mut |done| bar.set_position(done as u64))?;
    bar.finish_and_clear();
    let generated = start.elapsed();
    data::d4rl::save(&dataset, &out, &data::d4rl::SaveOptions::default())?;
    println!(
        "wrote {} ({} rows, {} segments; generated in {:.1} s, written in {:.1} s)",
        out.display(),
        dataset.rows(),
        dataset.episodes().len(),
        generated.as_secs_f64(),
        (start.elapsed() - generated).as_secs_f64()
    );
    Ok(())
}

fn data_info(args: InfoArgs) -> Result<()> {
    let d = data::load(&args.path)?;
    let rewards: Vec<f64> = d.rewards().iter().map(|&r| f64::from(r)).collect();
    let reward = Summary::of(&rewards);
    let (rmin, rmax) = rewards
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &r| (lo.min(r), hi.max(r)));
    let lengths: Vec<usize> = d.episodes().iter().map(|e| e.len()).collect();
    let count = |flags: &[bool]| flags.iter().filter(|&&f| f).count();
    if args.json {
        let info = serde_json::json!({
            "path": args.path,
            "rows": d.rows(),
            "obs_dim": d.obs_dim(),
            "act_dim": d.act_dim(),
            "episodes": d.episodes().len(),
            "episode_length_min": lengths.iter().min(),
            "episode_length_max": lengths.iter().max(),
            "keys": d.keys(),
            "reward_mean": reward.mean,
            "reward_min": rmin,
            "reward_max": rmax,
            "terminals": count(d.terminals()),
            "timeouts": count(d.timeouts()),
        });
        println!("{info}");
        return Ok(());
    }
    println!("{}", args.path.display());
    println!("  rows        {}", d.rows());
    println!("  obs_dim     {}", d.obs_dim());
    println!("  act_dim     {}", d.act_dim());
    println!(
        "  episodes    {} (length min {}, mean {:.1}, max {})",
        lengths.len(),
        lengths.iter().min().unwrap_or(&0),
        d.rows() as f64 / lengths.len().max(1) as f64,
        lengths.iter().max().unwrap_or(&0)
    );
    println!("  terminals   {}", count(d.terminals()));
    println!("  timeouts    {}", count(d.timeouts()));
    println!("  rewards     mean {:.4}, min {rmin}, max {rmax}", reward.mean);
    println!("  keys        {}", d.keys().join(", "));
    Ok(())
}

fn train(algo: Algo, args: TrainArgs) -> Result<()> {
    let dataset = data::load(&args.dataset)?;
    let user: UserConfig = match &args.config {
        Some(path) => skillrl::run::read_toml_over_default(path)?,
        None => UserConfig::default(),
    };
    let mut cfg = RunConfig::resolve(algo, &args.dataset, &dataset, args.task.as_deref(), user, args.seed)?;
    if let Some(steps) = args.steps {
        cfg.vae.train.steps = steps;
        cfg.bc.train.steps = steps;
        cfg.vq.train.steps = steps;
    }
    if let Some(steps) = args.prior_steps {
        cfg.prior.train.steps = steps;
        cfg.goal_prior.train.steps = steps;
    }
    if let Some(steps) = args.q_steps {
        cfg.q.steps = steps;
    }
    let out = args
        .out
        .unwrap_or_else(|| Path::new("runs").join(format!("{}-{}-s{}", algo.name(), cfg.task, cfg.seed())));
    let start = Instant::now();
    let mut bars = StageBars::default();
    pipeline::train(&cfg, &dataset, &out, &mut |stage, p| bars.show(stage, p))?;
    bars.finish();
    println!(
        "trained {} in {:.1} s; evaluate with: skillrl eval --policy {}",
        out.display(),
        start.elapsed().as_secs_f64(),
        out.display()
    );
    Ok(())
}

fn run_experiment(args: RunArgs) -> Result<()> {
    if args.out.is_some() && args.algos.len() > 1 {
        bail!(
            "--out names one run directory, but {} algorithms were given; fix: drop --out (each gets runs/<algo>-<task>-<preset>-s<seed>) or run them one at a time",
            args.algos.len()
        );
    }
    let mut outcomes = Vec::new();
    for &algo in &args.algos {
        let mut exp = Experiment::new(algo, &args.task);
        exp.config = args.source.config();
        exp.seed = args.source.seed;
        exp.data.file = args.source.dataset.clone();
        exp.out = args.out.clone();
        exp.from = args.from.clone();
        // Runs of one call share the stages they have in common (one VAE for LDCQ and LDCP, say).
        exp.share = args.share.clone();
        exp.share.extend(outcomes.iter().map(|o: &Outcome| o.run_dir.clone()));
        exp.eval.episodes = args.episodes;
        exp.eval.seed = args.eval_seed;
        let mut bars = StageBars::default();
        let outcome = exp.run(&mut |event| bars.event("", event))?;
        bars.finish();
        print_stages("", &outcome.run_dir, &outcome.dataset, &outcome.stages, &outcome.reused);
        outcomes.push(outcome);
    }
    for o in &outcomes {
        let e = &o.eval;
        let arrival = arrival_cell(e.arrival_normalized());
        println!(
            "{:<20} {:<9} normalized {:>6.1} ± {:<5.1} success {:>3.0}%{arrival}  ({} episodes, seed {})",
            e.task,
            e.algo.name(),
            e.normalized_mean,
            e.normalized_stderr,
            100.0 * e.success_rate,
            e.episodes,
            e.eval_seed
        );
    }
    let mut published: Vec<String> = outcomes
        .iter()
        .flat_map(|o| skillrl::report::reference_lines(&o.eval.task, o.eval.algo))
        .collect();
    let mut seen = std::collections::HashSet::new();
    published.retain(|line| seen.insert(line.clone()));
    for line in published {
        println!("{line}");
    }
    Ok(())
}

/// What a run call did: the dataset if it was generated, the run directory after `title`, then
/// each stage's time or why it took none.
fn print_stages(title: &str, run_dir: &Path, (dataset, generated): &(PathBuf, bool), stages: &[StageRecord], reused: &[(&str, PathBuf)]) {
    if *generated {
        println!("generated {}", dataset.display());
    }
    println!("{title}{}", run_dir.display());
    for s in stages {
        let took = match reused.iter().find(|(name, _)| *name == s.name) {
            Some((_, from)) => format!("reused from {}", from.display()),
            None if s.skipped => "done before".to_string(),
            None => format!("{:.1} s", s.seconds),
        };
        println!("  {:<12} {took}", s.name);
    }
}

fn overopt(args: OveroptArgs) -> Result<()> {
    let study = OveroptStudy {
        task: args.task,
        config: args.source.config(),
        seed: args.source.seed,
        data: DataSource {
            file: args.source.dataset,
            ..DataSource::default()
        },
        codes: args.codes,
        short: args.short,
        long: args.long,
        episodes: args.episodes,
        eval_seed: args.eval_seed,
        out: args.out,
        ..OveroptStudy::default()
    };
    let mut bars = StageBars::default();
    let table = study.run(&mut |event| match event {
        StudyEvent::Progress { model, budget, event } => {
            let title = budget.map_or(format!("{model} "), |b| format!("{model} CEM {b} "));
            bars.event(&title, event)
        }
        StudyEvent::Trained { model, trained } => {
            bars.finish();
            let title = format!("{model}: ");
            print_stages(&title, &trained.run_dir, &trained.dataset, &trained.stages, &trained.reused);
        }
        StudyEvent::Cell {
            model,
            budget,
            eval,
            cached,
        } => {
            bars.finish();
            let took = if cached {
                "cached".to_string()
            } else {
                format!("{:.1} s", eval.wall_seconds)
            };
            println!(
                "{:<9} CEM {:<11} normalized {:>6.1} ± {:<5.1} success {:>3.0}%  ({} episodes, {took})",
                model.to_string(),
                budget.to_string(),
                eval.normalized_mean,
                eval.normalized_stderr,
                100.0 * eval.success_rate,
                eval.episodes
            );
        }
    })?;
    bars.finish();
    print!("\n{}", table.markdown());
    for path in table.write(&study.out_path())? {
        println!("wrote {}", path.display());
    }
    Ok(())
}

fn report(args: ReportArgs) -> Result<()> {
    let report = skillrl::report::Report::collect(&args.runs)?;
    match &args.out {
        Some(out) => {
            let written = report.write(out)?;
            for path in written {
                println!("wrote {}", path.display());
            }
        }
        None => print!("{}", report.markdown()),
    }
    Ok(())
}

fn train_prior(args: PriorArgs) -> Result<()> {
    let run: RunConfig = skillrl::run::RunDir::open(&args.vae)?.config()?;
    let current = run.prior_config(if args.goal == GoalKind::None {
        stage::PRIOR
    } else {
        stage::GOAL_PRIOR
    });
    let mut prior: PriorStageConfig = match &args.config {
        Some(path) => skillrl::run::read_toml_over(path, current)?,
        None => current.clone(),
    };
    prior.goal = args.goal;
    if let Some(steps) = args.steps {
        prior.train.steps = steps;
    }
    if let Some(seed) = args.seed {
        prior.train.seed = seed;
    }
    let start = Instant::now();
    let mut bars = StageBars::default();
    let (_, name) = pipeline::train_prior_stage(&args.vae, prior, &mut |stage, p| bars.show(stage, p))?;
    bars.finish();
    let algo = if name == stage::GOAL_PRIOR { "ldgc" } else { "ldcp" };
    println!(
        "trained {} in {:.1} s; evaluate with: skillrl eval --policy {algo}:{}",
        args.vae.join(name).display(),
        start.elapsed().as_secs_f64(),
        args.vae.display()
    );
    Ok(())
}

/// One progress bar per training stage, replaced when the stage changes.
#[derive(Default)]
struct StageBars(Option<(String, ProgressBar)>);

impl StageBars {
    /// Shows what a `skillrl run` reports, each bar's message after `title`.
    fn event(&mut self, title: &str, event: Event) {
        match event {
            Event::Dataset { done, total } => self.show_titled(title, "dataset", &Progress::count(done as u64, total as u64)),
            Event::Train { stage, progress } => self.show_titled(title, stage, progress),
            Event::Eval { done, total } => self.show_titled(title, stage::EVAL, &Progress::count(done, total)),
        }
    }

    fn show(&mut self, stage: &str, p: &Progress) {
        self.show_titled("", stage, p)
    }

    fn show_titled(&mut self, title: &str, stage: &str, p: &Progress) {
        let name = format!("{title}{stage}");
        if self.0.as_ref().is_none_or(|(s, _)| *s != name) {
            self.finish();
            let b = progress_bar(p.steps, &name);
            b.set_position(p.step.saturating_sub(1));
            self.0 = Some((name.clone(), b));
        }
        let (_, b) = self.0.as_ref().expect("set above");
        b.set_position(p.step);
        let val = p.val.map(|v| format!(" val {v:.4}")).unwrap_or_default();
        if stage == stage::SUPPORT {
            b.set_message(format!("{name} {:.0} latents/s", p.loss));
        } else if stage == "dataset" || stage == stage::EVAL {
            b.set_message(name);
        } else {
            b.set_message(format!("{name} loss {:.4}{val}", p.loss));
        }
    }

    fn finish(&mut self) {
        if let Some((_, b)) = self.0.take() {
            b.finish_and_clear();
        }
    }
}

/// A built-in policy by name, or the policy of a run directory, with the task it is for.
fn make_policy(name: &str, args: &EvalArgs) -> Result<(Box<dyn Policy>, Task)> {
    let task = args.task.as_deref();
    let (algo, dir) = match name.split_once(':') {
        Some((algo, dir)) if !Path::new(name).exists() => {
            let parsed = Algo::parse(algo).with_context(|| {
                format!(
                    "unknown algorithm `{algo}` in `{name}`; fix: use bc, skill-bc, ldgc, ldcp, oposm, vq-cem, vq-search, ldcq or bcq-h before the colon"
                )
            })?;
            (Some(parsed), dir)
        }
        _ => (None, name),
    };
    if Path::new(dir).join("config.toml").is_file() {
        let (policy, run_task, _) = pipeline::load_policy(Path::new(dir), algo, |cfg| adjust_policy(cfg, args))?;
        let task = match task {
            Some(t) => Task::from_id(t)?,
            None => run_task,
        };
        return Ok((policy, task));
    }
    let Some(task) = task else {
        bail!("--task is required for the built-in policy `{name}`; fix: add e.g. --task maze2d-large-v1");
    };
    let task = Task::from_id(task)?;
    let layout = task.maze.layout();
    let (gi, gj) = layout.goal();
    let policy: Box<dyn Policy> = match name {
        "expert" => Box::new(ExpertPolicy::new(layout, [gi as f64, gj as f64])),
        "random" => Box::new(RandomPolicy::new(skillrl::env::Env::act_dim(&task.make_env(Profile::default())))),
        other => bail!("unknown policy `{other}`; fix: use `expert`, `random`, or a run directory made by `skillrl train`"),
    };
    Ok((policy, task))
}

/// Applies the eval command's sampler flags to a run's config.
fn adjust_policy(cfg: &mut RunConfig, args: &EvalArgs) {
    let sampler = &mut cfg.sampling.sampler;
    if let Some(kind) = args.sampler {
        sampler.kind = kind;
        if sampler.kind == SamplerKind::Ddpm {
            sampler.steps = None;
        }
    }
    if let Some(steps) = args.steps {
        sampler.steps = Some(steps);
    }
    if let Some(w) = args.cfg {
        sampler.guidance = w;
    }
    if let Some(n) = args.samples {
        cfg.sampling.samples = n;
    }
    if let Some(d) = args.depth {
        cfg.ldcp.depth = d;
    }
}

fn eval(args: EvalArgs) -> Result<()> {
    for name in &args.policy {
        let (mut policy, task) = make_policy(name, &args)?;
        let opts = EvalOptions {
            episodes: args.episodes,
            seed: args.seed,
            batch: args.batch,
            profile: args.physics,
        };
        let start = Instant::now();
        let bar = progress_bar(
            (args.episodes * task.max_episode_steps) as u64,
            &format!("{} on {}", policy.name(), task.id),
        );
        let report = evaluate(policy.as_mut(), &task, &opts, &mut |steps| bar.set_position(steps))?;
        bar.finish_and_clear();
        print_report(&report, args.json, start.elapsed())?;
    }
    Ok(())
}

/// The arrival-credited score for a result line (the authors' maze2d rule, beside D4RL's, so
/// that runs compare with the thesis' numbers); empty where the task has none.
fn arrival_cell(score: Option<f64>) -> String {
    score.map_or(String::new(), |a| format!("  arrival-credited {a:>6.1}"))
}

fn print_report(r: &EvalReport, json: bool, took: Duration) -> Result<()> {
    if json {
        let mut value = serde_json::to_value(r)?;
        value["wall_seconds"] = serde_json::json!(took.as_secs_f64());
        println!("{value}");
    } else {
        let arrival = arrival_cell(r.arrival_normalized_mean);
        println!(
            "{:<20} {:<8} {} episodes  normalized {:>6.1} ± {:<5.1}  return {:>6.1} ± {:<5.1}  success {:>5.1}%{arrival}  ({:.2} s)",
            r.task,
            r.policy,
            r.episodes,
            r.normalized_mean,
            r.normalized_stderr,
            r.return_mean,
            r.return_stderr,
            100.0 * r.success_rate,
            took.as_secs_f64()
        );
    }
    Ok(())
}
