//! The spiral conv for inference, slot first: `y = act(S(U(x)) @ W^T + bias)` computed as
//! `P = x @ W_r` on the input rows, then `y[r] = act(bias[r] + sum over the composed map's
//! entries of w * P[input row, slot])`.
//!
//! [`GatherLinear::apply`] up-samples `x` (`U`), gathers each fine row's spiral (`S`) and
//! multiplies the `[rows, L*C]` tile with `W^T`: `2 * V_fine * L * C * N` FLOPs. Both maps are
//! linear and act on rows only, so `W`'s per-slot blocks `W_l` can be applied first, to the
//! coarse rows (`V_coarse ~ V_fine / 4`), and the maps afterwards to the `N`-wide products:
//! `2 * V_coarse * C * L * N` FLOPs in one well-shaped GEMM plus `2 * V_fine * L * 3 * N` in the
//! weighted gather. The result is the same up to float rounding. It has no backward (training
//! keeps [`GatherLinear::apply`], whose backward is fused); the decoder uses it once frozen.
//!
//! Without up-sampling (`U` the identity) the FLOPs are the same either way, but a conv with few
//! output channels (the output conv's 3) then writes and multiplies an `N`-wide product per
//! slot instead of a gathered `L*C`-wide tile that a 3-column GEMM uses poorly.

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};

use super::gather::RowMap;
use super::gather_linear::{Activation, GatherLinear};
use super::gemm::{MatView, sgemm};
use super::tiles::for_each_tile;
use super::{FLOATS_PER_TASK, batch_rows_width, f32_inputs};

/// Coarse rows per GEMM tile of `P`.
const GEMM_ROWS: usize = 64;

impl GatherLinear {
    /// Whether [`Self::apply_slot_first`] applies: a gather of whole rows (with or without a
    /// pre-map).
    pub fn has_slot_first(&self) -> bool {
        self.map.slots_in() == 1
    }

    /// Entries of the gather composed with its pre-map (the weighted gather's multiply-adds per
    /// output channel of one item); the gather's own entries without a pre-map.
    pub fn composed_entries(&self) -> usize {
        let map = &self.map;
        (0..map.rows_out())
            .flat_map(|r| map.row(r))
            .map(|e| {
                self.pre
                    .as_ref()
                    .map_or(1, |(pre, _)| pre.row(e.src_row as usize).len())
            })
            .sum()
    }

    /// What [`Self::apply`] computes, slot first (see the module), for a gather of whole rows;
    /// no gradient flows through the result.
    pub fn apply_slot_first(
        &self,
        x: &Tensor,
        weight: &Tensor,
        bias: &Tensor,
        activation: Activation,
    ) -> Result<Tensor> {
        if !self.has_slot_first() {
            candle_core::bail!("slot-first gather-linear: the gather takes slots, not whole rows");
        }
        let pre = self.pre.as_ref().map(|(pre, _)| pre.clone());
        let composed = self
            .composed
            .get_or_init(|| Arc::new(Composed::new(&self.map, pre.as_deref())))
            .clone();
        let op = SlotFirstOp {
            map: self.map.clone(),
            pre,
            composed,
            activation,
        };
        x.contiguous()?
            .apply_op3_no_bwd(&weight.contiguous()?, &bias.contiguous()?, &op)
    }
}

struct SlotFirstOp {
    map: Arc<RowMap>,
    pre: Option<Arc<RowMap>>,
    composed: Arc<Composed>,
    activation: Activation,
}

/// A gather composed with its one-slot pre-map (if any), flattened: per output row, the
/// (input row, slot, weight) of every product the row sums.
#[derive(Debug)]
pub struct Composed {
    offsets: Vec<usize>,
    entries: Vec<(u32, u32, f32)>,
}

impl Composed {
    fn new(map: &RowMap, pre: Option<&RowMap>) -> Self {
        let mut offsets = Vec::with_capacity(map.rows_out() + 1);
        let mut entries = Vec::new();
        offsets.push(0);
        let mut row = Vec::new();
        for r in 0..map.rows_out() {
            row.clear();
            for e in map.row(r) {
                match pre {
                    Some(pre) => row.extend(
                        pre.row(e.src_row as usize)
                            .iter()
                            .map(|p| (p.src_row, e.dst_slot, e.weight * p.weight)),
                    ),
                    None => row.push((e.src_row, e.dst_slot, e.weight)),
                }
            }
            // in product order: a row's reads walk each input row's slots in memory order
            // (a few cache lines per input row), and repeats (padded spirals) merge
            row.sort_by_key(|&(c, l, _)| (c, l));
            for &(c, l, w) in &row {
                let start = offsets[r];
                match entries[start..].last_mut() {
                    Some((pc, pl, pw)) if (*pc, *pl) == (c, l) => *pw += w,
                    _ => entries.push((c, l, w)),
                }
            }
            offsets.push(entries.len());
        }
        Self { offsets, entries }
    }

