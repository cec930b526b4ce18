//! Plain dense products `x W` and linear layers where nothing is differentiated (inference:
//! the decoder's attention queries, prior coefficients and landmark MLP, every step of the
//! FC-LSTM rollout), without candle's matmul.
//!
//! candle 0.11's CPU matmul asks for its thread count in every call, and on Linux that count is
//! `num_cpus::get_physical`, which opens and parses `/proc/cpuinfo`: about 35 µs a call on the
//! 2-core VM, before any arithmetic, on the calling thread. A batch-1 decode made six such calls
//! and each rollout step four. [`dense_matmul`] runs the same single-threaded `gemm`
//! kernel candle runs ([`sgemm`]) on row tiles, in parallel only where the output is more than
//! one task's worth: the same values, to the bit for contiguous operands (tested), and a row's
//! result does not depend on the tile it falls in. [`matmul`] and [`linear`] take it where no
//! operand tracks a gradient, and candle's matmul (differentiable) where one does, so training
//! and inference share one forward.

use candle_core::{CpuStorage, CustomOp2, Layout, Module, Result, Shape, Tensor};
use candle_nn::Linear;

use super::gemm::{MatView, sgemm};
use super::tiles::new_tiled_output;
use super::{FLOATS_PER_TASK, f32_slice, forward_tile_rows};

/// `x [M, K] @ w [K, N]` as a `[M, N]` tensor; no gradient. `w` row-major or the transpose
/// of a row-major matrix (a linear layer's `weight.t()`), read in place as candle's matmul
/// reads it; any other layout is copied first.
pub fn dense_matmul(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    let w = match rhs_strides(w.layout()) {
        Some(_) => w.clone(),
        None => w.contiguous()?,
    };
    x.contiguous()?.apply_op2_no_bwd(&w, &DenseMatmul)
}

/// `(row stride, column stride)` of a `[K, N]` layout that is row-major or the transpose of a
/// row-major `[N, K]`, else `None`.
fn rhs_strides(layout: &Layout) -> Option<(usize, usize)> {
    let &[k, n] = layout.dims() else {
        return None;
    };
    match *layout.stride() {
        _ if layout.is_contiguous() => Some((n, 1)),
        [1, cs] if cs == k => Some((1, k)),
        _ => None,
    }
}

/// `x @ w`: [`dense_matmul`] where neither operand tracks a gradient and both are matrices,
/// else candle's matmul (the same values).
pub fn matmul(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    match differentiated(&[x, w]) || x.rank() != 2 || w.rank() != 2 {
        true => x.matmul(w),
        false => dense_matmul(x, w),
    }
}

/// `layer.forward(x)` (`x W^T + b`), from [`dense_linear`] where nothing tracks a gradient and
/// `x` is a matrix.
pub fn linear(layer: &Linear, x: &Tensor) -> Result<Tensor> {
    let tracked =
        differentiated(&[x, layer.weight()]) || layer.bias().is_some_and(Tensor::track_op);
    match tracked || x.rank() != 2 {
        true => layer.forward(x),
        false => dense_linear(layer, x),
    }
}

/// `x W^T + b` of a linear layer and a matrix `x` from [`dense_matmul`], whatever its weights
/// track: no gradient (a frozen model's layers, whose weights may still be variables).
pub fn dense_linear(layer: &Linear, x: &Tensor) -> Result<Tensor> {
    let y = dense_matmul(x, &layer.weight().t()?)?;
    match layer.bias() {
        Some(b) => y.broadcast_add(&b.detach()),
        None => Ok(y),
    }
}

/// Whether a gradient may flow through any of `tensors` (a variable, or made from one).
fn differentiated(tensors: &[&Tensor]) -> bool {
    tensors.iter().any(|t| t.track_op())
}

