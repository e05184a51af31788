//! `cip sweep`: a grid of config values times seeds, as one run directory per cell and seed
//! and a manifest (`sweep.toml`), launched on this machine N at a time ([`local`]) or as one
//! SLURM job array ([`slurm`]). Every run is started with `cip train --resume --logdir DIR`,
//! which starts a run that has no checkpoint yet and continues one that has, so launching the
//! same sweep again resumes what is unfinished and skips what is done.

pub mod local;
pub mod slurm;
pub mod status;

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::config::Config;
use crate::error::{Error, Result};
use crate::train::checkpoint;
use crate::train::files::write_atomic;

/// One axis of the grid: a config key and its values, as `--grid key=v1,v2` gives them.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Axis {
    pub key: String,
    pub values: Vec<String>,
}

impl Axis {
    /// `key=v1,v2,...`; an empty key or value is an error that names it.
    pub fn parse(arg: &str) -> Result<Axis> {
        let (key, values) = arg.split_once('=').ok_or_else(|| Error::config(arg, "--grid takes KEY=V1,V2,..."))?;
        let key = key.trim();
        if key.is_empty() {
            return Err(Error::config(arg, "--grid has no key before '='"));
        }
        let values: Vec<String> = values.split(',').map(|v| v.trim().to_string()).collect();
        if values.iter().any(String::is_empty) {
            return Err(Error::config(key, format!("--grid {arg:?} has an empty value")));
        }
        Ok(Axis { key: key.to_string(), values })
    }
}

/// `0-4` (inclusive) or `0,3,7`.
pub fn parse_seeds(arg: &str) -> Result<Vec<u64>> {
    let bad = |why: &str| Error::config("--seeds", format!("{arg:?}: {why}; write e.g. 0-4 or 0,3,7"));
    let number = |s: &str| s.trim().parse::<u64>().map_err(|_| bad("not a seed"));
    let seeds: Vec<u64> = match arg.split_once('-') {
        Some((a, b)) => {
            let (a, b) = (number(a)?, number(b)?);
            if a > b {
                return Err(bad("the range runs backwards"));
            }
            (a..=b).collect()
        }
        None => arg.split(',').map(number).collect::<Result<_>>()?,
    };
    if seeds.iter().collect::<BTreeSet<_>>().len() != seeds.len() {
        return Err(bad("a seed appears twice"));
    }
    Ok(seeds)
}

/// One run of the sweep: its name, its directory, the `--set`s that make its config and the
/// command that runs (or resumes) it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Cell {
    pub name: String,
    pub dir: PathBuf,
    pub sets: Vec<String>,
    #[serde(default)]
    pub command: String,
}

/// Quote a word for bash.
pub(crate) fn quoted(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

/// What a sweep is: the preset, the grid, the seeds and the `--set`s common to every run.
/// Written to `sweep.toml` with the runs it expands to.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sweep {
    pub preset: PathBuf,
    pub grid: Vec<Axis>,
    pub seeds: Vec<u64>,
    pub sets: Vec<String>,
    pub runs: Vec<Cell>,
}

/// A grid value as part of a directory name: `dmc/cheetah_run` -> `dmc_cheetah_run`.
fn name_part(value: &str) -> String {
    value.chars().map(|c| if c.is_ascii_alphanumeric() || c == '.' || c == '-' { c } else { '_' }).collect()
}

impl Sweep {
    /// The sweep of `preset` over `grid` and `seeds` in `out`. A key may appear once, in the
    /// grid or in `sets`, not twice.
    pub fn new(preset: &Path, grid: Vec<Axis>, seeds: Vec<u64>, sets: Vec<String>, out: &Path) -> Result<Sweep> {
        let mut keys = BTreeSet::new();
        let set_keys = sets.iter().map(|s| s.split_once('=').map_or(s.as_str(), |(k, _)| k).trim().to_string());
        for key in grid.iter().map(|a| a.key.clone()).chain(set_keys).chain(["seed".to_string()]) {
            if !keys.insert(key.clone()) {
                return Err(Error::config(key, "is given twice (in --grid, --set or as the seed); give each key once"));
            }
        }
        let mut cells = vec![(Vec::<String>::new(), Vec::<String>::new())];
        for axis in &grid {
            cells = cells
                .into_iter()
                .flat_map(|(names, assigns)| {
                    axis.values.iter().map(move |v| {
                        let mut names = names.clone();
                        names.push(name_part(v));
                        let mut assigns = assigns.clone();
                        assigns.push(format!("{}={v}", axis.key));
                        (names, assigns)
                    })
                })
                .collect();
        }
        let mut runs = Vec::with_capacity(cells.len() * seeds.len());
        for (names, assigns) in &cells {
            for seed in &seeds {
                let name = names.iter().cloned().chain([format!("seed{seed}")]).collect::<Vec<_>>().join("-");
                let mut cell_sets = sets.clone();
                cell_sets.extend(assigns.iter().cloned());
                cell_sets.push(format!("seed={seed}"));
                let dir = out.join(&name);
                let absolute = std::path::absolute(&dir).unwrap_or_else(|_| dir.clone());
                let command = format!("cip train --resume --logdir {}", quoted(&absolute.to_string_lossy()));
                runs.push(Cell { dir, name, sets: cell_sets, command });
            }
        }
        Ok(Sweep { preset: preset.to_path_buf(), grid, seeds, sets, runs })
    }

