//! Matrix products by the `gemm` crate, one thread each: the plans cut the work and give each
//! thread its own products, so the library's own threading stays off.

/// A matrix in a slice: element `(r, c)` at `r * row_stride + c * col_stride`.
#[derive(Clone, Copy)]
pub struct View<'a> {
    data: &'a [f32],
    row_stride: usize,
    col_stride: usize,
}

impl<'a> View<'a> {
    /// A matrix whose rows are `row_stride` apart and whose columns are contiguous.
    pub fn rows(data: &'a [f32], row_stride: usize) -> Self {
        Self {
            data,
            row_stride,
            col_stride: 1,
        }
    }

    /// The transpose of [`View::rows`]: columns `col_stride` apart, rows contiguous.
    pub fn columns(data: &'a [f32], col_stride: usize) -> Self {
        Self {
            data,
            row_stride: 1,
            col_stride,
        }
    }

    /// Checks that the slice holds every element of a `rows × columns` matrix.
    fn check(&self, rows: usize, columns: usize) {
        let last = (rows.max(1) - 1) * self.row_stride + (columns.max(1) - 1) * self.col_stride;
        assert!(
            rows == 0 || columns == 0 || last < self.data.len(),
            "a {rows}×{columns} operand does not fit its buffer"
        );
    }
}

/// `dst[m, n] (+)= lhs[m, k] · rhs[k, n]` on one thread, into a buffer of its own; `dst`'s rows
/// are `dst_rs` apart.
pub fn matmul(
    (m, n, k): (usize, usize, usize),
    dst: &mut [f32],
    dst_rs: usize,
    accumulate: bool,
    lhs: View,
    rhs: View,
) {
    View::rows(dst, dst_rs).check(m, n);
    // SAFETY: `dst` holds every element written (checked just above) and is borrowed
    // exclusively, so no other thread touches it; it is initialised, so it may be read where
    // `accumulate` asks.
    unsafe { matmul_raw((m, n, k), dst.as_mut_ptr(), dst_rs, accumulate, lhs, rhs) }
}

/// [`matmul`] into memory that other threads write other parts of.
///
/// # Safety
/// `dst` must be valid for writes at `i * dst_rs + j` for every `i < m` and `j < n`, and for
/// reads there too where `accumulate` (unwritten memory may be written, not added to), and no
/// other thread may access those elements during the call.
pub unsafe fn matmul_raw(
    (m, n, k): (usize, usize, usize),
    dst: *mut f32,
    dst_rs: usize,
    accumulate: bool,
    lhs: View,
    rhs: View,
) {
    lhs.check(m, k);
    rhs.check(k, n);
    // SAFETY: `lhs` and `rhs` hold every element gemm reads (checked above); `dst` is valid
    // and unshared for every element gemm writes, and read only where `accumulate`, by this
    // function's contract.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            1,
            dst_rs as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.col_stride as isize,
            lhs.row_stride as isize,
            rhs.data.as_ptr(),
            rhs.col_stride as isize,
            rhs.row_stride as isize,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// The element-wise sum of `partials` (each `len` long), added first to last so that the
/// result does not depend on which thread made which.
pub fn sum_in_order(partials: Vec<Vec<f32>>, len: usize) -> Vec<f32> {
    let mut partials = partials.into_iter();
    let mut sum = partials.next().unwrap_or_else(|| vec![0.0; len]);
    for p in partials {
        sum.iter_mut().zip(&p).for_each(|(a, b)| *a += b);
    }
    sum
}
