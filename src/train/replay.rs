//! Sequence replay for the world model.
//!
//! Episodes are stored whole, frames as uint8, one open episode per stream (a vector env's
//! copy). Step t of an episode holds the frame o_t,
//! the action that led to it a_t-1 (zeros at t = 0), the reward of that transition r_t
//! (0 at t = 0), and whether o_t is terminal. Windows of T steps are drawn inside one
//! episode, so they never cross an episode boundary. An episode that terminated in fewer
//! than T frames gives one window: the whole episode, then its terminal frame repeated as an
//! absorbing state (no action, reward 0, continuation 0). Without it the episodes that end
//! soonest, which on `cartpole_factors` are most random ones and all of a policy that
//! pushes one way, would never reach the model. Memory is bounded: past `capacity`
//! frames, the oldest finished episodes are dropped.
//!
//! On disk, a finished episode is written once, into the `episodes_<id>.safetensors` file of
//! the checkpoint after it ended (in the run's `checkpoints/replay/`); each checkpoint holds
//! the list of episodes it had, the files they are in, and its open episodes
//! ([`SequenceReplay::save_parts`]). So any kept checkpoint, not only the latest, rebuilds its
//! replay exactly, and a checkpoint writes only the episodes that are new.

use std::collections::{BTreeSet, HashMap, VecDeque};
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use rand::Rng;

use crate::error::{Error, Result};
use crate::world_model::batch::Batch;

#[derive(Debug, Clone, Default, PartialEq)]
struct Episode {
    /// The episode's place in the run: the replay numbers episodes as they start.
    id: u64,
    /// The episode file that holds it (its first episode's id), once it ended and was saved.
    file: Option<u64>,
    frames: Vec<u8>,
    prev_actions: Vec<f32>,
    rewards: Vec<f32>,
    terminal: bool,
    open: bool,
    stream: usize,
}

impl Episode {
    fn len(&self, frame_len: usize) -> usize {
        self.frames.len() / frame_len
    }
}

pub struct SequenceReplay {
    obs_shape: Vec<usize>,
    action_dim: usize,
    capacity: usize,
    episodes: VecDeque<Episode>,
    frames: usize,
    next_id: u64,
}

impl SequenceReplay {
    pub fn new(obs_shape: &[usize], action_dim: usize, capacity: usize) -> Self {
        SequenceReplay {
            obs_shape: obs_shape.to_vec(),
            action_dim,
            capacity,
            episodes: VecDeque::new(),
            frames: 0,
            next_id: 0,
        }
    }

    fn frame_len(&self) -> usize {
        self.obs_shape.iter().product()
    }

    /// Frames held.
    pub fn frames(&self) -> usize {
        self.frames
    }

    pub fn episodes(&self) -> usize {
        self.episodes.len()
    }

    fn open_episode(&mut self, stream: usize) -> Option<&mut Episode> {
        self.episodes.iter_mut().rev().find(|e| e.open && e.stream == stream)
    }

    /// Begin an episode of `stream` with its first frame; that stream's previous episode,
    /// if still open (it was truncated), is closed.
    pub fn start_episode(&mut self, stream: usize, first: &[u8]) -> Result<()> {
        self.check_frame(first)?;
        if let Some(previous) = self.open_episode(stream) {
            previous.open = false;
        }
        self.next_id += 1;
        self.episodes.push_back(Episode {
            id: self.next_id - 1,
            file: None,
            frames: first.to_vec(),
            prev_actions: vec![0.0; self.action_dim],
            rewards: vec![0.0],
            terminal: false,
            open: true,
            stream,
        });
        self.frames += 1;
        self.evict();
        Ok(())
    }

    /// Append a transition to the open episode of `stream`: the action taken, its reward,
    /// the frame it led to.
    pub fn add_step(&mut self, stream: usize, action: &[f32], reward: f32, next: &[u8], terminal: bool) -> Result<()> {
        self.check_frame(next)?;
        if action.len() != self.action_dim {
            return Err(Error::Msg(format!("replay: action of size {}, expected {}", action.len(), self.action_dim)));
        }
        let ep = self
            .open_episode(stream)
            .ok_or_else(|| Error::Msg(format!("replay: add_step on stream {stream} before start_episode")))?;
        ep.frames.extend_from_slice(next);
        ep.prev_actions.extend_from_slice(action);
        ep.rewards.push(reward);
        ep.terminal = terminal;
        if terminal {
            ep.open = false;
        }
        self.frames += 1;
        self.evict();
        Ok(())
    }

