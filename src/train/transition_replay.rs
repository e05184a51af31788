//! Transition replay for state-vector agents: (s, a, r, s', terminal) rows in
//! a ring buffer of fixed capacity, sampled uniformly with a seeded RNG.
//!
//! On disk the rows live in blocks of [`BLOCK`] consecutive rows (`rows_<k>.safetensors` in
//! the run's `checkpoints/replay/`), each written once, when it is complete, and the rows
//! after the last complete block go into the checkpoint itself. A checkpoint records its
//! [`ReplayMark`], which names the rows it holds, so any kept checkpoint, not only the
//! latest, can rebuild its replay exactly, and a checkpoint writes only what is new.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use rand::Rng;

use serde::{Deserialize, Serialize};

use crate::agent::transitions::Transitions;
use crate::error::{Error, Result};
use crate::nn::store::write_tensors;

/// Rows per block file: 16384 rows of cheetah_run's 17 + 6 + 17 + 2 floats are 2.7 MB.
pub const BLOCK: u64 = 16384;

/// The rows a checkpoint's replay holds: the last `capacity` of the first `written`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ReplayMark {
    pub written: u64,
    pub capacity: u64,
}

impl ReplayMark {
    /// The first row held.
    fn first(self) -> u64 {
        self.written.saturating_sub(self.capacity)
    }

    /// The complete blocks whose rows it holds, some or all.
    pub fn blocks(self) -> std::ops::Range<u64> {
        self.first() / BLOCK..self.written / BLOCK
    }
}

fn block_path(dir: &Path, k: u64) -> std::path::PathBuf {
    dir.join(format!("rows_{k:08}.safetensors"))
}

pub struct TransitionReplay {
    state_dim: usize,
    action_dim: usize,
    capacity: usize,
    s: Vec<f32>,
    a: Vec<f32>,
    r: Vec<f32>,
    s_next: Vec<f32>,
    cont: Vec<f32>,
    /// Rows written so far (the ring's write position is `written % capacity`).
    written: usize,
}

impl TransitionReplay {
    pub fn new(state_dim: usize, action_dim: usize, capacity: usize) -> Self {
        TransitionReplay {
            state_dim,
            action_dim,
            capacity,
            s: Vec::new(),
            a: Vec::new(),
            r: Vec::new(),
            s_next: Vec::new(),
            cont: Vec::new(),
            written: 0,
        }
    }

    pub fn len(&self) -> usize {
        self.written.min(self.capacity)
    }

    pub fn is_empty(&self) -> bool {
        self.written == 0
    }

    pub fn push(&mut self, s: &[f32], a: &[f32], r: f32, s_next: &[f32], terminal: bool) {
        let (sd, ad) = (self.state_dim, self.action_dim);
        let cont = if terminal { 0.0 } else { 1.0 };
        if self.written < self.capacity {
            self.s.extend_from_slice(s);
            self.a.extend_from_slice(a);
            self.r.push(r);
            self.s_next.extend_from_slice(s_next);
            self.cont.push(cont);
        } else {
            let i = self.written % self.capacity;
            self.s[i * sd..(i + 1) * sd].copy_from_slice(s);
            self.a[i * ad..(i + 1) * ad].copy_from_slice(a);
            self.r[i] = r;
            self.s_next[i * sd..(i + 1) * sd].copy_from_slice(s_next);
            self.cont[i] = cont;
        }
        self.written += 1;
    }

    /// Every row and the write position, in one safetensors file: the format of checkpoints
    /// written before the blocks, which [`TransitionReplay::load`] still reads.
    #[cfg(test)]
    pub fn save(&self, path: &Path) -> Result<()> {
        let (n, cpu) = (self.len(), Device::Cpu);
        let mut t = HashMap::new();
        t.insert("s".to_string(), Tensor::from_slice(&self.s, (n, self.state_dim), &cpu)?);
        t.insert("a".to_string(), Tensor::from_slice(&self.a, (n, self.action_dim), &cpu)?);
        t.insert("r".to_string(), Tensor::from_slice(&self.r, n, &cpu)?);
        t.insert("s_next".to_string(), Tensor::from_slice(&self.s_next, (n, self.state_dim), &cpu)?);
        t.insert("cont".to_string(), Tensor::from_slice(&self.cont, n, &cpu)?);
        t.insert("written".to_string(), Tensor::new(&[self.written as i64, self.capacity as i64], &cpu)?);
        let tmp = path.with_extension("safetensors.tmp");
        if let Err(e) = write_tensors(&t, &tmp) {
            std::fs::remove_file(&tmp).ok();
            return Err(e);
        }
        std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
    }

