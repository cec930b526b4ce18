//! [`GatherLinear`]: a [`RowMap`] gather fused with the linear layer, bias and activation that
//! follow it (`y = act(M(x) @ W^T + bias)`, the SpiralConv).
//!
//! Rows are gathered tile by tile into a cache-sized
//! buffer and multiplied there with [`sgemm`], so the
//! `[B, V, L*C]` neighbourhood tensor is never materialised. Its backward is fused the same
//! way: `dx = M'(dy) @ W_r` (`M'` the row-adjoint map, `W_r` the weight regrouped per slot)
//! and `dW = sum over tiles of M(x)_tile^T dy_tile` (fixed tile groups, summed in order, so
//! the result is deterministic).

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::gather::{Gather, RowMap, RowMapError};
use super::gemm::{MatView, sgemm};
use super::tiles::{grouped_sum, new_tiled_output, with_tile_scratch};
use super::{
    FLOATS_PER_TASK, batch_rows_width, f32_inputs, f32_slice, forward_tile_rows, rows_side_by_side,
    transposed,
};

/// Target size (f32 values) of one gathered tile: a few hundred KiB, inside L2.
const TILE_FLOATS: usize = 48 * 1024;

/// Rows per gathered tile for a row width (at least 8, at most all rows).
fn tile_rows(width: usize, total_rows: usize) -> usize {
    (TILE_FLOATS / width.max(1)).clamp(8, total_rows.max(8))
}

/// `y[B*rows_out, n] = M(x) @ k` for `x` `[B, rows_in, slots_in * channels]`, tile-parallel.
fn gather_matmul(
    map: &RowMap,
    x: &[f32],
    batch: usize,
    channels: usize,
    k: MatView,
) -> Result<Vec<f32>> {
    gather_matmul_with(map, x, batch, channels, k, |_, _| ())
}

/// [`gather_matmul`] with `epilogue(first_global_row, tile)` run on each finished output tile.
fn gather_matmul_with(
    map: &RowMap,
    x: &[f32],
    batch: usize,
    channels: usize,
    k: MatView,
    epilogue: impl Fn(usize, &mut [f32]) + Sync + Send,
) -> Result<Vec<f32>> {
    let n = k.cols;
    let width = map.slots_out() * channels;
    let total = batch * map.rows_out();
    if total < FEW_ROWS && n >= 2 * MIN_BLOCK_COLUMNS {
        return gather_matmul_by_columns(map, x, batch, channels, k, epilogue);
    }
    let rows_per_tile = forward_tile_rows(tile_rows(width, total), total);
    new_tiled_output(
        total,
        n,
        rows_per_tile,
        || (),
        |_, tile, dst| {
            // the gather writes every value of the tile before the product reads it
            with_tile_scratch(tile.rows * width, |buf| {
                map.gather_rows(x, channels, tile.first, tile.rows, buf);
                sgemm(dst, n, false, MatView::contiguous(buf, tile.rows, width), k)?;
                epilogue(tile.first, dst);
                Ok(())
            })
        },
    )
}

/// Output rows below which [`gather_matmul_with`] splits the product by output columns (a
/// coarse level at batch 1: 27 or 105 rows). Split by rows, every thread's GEMM packed the
/// whole right-hand side (level 4's `W^T` is 0.9 MB) for a dozen rows.
const FEW_ROWS: usize = 128;

/// The narrowest column block of [`gather_matmul_by_columns`].
const MIN_BLOCK_COLUMNS: usize = 16;

/// Column blocks of [`gather_matmul_by_columns`], whatever the thread count: a block's values
/// depend on its width (the GEMM's blocking), so a thread count of its own would make a frame's
/// values depend on the pool that decodes it.
const COLUMN_BLOCKS: usize = 2;

