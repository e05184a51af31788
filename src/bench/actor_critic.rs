//! `cip bench actor-critic`: one CIP actor-critic update (imagination of H = 15 steps from
//! every posterior state of a B x T batch, the counterfactual swaps, the causal action
//! empowerment, the lambda-returns, the actor's and the value's steps and the inverse
//! model's fit), after a world-model step made the posterior rollout, on any device; with
//! `--peer` against the PyTorch mirror `bench/actor_critic.py` in the same run. `--phases`
//! adds one round of each split by phase ([`ifactor_cip::profile`]), with our GEMM time and
//! work in each phase.

use candle_core::Device;
use serde_json::{json, Value};

use super::world_model::{synthetic, ACTION_DIM};
use super::{against_peer, ms_per_step, parse_size, peer_flags, peer_json, UpdateArgs};
use ifactor_cip::agent::actor_critic::{ActorCritic, PixelAgent};
use ifactor_cip::config::Config;
use ifactor_cip::env::ActionSpace;
use ifactor_cip::error::{Error, Result};
use ifactor_cip::nn::noise::Noise;
use ifactor_cip::profile::{self, Totals};
use ifactor_cip::world_model::learner::WorldModelLearner;

const SCRIPT: &str = "bench/actor_critic.py";

/// One round: ms per update at B x T, after a world-model step made the posterior rollout;
/// with `phases`, also what [`profile`] recorded over the timed updates.
fn ours_ms(
    cfg: &Config,
    (b, t): (usize, usize),
    steps: usize,
    phases: bool,
    device: &Device,
) -> Result<(f64, Vec<(String, Totals)>)> {
    let action = ActionSpace::Box { low: vec![-1.0; ACTION_DIM], high: vec![1.0; ACTION_DIM] };
    let mut wm = WorldModelLearner::new(&cfg.world_model, ACTION_DIM, false, 0, device)?;
    let mut ac = ActorCritic::new(PixelAgent::Cip, &cfg.actor_critic, &cfg.cip, &wm.model.rssm, &action, 0, device)?;
    let batch = synthetic(b, t)?.to_device(device)?;
    let mut noise = Noise::new(0);
    let (_, rollout) = wm.step(&batch, &mut noise)?;
    let mut calls = 0;
    let ms = ms_per_step(device, steps, || {
        // Recorded from the first timed update on (ms_per_step's first call is untimed).
        calls += 1;
        if phases && calls == 2 {
            profile::start();
        }
        ac.update(&wm.model, &rollout, &batch.prev_actions, &mut noise)?;
        Ok(())
    })?;
    Ok((ms, profile::finish()))
}

pub fn run(args: &UpdateArgs, phases: bool) -> Result<Value> {
    let cfg = Config::default();
    let extra = json!({"horizon": cfg.actor_critic.horizon});
    if phases {
        return by_phase(&cfg, args, extra);
    }
    against_peer("actor-critic", SCRIPT, args, extra, |device, b, t| {
        Ok(ours_ms(&cfg, (b, t), args.steps, false, device)?.0)
    })
}

/// One round of ours and (with `--peer`) of the mirror, each phase's ms per update side by
/// side, with our GEMM share of it and the GEMM work's rate in each (the same products on
/// both sides: the mirror's rate is our count of operations over its time).
fn by_phase(cfg: &Config, args: &UpdateArgs, mut extra: Value) -> Result<Value> {
    let device = args.device.open()?;
    if !device.is_cpu() {
        return Err(Error::config("--phases", "phases are timed on the CPU only (a GPU runs asynchronously)"));
    }
    let threads = rayon::current_num_threads();
    let steps = args.steps.max(1);
    let mut sizes = Vec::new();
    for text in &args.sizes {
        let (b, t) = parse_size("--sizes", text)?;
        let (ms, ours) = ours_ms(cfg, (b, t), steps, true, &device)?;
        let torch = match args.peer {
            true => {
                let flags = [("--batch", b), ("--length", t), ("--steps", steps), ("--threads", threads)];
                let mut peer_args = peer_flags(&flags.map(|(k, v)| (k, v.to_string())), false);
                peer_args.push("--phases".into());
                Some(peer_json(SCRIPT, &peer_args)?)
            }
            false => None,
        };
        println!(
            "{text}: ours {ms:.1} ms per update{}",
            match &torch {
                Some(v) => format!(", PyTorch {:.1}", v["ms_per_step"].as_f64().unwrap_or(f64::NAN)),
                None => String::new(),
            }
        );
        sizes.push(json!({"size": text, "ours_ms": ms, "torch_ms": torch.as_ref().map(|v| v["ms_per_step"].clone()),
            "phases": phase_rows(&ours, steps, torch.as_ref())}));
    }
    extra["sizes"] = Value::Array(sizes);
    extra["bench"] = json!("actor-critic-phases");
    extra["threads"] = json!(threads);
    extra["steps"] = json!(steps);
    Ok(extra)
}

/// The table of one size: each phase (indented by depth) in ms per update, ours and the
/// mirror's, their ratio, our GEMM share, and the GEMM GFLOP/s of the phase on each side.
fn phase_rows(ours: &[(String, Totals)], steps: usize, torch: Option<&Value>) -> Vec<Value> {
    println!(
        "{:<30} {:>9} {:>9} {:>6} {:>6} {:>8} {:>8}",
        "phase", "ours ms", "torch ms", "ratio", "gemm", "ours GF", "torch GF"
    );
    let per = |seconds: f64| seconds * 1e3 / steps as f64;
    let mut rows = Vec::new();
    for (path, t) in ours {
        let ms = per(t.seconds);
        let torch_ms = torch.and_then(|v| v["phases"][path.as_str()].as_f64());
        let gflop = t.gemm_flops / steps as f64 / 1e9;
        let rate = |ms: f64| if gflop > 0.0 { gflop * 1e3 / ms } else { f64::NAN };
        let fmt = |v: Option<f64>, p: usize| v.filter(|v| v.is_finite()).map_or("-".into(), |v| format!("{v:.p$}"));
        let depth = path.matches('/').count();
        let name = format!("{}{}", "  ".repeat(depth), path.rsplit('/').next().unwrap_or(path));
        println!(
            "{name:<30} {ms:>9.1} {:>9} {:>6} {:>5.0}% {:>8} {:>8}",
            fmt(torch_ms, 1),
            fmt(torch_ms.map(|t| ms / t), 2),
            100.0 * t.gemm_seconds / t.seconds,
            fmt(Some(rate(ms)), 1),
            fmt(torch_ms.map(rate), 1),
        );
        rows.push(json!({"phase": path, "ours_ms": ms, "torch_ms": torch_ms,
            "gemm_share": t.gemm_seconds / t.seconds, "gemm_gflop": gflop}));
    }
    rows
}
