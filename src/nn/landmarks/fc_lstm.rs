//! FC-LSTM: the frequency-controlled LSTM landmark generator (paper section 3.2, equations 2 to 4).
//!
//! One step per frame, t = 1..n-1, from `lm_0` (the neutral's landmarks):
//!
//! * `x_t = feat(lm_{t-1} - lm_0, lm_0, E_label, E_profile)`, a two-layer MLP (the first layer is
//!   split into a per-step part over `lm_{t-1} - lm_0` and a constant part over the conditioning,
//!   which is the same Linear over the concatenation, computed once per rollout);
//! * `f_t = σ(W_f [h_{t-1}, x_t, freq_t] + b_f)`, `i_t = σ(W_i [h_{t-1}, x_t, freq_t] + b_i)`,
//!   `y~_t = tanh(W_c [h_{t-1}, x_t] + b_c)`, `o_t = σ(W_o [h_{t-1}, x_t] + b_o)`,
//!   `y_t = f_t ⊙ y_{t-1} + i_t ⊙ y~_t`, `h_t = o_t ⊙ tanh(y_t)`: the frequency term enters
//!   the forget and input gates only;
//! * `lm_t = lm_0 + head(h_t)`: the head predicts the displacement **from `lm_0`** (not from
//!   `lm_{t-1}`), so errors do not accumulate over long rollouts; `lm_t` is fed back
//!   autoregressively.
//!
//! Stacked layers: layer 0 reads `x_t`, layer k > 0 reads layer k-1's `h_t`; every layer's
//! forget/input gates read the same `freq_t`. `h_0 = y_0 = 0`.
//!
//! Tensor names (safetensors, `VarMap::save`), `H` = hidden, `X` = input_dim, `F` = freq_dim,
//! `P` = pe_dim, `K` = 3 * n_landmarks:
//!
//! | name | shape | |
//! |---|---|---|
//! | `cond.label_emb.weight` | `[n_labels, label_dim]` | label embedding |
//! | `cond.profile_emb.weight` | `[n_profiles, profile_dim]` | profile embedding |
//! | `feat.l1_prev.weight` | `[feature_hidden, K]` | over `lm_{t-1} - lm_0` |
//! | `feat.l1_cond.weight`, `.bias` | `[feature_hidden, K + label_dim + profile_dim]` | over `[lm_0, E_label, E_profile]` |
//! | `feat.l2.weight`, `.bias` | `[X, feature_hidden]` | |
//! | `freq_emb.weight`, `.bias` | `[F, 3P]` | `Emb` (fc: into the gates; lstm: into layer 0's input, `cell0.w_hx` then has `H + X + F` columns) |
//! | `cell{k}.w_hx.weight`, `.bias` | `[4H, H + X_k]` | rows `f, i, c, o` (`W_f..W_o` over `[h, x]`), columns `[h, x]` |
//! | `cell{k}.w_freq.weight` | `[2H, F]` | rows `f, i`: the freq columns of `W_f`, `W_i` (fc only) |
//! | `head.weight`, `.bias` | `[K, H]` | displacement from `lm_0` |

use candle_core::{D, DType, Device, Tensor};
use candle_nn::{Embedding, Init, Linear, Module, VarBuilder};
use serde::{Deserialize, Serialize};

use super::LandmarkError;
use super::condition::{Condition, ConditionTensors, condition_tensors};
use super::pos_enc::{FreqEmbedding, PositionalEncoding, check_length};
use crate::data::controls::{ControlStats, N_CONTROLS};
use crate::nn::ops::{linear, matmul};

