//! `cip train` and `cip probe` as a user runs them: the real binary, the real env through
//! the bridge, a short run.

mod common;

use common::rows;

use std::path::Path;
use std::process::Command;

fn cip(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_cip"))
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("run cip")
}

/// A tiny world-model run on cartpole_factors.
const TINY: &[&str] = &[
    "--set",
    "train.env_steps=240",
    "--set",
    "train.prefill=120",
    "--set",
    "train.update_every=60",
    "--set",
    "train.updates=2",
    "--set",
    "train.batch=2",
    "--set",
    "train.length=6",
    "--set",
    "train.checkpoint_every=120",
    "--set",
    "world_model.pixels.depth=4",
    "--set",
    "world_model.hidden=32",
    "--set",
    "world_model.vis_frames=4",
];

fn train(dir: &Path, extra: &[&str]) -> std::process::Output {
    let mut args =
        vec!["train", "--config", "configs/wm_cartpole_factors.toml", "--logdir", dir.to_str().unwrap(), "--force"];
    args.extend_from_slice(TINY);
    args.extend_from_slice(extra);
    cip(&args)
}

/// The entries of a run's checkpoints/ directory, sorted.
fn checkpoint_names(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .collect();
    names.sort();
    names
}

#[test]
fn a_short_run_writes_its_directory_survives_env_faults_and_probes() {
    let dir = std::env::temp_dir().join(format!("cip-train-{}", std::process::id()));
    let out = train(&dir, &["--set", "env.options.fault_at_step=9"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("injected fault at step 9") && stderr.contains("reset seed"), "{stderr}");
    for file in ["config.toml", "metrics.jsonl", "metrics.csv", "plots/learning_curves.png"] {
        assert!(dir.join(file).exists(), "{file} missing");
    }
    let last = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap().lines().last().unwrap().to_string();
    let row: serde_json::Value = serde_json::from_str(&last).unwrap();
    assert!(row["env_faults"].as_f64().unwrap() > 0.0 && row["recon"].as_f64().unwrap().is_finite(), "{row}");
    let names = checkpoint_names(&dir);
    assert_eq!(
        names,
        ["replay", "step_0000000120", "step_0000000240"],
        "checkpoints at 120 and 240 env steps, the replay's episode files beside them"
    );
    assert!(std::fs::read_dir(&dir).unwrap().any(|e| e
        .unwrap()
        .file_name()
        .to_string_lossy()
        .starts_with("events.out.tfevents")));
    // A NaN reward is a fault too: it ends the episode, and no loss sees it.
    let out = train(&dir, &["--set", "env.options.nan_at_step=6"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success() && stderr.contains("step 6 of it): reward nan not finite"), "{stderr}");
    let rows = rows(&dir);
    let updates = rows.iter().filter(|r| r.contains_key("recon"));
    assert!(updates.clone().count() > 0 && updates.clone().all(|r| r.values().all(|v| v.is_number())), "{rows:?}");
    assert!(rows.last().unwrap()["env_faults"].as_f64().unwrap() > 0.0);
    // The probe collects with the run's env options: probe a run without injected faults.
    assert!(train(&dir, &[]).status.success());
    let probe =
        cip(&["probe", "--run", dir.to_str().unwrap(), "--episodes", "6", "--steps", "0", "--encoder", "--lags", "3"]);
    assert!(probe.status.success(), "{}", String::from_utf8_lossy(&probe.stderr));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("probe.json")).unwrap()).unwrap();
    assert!(
        ["ar", "ar.z", "ar.rf", "nn.rf", "nn.lag3", "encoder", "encoder.proj", "encoder.lag3"]
            .iter()
            .all(|b| report["r2"][b]["cartpole"].is_number())
            && dir.join("plots/probe.png").exists(),
        "{report}"
    );
    assert_eq!(
        report["r2_per_variable"]["ar"]["cartpole"].as_array().map(Vec::len),
        Some(4),
        "x, x_dot, theta, theta_dot"
    );
    let reliance = &report["decoder_reliance"]["ar"];
    assert!(
        reliance["total"].as_f64().is_some_and(|t| t.is_finite() && t >= 0.0)
            && reliance["rows"].as_array().map(Vec::len) == Some(64),
        "{reliance}"
    );
    assert!(dir.join("plots/probe_reliance.png").exists());
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn bad_input_is_a_clear_error_with_a_nonzero_exit() {
    let dir = std::env::temp_dir().join(format!("cip-bad-{}", std::process::id()));
    for (extra, message) in [
        (vec!["--set", "train.batchsize=3"], "train.batchsize: unknown key; did you mean `train.batch`?"),
        (vec!["--set", "train.batch=0"], "train.batch: must be >= 1, got 0"),
        (vec!["--set", "env.options.videos=/no/such/videos"], "env.options.videos"),
        (vec!["--set", "env.options.backgrond=video"], "unknown option 'backgrond'; did you mean 'background'?"),
        (vec!["--set", "world_model.lambda_nn_sr=1"], "world_model.lambda_nn_sr: unknown key"),
        (vec!["--set", "world_model.kl.ar.beta=-1.0"], "world_model.kl.ar.beta: must be >= 0, got -1"),
        (vec!["--set", "train.device=gpu"], r#"train.device: expected "cpu", "cuda" or "cuda:N", got "gpu""#),
        (
            vec!["--set", "train.device=cuda:1"],
            if cfg!(feature = "cuda") { "train.device: cuda:1 is not usable" } else { "needs the `cuda` feature" },
        ),
    ] {
        let out = train(&dir, &extra);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{extra:?}: {stderr}");
        assert!(stderr.contains(message), "{extra:?}: {stderr}");
        assert!(
            !stderr.contains("panicked") && !stderr.contains("RUST_BACKTRACE") && !stderr.contains("Traceback"),
            "{stderr}"
        );
        assert!(!dir.exists(), "{extra:?}: a run that failed at start leaves no directory behind");
    }
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn sigterm_writes_a_checkpoint_before_exit() {
    let dir = std::env::temp_dir().join(format!("cip-sigterm-{}", std::process::id()));
    let mut args =
        vec!["train", "--config", "configs/wm_cartpole_factors.toml", "--logdir", dir.to_str().unwrap(), "--force"];
    args.extend_from_slice(TINY);
    args.extend_from_slice(&["--set", "train.env_steps=100000", "--set", "train.checkpoint_every=100000"]);
    let child = Command::new(env!("CARGO_BIN_EXE_cip"))
        .args(&args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Wait until the run is training (its first metrics row), then ask it to stop.
    let start = std::time::Instant::now();
    while !dir.join("metrics.jsonl").exists() {
        assert!(start.elapsed().as_secs() < 120, "the run never logged");
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    // SAFETY: kill(2) with the pid of a child of ours that has not been reaped.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "exit {:?}", out.status);
    assert!(String::from_utf8_lossy(&out.stdout).contains("stopped by a signal"));
    let names = checkpoint_names(&dir);
    assert!(names.len() == 2 && names[0] == "replay" && names[1].starts_with("step_"), "{names:?}");
    std::fs::remove_dir_all(dir).ok();
}

/// A tiny CIP agent run on cartpole_factors (the quickstart preset, shrunk). Action repeat
/// 1: its untrained policy's episodes last long enough for the 8-step still.
const TINY_AGENT: &[&str] = &[
    "--set",
    "env.options.action_repeat=1",
    "--set",
    "train.pretrain=5",
    "--set",
    "train.env_steps=400",
    "--set",
    "train.prefill=100",
    "--set",
    "train.update_every=50",
    "--set",
    "train.updates=1",
    "--set",
    "train.batch=2",
    "--set",
    "train.length=6",
    "--set",
    "train.checkpoint_every=100",
    "--set",
    "eval.every=200",
    "--set",
    "eval.episodes=2",
    "--set",
    "world_model.pixels.depth=4",
    "--set",
    "world_model.hidden=32",
    "--set",
    "world_model.vis_frames=4",
    "--set",
    "world_model.head_hidden=[16]",
    "--set",
    "actor_critic.hidden=[16]",
    "--set",
    "actor_critic.horizon=4",
];

fn train_agent(dir: &Path) -> std::process::Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_cip"));
    cmd.args(["train", "--config", "configs/quickstart.toml", "--logdir", dir.to_str().unwrap(), "--force"])
        .args(TINY_AGENT)
        .current_dir(env!("CARGO_MANIFEST_DIR"));
    cmd
}

#[test]
fn an_agent_run_killed_with_sigkill_resumes_to_the_same_metrics_and_cip_eval_loads_it() {
    let base = std::env::temp_dir().join(format!("cip-resume-{}", std::process::id()));
    let (whole, killed) = (base.join("whole"), base.join("killed"));
    let out = train_agent(&whole).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("random policy: return"));
    // The run ends with where its time went.
    let split = stdout.lines().find(|l| l.starts_with("time: ")).unwrap_or_default();
    for phase in ["env stepping", "world-model updates", "actor-critic updates", "evaluation", "checkpoints"] {
        assert!(split.contains(phase), "{phase}: {stdout}");
    }
    let still = image::open(whole.join("plots/eval_episode.png")).unwrap();
    assert!(still.width() > 8 * 128 && still.height() > 5 * 128, "frames, reconstruction and four blocks, 8 steps");

    let mut child = train_agent(&killed).stdout(std::process::Stdio::null()).spawn().unwrap();
    let start = std::time::Instant::now();
    while !killed.join("checkpoints/step_0000000200").exists() {
        assert!(start.elapsed().as_secs() < 300, "no checkpoint at 200 env steps");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    // As a kill in the middle of a write leaves it.
    let mut metrics = std::fs::OpenOptions::new().append(true).open(killed.join("metrics.jsonl")).unwrap();
    std::io::Write::write_all(&mut metrics, b"{\"env_steps\": 31").unwrap();
    let out = cip(&["train", "--resume", "--logdir", killed.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("resumed from"));
    let (a, b) = (rows(&whole), rows(&killed));
    assert!(a.len() >= 7 && a.iter().any(|r| r.contains_key("eval_return")), "{a:?}");
    assert_eq!(a, b, "a resumed run logs what the uninterrupted one did");

    let gif = whole.join("eval.gif");
    let out = cip(&["eval", "--run", whole.to_str().unwrap(), "--episodes", "2", "--video", gif.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("cartpole_factors: return ") && stdout.contains(" over 2 episodes"), "{stdout}");
    let bytes = std::fs::read(&gif).unwrap();
    assert!(bytes.starts_with(b"GIF89a") && whole.join("videos").read_dir().unwrap().count() == 1);

    // A finished run goes on with --resume and a longer train.env_steps; no other key may change.
    for (set, message) in [
        ("world_model.lr=1", "world_model.lr: --resume continues a run with its own config"),
        ("train.env_steps=400", "train.env_steps: 400 is not past the latest checkpoint's 400 env steps"),
    ] {
        let out = cip(&["train", "--resume", "--logdir", whole.to_str().unwrap(), "--set", set]);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.code() == Some(1) && stderr.contains(message), "{set}: {stderr}");
    }
    assert_eq!(rows(&whole), a, "a refused resume leaves the run as it was");
    let out = cip(&["train", "--resume", "--logdir", whole.to_str().unwrap(), "--set", "train.env_steps=500"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let longer = rows(&whole);
    assert!(
        longer.starts_with(&a)
            && longer.last().and_then(|r| r.get("env_steps")).and_then(|v| v.as_f64()) == Some(500.0),
        "{:?}",
        longer.last()
    );
    assert!(std::fs::read_to_string(whole.join("config.toml")).unwrap().contains("env_steps = 500"));

    // A torn last checkpoint is set aside, never deleted, and the run goes on from the one
    // before it: the same rows again.
    let actor = whole.join("checkpoints/step_0000000500/actor.safetensors");
    let bytes = std::fs::read(&actor).unwrap();
    std::fs::write(&actor, &bytes[..bytes.len() / 2]).unwrap();
    let out = cip(&["train", "--resume", "--logdir", whole.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success() && stderr.contains("step_0000000500.unreadable"), "{stderr}");
    assert!(whole.join("checkpoints/step_0000000500.unreadable/actor.safetensors").exists(), "{stderr}");
    assert_eq!(rows(&whole), longer, "resumed from the checkpoint before, it is the same run");
    std::fs::remove_dir_all(base).ok();
}

#[test]
fn sigterm_during_pretraining_stops_there_and_the_resumed_run_matches() {
    let base = std::env::temp_dir().join(format!("cip-pretrain-{}", std::process::id()));
    let (whole, stopped) = (base.join("whole"), base.join("stopped"));
    const PRETRAIN: usize = 300;
    let pretrain = format!("train.pretrain={PRETRAIN}");
    let out = train_agent(&whole).args(["--set", &pretrain]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));

    let mut child =
        train_agent(&stopped).args(["--set", &pretrain]).stdout(std::process::Stdio::piped()).spawn().unwrap();
    let mut lines = std::io::BufRead::lines(std::io::BufReader::new(child.stdout.take().unwrap()));
    while !lines.next().expect("the run ended before it pretrained").unwrap().starts_with("pretraining the world model")
    {
    }
    // SAFETY: kill(2) with the pid of a child of ours that has not been reaped.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let rest: Vec<String> = lines.map(|l| l.unwrap()).collect();
    assert!(child.wait().unwrap().success(), "{rest:?}");
    let done: usize = rest
        .iter()
        .find_map(|l| l.strip_prefix("pretrained the world model: "))
        .and_then(|l| l.split(' ').next())
        .and_then(|n| n.parse().ok())
        .expect("no pretraining line");
    assert!(done < PRETRAIN && rest.iter().any(|l| l.starts_with("stopped by a signal")), "{rest:?}");

    let out = cip(&["train", "--resume", "--logdir", stopped.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let resumed = String::from_utf8_lossy(&out.stdout);
    assert!(resumed.contains(&format!("pretraining the world model: {} updates", PRETRAIN - done)), "{resumed}");
    assert_eq!(
        rows(&whole),
        rows(&stopped),
        "a run stopped while pretraining resumes to what the uninterrupted one logged"
    );
    std::fs::remove_dir_all(base).ok();
}