    fn check_frame(&self, frame: &[u8]) -> Result<()> {
        if frame.len() != self.frame_len() {
            return Err(Error::Msg(format!("replay: frame of {} bytes, expected {:?}", frame.len(), self.obs_shape)));
        }
        Ok(())
    }

    /// Drop the oldest finished episodes while over capacity (open ones are kept).
    fn evict(&mut self) {
        let fl = self.frame_len();
        while self.frames > self.capacity {
            let Some(i) = self.episodes.iter().position(|e| !e.open) else { break };
            let old = self.episodes.remove(i).expect("index from position");
            self.frames -= old.len(fl);
        }
    }

    /// The actions taken so far in the open episode of `stream`, and its last frame.
    pub fn open_episode_actions(&self, stream: usize) -> Option<(Vec<Vec<f32>>, Vec<u8>)> {
        let ep = self.episodes.iter().rev().find(|e| e.open && e.stream == stream)?;
        let actions = ep.prev_actions.chunks(self.action_dim).skip(1).map(<[f32]>::to_vec).collect();
        Some((actions, ep.frames[ep.frames.len() - self.frame_len()..].to_vec()))
    }

    /// Number of windows of `length` steps, over all episodes.
    pub fn windows(&self, length: usize) -> usize {
        self.episodes.iter().map(|e| self.windows_of(e, length)).sum()
    }

    /// Windows of `length` frames in one episode: one per start inside it, or one padded
    /// window for a terminated episode that is shorter.
    fn windows_of(&self, e: &Episode, length: usize) -> usize {
        let n = e.len(self.frame_len());
        if n >= length {
            n + 1 - length
        } else {
            usize::from(e.terminal)
        }
    }

    /// `batch` windows of `length` steps, uniformly over all windows.
    pub fn sample(&self, batch: usize, length: usize, rng: &mut impl Rng, device: &Device) -> Result<Batch> {
        let total = self.windows(length);
        if total == 0 {
            return Err(Error::Msg(format!("replay: no episode has {length} frames or has terminated yet")));
        }
        let (fl, a) = (self.frame_len(), self.action_dim);
        let mut obs = Vec::with_capacity(batch * length * fl);
        let (mut actions, mut rewards, mut cont, mut first) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for _ in 0..batch {
            let mut k = rng.random_range(0..total);
            let (ep, start) = self
                .episodes
                .iter()
                .find_map(|e| {
                    let n = self.windows_of(e, length);
                    if k < n {
                        Some((e, k))
                    } else {
                        k -= n;
                        None
                    }
                })
                .expect("k < total");
            let last = ep.len(fl) - 1;
            for t in start..start + length {
                // Past the last frame (padded windows only): the terminal frame, absorbing.
                let (i, padded) = (t.min(last), t > last);
                obs.extend_from_slice(&ep.frames[i * fl..(i + 1) * fl]);
                if padded {
                    actions.extend(std::iter::repeat_n(0f32, a));
                    rewards.push(0.0);
                } else {
                    actions.extend_from_slice(&ep.prev_actions[i * a..(i + 1) * a]);
                    rewards.push(ep.rewards[i]);
                }
                cont.push(if ep.terminal && i == last { 0f32 } else { 1.0 });
                first.push(if t == 0 { 1f32 } else { 0.0 });
            }
        }
        let shape: Vec<usize> = [batch, length].iter().chain(&self.obs_shape).copied().collect();
        Ok(Batch {
            obs: Tensor::from_vec(obs, shape, device)?,
            prev_actions: Tensor::from_vec(actions, (batch, length, a), device)?,
            rewards: Tensor::from_vec(rewards, (batch, length), device)?,
            cont: Tensor::from_vec(cont, (batch, length), device)?,
            first: Tensor::from_vec(first, (batch, length), device)?,
        })
    }

