//! Softmax over the last dimension with a backward pass.

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::{FLOATS_PER_TASK, f32_slice};

/// Softmax over the last dimension (f32, CPU, parallel over rows) with a backward pass.
///
/// `candle_nn::ops::softmax_last_dim` has no backward; this op does.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(SoftmaxLastDim)
}

struct SoftmaxLastDim;

/// `softmax(scale * row)` in place for every row of `width` values of `data` (the max is
/// subtracted first, so large scores do not overflow).
pub(super) fn softmax_rows(data: &mut [f32], width: usize, scale: f32) {
    pulp::Arch::new().dispatch(SoftmaxRows {
        data,
        width,
        scale,
        sums: None,
    });
}

/// The softmax's numerators in place, `exp(scale * (row - max row))`, and each row's sum in
/// `sums` (one per row): a caller that divides later (the attention, after its product with
/// the values) saves a pass over the rows.
pub(super) fn exp_rows(data: &mut [f32], width: usize, scale: f32, sums: &mut [f32]) {
    pulp::Arch::new().dispatch(SoftmaxRows {
        data,
        width,
        scale,
        sums: Some(sums),
    });
}

/// [`softmax_rows`] and [`exp_rows`], compiled once per instruction set (`pulp` dispatch): the
/// `exp` loop is 8 lanes wide under AVX2 where the x86-64 baseline gives 4.
struct SoftmaxRows<'a> {
    data: &'a mut [f32],
    width: usize,
    scale: f32,
    /// `Some`: leave the numerators, write the rows' sums here.
    sums: Option<&'a mut [f32]>,
}

impl pulp::WithSimd for SoftmaxRows<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) {
        let scale = self.scale;
        let rows = self.data.chunks_exact_mut(self.width.max(1));
        let mut sums = self.sums;
        for (i, row) in rows.enumerate() {
            let max = lane_max(row) * scale;
            let sum = exp_and_sum(row, scale, max);
            match sums.as_deref_mut().and_then(|s| s.get_mut(i)) {
                Some(out) => *out = sum,
                None => {
                    let inv = 1.0 / sum;
                    row.iter_mut().for_each(|x| *x *= inv);
                }
            }
        }
    }
}

/// `x = exp(x * scale - shift)` over `row`, returning the sum, in 8 interleaved partial sums.
#[inline(always)]
fn exp_and_sum(row: &mut [f32], scale: f32, shift: f32) -> f32 {
    let mut lanes = [0f32; 8];
    let mut chunks = row.chunks_exact_mut(8);
    for c in &mut chunks {
        for (l, x) in lanes.iter_mut().zip(c) {
            *x = super::fast_math::exp(*x * scale - shift);
            *l += *x;
        }
    }
    let mut tail = 0.0;
    for x in chunks.into_remainder() {
        *x = super::fast_math::exp(*x * scale - shift);
        tail += *x;
    }
    lanes.iter().sum::<f32>() + tail
}

/// The max of `row` (NaNs ignored, as `f32::max` does) in 8 interleaved lanes (a loop the
/// compiler vectorises; a single running max is a serial chain).
#[inline(always)]
fn lane_max(row: &[f32]) -> f32 {
    let mut lanes = [f32::NEG_INFINITY; 8];
    let mut chunks = row.chunks_exact(8);
    for c in &mut chunks {
        for (l, &v) in lanes.iter_mut().zip(c) {
            *l = l.max(v);
        }
    }
    let tail = chunks
        .remainder()
        .iter()
        .fold(f32::NEG_INFINITY, |m, &x| m.max(x));
    lanes.iter().fold(tail, |m, &x| m.max(x))
}

