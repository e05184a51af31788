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
//! | input gradient | `up` of the output gradient | `down` of the output gradient |
//! | weight gradient | [`weight_grad`](big = x, small = dy) | [`weight_grad`](big = dy, small = x) |
//!
//! The backward pass computes the weight and input gradients group by group, so the columns
//! of each group are unfolded once for both.
//!
//! where `down(big) = Wm . im2col(big)`, `up(small) = col2im(Wm^T . small)` and
//! `weight_grad = sum_b small_b . im2col(big_b)^T`. The input gradient is skipped when the
//! input tracks no gradient (raw pixels).
//!
//! Off the CPU (a GPU) the same two ops are built from device-generic tensor ops, with
//! candle's autograd ([`gathered`]): im2col is an `index_select` of the spatial positions
//! and col2im an `index_add` of the columns, each around one batched matmul. candle's own
//! conv_transpose2d, which is also its conv2d's input gradient, is a naive kernel on CUDA;
//! this path never runs through it.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor};
use gemm::Parallelism;
use rayon::prelude::*;

use crate::nn::gemm::{matmul, View};
use crate::nn::pointwise::f32_slice;
use crate::nn::Act;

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
            candle_core::bail!(
                "conv2d: kernel {kh}x{kw} does not fit input {h}x{w} with padding {pad}, stride {stride}"
            )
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

/// A big plane (H, W) split into its stride x stride polyphase parts: part (py, px) holds the
/// pixels (y, x) with y % s = py and x % s = px, at (y / s, x / s). Each part is laid out as a
/// (ceil(H / s), ceil(W / s)) grid, of which its own pixels fill the top left. A kernel tap
/// meets the pixels of one part only, at unit stride, so im2col and col2im move contiguous
/// runs instead of strided ones (at stride 1 the one part is the plane itself).
#[derive(Clone, Copy)]
struct Phases {
    s: usize,
    h: usize,
    w: usize,
    rows: usize,
    cols: usize,
}

/// Where one kernel tap reads: its part's offset in [`Phases`] storage, the part's own rows
/// and columns, and the shift from an output position to the part's row (column).
struct Tap {
    offset: usize,
    rows: usize,
    cols: usize,
    row_shift: isize,
    col_shift: isize,
}

impl Phases {
    fn of(g: &Geometry) -> Self {
        let s = g.stride;
        Phases { s, h: g.h, w: g.w, rows: g.h.div_ceil(s), cols: g.w.div_ceil(s) }
    }

    fn len(&self) -> usize {
        self.s * self.s * self.rows * self.cols
    }

    /// Tap (ki, kj) with padding `pad`: output (oy, ox) reads input (oy s + ki - pad, ox s +
    /// kj - pad), which is (oy + row_shift, ox + col_shift) of part ((ki - pad) mod s, ...).
    fn tap(&self, ki: usize, kj: usize, pad: usize) -> Tap {
        let s = self.s as isize;
        let (dy, dx) = (ki as isize - pad as isize, kj as isize - pad as isize);
        let (py, px) = (dy.rem_euclid(s) as usize, dx.rem_euclid(s) as usize);
        Tap {
            offset: (py * self.s + px) * self.rows * self.cols,
            rows: self.h.saturating_sub(py).div_ceil(self.s),
            cols: self.w.saturating_sub(px).div_ceil(self.s),
            row_shift: dy.div_euclid(s),
            col_shift: dx.div_euclid(s),
        }
    }

    /// Scatter `plane` into its parts.
    fn split(&self, plane: &[f32], parts: &mut [f32]) {
        for (y, row) in plane.chunks_exact(self.w).enumerate() {
            for px in 0..self.s.min(self.w) {
                let base = ((y % self.s) * self.s + px) * self.rows * self.cols + (y / self.s) * self.cols;
                let dst = &mut parts[base..][..self.cols];
                dst.iter_mut().zip(row[px..].iter().step_by(self.s)).for_each(|(d, &v)| *d = v);
            }
        }
    }

    /// Gather the parts back into `plane`: the inverse of [`Phases::split`].
    fn merge(&self, parts: &[f32], plane: &mut [f32]) {
        for (y, row) in plane.chunks_exact_mut(self.w).enumerate() {
            for px in 0..self.s.min(self.w) {
                let base = ((y % self.s) * self.s + px) * self.rows * self.cols + (y / self.s) * self.cols;
                let src = &parts[base..][..self.cols];
                row[px..].iter_mut().step_by(self.s).zip(src).for_each(|(d, &v)| *d = v);
            }
        }
    }
}

