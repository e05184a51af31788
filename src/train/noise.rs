//! Seeded noise for sampling latents and actions: candle's CPU RNG cannot be seeded, so
//! every random tensor is built from this ChaCha RNG.

use candle_core::{Device, Result, Shape, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

pub struct Noise {
    pub rng: ChaCha8Rng,
}

impl Noise {
    pub fn new(seed: u64) -> Self {
        Noise { rng: ChaCha8Rng::seed_from_u64(seed) }
    }

    /// Standard normal values of the given shape.
    pub fn normal(&mut self, shape: &Shape, device: &Device) -> Result<Tensor> {
        let v: Vec<f32> = (0..shape.elem_count()).map(|_| StandardNormal.sample(&mut self.rng)).collect();
        Tensor::from_vec(v, shape, device)
    }

    /// Uniform values in [0, 1) of the given shape.
    pub fn uniform(&mut self, shape: &Shape, device: &Device) -> Result<Tensor> {
        use rand::Rng;
        let v: Vec<f32> = (0..shape.elem_count()).map(|_| self.rng.random::<f32>()).collect();
        Tensor::from_vec(v, shape, device)
    }
}
