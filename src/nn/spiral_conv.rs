//! SpiralConv (Neural3DMM) over channels-last features `[B, V, C]`, and the mesh hierarchy's down/up-sampling.
//!
//! A spiral convolution gathers each vertex's spiral of `L` vertex ids (padding id `V` reads a
//! zero row), flattens the `[L, C_in]` neighbourhood and applies one linear layer, then ELU
//! (the network's last layer has no activation). The gather is the fused parallel
//! [`Gather`] op of [`super::ops`]. A conv runs gather first without materialising the
//! gathered `G` `[B, V, L*C_in]`: the [`GatherLinear`] op gathers cache-sized tiles and
//! multiplies them in place (forward and backward).
//!
//! The tests pin that fused kernel to three unfused evaluation orders, built only under
//! `cfg(test)` (module `orders` below): gather first (`G = gather(x)`, then `G @ W^T`), matmul
//! first (`P = x @ W'` `[B, V, L*C_out]`, `W'` the weight regrouped per spiral position, then
//! the slot sum `y[v] = sum_k P[spiral[v][k], k]`), and the plain `index_select` + matmul
//! reference.

use std::ops::Range;
use std::sync::Arc;

use candle_core::{Result, Tensor};
use candle_nn::{Init, VarBuilder};

use super::ops::{Activation, Gather, GatherLinear, RowMap, RowMapError};

/// A hierarchy or spiral table that does not fit together.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum HierarchyError {
    #[error("level {level}: {source}")]
    Spiral { level: usize, source: RowMapError },
    #[error("transition {index} ({which}): {source}")]
    Transition {
        index: usize,
        which: &'static str,
        source: RowMapError,
    },
    #[error("transition {index}: {what} has {got} entries, expected {expected}")]
    Size {
        index: usize,
        what: &'static str,
        got: usize,
        expected: usize,
    },
    #[error(
        "a hierarchy needs n levels and n-1 transitions, got {levels} levels and {transitions} transitions"
    )]
    Count { levels: usize, transitions: usize },
}

/// One level's spiral table, with the fused gather built from it (shared by every conv of the level).
#[derive(Debug, Clone)]
pub struct SpiralIndex {
    vertex_count: usize,
    len: usize,
    spirals: Vec<u32>,
    linear: GatherLinear,
}

impl SpiralIndex {
    /// `spirals` is row-major `[vertex_count, len]`; id `vertex_count` is padding (a zero row).
    pub fn new(
        spirals: &[u32],
        vertex_count: usize,
        len: usize,
    ) -> std::result::Result<Self, RowMapError> {
        let map = RowMap::spiral_gather(spirals, vertex_count, len)?;
        let linear = GatherLinear::new(map)?;
        Ok(Self {
            vertex_count,
            len,
            spirals: spirals.to_vec(),
            linear,
        })
    }

    pub fn vertex_count(&self) -> usize {
        self.vertex_count
    }

    /// Spiral length `L`.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Always false: a spiral has at least one entry (the vertex itself).
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn spirals(&self) -> &[u32] {
        &self.spirals
    }
}

/// A spiral convolution layer: weight `[C_out, L*C_in]` (flattening order: spiral position
/// major, channel minor), bias `[C_out]`, optional ELU.
#[derive(Debug, Clone)]
pub struct SpiralConv {
    weight: Tensor,
    bias: Tensor,
    in_channels: usize,
    out_channels: usize,
    index: Arc<SpiralIndex>,
    activation: bool,
}

impl SpiralConv {
    /// Creates (or loads) `weight` and `bias` under `vb`, Xavier-uniform weight and zero bias.
    pub fn new(
        vb: VarBuilder,
        index: Arc<SpiralIndex>,
        in_channels: usize,
        out_channels: usize,
        activation: bool,
    ) -> Result<Self> {
        let fan_in = index.len() * in_channels;
        let bound = (6.0 / (fan_in + out_channels) as f64).sqrt();
        let weight = vb.get_with_hints(
            (out_channels, fan_in),
            "weight",
            Init::Uniform {
                lo: -bound,
                up: bound,
            },
        )?;
        let bias = vb.get_with_hints(out_channels, "bias", Init::Const(0.0))?;
        Ok(Self {
            weight,
            bias,
            in_channels,
            out_channels,
            index,
            activation,
        })
    }

    pub fn in_channels(&self) -> usize {
        self.in_channels
    }

    pub fn out_channels(&self) -> usize {
        self.out_channels
    }

    pub fn index(&self) -> &SpiralIndex {
        &self.index
    }

    /// FLOPs of the layer's matmul for one frame (2 * V * L * C_in * C_out).
    pub fn flops_per_frame(&self) -> usize {
        2 * self.index.vertex_count() * self.index.len() * self.in_channels * self.out_channels
    }

