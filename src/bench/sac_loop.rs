//! `cip bench sac-loop`: env steps per second of the whole state-mode training loop (env
//! steps through the bridge, replay, one update per step, and for CIP-SAC DirectLiNGAM every
//! `causal.interval` steps and the swaps), ours against the CleanRL-style PyTorch loop
//! `bench/sac_loop.py` on the same task, in one run.
//!
//! Ours is `cip train` itself on `configs/state/cpu.toml` with a shorter budget and prefill
//! and no evaluation before the last step; its time per step is the `wall_s` of the metrics
//! row at the last timed step, which counts from building the envs. The PyTorch loop is given
//! the preset's batch and hidden width, and mirrors Algorithm 1's phi_c and Eq. 9's target.

use std::path::Path;

use serde_json::{json, Value};

use super::{peer_flags, peer_ms};
use ifactor_cip::config::{Agent, Config};
use ifactor_cip::env::venv;
use ifactor_cip::error::{Error, Result};
use ifactor_cip::train::row::parse_row;
use ifactor_cip::train::run_dir::RunDir;
use ifactor_cip::train::state_run;

pub struct SacLoopBench {
    pub task: String,
    pub steps: usize,
    pub prefill: usize,
    pub peer: bool,
}

/// The preset both loops run at: the CPU one, since the bench times a CPU.
const PRESET: &str = "configs/state/cpu.toml";

impl SacLoopBench {
    /// The preset for `agent`, shortened to `self.steps` env steps with no evaluation before them.
    fn config(&self, agent: &str) -> Result<Config> {
        let n = self.steps;
        let sets: Vec<String> = [
            format!("agent={agent}"),
            format!("env.task={}", self.task),
            format!("train.env_steps={}", n + 1),
            format!("train.prefill={}", self.prefill),
            format!("train.log_every={n}"),
            format!("train.checkpoint_every={}", 10 * n),
            format!("eval.every={}", 10 * n),
            "eval.episodes=1".into(),
            "eval.random_baseline=false".into(),
        ]
        .into();
        Config::load(&venv::locate()?.repo.join(PRESET), &sets)
    }

    /// ms per env step of `cip train` on `cfg` over `self.steps` env steps.
    fn ours_ms(&self, cfg: &Config) -> Result<f64> {
        let n = self.steps;
        let agent = cfg.agent.name();
        let dir = std::env::temp_dir().join(format!("cip-bench-sac-loop-{}-{agent}", std::process::id()));
        let mut run = RunDir::create(cfg, Some(&dir), true)?;
        state_run::train(cfg, &mut run, false)?;
        let wall = wall_at(&dir.join("metrics.jsonl"), n as f64);
        std::fs::remove_dir_all(&dir).ok();
        Ok(wall? * 1e3 / n as f64)
    }

    /// bench/sac_loop.py's arguments for `threads` threads, at `cfg`'s batch and width.
    fn peer_args(&self, cfg: &Config, threads: usize) -> Result<Vec<String>> {
        let width = match cfg.sac.hidden.as_slice() {
            [a, b] if a == b => *a,
            other => {
                return Err(Error::config(
                    "sac.hidden",
                    format!("bench/sac_loop.py builds two hidden layers of one width, not {other:?}"),
                ))
            }
        };
        let pairs = [
            ("--task", self.task.clone()),
            ("--steps", self.steps.to_string()),
            ("--prefill", self.prefill.to_string()),
            ("--threads", threads.to_string()),
            ("--hidden", width.to_string()),
            ("--batch", cfg.train.batch.to_string()),
        ];
        Ok(peer_flags(&pairs, cfg.agent == Agent::CipSac))
    }

    pub fn run(&self) -> Result<Value> {
        let cores = ifactor_cip::threads::cores();
        let mut rows = Vec::new();
        let mut table = Vec::new();
        for agent in ["sac", "cip_sac"] {
            let cfg = self.config(agent)?;
            let ours = self.ours_ms(&cfg)?;
            let mut torch = None::<f64>;
            if self.peer {
                for threads in [1, cores] {
                    let ms = peer_ms("bench/sac_loop.py", &self.peer_args(&cfg, threads)?)?;
                    torch = Some(torch.map_or(ms, |t| t.min(ms)));
                }
            }
            let ratio = torch.map(|t| ours / t);
            table.push((agent, ours, torch, ratio));
            rows.push(json!({"agent": agent, "batch": cfg.train.batch, "hidden": cfg.sac.hidden,
                "ours_ms_per_step": ours, "torch_ms_per_step": torch, "ratio": ratio, "ours_steps_per_s": 1e3 / ours}));
        }
        println!(
            "{:<8} {:>10} {:>10} {:>8}   (ms per env step over {} env steps of {}, prefill {}; PyTorch's best of 1 and {cores} threads)",
            "agent", "ours", "torch", "ratio", self.steps, self.task, self.prefill
        );
        let fmt = |v: Option<f64>, p: usize| v.map(|v| format!("{v:.p$}")).unwrap_or_else(|| "-".into());
        for (agent, ours, torch, ratio) in table {
            println!("{agent:<8} {ours:>10.2} {:>10} {:>8}", fmt(torch, 2), fmt(ratio, 3));
        }
        let ratio = rows[0]["ratio"].clone();
        Ok(json!({"bench": "sac-loop", "task": self.task, "env_steps": self.steps, "prefill": self.prefill,
            "cores": cores, "threads": ifactor_cip::threads::update_threads(), "rows": rows, "ratio": ratio}))
    }
}

/// The `wall_s` of the metrics row at `env_steps`.
fn wall_at(metrics: &Path, env_steps: f64) -> Result<f64> {
    let text = std::fs::read_to_string(metrics).map_err(|e| Error::io(metrics, e))?;
    text.lines()
        .filter_map(|l| parse_row(l).ok())
        .find(|row| row.get("env_steps") == Some(&env_steps))
        .and_then(|row| row.get("wall_s").copied())
        .ok_or_else(|| Error::Msg(format!("{}: no row at {env_steps} env steps", metrics.display())))
}
