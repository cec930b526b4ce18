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
//! Without up-sampling (`U` the identity) the FLOPs are the same either way; for the output
//! conv (16 channels to 3) neither a gathered `L*C`-wide tile for a 3-column GEMM nor 3-wide
//! products per slot use the vector units well, so it applies each entry's `3 x 16` block `W_l`
//! to the input row in registers ([`direct_conv`]) and writes no products.

use std::cell::RefCell;
use std::mem::MaybeUninit;
use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::gather::RowMap;
use super::gather_linear::{Activation, GatherLinear};
use super::gemm::{MatView, sgemm};
use super::tiles::{KeptBuffer, for_each_tile, new_tiled_output, with_kept_buffer, zeroed};
use super::{FLOATS_PER_TASK, batch_rows_width, f32_inputs, forward_tile_rows};

/// Coarse rows per GEMM tile of `P`.
const GEMM_ROWS: usize = 64;

/// Output rows per tile of [`direct_conv`]: a task's 3-wide rows each cost a whole spiral of
/// input rows, so tiles sized by their output (32K floats, about 11K rows) left a batch-8 output
/// conv in 5 tiles, 3 on one thread and 2 on the other.
const DIRECT_TILE_ROWS: usize = 512;

/// The largest products buffer a thread keeps between calls (floats: 64 MB); a larger one (a
/// long batch) is freed after its call.
const MAX_KEPT_PRODUCTS: usize = 16 << 20;

thread_local! {
    /// This thread's products buffer `P`, kept between calls: a fresh `[rows, slots * n]`
    /// buffer per call was zeroed (or page-faulted in) each time, about a thirtieth of a
    /// batch-8 decode.
    static PRODUCTS: KeptBuffer = const { RefCell::new(Vec::new()) };
}

/// Runs `f` on a `len`-float products buffer (this thread's kept one, see
/// [`with_kept_buffer`]).
fn with_products_buffer<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    with_kept_buffer(&PRODUCTS, MAX_KEPT_PRODUCTS, len, f)
}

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

    /// FLOPs per item of [`Self::apply_slot_first`] from `channels` input channels to `n`
    /// outputs, multiply-adds counted as two: the direct path's per-entry block products and
    /// weight scaling, or the products' GEMM on the input rows and their weighted gather.
    pub fn slot_first_flops(&self, channels: usize, n: usize) -> usize {
        let entries = self.composed_entries();
        match direct_applies(self.pre.is_some(), channels, n) {
            true => entries * channels * (2 * n + 1),
            false => 2 * self.input_rows() * channels * self.map.slots_out() * n + 2 * entries * n,
        }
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
        let op = self.slot_first_op(activation, false);
        x.contiguous()?
            .apply_op3_no_bwd(&weight.contiguous()?, &bias.contiguous()?, &op)
    }

    /// [`Self::apply_slot_first`] with the weight given as `regrouped` =
    /// [`Self::regrouped_weight`]`(W)` (`[C, slots * N]`): the same values, without regrouping
    /// `W` in every call (a frozen decoder does it once). For the products path only: a conv
    /// that takes the direct path ([`direct_conv`]: no pre-map, 16 channels to 3) is an error.
    pub fn apply_slot_first_regrouped(
        &self,
        x: &Tensor,
        regrouped: &Tensor,
        bias: &Tensor,
        activation: Activation,
    ) -> Result<Tensor> {
        let op = self.slot_first_op(activation, true);
        x.contiguous()?
            .apply_op3_no_bwd(&regrouped.contiguous()?, &bias.contiguous()?, &op)
    }

    /// `W_r` `[C, slots * N]` of a weight `W` `[N, slots * C]` (`W_r[c, l*N + o] = W[o, l*C + c]`),
    /// for [`Self::apply_slot_first_regrouped`].
    pub fn regrouped_weight(&self, weight: &Tensor) -> Result<Tensor> {
        let (n, width) = weight.dims2()?;
        let slots = self.map.slots_out();
        if slots == 0 || !width.is_multiple_of(slots) {
            candle_core::bail!(
                "slot-first gather-linear: weight {:?} does not split into {slots} slots",
                weight.dims()
            );
        }
        let channels = width / slots;
        let w = weight.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let w_r = regroup(&w, channels, n, slots);
        Tensor::from_vec(w_r, (channels, slots * n), weight.device())
    }

    fn slot_first_op(&self, activation: Activation, regrouped: bool) -> SlotFirstOp {
        let pre = self.pre.as_ref().map(|(pre, _)| pre.clone());
        let composed = self
            .composed
            .get_or_init(|| Arc::new(Composed::new(&self.map, pre.as_deref())))
            .clone();
        SlotFirstOp {
            map: self.map.clone(),
            pre,
            composed,
            activation,
            regrouped,
        }
    }
}