    /// `[B, V, C_in] -> [B, V, C_out]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fused(x, 0..self.in_channels, &self.bias, self.activation())
    }

    /// The conv over the concatenation `[x, identity]` given `identity_part =
    /// self.linear_part(identity, c_x..C_in)` (`[1, V, C_out]`, e.g. per sequence): one fused
    /// op for `act(linear_part(x, 0..c_x) + identity_part + bias)`.
    pub fn forward_joined(&self, x: &Tensor, identity_part: &Tensor) -> Result<Tensor> {
        let c_x = x.dim(2)?;
        let per_sequence = identity_part.dims().first() == Some(&1);
        if !per_sequence {
            let own = self.linear_part(x, 0..c_x)?;
            return self.finish(&own.broadcast_add(identity_part)?);
        }
        self.fused(
            x,
            0..c_x,
            &self.joined_bias(identity_part)?,
            self.activation(),
        )
    }

    /// `conv(up(coarse))` (or, with `identity_part`, the joined conv of
    /// [`Self::forward_joined`] on `up(coarse)`) without materialising `up(coarse)`:
    /// `up_spiral` is [`MeshHierarchy::up_spiral`] of this conv's level.
    pub fn forward_up(
        &self,
        coarse: &Tensor,
        up_spiral: &GatherLinear,
        identity_part: Option<&Tensor>,
    ) -> Result<Tensor> {
        let (_, rows, c_x) = coarse.dims3()?;
        let map = up_spiral.map();
        let fits = map.rows_out() == self.index.vertex_count()
            && up_spiral.input_rows() == rows
            && map.slots_out() == self.index.len();
        if !fits || c_x > self.in_channels || (identity_part.is_none() && c_x != self.in_channels) {
            candle_core::bail!(
                "spiral conv: coarse input {:?} and up-spiral map ({} -> {} rows) do not fit this conv",
                coarse.dims(),
                up_spiral.input_rows(),
                map.rows_out()
            );
        }
        let weight = self.weight_columns(0..c_x)?;
        let bias = match identity_part {
            Some(part) => self.joined_bias(part)?,
            None => self.bias.clone(),
        };
        up_spiral.apply(coarse, &weight, &bias, self.activation())
    }

    /// The per-vertex bias `[V, C_out]` of a joined conv: a per-sequence `identity_part`
    /// `[1, V, C_out]` plus the conv's own bias.
    fn joined_bias(&self, identity_part: &Tensor) -> Result<Tensor> {
        identity_part.squeeze(0)?.broadcast_add(&self.bias)
    }

    fn activation(&self) -> Activation {
        if self.activation {
            Activation::Elu
        } else {
            Activation::None
        }
    }

    fn fused(
        &self,
        x: &Tensor,
        channels: Range<usize>,
        bias: &Tensor,
        act: Activation,
    ) -> Result<Tensor> {
        self.check_input(x, &channels)?;
        let weight = self.weight_columns(channels)?;
        self.index.linear.apply(x, &weight, bias, act)
    }

    fn check_input(&self, x: &Tensor, channels: &Range<usize>) -> Result<()> {
        let (batch, vertices, c_in) = x.dims3()?;
        if vertices != self.index.vertex_count()
            || c_in != channels.len()
            || channels.end > self.in_channels
        {
            candle_core::bail!(
                "spiral conv: input [{batch}, {vertices}, {c_in}] does not fit {} vertices, channels {channels:?} of {}",
                self.index.vertex_count(),
                self.in_channels
            );
        }
        Ok(())
    }

    /// The spiral linear map without bias or activation, using only the weight columns of
    /// input channels `channels` (x has `channels.len()` channels).
    ///
    /// A conv over concatenated features `[a, b]` equals
    /// `finish(linear_part(a, 0..ca) + linear_part(b, ca..ca+cb))`, which lets a caller
    /// compute a per-sequence term once and broadcast it over frames.
    pub fn linear_part(&self, x: &Tensor, channels: Range<usize>) -> Result<Tensor> {
        self.fused(x, channels, &self.bias.zeros_like()?, Activation::None)
    }

    /// Adds the bias and applies the activation (if any) to a [`Self::linear_part`] result.
    pub fn finish(&self, pre: &Tensor) -> Result<Tensor> {
        let y = pre.broadcast_add(&self.bias)?;
        if self.activation { y.elu(1.0) } else { Ok(y) }
    }

    /// The weight restricted to the input channels `channels`: `[C_out, L*channels.len()]`.
    fn weight_columns(&self, channels: Range<usize>) -> Result<Tensor> {
        if channels.start == 0 && channels.end == self.in_channels {
            return Ok(self.weight.clone());
        }
        let len = self.index.len();
        self.weight
            .reshape((self.out_channels, len, self.in_channels))?
            .narrow(2, channels.start, channels.len())?
            .contiguous()?
            .reshape((self.out_channels, len * channels.len()))
    }
}

