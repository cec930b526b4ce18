//! Sparse row gathers between channels-last feature maps, with a race-free backward.
//!
//! A [`RowMap`] is a sparse linear map between channels-last feature maps. Its input is
//! `[B, rows_in, slots_in * C]` and its output `[B, rows_out, slots_out * C]`: every output
//! row is zeroed, then each of its entries adds `weight * input[src_row, src_slot]` (a block
//! of `C` contiguous channels) to `output[row, dst_slot]`. The channel width `C` is read
//! from the tensor, so one map serves every layer of a mesh level.
//!
//! - spiral gather (`slots_in = 1`, `slots_out = L`): the SpiralConv neighbourhood gather;
//! - spiral slot sum (`slots_in = L`, `slots_out = 1`): sums the per-position products of a
//!   "matmul first" SpiralConv;
//! - weighted gather (`slots 1 -> 1`, several weighted entries per row): barycentric up-sampling;
//! - selection (`slots 1 -> 1`, one entry per row): kept-vertex down-sampling.
//!
//! The backward of a map is its transpose, precomputed as a second CSR grouped by input
//! row: each gradient row is summed by exactly one thread, so the scatter-add needs no
//! atomics or locks, and it is deterministic. The transpose's backward is the map again.
//!
//! [`super::GatherLinear`] fuses a gather with the linear layer that follows it.

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::tiles::zeroed;
use super::{FLOATS_PER_TASK, batch_rows_width, f32_slice};

/// One term of a [`RowMap`] output row: `out[dst_slot] += weight * in[src_row, src_slot]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MapEntry {
    pub src_row: u32,
    pub src_slot: u32,
    pub dst_slot: u32,
    pub weight: f32,
}

/// A sparse linear map between channels-last row blocks, stored as a CSR over output rows.
#[derive(Debug, Clone, PartialEq)]
pub struct RowMap {
    rows_in: usize,
    slots_in: usize,
    rows_out: usize,
    slots_out: usize,
    /// `rows_out + 1` offsets into `entries`.
    offsets: Vec<usize>,
    entries: Vec<MapEntry>,
    /// Every entry has weight 1 and writes its own output slot (at most 64 slots): rows can
    /// be copied instead of accumulated.
    copy_only: bool,
}

/// Whether a CSR map is a pure copy (see [`RowMap::copy_only`]).
fn is_copy_only(offsets: &[usize], entries: &[MapEntry], slots_out: usize) -> bool {
    slots_out <= 64
        && offsets.windows(2).all(|w| {
            let mut seen = 0u64;
            entries[w[0]..w[1]].iter().all(|e| {
                let bit = 1u64 << e.dst_slot;
                let fresh = seen & bit == 0 && e.weight == 1.0;
                seen |= bit;
                fresh
            })
        })
}

/// An index that does not fit the map it is meant for.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RowMapError {
    #[error("index table has {len} entries, expected {rows} rows x {per_row} per row")]
    Length {
        len: usize,
        rows: usize,
        per_row: usize,
    },
    #[error("row {row} refers to source row {id}, but the source has {rows_in} rows")]
    OutOfRange { row: usize, id: u32, rows_in: usize },
    #[error("weight {weight} of row {row} is not finite")]
    BadWeight { row: usize, weight: f32 },
}

impl RowMap {
    /// Builds a map from per-output-row entry lists (validated against the source size).
    pub fn from_rows(
        rows_in: usize,
        slots_in: usize,
        slots_out: usize,
        rows: Vec<Vec<MapEntry>>,
    ) -> std::result::Result<Self, RowMapError> {
        let mut offsets = Vec::with_capacity(rows.len() + 1);
        let mut entries = Vec::with_capacity(rows.iter().map(Vec::len).sum());
        offsets.push(0);
        for (row, list) in rows.iter().enumerate() {
            for e in list {
                let bad_slot = e.src_slot as usize >= slots_in || e.dst_slot as usize >= slots_out;
                if e.src_row as usize >= rows_in || bad_slot {
                    return Err(RowMapError::OutOfRange {
                        row,
                        id: e.src_row,
                        rows_in,
                    });
                }
                if !e.weight.is_finite() {
                    return Err(RowMapError::BadWeight {
                        row,
                        weight: e.weight,
                    });
                }
                entries.push(*e);
            }
            offsets.push(entries.len());
        }
        let copy_only = is_copy_only(&offsets, &entries, slots_out);
        Ok(Self {
            rows_in,
            slots_in,
            rows_out: rows.len(),
            slots_out,
            offsets,
            entries,
            copy_only,
        })
    }