impl Tap {
    /// The output columns lo..hi whose input lies inside the image, and the part column of lo.
    fn valid_columns(&self, ow: usize) -> (usize, usize, usize) {
        let lo = (-self.col_shift).max(0) as usize;
        let hi = (self.cols as isize - self.col_shift).clamp(0, ow as isize) as usize;
        let lo = lo.min(hi);
        (lo, hi, (lo as isize + self.col_shift) as usize)
    }

    /// The part row that output row `oy` reads, if inside the image.
    fn row(&self, oy: usize) -> Option<usize> {
        let r = oy as isize + self.row_shift;
        (0..self.rows as isize).contains(&r).then_some(r as usize)
    }
}

/// Unfold one big image (C_big, H, W) into columns: row r = (c, ki, kj) of the result holds
/// the OH * OW input pixels that kernel tap meets, written at `col[r * row_stride..]`.
/// `parts` is scratch for one channel's [`Phases`].
fn im2col(g: &Geometry, big: &[f32], col: &mut [f32], row_stride: usize, parts: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2.
        return unsafe { im2col_avx2(g, big, col, row_stride, parts) };
    }
    im2col_body(g, big, col, row_stride, parts)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn im2col_avx2(g: &Geometry, big: &[f32], col: &mut [f32], row_stride: usize, parts: &mut [f32]) {
    im2col_body(g, big, col, row_stride, parts)
}

#[inline(always)]
fn im2col_body(g: &Geometry, big: &[f32], col: &mut [f32], row_stride: usize, parts: &mut [f32]) {
    let ph = Phases::of(g);
    for c in 0..g.c_big {
        let plane = &big[c * g.big_len()..(c + 1) * g.big_len()];
        let parts: &[f32] = match g.stride {
            1 => plane,
            _ => {
                ph.split(plane, parts);
                parts
            }
        };
        for ki in 0..g.kh {
            for kj in 0..g.kw {
                let row = &mut col[((c * g.kh + ki) * g.kw + kj) * row_stride..][..g.small_len()];
                let tap = ph.tap(ki, kj, g.pad);
                let (lo, hi, first) = tap.valid_columns(g.ow);
                for (oy, out) in row.chunks_exact_mut(g.ow).enumerate() {
                    let Some(r) = tap.row(oy).filter(|_| lo < hi) else {
                        out.fill(0.0);
                        continue;
                    };
                    out[..lo].fill(0.0);
                    out[hi..].fill(0.0);
                    out[lo..hi].copy_from_slice(&parts[tap.offset + r * ph.cols + first..][..hi - lo]);
                }
            }
        }
    }
}

/// Fold columns (laid out as [`im2col`] writes them) back onto a big image, adding
/// overlapping contributions: the adjoint of im2col. Each pixel sums its contributions in
/// tap order, starting from zero. `parts` is scratch for one channel's [`Phases`].
fn col2im(g: &Geometry, col: &[f32], row_stride: usize, big: &mut [f32], parts: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2.
        return unsafe { col2im_avx2(g, col, row_stride, big, parts) };
    }
    col2im_body(g, col, row_stride, big, parts)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn col2im_avx2(g: &Geometry, col: &[f32], row_stride: usize, big: &mut [f32], parts: &mut [f32]) {
    col2im_body(g, col, row_stride, big, parts)
}

#[inline(always)]
fn col2im_body(g: &Geometry, col: &[f32], row_stride: usize, big: &mut [f32], parts: &mut [f32]) {
    let ph = Phases::of(g);
    for c in 0..g.c_big {
        let plane = c * g.big_len()..(c + 1) * g.big_len();
        let acc: &mut [f32] = if g.stride == 1 { &mut big[plane.clone()] } else { &mut *parts };
        acc.fill(0.0);
        for ki in 0..g.kh {
            for kj in 0..g.kw {
                let row = &col[((c * g.kh + ki) * g.kw + kj) * row_stride..][..g.small_len()];
                let tap = ph.tap(ki, kj, g.pad);
                let (lo, hi, first) = tap.valid_columns(g.ow);
                for (oy, src) in row.chunks_exact(g.ow).enumerate() {
                    let Some(r) = tap.row(oy).filter(|_| lo < hi) else { continue };
                    let dst = &mut acc[tap.offset + r * ph.cols + first..][..hi - lo];
                    dst.iter_mut().zip(&src[lo..hi]).for_each(|(d, &v)| *d += v);
                }
            }
        }
        if g.stride > 1 {
            ph.merge(parts, &mut big[plane]);
        }
    }
}

