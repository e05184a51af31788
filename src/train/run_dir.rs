//! The run directory: the resolved config, metrics as JSON lines, CSV and
//! TensorBoard events, and checkpoints. An existing run is never overwritten without `--force`.

use std::fs::{self, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::config::Config;
use crate::error::{Error, Result};
use crate::train::files::write_atomic;
use crate::train::tensorboard::{EventWriter, Summary};

use crate::train::row::{parse_row, Row};

pub struct RunDir {
    pub path: PathBuf,
    rows: Vec<Row>,
    events: EventWriter,
    _lock: RunLock,
}

/// One process per run directory: an exclusive flock(2) on `<run>/.lock`, which names its
/// holder (pid and host). The kernel drops the lock with the process, however it ends, so a
/// run killed with SIGKILL resumes without any cleanup.
pub struct RunLock {
    _file: fs::File,
}

/// This machine's name, for the lock file.
fn hostname() -> String {
    let mut buf = [0u8; 256];
    // SAFETY: gethostname(2) writes at most buf.len() bytes into a buffer we own.
    let ok = unsafe { libc::gethostname(buf.as_mut_ptr().cast(), buf.len()) } == 0;
    let end = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
    if ok {
        String::from_utf8_lossy(&buf[..end]).into_owned()
    } else {
        "an unknown host".into()
    }
}

impl RunLock {
    /// Take the lock of the run at `run` (which must exist), or say who holds it.
    pub fn take(run: &Path) -> Result<RunLock> {
        use std::os::fd::AsRawFd;
        let path = run.join(".lock");
        let mut file = OpenOptions::new()
            .create(true)
            .truncate(false)
            .read(true)
            .write(true)
            .open(&path)
            .map_err(|e| Error::io(&path, e))?;
        // SAFETY: flock(2) on the open descriptor `file` owns; LOCK_NB makes it fail at once.
        if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
            let holder = fs::read_to_string(&path).unwrap_or_default();
            return Err(Error::Msg(format!(
                "{}: the run is in use by {} (a cip train, eval or sweep task); wait for it to end or stop it",
                run.display(),
                if holder.trim().is_empty() { "another process" } else { holder.trim() }
            )));
        }
        file.set_len(0).map_err(|e| Error::io(&path, e))?;
        write!(file, "pid {} on {}", std::process::id(), hostname()).map_err(|e| Error::io(&path, e))?;
        Ok(RunLock { _file: file })
    }
}

/// UTC time as YYYYmmdd-HHMMSS.
fn timestamp() -> String {
    let secs =
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0) as i64;
    let (days, rem) = (secs.div_euclid(86400), secs.rem_euclid(86400));
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!("{year:04}{month:02}{day:02}-{:02}{:02}{:02}", rem / 3600, rem % 3600 / 60, rem % 60)
}

impl RunDir {
    /// `runs/<preset>-<task>-<timestamp>`, or `logdir`.
    pub fn default_path(cfg: &Config) -> PathBuf {
        PathBuf::from("runs").join(format!("{}-{}-{}", cfg.name, cfg.env.task.replace('/', "_"), timestamp()))
    }

    /// A new run: refuses a non-empty directory unless `force`, which clears it first.
    pub fn create(cfg: &Config, logdir: Option<&Path>, force: bool) -> Result<RunDir> {
        let path = logdir.map(Path::to_path_buf).unwrap_or_else(|| Self::default_path(cfg));
        let occupied = path.is_dir() && fs::read_dir(&path).map_err(|e| Error::io(&path, e))?.next().is_some();
        if occupied && !force {
            return Err(Error::Msg(format!(
                "run directory {} already holds a run; choose another --logdir, or pass --force to overwrite it",
                path.display()
            )));
        }
        if occupied {
            // Never clear a run another process is writing.
            let held = RunLock::take(&path)?;
            fs::remove_dir_all(&path).map_err(|e| Error::io(&path, e))?;
            drop(held);
        }
        fs::create_dir_all(path.join("checkpoints")).map_err(|e| Error::io(&path, e))?;
        let lock = RunLock::take(&path)?;
        let events = EventWriter::create(&path)?;
        let run = RunDir { path, rows: Vec::new(), events, _lock: lock };
        write_atomic(&run.path.join("config.toml"), cfg.to_toml()?.as_bytes())?;
        Ok(run)
    }