/// Default multiplier on `p~` inside the positional encoding: 2π.
///
/// With the paper's formula (`s = 1`) and `p~` in `[0, 1]`, pair `j` of the encoding turns by at
/// most `10000^{-2j/d}` radians over a whole sequence (d = 16: 1, 0.32, 0.1, 0.03, ... rad), so
/// every dimension but the first pair is nearly constant or linear in time and the gates get
/// a weak, nearly one-dimensional time signal. With `s = 2π` the fastest pair makes exactly one
/// turn over the sequence (no aliasing for any n >= 3: a frame step of `1/(n-1) <= 1/2` period)
/// and the slower pairs span the coarser scales. Measured on synthetic data
/// (`train::lstm::SyntheticLandmarks`, 18 labels x 2 profiles, training lengths 10..=60,
/// held-out identities, landmark L1 in normalised units):
/// * 12 training / 4 held-out identities, 20 epochs, n = 30: `fc` 0.0338 with s = 1, 0.0222
///   with s = 2π (s = 20: 0.0217, s = 60: 0.0215); `mlp` 0.0326 -> 0.0224.
/// * 40 / 8 identities, 15 epochs, n = 10 / 30 / 100 / 200: s = 1 gave
///   0.0328 / 0.0200 / 0.0340 / 0.0409, s = 2π 0.0207 / 0.0222 / 0.0234 / 0.0241: s = 1 fits
///   the middle of the training range slightly better but generalises across lengths far worse.
pub const DEFAULT_PE_SCALE: f32 = std::f32::consts::TAU;

/// Hyper-parameters of the landmark generators (all variants read the fields they need).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LandmarkGeneratorConfig {
    /// Landmarks per frame (68).
    pub n_landmarks: usize,
    /// Expression labels (18).
    pub n_labels: usize,
    /// Motion profiles (2: return, hold).
    pub n_profiles: usize,
    /// Label embedding width.
    pub label_dim: usize,
    /// Profile embedding width.
    pub profile_dim: usize,
    /// Hidden width of the feature network.
    pub feature_hidden: usize,
    /// Width of `x_t`, the feature network's output.
    pub input_dim: usize,
    /// LSTM hidden/cell width `H`.
    pub hidden: usize,
    /// Stacked LSTM layers.
    pub layers: usize,
    /// Positional-encoding width `d` (even).
    pub pe_dim: usize,
    /// Width of `freq_t`.
    pub freq_dim: usize,
    /// Multiplier on `p~` inside the sinusoids (1 = the paper's formula; default 2π, see
    /// [`DEFAULT_PE_SCALE`]).
    pub pe_scale: f32,
    /// Hidden width of the `mlp` baseline.
    pub mlp_hidden: usize,
    /// The controls' training distribution, when the model is conditioned on them (DESIGN
    /// section 10): the conditioning gains the normalised controls ([`ControlStats::normalise`]).
    /// `None`: a model of label and profile only.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub controls: Option<ControlStats>,
}

impl Default for LandmarkGeneratorConfig {
    fn default() -> Self {
        Self {
            n_landmarks: 68,
            n_labels: 18,
            n_profiles: 2,
            label_dim: 16,
            profile_dim: 4,
            feature_hidden: 128,
            input_dim: 64,
            hidden: 128,
            layers: 1,
            pe_dim: 16,
            freq_dim: 16,
            pe_scale: DEFAULT_PE_SCALE,
            mlp_hidden: 256,
            controls: None,
        }
    }
}

impl LandmarkGeneratorConfig {
    /// Checks every size is usable.
    pub fn validate(&self) -> Result<(), LandmarkError> {
        let sizes = [
            ("n_landmarks", self.n_landmarks),
            ("n_labels", self.n_labels),
            ("n_profiles", self.n_profiles),
            ("label_dim", self.label_dim),
            ("profile_dim", self.profile_dim),
            ("feature_hidden", self.feature_hidden),
            ("input_dim", self.input_dim),
            ("hidden", self.hidden),
            ("layers", self.layers),
            ("freq_dim", self.freq_dim),
            ("mlp_hidden", self.mlp_hidden),
        ];
        if let Some((name, _)) = sizes.iter().find(|(_, v)| *v == 0) {
            return Err(LandmarkError::Config(format!("{name} must be positive")));
        }
        PositionalEncoding::new(self.pe_dim, self.pe_scale)
            .map_err(|e| LandmarkError::Config(e.to_string()))?;
        Ok(())
    }

    /// `3 * n_landmarks`: the flattened landmark width.
    pub fn flat_dim(&self) -> usize {
        3 * self.n_landmarks
    }

    /// The positional encoding this config describes.
    pub fn encoding(&self) -> Result<PositionalEncoding, LandmarkError> {
        PositionalEncoding::new(self.pe_dim, self.pe_scale)
    }
}

/// Checked inputs of a rollout.
pub(crate) struct RolloutInput {
    /// `[B, 3 * n_landmarks]`.
    pub lm0: Tensor,
    pub cond: ConditionTensors,
    pub batch: usize,
}

