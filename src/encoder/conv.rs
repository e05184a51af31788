//! Fast CPU convolutions: conv2d and conv_transpose2d as candle custom ops, forward and
//! backward built from im2col / col2im and the `gemm` crate, parallel over the batch.
//!
//! Both ops relate a *big* image (C_big, H, W) to a *small* one (C_small, OH, OW) through a
//! k_h x k_w kernel with a stride and zero padding, OH = (H + 2p - k_h) / s + 1. Their weights
//! are the same matrix `Wm` of shape (C_small, C_big * k_h * k_w):
//!
//! | | conv2d (big -> small) | conv_transpose2d (small -> big) |
//! |---|---|---|
//! | weight | (C_out = C_small, C_in = C_big, kh, kw) | (C_in = C_small, C_out = C_big, kh, kw) |
//! | forward | [`down`] | [`up`] |
//! | input gradient | [`up`] of the output gradient | [`down`] of the output gradient |
//! | weight gradient | [`weight_grad`](big = x, small = dy) | [`weight_grad`](big = dy, small = x) |
//!
//! where `down(big) = Wm . im2col(big)`, `up(small) = col2im(Wm^T . small)` and
//! `weight_grad = sum_b small_b . im2col(big_b)^T`. The input gradient is skipped when the
//! input tracks no gradient (raw pixels). On other devices or dtypes the layers fall back
//! to candle's own ops.

use candle_core::{backend::BackendStorage, CpuStorage, CustomOp2, DType, Layout, Result, Shape, Tensor};
use gemm::{gemm, Parallelism};
use rayon::prelude::*;

/// The geometry shared by both ops: see the module docs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Geometry {
    pub batch: usize,
    pub c_big: usize,
    pub h: usize,
    pub w: usize,
    pub c_small: usize,
    pub oh: usize,
    pub ow: usize,
    pub kh: usize,
    pub kw: usize,
    pub stride: usize,
    pub pad: usize,
}

impl Geometry {
    fn col_rows(&self) -> usize {
        self.c_big * self.kh * self.kw
    }
    fn small_len(&self) -> usize {
        self.oh * self.ow
    }
    fn big_len(&self) -> usize {
        self.h * self.w
    }
    fn weight_len(&self) -> usize {
        self.c_small * self.col_rows()
    }

    /// Geometry of a conv2d of `x` (B, C_in, H, W) with weight (C_out, C_in, kh, kw).
    pub fn conv(x: &[usize], weight: &[usize], stride: usize, pad: usize) -> Result<Self> {
        let (&[batch, c_in, h, w], &[c_out, c_in_w, kh, kw]) = (x, weight) else {
            candle_core::bail!("conv2d: expected 4-d input and weight, got {x:?} and {weight:?}")
        };
        if c_in != c_in_w {
            candle_core::bail!("conv2d: input has {c_in} channels, weight expects {c_in_w}")
        }
        if h + 2 * pad < kh || w + 2 * pad < kw || stride == 0 {
            candle_core::bail!("conv2d: kernel {kh}x{kw} does not fit input {h}x{w} with padding {pad}, stride {stride}")
        }
        let (oh, ow) = ((h + 2 * pad - kh) / stride + 1, (w + 2 * pad - kw) / stride + 1);
        Ok(Self { batch, c_big: c_in, h, w, c_small: c_out, oh, ow, kh, kw, stride, pad })
    }

    /// Geometry of a conv_transpose2d of `x` (B, C_in, H, W) with weight (C_in, C_out, kh, kw).
    pub fn conv_transpose(x: &[usize], weight: &[usize], stride: usize, pad: usize) -> Result<Self> {
        let (&[batch, c_in, ih, iw], &[c_in_w, c_out, kh, kw]) = (x, weight) else {
            candle_core::bail!("conv_transpose2d: expected 4-d input and weight, got {x:?} and {weight:?}")
        };
        if c_in != c_in_w {
            candle_core::bail!("conv_transpose2d: input has {c_in} channels, weight expects {c_in_w}")
        }
        if (ih - 1) * stride + kh < 2 * pad + 1 || stride == 0 {
            candle_core::bail!("conv_transpose2d: padding {pad} leaves no output")
        }
        let (h, w) = ((ih - 1) * stride + kh - 2 * pad, (iw - 1) * stride + kw - 2 * pad);
        Ok(Self { batch, c_big: c_out, h, w, c_small: c_in, oh: ih, ow: iw, kh, kw, stride, pad })
    }
}

