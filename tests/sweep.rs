//! `cip sweep --backend local` as a user runs it: the real binary, real runs through the
//! bridge. `cip sweep status` follows the runs; the same sweep launched beside a running one
//! leaves its runs alone. Ctrl-C stops the runs with their checkpoints, the same command then
//! finishes them, and once more skips them; a finished run's metrics are those of the same
//! run made alone.

mod common;

use common::{rows, TINY_STATE};

use std::path::Path;
use std::process::{Command, Output, Stdio};

/// A tiny SAC run on cartpole_swingup: two checkpoints in 1200 env steps.
/// Beside [`common::TINY_STATE`]: the task, length and schedule of every run here.
const TINY: &[&str] = &[
    "--set",
    "env.task=dmc_state/cartpole_swingup",
    "--set",
    "train.env_steps=1200",
    "--set",
    "train.checkpoint_every=600",
    "--set",
    "eval.every=600",
];

fn cip() -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_cip"));
    cmd.current_dir(env!("CARGO_MANIFEST_DIR"));
    cmd
}

fn sweep(out: &Path, grid: &str) -> Command {
    let mut cmd = cip();
    cmd.args(["sweep", "--config", "configs/state/cpu.toml", "--grid", grid, "--seeds", "0-1", "--jobs", "2"])
        .args(TINY_STATE)
        .args(TINY)
        .args(["--out", out.to_str().unwrap()]);
    cmd
}

fn text(out: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr))
}

#[test]
fn a_local_sweep_stops_cleanly_resumes_and_is_idempotent() {
    let base = std::env::temp_dir().join(format!("cip-sweep-{}", std::process::id()));
    let out = base.join("sw");
    let runs = ["sac-seed0", "sac-seed1"].map(|r| out.join(r));

    let child = sweep(&out, "agent=sac").stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let start = std::time::Instant::now();
    while !runs.iter().any(|r| r.join("checkpoints/step_0000000600").exists()) {
        assert!(start.elapsed().as_secs() < 300, "no checkpoint within 300 s");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let status = || text(&cip().args(["sweep", "status"]).arg(&out).output().unwrap());
    let live = status();
    assert!(live.lines().skip(1).all(|l| l.contains(" running ")), "{live}");
    // The same sweep launched again beside it leaves the runs to the process that has them.
    let beside = sweep(&out, "agent=sac").output().unwrap();
    assert!(text(&beside).matches("busy     sac-seed").count() == 2, "{}", text(&beside));
    // SAFETY: SIGINT to our own child, as Ctrl-C would send it.
    unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
    let stopped = child.wait_with_output().unwrap();
    assert!(text(&stopped).contains("stopped  sac-seed"), "{}", text(&stopped));
    let after = status();
    assert!(after.lines().skip(1).all(|l| l.contains(" stopped ") || l.contains(" done ")), "{after}");
    assert!(out.join("sweep.toml").exists() && runs.iter().all(|r| r.join("config.toml").exists()));

    let again = sweep(&out, "agent=sac").output().unwrap();
    assert!(again.status.success() && text(&again).contains("finished sac-seed1"), "{}", text(&again));
    let once_more = sweep(&out, "agent=sac").output().unwrap();
    let t = text(&once_more);
    assert!(
        once_more.status.success() && t.contains("done     sac-seed0 (1200 env steps)") && !t.contains("start"),
        "{t}"
    );
    let done = status();
    assert!(done.lines().skip(1).all(|l| l.contains(" done ") && l.ends_with(" 1200")), "{done}");

    let alone = base.join("alone");
    let made = cip()
        .args(["train", "--config", "configs/state/cpu.toml", "--set", "agent=sac", "--set", "seed=1"])
        .args(TINY_STATE)
        .args(TINY)
        .args(["--logdir", alone.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(made.status.success(), "{}", text(&made));
    assert_eq!(rows(&runs[1]), rows(&alone), "a stopped and resumed sweep run logs what the run made alone does");

    let other = sweep(&out, "agent=cip_sac").output().unwrap();
    assert!(!other.status.success() && text(&other).contains("holds another sweep"), "{}", text(&other));
    std::fs::remove_dir_all(base).ok();
}

#[test]
fn bad_sweeps_are_refused_before_anything_runs() {
    let out = std::env::temp_dir().join(format!("cip-sweep-bad-{}", std::process::id()));
    let refused = |extra: &[&str], env_path: Option<&str>| {
        let mut cmd = sweep(&out, "agent=sac");
        cmd.args(extra);
        if let Some(p) = env_path {
            cmd.env("PATH", p);
        }
        let o = cmd.output().unwrap();
        assert!(!o.status.success(), "{extra:?} was accepted");
        text(&o)
    };
    assert!(refused(&["--backend", "slurm"], Some("/nonexistent")).contains("sbatch not found"));
    assert!(refused(&["--grid", "env.task="], None).contains("empty value"));
    assert!(refused(&["--set", "agent=cip_sac"], None).contains("agent: is given twice"));
    let backwards = cip()
        .args(["sweep", "--config", "configs/state/cpu.toml", "--grid", "agent=sac", "--seeds", "3-1", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(!backwards.status.success() && text(&backwards).contains("the range runs backwards"));
    let bad_cell = refused(&["--grid", "causal.interval=0,8"], None);
    assert!(
        bad_cell.contains("sweep run sac-0-seed0") && bad_cell.contains("causal.interval: must be >= 1, got 0"),
        "{bad_cell}"
    );
    std::fs::remove_dir_all(out).ok();
}