/// Validates shapes and conditions of a rollout request and flattens `lm0`.
pub(crate) fn check_rollout_input(
    cfg: &LandmarkGeneratorConfig,
    lm0: &Tensor,
    conds: &[Condition],
    n: usize,
    fps: f32,
) -> Result<RolloutInput, LandmarkError> {
    check_length(n, fps)?;
    let batch = match lm0.dims() {
        [b, l, 3] if *l == cfg.n_landmarks && *b > 0 => *b,
        dims => {
            return Err(LandmarkError::Invalid(format!(
                "lm0 must be [B, {}, 3] with B > 0, got {dims:?}",
                cfg.n_landmarks
            )));
        }
    };
    if lm0.dtype() != DType::F32 {
        return Err(LandmarkError::Invalid(format!(
            "lm0 must be f32, got {:?}",
            lm0.dtype()
        )));
    }
    let cond = condition_tensors(cfg, conds, batch, lm0.device())?;
    Ok(RolloutInput {
        lm0: lm0.reshape((batch, cfg.flat_dim()))?,
        cond,
        batch,
    })
}

/// Label and profile embeddings (`cond.*`).
#[derive(Debug, Clone)]
pub struct Conditioning {
    label_emb: Embedding,
    profile_emb: Embedding,
}

impl Conditioning {
    /// Embeddings sized by `cfg`, under `vb`'s prefix.
    pub fn new(cfg: &LandmarkGeneratorConfig, vb: VarBuilder) -> Result<Self, LandmarkError> {
        Ok(Self {
            label_emb: candle_nn::embedding(cfg.n_labels, cfg.label_dim, vb.pp("label_emb"))?,
            profile_emb: candle_nn::embedding(
                cfg.n_profiles,
                cfg.profile_dim,
                vb.pp("profile_emb"),
            )?,
        })
    }

    /// `[lm_0, E_label, E_profile, c]`: `[B, K + label_dim + profile_dim (+ N_CONTROLS)]`.
    /// `E_label` is the label-weighted sum of the label embeddings (the embedding itself for a
    /// one-hot label); `c` the normalised controls, when the model takes them.
    pub(crate) fn joined(
        &self,
        lm0: &Tensor,
        cond: &ConditionTensors,
    ) -> Result<Tensor, LandmarkError> {
        let l = matmul(&cond.labels, self.label_emb.embeddings())?;
        let p = self.profile_emb.forward(&cond.profiles)?;
        let mut parts = vec![lm0.clone(), l, p];
        parts.extend(cond.controls.iter().cloned());
        Ok(Tensor::cat(&parts, 1)?)
    }

    /// Width of [`Conditioning::joined`].
    pub fn width(cfg: &LandmarkGeneratorConfig) -> usize {
        cfg.flat_dim()
            + cfg.label_dim
            + cfg.profile_dim
            + if cfg.controls.is_some() {
                N_CONTROLS
            } else {
                0
            }
    }
}

/// Step `t`'s row of a per-step table: `[1, W]` of a shared `[n - 1, W]` table, `[B, W]` of a
/// per-sequence `[B, n - 1, W]` one.
fn step_row(table: &Tensor, t: usize) -> Result<Tensor, LandmarkError> {
    Ok(match table.rank() {
        2 => table.narrow(0, t - 1, 1)?,
        _ => table.narrow(1, t - 1, 1)?.squeeze(1)?,
    })
}

/// A Linear with a chosen weight init (bias zero), for heads that should start small.
pub(crate) fn linear_with_gain(
    in_dim: usize,
    out_dim: usize,
    gain: f64,
    vb: VarBuilder,
) -> Result<Linear, LandmarkError> {
    let init = Init::Kaiming {
        dist: candle_nn::init::NormalOrUniform::Normal,
        fan: candle_nn::init::FanInOut::FanIn,
        non_linearity: candle_nn::init::NonLinearity::ExplicitGain(gain),
    };
    let w = vb.get_with_hints((out_dim, in_dim), "weight", init)?;
    let b = vb.get_with_hints(out_dim, "bias", Init::Const(0.0))?;
    Ok(Linear::new(w, Some(b)))
}

/// Hidden and cell state `(h, y)` of one layer, each `[B, H]`.
#[derive(Debug, Clone)]
pub struct CellState {
    pub h: Tensor,
    pub y: Tensor,
}