    /// The SpiralConv gather: `spirals` is row-major `[rows, len]`, padding id `rows` (a zero
    /// block). Output row `v` holds the `len` gathered rows side by side (slot `k` = spiral position `k`).
    pub fn spiral_gather(
        spirals: &[u32],
        rows: usize,
        len: usize,
    ) -> std::result::Result<Self, RowMapError> {
        Self::spiral_map(spirals, rows, len, SpiralSlots::Output)
    }

    /// The "matmul first" SpiralConv reduction: output row `v` = sum over spiral positions `k`
    /// of input row `spiral[v][k]`, slot `k` (padding contributes nothing).
    pub fn spiral_slot_sum(
        spirals: &[u32],
        rows: usize,
        len: usize,
    ) -> std::result::Result<Self, RowMapError> {
        Self::spiral_map(spirals, rows, len, SpiralSlots::Input)
    }

    /// The map of a spiral table whose spiral positions are the output slots (the gather) or
    /// the input slots (the slot sum).
    fn spiral_map(
        spirals: &[u32],
        rows: usize,
        len: usize,
        positions: SpiralSlots,
    ) -> std::result::Result<Self, RowMapError> {
        let table = spiral_rows(spirals, rows, len)?;
        let entry = |k: usize, id: u32| {
            let (src_slot, dst_slot) = match positions {
                SpiralSlots::Output => (0, k as u32),
                SpiralSlots::Input => (k as u32, 0),
            };
            MapEntry {
                src_row: id,
                src_slot,
                dst_slot,
                weight: 1.0,
            }
        };
        let lists = table
            .iter()
            .map(|ids| {
                ids.iter()
                    .enumerate()
                    .filter_map(|(k, id)| id.map(|id| entry(k, id)))
                    .collect()
            })
            .collect();
        let (slots_in, slots_out) = match positions {
            SpiralSlots::Output => (1, len),
            SpiralSlots::Input => (len, 1),
        };
        Self::from_rows(rows, slots_in, slots_out, lists)
    }

    /// Weighted gather: output row `r` = sum of `weights[r][j] * input[ids[r][j]]` (up-sampling).
    pub fn weighted<const K: usize>(
        ids: &[[u32; K]],
        weights: &[[f32; K]],
        rows_in: usize,
    ) -> std::result::Result<Self, RowMapError> {
        if ids.len() != weights.len() {
            return Err(RowMapError::Length {
                len: weights.len(),
                rows: ids.len(),
                per_row: K,
            });
        }
        let lists = ids
            .iter()
            .zip(weights)
            .map(|(ids, ws)| {
                ids.iter()
                    .zip(ws)
                    .filter(|(_, w)| **w != 0.0)
                    .map(|(id, w)| MapEntry {
                        src_row: *id,
                        src_slot: 0,
                        dst_slot: 0,
                        weight: *w,
                    })
                    .collect()
            })
            .collect();
        Self::from_rows(rows_in, 1, 1, lists)
    }

    /// Row selection: output row `r` = input row `ids[r]` (down-sampling).
    pub fn select(ids: &[u32], rows_in: usize) -> std::result::Result<Self, RowMapError> {
        let lists = ids
            .iter()
            .map(|id| {
                vec![MapEntry {
                    src_row: *id,
                    src_slot: 0,
                    dst_slot: 0,
                    weight: 1.0,
                }]
            })
            .collect();
        Self::from_rows(rows_in, 1, 1, lists)
    }

