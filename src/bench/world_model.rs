//! `cip bench world-model`: one full world-model update (every loss, backward, clipping,
//! Adam for the model and the estimators) with the default config, ours against the
//! PyTorch mirror `bench/world_model.py`, same shapes, threads and device, in one run. As
//! in training, each update moves its uint8 batch from the host to the device.

use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use serde_json::{json, Value};

use super::{against_peer, ms_per_step, UpdateArgs};
use ifactor_cip::error::Result;
use ifactor_cip::nn::noise::Noise;
use ifactor_cip::world_model::batch::Batch;
use ifactor_cip::world_model::config::WorldModelConfig;
use ifactor_cip::world_model::learner::WorldModelLearner;

pub const ACTION_DIM: usize = 6;

/// A batch in host memory, as the replay holds it.
pub fn synthetic(batch: usize, length: usize) -> Result<Batch> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let d = Device::Cpu;
    let frames: Vec<u8> = (0..batch * length * 64 * 64 * 3).map(|_| rng.random()).collect();
    let actions: Vec<f32> = (0..batch * length * ACTION_DIM).map(|_| rng.random_range(-1.0..1.0)).collect();
    let rewards: Vec<f32> = (0..batch * length).map(|_| rng.random()).collect();
    Ok(Batch {
        obs: Tensor::from_vec(frames, (batch, length, 64, 64, 3), &d)?,
        prev_actions: Tensor::from_vec(actions, (batch, length, ACTION_DIM), &d)?,
        rewards: Tensor::from_vec(rewards, (batch, length), &d)?,
        cont: Tensor::ones((batch, length), candle_core::DType::F32, &d)?,
        first: Tensor::zeros((batch, length), candle_core::DType::F32, &d)?,
    })
}

pub fn ours_ms(batch: usize, length: usize, steps: usize, device: &Device) -> Result<f64> {
    let cfg = WorldModelConfig::default();
    let mut learner = WorldModelLearner::new(&cfg, ACTION_DIM, false, 0, device)?;
    let host = synthetic(batch, length)?;
    let mut noise = Noise::new(0);
    ms_per_step(device, steps, || {
        let data = host.to_device(device)?;
        learner.step(&data, &mut noise)?;
        Ok(())
    })
}

pub fn run(args: &UpdateArgs) -> Result<Value> {
    against_peer("world-model", "bench/world_model.py", args, json!({}), |device, b, t| {
        ours_ms(b, t, args.steps, device)
    })
}
