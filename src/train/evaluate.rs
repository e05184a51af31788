//! Evaluation: whole episodes on env copies of their own, acting with the
//! actor's mode on the posterior mean, or uniformly at random for the baseline. The first
//! episode can be recorded and written as a GIF of the frames beside the reconstruction
//! and each block's reconstruction.

use std::path::Path;

use candle_core::Tensor;
use image::RgbImage;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::agent::actor_critic::ActorCritic;
use crate::agent::online::OnlineFilter;
use crate::env::python::PyVecEnv;
use crate::env::{random_actions, VecEnv};
use crate::error::Result;
use crate::nn::noise::Noise;
use crate::train::faults::{EnvFaults, When};
use crate::train::plots::{self, Labels};
use crate::train::row::Row;
use crate::world_model::model::WorldModel;
use crate::world_model::rssm::State;

/// What acts during an evaluation.
pub enum Policy<'a> {
    Random,
    /// A pixel agent: the world model's filter and the actor.
    Agent {
        wm: &'a WorldModel,
        ac: &'a ActorCritic,
    },
    /// A state-vector agent.
    Sac(&'a crate::agent::sac::Sac),
}

/// Copy 0's first episode: the frames and the posterior state after each.
pub struct Recording {
    pub frames: Vec<Tensor>,
    pub states: Vec<State>,
    done: bool,
}

pub struct Evaluation {
    pub returns: Vec<f64>,
    /// Per episode, whether `info["success"]` was set at any of its steps; empty where the
    /// task reports no success (only Meta-World does).
    pub successes: Vec<bool>,
    pub recording: Option<Recording>,
}

impl Evaluation {
    pub fn mean_std(&self) -> (f64, f64) {
        let n = self.returns.len().max(1) as f64;
        let mean = self.returns.iter().sum::<f64>() / n;
        (mean, (self.returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt())
    }

    /// The fraction of episodes that succeeded, where the task reports success.
    pub fn success_rate(&self) -> Option<f64> {
        (!self.successes.is_empty())
            .then(|| self.successes.iter().filter(|&&s| s).count() as f64 / self.successes.len() as f64)
    }

    /// `<prefix>_return`, `<prefix>_return_std` and, where reported, `<prefix>_success`.
    pub fn log_into(&self, row: &mut Row, prefix: &str) {
        let (mean, std) = self.mean_std();
        row.insert(format!("{prefix}_return"), mean);
        row.insert(format!("{prefix}_return_std"), std);
        if let Some(rate) = self.success_rate() {
            row.insert(format!("{prefix}_success"), rate);
        }
    }

    /// "return m ± s over n episodes", plus the success rate where reported.
    pub fn summary(&self) -> String {
        let (mean, std) = self.mean_std();
        let success = self.success_rate().map(|r| format!(", success {r:.2}")).unwrap_or_default();
        format!("return {mean:.1} ± {std:.1} over {} episodes{success}", self.returns.len())
    }
}

/// Play `episodes` episodes, copy i of `env` playing episodes i, i + n, ...; every copy is
/// reset with `seed + i` first, so repeated evaluations see the same starts.
pub fn evaluate(env: &mut PyVecEnv, policy: &Policy, episodes: usize, seed: u64, record: bool) -> Result<Evaluation> {
    let n = env.num_envs();
    let spec = env.spec().clone();
    let (mut obs, _) = env.reset(Some(seed))?;
    let mut quota: Vec<usize> = (0..n).map(|i| episodes / n + usize::from(i < episodes % n)).collect();
    let mut running = vec![0f64; n];
    let mut succeeded = vec![false; n];
    let mut first = vec![true; n];
    let (mut returns, mut successes) = (Vec::with_capacity(episodes), Vec::new());
    let mut recording = record.then(|| Recording { frames: Vec::new(), states: Vec::new(), done: false });
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut noise, mut faults) = (Noise::new(seed), EnvFaults::default());
    let mut filter = match policy {
        Policy::Agent { wm, .. } => Some(OnlineFilter::new(wm, n, wm.device())?),
        Policy::Random | Policy::Sac(_) => None,
    };
    while quota.iter().any(|&q| q > 0) {
        let actions = match (policy, filter.as_mut()) {
            (Policy::Agent { wm, ac }, Some(f)) => {
                let state = f.observe(wm, &obs, &first, false, &mut noise)?;
                if let Some(rec) = recording.as_mut().filter(|r| !r.done) {
                    rec.frames.push(obs.get(0)?);
                    rec.states.push(State {
                        h: state.h.iter().map(|t| t.narrow(0, 0, 1)).collect::<candle_core::Result<_>>()?,
                        z: state.z.iter().map(|t| t.narrow(0, 0, 1)).collect::<candle_core::Result<_>>()?,
                    });
                }
                let a = ac.act(&wm.rssm, state, None)?;
                f.record_action(&a)?;
                a
            }
            (Policy::Sac(sac), _) => spec.action.from_unit(&sac.act(&obs, None)?)?,
            _ => {
                if let Some(rec) = recording.as_mut().filter(|r| !r.done) {
                    rec.frames.push(obs.get(0)?);
                }
                random_actions(&spec.action, n, &mut rng)?
            }
        };
        let out = env.step(&actions)?;
        // An episode cut short by a fault (often a policy that drove the simulator to
        // diverge) ends there with the return it had: it is warned about, not replayed.
        faults.record(&out, When::Evaluation, None)?;
        for i in 0..n {
            first[i] = out.terminated[i] || out.truncated[i];
            if quota[i] == 0 {
                continue;
            }
            running[i] += out.reward[i] as f64;
            succeeded[i] |= out.success[i] == Some(true);
            if first[i] {
                returns.push(std::mem::take(&mut running[i]));
                if out.success[i].is_some() {
                    successes.push(std::mem::take(&mut succeeded[i]));
                }
                quota[i] -= 1;
                if let (0, Some(rec)) = (i, recording.as_mut()) {
                    rec.done = true;
                }
            }
        }
        obs = out.obs;
    }
    Ok(Evaluation { returns, successes, recording })
}

