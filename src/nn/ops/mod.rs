//! Fused, parallel CPU custom ops for the mesh networks: the kernels under SpiralConv, the up- and
//! down-sampling and MIADNet's attention.
//!
//! - [`gather`]: [`RowMap`], a sparse linear map between channels-last row blocks (spiral
//!   gathers, barycentric up-sampling, kept-vertex selection), and [`Gather`], the map as a
//!   differentiable op with a race-free, deterministic backward (its precomputed transpose).
//! - [`gather_linear`]: [`GatherLinear`], a gather fused with the linear layer, bias and
//!   activation that follow it (the SpiralConv), forward and backward tile-fused.
//! - [`slot_first`]: the up-sampling spiral conv for inference with the weights applied to the
//!   coarse rows first (fewer FLOPs, no backward).
//! - [`attention`]: [`cross_attention`], fused per block of query rows.
//! - [`dense`]: [`dense_matmul`], plain products in row tiles, and [`matmul`] / [`linear`],
//!   which take it where nothing is differentiated (candle's matmul reads `/proc/cpuinfo` in
//!   every call).
//! - [`gemm`]: the single-threaded strided `sgemm` (candle's own `gemm` kernel) both use.
//! - `tiles`: the drivers the fused kernels share (a parallel pass over output tiles, of a given
//!   buffer or of a new one each tile zeroes itself, and a
//!   deterministic grouped sum over tiles): `GatherLinear` and `cross_attention` are one kernel
//!   family whose variants are the closures they pass.
//! - [`wide`]: [`wide_matmul`], sums of few-row, many-column products (the linear prior's
//!   directions, the MLP's output layer) split by column blocks across the threads.
//! - [`panels`]: [`Panels`], a frozen matrix stored by column panels, and [`panel_matmul`], the
//!   few-row products that stream it (a frozen model's prior directions and MLP output layer).
//! - [`softmax`]: [`softmax_last_dim`] with a backward pass, and the row softmax the attention
//!   uses.
//! - [`fast_math`]: the branch-free `exp` and ELU of the activations and the softmax, which
//!   their loops vectorise.
//!
//! The helpers shared by the ops (storage access, task sizes, a transpose) live here.

use candle_core::{CpuStorage, Layout, Result, Storage, Tensor};

pub mod attention;
pub mod dense;
pub mod fast_math;
pub mod gather;
pub mod gather_linear;
pub mod gemm;
pub mod panels;
pub mod slot_first;
pub mod softmax;
mod tiles;
pub mod wide;

pub use attention::{cross_attention, cross_attention_joined};
pub use dense::{dense_linear, dense_matmul, linear, matmul};
pub use gather::{Gather, MapEntry, RowMap, RowMapError};
pub use gather_linear::{Activation, GatherLinear, transposed_weight};
pub use panels::{Panels, Precision, panel_matmul};
pub use softmax::softmax_last_dim;
pub use wide::{Term, wide_matmul};

/// Target number of f32 values written per rayon task (keeps tasks a few tens of µs).
const FLOATS_PER_TASK: usize = 32 * 1024;

/// Number of independent partial sums of a weight gradient (fixed, for determinism).
const GRAD_GROUPS: usize = 16;

/// The thread count forward tiles are balanced for, whatever the pool's. A tile's rows are its
/// GEMM's shape, and the shape sets the GEMM's blocking and so its values' rounding: tiles that
/// followed the pool made a frame's values depend on the thread count (in the last bits), so on
/// the machine and, where decodes share the cores, on the load.
const TILE_BALANCE_THREADS: usize = 2;

/// Rows per tile of a forward pass over `total` rows: about `preferred`, in a number of tiles
/// that is a multiple of [`TILE_BALANCE_THREADS`] and of near-equal sizes (at least 8 rows), so
/// that a level of a few dozen rows (a coarse level at batch 1) still runs on two threads and
/// they finish together. The same tiles on any pool: a frame's values do not depend on the
/// thread count. The gradients' grouped sums keep fixed tiles of their own.
fn forward_tile_rows(preferred: usize, total: usize) -> usize {
    balanced_tile_rows(preferred, total, TILE_BALANCE_THREADS)
}

/// [`forward_tile_rows`] for `threads` threads. Tiles of `preferred` rows left the threads
/// uneven where the rows were a few tiles' worth: level 2's attention at batch 1 (420 query
/// rows in blocks of 128) ran 256 rows on one thread and 164 on the other.
fn balanced_tile_rows(preferred: usize, total: usize, threads: usize) -> usize {
    let threads = threads.max(1);
    let tiles = total.div_ceil(preferred.max(1)).next_multiple_of(threads);
    total.div_ceil(tiles.max(1)).max(8)
}

/// The `[rows, sum of widths]` matrix whose rows are the column blocks' rows side by side, in
/// order (each block `[rows, width_b]`, row-major), appended row by row with no zeroed buffer.
fn rows_side_by_side(blocks: &[Vec<f32>], rows: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(blocks.iter().map(Vec::len).sum());
    for r in 0..rows {
        for block in blocks {
            let width = block.len() / rows;
            out.extend_from_slice(&block[r * width..(r + 1) * width]);
        }
    }
    out
}