    /// Reopen the run at `path` to continue it from a checkpoint at `env_steps`: rows logged
    /// after it (by the run that died), and a last row torn by a kill mid-write, are dropped
    /// from metrics.jsonl, metrics.csv and the TensorBoard events, as the resumed run logs
    /// them again (TensorBoard in a new events file).
    pub fn resume(path: &Path, env_steps: u64, lock: RunLock) -> Result<RunDir> {
        let jsonl = path.join("metrics.jsonl");
        let text =
            if jsonl.exists() { fs::read_to_string(&jsonl).map_err(|e| Error::io(&jsonl, e))? } else { String::new() };
        let lines: Vec<&str> = text.lines().collect();
        let mut rows = Vec::new();
        for (i, line) in lines.iter().enumerate() {
            let row = match parse_row(line) {
                Ok(row) => row,
                // Only the last line can be cut short by a kill.
                Err(_) if i + 1 == lines.len() && !text.ends_with('\n') => break,
                Err(e) => return Err(Error::Msg(format!("{}:{}: {e}", jsonl.display(), i + 1))),
            };
            if row.get("env_steps").is_some_and(|&s| s as u64 > env_steps) {
                break;
            }
            rows.push(row);
        }
        let kept: String = rows.iter().map(|r| serde_json::to_string(r).expect("plain numbers") + "\n").collect();
        write_atomic(&jsonl, kept.as_bytes())?;
        crate::train::tensorboard::truncate_events(path, env_steps as i64)?;
        let events = EventWriter::create(path)?;
        let run = RunDir { path: path.to_path_buf(), rows, events, _lock: lock };
        run.write_csv()?;
        Ok(run)
    }

    /// Start the run at `path` afresh with the config.toml it holds: what a `--resume` finds
    /// where no checkpoint was written yet (a requeued task that died early). What a run
    /// writes is cleared; the config, and logs that others write there, stay.
    pub fn restart(path: &Path, lock: RunLock) -> Result<RunDir> {
        let written = |name: &str| {
            ["metrics.jsonl", "metrics.csv", "causal.jsonl", "plots", "videos", "checkpoints", "probe.json"]
                .contains(&name)
                || name.starts_with("events.out.tfevents")
        };
        for entry in fs::read_dir(path).map_err(|e| Error::io(path, e))?.flatten() {
            let p = entry.path();
            if !written(&entry.file_name().to_string_lossy()) {
                continue;
            }
            if p.is_dir() { fs::remove_dir_all(&p) } else { fs::remove_file(&p) }.map_err(|e| Error::io(&p, e))?;
        }
        fs::create_dir_all(path.join("checkpoints")).map_err(|e| Error::io(path, e))?;
        let events = EventWriter::create(path)?;
        Ok(RunDir { path: path.to_path_buf(), rows: Vec::new(), events, _lock: lock })
    }

    /// `cip train --resume --set train.env_steps=N`: the run goes on past the length it was
    /// started with. The length is the one key a resumed run may change, the rest being the
    /// run's own; it must be past `at`, the latest checkpoint's env steps, and is written to
    /// the run's config.toml, so that a later resume or probe reads it.
    pub fn lengthen(path: &Path, sets: &[String], at: u64) -> Result<Config> {
        for s in sets {
            let key = s.split_once('=').map_or(s.as_str(), |(k, _)| k).trim();
            if key != "train.env_steps" {
                return Err(Error::config(
                    key,
                    "--resume continues a run with its own config; only train.env_steps (to lengthen it) can be --set",
                ));
            }
        }
        let file = path.join("config.toml");
        let cfg = Config::load(&file, sets)?;
        if cfg.train.env_steps as u64 <= at {
            return Err(Error::config(
                "train.env_steps",
                format!("{} is not past the latest checkpoint's {at} env steps", cfg.train.env_steps),
            ));
        }
        write_atomic(&file, cfg.to_toml()?.as_bytes())?;
        Ok(cfg)
    }

    /// Append a row to metrics.jsonl, rewrite metrics.csv (columns: the union of keys), and
    /// write every value to TensorBoard at step `env_steps` (or the row's index).
    pub fn log(&mut self, row: Row) -> Result<()> {
        let step = row.get("env_steps").map(|&s| s as i64).unwrap_or(self.rows.len() as i64);
        let scalars: Vec<(&str, Summary)> = row.iter().map(|(k, &v)| (k.as_str(), Summary::Scalar(v as f32))).collect();
        self.events.write(step, &scalars)?;
        let line = serde_json::to_string(&row).map_err(|e| Error::Msg(e.to_string()))?;
        let jsonl = self.path.join("metrics.jsonl");
        let mut f = OpenOptions::new().create(true).append(true).open(&jsonl).map_err(|e| Error::io(&jsonl, e))?;
        writeln!(f, "{line}").map_err(|e| Error::io(&jsonl, e))?;
        self.rows.push(row);
        self.write_csv()?;
        self.plot()
    }