impl CellState {
    /// `h = y = 0`.
    pub fn zeros(batch: usize, hidden: usize, device: &Device) -> Result<Self, LandmarkError> {
        let z = Tensor::zeros((batch, hidden), DType::F32, device)?;
        Ok(Self { h: z.clone(), y: z })
    }
}

/// The gate activations of one step, each `[B, H]` (exposed for tests and inspection).
#[derive(Debug, Clone)]
pub struct CellGates {
    pub f: Tensor,
    pub i: Tensor,
    pub c_tilde: Tensor,
    pub o: Tensor,
}

/// An LSTM cell whose forget and input gates may also read `freq_t`.
///
/// With a frequency input it is the FC-LSTM cell; without, a standard LSTM cell (the `lstm`
/// baseline, see [`super::baselines::plain_lstm_cell`]).
#[derive(Debug, Clone)]
pub struct FcLstmCell {
    hidden: usize,
    w_hx: Linear,
    w_freq: Option<Linear>,
}

impl FcLstmCell {
    /// The FC-LSTM cell: `input` = width of `x_t`, `freq_dim` = width of `freq_t`.
    pub fn new(
        input: usize,
        hidden: usize,
        freq_dim: usize,
        vb: VarBuilder,
    ) -> Result<Self, LandmarkError> {
        let mut cell = Self::without_freq(input, hidden, vb.clone())?;
        let bound = 1.0 / ((hidden + input + freq_dim) as f64).sqrt();
        let w = vb.pp("w_freq").get_with_hints(
            (2 * hidden, freq_dim),
            "weight",
            Init::Uniform {
                lo: -bound,
                up: bound,
            },
        )?;
        cell.w_freq = Some(Linear::new(w, None));
        Ok(cell)
    }

    /// A standard LSTM cell (no frequency term).
    pub fn without_freq(
        input: usize,
        hidden: usize,
        vb: VarBuilder,
    ) -> Result<Self, LandmarkError> {
        let fan_in = (hidden + input) as f64;
        let bound = 1.0 / fan_in.sqrt();
        let uniform = Init::Uniform {
            lo: -bound,
            up: bound,
        };
        let vb = vb.pp("w_hx");
        let w = vb.get_with_hints((4 * hidden, hidden + input), "weight", uniform)?;
        let b = vb.get_with_hints(4 * hidden, "bias", uniform)?;
        Ok(Self {
            hidden,
            w_hx: Linear::new(w, Some(b)),
            w_freq: None,
        })
    }

    /// Hidden width `H`.
    pub fn hidden(&self) -> usize {
        self.hidden
    }

    /// Whether the forget/input gates read `freq_t`.
    pub fn has_freq(&self) -> bool {
        self.w_freq.is_some()
    }

    /// The frequency part of the gate pre-activations, `[*, 4H]`: `W_{f,i}^freq freq` in the
    /// `f, i` blocks and zeros in the `c, o` blocks. `None` for a standard cell.
    pub fn freq_gates(&self, freq: &Tensor) -> Result<Option<Tensor>, LandmarkError> {
        let Some(w) = &self.w_freq else {
            return Ok(None);
        };
        let fi = linear(w, freq)?;
        let zeros = fi.zeros_like()?;
        Ok(Some(Tensor::cat(&[&fi, &zeros], D::Minus1)?))
    }

    /// One step from `state` with input `x` `[B, X]` and, for an FC cell, `freq` `[B or 1, F]`.
    pub fn step(
        &self,
        state: &CellState,
        x: &Tensor,
        freq: Option<&Tensor>,
    ) -> Result<(CellState, CellGates), LandmarkError> {
        let fg = match (freq, self.has_freq()) {
            (Some(f), true) => self.freq_gates(f)?,
            (None, false) => None,
            (None, true) => {
                return Err(LandmarkError::Invalid(
                    "the FC-LSTM cell needs freq_t".into(),
                ));
            }
            (Some(_), false) => {
                return Err(LandmarkError::Invalid(
                    "a standard LSTM cell takes no freq_t".into(),
                ));
            }
        };
        self.step_pre(state, x, fg.as_ref())
    }

