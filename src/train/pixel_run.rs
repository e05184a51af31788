//! `cip train` in pixel mode: prefill with random actions, then collect
//! with the exploring actor through the vector env, run bursts of world-model and
//! actor-critic updates at the configured ratio, evaluate on env copies of their own, and
//! write checkpoints. `agent = "world_model"` collects with random actions throughout and
//! trains the world model alone (the data of the identifiability probe).

use std::time::Instant;

use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::agent::actor_critic::ActorCritic;
use crate::agent::online::OnlineFilter;
use crate::config::Config;
use crate::env::python::PyVecEnv;
use crate::env::{random_actions, EnvSpec, VecEnv};
use crate::error::{Error, Result};
use crate::nn::noise::Noise;
use crate::nn::store::{restore, weights};
use crate::train::checkpoint;
use crate::train::collect::{Collector, CollectorState};
use crate::train::evaluate::{evaluate, Policy};
use crate::train::replay::SequenceReplay;
use crate::train::row::Row;
use crate::train::run_dir::RunDir;
use crate::train::run_state::{Rngs, RunState};
use crate::train::seeds::Seeds;
use crate::train::signals;
use crate::train::timing::{Phase, Timings};
use crate::world_model::learner::WorldModelLearner;

/// The networks of a pixel run: the world model, and the actor-critic unless the run
/// trains the world model alone.
pub struct PixelLearner {
    pub wm: WorldModelLearner,
    pub ac: Option<ActorCritic>,
}

impl PixelLearner {
    pub fn new(cfg: &Config, spec: &EnvSpec, seed: u64, device: &Device) -> Result<Self> {
        let wm = WorldModelLearner::new(&cfg.world_model, spec.action.dim(), spec.action.is_discrete(), seed, device)?;
        let ac = match cfg.agent.pixel() {
            Some(agent) => {
                Some(ActorCritic::new(agent, &cfg.actor_critic, &cfg.cip, &wm.model.rssm, &spec.action, seed, device)?)
            }
            None => None,
        };
        Ok(PixelLearner { wm, ac })
    }

    /// Every weight and optimiser file of a checkpoint, by name.
    fn files(&self) -> Result<Vec<(&'static str, std::collections::HashMap<String, Tensor>)>> {
        let wm = &self.wm;
        let mut files = vec![
            ("world_model", weights(&wm.params)),
            ("estimators", weights(&wm.estimator_params)),
            ("world_model_adam", wm.opt.state()?),
            ("estimators_adam", wm.estimator_opt.state()?),
        ];
        if let Some(ac) = &self.ac {
            files.extend([
                ("actor", weights(&ac.actor_params)),
                ("value", weights(&ac.value.params)),
                ("value_target", weights(&ac.value.target_params)),
                ("actor_adam", ac.actor_opt.state()?),
                ("value_adam", ac.value_opt.state()?),
            ]);
            if let Some(opt) = &ac.inverse_opt {
                files.extend([("inverse", weights(&ac.inverse_params)), ("inverse_adam", opt.state()?)]);
            }
        }
        Ok(files)
    }

    /// Load what only training needs from checkpoint `dir` (after
    /// [`PixelLearner::restore_weights`]): the MI estimators and every optimiser's moments.
    fn restore_training_state(&mut self, dir: &std::path::Path) -> Result<()> {
        restore(&self.wm.estimator_params, &checkpoint::read(dir, "estimators")?, dir)?;
        self.wm.opt.load_state(&checkpoint::read(dir, "world_model_adam")?)?;
        self.wm.estimator_opt.load_state(&checkpoint::read(dir, "estimators_adam")?)?;
        if let Some(ac) = self.ac.as_mut() {
            ac.actor_opt.load_state(&checkpoint::read(dir, "actor_adam")?)?;
            ac.value_opt.load_state(&checkpoint::read(dir, "value_adam")?)?;
            if let Some(opt) = ac.inverse_opt.as_mut() {
                opt.load_state(&checkpoint::read(dir, "inverse_adam")?)?;
            }
        }
        Ok(())
    }

