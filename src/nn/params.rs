//! Parameters with seeded initialisation.
//!
//! candle's CPU RNG cannot be seeded, so `VarMap`'s random inits differ from run to run.
//! [`Params`] is a `VarBuilder` backend that draws every initial value from a seeded ChaCha
//! RNG instead, in the order the model asks for them. The usual candle idioms (`vb.pp(..)`,
//! `candle_nn::linear(.., vb)`) work unchanged.

use std::sync::{Arc, Mutex};

use candle_core::{CpuStorage, DType, Device, InplaceOp2, Layout, Result, Shape, Tensor, Var};
use candle_nn::init::NormalOrUniform;
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::pointwise::{f32_slice as slice, f32_slice_mut as slice_mut};

#[derive(Clone)]
pub struct Params {
    pub varmap: VarMap,
    rng: Arc<Mutex<ChaCha8Rng>>,
}

impl Params {
    pub fn new(seed: u64) -> Self {
        Params { varmap: VarMap::new(), rng: Arc::new(Mutex::new(ChaCha8Rng::seed_from_u64(seed))) }
    }

    /// A VarBuilder over these parameters (f32, on `device`).
    pub fn builder(&self, device: &Device) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(self.clone()), DType::F32, device.clone())
    }

    /// All variables, sorted by name.
    pub fn vars(&self) -> Vec<(String, Var)> {
        let data = self.varmap.data().lock().unwrap();
        let mut vars: Vec<_> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        vars
    }

    /// self <- (1 - fraction) self + fraction online, variable by variable: the slow
    /// targets' Polyak step (a hard copy at fraction 1). Both sets must have the same names.
    /// On the CPU each f32 variable is updated in place in one pass, with the bits of the
    /// tensor ops (`fused: false`).
    pub fn move_toward(&self, online: &Params, fraction: f64) -> Result<()> {
        self.move_toward_with(online, fraction, true)
    }

    fn move_toward_with(&self, online: &Params, fraction: f64, fused: bool) -> Result<()> {
        let op = Polyak { keep: (1.0 - fraction) as f32, take: fraction as f32 };
        for ((name, online), (tname, target)) in online.vars().iter().zip(self.vars()) {
            debug_assert_eq!(name, &tname);
            let (t, o) = (target.as_tensor(), online.as_tensor());
            if fused && t.device().is_cpu() && t.dtype() == DType::F32 && t.is_contiguous() && o.is_contiguous() {
                t.inplace_op2(o, &op)?;
            } else {
                target.set(&((t * (1.0 - fraction))? + (o * fraction)?)?)?;
            }
        }
        Ok(())
    }

    fn draw(&self, shape: &Shape, init: Init, device: &Device) -> Result<Tensor> {
        let n = shape.elem_count();
        let mut rng = self.rng.lock().unwrap();
        let (dist, a, b) = match init {
            Init::Const(c) => return Tensor::full(c as f32, shape, device),
            Init::Uniform { lo, up } => (NormalOrUniform::Uniform, lo, up),
            Init::Randn { mean, stdev } => (NormalOrUniform::Normal, mean, stdev),
            Init::Kaiming { dist, fan, non_linearity } => {
                let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
                match dist {
                    NormalOrUniform::Uniform => (dist, -(3f64.sqrt()) * std, 3f64.sqrt() * std),
                    NormalOrUniform::Normal => (dist, 0.0, std),
                }
            }
        };
        let values: Vec<f32> = match dist {
            NormalOrUniform::Uniform => (0..n).map(|_| rng.random_range(a..b) as f32).collect(),
            NormalOrUniform::Normal => (0..n).map(|_| (a + b * rng.sample::<f64, _>(StandardNormal)) as f32).collect(),
        };
        Tensor::from_vec(values, shape, device)
    }
}

/// t <- (t keep + 0) + (o take + 0): the tensor ops' affine maps and sum, in one pass.
struct Polyak {
    keep: f32,
    take: f32,
}

impl InplaceOp2 for Polyak {
    fn name(&self) -> &'static str {
        "polyak"
    }

    fn cpu_fwd(&self, s1: &mut CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<()> {
        let (t, o) = (slice_mut(s1, l1, self.name())?, slice(s2, l2, self.name())?);
        t.iter_mut().zip(o).for_each(|(t, &o)| *t = (*t * self.keep + 0.0) + (o * self.take + 0.0));
        Ok(())
    }
}

impl SimpleBackend for Params {
    fn get(&self, shape: Shape, name: &str, init: Init, dtype: DType, device: &Device) -> Result<Tensor> {
        if let Some(var) = self.varmap.data().lock().unwrap().get(name) {
            if var.shape() != &shape {
                candle_core::bail!(
                    "parameter {name}: shape {:?} was asked for, but it exists with {:?}",
                    shape,
                    var.shape()
                );
            }
            return Ok(var.as_tensor().clone());
        }
        let var = Var::from_tensor(&self.draw(&shape, init, device)?.to_dtype(dtype)?)?;
        let tensor = var.as_tensor().clone();
        self.varmap.data().lock().unwrap().insert(name.to_string(), var);
        Ok(tensor)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _device: &Device) -> Result<Tensor> {
        match self.varmap.data().lock().unwrap().get(name) {
            Some(v) => Ok(v.as_tensor().clone()),
            None => candle_core::bail!("parameter {name} does not exist"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.varmap.data().lock().unwrap().contains_key(name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn init(seed: u64) -> Vec<f32> {
        let p = Params::new(seed);
        let vb = p.builder(&Device::Cpu);
        let l = candle_nn::linear(8, 4, vb.pp("fc")).unwrap();
        let w = l.weight().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let n = vb.get_with_hints((16,), "noise", Init::Randn { mean: 0.0, stdev: 1.0 }).unwrap();
        w.into_iter().chain(n.to_vec1::<f32>().unwrap()).collect()
    }

    #[test]
    fn same_seed_same_init_and_different_seeds_differ() {
        assert_eq!(init(7), init(7));
        assert_ne!(init(7), init(8));
    }

    #[test]
    fn the_fused_polyak_step_matches_the_tensor_ops_bit_for_bit() {
        let net = |seed| {
            let p = Params::new(seed);
            candle_nn::linear(7, 5, p.builder(&Device::Cpu).pp("fc")).unwrap();
            p
        };
        let (online, fused, plain) = (net(1), net(2), net(2));
        for _ in 0..3 {
            fused.move_toward_with(&online, 0.005, true).unwrap();
            plain.move_toward_with(&online, 0.005, false).unwrap();
        }
        let bits = |p: &Params| -> Vec<u32> {
            p.vars()
                .iter()
                .flat_map(|(_, v)| v.flatten_all().unwrap().to_vec1::<f32>().unwrap())
                .map(f32::to_bits)
                .collect()
        };
        assert_eq!(bits(&fused), bits(&plain));
        assert_ne!(bits(&fused), bits(&net(2)), "the targets moved");
        fused.move_toward(&online, 1.0).unwrap();
        assert_eq!(bits(&fused), bits(&online), "fraction 1 copies");
    }

    #[test]
    fn kaiming_bounds_follow_the_fan_in() {
        let p = Params::new(0);
        let w =
            p.builder(&Device::Cpu).get_with_hints((64, 100), "w", candle_nn::init::DEFAULT_KAIMING_UNIFORM).unwrap();
        let bound = 2f32.sqrt() * 3f32.sqrt() / 10.0;
        let max = w.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(max <= bound && max > 0.9 * bound, "max {max}, bound {bound}");
    }
}
