//! `cip train` in pixel mode (DESIGN 3.5, 5.1): prefill with random actions, then collect
//! with the exploring actor through the vector env, run bursts of world-model and
//! actor-critic updates at the configured ratio, evaluate on env copies of their own, and
//! write checkpoints. `agent = "world_model"` collects with random actions throughout and
//! trains the world model alone (the data of the identifiability probe, DESIGN 3.6).

use std::time::Instant;

use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::json;

use crate::agent::actor_critic::{ActorCritic, PixelAgent};
use crate::agent::online::OnlineFilter;
use crate::config::Config;
use crate::env::python::PyVecEnv;
use crate::env::{random_action, EnvSpec, VecEnv};
use crate::error::{Error, Result};
use crate::train::checkpoint::{self, weights};
use crate::train::collect::Collector;
use crate::train::evaluate::{evaluate, Evaluation, Policy};
use crate::train::noise::Noise;
use crate::train::replay::SequenceReplay;
use crate::train::run_dir::{Row, RunDir};
use crate::world_model::learner::WorldModelLearner;

/// Seeds of the run's independent random streams, derived from `seed`.
pub struct Seeds {
    pub init: u64,
    pub env: u64,
    pub eval_env: u64,
    pub actions: u64,
    pub replay: u64,
    pub noise: u64,
}

impl Seeds {
    pub fn new(seed: u64) -> Self {
        Seeds { init: seed, env: seed.wrapping_mul(1000), eval_env: seed.wrapping_mul(1000) + 500_000, actions: seed ^ 0xac71, replay: seed ^ 0x5e9, noise: seed ^ 0x701 }
    }
}

/// The networks of a pixel run: the world model, and the actor-critic unless the run
/// trains the world model alone.
pub struct PixelLearner {
    pub wm: WorldModelLearner,
    pub ac: Option<ActorCritic>,
}