    /// A replay in one file, as checkpoints before the blocks kept it, checked against the
    /// run's sizes.
    pub fn load(path: &Path, state_dim: usize, action_dim: usize) -> Result<Self> {
        let t = candle_core::safetensors::load(path, &Device::Cpu)
            .map_err(|e| Error::Msg(format!("{}: not a replay file: {e}", path.display())))?;
        let get = |k: &str| t.get(k).ok_or_else(|| Error::Msg(format!("{}: replay file has no {k}", path.display())));
        if get("s")?.dim(1)? != state_dim || get("a")?.dim(1)? != action_dim {
            return Err(Error::Msg(format!(
                "{}: replay holds states of {} and actions of {}, this run has {state_dim} and {action_dim}",
                path.display(),
                get("s")?.dim(1)?,
                get("a")?.dim(1)?
            )));
        }
        let flat = |k: &str| -> Result<Vec<f32>> { Ok(get(k)?.flatten_all()?.to_vec1::<f32>()?) };
        let counts = get("written")?.to_vec1::<i64>()?;
        Ok(TransitionReplay {
            state_dim,
            action_dim,
            capacity: counts[1] as usize,
            s: flat("s")?,
            a: flat("a")?,
            r: flat("r")?,
            s_next: flat("s_next")?,
            cont: flat("cont")?,
            written: counts[0] as usize,
        })
    }

    fn mark(&self) -> ReplayMark {
        ReplayMark { written: self.written as u64, capacity: self.capacity as u64 }
    }

    /// Rows `from..to` (absolute indices, all held) as tensors, with `first` = from.
    fn rows(&self, from: u64, to: u64) -> Result<HashMap<String, Tensor>> {
        let (sd, ad, cpu) = (self.state_dim, self.action_dim, Device::Cpu);
        let slots: Vec<usize> = (from..to).map(|k| k as usize % self.capacity).collect();
        let gather =
            |v: &[f32], d: usize| -> Vec<f32> { slots.iter().flat_map(|&i| &v[i * d..(i + 1) * d]).copied().collect() };
        let n = slots.len();
        Ok(HashMap::from([
            ("s".to_string(), Tensor::from_vec(gather(&self.s, sd), (n, sd), &cpu)?),
            ("a".to_string(), Tensor::from_vec(gather(&self.a, ad), (n, ad), &cpu)?),
            ("r".to_string(), Tensor::from_vec(gather(&self.r, 1), n, &cpu)?),
            ("s_next".to_string(), Tensor::from_vec(gather(&self.s_next, sd), (n, sd), &cpu)?),
            ("cont".to_string(), Tensor::from_vec(gather(&self.cont, 1), n, &cpu)?),
            ("first".to_string(), Tensor::new(&[from as i64], &cpu)?),
        ]))
    }

    /// Write every complete block not yet in `dir`, and return the mark and the rows after
    /// the last complete block, which go into the checkpoint.
    pub fn save_blocks(&self, dir: &Path) -> Result<(ReplayMark, HashMap<String, Tensor>)> {
        let mark = self.mark();
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        for k in mark.blocks() {
            let path = block_path(dir, k);
            if !path.exists() {
                let tmp = path.with_extension("safetensors.tmp");
                write_tensors(&self.rows((k * BLOCK).max(mark.first()), (k + 1) * BLOCK)?, &tmp)?;
                std::fs::rename(&tmp, &path).map_err(|e| Error::io(&path, e))?;
            }
        }
        let tail_from = (mark.written / BLOCK * BLOCK).max(mark.first());
        Ok((mark, self.rows(tail_from, mark.written)?))
    }

    /// Whether `dir` holds every block `mark` needs.
    pub fn has_blocks(dir: &Path, mark: ReplayMark) -> bool {
        mark.blocks().all(|k| block_path(dir, k).exists())
    }

    /// The replay of `mark`: its blocks from `dir`, then the checkpoint's `tail`.
    pub fn load_blocks(
        dir: &Path,
        tail: &HashMap<String, Tensor>,
        mark: ReplayMark,
        state_dim: usize,
        action_dim: usize,
    ) -> Result<Self> {
        let (written, capacity) = (mark.written as usize, mark.capacity as usize);
        let held = written.min(capacity);
        let mut replay = TransitionReplay {
            state_dim,
            action_dim,
            capacity,
            s: vec![0.0; held * state_dim],
            a: vec![0.0; held * action_dim],
            r: vec![0.0; held],
            s_next: vec![0.0; held * state_dim],
            cont: vec![0.0; held],
            written,
        };
        let mut filled = 0;
        for k in mark.blocks() {
            let path = block_path(dir, k);
            let block = candle_core::safetensors::load(&path, &Device::Cpu)
                .map_err(|e| Error::Msg(format!("{}: cannot read replay block ({e})", path.display())))?;
            filled += replay.put(&block, mark).map_err(|e| Error::Msg(format!("{}: {e}", path.display())))?;
        }
        filled += replay.put(tail, mark).map_err(|e| Error::Msg(format!("checkpoint replay_tail: {e}")))?;
        if filled != held {
            return Err(Error::Msg(format!("replay: its pieces hold {filled} of the checkpoint's {held} rows")));
        }
        Ok(replay)
    }

