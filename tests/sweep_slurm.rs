//! `cip sweep --backend slurm` against a real SLURM: `tests/slurm/cluster.sh` installs (where
//! missing) and starts munged, slurmctld and slurmd for one node on this machine. A 4-task
//! array of a tiny preset runs; one task is requeued mid-run and resumes from its checkpoint;
//! every run finishes with the metrics the same runs make with `--backend local`. If the
//! daemons cannot start, the test fails and says why: it never skips.

mod common;

use common::{rows, TINY_STATE};

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

/// Beside [`common::TINY_STATE`]: the task, length and schedule of every run here.
const TINY: &[&str] = &[
    "--set",
    "env.task=dmc_state/cartpole_swingup",
    "--set",
    "train.env_steps=1200",
    "--set",
    "train.checkpoint_every=300",
    "--set",
    "eval.every=600",
];

/// The test cluster, stopped when dropped.
struct Cluster {
    dir: PathBuf,
    conf: String,
}

impl Cluster {
    fn start(dir: &Path) -> Cluster {
        let out = Command::new("bash")
            .args(["tests/slurm/cluster.sh", "start", dir.to_str().unwrap()])
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .output()
            .expect("run tests/slurm/cluster.sh");
        let stdout = String::from_utf8_lossy(&out.stdout);
        let conf = stdout.lines().last().and_then(|l| l.strip_prefix("SLURM_CONF=")).map(str::to_string);
        match (out.status.success(), conf) {
            (true, Some(conf)) => Cluster { dir: dir.to_path_buf(), conf },
            _ => panic!("the SLURM test cluster did not start:\n{stdout}\n{}", String::from_utf8_lossy(&out.stderr)),
        }
    }

    fn command(&self, program: &str) -> Command {
        let mut cmd = Command::new(program);
        cmd.env("SLURM_CONF", &self.conf).current_dir(env!("CARGO_MANIFEST_DIR"));
        cmd
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = Command::new("bash")
            .args(["tests/slurm/cluster.sh", "stop", self.dir.to_str().unwrap()])
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .output();
    }
}

fn text(out: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr))
}

fn sweep(cluster: &Cluster, out: &Path, backend: &[&str]) -> Output {
    cluster
        .command(env!("CARGO_BIN_EXE_cip"))
        .args(["sweep", "--config", "configs/state/cpu.toml", "--grid", "agent=sac,cip_sac", "--seeds", "0-1"])
        .args(TINY_STATE)
        .args(TINY)
        .args(["--out", out.to_str().unwrap()])
        .args(backend)
        .output()
        .unwrap()
}

/// Poll `done` until it holds, for at most `secs`.
fn wait_for(secs: u64, what: &str, mut done: impl FnMut() -> bool) {
    let start = Instant::now();
    while !done() {
        assert!(start.elapsed().as_secs() < secs, "timed out after {secs} s waiting for {what}");
        std::thread::sleep(Duration::from_millis(200));
    }
}

#[test]
fn a_slurm_sweep_requeues_a_task_that_resumes_and_matches_the_local_runs() {
    let base = std::env::temp_dir().join(format!("cip-slurm-{}", std::process::id()));
    let cluster = Cluster::start(&base.join("cluster"));
    let (on_slurm, here) = (base.join("slurm"), base.join("local"));
    let submitted =
        sweep(&cluster, &on_slurm, &["--backend", "slurm", "--cpus-per-task", "1", "--array-parallelism", "2"]);
    assert!(submitted.status.success(), "{}", text(&submitted));
    let job = std::fs::read_to_string(on_slurm.join("slurm_job")).unwrap().trim().to_string();
    let first = on_slurm.join("sac-seed0");

    // Requeue task 0 once it has a checkpoint, then release it at once.
    wait_for(300, "task 0's first checkpoint", || first.join("checkpoints/step_0000000300").exists());
    let task = format!("{job}_0");
    let requeued = cluster.command("scontrol").args(["requeue", &task]).output().unwrap();
    assert!(requeued.status.success(), "{}", text(&requeued));
    wait_for(120, "task 0 back in the queue", || {
        let q = cluster.command("squeue").args(["-h", "-r", "-j", &task, "-o", "%T"]).output().unwrap();
        String::from_utf8_lossy(&q.stdout).contains("PENDING")
    });
    let release = cluster.command("scontrol").args(["update", &format!("JobId={task}"), "StartTime=now"]).output();
    assert!(release.unwrap().status.success());

    let status =
        || text(&cluster.command(env!("CARGO_BIN_EXE_cip")).args(["sweep", "status"]).arg(&on_slurm).output().unwrap());
    wait_for(900, "every task done", || status().lines().skip(1).all(|l| l.contains(" done ")));
    let log = std::fs::read_to_string(first.join("train.log")).unwrap();
    assert!(log.contains("stopped by a signal") && log.contains("resumed from"), "{log}");

    let local = sweep(&cluster, &here, &["--jobs", "2"]);
    assert!(local.status.success(), "{}", text(&local));
    for run in ["sac-seed0", "sac-seed1", "cip_sac-seed0", "cip_sac-seed1"] {
        assert_eq!(rows(&on_slurm.join(run)), rows(&here.join(run)), "{run}: SLURM and local runs differ");
    }
    drop(cluster);
    std::fs::remove_dir_all(base).ok();
}
