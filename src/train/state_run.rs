//! `cip train` in state mode (CIP Algorithm 1): `train.prefill` uniformly
//! random steps, then SAC with one update per `train.update_every / train.updates` env
//! steps; for `cip_sac`, DirectLiNGAM every `causal.interval` env steps on the local buffer
//! of the last `causal.sample_size` transitions, whose weights and uncontrollable set are
//! printed and logged. Evaluation uses the actor's mode on env copies of their own. The
//! actor acts in [-1, 1]; boxes with other bounds get the affine map onto them.
//!
//! A checkpoint holds everything that shapes the rest of the run, so `--resume` continues
//! it exactly; `cip eval` plays the latest one's actor.

use std::collections::{HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::agent::sac::Sac;
use crate::cip::causal::{counterfactual_rows, CausalStructure};
use crate::config::{Agent, Config};
use crate::env::python::PyVecEnv;
use crate::env::{host_actions, ActionSpace, EnvSpec, VecEnv};
use crate::error::{Error, Result};
use crate::nn::noise::Noise;
use crate::nn::store::restore;
use crate::train::causal_log::{self, Discovery};
use crate::train::checkpoint;
use crate::train::evaluate::{evaluate, Policy};
use crate::train::faults::{EnvFaults, When};
use crate::train::row::Row;
use crate::train::run_dir::RunDir;
use crate::train::run_state::{Episodes, Rngs, RunState};
use crate::train::seeds::Seeds;
use crate::train::timing::{Phase, Timings};
use crate::train::transition_replay::{ReplayMark, TransitionReplay};

/// [s, a, r] rows of the local causal buffer, as DirectLiNGAM's columns.
fn columns(buffer: &VecDeque<Vec<f32>>) -> Vec<Vec<f64>> {
    let width = buffer.front().map_or(0, Vec::len);
    (0..width).map(|j| buffer.iter().map(|row| row[j] as f64).collect()).collect()
}

/// Append a row to the local causal buffer D_c, dropping the oldest at `capacity`.
fn push_bounded(local: &mut VecDeque<Vec<f32>>, row: Vec<f32>, capacity: usize) {
    if local.len() == capacity {
        local.pop_front();
    }
    local.push_back(row);
}

/// The state and action sizes of a task SAC can learn, or an error naming the task.
fn dims(spec: &EnvSpec) -> Result<(usize, usize)> {
    let ActionSpace::Box { low, .. } = &spec.action else {
        return Err(Error::config(
            "env.task",
            format!("{} has discrete actions; sac and cip_sac need a box", spec.task),
        ));
    };
    if spec.is_pixels() || spec.obs_shape.len() != 1 {
        return Err(Error::config(
            "env.task",
            format!(
                "{} has pixel observations; sac and cip_sac take state vectors (dmc_state/, gym/, metaworld/, adroit/)",
                spec.task
            ),
        ));
    }
    Ok((spec.obs_shape[0], low.len()))
}

/// The agent of `cfg`, freshly initialised.
fn new_agent(cfg: &Config, spec: &EnvSpec) -> Result<Sac> {
    let (s_dim, a_dim) = dims(spec)?;
    Sac::new(
        &cfg.sac,
        (cfg.agent == Agent::CipSac).then_some(&cfg.cip),
        s_dim,
        a_dim,
        Seeds::new(cfg.seed).init,
        &cfg.train.device.open()?,
    )
}

/// A run's agent with the actor of its latest checkpoint (what `cip eval` plays), and
/// that checkpoint's directory.
pub fn load_actor(run: &Path, cfg: &Config, spec: &EnvSpec) -> Result<(Sac, PathBuf)> {
    let sac = new_agent(cfg, spec)?;
    let dir = checkpoint::latest(run)?;
    restore(&sac.actor_params, &checkpoint::read(&dir, "actor")?, &dir)?;
    Ok((sac, dir))
}

/// When the next of each event is due, in env steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
struct Schedule {
    update: u64,
    log: u64,
    eval: u64,
    causal: u64,
    checkpoint: u64,
}

/// The state mode's part of a checkpoint's state ([`RunState`]); the replay, the causal
/// buffer, the agent's tensors and the open episodes' actions are safetensors beside it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct SacState {
    updates: u64,
    due: Schedule,
    causal: CausalStructure,
    #[serde(flatten)]
    open: Episodes,
    #[serde(default)]
    faults: EnvFaults,
    /// The next metrics row, and the sums and counts of the update metrics since the last one.
    #[serde(with = "crate::nan_json::map")]
    row: Row,
    #[serde(with = "crate::nan_json::map")]
    sums: Row,
    #[serde(default, with = "crate::nan_json::map")]
    counts: Row,
    /// Checkpoints from before per-key counts: every key was logged by `summed` updates.
    #[serde(default, skip_serializing)]
    summed: Option<f64>,
    #[serde(default)]
    last_eval: Option<(u64, String)>,
    /// The rows of the replay this checkpoint holds; checkpoints from before the blocks have
    /// none, and their replay in one file beside them.
    #[serde(default)]
    replay: Option<ReplayMark>,
}