    /// The transpose (adjoint) map, as a CSR grouped by this map's input rows.
    pub fn transpose(&self) -> Self {
        let mut counts = vec![0usize; self.rows_in + 1];
        for e in &self.entries {
            counts[e.src_row as usize + 1] += 1;
        }
        for i in 0..self.rows_in {
            counts[i + 1] += counts[i];
        }
        let offsets = counts.clone();
        let mut cursor = counts;
        let blank = MapEntry {
            src_row: 0,
            src_slot: 0,
            dst_slot: 0,
            weight: 0.0,
        };
        let mut entries = vec![blank; self.entries.len()];
        for row in 0..self.rows_out {
            for e in &self.entries[self.offsets[row]..self.offsets[row + 1]] {
                let at = &mut cursor[e.src_row as usize];
                entries[*at] = MapEntry {
                    src_row: row as u32,
                    src_slot: e.dst_slot,
                    dst_slot: e.src_slot,
                    weight: e.weight,
                };
                *at += 1;
            }
        }
        let copy_only = is_copy_only(&offsets, &entries, self.slots_in);
        Self {
            rows_in: self.rows_out,
            slots_in: self.slots_out,
            rows_out: self.rows_in,
            slots_out: self.slots_in,
            offsets,
            entries,
            copy_only,
        }
    }

    /// For a map with one input slot: the map that sends each input row `u` the outputs that
    /// read it, kept in their output slot (`out[u, dst_slot] += w * in[row]` for every entry
    /// `row <- u`). For a spiral gather this is the adjoint of the spiral slot sum.
    pub fn adjoint_rows(&self) -> Option<Self> {
        if self.slots_in != 1 {
            return None;
        }
        let mut t = self.transpose();
        for e in &mut t.entries {
            // transpose() put the original output slot into src_slot
            e.dst_slot = e.src_slot;
            e.src_slot = 0;
        }
        t.slots_in = 1;
        t.slots_out = self.slots_out;
        t.copy_only = is_copy_only(&t.offsets, &t.entries, t.slots_out);
        Some(t)
    }

    /// Gathers global output rows `first..first + rows` (global = batch * rows_out + row)
    /// into `buf` (`rows x slots_out * channels`, zeroed here).
    pub(super) fn gather_rows(
        &self,
        src: &[f32],
        channels: usize,
        first: usize,
        rows: usize,
        buf: &mut [f32],
    ) {
        let width_in = self.slots_in * channels;
        let width_out = self.slots_out * channels;
        for (j, dst) in buf.chunks_exact_mut(width_out).take(rows).enumerate() {
            let global = first + j;
            let (b, row) = (global / self.rows_out, global % self.rows_out);
            let base = b * self.rows_in * width_in;
            self.fill_row(
                row,
                &src[base..base + self.rows_in * width_in],
                channels,
                dst,
            );
        }
    }

    /// Writes output row `row` of one batch item (`src` is that item's input) into `dst`.
    #[inline]
    fn fill_row(&self, row: usize, src: &[f32], channels: usize, dst: &mut [f32]) {
        let width_in = self.slots_in * channels;
        if self.copy_only {
            let mut written = 0u64;
            for e in self.row(row) {
                let s = e.src_row as usize * width_in + e.src_slot as usize * channels;
                let d = e.dst_slot as usize * channels;
                dst[d..d + channels].copy_from_slice(&src[s..s + channels]);
                written |= 1u64 << e.dst_slot;
            }
            for slot in (0..self.slots_out).filter(|k| written & (1u64 << k) == 0) {
                dst[slot * channels..(slot + 1) * channels].fill(0.0);
            }
        } else {
            dst.fill(0.0);
            for e in self.row(row) {
                let s = e.src_row as usize * width_in + e.src_slot as usize * channels;
                let d = e.dst_slot as usize * channels;
                axpy(e.weight, &src[s..s + channels], &mut dst[d..d + channels]);
            }
        }
    }

    /// Whether rows are copied (every entry weight 1, one entry per output slot).
    pub fn copy_only(&self) -> bool {
        self.copy_only
    }

    pub fn rows_in(&self) -> usize {
        self.rows_in
    }

    pub fn rows_out(&self) -> usize {
        self.rows_out
    }

    pub fn slots_in(&self) -> usize {
        self.slots_in
    }

    pub fn slots_out(&self) -> usize {
        self.slots_out
    }

    /// Number of stored (non-padding) entries.
    pub fn nnz(&self) -> usize {
        self.entries.len()
    }

    /// The entries of output row `row`.
    pub fn row(&self, row: usize) -> &[MapEntry] {
        &self.entries[self.offsets[row]..self.offsets[row + 1]]
    }

