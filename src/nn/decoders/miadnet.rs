//! MIADNet: the multi-level identity-aware displacement network, and its S2D-like ablation variants.
//!
//! Per frame `t`, batched over the frames of one sequence (all sharing one neutral mesh):
//!
//! - identity extractor (variants `s2d-meshn`, `miad`): spiral convs over the neutral `M_0`
//!   with filters `encoder_filters` (`[3, 16, 32, 64, 128]`); level `i` runs a conv then
//!   down-samples to level `i+1`, keeping `F_en^{i+1}` after each down-sampling, and
//!   `F_en^0` = the level-0 conv output (before down-sampling). Computed once per sequence by
//!   [`MiadNet::encode`] and broadcast over frames.
//! - landmark embedding: `z_t = MLP_m(delta lm_t)` (`s2d`, `s2d-meshn`), or the decomposition
//!   `z_t = MLP_m(delta lm_t) + lambda * MLP_n(lm_0)` with a learnable scalar `lambda`
//!   (`s2d-lmn`, `miad`), reshaped to the coarsest level `[V_top, decoder_filters[0]]`.
//! - generator: from the coarsest level to the finest, up-sample (except at the coarsest),
//!   join identity features, then a spiral conv with `decoder_filters[k]` outputs
//!   (`[128, 64, 32, 32, 16]`, one per level, coarsest first); a last spiral conv to 3
//!   channels (no activation) gives the displacement `D_t`, and `M_t = M_0 + D_t`.
//!   The join is cross-attention `F_in = softmax(Q F_en^T / sqrt(d)) F_en` with
//!   `Q = F_de W_q` (`W_q` a learned projection to `d` = the level's identity channels), concatenated to
//!   `F_de`, on levels with at most `attention_max_vertices` vertices; on finer levels it is
//!   a skip connection (`F_en^i` concatenated). A skip join's share of the conv is linear and
//!   frame-independent, so `encode` computes it once per sequence and it is broadcast (same
//!   maths as concatenating). Levels without attention fold the up-sampling into the conv's
//!   gather ([`SpiralConv::forward_up`]); cross-attention is the fused [`cross_attention`] op.
//!
//! Attention joins sit at the levels with at most `attention_max_vertices` (default 512)
//! vertices: with the narrow ICT face (6706, ~1677, ~420, ~105, ~27) that is levels 2 to 4,
//! and levels 0 and 1 use skip joins (a 6706^2 score matrix per frame would be 180 MB).
//!
//! Inputs are normalised by the caller; outputs are displacements in the same units.

use std::path::Path;
use std::sync::{Arc, OnceLock};

use candle_core::{DType, Device, Result as CandleResult, Tensor};
use candle_nn::{Linear, VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use super::linear_map::{IdentityCode, LinearMapError, identity_features};
use super::{DecoderError, IdentityFeatures, MeshDecoder, MovedPanels, Result};
use crate::face_model::DeformationTransfer;
use crate::mesh::rows3;
use crate::nn::init::seeded_var_builder;
use crate::nn::ops::{
    Panels, Precision, Term, cross_attention, cross_attention_joined, dense_linear, dense_matmul,
    linear, panel_matmul, wide_matmul,
};
use crate::nn::spiral_conv::{MeshHierarchy, SpiralConv};

/// Most frames whose frozen prior (a memory-bound pass over its direction matrices: 16 MB as
/// f32 panels, 8 as f16) runs beside the network's compute-bound levels rather than after them. Alternating rounds
/// of `examples/decode_profile` (2026-12-24, a 2-core AMD EPYC VM): beside took 14% less time
/// at 1 frame (6 of 6 rounds), 6 to 10% less at 2 (9 of 9), about 3% less at 4 (7 of 9) and
/// the same at 8, where the two passes contend for the caches (measured with f32 panels; with
/// f16 ones, beside up to 16 frames was no faster at 8 or 16 in `examples/decode_ab`).
const PRIOR_BESIDE_MAX_FRAMES: usize = 4;

/// The decoder variants of the paper's ablation (section 4, table of decoders).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    /// Landmark displacement only (S2D-like spiral decoder).
    S2d,
    /// + the landmark decomposition embedding (`lm_0` through `MLP_n`).
    S2dLmn,
    /// + the identity extractor and the identity-aware generator (`M_0`).
    S2dMeshn,
    /// Both: the full MIADNet.
    Miad,
    /// The full MIADNet learning the residual over a linear prior: a closed-form linear map
    /// from landmark displacements to vertex displacements (the `pca` decoder fitted on the
    /// same training frames, frozen), so `D_t = prior(delta lm_t) + MIADNet(...)`.
    MiadLp,
    /// Linear PCA model with ridge-fitted coefficients ([`super::pca::PcaDecoder`]).
    Pca,
}

impl Variant {
    pub const ALL: [Variant; 6] = [
        Variant::S2d,
        Variant::S2dLmn,
        Variant::S2dMeshn,
        Variant::Miad,
        Variant::MiadLp,
        Variant::Pca,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            Variant::S2d => "s2d",
            Variant::S2dLmn => "s2d-lmn",
            Variant::S2dMeshn => "s2d-meshn",
            Variant::Miad => "miad",
            Variant::MiadLp => "miad-lp",
            Variant::Pca => "pca",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|v| v.as_str() == s)
    }

    /// Whether `lm_0` enters through the landmark decomposition embedding.
    pub fn uses_landmark_decomposition(self) -> bool {
        matches!(self, Variant::S2dLmn | Variant::Miad | Variant::MiadLp)
    }

    /// Whether the neutral mesh enters through the identity extractor.
    pub fn uses_identity(self) -> bool {
        matches!(self, Variant::S2dMeshn | Variant::Miad | Variant::MiadLp)
    }

    /// Whether the network learns a residual over a frozen linear prior.
    pub fn uses_linear_prior(self) -> bool {
        self == Variant::MiadLp
    }
}

impl std::fmt::Display for Variant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Variant {
    type Err = DecoderError;
    fn from_str(s: &str) -> Result<Self> {
        Self::parse(s).ok_or_else(|| {
            DecoderError::Config(format!(
                "unknown decoder variant {s:?} (expected s2d, s2d-lmn, s2d-meshn, miad, miad-lp or pca)"
            ))
        })
    }
}

/// MIADNet hyper-parameters (goes into the bundle manifest).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct MiadConfig {
    pub variant: Variant,
    pub landmark_count: usize,
    /// Encoder channels, input first: `[3, 16, 32, 64, 128]` (one conv per level but the coarsest).
    pub encoder_filters: Vec<usize>,
    /// Decoder conv outputs per level, coarsest first: `[128, 64, 32, 32, 16]`.
    pub decoder_filters: Vec<usize>,
    /// Hidden width of `MLP_m` and `MLP_n`.
    pub mlp_hidden: usize,
    /// Levels with more vertices than this use a skip connection instead of cross-attention.
    pub attention_max_vertices: usize,
    /// Initial value of the learnable `lambda`.
    pub lambda_init: f64,
    /// `delta lm_t` is divided by this before `MLP_m` (the training set's RMS landmark
    /// displacement, so the network sees unit-scale inputs; 1 = no scaling).
    pub input_scale: f32,
    /// The last conv's output is multiplied by this to give `D_t` (the training set's RMS
    /// vertex displacement, or of the residual over the linear prior, so the network
    /// predicts unit-scale values; 1 = no scaling).
    pub output_scale: f32,
    /// Components of the linear prior (`miad-lp` only; 0 = no prior).
    pub prior_components: usize,
    /// Identity modes of the linear prior (`miad-lp` only; 0 = the same map for every face;
    /// see `linear_map::IdentityCode`).
    pub prior_identity_modes: usize,
    /// The prior's transferred share (`miad-lp` only; `None`: the one map for every face).
    pub prior_transfer: Option<PriorTransferConfig>,
}

/// The transferred share of a `miad-lp` prior: its blend weight and the size of the
/// template it is carried from (see [`TransferredMap`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PriorTransferConfig {
    /// `beta` in `D = (1 - beta) prior(x) + beta T(t)(x)`, in (0, 1].
    pub blend: f32,
    /// Triangles of the template (the generic face the map lives on).
    pub faces: usize,
}

impl Default for MiadConfig {
    fn default() -> Self {
        Self {
            variant: Variant::Miad,
            landmark_count: 68,
            encoder_filters: vec![3, 16, 32, 64, 128],
            decoder_filters: vec![128, 64, 32, 32, 16],
            mlp_hidden: 256,
            attention_max_vertices: 512,
            lambda_init: 0.5,
            input_scale: 1.0,
            output_scale: 1.0,
            prior_components: 0,
            prior_identity_modes: 0,
            prior_transfer: None,
        }
    }
}

impl MiadConfig {
    /// The default configuration for a variant.
    pub fn for_variant(variant: Variant) -> Self {
        Self {
            variant,
            ..Self::default()
        }
    }

    fn validate(&self, levels: usize) -> Result<()> {
        let bad = |m: String| Err(DecoderError::Config(m));
        if self.variant == Variant::Pca {
            return bad("the pca variant is a PcaDecoder, not a MiadNet".into());
        }
        if self.decoder_filters.len() != levels {
            return bad(format!(
                "decoder_filters has {} entries for {levels} levels",
                self.decoder_filters.len()
            ));
        }
        if self.variant.uses_identity() && self.encoder_filters.len() != levels {
            return bad(format!(
                "encoder_filters has {} entries for {levels} levels",
                self.encoder_filters.len()
            ));
        }
        if self.variant.uses_identity() && self.encoder_filters.first() != Some(&3) {
            return bad("encoder_filters must start with 3 (xyz)".into());
        }
        let all = self.decoder_filters.iter().chain(&self.encoder_filters);
        if all.copied().any(|c| c == 0) || self.mlp_hidden == 0 || self.landmark_count == 0 {
            return bad("every width must be positive".into());
        }
        match (self.variant.uses_linear_prior(), self.prior_components) {
            (true, 0) => return bad("the miad-lp variant needs prior_components > 0".into()),
            (false, k) if k > 0 => {
                return bad(format!(
                    "prior_components {k} given to the {} variant, which has no linear prior",
                    self.variant
                ));
            }
            _ => {}
        }
        if let Some(t) = self.prior_transfer
            && (self.prior_components == 0
                || self.prior_identity_modes > 0
                || !(t.blend > 0.0 && t.blend <= 1.0)
                || t.faces == 0)
        {
            return bad(format!(
                "prior_transfer {t:?} needs a prior without identity modes, a blend in (0, 1] and the template's triangles"
            ));
        }
        if self.prior_identity_modes > 0 && self.prior_components == 0 {
            return bad(format!(
                "prior_identity_modes {} given without a linear prior",
                self.prior_identity_modes
            ));
        }
        let positive = |x: f32| x.is_finite() && x > 0.0;
        if !positive(self.input_scale) || !positive(self.output_scale) {
            return bad(format!(
                "input_scale {} and output_scale {} must be finite and positive",
                self.input_scale, self.output_scale
            ));
        }
        Ok(())
    }
}

/// Linear -> ELU -> Linear.
#[derive(Debug, Clone)]
struct Mlp {
    first: Linear,
    second: Linear,
}

impl Mlp {
    fn new(vb: VarBuilder, input: usize, hidden: usize, output: usize) -> CandleResult<Self> {
        Ok(Self {
            first: candle_nn::linear(input, hidden, vb.pp("0"))?,
            second: candle_nn::linear(hidden, output, vb.pp("1"))?,
        })
    }

    fn forward(&self, x: &Tensor) -> CandleResult<Tensor> {
        linear(&self.second, &linear(&self.first, x)?.elu(1.0)?)
    }

    /// [`Self::forward`] of a frozen model, by [`dense_linear`]: no gradient.
    fn forward_dense(&self, x: &Tensor) -> CandleResult<Tensor> {
        dense_linear(&self.second, &self.hidden_dense(x)?)
    }

    /// The hidden layer `elu(x W_1^T + b_1)` of a frozen model, by [`dense_linear`].
    fn hidden_dense(&self, x: &Tensor) -> CandleResult<Tensor> {
        dense_linear(&self.first, x)?.elu(1.0)
    }

    /// [`Self::forward`] with the wide output layer split across the threads, from its weight
    /// as panels `second` ([`Panels::from_linear_weight_as`]); no gradient, and no candle
    /// matmul ([`crate::nn::ops::dense`]).
    fn forward_frozen(&self, x: &Tensor, second: &Panels) -> CandleResult<Tensor> {
        let h = self.hidden_dense(x)?;
        let bias: Vec<(f32, &Tensor)> = self.second.bias().map(|b| (1.0, b)).into_iter().collect();
        panel_matmul(&[(&h, second)], &bias)
    }
}

/// How a generator level joins identity features.
#[derive(Debug, Clone)]
enum Join {
    None,
    Skip,
    /// Cross-attention with the query projection `W_q`.
    Attention(Linear),
}

/// The MIADNet model (any of the four learned variants).
#[derive(Debug, Clone)]
pub struct MiadNet {
    config: MiadConfig,
    hierarchy: Arc<MeshHierarchy>,
    encoder: Vec<SpiralConv>,
    mlp_m: Mlp,
    mlp_n: Option<Mlp>,
    lambda: Option<Tensor>,
    /// Decoder convs and joins indexed by level (0 = finest).
    decoder: Vec<SpiralConv>,
    joins: Vec<Join>,
    output: SpiralConv,
    prior: Option<Box<LinearPrior>>,
    /// Inference only: the up-sampling convs run slot first (`SpiralConv::forward_up_frozen`),
    /// which has no backward. Set by [`Self::frozen`]; training never sets it.
    frozen: bool,
    /// How a frozen model stores the linear prior's direction matrices as panels (its own `B`
    /// and each neutral's transferred ones): [`Precision::F16`] unless set otherwise.
    prior_precision: Precision,
    /// How a frozen model stores the landmark MLP's output layer as panels:
    /// [`Precision::F16`] unless set otherwise.
    mlp_precision: Precision,
    /// A frozen model's frame-independent operands, made on its first decode (a fresh cell per
    /// [`Self::frozen`] / [`Self::set_frozen`]).
    inference: Arc<OnceLock<Arc<InferenceWeights>>>,
}