struct SlotFirstOp {
    map: Arc<RowMap>,
    pre: Option<Arc<RowMap>>,
    composed: Arc<Composed>,
    activation: Activation,
    /// The weight operand is `W_r` `[C, slots * N]` ([`GatherLinear::regrouped_weight`]), not `W`.
    regrouped: bool,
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
        let map = &*self.map;
        let rows_in = self.pre.as_ref().map_or(map.rows_in(), |pre| pre.rows_in());
        let slots = map.slots_out();
        let (n, width) = match self.regrouped {
            false => l2.shape().dims2()?,
            true => {
                let (c, slots_n) = l2.shape().dims2()?;
                (slots_n / slots.max(1), c * slots)
            }
        };
        let direct = direct_applies(self.pre.is_some(), channels, n);
        if self.regrouped && (direct || n * slots != l2.dims()[1]) {
            candle_core::bail!(
                "slot-first gather-linear: a regrouped weight {:?} needs the products path with {slots} slots",
                l2.dims()
            );
        }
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
        let bias_of = |r: usize| match per_row_bias {
            true => &bias[r * n..(r + 1) * n],
            false => bias,
        };
        let y = match direct {
            true => direct_conv::<3, 16>(
                &self.composed,
                map.rows_out(),
                x,
                rows_in,
                w,
                slots,
                batch,
                bias_of,
                self.activation,
            )?,
            false => with_products_buffer(batch * rows * slots * n, |products| {
                let made;
                let w_r = match self.regrouped {
                    true => w,
                    false => {
                        made = regroup(w, channels, n, slots);
                        made.as_slice()
                    }
                };
                coarse_products(products, x, batch * rows, channels, w_r, slots * n)?;
                Result::Ok(slot_gather(
                    &self.composed,
                    map.rows_out(),
                    rows_in,
                    slots,
                    products,
                    batch,
                    n,
                    bias_of,
                    self.activation,
                ))
            })?,
        };
        let shape: Shape = if l1.dims().len() == 2 {
            (map.rows_out(), n).into()
        } else {
            (batch, map.rows_out(), n).into()
        };
        Ok((CpuStorage::F32(y), shape))
    }
}

/// Whether a conv takes the direct path ([`direct_conv`]): no pre-map and the output conv's
/// 16 channels to 3 (the one shape the decoder has; others keep the products' path).
fn direct_applies(has_pre: bool, channels: usize, n: usize) -> bool {
    !has_pre && (channels, n) == (16, 3)
}

/// `W_r[c, l*n + o] = W[o, l*channels + c]` (`[channels, slots * n]`) of `W` `[n, slots * channels]`.
fn regroup(w: &[f32], channels: usize, n: usize, slots: usize) -> Vec<f32> {
    let width = slots * n;
    let mut w_r = vec![0f32; channels * width];
    for o in 0..n {
        for l in 0..slots {
            for c in 0..channels {
                w_r[c * width + l * n + o] = w[o * slots * channels + l * channels + c];
            }
        }
    }
    w_r
}

/// `P = x @ W_r`, `[rows, width = slots * n]`, into `p` (whatever it held), for `W_r`
/// ([`regroup`]) `[channels, width]`: row `r` holds `W_l x[r]` for every slot `l`.
fn coarse_products(
    p: &mut [f32],
    x: &[f32],
    rows: usize,
    channels: usize,
    w_r: &[f32],
    width: usize,
) -> Result<()> {
    // the GEMM overwrites P (beta 0), so a reused buffer's old values never reach it
    for_each_tile(
        &mut p[..rows * width],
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
                MatView::contiguous(w_r, channels, width),
            )
        },
    )
}