/// A fixed linear resampling between two levels (down: kept vertices; up: barycentric).
#[derive(Debug, Clone)]
pub struct Resample {
    gather: Gather,
}

impl Resample {
    /// Down-sampling: coarse vertex `j` is fine vertex `kept[j]` (`fine_count` fine vertices).
    pub fn down(kept: &[u32], fine_count: usize) -> std::result::Result<Self, RowMapError> {
        Ok(Self {
            gather: Gather::new(RowMap::select(kept, fine_count)?),
        })
    }

    /// Up-sampling: fine vertex `i` = sum of `weights[i][j] * coarse[ids[i][j]]`.
    pub fn up(
        ids: &[[u32; 3]],
        weights: &[[f32; 3]],
        coarse_count: usize,
    ) -> std::result::Result<Self, RowMapError> {
        Ok(Self {
            gather: Gather::new(RowMap::weighted(ids, weights, coarse_count)?),
        })
    }

    /// `[B, V_in, C] -> [B, V_out, C]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.gather.apply(x)
    }

    pub fn rows_in(&self) -> usize {
        self.gather.map().rows_in()
    }

    pub fn rows_out(&self) -> usize {
        self.gather.map().rows_out()
    }
}

/// One level as plain slices (mirrors `bundle::topology::Level`).
#[derive(Debug, Clone, Copy)]
pub struct LevelSpec<'a> {
    pub vertex_count: usize,
    pub spiral_len: usize,
    /// Row-major `[vertex_count, spiral_len]`; padding id == `vertex_count`.
    pub spirals: &'a [u32],
}

/// One transition as plain slices (mirrors `bundle::topology::Transition`): level i (fine) <-> i+1 (coarse).
#[derive(Debug, Clone, Copy)]
pub struct TransitionSpec<'a> {
    /// For each coarse vertex, its id in the fine level.
    pub down: &'a [u32],
    /// For each fine vertex, 3 coarse ids and barycentric weights.
    pub up_ids: &'a [[u32; 3]],
    pub up_weights: &'a [[f32; 3]],
}

/// The runtime mesh hierarchy: a spiral index per level and the resampling between levels.
#[derive(Debug, Clone)]
pub struct MeshHierarchy {
    levels: Vec<Arc<SpiralIndex>>,
    down: Vec<Resample>,
    up: Vec<Resample>,
    /// `up_spiral[i]`: level i's spiral gather composed with the up-sampling from level i+1.
    up_spiral: Vec<GatherLinear>,
}

impl MeshHierarchy {
    /// Builds and validates the hierarchy (level 0 = finest); `transitions[i]` links level i and i+1.
    pub fn new(
        levels: &[LevelSpec],
        transitions: &[TransitionSpec],
    ) -> std::result::Result<Self, HierarchyError> {
        if levels.is_empty() || transitions.len() + 1 != levels.len() {
            return Err(HierarchyError::Count {
                levels: levels.len(),
                transitions: transitions.len(),
            });
        }
        let indices = levels
            .iter()
            .enumerate()
            .map(|(level, l)| {
                SpiralIndex::new(l.spirals, l.vertex_count, l.spiral_len)
                    .map(Arc::new)
                    .map_err(|source| HierarchyError::Spiral { level, source })
            })
            .collect::<std::result::Result<Vec<_>, _>>()?;
        let mut down = Vec::with_capacity(transitions.len());
        let mut up = Vec::with_capacity(transitions.len());
        let mut up_spiral = Vec::with_capacity(transitions.len());
        for (index, t) in transitions.iter().enumerate() {
            let (fine, coarse) = (levels[index].vertex_count, levels[index + 1].vertex_count);
            check_size(index, "down", t.down.len(), coarse)?;
            check_size(index, "up_ids", t.up_ids.len(), fine)?;
            check_size(index, "up_weights", t.up_weights.len(), fine)?;
            let err = |which| {
                move |source| HierarchyError::Transition {
                    index,
                    which,
                    source,
                }
            };
            down.push(Resample::down(t.down, fine).map_err(err("down"))?);
            let up_map = RowMap::weighted(t.up_ids, t.up_weights, coarse).map_err(err("up"))?;
            let spiral =
                RowMap::spiral_gather(levels[index].spirals, fine, levels[index].spiral_len)
                    .map_err(|source| HierarchyError::Spiral {
                        level: index,
                        source,
                    })?;
            let composite = GatherLinear::new(spiral)
                .and_then(|g| g.with_pre(up_map.clone()))
                .map_err(err("up"))?;
            up_spiral.push(composite);
            up.push(Resample {
                gather: Gather::new(up_map),
            });
        }
        Ok(Self {
            levels: indices,
            down,
            up,
            up_spiral,
        })
    }