    fn row(&self, r: usize) -> &[(u32, u32, f32)] {
        &self.entries[self.offsets[r]..self.offsets[r + 1]]
    }
}

impl CustomOp3 for SlotFirstOp {
    fn name(&self) -> &'static str {
        "fc4dfs-slot-first-gather-linear"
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
        let [x, w, bias] = f32_inputs(self.name(), [(s1, l1), (s2, l2), (s3, l3)])?;
        let (batch, rows, channels) = batch_rows_width(self.name(), l1)?;
        let (n, width) = l2.shape().dims2()?;
        let map = &*self.map;
        let rows_in = self.pre.as_ref().map_or(map.rows_in(), |pre| pre.rows_in());
        let slots = map.slots_out();
        let per_row_bias = bias.len() == map.rows_out() * n && l3.dims().len() == 2;
        if rows != rows_in
            || self
                .pre
                .as_ref()
                .is_some_and(|pre| pre.rows_out() != map.rows_in())
            || map.slots_in() != 1
            || width != slots * channels
            || !(per_row_bias || bias.len() == n)
        {
            candle_core::bail!(
                "slot-first gather-linear: x {:?}, weight {:?}, bias {:?} do not fit a map of {} input rows, {} slots",
                l1.dims(),
                l2.dims(),
                l3.dims(),
                rows_in,
                slots
            );
        }
        let products = coarse_products(x, batch * rows, channels, w, n, slots)?;
        let y = slot_gather(
            &self.composed,
            map.rows_out(),
            rows_in,
            slots,
            &products,
            batch,
            n,
            |r| match per_row_bias {
                true => &bias[r * n..(r + 1) * n],
                false => bias,
            },
            self.activation,
        )?;
        let shape: Shape = if l1.dims().len() == 2 {
            (map.rows_out(), n).into()
        } else {
            (batch, map.rows_out(), n).into()
        };
        Ok((CpuStorage::F32(y), shape))
    }
}

/// `P = x @ W_r`, `[rows, slots * n]`: `W_r[c, l*n + o] = W[o, l*channels + c]`, so row `r`
/// holds `W_l x[r]` for every slot `l`.
fn coarse_products(
    x: &[f32],
    rows: usize,
    channels: usize,
    w: &[f32],
    n: usize,
    slots: usize,
) -> Result<Vec<f32>> {
    let width = slots * n;
    let mut w_r = vec![0f32; channels * width];
    for o in 0..n {
        for l in 0..slots {
            for c in 0..channels {
                w_r[c * width + l * n + o] = w[o * slots * channels + l * channels + c];
            }
        }
    }
    let mut p = vec![0f32; rows * width];
    for_each_tile(
        &mut p,
        width,
        GEMM_ROWS,
        || (),
        |_, tile, dst| {
            let lhs = &x[tile.first * channels..(tile.first + tile.rows) * channels];
            sgemm(
                dst,
                width,
                false,
                MatView::contiguous(lhs, tile.rows, channels),
                MatView::contiguous(&w_r, channels, width),
            )
        },
    )?;
    Ok(p)
}

/// `y[b, r] = act(bias(r) + sum over the composed entries (c, l, w) of row r of w * P[b, c, l])`.
#[allow(clippy::too_many_arguments)]
fn slot_gather<'b>(
    composed: &Composed,
    rows_out: usize,
    coarse: usize,
    slots: usize,
    products: &[f32],
    batch: usize,
    n: usize,
    bias: impl Fn(usize) -> &'b [f32] + Sync + Send,
    activation: Activation,
) -> Result<Vec<f32>> {
    let width = slots * n;
    let mut y = vec![0f32; batch * rows_out * n];
    let rows_per_tile = (FLOATS_PER_TASK / n.max(1)).max(1);
    for_each_tile(
        &mut y,
        n,
        rows_per_tile,
        || (),
        |_, tile, dst| {
            pulp::Arch::new().dispatch(GatherTile {
                composed,
                rows_out,
                item_len: coarse * width,
                width,
                n,
                products,
                first: tile.first,
                dst,
                bias: &bias,
                activation,
            });
            Ok(())
        },
    )?;
    Ok(y)
}