    /// Every run's config, or the first invalid one's error, naming its run.
    pub fn configs(&self) -> Result<Vec<Config>> {
        self.runs
            .iter()
            .map(|cell| {
                Config::load(&self.preset, &cell.sets).map_err(|e| Error::Msg(format!("sweep run {}: {e}", cell.name)))
            })
            .collect()
    }

    /// Check every run, then write `sweep.toml` in `out` and each run's config.toml where the
    /// run has none yet. A directory that holds another sweep is refused unless `force`.
    pub fn prepare(&self, out: &Path, force: bool) -> Result<()> {
        let configs = self.configs()?;
        let manifest = out.join("sweep.toml");
        let text = toml::to_string(self).map_err(|e| Error::Msg(format!("sweep manifest: {e}")))?;
        if manifest.exists() && !force {
            let old = std::fs::read_to_string(&manifest).map_err(|e| Error::io(&manifest, e))?;
            if old != text {
                return Err(Error::Msg(format!(
                    "{} holds another sweep (its sweep.toml differs); choose another --out, or pass --force",
                    out.display()
                )));
            }
        }
        std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
        write_atomic(&manifest, text.as_bytes())?;
        for (cell, cfg) in self.runs.iter().zip(&configs) {
            let config = cell.dir.join("config.toml");
            if !config.exists() || force {
                std::fs::create_dir_all(&cell.dir).map_err(|e| Error::io(&cell.dir, e))?;
                write_atomic(&config, cfg.to_toml()?.as_bytes())?;
            }
        }
        Ok(())
    }

    /// The sweep in `out`, from its manifest.
    pub fn read(out: &Path) -> Result<Sweep> {
        let manifest = out.join("sweep.toml");
        let text = std::fs::read_to_string(&manifest).map_err(|e| Error::io(&manifest, e))?;
        toml::from_str(&text).map_err(|e| Error::Msg(format!("{}: {e}", manifest.display())))
    }
}

/// Where a sweep's runs run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Backend {
    /// On this machine, `--jobs` at a time.
    Local,
    /// One SLURM job array, submitted with sbatch.
    Slurm,
}

/// A `cip sweep` command line. `--config` and `--out` are options of the command, not of
/// its `status` subcommand, so they are `Option`s that clap requires when there is none.
#[derive(Debug, Clone, clap::Args)]
pub struct Launch {
    /// The preset every run starts from.
    #[arg(long = "config", value_name = "FILE.toml", required = true)]
    pub preset: Option<PathBuf>,
    /// One axis of the grid, e.g. --grid agent=cip_sac,sac (repeatable).
    #[arg(long = "grid", value_name = "KEY=V1,V2")]
    pub grid: Vec<String>,
    /// Seeds of every cell, e.g. 0-4 or 0,3,7.
    #[arg(long, default_value = "0")]
    pub seeds: String,
    /// Override a config key in every run (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// The sweep directory: sweep.toml and one run directory per cell and seed.
    #[arg(long, value_name = "DIR", required = true)]
    pub out: Option<PathBuf>,
    /// Replace a different sweep already in --out.
    #[arg(long)]
    pub force: bool,
    #[arg(long, value_enum, default_value = "local")]
    pub backend: Backend,
    /// Local backend: runs at a time.
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
    #[command(flatten)]
    pub slurm: slurm::Options,
    /// SLURM: print the sbatch script and submit nothing.
    #[arg(long)]
    pub dry_run: bool,
}

