//! The single-threaded matrix products under the fused ops: the strided `sgemm` (candle's own
//! `gemm` kernel) and [`small_gemm`] / [`small_gemm_nt`], unpacked, for products of few rows.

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
    let dst_ok = dst_fits(dst.len(), dst_rs, m, n);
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

/// Direction rows per pass of [`small_gemm`] over its output.
const SMALL_K_BLOCK: usize = 16;

/// `dst[m, n] += lhs[m, k] @ rhs[k, n]`, both operands with unit column stride, `dst` row-major
/// with row stride `dst_rs`; single-threaded, unpacked.
///
/// `gemm` packs its right-hand side into panels for every call: for a product of a few rows (the
/// prior's directions from 2 to 16 frames) the packing costs about as much as the products. (An
/// attention block's products measured slower here than in `gemm`, so they stay there.) Here four rows by two vectors of
/// sums stay in registers while `k` runs in blocks of [`SMALL_K_BLOCK`], broadcasting each
/// row's coefficient. Every output element sums its `k` in order, so a row's result does not
/// depend on the rows beside it.
pub(super) fn small_gemm(dst: &mut [f32], dst_rs: usize, lhs: MatView, rhs: MatView) -> Result<()> {
    check_unpacked(dst, dst_rs, lhs, rhs, rhs.rows, rhs.cols)?;
    let (m, k, n) = (lhs.rows, lhs.cols, rhs.cols);
    if m > 0 && n > 0 && k > 0 {
        pulp::Arch::new().dispatch(SmallGemm {
            dst,
            dst_rs,
            lhs,
            rhs,
        });
    }
    Ok(())
}

/// Whether a row-major `[m, n]` output with row stride `rs` fits in `len` floats.
fn dst_fits(len: usize, rs: usize, m: usize, n: usize) -> bool {
    m == 0 || n == 0 || ((m - 1) * rs + n <= len && n <= rs)
}

/// The checks of the unpacked products: `lhs` `[m, k]` and the other operand (`other_k` its
/// inner size, `n` its outputs) with unit column strides and inside their data, and the `[m, n]`
/// output inside `dst`.
fn check_unpacked(
    dst: &[f32],
    dst_rs: usize,
    lhs: MatView,
    other: MatView,
    other_k: usize,
    n: usize,
) -> Result<()> {
    let (m, k) = (lhs.rows, lhs.cols);
    let strides_ok = lhs.cs == 1 && other.cs == 1;
    let inside = lhs.in_bounds() && other.in_bounds() && dst_fits(dst.len(), dst_rs, m, n);
    if other_k != k || !strides_ok || !inside {
        candle_core::bail!(
            "small gemm: inconsistent shapes m={m} k={k}/{other_k} n={n} (column strides {}, {})",
            lhs.cs,
            other.cs
        );
    }
    Ok(())
}

/// [`small_gemm`] on checked operands, compiled once per instruction set (`pulp` dispatch).
struct SmallGemm<'a> {
    dst: &'a mut [f32],
    dst_rs: usize,
    lhs: MatView<'a>,
    rhs: MatView<'a>,
}

impl pulp::WithSimd for SmallGemm<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(mut self, simd: S) {
        let (m, k) = (self.lhs.rows, self.lhs.cols);
        for kb in (0..k).step_by(SMALL_K_BLOCK) {
            let ks = kb..(kb + SMALL_K_BLOCK).min(k);
            for g in (0..m).step_by(4) {
                match m - g {
                    1 => self.rows::<S, 1>(simd, g, ks.clone()),
                    2 => self.rows::<S, 2>(simd, g, ks.clone()),
                    3 => self.rows::<S, 3>(simd, g, ks.clone()),
                    _ => self.rows::<S, 4>(simd, g, ks.clone()),
                }
            }
        }
    }
}