    /// Copy the rows of `piece` that `mark` holds into their ring slots; how many.
    fn put(&mut self, piece: &HashMap<String, Tensor>, mark: ReplayMark) -> Result<usize> {
        let get = |k: &str| piece.get(k).ok_or_else(|| Error::Msg(format!("no {k}")));
        let (sd, ad) = (self.state_dim, self.action_dim);
        if get("s")?.dim(1)? != sd || get("a")?.dim(1)? != ad {
            return Err(Error::Msg(format!(
                "rows of states {} and actions {}, this run has {sd} and {ad}",
                get("s")?.dim(1)?,
                get("a")?.dim(1)?
            )));
        }
        let flat = |k: &str| -> Result<Vec<f32>> { Ok(get(k)?.flatten_all()?.to_vec1::<f32>()?) };
        let (s, a, r, s_next, cont) = (flat("s")?, flat("a")?, flat("r")?, flat("s_next")?, flat("cont")?);
        let first = get("first")?.to_vec1::<i64>()?[0] as u64;
        let mut n = 0;
        for (j, k) in
            (first..first + r.len() as u64).enumerate().filter(|(_, k)| (mark.first()..mark.written).contains(k))
        {
            let i = k as usize % self.capacity;
            self.s[i * sd..(i + 1) * sd].copy_from_slice(&s[j * sd..(j + 1) * sd]);
            self.a[i * ad..(i + 1) * ad].copy_from_slice(&a[j * ad..(j + 1) * ad]);
            self.s_next[i * sd..(i + 1) * sd].copy_from_slice(&s_next[j * sd..(j + 1) * sd]);
            (self.r[i], self.cont[i]) = (r[j], cont[j]);
            n += 1;
        }
        Ok(n)
    }