/// One tile of [`slot_gather`], compiled once per instruction set (`pulp` dispatch) so that the
/// `n`-wide sums vectorise with the widest one the CPU has.
struct GatherTile<'a, 'b, B: Fn(usize) -> &'b [f32]> {
    composed: &'a Composed,
    rows_out: usize,
    item_len: usize,
    width: usize,
    n: usize,
    products: &'a [f32],
    first: usize,
    dst: &'a mut [f32],
    bias: &'a B,
    activation: Activation,
}

impl<'b, B: Fn(usize) -> &'b [f32]> pulp::WithSimd for GatherTile<'_, 'b, B> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) {
        // fixed widths unroll into whole vector registers; LLVM leaves a runtime-length loop of
        // 16 in its scalar remainder
        match self.n {
            3 => self.rows::<3>(),
            16 => self.rows::<16>(),
            32 => self.rows::<32>(),
            _ => self.rows_any(),
        }
    }
}

impl<'a, 'b, B: Fn(usize) -> &'b [f32]> GatherTile<'a, 'b, B> {
    /// Output row `j` of the tile: its item's products and its row in the map.
    #[inline(always)]
    fn locate(&self, j: usize) -> (&'a [f32], usize) {
        let global = self.first + j;
        let (b, r) = (global / self.rows_out, global % self.rows_out);
        (
            &self.products[b * self.item_len..(b + 1) * self.item_len],
            r,
        )
    }

    #[inline(always)]
    fn rows<const N: usize>(self) {
        for j in 0..self.dst.len() / N {
            let (item, r) = self.locate(j);
            // two independent sums (even and odd entries): one chain of dependent adds per
            // row would bound the loop by the add's latency
            let mut acc = [[0f32; N]; 2];
            acc[0].copy_from_slice((self.bias)(r));
            let entries = self.composed.row(r);
            let mut pairs = entries.chunks_exact(2);
            for pair in &mut pairs {
                for (a, &(c, l, w)) in acc.iter_mut().zip(pair) {
                    self.add_product::<N>(a, item, c, l, w);
                }
            }
            for &(c, l, w) in pairs.remainder() {
                self.add_product::<N>(&mut acc[0], item, c, l, w);
            }
            for (o, (a, b)) in self.dst[j * N..(j + 1) * N]
                .iter_mut()
                .zip(acc[0].iter().zip(&acc[1]))
            {
                *o = a + b;
            }
        }
        self.activation.apply_all(self.dst);
    }

    /// `acc += w * P[c, l]` of one item's products.
    #[inline(always)]
    fn add_product<const N: usize>(
        &self,
        acc: &mut [f32; N],
        item: &[f32],
        c: u32,
        l: u32,
        w: f32,
    ) {
        let at = c as usize * self.width + l as usize * N;
        if let Ok(src) = <&[f32; N]>::try_from(&item[at..at + N]) {
            for k in 0..N {
                acc[k] += w * src[k];
            }
        }
    }

    #[inline(always)]
    fn rows_any(self) {
        let n = self.n;
        for j in 0..self.dst.len() / n {
            let (item, r) = self.locate(j);
            let out = &mut self.dst[j * n..(j + 1) * n];
            out.copy_from_slice((self.bias)(r));
            for &(c, l, w) in self.composed.row(r) {
                let at = c as usize * self.width + l as usize * n;
                for (o, v) in out.iter_mut().zip(&item[at..at + n]) {
                    *o += w * v;
                }
            }
        }
        self.activation.apply_all(self.dst);
    }
}

#[cfg(test)]
mod tests {
    use crate::nn::spiral_conv::MeshHierarchy;
    use crate::nn::test_support::max_abs_diff;
    use candle_core::{Device, Tensor};

    use super::*;