    /// One step with the frequency gate term already computed (see [`FcLstmCell::freq_gates`]).
    pub fn step_pre(
        &self,
        state: &CellState,
        x: &Tensor,
        freq_gates: Option<&Tensor>,
    ) -> Result<(CellState, CellGates), LandmarkError> {
        let hx = Tensor::cat(&[&state.h, x], 1)?;
        let mut z = linear(&self.w_hx, &hx)?;
        if let Some(fg) = freq_gates {
            z = z.broadcast_add(fg)?;
        }
        let h = self.hidden;
        let f = candle_nn::ops::sigmoid(&z.narrow(1, 0, h)?)?;
        let i = candle_nn::ops::sigmoid(&z.narrow(1, h, h)?)?;
        let c_tilde = z.narrow(1, 2 * h, h)?.tanh()?;
        let o = candle_nn::ops::sigmoid(&z.narrow(1, 3 * h, h)?)?;
        let y = ((&f * &state.y)? + (&i * &c_tilde)?)?;
        let h_new = (&o * y.tanh()?)?;
        Ok((CellState { h: h_new, y }, CellGates { f, i, c_tilde, o }))
    }
}

/// The feature network producing `x_t` (`feat.*`).
#[derive(Debug, Clone)]
pub struct FeatureNet {
    l1_prev: Linear,
    l1_cond: Linear,
    l2: Linear,
}

impl FeatureNet {
    fn new(cfg: &LandmarkGeneratorConfig, vb: VarBuilder) -> Result<Self, LandmarkError> {
        let l1_prev =
            candle_nn::linear_no_bias(cfg.flat_dim(), cfg.feature_hidden, vb.pp("l1_prev"))?;
        let l1_cond = candle_nn::linear(
            Conditioning::width(cfg),
            cfg.feature_hidden,
            vb.pp("l1_cond"),
        )?;
        let l2 = candle_nn::linear(cfg.feature_hidden, cfg.input_dim, vb.pp("l2"))?;
        Ok(Self {
            l1_prev,
            l1_cond,
            l2,
        })
    }

    /// `x_t` from `lm_{t-1} - lm_0` `[B, K]` and the precomputed conditioning term `[B, hidden]`.
    fn forward(&self, prev_disp: &Tensor, cond_term: &Tensor) -> Result<Tensor, LandmarkError> {
        let a = (linear(&self.l1_prev, prev_disp)? + cond_term)?.silu()?;
        Ok(linear(&self.l2, &a)?)
    }
}

/// The recurrent landmark generator: FC-LSTM (`use_freq`) or the plain `lstm` baseline.
///
/// Both read the same positional embedding `freq_t = Emb(PE(p_{t-1}), PE(p_t), PE(p_{t+1}))`:
/// FC-LSTM through its forget and input gates (equations 2 to 4), the `lstm` baseline as an
/// ordinary input of a standard cell (layer 0 reads `[x_t, freq_t]` through all four gates).
/// Without it a standard LSTM cannot know the sequence's length, so it cannot time the
/// `return` to neutral (measured: 3.5x the label-mean error); with it the ablation isolates
/// what the paper claims, frequency *control* of the gates, rather than having position or not.
#[derive(Debug, Clone)]
pub struct RecurrentGenerator {
    cfg: LandmarkGeneratorConfig,
    cond: Conditioning,
    feat: FeatureNet,
    freq_emb: FreqEmbedding,
    freq_in_gates: bool,
    cells: Vec<FcLstmCell>,
    head: Linear,
}

impl RecurrentGenerator {
    /// Builds the model; `use_freq` selects the FC-LSTM cell (else a standard LSTM cell).
    pub fn new(
        cfg: &LandmarkGeneratorConfig,
        use_freq: bool,
        vb: VarBuilder,
    ) -> Result<Self, LandmarkError> {
        cfg.validate()?;
        let cond = Conditioning::new(cfg, vb.pp("cond"))?;
        let feat = FeatureNet::new(cfg, vb.pp("feat"))?;
        let freq_emb = FreqEmbedding::new(cfg.encoding()?, cfg.freq_dim, vb.pp("freq_emb"))?;
        let mut cells = Vec::with_capacity(cfg.layers);
        for k in 0..cfg.layers {
            let input = match (k, use_freq) {
                (0, true) => cfg.input_dim,
                (0, false) => cfg.input_dim + cfg.freq_dim,
                _ => cfg.hidden,
            };
            let cvb = vb.pp(format!("cell{k}"));
            cells.push(if use_freq {
                FcLstmCell::new(input, cfg.hidden, cfg.freq_dim, cvb)?
            } else {
                FcLstmCell::without_freq(input, cfg.hidden, cvb)?
            });
        }
        let head = linear_with_gain(cfg.hidden, cfg.flat_dim(), 0.1, vb.pp("head"))?;
        Ok(Self {
            cfg: cfg.clone(),
            cond,
            feat,
            freq_emb,
            freq_in_gates: use_freq,
            cells,
            head,
        })
    }

