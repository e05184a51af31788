//! `cip bench parity --device cuda`: one world-model loss computed on the device and on the
//! CPU from the same weights, batch and noise; every logged term and every parameter's
//! gradient must agree. It covers the ops of a world-model update on the device: the
//! gathered convolutions, the dense layers, the fused RSSM (the CPU steps block by block),
//! the MI estimators and the KL terms.

use std::collections::BTreeMap;

use candle_core::Device;
use serde_json::{json, Value};

use super::world_model::{synthetic, ACTION_DIM};
use ifactor_cip::device::DeviceSpec;
use ifactor_cip::error::{Error, Result};
use ifactor_cip::nn::noise::Noise;
use ifactor_cip::world_model::batch::Batch;
use ifactor_cip::world_model::config::WorldModelConfig;
use ifactor_cip::world_model::learner::WorldModelLearner;

/// Gradients may differ by this much, relative to the largest CPU gradient of the same
/// parameter, and logged terms relative to their size.
const TOLERANCE: f64 = 1e-3;

/// The logged terms and each parameter's gradient, on the CPU as f32 values.
type Computed = (BTreeMap<String, f32>, BTreeMap<String, Vec<f32>>);

fn compute(host: &Batch, device: &Device) -> Result<Computed> {
    let learner = WorldModelLearner::new(&WorldModelConfig::default(), ACTION_DIM, false, 0, device)?;
    let batch = host.to_device(device)?;
    let losses = learner.model.loss(&batch, &learner.estimators, &mut Noise::new(7))?;
    let grads = losses.model.backward()?;
    let mut out = BTreeMap::new();
    for (name, var) in learner.params.vars() {
        if let Some(g) = grads.get(&var) {
            out.insert(name, g.flatten_all()?.to_device(&Device::Cpu)?.to_vec1::<f32>()?);
        }
    }
    Ok((losses.metrics.read()?, out))
}

fn worst(a: &[f32], b: &[f32]) -> f64 {
    let scale = b.iter().map(|v| v.abs()).fold(0f32, f32::max).max(1e-6) as f64;
    a.iter().zip(b).map(|(x, y)| (x - y).abs() as f64).fold(0.0, f64::max) / scale
}

pub fn run(device: DeviceSpec, batch: usize, length: usize) -> Result<Value> {
    let host = synthetic(batch, length)?;
    let (terms, grads) = compute(&host, &device.open()?)?;
    let (cpu_terms, cpu_grads) = compute(&host, &Device::Cpu)?;
    let mut rows: Vec<(String, f64)> = terms.iter().map(|(k, v)| (k.clone(), worst(&[*v], &[cpu_terms[k]]))).collect();
    rows.extend(grads.iter().map(|(k, g)| (format!("grad {k}"), worst(g, &cpu_grads[k]))));
    rows.sort_by(|a, b| b.1.total_cmp(&a.1));
    println!("{device} against the CPU, world-model loss at {batch}x{length}: the largest relative differences");
    for (name, err) in rows.iter().take(8) {
        println!("  {name:<60} {err:.2e}");
    }
    let bad: Vec<&(String, f64)> = rows.iter().filter(|(_, e)| e.is_nan() || *e > TOLERANCE).collect();
    let n = rows.len();
    if !bad.is_empty() {
        let list: Vec<String> = bad.iter().map(|(k, e)| format!("{k} ({e:.2e})")).collect();
        return Err(Error::Msg(format!(
            "parity: {} of {n} values differ beyond {TOLERANCE}: {}",
            bad.len(),
            list.join(", ")
        )));
    }
    println!("all {n} terms and gradients agree within {TOLERANCE}");
    Ok(
        json!({"bench": "parity", "device": device.to_string(), "values": n, "worst": rows[0].1, "worst_name": rows[0].0}),
    )
}
