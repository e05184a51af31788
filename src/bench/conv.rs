//! `cip bench conv`: forward and backward of each encoder and decoder layer, our ops against
//! candle's built-in ones, on the same inputs.

use candle_core::{Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use serde_json::{json, Value};

use super::rate;
use ifactor_cip::error::Result;
use ifactor_cip::nn::conv::{conv_layer, ConvBackend, ConvSpec};
use ifactor_cip::nn::Act;

/// (name, transpose, c_in, c_out, input side, kernel) of the default encoder and decoder.
const LAYERS: &[(&str, bool, usize, usize, usize, usize)] = &[
    ("enc0 3->32", false, 3, 32, 64, 4),
    ("enc1 32->64", false, 32, 64, 31, 4),
    ("enc2 64->128", false, 64, 128, 14, 4),
    ("enc3 128->256", false, 128, 256, 6, 4),
    ("dec0 1024->128", true, 1024, 128, 1, 5),
    ("dec1 128->64", true, 128, 64, 5, 5),
    ("dec2 64->32", true, 64, 32, 13, 6),
    ("dec3 32->3", true, 32, 3, 30, 6),
];

fn random(shape: &[usize], rng: &mut impl Rng) -> Result<Tensor> {
    let v: Vec<f32> = (0..shape.iter().product::<usize>()).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    Ok(Tensor::from_vec(v, shape, &Device::Cpu)?)
}

/// Forward plus backward of conv + ReLU (input and weight gradients, none for the raw-pixel
/// layer), calls per second.
fn layer_rate(backend: ConvBackend, transpose: bool, x: &Tensor, w: &Var, steps: usize) -> Result<f64> {
    let step = || -> Result<()> {
        let y = conv_layer(x, w, None, ConvSpec { stride: 2, pad: 0, transpose, act: Some(Act::Relu), backend })?;
        y.sum_all()?.backward()?;
        Ok(())
    };
    step()?;
    rate(steps, step)
}

pub fn run(batch: usize, steps: usize) -> Result<Value> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let mut rows = Vec::new();
    println!("batch {batch}: forward + backward, ms per call");
    println!("{:<16} {:>10} {:>12} {:>9}", "layer", "ours", "candle", "speed-up");
    for &(name, transpose, c_in, c_out, side, k) in LAYERS {
        let input = random(&[batch, c_in, side, side], &mut rng)?;
        // The first layer sees raw pixels (no input gradient); the others see activations.
        let x = if name.starts_with("enc0") { input } else { Var::from_tensor(&input)?.as_tensor().clone() };
        let w_shape = if transpose { [c_in, c_out, k, k] } else { [c_out, c_in, k, k] };
        let w = Var::from_tensor(&random(&w_shape, &mut rng)?)?;
        let ours = 1e3 / layer_rate(ConvBackend::Fast, transpose, &x, &w, steps)?;
        let candle = 1e3 / layer_rate(ConvBackend::Candle, transpose, &x, &w, steps.div_ceil(4))?;
        println!("{name:<16} {ours:>10.2} {candle:>12.2} {:>8.1}x", candle / ours);
        rows.push(json!({"layer": name, "ours_ms": ours, "candle_ms": candle, "speedup": candle / ours}));
    }
    Ok(json!({"bench": "conv", "batch": batch, "threads": rayon::current_num_threads(), "layers": rows}))
}