/// The operands a frozen decode derives from the weights alone, made once rather than in every
/// call (at batch 1, making the convs' transposed and regrouped weights into fresh buffers in
/// every call cost about a quarter of the call): per decoder level, what its conv (and
/// attention) needs. A snapshot: a frozen model's weights are not meant to change.
#[derive(Debug)]
struct InferenceWeights {
    levels: Vec<LevelWeights>,
    /// The landmark MLP's output layer as panels (`W^T`, 3.5 MB in the shipped bundle).
    mlp_out: Panels,
    /// The linear prior's own direction matrix `B` as panels (`miad-lp` only).
    prior_basis: Option<Panels>,
}

/// One decoder level's operands in [`InferenceWeights`].
#[derive(Debug)]
enum LevelWeights {
    /// An up-sampling conv on the slot-first path: the weight of its coarse input's channels,
    /// regrouped per slot (`SpiralConv::up_regrouped_weight`).
    UpRegrouped(Tensor),
    /// A gather-first conv: `W^T` (`SpiralConv::transposed_weight`) and, at an attention level,
    /// `W_q^T` made contiguous.
    Transposed {
        conv: Tensor,
        query_t: Option<Tensor>,
    },
    /// Operands made per call (a joined conv without up-sampling).
    PerCall,
}

/// The frozen linear prior of `miad-lp`: `D = ((x - mu_L) C) B + mu_M`, a reduced-rank
/// linear map in factored form (`C` `[3L', K]` the ridge solve, `B` `[K, 3V]` the output
/// directions), stored beside the network's weights under `prior.*`. `x` is the landmark
/// displacement `delta` (`3L' = 3L`) or, with identity modes, `delta (x) [1, c]` for the
/// neutral's identity code `c` (`3L' = 3L (M + 1)`, `prior.id_*`). On its own it is a decoder
/// too: what the network of a `miad-lp` model improves on.
#[derive(Debug, Clone)]
pub struct LinearPrior {
    lm_mean: Tensor,
    coef: Tensor,
    basis: Tensor,
    mesh_mean: Tensor,
    identity: Option<IdentityCode>,
    transfer: Option<TransferredMap>,
    landmarks: usize,
    vertices: usize,
}

/// The transferred share of a `miad-lp` prior. The one map of [`LinearPrior`] gives every
/// face the training identities' average response, yet the data's expressions are bent to
/// each identity's own triangles (ICT-4D makes them by deformation transfer; a studio's
/// character differs from the average face more). This second map `t(x) = ((x - mu_T) C_T)
/// B_T + mu_T,M` is fitted on the training displacements carried back onto the template by
/// deformation transfer (`face_model::transfer`); `encode` carries its `K + 1` output
/// directions onto the neutral the same way, once per neutral, and the prior becomes
/// `D = (1 - beta) prior(x) + beta T_neutral(t)(x)`. Stored under `prior.t_*`, the template
/// (normalised) and its triangles included, so the file alone defines the transfer.
#[derive(Clone)]
pub struct TransferredMap {
    blend: f32,
    lm_mean: Tensor,
    coef: Tensor,
    basis: Tensor,
    mesh_mean: Tensor,
    template: Tensor,
    faces: Tensor,
    /// Built from the tensors' values at the first use (after training installs them).
    transfer: Arc<std::sync::OnceLock<std::result::Result<Arc<DeformationTransfer>, String>>>,
}

impl std::fmt::Debug for TransferredMap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TransferredMap")
            .field("blend", &self.blend)
            .field("components", &self.coef.dims().get(1))
            .finish()
    }
}

/// The variable names of a prior's transferred map ([`TransferredMap`]).
pub const PRIOR_TRANSFER_VARS: [&str; 6] = [
    "prior.t_lm_mean",
    "prior.t_coef",
    "prior.t_basis",
    "prior.t_mesh_mean",
    "prior.t_template",
    "prior.t_faces",
];

/// Whether `name` is one of the transferred map's geometry tensors, which `bundle pack` keeps
/// f32 (f16 would round the template by ~0.03 mm and the triangle ids above 2048).
pub fn keeps_f32(name: &str) -> bool {
    name == PRIOR_TRANSFER_VARS[4] || name == PRIOR_TRANSFER_VARS[5]
}

impl TransferredMap {
    fn new(
        vb: &VarBuilder,
        landmarks: usize,
        vertices: usize,
        k: usize,
        cfg: PriorTransferConfig,
    ) -> Result<Self> {
        let zero = candle_nn::Init::Const(0.0);
        let (nl, nv) = (3 * landmarks, 3 * vertices);
        let v = PRIOR_TRANSFER_VARS;
        Ok(Self {
            blend: cfg.blend,
            lm_mean: vb.get_with_hints((1, nl), v[0], zero)?,
            coef: vb.get_with_hints((nl, k), v[1], zero)?,
            basis: vb.get_with_hints((k, nv), v[2], zero)?,
            mesh_mean: vb.get_with_hints((1, nv), v[3], zero)?,
            template: vb.get_with_hints((vertices, 3), v[4], zero)?,
            faces: vb.get_with_hints((cfg.faces, 3), v[5], zero)?,
            transfer: Default::default(),
        })
    }

    /// A standalone map from fitted parts (`[mu_T [1, 3L], C_T [3L, K], B_T [K, 3V], mu_T,M
    /// [1, 3V]]`), the normalised template it lives on and the blend.
    pub fn from_parts(
        parts: [Tensor; 4],
        template: &crate::mesh::Mesh,
        blend: f32,
    ) -> Result<Self> {
        let [lm_mean, coef, basis, mesh_mean] = parts;
        let v = template.vertices.len();
        let (nl, k) = coef.dims2()?;
        if basis.dims() != [k, 3 * v]
            || mesh_mean.dims() != [1, 3 * v]
            || lm_mean.dims() != [1, nl]
            || !(blend > 0.0 && blend <= 1.0)
        {
            return Err(DecoderError::Config(format!(
                "transferred map parts {:?} {:?} {:?} {:?} and blend {blend} do not fit a {v}-vertex template",
                lm_mean.dims(),
                coef.dims(),
                basis.dims(),
                mesh_mean.dims()
            )));
        }
        let dev = Device::Cpu;
        let flat: Vec<f32> = template.vertices.iter().flatten().copied().collect();
        let faces: Vec<f32> = template.faces.iter().flatten().map(|&i| i as f32).collect();
        Ok(Self {
            blend,
            lm_mean,
            coef,
            basis,
            mesh_mean,
            template: Tensor::from_vec(flat, (v, 3), &dev)?,
            faces: Tensor::from_vec(faces, (template.faces.len(), 3), &dev)?,
            transfer: Default::default(),
        })
    }

    fn deformation_transfer(&self) -> Result<Arc<DeformationTransfer>> {
        self.transfer
            .get_or_init(|| self.build_transfer().map_err(|e| e.to_string()))
            .clone()
            .map_err(|m| DecoderError::Config(format!("transferred prior: {m}")))
    }

    fn build_transfer(&self) -> Result<Arc<DeformationTransfer>> {
        let points = |t: &Tensor| -> Result<Vec<[f32; 3]>> {
            Ok(rows3(&t.flatten_all()?.to_vec1::<f32>()?))
        };
        let vertices = points(&self.template)?;
        let v = vertices.len();
        let faces: Vec<[u32; 3]> = self
            .faces
            .to_vec2::<f32>()?
            .iter()
            .map(|f| {
                let ok = f
                    .iter()
                    .all(|&i| i >= 0.0 && i.fract() == 0.0 && (i as usize) < v);
                ok.then(|| [f[0] as u32, f[1] as u32, f[2] as u32])
                    .ok_or_else(|| {
                        DecoderError::Config(format!(
                            "prior.t_faces holds a triangle {f:?} outside the {v}-vertex template"
                        ))
                    })
            })
            .collect::<Result<_>>()?;
        let mut shapes: Vec<Vec<[f32; 3]>> = self
            .basis
            .to_vec2::<f32>()?
            .iter()
            .map(|r| rows3(r))
            .collect();
        shapes.push(points(&self.mesh_mean)?);
        let mesh = crate::mesh::Mesh::new(vertices, faces);
        let dt = DeformationTransfer::new(&mesh, &shapes)
            .map_err(|e| DecoderError::Config(e.to_string()))?;
        Ok(Arc::new(dt))
    }

    /// The map's `K + 1` output rows carried onto `neutral` (`[1, V, 3]`) and scaled by the
    /// blend: `[K + 1, 3V]`, the directions then the mean.
    pub fn moved(&self, neutral: &Tensor) -> Result<Tensor> {
        let dt = self.deformation_transfer()?;
        let flat: Vec<f32> = neutral.flatten_all()?.to_vec1()?;
        let shapes = dt
            .transfer_all(&rows3(&flat))
            .map_err(|e| DecoderError::Input(format!("transferred prior: {e}")))?;
        let rows = shapes.len();
        let data: Vec<f32> = shapes
            .into_iter()
            .flatten()
            .flatten()
            .map(|x| x * self.blend)
            .collect();
        Ok(Tensor::from_vec(data, (rows, flat.len()), &Device::Cpu)?)
    }

    /// The coefficients `(x - mu_T) C_T` of `delta`, `[T, K]` (`frozen`: see
    /// [`map_coefficients`]).
    fn coefficients(&self, delta: &Tensor, frozen: bool) -> Result<Tensor> {
        map_coefficients(delta, &self.lm_mean, &self.coef, frozen)
    }
}

/// A factored map's coefficients `(x - mu) C`, `[T, K]`, with no gradient to `mu` or `C`;
/// `frozen` (a frozen decode), none to `x` either, and no candle matmul
/// ([`crate::nn::ops::dense`]).
fn map_coefficients(x: &Tensor, mean: &Tensor, coef: &Tensor, frozen: bool) -> Result<Tensor> {
    let centred = x.broadcast_sub(&mean.detach())?;
    Ok(match frozen {
        true => dense_matmul(&centred, coef)?,
        false => centred.matmul(&coef.detach())?,
    })
}

/// The variable names of the prior in a decoder's weights file.
pub const PRIOR_VARS: [&str; 4] = [
    "prior.lm_mean",
    "prior.coef",
    "prior.basis",
    "prior.mesh_mean",
];

/// The variable names of the prior's identity code (with identity modes only).
pub const PRIOR_IDENTITY_VARS: [&str; 2] = ["prior.id_mean", "prior.id_directions"];

impl LinearPrior {
    fn new(
        vb: &VarBuilder,
        landmarks: usize,
        vertices: usize,
        k: usize,
        modes: usize,
        transfer: Option<PriorTransferConfig>,
    ) -> Result<Self> {
        let zero = candle_nn::Init::Const(0.0);
        let (nl, nv) = (3 * landmarks * (modes + 1), 3 * vertices);
        let transfer = transfer
            .map(|cfg| TransferredMap::new(vb, landmarks, vertices, k, cfg))
            .transpose()?;
        let identity = match modes {
            0 => None,
            m => Some(IdentityCode {
                mean: vb.get_with_hints((1, nv), PRIOR_IDENTITY_VARS[0], zero)?,
                directions: vb.get_with_hints((nv, m), PRIOR_IDENTITY_VARS[1], zero)?,
            }),
        };
        Ok(Self {
            lm_mean: vb.get_with_hints((1, nl), "prior.lm_mean", zero)?,
            coef: vb.get_with_hints((nl, k), "prior.coef", zero)?,
            basis: vb.get_with_hints((k, nv), "prior.basis", zero)?,
            mesh_mean: vb.get_with_hints((1, nv), "prior.mesh_mean", zero)?,
            identity,
            transfer,
            landmarks,
            vertices,
        })
    }

    /// A standalone prior from fitted parts `[mu_L [1, 3L'], C [3L', K], B [K, 3V], mu_M [1, 3V]]`
    /// (the [`PRIOR_VARS`] order) and the identity code the inputs were built with (`3L' = 3L
    /// (M + 1)`), shapes checked.
    pub fn from_parts(parts: [Tensor; 4], identity: Option<IdentityCode>) -> Result<Self> {
        let [lm_mean, coef, basis, mesh_mean] = parts;
        let (nl, k) = coef.dims2()?;
        let (k2, nv) = basis.dims2()?;
        let groups = 1 + identity.as_ref().map_or(0, IdentityCode::modes);
        let code_fits = identity
            .as_ref()
            .is_none_or(|c| c.mean.dims() == [1, nv] && c.directions.dims() == [nv, groups - 1]);
        if k != k2
            || nl % (3 * groups) != 0
            || nv % 3 != 0
            || lm_mean.dims() != [1, nl]
            || mesh_mean.dims() != [1, nv]
            || !code_fits
        {
            return Err(DecoderError::Config(format!(
                "linear prior parts {:?} {:?} {:?} {:?} (identity modes {}) do not fit together",
                lm_mean.dims(),
                coef.dims(),
                basis.dims(),
                mesh_mean.dims(),
                groups - 1
            )));
        }
        Ok(Self {
            lm_mean,
            coef,
            basis,
            mesh_mean,
            identity,
            transfer: None,
            landmarks: nl / (3 * groups),
            vertices: nv / 3,
        })
    }

    /// This prior blended with a transferred map of the same landmarks and vertices.
    pub fn with_transfer(self, map: TransferredMap) -> Result<Self> {
        let fits = map.lm_mean.dims() == [1, 3 * self.landmarks]
            && map.mesh_mean.dims() == [1, 3 * self.vertices]
            && self.identity.is_none();
        if !fits {
            return Err(DecoderError::Config(
                "the transferred map does not fit this prior (or the prior has identity modes)"
                    .into(),
            ));
        }
        Ok(Self {
            transfer: Some(map),
            ..self
        })
    }