/// How the batch is cut: `tasks` parallel tasks of `per_task` samples, each processed in
/// groups of `group` samples whose columns sit side by side in one GEMM (small images have
/// few columns each: 4 for the last encoder layer, 1 for the first decoder layer), and the
/// parallelism left for each GEMM.
struct Plan {
    tasks: usize,
    per_task: usize,
    group: usize,
    par: Parallelism,
}

/// Columns per GEMM that keep the kernels busy.
const TARGET_COLUMNS: usize = 256;

fn plan(g: &Geometry) -> Plan {
    let threads = rayon::current_num_threads().max(1);
    let per_task = g.batch.div_ceil(threads).max(1);
    let group = TARGET_COLUMNS.div_ceil(g.small_len()).clamp(1, per_task);
    let par = if g.batch < threads { Parallelism::Rayon(threads) } else { Parallelism::None };
    Plan { tasks: g.batch.div_ceil(per_task), per_task, group, par }
}

/// Buffers of one task, reused by its groups: big-image columns (K x cols), small images
/// laid out channel-major (C_small x cols), and one big channel's [`Phases`].
struct Scratch {
    col: Vec<f32>,
    small: Vec<f32>,
    parts: Vec<f32>,
}

impl Plan {
    /// Run `f(scratch, first_sample, samples)` on every group, tasks in parallel; collect
    /// what each task's `finish` returns.
    fn run<T: Send>(
        &self,
        g: &Geometry,
        init: impl Fn() -> T + Sync,
        f: impl Fn(&mut T, &mut Scratch, usize, usize) + Sync,
    ) -> Vec<T> {
        (0..self.tasks)
            .into_par_iter()
            .map(|t| {
                let cols = self.group * g.small_len();
                let parts = if g.stride > 1 { Phases::of(g).len() } else { 0 };
                let mut scratch = Scratch {
                    col: vec![0f32; g.col_rows() * cols],
                    small: vec![0f32; g.c_small * cols],
                    parts: vec![0f32; parts],
                };
                let mut state = init();
                let end = ((t + 1) * self.per_task).min(g.batch);
                for first in (t * self.per_task..end).step_by(self.group) {
                    f(&mut state, &mut scratch, first, self.group.min(end - first));
                }
                state
            })
            .collect()
    }
}

/// Shared mutable access to disjoint parts of one output buffer from parallel tasks.
#[derive(Clone, Copy)]
struct Out(*mut f32, usize);
// SAFETY: Out is a pointer into a buffer that outlives the parallel section using it, and
// its tasks write disjoint ranges of it ([`Out::slice`]).
unsafe impl Send for Out {}
// SAFETY: as for Send: shared only among tasks that write disjoint ranges.
unsafe impl Sync for Out {}

impl Out {
    fn new(v: &mut [f32]) -> Self {
        Out(v.as_mut_ptr(), v.len())
    }
    /// # Safety
    /// Callers write disjoint ranges (each sample belongs to one group).
    #[allow(clippy::mut_from_ref)]
    unsafe fn slice(&self, start: usize, len: usize) -> &mut [f32] {
        assert!(start + len <= self.1);
        // SAFETY: the range lies inside the buffer (asserted), which outlives the tasks, and
        // no two callers hold overlapping ranges (the caller's contract).
        unsafe { std::slice::from_raw_parts_mut(self.0.add(start), len) }
    }
}

/// Transpose a (rows x cols) grid of blocks of `len` floats: block (r, c) of `src` becomes
/// block (c, r) of `dst`. It turns (samples, channels, N) into (channels, samples * N) and back.
fn transpose_blocks(src: &[f32], rows: usize, cols: usize, len: usize, dst: &mut [f32]) {
    for r in 0..rows {
        for c in 0..cols {
            dst[(c * rows + r) * len..][..len].copy_from_slice(&src[(r * cols + c) * len..][..len]);
        }
    }
}

