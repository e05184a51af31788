//! `cip bench actor-critic`: one CIP actor-critic update (imagination of H = 15 steps from
//! every posterior state of a B x T batch, the counterfactual swaps, the causal action
//! empowerment, the lambda-returns, the actor's and the value's steps and the inverse
//! model's fit), after a world-model step made the posterior rollout, on any device; with
//! `--peer` against the PyTorch mirror `bench/actor_critic.py` in the same run.

use candle_core::Device;
use serde_json::{json, Value};

use super::world_model::{synthetic, ACTION_DIM};
use super::{against_peer, ms_per_step, UpdateArgs};
use ifactor_cip::agent::actor_critic::{ActorCritic, PixelAgent};
use ifactor_cip::config::Config;
use ifactor_cip::env::ActionSpace;
use ifactor_cip::error::Result;
use ifactor_cip::nn::noise::Noise;
use ifactor_cip::world_model::learner::WorldModelLearner;

/// One round: ms per update at B x T, after a world-model step made the posterior rollout.
fn ours_ms(cfg: &Config, b: usize, t: usize, steps: usize, device: &Device) -> Result<f64> {
    let action = ActionSpace::Box { low: vec![-1.0; ACTION_DIM], high: vec![1.0; ACTION_DIM] };
    let mut wm = WorldModelLearner::new(&cfg.world_model, ACTION_DIM, false, 0, device)?;
    let mut ac = ActorCritic::new(PixelAgent::Cip, &cfg.actor_critic, &cfg.cip, &wm.model.rssm, &action, 0, device)?;
    let batch = synthetic(b, t)?.to_device(device)?;
    let mut noise = Noise::new(0);
    let (_, rollout) = wm.step(&batch, &mut noise)?;
    ms_per_step(device, steps, || {
        ac.update(&wm.model, &rollout, &batch.prev_actions, &mut noise)?;
        Ok(())
    })
}

pub fn run(args: &UpdateArgs) -> Result<Value> {
    let cfg = Config::default();
    let extra = json!({"horizon": cfg.actor_critic.horizon});
    against_peer("actor-critic", "bench/actor_critic.py", args, extra, |device, b, t| {
        ours_ms(&cfg, b, t, args.steps, device)
    })
}
