//! Elementwise functions as one CPU op each, forward and backward.
//!
//! candle builds softplus from seven ops (and as many in the backward), a GRU cell's gating
//! from nine, each with its own buffer and pass. A rollout of H = 15 steps over four blocks
//! runs them hundreds of times per update, so on the CPU each is one pass here, and its
//! gradient one more. Other devices and dtypes take the op-by-op reference, which the tests
//! compare with.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor, D};
use rayon::prelude::*;

/// Rows per parallel task: below this much work a second thread costs more than it saves.
const ROWS_PER_TASK: usize = 64;

/// Values per parallel task of a plain elementwise pass. A SAC layer's 256 x 256 values
/// stay on one thread: state mode runs its twin critics on the two threads already.
const VALUES_PER_TASK: usize = 1 << 16;

/// `f` applied to every value in place, the slice split among the threads when large.
pub(crate) fn par_apply(y: &mut [f32], f: impl Fn(f32) -> f32 + Sync) {
    match y.len() < 2 * VALUES_PER_TASK {
        true => y.iter_mut().for_each(|v| *v = f(*v)),
        false => y.par_chunks_mut(VALUES_PER_TASK).for_each(|c| c.iter_mut().for_each(|v| *v = f(*v))),
    }
}

/// `f(a_i, b_i)` for every i, the slices split among the threads when large.
pub(crate) fn par_zip(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32 + Sync) -> Vec<f32> {
    if a.len() < 2 * VALUES_PER_TASK {
        return a.iter().zip(b).map(|(&a, &b)| f(a, b)).collect();
    }
    let mut out = vec![0f32; a.len()];
    let tasks =
        out.par_chunks_mut(VALUES_PER_TASK).zip(a.par_chunks(VALUES_PER_TASK)).zip(b.par_chunks(VALUES_PER_TASK));
    tasks.for_each(|((o, a), b)| o.iter_mut().zip(a).zip(b).for_each(|((o, &a), &b)| *o = f(a, b)));
    out
}

fn fast(ts: &[&Tensor]) -> bool {
    ts.iter().all(|t| t.device().is_cpu() && t.dtype() == DType::F32)
}

/// sigmoid(x) from e^-|x|, without a libm call, so that a loop of it vectorises.
#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    let e = exp_nonpositive(-x.abs());
    let s = 1.0 / (1.0 + e);
    if x >= 0.0 {
        s
    } else {
        e * s
    }
}

/// tanh(x) = -m / (2 + m) in magnitude, with m = e^-2|x| - 1 (no cancellation near 0).
#[inline(always)]
fn tanh(x: f32) -> f32 {
    let m = expm1_nonpositive(-2.0 * x.abs());
    (-m / (2.0 + m)).copysign(x)
}

/// e^x - 1 for x <= 0 in f32, branch-free so that it vectorises: x = k ln 2 + r with
/// |r| <= ln 2 / 2 (Cody and Waite's two-part ln 2), e^r - 1 by its Taylor polynomial to
/// r^8, and e^x - 1 = 2^k (e^r - 1) + (2^k - 1), which keeps its precision near 0 too.
/// Arguments below -87 give e^-87 - 1.
#[inline(always)]
pub(crate) fn expm1_nonpositive(x: f32) -> f32 {
    let (scale, m) = exp_parts(x);
    scale * m + (scale - 1.0)
}

/// e^x for x <= 0, as [`expm1_nonpositive`] computes it: 2^k (e^r - 1) + 2^k, which keeps
/// its relative precision for large negative x.
#[inline(always)]
fn exp_nonpositive(x: f32) -> f32 {
    let (scale, m) = exp_parts(x);
    scale * m + scale
}

