//! The mesh decoders: MIADNet and its S2D-like ablation variants ([`miadnet`]), the linear
//! `pca` baseline ([`pca`]) and the linear prior's reduced-rank regression ([`linear_map`]);
//! here, what they share: the [`MeshDecoder`] interface, the per-sequence [`IdentityFeatures`]
//! and the one error type [`DecoderError`].

use candle_core::Tensor;

pub mod linear_map;
pub mod miadnet;
pub mod pca;

/// Errors of the mesh decoders.
#[derive(Debug, thiserror::Error)]
pub enum DecoderError {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("invalid decoder config: {0}")]
    Config(String),
    #[error("invalid decoder input: {0}")]
    Input(String),
    #[error(transparent)]
    Pca(#[from] pca::PcaError),
}

/// Result alias of the decoders.
pub type Result<T> = std::result::Result<T, DecoderError>;

/// The per-sequence identity features: the neutral and the encoder maps `F_en^i` `[1, V_i, c_i]`.
#[derive(Debug, Clone)]
pub struct IdentityFeatures {
    /// The (normalised) neutral mesh `[1, V, 3]`.
    pub neutral: Tensor,
    /// `F_en^i` per level (empty for variants without the identity extractor).
    pub levels: Vec<Tensor>,
    /// Per level, the frame-independent share of a skip-joined decoder conv
    /// (`conv.linear_part(F_en^i)`, `[1, V_i, C_out]`), precomputed by `encode` so chunked
    /// decoding pays it once per sequence. Tied to the weights at encode time; `None` (or an
    /// empty vector) means "compute it in decode". A frozen model's `encode` keeps it only
    /// where its decode reads it (`skip_biases` serve the rest; `MiadNet::skip_shares` makes
    /// them all).
    pub skip_parts: Vec<Option<Tensor>>,
    /// Frozen inference only: per level, a skip-joined conv's whole per-vertex bias (its
    /// `skip_parts` share plus the conv's own bias, `[V_i, C_out]`), made by a frozen model's
    /// `encode` so that a decode does not add the two every call. Tied to the weights like
    /// `skip_parts`; `None` (or an empty vector) means "add them in decode".
    pub skip_biases: Vec<Option<Tensor>>,
    /// The share of the decode that depends on the neutral's landmarks alone (MIADNet's
    /// `lambda * MLP_n(lm0)`), with the `lm0` `[1, 3L]` it was computed for: set by
    /// [`MeshDecoder::bind_landmarks`], used by `decode` only for that same `lm0`.
    pub landmark_part: Option<(Tensor, Tensor)>,
    /// A transferred prior's output directions carried onto this neutral (`[K + 1, 3V]`,
    /// scaled by its blend; `miadnet::TransferredMap`), made by a thawed model's `encode`;
    /// `None` without such a prior, for a frozen model's (which carries
    /// `prior_moved_panels` instead), or "carry them in decode".
    pub prior_moved: Option<Tensor>,
    /// Frozen inference only: the same carried directions as a frozen decode streams them
    /// (column panels and the mean row), made by a frozen model's `encode` in place of
    /// `prior_moved` (a third of its bytes with f16 panels); `None` means "make them in
    /// decode".
    pub prior_moved_panels: Option<std::sync::Arc<MovedPanels>>,
}

/// A transferred prior's directions carried onto one neutral, as a frozen decode streams them.
#[derive(Debug)]
pub struct MovedPanels {
    /// The `K` output directions `[K, 3V]` as column panels.
    pub directions: crate::nn::ops::Panels,
    /// The carried mean `[1, 3V]`.
    pub mean: Tensor,
}

impl IdentityFeatures {
    /// The features of a decoder without an identity extractor: the neutral alone, checked to
    /// be `[vertices, 3]` (any leading unit dimensions).
    pub fn neutral_only(neutral: &Tensor, vertices: usize) -> Result<Self> {
        if neutral.elem_count() != 3 * vertices || neutral.dims().last() != Some(&3) {
            return Err(DecoderError::Input(format!(
                "neutral must be [{vertices}, 3], got {:?}",
                neutral.dims()
            )));
        }
        Ok(Self {
            neutral: neutral.reshape((1, vertices, 3))?,
            levels: Vec::new(),
            skip_parts: Vec::new(),
            skip_biases: Vec::new(),
            landmark_part: None,
            prior_moved: None,
            prior_moved_panels: None,
        })
    }
}

/// A per-frame mesh decoder: `encode` once per neutral, `decode` any number of frames. Shared
/// between threads: the pipeline runs each decode call on rayon's pool.
pub trait MeshDecoder: Send + Sync {
    /// Vertex count of level 0.
    fn vertex_count(&self) -> usize;
    /// `neutral` `[V, 3]` or `[1, V, 3]` -> the features reused by every frame of the sequence.
    fn encode(&self, neutral: &Tensor) -> Result<IdentityFeatures>;
    /// `features` with the share of the decode that depends only on the neutral's landmarks
    /// `lm0` computed once, for a sequence decoded in several calls. Decoders without such a
    /// share return the features as they are.
    fn bind_landmarks(&self, features: IdentityFeatures, lm0: &Tensor) -> Result<IdentityFeatures> {
        let _ = lm0;
        Ok(features)
    }
    /// `delta_lm` `[T, 68, 3]` (or `[T, 204]`) and `lm0` `[68, 3]` -> displacements `[T, V, 3]`.
    fn decode(
        &self,
        features: &IdentityFeatures,
        delta_lm: &Tensor,
        lm0: &Tensor,
    ) -> Result<Tensor>;
    /// `M_t = M_0 + D_t`: meshes `[T, V, 3]`.
    fn decode_meshes(
        &self,
        features: &IdentityFeatures,
        delta_lm: &Tensor,
        lm0: &Tensor,
    ) -> Result<Tensor> {
        let d = self.decode(features, delta_lm, lm0)?;
        Ok(d.broadcast_add(&features.neutral)?)
    }
}