/// A state-mode run in progress.
struct StateRun<'a> {
    cfg: &'a Config,
    seeds: Seeds,
    env: PyVecEnv,
    eval_env: PyVecEnv,
    spec: EnvSpec,
    sac: Sac,
    replay: TransitionReplay,
    /// The local causal buffer D_c: [s, a, r] rows of the last `causal.sample_size` steps.
    local: VecDeque<Vec<f32>>,
    causal: CausalStructure,
    action_rng: ChaCha8Rng,
    replay_rng: ChaCha8Rng,
    noise: Noise,
    obs: Tensor,
    env_steps: u64,
    due: Schedule,
    /// Each copy's episode and return so far, and the returns ended since the last row.
    open: Episodes,
    faults: EnvFaults,
    /// The env-space actions of each copy's open episode: with the episode's index, what
    /// puts the copy back mid-episode on resume (an episode is a function of its seed and
    /// actions).
    open_actions: Vec<Vec<Vec<f32>>>,
    /// The next metrics row, and the sums of the update metrics since the last one with the
    /// number of updates that logged each (CIP-SAC's empowerment terms start mid-run).
    row: Row,
    sums: Row,
    counts: Row,
    /// The step and summary of the latest evaluation, which the final one need not repeat.
    last_eval: Option<(u64, String)>,
    /// Where the run's wall time has gone, earlier processes included.
    time: Timings,
    /// When this process started on the run, and the env steps then.
    start: (Instant, u64),
}

impl<'a> StateRun<'a> {
    fn new(cfg: &'a Config) -> Result<Self> {
        let seeds = Seeds::new(cfg.seed);
        let mut env = PyVecEnv::new(&cfg.env.task, cfg.env.num_envs, &cfg.env_options()?)?;
        let spec = env.spec().clone();
        let ((s_dim, a_dim), sac) = (dims(&spec)?, new_agent(cfg, &spec)?);
        let eval_env = PyVecEnv::new(&cfg.env.task, cfg.eval.episodes.min(cfg.env.num_envs), &cfg.env_options()?)?;
        let (obs, _) = env.reset(Some(seeds.env))?;
        let t = &cfg.train;
        let due = Schedule {
            update: t.prefill as u64,
            log: t.log_every as u64,
            eval: cfg.eval.every.max(1) as u64,
            causal: cfg.causal.interval as u64,
            checkpoint: t.checkpoint_every as u64,
        };
        Ok(StateRun {
            cfg,
            env,
            eval_env,
            sac,
            replay: TransitionReplay::new(s_dim, a_dim, t.replay_capacity),
            local: VecDeque::with_capacity(cfg.causal.sample_size),
            causal: CausalStructure::neutral(s_dim, a_dim),
            action_rng: ChaCha8Rng::seed_from_u64(seeds.actions),
            replay_rng: ChaCha8Rng::seed_from_u64(seeds.replay),
            noise: Noise::new(seeds.noise),
            obs,
            env_steps: 0,
            due,
            open: Episodes::new(cfg.env.num_envs),
            faults: EnvFaults::default(),
            open_actions: vec![Vec::new(); cfg.env.num_envs],
            row: Row::new(),
            sums: Row::new(),
            counts: Row::new(),
            last_eval: None,
            time: Timings::default(),
            start: (Instant::now(), 0),
            spec,
            seeds,
        })
    }