/// 2^k and e^r - 1 for x = k ln 2 + r (see [`expm1_nonpositive`]).
#[inline(always)]
fn exp_parts(x: f32) -> (f32, f32) {
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    let x = x.max(-87.0);
    let k = round_half_away(x * std::f32::consts::LOG2_E);
    let r = (x - k * LN2_HI) - k * LN2_LO;
    // (e^r - 1) / r = sum_j r^j / (j + 1)!, j = 0..7.
    let mut p = 1.0 / 40_320.0;
    for c in [5_040.0, 720.0, 120.0, 24.0, 6.0, 2.0, 1.0] {
        p = p * r + 1.0 / c;
    }
    (f32::from_bits(((k as i32 + 127) as u32) << 23), r * p)
}

/// `y.round()` for |y| < 2^22 without the libm call that keeps a loop from vectorising:
/// adding and taking away 1.5 * 2^23 rounds to nearest, ties to even; a tie then goes away
/// from zero and a zero keeps the sign of y, as `round` has it.
#[inline(always)]
fn round_half_away(y: f32) -> f32 {
    const SHIFT: f32 = 12_582_912.0;
    let nearest = (y + SHIFT) - SHIFT;
    if (y - nearest).abs() == 0.5 {
        y + 0.5f32.copysign(y)
    } else {
        nearest.copysign(y)
    }
}

/// softplus(x) = log(1 + e^x), computed as max(x, 0) + log(1 + e^-|x|).
fn softplus_f(x: f32) -> f32 {
    x.max(0.0) + exp_nonpositive(-x.abs()).ln_1p()
}

/// softplus(x) = log(1 + e^x); its derivative is sigmoid(x).
pub fn softplus(x: &Tensor) -> Result<Tensor> {
    match fast(&[x]) {
        true => x.contiguous()?.apply_op1(Softplus),
        false => softplus_reference(x),
    }
}

/// softplus from candle's ops: max(x, 0) + log(1 + exp(-|x|)).
pub fn softplus_reference(x: &Tensor) -> Result<Tensor> {
    x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?
}

struct Softplus;

impl CustomOp1 for Softplus {
    fn name(&self) -> &'static str {
        "softplus"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, self.name())?;
        let mut y = x.to_vec();
        par_apply(&mut y, softplus_f);
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _y: &Tensor, dy: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(dy.contiguous()?.apply_op2_no_bwd(x, &SoftplusGrad)?))
    }
}

/// (dy, x) -> dy * sigmoid(x).
struct SoftplusGrad;

impl CustomOp2 for SoftplusGrad {
    fn name(&self) -> &'static str {
        "softplus-grad"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (dy, x) = (f32_slice(s1, l1, self.name())?, f32_slice(s2, l2, self.name())?);
        Ok((CpuStorage::F32(par_zip(dy, x, |d, x| d * sigmoid(x))), l1.shape().clone()))
    }
}

/// A GRU cell's gating after its products (Cho et al. 2014): with `pre` = [g_r, g_u, a, b]
/// (N, 4H) and h (N, H), r = sigmoid(g_r), u = sigmoid(g_u), n = tanh(a + r b) and
/// h' = (1 - u) n + u h. Here g = W [x, h] + c, a = W_n x + c_n and b = U_n h + d_n.
pub fn gru_gating(pre: &Tensor, h: &Tensor) -> Result<Tensor> {
    match fast(&[pre, h]) {
        true => pre.contiguous()?.apply_op2(&h.contiguous()?, GruGating),
        false => gru_gating_reference(pre, h),
    }
}

/// The same gating from candle's ops.
pub fn gru_gating_reference(pre: &Tensor, h: &Tensor) -> Result<Tensor> {
    let hidden = h.dim(D::Minus1)?;
    let part = |i: usize| pre.narrow(D::Minus1, i * hidden, hidden);
    let (r, u) = (super::sigmoid(&part(0)?)?, super::sigmoid(&part(1)?)?);
    let n = (part(2)? + (r * part(3)?)?)?.tanh()?;
    ((u.ones_like()? - &u)? * n)? + (u * h)?
}

