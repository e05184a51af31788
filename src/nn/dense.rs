//! Fast CPU dense layers: y = act(x W^T + b) as one candle custom op, forward and backward
//! written on the `gemm` crate.
//!
//! candle runs a `Linear` and its activation as four ops, each with its own buffer and pass
//! (the product, the broadcast bias, the activation), and the backward as more (ReLU's alone
//! is a zero tensor, a comparison, a cast and a product). Here the bias is the product's
//! starting value, the activation is applied in place (ELU's exponential by a polynomial
//! that vectorises; libm's expm1 was a fifth of a SAC update), and the backward is the
//! activation's gradient in one pass, then dW = g^T x, db = sum_n g and dx = g W. The weight gradients
//! are skipped when W tracks no gradient (a critic the actor's step reads through,
//! [`crate::nn::Mlp::frozen`]), dx when x tracks none.
//!
//! ELU's gradient is read off its output: for x < 0, d elu(x)/dx = exp(x) = y + 1. On other
//! devices, dtypes or activations the layer is candle's own ops.

use candle_core::{
    backend::BackendStorage, CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor,
};
use gemm::Parallelism;

use crate::nn::gemm::{matmul, View};
use crate::nn::pointwise::{expm1_nonpositive, f32_slice, par_apply, par_zip};

use super::Act;

/// y = act(x W^T + b) for x (..., I), W (O, I), b (O).
pub fn dense(x: &Tensor, w: &Tensor, b: Option<&Tensor>, act: Option<Act>) -> Result<Tensor> {
    let fast =
        x.device().is_cpu() && x.dtype() == DType::F32 && w.dtype() == DType::F32 && !matches!(act, Some(Act::Tanh));
    if !fast {
        return candle(x, w, b, act);
    }
    let (o, i) = w.dims2()?;
    let lead = x.dims()[..x.rank() - 1].to_vec();
    let x2 = x.reshape(((), i))?.contiguous()?;
    let zeros;
    let b = match b {
        Some(b) => b,
        None => {
            zeros = Tensor::zeros(o, DType::F32, x.device())?;
            &zeros
        }
    };
    let y = x2.apply_op3(&w.contiguous()?, &b.contiguous()?, DenseOp { act })?;
    y.reshape([lead, vec![o]].concat())
}

/// x W^T + b as `candle_nn::Linear` computes it, for x (N, I). Where W tracks no gradient (a
/// frozen copy, [`super::frozen_linear`]) the product is one op whose backward returns dx
/// alone: the same product and the same dx as candle's, whose matmul computes dW even for
/// a constant W (the actor's step through the dynamics had spent a tenth of its time there).
pub fn linear(l: &candle_nn::Linear, x: &Tensor) -> Result<Tensor> {
    let w = l.weight();
    if w.track_op() || x.rank() != 2 {
        return candle_core::Module::forward(l, x);
    }
    let y = x.apply_op2(&w.t()?, ConstRhs)?;
    match l.bias() {
        Some(b) => y.broadcast_add(b),
        None => Ok(y),
    }
}

/// lhs (M, K) . rhs (K, N) by the same product as candle's matmul, with a gradient for lhs only.
struct ConstRhs;

impl CustomOp2 for ConstRhs {
    fn name(&self) -> &'static str {
        "matmul-const-rhs"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        cpu_product(s1, l1, s2, l2, self.name())
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        s1: &candle_core::CudaStorage,
        l1: &Layout,
        s2: &candle_core::CudaStorage,
        l2: &Layout,
    ) -> Result<(candle_core::CudaStorage, Shape)> {
        let ((m, k), n) = (l1.shape().dims2()?, l2.shape().dims2()?.1);
        Ok((s1.matmul(s2, (1, m, n, k), l1, l2)?, Shape::from((m, n))))
    }

    fn bwd(
        &self,
        _lhs: &Tensor,
        rhs: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        // As candle's matmul backward forms its lhs gradient.
        Ok((Some(product(grad, &rhs.t()?)?), None))
    }
}

/// a (M, K) . b (K, N) with no gradient (a backward pass's own products): on the CPU the
/// same call into `gemm` as candle's matmul, so the same bits, counted by [`crate::profile`].
fn product(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    match a.device().is_cpu() && a.dtype() == DType::F32 && b.dtype() == DType::F32 {
        true => a.apply_op2_no_bwd(b, &Product),
        false => a.matmul(b),
    }
}

struct Product;

impl CustomOp2 for Product {
    fn name(&self) -> &'static str {
        "fast-dense-product"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        cpu_product(s1, l1, s2, l2, self.name())
    }
}