    /// The config it was built with.
    pub fn config(&self) -> &LandmarkGeneratorConfig {
        &self.cfg
    }

    /// Whether this is the FC-LSTM (frequency-controlled) model.
    pub fn uses_freq(&self) -> bool {
        self.freq_in_gates
    }

    /// The stacked cells (layer 0 first).
    pub fn cells(&self) -> &[FcLstmCell] {
        &self.cells
    }

    /// Autoregressive rollout: `n` frames `[B, n, n_landmarks, 3]`, frame 0 = `lm0` exactly.
    pub fn rollout(
        &self,
        lm0: &Tensor,
        conds: &[Condition],
        n: usize,
        fps: f32,
    ) -> Result<Tensor, LandmarkError> {
        let input = check_rollout_input(&self.cfg, lm0, conds, n, fps)?;
        let device = input.lm0.device().clone();
        let joined = self.cond.joined(&input.lm0, &input.cond)?;
        let cond_term = linear(&self.feat.l1_cond, &joined)?;
        let freq = self
            .freq_emb
            .steps_warped(n, fps, &input.cond.warps, &device)?;
        let freq_tables = self.freq_tables(&freq)?;
        let mut states = (0..self.cells.len())
            .map(|_| CellState::zeros(input.batch, self.cfg.hidden, &device))
            .collect::<Result<Vec<_>, _>>()?;
        let mut prev_disp = input.lm0.zeros_like()?;
        let mut frames = Vec::with_capacity(n);
        frames.push(input.lm0.clone());
        for t in 1..n {
            let mut x = self.feat.forward(&prev_disp, &cond_term)?;
            if !self.freq_in_gates {
                let f = step_row(&freq, t)?.broadcast_as((input.batch, self.cfg.freq_dim))?;
                x = Tensor::cat(&[&x, &f], 1)?;
            }
            for (k, cell) in self.cells.iter().enumerate() {
                let fg = match &freq_tables[k] {
                    Some(table) => Some(step_row(table, t)?),
                    None => None,
                };
                let (next, _) = cell.step_pre(&states[k], &x, fg.as_ref())?;
                x = next.h.clone();
                states[k] = next;
            }
            let disp = linear(&self.head, &x)?;
            frames.push((&input.lm0 + &disp)?);
            prev_disp = disp;
        }
        let out = Tensor::stack(&frames, 1)?;
        Ok(out.reshape((input.batch, n, self.cfg.n_landmarks, 3))?)
    }

    /// Per layer, the frequency gate terms for every step, `[n - 1, 4H]` (None for plain cells).
    fn freq_tables(&self, freq: &Tensor) -> Result<Vec<Option<Tensor>>, LandmarkError> {
        if !self.freq_in_gates {
            return Ok(vec![None; self.cells.len()]);
        }
        self.cells.iter().map(|c| c.freq_gates(freq)).collect()
    }
}

/// Landmark normalisation: `(lm - center) / scale`, fitted on training neutrals' landmarks.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LandmarkNormalizer {
    /// Mean of all landmark points.
    pub center: [f32; 3],
    /// Root-mean-square distance of the points from `center`.
    pub scale: f32,
}

impl LandmarkNormalizer {
    /// Fits center and scale over every point of every landmark set.
    pub fn fit<'a, I>(sets: I) -> Result<Self, LandmarkError>
    where
        I: IntoIterator<Item = &'a [[f32; 3]]>,
    {
        let points: Vec<[f32; 3]> = sets.into_iter().flatten().copied().collect();
        if points.is_empty() {
            return Err(LandmarkError::Invalid(
                "no landmarks to fit a normaliser".into(),
            ));
        }
        let count = points.len() as f64;
        let mut c = [0f64; 3];
        for p in &points {
            for k in 0..3 {
                c[k] += p[k] as f64 / count;
            }
        }
        let ms: f64 = points
            .iter()
            .map(|p| (0..3).map(|k| (p[k] as f64 - c[k]).powi(2)).sum::<f64>())
            .sum::<f64>()
            / count;
        let scale = ms.sqrt() as f32;
        if !scale.is_finite() || scale <= 0.0 {
            return Err(LandmarkError::Invalid(
                "landmarks are degenerate (zero spread or not finite)".into(),
            ));
        }
        Ok(Self {
            center: [c[0] as f32, c[1] as f32, c[2] as f32],
            scale,
        })
    }

