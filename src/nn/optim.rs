//! Adam / AdamW whose state can be saved and restored exactly, and gradient clipping.
//!
//! candle-nn's AdamW keeps its moments private, so a resumed run could not continue the
//! same trajectory. [`Adam`] stores the first and second moments and the step count, and
//! writes them to safetensors under readable names (`m.<param>`, `v.<param>`, `step`).
//!
//! Update (Kingma & Ba 2015, with decoupled weight decay from Loshchilov & Hutter 2019):
//! m <- b1 m + (1 - b1) g, v <- b2 v + (1 - b2) g^2,
//! theta <- theta (1 - lr wd) - lr (m / (1 - b1^t)) / (sqrt(v / (1 - b2^t)) + eps).

use std::collections::HashMap;
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var};

use crate::error::{Error, Result};
use crate::profile::timed;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig { lr: 1e-3, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.0 }
    }
}

pub struct Adam {
    pub config: AdamConfig,
    vars: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    step: u64,
}

impl Adam {
    /// An optimiser over named variables (names become the keys of the saved state).
    pub fn new(vars: Vec<(String, Var)>, config: AdamConfig) -> Result<Self> {
        let zeros = |v: &Var| v.zeros_like();
        let m = vars.iter().map(|(_, v)| zeros(v)).collect::<candle_core::Result<Vec<_>>>()?;
        let v = vars.iter().map(|(_, v)| zeros(v)).collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Adam { config, vars, m, v, step: 0 })
    }

    pub fn step_count(&self) -> u64 {
        self.step
    }

    pub fn vars(&self) -> impl Iterator<Item = &Var> {
        self.vars.iter().map(|(_, v)| v)
    }

    /// One update from the gradients; variables without a gradient are left as they are.
    /// On the CPU each f32 variable is updated in place in three passes (`fused`);
    /// elsewhere with tensor ops (a dozen element-wise passes and allocations).
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.step_with(grads, true)
    }

    fn step_with(&mut self, grads: &GradStore, allow_fused: bool) -> Result<()> {
        self.step += 1;
        let c = self.config;
        let t = self.step as i32;
        let (bias1, bias2) = (1.0 - c.beta1.powi(t), 1.0 - c.beta2.powi(t));
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var) else { continue };
            if allow_fused
                && var.device().is_cpu()
                && var.dtype() == DType::F32
                && var.is_contiguous()
                && self.m[i].is_contiguous()
                && self.v[i].is_contiguous()
            {
                let g = g.contiguous()?;
                self.m[i].inplace_op2(
                    &g,
                    &fused::Moment { decay: c.beta1 as f32, rest: (1.0 - c.beta1) as f32, square: false },
                )?;
                self.v[i].inplace_op2(
                    &g,
                    &fused::Moment { decay: c.beta2 as f32, rest: (1.0 - c.beta2) as f32, square: true },
                )?;
                let update = fused::Update {
                    lr: (c.lr / bias1) as f32,
                    inv_bias2: (1.0 / bias2) as f32,
                    eps: c.eps as f32,
                    keep: (1.0 - c.lr * c.weight_decay) as f32,
                };
                var.as_tensor().inplace_op3(&self.m[i], &self.v[i], &update)?;
                continue;
            }
            let m = ((&self.m[i] * c.beta1)? + (g * (1.0 - c.beta1))?)?;
            let v = ((&self.v[i] * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?;
            let update = ((&m * (c.lr / bias1))? / ((&v * (1.0 / bias2))?.sqrt()? + c.eps)?)?;
            let decayed = if c.weight_decay > 0.0 {
                (var.as_tensor() * (1.0 - c.lr * c.weight_decay))?
            } else {
                var.as_tensor().clone()
            };
            var.set(&(decayed - update)?)?;
            self.m[i] = m;
            self.v[i] = v;
        }
        Ok(())
    }

    /// The moments and step count, as named tensors.
    pub fn state(&self) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        for (i, (name, _)) in self.vars.iter().enumerate() {
            out.insert(format!("m.{name}"), self.m[i].clone());
            out.insert(format!("v.{name}"), self.v[i].clone());
        }
        out.insert("step".into(), Tensor::new(&[self.step as i64], &Device::Cpu)?);
        Ok(out)
    }

    /// Restore the state written by [`Adam::state`]. Every moment must be there with the
    /// shape of its variable; nothing is changed unless all of them are.
    pub fn load_state(&mut self, state: &HashMap<String, Tensor>) -> Result<()> {
        let get = |key: &str, like: &Var| -> Result<Tensor> {
            let t = state.get(key).ok_or_else(|| Error::Msg(format!("optimizer state has no {key}")))?;
            if t.shape() != like.shape() {
                return Err(Error::Msg(format!(
                    "optimizer state {key} has shape {:?}, the parameter {:?}",
                    t.dims(),
                    like.dims()
                )));
            }
            Ok(t.to_device(like.device())?.to_dtype(like.dtype())?)
        };
        let mut m = Vec::with_capacity(self.vars.len());
        let mut v = Vec::with_capacity(self.vars.len());
        for (name, var) in &self.vars {
            m.push(get(&format!("m.{name}"), var)?);
            v.push(get(&format!("v.{name}"), var)?);
        }
        let step = state.get("step").ok_or_else(|| Error::Msg("optimizer state has no step".into()))?;
        self.step = step.to_dtype(DType::I64)?.flatten_all()?.to_vec1::<i64>()?[0] as u64;
        self.m = m;
        self.v = v;
        Ok(())
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        crate::nn::store::write_tensors(&self.state()?, path)
    }

    pub fn load(&mut self, path: &Path) -> Result<()> {
        let state = candle_core::safetensors::load(path, &Device::Cpu)?;
        self.load_state(&state)
    }
}