/// r, u and n of one unit from its four pre-activations.
#[inline(always)]
fn gates(g_r: f32, g_u: f32, a: f32, b: f32) -> (f32, f32, f32) {
    let r = sigmoid(g_r);
    (r, sigmoid(g_u), tanh(a + r * b))
}

struct GruGating;

impl CustomOp2 for GruGating {
    fn name(&self) -> &'static str {
        "gru-gating"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (pre, h) = (f32_slice(s1, l1, self.name())?, f32_slice(s2, l2, self.name())?);
        let (n, hidden) = l2.shape().dims2()?;
        let mut out = vec![0f32; n * hidden];
        let rows = out.par_chunks_mut(hidden).zip(pre.par_chunks(4 * hidden)).zip(h.par_chunks(hidden));
        rows.with_min_len(ROWS_PER_TASK).for_each(|((out, p), h)| {
            for j in 0..hidden {
                let (_, u, c) = gates(p[j], p[hidden + j], p[2 * hidden + j], p[3 * hidden + j]);
                out[j] = c + u * (h[j] - c);
            }
        });
        Ok((CpuStorage::F32(out), l2.shape().clone()))
    }

    fn bwd(&self, pre: &Tensor, h: &Tensor, _out: &Tensor, dout: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let hidden = h.dim(D::Minus1)?;
        let both = dout.contiguous()?.apply_op3_no_bwd(pre, h, &GruGatingGrad)?;
        Ok((Some(both.narrow(D::Minus1, 0, 4 * hidden)?), Some(both.narrow(D::Minus1, 4 * hidden, hidden)?)))
    }
}

/// (dh', pre, h) -> [d pre, dh] (N, 5H).
struct GruGatingGrad;

impl CustomOp3 for GruGatingGrad {
    fn name(&self) -> &'static str {
        "gru-gating-grad"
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
        let (dout, pre, h) =
            (f32_slice(s1, l1, self.name())?, f32_slice(s2, l2, self.name())?, f32_slice(s3, l3, self.name())?);
        let (n, hidden) = l3.shape().dims2()?;
        let mut grad = vec![0f32; n * 5 * hidden];
        let rows = grad.par_chunks_mut(5 * hidden).zip(pre.par_chunks(4 * hidden)).zip(h.par_chunks(hidden));
        rows.zip(dout.par_chunks(hidden)).with_min_len(ROWS_PER_TASK).for_each(|(((g, p), h), d)| {
            for j in 0..hidden {
                let b = p[3 * hidden + j];
                let (r, u, c) = gates(p[j], p[hidden + j], p[2 * hidden + j], b);
                // h' = c + u (h - c).
                let dt = d[j] * (1.0 - u) * (1.0 - c * c);
                g[j] = dt * b * r * (1.0 - r);
                g[hidden + j] = d[j] * (h[j] - c) * u * (1.0 - u);
                g[2 * hidden + j] = dt;
                g[3 * hidden + j] = dt * r;
                g[4 * hidden + j] = d[j] * u;
            }
        });
        Ok((CpuStorage::F32(grad), Shape::from((n, 5 * hidden))))
    }
}

/// The contiguous f32 data of a custom op's operand (the conv ops' and the in-place
/// optimiser passes' too).
pub(crate) fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = s else { candle_core::bail!("{what}: only f32 is supported, got {:?}", s.dtype()) };
    let Some((start, end)) = l.contiguous_offsets() else { candle_core::bail!("{what}: input must be contiguous") };
    Ok(&data[start..end])
}