/// `y[b, r] = act(bias(r) + sum over the composed entries (c, l, w) of row r of w * P[b, c, l])`.
///
/// A task takes a tile of output rows in every item of the batch: each row's entries are read
/// once per group of items (a batch-8 level-0 decode read 2 MB of entries once per item before),
/// and every item's sums run in the same order whatever the batch, so a frame's output does not
/// depend on the frames decoded beside it.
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
) -> Vec<f32> {
    let width = slots * n;
    let len = batch * rows_out * n;
    let mut y = Vec::with_capacity(len);
    if len == 0 {
        return y;
    }
    let rows_per_tile = forward_tile_rows(FLOATS_PER_TASK / (n * batch), rows_out);
    let mut tiles: Vec<Vec<&mut [MaybeUninit<f32>]>> = (0..rows_out.div_ceil(rows_per_tile))
        .map(|_| Vec::with_capacity(batch))
        .collect();
    for item in y.spare_capacity_mut()[..len].chunks_mut(rows_out * n) {
        for (tile, rows) in tiles.iter_mut().zip(item.chunks_mut(rows_per_tile * n)) {
            tile.push(rows);
        }
    }
    tiles.into_par_iter().enumerate().for_each(|(t, parts)| {
        // each task zeroes its own rows (see `new_tiled_output`)
        let mut dsts: Vec<&mut [f32]> = parts.into_iter().map(zeroed).collect();
        pulp::Arch::new().dispatch(GatherTile {
            composed,
            item_len: coarse * width,
            width,
            n,
            products,
            first_row: t * rows_per_tile,
            dsts: &mut dsts,
            bias: &bias,
            activation,
        });
    });
    // SAFETY: the tiles cut every item's `rows_out * n` values, the items cover the first
    // `len`, and every task zeroed its parts before the gather wrote them
    unsafe { y.set_len(len) };
    y
}

/// `y[b, r] = act(bias(r) + sum over the composed entries (c, l, w) of row r of
/// w * W_l x[b, c])` straight from the input rows, for a conv of `N` outputs from `C` channels
/// without a pre-map (the output conv, 16 to 3): each entry's `N x C` block `W_l` is applied in
/// registers, where the slot-first path wrote and re-read an `slots * N`-wide product per input
/// row whose `N`-wide reads fill vectors poorly.
#[allow(clippy::too_many_arguments)]
fn direct_conv<'b, const N: usize, const C: usize>(
    composed: &Composed,
    rows_out: usize,
    x: &[f32],
    rows_in: usize,
    w: &[f32],
    slots: usize,
    batch: usize,
    bias: impl Fn(usize) -> &'b [f32] + Sync + Send,
    activation: Activation,
) -> Result<Vec<f32>> {
    let blocks = slot_blocks::<N, C>(w, slots);
    let rows_per_tile = forward_tile_rows(DIRECT_TILE_ROWS, batch * rows_out);
    new_tiled_output(
        batch * rows_out,
        N,
        rows_per_tile,
        || (),
        |_, tile, dst| {
            pulp::Arch::new().dispatch(DirectTile::<N, C, _> {
                composed,
                rows_out,
                item_len: rows_in * C,
                x,
                blocks: &blocks,
                first: tile.first,
                dst,
                bias: &bias,
                activation,
            });
            Ok(())
        },
    )
}

/// `W` (`[N, slots * C]`) as its per-slot blocks: `blocks[l][o][c] = W[o, l * C + c]`.
fn slot_blocks<const N: usize, const C: usize>(w: &[f32], slots: usize) -> Vec<[[f32; C]; N]> {
    (0..slots)
        .map(|l| {
            std::array::from_fn(|o| {
                std::array::from_fn(|c| w.get(o * slots * C + l * C + c).copied().unwrap_or(0.0))
            })
        })
        .collect()
}