    /// The transferred share's output directions carried onto `neutral` (`[1, V, 3]`), for
    /// [`IdentityFeatures::prior_moved`]; `None` without one.
    pub fn moved(&self, neutral: &Tensor) -> Result<Option<Tensor>> {
        self.transfer.as_ref().map(|t| t.moved(neutral)).transpose()
    }

    /// Identity modes of the prior's input (0: the same map for every face).
    pub fn identity_modes(&self) -> usize {
        self.identity.as_ref().map_or(0, IdentityCode::modes)
    }

    /// `[T, 3L]` landmark displacements of the face `neutral` (`[1, V, 3]`, normalised units)
    /// -> `[T, 3V]` vertex displacements. The prior is frozen: its tensors are detached, so no
    /// gradient reaches them.
    fn forward(&self, delta: &Tensor, features: &IdentityFeatures) -> Result<Tensor> {
        self.forward_with(delta, features, None)
    }

    /// [`Self::forward`]; with `basis` (a frozen decoder's `B` as panels), from the direction
    /// matrices as panels: the neutral's carried ones from
    /// [`IdentityFeatures::prior_moved_panels`], else made now.
    fn forward_with(
        &self,
        delta: &Tensor,
        features: &IdentityFeatures,
        basis: Option<&Panels>,
    ) -> Result<Tensor> {
        let neutral = &features.neutral;
        let x = match &self.identity {
            None => delta.clone(),
            Some(code) => identity_features(delta, &code.code(neutral).map_err(prior_err)?)?,
        };
        let frozen = basis.is_some();
        let c = map_coefficients(&x, &self.lm_mean, &self.coef, frozen)?;
        let Some(map) = &self.transfer else {
            let mean = [(1.0, &self.mesh_mean)];
            return Ok(match basis {
                Some(panels) => panel_matmul(&[(&c, panels)], &mean)?,
                None => wide_matmul(&[Term::rows(&c, &self.basis)], &mean)?,
            });
        };
        let moved = || match &features.prior_moved {
            Some(m) => Ok(m.clone()),
            None => map.moved(neutral),
        };
        // (1 - b) (c B + mu_M) + (c_T [b B_T'] + [b mu_T']) in one pass over both direction
        // matrices (`moved` carries the blend b)
        let keep = 1.0 - map.blend;
        let c = (c * f64::from(keep))?;
        let c_t = map.coefficients(delta, frozen)?;
        let Some(basis) = basis else {
            let moved = moved()?;
            let k = map.coef.dim(1)?;
            let (moved_basis, moved_mean) = (moved.narrow(0, 0, k)?, moved.narrow(0, k, 1)?);
            let means = [(keep, &self.mesh_mean), (1.0, &moved_mean)];
            let terms = [Term::rows(&c, &self.basis), Term::rows(&c_t, &moved_basis)];
            return Ok(wide_matmul(&terms, &means)?);
        };
        let carried = match &features.prior_moved_panels {
            Some(carried) => carried.clone(),
            None => Arc::new(moved_panels(&moved()?, basis.precision())?),
        };
        let means = [(keep, &self.mesh_mean), (1.0, &carried.mean)];
        Ok(panel_matmul(
            &[(&c, basis), (&c_t, &carried.directions)],
            &means,
        )?)
    }
}

/// Carried directions `[K + 1, 3V]` as a frozen decode streams them: the `K` output directions
/// as panels in `precision`, and the mean row.
fn moved_panels(moved: &Tensor, precision: Precision) -> Result<MovedPanels> {
    let k = moved.dim(0)?.saturating_sub(1);
    let directions = moved.narrow(0, 0, k)?;
    let directions = panels_or_f32(precision, "prior.moved", |p| {
        Panels::from_rows_as(&directions, p)
    })?;
    Ok(MovedPanels {
        directions,
        mean: moved.narrow(0, k, 1)?.contiguous()?,
    })
}

/// `make(precision)`, or `make(F32)` where a value does not fit `precision` (f16 tops out at
/// 65,504): such a model still decodes, exactly, at the f32 panels' speed.
fn panels_or_f32(
    precision: Precision,
    what: &str,
    make: impl Fn(Precision) -> CandleResult<Panels>,
) -> Result<Panels> {
    match make(precision) {
        Ok(panels) => Ok(panels),
        Err(e) if precision != Precision::F32 => {
            tracing::warn!(matrix = what, error = %e, "keeping these panels f32");
            Ok(make(Precision::F32)?)
        }
        Err(e) => Err(e.into()),
    }
}

fn prior_err(e: LinearMapError) -> DecoderError {
    DecoderError::Input(format!("linear prior: {e}"))
}

impl MiadNet {
    /// Builds the model, creating or loading its variables under `vb`.
    pub fn new(config: MiadConfig, hierarchy: Arc<MeshHierarchy>, vb: VarBuilder) -> Result<Self> {
        let levels = hierarchy.level_count();
        config.validate(levels)?;
        let top = levels - 1;
        let identity = config.variant.uses_identity();
        let enc_ch = encoder_channels(&config.encoder_filters);
        let mut encoder = Vec::new();
        if identity {
            for i in 0..top {
                let (c_in, c_out) = (config.encoder_filters[i], config.encoder_filters[i + 1]);
                encoder.push(SpiralConv::new(
                    vb.pp(format!("enc.{i}")),
                    hierarchy.level(i).clone(),
                    c_in,
                    c_out,
                    true,
                )?);
            }
        }
        let lm_dim = config.landmark_count * 3;
        let z_dim = hierarchy.level(top).vertex_count() * config.decoder_filters[0];
        let mlp_m = Mlp::new(vb.pp("mlp_m"), lm_dim, config.mlp_hidden, z_dim)?;
        let (mlp_n, lambda) = if config.variant.uses_landmark_decomposition() {
            let mlp = Mlp::new(vb.pp("mlp_n"), lm_dim, config.mlp_hidden, z_dim)?;
            let lambda =
                vb.get_with_hints(1, "lambda", candle_nn::Init::Const(config.lambda_init))?;
            (Some(mlp), Some(lambda))
        } else {
            (None, None)
        };
        let mut decoder = Vec::with_capacity(levels);
        let mut joins = Vec::with_capacity(levels);
        for level in 0..levels {
            let k = top - level; // position in decoder_filters (coarsest first)
            let c_de = if level == top {
                config.decoder_filters[0]
            } else {
                config.decoder_filters[k - 1]
            };
            let vertices = hierarchy.level(level).vertex_count();
            let identity_channels = enc_ch.get(level).copied().unwrap_or(0);
            let join = match identity {
                false => Join::None,
                true if vertices <= config.attention_max_vertices => {
                    let wq = candle_nn::linear_no_bias(
                        c_de,
                        identity_channels,
                        vb.pp(format!("att.{level}")),
                    )?;
                    Join::Attention(wq)
                }
                true => Join::Skip,
            };
            let c_in = c_de + if identity { identity_channels } else { 0 };
            let index = hierarchy.level(level).clone();
            decoder.push(SpiralConv::new(
                vb.pp(format!("dec.{level}")),
                index,
                c_in,
                config.decoder_filters[k],
                true,
            )?);
            joins.push(join);
        }
        let last = config.decoder_filters[top];
        let output = SpiralConv::new(vb.pp("out"), hierarchy.level(0).clone(), last, 3, false)?;
        let prior = match config.prior_components {
            0 => None,
            k => Some(Box::new(LinearPrior::new(
                &vb,
                config.landmark_count,
                hierarchy.level(0).vertex_count(),
                k,
                config.prior_identity_modes,
                config.prior_transfer,
            )?)),
        };
        Ok(Self {
            config,
            hierarchy,
            encoder,
            mlp_m,
            mlp_n,
            lambda,
            decoder,
            joins,
            output,
            prior,
            frozen: false,
            prior_precision: Precision::F16,
            mlp_precision: Precision::F16,
            inference: Arc::default(),
        })
    }

    /// The same model for inference only: the up-sampling convs of levels without attention
    /// apply their weights to the coarse rows before up-sampling (the same outputs up to float
    /// rounding, about 4x fewer FLOPs at those levels); no gradient flows through them.
    pub fn frozen(self) -> Self {
        Self {
            frozen: true,
            inference: Arc::default(),
            ..self
        }
    }

    /// The same model with a frozen decode's prior directions stored in `precision`
    /// ([`Precision::F16`] by default: half the bytes to stream at small batches, each value
    /// rounded to 11 significant bits; [`Precision::F32`] keeps them exact).
    pub fn with_prior_precision(self, precision: Precision) -> Self {
        Self {
            prior_precision: precision,
            inference: Arc::default(),
            ..self
        }
    }

    /// The same model with a frozen decode's landmark-MLP output layer (`[256, 3456]` in the
    /// shipped bundle) stored as panels in `precision` ([`Precision::F16`] by default).
    pub fn with_mlp_precision(self, precision: Precision) -> Self {
        Self {
            mlp_precision: precision,
            inference: Arc::default(),
            ..self
        }
    }

    /// [`Self::with_prior_precision`] and [`Self::with_mlp_precision`] both in `precision`:
    /// every matrix a frozen decode streams.
    pub fn with_decode_precision(self, precision: Precision) -> Self {
        self.with_prior_precision(precision)
            .with_mlp_precision(precision)
    }

    /// How a frozen decode stores the prior's directions.
    pub fn prior_precision(&self) -> Precision {
        self.prior_precision
    }

    /// How a frozen decode stores the landmark MLP's output layer.
    pub fn mlp_precision(&self) -> Precision {
        self.mlp_precision
    }

    /// The coarsest precision a frozen decode streams a matrix in: [`Precision::F16`] if the
    /// prior's directions or the MLP's output layer are f16 panels, else [`Precision::F32`].
    pub fn decode_precision(&self) -> Precision {
        match (self.prior_precision, self.mlp_precision) {
            (Precision::F32, Precision::F32) => Precision::F32,
            _ => Precision::F16,
        }
    }

    /// Whether the model is [`Self::frozen`].
    pub fn is_frozen(&self) -> bool {
        self.frozen
    }

    /// Freeze or thaw in place (thawed: the training path, e.g. to compare the two).
    pub fn set_frozen(&mut self, frozen: bool) {
        self.frozen = frozen;
        self.inference = Arc::default();
    }

    /// A frozen model's [`InferenceWeights`], made on the first call; `None` unfrozen.
    fn inference_weights(&self) -> Result<Option<Arc<InferenceWeights>>> {
        if !self.frozen {
            return Ok(None);
        }
        if let Some(w) = self.inference.get() {
            return Ok(Some(w.clone()));
        }
        let made = Arc::new(self.make_inference_weights()?);
        // two first calls racing make the same values; either is kept
        Ok(Some(self.inference.get_or_init(|| made).clone()))
    }

    fn make_inference_weights(&self) -> Result<InferenceWeights> {
        let top = self.hierarchy.level_count() - 1;
        let levels = (0..=top)
            .map(|level| {
                let conv = &self.decoder[level];
                let upsample = level < top;
                Ok(match (&self.joins[level], upsample) {
                    _ if self.conv_runs_per_call(level) => LevelWeights::PerCall,
                    (join, true) if !matches!(join, Join::Attention(_)) => {
                        let c_x = conv.in_channels() - self.identity_channels_joined(level);
                        let map = self.hierarchy.up_spiral(level);
                        LevelWeights::UpRegrouped(conv.up_regrouped_weight(map, c_x)?)
                    }
                    (join, _) => LevelWeights::Transposed {
                        conv: conv.transposed_weight()?,
                        query_t: match join {
                            Join::Attention(wq) => Some(wq.weight().t()?.contiguous()?),
                            _ => None,
                        },
                    },
                })
            })
            .collect::<Result<_>>()?;
        Ok(InferenceWeights {
            levels,
            mlp_out: panels_or_f32(self.mlp_precision, "mlp_m.1.weight", |p| {
                Panels::from_linear_weight_as(self.mlp_m.second.weight(), p)
            })?,
            prior_basis: self
                .prior
                .as_ref()
                .map(|p| {
                    panels_or_f32(self.prior_precision, "prior.basis", |precision| {
                        Panels::from_rows_as(&p.basis, precision)
                    })
                })
                .transpose()?,
        })
    }

    /// Input channels of `level`'s decoder conv that come from the identity features.
    fn identity_channels_joined(&self, level: usize) -> usize {
        match self.joins[level] {
            Join::None => 0,
            _ => self.identity_channels(level),
        }
    }

    /// A freshly initialised model and its variables, drawn from seed 0 ([`Self::fresh_seeded`]).
    pub fn fresh(config: MiadConfig, hierarchy: Arc<MeshHierarchy>) -> Result<(Self, VarMap)> {
        Self::fresh_seeded(config, hierarchy, 0)
    }

    /// A freshly initialised model and its variables: the same `seed` gives the same weights.
    pub fn fresh_seeded(
        config: MiadConfig,
        hierarchy: Arc<MeshHierarchy>,
        seed: u64,
    ) -> Result<(Self, VarMap)> {
        let (varmap, vb) = seeded_var_builder(seed, DType::F32, &Device::Cpu);
        let model = Self::new(config, hierarchy, vb)?;
        Ok((model, varmap))
    }

    /// A model with weights read from a safetensors file written by [`Self::save`], or that
    /// file with its tensors stored f16 (`bundle pack --weights-dtype f16`): every tensor is
    /// upcast to the variable's f32. Each variable must be in the file with its shape.
    pub fn load(
        config: MiadConfig,
        hierarchy: Arc<MeshHierarchy>,
        path: &Path,
    ) -> Result<(Self, VarMap)> {
        let (model, varmap) = Self::fresh(config, hierarchy)?;
        let file = candle_core::safetensors::load(path, &Device::Cpu)?;
        let vars = varmap
            .data()
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        for (name, var) in vars.iter() {
            let t = file.get(name).ok_or_else(|| {
                candle_core::Error::Msg(format!("{}: missing tensor {name:?}", path.display()))
            })?;
            var.set(&t.to_dtype(var.dtype())?).map_err(|e| {
                candle_core::Error::Msg(format!("error setting {name} from {path:?}: {e}"))
            })?;
        }
        drop(vars);
        Ok((model, varmap))
    }