/// [`gather_matmul_with`] for few rows: the rows gathered once, the product in
/// [`COLUMN_BLOCKS`] blocks of output columns run in parallel (each packs its share of `k`),
/// the epilogue over the whole result.
fn gather_matmul_by_columns(
    map: &RowMap,
    x: &[f32],
    batch: usize,
    channels: usize,
    k: MatView,
    epilogue: impl Fn(usize, &mut [f32]) + Sync + Send,
) -> Result<Vec<f32>> {
    let n = k.cols;
    let width = map.slots_out() * channels;
    let total = batch * map.rows_out();
    let block = n
        .div_ceil(COLUMN_BLOCKS)
        .next_multiple_of(MIN_BLOCK_COLUMNS);
    // the gather writes every value of the scratch before the products read it
    let blocks: Vec<Vec<f32>> = with_tile_scratch(total * width, |gathered| {
        map.gather_rows(x, channels, 0, total, gathered);
        let lhs = MatView::contiguous(gathered, total, width);
        (0..n.div_ceil(block))
            .into_par_iter()
            .map(|b| {
                let (j0, nb) = (b * block, block.min(n - b * block));
                let rhs = MatView {
                    data: &k.data[j0 * k.cs..],
                    rows: k.rows,
                    cols: nb,
                    rs: k.rs,
                    cs: k.cs,
                };
                let mut dst = vec![0f32; total * nb];
                sgemm(&mut dst, nb, false, lhs, rhs)?;
                Ok(dst)
            })
            .collect::<Result<_>>()
    })?;
    let mut y = rows_side_by_side(&blocks, total);
    epilogue(0, &mut y);
    Ok(y)
}

/// `sum over rows r of M(x)[r]^T g[r]`: `[slots_out * channels, n]`, for `g` `[B*rows_out, n]`.
fn gather_outer(
    map: &RowMap,
    x: &[f32],
    batch: usize,
    channels: usize,
    g: &[f32],
    n: usize,
) -> Result<Vec<f32>> {
    let width = map.slots_out() * channels;
    let total = batch * map.rows_out();
    let rows_per_tile = tile_rows(width, total);
    grouped_sum(
        total,
        rows_per_tile,
        &mut [],
        0,
        width * n,
        || vec![0f32; rows_per_tile * width],
        |acc, buf, tile, _| {
            let (first, rows) = (tile.first, tile.rows);
            map.gather_rows(x, channels, first, rows, &mut buf[..rows * width]);
            let lhs = MatView::transposed(&buf[..rows * width], rows, width);
            let rhs = MatView::contiguous(&g[first * n..(first + rows) * n], rows, n);
            sgemm(acc, n, true, lhs, rhs)
        },
    )
}

/// The activation applied in [`GatherLinear`]'s epilogue.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Activation {
    None,
    /// ELU with alpha 1.
    Elu,
}

impl Activation {
    /// The activation of every value, in place: one loop per activation, so that it
    /// vectorises (a per-value `match` inside a row loop left the ELU's `exp` scalar).
    #[inline(always)]
    pub(super) fn apply_all(self, values: &mut [f32]) {
        match self {
            Activation::None => {}
            Activation::Elu => values
                .iter_mut()
                .for_each(|v| *v = super::fast_math::elu(*v)),
        }
    }
}

/// A gather fused with a linear layer, bias and activation:
/// `y = act(M(x) @ W^T + bias)`, `W` `[N, slots_out * C]`, `bias` `[N]` or per output row
/// `[rows_out, N]` (broadcast over the batch). Forward and backward are tile-fused.
#[derive(Debug, Clone)]
pub struct GatherLinear {
    pub(super) map: Arc<RowMap>,
    adjoint: Arc<RowMap>,
    /// An optional one-slot map applied to the input first (e.g. up-sampling), with its transpose.
    pub(super) pre: Option<(Arc<RowMap>, Arc<RowMap>)>,
    /// The map composed with the pre-map, built on the first slot-first application.
    pub(super) composed: std::sync::OnceLock<Arc<super::slot_first::Composed>>,
}

/// One application of a [`GatherLinear`] (its activation) as a candle op.
#[derive(Debug, Clone)]
struct GatherLinearOp {
    map: Arc<RowMap>,
    adjoint: Arc<RowMap>,
    pre: Option<(Arc<RowMap>, Arc<RowMap>)>,
    activation: Activation,
    /// The weight operand is `W^T` (`[slots_out * C, N]`, made once by [`transposed_weight`]),
    /// not `W`: inference only, no backward.
    weight_transposed: bool,
}

/// `W^T` (`[slots_out * C, N]`, contiguous) of a gather-linear weight `W` `[N, slots_out * C]`,
/// for [`GatherLinear::apply_transposed`]: made once per frozen model, not once per call.
pub fn transposed_weight(weight: &Tensor) -> Result<Tensor> {
    let (n, width) = weight.dims2()?;
    let w = weight.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
    Tensor::from_vec(transposed(&w, n, width), (width, n), weight.device())
}