/// How many vectors of `lanes` floats make `width`; 0 when they do not divide it.
fn whole_vectors(width: usize, lanes: usize) -> usize {
    match width.is_multiple_of(lanes) {
        true => width / lanes,
        false => 0,
    }
}

/// One tile of [`direct_conv`], compiled once per instruction set (`pulp` dispatch).
struct DirectTile<'a, 'b, const N: usize, const C: usize, B: Fn(usize) -> &'b [f32]> {
    composed: &'a Composed,
    rows_out: usize,
    item_len: usize,
    x: &'a [f32],
    blocks: &'a [[[f32; C]; N]],
    first: usize,
    dst: &'a mut [f32],
    bias: &'a B,
    activation: Activation,
}

impl<'b, const N: usize, const C: usize, B: Fn(usize) -> &'b [f32]> pulp::WithSimd
    for DirectTile<'_, 'b, N, C, B>
{
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, simd: S) {
        // LLVM does not vectorise the row loop over arrays of partial sums (it spilled them as
        // scalars), so it is written in the instruction set's vectors: C / lanes per input row
        match whole_vectors(C, S::F32_LANES) {
            1 => self.rows::<S, 1>(simd),
            2 => self.rows::<S, 2>(simd),
            4 => self.rows::<S, 4>(simd),
            _ => self.rows_scalar(),
        }
    }
}

impl<'a, 'b, const N: usize, const C: usize, B: Fn(usize) -> &'b [f32]>
    DirectTile<'a, 'b, N, C, B>
{
    /// Output row `j`'s item (its input rows) and its row in the map.
    #[inline(always)]
    fn locate(&self, j: usize) -> (&'a [f32], usize) {
        let global = self.first + j;
        let (b, r) = (global / self.rows_out, global % self.rows_out);
        (&self.x[b * self.item_len..(b + 1) * self.item_len], r)
    }

    /// Input row `c` of an item and the slot's block, if both exist.
    #[inline(always)]
    fn operands(&self, item: &'a [f32], c: u32, l: u32) -> Option<(&'a [f32], &'a [[f32; C]; N])> {
        let at = c as usize * C;
        Some((item.get(at..at + C)?, self.blocks.get(l as usize)?))
    }

    /// The tile with `V` vectors per input row (`C = V * lanes`).
    #[inline(always)]
    fn rows<S: pulp::Simd, const V: usize>(self, simd: S) {
        for j in 0..self.dst.len() / N {
            let (item, r) = self.locate(j);
            let mut acc = [[simd.splat_f32s(0.0); V]; N];
            for &(c, l, w) in self.composed.row(r) {
                let Some((row, block)) = self.operands(item, c, l) else {
                    continue;
                };
                let (xs, _) = S::as_simd_f32s(row);
                let weight = simd.splat_f32s(w);
                for v in 0..V {
                    let scaled = simd.mul_f32s(xs[v], weight);
                    for (a, wo) in acc.iter_mut().zip(block) {
                        let (ws, _) = S::as_simd_f32s(wo);
                        a[v] = simd.mul_add_f32s(ws[v], scaled, a[v]);
                    }
                }
            }
            let bias = (self.bias)(r);
            for (o, (a, b)) in acc.iter().zip(bias).enumerate() {
                let sum = a[1..].iter().fold(a[0], |s, &x| simd.add_f32s(s, x));
                self.dst[j * N + o] = b + simd.reduce_sum_f32s(sum);
            }
        }
        self.activation.apply_all(self.dst);
    }

    /// The tile in scalars, for lane counts that do not divide `C`.
    #[inline(always)]
    fn rows_scalar(self) {
        for j in 0..self.dst.len() / N {
            let (item, r) = self.locate(j);
            let mut acc = [0f32; N];
            for &(c, l, w) in self.composed.row(r) {
                let Some((row, block)) = self.operands(item, c, l) else {
                    continue;
                };
                for (a, wo) in acc.iter_mut().zip(block) {
                    *a += w * wo.iter().zip(row).map(|(p, q)| p * q).sum::<f32>();
                }
            }
            for ((o, a), b) in self.dst[j * N..].iter_mut().zip(acc).zip((self.bias)(r)) {
                *o = b + a;
            }
        }
        self.activation.apply_all(self.dst);
    }
}