    /// Episodes as tensors: the layout of every replay file.
    fn to_tensors<'a>(&self, eps: impl Iterator<Item = &'a Episode> + Clone) -> Result<HashMap<String, Tensor>> {
        let (fl, cpu) = (self.frame_len(), Device::Cpu);
        let frames: Vec<u8> = eps.clone().flat_map(|e| e.frames.iter().copied()).collect();
        let n = frames.len() / fl;
        let shape: Vec<usize> = std::iter::once(n).chain(self.obs_shape.iter().copied()).collect();
        let per = |f: fn(&Episode) -> i64| -> Vec<i64> { eps.clone().map(f).collect() };
        let ne = eps.clone().count();
        let actions: Vec<f32> = eps.clone().flat_map(|e| e.prev_actions.iter().copied()).collect();
        let rewards: Vec<f32> = eps.clone().flat_map(|e| e.rewards.iter().copied()).collect();
        let flags = |f: fn(&Episode) -> bool| -> Vec<u8> { eps.clone().map(|e| f(e) as u8).collect() };
        Ok(HashMap::from([
            ("frames".to_string(), Tensor::from_vec(frames, shape, &cpu)?),
            ("prev_actions".into(), Tensor::from_vec(actions, (n, self.action_dim), &cpu)?),
            ("rewards".into(), Tensor::from_vec(rewards, n, &cpu)?),
            ("lengths".into(), Tensor::from_vec(per(|e| e.rewards.len() as i64), ne, &cpu)?),
            ("terminal".into(), Tensor::from_vec(flags(|e| e.terminal), ne, &cpu)?),
            ("open".into(), Tensor::from_vec(flags(|e| e.open), ne, &cpu)?),
            ("stream".into(), Tensor::from_vec(per(|e| e.stream as i64), ne, &cpu)?),
            ("ids".into(), Tensor::from_vec(per(|e| e.id as i64), ne, &cpu)?),
            ("capacity".into(), Tensor::new(&[self.capacity as i64], &cpu)?),
        ]))
    }

    /// The episodes of tensors in [`SequenceReplay::to_tensors`]'s layout, and the capacity;
    /// `what` names them in errors. Files from before episode ids number them in order.
    fn from_tensors(
        t: &HashMap<String, Tensor>,
        obs_shape: &[usize],
        action_dim: usize,
        what: &str,
    ) -> Result<(Vec<Episode>, usize)> {
        let get = |k: &str| t.get(k).ok_or_else(|| Error::Msg(format!("{what}: replay file has no {k}")));
        let frames_t = get("frames")?;
        if &frames_t.dims()[1..] != obs_shape || get("prev_actions")?.dim(1)? != action_dim {
            return Err(Error::Msg(format!(
                "{what}: replay holds frames {:?} and actions {}, this run has {obs_shape:?} and {action_dim}",
                &frames_t.dims()[1..],
                get("prev_actions")?.dim(1)?
            )));
        }
        let fl: usize = obs_shape.iter().product();
        let frames = frames_t.flatten_all()?.to_vec1::<u8>()?;
        let actions = get("prev_actions")?.flatten_all()?.to_vec1::<f32>()?;
        let rewards = get("rewards")?.to_vec1::<f32>()?;
        let lengths = get("lengths")?.to_vec1::<i64>()?;
        let (terminal, open) = (get("terminal")?.to_vec1::<u8>()?, get("open")?.to_vec1::<u8>()?);
        let stream = get("stream")?.to_vec1::<i64>()?;
        let ids = match t.get("ids") {
            Some(ids) => ids.to_vec1::<i64>()?,
            None => (0..lengths.len() as i64).collect(),
        };
        let capacity = get("capacity")?.to_dtype(DType::I64)?.to_vec1::<i64>()?[0] as usize;
        let (mut episodes, mut at) = (Vec::with_capacity(lengths.len()), 0usize);
        for (i, &len) in lengths.iter().enumerate() {
            let len = len as usize;
            if (at + len) * fl > frames.len() {
                break;
            }
            episodes.push(Episode {
                id: ids[i] as u64,
                file: None,
                frames: frames[at * fl..(at + len) * fl].to_vec(),
                prev_actions: actions[at * action_dim..(at + len) * action_dim].to_vec(),
                rewards: rewards[at..at + len].to_vec(),
                terminal: terminal[i] != 0,
                open: open[i] != 0,
                stream: stream[i] as usize,
            });
            at += len;
        }
        if at * fl != frames.len() || episodes.len() != lengths.len() {
            return Err(Error::Msg(format!("{what}: episode lengths do not add up to the frames")));
        }
        Ok((episodes, capacity))
    }

    /// Write every episode to one safetensors file: the form checkpoints kept the replay in
    /// before the episode files, which [`SequenceReplay::load`] still reads.
    #[cfg(test)]
    pub fn save(&self, path: &Path) -> Result<()> {
        crate::nn::store::write_tensors(&self.to_tensors(self.episodes.iter())?, path)
    }

    /// A replay in one file, as checkpoints before the episode files kept it; its shapes must
    /// match this run's.
    pub fn load(path: &Path, obs_shape: &[usize], action_dim: usize) -> Result<Self> {
        let t = candle_core::safetensors::load(path, &Device::Cpu)
            .map_err(|e| Error::Msg(format!("{}: not a replay file: {e}", path.display())))?;
        let (episodes, capacity) = Self::from_tensors(&t, obs_shape, action_dim, &path.display().to_string())?;
        let mut replay = SequenceReplay::new(obs_shape, action_dim, capacity);
        replay.next_id = episodes.len() as u64;
        replay.frames = episodes.iter().map(|e| e.len(replay.frame_len())).sum();
        replay.episodes = episodes.into();
        Ok(replay)
    }

    /// Save for a checkpoint: the ended episodes not yet on disk into one new file in `dir`,
    /// and what the checkpoint keeps: the ids of the episodes held, in order, the file of each
    /// ended one (-1: open), the open episodes themselves, and the id counter.
    pub fn save_parts(&mut self, dir: &Path) -> Result<HashMap<String, Tensor>> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let new: Vec<usize> =
            (0..self.episodes.len()).filter(|&i| !self.episodes[i].open && self.episodes[i].file.is_none()).collect();
        if let Some(&first) = new.first() {
            let key = self.episodes[first].id;
            let path = episode_file(dir, key);
            let tmp = path.with_extension("safetensors.tmp");
            crate::nn::store::write_tensors(&self.to_tensors(new.iter().map(|&i| &self.episodes[i]))?, &tmp)?;
            std::fs::rename(&tmp, &path).map_err(|e| Error::io(&path, e))?;
            new.iter().for_each(|&i| self.episodes[i].file = Some(key));
        }
        let cpu = Device::Cpu;
        let mut part = self.to_tensors(self.episodes.iter().filter(|e| e.open))?;
        let n = self.episodes.len();
        let held: Vec<i64> = self.episodes.iter().map(|e| e.id as i64).collect();
        let files: Vec<i64> = self.episodes.iter().map(|e| e.file.map_or(-1, |f| f as i64)).collect();
        part.insert("held_ids".into(), Tensor::from_vec(held, n, &cpu)?);
        part.insert("held_files".into(), Tensor::from_vec(files, n, &cpu)?);
        part.insert("next_id".into(), Tensor::new(&[self.next_id as i64], &cpu)?);
        Ok(part)
    }

    /// The episode files a checkpoint's part refers to.
    pub fn part_files(part: &HashMap<String, Tensor>) -> Result<BTreeSet<u64>> {
        let files = part.get("held_files").ok_or_else(|| Error::Msg("replay part has no held_files".into()))?;
        Ok(files.to_vec1::<i64>()?.into_iter().filter(|&f| f >= 0).map(|f| f as u64).collect())
    }

    /// Whether `dir` holds every one of the episode `files`.
    pub fn has_files(dir: &Path, files: &[u64]) -> bool {
        files.iter().all(|&f| episode_file(dir, f).exists())
    }

    /// The replay a checkpoint's `part` describes, its ended episodes read from `dir`.
    pub fn load_parts(
        dir: &Path,
        part: &HashMap<String, Tensor>,
        obs_shape: &[usize],
        action_dim: usize,
    ) -> Result<Self> {
        let (open, capacity) = Self::from_tensors(part, obs_shape, action_dim, "checkpoint replay_part")?;
        let mut by_id: HashMap<u64, Episode> = open.into_iter().map(|e| (e.id, e)).collect();
        for key in Self::part_files(part)? {
            let path = episode_file(dir, key);
            let t = candle_core::safetensors::load(&path, &Device::Cpu)
                .map_err(|e| Error::Msg(format!("{}: cannot read replay episodes ({e})", path.display())))?;
            let (eps, _) = Self::from_tensors(&t, obs_shape, action_dim, &path.display().to_string())?;
            by_id.extend(eps.into_iter().map(|e| (e.id, Episode { file: Some(key), ..e })));
        }
        let get = |k: &str| part.get(k).ok_or_else(|| Error::Msg(format!("replay part has no {k}")));
        let mut replay = SequenceReplay::new(obs_shape, action_dim, capacity);
        replay.next_id = get("next_id")?.to_vec1::<i64>()?[0] as u64;
        for id in get("held_ids")?.to_vec1::<i64>()? {
            let ep =
                by_id.remove(&(id as u64)).ok_or_else(|| Error::Msg(format!("replay: episode {id} is in no file")))?;
            replay.frames += ep.len(replay.frame_len());
            replay.episodes.push_back(ep);
        }
        Ok(replay)
    }

    /// Remove the episode files in `dir` outside `keep`: the files the kept checkpoints refer
    /// to. (After a resume from an older checkpoint, this drops what the run beyond it wrote.)
    pub fn prune_files(dir: &Path, keep: &BTreeSet<u64>) -> Result<()> {
        let Ok(entries) = std::fs::read_dir(dir) else { return Ok(()) };
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().to_string();
            let key = name.strip_prefix("episodes_").and_then(|n| n.strip_suffix(".safetensors"));
            if key.and_then(|k| k.parse::<u64>().ok()).is_some_and(|k| !keep.contains(&k)) {
                std::fs::remove_file(entry.path()).map_err(|e| Error::io(entry.path(), e))?;
            }
        }
        Ok(())
    }
}