    /// Load the weights that acting, evaluating and probing use from checkpoint `dir`.
    pub fn restore_weights(&self, dir: &std::path::Path) -> Result<()> {
        let mut pairs = vec![("world_model", &self.wm.params)];
        if let Some(ac) = &self.ac {
            pairs.extend([
                ("actor", &ac.actor_params),
                ("value", &ac.value.params),
                ("value_target", &ac.value.target_params),
            ]);
            if ac.inverse_opt.is_some() {
                pairs.push(("inverse", &ac.inverse_params));
            }
        }
        for (name, params) in pairs {
            restore(params, &checkpoint::read(dir, name)?, dir)?;
        }
        Ok(())
    }
}

/// Mean of each metric over a burst of updates.
fn accumulate(sums: &mut Row, metrics: impl IntoIterator<Item = (String, f32)>, n: usize) {
    for (k, v) in metrics {
        *sums.entry(k).or_default() += v as f64 / n as f64;
    }
}

/// Where the loop's schedules stand.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
struct Counters {
    updates: u64,
    next_update: u64,
    next_checkpoint: u64,
    next_eval: u64,
}

/// The pixel mode's part of a checkpoint's state ([`RunState`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct PixelState {
    counters: Counters,
    actor_critic_updates: u64,
    non_finite: usize,
    collector: CollectorState,
    /// The episode files of `checkpoints/replay/` this checkpoint's replay reads; checkpoints
    /// from before them have none, and their replay in one file beside them.
    #[serde(default)]
    replay_files: Option<Vec<u64>>,
}

/// The episode files that the kept checkpoints of `run` read.
fn kept_replay_files(run: &std::path::Path) -> Result<std::collections::BTreeSet<u64>> {
    let mut keep = std::collections::BTreeSet::new();
    for dir in checkpoint::list(run)? {
        keep.extend(RunState::<PixelState>::read(&dir)?.mode.replay_files.unwrap_or_default());
    }
    Ok(keep)
}

/// Where a run starts: its replay, collector, schedules, random streams (actions, replay
/// sampling, update noise, acting noise) and time split, fresh or from its latest checkpoint.
struct Start {
    replay: SequenceReplay,
    collector: Collector,
    counters: Counters,
    rngs: [ChaCha8Rng; 4],
    time: Timings,
}

impl Start {
    fn fresh(cfg: &Config, spec: &EnvSpec, env: PyVecEnv, seeds: &Seeds) -> Result<Self> {
        let t = &cfg.train;
        let mut replay = SequenceReplay::new(&spec.obs_shape, spec.action.dim(), t.replay_capacity);
        let collector = Collector::new(env, seeds.env, &mut replay, t.max_env_faults)?;
        let next_eval = if cfg.eval.every == 0 { u64::MAX } else { cfg.eval.every as u64 };
        let counters = Counters {
            updates: 0,
            next_update: t.prefill as u64,
            next_checkpoint: t.checkpoint_every as u64,
            next_eval,
        };
        let rngs = [seeds.actions, seeds.replay, seeds.noise, seeds.actions ^ 0x5a].map(ChaCha8Rng::seed_from_u64);
        Ok(Start { replay, collector, counters, rngs, time: Timings::default() })
    }

