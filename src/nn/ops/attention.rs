//! Fused cross-attention whose values are its keys (MIADNet's identity join).

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::gemm::{MatView, sgemm};
use super::{GRAD_GROUPS, f32_slice};

/// Query rows per attention block.
const ATTENTION_BLOCK: usize = 64;

/// Cross-attention whose values are its keys: `softmax(q k^T / sqrt(d)) k`, `q` `[N, d]`,
/// `k` `[V, d]` -> `[N, d]`. Fused per block of query rows (the `[N, V]` scores never exist
/// as a tensor), with a fused backward that recomputes the probabilities block by block.
pub fn cross_attention(q: &Tensor, k: &Tensor) -> Result<Tensor> {
    q.contiguous()?.apply_op2(&k.contiguous()?, CrossAttention)
}

struct CrossAttention;

/// Scores of one block: `p[rows, V] = softmax(q_blk k^T * scale)`.
fn attention_probs(
    q_blk: &[f32],
    k: &[f32],
    v: usize,
    d: usize,
    scale: f32,
    p: &mut [f32],
) -> Result<()> {
    let rows = q_blk.len() / d;
    sgemm(
        p,
        v,
        false,
        MatView::contiguous(q_blk, rows, d),
        MatView::transposed(k, v, d),
    )?;
    for row in p.chunks_exact_mut(v) {
        let max = row.iter().fold(f32::NEG_INFINITY, |m, &x| m.max(x)) * scale;
        let mut sum = 0f32;
        for x in row.iter_mut() {
            *x = (*x * scale - max).exp();
            sum += *x;
        }
        let inv = 1.0 / sum;
        row.iter_mut().for_each(|x| *x *= inv);
    }
    Ok(())
}

/// `(n, d, v)` of a `[N, d]` query and `[V, d]` key layout pair.
fn attention_dims(l1: &Layout, l2: &Layout) -> Result<(usize, usize, usize)> {
    let (n, d) = l1.shape().dims2()?;
    let (v, dk) = l2.shape().dims2()?;
    if d != dk || d == 0 || v == 0 {
        candle_core::bail!(
            "cross-attention: q {:?} and k {:?} do not fit",
            l1.dims(),
            l2.dims()
        );
    }
    Ok((n, d, v))
}

impl CustomOp2 for CrossAttention {
    fn name(&self) -> &'static str {
        "fc4dfs-cross-attention"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let q = f32_slice(self.name(), s1, l1)?;
        let k = f32_slice(self.name(), s2, l2)?;
        let (n, d, v) = attention_dims(l1, l2)?;
        let scale = 1.0 / (d as f32).sqrt();
        let mut out = vec![0f32; n * d];
        out.par_chunks_mut(ATTENTION_BLOCK * d)
            .zip(q.par_chunks(ATTENTION_BLOCK * d))
            .try_for_each_init(
                || vec![0f32; ATTENTION_BLOCK * v],
                |p, (o, q_blk)| {
                    let rows = q_blk.len() / d;
                    let p = &mut p[..rows * v];
                    attention_probs(q_blk, k, v, d, scale, p)?;
                    sgemm(
                        o,
                        d,
                        false,
                        MatView::contiguous(p, rows, v),
                        MatView::contiguous(k, v, d),
                    )
                },
            )?;
        Ok((CpuStorage::F32(out), (n, d).into()))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        _o: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let n = q.dim(0)?;
        let v = k.dim(0)?;
        let both = q.apply_op3_no_bwd(k, &grad.contiguous()?, &CrossAttentionBackward)?;
        Ok((Some(both.narrow(0, 0, n)?), Some(both.narrow(0, n, v)?)))
    }
}

/// `(q, k, dO)` -> `[dq; dk]` (`[N + V, d]`).
struct CrossAttentionBackward;