impl Geometry {
    /// The columns of samples first..first+count of `big`, side by side: (K, count * N).
    fn columns<'s>(&self, big: &[f32], first: usize, count: usize, col: &'s mut [f32], parts: &mut [f32]) -> &'s [f32] {
        let (cols, len) = (count * self.small_len(), self.c_big * self.big_len());
        for j in 0..count {
            im2col(self, &big[(first + j) * len..][..len], &mut col[j * self.small_len()..], cols, parts);
        }
        &col[..self.col_rows() * cols]
    }

    /// Samples first..first+count of `small`, channel-major: (C_small, count * N).
    fn channel_major<'s>(&self, small: &[f32], first: usize, count: usize, dst: &'s mut [f32]) -> &'s [f32] {
        let (n, cs) = (self.small_len(), self.c_small);
        transpose_blocks(&small[first * cs * n..][..count * cs * n], count, cs, n, &mut dst[..count * cs * n]);
        &dst[..count * cs * n]
    }
}

/// Add a per-channel bias and apply the activation, in place, on (C, len) planes.
fn epilogue(planes: &mut [f32], len: usize, bias: Option<&[f32]>, act: Fused) {
    for (c, plane) in planes.chunks_mut(len).enumerate() {
        let b = bias.map_or(0.0, |b| b[c % b.len()]);
        match act {
            Fused::Bias if b != 0.0 => plane.iter_mut().for_each(|v| *v += b),
            Fused::Bias => {}
            Fused::BiasRelu => plane.iter_mut().for_each(|v| *v = (*v + b).max(0.0)),
        }
    }
}

/// small_b = act(Wm . im2col(big_b) + bias) for every sample.
pub fn down(g: &Geometry, big: &[f32], wm: &[f32], bias: Option<&[f32]>, act: Fused) -> Vec<f32> {
    let p = plan(g);
    let (n, cs) = (g.small_len(), g.c_small);
    let mut small = vec![0f32; g.batch * cs * n];
    let out = Out::new(&mut small);
    p.run(g, Vec::new, |prod: &mut Vec<f32>, s, first, count| {
        let cols = g.columns(big, first, count, &mut s.col, &mut s.parts);
        prod.resize(cs * count * n, 0.0);
        matmul(
            prod,
            false,
            View::row_major(wm, cs, g.col_rows()),
            View::row_major(cols, g.col_rows(), count * n),
            p.par,
        );
        // SAFETY: samples first..first+count belong to this group alone.
        let dst = unsafe { out.slice(first * cs * n, count * cs * n) };
        transpose_blocks(prod, cs, count, n, dst);
        epilogue(dst, n, bias, act);
    });
    small
}

/// big_b = act(col2im(Wm^T . small_b) + bias) for every sample.
pub fn up(g: &Geometry, small: &[f32], wm: &[f32], bias: Option<&[f32]>, act: Fused) -> Vec<f32> {
    let p = plan(g);
    let big_len = g.c_big * g.big_len();
    let mut big = vec![0f32; g.batch * big_len];
    let out = Out::new(&mut big);
    p.run(
        g,
        || (),
        |_, s, first, count| {
            let cols = count * g.small_len();
            let x = g.channel_major(small, first, count, &mut s.small);
            let col = &mut s.col[..g.col_rows() * cols];
            matmul(
                col,
                false,
                View::row_major(wm, g.c_small, g.col_rows()).t(),
                View::row_major(x, g.c_small, cols),
                p.par,
            );
            for j in 0..count {
                // SAFETY: sample first + j belongs to this group alone.
                let dst = unsafe { out.slice((first + j) * big_len, big_len) };
                col2im(g, &col[j * g.small_len()..], cols, dst, &mut s.parts);
                epilogue(dst, g.big_len(), bias, act);
            }
        },
    );
    big
}

/// Which image gradient [`backward`] computes beside the weight gradient.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ImageGrad {
    None,
    /// of the small image: down(big) (a transposed conv's input gradient).
    Small,
    /// of the big image: up(small) (a conv's input gradient).
    Big,
}

