//! `cip bench actor-critic`: one CIP actor-critic update (imagination of H = 15 steps from
//! every posterior state of a B x T batch, the counterfactual swaps, the causal action
//! empowerment, the lambda-returns, the actor's and the value's steps and the inverse
//! model's fit), after a world-model step made the posterior rollout, on any device.

use std::time::Instant;

use serde_json::{json, Value};

use super::world_model::{synthetic, ACTION_DIM};
use ifactor_cip::agent::actor_critic::{ActorCritic, PixelAgent};
use ifactor_cip::config::Config;
use ifactor_cip::device::DeviceSpec;
use ifactor_cip::env::ActionSpace;
use ifactor_cip::error::Result;
use ifactor_cip::nn::noise::Noise;
use ifactor_cip::world_model::learner::WorldModelLearner;

pub fn run(device: DeviceSpec, sizes: &[(usize, usize)], steps: usize) -> Result<Value> {
    let (spec, device) = (device, device.open()?);
    let cfg = Config::default();
    let action = ActionSpace::Box { low: vec![-1.0; ACTION_DIM], high: vec![1.0; ACTION_DIM] };
    let mut rows = Vec::new();
    println!("{:<8} {:>14} {:>10}", "batch", "update ms", "starts");
    for &(b, t) in sizes {
        let mut wm = WorldModelLearner::new(&cfg.world_model, ACTION_DIM, false, 0, &device)?;
        let mut ac =
            ActorCritic::new(PixelAgent::Cip, &cfg.actor_critic, &cfg.cip, &wm.model.rssm, &action, 0, &device)?;
        let host = synthetic(b, t)?;
        let batch = host.to_device(&device)?;
        let mut noise = Noise::new(0);
        let (_, rollout) = wm.step(&batch, &mut noise)?;
        ac.update(&wm.model, &rollout, &batch.prev_actions, &mut noise)?;
        device.synchronize()?;
        let start = Instant::now();
        for _ in 0..steps.max(1) {
            ac.update(&wm.model, &rollout, &batch.prev_actions, &mut noise)?;
        }
        device.synchronize()?;
        let ms = start.elapsed().as_secs_f64() * 1e3 / steps.max(1) as f64;
        println!("{:<8} {ms:>14.1} {:>10}", format!("{b}x{t}"), b * t);
        rows.push(json!({"size": format!("{b}x{t}"), "ms": ms, "starts": b * t, "horizon": cfg.actor_critic.horizon}));
    }
    Ok(
        json!({"bench": "actor-critic", "device": spec.to_string(), "threads": rayon::current_num_threads(), "sizes": rows}),
    )
}
