//! The strided, single-threaded `sgemm` (candle's own `gemm` kernel) under the fused ops.

use candle_core::Result;

/// A strided read-only matrix view.
#[derive(Debug, Clone, Copy)]
pub(super) struct MatView<'a> {
    pub(super) data: &'a [f32],
    pub(super) rows: usize,
    pub(super) cols: usize,
    pub(super) rs: usize,
    pub(super) cs: usize,
}

impl<'a> MatView<'a> {
    pub(super) fn contiguous(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            rs: cols,
            cs: 1,
        }
    }

    /// The transpose of a row-major `[rows, cols]` block.
    pub(super) fn transposed(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Self {
            data,
            rows: cols,
            cols: rows,
            rs: 1,
            cs: cols,
        }
    }

    pub(super) fn in_bounds(&self) -> bool {
        self.rows == 0
            || self.cols == 0
            || (self.rows - 1) * self.rs + (self.cols - 1) * self.cs < self.data.len()
    }
}

/// `dst[m, n] (+)= lhs[m, k] @ rhs[k, n]`, `dst` row-major with row stride `dst_rs`; single-threaded.
pub(super) fn sgemm(
    dst: &mut [f32],
    dst_rs: usize,
    accumulate: bool,
    lhs: MatView,
    rhs: MatView,
) -> Result<()> {
    let (m, k, n) = (lhs.rows, lhs.cols, rhs.cols);
    let dst_ok = m == 0 || n == 0 || ((m - 1) * dst_rs + n <= dst.len() && n <= dst_rs);
    if rhs.rows != k || !lhs.in_bounds() || !rhs.in_bounds() || !dst_ok {
        candle_core::bail!("sgemm: inconsistent shapes m={m} k={k}/{} n={n}", rhs.rows);
    }
    if m == 0 || n == 0 {
        return Ok(());
    }
    if k == 0 {
        if !accumulate {
            dst.chunks_mut(dst_rs)
                .take(m)
                .for_each(|r| r[..n].fill(0.0));
        }
        return Ok(());
    }
    // SAFETY: every index gemm touches is (i*rs + j*cs) for i < rows, j < cols of each
    // operand, checked in bounds above; dst rows do not overlap (n <= dst_rs) and dst is a
    // unique borrow distinct from the shared lhs/rhs borrows.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.cs as isize,
            lhs.rs as isize,
            rhs.data.as_ptr(),
            rhs.cs as isize,
            rhs.rs as isize,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
    Ok(())
}