/// The weight gradient dWm = sum_b small_b . im2col(big_b)^T and, sharing the columns of
/// each group, the image gradient asked for. For a conv, big = x and small = dy; for a
/// transposed conv, big = dy and small = x.
fn backward(g: &Geometry, big: &[f32], small: &[f32], wm: &[f32], want: ImageGrad) -> (Vec<f32>, Vec<f32>) {
    let p = plan(g);
    let (n, cs, k) = (g.small_len(), g.c_small, g.col_rows());
    let image_len = match want {
        ImageGrad::None => 0,
        ImageGrad::Small => g.batch * cs * n,
        ImageGrad::Big => g.batch * g.c_big * g.big_len(),
    };
    let mut image = vec![0f32; image_len];
    let out = Out::new(&mut image);
    let partials = p.run(
        g,
        || (vec![0f32; g.weight_len()], Vec::new(), false),
        |(acc, prod, started), s, first, count| {
            let cols = count * n;
            let col = g.columns(big, first, count, &mut s.col, &mut s.parts);
            let sm = g.channel_major(small, first, count, &mut s.small);
            matmul(acc, *started, View::row_major(sm, cs, cols), View::row_major(col, k, cols).t(), p.par);
            *started = true;
            match want {
                ImageGrad::None => {}
                ImageGrad::Small => {
                    prod.resize(cs * cols, 0.0);
                    matmul(prod, false, View::row_major(wm, cs, k), View::row_major(col, k, cols), p.par);
                    // SAFETY: samples first..first+count belong to this group alone.
                    transpose_blocks(prod, cs, count, n, unsafe { out.slice(first * cs * n, count * cs * n) });
                }
                ImageGrad::Big => {
                    let big_len = g.c_big * g.big_len();
                    prod.resize(k * cols, 0.0);
                    matmul(prod, false, View::row_major(wm, cs, k).t(), View::row_major(sm, cs, cols), p.par);
                    for j in 0..count {
                        // SAFETY: sample first + j belongs to this group alone.
                        let dst = unsafe { out.slice((first + j) * big_len, big_len) };
                        col2im(g, &prod[j * n..], cols, dst, &mut s.parts);
                    }
                }
            }
        },
    );
    let mut dw = partials[0].0.clone();
    for (part, _, _) in &partials[1..] {
        dw.iter_mut().zip(part).for_each(|(t, v)| *t += v);
    }
    (dw, image)
}

/// dWm = sum_b small_b . im2col(big_b)^T, shape (C_small, C_big * kh * kw).
pub fn weight_grad(g: &Geometry, big: &[f32], small: &[f32]) -> Vec<f32> {
    backward(g, big, small, &[], ImageGrad::None).0
}

/// What the CPU kernel fuses into its output. Of the layer activations ([`Act`]) only ReLU
/// is fused; [`conv_layer`] applies the others after the op, with candle's ops.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fused {
    Bias,
    BiasRelu,
}

/// g = dy where the layer's ReLU output y was positive, else 0.
fn relu_grad(dy: &[f32], y: &[f32]) -> Vec<f32> {
    let mut g = vec![0f32; dy.len()];
    g.par_chunks_mut(1 << 16).zip(dy.par_chunks(1 << 16).zip(y.par_chunks(1 << 16))).for_each(|(g, (dy, y))| {
        for ((g, &d), &y) in g.iter_mut().zip(dy).zip(y) {
            *g = if y > 0.0 { d } else { 0.0 };
        }
    });
    g
}

/// Per-channel sums of (B, C, len): the bias gradient.
fn channel_sums(g: &[f32], c: usize, len: usize) -> Vec<f32> {
    let per_sample = c * len;
    let partial = g
        .par_chunks(per_sample * 16)
        .map(|chunk| {
            let mut acc = vec![0f32; c];
            for sample in chunk.chunks(per_sample) {
                for (a, plane) in acc.iter_mut().zip(sample.chunks(len)) {
                    *a += plane.iter().sum::<f32>();
                }
            }
            acc
        })
        .reduce(
            || vec![0f32; c],
            |mut a, b| {
                a.iter_mut().zip(&b).for_each(|(a, b)| *a += b);
                a
            },
        );
    partial
}

/// (output gradient, ReLU output) -> the gradient before the ReLU. No backward of its own.
struct ReluGradOp;

impl CustomOp2 for ReluGradOp {
    fn name(&self) -> &'static str {
        "fast-conv-relu-grad"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (dy, y) = (f32_slice(s1, l1, self.name())?, f32_slice(s2, l2, self.name())?);
        Ok((CpuStorage::F32(relu_grad(dy, y)), l1.shape().clone()))
    }
}

/// (big, small, weight) -> the weight gradient followed by the image gradient asked for,
/// flattened into one buffer ([`backward`]). No backward of its own.
struct BackwardOp {
    g: Geometry,
    want: ImageGrad,
}

