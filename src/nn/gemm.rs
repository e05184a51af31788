//! The one wrapper around the `gemm` crate's unsafe entry point. Its views are bound to
//! slices and every shape and bound is asserted before the call, in release builds too: a
//! wrong stride here would read or write out of bounds, not fail a test.

use gemm::Parallelism;

/// A matrix over a slice: element (i, j) is `data[i * row_stride + j * col_stride]`.
#[derive(Debug, Clone, Copy)]
pub struct View<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    row_stride: usize,
    col_stride: usize,
}

impl<'a> View<'a> {
    /// A row-major `rows` x `cols` matrix: all of `data`.
    pub fn row_major(data: &'a [f32], rows: usize, cols: usize) -> Self {
        assert_eq!(data.len(), rows * cols, "a {rows} x {cols} matrix over {} values", data.len());
        View { data, rows, cols, row_stride: cols, col_stride: 1 }
    }

    /// A matrix with the given strides, which must stay inside `data`.
    pub fn strided(data: &'a [f32], (rows, cols): (usize, usize), (row_stride, col_stride): (usize, usize)) -> Self {
        let v = View { data, rows, cols, row_stride, col_stride };
        assert!(
            v.fits(),
            "a {rows} x {cols} view with strides ({row_stride}, {col_stride}) over {} values",
            data.len()
        );
        v
    }

    /// The transpose, as a view of the same values.
    pub fn t(self) -> Self {
        View { rows: self.cols, cols: self.rows, row_stride: self.col_stride, col_stride: self.row_stride, ..self }
    }

    fn fits(&self) -> bool {
        self.rows == 0
            || self.cols == 0
            || (self.rows - 1) * self.row_stride + (self.cols - 1) * self.col_stride < self.data.len()
    }
}

/// dst (m x n, row-major) = [dst +] a (m x k) . b (k x n).
pub fn matmul(dst: &mut [f32], accumulate: bool, a: View, b: View, par: Parallelism) {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    assert_eq!(b.rows, k, "a {m} x {k} matrix times a {} x {n} one", b.rows);
    assert_eq!(dst.len(), m * n, "a {m} x {n} product into {} values", dst.len());
    assert!(a.fits() && b.fits());
    // SAFETY: both views lie inside their slices (asserted above, and by their constructors),
    // dst holds exactly m x n values, and dst, a mutable borrow, aliases neither input.
    crate::profile::gemm(m, n, k, || unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.data.as_ptr(),
            a.col_stride as isize,
            a.row_stride as isize,
            b.data.as_ptr(),
            b.col_stride as isize,
            b.row_stride as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn products_of_views_and_transposes_match_a_hand_computation() {
        let a = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]; // 2 x 3
        let b = [1.0, 0.0, 0.0, 1.0, 1.0, 1.0]; // 3 x 2
        let mut dst = [0.0; 4];
        matmul(&mut dst, false, View::row_major(&a, 2, 3), View::row_major(&b, 3, 2), Parallelism::None);
        assert_eq!(dst, [4.0, 5.0, 10.0, 11.0]);
        // a^T a, then accumulated once more.
        let mut gram = [0.0; 9];
        let av = View::row_major(&a, 2, 3);
        matmul(&mut gram, false, av.t(), av, Parallelism::None);
        matmul(&mut gram, true, av.t(), av, Parallelism::None);
        assert_eq!(gram[..3], [34.0, 44.0, 54.0]);
    }

    #[test]
    #[should_panic(expected = "strides")]
    fn a_view_past_its_slice_is_refused() {
        View::strided(&[0.0; 6], (2, 3), (4, 1));
    }
}