impl SmallGemm<'_> {
    /// Rows `g..g + R` over inner indices `ks`, every column: two vectors of columns at a time,
    /// the last few in partly filled vectors.
    #[inline(always)]
    fn rows<S: pulp::Simd, const R: usize>(
        &mut self,
        simd: S,
        g: usize,
        ks: std::ops::Range<usize>,
    ) {
        // the rows' coefficients index by index, so the inner loop has a single base
        let mut xt = [[0f32; R]; SMALL_K_BLOCK];
        for (kk, x) in ks.clone().zip(xt.iter_mut()) {
            for (r, v) in x.iter_mut().enumerate() {
                *v = self.lhs.data[(g + r) * self.lhs.rs + kk];
            }
        }
        let xt = &xt[..ks.len()];
        let chunk = 2 * S::F32_LANES;
        let n = self.rhs.cols;
        for c in (0..n).step_by(chunk) {
            let width = chunk.min(n - c);
            match width == chunk {
                true => self.chunk::<S, R, true>(simd, g, xt, ks.start, c, width),
                false => self.chunk::<S, R, false>(simd, g, xt, ks.start, c, width),
            }
        }
    }

    /// Rows `g..g + R`, columns `c..c + width` (`width` up to two vectors, exactly two when
    /// `FULL`), inner indices from `k0` with the rows' coefficients `xt`.
    #[inline(always)]
    fn chunk<S: pulp::Simd, const R: usize, const FULL: bool>(
        &mut self,
        simd: S,
        g: usize,
        xt: &[[f32; R]],
        k0: usize,
        c: usize,
        width: usize,
    ) {
        let lanes = S::F32_LANES;
        let halves = |w: usize| (w.min(lanes), w.saturating_sub(lanes));
        let load = |x: &[f32]| -> [S::f32s; 2] {
            if FULL {
                let (v, _) = S::as_simd_f32s(&x[..2 * lanes]);
                [v[0], v[1]]
            } else {
                let (a, b) = halves(width);
                let (lo, hi) = x[..width].split_at(a);
                [simd.partial_load_f32s(lo), simd.partial_load_f32s(&hi[..b])]
            }
        };
        let mut acc = [[simd.splat_f32s(0.0); 2]; R];
        for (r, a) in acc.iter_mut().enumerate() {
            *a = load(&self.dst[(g + r) * self.dst_rs + c..]);
        }
        let rhs = &self.rhs.data[k0 * self.rhs.rs + c..];
        for (x, row) in xt.iter().zip(rhs.chunks(self.rhs.rs)) {
            let [d0, d1] = load(row);
            for (a, &x) in acc.iter_mut().zip(x) {
                let x = simd.splat_f32s(x);
                a[0] = simd.mul_add_f32s(x, d0, a[0]);
                a[1] = simd.mul_add_f32s(x, d1, a[1]);
            }
        }
        for (r, a) in acc.iter().enumerate() {
            let at = (g + r) * self.dst_rs + c;
            let out = &mut self.dst[at..at + width];
            if FULL {
                let (v, _) = S::as_mut_simd_f32s(out);
                v[..2].copy_from_slice(a);
            } else {
                let (lo, hi) = out.split_at_mut(halves(width).0);
                simd.partial_store_f32s(lo, a[0]);
                simd.partial_store_f32s(hi, a[1]);
            }
        }
    }
}

/// `dst[m, n] += lhs[m, k] @ w[n, k]^T` (a linear layer's weight), `lhs` and `w` row-major
/// with unit column stride, `dst` with row stride `dst_rs`; single-threaded, unpacked: each
/// output is a dot product of two contiguous rows, in vectors along `k` (two weight rows by
/// four input rows of sums in registers) and summed across the lanes at the end, so a row's
/// result does not depend on the rows beside it.
pub(super) fn small_gemm_nt(
    dst: &mut [f32],
    dst_rs: usize,
    lhs: MatView,
    w: MatView,
) -> Result<()> {
    check_unpacked(dst, dst_rs, lhs, w, w.cols, w.rows)?;
    let (m, k, n) = (lhs.rows, lhs.cols, w.rows);
    if m > 0 && n > 0 && k > 0 {
        pulp::Arch::new().dispatch(SmallDots {
            dst,
            dst_rs,
            lhs,
            w,
        });
    }
    Ok(())
}

/// [`small_gemm_nt`] on checked operands, compiled once per instruction set.
struct SmallDots<'a> {
    dst: &'a mut [f32],
    dst_rs: usize,
    lhs: MatView<'a>,
    w: MatView<'a>,
}

impl pulp::WithSimd for SmallDots<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(mut self, simd: S) {
        let (m, n) = (self.lhs.rows, self.w.rows);
        for j in (0..n).step_by(2) {
            for g in (0..m).step_by(4) {
                match (m - g, n - j) {
                    (1, 1) => self.dots::<S, 1, 1>(simd, g, j),
                    (2, 1) => self.dots::<S, 2, 1>(simd, g, j),
                    (3, 1) => self.dots::<S, 3, 1>(simd, g, j),
                    (_, 1) => self.dots::<S, 4, 1>(simd, g, j),
                    (1, _) => self.dots::<S, 1, 2>(simd, g, j),
                    (2, _) => self.dots::<S, 2, 2>(simd, g, j),
                    (3, _) => self.dots::<S, 3, 2>(simd, g, j),
                    _ => self.dots::<S, 4, 2>(simd, g, j),
                }
            }
        }
    }
}