    /// Writes the model's variables (safetensors).
    pub fn save(varmap: &VarMap, path: &Path) -> Result<()> {
        Ok(varmap.save(path)?)
    }

    pub fn config(&self) -> &MiadConfig {
        &self.config
    }

    pub fn hierarchy(&self) -> &Arc<MeshHierarchy> {
        &self.hierarchy
    }

    /// FLOPs (2 per multiply-add) of [`MeshDecoder::decode`] that grow with the frames: the
    /// decoder convs (over the decoder channels only at skip-joined levels, whose identity share
    /// `encode` computes once per sequence), the cross-attention, the landmark MLP and the linear
    /// prior. The gathers' interpolation weights (up-sampling, spirals) are not counted.
    pub fn decode_flops_per_frame(&self) -> usize {
        self.per_frame_flops(self.frozen)
    }

    /// [`Self::decode_flops_per_frame`] of the layers' maths as written, every conv a gather then
    /// a dense product over the fine rows (what an unfrozen model, or a plain ONNX graph, does).
    pub fn dense_decode_flops_per_frame(&self) -> usize {
        self.per_frame_flops(false)
    }

    fn per_frame_flops(&self, slot_first: bool) -> usize {
        let top = self.hierarchy.level_count() - 1;
        let convs: usize = self
            .decoder
            .iter()
            .zip(&self.joins)
            .enumerate()
            .map(|(level, (conv, join))| {
                let own = match join {
                    Join::Skip => conv.in_channels() - self.identity_channels(level),
                    Join::None | Join::Attention(_) => conv.in_channels(),
                };
                match join {
                    Join::None | Join::Skip if slot_first && level < top => {
                        conv.flops_up_frozen(self.hierarchy.up_spiral(level), own)
                    }
                    _ => conv.flops_of_channels(own),
                }
            })
            .sum::<usize>()
            + match slot_first {
                true => self.output.flops_frozen(),
                false => self.output.flops_per_frame(),
            };
        let attention: usize = self
            .joins
            .iter()
            .enumerate()
            .map(|(level, join)| match join {
                Join::Attention(wq) => {
                    let v = self.hierarchy.level(level).vertex_count();
                    let (d, c) = wq.weight().dims2().unwrap_or((0, 0));
                    2 * v * c * d + 4 * v * v * d
                }
                Join::None | Join::Skip => 0,
            })
            .sum();
        let shares = 1 + usize::from(self.config.prior_transfer.is_some());
        let prior = shares
            * self.config.prior_components
            * 2
            * (self.landmark_dim() * (self.config.prior_identity_modes + 1)
                + 3 * self.hierarchy.level(0).vertex_count());
        convs + attention + self.mlp_flops() + prior
    }

    /// FLOPs done once per sequence (per neutral): the identity encoder's convs, the skip-joined
    /// decoder convs' identity shares, and the neutral-landmark MLP of the landmark
    /// decomposition (`mlp_n`, paid once per decode call). The pooling gathers are not counted.
    pub fn encode_flops(&self) -> usize {
        let encoder: usize = self.encoder.iter().map(SpiralConv::flops_per_frame).sum();
        let skip_shares: usize = self
            .decoder
            .iter()
            .zip(&self.joins)
            .enumerate()
            .map(|(level, (conv, join))| match join {
                Join::Skip => conv.flops_of_channels(self.identity_channels(level)),
                Join::None | Join::Attention(_) => 0,
            })
            .sum();
        let mlp_n = if self.mlp_n.is_some() {
            self.mlp_flops()
        } else {
            0
        };
        encoder + skip_shares + mlp_n
    }

    /// FLOPs of one landmark MLP (204 -> hidden -> the coarsest level's features) per row.
    fn mlp_flops(&self) -> usize {
        let z_dim = self
            .hierarchy
            .level(self.hierarchy.level_count() - 1)
            .vertex_count()
            * self.config.decoder_filters[0];
        2 * (self.landmark_dim() * self.config.mlp_hidden + self.config.mlp_hidden * z_dim)
    }

    fn landmark_dim(&self) -> usize {
        self.config.landmark_count * 3
    }

    /// Channels of `F_en` joined at `level` (0 for variants without the identity extractor).
    fn identity_channels(&self, level: usize) -> usize {
        if !self.config.variant.uses_identity() {
            return 0;
        }
        encoder_channels(&self.config.encoder_filters)
            .get(level)
            .copied()
            .unwrap_or(0)
    }

    /// The linear prior alone as a decoder (`miad-lp` only): what the network improves on.
    pub fn prior_only(&self) -> Option<&LinearPrior> {
        self.prior.as_deref()
    }

    /// Decodes and also returns the generator's feature map at every level (index = level,
    /// `[T, V_i, decoder channels]`), for inspection and tests.
    pub fn decode_with_levels(
        &self,
        features: &IdentityFeatures,
        delta_lm: &Tensor,
        lm0: &Tensor,
    ) -> Result<(Tensor, Vec<Tensor>)> {
        let levels = self.hierarchy.level_count();
        let (delta, lm0) = self.flatten_landmarks(delta_lm, lm0)?;
        if self.config.variant.uses_identity() && features.levels.len() != levels {
            return Err(DecoderError::Input(format!(
                "identity features have {} levels, the {} variant needs {levels} (use this model's encode)",
                features.levels.len(),
                self.config.variant
            )));
        }
        let frames = delta.dim(0)?;
        let inference = self.inference_weights()?;
        let inference = inference.as_deref();
        let prior = || match &self.prior {
            Some(p) => {
                let _span = tracing::trace_span!("decode.prior").entered();
                // frozen, every frame count streams the panels: f16 ones were faster than
                // row-major at every count measured (to 32 frames), f32 ones slower at 2 and 3
                // frames (docs/performance.md), but a frozen neutral carries no row-major
                // directions, and one kernel at every count keeps a frame's values independent
                // of its chunk
                let basis = inference.and_then(|w| w.prior_basis.as_ref());
                p.forward_with(&delta, features, basis).map(Some)
            }
            None => Ok(None),
        };
        let network = || self.network(features, &delta, &lm0, inference);
        let (prior, network) = match (self.frozen, self.prior.is_some()) {
            (true, true) if frames <= PRIOR_BESIDE_MAX_FRAMES => rayon::join(prior, network),
            _ => (prior(), network()),
        };
        let (mut out, trace) = network?;
        if let Some(prior) = prior? {
            let v = self.hierarchy.level(0).vertex_count();
            out = (out + prior.reshape((frames, v, 3))?)?;
        }
        Ok((out, trace))
    }

    /// The network's share of a decode (everything but the linear prior): `[T, V, 3]` and the
    /// generator's feature map at every level; a frozen model's operands made once in
    /// `inference`.
    fn network(
        &self,
        features: &IdentityFeatures,
        delta: &Tensor,
        lm0: &Tensor,
        inference: Option<&InferenceWeights>,
    ) -> Result<(Tensor, Vec<Tensor>)> {
        let levels = self.hierarchy.level_count();
        let top = levels - 1;
        let frames = delta.dim(0)?;
        let delta = scaled(delta.clone(), 1.0 / f64::from(self.config.input_scale))?;
        let mlp_span = tracing::trace_span!("decode.mlp").entered();
        // frozen, from panels at every frame count, like the prior: a frame's values do not
        // depend on the chunk it is decoded in
        let mut z = match inference {
            Some(w) => self.mlp_m.forward_frozen(&delta, &w.mlp_out)?,
            None => self.mlp_m.forward(&delta)?,
        };
        if let Some(part) = self.landmark_part(features, lm0)? {
            z = z.broadcast_add(&part)?;
        }
        let v_top = self.hierarchy.level(top).vertex_count();
        let mut x = z.reshape((frames, v_top, self.config.decoder_filters[0]))?;
        drop(mlp_span);
        let mut trace = vec![None; levels];
        for level in (0..levels).rev() {
            let _span = tracing::trace_span!("decode.level", level).entered();
            let prepared = inference.and_then(|w| w.levels.get(level));
            x = match prepared {
                Some(prepared) => self.frozen_level(level, &x, prepared, features)?,
                None => self.generator_level(level, &x, level < top, features)?,
            };
            trace[level] = Some(x.clone());
        }
        let _span = tracing::trace_span!("decode.output").entered();
        let output = match self.frozen {
            true => self.output.forward_frozen(&x)?,
            false => self.output.forward(&x)?,
        };
        let out = scaled(output, f64::from(self.config.output_scale))?;
        Ok((out, trace.into_iter().flatten().collect()))
    }

    /// Up-samples `x` from the next coarser level (if `upsample`), joins the identity
    /// features at `level` and applies that level's decoder conv. Without attention the
    /// up-sampling is fused into the conv's gather ([`SpiralConv::forward_up`]).
    fn generator_level(
        &self,
        level: usize,
        x: &Tensor,
        upsample: bool,
        features: &IdentityFeatures,
    ) -> Result<Tensor> {
        let conv = &self.decoder[level];
        let c_de = x.dim(2)?;
        let up_spiral = upsample.then(|| self.hierarchy.up_spiral(level));
        let up = |x: &Tensor, map, identity: Option<&Tensor>| match self.frozen {
            true => conv.forward_up_frozen(x, map, identity),
            false => conv.forward_up(x, map, identity),
        };
        let y = match (&self.joins[level], up_spiral) {
            (Join::None, Some(map)) => up(x, map, None)?,
            (Join::None, None) => conv.forward(x)?,
            (Join::Skip, up_spiral) => {
                let identity = self.skip_part(level, c_de, features)?;
                match up_spiral {
                    Some(map) => up(x, map, Some(&identity))?,
                    None => conv.forward_joined(x, &identity)?,
                }
            }
            (Join::Attention(wq), _) => {
                let (rows, f_en, (frames, vertices)) =
                    self.attention_rows(level, x, upsample, features)?;
                let d = f_en.dim(1)?;
                let attention = tracing::trace_span!("decode.attention", level).entered();
                let joined = match self.frozen {
                    // inference: W_q^T made contiguous (the product packed its strided
                    // columns one float at a time), the attended rows written beside x
                    true => {
                        let q = dense_matmul(&rows, &wq.weight().t()?.contiguous()?)?; // [T*V, d]
                        cross_attention_joined(&rows, &q, &f_en)?
                    }
                    false => {
                        let q = linear(wq, &rows)?; // [T*V, d]
                        // softmax(q F_en^T / sqrt(d)) F_en, fused per block of queries
                        let attended = cross_attention(&q, &f_en)?; // [T*V, d]
                        Tensor::cat(&[&rows, &attended], 1)?
                    }
                };
                drop(attention);
                conv.forward(&joined.reshape((frames, vertices, c_de + d))?)?
            }
        };
        Ok(y)
    }

    /// [`Self::generator_level`] of a frozen model, from operands made once (`prepared`): the
    /// same values.
    fn frozen_level(
        &self,
        level: usize,
        x: &Tensor,
        prepared: &LevelWeights,
        features: &IdentityFeatures,
    ) -> Result<Tensor> {
        let conv = &self.decoder[level];
        let upsample = level + 1 < self.hierarchy.level_count();
        match (prepared, &self.joins[level]) {
            (LevelWeights::UpRegrouped(w_r), join) if upsample => {
                let map = self.hierarchy.up_spiral(level);
                let bias = match join {
                    Join::Skip => Some(self.skip_bias(level, x.dim(2)?, features)?),
                    _ => None,
                };
                Ok(conv.forward_up_regrouped(x, map, w_r, bias.as_ref())?)
            }
            (LevelWeights::Transposed { conv: w_t, query_t }, join) => {
                let joined = match (join, query_t) {
                    (Join::Attention(_), Some(wq_t)) => {
                        let (rows, f_en, (frames, vertices)) =
                            self.attention_rows(level, x, upsample, features)?;
                        let _attention = tracing::trace_span!("decode.attention", level).entered();
                        let q = dense_matmul(&rows, wq_t)?; // [T*V, d]
                        let joined = cross_attention_joined(&rows, &q, &f_en)?;
                        joined.reshape((frames, vertices, rows.dim(1)? + f_en.dim(1)?))?
                    }
                    (Join::None, None) if !upsample => x.clone(),
                    _ => return self.generator_level(level, x, upsample, features),
                };
                Ok(conv.forward_transposed(&joined, w_t)?)
            }
            _ => self.generator_level(level, x, upsample, features),
        }
    }

    /// What an attention level attends from: `x` (up-sampled when `upsample`) as rows
    /// `[T*V, C]`, the level's identity features `F_en` `[V, d]`, and `(T, V)`.
    fn attention_rows(
        &self,
        level: usize,
        x: &Tensor,
        upsample: bool,
        features: &IdentityFeatures,
    ) -> Result<(Tensor, Tensor, (usize, usize))> {
        let x = match upsample {
            true => self.hierarchy.up(level).forward(x)?,
            false => x.clone(),
        };
        let f_en = features.levels[level].squeeze(0)?;
        let (frames, vertices, c_de) = x.dims3()?;
        Ok((
            x.reshape((frames * vertices, c_de))?,
            f_en,
            (frames, vertices),
        ))
    }

    /// A skip-joined conv's whole per-vertex bias at `level` (`c_x` decoder channels): the
    /// one the features carry, else its identity share plus the conv's bias, made now.
    fn skip_bias(&self, level: usize, c_x: usize, features: &IdentityFeatures) -> Result<Tensor> {
        if let Some(Some(bias)) = features.skip_biases.get(level) {
            return Ok(bias.clone());
        }
        let part = self.skip_part(level, c_x, features)?;
        Ok(self.decoder[level].joined_bias(&part)?)
    }

    /// A skip-joined conv's identity share at `level` (`c_x` decoder channels before the
    /// identity ones): the one the features carry, else computed now.
    fn skip_part(&self, level: usize, c_x: usize, features: &IdentityFeatures) -> Result<Tensor> {
        if let Some(Some(part)) = features.skip_parts.get(level) {
            return Ok(part.clone());
        }
        let conv = &self.decoder[level];
        Ok(conv.linear_part(&features.levels[level], c_x..conv.in_channels())?)
    }