    /// World units to normalised.
    pub fn normalize(&self, p: [f32; 3]) -> [f32; 3] {
        std::array::from_fn(|k| (p[k] - self.center[k]) / self.scale)
    }

    /// Every point normalised, flattened to `x, y, z, x, y, z, ...` (tensor data).
    pub fn normalize_flat(&self, points: &[[f32; 3]]) -> Vec<f32> {
        points.iter().flat_map(|p| self.normalize(*p)).collect()
    }

    /// Normalised to world units.
    pub fn denormalize(&self, p: [f32; 3]) -> [f32; 3] {
        std::array::from_fn(|k| p[k] * self.scale + self.center[k])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::VarMap;

    fn sigmoid(x: f32) -> f32 {
        1.0 / (1.0 + (-x).exp())
    }

    /// A cell with H = 2, X = 1, F = 1 and weights set by hand.
    fn tiny_cell() -> (FcLstmCell, Vec<Vec<f32>>, Vec<f32>, Vec<f32>) {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let cell = FcLstmCell::new(1, 2, 1, vb).unwrap();
        // rows f0 f1 i0 i1 c0 c1 o0 o1, columns h0 h1 x
        let w: Vec<Vec<f32>> = vec![
            vec![0.1, -0.2, 0.3],
            vec![0.4, 0.5, -0.6],
            vec![-0.7, 0.8, 0.9],
            vec![0.2, 0.1, -0.3],
            vec![0.5, -0.4, 0.6],
            vec![-0.1, 0.3, 0.2],
            vec![0.6, 0.2, -0.5],
            vec![-0.3, -0.6, 0.4],
        ];
        let b = vec![0.05, -0.1, 0.15, 0.0, -0.05, 0.1, 0.2, -0.2];
        let wf = vec![0.9, -0.8, 0.7, 0.6];
        let mut varmap = varmap;
        let flat: Vec<f32> = w.iter().flatten().copied().collect();
        varmap
            .set_one(
                "w_hx.weight",
                Tensor::from_vec(flat, (8, 3), &Device::Cpu).unwrap(),
            )
            .unwrap();
        varmap
            .set_one(
                "w_hx.bias",
                Tensor::new(b.as_slice(), &Device::Cpu).unwrap(),
            )
            .unwrap();
        varmap
            .set_one(
                "w_freq.weight",
                Tensor::from_vec(wf.clone(), (4, 1), &Device::Cpu).unwrap(),
            )
            .unwrap();
        (cell, w, b, wf)
    }

    #[test]
    fn cell_step_matches_hand_computation() {
        let (cell, w, b, wf) = tiny_cell();
        let (h0, y0, x, freq) = ([0.5f32, -0.3], [0.2f32, 0.1], 0.7f32, 0.4f32);
        let dev = Device::Cpu;
        let state = CellState {
            h: Tensor::new(&[h0], &dev).unwrap(),
            y: Tensor::new(&[y0], &dev).unwrap(),
        };
        let xt = Tensor::new(&[[x]], &dev).unwrap();
        let ft = Tensor::new(&[[freq]], &dev).unwrap();
        let (next, gates) = cell.step(&state, &xt, Some(&ft)).unwrap();

        let input = [h0[0], h0[1], x];
        let z: Vec<f32> = (0..8)
            .map(|k| {
                let mut s = b[k];
                for j in 0..3 {
                    s += w[k][j] * input[j];
                }
                if k < 4 {
                    s += wf[k] * freq;
                }
                s
            })
            .collect();
        let f = [sigmoid(z[0]), sigmoid(z[1])];
        let i = [sigmoid(z[2]), sigmoid(z[3])];
        let c = [z[4].tanh(), z[5].tanh()];
        let o = [sigmoid(z[6]), sigmoid(z[7])];
        let y = [f[0] * y0[0] + i[0] * c[0], f[1] * y0[1] + i[1] * c[1]];
        let h = [o[0] * y[0].tanh(), o[1] * y[1].tanh()];

        let got = |t: &Tensor| t.to_vec2::<f32>().unwrap()[0].clone();
        for (name, actual, expected) in [
            ("f", got(&gates.f), f),
            ("i", got(&gates.i), i),
            ("c", got(&gates.c_tilde), c),
            ("o", got(&gates.o), o),
            ("y", got(&next.y), y),
            ("h", got(&next.h), h),
        ] {
            for (a, e) in actual.iter().zip(expected) {
                assert!((a - e).abs() < 1e-6, "{name}: {actual:?} vs {expected:?}");
            }
        }
    }

    #[test]
    fn freq_changes_forget_and_input_gates_only() {
        let (cell, ..) = tiny_cell();
        let dev = Device::Cpu;
        let state = CellState {
            h: Tensor::new(&[[0.3f32, 0.1]], &dev).unwrap(),
            y: Tensor::new(&[[-0.2f32, 0.4]], &dev).unwrap(),
        };
        let x = Tensor::new(&[[0.5f32]], &dev).unwrap();
        let step = |freq: f32| {
            let f = Tensor::new(&[[freq]], &dev).unwrap();
            cell.step(&state, &x, Some(&f)).unwrap().1
        };
        let (a, b) = (step(0.1), step(0.9));
        let v = |t: &Tensor| t.to_vec2::<f32>().unwrap()[0].clone();
        let differs =
            |p: Vec<f32>, q: Vec<f32>| p.iter().zip(&q).all(|(x, y)| (x - y).abs() > 1e-4);
        assert!(differs(v(&a.f), v(&b.f)), "forget gate must read freq_t");
        assert!(differs(v(&a.i), v(&b.i)), "input gate must read freq_t");
        assert_eq!(v(&a.o), v(&b.o), "output gate must not read freq_t");
        assert_eq!(
            v(&a.c_tilde),
            v(&b.c_tilde),
            "candidate must not read freq_t"
        );
        // The cell refuses a missing freq_t; the plain cell refuses one.
        assert!(cell.step(&state, &x, None).is_err());
    }

    #[test]
    fn config_validation_rejects_bad_sizes() {
        assert!(LandmarkGeneratorConfig::default().validate().is_ok());
        let mut cfg = LandmarkGeneratorConfig {
            hidden: 0,
            ..Default::default()
        };
        assert!(cfg.validate().is_err());
        cfg.hidden = 8;
        cfg.pe_dim = 7;
        assert!(cfg.validate().is_err());
        let json = r#"{"hidden": 32, "layers": 2}"#;
        let parsed: LandmarkGeneratorConfig = serde_json::from_str(json).unwrap();
        assert_eq!((parsed.hidden, parsed.layers, parsed.n_labels), (32, 2, 18));
        assert!(serde_json::from_str::<LandmarkGeneratorConfig>(r#"{"hiden": 3}"#).is_err());
    }

    #[test]
    fn normalizer_round_trips_and_has_unit_spread() {
        let a = [[1.0f32, 2.0, 3.0], [3.0, 2.0, 1.0]];
        let b = [[2.0f32, 4.0, 2.0], [2.0, 0.0, 2.0]];
        let norm = LandmarkNormalizer::fit([&a[..], &b[..]]).unwrap();
        assert_eq!(norm.center, [2.0, 2.0, 2.0]);
        let pts: Vec<[f32; 3]> = a.iter().chain(&b).map(|p| norm.normalize(*p)).collect();
        let ms: f32 = pts
            .iter()
            .map(|p| p.iter().map(|v| v * v).sum::<f32>())
            .sum::<f32>()
            / 4.0;
        assert!((ms - 1.0).abs() < 1e-5);
        let back = norm.denormalize(pts[0]);
        for k in 0..3 {
            assert!((back[k] - a[0][k]).abs() < 1e-5);
        }
        let empty: [&[[f32; 3]]; 0] = [];
        assert!(LandmarkNormalizer::fit(empty).is_err());
        assert!(LandmarkNormalizer::fit([&[[1.0f32, 1.0, 1.0]][..]]).is_err());
    }
}