    /// The latest checkpoint of `run`, with the learner's weights, optimisers and the
    /// online filter restored from it.
    fn resumed(
        run: &RunDir,
        cfg: &Config,
        spec: &EnvSpec,
        env: PyVecEnv,
        learner: &mut PixelLearner,
        filter: Option<&mut OnlineFilter>,
    ) -> Result<Self> {
        let (dir, seeds) = (checkpoint::latest(&run.path)?, Seeds::new(cfg.seed));
        let state = RunState::<PixelState>::read(&dir)?;
        learner.restore_weights(&dir)?;
        learner.restore_training_state(&dir)?;
        let PixelState { counters, actor_critic_updates, non_finite, collector, replay_files } = state.mode;
        if let Some(ac) = learner.ac.as_mut() {
            ac.updates = actor_critic_updates;
        }
        learner.wm.non_finite = non_finite;
        if let Some(f) = filter {
            f.load(&checkpoint::read(&dir, "filter")?)?;
        }
        let replay = match replay_files {
            Some(_) => {
                let part = checkpoint::read(&dir, "replay_part")?;
                let replay = SequenceReplay::load_parts(
                    &checkpoint::replay_dir(&run.path),
                    &part,
                    &spec.obs_shape,
                    spec.action.dim(),
                )?;
                SequenceReplay::prune_files(&checkpoint::replay_dir(&run.path), &kept_replay_files(&run.path)?)?;
                replay
            }
            None => SequenceReplay::load(
                &checkpoint::replay_path(&run.path, state.env_steps),
                &spec.obs_shape,
                spec.action.dim(),
            )?,
        };
        let collector = Collector::resume(env, seeds.env, collector, &replay, cfg.train.max_env_faults)?;
        let r = &state.rngs;
        let act_noise = r.act_noise.as_ref().ok_or_else(|| {
            Error::Msg(format!("{}: state.json has no rngs.act_noise; it is not a pixel run's", dir.display()))
        })?;
        println!("resumed from {} ({} env steps, {} updates)", dir.display(), collector.env_steps, counters.updates);
        Ok(Start {
            replay,
            collector,
            counters,
            rngs: [r.actions.rng()?, r.replay.rng()?, r.noise.rng()?, act_noise.rng()?],
            time: state.time,
        })
    }
}

/// A pixel run in progress: everything a checkpoint must hold to continue it exactly.
pub struct PixelRun<'a> {
    cfg: &'a Config,
    seeds: Seeds,
    learner: PixelLearner,
    replay: SequenceReplay,
    collector: Collector,
    filter: Option<OnlineFilter>,
    eval_env: Option<PyVecEnv>,
    action_rng: ChaCha8Rng,
    replay_rng: ChaCha8Rng,
    noise: Noise,
    act_noise: Noise,
    /// Where the networks run (`train.device`).
    device: Device,
    counters: Counters,
    /// Where the run's wall time has gone, earlier processes included.
    time: Timings,
    start: Instant,
    /// When the last metrics row was written, and the env steps then.
    last_row: (Instant, u64),
}

impl<'a> PixelRun<'a> {
    /// A fresh run, or (`resume`) the one whose latest checkpoint is in `run`.
    pub fn new(cfg: &'a Config, run: &RunDir, resume: bool) -> Result<Self> {
        let seeds = Seeds::new(cfg.seed);
        let env = PyVecEnv::new(&cfg.env.task, cfg.env.num_envs, &cfg.env_options()?)?;
        let spec = env.spec().clone();
        if !spec.is_pixels() {
            return Err(Error::config(
                "env.task",
                format!("{} has state observations; the pixel agents and the world model need pixels", spec.task),
            ));
        }
        let (n, device) = (cfg.env.num_envs, cfg.train.device.open()?);
        let mut learner = PixelLearner::new(cfg, &spec, seeds.init, &device)?;
        let eval_env = match learner.ac {
            Some(_) => Some(PyVecEnv::new(&cfg.env.task, cfg.eval.episodes.min(n), &cfg.env_options()?)?),
            None => None,
        };
        let mut filter = learner.ac.as_ref().map(|_| OnlineFilter::new(&learner.wm.model, n, &device)).transpose()?;
        let start = if resume {
            Start::resumed(run, cfg, &spec, env, &mut learner, filter.as_mut())?
        } else {
            Start::fresh(cfg, &spec, env, &seeds)?
        };
        let Start { replay, collector, counters, rngs: [action_rng, replay_rng, noise, act_noise], time } = start;
        let collector_steps = collector.env_steps;
        Ok(PixelRun {
            cfg,
            learner,
            replay,
            collector,
            filter,
            eval_env,
            action_rng,
            replay_rng,
            noise: Noise { rng: noise },
            act_noise: Noise { rng: act_noise },
            counters,
            seeds,
            device,
            time,
            start: Instant::now(),
            last_row: (Instant::now(), collector_steps),
        })
    }

    /// Weights, optimisers, the filter, counters, RNGs and the collector's state in
    /// `checkpoints/step_<n>/`, with the replay's part (the episodes held, the open ones);
    /// the episodes that ended since the last checkpoint go into `checkpoints/replay/`.
    fn checkpoint(&mut self, run: &RunDir) -> Result<()> {
        let started = Instant::now();
        self.write_checkpoint(run)?;
        self.time.add(Phase::Checkpoint, started);
        Ok(())
    }