    /// The actions of every copy in [-1, 1]: uniform during prefill, then the actor's samples.
    fn act(&mut self) -> Result<Tensor> {
        if self.env_steps >= self.cfg.train.prefill as u64 {
            return self.sac.act(&self.obs, Some(&mut self.noise));
        }
        use rand::Rng;
        let (n, a_dim) = (self.cfg.env.num_envs, self.spec.action.dim());
        let rows: Vec<f32> = (0..n * a_dim).map(|_| self.action_rng.random_range(-1.0f32..=1.0)).collect();
        host_actions(rows, n, a_dim)
    }

    /// One step of every copy: its transitions into the replay and the causal buffer. A copy
    /// whose env faulted ends its episode there, without the faulted step, and goes on rebuilt.
    fn step(&mut self) -> Result<()> {
        let actions = self.act()?;
        let env_actions = self.spec.action.from_unit(&actions)?;
        let out = self.env.step(&env_actions)?;
        self.faults.record(&out, When::EnvSteps(self.env_steps), Some(self.cfg.train.max_env_faults))?;
        let (s, a, s_next) = (self.obs.to_vec2::<f32>()?, actions.to_vec2::<f32>()?, out.obs.to_vec2::<f32>()?);
        for (open, row) in self.open_actions.iter_mut().zip(env_actions.to_vec2::<f32>()?) {
            open.push(row);
        }
        for i in 0..self.cfg.env.num_envs {
            if out.errors[i].is_some() {
                self.open.abandon(i);
                self.open_actions[i].clear();
                continue;
            }
            let done = out.terminated[i] || out.truncated[i];
            let last = match &out.final_obs[i] {
                Some(f) if done => f.to_vec1::<f32>()?,
                _ => s_next[i].clone(),
            };
            self.replay.push(&s[i], &a[i], out.reward[i], &last, out.terminated[i]);
            let row = s[i].iter().chain(&a[i]).copied().chain(std::iter::once(out.reward[i])).collect();
            push_bounded(&mut self.local, row, self.cfg.causal.sample_size);
            self.open.record(i, out.reward[i], done);
            if done {
                self.open_actions[i].clear();
            }
        }
        self.obs = out.obs;
        self.env_steps += (self.cfg.env.num_envs * self.spec.action_repeat) as u64;
        Ok(())
    }

    /// Algorithm 1 Steps 1-2 on the local causal buffer D_c: DirectLiNGAM gives M^{s->r} and
    /// U (Eq. 4); with `cip.augment`, counterfactual rows swapped over U join D_c, and
    /// M^{a->r}, hence the action weights, is learned again from it. The result is printed,
    /// logged and appended to `causal.jsonl`.
    fn discover(&mut self, run: &RunDir) -> Result<()> {
        let (s_dim, a_dim) = dims(&self.spec)?;
        let found = Instant::now();
        self.causal = CausalStructure::discover(&columns(&self.local), s_dim, a_dim, &self.cfg.causal)?;
        let c = &self.cfg.cip;
        if c.augment && !self.causal.uncontrollable.is_empty() {
            // Counterfactual rows join D_c (FIFO, like real ones).
            let rows = counterfactual_rows(
                self.local.make_contiguous(),
                &self.causal.uncontrollable,
                c.aug_ratio,
                &mut self.noise.rng,
            );
            for row in rows {
                push_bounded(&mut self.local, row, self.cfg.causal.sample_size);
            }
            let again = CausalStructure::discover(&columns(&self.local), s_dim, a_dim, &self.cfg.causal)?;
            (self.causal.weights, self.causal.m_ar) = (again.weights, again.m_ar);
        }
        let round = |v: &[f64]| v.iter().map(|w| (w * 1000.0).round() / 1000.0).collect::<Vec<_>>();
        println!(
            "causal discovery at {} env steps ({:.2} s): action weights {:?}, |B[r, s]| {:?}, uncontrollable state dims {:?}",
            self.env_steps,
            found.elapsed().as_secs_f64(),
            round(&self.causal.weights.iter().map(|&w| w as f64).collect::<Vec<_>>()),
            round(&self.causal.m_sr),
            self.causal.uncontrollable
        );
        for (j, w) in self.causal.weights.iter().enumerate() {
            self.row.insert(format!("causal_weight_{j}"), *w as f64);
        }
        self.row.insert("uncontrollable_dims".into(), self.causal.uncontrollable.len() as f64);
        let discovery = Discovery { env_steps: self.env_steps, found: self.causal.clone() };
        causal_log::append(&run.path, discovery, &self.spec)
    }