    /// `lambda * MLP_n(lm0)` (`[1, z]`) of the landmark decomposition: the one `features` carry
    /// when it was bound to these same `lm0` values, else computed now; `None` for variants
    /// without the decomposition.
    fn landmark_part(&self, features: &IdentityFeatures, lm0: &Tensor) -> Result<Option<Tensor>> {
        let (Some(mlp_n), Some(lambda)) = (&self.mlp_n, &self.lambda) else {
            return Ok(None);
        };
        if let Some((bound, part)) = &features.landmark_part
            && bound.flatten_all()?.to_vec1::<f32>()? == lm0.flatten_all()?.to_vec1::<f32>()?
        {
            return Ok(Some(part.clone()));
        }
        let part = match self.frozen {
            true => mlp_n.forward_dense(lm0)?,
            false => mlp_n.forward(lm0)?,
        };
        Ok(Some(part.broadcast_mul(lambda)?))
    }

    /// The skip-join shares of the decoder convs for encoder maps `levels`.
    fn skip_parts(&self, levels: &[Tensor]) -> Result<Vec<Option<Tensor>>> {
        self.joins
            .iter()
            .enumerate()
            .map(|(level, join)| match (join, levels.get(level)) {
                (Join::Skip, Some(f_en)) => {
                    let conv = &self.decoder[level];
                    let c_en = f_en.dim(2)?;
                    let part =
                        conv.linear_part(f_en, conv.in_channels() - c_en..conv.in_channels())?;
                    Ok(Some(part))
                }
                _ => Ok(None),
            })
            .collect()
    }

    /// Whether a frozen decode runs `level`'s conv as the training path does, with no operands
    /// made once ([`LevelWeights::PerCall`]): a skip join at the top level, which has no
    /// up-sampling to fuse.
    fn conv_runs_per_call(&self, level: usize) -> bool {
        matches!(self.joins[level], Join::Skip) && level + 1 == self.hierarchy.level_count()
    }

    /// The skip shares a frozen decode reads as they are: those of the levels whose conv runs
    /// per call ([`Self::conv_runs_per_call`]); every other skip level reads its whole bias.
    /// Keeping the rest was 0.64 MB per cached neutral of the shipped model.
    fn per_call_skip_parts(&self, parts: Vec<Option<Tensor>>) -> Vec<Option<Tensor>> {
        parts
            .into_iter()
            .enumerate()
            .map(|(level, part)| part.filter(|_| self.conv_runs_per_call(level)))
            .collect()
    }

    /// Each skip-joined conv's identity share for `features` (`[1, V_i, C_out]` at a skip
    /// level, `None` elsewhere), from its encoder maps: what a thawed `encode` carries in
    /// [`IdentityFeatures::skip_parts`] (a frozen one keeps the whole biases instead).
    pub fn skip_shares(&self, features: &IdentityFeatures) -> Result<Vec<Option<Tensor>>> {
        self.skip_parts(&features.levels)
    }

    /// Each skip share plus its conv's bias ([`IdentityFeatures::skip_biases`]).
    fn skip_biases(&self, skip_parts: &[Option<Tensor>]) -> Result<Vec<Option<Tensor>>> {
        skip_parts
            .iter()
            .zip(&self.decoder)
            .map(|(part, conv)| part.as_ref().map(|p| conv.joined_bias(p)).transpose())
            .collect::<CandleResult<_>>()
            .map_err(Into::into)
    }

    /// `[T,68,3]|[T,204]` and `[68,3]|[1,68,3]|[204]|[1,204]` -> `[T,204]`, `[1,204]`.
    fn flatten_landmarks(&self, delta_lm: &Tensor, lm0: &Tensor) -> Result<(Tensor, Tensor)> {
        let n = self.config.landmark_count * 3;
        let frames = delta_lm.dims().first().copied().unwrap_or(0);
        if frames == 0 || delta_lm.elem_count() != frames * n {
            return Err(DecoderError::Input(format!(
                "delta landmarks must be [T, {}, 3] with T >= 1, got {:?}",
                self.config.landmark_count,
                delta_lm.dims()
            )));
        }
        if lm0.elem_count() != n {
            return Err(DecoderError::Input(format!(
                "neutral landmarks must be [{}, 3], got {:?}",
                self.config.landmark_count,
                lm0.dims()
            )));
        }
        Ok((delta_lm.reshape((frames, n))?, lm0.reshape((1, n))?))
    }

    fn neutral_tensor(&self, neutral: &Tensor) -> Result<Tensor> {
        let v = self.hierarchy.level(0).vertex_count();
        if neutral.elem_count() != v * 3 || neutral.dims().last() != Some(&3) {
            return Err(DecoderError::Input(format!(
                "neutral must be [{v}, 3], got {:?}",
                neutral.dims()
            )));
        }
        Ok(neutral.reshape((1, v, 3))?)
    }
}

impl MeshDecoder for MiadNet {
    fn vertex_count(&self) -> usize {
        self.hierarchy.level(0).vertex_count()
    }

    fn encode(&self, neutral: &Tensor) -> Result<IdentityFeatures> {
        let neutral = self.neutral_tensor(neutral)?;
        let mut levels = Vec::new();
        if self.config.variant.uses_identity() {
            let mut x = neutral.clone();
            for (i, conv) in self.encoder.iter().enumerate() {
                x = conv.forward(&x)?;
                if i == 0 {
                    levels.push(x.clone());
                }
                x = self.hierarchy.down(i).forward(&x)?;
                levels.push(x.clone());
            }
        }
        let skip_parts = self.skip_parts(&levels)?;
        // frozen, a skip join's decode reads its whole bias; its identity share alone only
        // where the level is made per call (a skip join at the top level)
        let (skip_parts, skip_biases) = match self.frozen {
            true => {
                let biases = self.skip_biases(&skip_parts)?;
                (self.per_call_skip_parts(skip_parts), biases)
            }
            false => (skip_parts, Vec::new()),
        };
        let moved = match &self.prior {
            Some(p) => p.moved(&neutral)?,
            None => None,
        };
        // frozen, the panels alone: the row-major copy (8 MB for the shipped prior) would only
        // sit in the feature caches
        let (prior_moved, prior_moved_panels) = match (moved, self.frozen) {
            (Some(moved), true) => (
                None,
                Some(Arc::new(moved_panels(&moved, self.prior_precision)?)),
            ),
            (moved, _) => (moved, None),
        };
        Ok(IdentityFeatures {
            neutral,
            levels,
            skip_parts,
            skip_biases,
            landmark_part: None,
            prior_moved,
            prior_moved_panels,
        })
    }

    fn bind_landmarks(&self, features: IdentityFeatures, lm0: &Tensor) -> Result<IdentityFeatures> {
        let n = self.config.landmark_count * 3;
        if lm0.elem_count() != n {
            return Err(DecoderError::Input(format!(
                "neutral landmarks must be [{}, 3], got {:?}",
                self.config.landmark_count,
                lm0.dims()
            )));
        }
        let lm0 = lm0.reshape((1, n))?;
        let part = self.landmark_part(&features, &lm0)?;
        Ok(IdentityFeatures {
            landmark_part: part.map(|p| (lm0, p)),
            ..features
        })
    }

    fn decode(
        &self,
        features: &IdentityFeatures,
        delta_lm: &Tensor,
        lm0: &Tensor,
    ) -> Result<Tensor> {
        Ok(self.decode_with_levels(features, delta_lm, lm0)?.0)
    }
}

impl MeshDecoder for LinearPrior {
    fn vertex_count(&self) -> usize {
        self.vertices
    }

    fn encode(&self, neutral: &Tensor) -> Result<IdentityFeatures> {
        let mut features = IdentityFeatures::neutral_only(neutral, self.vertices)?;
        features.prior_moved = self.moved(&features.neutral)?;
        Ok(features)
    }

    fn decode(
        &self,
        features: &IdentityFeatures,
        delta_lm: &Tensor,
        lm0: &Tensor,
    ) -> Result<Tensor> {
        let nl = 3 * self.landmarks;
        let frames = delta_lm.dims().first().copied().unwrap_or(0);
        if frames == 0 || delta_lm.elem_count() != frames * nl || lm0.elem_count() != nl {
            return Err(DecoderError::Input(format!(
                "landmarks must be [T, {0}, 3] and [{0}, 3], got {1:?} and {2:?}",
                self.landmarks,
                delta_lm.dims(),
                lm0.dims()
            )));
        }
        let delta = delta_lm.reshape((frames, nl))?;
        Ok(self
            .forward(&delta, features)?
            .reshape((frames, self.vertices, 3))?)
    }
}

/// Writes the parts of a fitted linear map into a `miad-lp` model's `prior.*` variables
/// (`parts` in [`PRIOR_VARS`] order, then the identity code's; shapes must match the model's).
pub fn install_prior(
    varmap: &VarMap,
    parts: [&Tensor; 4],
    identity: Option<&IdentityCode>,
) -> Result<()> {
    let vars = varmap
        .data()
        .lock()
        .map_err(|_| DecoderError::Config("decoder variables are poisoned".into()))?;
    let code = identity.map(|c| [&c.mean, &c.directions]);
    let named = PRIOR_VARS.iter().zip(parts).chain(
        code.into_iter()
            .flat_map(|c| PRIOR_IDENTITY_VARS.iter().zip(c)),
    );
    if identity.is_none() && PRIOR_IDENTITY_VARS.iter().any(|n| vars.contains_key(*n)) {
        return Err(DecoderError::Config(
            "the decoder's prior has identity modes, none were fitted".into(),
        ));
    }
    set_vars(&vars, named, "not miad-lp?", "prior")
}

/// Sets each named variable to its value (as f32), checking that it exists and has the value's
/// shape; `hint` says why one may be missing, `what` names the fitted thing in the messages.
fn set_vars<'a>(
    vars: &std::collections::HashMap<String, candle_core::Var>,
    named: impl IntoIterator<Item = (&'a &'a str, &'a Tensor)>,
    hint: &str,
    what: &str,
) -> Result<()> {
    for (name, value) in named {
        let var = vars
            .get(*name)
            .ok_or_else(|| DecoderError::Config(format!("the decoder has no {name} ({hint})")))?;
        if var.dims() != value.dims() {
            return Err(DecoderError::Config(format!(
                "{name} is {:?}, the fitted {what} gives {:?}",
                var.dims(),
                value.dims()
            )));
        }
        var.set(&value.to_dtype(DType::F32)?)?;
    }
    Ok(())
}

/// Writes a fitted transferred map into a `miad-lp` model's `prior.t_*` variables (the model
/// made with the same [`PriorTransferConfig`]; install before its first `encode`, which builds
/// the transfer from these values).
pub fn install_prior_transfer(varmap: &VarMap, map: &TransferredMap) -> Result<()> {
    let vars = varmap
        .data()
        .lock()
        .map_err(|_| DecoderError::Config("decoder variables are poisoned".into()))?;
    let values = [
        &map.lm_mean,
        &map.coef,
        &map.basis,
        &map.mesh_mean,
        &map.template,
        &map.faces,
    ];
    set_vars(
        &vars,
        PRIOR_TRANSFER_VARS.iter().zip(values),
        "no prior_transfer?",
        "map",
    )
}

/// `x * factor`, skipping the op when the factor is 1 (old bundles, tests).
fn scaled(x: Tensor, factor: f64) -> CandleResult<Tensor> {
    if factor == 1.0 {
        Ok(x)
    } else {
        x.affine(factor, 0.0)
    }
}