impl PixelLearner {
    pub fn new(cfg: &Config, spec: &EnvSpec, seed: u64, device: &Device) -> Result<Self> {
        let wm = WorldModelLearner::new(&cfg.world_model, spec.action.dim(), spec.action.is_discrete(), seed, device)?;
        let ac = match PixelAgent::parse(&cfg.agent) {
            Some(agent) => Some(ActorCritic::new(agent, &cfg.actor_critic, &cfg.cip, &wm.model.rssm, &spec.action, seed, device)?),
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

    /// Load the weights of checkpoint `dir` (not the optimiser state).
    pub fn restore_weights(&self, dir: &std::path::Path) -> Result<()> {
        let mut pairs = vec![("world_model", &self.wm.params)];
        if let Some(ac) = &self.ac {
            pairs.extend([("actor", &ac.actor_params), ("value", &ac.value.params), ("value_target", &ac.value.target_params)]);
            if ac.inverse_opt.is_some() {
                pairs.push(("inverse", &ac.inverse_params));
            }
        }
        for (name, params) in pairs {
            checkpoint::restore(params, &checkpoint::read(dir, name)?, dir)?;
        }
        Ok(())
    }

    fn save(&self, run: &RunDir, cfg: &Config, env_steps: u64, updates: u64) -> Result<()> {
        let state = json!({"env_steps": env_steps, "updates": updates, "name": cfg.name, "agent": cfg.agent});
        checkpoint::save(&run.path, env_steps, &self.files()?, &state, cfg.train.keep_checkpoints)?;
        Ok(())
    }
}

/// Mean of each metric over a burst of updates.
fn accumulate(sums: &mut Row, metrics: impl IntoIterator<Item = (String, f32)>, n: usize) {
    for (k, v) in metrics {
        *sums.entry(k).or_default() += v as f64 / n as f64;
    }
}

fn log_eval(row: &mut Row, prefix: &str, e: &Evaluation) {
    let (mean, std) = e.mean_std();
    row.insert(format!("{prefix}_return"), mean);
    row.insert(format!("{prefix}_return_std"), std);
}

pub fn train(cfg: &Config, run: &mut RunDir) -> Result<()> {
    let seeds = Seeds::new(cfg.seed);
    let env = PyVecEnv::new(&cfg.env.task, cfg.env.num_envs, &cfg.env_options()?)?;
    let spec = env.spec().clone();
    if !spec.is_pixels() {
        return Err(Error::config("env.task", format!("{} has state observations; the pixel agents and the world model need pixels", spec.task)));
    }
    let (n, action_dim) = (cfg.env.num_envs, spec.action.dim());
    let device = Device::Cpu;
    let mut learner = PixelLearner::new(cfg, &spec, seeds.init, &device)?;
    let mut eval_env = match learner.ac {
        Some(_) => Some(PyVecEnv::new(&cfg.env.task, cfg.eval.episodes.min(n), &cfg.env_options()?)?),
        None => None,
    };
    let mut replay = SequenceReplay::new(&spec.obs_shape, action_dim, cfg.train.replay_capacity);
    let mut collector = Collector::new(env, seeds.env, &mut replay)?;
    let mut filter = learner.ac.as_ref().map(|_| OnlineFilter::new(&learner.wm.model, n, &device)).transpose()?;
    let (mut action_rng, mut replay_rng) = (ChaCha8Rng::seed_from_u64(seeds.actions), ChaCha8Rng::seed_from_u64(seeds.replay));
    let mut noise = Noise::new(seeds.noise);
    let mut act_noise = Noise::new(seeds.actions ^ 0x5a);
    let t = &cfg.train;
    let eval_every = if cfg.eval.every == 0 { u64::MAX } else { cfg.eval.every as u64 };
    let (mut updates, mut next_update, mut next_checkpoint, mut next_eval) = (0u64, t.prefill as u64, t.checkpoint_every as u64, eval_every);
    let start = Instant::now();
    println!("run directory: {}", run.path.display());
    let mut first_row = Row::new();
    if let (Some(env), true) = (eval_env.as_mut(), cfg.eval.random_baseline) {
        let random = evaluate(env, &Policy::Random, cfg.eval.episodes, seeds.eval_env, false)?;
        let (mean, std) = random.mean_std();
        println!("random policy: return {mean:.1} ± {std:.1} over {} episodes", cfg.eval.episodes);
        log_eval(&mut first_row, "random", &random);
    }
    crate::train::signals::install();
    while collector.env_steps < t.env_steps as u64 {
        if crate::train::signals::stop_requested() {
            learner.save(run, cfg, collector.env_steps, updates)?;
            println!("stopped by a signal at {} env steps; checkpoint written", collector.env_steps);
            return Ok(());
        }
        let prefill = collector.env_steps < t.prefill as u64;
        let actions = match (learner.ac.as_ref(), filter.as_mut()) {
            (Some(ac), Some(f)) => {
                let wm = &learner.wm.model;
                let state = f.observe(wm, &collector.obs, &collector.first, true, &mut act_noise)?;
                let a = if prefill { None } else { Some(ac.act(&wm.rssm, state, Some((cfg.actor_critic.explore, &mut act_noise)))?) };
                let a = match a {
                    Some(a) => a,
                    None => random_actions(&spec, n, &mut action_rng)?,
                };
                f.record_action(&a);
                a
            }
            _ => random_actions(&spec, n, &mut action_rng)?,
        };
        collector.step(&actions, &mut replay)?;
        if collector.env_steps >= next_update && replay.windows(t.length) > 0 {
            next_update = collector.env_steps + t.update_every as u64;
            let burst = Instant::now();
            let mut row = std::mem::take(&mut first_row);
            for _ in 0..t.updates {
                let batch = replay.sample(t.batch, t.length, &mut replay_rng, &device)?;
                let (metrics, rollout) = learner.wm.step(&batch, &mut noise)?;
                accumulate(&mut row, metrics, t.updates);
                if let Some(ac) = learner.ac.as_mut() {
                    let m = ac.update(&learner.wm.model, &rollout, &batch.prev_actions, &mut noise)?;
                    accumulate(&mut row, m, t.updates);
                }
                updates += 1;
            }
            let returns = collector.take_returns();
            if !returns.is_empty() {
                row.insert("return".into(), returns.iter().sum::<f64>() / returns.len() as f64);
            }
            if let (Some(env), Some(ac), true) = (eval_env.as_mut(), learner.ac.as_ref(), collector.env_steps >= next_eval) {
                next_eval += eval_every;
                let e = evaluate(env, &Policy::Agent { wm: &learner.wm.model, ac }, cfg.eval.episodes, seeds.eval_env, false)?;
                log_eval(&mut row, "eval", &e);
            }
            row.insert("env_steps".into(), collector.env_steps as f64);
            row.insert("env_faults".into(), collector.faults as f64);
            row.insert("updates".into(), updates as f64);
            row.insert("updates_per_s".into(), t.updates as f64 / burst.elapsed().as_secs_f64());
            row.insert("env_steps_per_s".into(), collector.env_steps as f64 / start.elapsed().as_secs_f64());
            row.insert("wall_s".into(), start.elapsed().as_secs_f64());
            print_row(&row, t.env_steps);
            run.log(row)?;
        }
        if collector.env_steps >= next_checkpoint {
            next_checkpoint += t.checkpoint_every as u64;
            learner.save(run, cfg, collector.env_steps, updates)?;
        }
    }
    if let (Some(env), Some(ac)) = (eval_env.as_mut(), learner.ac.as_ref()) {
        let e = evaluate(env, &Policy::Agent { wm: &learner.wm.model, ac }, cfg.eval.episodes, seeds.eval_env, true)?;
        let (mean, std) = e.mean_std();
        println!("final evaluation: return {mean:.1} ± {std:.1} over {} episodes", cfg.eval.episodes);
        let mut row = Row::from([("env_steps".to_string(), collector.env_steps as f64), ("wall_s".to_string(), start.elapsed().as_secs_f64())]);
        log_eval(&mut row, "eval", &e);
        run.log(row)?;
        if let Some(rec) = &e.recording {
            let dir = run.path.join("videos");
            std::fs::create_dir_all(&dir).map_err(|err| Error::io(&dir, err))?;
            rec.write_gif(Some(&learner.wm.model), &dir.join(format!("eval_{:010}.gif", collector.env_steps)))?;
        }
    }
    learner.save(run, cfg, collector.env_steps, updates)?;
    println!("done: {} env steps, {updates} updates in {:.0} s", collector.env_steps, start.elapsed().as_secs_f64());
    Ok(())
}

fn random_actions(spec: &EnvSpec, n: usize, rng: &mut ChaCha8Rng) -> Result<Tensor> {
    let rows: Vec<f32> = (0..n).flat_map(|_| random_action(&spec.action, rng)).collect();
    Ok(Tensor::from_vec(rows, (n, spec.action.dim()), &Device::Cpu)?)
}

fn print_row(row: &Row, total: usize) {
    let get = |k: &str| row.get(k).copied();
    let mut line = format!("env steps {:>8}/{total} | updates {:>6} | {:.2} upd/s | recon {:.1} kl_ar {:.2}", get("env_steps").unwrap_or(0.0), get("updates").unwrap_or(0.0), get("updates_per_s").unwrap_or(0.0), get("recon").unwrap_or(0.0), get("kl_ar").unwrap_or(0.0));
    for (key, label) in [("imag_return", "imag"), ("return", "return"), ("eval_return", "eval")] {
        if let Some(v) = get(key) {
            line += &format!(" | {label} {v:.1}");
        }
    }
    println!("{line}");
}