    fn write_checkpoint(&mut self, run: &RunDir) -> Result<()> {
        let step = self.collector.env_steps;
        let mut files = self.learner.files()?;
        if let Some(f) = &self.filter {
            files.push(("filter", f.tensors()));
        }
        let part = self.replay.save_parts(&checkpoint::replay_dir(&run.path))?;
        let replay_files = Some(SequenceReplay::part_files(&part)?.into_iter().collect());
        files.push(("replay_part", part));
        let rngs = Rngs::of(&self.action_rng, &self.replay_rng, &self.noise.rng, Some(&self.act_noise.rng));
        let state = RunState::of(
            self.cfg,
            step,
            rngs,
            &self.time,
            PixelState {
                counters: self.counters,
                actor_critic_updates: self.learner.ac.as_ref().map_or(0, |ac| ac.updates),
                non_finite: self.learner.wm.non_finite,
                collector: self.collector.state(),
                replay_files,
            },
        )
        .to_json()?;
        checkpoint::save(&run.path, step, &files, &state, self.cfg.train.keep_checkpoints)?;
        SequenceReplay::prune_files(&checkpoint::replay_dir(&run.path), &kept_replay_files(&run.path)?)?;
        checkpoint::prune_replays(&run.path, step)
    }

    /// The actions for the current frames: random during prefill (and for the world model
    /// alone), else the exploring actor on the filtered state.
    fn act(&mut self) -> Result<Tensor> {
        let spec = self.collector.env.spec();
        let n = self.cfg.env.num_envs;
        let prefill = self.collector.env_steps < self.cfg.train.prefill as u64;
        let (Some(ac), Some(f)) = (self.learner.ac.as_ref(), self.filter.as_mut()) else {
            return random_actions(&spec.action, n, &mut self.action_rng);
        };
        let wm = &self.learner.wm.model;
        let state = f.observe(wm, &self.collector.obs, &self.collector.first, true, &mut self.act_noise)?;
        let a = if prefill {
            random_actions(&spec.action, n, &mut self.action_rng)?
        } else {
            ac.act(&wm.rssm, state, Some((self.cfg.actor_critic.explore, &mut self.act_noise)))?
        };
        f.record_action(&a)?;
        Ok(a)
    }

    fn update_due(&self) -> bool {
        self.collector.env_steps >= self.counters.next_update && self.replay.windows(self.cfg.train.length) > 0
    }

    fn owes_pretraining(&self) -> bool {
        self.update_due() && self.counters.updates < self.cfg.train.pretrain as u64
    }

    /// `train.pretrain` updates of the world model alone, before the first burst.
    fn pretrain(&mut self) -> Result<String> {
        let (t, started, first) = (&self.cfg.train, Instant::now(), self.counters.updates);
        // Counted in `updates`, and it yields to a stop request: a run stopped part-way
        // checkpoints and, resumed, pretrains the rest.
        while self.counters.updates < t.pretrain as u64 && !signals::stop_requested() {
            let batch = self.replay.sample(t.batch, t.length, &mut self.replay_rng, &self.device)?;
            self.learner.wm.step(&batch, &mut self.noise)?;
            self.counters.updates += 1;
        }
        self.time.add(Phase::WorldModel, started);
        Ok(format!(
            "pretrained the world model: {} updates in {:.0} s",
            self.counters.updates - first,
            started.elapsed().as_secs_f64()
        ))
    }