/// The same, writable, for an in-place op's destination.
pub(crate) fn f32_slice_mut<'a>(s: &'a mut CpuStorage, l: &Layout, what: &str) -> Result<&'a mut [f32]> {
    let dtype = s.dtype();
    let CpuStorage::F32(data) = s else { candle_core::bail!("{what}: only f32 is supported, got {dtype:?}") };
    let Some((start, end)) = l.contiguous_offsets() else { candle_core::bail!("{what}: input must be contiguous") };
    Ok(&mut data[start..end])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::noise::Noise;
    use candle_core::{Device, Var};

    fn close(a: &Tensor, b: &Tensor, tol: f32) {
        let (a, b) =
            (a.flatten_all().unwrap().to_vec1::<f32>().unwrap(), b.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        assert_eq!(a.len(), b.len());
        for (i, (x, y)) in a.iter().zip(&b).enumerate() {
            assert!((x - y).abs() <= tol * (1.0 + y.abs()), "element {i}: {x} vs {y}");
        }
    }

    #[test]
    fn expm1_matches_libm() {
        for i in 0..=100_000 {
            let x = -90.0 * i as f32 / 100_000.0;
            let (ours, libm) = (expm1_nonpositive(x), x.max(-87.0).exp_m1());
            assert!((ours - libm).abs() <= 4.0 * f32::EPSILON * libm.abs(), "x = {x}: {ours} vs {libm}");
        }
    }

    #[test]
    fn rounding_matches_round_at_ties_and_between() {
        for i in -300_000..=300_000 {
            let y = i as f32 / 2048.0;
            for y in [y, f32::from_bits(y.to_bits() + 1), f32::from_bits(y.to_bits().saturating_sub(1))] {
                assert_eq!(round_half_away(y).to_bits(), y.round().to_bits(), "{y}");
            }
        }
    }

    #[test]
    fn sigmoid_and_tanh_match_libm() {
        for i in -200_000..=200_000 {
            let x = i as f32 / 4000.0;
            let (s, t) = (1.0 / (1.0 + (-x).exp()), x.tanh());
            assert!((sigmoid(x) - s).abs() <= 8.0 * f32::EPSILON * s, "sigmoid({x}): {} vs {s}", sigmoid(x));
            assert!(
                (tanh(x) - t).abs() <= 4.0 * f32::EPSILON * t.abs().max(f32::MIN_POSITIVE),
                "tanh({x}): {} vs {t}",
                tanh(x)
            );
        }
    }

    #[test]
    fn softplus_and_its_gradient_match_the_reference() {
        let x =
            Var::from_tensor(&(Noise::new(3).normal(&(70, 9).into(), &Device::Cpu).unwrap() * 8.0).unwrap()).unwrap();
        let w = Noise::new(4).normal(&(70, 9).into(), &Device::Cpu).unwrap();
        let (fast, slow) = (softplus(&x).unwrap(), softplus_reference(&x).unwrap());
        close(&fast, &slow, 1e-6);
        let grad = |y: Tensor| (y * &w).unwrap().sum_all().unwrap().backward().unwrap().get(&x).unwrap().clone();
        close(&grad(fast), &grad(slow), 1e-6);
    }

    #[test]
    fn the_gru_gating_and_its_gradients_match_the_reference() {
        let mut noise = Noise::new(5);
        let pre =
            Var::from_tensor(&(noise.normal(&(130, 4 * 7).into(), &Device::Cpu).unwrap() * 2.0).unwrap()).unwrap();
        let h = Var::from_tensor(&noise.normal(&(130, 7).into(), &Device::Cpu).unwrap()).unwrap();
        let w = noise.normal(&(130, 7).into(), &Device::Cpu).unwrap();
        let (fast, slow) = (gru_gating(&pre, &h).unwrap(), gru_gating_reference(&pre, &h).unwrap());
        close(&fast, &slow, 1e-6);
        let (gf, gs) = (
            (fast * &w).unwrap().sum_all().unwrap().backward().unwrap(),
            (slow * &w).unwrap().sum_all().unwrap().backward().unwrap(),
        );
        close(gf.get(&pre).unwrap(), gs.get(&pre).unwrap(), 1e-5);
        close(gf.get(&h).unwrap(), gs.get(&h).unwrap(), 1e-5);
    }
}
