//! SAC and CIP-SAC through the real bridge: a short SAC run on dmc_state/cartpole_swingup
//! learns (its returns beat the random policy's) and `cip eval` replays its checkpoint;
//! Algorithm 1's phi_c learns what its own Q values; a short CIP-SAC run on cheetah_run
//! writes its causal structure; on the Adroit door (28 actions) a short CIP-SAC run's causal
//! discovery weighs every action and `cip eval` reports a success rate; a SIGKILLed run
//! resumes to the same metrics.

mod common;

use common::{event_files, is_wall_clock, rows, TINY_STATE};

use std::process::Command;

use candle_core::{DType, Device, Tensor};
use ifactor_cip::agent::config::SacConfig;
use ifactor_cip::agent::sac::Sac;
use ifactor_cip::agent::transitions::Transitions;
use ifactor_cip::cip::causal::CausalStructure;
use ifactor_cip::cip::config::CipConfig;
use ifactor_cip::nn::noise::Noise;

#[test]
fn a_short_sac_run_on_cartpole_swingup_beats_the_random_policy() {
    let dir = std::env::temp_dir().join(format!("cip-sac-{}", std::process::id()));
    let out = Command::new(env!("CARGO_BIN_EXE_cip"))
        .args([
            "train",
            "--config",
            "configs/state/cpu.toml",
            "--set",
            "env.task=dmc_state/cartpole_swingup",
            "--set",
            "agent=sac",
            "--logdir",
            dir.to_str().unwrap(),
            "--force",
        ])
        .args(["--set", "train.env_steps=8000", "--set", "train.prefill=1000", "--set", "train.log_every=2000"])
        .args(["--set", "eval.every=8000", "--set", "eval.episodes=2"])
        // Small networks learn the swing-up sooner (234 at 8k env steps, seed 0; the preset's
        // 256 units pass random only after 10-15k).
        .args(["--set", "sac.hidden=[64, 64]", "--set", "train.batch=128"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let rows: Vec<serde_json::Value> = std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let random = rows.iter().find_map(|r| r["random_return"].as_f64()).unwrap();
    // 7000 updates: the training episodes' return has risen well clear of random, and the
    // deterministic policy beats it too.
    let eval = rows.iter().rev().find_map(|r| r["eval_return"].as_f64()).unwrap();
    let train = rows.iter().rev().find_map(|r| r["return"].as_f64()).unwrap();
    assert!(train > 2.0 * random + 20.0, "training return {train} against random {random}");
    assert!(eval > random + 15.0, "eval return {eval} against random {random}");
    // `cip eval` plays the checkpoint's actor on fresh starts; state tasks have no frames.
    let eval_cli = |extra: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_cip"))
            .args(["eval", "--run", dir.to_str().unwrap(), "--episodes", "2"])
            .args(extra)
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .output()
            .unwrap()
    };
    let out = eval_cli(&[]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let replayed: f64 = stdout
        .split("return ")
        .nth(1)
        .and_then(|t| t.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no return in {stdout}"));
    assert!(replayed > random, "cip eval return {replayed} against random {random}");
    let out = eval_cli(&["--video", dir.join("x.gif").to_str().unwrap()]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("no frames"));
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn algorithm_1s_phi_c_learns_the_action_its_own_q_network_values_most() {
    // One-step task (c = 0) with r = -(a_0 - 0.5)^2 - a_1^2: Q_phi_c(s, a) = r, so phi_c,
    // trained by max Q_phi_c, should put its mode near (0.5, 0), whatever (s, s') it reads.
    let cfg = SacConfig { hidden: vec![64, 64], alpha: 0.01, ..Default::default() };
    let cip = CipConfig { augment: false, ..Default::default() };
    let mut sac = Sac::new(&cfg, Some(&cip), 3, 2, 0, &Device::Cpu).unwrap();
    let mut noise = Noise::new(3);
    // A structure as a discovery leaves it (equal weights): the empowerment term is on.
    let mut causal = CausalStructure::neutral(3, 2);
    causal.m_ar = vec![0.0, 0.0];
    let target = Tensor::new(&[0.5f32, 0.0], &Device::Cpu).unwrap();
    let batch = |noise: &mut Noise| {
        let s = noise.normal(&(128, 3).into(), &Device::Cpu).unwrap();
        let a = noise.uniform(&(128, 2).into(), &Device::Cpu).unwrap().affine(2.0, -1.0).unwrap();
        let r = a.broadcast_sub(&target).unwrap().sqr().unwrap().sum(1).unwrap().neg().unwrap();
        let s_next = (&s * 0.9).unwrap();
        Transitions { s, a, r, s_next, cont: Tensor::zeros(128, DType::F32, &Device::Cpu).unwrap() }
    };
    let first = sac.update(&batch(&mut noise), &causal, &mut noise).unwrap();
    let mut last = first.clone();
    for _ in 0..600 {
        last = sac.update(&batch(&mut noise), &causal, &mut noise).unwrap();
        assert!(last.values().all(|v| v.is_finite()), "{last:?}");
    }
    assert!(
        last["inverse_q_loss"] < 0.1 * first["inverse_q_loss"],
        "Q_phi_c loss {} -> {}",
        first["inverse_q_loss"],
        last["inverse_q_loss"]
    );
    let probe = batch(&mut noise);
    let g = &sac.inverse.as_ref().expect("cip_sac with empowerment builds phi_c").phi;
    let mode =
        g.q.mode(&Tensor::cat(&[&probe.s, &probe.s_next], 1).unwrap())
            .unwrap()
            .mean(0)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
    assert!((mode[0] - 0.5).abs() < 0.15 && mode[1].abs() < 0.15, "phi_c's mode {mode:?}, best action [0.5, 0]");
    assert!(last.contains_key("empowerment") && !last.contains_key("inverse_loss"));
}

/// A short CIP-SAC run on the door: discovery every 600 env steps, updates, evaluations and
/// `cip eval`.
#[test]
fn a_short_cip_sac_run_on_the_adroit_door_weighs_all_28_actions() {
    let dir = std::env::temp_dir().join(format!("cip-adroit-{}", std::process::id()));
    let out = Command::new(env!("CARGO_BIN_EXE_cip"))
        .args(["train", "--config", "configs/state/cpu.toml", "--logdir", dir.to_str().unwrap(), "--force"])
        .args(TINY_STATE)
        .args(["--set", "env.task=adroit/door", "--set", "train.env_steps=1200", "--set", "train.prefill=400"])
        .args(["--set", "train.checkpoint_every=1200", "--set", "eval.every=500", "--set", "causal.interval=600"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let rows = rows(&dir);
    let discovered = rows.iter().filter(|r| r.contains_key("causal_weight_0")).collect::<Vec<_>>();
    assert!(!discovered.is_empty(), "a causal discovery every 600 env steps: {rows:?}");
    for row in &discovered {
        let weights: Vec<f64> = (0..28).map(|j| row[&format!("causal_weight_{j}")].as_f64().unwrap()).collect();
        assert!(!row.contains_key("causal_weight_28"), "28 actions, no more: {row:?}");
        // (1 + M / mean M) / 2: each at least 1/2, their mean 1.
        assert!(weights.iter().all(|w| w.is_finite() && *w >= 0.5 - 1e-6), "{weights:?}");
        assert!((weights.iter().sum::<f64>() / 28.0 - 1.0).abs() < 1e-3, "{weights:?}");
    }
    let step = |r: &serde_json::Map<String, serde_json::Value>| r["env_steps"].as_f64().unwrap();
    let updated: Vec<_> = rows.iter().filter(|r| r.contains_key("critic_loss")).collect();
    assert!(updated.len() >= 3, "{rows:?}");
    for row in updated {
        for key in ["critic_loss", "actor_loss", "inverse_q_loss", "inverse_actor_loss"] {
            assert!(row[key].as_f64().is_some_and(f64::is_finite), "{key} in {row:?}");
        }
        // phi_c trains from the first update; its terms join once the first discovery (at
        // 600 env steps) has given the weights.
        let discovered = step(row) >= 600.0;
        assert_eq!(row.contains_key("empowerment"), discovered, "{row:?}");
        assert!(!discovered || row["empowerment"].as_f64().is_some_and(f64::is_finite), "{row:?}");
    }
    // Each evaluation has its row (at 500 and 1000, between the rows every 200), the final
    // one too (1200), and no step is logged twice.
    let evaluated: Vec<f64> = rows.iter().filter(|r| r.contains_key("eval_return")).map(step).collect();
    assert_eq!(evaluated, [500.0, 1000.0, 1200.0]);
    assert!(rows.windows(2).all(|w| step(&w[0]) < step(&w[1])), "{rows:?}");
    let success = rows.iter().find_map(|r| r.get("eval_success").and_then(|v| v.as_f64()));
    assert!(success.is_some_and(|s| (0.0..=1.0).contains(&s)), "an eval_success in {rows:?}");
    let out = Command::new(env!("CARGO_BIN_EXE_cip"))
        .args(["eval", "--run", dir.to_str().unwrap(), "--episodes", "1"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success() && stdout.contains("success "), "{stdout}");
    std::fs::remove_dir_all(dir).ok();
}

/// A short CIP-SAC run on cheetah_run: every discovery is a row of causal.jsonl, drawn in
/// plots/causal.png, and the action weights it logs tell the six actuators apart.
#[test]
fn a_short_cip_sac_run_on_cheetah_writes_its_causal_structure() {
    let dir = std::env::temp_dir().join(format!("cip-causal-{}", std::process::id()));
    let out = Command::new(env!("CARGO_BIN_EXE_cip"))
        .args(["train", "--config", "configs/state/cpu.toml", "--logdir", dir.to_str().unwrap(), "--force"])
        .args([
            "--set",
            "env.task=dmc_state/cheetah_run",
            "--set",
            "train.env_steps=3000",
            "--set",
            "train.prefill=1000",
        ])
        .args(["--set", "train.batch=64", "--set", "sac.hidden=[64, 64]", "--set", "train.log_every=1000"])
        .args(["--set", "causal.interval=1000", "--set", "causal.sample_size=1000"])
        .args(["--set", "eval.every=3000", "--set", "eval.episodes=1"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let found = ifactor_cip::train::causal_log::read(&dir).unwrap();
    assert_eq!(found.iter().map(|d| d.env_steps).collect::<Vec<_>>(), [1000, 2000, 3000]);
    for d in &found {
        let c = &d.found;
        assert_eq!((c.m_sr.len(), c.m_ar.len(), c.weights.len()), (17, 6, 6));
        assert!(c.uncontrollable.iter().all(|&i| c.m_sr[i] < 0.01), "U is where |B[r, s_i]| < theta: {c:?}");
        let (lo, hi) = c.weights.iter().fold((f32::MAX, f32::MIN), |(a, b), &w| (a.min(w), b.max(w)));
        assert!(hi > 1.01 * lo, "the weights tell the actions apart: {:?}", c.weights);
    }
    let png = image::open(dir.join("plots/causal.png")).unwrap();
    // One row per state dimension and per action, under two titles.
    assert!(png.height() > 16 * (17 + 6) as u32, "{}x{}", png.width(), png.height());
    std::fs::remove_dir_all(dir).ok();
}

/// A tiny CIP-SAC run on cartpole_swingup with two env copies, Algorithm 1's phi_c (the
/// default) and automatic alpha: every part a checkpoint must carry is in use.
fn tiny_state_run(dir: &std::path::Path) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_cip"));
    cmd.args(["train", "--config", "configs/state/cpu.toml", "--logdir", dir.to_str().unwrap(), "--force"])
        .args(TINY_STATE)
        .args(["--set", "env.task=dmc_state/cartpole_swingup", "--set", "env.num_envs=2"])
        .args(["--set", "train.env_steps=2000", "--set", "train.prefill=400"])
        .args(["--set", "train.checkpoint_every=1000", "--set", "eval.every=1000"])
        .args(["--set", "causal.interval=600", "--set", "sac.auto_alpha=true"])
        .current_dir(env!("CARGO_MANIFEST_DIR"));
    cmd
}

#[test]
fn a_state_run_killed_with_sigkill_resumes_to_the_same_metrics() {
    let base = std::env::temp_dir().join(format!("cip-sac-resume-{}", std::process::id()));
    let whole = base.join("whole");
    let out = tiny_state_run(&whole).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let a = rows(&whole);
    assert!(a.len() >= 10 && a.iter().any(|r| r.contains_key("causal_weight_0") && r.contains_key("alpha")), "{a:?}");
    killed_mid_run_resumes_to_the_same_run(&whole, &base.join("killed"));
    a_torn_checkpoint_is_set_aside(&whole, &base.join("torn"));
    no_checkpoint_yet_starts_over(&whole, &base.join("fresh"));
    std::fs::remove_dir_all(base).ok();
}

/// `cip train --resume` on `dir`.
fn resume(dir: &std::path::Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_cip"))
        .args(["train", "--resume", "--logdir", dir.to_str().unwrap()])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap()
}

/// Killed after its first checkpoint, with a torn metrics row and a torn event (as a kill
/// in the middle of a write leaves them), the run resumes to the rows, TensorBoard scalars
/// and causal structures of `whole`, which ran uninterrupted.
fn killed_mid_run_resumes_to_the_same_run(whole: &std::path::Path, killed: &std::path::Path) {
    let mut child = tiny_state_run(killed).stdout(std::process::Stdio::null()).spawn().unwrap();
    let start = std::time::Instant::now();
    while !killed.join("checkpoints/step_0000001000").exists() {
        assert!(start.elapsed().as_secs() < 300, "no checkpoint at 1000 env steps");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    // One process per run directory: while the run lives, a second one on its directory is
    // refused, whether it resumes or would clear it, and the refusal names the holder.
    let holder = format!("in use by pid {}", child.id());
    for second in [resume(killed), tiny_state_run(killed).output().unwrap()] {
        let stderr = String::from_utf8_lossy(&second.stderr);
        assert!(second.status.code() == Some(1) && stderr.contains(&holder), "{stderr}");
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let append = |path: std::path::PathBuf, bytes: &[u8]| {
        let mut f = std::fs::OpenOptions::new().append(true).open(path).unwrap();
        std::io::Write::write_all(&mut f, bytes).unwrap();
    };
    append(killed.join("metrics.jsonl"), b"{\"env_steps\": 31");
    append(event_files(killed)[0].clone(), &[7, 0, 0]);
    let out = resume(killed);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && stdout.contains("resumed from"),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let split = stdout.lines().find(|l| l.starts_with("time: ")).unwrap_or_default();
    assert!(split.contains("actor-critic updates") && split.contains("env stepping"), "{stdout}");
    // The time split is carried over the resume: its cumulative columns never fall back.
    let total: Vec<f64> = std::fs::read_to_string(killed.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["time_total_s"].as_f64())
        .collect();
    assert!(total.len() >= 10 && total.windows(2).all(|w| w[1] >= w[0]), "{total:?}");
    assert_eq!(rows(whole), rows(killed), "a resumed state run logs what the uninterrupted one did");
    // TensorBoard holds each step once, as the uninterrupted run's events do.
    let scalars = |dir: &std::path::Path| {
        let mut all: Vec<(i64, String)> = event_files(dir)
            .iter()
            .flat_map(|p| ifactor_cip::train::tensorboard::read_scalars(p).unwrap())
            .filter(|(_, tag, _)| !is_wall_clock(tag))
            .map(|(step, tag, _)| (step, tag))
            .collect();
        all.sort();
        all
    };
    assert_eq!(scalars(whole), scalars(killed));
    let discoveries = |dir: &std::path::Path| std::fs::read_to_string(dir.join("causal.jsonl")).unwrap();
    assert_eq!(discoveries(whole), discoveries(killed), "and finds the same causal structures");
}

/// A finished run whose last checkpoint was torn (a disk that filled, a node that died
/// mid-write) goes on from the newest one that reads, sets the torn one aside, and writes
/// the same run again from there.
fn a_torn_checkpoint_is_set_aside(whole: &std::path::Path, torn: &std::path::Path) {
    assert!(Command::new("cp")
        .args(["-r", whole.to_str().unwrap(), torn.to_str().unwrap()])
        .status()
        .unwrap()
        .success());
    let actor = torn.join("checkpoints/step_0000002000/actor.safetensors");
    let bytes = std::fs::read(&actor).unwrap();
    std::fs::write(&actor, &bytes[..bytes.len() / 2]).unwrap();
    let out = resume(torn);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains("actor.safetensors: cannot read checkpoint") && stderr.contains("step_0000002000.unreadable"),
        "{stderr}"
    );
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("resumed from")
            && torn.join("checkpoints/step_0000002000.unreadable/actor.safetensors").exists()
    );
    assert_eq!(rows(torn), rows(whole), "resumed from the checkpoint before, it is the same run");
}

/// A run directory whose run died before its first checkpoint starts from the beginning;
/// here on one thread, where `whole` had the second core's fork (on two cores).
fn no_checkpoint_yet_starts_over(whole: &std::path::Path, fresh: &std::path::Path) {
    std::fs::create_dir_all(fresh).unwrap();
    std::fs::copy(whole.join("config.toml"), fresh.join("config.toml")).unwrap();
    std::fs::write(fresh.join("metrics.jsonl"), "{\"env_steps\":0.0,\"random_return\":null}\n").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_cip"))
        .args(["train", "--resume", "--logdir", fresh.to_str().unwrap()])
        .env("RAYON_NUM_THREADS", "1")
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success() && stdout.contains("no checkpoint yet"), "{stdout}");
    assert_eq!(rows(fresh), rows(whole), "started afresh on one thread, it is the same run");
}

#[test]
fn a_simulator_that_returns_nan_costs_episodes_not_the_run() {
    let dir = std::env::temp_dir().join(format!("cip-sac-nan-{}", std::process::id()));
    // Every episode of either copy returns a NaN observation and reward at its 100th step.
    let nan = ["--set", "env.options.nan_at_step=100", "--set", "train.env_steps=1000"];
    let out = tiny_state_run(&dir).args(nan).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let warnings: Vec<&str> = stderr.lines().filter(|l| l.starts_with("warning: env fault ")).collect();
    assert!(
        warnings.iter().all(|w| w.contains("dmc_state/cartpole_swingup") && w.contains("step 100 of it")),
        "{stderr}"
    );
    let rows = rows(&dir);
    let last = rows.iter().rev().find_map(|r| r.get("env_faults")).and_then(|v| v.as_f64()).unwrap();
    // Two copies, 500 steps each: five faults apiece in training; the evaluations' faults
    // are warned about too, and not counted against the run.
    assert_eq!(last, 10.0, "{rows:?}");
    assert!(warnings.len() > 10, "{stderr}");
    // Nothing non-finite reached the learner: no update metric is null.
    for row in rows.iter().filter(|r| r.contains_key("critic_loss")) {
        assert!(row.values().all(|v| v.is_number()), "{row:?}");
    }
    // A run whose simulator keeps failing stops, naming the limit.
    let out = tiny_state_run(&dir).args(nan).args(["--set", "train.max_env_faults=3"]).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("4 env faults, more than train.max_env_faults = 3"), "{stderr}");
    std::fs::remove_dir_all(dir).ok();
}