/// `V` vectors of `data` from `at` on.
///
/// # Safety
/// `at + V * S::F32_LANES <= data.len()`.
#[inline(always)]
unsafe fn load_vectors<S: pulp::Simd, const V: usize>(data: &[f32], at: usize) -> [S::f32s; V] {
    // SAFETY: the caller keeps the `V` vectors inside `data`; `f32s` is plain old data made
    // of f32 lanes, and the reads are unaligned
    unsafe {
        let p = data.as_ptr().add(at).cast::<S::f32s>();
        std::array::from_fn(|v| p.add(v).read_unaligned())
    }
}

/// One tile of [`slot_gather`] (its rows `first_row..` in every item), compiled once per
/// instruction set (`pulp` dispatch) and written in its vectors: `n / lanes` per product slot.
struct GatherTile<'a, 'b, 'd, B: Fn(usize) -> &'b [f32]> {
    composed: &'a Composed,
    item_len: usize,
    width: usize,
    n: usize,
    products: &'a [f32],
    first_row: usize,
    dsts: &'a mut [&'d mut [f32]],
    bias: &'a B,
    activation: Activation,
}

impl<'b, B: Fn(usize) -> &'b [f32]> pulp::WithSimd for GatherTile<'_, 'b, '_, B> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(mut self, simd: S) {
        // items per group: eight vectors of sums in registers
        match whole_vectors(self.n, S::F32_LANES) {
            1 => self.groups::<S, 1, 8>(simd),
            2 => self.groups::<S, 2, 4>(simd),
            4 => self.groups::<S, 4, 2>(simd),
            _ => self.rows_any(),
        }
        for dst in self.dsts.iter_mut() {
            self.activation.apply_all(dst);
        }
    }
}

