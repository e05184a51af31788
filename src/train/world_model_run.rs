//! `agent = "world_model"`: collect with uniformly random actions and train the world model
//! alone (the data the identifiability probe of DESIGN 3.6 is judged on).

use std::time::Instant;

use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::json;

use crate::config::Config;
use crate::env::python::PyVecEnv;
use crate::env::{random_action, VecEnv};
use crate::error::{Error, Result};
use crate::train::checkpoint::{self, weights};
use crate::train::collect::Collector;
use crate::train::noise::Noise;
use crate::train::replay::SequenceReplay;
use crate::train::run_dir::{Row, RunDir};
use crate::world_model::learner::WorldModelLearner;

/// Seeds of the run's independent random streams, derived from `seed`.
pub struct Seeds {
    pub init: u64,
    pub env: u64,
    pub actions: u64,
    pub replay: u64,
    pub noise: u64,
}

impl Seeds {
    pub fn new(seed: u64) -> Self {
        Seeds { init: seed, env: seed.wrapping_mul(1000), actions: seed ^ 0xac71, replay: seed ^ 0x5e9, noise: seed ^ 0x701 }
    }
}

pub fn save_checkpoint(run: &RunDir, cfg: &Config, learner: &WorldModelLearner, env_steps: u64, updates: u64) -> Result<()> {
    let files = [
        ("world_model", weights(&learner.params)),
        ("estimators", weights(&learner.estimator_params)),
        ("world_model_adam", learner.opt.state()?),
        ("estimators_adam", learner.estimator_opt.state()?),
    ];
    let state = json!({"env_steps": env_steps, "updates": updates, "name": cfg.name});
    checkpoint::save(&run.path, env_steps, &files, &state, cfg.train.keep_checkpoints)?;
    Ok(())
}

pub fn train(cfg: &Config, run: &mut RunDir) -> Result<()> {
    let seeds = Seeds::new(cfg.seed);
    let env = PyVecEnv::new(&cfg.env.task, cfg.env.num_envs, &cfg.env_options()?)?;
    let spec = env.spec().clone();
    if !spec.is_pixels() {
        return Err(Error::config("env.task", format!("{} has state observations; the world model needs pixels", spec.task)));
    }
    let (n, action_dim) = (cfg.env.num_envs, spec.action.dim());
    let device = Device::Cpu;
    let mut learner = WorldModelLearner::new(&cfg.world_model, action_dim, spec.action.is_discrete(), seeds.init, &device)?;
    let mut replay = SequenceReplay::new(&spec.obs_shape, action_dim, cfg.train.replay_capacity);
    let mut collector = Collector::new(env, seeds.env, &mut replay)?;
    let (mut action_rng, mut replay_rng) = (ChaCha8Rng::seed_from_u64(seeds.actions), ChaCha8Rng::seed_from_u64(seeds.replay));
    let mut noise = Noise::new(seeds.noise);
    let t = &cfg.train;
    let (mut updates, mut next_update, mut next_checkpoint) = (0u64, t.prefill as u64, t.checkpoint_every as u64);
    let start = Instant::now();
    println!("run directory: {}", run.path.display());
    crate::train::signals::install();
    while collector.env_steps < t.env_steps as u64 {
        if crate::train::signals::stop_requested() {
            save_checkpoint(run, cfg, &learner, collector.env_steps, updates)?;
            println!("stopped by a signal at {} env steps; checkpoint written", collector.env_steps);
            return Ok(());
        }
        let rows: Vec<f32> = (0..n).flat_map(|_| random_action(&spec.action, &mut action_rng)).collect();
        collector.step(&Tensor::from_vec(rows, (n, action_dim), &device)?, &mut replay)?;
        if collector.env_steps >= next_update && replay.windows(t.length) > 0 {
            next_update = collector.env_steps + t.update_every as u64;
            let burst = Instant::now();
            let mut sums = Row::new();
            for _ in 0..t.updates {
                let batch = replay.sample(t.batch, t.length, &mut replay_rng, &device)?;
                let (metrics, _) = learner.step(&batch, &mut noise)?;
                for (k, v) in metrics {
                    *sums.entry(k).or_default() += v as f64 / t.updates as f64;
                }
                updates += 1;
            }
            let returns = collector.take_returns();
            if !returns.is_empty() {
                sums.insert("return".into(), returns.iter().sum::<f64>() / returns.len() as f64);
            }
            sums.insert("env_steps".into(), collector.env_steps as f64);
            sums.insert("env_faults".into(), collector.faults as f64);
            sums.insert("updates".into(), updates as f64);
            sums.insert("updates_per_s".into(), t.updates as f64 / burst.elapsed().as_secs_f64());
            sums.insert("env_steps_per_s".into(), collector.env_steps as f64 / start.elapsed().as_secs_f64());
            sums.insert("wall_s".into(), start.elapsed().as_secs_f64());
            println!(
                "env steps {:>8}/{} | updates {:>6} | {:.2} upd/s | recon {:.1} reward {:.3} kl_ar {:.2}",
                collector.env_steps, t.env_steps, updates, sums["updates_per_s"], sums["recon"], sums["reward"], sums.get("kl_ar").copied().unwrap_or(0.0)
            );
            run.log(sums)?;
        }
        if collector.env_steps >= next_checkpoint {
            next_checkpoint += t.checkpoint_every as u64;
            save_checkpoint(run, cfg, &learner, collector.env_steps, updates)?;
        }
    }
    save_checkpoint(run, cfg, &learner, collector.env_steps, updates)?;
    println!("done: {} env steps, {updates} updates in {:.0} s", collector.env_steps, start.elapsed().as_secs_f64());
    Ok(())
}