/// Adam's passes as in-place candle ops on contiguous f32 CPU storage.
mod fused {
    use candle_core::{CpuStorage, InplaceOp2, InplaceOp3, Layout, Result};

    use crate::nn::pointwise::{f32_slice as slice, f32_slice_mut as slice_mut};

    /// m <- decay m + rest g (or g^2 with `square`), with rest = 1 - decay rounded from f64
    /// as the tensor ops round it, so that both paths give the same bits.
    pub struct Moment {
        pub decay: f32,
        pub rest: f32,
        pub square: bool,
    }

    impl InplaceOp2 for Moment {
        fn name(&self) -> &'static str {
            "adam-moment"
        }

        fn cpu_fwd(&self, s1: &mut CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<()> {
            let (m, g) = (slice_mut(s1, l1, self.name())?, slice(s2, l2, self.name())?);
            let (d, e) = (self.decay, self.rest);
            if self.square {
                m.iter_mut().zip(g).for_each(|(m, &g)| *m = d * *m + e * (g * g));
            } else {
                m.iter_mut().zip(g).for_each(|(m, &g)| *m = d * *m + e * g);
            }
            Ok(())
        }
    }

    /// theta <- keep theta - lr m / (sqrt(v inv_bias2) + eps), with lr holding 1 / bias1.
    pub struct Update {
        pub lr: f32,
        pub inv_bias2: f32,
        pub eps: f32,
        pub keep: f32,
    }

    impl InplaceOp3 for Update {
        fn name(&self) -> &'static str {
            "adam-update"
        }

        fn cpu_fwd(
            &self,
            s1: &mut CpuStorage,
            l1: &Layout,
            s2: &CpuStorage,
            l2: &Layout,
            s3: &CpuStorage,
            l3: &Layout,
        ) -> Result<()> {
            let (theta, m, v) =
                (slice_mut(s1, l1, self.name())?, slice(s2, l2, self.name())?, slice(s3, l3, self.name())?);
            for ((t, &m), &v) in theta.iter_mut().zip(m).zip(v) {
                *t = self.keep * *t - self.lr * m / ((v * self.inv_bias2).sqrt() + self.eps);
            }
            Ok(())
        }
    }
}

/// Scale the gradients of `vars` so that their global L2 norm is at most `max_norm`.
/// Returns the norm before clipping.
pub fn clip_grad_norm<'a>(
    grads: &mut GradStore,
    vars: impl IntoIterator<Item = &'a Var>,
    max_norm: f64,
) -> Result<f64> {
    let vars: Vec<&Var> = vars.into_iter().collect();
    // Each gradient's sum of squares, read in one transfer and summed in f64 in order.
    let squares: Vec<Tensor> = vars
        .iter()
        .filter_map(|v| grads.get(v))
        .map(|g| g.sqr()?.sum_all()?.reshape(1))
        .collect::<candle_core::Result<_>>()?;
    let total: f64 = match squares.is_empty() {
        true => 0.0,
        false => Tensor::cat(&squares, 0)?.to_dtype(DType::F64)?.to_vec1::<f64>()?.iter().sum(),
    };
    let norm = total.sqrt();
    if norm > max_norm {
        let scale = max_norm / (norm + 1e-6);
        for var in vars {
            if let Some(g) = grads.remove(var) {
                grads.insert(var, (g * scale)?);
            }
        }
    }
    Ok(norm)
}