    /// The updates due: `train.updates` every `train.update_every` env steps.
    fn update(&mut self) -> Result<()> {
        let t = &self.cfg.train;
        while self.env_steps >= self.due.update && self.replay.len() >= t.batch {
            self.due.update += t.update_every as u64;
            for _ in 0..t.updates {
                let batch = self.replay.sample(t.batch, &mut self.replay_rng, self.sac.device())?;
                for (k, v) in self.sac.update(&batch, &self.causal, &mut self.noise)? {
                    *self.sums.entry(k.clone()).or_default() += v as f64;
                    *self.counts.entry(k).or_default() += 1.0;
                }
            }
        }
        Ok(())
    }

    /// The metrics row: update metrics as means since the last row, returns, counters.
    fn log(&mut self, run: &mut RunDir) -> Result<()> {
        let counts = std::mem::take(&mut self.counts);
        for (k, v) in std::mem::take(&mut self.sums) {
            let n = counts[&k];
            self.row.insert(k, v / n);
        }
        if let Some(mean) = self.open.take_mean_return() {
            self.row.insert("return".into(), mean);
        }
        let steps = self.env_steps;
        self.row.insert("env_steps".into(), steps as f64);
        self.row.insert("updates".into(), self.sac.updates as f64);
        self.row.insert("env_faults".into(), self.faults.0 as f64);
        self.row.insert("wall_s".into(), self.start.0.elapsed().as_secs_f64());
        self.time.log_into(&mut self.row);
        let get = |k: &str| self.row.get(k).map(|v| format!("{v:.1}")).unwrap_or_else(|| "-".into());
        let success = self.row.get("eval_success").map(|s| format!(" | eval success {s:.2}")).unwrap_or_default();
        let rate = (steps - self.start.1) as f64 / self.start.0.elapsed().as_secs_f64();
        println!(
            "env steps {steps:>8}/{} | updates {:>7} | return {} | eval {}{success} | {rate:.0} steps/s",
            self.cfg.train.env_steps,
            self.sac.updates,
            get("return"),
            get("eval_return")
        );
        run.log(std::mem::take(&mut self.row))?;
        Ok(())
    }

    /// Everything due after a step: discovery, updates, evaluation, the row, a checkpoint.
    fn after_step(&mut self, run: &mut RunDir) -> Result<()> {
        let (cfg, (s_dim, a_dim)) = (self.cfg, dims(&self.spec)?);
        if self.sac.cip.is_some() && self.env_steps >= self.due.causal && self.local.len() > s_dim + a_dim + 1 {
            self.due.causal += cfg.causal.interval as u64;
            let started = Instant::now();
            self.discover(run)?;
            self.time.add(Phase::CausalDiscovery, started);
        }
        let started = Instant::now();
        self.update()?;
        self.time.add(Phase::ActorCritic, started);
        // The run's last step is evaluated too, into the same row.
        let eval_due = self.env_steps >= self.due.eval;
        if eval_due {
            self.due.eval += cfg.eval.every.max(1) as u64;
        }
        let evaluated = eval_due || self.env_steps >= cfg.train.env_steps as u64;
        if evaluated {
            let started = Instant::now();
            let e =
                evaluate(&mut self.eval_env, &Policy::Sac(&self.sac), cfg.eval.episodes, self.seeds.eval_env, false)?;
            e.log_into(&mut self.row, "eval");
            self.last_eval = Some((self.env_steps, e.summary()));
            self.time.add(Phase::Eval, started);
        }
        // Every evaluation gets its row, between the train.log_every ones too.
        let log_due = self.env_steps >= self.due.log;
        if log_due {
            self.due.log += cfg.train.log_every as u64;
        }
        if log_due || evaluated {
            self.log(run)?;
        }
        if self.env_steps >= self.due.checkpoint {
            self.due.checkpoint += cfg.train.checkpoint_every as u64;
            self.checkpoint(run)?;
        }
        Ok(())
    }