impl GatherLinearOp {
    /// The input as the gather sees it: `pre(x)` when there is a pre-map.
    fn pre_input(&self, x: &Tensor) -> Result<Tensor> {
        match &self.pre {
            Some((pre, pre_t)) => x.apply_op1_no_bwd(&Gather {
                map: pre.clone(),
                adjoint: pre_t.clone(),
            }),
            None => Ok(x.clone()),
        }
    }
}

impl GatherLinear {
    /// `map` must have one input slot (a gather of whole rows, like the spiral gather).
    pub fn new(map: RowMap) -> std::result::Result<Self, RowMapError> {
        let adjoint = map.adjoint_rows().ok_or(RowMapError::Length {
            len: map.slots_in(),
            rows: map.rows_in(),
            per_row: 1,
        })?;
        Ok(Self {
            map: Arc::new(map),
            adjoint: Arc::new(adjoint),
            pre: None,
            composed: std::sync::OnceLock::new(),
        })
    }

    /// The same gather applied to `pre(x)` (a one-slot map, e.g. up-sampling, whose output
    /// rows are this map's input rows); `pre(x)` exists only inside the op, never in the graph.
    pub fn with_pre(mut self, pre: RowMap) -> std::result::Result<Self, RowMapError> {
        if pre.slots_in() != 1 || pre.slots_out() != 1 || pre.rows_out() != self.map.rows_in() {
            return Err(RowMapError::Length {
                len: pre.rows_out(),
                rows: self.map.rows_in(),
                per_row: 1,
            });
        }
        let pre_t = Arc::new(pre.transpose());
        self.pre = Some((Arc::new(pre), pre_t));
        self.composed = std::sync::OnceLock::new();
        Ok(self)
    }

    pub fn map(&self) -> &RowMap {
        &self.map
    }

    /// Rows the input must have (the pre-map's input rows when there is one).
    pub fn input_rows(&self) -> usize {
        self.pre
            .as_ref()
            .map_or(self.map.rows_in(), |(p, _)| p.rows_in())
    }

    /// `x` `[B, rows_in, C]`, `weight` `[N, slots_out * C]`, `bias` `[N]` or `[rows_out, N]`
    /// -> `[B, rows_out, N]`.
    pub fn apply(
        &self,
        x: &Tensor,
        weight: &Tensor,
        bias: &Tensor,
        activation: Activation,
    ) -> Result<Tensor> {
        x.contiguous()?.apply_op3(
            &weight.contiguous()?,
            &bias.contiguous()?,
            self.op(activation, false),
        )
    }

    /// [`Self::apply`] with the weight given as `weight_t` = [`transposed_weight`]`(W)`
    /// (`[slots_out * C, N]`): the same values, without transposing `W` in every call (a
    /// frozen decoder makes it once); no gradient flows through the result.
    pub fn apply_transposed(
        &self,
        x: &Tensor,
        weight_t: &Tensor,
        bias: &Tensor,
        activation: Activation,
    ) -> Result<Tensor> {
        x.contiguous()?.apply_op3_no_bwd(
            &weight_t.contiguous()?,
            &bias.contiguous()?,
            &self.op(activation, true),
        )
    }

    fn op(&self, activation: Activation, weight_transposed: bool) -> GatherLinearOp {
        GatherLinearOp {
            map: self.map.clone(),
            adjoint: self.adjoint.clone(),
            pre: self.pre.clone(),
            activation,
            weight_transposed,
        }
    }
}