/// Rows per tile of an `[m, n]` output: one tile where it is a task's worth or less (a
/// parallel region costs more than such a product), else even tiles over the threads.
fn dense_tile_rows(m: usize, n: usize) -> usize {
    match m * n <= FLOATS_PER_TASK {
        true => m.max(1),
        false => forward_tile_rows((FLOATS_PER_TASK / n.max(1)).max(1), m),
    }
}

struct DenseMatmul;

impl CustomOp2 for DenseMatmul {
    fn name(&self) -> &'static str {
        "fc4dfs-dense-matmul"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(self.name(), s1, l1)?;
        let (m, k) = l1.shape().dims2()?;
        let (k_w, n) = l2.shape().dims2()?;
        let (CpuStorage::F32(w), Some((rs, cs))) = (s2, rhs_strides(l2)) else {
            candle_core::bail!("dense matmul: w must be f32, row-major or a transpose of one");
        };
        if k != k_w {
            candle_core::bail!(
                "dense matmul: {:?} @ {:?}: inner sizes differ",
                l1.dims(),
                l2.dims()
            );
        }
        let start = l2.start_offset();
        let rhs = MatView {
            data: w.get(start..start + k * n).unwrap_or_default(),
            rows: k,
            cols: n,
            rs,
            cs,
        };
        if !rhs.in_bounds() || rhs.data.len() != k * n {
            candle_core::bail!("dense matmul: w {:?} lies outside its storage", l2.dims());
        }
        let y = new_tiled_output(
            m,
            n,
            dense_tile_rows(m, n),
            || (),
            |_, tile, dst| {
                let rows = &x[tile.first * k..(tile.first + tile.rows) * k];
                sgemm(dst, n, false, MatView::contiguous(rows, tile.rows, k), rhs)
            },
        )?;
        Ok((CpuStorage::F32(y), (m, n).into()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar()
            .unwrap()
    }

    #[test]
    fn a_known_product() {
        let x = Tensor::new(&[[1f32, 2., 3.], [-1., 0., 2.]], &Device::Cpu).unwrap();
        let w = Tensor::new(&[[1f32, 0.], [0., 1.], [2., -1.]], &Device::Cpu).unwrap();
        let y = dense_matmul(&x, &w).unwrap();
        assert_eq!(
            y.to_vec2::<f32>().unwrap(),
            vec![vec![7f32, -1.], vec![3., -2.]]
        );
    }

    #[test]
    fn it_matches_candles_matmul_and_a_row_alone_gives_the_same_bits() {
        // one tile, and many: 3360 rows of 64 are seven tasks' worth (level 2's queries at
        // batch 8)
        for (m, k, n) in [(1, 204, 100), (27, 128, 128), (3360, 32, 64)] {
            let x = Tensor::randn(0f32, 1.0, (m, k), &Device::Cpu).unwrap();
            let w = Tensor::randn(0f32, 1.0, (k, n), &Device::Cpu).unwrap();
            let y = dense_matmul(&x, &w).unwrap();
            assert_eq!(y.dims(), [m, n]);
            let want = x.matmul(&w).unwrap();
            assert_eq!(max_abs_diff(&y, &want), 0.0, "{m}x{k}x{n}");
            // the last row alone, outside its tile
            let last = dense_matmul(&x.narrow(0, m - 1, 1).unwrap(), &w).unwrap();
            assert_eq!(
                last.to_vec2::<f32>().unwrap()[0],
                y.narrow(0, m - 1, 1).unwrap().to_vec2::<f32>().unwrap()[0],
                "{m}x{k}x{n}"
            );
        }
        // a transposed weight is read in place, as candle reads it: the same bits; another
        // layout (a row range of the transpose) is copied first
        let x = Tensor::randn(0f32, 1.0, (5, 7), &Device::Cpu).unwrap();
        let w = Tensor::randn(0f32, 1.0, (3, 7), &Device::Cpu).unwrap();
        let y = dense_matmul(&x, &w.t().unwrap()).unwrap();
        assert_eq!(max_abs_diff(&y, &x.matmul(&w.t().unwrap()).unwrap()), 0.0);
        let part = w.t().unwrap().narrow(0, 1, 5).unwrap();
        assert!(rhs_strides(part.layout()).is_none());
        let x5 = x.narrow(1, 1, 5).unwrap();
        let y = dense_matmul(&x5, &part).unwrap();
        let want = x5.matmul(&part.contiguous().unwrap()).unwrap();
        assert!(max_abs_diff(&y, &want) <= 1e-5);
    }

    #[test]
    fn matmul_and_linear_keep_candles_gradient_where_an_operand_tracks_one() {
        let x = Tensor::randn(0f32, 1.0, (4, 6), &Device::Cpu).unwrap();
        let var = candle_core::Var::randn(0f32, 1.0, (3, 6), &Device::Cpu).unwrap();
        let bias = Tensor::randn(0f32, 1.0, 3, &Device::Cpu).unwrap();
        // trained: candle's op, whose gradient reaches the weight
        let trained = Linear::new(var.as_tensor().clone(), Some(bias.clone()));
        let y = linear(&trained, &x).unwrap();
        let grads = y.sum_all().unwrap().backward().unwrap();
        assert!(grads.get(var.as_tensor()).is_some());
        // the same values from plain tensors, by the dense kernel (no graph)
        let plain = Linear::new(var.as_tensor().detach(), Some(bias));
        let z = linear(&plain, &x).unwrap();
        assert!(!z.track_op());
        assert!(max_abs_diff(&y, &z) <= 1e-6);
        // a frozen layer's product tracks nothing even from variables
        let frozen = dense_linear(&trained, &x).unwrap();
        assert!(!frozen.track_op() && max_abs_diff(&frozen, &z) == 0.0);
        let m = matmul(&x, &var.as_tensor().t().unwrap()).unwrap();
        assert!(m.track_op());
        let d = matmul(&x, &var.as_tensor().detach().t().unwrap()).unwrap();
        assert!(!d.track_op() && max_abs_diff(&m, &d) <= 1e-6);
        // batched operands go to candle's matmul
        let x3 = x.reshape((2, 2, 6)).unwrap();
        assert_eq!(linear(&plain, &x3).unwrap().dims(), [2, 2, 3]);
    }

    #[test]
    fn mismatched_operands_are_errors() {
        let x = Tensor::zeros((2, 3), candle_core::DType::F32, &Device::Cpu).unwrap();
        let w = Tensor::zeros((4, 2), candle_core::DType::F32, &Device::Cpu).unwrap();
        assert!(dense_matmul(&x, &w).is_err());
        let v = Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu).unwrap();
        assert!(dense_matmul(&v, &w).is_err());
        let f64s = Tensor::zeros((2, 4), candle_core::DType::F64, &Device::Cpu).unwrap();
        assert!(dense_matmul(&f64s, &w).is_err());
    }

    #[test]
    fn empty_operands_give_empty_or_zero_products() {
        let zeros = |dims: (usize, usize)| {
            Tensor::zeros(dims, candle_core::DType::F32, &Device::Cpu).unwrap()
        };
        let w = Tensor::randn(0f32, 1.0, (4, 3), &Device::Cpu).unwrap();
        let none = dense_matmul(&zeros((0, 4)), &w).unwrap();
        assert_eq!(none.dims(), [0, 3]);
        // no inner terms: every sum is empty, so zero
        let y = dense_matmul(&zeros((2, 0)), &zeros((0, 3))).unwrap();
        assert_eq!(y.to_vec2::<f32>().unwrap(), vec![vec![0f32; 3]; 2]);
    }

    #[test]
    fn tiles_are_one_for_a_tasks_worth_and_even_above() {
        assert_eq!(dense_tile_rows(1, 256), 1);
        assert_eq!(dense_tile_rows(420, 64), 420);
        let rows = dense_tile_rows(3360, 64);
        assert!(rows * 64 <= FLOATS_PER_TASK && 3360_usize.div_ceil(rows) >= 2);
    }
}
