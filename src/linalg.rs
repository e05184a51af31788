//! Small dense linear algebra in f64 for the regressions of the probe and DirectLiNGAM.

/// Solve A x = b for symmetric positive definite A (n x n, row-major) by Cholesky, for each
/// of the m columns of b (n x m, row-major). A tiny diagonal floor keeps it defined when A
/// is singular.
pub fn cholesky_solve(a: &[f64], n: usize, b: &[f64], m: usize) -> Vec<f64> {
    let mut l = vec![0f64; n * n];
    for i in 0..n {
        for j in 0..=i {
            let s: f64 = (0..j).map(|k| l[i * n + k] * l[j * n + k]).sum();
            l[i * n + j] = if i == j { (a[i * n + i] - s).max(1e-12).sqrt() } else { (a[i * n + j] - s) / l[j * n + j] };
        }
    }
    let mut x = vec![0f64; n * m];
    for c in 0..m {
        let mut y = vec![0f64; n];
        for i in 0..n {
            y[i] = (b[i * m + c] - (0..i).map(|k| l[i * n + k] * y[k]).sum::<f64>()) / l[i * n + i];
        }
        for i in (0..n).rev() {
            x[i * m + c] = (y[i] - (i + 1..n).map(|k| l[k * n + i] * x[k * m + c]).sum::<f64>()) / l[i * n + i];
        }
    }
    x
}

/// sum_i f(a_i, b_i), over 8 independent partial sums so that the loop vectorises.
#[inline(always)]
pub fn lane_sum(a: &[f64], b: &[f64], f: impl Fn(f64, f64) -> f64) -> f64 {
    const LANES: usize = 8;
    let mut acc = [0f64; LANES];
    let (ac, bc) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail: f64 = ac.remainder().iter().zip(bc.remainder()).map(|(&x, &y)| f(x, y)).sum();
    for (x, y) in ac.zip(bc) {
        for l in 0..LANES {
            acc[l] += f(x[l], y[l]);
        }
    }
    acc.iter().sum::<f64>() + tail
}

pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    lane_sum(a, b, |x, y| x * y)
}

pub fn mean(a: &[f64]) -> f64 {
    lane_sum(a, a, |x, _| x) / a.len() as f64
}

/// Population standard deviation (ddof = 0, as numpy's default).
pub fn std(a: &[f64]) -> f64 {
    let m = mean(a);
    (a.iter().map(|v| (v - m).powi(2)).sum::<f64>() / a.len() as f64).sqrt()
}

/// `v` less its mean.
pub fn centred(v: &[f64]) -> Vec<f64> {
    let m = mean(v);
    v.iter().map(|a| a - m).collect()
}

/// The Gram matrix X^T X of the columns (k x k, row-major).
pub fn gram<C: AsRef<[f64]>>(cols: &[C]) -> Vec<f64> {
    let k = cols.len();
    let mut g = vec![0f64; k * k];
    for i in 0..k {
        for j in 0..=i {
            let v = dot(cols[i].as_ref(), cols[j].as_ref());
            g[i * k + j] = v;
            g[j * k + i] = v;
        }
    }
    g
}

/// Ordinary least squares of y on the columns `x` (each of length n), with an intercept if
/// asked: the coefficients of the columns.
pub fn ols(x: &[&[f64]], y: &[f64], intercept: bool) -> Vec<f64> {
    let k = x.len();
    if k == 0 {
        return Vec::new();
    }
    let centre = |v: &[f64]| if intercept { centred(v) } else { v.to_vec() };
    let xc: Vec<Vec<f64>> = x.iter().map(|c| centre(c)).collect();
    let yc = centre(y);
    let b: Vec<f64> = xc.iter().map(|c| dot(c, &yc)).collect();
    cholesky_solve(&gram(&xc), k, &b, 1)
}