/// The product of two 2-D f32 operands of any strides.
fn cpu_product(s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, what: &str) -> Result<(CpuStorage, Shape)> {
    let ((a, (m, k), sa), (b, (k2, n), sb)) = (strided(s1, l1, what)?, strided(s2, l2, what)?);
    if k != k2 {
        candle_core::bail!("{what}: a {m} x {k} matrix times a {k2} x {n} one");
    }
    let mut y = vec![0f32; m * n];
    matmul(&mut y, false, View::strided(a, (m, k), sa), View::strided(b, (k, n), sb), parallelism());
    Ok((CpuStorage::F32(y), Shape::from((m, n))))
}

/// A 2-D f32 operand's data from its first element, its shape and its strides.
type Strided<'a> = (&'a [f32], (usize, usize), (usize, usize));

fn strided<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<Strided<'a>> {
    let CpuStorage::F32(data) = s else { candle_core::bail!("{what}: only f32 is supported, got {:?}", s.dtype()) };
    let stride = l.stride();
    Ok((&data[l.start_offset()..], l.shape().dims2()?, (stride[0], stride[1])))
}

/// The same layer from candle's ops (and the reference the tests compare with).
pub fn candle(x: &Tensor, w: &Tensor, b: Option<&Tensor>, act: Option<Act>) -> Result<Tensor> {
    let y = linear(&candle_nn::Linear::new(w.clone(), b.cloned()), x)?;
    match act {
        Some(a) => a.apply(&y),
        None => Ok(y),
    }
}

fn parallelism() -> Parallelism {
    match candle_core::utils::get_num_threads() {
        n if n > 1 => Parallelism::Rayon(n),
        _ => Parallelism::None,
    }
}

/// The forward op: operands x (N, I), W (O, I), b (O).
struct DenseOp {
    act: Option<Act>,
}

impl CustomOp3 for DenseOp {
    fn name(&self) -> &'static str {
        "fast-dense"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, w, b) =
            (f32_slice(s1, l1, self.name())?, f32_slice(s2, l2, self.name())?, f32_slice(s3, l3, self.name())?);
        let (n, i) = l1.shape().dims2()?;
        let o = l2.shape().dims2()?.0;
        let mut y = Vec::with_capacity(n * o);
        for _ in 0..n {
            y.extend_from_slice(b);
        }
        // x (N, I) . W^T (I, O): W^T's rows are W's columns.
        matmul(&mut y, true, View::row_major(x, n, i), View::row_major(w, o, i).t(), parallelism());
        match self.act {
            Some(Act::Relu) => par_apply(&mut y, |v| v.max(0.0)),
            Some(Act::Elu) => par_apply(&mut y, |v| {
                let neg = expm1_nonpositive(v.min(0.0));
                if v > 0.0 {
                    v
                } else {
                    neg
                }
            }),
            Some(Act::Tanh) => candle_core::bail!("fast-dense: tanh goes through candle's ops"),
            None => {}
        }
        Ok((CpuStorage::F32(y), Shape::from((n, o))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        // g: the gradient before the activation.
        let g = match self.act {
            Some(act) => dy.contiguous()?.apply_op2_no_bwd(y, &ActGrad { act })?,
            None => dy.clone(),
        };
        let (dw, db) = match w.track_op() {
            true => (Some(product(&g.t()?, x)?), Some(g.contiguous()?.apply_op1_no_bwd(&ColumnSums)?)),
            false => (None, None),
        };
        let dx = if x.track_op() { Some(product(&g, w)?) } else { None };
        Ok((dx, dw, db))
    }
}

/// The sums over the rows of an (N, O) matrix, row after row: the order of candle's
/// `sum(0)`, so the same bits, in a vectorised pass (candle's strided reduction had been a
/// tenth of a SAC update).
struct ColumnSums;

impl CustomOp1 for ColumnSums {
    fn name(&self) -> &'static str {
        "fast-dense-column-sums"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = f32_slice(s, l, self.name())?;
        let o = l.shape().dims2()?.1;
        let mut sums = vec![0f32; o];
        for row in g.chunks_exact(o) {
            sums.iter_mut().zip(row).for_each(|(s, &v)| *s += v);
        }
        Ok((CpuStorage::F32(sums), Shape::from(o)))
    }
}

/// (output gradient, activation output) -> the gradient before the activation, read off
/// the output: ReLU passes it where y > 0; ELU too, and scales it by y + 1 elsewhere.
struct ActGrad {
    act: Act,
}