impl CustomOp3 for GatherLinearOp {
    fn name(&self) -> &'static str {
        "fc4dfs-gather-linear"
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
        let (batch, mut rows, channels) = batch_rows_width(self.name(), l1)?;
        let (n, width) = match self.weight_transposed {
            false => l2.shape().dims2()?,
            true => {
                let (width, n) = l2.shape().dims2()?;
                (n, width)
            }
        };
        let map = &self.map;
        let pre_x;
        let x = match &self.pre {
            Some((pre, _)) if rows == pre.rows_in() => {
                pre_x = pre.apply_slice(x, batch, channels);
                rows = pre.rows_out();
                pre_x.as_slice()
            }
            Some(_) => candle_core::bail!(
                "gather-linear: input {:?} does not fit the pre-map",
                l1.dims()
            ),
            None => x,
        };
        let per_row_bias = bias.len() == map.rows_out() * n && l3.dims().len() == 2;
        if rows != map.rows_in()
            || width != map.slots_out() * channels
            || !(per_row_bias || bias.len() == n)
        {
            candle_core::bail!(
                "gather-linear: x {:?}, weight {:?}, bias {:?} do not fit a map of {} rows, {} slots",
                l1.dims(),
                l2.dims(),
                l3.dims(),
                map.rows_in(),
                map.slots_out()
            );
        }
        let activation = self.activation;
        let epilogue = |first: usize, dst: &mut [f32]| {
            for (j, row) in dst.chunks_exact_mut(n).enumerate() {
                let r = (first + j) % map.rows_out();
                let b = if per_row_bias {
                    &bias[r * n..(r + 1) * n]
                } else {
                    bias
                };
                for (v, bv) in row.iter_mut().zip(b) {
                    *v += bv;
                }
            }
            activation.apply_all(dst);
        };
        // W^T made contiguous (here, or once by the caller): packed straight from `w`, every
        // tile's GEMM copied its strided columns one float at a time (4% of a batch-8 decode)
        let made;
        let w_t = match self.weight_transposed {
            true => w,
            false => {
                made = transposed(w, n, width);
                made.as_slice()
            }
        };
        let y = gather_matmul_with(
            map,
            x,
            batch,
            channels,
            MatView::contiguous(w_t, width, n),
            epilogue,
        )?;
        let shape: Shape = if l1.dims().len() == 2 {
            (map.rows_out(), n).into()
        } else {
            (batch, map.rows_out(), n).into()
        };
        Ok((CpuStorage::F32(y), shape))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        y: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        if self.weight_transposed {
            candle_core::bail!("gather-linear: a transposed-weight (inference) op has no backward");
        }
        let (n, width) = w.dims2()?;
        let slots = self.map.slots_out();
        let c = width / slots;
        let grad = grad.contiguous()?;
        let grad_pre = match self.activation {
            Activation::None => grad,
            Activation::Elu => grad.apply_op2_no_bwd(&y.contiguous()?, &EluBackward)?,
        };
        // W_r[k*N + o, c] = W[o, k*C + c]
        let regrouped = w
            .reshape((n, slots, c))?
            .permute((1, 0, 2))?
            .contiguous()?
            .reshape((slots * n, c))?;
        let dx = grad_pre.apply_op2_no_bwd(
            &regrouped,
            &GatherProductKernel::new(&self.adjoint, GatherProduct::Matmul),
        )?;
        let dx = match &self.pre {
            Some((pre, pre_t)) => dx.apply_op1_no_bwd(&Gather {
                map: pre_t.clone(),
                adjoint: pre.clone(),
            })?,
            None => dx,
        };
        let dw_t = self.pre_input(x)?.apply_op2_no_bwd(
            &grad_pre,
            &GatherProductKernel::new(&self.map, GatherProduct::Outer),
        )?;
        let db = grad_pre.apply_op1_no_bwd(&BiasGrad {
            rows: self.map.rows_out(),
            per_row: bias.dims().len() == 2,
        })?;
        Ok((Some(dx), Some(dw_t.t()?.contiguous()?), Some(db)))
    }
}

/// The bias gradient: `[B, rows, N]` summed over the batch (`[rows, N]`, per-row bias) or
/// over batch and rows (`[N]`); deterministic.
struct BiasGrad {
    rows: usize,
    per_row: bool,
}