/// Contiguous f32 data of a CPU storage, or an error naming the op.
fn f32_slice<'a>(op: &str, storage: &'a CpuStorage, layout: &Layout) -> Result<&'a [f32]> {
    match (storage, layout.contiguous_offsets()) {
        (CpuStorage::F32(data), Some((a, b))) => Ok(&data[a..b]),
        (CpuStorage::F32(_), None) => candle_core::bail!("{op}: input must be contiguous"),
        _ => candle_core::bail!("{op}: only f32 is supported"),
    }
}

/// The f32 data of a contiguous CPU tensor's storage (see [`f32_slice`]), or an error naming
/// the op.
fn storage_f32<'a>(op: &str, storage: &'a Storage, layout: &Layout) -> Result<&'a [f32]> {
    match storage {
        Storage::Cpu(cpu) => f32_slice(op, cpu, layout),
        _ => candle_core::bail!("{op}: only CPU tensors are supported"),
    }
}

/// An error naming the op unless every bias holds `n` values (`[N]` or `[1, N]`).
fn check_bias_widths<'a>(
    op: &str,
    biases: impl IntoIterator<Item = &'a Tensor>,
    n: usize,
) -> Result<()> {
    for b in biases {
        if b.elem_count() != n {
            candle_core::bail!("{op}: bias {:?} is not [{n}]", b.dims());
        }
    }
    Ok(())
}

/// The contiguous f32 data of each of an op's inputs (see [`f32_slice`]).
fn f32_inputs<'a, const N: usize>(
    op: &str,
    inputs: [(&'a CpuStorage, &Layout); N],
) -> Result<[&'a [f32]; N]> {
    let mut out: [&'a [f32]; N] = [&[]; N];
    for (slot, (storage, layout)) in out.iter_mut().zip(inputs) {
        *slot = f32_slice(op, storage, layout)?;
    }
    Ok(out)
}

/// `(batch, rows, width)` of a rank-2 or rank-3 layout.
fn batch_rows_width(op: &str, layout: &Layout) -> Result<(usize, usize, usize)> {
    match *layout.dims() {
        [r, w] => Ok((1, r, w)),
        [b, r, w] => Ok((b, r, w)),
        ref d => candle_core::bail!("{op}: expected rank 2 or 3, got {d:?}"),
    }
}

/// A row-major `[rows, cols]` matrix as `[cols, rows]`, eight source rows at a time (so each
/// write is eight contiguous floats, not one per cache line).
pub(super) fn transposed(m: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    const BLOCK: usize = 8;
    let mut t = vec![0f32; rows * cols];
    for i0 in (0..rows).step_by(BLOCK) {
        let block = BLOCK.min(rows - i0);
        let src: Vec<&[f32]> = (i0..i0 + block)
            .map(|i| &m[i * cols..(i + 1) * cols])
            .collect();
        for (j, out) in t.chunks_exact_mut(rows).enumerate() {
            for (o, row) in out[i0..i0 + block].iter_mut().zip(&src) {
                *o = row[j];
            }
        }
    }
    t
}

#[cfg(test)]
mod tests {
    use super::{balanced_tile_rows, transposed};

    #[test]
    fn forward_tiles_split_the_rows_evenly_over_the_threads() {
        // level 2's attention at batch 1: 4 blocks of 105 rows, not 128, 128, 128 and 36
        assert_eq!(balanced_tile_rows(128, 420, 2), 105);
        // 27 tiles' worth on 2 threads: 28 tiles of 120
        assert_eq!(balanced_tile_rows(128, 3360, 2), 120);
        // few rows: one tile per thread, but no tile under 8 rows
        assert_eq!(balanced_tile_rows(128, 27, 2), 14);
        assert_eq!(balanced_tile_rows(128, 9, 2), 8);
        // one thread: tiles of at most `preferred`, as even as they go
        assert_eq!(balanced_tile_rows(128, 300, 1), 100);
        assert_eq!(balanced_tile_rows(128, 128, 1), 128);
        for (preferred, total, threads) in [(128, 420, 2), (56, 6706, 2), (73, 1677, 3), (1, 5, 4)]
        {
            let rows = balanced_tile_rows(preferred, total, threads);
            let tiles = total.div_ceil(rows);
            assert!(
                rows <= preferred.max(8),
                "{preferred} {total} {threads}: {rows}"
            );
            assert!(tiles * rows >= total && (tiles - 1) * rows < total);
        }
    }

    #[test]
    fn transposed_swaps_rows_and_columns_across_blocks_of_rows() {
        // 11 rows: a block of 8 and a partial one
        let (rows, cols) = (11, 5);
        let m: Vec<f32> = (0..rows * cols).map(|i| i as f32).collect();
        let t = transposed(&m, rows, cols);
        for i in 0..rows {
            for j in 0..cols {
                assert_eq!(t[j * rows + i], m[i * cols + j]);
            }
        }
    }
}
