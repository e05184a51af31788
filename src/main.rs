//! `cip`: the command line of ifactor-cip.

// The doc comments below are clap's help text, printed as written, so `<preset>` and
// `B[i][j]` stay plain text rather than rustdoc markup.
#![allow(rustdoc::invalid_html_tags, rustdoc::broken_intra_doc_links)]

mod bench;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

use ifactor_cip::config::Config;
use ifactor_cip::env::{preview, EnvOptions, OptionValue};
use ifactor_cip::sweep::Launch;
use ifactor_cip::train::run_dir::RunDir;
use ifactor_cip::{Error, Result};

#[derive(Parser)]
#[command(name = "cip", version, about = "IFactor world models with Causal Information Prioritization")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum SweepAction {
    /// Where each run of a sweep stands: pending, running, done, failed (with its last
    /// error line), and env steps reached.
    Status {
        /// The sweep directory (--out of `cip sweep`).
        dir: PathBuf,
    },
}

// Parsed once per process: the size of its largest variant does not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
enum Command {
    /// Train an agent: `cip`, `ifactor` or `dreamer` from pixels, the world model alone on
    /// random actions (`world_model`), or `cip_sac` or `sac` from state vectors; the preset's
    /// `agent` key picks it.
    Train {
        /// A TOML preset from configs/.
        #[arg(long, value_name = "FILE.toml", required_unless_present = "resume", conflicts_with = "resume")]
        config: Option<PathBuf>,
        /// Override a config key, e.g. --set train.batch=16 (repeatable). With --resume, only
        /// train.env_steps, to lengthen the run.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
        /// The run directory (default runs/<preset>-<task>-<timestamp>).
        #[arg(long, required_if_eq("resume", "true"))]
        logdir: Option<PathBuf>,
        /// Overwrite an existing run directory.
        #[arg(long, conflicts_with = "resume")]
        force: bool,
        /// Continue the run in --logdir from its latest checkpoint, with its own config; a run
        /// directory with no checkpoint yet starts from the beginning.
        #[arg(long)]
        resume: bool,
    },
    /// Print the resolved config of a preset, with every key's doc and default as comments.
    Config {
        /// A TOML preset from configs/.
        #[arg(long, value_name = "FILE.toml")]
        config: PathBuf,
        /// Override a config key, e.g. --set train.batch=16 (repeatable).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
    },
    /// A grid of runs (config values times seeds), run here N at a time or submitted as one
    /// SLURM job array; launching it again resumes what is unfinished. `cip sweep status DIR`
    /// shows where each run stands.
    #[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
    Sweep {
        #[command(subcommand)]
        action: Option<SweepAction>,
        #[command(flatten)]
        launch: Launch,
    },
    /// A sweep's results: per task the mean, median and interquartile mean over seeds with
    /// 95% stratified bootstrap intervals, the IQM across tasks and the probability of
    /// improvement over a baseline (rliable's estimators), and curves with 95% bands; writes
    /// report.md, report.json and plots/report_<task>.png in the (first) sweep directory.
    Report {
        /// The sweep directory (--out of `cip sweep`). Several report as one, in the first:
        /// each variant then also names the `--set`s that tell its sweep from the others.
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        #[command(flatten)]
        options: ifactor_cip::report::Options,
    },
    /// Evaluate the latest checkpoint of a run: returns as mean ± std, optionally a GIF.
    Eval {
        /// A run directory written by `cip train`.
        #[arg(long)]
        run: PathBuf,
        #[arg(long, default_value_t = 10)]
        episodes: usize,
        /// Write the first episode beside its reconstruction and each block's, as a GIF.
        #[arg(long, value_name = "OUT.gif")]
        video: Option<PathBuf>,
        /// Seed of the evaluation episodes.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// The identifiability probe: held-out R^2 of each latent block for each factor group.
    Probe {
        /// A run directory written by `cip train`.
        #[arg(long)]
        run: PathBuf,
        /// Fresh episodes to collect at least (the first 70% fit the regressions, the rest score them).
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        /// Steps to collect at least (more episodes are added until there are).
        #[arg(long, default_value_t = 10_000)]
        steps: usize,
        /// Steps per episode at most.
        #[arg(long, default_value_t = 200)]
        max_steps: usize,
        /// Also read the encoder's embedding of the current frame (row `encoder`): what a
        /// block's posterior can take from that frame alone. Slower: the embedding is wide.
        #[arg(long)]
        encoder: bool,
        /// Also read each block's z over the last K steps (rows `<block>.lagK`; with
        /// `--encoder`, `encoder.lagK` over a projection of the embedding): what a linear
        /// filter of what the block encodes each frame can read.
        #[arg(long, value_name = "K", default_value_t = 0)]
        lags: usize,
    },
    /// DirectLiNGAM on a CSV (header row, one column per variable): the causal order and B,
    /// where B[i][j] is the effect of j on i.
    Causal {
        #[arg(long, value_name = "FILE.csv")]
        csv: PathBuf,
        /// Also write the result as JSON.
        #[arg(long, value_name = "FILE.json")]
        out: Option<PathBuf>,
    },
    /// List the tasks, or preview one as a strip of frames.
    Envs {
        /// Write a PNG strip of this task's frames (and, for dmc tasks, its background mask).
        #[arg(long, value_name = "TASK")]
        preview: Option<String>,
        /// Where to write the preview.
        #[arg(long, value_name = "FILE.png", default_value = "preview.png")]
        out: PathBuf,
        /// Frames in the strip.
        #[arg(long, default_value_t = 8)]
        frames: usize,
        /// Random-action steps between two frames of the strip.
        #[arg(long, default_value_t = 10)]
        every: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Task options, e.g. --set distractor=video (an `env.` prefix is accepted).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
    },
    /// Benchmarks, measured side by side against a peer in the same run.
    Bench {
        #[command(subcommand)]
        what: bench::BenchCommand,
    },
}

fn env_options(sets: &[String]) -> Result<EnvOptions> {
    sets.iter()
        .map(|s| {
            let (key, value) =
                s.split_once('=').ok_or_else(|| Error::config(s.as_str(), "expected --set KEY=VALUE"))?;
            let key = key.trim().strip_prefix("env.").unwrap_or(key.trim());
            Ok((key.to_string(), OptionValue::parse(value)))
        })
        .collect()
}

/// Whether this command runs the state-vector agents (which run on one thread: see
/// `ifactor_cip::threads`).
fn state_mode(cli: &Cli) -> bool {
    match &cli.command {
        Command::Bench { what: bench::BenchCommand::Sac { .. } | bench::BenchCommand::SacLoop { .. } } => true,
        Command::Train { config: Some(path), set, resume: false, .. } => {
            Config::load(path, set).is_ok_and(|c| c.agent.is_state())
        }
        Command::Train { logdir: Some(dir), resume: true, .. } => {
            ifactor_cip::train::run_dir::run_config(dir).is_ok_and(|c| c.agent.is_state())
        }
        _ => false,
    }
}

/// `cip train`: a new run from a preset, or the continuation of the run in `logdir`.
fn train(config: Option<PathBuf>, set: Vec<String>, logdir: Option<PathBuf>, force: bool, resume: bool) -> Result<()> {
    use ifactor_cip::train::{checkpoint, pixel_run, run_dir, state_run};
    let run_agent = |cfg: &Config, run: &mut RunDir, resume: bool| match cfg.agent.is_state() {
        true => state_run::train(cfg, run, resume),
        false => pixel_run::train(cfg, run, resume),
    };
    if let (true, Some(dir)) = (resume, logdir.as_deref()) {
        let cfg = run_dir::run_config(dir)?;
        let lock = run_dir::RunLock::take(dir)?;
        if checkpoint::list(dir)?.is_empty() {
            // A run that died (or was requeued) before its first checkpoint starts again.
            if !set.is_empty() {
                return Err(Error::config("--set", "a run with no checkpoint yet starts with its own config.toml"));
            }
            println!("{}: no checkpoint yet, so the run starts from the beginning", dir.display());
            return run_agent(&cfg, &mut RunDir::restart(dir, lock)?, false);
        }
        // The newest checkpoint that reads: newer ones that do not are set aside, never deleted.
        let has_replay = |c: &std::path::Path| match cfg.agent.is_state() {
            true => state_run::has_replay(dir, c),
            false => pixel_run::has_replay(dir, c),
        };
        let steps =
            checkpoint::read_state(&checkpoint::resumable(dir, has_replay)?)?["env_steps"].as_u64().unwrap_or(0);
        let cfg = if set.is_empty() { cfg } else { RunDir::lengthen(dir, &set, steps)? };
        return run_agent(&cfg, &mut RunDir::resume(dir, steps, lock)?, true);
    }
    let cfg = Config::load(config.as_deref().expect("clap requires --config without --resume"), &set)?;
    let mut run = RunDir::create(&cfg, logdir.as_deref(), force)?;
    let result = run_agent(&cfg, &mut run, false);
    if result.is_err() && checkpoint::list(&run.path)?.is_empty() {
        // Nothing worth keeping: failing at start (a bad env option, say) must not leave a
        // directory that the corrected command then refuses to reuse.
        std::fs::remove_dir_all(&run.path).ok();
    }
    result
}

/// `cip causal`: DirectLiNGAM on a CSV, printed as the causal order and B.
fn causal(csv: &std::path::Path, out: Option<PathBuf>) -> Result<()> {
    let (names, cols) = ifactor_cip::cip::lingam::read_csv(csv)?;
    let fit = ifactor_cip::cip::lingam::fit(&cols);
    let order: Vec<&str> = fit.causal_order.iter().map(|&i| names[i].as_str()).collect();
    println!("causal order: {}", order.join(" -> "));
    println!("B[i][j] (effect of column j on row i):");
    println!("{:>10}{}", "", names.iter().map(|n| format!(" {n:>10}")).collect::<String>());
    for (n, row) in names.iter().zip(&fit.adjacency) {
        println!("{n:>10}{}", row.iter().map(|v| format!(" {v:>10.4}")).collect::<String>());
    }
    if let Some(path) = out {
        let json = serde_json::json!({"variables": names, "causal_order": fit.causal_order, "adjacency_matrix": fit.adjacency});
        std::fs::write(&path, serde_json::to_string_pretty(&json).expect("plain json"))
            .map_err(|e| Error::io(&path, e))?;
    }
    Ok(())
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Train { config, set, logdir, force, resume } => train(config, set, logdir, force, resume)?,
        Command::Sweep { action: Some(SweepAction::Status { dir }), .. } => {
            println!("{}", ifactor_cip::sweep::status::status(&dir)?)
        }
        Command::Sweep { action: None, launch } => ifactor_cip::sweep::launch(&launch)?,
        Command::Report { dirs, options } => print!("{}", ifactor_cip::report::report(&dirs, &options)?),
        Command::Config { config, set } => print!("{}", Config::load(&config, &set)?.describe()?),
        Command::Eval { run, episodes, video, seed } => {
            ifactor_cip::train::eval_run::eval_run(&run, episodes, video.as_deref(), seed)?;
        }
        Command::Probe { run, episodes, steps, max_steps, encoder, lags } => {
            ifactor_cip::probe::probe(&run, episodes, steps, max_steps, encoder, lags)?;
        }
        Command::Causal { csv, out } => causal(&csv, out)?,
        Command::Envs { preview: Some(task), out, frames, every, seed, set } => {
            if frames == 0 {
                return Err(Error::config("--frames", "must be at least 1"));
            }
            preview::write_strip(&task, &env_options(&set)?, frames, every, seed, &out)?;
            println!("wrote {}", out.display());
        }
        Command::Envs { preview: None, .. } => {
            for (name, about) in ifactor_cip::env::python::list_tasks()? {
                println!("{name:<32} {about}");
            }
        }
        Command::Bench { what } => println!("{}", bench::run(what)?),
    }
    Ok(())
}

fn main() -> ExitCode {
    // Stop quietly when stdout is closed (`cip envs | head`), as command-line tools do.
    // SIGPIPE itself stays ignored: the pipes to env workers must fail as errors, not kill us.
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let message = info.payload().downcast_ref::<String>().map(String::as_str).unwrap_or("");
        if message.contains("failed printing to stdout") && message.contains("Broken pipe") {
            std::process::exit(141);
        }
        default_hook(info);
    }));
    ifactor_cip::alloc::keep_freed_memory();
    let cli = Cli::parse();
    ifactor_cip::threads::configure(state_mode(&cli));
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
