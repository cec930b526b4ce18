//! Products with few rows and many output columns (the linear prior's `K x 3V` directions, the
//! MLP's output layer), split by column blocks across the thread pool.
//!
//! At batch 1 candle multiplies `[1, K] @ [K, N]` on the calling thread alone, reading the
//! whole `K x N` matrix (8 MB per prior map) while the other cores wait. Here every block of
//! output columns is one task that streams its own slice of each matrix once, for every term
//! of a sum of products and with the bias terms added in the same pass. No gradient flows
//! through the result: callers use it for frozen weights or inference only.

use candle_core::{Device, Result, Tensor};
use rayon::prelude::*;

use super::gemm::{MatView, sgemm, small_gemm, small_gemm_nt};
use super::rows_side_by_side;

/// Output columns per task: a block of one 100-row direction matrix is 200 KB.
const BLOCK_COLUMNS: usize = 512;

/// One product `lhs @ rhs` of a [`wide_matmul`] sum.
#[derive(Debug, Clone, Copy)]
pub struct Term<'a> {
    lhs: &'a Tensor,
    rhs: &'a Tensor,
    rhs_is_linear_weight: bool,
}

impl<'a> Term<'a> {
    /// `lhs [T, K] @ rhs [K, N]`, `rhs` row-major (a row range of a larger matrix is fine).
    pub fn rows(lhs: &'a Tensor, rhs: &'a Tensor) -> Self {
        Self {
            lhs,
            rhs,
            rhs_is_linear_weight: false,
        }
    }

    /// `lhs [T, K] @ weight^T` for a linear layer's `weight [N, K]`.
    pub fn linear(lhs: &'a Tensor, weight: &'a Tensor) -> Self {
        Self {
            lhs,
            rhs: weight,
            rhs_is_linear_weight: true,
        }
    }

    /// `(K, N)` of the right-hand side.
    fn rhs_dims(&self) -> Result<(usize, usize)> {
        let (a, b) = self.rhs.dims2()?;
        Ok(if self.rhs_is_linear_weight {
            (b, a)
        } else {
            (a, b)
        })
    }
}

/// `sum_i lhs_i @ rhs_i + sum_j scale_j * bias_j` as a `[T, N]` tensor (each bias `[N]` or
/// `[1, N]`), computed per block of output columns in parallel; no gradient.
pub fn wide_matmul(terms: &[Term], biases: &[(f32, &Tensor)]) -> Result<Tensor> {
    let Some(first) = terms.first() else {
        candle_core::bail!("wide matmul: no terms");
    };
    let rows = first.lhs.dims2()?.0;
    let n = first.rhs_dims()?.1;
    let lhs: Vec<Tensor> = terms
        .iter()
        .map(|t| t.lhs.contiguous())
        .collect::<Result<_>>()?;
    let rhs: Vec<Tensor> = terms
        .iter()
        .map(|t| t.rhs.contiguous())
        .collect::<Result<_>>()?;
    let bias: Vec<Tensor> = biases
        .iter()
        .map(|(_, b)| b.contiguous())
        .collect::<Result<_>>()?;
    for (t, l) in terms.iter().zip(&lhs) {
        let (t_rows, k) = l.dims2()?;
        if t_rows != rows || t.rhs_dims()? != (k, n) {
            candle_core::bail!(
                "wide matmul: term {:?} @ {:?} does not give [{rows}, {n}]",
                t.lhs.dims(),
                t.rhs.dims()
            );
        }
    }
    super::check_bias_widths("wide matmul", &bias, n)?;
    let guards: Vec<_> = lhs
        .iter()
        .chain(&rhs)
        .chain(&bias)
        .map(|t| t.storage_and_layout())
        .collect();
    let slices: Vec<&[f32]> = guards
        .iter()
        .map(|(s, l)| super::storage_f32("wide matmul", s, l))
        .collect::<Result<_>>()?;
    let (lhs_data, rest) = slices.split_at(terms.len());
    let (rhs_data, bias_data) = rest.split_at(terms.len());
    let products: Vec<Product> = terms
        .iter()
        .zip(lhs_data.iter().zip(rhs_data))
        .map(|(t, (&l, &r))| Product {
            lhs: l,
            rhs: r,
            k: l.len() / rows.max(1),
            linear_weight: t.rhs_is_linear_weight,
        })
        .collect();
    let scaled_biases: Vec<(f32, &[f32])> = biases
        .iter()
        .zip(bias_data)
        .map(|((s, _), &d)| (*s, d))
        .collect();
    let blocks: Vec<Vec<f32>> = (0..n.div_ceil(BLOCK_COLUMNS))
        .into_par_iter()
        .map(|b| {
            let j0 = b * BLOCK_COLUMNS;
            column_block(
                &products,
                &scaled_biases,
                rows,
                n,
                j0,
                BLOCK_COLUMNS.min(n - j0),
            )
        })
        .collect::<Result<_>>()?;
    Tensor::from_vec(rows_side_by_side(&blocks, rows), (rows, n), &Device::Cpu)
}