impl CustomOp1 for BiasGrad {
    fn name(&self) -> &'static str {
        "fc4dfs-bias-grad"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = f32_slice(self.name(), storage, layout)?;
        let n = layout.dims().last().copied().unwrap_or(0);
        if n == 0 || self.rows == 0 || g.len() % (self.rows * n) != 0 {
            candle_core::bail!(
                "bias-grad: {:?} does not fit {} rows",
                layout.dims(),
                self.rows
            );
        }
        let batch = g.len() / (self.rows * n);
        let item = self.rows * n;
        let rows_per_task = (FLOATS_PER_TASK / n).max(1);
        let mut per_row = vec![0f32; item];
        per_row
            .par_chunks_mut(rows_per_task * n)
            .enumerate()
            .for_each(|(t, out)| {
                let lo = t * rows_per_task * n;
                for b in 0..batch {
                    let src = &g[b * item + lo..b * item + lo + out.len()];
                    out.iter_mut().zip(src).for_each(|(o, v)| *o += v);
                }
            });
        if self.per_row {
            return Ok((CpuStorage::F32(per_row), (self.rows, n).into()));
        }
        let mut total = vec![0f32; n];
        for row in per_row.chunks_exact(n) {
            total.iter_mut().zip(row).for_each(|(t, v)| *t += v);
        }
        Ok((CpuStorage::F32(total), n.into()))
    }
}

/// `(grad, y)` -> `grad * elu'(pre)`, with `elu'(pre) = 1` where `y > 0`, else `y + 1`.
struct EluBackward;

impl CustomOp2 for EluBackward {
    fn name(&self) -> &'static str {
        "fc4dfs-elu-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let [g, y] = f32_inputs(self.name(), [(s1, l1), (s2, l2)])?;
        if g.len() != y.len() {
            candle_core::bail!("elu-backward: {:?} vs {:?}", l1.dims(), l2.dims());
        }
        let mut out = g.to_vec();
        out.par_chunks_mut(FLOATS_PER_TASK)
            .zip(y.par_chunks(FLOATS_PER_TASK))
            .for_each(|(o, y)| {
                for (o, &y) in o.iter_mut().zip(y) {
                    if y <= 0.0 {
                        *o *= y + 1.0;
                    }
                }
            });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// The two products of a gather with a dense matrix that [`GatherLinearOp`]'s backward runs
/// (neither has a backward of its own).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum GatherProduct {
    /// `(x, k)` -> `M(x) @ k`, `k` `[slots_out * C, N]` contiguous.
    Matmul,
    /// `(x, g)` -> `sum_r M(x)[r]^T g[r]`: `[slots_out * C, N]`, `g` `[B, rows_out, N]`.
    Outer,
}

/// A [`GatherProduct`] over one map, as a candle op.
struct GatherProductKernel {
    map: Arc<RowMap>,
    product: GatherProduct,
}

impl GatherProductKernel {
    fn new(map: &Arc<RowMap>, product: GatherProduct) -> Self {
        Self {
            map: map.clone(),
            product,
        }
    }
}

impl CustomOp2 for GatherProductKernel {
    fn name(&self) -> &'static str {
        match self.product {
            GatherProduct::Matmul => "fc4dfs-gather-matmul",
            GatherProduct::Outer => "fc4dfs-gather-outer",
        }
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let [x, other] = f32_inputs(self.name(), [(s1, l1), (s2, l2)])?;
        let (batch, rows, width_in) = batch_rows_width(self.name(), l1)?;
        let map = &self.map;
        let channels = width_in / map.slots_in().max(1);
        let x_fits = rows == map.rows_in() && width_in % map.slots_in() == 0;
        let (other_fits, n) = match self.product {
            GatherProduct::Matmul => {
                let (kr, n) = l2.shape().dims2()?;
                (kr == map.slots_out() * channels, n)
            }
            GatherProduct::Outer => {
                let (gb, g_rows, n) = batch_rows_width(self.name(), l2)?;
                (gb == batch && g_rows == map.rows_out(), n)
            }
        };
        if !x_fits || !other_fits {
            candle_core::bail!(
                "{}: x {:?} and {:?} do not fit the map",
                self.name(),
                l1.dims(),
                l2.dims()
            );
        }
        let width = map.slots_out() * channels;
        let (data, shape): (Vec<f32>, Shape) = match self.product {
            GatherProduct::Matmul => {
                let k = MatView::contiguous(other, width, n);
                let y = gather_matmul(map, x, batch, channels, k)?;
                let shape = if l1.dims().len() == 2 {
                    (map.rows_out(), n).into()
                } else {
                    (batch, map.rows_out(), n).into()
                };
                (y, shape)
            }
            GatherProduct::Outer => (
                gather_outer(map, x, batch, channels, other, n)?,
                (width, n).into(),
            ),
        };
        Ok((CpuStorage::F32(data), shape))
    }
}