impl Recording {
    /// Rows of frames: the episode, its reconstruction, and each block's reconstruction.
    fn rows(&self, wm: Option<&WorldModel>) -> Result<Vec<Vec<RgbImage>>> {
        let mut rows: Vec<Vec<RgbImage>> = vec![self.frames.iter().map(frame_image).collect::<Result<_>>()?];
        if let (Some(wm), false) = (wm, self.states.is_empty()) {
            let states = &self.states[..self.states.len().min(self.frames.len())];
            rows.push(plots::to_images(&wm.reconstruct(states)?)?);
            for (_, r) in wm.reconstruct_blocks(states)? {
                rows.push(plots::to_images(&r)?);
            }
        }
        let steps = rows.iter().map(Vec::len).min().unwrap_or(0);
        rows.iter_mut().for_each(|r| r.truncate(steps));
        Ok(rows)
    }

    /// What each row of [`Recording::rows`] shows.
    fn panel_names(wm: Option<&WorldModel>) -> Vec<String> {
        wm.map_or_else(|| vec!["frame".to_string()], WorldModel::panel_names)
    }

    /// A GIF: per step, the frame, the reconstruction, and each block's reconstruction side
    /// by side, each labelled, with the step.
    pub fn write_gif(&self, wm: Option<&WorldModel>, path: &Path) -> Result<()> {
        let rows = self.rows(wm)?;
        let frames: Vec<RgbImage> = (0..rows[0].len())
            .map(|t| {
                let labels = Labels { rows: vec![format!("t = {t}")], cols: Self::panel_names(wm) };
                plots::grid(&[rows.iter().map(|r| r[t].clone()).collect()], &labels)
            })
            .collect::<Result<_>>()?;
        plots::gif(path, &frames, 50)
    }

    /// Eight evenly spaced steps as a still: one column per step, the GIF's panels as rows.
    pub fn strip(&self, wm: Option<&WorldModel>) -> Result<RgbImage> {
        let rows = self.rows(wm)?;
        let len = rows[0].len();
        let pick: Vec<usize> = (0..8.min(len)).map(|i| i * len.saturating_sub(1) / 7).collect();
        let labels = Labels { rows: Self::panel_names(wm), cols: pick.iter().map(|t| format!("t = {t}")).collect() };
        plots::grid(&rows.iter().map(|r| pick.iter().map(|&t| r[t].clone()).collect()).collect::<Vec<_>>(), &labels)
    }
}

fn frame_image(frame: &Tensor) -> Result<RgbImage> {
    let (h, w, _) = frame.dims3()?;
    RgbImage::from_raw(w as u32, h as u32, frame.flatten_all()?.to_vec1::<u8>()?)
        .ok_or_else(|| crate::Error::Msg("bad frame".into()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn success_rate_and_row_keys_appear_only_where_the_task_reports_success() {
        let mut e = Evaluation { returns: vec![1.0, 3.0], successes: vec![], recording: None };
        let mut row = Row::new();
        e.log_into(&mut row, "eval");
        assert_eq!((row["eval_return"], row["eval_return_std"]), (2.0, 1.0));
        assert!(e.success_rate().is_none() && !row.contains_key("eval_success"));
        e.successes = vec![true, false];
        e.log_into(&mut row, "eval");
        assert_eq!((e.success_rate(), row["eval_success"]), (Some(0.5), 0.5));
        assert_eq!(e.summary(), "return 2.0 ± 1.0 over 2 episodes, success 0.50");
    }
}
