//! The value function of imagination training and its slow target: the
//! lambda-returns bootstrap from the target, which trails the online value by a hard copy
//! (or a partial move) every few updates, as in Dreamer v2.

use candle_core::{Device, Module, Result, Tensor};

use crate::nn::params::Params;
use crate::nn::{Act, Mlp};

pub struct Value {
    pub net: Mlp,
    pub target: Mlp,
    pub params: Params,
    pub target_params: Params,
}

impl Value {
    /// The online value from `seed`, and its target starting as an exact copy.
    pub fn new(seed: u64, input: usize, hidden: &[usize], device: &Device) -> Result<Self> {
        let params = Params::new(seed);
        let target_params = Params::new(seed);
        let net = Mlp::new(params.builder(device).pp("value"), input, hidden, 1, Act::Elu)?;
        let target = Mlp::new(target_params.builder(device).pp("value"), input, hidden, 1, Act::Elu)?;
        Ok(Value { net, target, params, target_params })
    }

    /// v(s), shape (N,).
    pub fn online(&self, x: &Tensor) -> Result<Tensor> {
        self.net.forward(x)?.squeeze(1)
    }

    /// The slow target v'(s), shape (N,). Gradients reach x, never the target's weights
    /// (it moves by [`Value::move_target`] alone).
    pub fn slow(&self, x: &Tensor) -> Result<Tensor> {
        self.target.frozen().forward(x)?.squeeze(1)
    }

    /// target <- (1 - fraction) target + fraction online.
    pub fn move_target(&self, fraction: f64) -> Result<()> {
        self.target_params.move_toward(&self.params, fraction)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_target_starts_equal_stays_put_and_follows_when_moved() {
        let v = Value::new(3, 4, &[8], &Device::Cpu).unwrap();
        let x = Tensor::ones((2, 4), candle_core::DType::F32, &Device::Cpu).unwrap();
        let same = |a: &Tensor, b: &Tensor| a.to_vec1::<f32>().unwrap() == b.to_vec1::<f32>().unwrap();
        assert!(same(&v.online(&x).unwrap(), &v.slow(&x).unwrap()));
        for (_, var) in v.params.vars() {
            var.set(&(var.as_tensor() + 0.1).unwrap()).unwrap();
        }
        assert!(!same(&v.online(&x).unwrap(), &v.slow(&x).unwrap()), "the target trails the online value");
        v.move_target(1.0).unwrap();
        assert!(same(&v.online(&x).unwrap(), &v.slow(&x).unwrap()));
    }
}
