//! The drivers every tiled kernel of [`super`] runs on: a parallel pass over tiles of output
//! rows (of a given buffer, or of a new output each tile zeroes itself), and a deterministic
//! grouped sum over tiles (the weight and key gradients).
//!
//! [`GatherLinear`](super::GatherLinear) and [`cross_attention`](super::cross_attention) are
//! one kernel family: each forward pass is "fill a scratch tile, multiply it with
//! [`sgemm`](super::gemm::sgemm), finish the output tile", and each gradient that sums over
//! rows is "accumulate tile contributions in fixed groups, then add the groups in order". What
//! differs (the gather or the attention probabilities, the epilogue, the products) is the
//! closure passed to these drivers.

use std::cell::RefCell;
use std::mem::MaybeUninit;
use std::thread::LocalKey;

use candle_core::Result;
use rayon::prelude::*;

use super::GRAD_GROUPS;

/// A scratch buffer a thread keeps between calls ([`with_kept_buffer`]).
pub(super) type KeptBuffer = RefCell<Vec<f32>>;

/// The largest tile scratch a thread keeps between calls (floats: 4 MB).
const MAX_KEPT_TILE_SCRATCH: usize = 1 << 20;

thread_local! {
    /// This thread's tile scratch (a gathered tile, a block of attention scores), kept between
    /// calls: a fresh one per rayon job was zeroed each time.
    static TILE_SCRATCH: KeptBuffer = const { RefCell::new(Vec::new()) };
}

/// Runs `f` on a `len`-float tile scratch buffer whose contents are unspecified (see
/// [`with_kept_buffer`]): `f` must write every value it reads.
pub(super) fn with_tile_scratch<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    with_kept_buffer(&TILE_SCRATCH, MAX_KEPT_TILE_SCRATCH, len, f)
}

/// Runs `f` on a `len`-float scratch buffer starting on a 64-byte boundary (so that a 16-wide
/// row is one cache line, not two), whose contents are unspecified: this thread's buffer `kept`
/// (grown as needed, and let go after the call when it holds more than `max_kept` floats), or
/// a fresh one when that is in use (a nested call on the same thread).
pub(super) fn with_kept_buffer<R>(
    kept: &'static LocalKey<KeptBuffer>,
    max_kept: usize,
    len: usize,
    f: impl FnOnce(&mut [f32]) -> R,
) -> R {
    kept.with(|kept| match kept.try_borrow_mut() {
        Ok(mut buffer) => {
            let out = f(aligned_prefix(&mut buffer, len));
            if buffer.capacity() > max_kept {
                *buffer = Vec::new();
            }
            out
        }
        Err(_) => f(aligned_prefix(&mut Vec::new(), len)),
    })
}

/// `len` floats of `buffer` from its first 64-byte boundary, grown as needed.
fn aligned_prefix(buffer: &mut Vec<f32>, len: usize) -> &mut [f32] {
    const LINE_FLOATS: usize = 64 / std::mem::size_of::<f32>();
    if buffer.len() < len + LINE_FLOATS {
        buffer.resize(len + LINE_FLOATS, 0.0);
    }
    let start = buffer.as_ptr().align_offset(64).min(LINE_FLOATS);
    &mut buffer[start..start + len]
}

/// Fills every thread's tile scratch (rayon's pool and the caller) with NaN: a kernel that
/// read a value it had not written would show it.
#[cfg(test)]
pub(super) fn poison_tile_scratch() {
    let poison = || {
        TILE_SCRATCH.with(|kept| {
            let mut buffer = kept.borrow_mut();
            buffer.clear();
            buffer.resize(1 << 18, f32::NAN);
        })
    };
    rayon::broadcast(|_| poison());
    poison();
}

/// One tile of output rows: rows `first..first + rows`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct Tile {
    pub(super) first: usize,
    pub(super) rows: usize,
}