    /// One burst of updates, with the evaluation when it is due: the metrics row.
    fn burst(&mut self) -> Result<Row> {
        let (t, mut row) = (&self.cfg.train, Row::new());
        let started = Instant::now();
        for _ in 0..t.updates {
            let wm_started = Instant::now();
            let batch = self.replay.sample(t.batch, t.length, &mut self.replay_rng, &self.device)?;
            let (metrics, rollout) = self.learner.wm.step(&batch, &mut self.noise)?;
            accumulate(&mut row, metrics, t.updates);
            self.time.add(Phase::WorldModel, wm_started);
            if let Some(ac) = self.learner.ac.as_mut() {
                let ac_started = Instant::now();
                let metrics = ac.update(&self.learner.wm.model, &rollout, &batch.prev_actions, &mut self.noise)?;
                accumulate(&mut row, metrics, t.updates);
                self.time.add(Phase::ActorCritic, ac_started);
            }
            self.counters.updates += 1;
        }
        let updates_per_s = t.updates as f64 / started.elapsed().as_secs_f64();
        if let Some(mean) = self.collector.take_mean_return() {
            row.insert("return".into(), mean);
        }
        let steps = self.collector.env_steps;
        if let (Some(env), Some(ac), true) =
            (self.eval_env.as_mut(), self.learner.ac.as_ref(), steps >= self.counters.next_eval)
        {
            self.counters.next_eval += self.cfg.eval.every as u64;
            let eval_started = Instant::now();
            evaluate(
                env,
                &Policy::Agent { wm: &self.learner.wm.model, ac },
                self.cfg.eval.episodes,
                self.seeds.eval_env,
                false,
            )?
            .log_into(&mut row, "eval");
            self.time.add(Phase::Eval, eval_started);
        }
        row.insert("env_steps".into(), steps as f64);
        row.insert("env_faults".into(), self.collector.faults.0 as f64);
        row.insert("updates".into(), self.counters.updates as f64);
        row.insert("updates_per_s".into(), updates_per_s);
        // Env steps per second of wall time since the last row, collection and updates both.
        let (since, from) = std::mem::replace(&mut self.last_row, (Instant::now(), steps));
        row.insert("env_steps_per_s".into(), (steps - from) as f64 / since.elapsed().as_secs_f64());
        row.insert("wall_s".into(), self.start.elapsed().as_secs_f64());
        self.time.log_into(&mut row);
        Ok(row)
    }

    /// The final evaluation, logged, with the first episode as a GIF in `videos/` and as a
    /// still in the log. Nothing for the world model alone.
    fn final_evaluation(&mut self, run: &mut RunDir) -> Result<()> {
        let (Some(env), Some(ac)) = (self.eval_env.as_mut(), self.learner.ac.as_ref()) else { return Ok(()) };
        let (wm, steps, started) = (&self.learner.wm.model, self.collector.env_steps, Instant::now());
        let e = evaluate(env, &Policy::Agent { wm, ac }, self.cfg.eval.episodes, self.seeds.eval_env, true)?;
        self.time.add(Phase::Eval, started);
        println!("final evaluation: {}", e.summary());
        let mut row = Row::from([
            ("env_steps".to_string(), steps as f64),
            ("wall_s".to_string(), self.start.elapsed().as_secs_f64()),
        ]);
        e.log_into(&mut row, "eval");
        run.log(row)?;
        if let Some(rec) = &e.recording {
            let dir = run.path.join("videos");
            std::fs::create_dir_all(&dir).map_err(|err| Error::io(&dir, err))?;
            rec.write_gif(Some(wm), &dir.join(format!("eval_{steps:010}.gif")))?;
            run.log_image("eval_episode", steps, &rec.strip(Some(wm))?)?;
        }
        Ok(())
    }