/// Unfold one big image (C_big, H, W) into columns (C_big * kh * kw, OH * OW).
fn im2col(g: &Geometry, big: &[f32], col: &mut [f32]) {
    let n = g.small_len();
    for c in 0..g.c_big {
        let plane = &big[c * g.big_len()..(c + 1) * g.big_len()];
        for ki in 0..g.kh {
            for kj in 0..g.kw {
                let row = &mut col[((c * g.kh + ki) * g.kw + kj) * n..][..n];
                for oy in 0..g.oh {
                    let iy = (oy * g.stride + ki) as isize - g.pad as isize;
                    let out = &mut row[oy * g.ow..(oy + 1) * g.ow];
                    if iy < 0 || iy >= g.h as isize {
                        out.fill(0.0);
                        continue;
                    }
                    let src = &plane[iy as usize * g.w..(iy as usize + 1) * g.w];
                    for (ox, o) in out.iter_mut().enumerate() {
                        let ix = (ox * g.stride + kj) as isize - g.pad as isize;
                        *o = if ix >= 0 && (ix as usize) < g.w { src[ix as usize] } else { 0.0 };
                    }
                }
            }
        }
    }
}

/// Fold columns back onto a big image, adding overlapping contributions (the adjoint of im2col).
fn col2im(g: &Geometry, col: &[f32], big: &mut [f32]) {
    let n = g.small_len();
    big.fill(0.0);
    for c in 0..g.c_big {
        let plane = &mut big[c * g.big_len()..(c + 1) * g.big_len()];
        for ki in 0..g.kh {
            for kj in 0..g.kw {
                let row = &col[((c * g.kh + ki) * g.kw + kj) * n..][..n];
                for oy in 0..g.oh {
                    let iy = (oy * g.stride + ki) as isize - g.pad as isize;
                    if iy < 0 || iy >= g.h as isize {
                        continue;
                    }
                    let dst = &mut plane[iy as usize * g.w..(iy as usize + 1) * g.w];
                    for (ox, &v) in row[oy * g.ow..(oy + 1) * g.ow].iter().enumerate() {
                        let ix = (ox * g.stride + kj) as isize - g.pad as isize;
                        if ix >= 0 && (ix as usize) < g.w {
                            dst[ix as usize] += v;
                        }
                    }
                }
            }
        }
    }
}

/// A row-major matrix view for `gemm`: pointer, rows, columns, and whether to read it transposed.
#[derive(Clone, Copy)]
struct Mat {
    ptr: *const f32,
    rows: usize,
    cols: usize,
}

impl Mat {
    fn of(data: &[f32], rows: usize, cols: usize) -> Self {
        debug_assert_eq!(data.len(), rows * cols);
        Mat { ptr: data.as_ptr(), rows, cols }
    }
}

/// dst (m x n, row-major) = [dst +] op(a) . op(b), op = transpose where asked.
fn matmul(dst: &mut [f32], accumulate: bool, a: Mat, a_t: bool, b: Mat, b_t: bool, par: Parallelism) {
    let (m, k) = if a_t { (a.cols, a.rows) } else { (a.rows, a.cols) };
    let n = if b_t { b.rows } else { b.cols };
    debug_assert_eq!(k, if b_t { b.cols } else { b.rows });
    debug_assert_eq!(dst.len(), m * n);
    // Row-major strides: element (i, j) of op(a) is at i * rs + j * cs.
    let (a_rs, a_cs) = if a_t { (1, a.cols as isize) } else { (a.cols as isize, 1) };
    let (b_rs, b_cs) = if b_t { (1, b.cols as isize) } else { (b.cols as isize, 1) };
    // SAFETY: the views cover their slices (checked by the shapes above), and dst does not
    // alias a or b.
    unsafe {
        gemm(m, n, k, dst.as_mut_ptr(), 1, n as isize, accumulate, a.ptr, a_cs, a_rs, b.ptr, b_cs, b_rs, 1.0, 1.0, false, false, false, par);
    }
}

