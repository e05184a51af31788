//! Checkpoints: named tensors in safetensors files plus a JSON state, written
//! into a temporary directory and renamed into place, the last k kept. Loading checks every
//! tensor's presence and shape before changing anything, so a truncated or mismatched
//! checkpoint is refused whole.

use std::collections::HashMap;
use std::fs;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};

use crate::error::{Error, Result};
use crate::nn::store::write_tensors;

/// Write `checkpoints/step_<step>/` under `run` with one safetensors file per entry of
/// `files` and `state.json`; keep the newest `keep`.
pub fn save(
    run: &Path,
    step: u64,
    files: &[(&str, HashMap<String, Tensor>)],
    state: &serde_json::Value,
    keep: usize,
) -> Result<PathBuf> {
    let root = run.join("checkpoints");
    let final_dir = root.join(format!("step_{step:010}"));
    let tmp = root.join(format!(".tmp-step_{step:010}"));
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
    }
    fs::create_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
    for (name, tensors) in files {
        if let Err(e) = write_tensors(tensors, &tmp.join(format!("{name}.safetensors"))) {
            fs::remove_dir_all(&tmp).ok(); // the previous checkpoint stays the latest
            return Err(e);
        }
    }
    fs::write(tmp.join("state.json"), serde_json::to_vec_pretty(state).map_err(|e| Error::Msg(e.to_string()))?)
        .map_err(|e| Error::io(&tmp, e))?;
    if final_dir.exists() {
        fs::remove_dir_all(&final_dir).map_err(|e| Error::io(&final_dir, e))?;
    }
    fs::rename(&tmp, &final_dir).map_err(|e| Error::io(&final_dir, e))?;
    let all = list(run)?;
    for old in all.iter().take(all.len().saturating_sub(keep)) {
        fs::remove_dir_all(old).map_err(|e| Error::io(old, e))?;
    }
    Ok(final_dir)
}