/// Runs `body(scratch, tile, dst_tile)` on every tile of `rows_per_tile` rows of `dst` (row
/// width `width`), in parallel; a scratch buffer comes from `init` once per rayon job, not
/// once per tile.
pub(super) fn for_each_tile<S, I, F>(
    dst: &mut [f32],
    width: usize,
    rows_per_tile: usize,
    init: I,
    body: F,
) -> Result<()>
where
    I: Fn() -> S + Sync + Send,
    F: Fn(&mut S, Tile, &mut [f32]) -> Result<()> + Sync + Send,
{
    if dst.is_empty() || width == 0 {
        return Ok(());
    }
    dst.par_chunks_mut(rows_per_tile * width)
        .enumerate()
        .try_for_each_init(init, |scratch, (t, tile_dst)| {
            let tile = Tile {
                first: t * rows_per_tile,
                rows: tile_dst.len() / width,
            };
            body(scratch, tile, tile_dst)
        })
}

/// [`for_each_tile`] on a new `[rows, width]` output, which it returns: each task zeroes its
/// own tile just before `body` writes it, instead of the whole output being zeroed up front
/// (`vec![0.0; len]`, a memset on the calling thread through memory the tiles then fetch
/// again: about 4% of a batch-8 decode), so the zeroing runs in parallel and in cache.
pub(super) fn new_tiled_output<S, I, F>(
    rows: usize,
    width: usize,
    rows_per_tile: usize,
    init: I,
    body: F,
) -> Result<Vec<f32>>
where
    I: Fn() -> S + Sync + Send,
    F: Fn(&mut S, Tile, &mut [f32]) -> Result<()> + Sync + Send,
{
    let len = rows * width;
    let mut out = Vec::with_capacity(len);
    if len == 0 {
        return Ok(out);
    }
    let rows_per_tile = rows_per_tile.max(1);
    out.spare_capacity_mut()[..len]
        .par_chunks_mut(rows_per_tile * width)
        .enumerate()
        .try_for_each_init(init, |scratch, (t, chunk)| {
            let tile = Tile {
                first: t * rows_per_tile,
                rows: chunk.len() / width,
            };
            body(scratch, tile, zeroed(chunk))
        })?;
    // SAFETY: the tasks covered the first `len` values and each zeroed its chunk (an error
    // returned above, leaving the length 0)
    unsafe { out.set_len(len) };
    Ok(out)
}

/// `chunk` filled with zeros, as initialised values.
pub(super) fn zeroed(chunk: &mut [MaybeUninit<f32>]) -> &mut [f32] {
    chunk.fill(MaybeUninit::new(0.0));
    // SAFETY: every value of `chunk` was written just above
    unsafe { chunk.assume_init_mut() }
}