/// Backpropagate `loss`, clip the gradient norm of `opt`'s variables at `max_norm` and take
/// one step. Returns the norm before clipping.
pub fn clipped_step(opt: &mut Adam, loss: &Tensor, max_norm: f64) -> Result<f32> {
    let mut grads = timed("backward", || loss.backward())?;
    let vars: Vec<Var> = opt.vars().cloned().collect();
    let norm = timed("clip", || clip_grad_norm(&mut grads, &vars, max_norm))?;
    timed("adam", || opt.step(&grads))?;
    Ok(norm as f32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::params::Params;

    fn quadratic_grads(w: &Var) -> GradStore {
        let target = Tensor::new(&[1f32, -2.0, 3.0], &Device::Cpu).unwrap();
        (w.as_tensor() - target).unwrap().sqr().unwrap().sum_all().unwrap().backward().unwrap()
    }

    fn setup() -> (Var, Adam) {
        let p = Params::new(0);
        p.builder(&Device::Cpu).get_with_hints(3, "w", candle_nn::Init::Randn { mean: 0.0, stdev: 1.0 }).unwrap();
        let vars = p.vars();
        let w = vars[0].1.clone();
        (w, Adam::new(vars, AdamConfig { lr: 0.1, weight_decay: 0.01, ..Default::default() }).unwrap())
    }

    #[test]
    fn the_fused_step_matches_the_tensor_op_step() {
        let ((w1, mut fused), (w2, mut plain)) = (setup(), setup());
        for _ in 0..10 {
            fused.step(&quadratic_grads(&w1)).unwrap();
            plain.step_with(&quadratic_grads(&w2), false).unwrap();
        }
        let (a, b) = (w1.as_tensor().to_vec1::<f32>().unwrap(), w2.as_tensor().to_vec1::<f32>().unwrap());
        // Bit for bit: runs keep their results whichever path their device takes.
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&a), bits(&b), "{a:?} {b:?}");
        let (sa, sb) = (fused.state().unwrap(), plain.state().unwrap());
        let v = |s: &HashMap<String, Tensor>, k: &str| s[k].to_vec1::<f32>().unwrap();
        assert_eq!(bits(&v(&sa, "v.w")), bits(&v(&sb, "v.w")));
        assert_eq!(bits(&v(&sa, "m.w")), bits(&v(&sb, "m.w")));
    }

    #[test]
    fn adam_minimises_a_quadratic() {
        let (w, mut opt) = setup();
        for _ in 0..300 {
            let g = quadratic_grads(&w);
            opt.step(&g).unwrap();
        }
        let got = w.as_tensor().to_vec1::<f32>().unwrap();
        for (a, b) in got.iter().zip([1.0, -2.0, 3.0]) {
            assert!((a - b).abs() < 0.1, "{got:?}");
        }
    }

    #[test]
    fn saved_state_reloads_to_a_bit_identical_next_step() {
        let dir = std::env::temp_dir().join(format!("cip-adam-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (w, mut opt) = setup();
        for _ in 0..5 {
            opt.step(&quadratic_grads(&w)).unwrap();
        }
        opt.save(&dir.join("adam.safetensors")).unwrap();
        let before = w.as_tensor().copy().unwrap();
        opt.step(&quadratic_grads(&w)).unwrap();
        let expected = w.as_tensor().to_vec1::<f32>().unwrap();

        let (w2, mut fresh) = setup();
        w2.set(&before).unwrap();
        fresh.load(&dir.join("adam.safetensors")).unwrap();
        assert_eq!(fresh.step_count(), 5);
        fresh.step(&quadratic_grads(&w2)).unwrap();
        let got = w2.as_tensor().to_vec1::<f32>().unwrap();
        assert_eq!(
            got.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            expected.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
        std::fs::remove_dir_all(dir).ok();
    }

    #[test]
    fn clipping_scales_gradients_to_the_norm() {
        let a = Var::new(&[3f32, 0.0], &Device::Cpu).unwrap();
        let b = Var::new(&[0f32, 4.0], &Device::Cpu).unwrap();
        let loss = ((a.as_tensor().sqr().unwrap().sum_all().unwrap()
            + b.as_tensor().sqr().unwrap().sum_all().unwrap())
        .unwrap()
            * 0.5)
            .unwrap();
        let mut grads = loss.backward().unwrap();
        let norm = clip_grad_norm(&mut grads, [&a, &b], 1.0).unwrap();
        assert!((norm - 5.0).abs() < 1e-6);
        let ga = grads.get(&a).unwrap().to_vec1::<f32>().unwrap();
        let gb = grads.get(&b).unwrap().to_vec1::<f32>().unwrap();
        let after = (ga.iter().chain(&gb).map(|v| v * v).sum::<f32>()).sqrt();
        assert!((after - 1.0).abs() < 1e-5, "{after}");
        assert!((ga[0] / gb[1] - 0.75).abs() < 1e-6, "direction is kept");
        // Below the threshold nothing changes.
        let norm = clip_grad_norm(&mut grads, [&a, &b], 10.0).unwrap();
        assert!((norm - 1.0).abs() < 1e-5);
    }
}