/// One term's data: `lhs [rows, k]` and its right-hand side, row-major `[k, n]` or a linear
/// weight `[n, k]`.
struct Product<'a> {
    lhs: &'a [f32],
    rhs: &'a [f32],
    k: usize,
    linear_weight: bool,
}

impl Product<'_> {
    /// The right-hand side's columns `j0..j0 + width` as a `[k, width]` view.
    fn rhs_columns(&self, n: usize, j0: usize, width: usize) -> MatView<'_> {
        match self.linear_weight {
            true => {
                MatView::transposed(&self.rhs[j0 * self.k..(j0 + width) * self.k], width, self.k)
            }
            false => MatView {
                data: &self.rhs[j0..],
                rows: self.k,
                cols: width,
                rs: n,
                cs: 1,
            },
        }
    }
}

/// Output columns `j0..j0 + width` of every row, `[rows, width]`.
fn column_block(
    products: &[Product],
    biases: &[(f32, &[f32])],
    rows: usize,
    n: usize,
    j0: usize,
    width: usize,
) -> Result<Vec<f32>> {
    let mut block = vec![0f32; rows * width];
    for (scale, bias) in biases {
        for row in block.chunks_exact_mut(width) {
            for (o, b) in row.iter_mut().zip(&bias[j0..j0 + width]) {
                *o += scale * b;
            }
        }
    }
    for p in products {
        let (lhs, rhs) = (
            MatView::contiguous(p.lhs, rows, p.k),
            p.rhs_columns(n, j0, width),
        );
        // a few rows: the packed kernel's packing of every direction block costs more than
        // the products (half the prior's time at batch 8)
        match (SMALL_ROWS.contains(&rows), p.linear_weight) {
            (true, false) => small_gemm(&mut block, width, lhs, rhs)?,
            (true, true) => small_gemm_nt(
                &mut block,
                width,
                lhs,
                MatView::contiguous(&p.rhs[j0 * p.k..(j0 + width) * p.k], width, p.k),
            )?,
            (false, _) => sgemm(&mut block, width, true, lhs, rhs)?,
        }
    }
    Ok(block)
}

/// Rows for which a term runs in [`small_gemm`] (or [`small_gemm_nt`]) rather than the packed
/// `sgemm`: one row is `gemm`'s own matrix-vector path, as fast on the prior here (measured with
/// `examples/decode_profile` and `FC4DFS_PRIOR_ONLY=1`); from 32 rows the two were even.
const SMALL_ROWS: std::ops::RangeInclusive<usize> = 2..=16;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::test_support::max_abs_diff;

    fn randn(shape: (usize, usize), scale: u64) -> Tensor {
        Tensor::randn(0f32, scale as f32, shape, &Device::Cpu).unwrap()
    }

    #[test]
    fn matches_candle_for_row_and_weight_terms_with_biases_at_every_batch() {
        // 1,300 columns: two whole blocks and a partial one
        let n = 2 * BLOCK_COLUMNS + 276;
        for t in [1, 3, 8] {
            let (a, b) = (randn((t, 9), 1), randn((9, n), 2));
            let (c, w) = (randn((t, 5), 3), randn((n, 5), 4));
            let (u, v) = (randn((1, n), 5), randn((1, n), 6));
            // a row range of a larger matrix, as the prior's carried directions are
            let big = randn((12, n), 7);
            let rows = big.narrow(0, 2, 9).unwrap();
            let got = wide_matmul(
                &[
                    Term::rows(&a, &b),
                    Term::linear(&c, &w),
                    Term::rows(&a, &rows),
                ],
                &[(0.5, &u), (-2.0, &v.flatten_all().unwrap())],
            )
            .unwrap();
            let want = (a.matmul(&b).unwrap()
                + c.matmul(&w.t().unwrap()).unwrap()
                + a.matmul(&rows).unwrap())
            .unwrap()
            .broadcast_add(&((u * 0.5).unwrap() + (v * -2.0).unwrap()).unwrap())
            .unwrap();
            assert_eq!(got.dims(), [t, n]);
            assert!(max_abs_diff(&got, &want) < 1e-4, "batch {t}");
        }
    }

    #[test]
    fn mismatched_shapes_are_errors() {
        let (a, b) = (randn((2, 3), 1), randn((4, 10), 2));
        assert!(wide_matmul(&[Term::rows(&a, &b)], &[]).is_err());
        let b = randn((3, 10), 2);
        let short = randn((1, 9), 3);
        assert!(wide_matmul(&[Term::rows(&a, &b)], &[(1.0, &short)]).is_err());
        let other_rows = randn((5, 3), 4);
        assert!(wide_matmul(&[Term::rows(&a, &b), Term::rows(&other_rows, &b)], &[]).is_err());
        assert!(wide_matmul(&[], &[]).is_err());
    }
}