impl CustomOp3 for CrossAttentionBackward {
    fn name(&self) -> &'static str {
        "fc4dfs-cross-attention-backward"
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
        let q = f32_slice(self.name(), s1, l1)?;
        let k = f32_slice(self.name(), s2, l2)?;
        let g = f32_slice(self.name(), s3, l3)?;
        let (n, d, v) = attention_dims(l1, l2)?;
        if l3.dims() != [n, d] {
            candle_core::bail!(
                "cross-attention backward: grad {:?}, expected [{n}, {d}]",
                l3.dims()
            );
        }
        let scale = 1.0 / (d as f32).sqrt();
        let blocks = n.div_ceil(ATTENTION_BLOCK);
        let per_group = blocks.div_ceil(GRAD_GROUPS).max(1);
        let group_rows = per_group * ATTENTION_BLOCK;
        let mut dq = vec![0f32; n * d];
        let partials: Vec<Vec<f32>> = dq
            .par_chunks_mut(group_rows * d)
            .enumerate()
            .map(|(group, dq_group)| -> Result<Vec<f32>> {
                let mut dk = vec![0f32; v * d];
                let mut p = vec![0f32; ATTENTION_BLOCK * v];
                let mut dp = vec![0f32; ATTENTION_BLOCK * v];
                for (b, dq_blk) in dq_group.chunks_mut(ATTENTION_BLOCK * d).enumerate() {
                    let first = group * group_rows + b * ATTENTION_BLOCK;
                    let rows = dq_blk.len() / d;
                    let q_blk = &q[first * d..(first + rows) * d];
                    let g_blk = &g[first * d..(first + rows) * d];
                    let (p, dp) = (&mut p[..rows * v], &mut dp[..rows * v]);
                    attention_probs(q_blk, k, v, d, scale, p)?;
                    // dk += P^T dO (the value path)
                    sgemm(
                        &mut dk,
                        d,
                        true,
                        MatView::transposed(p, rows, v),
                        MatView::contiguous(g_blk, rows, d),
                    )?;
                    // dP = dO k^T; dS = P * (dP - rowsum(dP * P)) * scale (into dp)
                    sgemm(
                        dp,
                        v,
                        false,
                        MatView::contiguous(g_blk, rows, d),
                        MatView::transposed(k, v, d),
                    )?;
                    for (pr, dr) in p.chunks_exact(v).zip(dp.chunks_exact_mut(v)) {
                        let dot: f32 = pr.iter().zip(dr.iter()).map(|(a, b)| a * b).sum();
                        for (x, &pv) in dr.iter_mut().zip(pr) {
                            *x = pv * (*x - dot) * scale;
                        }
                    }
                    // dq = dS k; dk += dS^T q (the key path)
                    sgemm(
                        dq_blk,
                        d,
                        false,
                        MatView::contiguous(dp, rows, v),
                        MatView::contiguous(k, v, d),
                    )?;
                    sgemm(
                        &mut dk,
                        d,
                        true,
                        MatView::transposed(dp, rows, v),
                        MatView::contiguous(q_blk, rows, d),
                    )?;
                }
                Ok(dk)
            })
            .collect::<Result<_>>()?;
        let mut out = dq;
        let mut dk = vec![0f32; v * d];
        for part in partials {
            dk.iter_mut().zip(&part).for_each(|(a, b)| *a += b);
        }
        out.extend_from_slice(&dk);
        Ok((CpuStorage::F32(out), (n + v, d).into()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    #[test]
    fn cross_attention_matches_the_unfused_formula() {
        // 150 query rows: several blocks, the last one partial; 37 keys of width 8.
        let q = Var::randn(0f32, 1.0, (150, 8), &Device::Cpu).unwrap();
        let k = Var::randn(0f32, 1.0, (37, 8), &Device::Cpu).unwrap();
        let g = Tensor::randn(0f32, 1.0, (150, 8), &Device::Cpu).unwrap();
        let (qt, kt) = (q.as_tensor(), k.as_tensor());
        let scores = (qt.matmul(&kt.t().unwrap()).unwrap() / 8f64.sqrt()).unwrap();
        let reference = candle_nn::ops::softmax(&scores, 1)
            .unwrap()
            .matmul(kt)
            .unwrap();
        let fused = cross_attention(qt, kt).unwrap();
        let d = (&reference - &fused)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap();
        assert!(d.to_scalar::<f32>().unwrap() < 1e-5);
        let gr = (&reference * &g)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let gf = (&fused * &g)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for var in [&q, &k] {
            let d = (gr.get(var).unwrap() - gf.get(var).unwrap())
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap();
            assert!(d.to_scalar::<f32>().unwrap() < 1e-4);
        }
    }
}
