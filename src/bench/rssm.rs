//! `cip bench rssm`: the four-block RSSM's two ways to step, side by side in one run, forward
//! and backward: block by block (what the CPU runs) and fused (what other devices run,
//! fewer ops and more FLOPs). A posterior rollout over B sequences of T steps, and an
//! imagination of H steps from N start states, as one update of each does.

use std::time::Instant;

use candle_core::{Device, Tensor};
use serde_json::{json, Value};

use ifactor_cip::device::DeviceSpec;
use ifactor_cip::error::Result;
use ifactor_cip::nn::noise::Noise;
use ifactor_cip::nn::params::Params;
use ifactor_cip::world_model::config::WorldModelConfig;
use ifactor_cip::world_model::rssm::{Rssm, State, Transition};

const EMBED: usize = 1024;
const ACTION: usize = 6;

pub struct RssmBench {
    pub device: DeviceSpec,
    /// (B, T) of the posterior rollout.
    pub observe: (usize, usize),
    /// (N, H) of the imagination.
    pub imagine: (usize, usize),
    pub rounds: usize,
}

/// The sum of every h and z of `states`: one scalar whose backward reaches every step.
fn total(states: &[State]) -> Result<Tensor> {
    let parts: Vec<Tensor> =
        states.iter().flat_map(|s| s.h.iter().chain(&s.z)).map(|t| t.sum_all()).collect::<candle_core::Result<_>>()?;
    Ok(Tensor::stack(&parts, 0)?.sum_all()?)
}

impl RssmBench {
    /// Milliseconds of forward plus backward, best of the rounds.
    fn time(&self, device: &Device, f: &dyn Fn(&mut Noise) -> Result<Tensor>) -> Result<f64> {
        let mut noise = Noise::new(0);
        let mut best = f64::MAX;
        for _ in 0..self.rounds.max(1) + 1 {
            let start = Instant::now();
            f(&mut noise)?.backward()?;
            device.synchronize()?;
            best = best.min(start.elapsed().as_secs_f64() * 1e3);
        }
        Ok(best)
    }

    fn observe_ms(&self, rssm: &Rssm, step: &Transition, device: &Device) -> Result<f64> {
        let (b, t) = self.observe;
        let mut noise = Noise::new(1);
        let embeds: Vec<Tensor> =
            (0..t).map(|_| noise.normal(&(b, EMBED).into(), device)).collect::<candle_core::Result<_>>()?;
        let actions: Vec<Tensor> =
            (0..t).map(|_| noise.normal(&(b, ACTION).into(), device)).collect::<candle_core::Result<_>>()?;
        self.time(device, &|noise| total(&rssm.observe_with(step, &embeds, &actions, noise)?.states))
    }

    fn imagine_ms(&self, rssm: &Rssm, step: &Transition, device: &Device) -> Result<f64> {
        let (n, h) = self.imagine;
        self.time(device, &|noise| {
            let mut states = vec![rssm.initial(n, device)?];
            for _ in 0..h {
                let action = noise.normal(&(n, ACTION).into(), device)?;
                states.push(step.imagine(states.last().expect("a start"), &action, noise)?);
            }
            total(&states)
        })
    }

    pub fn run(&self) -> Result<Value> {
        let device = self.device.open()?;
        let rssm = Rssm::new(Params::new(0).builder(&device), &WorldModelConfig::default(), EMBED, ACTION)?;
        let (blocks, fused) = (Transition::Blocks(&rssm), Transition::Fused(rssm.fused()?));
        let rows = [
            (
                "observe",
                format!("{}x{}", self.observe.0, self.observe.1),
                self.observe_ms(&rssm, &blocks, &device)?,
                self.observe_ms(&rssm, &fused, &device)?,
            ),
            (
                "imagine",
                format!("{}x{}", self.imagine.0, self.imagine.1),
                self.imagine_ms(&rssm, &blocks, &device)?,
                self.imagine_ms(&rssm, &fused, &device)?,
            ),
        ];
        println!("{:<10} {:>10} {:>12} {:>12} {:>8}", "rollout", "size", "blocks ms", "fused ms", "ratio");
        let mut out = Vec::new();
        for (what, size, b, f) in rows {
            println!("{what:<10} {size:>10} {b:>12.1} {f:>12.1} {:>8.3}", f / b);
            out.push(json!({"rollout": what, "size": size, "blocks_ms": b, "fused_ms": f, "fused_over_blocks": f / b}));
        }
        Ok(
            json!({"bench": "rssm", "device": self.device.to_string(), "threads": rayon::current_num_threads(), "rows": out}),
        )
    }
}