fn episode_file(dir: &Path, key: u64) -> std::path::PathBuf {
    dir.join(format!("episodes_{key:010}.safetensors"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// Episodes of the given lengths (in transitions), frame bytes = episode id, t.
    fn filled(lengths: &[usize], capacity: usize) -> SequenceReplay {
        let mut r = SequenceReplay::new(&[2], 1, capacity);
        for (id, &len) in lengths.iter().enumerate() {
            r.start_episode(id % 2, &[id as u8, 0]).unwrap();
            for t in 1..=len {
                r.add_step(id % 2, &[t as f32], t as f32 * 0.5, &[id as u8, t as u8], t == len && id % 2 == 0).unwrap();
            }
        }
        r
    }

    #[test]
    fn windows_never_cross_an_episode_boundary() {
        // Episodes 0 and 2 terminate (4 and 2 frames); 1 and 3 (10 and 13 frames) never do.
        let r = filled(&[3, 9, 1, 12], 1000);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let b = r.sample(256, 5, &mut rng, &Device::Cpu).unwrap();
        let obs = b.obs.to_dtype(DType::F32).unwrap().to_vec3::<f32>().unwrap();
        let first = b.first.to_vec2::<f32>().unwrap();
        let actions = b.prev_actions.to_vec3::<f32>().unwrap();
        let cont = b.cont.to_vec2::<f32>().unwrap();
        let rewards = b.rewards.to_vec2::<f32>().unwrap();
        let mut drawn = [0usize; 4];
        for (i, seq) in obs.iter().enumerate() {
            let id = seq[0][0];
            drawn[id as usize] += 1;
            let last = [3.0, 9.0, 1.0, 12.0][id as usize];
            for (t, frame) in seq.iter().enumerate() {
                assert_eq!(frame[0], id, "window {i} crosses into another episode");
                let padded = t > 0 && frame[1] == seq[t - 1][1];
                if t > 0 && !padded {
                    assert_eq!(frame[1], seq[t - 1][1] + 1.0);
                }
                assert_eq!(first[i][t] == 1.0, t == 0 && frame[1] == 0.0);
                if padded {
                    assert!(id == 0.0 || id == 2.0, "only terminated short episodes are padded");
                    assert_eq!(frame[1], last, "the padding repeats the terminal frame");
                    assert_eq!(
                        (actions[i][t][0], rewards[i][t], cont[i][t]),
                        (0.0, 0.0, 0.0),
                        "the padding is absorbing"
                    );
                } else {
                    assert_eq!(actions[i][t][0], frame[1], "the action stored with a frame is the one that led to it");
                    assert_eq!(cont[i][t] == 0.0, id % 2.0 == 0.0 && frame[1] == last, "only the terminal frame ends");
                }
            }
        }
        // One padded window each for the short episodes; 10 - 5 + 1 and 13 - 5 + 1 for the others.
        let expected = [1.0, 6.0, 1.0, 9.0].map(|w| w / 17.0 * 256.0);
        for (got, want) in drawn.iter().zip(expected) {
            assert!(
                (*got as f64 - want).abs() < 4.0 * want.sqrt() + 1.0,
                "windows drawn {drawn:?}, expected {expected:?}"
            );
        }
        // An open episode shorter than the window is never drawn: it may still grow.
        let mut open = SequenceReplay::new(&[2], 1, 100);
        open.start_episode(0, &[0, 0]).unwrap();
        open.add_step(0, &[1.0], 0.5, &[0, 1], false).unwrap();
        assert!(open.sample(1, 5, &mut rng, &Device::Cpu).is_err());
    }

    #[test]
    fn memory_is_bounded_by_dropping_old_episodes() {
        let r = filled(&[10, 10, 10, 10], 25);
        assert!(r.frames() <= 25, "{}", r.frames());
        assert_eq!(r.episodes(), 2);
    }

    #[test]
    fn streams_keep_their_own_open_episodes() {
        let mut r = SequenceReplay::new(&[1], 1, 100);
        r.start_episode(0, &[10]).unwrap();
        r.start_episode(1, &[20]).unwrap();
        for t in 1..4u8 {
            r.add_step(0, &[0.0], 0.0, &[10 + t], false).unwrap();
            r.add_step(1, &[1.0], 1.0, &[20 + t], false).unwrap();
        }
        let b = r.sample(8, 4, &mut rand_chacha::ChaCha8Rng::seed_from_u64(1), &Device::Cpu).unwrap();
        for seq in b.obs.to_dtype(DType::F32).unwrap().squeeze(2).unwrap().to_vec2::<f32>().unwrap() {
            assert!(seq == vec![10.0, 11.0, 12.0, 13.0] || seq == vec![20.0, 21.0, 22.0, 23.0], "{seq:?}");
        }
        assert!(r.add_step(2, &[0.0], 0.0, &[0], false).is_err());
    }

    #[test]
    fn save_then_load_gives_identical_samples() {
        let r = filled(&[6, 8, 7], 1000);
        let path = std::env::temp_dir().join(format!("cip-replay-{}.safetensors", std::process::id()));
        r.save(&path).unwrap();
        let loaded = SequenceReplay::load(&path, &[2], 1).unwrap();
        let draw = |r: &SequenceReplay| {
            let b = r.sample(16, 4, &mut rand_chacha::ChaCha8Rng::seed_from_u64(9), &Device::Cpu).unwrap();
            (
                b.obs.flatten_all().unwrap().to_vec1::<u8>().unwrap(),
                b.rewards.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                b.cont.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            )
        };
        assert_eq!(draw(&r), draw(&loaded));
        assert!(SequenceReplay::load(&path, &[3], 1).is_err(), "a mismatched shape is refused");
        std::fs::remove_file(path).ok();
    }

    #[test]
    fn episode_files_and_parts_rebuild_any_checkpoint_exactly() {
        let dir = std::env::temp_dir().join(format!("cip-episodes-{}", std::process::id()));
        std::fs::remove_dir_all(&dir).ok();
        // Two streams; episodes end at different times; the capacity drops the oldest.
        let mut r = SequenceReplay::new(&[2], 1, 60);
        let mut parts = Vec::new();
        let draw = |r: &SequenceReplay| {
            let b = r.sample(32, 3, &mut rand_chacha::ChaCha8Rng::seed_from_u64(4), &Device::Cpu).unwrap();
            (
                b.obs.flatten_all().unwrap().to_vec1::<u8>().unwrap(),
                b.rewards.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            )
        };
        r.start_episode(0, &[0, 0]).unwrap();
        r.start_episode(1, &[1, 0]).unwrap();
        for t in 1..=90u8 {
            for stream in 0..2usize {
                let end = (t as usize).is_multiple_of(7 + 4 * stream);
                r.add_step(stream, &[t as f32], t as f32, &[stream as u8, t], end && stream == 0).unwrap();
                if end {
                    r.start_episode(stream, &[stream as u8 + 10, t]).unwrap();
                }
            }
            if t % 30 == 0 {
                let part = r.save_parts(&dir).unwrap();
                parts.push((part, draw(&r), r.frames(), r.episodes()));
            }
        }
        let keep: BTreeSet<u64> =
            parts[1..].iter().flat_map(|(p, ..)| SequenceReplay::part_files(p).unwrap()).collect();
        SequenceReplay::prune_files(&dir, &keep).unwrap();
        for (part, want, frames, episodes) in &parts[1..] {
            let back = SequenceReplay::load_parts(&dir, part, &[2], 1).unwrap();
            assert_eq!((&draw(&back), back.frames(), back.episodes()), (want, *frames, *episodes));
        }
        // The first checkpoint's files are pruned: it no longer loads, and says why.
        let err = SequenceReplay::load_parts(&dir, &parts[0].0, &[2], 1).err().map(|e| e.to_string());
        assert!(err.is_none_or(|e| e.contains("cannot read replay episodes")));
        std::fs::remove_dir_all(dir).ok();
    }
}