    /// metrics.csv anew from the rows: the union of their keys as columns.
    fn write_csv(&self) -> Result<()> {
        let mut columns: Vec<&String> = self.rows.iter().flat_map(|r| r.keys()).collect();
        columns.sort();
        columns.dedup();
        let mut csv = columns.iter().map(|c| c.as_str()).collect::<Vec<_>>().join(",") + "\n";
        for r in &self.rows {
            csv += &columns
                .iter()
                .map(|c| r.get(*c).map(|v| v.to_string()).unwrap_or_default())
                .collect::<Vec<_>>()
                .join(",");
            csv.push('\n');
        }
        write_atomic(&self.path.join("metrics.csv"), csv.as_bytes())
    }

    /// An image in `plots/<name>.png` and in TensorBoard under `name` at `step`.
    pub fn log_image(&mut self, name: &str, step: u64, image: &image::RgbImage) -> Result<()> {
        let dir = self.path.join("plots");
        fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        let mut png = Vec::new();
        image
            .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .map_err(|e| Error::Msg(format!("{name}: {e}")))?;
        write_atomic(&dir.join(format!("{name}.png")), &png)?;
        self.events
            .write(step as i64, &[(name, Summary::Png { width: image.width(), height: image.height(), png: &png })])
    }

    /// `plots/learning_curves.png`: the return first, then the other curves by group.
    fn plot(&self) -> Result<()> {
        let dir = self.path.join("plots");
        std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        let page = crate::train::curve_page::page(&self.rows);
        crate::train::plots::curve_page(&dir.join("learning_curves.png"), "env steps", &page)
    }
}

/// The resolved config of a run directory.
pub fn run_config(run: &Path) -> Result<Config> {
    let path = run.join("config.toml");
    if !path.is_file() {
        return Err(Error::Msg(format!(
            "{}: not a run directory (it has no config.toml; `cip train --logdir` writes one)",
            run.display()
        )));
    }
    let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
    let table =
        toml::from_str(&text).map_err(|e| Error::Config { key: path.display().to_string(), message: e.to_string() })?;
    Config::from_saved_run(table)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timestamps_look_like_dates() {
        let t = timestamp();
        assert_eq!(t.len(), 15);
        assert!(t.starts_with("20") && t.as_bytes()[8] == b'-');
    }

    #[test]
    fn a_non_finite_value_is_written_as_null_and_read_back_as_nan() {
        let dir = std::env::temp_dir().join(format!("cip-nan-{}", std::process::id()));
        let mut run = RunDir::create(&Config::default(), Some(&dir), true).unwrap();
        run.log([("env_steps".to_string(), 10.0), ("loss".to_string(), f64::NAN)].into()).unwrap();
        run.log([("env_steps".to_string(), 20.0), ("loss".to_string(), 1.5)].into()).unwrap();
        let text = fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
        assert!(text.starts_with("{\"env_steps\":10.0,\"loss\":null}"), "{text}");
        // The run holds its directory's lock until it is dropped.
        let held = RunLock::take(&dir).err().unwrap().to_string();
        assert!(held.contains(&format!("in use by pid {} on ", std::process::id())), "{held}");
        drop(run);
        let resumed = RunDir::resume(&dir, 10, RunLock::take(&dir).unwrap()).unwrap();
        assert_eq!(resumed.rows.len(), 1);
        assert!(resumed.rows[0]["loss"].is_nan());
        fs::remove_dir_all(dir).ok();
    }

    #[test]
    fn an_existing_run_is_not_overwritten_without_force() {
        let dir = std::env::temp_dir().join(format!("cip-run-{}", std::process::id()));
        let cfg = Config::default();
        let mut run = RunDir::create(&cfg, Some(&dir), false).unwrap();
        run.log([("step".to_string(), 1.0)].into()).unwrap();
        run.log([("step".to_string(), 2.0), ("loss".to_string(), 0.5)].into()).unwrap();
        assert_eq!(fs::read_to_string(dir.join("metrics.csv")).unwrap(), "loss,step\n,1\n0.5,2\n");
        let err = RunDir::create(&cfg, Some(&dir), false).err().unwrap();
        assert!(err.to_string().contains("--force") && dir.join("metrics.jsonl").exists());
        // Not even --force clears a run that is in progress.
        let err = RunDir::create(&cfg, Some(&dir), true).err().unwrap();
        assert!(err.to_string().contains("in use by pid") && dir.join("metrics.jsonl").exists());
        drop(run);
        RunDir::create(&cfg, Some(&dir), true).unwrap();
        assert!(!dir.join("metrics.jsonl").exists());
        fs::remove_dir_all(dir).ok();
    }
}
