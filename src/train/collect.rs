//! Stepping a vector env and writing what happens into the sequence replay.

use candle_core::Tensor;

use crate::env::python::PyVecEnv;
use crate::env::VecEnv;
use crate::error::Result;
use crate::train::replay::SequenceReplay;

/// The frames of a (n, H, W, C) uint8 batch, one byte vector per copy.
fn frames(obs: &Tensor) -> Result<Vec<Vec<u8>>> {
    (0..obs.dim(0)?).map(|i| Ok(obs.get(i)?.flatten_all()?.to_vec1::<u8>()?)).collect()
}

pub struct Collector {
    pub env: PyVecEnv,
    /// Current frame of each copy.
    pub obs: Tensor,
    /// Whether each copy's current frame is the first of an episode.
    pub first: Vec<bool>,
    returns: Vec<f64>,
    /// Returns of the episodes finished since the last [`Collector::take_returns`].
    finished: Vec<f64>,
    /// Env steps so far (agent steps times action repeat, summed over copies).
    pub env_steps: u64,
    /// Env exceptions survived so far (each ended an episode; the env was rebuilt).
    pub faults: u64,
}

impl Collector {
    /// Reset every copy (copy i with seed + i) and open its first episode in `replay`.
    pub fn new(mut env: PyVecEnv, seed: u64, replay: &mut SequenceReplay) -> Result<Self> {
        let (obs, _) = env.reset(Some(seed))?;
        for (i, f) in frames(&obs)?.iter().enumerate() {
            replay.start_episode(i, f)?;
        }
        let n = env.num_envs();
        Ok(Collector { env, obs, first: vec![true; n], returns: vec![0.0; n], finished: Vec::new(), env_steps: 0, faults: 0 })
    }

    /// Step every copy with `actions` (n, A) and record the transitions. An env that raised
    /// ends its episode there (truncated) and goes on rebuilt; the fault is logged.
    pub fn step(&mut self, actions: &Tensor, replay: &mut SequenceReplay) -> Result<()> {
        let out = self.env.step(actions)?;
        let next = frames(&out.obs)?;
        for i in 0..next.len() {
            let action = actions.get(i)?.to_vec1::<f32>()?;
            let done = out.terminated[i] || out.truncated[i];
            if let Some(message) = &out.errors[i] {
                self.faults += 1;
                eprintln!("warning: environment fault, episode ended and env rebuilt: {}", message.trim_end());
            }
            let last = match &out.final_obs[i] {
                Some(f) if done => f.flatten_all()?.to_vec1::<u8>()?,
                _ => next[i].clone(),
            };
            replay.add_step(i, &action, out.reward[i], &last, out.terminated[i])?;
            self.returns[i] += out.reward[i] as f64;
            self.first[i] = done;
            if done {
                self.finished.push(std::mem::take(&mut self.returns[i]));
                replay.start_episode(i, &next[i])?;
            }
        }
        self.env_steps += (next.len() * self.env.spec().action_repeat) as u64;
        self.obs = out.obs;
        Ok(())
    }

    pub fn take_returns(&mut self) -> Vec<f64> {
        std::mem::take(&mut self.finished)
    }
}
