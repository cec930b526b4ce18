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

use super::ops::{Activation, Gather, GatherLinear, RowMap, RowMapError, transposed_weight};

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
        self.flops_of_channels(self.in_channels)
    }

    /// FLOPs of the share of the matmul over `channels` of the input channels
    /// (2 * V * L * channels * C_out): what [`Self::linear_part`] of those channels costs.
    pub fn flops_of_channels(&self, channels: usize) -> usize {
        2 * self.index.vertex_count() * self.index.len() * channels * self.out_channels
    }

    /// `[B, V, C_in] -> [B, V, C_out]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fused(x, 0..self.in_channels, &self.bias, self.activation())
    }

    /// [`Self::forward`] for inference, slot first (the weights applied to the input rows, then
    /// a weighted gather of the `C_out`-wide products): the same outputs up to float rounding,
    /// cheaper for few output channels; no gradient flows through it.
    pub fn forward_frozen(&self, x: &Tensor) -> Result<Tensor> {
        self.check_input(x, &(0..self.in_channels))?;
        self.index
            .linear
            .apply_slot_first(x, &self.weight, &self.bias, self.activation())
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
        let (weight, bias) = self.up_operands(coarse, up_spiral, identity_part)?;
        up_spiral.apply(coarse, &weight, &bias, self.activation())
    }

    /// [`Self::forward_up`] for inference: the same values (up to rounding) from fewer FLOPs,
    /// the weights applied to the coarse rows before the up-sampling
    /// ([`GatherLinear::apply_slot_first`]); no gradient flows through it.
    pub fn forward_up_frozen(
        &self,
        coarse: &Tensor,
        up_spiral: &GatherLinear,
        identity_part: Option<&Tensor>,
    ) -> Result<Tensor> {
        let (weight, bias) = self.up_operands(coarse, up_spiral, identity_part)?;
        up_spiral.apply_slot_first(coarse, &weight, &bias, self.activation())
    }

    /// `W^T` (`[L * C_in, C_out]`), made once for [`Self::forward_transposed`].
    pub fn transposed_weight(&self) -> Result<Tensor> {
        transposed_weight(&self.weight)
    }

    /// [`Self::forward`] for inference, from `weight_t` = [`Self::transposed_weight`] made
    /// once (each call of `forward` transposes `W`): the same values; no gradient flows
    /// through it.
    pub fn forward_transposed(&self, x: &Tensor, weight_t: &Tensor) -> Result<Tensor> {
        self.check_input(x, &(0..self.in_channels))?;
        self.index
            .linear
            .apply_transposed(x, weight_t, &self.bias, self.activation())
    }

    /// The weight columns of the first `c_x` input channels regrouped per spiral slot
    /// ([`GatherLinear::regrouped_weight`] of `up_spiral`), made once for
    /// [`Self::forward_up_regrouped`].
    pub fn up_regrouped_weight(&self, up_spiral: &GatherLinear, c_x: usize) -> Result<Tensor> {
        up_spiral.regrouped_weight(&self.weight_columns(0..c_x)?)
    }

    /// [`Self::forward_up_frozen`] from operands made once: `regrouped` =
    /// [`Self::up_regrouped_weight`] and, for a joined conv, `joined_bias` =
    /// [`Self::joined_bias`] of its per-sequence identity share (`None`: the conv's own bias).
    /// The same values, without regrouping `W` and adding the bias rows in every call.
    pub fn forward_up_regrouped(
        &self,
        coarse: &Tensor,
        up_spiral: &GatherLinear,
        regrouped: &Tensor,
        joined_bias: Option<&Tensor>,
    ) -> Result<Tensor> {
        let c_x = coarse.dim(2)?;
        self.check_up(coarse, up_spiral, joined_bias.is_some())?;
        if regrouped.dims() != [c_x, self.index.len() * self.out_channels] {
            candle_core::bail!(
                "spiral conv: regrouped weight {:?} does not fit a {c_x}-channel coarse input",
                regrouped.dims()
            );
        }
        let bias = joined_bias.unwrap_or(&self.bias);
        up_spiral.apply_slot_first_regrouped(coarse, regrouped, bias, self.activation())
    }

    /// FLOPs per frame of [`Self::forward_frozen`]
    /// ([`GatherLinear::slot_first_flops`] of its gather).
    pub fn flops_frozen(&self) -> usize {
        self.index
            .linear
            .slot_first_flops(self.in_channels, self.out_channels)
    }

    /// FLOPs per frame of [`Self::forward_up_frozen`] over `channels` input channels: the GEMM
    /// on the coarse rows and the weighted gather (its multiply-adds counted too).
    pub fn flops_up_frozen(&self, up_spiral: &GatherLinear, channels: usize) -> usize {
        up_spiral.slot_first_flops(channels, self.out_channels)
    }

    /// The weight columns of `coarse`'s channels and the (joined) bias of an up-sampling conv,
    /// after checking that `coarse` and `up_spiral` fit it.
    fn up_operands(
        &self,
        coarse: &Tensor,
        up_spiral: &GatherLinear,
        identity_part: Option<&Tensor>,
    ) -> Result<(Tensor, Tensor)> {
        let c_x = coarse.dim(2)?;
        self.check_up(coarse, up_spiral, identity_part.is_some())?;
        let weight = self.weight_columns(0..c_x)?;
        let bias = match identity_part {
            Some(part) => self.joined_bias(part)?,
            None => self.bias.clone(),
        };
        Ok((weight, bias))
    }

    /// That `coarse` and `up_spiral` fit this conv (`joined`: the coarse rows carry only the
    /// first channels, the rest coming from an identity share).
    fn check_up(&self, coarse: &Tensor, up_spiral: &GatherLinear, joined: bool) -> Result<()> {
        let (_, rows, c_x) = coarse.dims3()?;
        let map = up_spiral.map();
        let fits = map.rows_out() == self.index.vertex_count()
            && up_spiral.input_rows() == rows
            && map.slots_out() == self.index.len();
        if !fits || c_x > self.in_channels || (!joined && c_x != self.in_channels) {
            candle_core::bail!(
                "spiral conv: coarse input {:?} and up-spiral map ({} -> {} rows) do not fit this conv",
                coarse.dims(),
                up_spiral.input_rows(),
                map.rows_out()
            );
        }
        Ok(())
    }

    /// The per-vertex bias `[V, C_out]` of a joined conv: a per-sequence `identity_part`
    /// `[1, V, C_out]` plus the conv's own bias.
    pub fn joined_bias(&self, identity_part: &Tensor) -> Result<Tensor> {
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
mod tests;