impl SmallDots<'_> {
    /// Outputs `(g..g + R, j..j + J)`: the rows' dot products with weight rows `j..j + J`.
    #[inline(always)]
    fn dots<S: pulp::Simd, const R: usize, const J: usize>(&mut self, simd: S, g: usize, j: usize) {
        let k = self.lhs.cols;
        let (l, wm) = (self.lhs, self.w);
        let lhs: [&[f32]; R] = std::array::from_fn(|r| &l.data[(g + r) * l.rs..][..k]);
        let w: [&[f32]; J] = std::array::from_fn(|i| &wm.data[(j + i) * wm.rs..][..k]);
        let lhs_v: [&[S::f32s]; R] = std::array::from_fn(|r| S::as_simd_f32s(lhs[r]).0);
        let w_v: [&[S::f32s]; J] = std::array::from_fn(|i| S::as_simd_f32s(w[i]).0);
        let mut acc = [[simd.splat_f32s(0.0); R]; J];
        for c in 0..k / S::F32_LANES {
            for (a, wv) in acc.iter_mut().zip(&w_v) {
                let wc = wv[c];
                for (x, lv) in a.iter_mut().zip(&lhs_v) {
                    *x = simd.mul_add_f32s(wc, lv[c], *x);
                }
            }
        }
        let tail = k / S::F32_LANES * S::F32_LANES;
        for (i, a) in acc.iter().enumerate() {
            for (r, x) in a.iter().enumerate() {
                let rest: f32 = lhs[r][tail..]
                    .iter()
                    .zip(&w[i][tail..])
                    .map(|(p, q)| p * q)
                    .sum();
                self.dst[(g + r) * self.dst_rs + j + i] += simd.reduce_sum_f32s(*x) + rest;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::test_support::max_abs_diff_slices;

    /// Deterministic values in [-1, 1).
    fn values(len: usize, seed: u32) -> Vec<f32> {
        (0..len)
            .map(|i| {
                let h = (i as u32 ^ seed)
                    .wrapping_mul(2_654_435_761)
                    .rotate_left(13);
                (h % 2000) as f32 / 1000.0 - 1.0
            })
            .collect()
    }

    /// `dst + lhs @ rhs` in f64, rows of `dst` with stride `dst_rs`.
    fn reference(dst: &[f32], dst_rs: usize, lhs: MatView, rhs: MatView) -> Vec<f32> {
        let mut out = dst.to_vec();
        for i in 0..lhs.rows {
            for j in 0..rhs.cols {
                let sum: f64 = (0..lhs.cols)
                    .map(|k| {
                        f64::from(lhs.data[i * lhs.rs + k * lhs.cs])
                            * f64::from(rhs.data[k * rhs.rs + j * rhs.cs])
                    })
                    .sum();
                out[i * dst_rs + j] = (f64::from(out[i * dst_rs + j]) + sum) as f32;
            }
        }
        out
    }

    #[test]
    fn small_gemm_matches_the_sum_for_every_shape_and_stride() {
        // rows across the groups of four, inner sizes across the blocks of 16, columns with
        // whole vectors, a partial one and fewer than a vector; strided rows everywhere
        for (m, k, n) in [
            (1, 1, 1),
            (3, 5, 7),
            (4, 16, 16),
            (5, 17, 35),
            (9, 40, 17),
            (8, 33, 64),
        ] {
            let (lhs_rs, rhs_rs, dst_rs) = (k + 3, n + 5, n + 2);
            let lhs_data = values(m * lhs_rs, 1);
            let rhs_data = values(k * rhs_rs, 2);
            let lhs = MatView {
                data: &lhs_data,
                rows: m,
                cols: k,
                rs: lhs_rs,
                cs: 1,
            };
            let rhs = MatView {
                data: &rhs_data,
                rows: k,
                cols: n,
                rs: rhs_rs,
                cs: 1,
            };
            let mut dst = values(m * dst_rs, 3);
            let want = reference(&dst, dst_rs, lhs, rhs);
            small_gemm(&mut dst, dst_rs, lhs, rhs).unwrap();
            assert!(
                max_abs_diff_slices(&dst, &want) < 1e-5,
                "{m}x{k}x{n}: {}",
                max_abs_diff_slices(&dst, &want)
            );
            // the padding between rows is left alone
            let untouched = values(m * dst_rs, 3);
            for i in 0..m {
                assert_eq!(
                    dst[i * dst_rs + n..(i + 1) * dst_rs],
                    untouched[i * dst_rs + n..(i + 1) * dst_rs]
                );
            }
        }
    }

    #[test]
    fn small_gemm_nt_matches_the_sum_of_a_linear_layer() {
        for (m, k, n) in [(1, 1, 1), (2, 7, 3), (4, 8, 2), (5, 37, 9), (9, 256, 5)] {
            let lhs_data = values(m * k, 4);
            let w_data = values(n * k, 5);
            let lhs = MatView::contiguous(&lhs_data, m, k);
            let w = MatView::contiguous(&w_data, n, k);
            let mut dst = values(m * n, 6);
            let want = reference(&dst, n, lhs, MatView::transposed(&w_data, n, k));
            small_gemm_nt(&mut dst, n, lhs, w).unwrap();
            assert!(
                max_abs_diff_slices(&dst, &want) < 1e-5,
                "{m}x{k}x{n}: {}",
                max_abs_diff_slices(&dst, &want)
            );
        }
    }

    #[test]
    fn a_rows_result_does_not_depend_on_the_rows_beside_it() {
        let (m, k, n) = (7, 45, 29);
        let (lhs_data, rhs_data) = (values(m * k, 7), values(k * n, 8));
        let rhs = MatView::contiguous(&rhs_data, k, n);
        let mut all = vec![0f32; m * n];
        small_gemm(&mut all, n, MatView::contiguous(&lhs_data, m, k), rhs).unwrap();
        let mut all_nt = vec![0f32; m * n];
        let w_data = values(n * k, 9);
        let w = MatView::contiguous(&w_data, n, k);
        small_gemm_nt(&mut all_nt, n, MatView::contiguous(&lhs_data, m, k), w).unwrap();
        for i in 0..m {
            let row = MatView::contiguous(&lhs_data[i * k..(i + 1) * k], 1, k);
            let mut one = vec![0f32; n];
            small_gemm(&mut one, n, row, rhs).unwrap();
            assert_eq!(one, all[i * n..(i + 1) * n], "row {i}");
            let mut one_nt = vec![0f32; n];
            small_gemm_nt(&mut one_nt, n, row, w).unwrap();
            assert_eq!(one_nt, all_nt[i * n..(i + 1) * n], "row {i} (nt)");
        }
    }

    #[test]
    fn the_scalar_fallback_matches_the_vector_kernel() {
        let (m, k, n) = (6, 21, 19);
        let (lhs_data, rhs_data) = (values(m * k, 10), values(k * n, 11));
        let lhs = MatView::contiguous(&lhs_data, m, k);
        let rhs = MatView::contiguous(&rhs_data, k, n);
        let run = |scalar: bool| {
            let mut dst = vec![0f32; m * n];
            let op = SmallGemm {
                dst: &mut dst,
                dst_rs: n,
                lhs,
                rhs,
            };
            match scalar {
                true => pulp::Simd::vectorize(pulp::Scalar::new(), op),
                false => pulp::Arch::new().dispatch(op),
            }
            dst
        };
        assert!(max_abs_diff_slices(&run(true), &run(false)) < 1e-5);
        let w = MatView::contiguous(&rhs_data, n, k);
        let run_nt = |scalar: bool| {
            let mut dst = vec![0f32; m * n];
            let op = SmallDots {
                dst: &mut dst,
                dst_rs: n,
                lhs,
                w,
            };
            match scalar {
                true => pulp::Simd::vectorize(pulp::Scalar::new(), op),
                false => pulp::Arch::new().dispatch(op),
            }
            dst
        };
        assert!(max_abs_diff_slices(&run_nt(true), &run_nt(false)) < 1e-5);
    }

    #[test]
    fn inconsistent_operands_are_errors() {
        let data = values(64, 12);
        let a = MatView::contiguous(&data[..12], 3, 4);
        let b = MatView::contiguous(&data[..15], 5, 3);
        let mut dst = vec![0f32; 9];
        // inner sizes differ
        assert!(small_gemm(&mut dst, 3, a, b).is_err());
        // a strided column
        let b = MatView::transposed(&data[..12], 3, 4);
        assert!(small_gemm(&mut dst, 3, a, b).is_err());
        // the output is too short, or narrower than its rows
        let b = MatView::contiguous(&data[..12], 4, 3);
        assert!(small_gemm(&mut dst[..8], 3, a, b).is_err());
        assert!(small_gemm(&mut dst, 2, a, b).is_err());
        // a view past its data
        let short = MatView {
            data: &data[..10],
            rows: 3,
            cols: 4,
            rs: 4,
            cs: 1,
        };
        assert!(small_gemm(&mut dst, 3, short, b).is_err());
        let w = MatView::contiguous(&data[..15], 3, 5);
        assert!(small_gemm_nt(&mut dst, 3, a, w).is_err());
        assert!(small_gemm(&mut dst, 3, a, b).is_ok());
    }
}