    #[test]
    fn matches_the_fused_gather_on_every_level_bias_and_activation() {
        let (h, _) = MeshHierarchy::grid(14, 12, &[9, 9, 7, 5]).unwrap();
        let dev = Device::Cpu;
        for level in 0..h.level_count() - 1 {
            let up = h.up_spiral(level);
            assert!(up.has_slot_first());
            let (coarse, slots) = (up.input_rows(), up.map().slots_out());
            let (c, n, batch) = (5, 7, 3);
            let x = Tensor::randn(0f32, 1.0, (batch, coarse, c), &dev).unwrap();
            let w = Tensor::randn(0f32, 0.3, (n, slots * c), &dev).unwrap();
            let shared = Tensor::randn(0f32, 1.0, n, &dev).unwrap();
            let per_row = Tensor::randn(0f32, 1.0, (up.map().rows_out(), n), &dev).unwrap();
            for bias in [&shared, &per_row] {
                for act in [Activation::None, Activation::Elu] {
                    let fused = up.apply(&x, &w, bias, act).unwrap();
                    let first = up.apply_slot_first(&x, &w, bias, act).unwrap();
                    assert_eq!(fused.dims(), first.dims());
                    let scale = fused
                        .abs()
                        .unwrap()
                        .max_all()
                        .unwrap()
                        .to_scalar::<f32>()
                        .unwrap();
                    assert!(
                        max_abs_diff(&fused, &first) <= 1e-5 * (1.0 + scale),
                        "level {level}: {}",
                        max_abs_diff(&fused, &first)
                    );
                }
            }
            // one item alone gives that item's rows of the batch
            let one = up
                .apply_slot_first(&x.narrow(0, 1, 1).unwrap(), &w, &shared, Activation::Elu)
                .unwrap();
            let all = up
                .apply_slot_first(&x, &w, &shared, Activation::Elu)
                .unwrap();
            assert!(max_abs_diff(&one, &all.narrow(0, 1, 1).unwrap()) == 0.0);
        }
    }

    #[test]
    fn wrong_shapes_and_a_plain_gather_are_errors() {
        let (h, _) = MeshHierarchy::grid(6, 6, &[5, 5]).unwrap();
        let up = h.up_spiral(0);
        let dev = Device::Cpu;
        let (coarse, slots) = (up.input_rows(), up.map().slots_out());
        let w = Tensor::zeros((4, slots * 3), candle_core::DType::F32, &dev).unwrap();
        let bias = Tensor::zeros(4, candle_core::DType::F32, &dev).unwrap();
        let wrong_rows = Tensor::zeros((1, coarse + 1, 3), candle_core::DType::F32, &dev).unwrap();
        assert!(
            up.apply_slot_first(&wrong_rows, &w, &bias, Activation::None)
                .is_err()
        );
        let wrong_channels = Tensor::zeros((1, coarse, 2), candle_core::DType::F32, &dev).unwrap();
        assert!(
            up.apply_slot_first(&wrong_channels, &w, &bias, Activation::None)
                .is_err()
        );
        // without its pre-map the gather reads fine rows: coarse ones no longer fit
        let plain = GatherLinear::new(up.map().clone()).unwrap();
        assert!(plain.has_slot_first());
        let x = Tensor::zeros((1, coarse, 3), candle_core::DType::F32, &dev).unwrap();
        assert!(
            plain
                .apply_slot_first(&x, &w, &bias, Activation::None)
                .is_err()
        );
    }

    #[test]
    fn a_plain_spiral_gather_matches_the_fused_gather() {
        let (h, _) = MeshHierarchy::grid(14, 12, &[9, 7]).unwrap();
        let dev = Device::Cpu;
        let level = h.level(0);
        let map =
            RowMap::spiral_gather(level.spirals(), level.vertex_count(), level.len()).unwrap();
        let conv = GatherLinear::new(map).unwrap();
        assert!(conv.has_slot_first());
        let (rows, slots) = (conv.map().rows_in(), conv.map().slots_out());
        for (c, n) in [(5, 3), (4, 16), (6, 7)] {
            let x = Tensor::randn(0f32, 1.0, (2, rows, c), &dev).unwrap();
            let w = Tensor::randn(0f32, 0.3, (n, slots * c), &dev).unwrap();
            let bias = Tensor::randn(0f32, 1.0, n, &dev).unwrap();
            for act in [Activation::None, Activation::Elu] {
                let fused = conv.apply(&x, &w, &bias, act).unwrap();
                let first = conv.apply_slot_first(&x, &w, &bias, act).unwrap();
                assert_eq!(fused.dims(), first.dims());
                assert!(max_abs_diff(&fused, &first) <= 1e-4, "{c} -> {n}");
            }
        }
    }
}