    /// Collect, update, evaluate and checkpoint until `train.env_steps`; then the final
    /// evaluation (with a GIF in `videos/`) and checkpoint.
    pub fn run(mut self, run: &mut RunDir) -> Result<()> {
        let cfg = self.cfg;
        let t = &cfg.train;
        println!("run directory: {}", run.path.display());
        if let (Some(env), true, 0) = (self.eval_env.as_mut(), cfg.eval.random_baseline, self.collector.env_steps) {
            let started = Instant::now();
            let random = evaluate(env, &Policy::Random, cfg.eval.episodes, self.seeds.eval_env, false)?;
            self.time.add(Phase::Eval, started);
            println!("random policy: {}", random.summary());
            let mut row = Row::from([("env_steps".to_string(), 0.0)]);
            random.log_into(&mut row, "random");
            run.log(row)?;
        }
        let bar = progress_bar(t.env_steps as u64);
        bar.set_position(self.collector.env_steps);
        signals::install();
        while self.collector.env_steps < t.env_steps as u64 {
            if signals::stop_requested() {
                bar.finish_and_clear();
                self.checkpoint(run)?;
                println!(
                    "stopped by a signal at {} env steps; checkpoint written (continue with --resume)",
                    self.collector.env_steps
                );
                return Ok(());
            }
            // Only a run stopped while it pretrained owes updates before its next env step.
            if !self.owes_pretraining() {
                let started = Instant::now();
                let actions = self.act()?;
                self.collector.step(&actions, &mut self.replay)?;
                self.time.add(Phase::Env, started);
                bar.set_position(self.collector.env_steps);
            }
            if self.update_due() {
                if self.owes_pretraining() {
                    say(
                        &bar,
                        format!("pretraining the world model: {} updates", t.pretrain as u64 - self.counters.updates),
                    );
                    say(&bar, self.pretrain()?);
                    if signals::stop_requested() {
                        continue;
                    }
                }
                self.counters.next_update = self.collector.env_steps + t.update_every as u64;
                let done = self.burst()?;
                say(&bar, row_line(&done, t.env_steps));
                bar.set_message(bar_message(&done));
                run.log(done)?;
            }
            if self.collector.env_steps >= self.counters.next_checkpoint {
                self.counters.next_checkpoint += t.checkpoint_every as u64;
                self.checkpoint(run)?;
            }
        }
        bar.finish_and_clear();
        let steps = self.collector.env_steps;
        self.final_evaluation(run)?;
        self.checkpoint(run)?;
        println!(
            "done: {steps} env steps, {} updates in {:.0} s",
            self.counters.updates,
            self.start.elapsed().as_secs_f64()
        );
        println!("{}", self.time.summary());
        Ok(())
    }
}

/// Whether the checkpoint in `dir` of the pixel run at `run` still has its replay.
pub fn has_replay(run: &std::path::Path, dir: &std::path::Path) -> bool {
    match RunState::<PixelState>::read(dir) {
        Ok(RunState { mode: PixelState { replay_files: Some(files), .. }, .. }) => {
            SequenceReplay::has_files(&checkpoint::replay_dir(run), &files)
        }
        Ok(state) => checkpoint::replay_path(run, state.env_steps).exists(),
        Err(_) => false,
    }
}

/// `cip train`: a new run in `run`, or (`resume`) the continuation of the one there.
pub fn train(cfg: &Config, run: &mut RunDir, resume: bool) -> Result<()> {
    PixelRun::new(cfg, run, resume)?.run(run)
}

/// The progress bar of a run (drawn on stderr when it is a terminal, hidden otherwise).
fn progress_bar(total: u64) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(total);
    let style =
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} env steps | {per_sec} | {msg} | ETA {eta}")
            .expect("a valid template");
    bar.set_style(style);
    bar
}

/// A line above the bar, or on stdout when the bar is hidden (not a terminal).
fn say(bar: &indicatif::ProgressBar, line: String) {
    if bar.is_hidden() {
        println!("{line}");
    } else {
        bar.println(line);
    }
}

/// Updates per second, the latest return and evaluation, for the progress bar.
fn bar_message(row: &Row) -> String {
    let mut msg = format!("{:.2} upd/s", row.get("updates_per_s").copied().unwrap_or(0.0));
    for (key, label) in [("return", "return"), ("eval_return", "eval")] {
        if let Some(v) = row.get(key) {
            msg += &format!(" | {label} {v:.1}");
        }
    }
    msg
}

fn row_line(row: &Row, total: usize) -> String {
    let get = |k: &str| row.get(k).copied();
    let mut line = format!(
        "env steps {:>8}/{total} | updates {:>6} | {:.0} env steps/s | {:.2} upd/s | recon {:.1} kl_ar {:.2}",
        get("env_steps").unwrap_or(0.0),
        get("updates").unwrap_or(0.0),
        get("env_steps_per_s").unwrap_or(0.0),
        get("updates_per_s").unwrap_or(0.0),
        get("recon").unwrap_or(0.0),
        get("kl_ar").unwrap_or(0.0)
    );
    for (key, label) in [("imag_return", "imag"), ("return", "return"), ("eval_return", "eval")] {
        if let Some(v) = get(key) {
            line += &format!(" | {label} {v:.1}");
        }
    }
    line
}
