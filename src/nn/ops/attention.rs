//! Fused cross-attention whose values are its keys (MIADNet's identity join).

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};

use super::gemm::{MatView, sgemm};
use super::softmax::{exp_rows, softmax_rows};
use super::tiles::{Tile, grouped_sum, new_tiled_output, with_tile_scratch};
use super::{f32_inputs, forward_tile_rows, transposed};

/// Query rows per attention block.
const ATTENTION_BLOCK: usize = 128;

/// Cross-attention whose values are its keys: `softmax(q k^T / sqrt(d)) k`, `q` `[N, d]`,
/// `k` `[V, d]` -> `[N, d]`. Fused per block of query rows (the `[N, V]` scores never exist
/// as a tensor), with a fused backward that recomputes the probabilities block by block.
pub fn cross_attention(q: &Tensor, k: &Tensor) -> Result<Tensor> {
    q.contiguous()?.apply_op2(&k.contiguous()?, CrossAttention)
}

struct CrossAttention;

/// The query rows of a block, `[rows, d]`.
fn block_rows(data: &[f32], tile: Tile, d: usize) -> &[f32] {
    &data[tile.first * d..(tile.first + tile.rows) * d]
}

/// Scores of one block: `p[rows, V] = softmax(q_blk k^T * scale)`, from the keys transposed
/// (`kt`, `[d, V]`).
fn attention_probs(
    q_blk: &[f32],
    kt: &[f32],
    v: usize,
    d: usize,
    scale: f32,
    p: &mut [f32],
) -> Result<()> {
    scores(q_blk, kt, v, d, p)?;
    softmax_rows(p, v, scale);
    Ok(())
}