/// Threads for the batch loop, and the parallelism left for each GEMM.
fn split_work(batch: usize) -> (usize, Parallelism) {
    let threads = rayon::current_num_threads().max(1);
    if batch >= threads {
        (threads, Parallelism::None)
    } else {
        (1, Parallelism::Rayon(threads))
    }
}

/// Samples per task when `batch` samples are shared by `threads`.
fn chunk(batch: usize, threads: usize) -> usize {
    batch.div_ceil(threads).max(1)
}

/// small_b = Wm . im2col(big_b) for every sample.
pub fn down(g: &Geometry, big: &[f32], wm: &[f32]) -> Vec<f32> {
    let (threads, par) = split_work(g.batch);
    let per = chunk(g.batch, threads);
    let mut small = vec![0f32; g.batch * g.c_small * g.small_len()];
    small.par_chunks_mut(per * g.c_small * g.small_len()).enumerate().for_each(|(t, out)| {
        let mut col = vec![0f32; g.col_rows() * g.small_len()];
        for (i, dst) in out.chunks_mut(g.c_small * g.small_len()).enumerate() {
            let b = t * per + i;
            im2col(g, &big[b * g.c_big * g.big_len()..][..g.c_big * g.big_len()], &mut col);
            matmul(dst, false, Mat::of(wm, g.c_small, g.col_rows()), false, Mat::of(&col, g.col_rows(), g.small_len()), false, par);
        }
    });
    small
}

/// big_b = col2im(Wm^T . small_b) for every sample.
pub fn up(g: &Geometry, small: &[f32], wm: &[f32]) -> Vec<f32> {
    let (threads, par) = split_work(g.batch);
    let per = chunk(g.batch, threads);
    let mut big = vec![0f32; g.batch * g.c_big * g.big_len()];
    big.par_chunks_mut(per * g.c_big * g.big_len()).enumerate().for_each(|(t, out)| {
        let mut col = vec![0f32; g.col_rows() * g.small_len()];
        for (i, dst) in out.chunks_mut(g.c_big * g.big_len()).enumerate() {
            let b = t * per + i;
            let src = &small[b * g.c_small * g.small_len()..][..g.c_small * g.small_len()];
            matmul(&mut col, false, Mat::of(wm, g.c_small, g.col_rows()), true, Mat::of(src, g.c_small, g.small_len()), false, par);
            col2im(g, &col, dst);
        }
    });
    big
}

/// dWm = sum_b small_b . im2col(big_b)^T, shape (C_small, C_big * kh * kw).
pub fn weight_grad(g: &Geometry, big: &[f32], small: &[f32]) -> Vec<f32> {
    let (threads, par) = split_work(g.batch);
    let per = chunk(g.batch, threads);
    let partials: Vec<Vec<f32>> = (0..g.batch.div_ceil(per))
        .into_par_iter()
        .map(|t| {
            let mut acc = vec![0f32; g.weight_len()];
            let mut col = vec![0f32; g.col_rows() * g.small_len()];
            for b in t * per..((t + 1) * per).min(g.batch) {
                im2col(g, &big[b * g.c_big * g.big_len()..][..g.c_big * g.big_len()], &mut col);
                let s = &small[b * g.c_small * g.small_len()..][..g.c_small * g.small_len()];
                matmul(&mut acc, b > t * per, Mat::of(s, g.c_small, g.small_len()), false, Mat::of(&col, g.col_rows(), g.small_len()), true, par);
            }
            acc
        })
        .collect();
    let mut total = partials[0].clone();
    for p in &partials[1..] {
        total.iter_mut().zip(p).for_each(|(t, v)| *t += v);
    }
    total
}

fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = s else { candle_core::bail!("{what}: only f32 is supported, got {:?}", s.dtype()) };
    let Some((start, end)) = l.contiguous_offsets() else { candle_core::bail!("{what}: input must be contiguous") };
    Ok(&data[start..end])
}

/// Which of the three kernels an op runs, on which operands.
#[derive(Debug, Clone, Copy)]
enum Kernel {
    /// lhs = big images, rhs = weight.
    Down,
    /// lhs = small images, rhs = weight.
    Up,
    /// lhs = big images, rhs = small images.
    WeightGrad,
}