/// Expand, check and prepare the sweep, then run it (local) or submit it (slurm).
pub fn launch(l: &Launch) -> Result<()> {
    let (Some(preset), Some(out)) = (&l.preset, &l.out) else {
        return Err(Error::Msg("cip sweep: --config and --out are both required".into()));
    };
    let grid = l.grid.iter().map(|g| Axis::parse(g)).collect::<Result<Vec<_>>>()?;
    let sweep = Sweep::new(preset, grid, parse_seeds(&l.seeds)?, l.sets.clone(), out)?;
    if l.dry_run {
        sweep.configs()?;
        print!("{}", slurm::script(&sweep, out, &l.slurm)?);
        return Ok(());
    }
    sweep.prepare(out, l.force)?;
    println!("sweep of {} runs in {} (manifest: sweep.toml)", sweep.runs.len(), out.display());
    match l.backend {
        Backend::Local => local::run(&sweep, l.jobs),
        Backend::Slurm => {
            let job = slurm::submit(&sweep, out, &l.slurm)?;
            println!("submitted job array {job}; `cip sweep status {}` shows it", out.display());
            Ok(())
        }
    }
}

/// Where a run stands, read from its directory alone.
#[derive(Debug, Clone, PartialEq)]
pub enum Progress {
    /// No checkpoint yet.
    NotStarted,
    /// Its latest checkpoint, short of the run's length.
    At(u64),
    /// Its latest checkpoint is at the run's length.
    Done(u64),
}

/// A run directory's progress: its latest checkpoint against its config's `train.env_steps`.
pub fn progress(dir: &Path) -> Result<Progress> {
    let Ok(latest) = checkpoint::latest(dir) else { return Ok(Progress::NotStarted) };
    let steps = checkpoint::read_state(&latest)?["env_steps"].as_u64().unwrap_or(0);
    let cfg = crate::train::run_dir::run_config(dir)?;
    Ok(if steps >= cfg.train.env_steps as u64 { Progress::Done(steps) } else { Progress::At(steps) })
}

/// The last line of a run's log that reports an error, if any.
pub fn last_error(log: &Path) -> Option<String> {
    let text = std::fs::read_to_string(log).ok()?;
    text.lines().rev().find(|l| l.starts_with("error:")).map(str::to_string)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_grid_expands_to_named_runs_with_their_sets() {
        let grid = vec![Axis::parse("agent=cip,sac").unwrap(), Axis::parse("env.task=dmc/cheetah_run").unwrap()];
        let sweep =
            Sweep::new(Path::new("p.toml"), grid, vec![0, 1], vec!["train.batch=8".into()], Path::new("out")).unwrap();
        let names: Vec<&str> = sweep.runs.iter().map(|c| c.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "cip-dmc_cheetah_run-seed0",
                "cip-dmc_cheetah_run-seed1",
                "sac-dmc_cheetah_run-seed0",
                "sac-dmc_cheetah_run-seed1"
            ]
        );
        assert_eq!(sweep.runs[3].sets, ["train.batch=8", "agent=sac", "env.task=dmc/cheetah_run", "seed=1"]);
        assert_eq!(sweep.runs[3].dir, Path::new("out/sac-dmc_cheetah_run-seed1"));
        let absolute = std::env::current_dir().unwrap().join("out/sac-dmc_cheetah_run-seed1");
        assert_eq!(sweep.runs[3].command, format!("cip train --resume --logdir '{}'", absolute.display()));
        assert_eq!(quoted("it's"), r"'it'\''s'");
    }

    #[test]
    fn bad_grids_and_seeds_are_refused_with_what_is_wrong() {
        let msg = |r: Result<Vec<u64>>| r.unwrap_err().to_string();
        assert!(msg(parse_seeds("3-1")).contains("runs backwards"));
        assert!(msg(parse_seeds("a")).contains("not a seed"));
        assert!(msg(parse_seeds("1,1")).contains("twice"));
        assert_eq!(parse_seeds("2-4").unwrap(), [2, 3, 4]);
        assert!(Axis::parse("agent=cip,,sac").unwrap_err().to_string().contains("empty value"));
        assert!(Axis::parse("agent=").unwrap_err().to_string().contains("empty value"));
        let twice = Sweep::new(
            Path::new("p"),
            vec![Axis::parse("train.batch=4").unwrap()],
            vec![0],
            vec!["train.batch=8".into()],
            Path::new("o"),
        );
        assert!(twice.unwrap_err().to_string().contains("train.batch: is given twice"));
    }
}