/// Identity channels per level: level 0 is the first conv's output, level i >= 1 the map after down-sampling i-1.
fn encoder_channels(filters: &[usize]) -> Vec<usize> {
    (0..filters.len())
        .map(|level| filters[level.max(1)])
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::test_support::{max_abs_diff, pool, values, var_values};

    /// A 4-level grid hierarchy of 14x12 -> 7x6 -> 4x3 -> 2x2 (168, 42, 12, 4 vertices).
    fn hierarchy() -> (Arc<MeshHierarchy>, Vec<[f32; 3]>) {
        let (h, pos) = MeshHierarchy::grid(14, 12, &[9, 9, 7, 5]).unwrap();
        (Arc::new(h), pos)
    }

    fn small_config(variant: Variant) -> MiadConfig {
        MiadConfig {
            variant,
            landmark_count: 5,
            encoder_filters: vec![3, 4, 6, 8],
            decoder_filters: vec![8, 6, 4, 4],
            mlp_hidden: 16,
            attention_max_vertices: 50,
            lambda_init: 0.5,
            ..MiadConfig::default()
        }
    }

    fn inputs(frames: usize, pos: &[[f32; 3]]) -> (Tensor, Tensor, Tensor) {
        let dev = Device::Cpu;
        let neutral: Vec<f32> = pos
            .iter()
            .enumerate()
            .flat_map(|(i, p)| [p[0], p[1], (i as f32 * 0.37).sin() * 0.1])
            .collect();
        let neutral = Tensor::from_vec(neutral, (pos.len(), 3), &dev).unwrap();
        let lm0 = Tensor::randn(0f32, 1.0, (5, 3), &dev).unwrap();
        let delta = Tensor::randn(0f32, 0.3, (frames, 5, 3), &dev).unwrap();
        (neutral, lm0, delta)
    }

    #[test]
    fn the_same_seed_gives_the_same_weights_and_another_seed_others() {
        let (h, _) = hierarchy();
        let weights = |seed| {
            let (_, vars) =
                MiadNet::fresh_seeded(small_config(Variant::Miad), h.clone(), seed).unwrap();
            var_values(&vars)
        };
        assert_eq!(weights(5), weights(5));
        let (a, b) = (weights(5), weights(6));
        // the zero-initialised biases agree; every randomly drawn weight differs
        let differing = a.iter().zip(&b).filter(|(x, y)| x.1 != y.1).count();
        assert!(differing > a.len() / 3, "{differing} of {}", a.len());
    }

    #[test]
    fn flops_split_per_frame_and_per_sequence() {
        let (h, _) = hierarchy();
        let (model, _vars) = MiadNet::fresh(small_config(Variant::Miad), h.clone()).unwrap();
        // levels 168/42/12/4, spirals 9/9/7/5; attention at 42, 12 and 4 vertices, skip at 168
        let (conv3, att3) = (2 * 4 * 5 * 16 * 8, 2 * 4 * 8 * 8 + 4 * 4 * 4 * 8);
        let (conv2, att2) = (2 * 12 * 7 * 14 * 6, 2 * 12 * 8 * 6 + 4 * 12 * 12 * 6);
        let (conv1, att1) = (2 * 42 * 9 * 10 * 4, 2 * 42 * 6 * 4 + 4 * 42 * 42 * 4);
        let (conv0_own, conv0_identity) = (2 * 168 * 9 * 4 * 4, 2 * 168 * 9 * 4 * 4);
        let output = 2 * 168 * 9 * 4 * 3;
        let mlp = 2 * (15 * 16 + 16 * 4 * 8);
        assert_eq!(
            model.decode_flops_per_frame(),
            conv3 + att3 + conv2 + att2 + conv1 + att1 + conv0_own + output + mlp
        );
        let encoder = 2 * 168 * 9 * 3 * 4 + 2 * 42 * 9 * 4 * 6 + 2 * 12 * 7 * 6 * 8;
        assert_eq!(model.encode_flops(), encoder + conv0_identity + mlp);
        // without the identity extractor and the neutral-landmark MLP, every conv is per frame
        let (plain, _vars) = MiadNet::fresh(small_config(Variant::S2d), h).unwrap();
        let plain_convs = 2 * 4 * 5 * 8 * 8 + 2 * 12 * 7 * 8 * 6 + 2 * 42 * 9 * 6 * 4;
        assert_eq!(
            plain.decode_flops_per_frame(),
            plain_convs + 2 * 168 * 9 * 4 * 4 + output + mlp
        );
        assert_eq!(plain.encode_flops(), 0);
    }

    #[test]
    fn bound_landmarks_decode_the_same_and_only_for_their_own_lm0() {
        let (h, pos) = hierarchy();
        let (model, _vars) = MiadNet::fresh(small_config(Variant::Miad), h).unwrap();
        let (neutral, lm0, delta) = inputs(2, &pos);
        let feats = model.encode(&neutral).unwrap();
        let bound = model.bind_landmarks(feats.clone(), &lm0).unwrap();
        assert!(bound.landmark_part.is_some());
        let plain = model.decode(&feats, &delta, &lm0).unwrap();
        assert!(max_abs_diff(&plain, &model.decode(&bound, &delta, &lm0).unwrap()) < 1e-6);
        // another neutral's landmarks: the bound share must not be reused
        let other = (&lm0 + 0.5).unwrap();
        let fresh = model.decode(&feats, &delta, &other).unwrap();
        assert!(
            max_abs_diff(&fresh, &plain) > 1e-4,
            "lm0 changes the output"
        );
        assert!(max_abs_diff(&fresh, &model.decode(&bound, &delta, &other).unwrap()) < 1e-6);
        assert!(matches!(
            model.bind_landmarks(feats, &delta),
            Err(DecoderError::Input(_))
        ));
    }

    #[test]
    fn a_matrix_too_large_for_f16_panels_keeps_f32_ones() {
        let big = Tensor::new(&[[1.0f32, 7e4], [0.5, -2.0]], &Device::Cpu).unwrap();
        let small = Tensor::new(&[[1.0f32, 7e3], [0.5, -2.0]], &Device::Cpu).unwrap();
        let make = |m: &Tensor| {
            panels_or_f32(Precision::F16, "test", |p| Panels::from_rows_as(m, p))
                .unwrap()
                .precision()
        };
        assert_eq!(make(&big), Precision::F32);
        assert_eq!(make(&small), Precision::F16);
        // any other failure is still an error
        let vector = Tensor::new(&[1.0f32, 2.0], &Device::Cpu).unwrap();
        assert!(
            panels_or_f32(Precision::F16, "test", |p| Panels::from_rows_as(&vector, p)).is_err()
        );
    }

    /// The largest magnitude in `t`.
    fn largest(t: &Tensor) -> f32 {
        t.abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    /// `model` frozen with its streamed matrices kept f32 (the default f16 panels round them).
    fn frozen_exact(model: &MiadNet) -> MiadNet {
        model.clone().with_decode_precision(Precision::F32).frozen()
    }

    #[test]
    fn a_frozen_model_decodes_the_same_with_fewer_flops() {
        let (h, pos) = hierarchy();
        for variant in [Variant::S2d, Variant::Miad] {
            let (model, _vars) = MiadNet::fresh(small_config(variant), h.clone()).unwrap();
            let frozen = frozen_exact(&model);
            assert!(frozen.is_frozen() && !model.is_frozen());
            let (neutral, lm0, delta) = inputs(3, &pos);
            let feats = model.encode(&neutral).unwrap();
            let a = model.decode(&feats, &delta, &lm0).unwrap();
            let b = frozen.decode(&feats, &delta, &lm0).unwrap();
            let scale = largest(&a);
            assert!(
                max_abs_diff(&a, &b) <= 1e-5 * (1.0 + scale),
                "{variant}: {}",
                max_abs_diff(&a, &b)
            );
            // a frozen encode keeps each skip join's whole bias, not its share beside it, and
            // decodes the same bits as from the thawed features (whose biases it adds per call)
            let frozen_feats = frozen.encode(&neutral).unwrap();
            let shares = model.skip_shares(&feats).unwrap();
            assert_eq!(
                shares.iter().flatten().count(),
                variant.uses_identity() as usize
            );
            assert!(
                frozen_feats.skip_parts.iter().all(Option::is_none),
                "{variant}"
            );
            assert_eq!(
                frozen_feats.skip_biases.iter().flatten().count(),
                shares.iter().flatten().count()
            );
            let b2 = frozen.decode(&frozen_feats, &delta, &lm0).unwrap();
            assert_eq!(max_abs_diff(&b, &b2), 0.0, "{variant}");
            if variant.uses_identity() {
                // no attention: every level a skip join, the top one's conv made per call,
                // whose share alone a frozen encode keeps
                let config = MiadConfig {
                    attention_max_vertices: 0,
                    ..small_config(variant)
                };
                let (skips, _vars) = MiadNet::fresh(config, h.clone()).unwrap();
                let top = h.level_count() - 1;
                let thawed_feats = skips.encode(&neutral).unwrap();
                let frozen_skips = frozen_exact(&skips);
                let kept = frozen_skips.encode(&neutral).unwrap();
                let levels: Vec<usize> = (0..=top)
                    .filter(|&l| kept.skip_parts.get(l).is_some_and(Option::is_some))
                    .collect();
                assert_eq!(levels, [top]);
                assert_eq!(thawed_feats.skip_parts.iter().flatten().count(), top + 1);
                let want = skips.decode(&thawed_feats, &delta, &lm0).unwrap();
                let got = frozen_skips.decode(&kept, &delta, &lm0).unwrap();
                assert!(max_abs_diff(&want, &got) <= 1e-5 * (1.0 + largest(&want)));
            }
            // the default: the MLP's output layer streamed as f16 panels, within its rounding
            let half = model.clone().frozen();
            assert_eq!(half.mlp_precision(), Precision::F16);
            let c = half.decode(&feats, &delta, &lm0).unwrap();
            assert!(
                max_abs_diff(&a, &c) <= 2e-3 * (1.0 + scale),
                "{variant} f16"
            );
            assert_eq!(
                frozen.dense_decode_flops_per_frame(),
                model.decode_flops_per_frame()
            );
            assert!(frozen.decode_flops_per_frame() < model.decode_flops_per_frame());
        }
    }

    #[test]
    fn a_frozen_models_operands_made_once_decode_the_same_bits_as_per_call() {
        let (h, pos) = hierarchy();
        // per level, finest first: U slot-first regrouped, T gather-first transposed, P per call
        for (variant, attention_max_vertices, kinds, joined) in [
            // slot-first levels and a gather-first top
            (Variant::S2d, 50, "UUUT", 0),
            // a skip-joined level 0, attention levels above
            (Variant::Miad, 50, "UTTT", 1),
            // skip joins only: the top one without up-sampling stays per call
            (Variant::Miad, 0, "UUUP", 4),
        ] {
            let config = MiadConfig {
                attention_max_vertices,
                ..small_config(variant)
            };
            let (model, _vars) = MiadNet::fresh(config, h.clone()).unwrap();
            let frozen = model.frozen();
            let (neutral, lm0, delta) = inputs(3, &pos);
            let feats = frozen.encode(&neutral).unwrap();
            let once = frozen.decode(&feats, &delta, &lm0).unwrap();
            let made = frozen
                .inference
                .get()
                .expect("made on the first frozen decode");
            let made_kinds: String = made
                .levels
                .iter()
                .map(|l| match l {
                    LevelWeights::UpRegrouped(_) => 'U',
                    LevelWeights::Transposed { .. } => 'T',
                    LevelWeights::PerCall => 'P',
                })
                .collect();
            assert_eq!(made_kinds, kinds, "{variant}");
            assert_eq!(
                feats.skip_biases.iter().flatten().count(),
                joined,
                "{variant}"
            );
            // the same model with every operand made per call, and no joined biases carried
            let mut per_call = frozen.clone();
            per_call.inference = Arc::new(OnceLock::from(Arc::new(InferenceWeights {
                levels: (0..made.levels.len())
                    .map(|_| LevelWeights::PerCall)
                    .collect(),
                mlp_out: made.mlp_out.clone(),
                prior_basis: made.prior_basis.clone(),
            })));
            let bare = IdentityFeatures {
                skip_biases: vec![],
                ..feats.clone()
            };
            let each = per_call.decode(&bare, &delta, &lm0).unwrap();
            assert_eq!(values(&once), values(&each), "{variant}");
            // features without the joined biases decode the same through the operands too
            assert_eq!(
                values(&frozen.decode(&bare, &delta, &lm0).unwrap()),
                values(&once)
            );
            // thawing drops the operands: the training path, its own kernels
            let mut thawed = frozen.clone();
            thawed.set_frozen(false);
            assert!(thawed.inference.get().is_none());
            thawed.decode(&bare, &delta, &lm0).unwrap();
            assert!(thawed.inference.get().is_none());
        }
    }

    #[test]
    fn a_frozen_decode_gives_the_same_bits_on_any_thread_count() {
        // wide coarse levels: at a few frames their convs take the few-rows product split by
        // output columns, whose blocks once followed the thread count, as the row tiles did
        let (h, pos) = hierarchy();
        let config = MiadConfig {
            encoder_filters: vec![3, 4, 64, 128],
            decoder_filters: vec![128, 64, 8, 4],
            ..small_config(Variant::Miad)
        };
        let (model, _vars) = MiadNet::fresh(config, h).unwrap();
        let frozen = model.frozen();
        let pools = [1, 2, 3].map(pool);
        for frames in [1, 2, 3, 8] {
            let (neutral, lm0, delta) = inputs(frames, &pos);
            let feats = frozen.encode(&neutral).unwrap();
            let decoded: Vec<Vec<f32>> = pools
                .iter()
                .map(|pool| values(&pool.install(|| frozen.decode(&feats, &delta, &lm0).unwrap())))
                .collect();
            for (threads, decode) in [2, 3].iter().zip(&decoded[1..]) {
                assert_eq!(decode, &decoded[0], "{frames} frames, {threads} threads");
            }
        }
    }

    #[test]
    fn shapes_at_every_level() {
        let (h, pos) = hierarchy();
        assert_eq!(h.vertex_counts(), vec![168, 42, 12, 4]);
        for variant in [
            Variant::S2d,
            Variant::S2dLmn,
            Variant::S2dMeshn,
            Variant::Miad,
        ] {
            let (model, _vars) = MiadNet::fresh(small_config(variant), h.clone()).unwrap();
            let (neutral, lm0, delta) = inputs(3, &pos);
            let feats = model.encode(&neutral).unwrap();
            if variant.uses_identity() {
                let dims: Vec<Vec<usize>> =
                    feats.levels.iter().map(|t| t.dims().to_vec()).collect();
                assert_eq!(
                    dims,
                    vec![
                        vec![1, 168, 4],
                        vec![1, 42, 4],
                        vec![1, 12, 6],
                        vec![1, 4, 8]
                    ]
                );
            } else {
                assert!(feats.levels.is_empty());
            }
            let (out, levels) = model.decode_with_levels(&feats, &delta, &lm0).unwrap();
            // the skip shares precomputed by encode equal computing them in decode
            let skips = feats.skip_parts.iter().filter(|p| p.is_some()).count();
            assert_eq!(
                skips,
                if variant.uses_identity() { 1 } else { 0 },
                "{variant}: level 0 is a skip join"
            );
            let lazy = IdentityFeatures {
                skip_parts: vec![],
                ..feats.clone()
            };
            assert!(max_abs_diff(&out, &model.decode(&lazy, &delta, &lm0).unwrap()) < 1e-6);
            assert_eq!(out.dims(), &[3, 168, 3]);
            let dims: Vec<Vec<usize>> = levels.iter().map(|t| t.dims().to_vec()).collect();
            assert_eq!(
                dims,
                vec![
                    vec![3, 168, 4],
                    vec![3, 42, 4],
                    vec![3, 12, 6],
                    vec![3, 4, 8]
                ],
                "{variant}"
            );
            let meshes = model.decode_meshes(&feats, &delta, &lm0).unwrap();
            assert!(
                max_abs_diff(
                    &(meshes - &out).unwrap(),
                    &neutral
                        .unsqueeze(0)
                        .unwrap()
                        .broadcast_as((3, 168, 3))
                        .unwrap()
                ) < 1e-6
            );
        }
    }

    #[test]
    fn miad_depends_on_identity_and_s2d_does_not() {
        let (h, pos) = hierarchy();
        let (neutral, lm0, delta) = inputs(2, &pos);
        let neutral2 =
            (&neutral + Tensor::randn(0f32, 0.2, neutral.dims(), &Device::Cpu).unwrap()).unwrap();
        let lm0_2 = (&lm0 + 0.5).unwrap();
        let outputs = |variant| {
            let (m, _v) = MiadNet::fresh(small_config(variant), h.clone()).unwrap();
            let run = |n: &Tensor, l: &Tensor| m.decode(&m.encode(n).unwrap(), &delta, l).unwrap();
            (
                run(&neutral, &lm0),
                run(&neutral2, &lm0),
                run(&neutral, &lm0_2),
            )
        };
        let (base, mesh_changed, lm_changed) = outputs(Variant::Miad);
        assert!(
            max_abs_diff(&base, &mesh_changed) > 1e-4,
            "miad ignores M_0"
        );
        assert!(max_abs_diff(&base, &lm_changed) > 1e-4, "miad ignores lm_0");
        let (base, mesh_changed, lm_changed) = outputs(Variant::S2d);
        assert_eq!(max_abs_diff(&base, &mesh_changed), 0.0);
        assert_eq!(max_abs_diff(&base, &lm_changed), 0.0);
        let (base, mesh_changed, lm_changed) = outputs(Variant::S2dLmn);
        assert_eq!(max_abs_diff(&base, &mesh_changed), 0.0);
        assert!(max_abs_diff(&base, &lm_changed) > 1e-4);
        let (base, mesh_changed, lm_changed) = outputs(Variant::S2dMeshn);
        assert!(max_abs_diff(&base, &mesh_changed) > 1e-4);
        assert_eq!(max_abs_diff(&base, &lm_changed), 0.0);
    }

    #[test]
    fn gradients_reach_every_parameter() {
        let (h, pos) = hierarchy();
        for variant in [
            Variant::S2d,
            Variant::S2dLmn,
            Variant::S2dMeshn,
            Variant::Miad,
        ] {
            let (model, vars) = MiadNet::fresh(small_config(variant), h.clone()).unwrap();
            let (neutral, lm0, delta) = inputs(2, &pos);
            let out = model
                .decode(&model.encode(&neutral).unwrap(), &delta, &lm0)
                .unwrap();
            let target = Tensor::randn(0f32, 1.0, out.dims(), &Device::Cpu).unwrap();
            let loss = (out - target).unwrap().abs().unwrap().mean_all().unwrap();
            let grads = loss.backward().unwrap();
            let data = vars.data().lock().unwrap();
            assert!(!data.is_empty());
            for (name, var) in data.iter() {
                let g = grads
                    .get(var)
                    .unwrap_or_else(|| panic!("{variant}: no gradient for {name}"));
                let norm: f32 = g.abs().unwrap().sum_all().unwrap().to_scalar().unwrap();
                assert!(
                    norm > 0.0 && norm.is_finite(),
                    "{variant}: zero gradient for {name}"
                );
            }
            let has = |p: &str| data.keys().any(|k| k.starts_with(p));
            assert_eq!(has("enc."), variant.uses_identity(), "{variant}");
            assert_eq!(has("att."), variant.uses_identity(), "{variant}");
            assert_eq!(
                has("mlp_n."),
                variant.uses_landmark_decomposition(),
                "{variant}"
            );
        }
    }

    #[test]
    fn save_and_reload_give_identical_outputs() {
        let (h, pos) = hierarchy();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("miadnet.safetensors");
        // seed 3: `load` starts from seed 0's weights, so a load that read nothing would fail
        let (model, vars) =
            MiadNet::fresh_seeded(small_config(Variant::Miad), h.clone(), 3).unwrap();
        MiadNet::save(&vars, &path).unwrap();
        let (neutral, lm0, delta) = inputs(4, &pos);
        let a = model
            .decode(&model.encode(&neutral).unwrap(), &delta, &lm0)
            .unwrap();
        let (loaded, _) = MiadNet::load(small_config(Variant::Miad), h.clone(), &path).unwrap();
        let b = loaded
            .decode(&loaded.encode(&neutral).unwrap(), &delta, &lm0)
            .unwrap();
        assert_eq!(max_abs_diff(&a, &b), 0.0);
        // a model of another seed differs, so the equality above is meaningful
        let (other, _) = MiadNet::fresh_seeded(small_config(Variant::Miad), h, 4).unwrap();
        let c = other
            .decode(&other.encode(&neutral).unwrap(), &delta, &lm0)
            .unwrap();
        assert!(max_abs_diff(&a, &c) > 1e-5);
    }

    /// The 14 x 12 grid of [`hierarchy`] as triangles (vertex `y * 14 + x`).
    fn grid_faces() -> Vec<[u32; 3]> {
        let mut faces = Vec::new();
        for y in 0..11u32 {
            for x in 0..13u32 {
                let i = y * 14 + x;
                faces.push([i, i + 1, i + 15]);
                faces.push([i, i + 15, i + 14]);
            }
        }
        faces
    }

    #[test]
    fn a_transferred_prior_blends_its_map_carried_onto_the_neutral_and_reloads() {
        let (h, pos) = hierarchy();
        let faces = grid_faces();
        let cfg = MiadConfig {
            prior_components: 2,
            prior_transfer: Some(PriorTransferConfig {
                blend: 0.5,
                faces: faces.len(),
            }),
            ..small_config(Variant::MiadLp)
        };
        let (model, vars) = MiadNet::fresh(cfg.clone(), h.clone()).unwrap();
        let dev = Device::Cpu;
        let (nl, nv) = (15, 168 * 3);
        let rand = |shape: (usize, usize), s: f32| Tensor::randn(0f32, s, shape, &dev).unwrap();
        let plain = [
            rand((1, nl), 0.1),
            rand((nl, 2), 1.0),
            rand((2, nv), 0.01),
            rand((1, nv), 0.01),
        ];
        let [a, b, c, d] = &plain;
        install_prior(&vars, [a, b, c, d], None).unwrap();
        let (neutral, lm0, delta) = inputs(3, &pos);
        let template = crate::mesh::Mesh::new(
            neutral
                .to_vec2::<f32>()
                .unwrap()
                .iter()
                .map(|r| [r[0], r[1], r[2]])
                .collect(),
            faces.clone(),
        );
        let t_parts = [
            rand((1, nl), 0.1),
            rand((nl, 2), 1.0),
            rand((2, nv), 0.01),
            rand((1, nv), 0.01),
        ];
        let map = TransferredMap::from_parts(t_parts.clone(), &template, 0.5).unwrap();
        install_prior_transfer(&vars, &map).unwrap();
        let linear = |p: &[Tensor; 4]| {
            delta
                .reshape((3, nl))
                .unwrap()
                .broadcast_sub(&p[0])
                .unwrap()
                .matmul(&p[1])
                .unwrap()
                .matmul(&p[2])
                .unwrap()
                .broadcast_add(&p[3])
                .unwrap()
                .reshape((3, 168, 3))
                .unwrap()
        };
        let prior = model.prior_only().unwrap();
        let on = |n: &Tensor| {
            prior
                .decode(&prior.encode(n).unwrap(), &delta, &lm0)
                .unwrap()
        };
        // on the template itself the transfer is exact: the plain average of the two maps
        let want = ((linear(&plain) * 0.5).unwrap() + (linear(&t_parts) * 0.5).unwrap()).unwrap();
        let got = on(&neutral);
        assert!(
            max_abs_diff(&got, &want) < 1e-4,
            "{}",
            max_abs_diff(&got, &want)
        );
        // a translated face gets the same displacements; a sheared one gets its own
        let shift = Tensor::new(&[[3f32, -2.0, 1.0]], &dev).unwrap();
        assert!(max_abs_diff(&on(&neutral.broadcast_add(&shift).unwrap()), &got) < 1e-4);
        let shear = Tensor::new(
            &[[1.3f32, 0.0, 0.0], [0.4, 0.9, 0.0], [0.0, 0.0, 1.0]],
            &dev,
        )
        .unwrap();
        let sheared = neutral.matmul(&shear).unwrap();
        let bent = on(&sheared);
        assert!(max_abs_diff(&bent, &got) > 1e-3);
        // the blend is exact: the plain share is untouched by the face
        let moved = prior
            .moved(&sheared.unsqueeze(0).unwrap())
            .unwrap()
            .unwrap();
        assert_eq!(moved.dims(), &[3, nv]);
        let k = moved.dim(0).unwrap() - 1;
        let share = map
            .coefficients(&delta.reshape((3, nl)).unwrap(), false)
            .unwrap()
            .matmul(&moved.narrow(0, 0, k).unwrap())
            .unwrap()
            .broadcast_add(&moved.narrow(0, k, 1).unwrap())
            .unwrap();
        let split =
            (((linear(&plain) * 0.5).unwrap()) + share.reshape((3, 168, 3)).unwrap()).unwrap();
        assert!(max_abs_diff(&bent, &split) < 1e-5);
        // encode's carried directions equal carrying them in decode
        let feats = model.encode(&sheared).unwrap();
        assert!(feats.prior_moved.is_some());
        let full = model.decode(&feats, &delta, &lm0).unwrap();
        let lazy = IdentityFeatures {
            prior_moved: None,
            ..feats.clone()
        };
        assert!(max_abs_diff(&full, &model.decode(&lazy, &delta, &lm0).unwrap()) < 1e-6);
        // frozen, the direction matrices stream as panels: the prior's own made once, the
        // neutral's carried by encode (or made in decode); f32 panels the same values as
        // thawed, f16 ones (the default) within their rounding, and the same bits whether
        // carried or made
        // one frame (one row per panel pass), two and four (the strip kernels)
        let four = Tensor::cat(&[&delta, &delta.narrow(0, 0, 1).unwrap()], 0).unwrap();
        let inputs = [
            delta.narrow(0, 0, 1).unwrap(),
            delta.narrow(0, 0, 2).unwrap(),
            four,
        ];
        assert_eq!(model.prior_precision(), Precision::F16, "the default");
        for (precision, tolerance) in [(Precision::F32, 1e-6), (Precision::F16, 1e-3)] {
            let frozen = model.clone().with_decode_precision(precision).frozen();
            let frozen_feats = frozen.encode(&sheared).unwrap();
            assert!(feats.prior_moved_panels.is_none());
            // frozen, the panels and the mean row are carried, not the row-major directions
            assert!(frozen_feats.prior_moved.is_none());
            let carried = frozen_feats.prior_moved_panels.as_ref();
            assert_eq!(carried.map(|p| p.directions.dims()), Some((2, nv)));
            assert_eq!(carried.map(|p| p.directions.precision()), Some(precision));
            let mean = feats.prior_moved.as_ref().unwrap().narrow(0, 2, 1).unwrap();
            assert_eq!(values(&carried.unwrap().mean), values(&mean));
            let made_now = IdentityFeatures {
                prior_moved_panels: None,
                ..frozen_feats.clone()
            };
            for d in &inputs {
                let frames = d.dim(0).unwrap();
                let thawed = model.decode(&feats, d, &lm0).unwrap();
                let streamed = frozen.decode(&frozen_feats, d, &lm0).unwrap();
                let off = max_abs_diff(&thawed, &streamed);
                let scale = largest(&thawed);
                assert!(
                    off < tolerance * scale.max(1.0),
                    "{precision:?} {frames}: {off}"
                );
                let again = frozen.decode(&made_now, d, &lm0).unwrap();
                assert_eq!(
                    values(&streamed),
                    values(&again),
                    "{precision:?} {frames} frames"
                );
            }
            // past 16 frames too the prior and the MLP stream the same panels: a frame's prior
            // share is the same bits decoded alone or among 20, and its whole decode the same
            // up to the network's float rounding (~3e-7 of the scale; an MLP switching to f32
            // row-major past 16 frames, as before, moved it by 4e-5 to 7e-5)
            let twenty = Tensor::cat(&[&delta; 7], 0)
                .unwrap()
                .narrow(0, 0, 20)
                .unwrap();
            let prior = frozen.prior_only().unwrap();
            let basis = frozen.inference.get().and_then(|w| w.prior_basis.as_ref());
            let flat = |d: &Tensor| d.reshape((d.dim(0).unwrap(), nl)).unwrap();
            let among = prior
                .forward_with(&flat(&twenty), &frozen_feats, basis)
                .unwrap();
            let alone = prior
                .forward_with(
                    &flat(&twenty.narrow(0, 0, 1).unwrap()),
                    &frozen_feats,
                    basis,
                )
                .unwrap();
            assert_eq!(values(&among.narrow(0, 0, 1).unwrap()), values(&alone));
            let whole = frozen.decode(&frozen_feats, &twenty, &lm0).unwrap();
            let first = frozen.decode(&frozen_feats, &inputs[0], &lm0).unwrap();
            let off = max_abs_diff(&whole.narrow(0, 0, 1).unwrap(), &first);
            assert!(
                off < 2e-6 * largest(&first).max(1.0),
                "{precision:?}: {off}"
            );
            let made = frozen
                .inference
                .get()
                .expect("made on the first frozen decode");
            let basis = made.prior_basis.as_ref();
            assert_eq!(
                basis.map(|p| (p.dims(), p.precision())),
                Some(((2, nv), precision))
            );
            assert_eq!(made.mlp_out.precision(), precision);
        }
        // no gradient reaches the transferred map either
        let grads = full.sqr().unwrap().mean_all().unwrap().backward().unwrap();
        {
            let data = vars.data().lock().unwrap();
            for (name, var) in data.iter() {
                let frozen = name.starts_with("prior.");
                assert_eq!(grads.get(var).is_none(), frozen, "{name}");
            }
        }
        // saved and reloaded, the same outputs; the geometry tensors stay f32 in a packed bundle
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("miadnet.safetensors");
        MiadNet::save(&vars, &path).unwrap();
        let (loaded, _) = MiadNet::load(cfg.clone(), h.clone(), &path).unwrap();
        let again = loaded
            .decode(&loaded.encode(&sheared).unwrap(), &delta, &lm0)
            .unwrap();
        assert_eq!(max_abs_diff(&full, &again), 0.0);
        assert!(keeps_f32("prior.t_template") && keeps_f32("prior.t_faces"));
        assert!(!keeps_f32("prior.t_basis") && !keeps_f32("prior.basis"));
        // a blend outside (0, 1], or a transfer beside identity modes, is refused
        for bad in [
            MiadConfig {
                prior_transfer: Some(PriorTransferConfig {
                    blend: 0.0,
                    faces: 3,
                }),
                ..cfg.clone()
            },
            MiadConfig {
                prior_identity_modes: 1,
                ..cfg.clone()
            },
        ] {
            assert!(MiadNet::fresh(bad, h.clone()).is_err());
        }
        assert!(TransferredMap::from_parts(t_parts, &template, 1.5).is_err());
    }

    #[test]
    fn miad_lp_adds_a_frozen_linear_prior() {
        let (h, pos) = hierarchy();
        let cfg = MiadConfig {
            prior_components: 2,
            ..small_config(Variant::MiadLp)
        };
        let (model, vars) = MiadNet::fresh(cfg.clone(), h.clone()).unwrap();
        let dev = Device::Cpu;
        let (nl, nv) = (15, 168 * 3);
        let mu_l = Tensor::randn(0f32, 0.1, (1, nl), &dev).unwrap();
        let coef = Tensor::randn(0f32, 1.0, (nl, 2), &dev).unwrap();
        let basis = Tensor::randn(0f32, 1.0, (2, nv), &dev).unwrap();
        let mu_m = Tensor::randn(0f32, 0.1, (1, nv), &dev).unwrap();
        install_prior(&vars, [&mu_l, &coef, &basis, &mu_m], None).unwrap();
        let wrong = Tensor::zeros((nl, 3), DType::F32, &dev).unwrap();
        assert!(install_prior(&vars, [&mu_l, &wrong, &basis, &mu_m], None).is_err());
        let (neutral, lm0, delta) = inputs(3, &pos);
        let feats = model.encode(&neutral).unwrap();
        let full = model.decode(&feats, &delta, &lm0).unwrap();
        let prior = model.prior_only().unwrap();
        let lin = prior
            .decode(&prior.encode(&neutral).unwrap(), &delta, &lm0)
            .unwrap();
        let want = delta
            .reshape((3, nl))
            .unwrap()
            .broadcast_sub(&mu_l)
            .unwrap()
            .matmul(&coef)
            .unwrap()
            .matmul(&basis)
            .unwrap()
            .broadcast_add(&mu_m)
            .unwrap()
            .reshape((3, 168, 3))
            .unwrap();
        assert!(
            max_abs_diff(&lin, &want) < 1e-4,
            "{}",
            max_abs_diff(&lin, &want)
        );
        // frozen, one and three frames (the prior beside the network) and five (after it)
        // decode the same (the streamed matrices kept f32; the default f16 panels within
        // their rounding)
        let frozen = frozen_exact(&model);
        let half = model.clone().frozen();
        let five = Tensor::cat(&[&delta, &delta.narrow(0, 0, 2).unwrap()], 0).unwrap();
        const { assert!(PRIOR_BESIDE_MAX_FRAMES >= 3 && PRIOR_BESIDE_MAX_FRAMES < 5) };
        for frames in [1, 3, 5] {
            let d = five.narrow(0, 0, frames).unwrap();
            let thawed = model.decode(&feats, &d, &lm0).unwrap();
            let fast = frozen.decode(&feats, &d, &lm0).unwrap();
            assert!(max_abs_diff(&thawed, &fast) < 1e-4, "{frames} frames");
            let rounded = half.decode(&feats, &d, &lm0).unwrap();
            let scale = largest(&thawed);
            assert!(
                max_abs_diff(&thawed, &rounded) < 2e-3 * (1.0 + scale),
                "{frames} f16"
            );
            if frames <= 3 {
                assert!(max_abs_diff(&fast, &full.narrow(0, 0, frames).unwrap()) < 1e-4);
            }
        }
        // the same parts as a standalone prior decode the same; parts that do not fit are refused
        let standalone = LinearPrior::from_parts(
            [mu_l.clone(), coef.clone(), basis.clone(), mu_m.clone()],
            None,
        )
        .unwrap();
        let alone = standalone
            .decode(&standalone.encode(&neutral).unwrap(), &delta, &lm0)
            .unwrap();
        assert_eq!(max_abs_diff(&alone, &lin), 0.0);
        assert!(
            LinearPrior::from_parts(
                [mu_l.clone(), coef.clone(), basis.t().unwrap(), mu_m.clone()],
                None
            )
            .is_err()
        );
        assert!(
            max_abs_diff(&full, &lin) > 1e-5,
            "the network adds a residual"
        );
        // the prior is frozen: no gradient reaches it, every other parameter gets one
        let target = Tensor::randn(0f32, 1.0, full.dims(), &dev).unwrap();
        let grads = (&full - target)
            .unwrap()
            .abs()
            .unwrap()
            .mean_all()
            .unwrap()
            .backward()
            .unwrap();
        {
            let data = vars.data().lock().unwrap();
            for (name, var) in data.iter() {
                let frozen = PRIOR_VARS.contains(&name.as_str());
                assert_eq!(grads.get(var).is_none(), frozen, "{name}");
            }
        }
        // save and reload give the same outputs, prior included
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("miad_lp.safetensors");
        MiadNet::save(&vars, &path).unwrap();
        let (loaded, _) = MiadNet::load(cfg, h.clone(), &path).unwrap();
        let again = loaded
            .decode(&loaded.encode(&neutral).unwrap(), &delta, &lm0)
            .unwrap();
        assert_eq!(max_abs_diff(&full, &again), 0.0);
        // with the output conv zeroed (the training start), the model is the prior exactly
        for (name, var) in vars.data().lock().unwrap().iter() {
            if name.starts_with("out.") {
                var.set(&var.as_tensor().zeros_like().unwrap()).unwrap();
            }
        }
        let zeroed = model.decode(&feats, &delta, &lm0).unwrap();
        assert!(max_abs_diff(&zeroed, &lin) < 1e-6);
        // a prior needs the miad-lp variant and the variant needs a prior
        assert!(MiadNet::fresh(small_config(Variant::MiadLp), h.clone()).is_err());
        let lp_miad = MiadConfig {
            prior_components: 2,
            ..small_config(Variant::Miad)
        };
        assert!(MiadNet::fresh(lp_miad, h).is_err());
    }

    #[test]
    fn an_identity_prior_is_bilinear_in_landmarks_and_the_neutral_code_and_reloads() {
        let (h, pos) = hierarchy();
        let cfg = MiadConfig {
            prior_components: 2,
            prior_identity_modes: 1,
            ..small_config(Variant::MiadLp)
        };
        let (model, vars) = MiadNet::fresh(cfg.clone(), h.clone()).unwrap();
        let dev = Device::Cpu;
        let (nl, nv) = (15, 168 * 3);
        let mu_l = Tensor::zeros((1, 2 * nl), DType::F32, &dev).unwrap();
        let coef = Tensor::randn(0f32, 1.0, (2 * nl, 2), &dev).unwrap();
        let basis = Tensor::randn(0f32, 1.0, (2, nv), &dev).unwrap();
        let mu_m = Tensor::zeros((1, nv), DType::F32, &dev).unwrap();
        let (neutral, lm0, delta) = inputs(2, &pos);
        // the code direction is the neutral itself over its squared norm: code 1 for `neutral`,
        // 3 for the neutral scaled by 3
        let flat = neutral.reshape((1, nv)).unwrap();
        let sq = flat
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let code = IdentityCode {
            mean: Tensor::zeros((1, nv), DType::F32, &dev).unwrap(),
            directions: (flat.t().unwrap() / f64::from(sq)).unwrap(),
        };
        // the shapes must match the model's: no code, or a code of the wrong size, is refused
        assert!(install_prior(&vars, [&mu_l, &coef, &basis, &mu_m], None).is_err());
        install_prior(&vars, [&mu_l, &coef, &basis, &mu_m], Some(&code)).unwrap();
        let prior = model.prior_only().unwrap();
        assert_eq!(prior.identity_modes(), 1);
        let decode = |n: &Tensor| {
            prior
                .decode(&prior.encode(n).unwrap(), &delta, &lm0)
                .unwrap()
        };
        // D = delta W_0 + c delta W_1 with [W_0; W_1] = coef basis
        let w = coef.matmul(&basis).unwrap();
        let d = delta.reshape((2, nl)).unwrap();
        let want = |c: f64| {
            let w0 = w.narrow(0, 0, nl).unwrap();
            let w1 = w.narrow(0, nl, nl).unwrap();
            (d.matmul(&w0).unwrap() + (d.matmul(&w1).unwrap() * c).unwrap())
                .unwrap()
                .reshape((2, 168, 3))
                .unwrap()
        };
        assert!(max_abs_diff(&decode(&neutral), &want(1.0)) < 1e-3);
        let big = (&neutral * 3.0).unwrap();
        assert!(max_abs_diff(&decode(&big), &want(3.0)) < 1e-3);
        assert!(max_abs_diff(&decode(&big), &decode(&neutral)) > 1e-3);
        // the full model adds the same prior, and a saved model reloads to the same outputs
        let full = model
            .decode(&model.encode(&big).unwrap(), &delta, &lm0)
            .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("miad_lp_id.safetensors");
        MiadNet::save(&vars, &path).unwrap();
        let (loaded, _) = MiadNet::load(cfg, h.clone(), &path).unwrap();
        let again = loaded
            .decode(&loaded.encode(&big).unwrap(), &delta, &lm0)
            .unwrap();
        assert_eq!(max_abs_diff(&full, &again), 0.0);
        // standalone: parts and code must agree
        let standalone = LinearPrior::from_parts(
            [mu_l.clone(), coef.clone(), basis.clone(), mu_m.clone()],
            Some(code.clone()),
        )
        .unwrap();
        let alone = standalone
            .decode(&standalone.encode(&big).unwrap(), &delta, &lm0)
            .unwrap();
        assert!(max_abs_diff(&alone, &decode(&big)) < 1e-6);
        let short = IdentityCode {
            mean: code.mean.clone(),
            directions: code.directions.narrow(0, 0, nv - 3).unwrap(),
        };
        assert!(LinearPrior::from_parts([mu_l, coef, basis, mu_m], Some(short)).is_err());
        // identity modes need a prior
        let bad = MiadConfig {
            prior_components: 0,
            prior_identity_modes: 2,
            ..small_config(Variant::Miad)
        };
        assert!(MiadNet::fresh(bad, h).is_err());
    }

    #[test]
    fn input_and_output_scales_rescale_the_same_network() {
        let (h, pos) = hierarchy();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("miadnet.safetensors");
        let (unit, vars) = MiadNet::fresh(small_config(Variant::Miad), h.clone()).unwrap();
        MiadNet::save(&vars, &path).unwrap();
        let scaled_cfg = MiadConfig {
            input_scale: 0.25,
            output_scale: 3.0,
            ..small_config(Variant::Miad)
        };
        let (scaled, _) = MiadNet::load(scaled_cfg, h, &path).unwrap();
        let (neutral, lm0, delta) = inputs(3, &pos);
        let got = scaled
            .decode(&scaled.encode(&neutral).unwrap(), &delta, &lm0)
            .unwrap();
        let want = (unit
            .decode(
                &unit.encode(&neutral).unwrap(),
                &(&delta * 4.0).unwrap(),
                &lm0,
            )
            .unwrap()
            * 3.0)
            .unwrap();
        assert!(
            max_abs_diff(&got, &want) < 1e-5,
            "{}",
            max_abs_diff(&got, &want)
        );
        let plain = unit
            .decode(&unit.encode(&neutral).unwrap(), &delta, &lm0)
            .unwrap();
        assert!(max_abs_diff(&got, &plain) > 1e-4);
        let bad = MiadConfig {
            output_scale: 0.0,
            ..small_config(Variant::Miad)
        };
        let (h2, _) = hierarchy();
        assert!(MiadNet::fresh(bad, h2).is_err());
    }

    #[test]
    fn bad_inputs_and_configs_are_errors() {
        let (h, pos) = hierarchy();
        let mut cfg = small_config(Variant::Miad);
        cfg.decoder_filters.pop();
        assert!(matches!(
            MiadNet::fresh(cfg, h.clone()),
            Err(DecoderError::Config(_))
        ));
        assert!(MiadNet::fresh(small_config(Variant::Pca), h.clone()).is_err());
        let (model, _) = MiadNet::fresh(small_config(Variant::Miad), h).unwrap();
        let (neutral, lm0, delta) = inputs(2, &pos);
        let wrong = Tensor::zeros((10, 3), DType::F32, &Device::Cpu).unwrap();
        assert!(matches!(model.encode(&wrong), Err(DecoderError::Input(_))));
        let feats = model.encode(&neutral).unwrap();
        assert!(matches!(
            model.decode(&feats, &delta, &wrong),
            Err(DecoderError::Input(_))
        ));
        assert!(matches!(
            model.decode(&feats, &wrong, &lm0),
            Err(DecoderError::Input(_))
        ));
        let empty = IdentityFeatures {
            neutral: feats.neutral.clone(),
            levels: vec![],
            skip_parts: vec![],
            skip_biases: vec![],
            landmark_part: None,
            prior_moved: None,
            prior_moved_panels: None,
        };
        assert!(matches!(
            model.decode(&empty, &delta, &lm0),
            Err(DecoderError::Input(_))
        ));
        assert_eq!("s2d-meshn".parse::<Variant>().unwrap(), Variant::S2dMeshn);
        assert!("s2d-foo".parse::<Variant>().is_err());
        let json = serde_json::to_string(&MiadConfig::default()).unwrap();
        assert!(json.contains("\"miad\""));
        assert_eq!(
            serde_json::from_str::<MiadConfig>(&json).unwrap(),
            MiadConfig::default()
        );
    }
}