impl CustomOp1 for SoftmaxLastDim {
    fn name(&self) -> &'static str {
        "fc4dfs-softmax-last-dim"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let src = f32_slice("softmax", storage, layout)?;
        let width = layout.dims().last().copied().unwrap_or(1).max(1);
        let mut out = src.to_vec();
        let rows_per_task = (FLOATS_PER_TASK / width).max(1);
        out.par_chunks_mut(rows_per_task * width)
            .for_each(|chunk| softmax_rows(chunk, width, 1.0));
        Ok((CpuStorage::F32(out), layout.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        // dx = y * (g - sum(g * y))
        let dot = (grad_res * res)?.sum_keepdim(candle_core::D::Minus1)?;
        Ok(Some((res * grad_res.broadcast_sub(&dot)?)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    fn tensor(data: &[f32], shape: &[usize]) -> Tensor {
        Tensor::from_slice(data, shape, &Device::Cpu).unwrap()
    }

    #[test]
    fn softmax_forward_and_backward_match_candle_nn() {
        let x = Var::from_tensor(&tensor(&[0.1, 2.0, -1.0, 3.0, 0.0, 0.5], &[2, 3])).unwrap();
        let g = tensor(&[1., -2., 0.5, 0.3, 0.2, -1.], &[2, 3]);
        let ours = softmax_last_dim(x.as_tensor()).unwrap();
        let theirs = candle_nn::ops::softmax(x.as_tensor(), 1).unwrap();
        let d = (&ours - &theirs).unwrap().abs().unwrap().max_all().unwrap();
        assert!(d.to_scalar::<f32>().unwrap() < 1e-6);
        let ga = (&ours * &g).unwrap().sum_all().unwrap().backward().unwrap();
        let gb = (&theirs * &g)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let a = ga.get(&x).unwrap();
        let b = gb.get(&x).unwrap();
        let d = (a - b).unwrap().abs().unwrap().max_all().unwrap();
        assert!(d.to_scalar::<f32>().unwrap() < 1e-6);
    }

    #[test]
    fn row_softmax_matches_the_plain_formula_with_a_scale_and_a_ragged_width() {
        // 13 columns: one 8-lane chunk and a remainder; the max sits in either part
        let width = 13;
        let mut data: Vec<f32> = (0..3 * width)
            .map(|i| ((i * 7919) % 23) as f32 * 0.37 - 4.0)
            .collect();
        data[2 * width + 11] = 40.0;
        let want: Vec<f32> = data
            .chunks(width)
            .flat_map(|row| {
                let m = row.iter().copied().fold(f32::NEG_INFINITY, f32::max) * 0.5;
                let e: Vec<f64> = row.iter().map(|&x| f64::from(x * 0.5 - m).exp()).collect();
                let sum: f64 = e.iter().sum();
                e.into_iter().map(move |v| (v / sum) as f32)
            })
            .collect();
        softmax_rows(&mut data, width, 0.5);
        for (got, want) in data.iter().zip(&want) {
            assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        }
        assert!(lane_max(&[1.0, f32::NAN, 3.0]) == 3.0);
    }

    #[test]
    fn exp_rows_leaves_the_numerators_and_their_sums() {
        let width = 19;
        let src: Vec<f32> = (0..4 * width)
            .map(|i| ((i * 104_729) % 31) as f32 * 0.41 - 6.0)
            .collect();
        let mut probs = src.clone();
        softmax_rows(&mut probs, width, 0.7);
        let mut numerators = src.clone();
        let mut sums = [0f32; 4];
        exp_rows(&mut numerators, width, 0.7, &mut sums);
        for ((row, p), (sum, x)) in numerators
            .chunks(width)
            .zip(probs.chunks(width))
            .zip(sums.iter().zip(src.chunks(width)))
        {
            // the row's max gives exp(0) = 1, the others less
            let max = x.iter().copied().fold(f32::MIN, f32::max);
            let at = x.iter().position(|&v| v == max).unwrap();
            assert!((row[at] - 1.0).abs() < 1e-6);
            assert!((row.iter().sum::<f32>() - sum).abs() < 1e-5 * sum);
            for (n, p) in row.iter().zip(p) {
                assert!((n / sum - p).abs() < 1e-6, "{n} / {sum} vs {p}");
            }
        }
    }
}