    /// Applies the map to contiguous `[batch, rows_in, slots_in * channels]` data.
    pub fn apply_slice(&self, src: &[f32], batch: usize, channels: usize) -> Vec<f32> {
        let width_out = self.slots_out * channels;
        let len = batch * self.rows_out * width_out;
        let mut out = Vec::with_capacity(len);
        if len == 0 {
            return out;
        }
        let rows_per_task = (FLOATS_PER_TASK / width_out.max(1)).max(1);
        out.spare_capacity_mut()[..len]
            .par_chunks_mut(rows_per_task * width_out)
            .enumerate()
            .for_each(|(task, chunk)| {
                let rows = chunk.len() / width_out;
                // each task zeroes its own rows (see `tiles::new_tiled_output`)
                let chunk = zeroed(chunk);
                self.gather_rows(src, channels, task * rows_per_task, rows, chunk);
            });
        // SAFETY: the tasks' chunks cover the first `len` values, each zeroed before use
        unsafe { out.set_len(len) };
        out
    }
}

/// `dst += w * src`, with the common `w == 1` case kept multiplication-free.
#[inline]
fn axpy(w: f32, src: &[f32], dst: &mut [f32]) {
    if w == 1.0 {
        for (d, s) in dst.iter_mut().zip(src) {
            *d += *s;
        }
    } else {
        for (d, s) in dst.iter_mut().zip(src) {
            *d += w * *s;
        }
    }
}

/// Which side of a spiral map holds the spiral positions as slots.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum SpiralSlots {
    Input,
    Output,
}

/// Validates a `[rows, len]` spiral table; padding (`id == rows`) becomes `None`.
fn spiral_rows(
    spirals: &[u32],
    rows: usize,
    len: usize,
) -> std::result::Result<Vec<Vec<Option<u32>>>, RowMapError> {
    if spirals.len() != rows * len || len == 0 {
        return Err(RowMapError::Length {
            len: spirals.len(),
            rows,
            per_row: len,
        });
    }
    spirals
        .chunks_exact(len)
        .enumerate()
        .map(|(row, ids)| {
            ids.iter()
                .map(|&id| match id as usize {
                    i if i < rows => Ok(Some(id)),
                    i if i == rows => Ok(None),
                    _ => Err(RowMapError::OutOfRange {
                        row,
                        id,
                        rows_in: rows,
                    }),
                })
                .collect()
        })
        .collect()
}

/// A [`RowMap`] with its transpose, usable as a differentiable candle op.
#[derive(Debug, Clone)]
pub struct Gather {
    pub(super) map: Arc<RowMap>,
    pub(super) adjoint: Arc<RowMap>,
}

impl Gather {
    pub fn new(map: RowMap) -> Self {
        let adjoint = Arc::new(map.transpose());
        Self {
            map: Arc::new(map),
            adjoint,
        }
    }

    pub fn map(&self) -> &RowMap {
        &self.map
    }

    /// The adjoint op (what the backward pass applies).
    pub fn transposed(&self) -> Self {
        Self {
            map: self.adjoint.clone(),
            adjoint: self.map.clone(),
        }
    }

    /// Applies the map to `[B, rows_in, slots_in*C]` (or `[rows_in, slots_in*C]`) f32 features.
    pub fn apply(&self, x: &Tensor) -> Result<Tensor> {
        x.contiguous()?.apply_op1(self.clone())
    }
}