/// The sum over all tiles of `rows` rows of what `body(acc, scratch, tile, out_tile)` adds to
/// `acc` (`acc_len` values), computed deterministically: the tiles are cut into at most
/// [`GRAD_GROUPS`] fixed runs of consecutive tiles, each run accumulated by one task into its
/// own zeroed partial sum (with its own `init` scratch), and the partial sums added in run
/// order, so the result does not depend on the thread count.
///
/// `out` (row width `out_width`; empty with `out_width == 0`) is cut with the tiles, so a tile
/// can also write its own output rows (the query gradient of the attention backward).
pub(super) fn grouped_sum<S, I, F>(
    rows: usize,
    rows_per_tile: usize,
    out: &mut [f32],
    out_width: usize,
    acc_len: usize,
    init: I,
    body: F,
) -> Result<Vec<f32>>
where
    I: Fn() -> S + Sync + Send,
    F: Fn(&mut [f32], &mut S, Tile, &mut [f32]) -> Result<()> + Sync + Send,
{
    if rows_per_tile == 0 || out.len() != rows * out_width {
        candle_core::bail!(
            "grouped sum: {} output values for {rows} rows of {out_width} ({rows_per_tile} per tile)",
            out.len()
        );
    }
    let tiles = rows.div_ceil(rows_per_tile);
    let per_group = tiles.div_ceil(GRAD_GROUPS).max(1);
    let group_rows = per_group * rows_per_tile;
    let groups = tiles.div_ceil(per_group);
    let outs: Vec<&mut [f32]> = if out_width == 0 {
        (0..groups).map(|_| <&mut [f32]>::default()).collect()
    } else {
        out.chunks_mut(group_rows * out_width).collect()
    };
    let partials: Vec<Vec<f32>> = outs
        .into_par_iter()
        .enumerate()
        .map(|(group, group_out)| -> Result<Vec<f32>> {
            let mut acc = vec![0f32; acc_len];
            let mut scratch = init();
            for t in group * per_group..((group + 1) * per_group).min(tiles) {
                let first = t * rows_per_tile;
                let tile = Tile {
                    first,
                    rows: rows_per_tile.min(rows - first),
                };
                let local = (first - group * group_rows) * out_width;
                let tile_out = &mut group_out[local..local + tile.rows * out_width];
                body(&mut acc, &mut scratch, tile, tile_out)?;
            }
            Ok(acc)
        })
        .collect::<Result<_>>()?;
    let mut total = vec![0f32; acc_len];
    for part in partials {
        total.iter_mut().zip(&part).for_each(|(a, b)| *a += b);
    }
    Ok(total)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tiles_cover_every_row_once_and_the_last_tile_is_partial() {
        let mut dst = vec![0f32; 23 * 2];
        for_each_tile(
            &mut dst,
            2,
            5,
            || (),
            |_, tile, d| {
                assert_eq!(d.len(), tile.rows * 2);
                for (j, row) in d.chunks_exact_mut(2).enumerate() {
                    row.fill((tile.first + j) as f32 + 1.0);
                }
                Ok(())
            },
        )
        .unwrap();
        let want: Vec<f32> = (0..23).flat_map(|r| [r as f32 + 1.0; 2]).collect();
        assert_eq!(dst, want);
    }

    #[test]
    fn new_tiled_output_writes_every_tile_from_zeros_and_stops_at_an_error() {
        let out = new_tiled_output(
            23,
            2,
            5,
            || (),
            |_, tile, d| {
                assert_eq!(d.len(), tile.rows * 2);
                assert!(d.iter().all(|&v| v == 0.0), "a tile starts zeroed");
                for (j, row) in d.chunks_exact_mut(2).enumerate() {
                    row[0] = (tile.first + j) as f32 + 1.0;
                }
                Ok(())
            },
        )
        .unwrap();
        let want: Vec<f32> = (0..23).flat_map(|r| [r as f32 + 1.0, 0.0]).collect();
        assert_eq!(out, want);
        assert!(
            new_tiled_output(0, 2, 5, || (), |_, _, _| Ok(()))
                .unwrap()
                .is_empty()
        );
        let failed = new_tiled_output(
            23,
            2,
            5,
            || (),
            |_, tile, _| match tile.first {
                10 => candle_core::bail!("tile 2 fails"),
                _ => Ok(()),
            },
        );
        assert!(failed.is_err());
    }

    #[test]
    fn grouped_sum_is_the_plain_sum_and_writes_each_output_row() {
        // 1000 rows in tiles of 7: 143 tiles in 16 groups of 9 (the last one short).
        let rows = 1000;
        let mut out = vec![0f32; rows];
        let sum = grouped_sum(
            rows,
            7,
            &mut out,
            1,
            2,
            || 0usize,
            |acc, calls, tile, o| {
                *calls += 1;
                assert_eq!(o.len(), tile.rows);
                for (j, v) in o.iter_mut().enumerate() {
                    *v = (tile.first + j) as f32;
                }
                acc[0] += tile.rows as f32;
                acc[1] += (tile.first..tile.first + tile.rows).sum::<usize>() as f32;
                Ok(())
            },
        )
        .unwrap();
        assert_eq!(sum, vec![1000.0, 499_500.0]);
        assert!(out.iter().enumerate().all(|(i, &v)| v == i as f32));
        let none = grouped_sum(0, 7, &mut [], 0, 3, || (), |_, _, _, _| Ok(())).unwrap();
        assert_eq!(none, vec![0.0; 3]);
        assert!(grouped_sum(5, 2, &mut [0.0; 4], 1, 1, || (), |_, _, _, _| Ok(())).is_err());
    }
}