impl CustomOp3 for BackwardOp {
    fn name(&self) -> &'static str {
        "fast-conv-backward"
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
        let (big, small, w) =
            (f32_slice(s1, l1, self.name())?, f32_slice(s2, l2, self.name())?, f32_slice(s3, l3, self.name())?);
        let (mut both, image) = backward(&self.g, big, small, w, self.want);
        both.extend_from_slice(&image);
        let len = both.len();
        Ok((CpuStorage::F32(both), Shape::from(len)))
    }
}

struct BiasGradOp;

impl CustomOp1 for BiasGradOp {
    fn name(&self) -> &'static str {
        "fast-conv-bias-grad"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (_, c, h, w) = l.shape().dims4()?;
        Ok((CpuStorage::F32(channel_sums(f32_slice(s, l, self.name())?, c, h * w)), Shape::from(c)))
    }
}

/// A conv (`transpose = false`: big -> small) or transposed conv (small -> big) layer with
/// bias and activation fused: y = act(conv(x, w) + b). Operands: x, weight, bias.
struct ConvOp {
    g: Geometry,
    transpose: bool,
    act: Fused,
}

impl CustomOp3 for ConvOp {
    fn name(&self) -> &'static str {
        if self.transpose {
            "fast-conv-transpose2d"
        } else {
            "fast-conv2d"
        }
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
        let g = &self.g;
        let (out, shape) = if self.transpose {
            (up(g, x, w, Some(b), self.act), Shape::from((g.batch, g.c_big, g.h, g.w)))
        } else {
            (down(g, x, w, Some(b), self.act), Shape::from((g.batch, g.c_small, g.oh, g.ow)))
        };
        Ok((CpuStorage::F32(out), shape))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = self.g;
        let dy = match self.act {
            Fused::BiasRelu => dy.contiguous()?.apply_op2_no_bwd(&y.contiguous()?, &ReluGradOp)?,
            Fused::Bias => dy.contiguous()?,
        };
        let db = dy.apply_op1_no_bwd(&BiasGradOp)?;
        let (want, big, small) = match (self.transpose, x.track_op()) {
            (false, true) => (ImageGrad::Big, x, &dy),
            (true, true) => (ImageGrad::Small, &dy, x),
            (false, false) => (ImageGrad::None, x, &dy),
            (true, false) => (ImageGrad::None, &dy, x),
        };
        let both =
            big.contiguous()?.apply_op3_no_bwd(&small.contiguous()?, &w.contiguous()?, &BackwardOp { g, want })?;
        let dw = both.narrow(0, 0, g.weight_len())?.reshape(w.shape())?;
        let dx = if want == ImageGrad::None {
            None
        } else {
            Some(both.narrow(0, g.weight_len(), x.elem_count())?.reshape(x.shape())?)
        };
        Ok((dx, Some(dw), Some(db)))
    }
}

/// Which implementation a layer runs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ConvBackend {
    /// The fastest for the device: the custom op on CPU f32, [`ConvBackend::Gather`] elsewhere.
    #[default]
    Fast,
    /// im2col / col2im by index_select / index_add and a matmul, on any device.
    Gather,
    /// candle's conv2d and conv_transpose2d.
    Candle,
}

/// A choice: any of its values.
impl crate::keys::InRange for ConvBackend {}

/// A conv layer's settings.
#[derive(Debug, Clone, Copy)]
pub struct ConvSpec {
    pub stride: usize,
    pub pad: usize,
    pub transpose: bool,
    pub act: Option<Act>,
    pub backend: ConvBackend,
}

/// y = act(conv(x, weight) + bias) for conv2d (weight (C_out, C_in, kh, kw)) or
/// conv_transpose2d (weight (C_in, C_out, kh, kw)); x is (B, C_in, H, W).
pub fn conv_layer(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>, spec: ConvSpec) -> Result<Tensor> {
    let custom = x.device().is_cpu() && x.dtype() == DType::F32 && weight.dtype() == DType::F32;
    let g = if spec.transpose {
        Geometry::conv_transpose(x.dims(), weight.dims(), spec.stride, spec.pad)?
    } else {
        Geometry::conv(x.dims(), weight.dims(), spec.stride, spec.pad)?
    };
    if spec.backend == ConvBackend::Fast && custom {
        // The kernel fuses the bias and a ReLU; any other activation follows it.
        return match spec.act {
            None | Some(Act::Relu) => custom_op(x, weight, bias, g, spec),
            Some(act) => act.apply(&custom_op(x, weight, bias, g, ConvSpec { act: None, ..spec })?),
        };
    }
    let y = match spec.backend {
        ConvBackend::Fast | ConvBackend::Gather => gathered(x, weight, &g, spec.transpose)?,
        ConvBackend::Candle if spec.transpose => x.conv_transpose2d(weight, spec.pad, 0, spec.stride, 1)?,
        ConvBackend::Candle => x.conv2d(weight, spec.pad, spec.stride, 1, 1)?,
    };
    let y = match bias {
        Some(b) => y.broadcast_add(&b.reshape((1, (), 1, 1))?)?,
        None => y,
    };
    match spec.act {
        Some(act) => act.apply(&y),
        None => Ok(y),
    }
}