impl CustomOp1 for Gather {
    fn name(&self) -> &'static str {
        "fc4dfs-row-gather"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let src = f32_slice("row gather", storage, layout)?;
        let dims = layout.dims();
        let (batch, rows, width) = batch_rows_width("row gather", layout)?;
        let map = &self.map;
        if rows != map.rows_in || width % map.slots_in != 0 {
            candle_core::bail!(
                "row gather: input {dims:?} does not fit a map of {} rows x {} slots",
                map.rows_in,
                map.slots_in
            );
        }
        let channels = width / map.slots_in;
        let out = map.apply_slice(src, batch, channels);
        let width_out = map.slots_out * channels;
        let shape: Shape = if dims.len() == 2 {
            (map.rows_out, width_out).into()
        } else {
            (batch, map.rows_out, width_out).into()
        };
        Ok((CpuStorage::F32(out), shape))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(self.transposed().apply(grad_res)?))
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
    fn spiral_gather_places_rows_and_zero_padding() {
        // 3 rows, spiral length 2; row 2's second slot is padding (id 3).
        let map = RowMap::spiral_gather(&[0, 1, 1, 2, 2, 3], 3, 2).unwrap();
        assert!(map.copy_only());
        assert!(
            !map.transpose().copy_only(),
            "vertex 2 is read twice: its gradient row sums"
        );
        let x = tensor(&[1., 10., 2., 20., 3., 30.], &[1, 3, 2]);
        let y = Gather::new(map).apply(&x).unwrap();
        assert_eq!(y.dims(), &[1, 3, 4]);
        let got: Vec<f32> = y.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(
            got,
            vec![1., 10., 2., 20., 2., 20., 3., 30., 3., 30., 0., 0.]
        );
    }

    #[test]
    fn out_of_range_ids_are_errors() {
        assert!(matches!(
            RowMap::spiral_gather(&[0, 1, 1], 2, 1),
            Err(RowMapError::Length { .. })
        ));
        assert!(matches!(
            RowMap::spiral_gather(&[0, 3, 1, 0], 2, 2)
                .map(|_| ())
                .unwrap_err(),
            RowMapError::OutOfRange { id: 3, .. }
        ));
        assert!(RowMap::spiral_gather(&[0, 4], 2, 1).is_err());
        assert!(RowMap::select(&[5], 5).is_err());
        assert!(RowMap::weighted(&[[0u32, 1]], &[[0.5f32, f32::NAN]], 2).is_err());
    }

    #[test]
    fn transpose_twice_is_identity() {
        let map = RowMap::spiral_slot_sum(&[0, 1, 2, 1, 2, 3, 2, 0, 1], 3, 3).unwrap();
        let back = map.transpose().transpose();
        assert_eq!(
            (
                back.rows_in(),
                back.rows_out(),
                back.slots_in(),
                back.slots_out()
            ),
            (3, 3, 3, 1)
        );
        let key = |e: &MapEntry| (e.src_row, e.src_slot, e.dst_slot, e.weight.to_bits());
        for row in 0..3 {
            let mut a: Vec<_> = map.row(row).iter().map(key).collect();
            let mut b: Vec<_> = back.row(row).iter().map(key).collect();
            a.sort_unstable();
            b.sort_unstable();
            assert_eq!(a, b, "row {row}");
        }
        // row 1 had a padding slot: 2 entries; the transpose of row-major slot sums has V*L-1 entries
        assert_eq!(map.row(1).len(), 2);
        assert_eq!(map.transpose().nnz(), 8);
    }

    #[test]
    fn weighted_gather_backward_matches_dense_matrix() {
        // up-sampling of 2 coarse rows to 3 fine rows, checked against an explicit matrix.
        let ids = [[0u32, 1, 0], [1, 0, 1], [0, 1, 1]];
        let ws = [[0.5f32, 0.5, 0.0], [1.0, 0.0, 0.0], [0.2, 0.3, 0.5]];
        let op = Gather::new(RowMap::weighted(&ids, &ws, 2).unwrap());
        let dense = tensor(&[0.5, 0.5, 0.0, 1.0, 0.2, 0.8], &[3, 2]);
        let x = Var::from_tensor(&tensor(&[1., 2., 3., -1., 0.5, 4.], &[1, 2, 3])).unwrap();
        let g = tensor(&[1., 0., 2., -1., 3., 1., 0.5, 0.5, -2.], &[1, 3, 3]);
        let y_op = op.apply(x.as_tensor()).unwrap();
        let y_ref = dense
            .unsqueeze(0)
            .unwrap()
            .broadcast_matmul(x.as_tensor())
            .unwrap();
        let diff = (&y_op - &y_ref).unwrap().abs().unwrap().max_all().unwrap();
        assert!(diff.to_scalar::<f32>().unwrap() < 1e-6);
        let grad_op = (&y_op * &g).unwrap().sum_all().unwrap().backward().unwrap();
        let grad_ref = (&y_ref * &g)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let a: Vec<f32> = grad_op
            .get(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let b: Vec<f32> = grad_ref
            .get(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        for (p, q) in a.iter().zip(&b) {
            assert!((p - q).abs() < 1e-5, "{a:?} vs {b:?}");
        }
    }
}