    pub fn level_count(&self) -> usize {
        self.levels.len()
    }

    /// Level `i` (0 = finest). Panics if `i >= level_count()`, like slice indexing.
    pub fn level(&self, i: usize) -> &Arc<SpiralIndex> {
        &self.levels[i]
    }

    pub fn vertex_counts(&self) -> Vec<usize> {
        self.levels.iter().map(|l| l.vertex_count()).collect()
    }

    /// Level i -> level i+1.
    pub fn down(&self, i: usize) -> &Resample {
        &self.down[i]
    }

    /// Level i+1 -> level i.
    pub fn up(&self, i: usize) -> &Resample {
        &self.up[i]
    }

    /// Level i's spiral gather of up-sampled level-(i+1) features, as one fused map
    /// (for [`SpiralConv::forward_up`]).
    pub fn up_spiral(&self, i: usize) -> &GatherLinear {
        &self.up_spiral[i]
    }

    /// A synthetic hierarchy on a `width x height` grid (for tests and benchmarks).
    ///
    /// Each coarser level keeps every other grid row and column (about 4x fewer vertices);
    /// up-sampling interpolates on the coarse grid's triangles; spirals list the vertex,
    /// then its square rings counter-clockwise, truncated to `spiral_lens[i]` (border
    /// vertices are padded). Returns the hierarchy and the level-0 grid positions.
    pub fn grid(
        width: usize,
        height: usize,
        spiral_lens: &[usize],
    ) -> std::result::Result<(Self, Vec<[f32; 3]>), HierarchyError> {
        let mut dims = vec![(width.max(1), height.max(1))];
        for _ in 1..spiral_lens.len() {
            let (w, h) = dims[dims.len() - 1];
            dims.push((w.div_ceil(2), h.div_ceil(2)));
        }
        let spirals: Vec<Vec<u32>> = dims
            .iter()
            .zip(spiral_lens)
            .map(|(&(w, h), &len)| grid_spirals(w, h, len))
            .collect();
        let transitions: Vec<GridTransition> = dims
            .windows(2)
            .map(|d| grid_transition(d[0], d[1]))
            .collect();
        let levels: Vec<LevelSpec> = dims
            .iter()
            .zip(spiral_lens)
            .zip(&spirals)
            .map(|((&(w, h), &len), s)| LevelSpec {
                vertex_count: w * h,
                spiral_len: len,
                spirals: s,
            })
            .collect();
        let specs: Vec<TransitionSpec> = transitions
            .iter()
            .map(|(d, i, w)| TransitionSpec {
                down: d,
                up_ids: i,
                up_weights: w,
            })
            .collect();
        let (w, h) = dims[0];
        let positions = (0..h)
            .flat_map(|r| (0..w).map(move |c| [c as f32 / w as f32, r as f32 / h as f32, 0.0]))
            .collect();
        Ok((Self::new(&levels, &specs)?, positions))
    }
}

fn check_size(
    index: usize,
    what: &'static str,
    got: usize,
    expected: usize,
) -> std::result::Result<(), HierarchyError> {
    if got == expected {
        Ok(())
    } else {
        Err(HierarchyError::Size {
            index,
            what,
            got,
            expected,
        })
    }
}

/// Spirals on a `w x h` grid: the vertex, then square rings counter-clockwise; padding `w*h`.
fn grid_spirals(w: usize, h: usize, len: usize) -> Vec<u32> {
    let pad = (w * h) as u32;
    let mut offsets = vec![(0i64, 0i64)];
    let mut ring = 1i64;
    while offsets.len() < len {
        // start east, go counter-clockwise (north first) around the square of radius `ring`
        let mut ring_cells = Vec::new();
        for dy in 0..=ring {
            ring_cells.push((ring, -dy));
        }
        for dx in (-ring..ring).rev() {
            ring_cells.push((dx, -ring));
        }
        for dy in (-ring + 1)..=ring {
            ring_cells.push((-ring, dy));
        }
        for dx in (-ring + 1)..=ring {
            ring_cells.push((dx, ring));
        }
        for dy in ((-ring + 1)..ring).rev().filter(|dy| *dy > 0) {
            ring_cells.push((ring, dy));
        }
        offsets.extend(ring_cells);
        ring += 1;
    }
    offsets.truncate(len);
    let mut out = Vec::with_capacity(w * h * len);
    for r in 0..h as i64 {
        for c in 0..w as i64 {
            for &(dx, dy) in &offsets {
                let (x, y) = (c + dx, r + dy);
                let inside = x >= 0 && y >= 0 && x < w as i64 && y < h as i64;
                out.push(if inside {
                    (y * w as i64 + x) as u32
                } else {
                    pad
                });
            }
        }
    }
    out
}