/// `p[rows, V] = q_blk k^T`, unscaled, from the keys transposed (`kt`, `[d, V]`: packing
/// `k` itself for the product copied its strided columns one float at a time).
fn scores(q_blk: &[f32], kt: &[f32], v: usize, d: usize, p: &mut [f32]) -> Result<()> {
    sgemm(
        p,
        v,
        false,
        MatView::contiguous(q_blk, q_blk.len() / d, d),
        MatView::contiguous(kt, d, v),
    )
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

/// The attention's output rows, `[N, c + d]`: each row's `prefix` (`c` values per query row,
/// or none) then its attended keys.
fn attention_forward(
    q: &[f32],
    k: &[f32],
    n: usize,
    d: usize,
    v: usize,
    prefix: Option<(&[f32], usize)>,
) -> Result<Vec<f32>> {
    let scale = 1.0 / (d as f32).sqrt();
    let kt = transposed(k, v, d);
    let c = prefix.map_or(0, |(_, c)| c);
    let width = c + d;
    let block = forward_tile_rows(ATTENTION_BLOCK, n);
    new_tiled_output(
        n,
        width,
        block,
        || (),
        |_, tile, o| {
            // the scores overwrite the block before the softmax reads it, and `exp_rows`
            // writes every row's sum
            with_tile_scratch(tile.rows * (v + 1), |scratch| {
                let (p, sums) = scratch.split_at_mut(tile.rows * v);
                let q_blk = block_rows(q, tile, d);
                scores(q_blk, &kt, v, d, p)?;
                // the numerators times the keys, then each row divided by its sum: a pass over d
                // values per row instead of v probabilities
                exp_rows(p, v, scale, sums);
                sgemm(
                    &mut o[c..],
                    width,
                    false,
                    MatView::contiguous(p, tile.rows, v),
                    MatView::contiguous(k, v, d),
                )?;
                for (i, (row, sum)) in o.chunks_exact_mut(width).zip(sums.iter()).enumerate() {
                    let (head, attended) = row.split_at_mut(c);
                    if let Some((x, _)) = prefix {
                        let at = (tile.first + i) * c;
                        head.copy_from_slice(&x[at..at + c]);
                    }
                    let inv = 1.0 / sum;
                    attended.iter_mut().for_each(|x| *x *= inv);
                }
                Ok(())
            })
        },
    )
}

/// `[x, cross_attention(q, k)]` joined along the channels (`x` `[N, c]`, `q` `[N, d]`, `k`
/// `[V, d]` -> `[N, c + d]`) in one pass, for inference: the attended rows are written beside
/// their `x` rows, with no concatenation after. No gradient flows through the result.
pub fn cross_attention_joined(x: &Tensor, q: &Tensor, k: &Tensor) -> Result<Tensor> {
    x.contiguous()?
        .apply_op3_no_bwd(&q.contiguous()?, &k.contiguous()?, &CrossAttentionJoined)
}

struct CrossAttentionJoined;

impl CustomOp3 for CrossAttentionJoined {
    fn name(&self) -> &'static str {
        "fc4dfs-cross-attention-joined"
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
        let [x, q, k] = f32_inputs(self.name(), [(s1, l1), (s2, l2), (s3, l3)])?;
        let (n, d, v) = attention_dims(l2, l3)?;
        let (rows, c) = l1.shape().dims2()?;
        if rows != n {
            candle_core::bail!(
                "cross-attention joined: x {:?} and q {:?} have different rows",
                l1.dims(),
                l2.dims()
            );
        }
        let out = attention_forward(q, k, n, d, v, Some((x, c)))?;
        Ok((CpuStorage::F32(out), (n, c + d).into()))
    }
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
        let [q, k] = f32_inputs(self.name(), [(s1, l1), (s2, l2)])?;
        let (n, d, v) = attention_dims(l1, l2)?;
        let out = attention_forward(q, k, n, d, v, None)?;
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
        let [q, k, g] = f32_inputs(self.name(), [(s1, l1), (s2, l2), (s3, l3)])?;
        let (n, d, v) = attention_dims(l1, l2)?;
        if l3.dims() != [n, d] {
            candle_core::bail!(
                "cross-attention backward: grad {:?}, expected [{n}, {d}]",
                l3.dims()
            );
        }
        let scale = 1.0 / (d as f32).sqrt();
        let kt = transposed(k, v, d);
        let mut dq = vec![0f32; n * d];
        let scratch = || {
            (
                vec![0f32; ATTENTION_BLOCK * v],
                vec![0f32; ATTENTION_BLOCK * v],
            )
        };
        // dq block by block; dk summed over the blocks in fixed groups
        let dk = grouped_sum(
            n,
            ATTENTION_BLOCK,
            &mut dq,
            d,
            v * d,
            scratch,
            |dk, (p, dp), tile, dq_blk| {
                let rows = tile.rows;
                let (q_blk, g_blk) = (block_rows(q, tile, d), block_rows(g, tile, d));
                let (p, dp) = (&mut p[..rows * v], &mut dp[..rows * v]);
                attention_probs(q_blk, &kt, v, d, scale, p)?;
                // dk += P^T dO (the value path)
                sgemm(
                    dk,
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
                    dk,
                    d,
                    true,
                    MatView::transposed(dp, rows, v),
                    MatView::contiguous(q_blk, rows, d),
                )
            },
        )?;
        let mut out = dq;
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

    #[test]
    fn the_joined_op_writes_x_beside_the_attention() {
        // 150 query rows over blocks, 5 channels of x, 37 keys of width 8
        let x = Tensor::randn(0f32, 1.0, (150, 5), &Device::Cpu).unwrap();
        let q = Tensor::randn(0f32, 1.0, (150, 8), &Device::Cpu).unwrap();
        let k = Tensor::randn(0f32, 1.0, (37, 8), &Device::Cpu).unwrap();
        let joined = cross_attention_joined(&x, &q, &k).unwrap();
        let want = Tensor::cat(&[&x, &cross_attention(&q, &k).unwrap()], 1).unwrap();
        assert_eq!(joined.dims(), [150, 13]);
        let d = (joined - want).unwrap().abs().unwrap().max_all().unwrap();
        assert!(d.to_scalar::<f32>().unwrap() < 1e-6);
        let short = Tensor::randn(0f32, 1.0, (149, 5), &Device::Cpu).unwrap();
        assert!(cross_attention_joined(&short, &q, &k).is_err());
    }
}