/// One kernel as a candle op without a backward pass, used inside the backward passes.
struct KernelOp {
    g: Geometry,
    kernel: Kernel,
    name: &'static str,
}

impl CustomOp2 for KernelOp {
    fn name(&self) -> &'static str {
        self.name
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (a, b) = (f32_slice(s1, l1, self.name)?, f32_slice(s2, l2, self.name)?);
        let g = &self.g;
        let (out, shape) = match self.kernel {
            Kernel::Down => (down(g, a, b), Shape::from((g.batch, g.c_small, g.oh, g.ow))),
            Kernel::Up => (up(g, a, b), Shape::from((g.batch, g.c_big, g.h, g.w))),
            Kernel::WeightGrad => (weight_grad(g, a, b), Shape::from((g.c_small, g.c_big, g.kh, g.kw))),
        };
        Ok((CpuStorage::F32(out), shape))
    }
}

fn kernel(g: Geometry, k: Kernel, a: &Tensor, b: &Tensor, name: &'static str) -> Result<Tensor> {
    a.contiguous()?.apply_op2_no_bwd(&b.contiguous()?, &KernelOp { g, kernel: k, name })
}

/// conv2d with its own backward. lhs = x (B, C_in, H, W), rhs = weight (C_out, C_in, kh, kw).
struct Conv2dOp {
    g: Geometry,
}

impl CustomOp2 for Conv2dOp {
    fn name(&self) -> &'static str {
        "fast-conv2d"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        KernelOp { g: self.g, kernel: Kernel::Down, name: self.name() }.cpu_fwd(s1, l1, s2, l2)
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, _res: &Tensor, dy: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dx = if x.track_op() { Some(kernel(self.g, Kernel::Up, dy, w, "fast-conv2d-dx")?) } else { None };
        let dw = kernel(self.g, Kernel::WeightGrad, x, dy, "fast-conv2d-dw")?;
        Ok((dx, Some(dw)))
    }
}

/// conv_transpose2d with its own backward. lhs = x (B, C_in, H, W), rhs = weight (C_in, C_out, kh, kw).
struct ConvTranspose2dOp {
    g: Geometry,
}

impl CustomOp2 for ConvTranspose2dOp {
    fn name(&self) -> &'static str {
        "fast-conv-transpose2d"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        KernelOp { g: self.g, kernel: Kernel::Up, name: self.name() }.cpu_fwd(s1, l1, s2, l2)
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, _res: &Tensor, dy: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dx = if x.track_op() { Some(kernel(self.g, Kernel::Down, dy, w, "fast-conv-transpose2d-dx")?) } else { None };
        let dw = kernel(self.g, Kernel::WeightGrad, dy, x, "fast-conv-transpose2d-dw")?;
        Ok((dx, Some(dw)))
    }
}

fn use_fast_path(x: &Tensor, w: &Tensor) -> bool {
    x.device().is_cpu() && x.dtype() == DType::F32 && w.dtype() == DType::F32
}

/// 2-d convolution, no bias: x (B, C_in, H, W), weight (C_out, C_in, kh, kw).
pub fn conv2d(x: &Tensor, weight: &Tensor, stride: usize, pad: usize) -> Result<Tensor> {
    if !use_fast_path(x, weight) {
        return x.conv2d(weight, pad, stride, 1, 1);
    }
    let g = Geometry::conv(x.dims(), weight.dims(), stride, pad)?;
    x.contiguous()?.apply_op2(&weight.contiguous()?, Conv2dOp { g })
}

/// 2-d transposed convolution, no bias: x (B, C_in, H, W), weight (C_in, C_out, kh, kw).
pub fn conv_transpose2d(x: &Tensor, weight: &Tensor, stride: usize, pad: usize) -> Result<Tensor> {
    if !use_fast_path(x, weight) {
        return x.conv_transpose2d(weight, pad, 0, stride, 1);
    }
    let g = Geometry::conv_transpose(x.dims(), weight.dims(), stride, pad)?;
    x.contiguous()?.apply_op2(&weight.contiguous()?, ConvTranspose2dOp { g })
}