/// A transition as owned vectors: down ids, up ids, up weights.
type GridTransition = (Vec<u32>, Vec<[u32; 3]>, Vec<[f32; 3]>);

/// Down (kept even rows/cols) and up (triangle interpolation) maps between two grid levels.
fn grid_transition(
    fine: (usize, usize),
    coarse: (usize, usize),
) -> (Vec<u32>, Vec<[u32; 3]>, Vec<[f32; 3]>) {
    let (fw, fh) = fine;
    let (cw, ch) = coarse;
    let down = (0..ch)
        .flat_map(|r| (0..cw).map(move |c| (2 * r * fw + 2 * c) as u32))
        .collect();
    let coarse_id = |r: usize, c: usize| (r.min(ch - 1) * cw + c.min(cw - 1)) as u32;
    let mut ids = Vec::with_capacity(fw * fh);
    let mut weights = Vec::with_capacity(fw * fh);
    for r in 0..fh {
        for c in 0..fw {
            let (r0, c0) = (r / 2, c / 2);
            let (fr, fc) = ((r % 2) as f32 * 0.5, (c % 2) as f32 * 0.5);
            if fr >= fc {
                ids.push([
                    coarse_id(r0, c0),
                    coarse_id(r0 + 1, c0),
                    coarse_id(r0 + 1, c0 + 1),
                ]);
                weights.push([1.0 - fr, fr - fc, fc]);
            } else {
                ids.push([
                    coarse_id(r0, c0),
                    coarse_id(r0, c0 + 1),
                    coarse_id(r0 + 1, c0 + 1),
                ]);
                weights.push([1.0 - fc, fc - fr, fr]);
            }
        }
    }
    (down, ids, weights)
}

/// The unfused evaluation orders of a [`SpiralConv`], run only by the tests, which pin the fused
/// kernel every conv uses to them (the gathers are built per call from the spiral table).
#[cfg(test)]
mod orders {
    use super::*;

    /// Which evaluation order a [`SpiralConv`] uses (all give the same result up to rounding).
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub(super) enum ConvOrder {
        /// Tile-wise gather fused with the matmul ([`GatherLinear`]), forward and backward.
        Fused,
        /// The parallel gather op, then a candle matmul on the `[B*V, L*C_in]` result.
        GatherFirst,
        /// A candle matmul `x @ W'`, then the parallel slot-sum op.
        MatmulFirst,
        /// `index_select` on a zero-padded copy, then matmul (the slow reference).
        Reference,
    }

    impl SpiralConv {
        /// The plain `index_select` + matmul version (what the fast paths are tested against).
        pub(super) fn forward_reference(&self, x: &Tensor) -> Result<Tensor> {
            self.forward_with(x, ConvOrder::Reference)
        }

        /// Forward in an explicit evaluation order.
        pub(super) fn forward_with(&self, x: &Tensor, order: ConvOrder) -> Result<Tensor> {
            if order == ConvOrder::Fused {
                return self.forward(x);
            }
            let pre = self.linear_part_with(x, 0..self.in_channels, order)?;
            self.finish(&pre)
        }

        fn linear_part_with(
            &self,
            x: &Tensor,
            channels: Range<usize>,
            order: ConvOrder,
        ) -> Result<Tensor> {
            self.check_input(x, &channels)?;
            let (batch, vertices, c_in) = x.dims3()?;
            let len = self.index.len();
            let weight = self.weight_columns(channels.clone())?; // [C_out, L*c_in]
            match order {
                ConvOrder::Fused => self.linear_part(x, channels),
                ConvOrder::MatmulFirst => {
                    // W'[c, k*C_out + o] = W[o, k*c_in + c]
                    let regrouped = weight
                        .reshape((self.out_channels, len, c_in))?
                        .permute((2, 1, 0))?
                        .contiguous()?
                        .reshape((c_in, len * self.out_channels))?;
                    let products = x
                        .contiguous()?
                        .reshape((batch * vertices, c_in))?
                        .matmul(&regrouped)?
                        .reshape((batch, vertices, len * self.out_channels))?;
                    let slot_sum = RowMap::spiral_slot_sum(self.index.spirals(), vertices, len)
                        .map_err(candle_core::Error::wrap)?;
                    Gather::new(slot_sum).apply(&products)
                }
                ConvOrder::GatherFirst => {
                    let gather = RowMap::spiral_gather(self.index.spirals(), vertices, len)
                        .map_err(candle_core::Error::wrap)?;
                    let gathered = Gather::new(gather).apply(x)?;
                    gathered
                        .reshape((batch * vertices, len * c_in))?
                        .matmul(&weight.t()?)?
                        .reshape((batch, vertices, self.out_channels))
                }
                ConvOrder::Reference => {
                    let padded = x.contiguous()?.pad_with_zeros(1, 0, 1)?.contiguous()?;
                    let ids = Tensor::from_slice(self.index.spirals(), vertices * len, x.device())?;
                    padded
                        .index_select(&ids, 1)?
                        .reshape((batch * vertices, len * c_in))?
                        .matmul(&weight.t()?)?
                        .reshape((batch, vertices, self.out_channels))
                }
            }
        }
    }
}

