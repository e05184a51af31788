//! Fast CPU dense layers: y = act(x W^T + b) as one candle custom op, forward and backward
//! written on the `gemm` crate.
//!
//! candle runs a `Linear` and its activation as four ops, each with its own buffer and pass
//! (the product, the broadcast bias, the activation), and the backward as more (ReLU's alone
//! is a zero tensor, a comparison, a cast and a product). Here the bias is the product's
//! starting value, the activation is applied in place, and the backward is one op: the
//! activation's gradient, then dW = g^T x, db = sum_n g and dx = g W. The weight gradients
//! are skipped when W tracks no gradient (a critic the actor's step reads through,
//! [`crate::nn::Mlp::frozen`]), dx when x tracks none.
//!
//! ELU's gradient is read off its output: for x < 0, d elu(x)/dx = exp(x) = y + 1. On other
//! devices, dtypes or activations the layer is candle's own ops.

use candle_core::{backend::BackendStorage, CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor};
use gemm::{gemm, Parallelism};

use crate::nn::Act;

/// y = act(x W^T + b) for x (..., I), W (O, I), b (O).
pub fn dense(x: &Tensor, w: &Tensor, b: Option<&Tensor>, act: Option<Act>) -> Result<Tensor> {
    let fast = x.device().is_cpu() && x.dtype() == DType::F32 && w.dtype() == DType::F32 && !matches!(act, Some(Act::Tanh));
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

/// The same layer from candle's ops (and the reference the tests compare with).
pub fn candle(x: &Tensor, w: &Tensor, b: Option<&Tensor>, act: Option<Act>) -> Result<Tensor> {
    let y = candle_nn::Linear::new(w.clone(), b.cloned());
    let y = candle_core::Module::forward(&y, x)?;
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

/// dst (m, n) = [dst +] lhs (m, k) . rhs (k, n), each given by its row and column strides.
#[allow(clippy::too_many_arguments)]
fn matmul(dst: &mut [f32], accumulate: bool, (m, n, k): (usize, usize, usize), lhs: &[f32], (lhs_rs, lhs_cs): (usize, usize), rhs: &[f32], (rhs_rs, rhs_cs): (usize, usize)) {
    debug_assert_eq!(dst.len(), m * n);
    // SAFETY: the strides describe in-bounds views of `lhs` (m x k), `rhs` (k x n) and
    // `dst` (m x n, row-major), which the callers size accordingly.
    unsafe {
        gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            lhs.as_ptr(),
            lhs_cs as isize,
            lhs_rs as isize,
            rhs.as_ptr(),
            rhs_cs as isize,
            rhs_rs as isize,
            if accumulate { 1.0 } else { 0.0 },
            1.0,
            false,
            false,
            false,
            parallelism(),
        )
    }
}

fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = s else { candle_core::bail!("{what}: only f32 is supported, got {:?}", s.dtype()) };
    let Some((start, end)) = l.contiguous_offsets() else { candle_core::bail!("{what}: input must be contiguous") };
    Ok(&data[start..end])
}

/// The forward op: operands x (N, I), W (O, I), b (O).
struct DenseOp {
    act: Option<Act>,
}

impl CustomOp3 for DenseOp {
    fn name(&self) -> &'static str {
        "fast-dense"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, w, b) = (f32_slice(s1, l1, self.name())?, f32_slice(s2, l2, self.name())?, f32_slice(s3, l3, self.name())?);
        let (n, i) = l1.shape().dims2()?;
        let o = l2.shape().dims2()?.0;
        let mut y: Vec<f32> = b.iter().copied().cycle().take(n * o).collect();
        // x (N, I) . W^T (I, O): W^T's rows are W's columns.
        matmul(&mut y, true, (n, o, i), x, (i, 1), w, (1, i));
        match self.act {
            Some(Act::Relu) => y.iter_mut().for_each(|v| *v = v.max(0.0)),
            Some(Act::Elu) => y.iter_mut().for_each(|v| {
                if *v < 0.0 {
                    *v = v.exp_m1()
                }
            }),
            Some(Act::Tanh) => candle_core::bail!("fast-dense: tanh goes through candle's ops"),
            None => {}
        }
        Ok((CpuStorage::F32(y), Shape::from((n, o))))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, _b: &Tensor, y: &Tensor, dy: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (want_w, want_x) = (w.track_op(), x.track_op());
        let (n, i) = x.dims2()?;
        let o = w.dim(0)?;
        let op = DenseBackward { act: self.act, want_w, want_x };
        let all = x.apply_op3_no_bwd(w, &Tensor::cat(&[&dy.contiguous()?.flatten_all()?, &y.flatten_all()?], 0)?, &op)?;
        let mut at = 0;
        let mut take = |len: usize, shape: Shape| -> Result<Tensor> {
            let t = all.narrow(0, at, len)?.reshape(shape)?;
            at += len;
            Ok(t)
        };
        let dw = if want_w { Some(take(o * i, Shape::from((o, i)))?) } else { None };
        let db = if want_w { Some(take(o, Shape::from(o))?) } else { None };
        let dx = if want_x { Some(take(n * i, Shape::from((n, i)))?) } else { None };
        Ok((dx, dw, db))
    }
}

/// The backward op: operands x (N, I), W (O, I) and [dy, y] flattened; the result is
/// [dW, db, dx], each where asked for, flattened.
struct DenseBackward {
    act: Option<Act>,
    want_w: bool,
    want_x: bool,
}

impl CustomOp3 for DenseBackward {
    fn name(&self) -> &'static str {
        "fast-dense-backward"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, w, dy_y) = (f32_slice(s1, l1, self.name())?, f32_slice(s2, l2, self.name())?, f32_slice(s3, l3, self.name())?);
        let (n, i) = l1.shape().dims2()?;
        let o = l2.shape().dims2()?.0;
        let (dy, y) = dy_y.split_at(n * o);
        // g: the gradient before the activation.
        let g: Vec<f32> = match self.act {
            Some(Act::Relu) => dy.iter().zip(y).map(|(&d, &y)| if y > 0.0 { d } else { 0.0 }).collect(),
            Some(Act::Elu) => dy.iter().zip(y).map(|(&d, &y)| if y > 0.0 { d } else { d * (y + 1.0) }).collect(),
            _ => dy.to_vec(),
        };
        let len = if self.want_w { o * i + o } else { 0 } + if self.want_x { n * i } else { 0 };
        let mut out = vec![0f32; len];
        let mut rest = out.as_mut_slice();
        if self.want_w {
            let (dw, tail) = rest.split_at_mut(o * i);
            // g^T (O, N) . x (N, I).
            matmul(dw, false, (o, i, n), &g, (1, o), x, (i, 1));
            let (db, tail) = tail.split_at_mut(o);
            for row in g.chunks_exact(o) {
                db.iter_mut().zip(row).for_each(|(s, v)| *s += v);
            }
            rest = tail;
        }
        if self.want_x {
            // g (N, O) . W (O, I).
            matmul(rest, false, (n, i, o), &g, (o, 1), w, (i, 1));
        }
        Ok((CpuStorage::F32(out), Shape::from(len)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::noise::Noise;
    use candle_core::{Device, Var};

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
                let (wt, bt) = if frozen { (w.as_tensor().detach(), b.as_tensor().detach()) } else { (w.as_tensor().clone(), b.as_tensor().clone()) };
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
                        (a, c) => panic!("{act:?} frozen {frozen}: d{name} ours {:?}, candle's {:?}", a.is_some(), c.is_some()),
                    }
                }
            }
        }
    }
}