    /// Everything that shapes the rest of the run, in `checkpoints/step_<n>/`: the agent
    /// (weights, targets, Adam moments, alpha), the causal buffer and structure, the
    /// schedules and the partial metrics row, every RNG, each copy's open episode; and the
    /// replay beside it.
    fn checkpoint(&mut self, run: &RunDir) -> Result<()> {
        let started = Instant::now();
        let (step, cpu) = (self.env_steps, Device::Cpu);
        let mut files = self.sac.files()?;
        let width = self.local.front().map_or(0, Vec::len);
        if width > 0 {
            let rows: Vec<f32> = self.local.iter().flatten().copied().collect();
            files.push((
                "causal_buffer",
                HashMap::from([("rows".into(), Tensor::from_vec(rows, (self.local.len(), width), &cpu)?)]),
            ));
        }
        let mut episodes = HashMap::from([("obs".to_string(), self.obs.clone())]);
        for (i, actions) in self.open_actions.iter().enumerate().filter(|(_, a)| !a.is_empty()) {
            let flat: Vec<f32> = actions.iter().flatten().copied().collect();
            episodes.insert(format!("actions.{i}"), Tensor::from_vec(flat, (actions.len(), actions[0].len()), &cpu)?);
        }
        files.push(("episodes", episodes));
        let (mark, tail) = self.replay.save_blocks(&checkpoint::replay_dir(&run.path))?;
        files.push(("replay_tail", tail));
        let rngs = Rngs::of(&self.action_rng, &self.replay_rng, &self.noise.rng, None);
        let state = RunState::of(
            self.cfg,
            step,
            rngs,
            &self.time,
            SacState {
                updates: self.sac.updates,
                due: self.due,
                causal: self.causal.clone(),
                open: self.open.clone(),
                faults: self.faults,
                row: self.row.clone(),
                sums: self.sums.clone(),
                counts: self.counts.clone(),
                summed: None,
                last_eval: self.last_eval.clone(),
                replay: Some(mark),
            },
        );
        checkpoint::save(&run.path, step, &files, &state.to_json()?, self.cfg.train.keep_checkpoints)?;
        // Blocks that no kept checkpoint needs go, and so do replays in the older one-file form.
        let oldest = checkpoint::list(&run.path)?.first().map(|d| RunState::<SacState>::read(d)).transpose()?;
        let from = oldest.and_then(|s| s.mode.replay).map_or(0, |m| m.blocks().start);
        TransitionReplay::prune_blocks(&checkpoint::replay_dir(&run.path), from..mark.blocks().end)?;
        checkpoint::prune_replays(&run.path, step)?;
        self.time.add(Phase::Checkpoint, started);
        Ok(())
    }

    /// Continue from the latest checkpoint of `run` (the caller has set aside any that do not
    /// read): [`StateRun::checkpoint`] read back, and every env copy reset to its open
    /// episode's seed and replayed to the observation it had.
    fn restore(&mut self, run: &RunDir) -> Result<()> {
        let dir = checkpoint::latest(&run.path)?;
        let state = RunState::<SacState>::read(&dir)?;
        self.sac.restore(&|name| checkpoint::read(&dir, name), &dir)?;
        let m = state.mode;
        (self.env_steps, self.time) = (state.env_steps, state.time);
        (self.sac.updates, self.due, self.causal, self.open) = (m.updates, m.due, m.causal, m.open);
        self.faults = m.faults;
        (self.row, self.last_eval) = (m.row, m.last_eval);
        self.counts = match m.summed {
            Some(summed) if m.counts.is_empty() => m.sums.keys().map(|k| (k.clone(), summed)).collect(),
            _ => m.counts,
        };
        self.sums = m.sums;
        let r = &state.rngs;
        (self.action_rng, self.replay_rng, self.noise.rng) = (r.actions.rng()?, r.replay.rng()?, r.noise.rng()?);
        let (s_dim, a_dim) = dims(&self.spec)?;
        let blocks = checkpoint::replay_dir(&run.path);
        self.replay = match m.replay {
            Some(mark) => {
                let replay = TransitionReplay::load_blocks(
                    &blocks,
                    &checkpoint::read(&dir, "replay_tail")?,
                    mark,
                    s_dim,
                    a_dim,
                )?;
                // Blocks past this checkpoint were written by a run beyond it that is given up.
                TransitionReplay::prune_blocks(&blocks, 0..mark.blocks().end)?;
                replay
            }
            None => TransitionReplay::load(&checkpoint::replay_path(&run.path, self.env_steps), s_dim, a_dim)?,
        };
        if dir.join("causal_buffer.safetensors").exists() {
            let rows = checkpoint::read(&dir, "causal_buffer")?["rows"].to_vec2::<f32>()?;
            self.local = rows.into_iter().collect();
        }
        self.restore_envs(&checkpoint::read(&dir, "episodes")?)?;
        causal_log::truncate(&run.path, self.env_steps)?;
        println!("resumed from {} ({} env steps, {} updates)", dir.display(), self.env_steps, self.sac.updates);
        self.start = (Instant::now(), self.env_steps);
        Ok(())
    }