/// The fused CPU op: bias and activation inside the forward, the backward by groups.
fn custom_op(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>, g: Geometry, spec: ConvSpec) -> Result<Tensor> {
    let channels = if spec.transpose { g.c_big } else { g.c_small };
    let zeros;
    let bias = match bias {
        Some(b) => b,
        None => {
            zeros = Tensor::zeros(channels, DType::F32, x.device())?;
            &zeros
        }
    };
    x.contiguous()?.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        ConvOp { g, transpose: spec.transpose, act: if spec.act.is_some() { Fused::BiasRelu } else { Fused::Bias } },
    )
}

/// conv2d (big -> small) or conv_transpose2d (small -> big) from device-generic ops: the
/// spatial positions each kernel tap reads, gathered by one `index_select` into columns
/// (C_big kh kw, OH OW), times `Wm` in one batched matmul; the transpose multiplies by Wm^T
/// and sums the columns back into place with one `index_add`. candle's autograd gives the
/// backward (an `index_add` for the gather, an `index_select` for the scatter).
pub fn gathered(x: &Tensor, weight: &Tensor, g: &Geometry, transpose: bool) -> Result<Tensor> {
    let (hp, wp) = (g.h + 2 * g.pad, g.w + 2 * g.pad);
    let taps = (g.kh * g.kw * g.small_len()) as u32;
    let idx: Vec<u32> = (0..taps)
        .map(|t| {
            let (tap, pos) = (t as usize / g.small_len(), t as usize % g.small_len());
            let (i, j, oy, ox) = (tap / g.kw, tap % g.kw, pos / g.ow, pos % g.ow);
            ((oy * g.stride + i) * wp + ox * g.stride + j) as u32
        })
        .collect();
    let idx = Tensor::from_vec(idx, taps as usize, x.device())?;
    let wm = weight.reshape((g.c_small, g.col_rows()))?;
    if !transpose {
        let big = x.pad_with_zeros(2, g.pad, g.pad)?.pad_with_zeros(3, g.pad, g.pad)?;
        let cols = big.reshape((g.batch, g.c_big, hp * wp))?.index_select(&idx, 2)?;
        let y = wm.broadcast_matmul(&cols.reshape((g.batch, g.col_rows(), g.small_len()))?)?;
        return y.reshape((g.batch, g.c_small, g.oh, g.ow));
    }
    let cols = wm.t()?.broadcast_matmul(&x.reshape((g.batch, g.c_small, g.small_len()))?)?;
    let cols = cols.reshape((g.batch, g.c_big, taps as usize))?;
    let big = Tensor::zeros((g.batch, g.c_big, hp * wp), cols.dtype(), x.device())?.index_add(&idx, &cols, 2)?;
    big.reshape((g.batch, g.c_big, hp, wp))?.narrow(2, g.pad, g.h)?.narrow(3, g.pad, g.w)
}

fn plain(stride: usize, pad: usize, transpose: bool) -> ConvSpec {
    ConvSpec { stride, pad, transpose, act: None, backend: ConvBackend::Fast }
}

/// 2-d convolution, no bias: x (B, C_in, H, W), weight (C_out, C_in, kh, kw).
pub fn conv2d(x: &Tensor, weight: &Tensor, stride: usize, pad: usize) -> Result<Tensor> {
    conv_layer(x, weight, None, plain(stride, pad, false))
}

/// 2-d transposed convolution, no bias: x (B, C_in, H, W), weight (C_in, C_out, kh, kw).
pub fn conv_transpose2d(x: &Tensor, weight: &Tensor, stride: usize, pad: usize) -> Result<Tensor> {
    conv_layer(x, weight, None, plain(stride, pad, true))
}