    /// Remove every block outside `keep`: those below the oldest kept checkpoint's, and those
    /// past the current mark (written by a run beyond a checkpoint that was given up).
    pub fn prune_blocks(dir: &Path, keep: std::ops::Range<u64>) -> Result<()> {
        let Ok(entries) = std::fs::read_dir(dir) else { return Ok(()) };
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().to_string();
            let k = name
                .strip_prefix("rows_")
                .and_then(|n| n.strip_suffix(".safetensors"))
                .and_then(|n| n.parse::<u64>().ok());
            if k.is_some_and(|k| !keep.contains(&k)) {
                std::fs::remove_file(entry.path()).map_err(|e| Error::io(entry.path(), e))?;
            }
        }
        Ok(())
    }

    pub fn sample(&self, batch: usize, rng: &mut impl Rng, device: &Device) -> Result<Transitions> {
        let n = self.len();
        let (sd, ad) = (self.state_dim, self.action_dim);
        let idx: Vec<usize> = (0..batch).map(|_| rng.random_range(0..n)).collect();
        let gather = |v: &[f32], d: usize| -> Vec<f32> {
            idx.iter().flat_map(|&i| v[i * d..(i + 1) * d].iter().copied()).collect()
        };
        Ok(Transitions {
            s: Tensor::from_vec(gather(&self.s, sd), (batch, sd), device)?,
            a: Tensor::from_vec(gather(&self.a, ad), (batch, ad), device)?,
            r: Tensor::from_vec(gather(&self.r, 1), batch, device)?,
            s_next: Tensor::from_vec(gather(&self.s_next, sd), (batch, sd), device)?,
            cont: Tensor::from_vec(gather(&self.cont, 1), batch, device)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    impl TransitionReplay {
        /// The row `i` (0 = oldest still held) as (s, a, r).
        pub fn row(&self, i: usize) -> (&[f32], &[f32], f32) {
            let start = if self.written > self.capacity { self.written % self.capacity } else { 0 };
            let j = (start + i) % self.capacity;
            let (sd, ad) = (self.state_dim, self.action_dim);
            (&self.s[j * sd..(j + 1) * sd], &self.a[j * ad..(j + 1) * ad], self.r[j])
        }
    }

    #[test]
    fn the_ring_keeps_the_newest_rows_and_samples_whole_transitions() {
        let mut replay = TransitionReplay::new(2, 1, 3);
        for k in 0..5 {
            let k = k as f32;
            replay.push(&[k, k], &[k], k, &[k + 1.0, k + 1.0], k == 4.0);
        }
        assert_eq!(replay.len(), 3);
        assert_eq!(replay.row(0), (&[2.0f32, 2.0][..], &[2.0f32][..], 2.0));
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let b = replay.sample(16, &mut rng, &Device::Cpu).unwrap();
        let (s, s1, r, c) = (
            b.s.to_vec2::<f32>().unwrap(),
            b.s_next.to_vec2::<f32>().unwrap(),
            b.r.to_vec1::<f32>().unwrap(),
            b.cont.to_vec1::<f32>().unwrap(),
        );
        for i in 0..16 {
            assert!(s[i][0] >= 2.0 && s1[i][0] == s[i][0] + 1.0 && r[i] == s[i][0]);
            assert_eq!(c[i] == 0.0, s[i][0] == 4.0);
        }
    }

    #[test]
    fn save_then_load_gives_the_same_ring_and_samples() {
        let mut replay = TransitionReplay::new(2, 1, 3);
        for k in 0..5 {
            let k = k as f32;
            replay.push(&[k, -k], &[k / 2.0], k, &[k + 1.0, k], k == 4.0);
        }
        let path = std::env::temp_dir().join(format!("cip-transitions-{}.safetensors", std::process::id()));
        replay.save(&path).unwrap();
        let mut back = TransitionReplay::load(&path, 2, 1).unwrap();
        back.push(&[9.0, 9.0], &[9.0], 9.0, &[9.0, 9.0], false);
        replay.push(&[9.0, 9.0], &[9.0], 9.0, &[9.0, 9.0], false);
        assert_eq!((back.len(), back.row(0), back.row(2)), (replay.len(), replay.row(0), replay.row(2)));
        let draw = |r: &TransitionReplay| {
            let b = r.sample(8, &mut rand_chacha::ChaCha8Rng::seed_from_u64(3), &Device::Cpu).unwrap();
            (b.s.to_vec2::<f32>().unwrap(), b.cont.to_vec1::<f32>().unwrap())
        };
        assert_eq!(draw(&back), draw(&replay));
        assert!(TransitionReplay::load(&path, 3, 1).err().unwrap().to_string().contains("states of 2"));
        std::fs::remove_file(path).ok();
    }

    #[test]
    fn blocks_and_a_tail_rebuild_any_checkpoint_exactly() {
        let dir = std::env::temp_dir().join(format!("cip-blocks-{}", std::process::id()));
        std::fs::remove_dir_all(&dir).ok();
        let capacity = (2 * BLOCK + BLOCK / 2) as usize;
        let mut replay = TransitionReplay::new(2, 1, capacity);
        let mut marks = Vec::new();
        // Checkpoints before and after the ring wraps, one not on a block boundary.
        for stop in [BLOCK / 3, 2 * BLOCK + 5, 4 * BLOCK + 17] {
            while (replay.written as u64) < stop {
                let k = replay.written as f32;
                replay.push(&[k, -k], &[k / 7.0], k, &[k + 1.0, k], replay.written.is_multiple_of(11));
            }
            let (mark, tail) = replay.save_blocks(&dir).unwrap();
            let mut sampled = rand_chacha::ChaCha8Rng::seed_from_u64(1);
            let want = replay.sample(64, &mut sampled, &Device::Cpu).unwrap();
            marks.push((mark, tail, want.s.to_vec2::<f32>().unwrap(), want.cont.to_vec1::<f32>().unwrap()));
        }
        let (last, oldest) = (marks[2].0, marks[1].0);
        TransitionReplay::prune_blocks(&dir, oldest.blocks().start..last.blocks().end).unwrap();
        for (mark, tail, s, cont) in &marks[1..] {
            assert!(TransitionReplay::has_blocks(&dir, *mark));
            let back = TransitionReplay::load_blocks(&dir, tail, *mark, 2, 1).unwrap();
            let got = back.sample(64, &mut rand_chacha::ChaCha8Rng::seed_from_u64(1), &Device::Cpu).unwrap();
            assert_eq!((&got.s.to_vec2::<f32>().unwrap(), &got.cont.to_vec1::<f32>().unwrap()), (s, cont));
            assert_eq!((back.len(), back.written), ((mark.written as usize).min(capacity), mark.written as usize));
        }
        // Blocks past an earlier mark go: a run resumed from it writes them again.
        TransitionReplay::prune_blocks(&dir, oldest.blocks()).unwrap();
        assert!(!TransitionReplay::has_blocks(&dir, last) && TransitionReplay::has_blocks(&dir, oldest));
        // A missing piece is an error, not a shorter replay.
        let err = TransitionReplay::load_blocks(&dir, &HashMap::new(), last, 2, 1).err().unwrap().to_string();
        assert!(err.contains("cannot read replay block"), "{err}");
        std::fs::remove_dir_all(dir).ok();
    }
}
