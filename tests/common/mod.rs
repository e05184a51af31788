//! What the integration tests share: the tiny state-mode settings, reading a run's metrics
//! without the columns that time it, and finding its TensorBoard files. Each test crate uses
//! part of it.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use serde_json::{Map, Value};

/// A state run shrunk to seconds on `configs/state/cpu.toml`: small networks and batches,
/// 300 random steps, a row every 200 env steps, one evaluation episode. Each test adds its
/// length and schedule (a later `--set` of the same key wins).
pub const TINY_STATE: &[&str] = &[
    "--set",
    "train.prefill=300",
    "--set",
    "train.batch=32",
    "--set",
    "train.log_every=200",
    "--set",
    "eval.episodes=1",
    "--set",
    "sac.hidden=[32, 32]",
];

/// Columns that time a run rather than compute it, besides the `time_<phase>_s` split.
pub const WALL_CLOCK: &[&str] = &["wall_s", "updates_per_s", "env_steps_per_s"];

/// Whether a metrics column times the run rather than computes it.
pub fn is_wall_clock(key: &str) -> bool {
    WALL_CLOCK.contains(&key) || key.starts_with("time_")
}

/// The rows of a metrics file without the wall-clock columns ([`is_wall_clock`]).
pub fn rows_of(path: &Path) -> Vec<Map<String, Value>> {
    std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .lines()
        .map(|l| {
            let mut row: Map<String, Value> = serde_json::from_str(l).unwrap();
            row.retain(|k, _| !is_wall_clock(k));
            row
        })
        .collect()
}

/// A run directory's metrics.jsonl, as [`rows_of`] reads it.
pub fn rows(dir: &Path) -> Vec<Map<String, Value>> {
    rows_of(&dir.join("metrics.jsonl"))
}

/// A run's TensorBoard event files, oldest first.
pub fn event_files(dir: &Path) -> Vec<PathBuf> {
    let mut files: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.file_name().unwrap().to_string_lossy().starts_with("events.out.tfevents."))
        .collect();
    files.sort();
    files
}
