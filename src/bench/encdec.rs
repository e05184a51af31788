//! `cip bench encdec`: one train step of the pixel encoder and decoder (reconstruction loss,
//! backward, gradient clipping at 100, Adam), ours against candle's built-in convs and a
//! PyTorch mirror (`bench/encdec.py`) with the same shapes and thread count, in one run.

use std::time::Instant;

use candle_core::{Device, Module, Tensor};
use rand::{Rng, SeedableRng};
use serde_json::{json, Value};

use super::peer_ms;
use ifactor_cip::encoder::pixel::{preprocess, reconstruction_loss, PixelConfig, PixelDecoder, PixelEncoder};
use ifactor_cip::error::Result;
use ifactor_cip::nn::conv::ConvBackend;
use ifactor_cip::nn::optim::{clip_grad_norm, Adam, AdamConfig};
use ifactor_cip::nn::params::Params;

/// Multiply-accumulates of one forward pass per frame, for the default shapes.
pub fn forward_macs(cfg: &PixelConfig) -> (f64, f64) {
    let d = cfg.depth;
    let enc_ch = [3, d, 2 * d, 4 * d, 8 * d];
    let (mut side, mut macs, mut first) = (64usize, 0f64, 0f64);
    for (i, &k) in cfg.encoder_kernels.iter().enumerate() {
        let out = (side - k) / 2 + 1;
        let m = (out * out * enc_ch[i + 1] * enc_ch[i] * k * k) as f64;
        if i == 0 {
            first = m;
        }
        macs += m;
        side = out;
    }
    let dec_ch = [32 * d, 4 * d, 2 * d, d, 3];
    macs += (32 * d * 32 * d) as f64;
    let mut side = 1usize;
    for (i, &k) in cfg.decoder_kernels.iter().enumerate() {
        macs += (side * side * dec_ch[i] * dec_ch[i + 1] * k * k) as f64;
        side = (side - 1) * 2 + k;
    }
    (macs, first)
}

/// FLOPs of one train step on `batch` frames: forward, input and weight gradients (the
/// first layer's input gradient is skipped).
pub fn train_flops(cfg: &PixelConfig, batch: usize) -> f64 {
    let (macs, first) = forward_macs(cfg);
    2.0 * batch as f64 * (3.0 * macs - first)
}

fn random_frames(batch: usize) -> Result<Tensor> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let bytes: Vec<u8> = (0..batch * 64 * 64 * 3).map(|_| rng.random()).collect();
    Ok(Tensor::from_vec(bytes, (batch, 64, 64, 3), &Device::Cpu)?)
}

/// ms per train step of our model with the given conv backend.
pub fn ours_ms(batch: usize, steps: usize, backend: ConvBackend) -> Result<f64> {
    let cfg = PixelConfig { conv_backend: backend, ..PixelConfig::default() };
    let params = Params::new(0);
    let vb = params.builder(&Device::Cpu);
    let enc = PixelEncoder::new(vb.pp("encoder"), &cfg)?;
    let dec = PixelDecoder::new(vb.pp("decoder"), PixelEncoder::embed_dim(&cfg), &cfg)?;
    let mut opt = Adam::new(params.vars(), AdamConfig { lr: 6e-4, eps: 1e-7, ..Default::default() })?;
    let frames = random_frames(batch)?;
    let mut step = || -> Result<()> {
        let x = preprocess(&frames)?;
        let loss = reconstruction_loss(&dec.forward(&enc.forward(&x)?)?, &x)?;
        let mut grads = loss.backward()?;
        let vars: Vec<_> = opt.vars().cloned().collect();
        clip_grad_norm(&mut grads, &vars, 100.0)?;
        opt.step(&grads)
    };
    step()?;
    let start = Instant::now();
    for _ in 0..steps {
        step()?;
    }
    Ok(start.elapsed().as_secs_f64() * 1e3 / steps as f64)
}

pub struct EncDecBench {
    /// (label, batch) pairs, e.g. ("16x50", 800).
    pub sizes: Vec<(String, usize)>,
    pub steps: usize,
    /// Alternating rounds of ours and the peer; each figure is the best round.
    pub rounds: usize,
    pub peer: bool,
    pub builtin: bool,
}

impl EncDecBench {
    pub fn run(&self) -> Result<Value> {
        let threads = rayon::current_num_threads();
        let cfg = PixelConfig::default();
        let mut rows = Vec::new();
        println!(
            "{:<8} {:>12} {:>14} {:>12} {:>8} {:>10}",
            "batch", "ours ms", "candle ms", "torch ms", "ratio", "GFLOP/s"
        );
        for (label, batch) in &self.sizes {
            let args =
                ["--batch", &batch.to_string(), "--steps", &self.steps.to_string(), "--threads", &threads.to_string()]
                    .map(String::from);
            let (mut ours, mut torch) = (f64::MAX, None::<f64>);
            for _ in 0..self.rounds.max(1) {
                ours = ours.min(ours_ms(*batch, self.steps, ConvBackend::Fast)?);
                if self.peer {
                    let t = peer_ms("bench/encdec.py", &args)?;
                    torch = Some(torch.map_or(t, |best| best.min(t)));
                }
            }
            let builtin = if self.builtin { Some(ours_ms(*batch, 1, ConvBackend::Candle)?) } else { None };
            let gflops = train_flops(&cfg, *batch) / ours * 1e-6;
            let ratio = torch.map(|t| ours / t);
            let show = |v: Option<f64>| v.map(|v| format!("{v:.1}")).unwrap_or_else(|| "-".into());
            println!(
                "{label:<8} {ours:>12.1} {:>14} {:>12} {:>8} {gflops:>10.1}",
                show(builtin),
                show(torch),
                ratio.map(|r| format!("{r:.3}")).unwrap_or_else(|| "-".into())
            );
            rows.push(json!({"size": label, "batch": batch, "ours_ms": ours, "candle_builtin_ms": builtin, "torch_ms": torch, "ratio": ratio, "gflops": gflops}));
        }
        let peak = super::gemm::peak_gflops(1024, 3, gemm::Parallelism::Rayon(threads));
        println!("f32 GEMM peak on {threads} threads: {peak:.1} GFLOP/s");
        Ok(
            json!({"bench": "encdec", "threads": threads, "steps": self.steps, "rounds": self.rounds, "gemm_peak_gflops": peak, "sizes": rows}),
        )
    }
}