impl CustomOp2 for ActGrad {
    fn name(&self) -> &'static str {
        "fast-dense-act-grad"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (dy, y) = (f32_slice(s1, l1, self.name())?, f32_slice(s2, l2, self.name())?);
        let g: Vec<f32> = match self.act {
            Act::Relu => par_zip(dy, y, |d, y| if y > 0.0 { d } else { 0.0 }),
            Act::Elu => par_zip(dy, y, |d, y| if y > 0.0 { d } else { d * (y + 1.0) }),
            Act::Tanh => candle_core::bail!("fast-dense: tanh goes through candle's ops"),
        };
        Ok((CpuStorage::F32(g), l1.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::noise::Noise;
    use candle_core::{Device, Var};

    #[test]
    fn a_frozen_layer_computes_candles_output_and_input_gradient_bit_for_bit() {
        let mut noise = Noise::new(9);
        let w = Var::from_tensor(&noise.normal(&(7, 13).into(), &Device::Cpu).unwrap()).unwrap();
        let b = Var::from_tensor(&noise.normal(&7.into(), &Device::Cpu).unwrap()).unwrap();
        let x = Var::from_tensor(&noise.normal(&(33, 13).into(), &Device::Cpu).unwrap()).unwrap();
        let live = candle_nn::Linear::new(w.as_tensor().clone(), Some(b.as_tensor().clone()));
        let frozen = crate::nn::frozen_linear(&live);
        let (y_live, y_frozen) = (linear(&live, &x).unwrap(), linear(&frozen, &x).unwrap());
        let bits = |t: &Tensor| {
            t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        };
        assert_eq!(bits(&y_live), bits(&y_frozen));
        let (g_live, g_frozen) = (
            y_live.sqr().unwrap().sum_all().unwrap().backward().unwrap(),
            y_frozen.sqr().unwrap().sum_all().unwrap().backward().unwrap(),
        );
        assert_eq!(bits(g_live.get(&x).unwrap()), bits(g_frozen.get(&x).unwrap()));
        assert!(g_live.get(&w).is_some() && g_frozen.get(&w).is_none(), "only the live layer's weight gets a gradient");
        assert!(g_frozen.get(&b).is_none());
    }

    #[test]
    fn column_sums_are_candles_bit_for_bit() {
        let g = Noise::new(5).normal(&(257, 33).into(), &Device::Cpu).unwrap();
        let ours = g.apply_op1_no_bwd(&ColumnSums).unwrap().to_vec1::<f32>().unwrap();
        let theirs = g.sum(0).unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(
            ours.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            theirs.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
    }

    /// Forward values and every gradient of a loss through the layer, ours against candle's.
    #[test]
    fn fast_dense_matches_candle_forward_and_backward() {
        let mut noise = Noise::new(3);
        let d = Device::Cpu;
        for act in [None, Some(Act::Relu), Some(Act::Elu)] {
            for frozen in [false, true] {
                let x = Var::from_tensor(&noise.normal(&(2, 5, 7).into(), &d).unwrap()).unwrap();
                let w = Var::from_tensor(&noise.normal(&(6, 7).into(), &d).unwrap()).unwrap();
                let b = Var::from_tensor(&noise.normal(&(6,).into(), &d).unwrap()).unwrap();
                let probe = noise.normal(&(2, 5, 6).into(), &d).unwrap();
                let (wt, bt) = if frozen {
                    (w.as_tensor().detach(), b.as_tensor().detach())
                } else {
                    (w.as_tensor().clone(), b.as_tensor().clone())
                };
                let ours = dense(x.as_tensor(), &wt, Some(&bt), act).unwrap();
                let theirs = candle(x.as_tensor(), &wt, Some(&bt), act).unwrap();
                assert_eq!(ours.dims(), &[2, 5, 6]);
                let diff = (&ours - &theirs).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
                assert!(diff < 1e-5, "{act:?}: forward differs by {diff}");
                let g_ours = (ours * &probe).unwrap().sum_all().unwrap().backward().unwrap();
                let g_theirs = (theirs * &probe).unwrap().sum_all().unwrap().backward().unwrap();
                for (name, v) in [("x", &x), ("w", &w), ("b", &b)] {
                    match (g_ours.get(v), g_theirs.get(v)) {
                        (Some(a), Some(c)) => {
                            let diff = (a - c).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
                            assert!(diff < 1e-4, "{act:?} frozen {frozen}: d{name} differs by {diff}");
                        }
                        (None, None) => assert!(frozen && name != "x", "{act:?}: no gradient for {name}"),
                        (a, c) => panic!(
                            "{act:?} frozen {frozen}: d{name} ours {:?}, candle's {:?}",
                            a.is_some(),
                            c.is_some()
                        ),
                    }
                }
            }
        }
    }
}