impl<'b, B: Fn(usize) -> &'b [f32]> GatherTile<'_, 'b, '_, B> {
    /// Every item, `G` at a time (the last few one by one).
    #[inline(always)]
    fn groups<S: pulp::Simd, const V: usize, const G: usize>(&mut self, simd: S) {
        let items = self.dsts.len();
        let whole = items / G * G;
        for first in (0..whole).step_by(G) {
            self.group::<S, V, G>(simd, first);
        }
        for item in whole..items {
            self.group::<S, V, 1>(simd, item);
        }
    }

    /// The tile's rows of items `first..first + G`: per row, `bias + sum of w * P[b, c, l]`
    /// in entry order, `V` vectors per item.
    #[inline(always)]
    fn group<S: pulp::Simd, const V: usize, const G: usize>(&mut self, simd: S, first: usize) {
        let n = self.n;
        let rows = self.dsts[first].len() / n;
        let group = first * self.item_len..(first + G) * self.item_len;
        let Some(items) = self.products.get(group) else {
            return;
        };
        for j in 0..rows {
            let r = self.first_row + j;
            let (bias, _) = S::as_simd_f32s((self.bias)(r));
            let mut acc = [[simd.splat_f32s(0.0); V]; G];
            for a in acc.iter_mut() {
                a.copy_from_slice(&bias[..V]);
            }
            for &(c, l, w) in self.composed.row(r) {
                let at = c as usize * self.width + l as usize * n;
                // one check per entry, not one per item and vector (they were most of the
                // loop's instructions): the slot lies inside an item, so inside every item
                if at + V * S::F32_LANES > self.item_len {
                    continue;
                }
                let weight = simd.splat_f32s(w);
                for (g, a) in acc.iter_mut().enumerate() {
                    // SAFETY: `g * item_len + at + V * lanes <= (g + 1) * item_len <=
                    // items.len()`, checked above and when `items` was taken
                    let src = unsafe { load_vectors::<S, V>(items, g * self.item_len + at) };
                    for v in 0..V {
                        a[v] = simd.mul_add_f32s(weight, src[v], a[v]);
                    }
                }
            }
            for (g, a) in acc.iter().enumerate() {
                let (out, _) = S::as_mut_simd_f32s(&mut self.dsts[first + g][j * n..(j + 1) * n]);
                out[..V].copy_from_slice(a);
            }
        }
    }

    /// Any width, in scalars, in the same order as [`Self::group`].
    #[inline(always)]
    fn rows_any(&mut self) {
        let n = self.n;
        for (b, dst) in self.dsts.iter_mut().enumerate() {
            let item = &self.products[b * self.item_len..(b + 1) * self.item_len];
            for (j, out) in dst.chunks_exact_mut(n).enumerate() {
                let r = self.first_row + j;
                out.copy_from_slice((self.bias)(r));
                for &(c, l, w) in self.composed.row(r) {
                    let at = c as usize * self.width + l as usize * n;
                    for (o, v) in out.iter_mut().zip(&item[at..at + n]) {
                        *o = w.mul_add(*v, *o);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::nn::spiral_conv::MeshHierarchy;
    use crate::nn::test_support::{max_abs_diff, max_abs_diff_slices, values};
    use candle_core::{Device, Tensor};

    use super::*;

    /// Each item of a batch is its own, to the bit: the second alone is the batch's second
    /// (the same sums in the same order whatever the frames beside it).
    fn assert_items_are_independent(conv: &GatherLinear, x: &Tensor, w: &Tensor, bias: &Tensor) {
        let one = conv
            .apply_slot_first(&x.narrow(0, 1, 1).unwrap(), w, bias, Activation::Elu)
            .unwrap();
        let all = conv.apply_slot_first(x, w, bias, Activation::Elu).unwrap();
        assert!(max_abs_diff(&one, &all.narrow(0, 1, 1).unwrap()) == 0.0);
    }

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
            assert_items_are_independent(up, &x, &w, &shared);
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
        // 16 -> 3 is the output conv's direct path, the others the products' path
        for (c, n) in [(5, 3), (4, 16), (6, 7), (16, 3)] {
            // 5 items: at 16 channels the gather sums four in one group and the fifth alone
            let x = Tensor::randn(0f32, 1.0, (5, rows, c), &dev).unwrap();
            let w = Tensor::randn(0f32, 0.3, (n, slots * c), &dev).unwrap();
            let shared = Tensor::randn(0f32, 1.0, n, &dev).unwrap();
            let per_row = Tensor::randn(0f32, 1.0, (rows, n), &dev).unwrap();
            for (bias, act) in [
                (&shared, Activation::None),
                (&shared, Activation::Elu),
                (&per_row, Activation::Elu),
            ] {
                let fused = conv.apply(&x, &w, bias, act).unwrap();
                let first = conv.apply_slot_first(&x, &w, bias, act).unwrap();
                assert_eq!(fused.dims(), first.dims());
                assert!(max_abs_diff(&fused, &first) <= 1e-4, "{c} -> {n}");
            }
            assert_items_are_independent(&conv, &x, &w, &shared);
        }
    }

    /// A random spiral conv's composed map (no pre-map), input rows and weights.
    fn random_plain_conv(
        c: usize,
        n: usize,
        batch: usize,
    ) -> (Composed, usize, usize, Vec<f32>, Vec<f32>) {
        let (h, _) = MeshHierarchy::grid(10, 9, &[9, 7]).unwrap();
        let level = h.level(0);
        let map =
            RowMap::spiral_gather(level.spirals(), level.vertex_count(), level.len()).unwrap();
        let (rows, slots) = (map.rows_in(), map.slots_out());
        let dev = Device::Cpu;
        let flat = |t: Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let x = flat(Tensor::randn(0f32, 1.0, (batch, rows, c), &dev).unwrap());
        let w = flat(Tensor::randn(0f32, 0.3, (n, slots * c), &dev).unwrap());
        (Composed::new(&map, None), rows, slots, x, w)
    }

    #[test]
    fn the_scalar_fallbacks_match_the_vector_kernels() {
        // what a CPU without the wide vector units runs (pulp's scalar "instruction set")
        let batch = 3;
        let bias = [0.5f32; 16];
        let (composed, rows, slots, x, w) = random_plain_conv(16, 3, batch);
        let blocks = slot_blocks::<3, 16>(&w, slots);
        let direct = |dst: &mut [f32], scalar: bool| {
            let tile = DirectTile::<3, 16, _> {
                composed: &composed,
                rows_out: rows,
                item_len: rows * 16,
                x: &x,
                blocks: &blocks,
                first: 0,
                dst,
                bias: &|_| &bias[..3],
                activation: Activation::Elu,
            };
            match scalar {
                true => pulp::Simd::vectorize(pulp::Scalar::new(), tile),
                false => pulp::Arch::new().dispatch(tile),
            }
        };
        let (mut vector, mut scalar) = (vec![0f32; batch * rows * 3], vec![0f32; batch * rows * 3]);
        direct(&mut vector, false);
        direct(&mut scalar, true);
        let worst = max_abs_diff_slices(&vector, &scalar);
        assert!(worst < 1e-4, "direct: {worst}");

        // the products' gather, 16 wide: groups of items in vectors, or one row at a time
        let (composed, rows, slots, products, _) = random_plain_conv(slots_width(16), 1, batch);
        let gather = |scalar: bool| {
            let mut y = vec![0f32; batch * rows * 16];
            let mut dsts: Vec<&mut [f32]> = y.chunks_mut(rows * 16).collect();
            let tile = GatherTile {
                composed: &composed,
                item_len: rows * slots * 16,
                width: slots * 16,
                n: 16,
                products: &products,
                first_row: 0,
                dsts: &mut dsts,
                bias: &|_| &bias[..],
                activation: Activation::Elu,
            };
            match scalar {
                true => pulp::Simd::vectorize(pulp::Scalar::new(), tile),
                false => pulp::Arch::new().dispatch(tile),
            }
            y
        };
        // the same order of sums on both paths: equal to the bit
        assert_eq!(gather(false), gather(true));
    }

    /// Channels of `random_plain_conv`'s rows that make them products of `n`-wide slots.
    fn slots_width(n: usize) -> usize {
        let (h, _) = MeshHierarchy::grid(10, 9, &[9, 7]).unwrap();
        h.level(0).len() * n
    }

    /// A small grid's level-0 up-sampling conv with random input (2 items, 4 channels), weights
    /// (to 8 outputs) and bias.
    fn small_up_conv() -> (MeshHierarchy, Tensor, Tensor, Tensor) {
        let (h, _) = MeshHierarchy::grid(14, 12, &[9, 9]).unwrap();
        let up = h.up_spiral(0);
        let dev = Device::Cpu;
        let (coarse, slots) = (up.input_rows(), up.map().slots_out());
        let x = Tensor::randn(0f32, 1.0, (2, coarse, 4), &dev).unwrap();
        let w = Tensor::randn(0f32, 0.3, (8, slots * 4), &dev).unwrap();
        let bias = Tensor::randn(0f32, 1.0, 8, &dev).unwrap();
        (h, x, w, bias)
    }

    #[test]
    fn a_reused_products_buffer_never_leaks_into_the_result() {
        let (h, x, w, bias) = small_up_conv();
        let up = h.up_spiral(0);
        let clean = up.apply_slot_first(&x, &w, &bias, Activation::Elu).unwrap();
        // this thread's kept buffer, poisoned: the GEMM must overwrite every value it reads
        PRODUCTS.with(|kept| kept.borrow_mut().fill(f32::NAN));
        assert!(PRODUCTS.with(|kept| !kept.borrow().is_empty()));
        let again = up.apply_slot_first(&x, &w, &bias, Activation::Elu).unwrap();
        // exact equality: a NaN that leaked would fail it (a max of differences may skip NaN)
        assert_eq!(values(&clean), values(&again));
    }

    #[test]
    fn a_reused_tile_scratch_never_leaks_into_the_result() {
        let (h, x, w, bias) = small_up_conv();
        let (up, dev) = (h.up_spiral(0), Device::Cpu);
        let (q, k) = (
            Tensor::randn(0f32, 1.0, (150, 8), &dev).unwrap(),
            Tensor::randn(0f32, 1.0, (37, 8), &dev).unwrap(),
        );
        let conv = || up.apply(&x, &w, &bias, Activation::Elu).unwrap();
        let attend = || crate::nn::ops::cross_attention(&q, &k).unwrap();
        let (clean_conv, clean_attention) = (conv(), attend());
        // the gathered tiles and the attention's score blocks must overwrite all they read
        super::super::tiles::poison_tile_scratch();
        assert_eq!(values(&clean_conv), values(&conv()));
        super::super::tiles::poison_tile_scratch();
        assert_eq!(values(&clean_attention), values(&attend()));
    }

    #[test]
    fn weights_prepared_once_give_the_same_bits_and_misfits_are_errors() {
        let (h, x, w, bias) = small_up_conv();
        let up = h.up_spiral(0);
        // slot first: W regrouped once, against W regrouped in the call
        let regrouped = up.regrouped_weight(&w).unwrap();
        assert_eq!(regrouped.dims(), [4, up.map().slots_out() * 8]);
        let per_call = up.apply_slot_first(&x, &w, &bias, Activation::Elu).unwrap();
        let once = up
            .apply_slot_first_regrouped(&x, &regrouped, &bias, Activation::Elu)
            .unwrap();
        assert_eq!(values(&per_call), values(&once));
        // gather first: W^T made once, against W transposed in the call
        let w_t = super::super::transposed_weight(&w).unwrap();
        assert_eq!(w_t.dims(), [w.dim(1).unwrap(), 8]);
        let per_call = up.apply(&x, &w, &bias, Activation::None).unwrap();
        let once = up
            .apply_transposed(&x, &w_t, &bias, Activation::None)
            .unwrap();
        assert_eq!(values(&per_call), values(&once));
        // a weight as stored where the regrouped one belongs (or one of the wrong channels)
        assert!(
            up.apply_slot_first_regrouped(&x, &w, &bias, Activation::Elu)
                .is_err()
        );
        let narrow = x.narrow(2, 0, 3).unwrap();
        assert!(
            up.apply_slot_first_regrouped(&narrow, &regrouped, &bias, Activation::Elu)
                .is_err()
        );
        // the direct path (16 channels to 3, no pre-map) takes no regrouped weight
        let level = h.level(0);
        let map =
            RowMap::spiral_gather(level.spirals(), level.vertex_count(), level.len()).unwrap();
        let spiral = GatherLinear::new(map).unwrap();
        let dev = Device::Cpu;
        let (rows, slots) = (level.vertex_count(), level.len());
        let x16 = Tensor::randn(0f32, 1.0, (1, rows, 16), &dev).unwrap();
        let w3 = Tensor::randn(0f32, 1.0, (3, slots * 16), &dev).unwrap();
        let b3 = Tensor::zeros(3, candle_core::DType::F32, &dev).unwrap();
        let direct_r = spiral.regrouped_weight(&w3).unwrap();
        assert!(
            spiral
                .apply_slot_first_regrouped(&x16, &direct_r, &b3, Activation::None)
                .is_err()
        );
        let ragged = w3.narrow(1, 0, slots * 16 - 3).unwrap();
        assert!(spiral.regrouped_weight(&ragged).is_err());
    }

    #[test]
    fn products_buffers_are_line_aligned_and_nest() {
        with_products_buffer(1000, |outer| {
            assert_eq!(outer.len(), 1000);
            assert_eq!(outer.as_ptr().align_offset(64), 0);
            outer.fill(1.0);
            // the kept buffer is in use: a nested call gets its own
            with_products_buffer(77, |inner| {
                assert_eq!((inner.len(), inner.as_ptr().align_offset(64)), (77, 0));
                inner.fill(2.0);
            });
            assert!(outer.iter().all(|&v| v == 1.0));
        });
        // a buffer over the kept size is let go after its call
        with_products_buffer(MAX_KEPT_PRODUCTS + 1, |big| big[0] = 0.0);
        assert!(PRODUCTS.with(|kept| kept.borrow().capacity() <= MAX_KEPT_PRODUCTS));
    }
}
