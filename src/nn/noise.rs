//! Seeded noise for sampling latents and actions: candle's CPU RNG cannot be seeded, so
//! every random tensor is built from this ChaCha RNG.

use candle_core::{Device, Result, Shape, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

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

/// A ChaCha RNG's exact position (seed, stream, word position), as a checkpoint stores it.
/// The word position is a u128, which JSON numbers cannot hold, so it is written as a string.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RngState {
    seed: Vec<u8>,
    stream: u64,
    word_pos: String,
}

impl RngState {
    pub fn of(rng: &ChaCha8Rng) -> Self {
        RngState { seed: rng.get_seed().to_vec(), stream: rng.get_stream(), word_pos: rng.get_word_pos().to_string() }
    }

    /// The RNG at the recorded position.
    pub fn rng(&self) -> crate::Result<ChaCha8Rng> {
        let bad = || crate::Error::Msg(format!("checkpoint: bad RNG state {self:?}"));
        let seed: [u8; 32] = self.seed.clone().try_into().map_err(|_| bad())?;
        let mut rng = ChaCha8Rng::from_seed(seed);
        rng.set_stream(self.stream);
        rng.set_word_pos(self.word_pos.parse::<u128>().map_err(|_| bad())?);
        Ok(rng)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn an_rng_restored_from_its_state_draws_the_same_numbers() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        rng.set_stream(3);
        let _: Vec<u32> = (0..17).map(|_| rng.random()).collect();
        let mut back = RngState::of(&rng).rng().unwrap();
        let a: Vec<u64> = (0..10).map(|_| rng.random()).collect();
        let b: Vec<u64> = (0..10).map(|_| back.random()).collect();
        assert_eq!(a, b);
    }
}
