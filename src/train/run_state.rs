//! What a checkpoint's `state.json` holds, as one type per mode around a skeleton both modes
//! share: [`RunState<M>`] has the env steps, the run's name and agent, every RNG's position
//! and the wall-time split, and flattens the mode's own part `M` beside them. The same type
//! writes the file and reads it back, so save and restore cannot drift apart.

use std::path::Path;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use rand_chacha::ChaCha8Rng;

use crate::config::{Agent, Config};
use crate::error::{Error, Result};
use crate::nn::noise::RngState;
use crate::train::timing::Timings;

/// The random streams of a run, at their positions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Rngs {
    /// Uniformly random actions (prefill).
    pub actions: RngState,
    /// Replay sampling.
    pub replay: RngState,
    /// The noise of the updates (and of SAC's acting).
    pub noise: RngState,
    /// The noise of the pixel agents' acting.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub act_noise: Option<RngState>,
}

/// Each env copy's open episode, and the returns of the episodes ended since the last
/// metrics row.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Episodes {
    /// Each copy's current episode: the number it has begun, less one.
    pub episodes: Vec<u64>,
    /// Each copy's return so far.
    #[serde(alias = "running", with = "crate::nan_json::vec")]
    pub returns: Vec<f64>,
    #[serde(with = "crate::nan_json::vec")]
    pub finished: Vec<f64>,
}

impl Episodes {
    pub fn new(copies: usize) -> Self {
        Episodes { episodes: vec![0; copies], returns: vec![0.0; copies], finished: Vec::new() }
    }

    /// Copy `i`'s reward; when its episode is `done`, the return is finished and the copy's
    /// next episode begins.
    pub fn record(&mut self, i: usize, reward: f32, done: bool) {
        self.returns[i] += reward as f64;
        if done {
            self.finished.push(std::mem::take(&mut self.returns[i]));
            self.episodes[i] += 1;
        }
    }

    /// Copy `i`'s episode was cut short by an env fault: its return is not one to report,
    /// and the copy's next episode begins.
    pub fn abandon(&mut self, i: usize) {
        self.returns[i] = 0.0;
        self.episodes[i] += 1;
    }

    /// The mean return of the episodes finished since the last call, if any finished.
    pub fn take_mean_return(&mut self) -> Option<f64> {
        let done = std::mem::take(&mut self.finished);
        (!done.is_empty()).then(|| done.iter().sum::<f64>() / done.len() as f64)
    }
}

/// A checkpoint's state: the shared skeleton and the mode's part `M`, flattened beside it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunState<M> {
    pub env_steps: u64,
    /// The preset the run was started from.
    pub name: String,
    pub agent: Agent,
    pub rngs: Rngs,
    /// Checkpoints written before the split was kept have none: they start it at zero.
    #[serde(default)]
    pub time: Timings,
    #[serde(flatten)]
    pub mode: M,
}

impl Rngs {
    /// The streams' positions: actions, replay, update noise and (pixel runs) acting noise.
    pub fn of(actions: &ChaCha8Rng, replay: &ChaCha8Rng, noise: &ChaCha8Rng, act_noise: Option<&ChaCha8Rng>) -> Self {
        Rngs {
            actions: RngState::of(actions),
            replay: RngState::of(replay),
            noise: RngState::of(noise),
            act_noise: act_noise.map(RngState::of),
        }
    }
}

impl<M: Serialize + DeserializeOwned> RunState<M> {
    /// The state of a run of `cfg` at `env_steps`, its time split with this process's folded in.
    pub fn of(cfg: &Config, env_steps: u64, rngs: Rngs, time: &Timings, mode: M) -> Self {
        RunState { env_steps, name: cfg.name.clone(), agent: cfg.agent, rngs, time: time.saved(), mode }
    }

    pub fn to_json(&self) -> Result<serde_json::Value> {
        serde_json::to_value(self).map_err(|e| Error::Msg(format!("checkpoint state: {e}")))
    }

    /// The state of the checkpoint in `dir`, or an error naming its file and what is wrong.
    pub fn read(dir: &Path) -> Result<Self> {
        let path = dir.join("state.json");
        let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
        serde_json::from_str(&text).map_err(|e| Error::Msg(format!("{}: {e}", path.display())))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    struct Mode {
        updates: u64,
        #[serde(flatten)]
        open: Episodes,
    }

    fn rng(seed: u64) -> RngState {
        let mut r = ChaCha8Rng::seed_from_u64(seed);
        let _: u64 = r.random();
        RngState::of(&r)
    }

    #[test]
    fn a_state_comes_back_as_it_was_written() {
        let mut open = Episodes::new(2);
        open.record(0, 1.5, false);
        open.record(1, 2.0, true);
        open.returns[0] = f64::NAN;
        let state = RunState {
            env_steps: 40,
            name: "quickstart".into(),
            agent: Agent::CipSac,
            rngs: Rngs { actions: rng(1), replay: rng(2), noise: rng(3), act_noise: None },
            time: Timings::default(),
            mode: Mode { updates: 7, open },
        };
        let dir = std::env::temp_dir().join(format!("cip-state-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("state.json"), serde_json::to_vec(&state.to_json().unwrap()).unwrap()).unwrap();
        let back = RunState::<Mode>::read(&dir).unwrap();
        assert!(back.mode.open.returns[0].is_nan(), "NaN survives as null");
        let (mut a, mut b) = (state.clone(), back.clone());
        (a.mode.open.returns[0], b.mode.open.returns[0]) = (0.0, 0.0);
        (a.time, b.time) = (Timings::default(), Timings::default());
        assert_eq!(a, b);
        assert_eq!(back.mode.open.finished, [2.0]);
        assert_eq!(back.mode.open.episodes, [0, 1]);
        // The mode's fields sit beside the skeleton's, as older checkpoints wrote them.
        let json = state.to_json().unwrap();
        assert_eq!(json["updates"], 7);
        assert_eq!(json["agent"], "cip_sac");
        // A missing field is named with the file.
        std::fs::write(dir.join("state.json"), r#"{"env_steps": 1}"#).unwrap();
        let err = RunState::<Mode>::read(&dir).unwrap_err().to_string();
        assert!(err.contains("state.json") && err.contains("missing field"), "{err}");
        std::fs::remove_dir_all(dir).ok();
    }
}