    /// Put every copy back mid-episode; its observation must equal the stored one.
    fn restore_envs(&mut self, episodes: &HashMap<String, Tensor>) -> Result<()> {
        let saved = episodes.get("obs").ok_or_else(|| Error::Msg("checkpoint: episodes has no obs".into()))?;
        for i in 0..self.cfg.env.num_envs {
            let actions = match episodes.get(&format!("actions.{i}")) {
                Some(t) => t.to_vec2::<f32>()?,
                None => Vec::new(),
            };
            let episode = self.open.episodes[i];
            let obs = self.env.restore(i, self.seeds.env + i as u64, episode, &actions)?;
            if obs.to_vec1::<f32>()? != saved.get(i)?.to_vec1::<f32>()? {
                return Err(Error::Msg(format!(
                    "resume: env copy {i} did not come back to the state it was at ({} actions into episode {episode}); the task is not deterministic given its seed, so this run cannot resume exactly",
                    actions.len(),
                )));
            }
            self.open_actions[i] = actions;
        }
        self.obs = saved.clone();
        Ok(())
    }

    fn run(mut self, run: &mut RunDir) -> Result<()> {
        let cfg = self.cfg;
        println!("run directory: {}", run.path.display());
        if cfg.eval.random_baseline && self.env_steps == 0 {
            let started = Instant::now();
            let random = evaluate(&mut self.eval_env, &Policy::Random, cfg.eval.episodes, self.seeds.eval_env, false)?;
            self.time.add(Phase::Eval, started);
            println!("random policy: {}", random.summary());
            random.log_into(&mut self.row, "random");
        }
        crate::train::signals::install();
        while self.env_steps < cfg.train.env_steps as u64 {
            if crate::train::signals::stop_requested() {
                self.checkpoint(run)?;
                println!("stopped by a signal at {} env steps; checkpoint written", self.env_steps);
                return Ok(());
            }
            let started = Instant::now();
            self.step()?;
            self.time.add(Phase::Env, started);
            self.after_step(run)?;
        }
        match self.last_eval.take() {
            Some((step, summary)) if step == self.env_steps => println!("final evaluation: {summary}"),
            _ => {
                let (policy, started) = (Policy::Sac(&self.sac), Instant::now());
                let e = evaluate(&mut self.eval_env, &policy, cfg.eval.episodes, self.seeds.eval_env, false)?;
                self.time.add(Phase::Eval, started);
                println!("final evaluation: {}", e.summary());
                let mut last = Row::from([("env_steps".to_string(), self.env_steps as f64)]);
                e.log_into(&mut last, "eval");
                run.log(last)?;
            }
        }
        self.checkpoint(run)?;
        let secs = self.start.0.elapsed().as_secs_f64();
        println!("done: {} env steps, {} updates in {secs:.0} s", self.env_steps, self.sac.updates);
        println!("{}", self.time.summary());
        Ok(())
    }
}

/// Whether the checkpoint in `dir` of the state run at `run` still has its replay.
pub fn has_replay(run: &Path, dir: &Path) -> bool {
    match RunState::<SacState>::read(dir) {
        Ok(RunState { mode: SacState { replay: Some(mark), .. }, .. }) => {
            TransitionReplay::has_blocks(&checkpoint::replay_dir(run), mark)
        }
        Ok(state) => checkpoint::replay_path(run, state.env_steps).exists(),
        Err(_) => false,
    }
}

/// `cip train` for `sac` and `cip_sac`: a new run in `run`, or (`resume`) the continuation
/// of the one there, which logs the rows an uninterrupted run would.
pub fn train(cfg: &Config, run: &mut RunDir, resume: bool) -> Result<()> {
    let mut state_run = StateRun::new(cfg)?;
    if resume {
        state_run.restore(run)?;
    }
    state_run.run(run)
}
