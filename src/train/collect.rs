//! Stepping a vector env and writing what happens into the sequence replay.
//!
//! Copy i starts with seed `seed + i`, and its episode k is reset with envs_py's
//! `episode_seed(seed + i, k)`: an episode is a function of its seed and its actions. That
//! is what lets a resumed run put every copy back mid-episode ([`Collector::resume`]).

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use crate::env::python::PyVecEnv;
use crate::env::VecEnv;
use crate::error::{Error, Result};
use crate::train::faults::{EnvFaults, When};
use crate::train::replay::SequenceReplay;
use crate::train::run_state::Episodes;

/// The frames of a (n, H, W, C) uint8 batch, one byte vector per copy.
fn frames(obs: &Tensor) -> Result<Vec<Vec<u8>>> {
    (0..obs.dim(0)?).map(|i| Ok(obs.get(i)?.flatten_all()?.to_vec1::<u8>()?)).collect()
}

/// What a checkpoint keeps of a collector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CollectorState {
    pub env_steps: u64,
    pub faults: EnvFaults,
    pub first: Vec<bool>,
    #[serde(flatten)]
    pub open: Episodes,
}

pub struct Collector {
    pub env: PyVecEnv,
    /// Current frame of each copy.
    pub obs: Tensor,
    /// Whether each copy's current frame is the first of an episode.
    pub first: Vec<bool>,
    open: Episodes,
    /// Env steps so far (agent steps times action repeat, summed over copies).
    pub env_steps: u64,
    /// Env faults survived so far, and how many the run may survive (`train.max_env_faults`).
    pub faults: EnvFaults,
    max_faults: usize,
}

impl Collector {
    /// Reset every copy (copy i with seed + i) and open its first episode in `replay`.
    pub fn new(mut env: PyVecEnv, seed: u64, replay: &mut SequenceReplay, max_faults: usize) -> Result<Self> {
        let (obs, _) = env.reset(Some(seed))?;
        for (i, f) in frames(&obs)?.iter().enumerate() {
            replay.start_episode(i, f)?;
        }
        let n = env.num_envs();
        let faults = EnvFaults::default();
        Ok(Collector { env, obs, first: vec![true; n], open: Episodes::new(n), env_steps: 0, faults, max_faults })
    }

    /// Put every copy of a fresh `env` back where `state` left it: reset it with its
    /// current episode's seed and replay that episode's actions, as `replay` holds them.
    /// The frame reached must equal the replay's last one.
    pub fn resume(
        mut env: PyVecEnv,
        seed: u64,
        state: CollectorState,
        replay: &SequenceReplay,
        max_faults: usize,
    ) -> Result<Self> {
        env.reset(Some(seed))?;
        let mut rows = Vec::new();
        for (i, &episode) in state.open.episodes.iter().enumerate() {
            let (actions, last) = replay
                .open_episode_actions(i)
                .ok_or_else(|| Error::Msg(format!("resume: the replay has no open episode for env copy {i}")))?;
            let frame = env.restore(i, seed + i as u64, episode, &actions)?;
            if frame.flatten_all()?.to_vec1::<u8>()? != last {
                return Err(Error::Msg(format!(
                    "resume: env copy {i} did not come back to the frame it was at ({} actions into episode {episode}); the task is not deterministic given its seed, so this run cannot resume exactly",
                    actions.len()
                )));
            }
            rows.push(frame.unsqueeze(0)?);
        }
        let obs = Tensor::cat(&rows, 0)?;
        Ok(Collector {
            env,
            obs,
            first: state.first,
            open: state.open,
            env_steps: state.env_steps,
            faults: state.faults,
            max_faults,
        })
    }

    pub fn state(&self) -> CollectorState {
        CollectorState {
            env_steps: self.env_steps,
            faults: self.faults,
            first: self.first.clone(),
            open: self.open.clone(),
        }
    }

    /// Step every copy with `actions` (n, A) and record the transitions. A copy whose env
    /// faulted ends its episode there, without the faulted step, and goes on rebuilt.
    pub fn step(&mut self, actions: &Tensor, replay: &mut SequenceReplay) -> Result<()> {
        let out = self.env.step(actions)?;
        self.faults.record(&out, When::EnvSteps(self.env_steps), Some(self.max_faults))?;
        let next = frames(&out.obs)?;
        for i in 0..next.len() {
            if out.errors[i].is_some() {
                self.open.abandon(i);
                self.first[i] = true;
                replay.start_episode(i, &next[i])?;
                continue;
            }
            let action = actions.get(i)?.to_vec1::<f32>()?;
            let done = out.terminated[i] || out.truncated[i];
            let last = match &out.final_obs[i] {
                Some(f) if done => f.flatten_all()?.to_vec1::<u8>()?,
                _ => next[i].clone(),
            };
            replay.add_step(i, &action, out.reward[i], &last, out.terminated[i])?;
            self.open.record(i, out.reward[i], done);
            self.first[i] = done;
            if done {
                replay.start_episode(i, &next[i])?;
            }
        }
        self.env_steps += (next.len() * self.env.spec().action_repeat) as u64;
        self.obs = out.obs;
        Ok(())
    }

    /// The mean return of the episodes finished since the last call, if any finished.
    pub fn take_mean_return(&mut self) -> Option<f64> {
        self.open.take_mean_return()
    }
}