#[cfg(test)]
use orders::ConvOrder;

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};
    use candle_nn::VarMap;

    fn conv_with(
        weight: &[f32],
        bias: &[f32],
        index: Arc<SpiralIndex>,
        c_in: usize,
        c_out: usize,
        act: bool,
    ) -> SpiralConv {
        let map = VarMap::new();
        let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
        let conv = SpiralConv::new(vb, index, c_in, c_out, act).unwrap();
        map.data().lock().unwrap()["weight"]
            .set(&Tensor::from_slice(weight, (c_out, weight.len() / c_out), &Device::Cpu).unwrap())
            .unwrap();
        map.data().lock().unwrap()["bias"]
            .set(&Tensor::from_slice(bias, c_out, &Device::Cpu).unwrap())
            .unwrap();
        conv
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar()
            .unwrap()
    }

    /// A triangle strip of 4 vertices, spiral length 3, vertex 3's last entry is padding.
    fn tiny_index() -> Arc<SpiralIndex> {
        Arc::new(SpiralIndex::new(&[0, 1, 2, 1, 2, 0, 2, 3, 1, 3, 2, 4], 4, 3).unwrap())
    }

    #[test]
    fn spiral_conv_matches_hand_computed_answer() {
        // C_in = 2, C_out = 1; weight [1, 6] over (pos0 c0, pos0 c1, pos1 c0, ...).
        let w = [1.0, 0.0, 0.0, 2.0, -1.0, 0.5];
        let conv = conv_with(&w, &[0.25], tiny_index(), 2, 1, false);
        let x = Tensor::from_slice(&[1f32, 2., 3., 4., 5., 6., 7., 8.], (1, 4, 2), &Device::Cpu)
            .unwrap();
        // vertex 0: spiral [0,1,2]: 1*1 + 2*4 + (-1*5 + 0.5*6) + 0.25 = 1 + 8 - 2 + 0.25 = 7.25
        // vertex 1: [1,2,0]: 3 + 2*6 + (-1 + 1) + 0.25 = 15.25
        // vertex 2: [2,3,1]: 5 + 2*8 + (-3 + 2) + 0.25 = 20.25
        // vertex 3: [3,2,pad]: 7 + 2*6 + 0 + 0.25 = 19.25
        let expected = [7.25f32, 15.25, 20.25, 19.25];
        for order in [
            ConvOrder::Reference,
            ConvOrder::GatherFirst,
            ConvOrder::MatmulFirst,
            ConvOrder::Fused,
        ] {
            let y: Vec<f32> = conv
                .forward_with(&x, order)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            assert_eq!(y.len(), 4);
            for (a, b) in y.iter().zip(&expected) {
                assert!((a - b).abs() < 1e-5, "{order:?}: {y:?}");
            }
        }
    }

    #[test]
    fn elu_applies_to_negative_outputs() {
        let conv = conv_with(&[-1.0, 0.0, 0.0], &[0.0], tiny_index(), 1, 1, true);
        let x = Tensor::from_slice(&[1f32, -2., 0., 0.], (1, 4, 1), &Device::Cpu).unwrap();
        let y: Vec<f32> = conv
            .forward(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!((y[0] - ((-1f32).exp() - 1.0)).abs() < 1e-6);
        assert!((y[1] - 2.0).abs() < 1e-6);
    }

    #[test]
    fn dummy_id_contributes_zeros() {
        // Every spiral slot but the first is padding: the output only sees the vertex itself,
        // whatever the weights of the padded slots are.
        let index = Arc::new(SpiralIndex::new(&[0, 2, 2, 1, 2, 2], 2, 3).unwrap());
        let conv = conv_with(&[2.0, 100.0, -100.0], &[0.0], index, 1, 1, false);
        let x = Tensor::from_slice(&[3f32, 5.], (1, 2, 1), &Device::Cpu).unwrap();
        for order in [
            ConvOrder::Reference,
            ConvOrder::GatherFirst,
            ConvOrder::MatmulFirst,
            ConvOrder::Fused,
        ] {
            let y: Vec<f32> = conv
                .forward_with(&x, order)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            assert_eq!(y, vec![6.0, 10.0], "{order:?}");
        }
    }

    #[test]
    fn custom_gather_forward_and_backward_match_index_select() {
        let (h, _) = MeshHierarchy::grid(9, 7, &[9, 7]).unwrap();
        for (c_in, c_out) in [(5, 3), (3, 6)] {
            let map = VarMap::new();
            let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
            let conv = SpiralConv::new(vb, h.level(0).clone(), c_in, c_out, true).unwrap();
            let x = Var::randn(0f32, 1.0, (2, 63, c_in), &Device::Cpu).unwrap();
            let g = Tensor::randn(0f32, 1.0, (2, 63, c_out), &Device::Cpu).unwrap();
            let reference = conv.forward_reference(x.as_tensor()).unwrap();
            let ref_grads = (&reference * &g)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            for order in [
                ConvOrder::GatherFirst,
                ConvOrder::MatmulFirst,
                ConvOrder::Fused,
            ] {
                let y = conv.forward_with(x.as_tensor(), order).unwrap();
                assert!(max_diff(&y, &reference) < 1e-5, "{order:?} forward");
                let grads = (&y * &g).unwrap().sum_all().unwrap().backward().unwrap();
                let dx = max_diff(grads.get(&x).unwrap(), ref_grads.get(&x).unwrap());
                assert!(dx < 1e-4, "{order:?} input grad {dx}");
                for var in map.all_vars() {
                    let d = max_diff(grads.get(&var).unwrap(), ref_grads.get(&var).unwrap());
                    assert!(d < 1e-4, "{order:?} weight grad {d}");
                }
            }
        }
    }

    #[test]
    fn fused_conv_matches_reference_across_many_tiles() {
        // 1200 vertices x 3 frames, L*C = 360: dozens of tiles, tiles crossing frame
        // boundaries, and more tiles than weight-gradient groups.
        let (h, _) = MeshHierarchy::grid(40, 30, &[9]).unwrap();
        let map = VarMap::new();
        let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
        let conv = SpiralConv::new(vb, h.level(0).clone(), 40, 7, true).unwrap();
        let x = Var::randn(0f32, 1.0, (3, 1200, 40), &Device::Cpu).unwrap();
        let g = Tensor::randn(0f32, 1.0, (3, 1200, 7), &Device::Cpu).unwrap();
        let reference = conv.forward_reference(x.as_tensor()).unwrap();
        let fused = conv.forward_with(x.as_tensor(), ConvOrder::Fused).unwrap();
        assert!(max_diff(&reference, &fused) < 1e-4);
        let rg = (&reference * &g)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let fg = (&fused * &g)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        assert!(max_diff(rg.get(&x).unwrap(), fg.get(&x).unwrap()) < 1e-4);
        for var in map.all_vars() {
            let (a, b) = (rg.get(&var).unwrap(), fg.get(&var).unwrap());
            let scale: f32 = a.abs().unwrap().max_all().unwrap().to_scalar().unwrap();
            assert!(max_diff(a, b) < 1e-5 * scale.max(1.0) * 10.0, "weight grad");
        }
        // deterministic: the same gradient twice, bit for bit
        let again = (&conv.forward(x.as_tensor()).unwrap() * &g)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for var in map.all_vars() {
            assert_eq!(
                max_diff(fg.get(&var).unwrap(), again.get(&var).unwrap()),
                0.0
            );
        }
    }

    #[test]
    fn split_linear_parts_equal_concatenated_conv() {
        let (h, _) = MeshHierarchy::grid(6, 5, &[7]).unwrap();
        let map = VarMap::new();
        let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
        let conv = SpiralConv::new(vb, h.level(0).clone(), 5, 4, true).unwrap();
        let a = Var::randn(0f32, 1.0, (3, 30, 3), &Device::Cpu).unwrap();
        let b = Var::randn(0f32, 1.0, (1, 30, 2), &Device::Cpu).unwrap();
        let (a, b) = (a.as_tensor(), b.as_tensor());
        let joined = Tensor::cat(&[a, &b.broadcast_as((3, 30, 2)).unwrap()], 2).unwrap();
        let full = conv.forward_reference(&joined).unwrap();
        let pa = conv.linear_part(a, 0..3).unwrap();
        let pb = conv.linear_part(b, 3..5).unwrap();
        let split = conv.finish(&pa.broadcast_add(&pb).unwrap()).unwrap();
        assert!(max_diff(&full, &split) < 1e-5);
        // the fused join (identity part folded into a per-vertex bias) and its gradients
        let fused = conv.forward_joined(a, &pb).unwrap();
        assert!(max_diff(&full, &fused) < 1e-5);
        let g = Tensor::randn(0f32, 1.0, (3, 30, 4), &Device::Cpu).unwrap();
        let gf = (&full * &g).unwrap().sum_all().unwrap().backward().unwrap();
        let gj = (&fused * &g)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let mut checked = 0;
        for t in [a, b]
            .into_iter()
            .cloned()
            .chain(map.all_vars().iter().map(|v| v.as_tensor().clone()))
        {
            let d = max_diff(gf.get(&t).unwrap(), gj.get(&t).unwrap());
            assert!(d < 1e-4, "gradient differs by {d}");
            checked += 1;
        }
        assert_eq!(checked, 4);
    }

    #[test]
    fn forward_up_equals_conv_of_upsampled_features() {
        let (h, _) = MeshHierarchy::grid(12, 10, &[9, 7]).unwrap();
        let map = VarMap::new();
        let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
        let conv = SpiralConv::new(vb, h.level(0).clone(), 6, 5, true).unwrap();
        let coarse = Var::randn(0f32, 1.0, (2, 30, 4), &Device::Cpu).unwrap();
        let skip = Var::randn(0f32, 1.0, (1, 120, 2), &Device::Cpu).unwrap();
        let (c, s) = (coarse.as_tensor(), skip.as_tensor());
        let up = h.up(0).forward(c).unwrap();
        let joined = Tensor::cat(&[&up, &s.broadcast_as((2, 120, 2)).unwrap()], 2).unwrap();
        let reference = conv.forward_reference(&joined).unwrap();
        let part = conv.linear_part(s, 4..6).unwrap();
        let fused = conv.forward_up(c, h.up_spiral(0), Some(&part)).unwrap();
        assert!(max_diff(&reference, &fused) < 1e-5);
        let g = Tensor::randn(0f32, 1.0, (2, 120, 5), &Device::Cpu).unwrap();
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
        for t in [c, s]
            .into_iter()
            .cloned()
            .chain(map.all_vars().iter().map(|v| v.as_tensor().clone()))
        {
            let d = max_diff(gr.get(&t).unwrap(), gf.get(&t).unwrap());
            assert!(d < 1e-4, "gradient differs by {d}");
        }
        // without a join the coarse input must carry every channel
        assert!(conv.forward_up(c, h.up_spiral(0), None).is_err());
    }

    #[test]
    fn grid_hierarchy_resamples_constants_exactly() {
        let (h, pos) = MeshHierarchy::grid(10, 9, &[9, 9, 7]).unwrap();
        assert_eq!(h.vertex_counts(), vec![90, 25, 9]);
        assert_eq!(pos.len(), 90);
        // up-sampling weights sum to one: a constant field stays constant
        let ones = Tensor::ones((1, 25, 2), DType::F32, &Device::Cpu).unwrap();
        let up = h.up(0).forward(&ones).unwrap();
        assert_eq!(up.dims(), &[1, 90, 2]);
        let d = (up - 1.0)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(d < 1e-6);
        // down then up reproduces a field that is linear along the grid (barycentric exactness)
        let lin: Vec<f32> = (0..90)
            .map(|i| (i % 10) as f32 + 2.0 * (i / 10) as f32)
            .collect();
        let x = Tensor::from_slice(&lin, (1, 90, 1), &Device::Cpu).unwrap();
        let back = h.up(0).forward(&h.down(0).forward(&x).unwrap()).unwrap();
        let inner: Vec<f32> = back.flatten_all().unwrap().to_vec1().unwrap();
        for r in 0..9 {
            for c in 0..9 {
                assert!(
                    (inner[r * 10 + c] - lin[r * 10 + c]).abs() < 1e-5,
                    "({r},{c})"
                );
            }
        }
    }

    #[test]
    fn bad_hierarchies_are_rejected() {
        let spirals = [0u32, 1, 1, 0];
        let level0 = LevelSpec {
            vertex_count: 2,
            spiral_len: 2,
            spirals: &spirals,
        };
        let level1 = LevelSpec {
            vertex_count: 1,
            spiral_len: 1,
            spirals: &[0],
        };
        let good = TransitionSpec {
            down: &[1],
            up_ids: &[[0, 0, 0], [0, 0, 0]],
            up_weights: &[[1.0, 0.0, 0.0]; 2],
        };
        assert!(MeshHierarchy::new(&[level0, level1], &[good]).is_ok());
        let bad_down = TransitionSpec { down: &[2], ..good };
        assert!(matches!(
            MeshHierarchy::new(&[level0, level1], &[bad_down]),
            Err(HierarchyError::Transition { which: "down", .. })
        ));
        let short = TransitionSpec {
            up_ids: &[[0, 0, 0]],
            ..good
        };
        assert!(matches!(
            MeshHierarchy::new(&[level0, level1], &[short]),
            Err(HierarchyError::Size { .. })
        ));
        assert!(matches!(
            MeshHierarchy::new(&[level0], &[good]),
            Err(HierarchyError::Count { .. })
        ));
    }
}
