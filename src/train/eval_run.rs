//! `cip eval`: a run's latest checkpoint played on fresh episodes.

use std::path::Path;

use super::checkpoint;
use super::evaluate::{evaluate, Evaluation, Policy};
use super::pixel_run::PixelLearner;
use super::run_dir::run_config;
use super::state_run::load_actor;
use crate::env::python::PyVecEnv;
use crate::env::VecEnv;
use crate::error::{Error, Result};

/// `cip eval --run DIR`: the latest checkpoint's agent on `episodes` fresh episodes (env
/// seeds from `seed`), printed as mean ± std; with `video`, a GIF of the first episode.
pub fn eval_run(run: &Path, episodes: usize, video: Option<&Path>, seed: u64) -> Result<Evaluation> {
    let cfg = run_config(run)?;
    let state = cfg.agent.is_state();
    if !state && cfg.agent.pixel().is_none() {
        return Err(Error::Msg(format!(
            "{}: agent {:?} has no policy to evaluate (it trains the world model alone); try `cip probe --run`",
            run.display(),
            cfg.agent.name()
        )));
    }
    if episodes == 0 {
        return Err(Error::config("--episodes", "must be at least 1"));
    }
    if let (true, Some(path)) = (state, video) {
        return Err(Error::config(
            "--video",
            format!(
                "{}: {} is a state-vector task and has no frames to write to {}",
                run.display(),
                cfg.env.task,
                path.display()
            ),
        ));
    }
    let mut env = PyVecEnv::new(&cfg.env.task, episodes.min(cfg.env.num_envs.max(1)), &cfg.env_options()?)?;
    let spec = env.spec().clone();
    if state {
        let (sac, dir) = load_actor(run, &cfg, &spec)?;
        let e = evaluate(&mut env, &Policy::Sac(&sac), episodes, 10_000_000 + seed, false)?;
        println!("{}: {}: {}", dir.display(), spec.task, e.summary());
        return Ok(e);
    }
    let learner = PixelLearner::new(&cfg, &spec, cfg.seed, &cfg.train.device.open()?)?;
    let dir = checkpoint::latest(run)?;
    learner.restore_weights(&dir)?;
    let ac = learner.ac.as_ref().expect("a pixel agent has an actor");
    let policy = Policy::Agent { wm: &learner.wm.model, ac };
    let e = evaluate(&mut env, &policy, episodes, 10_000_000 + seed, video.is_some())?;
    println!("{}: {}: {}", dir.display(), spec.task, e.summary());
    if let (Some(path), Some(rec)) = (video, &e.recording) {
        rec.write_gif(Some(&learner.wm.model), path)?;
        println!(
            "wrote {} ({} frames: the episode, its reconstruction, then each block's)",
            path.display(),
            rec.frames.len()
        );
    }
    Ok(e)
}