/// Finished checkpoints of a run, oldest first.
pub fn list(run: &Path) -> Result<Vec<PathBuf>> {
    let root = run.join("checkpoints");
    if !root.is_dir() {
        return Ok(Vec::new());
    }
    let mut dirs: Vec<PathBuf> = fs::read_dir(&root)
        .map_err(|e| Error::io(&root, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        // `step_N.unreadable` is a checkpoint set aside (see [`resumable`]).
        .filter(|p| {
            p.is_dir()
                && p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("step_") && !n.contains('.'))
        })
        .collect();
    dirs.sort();
    Ok(dirs)
}

pub fn latest(run: &Path) -> Result<PathBuf> {
    list(run)?
        .pop()
        .ok_or_else(|| Error::Msg(format!("{}: no checkpoint in {}/checkpoints", run.display(), run.display())))
}

/// Whether every file of the checkpoint in `dir` reads: its state.json and each
/// safetensors file, whole.
fn readable(dir: &Path) -> Result<()> {
    read_state(dir)?;
    for entry in fs::read_dir(dir).map_err(|e| Error::io(dir, e))?.flatten() {
        let path = entry.path();
        if path.extension().is_some_and(|e| e == "safetensors") {
            candle_core::safetensors::load(&path, &Device::Cpu)
                .map_err(|e| Error::Msg(format!("{}: cannot read checkpoint ({e})", path.display())))?;
        }
    }
    Ok(())
}

/// The checkpoint to resume from: the newest whose files all read. Each newer one that does
/// not is set aside as `step_N.unreadable` (never deleted), and said so on stderr (a sweep's
/// `train.log`). A readable checkpoint whose replay is gone (`has_replay`: a file of
/// `checkpoints/replay/` missing) cannot be resumed exactly, and is an error.
pub fn resumable(run: &Path, has_replay: impl Fn(&Path) -> bool) -> Result<PathBuf> {
    let mut set_aside = Vec::new();
    for dir in list(run)?.into_iter().rev() {
        match readable(&dir) {
            Ok(()) if has_replay(&dir) => {
                if !set_aside.is_empty() {
                    eprintln!("warning: resuming from {}, the newest checkpoint that reads", dir.display());
                }
                return Ok(dir);
            }
            Ok(()) => {
                return Err(Error::Msg(format!(
                    "{}: the newest checkpoint that reads, but its replay is gone (a file of checkpoints/replay/ is missing), so the run cannot go on exactly; the unreadable ones are kept as {}",
                    dir.display(),
                    set_aside.join(", ")
                )));
            }
            Err(e) => {
                let aside = (0..)
                    .map(|i| dir.with_extension(if i == 0 { "unreadable".into() } else { format!("unreadable.{i}") }))
                    .find(|p| !p.exists())
                    .expect("a free name");
                fs::rename(&dir, &aside).map_err(|err| Error::io(&aside, err))?;
                eprintln!("warning: {e}; the checkpoint is kept as {} and the one before it is tried", aside.display());
                set_aside.push(aside.display().to_string());
            }
        }
    }
    Err(Error::Msg(format!(
        "{}: no checkpoint reads{}",
        run.display(),
        if set_aside.is_empty() { String::new() } else { format!(" (kept as {})", set_aside.join(", ")) }
    )))
}

/// Read the tensors of one checkpoint file.
pub fn read(dir: &Path, name: &str) -> Result<HashMap<String, Tensor>> {
    let path = dir.join(format!("{name}.safetensors"));
    candle_core::safetensors::load(&path, &Device::Cpu)
        .map_err(|e| Error::Msg(format!("{}: cannot read checkpoint ({e})", path.display())))
}

/// Where the replay of the checkpoint at `step` is kept: beside the checkpoints, one file.
pub fn replay_path(run: &Path, step: u64) -> PathBuf {
    run.join("checkpoints").join(format!("replay_{step:010}.safetensors"))
}

/// Where a run's replay pieces are kept, shared by its checkpoints: a state run's row blocks,
/// a pixel run's episode files.
pub fn replay_dir(run: &Path) -> PathBuf {
    run.join("checkpoints").join("replay")
}

/// Remove every replay in the one-file form of older checkpoints but the one of the
/// checkpoint at `step`: once a run writes its replay in pieces, none is left.
pub fn prune_replays(run: &Path, step: u64) -> Result<()> {
    let keep = replay_path(run, step);
    let dir = run.join("checkpoints");
    for entry in fs::read_dir(&dir).map_err(|e| Error::io(&dir, e))?.flatten() {
        let name = entry.file_name().to_string_lossy().to_string();
        if name.starts_with("replay_") && entry.path() != keep {
            fs::remove_file(entry.path()).map_err(|e| Error::io(entry.path(), e))?;
        }
    }
    Ok(())
}

pub fn read_state(dir: &Path) -> Result<serde_json::Value> {
    let path = dir.join("state.json");
    let text = fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
    serde_json::from_str(&text).map_err(|e| Error::Msg(format!("{}: {e}", path.display())))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::params::Params;
    use crate::nn::store::{restore, weights};
    use candle_core::Device;

    fn params(seed: u64, width: usize) -> Params {
        let p = Params::new(seed);
        let vb = p.builder(&Device::Cpu);
        candle_nn::linear(3, width, vb.pp("net.fc")).unwrap();
        p
    }

    fn values(p: &Params) -> Vec<f32> {
        p.vars().iter().flat_map(|(_, v)| v.flatten_all().unwrap().to_vec1::<f32>().unwrap()).collect()
    }

    fn run_dir(tag: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("cip-ckpt-{tag}-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn round_trip_and_the_last_k_are_kept() {
        let dir = run_dir("rt");
        let a = params(0, 4);
        for step in [10, 20, 30] {
            save(&dir, step, &[("model", weights(&a))], &serde_json::json!({"step": step}), 2).unwrap();
        }
        let kept = list(&dir).unwrap();
        assert_eq!(kept.len(), 2);
        let b = params(1, 4);
        assert_ne!(values(&a), values(&b));
        let last = latest(&dir).unwrap();
        restore(&b, &read(&last, "model").unwrap(), &last).unwrap();
        assert_eq!(values(&a), values(&b));
        assert_eq!(read_state(&last).unwrap()["step"], 30);
        assert!(read(&last, "model").unwrap().contains_key("net.fc.weight"), "names stay readable");
        fs::remove_dir_all(dir).ok();
    }

    #[test]
    fn an_interrupted_write_leaves_the_previous_checkpoint_loadable() {
        let dir = run_dir("kill");
        let a = params(0, 4);
        save(&dir, 10, &[("model", weights(&a))], &serde_json::json!({}), 3).unwrap();
        // A writer killed mid-way leaves only a temporary directory with a truncated file.
        let tmp = dir.join("checkpoints/.tmp-step_0000000020");
        fs::create_dir_all(&tmp).unwrap();
        let bytes = fs::read(dir.join("checkpoints/step_0000000010/model.safetensors")).unwrap();
        fs::write(tmp.join("model.safetensors"), &bytes[..bytes.len() / 2]).unwrap();
        let last = latest(&dir).unwrap();
        assert!(last.ends_with("step_0000000010"));
        restore(&params(1, 4), &read(&last, "model").unwrap(), &last).unwrap();
        fs::remove_dir_all(dir).ok();
    }

    #[test]
    fn a_write_that_fails_names_the_file() {
        // A parent that is a file refuses the write, as a full disk would, with an OS error
        // that names no path.
        let dir = run_dir("unwritable");
        fs::write(dir.join("plain"), b"").unwrap();
        let path = dir.join("plain/model.safetensors");
        let err = write_tensors(&weights(&params(0, 4)), &path).unwrap_err().to_string();
        assert!(err.starts_with(&format!("{}: cannot write", path.display())), "{err}");
        fs::remove_dir_all(dir).ok();
    }

    #[test]
    fn truncated_and_mismatched_checkpoints_are_refused_and_load_nothing() {
        let dir = run_dir("bad");
        save(&dir, 10, &[("model", weights(&params(0, 4)))], &serde_json::json!({}), 3).unwrap();
        let last = latest(&dir).unwrap();
        let other = params(1, 5);
        let before = values(&other);
        let err = restore(&other, &read(&last, "model").unwrap(), &last).unwrap_err().to_string();
        assert!(err.contains("net.fc") && err.contains("shape"), "{err}");
        assert_eq!(values(&other), before, "nothing was half-loaded");
        let file = last.join("model.safetensors");
        let bytes = fs::read(&file).unwrap();
        fs::write(&file, &bytes[..bytes.len() - 7]).unwrap();
        let err = read(&last, "model").unwrap_err().to_string();
        assert!(err.contains("cannot read checkpoint") && err.contains("model.safetensors"), "{err}");
        fs::remove_dir_all(dir).ok();
    }
}
