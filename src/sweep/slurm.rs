//! `cip sweep --backend slurm`: one sbatch script holding a job array, one task per run, and
//! what squeue and sacct say about its tasks (for `cip sweep status`).
//!
//! Each task runs `cip train --resume --logdir <its run>`. The script asks SLURM for SIGTERM
//! 120 s before the time limit (`--signal=B:TERM@120`) and may be requeued (`--requeue`): on
//! that signal the run writes its checkpoint, the task requeues itself, and when it starts
//! again the run continues where it stopped.

use std::path::{Path, PathBuf};
use std::process::Command;

use super::{quoted, Sweep};
use crate::error::{Error, Result};

/// The sbatch options a sweep passes on, each only where given.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct Options {
    #[arg(long)]
    pub partition: Option<String>,
    /// SLURM time limit of each task, e.g. 04:00:00.
    #[arg(long)]
    pub time: Option<String>,
    /// e.g. gpu:1.
    #[arg(long)]
    pub gres: Option<String>,
    #[arg(long)]
    pub cpus_per_task: Option<usize>,
    #[arg(long)]
    pub mem: Option<String>,
    #[arg(long)]
    pub account: Option<String>,
    #[arg(long)]
    pub qos: Option<String>,
    /// SLURM tasks running at once (the array's % limit).
    #[arg(long)]
    pub array_parallelism: Option<usize>,
}

fn absolute(p: &Path) -> Result<PathBuf> {
    std::path::absolute(p).map_err(|e| Error::io(p, e))
}

/// The job-array script of `sweep` in `out`.
pub fn script(sweep: &Sweep, out: &Path, opts: &Options) -> Result<String> {
    let out = absolute(out)?;
    let exe = std::env::current_exe().map_err(|e| Error::Msg(format!("cannot find the cip binary: {e}")))?;
    let n = sweep.runs.len();
    let limit = opts.array_parallelism.map(|p| format!("%{p}")).unwrap_or_default();
    let mut s = String::from("#!/bin/bash\n");
    let name = out.file_name().map_or("sweep".into(), |n| n.to_string_lossy().to_string());
    s += &format!("#SBATCH --job-name=cip-{name}\n#SBATCH --array=0-{}{limit}\n", n.saturating_sub(1));
    s += &format!(
        "#SBATCH --output={}/slurm-%A_%a.out\n#SBATCH --requeue\n#SBATCH --signal=B:TERM@120\n",
        out.display()
    );
    let flags = [
        ("partition", opts.partition.clone()),
        ("time", opts.time.clone()),
        ("gres", opts.gres.clone()),
        ("cpus-per-task", opts.cpus_per_task.map(|c| c.to_string())),
        ("mem", opts.mem.clone()),
        ("account", opts.account.clone()),
        ("qos", opts.qos.clone()),
    ];
    for (flag, value) in flags.iter().filter_map(|(f, v)| v.as_ref().map(|v| (f, v))) {
        s += &format!("#SBATCH --{flag}={value}\n");
    }
    let runs: Vec<String> =
        sweep.runs.iter().map(|c| absolute(&c.dir).map(|d| quoted(&d.to_string_lossy()))).collect::<Result<_>>()?;
    s += &format!("runs=({})\nrun=\"${{runs[$SLURM_ARRAY_TASK_ID]}}\"\n", runs.join(" "));
    s += &format!(
        "{} train --resume --logdir \"$run\" >> \"$run/train.log\" 2>&1 &\nchild=$!\n",
        quoted(&exe.to_string_lossy())
    );
    s += "# At the time limit: the run writes its checkpoint, and the task goes back into the queue.\n";
    s += "requeue() { kill -TERM \"$child\"; wait \"$child\"; scontrol requeue \"${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}\"; exit 0; }\n";
    s += "trap requeue TERM\nwait \"$child\"\n";
    Ok(s)
}

/// Write the script to `out/sweep.sbatch` and submit it; the job id goes to `out/slurm_job`.
pub fn submit(sweep: &Sweep, out: &Path, opts: &Options) -> Result<String> {
    let path = out.join("sweep.sbatch");
    std::fs::write(&path, script(sweep, out, opts)?).map_err(|e| Error::io(&path, e))?;
    let output = Command::new("sbatch").arg("--parsable").arg(&path).output().map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => {
            Error::Msg("sbatch not found: --backend slurm needs SLURM's sbatch on PATH (or use --backend local)".into())
        }
        _ => Error::Msg(format!("sbatch: {e}")),
    })?;
    if !output.status.success() {
        return Err(Error::Msg(format!(
            "sbatch refused {}: {}",
            path.display(),
            String::from_utf8_lossy(&output.stderr).trim()
        )));
    }
    let job = String::from_utf8_lossy(&output.stdout).trim().split(';').next().unwrap_or("").to_string();
    std::fs::write(out.join("slurm_job"), &job).map_err(|e| Error::io(out, e))?;
    Ok(job)
}

/// The SLURM state of each array task of `job` that squeue still lists: (task, state).
pub(super) fn queued(job: &str) -> Vec<(usize, String)> {
    answer("squeue", &["-h", "-r", "-j", job, "-o", "%i|%T"])
}

/// The state sacct keeps for each array task of `job` that has ended (failed, timeout,
/// cancelled, ...); empty where the cluster keeps no accounting.
pub(super) fn accounted(job: &str) -> Vec<(usize, String)> {
    answer("sacct", &["-n", "-X", "-P", "-j", job, "-o", "JobID,State"])
}

/// `program`'s answer as (array task, state) pairs, from lines `JOB_TASK|STATE ...`; nothing
/// where the program is missing or fails.
fn answer(program: &str, args: &[&str]) -> Vec<(usize, String)> {
    match Command::new(program).args(args).output() {
        Ok(out) if out.status.success() => tasks(&String::from_utf8_lossy(&out.stdout)),
        _ => Vec::new(),
    }
}

/// Lines `JOB_TASK|STATE ...` as (task, lower-case state); a line naming a range of tasks
/// (`JOB_[2-3]`, still pending as one record) or another job's step is skipped.
fn tasks(text: &str) -> Vec<(usize, String)> {
    text.lines()
        .filter_map(|l| {
            let (id, state) = l.split_once('|')?;
            let task = id.rsplit_once('_')?.1.parse().ok()?;
            Some((task, state.split_whitespace().next()?.to_lowercase()))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::tasks;

    #[test]
    fn squeue_and_sacct_lines_become_array_tasks() {
        let text = "41_0|RUNNING\n41_[2-3]|PENDING\n41_1|CANCELLED by 0\n41_4.batch|COMPLETED\nbad line\n";
        assert_eq!(tasks(text), vec![(0, "running".to_string()), (1, "cancelled".to_string())]);
    }
}
